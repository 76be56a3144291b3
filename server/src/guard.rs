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

use crate::auth::bearer_matches;
use crate::error::ApiError;
use crate::state::AppState;

/// Name of the dashboard's session cookie (HttpOnly, SameSite=Strict): a signed session
/// (`expiry.nonce.mac`), never the token itself.
pub const COOKIE: &str = "capsubot_session";

/// How long a dashboard session lasts after sign-in.
pub const SESSION: std::time::Duration = std::time::Duration::from_secs(12 * 3600);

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
    let now = crate::store::now_ms();
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .any(|(k, v)| k == COOKIE && session_valid(v, token, now))
}

/// A session for the dashboard: `expiry.nonce.mac`, the expiry in unix ms and the mac an
/// HMAC-SHA256 of `expiry.nonce` under a key derived from the token. Signed, not stored, so
/// every replica that has the token accepts it, a new token ends every session, and the
/// cookie never holds the token.
fn new_session(token: &str, now_ms: i64) -> String {
    let expiry = now_ms + SESSION.as_millis() as i64;
    let nonce = uuid::Uuid::now_v7().simple().to_string();
    let signed = format!("{expiry}.{nonce}");
    let mac = hex(&session_mac(token, &signed));
    format!("{signed}.{mac}")
}

fn session_valid(cookie: &str, token: &str, now_ms: i64) -> bool {
    let Some((signed, mac)) = cookie.rsplit_once('.') else {
        return false;
    };
    let Some(expiry) = signed
        .split_once('.')
        .and_then(|(e, _)| e.parse::<i64>().ok())
    else {
        return false;
    };
    let expected = hex(&session_mac(token, signed));
    expiry > now_ms
        && expected.len() == mac.len()
        && expected
            .bytes()
            .zip(mac.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// The session MAC of `message`: HMAC-SHA256 under a key derived from the token.
fn session_mac(token: &str, message: &str) -> [u8; 32] {
    let key: [u8; 32] = Sha256::digest(format!("capsubot session key\0{token}")).into();
    hmac_sha256(&key, message.as_bytes())
}

/// HMAC-SHA256 (RFC 2104) with a key of at most one block (64 bytes).
fn hmac_sha256(key: &[u8], message: &[u8]) -> [u8; 32] {
    debug_assert!(key.len() <= 64);
    let pad = |byte: u8| {
        let mut block = [byte; 64];
        for (b, k) in block.iter_mut().zip(key) {
            *b ^= k;
        }
        block
    };
    let inner = Sha256::new()
        .chain_update(pad(0x36))
        .chain_update(message)
        .finalize();
    Sha256::new()
        .chain_update(pad(0x5c))
        .chain_update(inner)
        .finalize()
        .into()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The paths that take a JSON POST (`/v1/jobs/{id}/cancel` with any one id segment): the
/// content type is checked on these only, so that a POST to any other path answers 404 or
/// 405 as routed, not 415 (`http::tests` holds this list to the routes).
pub(crate) fn takes_json_post(path: &str) -> bool {
    const EXACT: [&str; 7] = [
        "/v1/jobs",
        "/v1/jobs:batch",
        "/v1/fits",
        "/v1/design",
        "/v1/databases",
        "/v1/database",
        "/v1/linearize",
    ];
    EXACT.contains(&path)
        || path
            .strip_prefix("/v1/jobs/")
            .and_then(|rest| rest.strip_suffix("/cancel"))
            .is_some_and(|id| !id.is_empty() && !id.contains('/'))
}

/// POSTs to the API must declare `application/json` (parameters such as charset allowed).
pub async fn json_only(req: Request, next: Next) -> Response {
    if req.method() == Method::POST && takes_json_post(req.uri().path()) {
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

/// Checks the token and opens a session: a signed, expiring cookie (HttpOnly,
/// SameSite=Strict) that opens reads. At most [`crate::auth::LOGIN_ATTEMPTS`] wrong tokens a client
/// address per [`crate::auth::LOGIN_WINDOW`]; then 429 with Retry-After.
pub async fn login(
    State(state): State<AppState>,
    peer: Option<axum::Extension<axum::extract::ConnectInfo<std::net::SocketAddr>>>,
    axum::Form(form): axum::Form<LoginForm>,
) -> Response {
    // The listener records the peer; a server without one (an in-process router) counts
    // every attempt under one address.
    let ip = peer.map_or(std::net::IpAddr::from([0, 0, 0, 0]), |p| p.0.0.ip());
    if let Some(secs) = state.logins.refused(ip) {
        let mut resp = (
            StatusCode::TOO_MANY_REQUESTS,
            crate::dashboard::login_form(Some("too many wrong tokens: wait a minute")),
        )
            .into_response();
        resp.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(secs));
        return resp;
    }
    let token = state.config.auth_token.as_deref();
    let ok = token.is_some_and(|t| bearer_matches(Some(&format!("Bearer {}", form.token)), t));
    let Some(token) = token.filter(|_| ok) else {
        state.logins.failed(ip);
        return (
            StatusCode::UNAUTHORIZED,
            crate::dashboard::login_form(Some("wrong token")),
        )
            .into_response();
    };
    let cookie = format!(
        "{COOKIE}={}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}",
        new_session(token, crate::store::now_ms()),
        SESSION.as_secs()
    );
    let mut resp = Redirect::to("/").into_response();
    if let Ok(v) = HeaderValue::from_str(&cookie) {
        resp.headers_mut().insert(header::SET_COOKIE, v);
    }
    resp
}

#[cfg(test)]
mod tests {
    use super::{SESSION, hex, hmac_sha256, new_session, session_valid};

    /// RFC 4231, test case 2.
    #[test]
    fn the_mac_is_hmac_sha256() {
        assert_eq!(
            hex(&hmac_sha256(b"Jefe", b"what do ya want for nothing?")),
            "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
    }

    #[test]
    fn sessions_are_signed_expire_and_belong_to_their_token() {
        let now = 1_800_000_000_000;
        let s = new_session("s3cret", now);
        assert!(session_valid(&s, "s3cret", now));
        assert!(!s.contains("s3cret"));
        assert!(!session_valid(&s, "other", now), "another token's session");
        let expiry = now + SESSION.as_millis() as i64;
        assert!(!session_valid(&s, "s3cret", expiry), "expired");
        let mut forged = s.clone();
        forged.replace_range(0..1, "9");
        assert!(!session_valid(&forged, "s3cret", now), "a changed expiry");
        assert!(!session_valid("s3cret", "s3cret", now), "the raw token");
    }
}
