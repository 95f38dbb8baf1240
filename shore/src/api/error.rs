//! The API's one error type and the extractors that route every rejection (bad JSON,
//! bad query string, bad path) through it.

use std::time::Duration;

use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::auth::AuthError;
use crate::commands::CommandError;
use crate::store::StoreError;

/// Every way a request can fail.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{0}")]
    BadRequest(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("{0}")]
    PayloadTooLarge(String),
    #[error("{0}")]
    RequestTimeout(String),
    #[error("login required: send `Authorization: Bearer <token>` or the session cookie")]
    Unauthorized,
    #[error("{0}")]
    Forbidden(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("too many commands; retry in {} ms", retry_after.as_millis())]
    TooManyRequests { retry_after: Duration },
    #[error(transparent)]
    TooManyLive(#[from] crate::auth::LiveLimit),
    #[error("{0}")]
    LoginRefused(crate::login_guard::LoginRefused),
    #[error("{0}")]
    AckTimeout(String),
    #[error("{0}")]
    Unavailable(String),
    /// Logged once when turned into a response; the client sees a generic message.
    #[error("internal error")]
    Internal(String),
}

/// `{"error": {...}}`
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: `bad_request`, `unsupported_media_type`, `payload_too_large`,
    /// `request_timeout`,
    /// `unauthorized`, `forbidden`, `not_found`, `conflict`, `too_many_requests`,
    /// `ack_timeout`, `unavailable`, `internal`.
    pub code: String,
    /// A sentence for a person.
    pub message: String,
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::TooManyRequests { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::TooManyLive(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::LoginRefused(crate::login_guard::LoginRefused::Busy) => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ApiError::LoginRefused(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::AckTimeout(_) => StatusCode::GATEWAY_TIMEOUT,
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn code(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad_request",
            ApiError::UnsupportedMediaType(_) => "unsupported_media_type",
            ApiError::PayloadTooLarge(_) => "payload_too_large",
            ApiError::RequestTimeout(_) => "request_timeout",
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::NotFound(_) => "not_found",
            ApiError::Conflict(_) => "conflict",
            ApiError::TooManyRequests { .. } => "too_many_requests",
            ApiError::TooManyLive(_) => "too_many_live_connections",
            ApiError::LoginRefused(crate::login_guard::LoginRefused::Busy) => "unavailable",
            ApiError::LoginRefused(_) => "too_many_requests",
            ApiError::AckTimeout(_) => "ack_timeout",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::Internal(_) => "internal",
        }
    }
}

/// Marks a response as a refused request (a 4xx from [`ApiError`]), with its code;
/// `api::count_rejections` counts it in `seatrack_shore_http_rejected_total{reason}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rejected(pub &'static str);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ApiError::Internal(detail) = &self {
            tracing::error!(%detail, "request failed");
        }
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code().to_owned(),
                message: self.to_string(),
            },
        };
        let mut response = (self.status(), axum::Json(body)).into_response();
        if self.status().is_client_error() {
            response.extensions_mut().insert(Rejected(self.code()));
        }
        let retry_after = match &self {
            ApiError::TooManyRequests { retry_after }
            | ApiError::LoginRefused(
                crate::login_guard::LoginRefused::Address { retry_after }
                | crate::login_guard::LoginRefused::AddressRate { retry_after }
                | crate::login_guard::LoginRefused::Account { retry_after },
            ) => Some(*retry_after),
            ApiError::LoginRefused(crate::login_guard::LoginRefused::Busy) => {
                Some(Duration::from_secs(1))
            }
            _ => None,
        };
        if let Some(retry_after) = retry_after {
            let seconds = retry_after.as_secs_f64().ceil().max(1.0) as u64;
            if let Ok(value) = HeaderValue::from_str(&seconds.to_string()) {
                response.headers_mut().insert(header::RETRY_AFTER, value);
            }
        }
        response
    }
}

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        let message = rejection.body_text();
        match rejection.status() {
            StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::UnsupportedMediaType(message),
            StatusCode::PAYLOAD_TOO_LARGE => ApiError::PayloadTooLarge(message),
            _ => ApiError::BadRequest(message),
        }
    }
}

impl From<QueryRejection> for ApiError {
    fn from(rejection: QueryRejection) -> Self {
        ApiError::BadRequest(rejection.body_text())
    }
}

impl From<PathRejection> for ApiError {
    fn from(rejection: PathRejection) -> Self {
        ApiError::BadRequest(rejection.body_text())
    }
}

impl From<StoreError> for ApiError {
    fn from(error: StoreError) -> Self {
        ApiError::Internal(error.to_string())
    }
}

impl From<AuthError> for ApiError {
    fn from(error: AuthError) -> Self {
        match error {
            AuthError::BadRole(_) | AuthError::BadUsername | AuthError::WeakPassword => {
                ApiError::BadRequest(error.to_string())
            }
            AuthError::UserExists(_) => ApiError::Conflict(error.to_string()),
            AuthError::UnknownUser(_) => ApiError::NotFound(error.to_string()),
            AuthError::Hash(_) | AuthError::Store(_) => ApiError::Internal(error.to_string()),
        }
    }
}

impl From<CommandError> for ApiError {
    fn from(error: CommandError) -> Self {
        match error {
            CommandError::Forbidden { .. } => ApiError::Forbidden(error.to_string()),
            CommandError::RateLimited { retry_after } => ApiError::TooManyRequests { retry_after },
            CommandError::UnknownRobot(_) => ApiError::NotFound(error.to_string()),
            CommandError::Offline(_) => ApiError::Conflict(error.to_string()),
            CommandError::Invalid { .. } => ApiError::BadRequest(error.to_string()),
            CommandError::Timeout { .. } => ApiError::AckTimeout(error.to_string()),
            CommandError::Publish(_) => ApiError::Unavailable(error.to_string()),
            CommandError::Store(error) => ApiError::Internal(error.to_string()),
        }
    }
}

/// `axum::Json` whose rejection is an [`ApiError`].
#[derive(Debug, FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

/// `axum::extract::Query` whose rejection is an [`ApiError`].
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct ApiQuery<T>(pub T);

/// `axum::extract::Path` whose rejection is an [`ApiError`].
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct ApiPath<T>(pub T);
