//! What keeps `serve` alive under hostile clients: a byte meter under every websocket (partial
//! frames are bounded in time and, across connections, in bytes), the registries that cap
//! pending sockets and sessions and evict the stale ones, the handshake policy (Origin, token),
//! and the escaping of client-controlled text before it reaches a log line or an error frame.

use std::collections::HashMap;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::sync::Notify;

/// Bytes received on one connection since its last complete data message, and since when.
#[derive(Default)]
struct MeterState {
    pending: usize,
    started: Option<Instant>,
}

/// Shared between a connection's stream (which counts) and its loop (which settles).
pub struct Meter {
    state: Mutex<MeterState>,
    /// Partly received bytes over all connections, and their cap.
    global: Arc<AtomicUsize>,
    cap: usize,
    /// Any byte at all, for the idle timeout.
    last_byte: Mutex<Instant>,
}

impl Meter {
    pub fn new(global: Arc<AtomicUsize>, cap: usize) -> Arc<Meter> {
        Arc::new(Meter {
            state: Mutex::default(),
            global,
            cap,
            last_byte: Mutex::new(Instant::now()),
        })
    }

    fn received(&self, n: usize) -> io::Result<()> {
        *self.last_byte.lock().unwrap() = Instant::now();
        let mut st = self.state.lock().unwrap();
        if st.pending == 0 {
            st.started = Some(Instant::now());
        }
        st.pending += n;
        let total = self.global.fetch_add(n, Ordering::Relaxed) + n;
        if total > self.cap {
            return Err(io::Error::other(format!(
                "the server holds {total} bytes of partly received frames, over its {}-byte budget (--max-buffered-mb)",
                self.cap
            )));
        }
        Ok(())
    }

    /// A data message (or close) is complete: nothing is pending any more.
    pub fn settle(&self) {
        let mut st = self.state.lock().unwrap();
        self.global.fetch_sub(st.pending, Ordering::Relaxed);
        *st = MeterState::default();
    }

    /// A ping or pong of `payload` bytes arrived. Client frames are masked, so it took 6 bytes
    /// of header plus its payload on the wire (control payloads are ≤ 125 bytes). Only if that
    /// is all that is pending does the read clock stop: a ping must not reset the timeout of a
    /// data frame that is trickling in around it, nor start one for an idle client that pings.
    pub fn control(&self, payload: usize) {
        let wire = 6 + payload;
        let mut st = self.state.lock().unwrap();
        if st.pending <= wire {
            self.global.fetch_sub(st.pending, Ordering::Relaxed);
            *st = MeterState::default();
        } else {
            st.pending -= wire;
            self.global.fetch_sub(wire, Ordering::Relaxed);
        }
    }

    /// When the data now pending started to arrive.
    pub fn started(&self) -> Option<Instant> {
        self.state.lock().unwrap().started
    }

    pub fn last_byte(&self) -> Instant {
        *self.last_byte.lock().unwrap()
    }
}

impl Drop for Meter {
    fn drop(&mut self) {
        let st = self.state.get_mut().unwrap();
        self.global.fetch_sub(st.pending, Ordering::Relaxed);
    }
}

/// A socket that reports every byte it reads to its [`Meter`].
pub struct Metered<S> {
    inner: S,
    meter: Arc<Meter>,
}

impl<S> Metered<S> {
    pub fn new(inner: S, meter: Arc<Meter>) -> Metered<S> {
        Metered { inner, meter }
    }
    pub fn get_mut(&mut self) -> &mut S {
        &mut self.inner
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for Metered<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = r {
            let n = buf.filled().len() - before;
            if n > 0 {
                self.meter.received(n)?;
            }
        }
        r
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Metered<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// Sockets not yet upgraded (handshaking, health checks), oldest first. At the cap, a new socket
/// pushes out the oldest, so sockets that never finish their handshake cannot lock out health
/// checks or real clients (they also time out on their own).
#[derive(Default)]
pub struct PendingSockets {
    queue: Mutex<Vec<(u64, Arc<Notify>)>>,
    next: AtomicU64,
}

impl PendingSockets {
    /// Registers a new socket; returns its id, its cancel signal, and whether an older socket
    /// was pushed out.
    pub fn admit(&self, cap: usize) -> (u64, Arc<Notify>, bool) {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        let cancel = Arc::new(Notify::new());
        let mut q = self.queue.lock().unwrap();
        let mut pushed_out = false;
        while q.len() >= cap.max(1) {
            let (_, old) = q.remove(0);
            old.notify_one();
            pushed_out = true;
        }
        q.push((id, Arc::clone(&cancel)));
        (id, cancel, pushed_out)
    }

    pub fn leave(&self, id: u64) {
        self.queue.lock().unwrap().retain(|(i, _)| *i != id);
    }

    /// Closes the oldest pending socket (when `accept` is out of file descriptors); returns
    /// whether there was one.
    pub fn push_out_oldest(&self) -> bool {
        let mut q = self.queue.lock().unwrap();
        if q.is_empty() {
            return false;
        }
        let (_, old) = q.remove(0);
        old.notify_one();
        true
    }

    pub fn len(&self) -> usize {
        self.queue.lock().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

struct Live {
    /// The end of its last request (or its upgrade).
    last_request: Instant,
    /// A request is being decoded or inferred: never evicted then.
    busy: bool,
    evict: Arc<Notify>,
}

/// Upgraded connections (each one a worker session), for idle-session eviction.
#[derive(Default)]
pub struct Sessions {
    live: Mutex<HashMap<u64, Live>>,
    next: AtomicU64,
}

impl Sessions {
    pub fn join(&self) -> (u64, Arc<Notify>) {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        let evict = Arc::new(Notify::new());
        self.live.lock().unwrap().insert(
            id,
            Live {
                last_request: Instant::now(),
                busy: false,
                evict: Arc::clone(&evict),
            },
        );
        (id, evict)
    }

    pub fn leave(&self, id: u64) {
        self.live.lock().unwrap().remove(&id);
    }

    pub fn busy(&self, id: u64, busy: bool) {
        if let Some(l) = self.live.lock().unwrap().get_mut(&id) {
            l.busy = busy;
            if !busy {
                l.last_request = Instant::now();
            }
        }
    }

    /// Asks the connection idle longest to leave, if it has been idle at least `min_idle`;
    /// returns how long it was idle.
    pub fn evict_one(&self, min_idle: std::time::Duration) -> Option<std::time::Duration> {
        let mut live = self.live.lock().unwrap();
        let (&id, l) = live
            .iter()
            .filter(|(_, l)| !l.busy && l.last_request.elapsed() >= min_idle)
            .min_by_key(|(_, l)| l.last_request)?;
        let idle = l.last_request.elapsed();
        l.evict.notify_one();
        live.remove(&id);
        Some(idle)
    }
}

/// Escapes control characters (a `\n` in a key must not forge a log line) and cuts `s` to about
/// `max` characters, saying how much was cut.
pub fn sanitize(s: &str, max: usize) -> String {
    let mut out = String::new();
    for (chars, (i, c)) in s.char_indices().enumerate() {
        if chars >= max {
            out.push_str(&format!("… ({} more bytes)", s.len() - i));
            return out;
        }
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

/// Equal strings, in time that does not depend on where they differ.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token a request carries: `Authorization: Api-Key T` (openpi-client's `api_key`) or
/// `Authorization: Bearer T`.
pub fn bearer(authorization: &str) -> Option<&str> {
    let (scheme, rest) = authorization.trim().split_once(' ')?;
    (scheme.eq_ignore_ascii_case("api-key") || scheme.eq_ignore_ascii_case("bearer"))
        .then(|| rest.trim())
}
