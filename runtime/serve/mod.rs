//! An openpi-protocol policy server (`flashvla serve`): openpi's `openpi-client` and its LIBERO /
//! ALOHA / DROID examples drive a flashvla policy unchanged.
//!
//! The protocol (`robotics-ecosystem.md` §2.4): a plain websocket; `GET /healthz` answers 200
//! before any upgrade; after the upgrade the server sends one binary msgpack frame of metadata,
//! then strict lock-step — one binary observation frame in, one binary result frame out. A failed
//! request gets a text frame with the error and a close with code 1011. Arrays follow openpi's
//! msgpack-numpy convention ([`msgpack`]).
//!
//! Every connection is an episode with its own streaming state (a worker [`Session`]); the GPU is
//! shared through the one [`PolicyWorker`]. A connection's task waits for its inference while still
//! reading the socket, so pings are answered and a client that leaves mid-request is noticed.

pub mod client;
pub mod keys;
pub mod msgpack;

use crate::control::worker::{InferReply, PolicyWorker, Session};
use crate::error::{Error, Result};
use futures_util::{SinkExt, StreamExt};
use keys::{parse_request, KeyChoice};
use rmpv::Value;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::WebSocketStream;

/// Server settings.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Which observation keys feed which input.
    pub keys: KeyChoice,
    /// Largest observation frame accepted; a larger one fails its request.
    pub max_message_bytes: usize,
    /// Noise seed of every connection's stream (the same inputs give the same actions).
    pub seed: u64,
    /// Log one line per connection and per failed request (`tracing`, target `flashvla::serve`).
    pub log: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            keys: KeyChoice::Auto,
            max_message_bytes: 64 << 20,
            seed: 0,
            log: true,
        }
    }
}

/// What the server has done since it started (for tests and logs).
#[derive(Default, Debug)]
pub struct ServerStats {
    /// Websocket connections accepted.
    pub connections: AtomicU64,
    /// Observation frames received.
    pub requests: AtomicU64,
    /// Requests answered with an error.
    pub failed_requests: AtomicU64,
    /// `GET /healthz` answered.
    pub health_checks: AtomicU64,
}

struct Shared {
    worker: Arc<PolicyWorker>,
    opts: ServeOptions,
    metadata: Vec<u8>,
    stats: Arc<ServerStats>,
}

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
}

/// The metadata frame sent on connect: what the policy is and how to talk to it.
pub fn metadata(worker: &PolicyWorker, opts: &ServeOptions) -> Value {
    let i = worker.info();
    msgpack::map(vec![
        ("server", Value::from("flashvla")),
        ("version", Value::from(env!("CARGO_PKG_VERSION"))),
        ("family", Value::from(i.family.as_str())),
        ("mode", Value::from(i.mode.name())),
        ("action_horizon", Value::from(i.chunk_rows as u64)),
        ("action_dim", Value::from(i.action_dim as u64)),
        ("state_dim", Value::from(i.state_dim as u64)),
        ("cold_start_requests", Value::from(i.cold_inferences as u64)),
        ("keys", Value::from(opts.keys.name())),
        // Without a vision tower images are checked, then not used.
        ("uses_images", Value::from(!i.cameras.is_empty())),
        (
            "cameras",
            Value::Array(i.cameras.iter().map(|c| Value::from(c.as_str())).collect()),
        ),
        ("backend", Value::from(i.backend.name())),
        ("adapter", Value::from(i.adapter.as_str())),
    ])
}

impl Server {
    /// Binds `addr` (`host:port`; port 0 picks a free one).
    pub async fn bind(addr: &str, worker: Arc<PolicyWorker>, opts: ServeOptions) -> Result<Server> {
        let listener = TcpListener::bind(addr).await.map_err(|e| {
            Error::Io(std::io::Error::new(
                e.kind(),
                format!("cannot listen on {addr}: {e}"),
            ))
        })?;
        let metadata = msgpack::encode(&metadata(&worker, &opts));
        Ok(Server {
            listener,
            shared: Arc::new(Shared {
                worker,
                opts,
                metadata,
                stats: Arc::default(),
            }),
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<SocketAddr> {
        Ok(self.listener.local_addr()?)
    }

    /// The server's counters.
    pub fn stats(&self) -> Arc<ServerStats> {
        Arc::clone(&self.shared.stats)
    }

    /// Serves until the process ends (or `accept` fails for good).
    pub async fn run(self) -> Result<()> {
        loop {
            match self.listener.accept().await {
                Ok((stream, peer)) => {
                    let shared = Arc::clone(&self.shared);
                    tokio::spawn(async move { connection(stream, peer, shared).await });
                }
                Err(e) => {
                    // Out of file descriptors and the like: back off, keep serving the rest.
                    if self.shared.opts.log {
                        tracing::warn!("accept failed: {e}");
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }
}

const HEALTH_RESPONSE: &[u8] =
    b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n";

/// Whether the connection opens with a plain `GET /healthz` (no websocket upgrade); reads only
/// with `peek`, so a websocket handshake is left in the socket for tungstenite.
async fn is_health_check(stream: &TcpStream) -> bool {
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let n = match tokio::time::timeout_at(deadline.into(), stream.peek(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => n,
            _ => return false,
        };
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf[..n]) {
            Ok(httparse::Status::Complete(_)) => {
                let path = req.path.unwrap_or("").split('?').next().unwrap_or("");
                let upgrade = req
                    .headers
                    .iter()
                    .any(|h| h.name.eq_ignore_ascii_case("upgrade"));
                return req.method == Some("GET") && path == "/healthz" && !upgrade;
            }
            // Not all of the head has arrived yet: peek again shortly.
            Ok(httparse::Status::Partial) if n < buf.len() && Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(2)).await
            }
            _ => return false,
        }
    }
}

async fn connection(mut stream: TcpStream, peer: SocketAddr, shared: Arc<Shared>) {
    let _ = stream.set_nodelay(true);
    if is_health_check(&stream).await {
        shared.stats.health_checks.fetch_add(1, Ordering::Relaxed);
        // Consume the request head so closing does not reset the connection under the reply.
        let mut sink = [0u8; 4096];
        let _ = stream.try_read(&mut sink);
        let _ = stream.write_all(HEALTH_RESPONSE).await;
        let _ = stream.shutdown().await;
        return;
    }
    let limit = shared.opts.max_message_bytes;
    let mut config = WebSocketConfig::default();
    config.max_message_size = Some(limit);
    config.max_frame_size = Some(limit);
    let ws = match tokio_tungstenite::accept_async_with_config(stream, Some(config)).await {
        Ok(ws) => ws,
        Err(e) => {
            if shared.opts.log {
                tracing::warn!("{peer}: websocket handshake failed: {e}");
            }
            return;
        }
    };
    shared.stats.connections.fetch_add(1, Ordering::Relaxed);
    if shared.opts.log {
        tracing::info!("{peer} connected");
    }
    let session = shared.worker.session(shared.opts.seed);
    let served = episode(ws, &session, &shared).await;
    if shared.opts.log {
        tracing::info!("{peer} closed after {served} requests");
    }
}

/// Why a connection's loop ended.
enum End {
    /// The client closed or vanished.
    Gone,
    /// A request failed: tell the client, then close with 1011.
    Failed(String),
}

/// One connection's lock-step request loop; returns the requests served.
async fn episode(mut ws: WebSocketStream<TcpStream>, session: &Session, shared: &Shared) -> u64 {
    let mut served = 0;
    if ws
        .send(Message::Binary(shared.metadata.clone().into()))
        .await
        .is_err()
    {
        return 0;
    }
    let mut prev_total: Option<Duration> = None;
    let end = loop {
        let frame = match ws.next().await {
            None | Some(Ok(Message::Close(_))) => break End::Gone,
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
            Some(Ok(Message::Text(_))) => {
                break End::Failed(
                    "text frames are not part of the protocol: send the observation as a binary msgpack frame".into(),
                )
            }
            Some(Err(tungstenite::Error::Capacity(e))) => {
                break End::Failed(format!(
                    "the observation frame is too large ({e}); this server accepts up to {} bytes (--max-message-mb)",
                    shared.opts.max_message_bytes
                ))
            }
            Some(Err(_)) => break End::Gone,
        };
        let started = Instant::now();
        shared.stats.requests.fetch_add(1, Ordering::Relaxed);
        let info = shared.worker.info();
        let wire = match msgpack::decode(&frame)
            .and_then(|v| parse_request(&v, &shared.opts.keys, info))
        {
            Ok(w) => w,
            Err(e) => break End::Failed(e.to_string()),
        };
        drop(frame);
        let pending = session.infer(wire.request);
        // Wait for the worker while still reading: pings get their pongs (tungstenite queues them
        // and writes them on the next read), and a vanished client ends the wait.
        let recv = pending.recv();
        tokio::pin!(recv);
        let reply = loop {
            tokio::select! {
                r = &mut recv => break r.map_err(|e| End::Failed(e.to_string())),
                m = ws.next() => match m {
                    Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
                    Some(Ok(Message::Binary(_) | Message::Text(_))) => break Err(End::Failed(
                        "a second frame arrived before the reply: the protocol is lock-step, one request at a time".into(),
                    )),
                    // Gone mid-request: the session (and its queued work) goes with the connection.
                    None | Some(Ok(Message::Close(_))) | Some(Err(_)) => break Err(End::Gone),
                },
            }
        };
        let reply = match reply {
            Ok(r) => r,
            Err(end) => break end,
        };
        let server_ms = started.elapsed().as_secs_f64() * 1e3;
        let result = result_map(&reply, server_ms, prev_total, &wire.keys);
        if ws
            .send(Message::Binary(msgpack::encode(&result).into()))
            .await
            .is_err()
        {
            break End::Gone;
        }
        served += 1;
        prev_total = Some(started.elapsed());
    };
    if let End::Failed(msg) = end {
        shared.stats.failed_requests.fetch_add(1, Ordering::Relaxed);
        if shared.opts.log {
            tracing::warn!("request failed: {msg}");
        }
        let _ = ws.send(Message::Text(msg.into())).await;
        let _ = ws
            .send(Message::Close(Some(CloseFrame {
                code: CloseCode::Error,
                reason: "Internal server error. The error is in the previous frame.".into(),
            })))
            .await;
        // Lingering close: stop writing, then read and discard what the client still sends (the
        // rest of an oversized frame, its close reply) until it hangs up or 2 s pass. Dropping a
        // socket with unread input would reset the connection under the client's feet, and the
        // client might never see the error frame.
        let tcp = ws.get_mut();
        let _ = tcp.shutdown().await;
        let mut sink = vec![0u8; 64 << 10];
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            while let Ok(n) = tcp.read(&mut sink).await {
                if n == 0 {
                    break;
                }
            }
        })
        .await;
    }
    served
}

/// The result frame: `actions` (rows, action_dim) f32, openpi's timing maps, and flashvla's
/// cold-start flag.
fn result_map(
    reply: &InferReply,
    server_ms: f64,
    prev_total: Option<Duration>,
    keys: &str,
) -> Value {
    let infer_ms = reply.infer.as_secs_f64() * 1e3;
    let mut server_timing = vec![("infer_ms", Value::from(server_ms))];
    if let Some(p) = prev_total {
        server_timing.push(("prev_total_ms", Value::from(p.as_secs_f64() * 1e3)));
    }
    msgpack::map(vec![
        (
            "actions",
            msgpack::ndarray_f32(&[reply.rows, reply.action_dim], &reply.actions),
        ),
        (
            "policy_timing",
            msgpack::map(vec![("infer_ms", Value::from(infer_ms))]),
        ),
        ("server_timing", msgpack::map(server_timing)),
        // Cold start: `actions` is the hold chunk, not a policy chunk.
        ("hold", Value::from(reply.hold)),
        ("inference_index", Value::from(reply.index)),
        ("keys", Value::from(keys)),
    ])
}
