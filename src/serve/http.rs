//! [`Site`] on HTTP/1.1 (`tiny_http`), a few worker threads answering from
//! the one site. Loopback unless the caller says otherwise.

use std::net::SocketAddr;
use std::sync::Arc;

use super::Site;

/// Why the server stopped or could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {reason}")]
    Listen { addr: SocketAddr, reason: String },
    #[error("{addr} is not a loopback address: serving to the network needs --public")]
    NotLoopback { addr: SocketAddr },
}

/// Worker threads answering requests.
const WORKERS: usize = 4;

/// Serves `site` on `addr` until the process ends; `on_listening` is told
/// the bound address (port 0 picks one). Anything but a loopback address
/// needs `public`.
pub fn serve(
    site: Arc<Site>,
    addr: SocketAddr,
    public: bool,
    on_listening: impl FnOnce(SocketAddr),
) -> Result<(), ServeError> {
    if !addr.ip().is_loopback() && !public {
        return Err(ServeError::NotLoopback { addr });
    }
    let server = tiny_http::Server::http(addr).map_err(|e| ServeError::Listen {
        addr,
        reason: e.to_string(),
    })?;
    let bound = server.server_addr().to_ip().unwrap_or(addr);
    on_listening(bound);
    let server = Arc::new(server);
    let workers: Vec<_> = (0..WORKERS)
        .filter_map(|i| {
            let server = server.clone();
            let site = site.clone();
            std::thread::Builder::new()
                .name(format!("kubm-serve-{i}"))
                .spawn(move || {
                    while let Ok(req) = server.recv() {
                        answer(&site, req);
                    }
                })
                .ok()
        })
        .collect();
    if workers.is_empty() {
        return Err(ServeError::Listen {
            addr: bound,
            reason: "cannot start a worker thread".into(),
        });
    }
    for w in workers {
        let _ = w.join();
    }
    Ok(())
}

fn answer(site: &Site, req: tiny_http::Request) {
    let gzip = req.headers().iter().any(|h| {
        h.field.equiv("Accept-Encoding")
            && h.value
                .as_str()
                .split(',')
                .any(|t| t.split(';').next().is_some_and(|t| t.trim() == "gzip"))
    });
    let method = req.method().as_str().to_string();
    let reply = site.respond(&method, req.url(), gzip);
    let header = |k: &str, v: &str| tiny_http::Header::from_bytes(k.as_bytes(), v.as_bytes()).ok();
    let mut headers: Vec<tiny_http::Header> = [
        header("Content-Type", reply.content_type),
        header("Cache-Control", "no-cache"),
        header("X-Content-Type-Options", "nosniff"),
    ]
    .into_iter()
    .flatten()
    .collect();
    if reply.gzip {
        headers.extend(header("Content-Encoding", "gzip"));
    }
    let len = reply.body.len();
    let body: Box<dyn std::io::Read + Send> = if method == "HEAD" {
        Box::new(std::io::empty())
    } else {
        Box::new(std::io::Cursor::new(ArcBytes(reply.body)))
    };
    let response = tiny_http::Response::new(
        tiny_http::StatusCode(reply.status),
        headers,
        body,
        Some(len),
        None,
    )
    // Every length is known: Content-Length, never chunked.
    .with_chunked_threshold(usize::MAX);
    // A client that went away is not the server's problem.
    let _ = req.respond(response);
}

/// Shared bytes as a reader's buffer.
struct ArcBytes(Arc<Vec<u8>>);

impl AsRef<[u8]> for ArcBytes {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}
