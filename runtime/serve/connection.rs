//! One connection: the health check, the status line for any other HTTP request, the websocket
//! handshake and its refusals, the session slot, the lock-step request loop and the close (the
//! client's close echoed, 1002 for a protocol violation).

use super::*;
use crate::control::worker::{InferReply, Pending, Session};

const HEALTH_RESPONSE: &[u8] =
    b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n";

/// The most bytes a request head may take; a longer one is answered 431.
const MAX_HEAD_BYTES: usize = 8192;

/// What the request head says, read with `peek` (a websocket handshake stays in the socket for
/// tungstenite).
struct Head {
    origin: Option<String>,
    authorization: Option<String>,
}

/// What to do with a request head.
enum Route {
    /// A websocket upgrade (or something tungstenite will refuse itself).
    Upgrade(Head),
    /// `GET /healthz`.
    Health,
    /// Not something this server serves: an HTTP answer with a status line, then close.
    Answer(Answer),
}

/// An HTTP answer to a request that is not an upgrade.
struct Answer {
    status: http::StatusCode,
    /// Extra header lines, each ending in CRLF.
    headers: &'static str,
    body: &'static str,
    /// HEAD gets the head only.
    head_only: bool,
}

impl Answer {
    fn new(status: http::StatusCode, body: &'static str) -> Answer {
        Answer {
            status,
            headers: "",
            body,
            head_only: false,
        }
    }

    fn bytes(&self) -> Vec<u8> {
        let mut r = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n{}\r\n",
            self.status.as_u16(),
            self.status.canonical_reason().unwrap_or(""),
            self.body.len(),
            self.headers
        );
        if !self.head_only {
            r.push_str(self.body);
        }
        r.into_bytes()
    }
}

/// Where a complete request head goes: `GET` with an `Upgrade` header to the websocket (on any
/// path, as openpi clients connect to `/`), `GET /healthz` to the health check; anything else
/// gets a status line rather than a bare close.
fn route(req: &httparse::Request) -> Route {
    let path = req.path.unwrap_or("").split('?').next().unwrap_or("");
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .map(|h| String::from_utf8_lossy(h.value).into_owned())
    };
    let upgrade = header("upgrade").is_some();
    if req.method != Some("GET") {
        return Route::Answer(Answer {
            headers: "Allow: GET\r\n",
            head_only: req.method == Some("HEAD"),
            ..Answer::new(
                http::StatusCode::METHOD_NOT_ALLOWED,
                "this server answers GET: a websocket upgrade, or /healthz\n",
            )
        });
    }
    if upgrade {
        if let Some(a) = bad_upgrade(req.version, &header) {
            return Route::Answer(a);
        }
        return Route::Upgrade(Head {
            origin: header("origin"),
            authorization: header("authorization"),
        });
    }
    match path {
        "/healthz" => Route::Health,
        "/" => Route::Answer(Answer {
            headers: "Upgrade: websocket\r\n",
            ..Answer::new(
                http::StatusCode::UPGRADE_REQUIRED,
                "this is a websocket policy server (openpi protocol); GET /healthz for a health check\n",
            )
        }),
        _ => Route::Answer(Answer::new(
            http::StatusCode::NOT_FOUND,
            "not found: this server answers websocket upgrades and GET /healthz\n",
        )),
    }
}

/// What is wrong with an upgrade request, checked as tungstenite checks it (which refuses such a
/// request without a status line): HTTP/1.1, `Upgrade: websocket`, `Connection: upgrade`, a
/// `Sec-WebSocket-Key` and version 13.
fn bad_upgrade(version: Option<u8>, header: &dyn Fn(&str) -> Option<String>) -> Option<Answer> {
    let bad = |body| Some(Answer::new(http::StatusCode::BAD_REQUEST, body));
    if version != Some(1) {
        return bad("a websocket upgrade needs HTTP/1.1\n");
    }
    if !header("upgrade").is_some_and(|u| u.trim().eq_ignore_ascii_case("websocket")) {
        return bad("only `Upgrade: websocket` is served\n");
    }
    let connection_upgrade = header("connection").is_some_and(|c| {
        c.split(',')
            .any(|t| t.trim().eq_ignore_ascii_case("upgrade"))
    });
    if !connection_upgrade {
        return bad("a websocket upgrade needs `Connection: Upgrade`\n");
    }
    if header("sec-websocket-key").is_none() {
        return bad("a websocket upgrade needs a Sec-WebSocket-Key\n");
    }
    if header("sec-websocket-version").as_deref().map(str::trim) != Some("13") {
        return Some(Answer {
            headers: "Sec-WebSocket-Version: 13\r\n",
            ..Answer::new(
                http::StatusCode::UPGRADE_REQUIRED,
                "this server speaks websocket version 13\n",
            )
        });
    }
    None
}

/// Peeks at the request head until it is complete (the caller bounds the wait).
async fn peek_head(stream: &TcpStream) -> Option<Route> {
    let mut buf = vec![0u8; MAX_HEAD_BYTES];
    loop {
        let n = match stream.peek(&mut buf).await {
            Ok(n) if n > 0 => n,
            _ => return None,
        };
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        let too_large = || {
            Some(Route::Answer(Answer::new(
                http::StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
                "the request head is too large (at most 8192 bytes and 64 headers)\n",
            )))
        };
        match req.parse(&buf[..n]) {
            Ok(httparse::Status::Complete(_)) => return Some(route(&req)),
            // Not all of the head has arrived yet: peek again shortly.
            Ok(httparse::Status::Partial) if n < buf.len() => {
                tokio::time::sleep(Duration::from_millis(2)).await
            }
            Ok(httparse::Status::Partial) | Err(httparse::Error::TooManyHeaders) => {
                return too_large()
            }
            Err(_) => {
                return Some(Route::Answer(Answer::new(
                    http::StatusCode::BAD_REQUEST,
                    "not an HTTP request\n",
                )))
            }
        }
    }
}

/// Why an upgrade is refused, as the HTTP status and body sent instead.
fn refusal(head: &Head, opts: &ServeOptions) -> Option<(http::StatusCode, String)> {
    if let Some(origin) = &head.origin {
        let allowed = opts
            .allowed_origins
            .iter()
            .any(|a| a == "*" || a.eq_ignore_ascii_case(origin.trim()));
        if !allowed {
            return Some((
                http::StatusCode::FORBIDDEN,
                format!(
                    "origin {} is not allowed: web pages may not drive this policy (flashvla serve --allow-origin ORIGIN)",
                    sanitize(origin, 200)
                ),
            ));
        }
    }
    if let Some(token) = &opts.token {
        let ok = head
            .authorization
            .as_deref()
            .and_then(guard::bearer)
            .is_some_and(|t| guard::constant_time_eq(t.as_bytes(), token.as_bytes()));
        if !ok {
            return Some((
                http::StatusCode::UNAUTHORIZED,
                "this server needs a token: send `Authorization: Api-Key <token>` (openpi-client: api_key=...)".into(),
            ));
        }
    }
    None
}

fn error_response(status: http::StatusCode, body: String) -> ErrorResponse {
    let mut r = ErrorResponse::new(Some(body));
    *r.status_mut() = status;
    r
}

/// One accepted socket: health check or upgrade (bounded by the handshake timeout and by newer
/// sockets pushing it out), then the session.
pub(super) async fn connection(
    stream: TcpStream,
    peer: SocketAddr,
    pending_id: u64,
    cancel: Arc<Notify>,
    shared: &Arc<Shared>,
) {
    let _ = stream.set_nodelay(true);
    let opts = &shared.opts;
    let upgraded = tokio::select! {
        r = tokio::time::timeout(opts.handshake_timeout, handshake(stream, peer, shared)) => match r {
            Ok(r) => r,
            Err(_) => {
                shared.stats.timeouts.fetch_add(1, Ordering::Relaxed);
                if opts.log {
                    tracing::warn!("{peer}: no handshake within {:?}; closed", opts.handshake_timeout);
                }
                None
            }
        },
        _ = cancel.notified() => None,
    };
    shared.pending.leave(pending_id);
    let Some((ws, meter, permit)) = upgraded else {
        return;
    };
    shared.stats.connections.fetch_add(1, Ordering::Relaxed);
    if opts.log {
        tracing::info!("{peer} connected");
    }
    let (sid, evict) = shared.sessions.join();
    let session = shared.worker.session(opts.seed);
    let (served, ws, end) = serve_session(ws, &meter, &session, shared, sid, &evict).await;
    shared.sessions.leave(sid);
    // The worker closes the session (a queued job) before the slot is offered to anyone else,
    // and both happen before the lingering close below, so a newcomer waiting on an evicted
    // session's slot gets it at once.
    drop(session);
    drop(permit);
    finish(ws, end, shared).await;
    if opts.log {
        tracing::info!("{peer} closed after {served} requests");
    }
}

type Ws = WebSocketStream<Metered<TcpStream>>;

async fn handshake(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: &Arc<Shared>,
) -> Option<(Ws, Arc<Meter>, Option<OwnedSemaphorePermit>)> {
    let opts = &shared.opts;
    let head = match peek_head(&stream).await? {
        Route::Upgrade(head) => head,
        Route::Health => {
            shared.stats.health_checks.fetch_add(1, Ordering::Relaxed);
            // Consume the request head so closing does not reset the connection under the reply.
            let mut sink = [0u8; 8192];
            let _ = stream.try_read(&mut sink);
            let _ = stream.write_all(HEALTH_RESPONSE).await;
            let _ = stream.shutdown().await;
            return None;
        }
        Route::Answer(a) => {
            if opts.log {
                tracing::warn!("{peer}: not an upgrade; answered {}", a.status);
            }
            let _ = stream.write_all(&a.bytes()).await;
            let _ = stream.shutdown().await;
            // Read what the client still sends (the rest of an oversized head) so the close
            // does not reset the connection under the answer; the handshake timeout bounds it.
            drain(&mut stream).await;
            return None;
        }
    };
    // Refusals are decided before a session slot is sought, so an unauthorised client can
    // never evict anyone.
    let mut refuse = refusal(&head, opts);
    let mut permit = None;
    if refuse.is_none() {
        permit = session_slot(shared).await;
        if permit.is_none() {
            refuse = Some((
                http::StatusCode::SERVICE_UNAVAILABLE,
                format!(
                    "all {} sessions are busy (none idle for {:?}); try again later",
                    opts.max_connections, opts.evict_idle_after
                ),
            ));
        }
    }
    let limit = opts.max_message_bytes;
    let mut config = WebSocketConfig::default();
    config.max_message_size = Some(limit);
    config.max_frame_size = Some(limit);
    // Replies are small; a client that stops reading must not grow the write buffer forever.
    config.max_write_buffer_size = 16 << 20;
    let meter = Meter::new(Arc::clone(&shared.buffered), opts.max_buffered_bytes);
    let metered = Metered::new(stream, Arc::clone(&meter));
    let refused = refuse.clone();
    let recheck = opts.clone();
    let callback =
        move |req: &Request, resp: Response| -> std::result::Result<Response, ErrorResponse> {
            if let Some((status, body)) = refused {
                return Err(error_response(status, body));
            }
            // The peeked head decided; the parsed request must agree (one head, read twice).
            let header = |n: &str| {
                req.headers()
                    .get(n)
                    .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
            };
            let again = Head {
                origin: header("origin"),
                authorization: header("authorization"),
            };
            match refusal(&again, &recheck) {
                Some((status, body)) => Err(error_response(status, body)),
                None => Ok(resp),
            }
        };
    match tokio_tungstenite::accept_hdr_async_with_config(metered, callback, Some(config)).await {
        Ok(ws) if refuse.is_none() => {
            meter.settle();
            Some((ws, meter, permit))
        }
        Ok(_) => None,
        Err(e) => {
            if let Some((status, _)) = &refuse {
                shared.stats.refused.fetch_add(1, Ordering::Relaxed);
                if opts.log {
                    tracing::warn!("{peer}: upgrade refused ({status})");
                }
            } else if opts.log {
                let e = sanitize(&e.to_string(), 200);
                tracing::warn!("{peer}: websocket handshake failed: {e}");
            }
            None
        }
    }
}

/// A session slot: a free one, else one freed by evicting the session idle longest (if it has
/// been idle at least `evict_idle_after`), else none.
async fn session_slot(shared: &Arc<Shared>) -> Option<OwnedSemaphorePermit> {
    let slots = Arc::clone(&shared.session_slots);
    if let Ok(p) = Arc::clone(&slots).try_acquire_owned() {
        return Some(p);
    }
    let idle = shared.sessions.evict_one(shared.opts.evict_idle_after)?;
    shared.stats.evicted.fetch_add(1, Ordering::Relaxed);
    if shared.opts.log {
        tracing::warn!("all sessions taken: evicting one idle for {idle:.1?}");
    }
    // The evicted connection closes and releases its slot within its write timeout.
    tokio::time::timeout(shared.opts.write_timeout, slots.acquire_owned())
        .await
        .ok()?
        .ok()
}

/// Why a connection's loop ended.
enum End {
    /// The client vanished.
    Gone,
    /// The client sent a close frame: tungstenite has queued its echo, to be flushed.
    ClosedByClient,
    /// The client broke the websocket protocol: close with this code (1002, or 1007 for a text
    /// frame that is not UTF-8), no error frame.
    Violation(CloseCode, String),
    /// A request failed: tell the client, then close with 1011.
    Failed(String),
    /// A timeout or eviction: close with this code and reason, no error frame.
    Closed(CloseCode, String),
}

/// What one frame asks for.
enum Ask {
    Infer { wire: WireRequest, reset: bool },
    EpisodeStart,
    EpisodeEnd,
}

/// Decodes one frame (on a blocking thread: msgpack decoding and image checks are CPU work).
fn decode_frame(frame: &[u8], shared: &Shared) -> Result<Ask> {
    let v = msgpack::decode_with_budget(frame, shared.opts.max_elements)?;
    if let Some(root) = v.as_map() {
        if let Some(ctrl) = msgpack::get(root, CTRL_KEY) {
            if root.len() != 1 {
                return Err(Error::Request(format!(
                    "a control frame holds only `{CTRL_KEY}`; this one has {} keys",
                    root.len()
                )));
            }
            return match msgpack::as_str(ctrl) {
                Some(EPISODE_START) | Some("reset") => Ok(Ask::EpisodeStart),
                Some(EPISODE_END) => Ok(Ask::EpisodeEnd),
                other => Err(Error::Request(format!(
                    "unknown control frame {}; this server knows `{EPISODE_START}` and `{EPISODE_END}`",
                    match other {
                        Some(s) => format!("{:?}", sanitize(s, 64)),
                        None => "(not a string)".into(),
                    }
                ))),
            };
        }
    }
    let reset = match v.as_map().and_then(|m| msgpack::get(m, RESET_KEY)) {
        None | Some(Value::Nil) => false,
        // A bool, or openpi's `np.bool_(True)` scalar.
        Some(v) => msgpack::as_bool(v).ok_or_else(|| {
            Error::Request(format!(
                "`{RESET_KEY}` must be a bool (true starts a new episode with this observation)"
            ))
        })?,
    };
    let wire = parse_request(&v, &shared.opts.keys, shared.worker.info())?;
    Ok(Ask::Infer { wire, reset })
}

/// Waits for the next data frame, under the idle and read timeouts and eviction.
async fn next_frame(
    ws: &mut Ws,
    meter: &Meter,
    opts: &ServeOptions,
    evict: &Notify,
) -> std::result::Result<tungstenite::Bytes, End> {
    // Deadlines move while a frame trickles in, so they are checked on a short tick.
    let tick = (opts.read_timeout.min(opts.idle_timeout) / 4)
        .clamp(Duration::from_millis(5), Duration::from_millis(500));
    loop {
        tokio::select! {
            m = ws.next() => match m {
                None => return Err(End::Gone),
                Some(Ok(Message::Close(_))) => return Err(End::ClosedByClient),
                Some(Ok(Message::Binary(b))) => {
                    meter.settle();
                    return Ok(b);
                }
                Some(Ok(Message::Ping(p) | Message::Pong(p))) => meter.control(p.len()),
                Some(Ok(Message::Frame(_))) => {}
                Some(Ok(Message::Text(_))) => {
                    meter.settle();
                    return Err(End::Failed(
                        "text frames are not part of the protocol: send the observation as a binary msgpack frame".into(),
                    ));
                }
                Some(Err(tungstenite::Error::Capacity(e))) => {
                    return Err(End::Failed(format!(
                        "the observation frame is too large ({e}); this server accepts up to {} bytes (--max-message-mb)",
                        opts.max_message_bytes
                    )))
                }
                Some(Err(tungstenite::Error::Io(e))) if e.kind() == std::io::ErrorKind::Other => {
                    // The buffered-bytes budget (guard::Meter) refused this read.
                    return Err(End::Failed(sanitize(&e.to_string(), MAX_ERROR_CHARS)));
                }
                Some(Err(e)) => return Err(read_error(e)),
            },
            _ = evict.notified() => {
                return Err(End::Closed(
                    CloseCode::Again,
                    "evicted: idle while every session was taken; reconnect to continue".into(),
                ))
            }
            _ = tokio::time::sleep(tick) => {
                if let Some(t) = meter.started() {
                    if t.elapsed() > opts.read_timeout {
                        return Err(End::Closed(
                            CloseCode::Policy,
                            format!("a frame took longer than {:?} to arrive", opts.read_timeout),
                        ));
                    }
                }
                if meter.last_byte().elapsed() > opts.idle_timeout {
                    return Err(End::Closed(
                        CloseCode::Away,
                        format!("idle for {:?}", opts.idle_timeout),
                    ));
                }
            }
        }
    }
}

/// How a failed websocket read ends the connection: a protocol violation is answered with close
/// 1002 (1007 for text that is not UTF-8) rather than a bare EOF; anything else means the client
/// is gone.
fn read_error(e: tungstenite::Error) -> End {
    use tungstenite::error::ProtocolError;
    match e {
        // A reset without a close frame: nobody left to tell.
        tungstenite::Error::Protocol(ProtocolError::ResetWithoutClosingHandshake) => End::Gone,
        tungstenite::Error::Protocol(p) => {
            End::Violation(CloseCode::Protocol, format!("protocol violation: {p}"))
        }
        tungstenite::Error::Utf8(_) => {
            End::Violation(CloseCode::Invalid, "a text frame that is not UTF-8".into())
        }
        _ => End::Gone,
    }
}

/// Waits for a worker reply while still reading the socket: pings get their pongs (tungstenite
/// queues them and writes them on the next read), and a vanished client ends the wait.
async fn wait_reading<T>(
    ws: &mut Ws,
    meter: &Meter,
    pending: Pending<T>,
) -> std::result::Result<T, End> {
    let recv = pending.recv();
    tokio::pin!(recv);
    loop {
        tokio::select! {
            r = &mut recv => return r.map_err(|e| End::Failed(e.to_string())),
            m = ws.next() => match m {
                Some(Ok(Message::Ping(p) | Message::Pong(p))) => meter.control(p.len()),
                Some(Ok(Message::Frame(_))) => {}
                Some(Ok(Message::Binary(_) | Message::Text(_))) => return Err(End::Failed(
                    "a second frame arrived before the reply: the protocol is lock-step, one request at a time".into(),
                )),
                // Gone mid-request: the session (and its queued work) goes with the connection.
                None => return Err(End::Gone),
                Some(Ok(Message::Close(_))) => return Err(End::ClosedByClient),
                Some(Err(e)) => return Err(read_error(e)),
            },
        }
    }
}

async fn send(ws: &mut Ws, msg: Message, opts: &ServeOptions) -> std::result::Result<(), End> {
    match tokio::time::timeout(opts.write_timeout, ws.send(msg)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => Err(End::Gone),
        Err(_) => Err(End::Closed(
            CloseCode::Policy,
            format!(
                "the client did not read a reply within {:?}",
                opts.write_timeout
            ),
        )),
    }
}

/// One connection's lock-step request loop; returns the requests served, and how it ended.
async fn serve_session(
    mut ws: Ws,
    meter: &Meter,
    session: &Session,
    shared: &Arc<Shared>,
    sid: u64,
    evict: &Notify,
) -> (u64, Ws, End) {
    let opts = &shared.opts;
    let mut served = 0;
    if let Err(end) = send(
        &mut ws,
        Message::Binary(shared.metadata.clone().into()),
        opts,
    )
    .await
    {
        return (0, ws, end);
    }
    let mut prev_total: Option<Duration> = None;
    let end = loop {
        let frame = match next_frame(&mut ws, meter, opts, evict).await {
            Ok(f) => f,
            Err(end) => break end,
        };
        let started = Instant::now();
        shared.sessions.busy(sid, true);
        shared.stats.requests.fetch_add(1, Ordering::Relaxed);
        let decoded = {
            let shared = Arc::clone(shared);
            tokio::task::spawn_blocking(move || decode_frame(&frame, &shared)).await
        };
        let ask = match decoded {
            Ok(Ok(a)) => a,
            Ok(Err(e)) => break End::Failed(e.to_string()),
            Err(e) => break End::Failed(format!("decoding the request failed: {e}")),
        };
        let episode_start = matches!(ask, Ask::EpisodeStart);
        let result = match ask {
            Ask::EpisodeStart | Ask::EpisodeEnd => {
                let start = matches!(ask, Ask::EpisodeStart);
                if start {
                    shared.stats.episode_resets.fetch_add(1, Ordering::Relaxed);
                    if let Err(end) = wait_reading(&mut ws, meter, session.reset()).await {
                        break end;
                    }
                }
                let what = if start { EPISODE_START } else { EPISODE_END };
                msgpack::map(vec![
                    (CTRL_KEY, Value::from("ack")),
                    (what, Value::from(true)),
                ])
            }
            Ask::Infer { wire, reset } => {
                // Queued before the inference, so it runs first (the worker's queue is FIFO).
                let reset = reset.then(|| {
                    shared.stats.episode_resets.fetch_add(1, Ordering::Relaxed);
                    session.reset()
                });
                let reply = match wait_reading(&mut ws, meter, session.infer(wire.request)).await {
                    Ok(r) => r,
                    Err(end) => break end,
                };
                if let Some(mut r) = reset {
                    if let Some(Err(e)) = r.try_take() {
                        break End::Failed(e.to_string());
                    }
                    prev_total = None;
                }
                let server_ms = started.elapsed().as_secs_f64() * 1e3;
                result_map(&reply, server_ms, prev_total, &wire.keys)
            }
        };
        if let Err(end) = send(
            &mut ws,
            Message::Binary(msgpack::encode(&result).into()),
            opts,
        )
        .await
        {
            break end;
        }
        shared.sessions.busy(sid, false);
        served += 1;
        // A new episode's first request has no previous one to report.
        prev_total = (!episode_start).then(|| started.elapsed());
    };
    (served, ws, end)
}

/// Tells the client how its connection ended: an error frame and close 1011 for a failed
/// request, a close with code and reason for a timeout or eviction.
async fn finish(ws: Ws, end: End, shared: &Shared) {
    let opts = &shared.opts;
    match end {
        End::Gone => {}
        End::ClosedByClient => {
            // Flushing sends the echo tungstenite queued (the client's own code and reason).
            let mut ws = ws;
            let _ = tokio::time::timeout(opts.write_timeout, ws.flush()).await;
            hang_up(ws).await;
        }
        End::Violation(code, reason) => {
            if opts.log {
                tracing::warn!("closing a connection: {reason}");
            }
            close(ws, code, &reason, opts).await;
        }
        End::Failed(msg) => {
            shared.stats.failed_requests.fetch_add(1, Ordering::Relaxed);
            // Client-controlled text (key names, dtype strings) may be in the message: escaped
            // and cut, so no frame or log line grows without bound or forges a new line.
            let msg = sanitize(&msg, MAX_ERROR_CHARS);
            if opts.log {
                tracing::warn!("request failed: {msg}");
            }
            let mut ws = ws;
            let _ = send(&mut ws, Message::Text(msg.into()), opts).await;
            close(
                ws,
                CloseCode::Error,
                "Internal server error. The error is in the previous frame.",
                opts,
            )
            .await;
        }
        End::Closed(code, reason) => {
            shared
                .stats
                .timeouts
                .fetch_add(u64::from(code != CloseCode::Again), Ordering::Relaxed);
            if opts.log {
                tracing::warn!("closing a connection: {reason}");
            }
            close(ws, code, &reason, opts).await;
        }
    }
}

/// Sends a close frame, then lingers: stop writing, read and discard what the client still
/// sends (the rest of an oversized frame, its close reply) until it hangs up or 2 s pass.
/// Dropping a socket with unread input would reset the connection under the client's feet, and
/// the client might never see the error frame.
async fn close(mut ws: Ws, code: CloseCode, reason: &str, opts: &ServeOptions) {
    let frame = CloseFrame {
        code,
        reason: sanitize(reason, 120).into(),
    };
    let _ = send(&mut ws, Message::Close(Some(frame)), opts).await;
    hang_up(ws).await;
}

/// Stops writing, then [`drain`]s.
async fn hang_up(mut ws: Ws) {
    let tcp = ws.get_mut().get_mut();
    let _ = tcp.shutdown().await;
    drain(tcp).await;
}

/// Reads and discards until the client hangs up or 2 s pass.
async fn drain(tcp: &mut TcpStream) {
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
