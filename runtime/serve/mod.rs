//! An openpi-protocol policy server (`flashvla serve`): openpi's `openpi-client` and its LIBERO /
//! ALOHA / DROID examples drive a flashvla policy unchanged.
//!
//! The protocol (`robotics-ecosystem.md` §2.4): a plain websocket; `GET /healthz` answers 200
//! before any upgrade; after the upgrade the server sends one binary msgpack frame of metadata,
//! then strict lock-step — one binary observation frame in, one binary result frame out. A failed
//! request gets a text frame with the error and a close with code 1011. Arrays follow openpi's
//! msgpack-numpy convention ([`msgpack`]). Anything else gets an answer, never a bare close: a
//! status line for other HTTP requests (405 for another method, 404 for an unknown path, 426 for
//! `/` without the upgrade, 431 for an oversized head), the client's close frame echoed, close
//! 1002 for a websocket protocol violation (1007 for text that is not UTF-8).
//!
//! Every connection is a session with its own streaming state (a worker [`Session`](crate::control::worker::Session)); the GPU is
//! shared through the one [`PolicyWorker`]. A connection's task waits for its inference while still
//! reading the socket, so pings are answered and a client that leaves mid-request is noticed.
//! Episodes inside one connection: an observation with `reset: true` starts a new episode before
//! it is used, and the control frame `{"__ctrl__": "episode_start"}` does so on its own (answered
//! with `{"__ctrl__": "ack", "episode_start": true}`).
//!
//! Hostile clients ([`guard`]): handshake, idle, read and write timeouts; caps on pending sockets
//! (the oldest is pushed out) and on sessions (an idle one is evicted when full); a budget on
//! partly received bytes over all connections; a msgpack element budget checked before any value
//! is built; decoding on blocking threads, not the reactor's; browser `Origin`s refused unless
//! allowed; an optional shared-secret token; client-controlled text escaped and cut in errors and
//! logs. Every limit is a field of [`ServeOptions`] and a `flashvla serve` flag.

pub mod client;
mod connection;
#[doc(hidden)]
pub mod guard;
pub mod keys;
pub mod msgpack;

use crate::control::worker::PolicyWorker;
use crate::error::{Error, Result};
use futures_util::{SinkExt, StreamExt};
use guard::{sanitize, Meter, Metered};
use keys::{parse_request, KeyChoice, WireRequest};
use rmpv::Value;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::{self, http, Message};
use tokio_tungstenite::WebSocketStream;

/// Longest error text sent in a frame or written to the log, in characters.
pub const MAX_ERROR_CHARS: usize = 1024;

/// Server settings. The defaults are `flashvla serve`'s (README, "Server limits").
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Which observation keys feed which input.
    pub keys: KeyChoice,
    /// Largest observation frame accepted; a larger one fails its request.
    pub max_message_bytes: usize,
    /// Most msgpack values (every map key, value, array item) one frame may hold. Counted before
    /// anything is built: decoding costs about 40 bytes a value on top of the frame.
    pub max_elements: usize,
    /// Partly received frame bytes held over all connections at once.
    pub max_buffered_bytes: usize,
    /// Websocket sessions at once (each holds decoder state on the worker).
    pub max_connections: usize,
    /// Sockets not yet upgraded at once; at the cap the oldest is closed for a new one.
    pub max_pending: usize,
    /// From accept to a finished websocket upgrade (or health check).
    pub handshake_timeout: Duration,
    /// No byte from the client (pings included) for this long closes the connection.
    pub idle_timeout: Duration,
    /// A data frame whose first byte has arrived must be complete within this.
    pub read_timeout: Duration,
    /// A reply (or error, or close) must be written within this.
    pub write_timeout: Duration,
    /// When every session is taken, a newcomer evicts the session idle longest if it has made
    /// no request for this long.
    pub evict_idle_after: Duration,
    /// `Origin` values accepted on the upgrade (`*`: any). Browsers always send one and other
    /// clients do not, so the default (none) refuses every web page.
    pub allowed_origins: Vec<String>,
    /// A shared secret every upgrade must carry as `Authorization: Api-Key <token>` (what
    /// openpi-client's `api_key` sends) or `Bearer <token>`. `None`: no check (openpi's default).
    pub token: Option<String>,
    /// Noise seed of every connection's stream (the same inputs give the same actions).
    pub seed: u64,
    /// Print one line per connection and per failed request on stderr.
    pub log: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            keys: KeyChoice::Auto,
            max_message_bytes: 64 << 20,
            max_elements: 1 << 18,
            max_buffered_bytes: 256 << 20,
            max_connections: 16,
            max_pending: 64,
            handshake_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(300),
            read_timeout: Duration::from_secs(30),
            write_timeout: Duration::from_secs(30),
            evict_idle_after: Duration::from_secs(30),
            allowed_origins: Vec::new(),
            token: None,
            seed: 0,
            log: true,
        }
    }
}

impl ServeOptions {
    /// Rejects settings the server cannot run with.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if self.max_message_bytes == 0 || self.max_elements == 0 || self.max_buffered_bytes == 0 {
            return bad(
                "max_message_bytes, max_elements and max_buffered_bytes must be positive".into(),
            );
        }
        if self.max_buffered_bytes < self.max_message_bytes {
            return bad(format!(
                "max_buffered_bytes ({}) must hold at least one whole frame of max_message_bytes ({})",
                self.max_buffered_bytes, self.max_message_bytes
            ));
        }
        if self.max_connections == 0 || self.max_pending == 0 {
            return bad("max_connections and max_pending must be at least 1".into());
        }
        for (name, d) in [
            ("handshake_timeout", self.handshake_timeout),
            ("idle_timeout", self.idle_timeout),
            ("read_timeout", self.read_timeout),
            ("write_timeout", self.write_timeout),
        ] {
            if d.is_zero() {
                return bad(format!("{name} must be positive"));
            }
        }
        if let Some(t) = &self.token {
            if t.trim().is_empty() || t.trim() != t {
                return bad("the token must be non-empty, without surrounding spaces".into());
            }
        }
        Ok(())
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
    /// Upgrades refused: Origin, token, or no session free.
    pub refused: AtomicU64,
    /// Pending sockets closed to make room for newer ones.
    pub pushed_out: AtomicU64,
    /// Sessions evicted for a newcomer.
    pub evicted: AtomicU64,
    /// Connections closed by a handshake, idle, read or write timeout.
    pub timeouts: AtomicU64,
    /// Episode starts inside a connection (`reset: true`, `__ctrl__: episode_start`).
    pub episode_resets: AtomicU64,
    /// Sockets open now (pending + upgraded).
    pub open_sockets: AtomicU64,
}

struct Shared {
    worker: Arc<PolicyWorker>,
    opts: ServeOptions,
    metadata: Vec<u8>,
    stats: Arc<ServerStats>,
    pending: guard::PendingSockets,
    sessions: guard::Sessions,
    session_slots: Arc<Semaphore>,
    buffered: Arc<AtomicUsize>,
}

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
}

/// The metadata frame sent on connect: what the policy is and how to talk to it.
pub fn metadata(worker: &PolicyWorker, opts: &ServeOptions) -> Value {
    let i = worker.info();
    let mut m = vec![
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
        // How a client starts a new episode without reconnecting.
        (
            "episode_reset",
            Value::Array(vec![
                Value::from(RESET_KEY),
                Value::from(format!("{CTRL_KEY}:{EPISODE_START}")),
            ]),
        ),
    ];
    // RTC (serve --rtc): its settings and the request keys that carry the leftover.
    if let Some(r) = &i.rtc {
        use keys::{RTC_DELAY_KEY, RTC_HORIZON_KEY, RTC_LEFTOVER_KEY};
        m.push((
            "rtc",
            msgpack::map(vec![
                (
                    "prefix_attention_schedule",
                    Value::from(r.prefix_attention_schedule.name()),
                ),
                (
                    "max_guidance_weight",
                    Value::from(r.max_guidance_weight as f64),
                ),
                ("execution_horizon", Value::from(r.execution_horizon as u64)),
                (
                    "request_keys",
                    Value::Array(
                        [RTC_LEFTOVER_KEY, RTC_DELAY_KEY, RTC_HORIZON_KEY]
                            .map(Value::from)
                            .to_vec(),
                    ),
                ),
            ]),
        ));
    }
    if let Some(b) = &i.action_bounds {
        let list = |v: &[f32]| Value::Array(v.iter().map(|&x| Value::from(x as f64)).collect());
        m.push((
            "action_bounds",
            msgpack::map(vec![("low", list(&b.low)), ("high", list(&b.high))]),
        ));
    }
    msgpack::map(m)
}

/// The observation key that starts a new episode before the observation is used.
pub const RESET_KEY: &str = "reset";
/// The key of a control frame (a map holding only it).
pub const CTRL_KEY: &str = "__ctrl__";
/// The control frame's value that starts a new episode.
pub const EPISODE_START: &str = "episode_start";
/// The control frame's value that ends one.
pub const EPISODE_END: &str = "episode_end";

impl Server {
    /// Binds `addr` (`host:port`; port 0 picks a free one).
    pub async fn bind(addr: &str, worker: Arc<PolicyWorker>, opts: ServeOptions) -> Result<Server> {
        opts.validate()?;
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
                session_slots: Arc::new(Semaphore::new(opts.max_connections)),
                opts,
                metadata,
                stats: Arc::default(),
                pending: Default::default(),
                sessions: Default::default(),
                buffered: Arc::default(),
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
                    // Admitted at once, pushing out the oldest pending socket at the cap: the
                    // accept loop itself never waits on a slot.
                    let (id, cancel, pushed_out) = shared.pending.admit(shared.opts.max_pending);
                    if pushed_out {
                        shared.stats.pushed_out.fetch_add(1, Ordering::Relaxed);
                    }
                    tokio::spawn(async move {
                        shared.stats.open_sockets.fetch_add(1, Ordering::Relaxed);
                        connection::connection(stream, peer, id, cancel, &shared).await;
                        shared.pending.leave(id);
                        shared.stats.open_sockets.fetch_sub(1, Ordering::Relaxed);
                    });
                }
                Err(e) => {
                    // Out of file descriptors: close the oldest socket still in its handshake,
                    // so sockets that never finish one cannot starve `accept` (and healthz)
                    // under a low fd limit; retry soon. Other errors: back off.
                    let out_of_fds = matches!(e.raw_os_error(), Some(23 | 24)); // ENFILE, EMFILE
                    if out_of_fds && self.shared.pending.push_out_oldest() {
                        self.shared.stats.pushed_out.fetch_add(1, Ordering::Relaxed);
                        tokio::time::sleep(Duration::from_millis(2)).await;
                        continue;
                    }
                    if self.shared.opts.log {
                        tracing::warn!("accept failed: {e}");
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }
}
