//! The live view's web server: the page at `/`, the fixes as server-sent events at `/events`.
//! The stage hands every event to the [`Hub`], which never blocks it: each browser has a bounded
//! queue of its own, and one that falls behind is disconnected (its browser reconnects and gets
//! the recent history again). Requests are parsed with `httparse`; only GET and HEAD of the two
//! paths are served, to as many browsers at once as configured.

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// Fixes replayed to a browser that connects (the newest; older ones are forgotten).
pub const HISTORY: usize = 1000;
/// Events queued for one browser before it counts as too slow and is disconnected.
const CLIENT_QUEUE: usize = 256;
/// The longest request head read (a browser's is well under 2 KB).
const MAX_HEAD: usize = 8192;
/// Socket timeouts: a browser that stops reading or never finishes its request is let go.
const IO_TIMEOUT: Duration = Duration::from_secs(5);
/// A comment line this often keeps idle connections (and proxies) open.
const KEEP_ALIVE: Duration = Duration::from_secs(10);

/// What one browser is sent: a fix's JSON body (without its `live` flag) or a whole SSE event.
#[derive(Clone)]
enum Event {
    Fix(Arc<str>),
    Raw(Arc<str>),
}

impl Event {
    fn sse(&self, live: bool) -> String {
        match self {
            Event::Fix(body) => format!("event: fix\ndata: {{\"live\":{live},{body}\n\n"),
            Event::Raw(s) => s.to_string(),
        }
    }
}

#[derive(Default)]
struct HubState {
    history: VecDeque<Arc<str>>,
    health: Option<Arc<str>>,
    clients: Vec<SyncSender<Event>>,
}

/// Where the stage's events go to every connected browser.
#[derive(Default)]
pub struct Hub {
    state: Mutex<HubState>,
    /// Browsers disconnected because their queue was full.
    pub slow_clients: AtomicU64,
    /// Events handed to browsers.
    pub sent: AtomicU64,
}

impl Hub {
    fn state(&self) -> std::sync::MutexGuard<'_, HubState> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn broadcast(st: &mut HubState, ev: Event, slow: &AtomicU64, sent: &AtomicU64) {
        st.clients.retain(|c| match c.try_send(ev.clone()) {
            Ok(()) => {
                sent.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Full(_)) => {
                slow.fetch_add(1, Ordering::Relaxed);
                false
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }

    /// A fix: `body` is its JSON object without the opening brace and the `live` flag
    /// (`"image":"a.jpg",...}`).
    pub fn fix(&self, body: String) {
        let body: Arc<str> = body.into();
        let mut st = self.state();
        if st.history.len() >= HISTORY {
            st.history.pop_front();
        }
        st.history.push_back(body.clone());
        Self::broadcast(&mut st, Event::Fix(body), &self.slow_clients, &self.sent);
    }

    /// The health line (a JSON object), kept for browsers that connect later.
    pub fn health(&self, json: String) {
        let ev: Arc<str> = format!("event: health\ndata: {json}\n\n").into();
        let mut st = self.state();
        st.health = Some(ev.clone());
        Self::broadcast(&mut st, Event::Raw(ev), &self.slow_clients, &self.sent);
    }

    /// Browsers connected now.
    pub fn clients(&self) -> usize {
        self.state().clients.len()
    }

    /// A new browser: what it must be sent first (the history, the health), and its queue.
    fn subscribe(&self) -> (String, Receiver<Event>) {
        let (tx, rx) = sync_channel(CLIENT_QUEUE);
        let mut st = self.state();
        let mut first = String::from("retry: 1000\n\nevent: hello\ndata: {}\n\n");
        for body in &st.history {
            first.push_str(&Event::Fix(body.clone()).sse(false));
        }
        if let Some(h) = &st.health {
            first.push_str(h);
        }
        st.clients.push(tx);
        (first, rx)
    }
}

/// Serves `page` and `hub`'s events on `listener` from a thread of its own (and one per browser,
/// at most `max_clients`; more are answered 503).
pub fn serve(
    listener: TcpListener,
    hub: Arc<Hub>,
    page: String,
    max_clients: usize,
) -> std::io::Result<()> {
    let page: Arc<str> = page.into();
    let active = Arc::new(AtomicUsize::new(0));
    std::thread::Builder::new()
        .name("view-accept".into())
        .spawn(move || {
            for conn in listener.incoming() {
                let Ok(mut stream) = conn else { continue };
                let _ = stream.set_read_timeout(Some(IO_TIMEOUT));
                let _ = stream.set_write_timeout(Some(IO_TIMEOUT));
                if active.load(Ordering::Acquire) >= max_clients {
                    let _ = respond(
                        &mut stream,
                        "503 Service Unavailable",
                        "text/plain",
                        b"too many browsers connected to the live view\n",
                        false,
                    );
                    continue;
                }
                active.fetch_add(1, Ordering::AcqRel);
                let (hub, page, active) = (hub.clone(), page.clone(), active.clone());
                let spawned = std::thread::Builder::new()
                    .name("view-client".into())
                    .spawn(move || {
                        handle(stream, &hub, &page);
                        active.fetch_sub(1, Ordering::AcqRel);
                    });
                if spawned.is_err() {
                    tracing::warn!(stage = "view", "could not start a thread for a browser");
                }
            }
        })?;
    Ok(())
}

/// A request's method and path, or the status to answer it with.
fn read_request(stream: &mut TcpStream) -> Result<(String, String, Option<String>), &'static str> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk).map_err(|_| "408 Request Timeout")?;
        if n == 0 {
            return Err("400 Bad Request");
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 32];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(_)) => {
                let host = req
                    .headers
                    .iter()
                    .find(|h| h.name.eq_ignore_ascii_case("host"))
                    .and_then(|h| std::str::from_utf8(h.value).ok())
                    .map(str::to_string);
                return Ok((
                    req.method.unwrap_or("").to_string(),
                    req.path.unwrap_or("").to_string(),
                    host,
                ));
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD => continue,
            Ok(httparse::Status::Partial) => return Err("431 Request Header Fields Too Large"),
            Err(_) => return Err("400 Bad Request"),
        }
    }
}

/// Whether a Host header names this machine by address or as localhost: a page of another site
/// that a browser resolves to 127.0.0.1 (DNS rebinding) must not read where the vehicle is.
fn host_allowed(host: Option<&str>) -> bool {
    let Some(h) = host else { return false };
    let name = if let Some(rest) = h.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else {
        h.rsplit_once(':').map_or(h, |(n, _)| n)
    };
    name.eq_ignore_ascii_case("localhost") || name.parse::<std::net::IpAddr>().is_ok()
}

/// The page's own rules: inline script and style, the embedded map, its own event stream.
const CSP: &str = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'; connect-src 'self'";

fn respond(
    stream: &mut TcpStream,
    status: &str,
    kind: &str,
    body: &[u8],
    head_only: bool,
) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\n\
         X-Content-Type-Options: nosniff\r\nContent-Security-Policy: {CSP}\r\nConnection: close\r\n{}\r\n",
        body.len(),
        if status.starts_with("405") { "Allow: GET, HEAD\r\n" } else { "" }
    );
    stream.write_all(head.as_bytes())?;
    if !head_only {
        stream.write_all(body)?;
    }
    stream.flush()
}

fn handle(mut stream: TcpStream, hub: &Hub, page: &str) {
    let (method, path, host) = match read_request(&mut stream) {
        Ok(r) => r,
        Err(status) => {
            let _ = respond(
                &mut stream,
                status,
                "text/plain",
                format!("{status}\n").as_bytes(),
                false,
            );
            return;
        }
    };
    let head_only = method == "HEAD";
    if method != "GET" && !head_only {
        let _ = respond(
            &mut stream,
            "405 Method Not Allowed",
            "text/plain",
            b"the live view is read-only: GET only\n",
            false,
        );
        return;
    }
    if !host_allowed(host.as_deref()) {
        let _ = respond(
            &mut stream,
            "403 Forbidden",
            "text/plain",
            b"open the live view by address (http://127.0.0.1:PORT/) or as localhost\n",
            false,
        );
        return;
    }
    let path = path.split(['?', '#']).next().unwrap_or("");
    match path {
        "/" | "/index.html" => {
            let _ = respond(
                &mut stream,
                "200 OK",
                "text/html; charset=utf-8",
                page.as_bytes(),
                head_only,
            );
        }
        "/events" if !head_only => stream_events(stream, hub),
        "/events" => {
            let _ = respond(&mut stream, "200 OK", "text/event-stream", b"", true);
        }
        _ => {
            let _ = respond(
                &mut stream,
                "404 Not Found",
                "text/plain",
                b"not found: the live view serves / and /events\n",
                head_only,
            );
        }
    }
}

/// The event stream of one browser, until it goes away or falls behind.
fn stream_events(mut stream: TcpStream, hub: &Hub) {
    let head = "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n\
                X-Content-Type-Options: nosniff\r\nConnection: close\r\n\r\n";
    let (first, rx) = hub.subscribe();
    if stream.write_all(head.as_bytes()).is_err() || stream.write_all(first.as_bytes()).is_err() {
        return;
    }
    loop {
        let text = match rx.recv_timeout(KEEP_ALIVE) {
            Ok(ev) => ev.sse(true),
            Err(RecvTimeoutError::Timeout) => ": keep-alive\n\n".to_string(),
            Err(RecvTimeoutError::Disconnected) => return, // too slow, or the stage ends
        };
        if stream.write_all(text.as_bytes()).is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_by_address_or_localhost_only() {
        for ok in [
            "127.0.0.1:8080",
            "localhost:8080",
            "[::1]:8080",
            "LOCALHOST",
            "10.0.0.5:80",
        ] {
            assert!(host_allowed(Some(ok)), "{ok}");
        }
        for bad in [
            "evil.example:8080",
            "example.com",
            "",
            "127.0.0.1.evil.example:80",
        ] {
            assert!(!host_allowed(Some(bad)), "{bad}");
        }
        assert!(!host_allowed(None));
    }

    #[test]
    fn a_slow_browser_is_let_go_and_the_history_is_bounded() {
        let hub = Hub::default();
        let (first, rx) = hub.subscribe();
        assert!(first.contains("event: hello"));
        for i in 0..CLIENT_QUEUE + HISTORY {
            hub.fix(format!("\"n\":{i}}}"));
        }
        // The browser read nothing: it was dropped once its queue was full, the stage never waited.
        assert_eq!(hub.clients(), 0);
        assert_eq!(hub.slow_clients.load(Ordering::Relaxed), 1);
        assert_eq!(rx.try_iter().count(), CLIENT_QUEUE);
        let (first, _rx) = hub.subscribe();
        assert_eq!(first.matches("event: fix").count(), HISTORY);
        assert!(
            first.contains("{\"live\":false,\"n\":1255}"),
            "the newest kept"
        );
        assert!(!first.contains("\"n\":255}"), "the oldest forgotten");
    }
}
