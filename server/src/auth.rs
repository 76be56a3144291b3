//! The checks of credentials: the bearer token compared in constant time (the same check for
//! HTTP headers, gRPC metadata and the dashboard's sign-in) and the limit on wrong sign-ins.
//! Below the application state, which holds the limiter.

/// True when an `Authorization` value is `Bearer <token>`; compared in constant time, the
/// same check for HTTP headers and gRPC metadata.
pub fn bearer_matches(value: Option<&str>, token: &str) -> bool {
    let Some(given) = value.and_then(|v| v.strip_prefix("Bearer ")) else {
        return false;
    };
    let (a, b) = (given.as_bytes(), token.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Wrong tokens one client address may send to `/login` in [`LOGIN_WINDOW`]; beyond them it
/// gets 429 with Retry-After until the window ends.
pub const LOGIN_ATTEMPTS: u32 = 10;
pub const LOGIN_WINDOW: std::time::Duration = std::time::Duration::from_secs(60);

/// Wrong sign-ins by client address, in fixed windows of [`LOGIN_WINDOW`].
#[derive(Debug, Default)]
pub struct Logins(
    std::sync::Mutex<std::collections::HashMap<std::net::IpAddr, (std::time::Instant, u32)>>,
);

impl Logins {
    /// Seconds until `ip` may try again, when it used up its attempts.
    pub(crate) fn refused(&self, ip: std::net::IpAddr) -> Option<u64> {
        let map = self.0.lock().expect("logins lock");
        let (start, failures) = map.get(&ip)?;
        let left = LOGIN_WINDOW.saturating_sub(start.elapsed());
        (*failures >= LOGIN_ATTEMPTS && !left.is_zero()).then(|| left.as_secs().max(1))
    }

    pub(crate) fn failed(&self, ip: std::net::IpAddr) {
        let mut map = self.0.lock().expect("logins lock");
        // Forget finished windows, so the map holds only recent offenders.
        map.retain(|_, (start, _)| start.elapsed() < LOGIN_WINDOW);
        let entry = map.entry(ip).or_insert((std::time::Instant::now(), 0));
        entry.1 += 1;
    }
}
