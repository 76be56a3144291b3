//! `capsubot-server healthcheck`: the container's health probe. It asks the server at the
//! address the server itself was told to listen on (`--listen` / `CAPSUBOT_LISTEN`, so the
//! image's HEALTHCHECK needs no shell, curl or /dev/tcp) for `/healthz` over plain HTTP/1.0
//! and answers with the exit status: 0 when it says 200, 1 otherwise.

use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream};
use std::time::Duration;

/// Probes the server listening on `listen`; an unspecified address (0.0.0.0, ::) is asked on
/// loopback. Returns the first line of the answer, or why there is none.
pub fn healthz(listen: SocketAddr, timeout: Duration) -> Result<String, String> {
    let mut addr = listen;
    match addr.ip() {
        IpAddr::V4(ip) if ip.is_unspecified() => addr.set_ip(IpAddr::V4(Ipv4Addr::LOCALHOST)),
        IpAddr::V6(ip) if ip.is_unspecified() => addr.set_ip(IpAddr::V6(Ipv6Addr::LOCALHOST)),
        _ => {}
    }
    let mut s = TcpStream::connect_timeout(&addr, timeout).map_err(|e| format!("{addr}: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    s.set_write_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    write!(s, "GET /healthz HTTP/1.0\r\nHost: {addr}\r\n\r\n")
        .map_err(|e| format!("{addr}: {e}"))?;
    // The answer is a few dozen bytes; more than 64 KiB is not a capsubot-server.
    let mut answer = Vec::new();
    s.take(64 * 1024)
        .read_to_end(&mut answer)
        .map_err(|e| format!("{addr}: {e}"))?;
    let text = String::from_utf8_lossy(&answer);
    let status = text.lines().next().unwrap_or_default().to_string();
    if status.split_whitespace().nth(1) == Some("200") {
        Ok(status)
    } else if status.is_empty() {
        Err(format!("{addr}: no answer"))
    } else {
        Err(format!("{addr}: {status}"))
    }
}
