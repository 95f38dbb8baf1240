//! The shore's HTTP API (an **API boundary**, documented in `docs/shore.md`): REST
//! under `/api/v1`, the websocket at `/api/v1/ws`, `/healthz`, `/metrics`, the
//! generated OpenAPI document at `/api/v1/openapi.json`, and the dashboard's static
//! files from `web/` for every other path.
//!
//! `app(state)` builds the whole router, so tests drive it with
//! `tower::ServiceExt::oneshot` and no socket. Every route is declared through
//! utoipa-axum's `routes!`, so a route cannot exist without its OpenAPI entry.
//! **Invariant:** every error leaves through [`ApiError`] as a JSON body
//! `{"error": {"code", "message"}}`; bad JSON, query strings and paths included.

pub mod auth;
pub mod commands;
pub mod error;
pub mod logs;
pub mod ops;
pub mod robots;
mod state;
pub mod ws;

use axum::Router;
use axum::extract::State;
use axum::http::{HeaderValue, Method, header};
use axum::response::{IntoResponse, Response};
use tower_http::cors::CorsLayer;
use tower_http::services::ServeDir;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub use error::ApiError;
pub use state::{ApiOptions, AppState};

#[derive(OpenApi)]
#[openapi(
    info(title = "seatrack shore API", version = "1", description = "Fleet state, track history, operator commands and live streams of the seatrack shore station. See docs/shore.md."),
    components(schemas(error::ErrorBody, error::ErrorDetail)),
    modifiers(&SecurityAddon),
    tags(
        (name = "auth", description = "Login, sessions and accounts"),
        (name = "robots", description = "Fleet state, history and frames"),
        (name = "commands", description = "Operator commands and their audit log"),
        (name = "events", description = "Fleet events"),
        (name = "live", description = "Websocket and MJPEG streams"),
        (name = "ops", description = "Health, metrics, this document"),
    )
)]
struct ApiDoc;

struct SecurityAddon;

impl utoipa::Modify for SecurityAddon {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{
            ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme,
        };
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        components.add_security_scheme(
            "cookie",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::new(
                crate::auth::SESSION_COOKIE,
            ))),
        );
    }
}

/// The router and its OpenAPI document, before the document route is added.
pub fn router_and_openapi() -> (Router<AppState>, utoipa::openapi::OpenApi) {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(ops::healthz))
        .routes(routes!(ops::metrics))
        .routes(routes!(openapi_document))
        .routes(routes!(auth::login))
        .routes(routes!(auth::logout))
        .routes(routes!(auth::me))
        .routes(routes!(auth::list_users, auth::create_user))
        .routes(routes!(auth::reset_password))
        .routes(routes!(robots::list_robots))
        .routes(routes!(robots::get_robot))
        .routes(routes!(robots::missions))
        .routes(routes!(robots::tracks))
        .routes(routes!(robots::export_tracks))
        .routes(routes!(robots::latest_frame))
        .routes(routes!(robots::mjpeg))
        .routes(routes!(robots::recorded_frames))
        .routes(routes!(robots::recorded_frame))
        .routes(routes!(commands::send_command))
        .routes(routes!(logs::audit_log))
        .routes(routes!(logs::events))
        .routes(routes!(ws::websocket))
        .split_for_parts()
}

/// This API's OpenAPI 3.1 document.
#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "ops",
    responses((status = 200, description = "the OpenAPI document", content_type = "application/json")))]
pub async fn openapi_document() -> Response {
    match openapi().to_json() {
        Ok(json) => ([(header::CONTENT_TYPE, "application/json")], json).into_response(),
        Err(e) => ApiError::Internal(e.to_string()).into_response(),
    }
}

/// The OpenAPI document of [`app`].
pub fn openapi() -> utoipa::openapi::OpenApi {
    router_and_openapi().1
}

/// The whole HTTP application.
pub fn app(state: AppState) -> Router {
    let (router, _) = router_and_openapi();
    let mut router = router.route("/api/{*rest}", axum::routing::any(api_not_found));
    if let Some(web_dir) = &state.options.web_dir {
        router =
            router.fallback_service(ServeDir::new(web_dir).append_index_html_on_directories(true));
    } else {
        router = router.fallback(api_not_found);
    }
    router = router.layer(axum::middleware::from_fn_with_state(
        state.clone(),
        read_body_within,
    ));
    router = router.layer(axum::middleware::from_fn_with_state(
        state.clone(),
        count_rejections,
    ));
    router = router.layer(axum::middleware::from_fn(security_headers));
    if !state.options.cors_origins.is_empty() {
        let origins: Vec<HeaderValue> = state
            .options
            .cors_origins
            .iter()
            .filter_map(|origin| HeaderValue::from_str(origin).ok())
            .collect();
        router = router.layer(
            CorsLayer::new()
                .allow_origin(origins)
                .allow_methods([Method::GET, Method::POST])
                .allow_headers([header::AUTHORIZATION, header::CONTENT_TYPE])
                .allow_credentials(true),
        );
    }
    router.with_state(state)
}

/// The dashboard's content security policy: its own scripts, styles and API only
/// (frames are drawn from `blob:` URLs), never framed by another site.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' blob: data:; \
     connect-src 'self' ws: wss:; object-src 'none'; base-uri 'none'; form-action 'self'; \
     frame-ancestors 'none'";

/// Security headers on every response; API answers are never cached (they carry
/// fleet state and, for logins, session tokens) unless a handler said otherwise.
async fn security_headers(
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let api = request.uri().path().starts_with("/api/");
    let mut response = next.run(request).await;
    let headers = response.headers_mut();
    for (name, value) in [
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CONTENT_SECURITY_POLICY),
        ),
        (header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY")),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        ),
    ] {
        headers.insert(name, value);
    }
    if api && !headers.contains_key(header::CACHE_CONTROL) {
        headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    response
}

/// Largest request body read (axum's own default for its extractors, which apply
/// it again).
pub const MAX_BODY_BYTES: usize = 2 << 20;

/// Reads a request's whole body before its handler runs, within
/// `ServeLimits::body_read_timeout` (408 past it): the header-read timeout ends with
/// the request's head, and a body sent a byte at a time held its connection, and
/// one of the shore's connection places, for as long as the client liked. Requests
/// without a body (GETs, websocket upgrades) pass untouched.
async fn read_body_within(
    State(state): State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::body::HttpBody;
    if request.body().is_end_stream() {
        return next.run(request).await;
    }
    let (parts, body) = request.into_parts();
    let limit = state.options.limits.body_read_timeout;
    let bytes = match tokio::time::timeout(limit, axum::body::to_bytes(body, MAX_BODY_BYTES)).await
    {
        Ok(Ok(bytes)) => bytes,
        Ok(Err(error)) => {
            let too_large = std::error::Error::source(&error)
                .is_some_and(|source| source.is::<http_body_util::LengthLimitError>());
            return if too_large {
                ApiError::PayloadTooLarge(format!("the body is over {MAX_BODY_BYTES} bytes"))
            } else {
                ApiError::BadRequest(format!("cannot read the body: {error}"))
            }
            .into_response();
        }
        Err(_) => {
            return ApiError::RequestTimeout(format!(
                "the body did not arrive within {} s",
                limit.as_secs_f64()
            ))
            .into_response();
        }
    };
    next.run(axum::extract::Request::from_parts(
        parts,
        axum::body::Body::from(bytes),
    ))
    .await
}

/// Counts every request [`ApiError`] refused (marked [`error::Rejected`]) by its code,
/// rejections of bad JSON, query strings and paths included.
async fn count_rejections(
    State(state): State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let response = next.run(request).await;
    if let Some(error::Rejected(code)) = response.extensions().get::<error::Rejected>() {
        state.metrics.count_http_rejected(code);
    }
    response
}

async fn api_not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::NotFound(format!("no such route: {}", uri.path()))
}
