//! A tiny blocking HTTP/1.1 client over loopback, for the demo and the tests (so they talk to
//! the dashboard exactly as a browser would, with no extra dependency).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// A response: status, headers and body.
#[derive(Debug, Clone)]
pub struct Response {
    /// HTTP status.
    pub status: u16,
    /// `Content-Type`, if any.
    pub content_type: Option<String>,
    /// Every header, names in lowercase, in order.
    pub headers: Vec<(String, String)>,
    /// Body bytes.
    pub body: Vec<u8>,
}

impl Response {
    /// The body as JSON (`Null` if it is not).
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or(serde_json::Value::Null)
    }

    /// The first header called `name` (any case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// Sends one request (`Connection: close`) and reads the whole response.
pub fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: &[u8],
) -> std::io::Result<Response> {
    request_with(addr, method, path, content_type, body, &[])
}

/// [`request`] with extra headers (`Authorization`, `Cookie`, ...); a `Host` among them
/// replaces the default (`addr`).
pub fn request_with(
    addr: SocketAddr,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: &[u8],
    headers: &[(&str, &str)],
) -> std::io::Result<Response> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    s.set_read_timeout(Some(Duration::from_secs(30)))?;
    let host = headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case("host"))
        .map_or_else(|| addr.to_string(), |(_, v)| v.to_string());
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(ct) = content_type {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    for (k, v) in headers
        .iter()
        .filter(|(k, _)| !k.eq_ignore_ascii_case("host"))
    {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes())?;
    s.write_all(body)?;
    let mut r = BufReader::new(s);
    let (status, headers) = read_head(&mut r)?;
    let content_type = header(&headers, "content-type");
    let mut body = Vec::new();
    if header(&headers, "transfer-encoding").is_some_and(|v| v.eq_ignore_ascii_case("chunked")) {
        loop {
            let mut line = String::new();
            r.read_line(&mut line)?;
            let n = usize::from_str_radix(line.trim(), 16).map_err(|_| bad("chunk size"))?;
            if n == 0 {
                break;
            }
            let mut chunk = vec![0; n + 2];
            r.read_exact(&mut chunk)?;
            body.extend_from_slice(&chunk[..n]);
        }
    } else if let Some(n) = header(&headers, "content-length").and_then(|v| v.parse::<usize>().ok())
    {
        body.resize(n, 0);
        r.read_exact(&mut body)?;
    } else {
        r.read_to_end(&mut body)?;
    }
    Ok(Response {
        status,
        content_type,
        headers,
        body,
    })
}

/// `GET path`.
pub fn get(addr: SocketAddr, path: &str) -> std::io::Result<Response> {
    request(addr, "GET", path, None, &[])
}

/// `POST path` with a JSON body.
pub fn post_json(
    addr: SocketAddr,
    path: &str,
    body: &serde_json::Value,
) -> std::io::Result<Response> {
    request(
        addr,
        "POST",
        path,
        Some("application/json"),
        body.to_string().as_bytes(),
    )
}

fn bearer(token: &str) -> String {
    format!("Bearer {token}")
}

/// `GET path` with a session token.
pub fn get_auth(addr: SocketAddr, path: &str, token: &str) -> std::io::Result<Response> {
    request_with(
        addr,
        "GET",
        path,
        None,
        &[],
        &[("Authorization", &bearer(token))],
    )
}

/// `POST path` with a JSON body and a session token.
pub fn post_json_auth(
    addr: SocketAddr,
    path: &str,
    body: &serde_json::Value,
    token: &str,
) -> std::io::Result<Response> {
    request_with(
        addr,
        "POST",
        path,
        Some("application/json"),
        body.to_string().as_bytes(),
        &[("Authorization", &bearer(token))],
    )
}

/// Logs in (`POST /api/login`) and returns the session token; an error says why not (the
/// server's message: wrong password, too many attempts).
pub fn login(addr: SocketAddr, user: &str, password: &str) -> std::io::Result<String> {
    let r = post_json(
        addr,
        "/api/login",
        &serde_json::json!({"user": user, "password": password}),
    )?;
    let v = r.json();
    match v["token"].as_str() {
        Some(token) if r.status == 200 => Ok(token.to_string()),
        _ => Err(std::io::Error::new(
            std::io::ErrorKind::PermissionDenied,
            format!(
                "login as {user}: {} {}",
                r.status,
                v["error"].as_str().unwrap_or("no token in the answer")
            ),
        )),
    }
}

fn bad(what: &str) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::InvalidData,
        format!("bad HTTP response: {what}"),
    )
}

fn read_head(r: &mut impl BufRead) -> std::io::Result<(u16, Vec<(String, String)>)> {
    let mut line = String::new();
    r.read_line(&mut line)?;
    let status = line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| bad("status line"))?;
    let mut headers = Vec::new();
    loop {
        let mut l = String::new();
        if r.read_line(&mut l)? == 0 || l.trim().is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
        }
    }
    Ok((status, headers))
}

fn header(headers: &[(String, String)], name: &str) -> Option<String> {
    headers
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.clone())
}

/// Server-Sent Events from `path`: calls `on_event(kind, data)` until it returns `false` or
/// `timeout` passes. Returns the number of events seen.
pub fn sse(
    addr: SocketAddr,
    path: &str,
    timeout: Duration,
    on_event: impl FnMut(&str, &str) -> bool,
) -> std::io::Result<usize> {
    sse_with(addr, path, None, timeout, on_event)
}

/// [`sse`] with a session token (`/api/events` wants one).
pub fn sse_auth(
    addr: SocketAddr,
    path: &str,
    token: &str,
    timeout: Duration,
    on_event: impl FnMut(&str, &str) -> bool,
) -> std::io::Result<usize> {
    sse_with(addr, path, Some(token), timeout, on_event)
}

fn sse_with(
    addr: SocketAddr,
    path: &str,
    token: Option<&str>,
    timeout: Duration,
    mut on_event: impl FnMut(&str, &str) -> bool,
) -> std::io::Result<usize> {
    let deadline = std::time::Instant::now() + timeout;
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    let auth = token
        .map(|t| format!("Authorization: {}\r\n", bearer(t)))
        .unwrap_or_default();
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n{auth}\r\n")
            .as_bytes(),
    )?;
    s.set_read_timeout(Some(Duration::from_millis(200)))?;
    let mut r = BufReader::new(s);
    let (status, _) = read_head(&mut r)?;
    if status != 200 {
        return Err(bad(&format!("status {status}")));
    }
    let (mut kind, mut data, mut seen) = (String::new(), String::new(), 0usize);
    let mut line = String::new();
    while std::time::Instant::now() < deadline {
        match r.read_line(&mut line) {
            Ok(0) => break,
            Ok(_) => {
                let l = line.trim_end_matches(['\r', '\n']).to_string();
                line.clear();
                // Chunked framing: size lines are hex digits only; SSE fields always have a colon.
                if let Some(v) = l.strip_prefix("event:") {
                    kind = v.trim().to_string();
                } else if let Some(v) = l.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                } else if l.is_empty() && !data.is_empty() {
                    seen += 1;
                    if !on_event(&kind, &data) {
                        return Ok(seen);
                    }
                    kind.clear();
                    data.clear();
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(e) => return Err(e),
        }
    }
    Ok(seen)
}
