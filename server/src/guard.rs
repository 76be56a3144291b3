//! What every HTTP request passes at the door, before any handler runs: authentication
//! (mutations always when a token is set; reads too with --auth-reads), the JSON content
//! type of every POST to the API (a cross-site form or `text/plain` POST needs no CORS
//! preflight, so without this check any web page could queue work), and the security
//! headers of every answer.

use std::sync::LazyLock;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};
use sha2::{Digest, Sha256};

use crate::error::ApiError;
use crate::service::{AppState, bearer_matches};

/// Name of the dashboard's session cookie (holds the token; HttpOnly, SameSite=Strict).
pub const COOKIE: &str = "capsubot_token";

/// Paths that never need a token: probes, and the page that asks for it. /metrics stays open
/// for scrapers (it shows counts, never specs or results).
fn is_open(path: &str) -> bool {
    matches!(path, "/healthz" | "/readyz" | "/metrics" | "/login")
}

/// Calls that change state or build something: they need the bearer token whenever the
/// server has one. Every POST is one (jobs, batches, cancels, database builds, and whatever
/// is added later) except the two that only compute and the sign-in form.
fn is_mutation(method: &Method, path: &str) -> bool {
    method == Method::POST && !matches!(path, "/v1/design" | "/v1/linearize" | "/login")
}

pub async fn auth(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let Some(token) = &state.config.auth_token else {
        return next.run(req).await;
    };
    let path = req.uri().path();
    let headers = req.headers();
    if is_mutation(req.method(), path) {
        if !bearer_ok(headers, token) {
            return ApiError::Unauthenticated.into_response();
        }
    } else if state.config.auth_reads
        && !is_open(path)
        && !bearer_ok(headers, token)
        && !cookie_ok(headers, token)
    {
        if path.starts_with("/v1/") || path == "/openapi.json" {
            return ApiError::Unauthenticated.into_response();
        }
        return Redirect::to("/login").into_response();
    }
    next.run(req).await
}

pub fn bearer_ok(headers: &HeaderMap, token: &str) -> bool {
    bearer_matches(
        headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok()),
        token,
    )
}

fn cookie_ok(headers: &HeaderMap, token: &str) -> bool {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .any(|(k, v)| k == COOKIE && bearer_matches(Some(&format!("Bearer {v}")), token))
}

/// POSTs to the API must declare `application/json` (parameters such as charset allowed).
pub async fn json_only(req: Request, next: Next) -> Response {
    if req.method() == Method::POST && req.uri().path().starts_with("/v1/") {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("");
        let media = ct.split(';').next().unwrap_or("").trim();
        if !media.eq_ignore_ascii_case("application/json") {
            let shown = if ct.is_empty() { "(none)" } else { ct };
            return ApiError::UnsupportedMediaType(shown.to_string()).into_response();
        }
    }
    next.run(req).await
}

/// `'sha256-...'` source expression of an inline element's text.
pub fn csp_hash(text: &str) -> String {
    use base64::Engine;
    let digest = Sha256::digest(text.as_bytes());
    format!(
        "'sha256-{}'",
        base64::engine::general_purpose::STANDARD.encode(digest)
    )
}

/// The dashboard's one inline script and one inline style are allowed by their hashes, its
/// own files (/assets: uPlot and the plots) by origin; nothing else runs or loads, and no
/// other site may frame the pages.
static CSP: LazyLock<HeaderValue> = LazyLock::new(|| {
    let value = format!(
        "default-src 'none'; script-src 'self' {}; style-src 'self' {}; img-src 'self' data:; connect-src 'self'; \
         form-action 'self'; frame-ancestors 'none'; base-uri 'none'",
        csp_hash(crate::dashboard::LIVE_SCRIPT),
        csp_hash(crate::dashboard::STYLE),
    );
    HeaderValue::from_str(&value).expect("ASCII header value")
});

pub async fn security_headers(req: Request, next: Next) -> Response {
    let mut resp = next.run(req).await;
    let h = resp.headers_mut();
    h.insert("content-security-policy", CSP.clone());
    h.insert(
        "x-content-type-options",
        HeaderValue::from_static("nosniff"),
    );
    h.insert("x-frame-options", HeaderValue::from_static("DENY"));
    h.insert("referrer-policy", HeaderValue::from_static("no-referrer"));
    resp
}

/// The dashboard's sign-in page (only with --auth-reads).
pub async fn login_page() -> Response {
    crate::dashboard::login_form(None).into_response()
}

#[derive(Debug, serde::Deserialize)]
pub struct LoginForm {
    token: String,
}

/// Checks the token and keeps it in an HttpOnly, SameSite=Strict cookie.
pub async fn login(
    State(state): State<AppState>,
    axum::Form(form): axum::Form<LoginForm>,
) -> Response {
    let ok = state
        .config
        .auth_token
        .as_deref()
        .is_some_and(|t| bearer_matches(Some(&format!("Bearer {}", form.token)), t));
    if !ok || !form.token.bytes().all(|b| b.is_ascii_graphic()) {
        return (
            StatusCode::UNAUTHORIZED,
            crate::dashboard::login_form(Some("wrong token")),
        )
            .into_response();
    }
    let cookie = format!("{COOKIE}={}; HttpOnly; SameSite=Strict; Path=/", form.token);
    let mut resp = Redirect::to("/").into_response();
    if let Ok(v) = HeaderValue::from_str(&cookie) {
        resp.headers_mut().insert(header::SET_COOKIE, v);
    }
    resp
}
