//! The inference worker: one OS thread that owns the GPU device, the loaded policy and every
//! session's decoder state, fed through a job queue.
//!
//! Why a dedicated thread rather than tokio tasks: GPU work here is blocking (submit, then map the
//! readback); one thread that owns the policy and every session's [`Streamer`] keeps the control
//! loop and the sockets free of GPU stalls, and serialises the sessions' use of the device. Replies travel on tokio oneshot channels, so a synchronous robot loop
//! can poll them (`try_take`) and the async server can `.await` them.
//!
//! Sessions are created lazily by their first inference: a control loop or a server connection
//! gets a [`Session`] handle at once, and a policy that fails to build a decoder reports it on that
//! first request. Jobs run in arrival order, so sessions share the GPU fairly.

use crate::config::ColdStartHold;
use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::guard::{check_chunk, ActionBounds, BoundsChoice};
use crate::model::rtc::{Leftover, RtcConfig, RtcRequest};
use crate::model::Observation;
use crate::preprocess::Preprocessor;
use crate::weights::HostWeights;
use crate::{Device, IsolatedDecoder, Policy, StreamOptions, Streamer};
use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Duration;
use tokio::sync::oneshot;
use web_time::Instant;

/// One client's decoder state inside the worker (a control loop's episode, a server connection).
pub type SessionId = u64;

/// Where the worker gets its policy.
pub enum PolicySource {
    /// A checkpoint directory (`config.json` + `model.safetensors`).
    Dir(PathBuf),
    /// A policy already in memory (tests, benchmarks with random weights).
    Weights(Box<(PolicyConfig, HostWeights)>),
}

pub use crate::{Backend, DecodeMode};

/// How to start a worker.
pub struct WorkerOptions {
    /// The policy.
    pub source: PolicySource,
    /// Where it runs.
    pub device: Device,
    /// `None`: streaming for FlashVLA checkpoints, isolated for stock ones.
    pub mode: Option<DecodeMode>,
    /// Sessions allowed at once (each holds a decoder's buffers on the GPU).
    pub max_sessions: usize,
    /// Added to every inference (simulates a slower policy, to exercise deadline handling).
    pub extra_latency: Duration,
    /// The bounds every chunk is checked against ([`crate::guard`]).
    pub action_bounds: BoundsChoice,
    /// RTC for isolated sessions (`None`: requests carrying a leftover are refused).
    pub rtc: Option<RtcConfig>,
}

impl WorkerOptions {
    /// `source` on `device` (a [`Backend`] or a [`Device`]), the checkpoint's own decode mode.
    pub fn new(source: PolicySource, device: impl Into<Device>) -> WorkerOptions {
        WorkerOptions {
            source,
            device: device.into(),
            mode: None,
            max_sessions: 64,
            extra_latency: Duration::ZERO,
            action_bounds: BoundsChoice::default(),
            rtc: None,
        }
    }
}

/// What a client needs to know about the policy behind a worker.
#[derive(Clone, Debug)]
pub struct PolicyInfo {
    /// `smolvla` or `pi05` (or a test backend's name).
    pub family: String,
    /// Streaming or isolated.
    pub mode: DecodeMode,
    /// Rows of every reply's chunk (C streaming, H isolated).
    pub chunk_rows: usize,
    /// Real action dims.
    pub action_dim: usize,
    /// Real state dims.
    pub state_dim: usize,
    /// Padded action dims (caller noise is `[rows, max_action_dim]`).
    pub max_action_dim: usize,
    /// Prompt token ids must be below this.
    pub vocab_size: usize,
    /// Inferences after a reset that return the hold chunk (N − 1 streaming, 0 isolated).
    pub cold_inferences: usize,
    /// Which kernels run it.
    pub backend: Backend,
    /// The adapter's description, or `cpu twins`.
    pub adapter: String,
    /// The image inputs in prefix order (empty: no vision tower).
    pub cameras: Vec<String>,
    /// How many of them a request may leave out.
    pub empty_cameras: usize,
    /// Camera frames, a task and a state → an [`Observation`], as the policy wants them.
    pub preprocessor: Arc<Preprocessor>,
    /// What the policy holds during its cold start (and what a controller falls back to before
    /// any action was executed).
    pub cold_start: ColdStartHold,
    /// The bounds every reply's actions were checked against (`None`: finiteness only).
    pub action_bounds: Option<ActionBounds>,
    /// The state's normalisation (`None` for custom backends): what a synthetic or warm-up
    /// observation un-normalises from, so that it stays inside the statistics.
    pub state_norm: Option<crate::config::NormStats>,
    /// RTC's settings when the worker guides isolated chunks (requests may then carry
    /// [`InferRequest::rtc`]).
    pub rtc: Option<RtcConfig>,
}

impl PolicyInfo {
    /// The description of a custom [`Sessions`] backend (see [`PolicyWorker::spawn_custom`]):
    /// streaming chunks of `chunk_rows` × `action_dim`, a `state_dim` state, byte-level prompts,
    /// no cameras, no cold start.
    pub fn custom(
        family: &str,
        chunk_rows: usize,
        action_dim: usize,
        state_dim: usize,
    ) -> PolicyInfo {
        PolicyInfo {
            family: family.into(),
            mode: DecodeMode::Streaming,
            chunk_rows,
            action_dim,
            state_dim,
            max_action_dim: action_dim,
            vocab_size: 256,
            cold_inferences: 0,
            backend: Backend::Cpu,
            adapter: "none".into(),
            cameras: vec![],
            empty_cameras: 0,
            preprocessor: Arc::new(Preprocessor::bytes_only(256)),
            cold_start: ColdStartHold::ZeroDelta,
            action_bounds: None,
            state_norm: None,
            rtc: None,
        }
    }
}

/// One inference's input.
#[derive(Clone, Debug)]
pub struct InferRequest {
    /// The observation.
    pub obs: Observation,
    /// Caller noise, `[rows, max_action_dim]`: the fresh slot's noise when streaming, the whole
    /// chunk's when isolated. `None` draws it from the session's Philox stream.
    pub noise: Option<Vec<f32>>,
    /// RTC guidance towards the previous chunk (isolated sessions of a worker with RTC on).
    pub rtc: Option<RtcInputs>,
}

impl InferRequest {
    /// A request for `obs` with the session's own noise and no RTC.
    pub fn new(obs: Observation) -> InferRequest {
        InferRequest {
            obs,
            noise: None,
            rtc: None,
        }
    }
}

/// An inference's RTC inputs, owned (LeRobot's `prev_chunk_left_over`, `inference_delay`,
/// `execution_horizon`).
#[derive(Clone, Debug, PartialEq)]
pub struct RtcInputs {
    /// The previous chunk's rows not yet executed, un-normalised as replies carry them,
    /// `[rows][action_dim]` row-major.
    pub leftover: Vec<f32>,
    /// d: rows executed while this inference runs.
    pub inference_delay: usize,
    /// This request's horizon instead of the worker's.
    pub execution_horizon: Option<usize>,
}

/// One inference's output.
#[derive(Clone, Debug)]
pub struct InferReply {
    /// Un-normalised actions, `[rows][action_dim]` row-major.
    pub actions: Vec<f32>,
    /// Rows of the chunk.
    pub rows: usize,
    /// Values per row.
    pub action_dim: usize,
    /// A cold-start inference: `actions` repeats the policy's hold action.
    pub hold: bool,
    /// Inferences in this session since its last reset, this one included.
    pub index: u64,
    /// Time the worker spent on it (prefill, decode, readback).
    pub infer: Duration,
    /// When the worker finished it (for launch-to-ready latency).
    pub finished: Instant,
}

impl InferReply {
    /// Row `r` of the chunk.
    pub fn row(&self, r: usize) -> &[f32] {
        &self.actions[r * self.action_dim..(r + 1) * self.action_dim]
    }
}

/// What a worker thread serves. [`PolicySessions`] is the real one; tests plug in scripted ones
/// through [`PolicyWorker::spawn_custom`].
pub trait Sessions {
    /// Runs one inference for `id`, creating the session (seeded with `seed`) on first use.
    fn infer(&mut self, id: SessionId, seed: u64, req: &InferRequest) -> Result<InferReply>;
    /// Starts a new episode for `id` (no-op for a session not created yet).
    fn reset(&mut self, id: SessionId) -> Result<()>;
    /// Drops the session's state.
    fn close(&mut self, id: SessionId);
}

enum Job {
    Infer {
        id: SessionId,
        seed: u64,
        req: Box<InferRequest>,
        reply: oneshot::Sender<Result<InferReply>>,
    },
    Reset {
        id: SessionId,
        reply: oneshot::Sender<Result<()>>,
    },
    Close {
        id: SessionId,
    },
}

/// A reply that has not been taken yet.
pub struct Pending<T> {
    rx: oneshot::Receiver<Result<T>>,
}

impl<T> Pending<T> {
    /// The reply if it is ready; never blocks (what a control step calls).
    pub fn try_take(&mut self) -> Option<Result<T>> {
        match self.rx.try_recv() {
            Ok(r) => Some(r),
            Err(oneshot::error::TryRecvError::Empty) => None,
            Err(oneshot::error::TryRecvError::Closed) => Some(Err(worker_gone())),
        }
    }

    /// Blocks until the reply comes. Not for use inside an async task (use [`Pending::recv`]).
    pub fn wait(self) -> Result<T> {
        self.rx
            .blocking_recv()
            .unwrap_or_else(|_| Err(worker_gone()))
    }

    /// Waits for the reply inside an async task.
    pub async fn recv(self) -> Result<T> {
        self.rx.await.unwrap_or_else(|_| Err(worker_gone()))
    }
}

fn worker_gone() -> Error {
    Error::Worker("the inference worker has stopped".into())
}

/// Handle to the worker thread. Share it with `Arc`; it stops when the last handle is dropped.
pub struct PolicyWorker {
    tx: Option<mpsc::Sender<Job>>,
    info: PolicyInfo,
    next_session: AtomicU64,
    thread: Option<JoinHandle<()>>,
}

impl PolicyWorker {
    /// Loads the policy on a new worker thread; returns once it is loaded (or failed to load).
    pub fn spawn(opts: WorkerOptions) -> Result<Arc<PolicyWorker>> {
        let (tx, rx) = mpsc::channel::<Job>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<PolicyInfo>>();
        let thread = std::thread::Builder::new()
            .name("flashvla-infer".into())
            .spawn(move || {
                let started = (|| {
                    let mut policy = load_policy(&opts.device, opts.source)?;
                    policy.set_action_bounds(&opts.action_bounds)?;
                    let pre = policy.preprocessor(None)?;
                    let mut sessions = PolicySessions::new(
                        policy,
                        opts.mode,
                        opts.max_sessions,
                        opts.extra_latency,
                    )?;
                    if let Some(r) = opts.rtc {
                        sessions.set_rtc(r)?;
                    }
                    let info = sessions.info(pre);
                    Ok((sessions, info))
                })();
                let (mut sessions, shape) = match started {
                    Ok((s, info)) => {
                        let shape = (info.chunk_rows, info.action_dim);
                        let _ = ready_tx.send(Ok(info));
                        (s, shape)
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                serve_jobs(&rx, &mut sessions, shape);
            })?;
        match ready_rx.recv() {
            Ok(Ok(info)) => Ok(Arc::new(PolicyWorker {
                tx: Some(tx),
                info,
                next_session: AtomicU64::new(1),
                thread: Some(thread),
            })),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let _ = thread.join();
                Err(Error::Worker(
                    "the inference worker died while loading the policy".into(),
                ))
            }
        }
    }

    /// A worker over any [`Sessions`] built on its thread by `make` (scripted backends in tests).
    pub fn spawn_custom<S, F>(info: PolicyInfo, make: F) -> Result<Arc<PolicyWorker>>
    where
        S: Sessions,
        F: FnOnce() -> S + Send + 'static,
    {
        let (tx, rx) = mpsc::channel::<Job>();
        let shape = (info.chunk_rows, info.action_dim);
        let thread = std::thread::Builder::new()
            .name("flashvla-infer".into())
            .spawn(move || {
                let mut s = make();
                serve_jobs(&rx, &mut s, shape);
            })?;
        Ok(Arc::new(PolicyWorker {
            tx: Some(tx),
            info,
            next_session: AtomicU64::new(1),
            thread: Some(thread),
        }))
    }

    /// What the worker says about its policy.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// A new session (episode state is created on its first inference). Dropping it frees it.
    pub fn session(self: &Arc<Self>, seed: u64) -> Session {
        Session {
            worker: Arc::clone(self),
            id: self.next_session.fetch_add(1, Ordering::Relaxed),
            seed,
        }
    }

    fn send(&self, job: Job) -> Result<()> {
        self.tx
            .as_ref()
            .ok_or_else(worker_gone)?
            .send(job)
            .map_err(|_| worker_gone())
    }
}

impl Drop for PolicyWorker {
    fn drop(&mut self) {
        // Closing the queue ends the thread's loop once it has finished the jobs it holds.
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One client's handle on the worker.
pub struct Session {
    worker: Arc<PolicyWorker>,
    id: SessionId,
    seed: u64,
}

impl Session {
    /// The session's id inside the worker.
    pub fn id(&self) -> SessionId {
        self.id
    }

    /// The worker it runs on.
    pub fn worker(&self) -> &Arc<PolicyWorker> {
        &self.worker
    }

    /// Queues one inference; the reply arrives on the returned [`Pending`].
    pub fn infer(&self, req: InferRequest) -> Pending<InferReply> {
        let (reply, rx) = oneshot::channel();
        let job = Job::Infer {
            id: self.id,
            seed: self.seed,
            req: Box::new(req),
            reply,
        };
        // A failed send drops `reply`, and the Pending reports the worker as gone.
        let _ = self.worker.send(job);
        Pending { rx }
    }

    /// Queues an episode reset (runs after the inferences queued before it).
    pub fn reset(&self) -> Pending<()> {
        let (reply, rx) = oneshot::channel();
        let _ = self.worker.send(Job::Reset { id: self.id, reply });
        Pending { rx }
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        let _ = self.worker.send(Job::Close { id: self.id });
    }
}

fn load_policy(device: &Device, source: PolicySource) -> Result<Policy> {
    match source {
        PolicySource::Dir(d) => Policy::builder(d).device(device.clone()).load(),
        PolicySource::Weights(w) => {
            let (config, weights) = *w;
            Policy::from_source(device.open()?, config, &weights)
        }
    }
}

/// A reply that may leave the worker: the advertised shape, every value finite. The real
/// sessions check bounds as well (in the streamer); this catches any [`Sessions`] backend.
fn check_reply(r: Result<InferReply>, (rows, dim): (usize, usize)) -> Result<InferReply> {
    let r = r?;
    if r.rows != rows || r.action_dim != dim || r.actions.len() != rows * dim {
        return Err(Error::UnsafeAction(format!(
            "the reply is {} × {} with {} values; the policy advertises {rows} × {dim}",
            r.rows,
            r.action_dim,
            r.actions.len()
        )));
    }
    check_chunk(&r.actions, dim, None)?;
    Ok(r)
}

fn serve_jobs(rx: &mpsc::Receiver<Job>, sessions: &mut dyn Sessions, shape: (usize, usize)) {
    while let Ok(job) = rx.recv() {
        match job {
            Job::Infer {
                id,
                seed,
                req,
                reply,
            } => {
                // A client that went away leaves a closed reply channel: skip its queued work.
                if reply.is_closed() {
                    continue;
                }
                let r = guarded(sessions, id, |s| s.infer(id, seed, &req));
                let _ = reply.send(check_reply(r, shape));
            }
            Job::Reset { id, reply } => {
                let r = guarded(sessions, id, |s| s.reset(id));
                let _ = reply.send(r);
            }
            Job::Close { id } => sessions.close(id),
        }
    }
}

/// Runs one job; a panic (a bug) fails that job and drops its session instead of the worker.
fn guarded<T>(
    sessions: &mut dyn Sessions,
    id: SessionId,
    f: impl FnOnce(&mut dyn Sessions) -> Result<T>,
) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(|| f(&mut *sessions))) {
        Ok(r) => r,
        Err(p) => {
            sessions.close(id);
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(Error::Worker(format!(
                "inference panicked ({msg}); the session was dropped"
            )))
        }
    }
}

enum Decoder {
    Streaming(Box<Streamer>),
    Isolated {
        decoder: Box<IsolatedDecoder>,
        seed: u64,
    },
}

struct SessionState {
    decoder: Decoder,
    inferences: u64,
}

/// The real [`Sessions`]: one streamer (or isolated decoder) per session over one policy.
pub struct PolicySessions {
    policy: Policy,
    mode: DecodeMode,
    max_sessions: usize,
    extra_latency: Duration,
    rtc: Option<RtcConfig>,
    sessions: HashMap<SessionId, SessionState>,
}

impl PolicySessions {
    /// Sessions over `policy` in `mode` (`None`: the checkpoint's own).
    pub fn new(
        policy: Policy,
        mode: Option<DecodeMode>,
        max_sessions: usize,
        extra_latency: Duration,
    ) -> Result<Self> {
        let streaming = policy.config().streaming;
        let mode = mode.unwrap_or(DecodeMode::of(policy.config()));
        if mode == DecodeMode::Streaming && !streaming {
            return Err(Error::Config(
                "streaming needs a FlashVLA checkpoint (`streaming: true`); this stock policy decodes isolated".into(),
            ));
        }
        if max_sessions == 0 {
            return Err(Error::Config("max_sessions must be at least 1".into()));
        }
        Ok(PolicySessions {
            policy,
            mode,
            max_sessions,
            extra_latency,
            rtc: None,
            sessions: HashMap::new(),
        })
    }

    /// Turns RTC on for isolated sessions (LeRobot's `RTCConfig`). Streaming sessions have
    /// nothing to guide: refused.
    pub fn set_rtc(&mut self, cfg: RtcConfig) -> Result<()> {
        if self.mode == DecodeMode::Streaming {
            return Err(Error::Config(
                "RTC guides isolated decoding; this worker streams (use --mode isolated)".into(),
            ));
        }
        cfg.validate()?;
        self.rtc = Some(cfg);
        Ok(())
    }

    /// What clients see of the policy, preprocessing with `pre`.
    pub fn info(&self, pre: Preprocessor) -> PolicyInfo {
        let c = self.policy.config();
        let streaming = self.mode == DecodeMode::Streaming;
        PolicyInfo {
            family: format!("{:?}", c.family).to_lowercase(),
            mode: self.mode,
            chunk_rows: if streaming {
                c.stream.chunk_size
            } else {
                c.isolated.chunk_size
            },
            action_dim: c.action_dim,
            state_dim: c.state_dim,
            max_action_dim: c.max_action_dim,
            vocab_size: c.vocab_size,
            cold_inferences: if streaming { c.stream.num_slots - 1 } else { 0 },
            backend: self.policy.backend(),
            adapter: self
                .policy
                .gpu()
                .map(|g| g.describe())
                .unwrap_or_else(|| "cpu twins".into()),
            cameras: c.cameras.clone(),
            empty_cameras: c.empty_cameras,
            preprocessor: Arc::new(pre),
            cold_start: c.cold_start,
            action_bounds: self.policy.action_bounds().cloned(),
            state_norm: Some(c.state_norm.clone()),
            rtc: self.rtc,
        }
    }

    fn state(&mut self, id: SessionId, seed: u64) -> Result<&mut SessionState> {
        if !self.sessions.contains_key(&id) {
            if self.sessions.len() >= self.max_sessions {
                return Err(Error::Worker(format!(
                    "too many open sessions ({}); close one first",
                    self.max_sessions
                )));
            }
            let decoder = match self.mode {
                DecodeMode::Streaming => {
                    Decoder::Streaming(Box::new(self.policy.streamer(StreamOptions { seed })?))
                }
                DecodeMode::Isolated => {
                    let mut decoder = Box::new(self.policy.isolated_decoder()?);
                    if let Some(r) = self.rtc {
                        decoder.set_rtc_config(r)?;
                    }
                    Decoder::Isolated { decoder, seed }
                }
            };
            self.sessions.insert(
                id,
                SessionState {
                    decoder,
                    inferences: 0,
                },
            );
        }
        Ok(self.sessions.get_mut(&id).expect("inserted above"))
    }
}

impl Sessions for PolicySessions {
    fn infer(&mut self, id: SessionId, seed: u64, req: &InferRequest) -> Result<InferReply> {
        let policy = self.policy.clone();
        let cfg = policy.config();
        let t0 = Instant::now();
        let extra = self.extra_latency;
        if req.rtc.is_some() && self.rtc.is_none() {
            return Err(Error::Input(
                "this request carries an RTC leftover but RTC is off (start serve with --rtc)"
                    .into(),
            ));
        }
        let st = self.state(id, seed)?;
        let (actions, rows, hold) = match &mut st.decoder {
            Decoder::Streaming(s) => {
                s.observe(&req.obs)?;
                if let Some(n) = &req.noise {
                    s.set_next_noise(n)?;
                }
                let rows = cfg.stream.chunk_size;
                let mut out = vec![0.0; rows * cfg.action_dim];
                let chunk = match s.step_into(&mut out) {
                    Ok(c) => c,
                    Err(e) => {
                        // An unsafe chunk restarts the stream's cold start (Streamer::collect);
                        // the session's count follows it.
                        if matches!(e, Error::UnsafeAction(_)) {
                            st.inferences = 0;
                        }
                        return Err(e);
                    }
                };
                (out, rows, !chunk)
            }
            Decoder::Isolated { decoder, seed } => {
                let (noise, seed) = (req.noise.as_deref(), seed.wrapping_add(st.inferences));
                let chunk = match &req.rtc {
                    Some(r) => decoder.decode_rtc(
                        &req.obs,
                        noise,
                        seed,
                        &RtcRequest {
                            leftover: Leftover::Raw(&r.leftover),
                            inference_delay: r.inference_delay,
                            execution_horizon: r.execution_horizon,
                        },
                    )?,
                    None => decoder.decode(&req.obs, noise, seed)?,
                };
                let rows = chunk.len();
                (chunk.concat(), rows, false)
            }
        };
        st.inferences += 1;
        if !extra.is_zero() {
            std::thread::sleep(extra);
        }
        Ok(InferReply {
            actions,
            rows,
            action_dim: cfg.action_dim,
            hold,
            index: st.inferences,
            infer: t0.elapsed(),
            finished: Instant::now(),
        })
    }

    fn reset(&mut self, id: SessionId) -> Result<()> {
        if let Some(st) = self.sessions.get_mut(&id) {
            if let Decoder::Streaming(s) = &mut st.decoder {
                s.reset()?;
            }
            st.inferences = 0;
        }
        Ok(())
    }

    fn close(&mut self, id: SessionId) {
        self.sessions.remove(&id);
    }
}
