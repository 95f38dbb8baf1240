//! Login, logout, the current user, account management, and the extractor that
//! turns a bearer token or the session cookie into a [`User`].

use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, ApiJson, ApiPath, ErrorBody};
use super::state::AppState;
use crate::auth::{self, LoginOutcome, Role, SESSION_COOKIE, User};

/// The client's IP address, when the shore serves a socket (none in `oneshot` tests).
pub struct ClientAddress(pub Option<std::net::IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddress {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        Ok(ClientAddress(
            parts
                .extensions
                .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
                .map(|info| info.0.ip()),
        ))
    }
}

/// The caller, authenticated by `Authorization: Bearer <token>` or the session cookie.
pub struct AuthUser(pub User);

/// The session token a request carries, if any.
pub fn request_token(headers: &HeaderMap) -> Option<String> {
    if let Some(value) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        && let Some(token) = value.strip_prefix("Bearer ")
    {
        return Some(token.trim().to_owned());
    }
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|cookies| cookies.split(';'))
        .filter_map(|cookie| cookie.trim().split_once('='))
        .find(|(name, _)| *name == SESSION_COOKIE)
        .map(|(_, value)| value.to_owned())
}

/// Registers a live connection (a websocket or an MJPEG stream) of the session
/// `headers` carry, for `user` (whom [`AuthUser`] found there): it closes when the
/// session ends (logout, a password reset, its expiry) or the shore shuts down,
/// and past the user's live limit it is refused.
pub async fn live_connection(
    state: &AppState,
    user: &User,
    headers: &HeaderMap,
) -> Result<auth::LiveSession, ApiError> {
    let token = request_token(headers).ok_or(ApiError::Unauthorized)?;
    let expires_at_us = auth::session_expires_at(&state.store, &token)
        .await?
        .ok_or(ApiError::Unauthorized)?;
    Ok(state
        .live_sessions
        .register(&token, &user.username, expires_at_us, &state.shutdown)?)
}

impl FromRequestParts<AppState> for AuthUser {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, Self::Rejection> {
        let token = request_token(&parts.headers).ok_or(ApiError::Unauthorized)?;
        match auth::authenticate(&state.store, &token).await? {
            Some(user) => Ok(AuthUser(user)),
            None => Err(ApiError::Unauthorized),
        }
    }
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LoginRequest {
    pub username: String,
    pub password: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct LoginResponse {
    /// Bearer token for scripts (the browser gets the same as an HttpOnly cookie).
    pub token: String,
    pub username: String,
    /// `viewer`, `operator` or `admin`.
    pub role: String,
    pub expires_at_us: i64,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct UserView {
    pub username: String,
    /// `viewer`, `operator` or `admin`.
    pub role: String,
    /// Whether this user may send commands.
    pub can_command: bool,
}

impl From<&User> for UserView {
    fn from(user: &User) -> Self {
        UserView {
            username: user.username.clone(),
            role: user.role.to_string(),
            can_command: user.role.can_command(),
        }
    }
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewUser {
    pub username: String,
    /// At least 8 characters.
    pub password: String,
    /// `viewer`, `operator` or `admin`.
    pub role: String,
}

/// Log in: returns a bearer token and sets the session cookie.
#[utoipa::path(post, path = "/api/v1/auth/login", tag = "auth", request_body = LoginRequest,
    responses((status = 200, body = LoginResponse), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)))]
pub async fn login(
    State(state): State<AppState>,
    ClientAddress(address): ClientAddress,
    ApiJson(request): ApiJson<LoginRequest>,
) -> Result<Response, ApiError> {
    let pass = match state.login_guard.admit(address, &request.username).await {
        Ok(pass) => pass,
        Err(refused) => {
            state.metrics.count_login(refused.reason());
            // The name as sent is not checked yet: log at most 64 bytes of it, escaped.
            let username: String = request.username.chars().take(64).collect();
            tracing::warn!(username = ?username, username_bytes = request.username.len(), address = ?address, %refused, "login refused before checking");
            return Err(ApiError::LoginRefused(refused));
        }
    };
    let outcome = auth::try_login(
        &state.store,
        &request.username,
        &request.password,
        state.options.session_ttl,
    )
    .await;
    drop(pass);
    let login = match outcome? {
        LoginOutcome::LoggedIn(login) => login,
        failed => {
            let account =
                matches!(failed, LoginOutcome::WrongPassword).then_some(request.username.as_str());
            state.login_guard.failed(address, account);
            state.metrics.count_login("wrong_credentials");
            return Err(ApiError::Unauthorized);
        }
    };
    state.metrics.count_login("ok");
    tracing::info!(username = %login.user.username, role = %login.user.role, "login");
    let max_age = state.options.session_ttl.as_secs();
    let secure = if state.options.secure_cookie {
        "; Secure"
    } else {
        ""
    };
    let cookie = format!(
        "{SESSION_COOKIE}={}; Path=/; HttpOnly; SameSite=Strict; Max-Age={max_age}{secure}",
        login.token
    );
    let body = LoginResponse {
        token: login.token,
        username: login.user.username,
        role: login.user.role.to_string(),
        expires_at_us: login.expires_at_us,
    };
    let mut response = axum::Json(body).into_response();
    let cookie = HeaderValue::from_str(&cookie).map_err(|e| ApiError::Internal(e.to_string()))?;
    response.headers_mut().insert(header::SET_COOKIE, cookie);
    Ok(response)
}

/// Log out: ends the session and clears the cookie.
#[utoipa::path(post, path = "/api/v1/auth/logout", tag = "auth",
    responses((status = 204), (status = 401, body = ErrorBody)), security(("bearer" = []), ("cookie" = [])))]
pub async fn logout(
    State(state): State<AppState>,
    headers: HeaderMap,
    AuthUser(_user): AuthUser,
) -> Result<Response, ApiError> {
    if let Some(token) = request_token(&headers) {
        auth::logout(&state.store, &token).await?;
        state.live_sessions.revoke_token(&token);
    }
    let clear =
        HeaderValue::from_static("seatrack_session=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0");
    Ok((StatusCode::NO_CONTENT, [(header::SET_COOKIE, clear)]).into_response())
}

/// The logged-in user.
#[utoipa::path(get, path = "/api/v1/auth/me", tag = "auth",
    responses((status = 200, body = UserView), (status = 401, body = ErrorBody)), security(("bearer" = []), ("cookie" = [])))]
pub async fn me(AuthUser(user): AuthUser) -> axum::Json<UserView> {
    axum::Json(UserView::from(&user))
}

/// Every account (admins only).
#[utoipa::path(get, path = "/api/v1/users", tag = "auth",
    responses((status = 200, body = [UserView]), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn list_users(
    State(state): State<AppState>,
    AuthUser(user): AuthUser,
) -> Result<axum::Json<Vec<UserView>>, ApiError> {
    require_admin(&user)?;
    let users = state.store.users().await?;
    let views = users
        .into_iter()
        .map(|row| {
            UserView::from(&User {
                username: row.username,
                role: row.role,
            })
        })
        .collect();
    Ok(axum::Json(views))
}

/// Create an account (admins only).
#[utoipa::path(post, path = "/api/v1/users", tag = "auth", request_body = NewUser,
    responses((status = 201, body = UserView), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 409, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn create_user(
    State(state): State<AppState>,
    AuthUser(user): AuthUser,
    ApiJson(new_user): ApiJson<NewUser>,
) -> Result<(StatusCode, axum::Json<UserView>), ApiError> {
    require_admin(&user)?;
    let role: Role = new_user.role.parse().map_err(auth::AuthError::from)?;
    let created =
        auth::add_user(&state.store, &new_user.username, &new_user.password, role).await?;
    tracing::info!(by = %user.username, username = %created.username, role = %created.role, "user created");
    Ok((StatusCode::CREATED, axum::Json(UserView::from(&created))))
}

/// A new password for an account.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewPassword {
    /// At least 8 characters.
    pub password: String,
}

/// Reset an account's password (admins only): every session of the account ends,
/// and its open websockets are closed.
#[utoipa::path(put, path = "/api/v1/users/{username}/password", tag = "auth", request_body = NewPassword,
    params(("username" = String, Path)),
    responses((status = 204), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn reset_password(
    State(state): State<AppState>,
    AuthUser(user): AuthUser,
    ApiPath(username): ApiPath<String>,
    ApiJson(new_password): ApiJson<NewPassword>,
) -> Result<StatusCode, ApiError> {
    require_admin(&user)?;
    let reset = auth::reset_password(&state.store, &username, &new_password.password).await?;
    state.live_sessions.revoke_user(&reset.username);
    tracing::info!(by = %user.username, username = %reset.username, "password reset; the account's sessions ended");
    Ok(StatusCode::NO_CONTENT)
}

fn require_admin(user: &User) -> Result<(), ApiError> {
    if user.role == Role::Admin {
        Ok(())
    } else {
        Err(ApiError::Forbidden(format!(
            "{} ({}) is not an admin",
            user.username, user.role
        )))
    }
}
