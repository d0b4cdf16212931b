//! Asynchronous action execution for a robot control loop: horizon E, delay d.
//!
//! The robot loop calls [`Controller::act`] once per control step. Inference runs on the
//! [`worker`] thread; a step never waits for the GPU except when nothing at all is running
//! (the first step of an episode, or d = 0, which is synchronous by definition).
//!
//! Semantics (FlashVLA's async manager, `flashvla-reference.md` §7):
//! - A chunk is executed for E steps. After E − d of them, the next inference is launched with
//!   *that step's* observation, so the last d actions execute while the GPU works; the new chunk
//!   replaces the current one after E actions. d = 0 launches at the boundary and waits.
//! - `skip_stale` ("RTC realignment"): a promoted chunk is consumed over rows [d, d + E), since
//!   its first d rows were planned for the launch time, d steps ago. Needs d + E ≤ chunk rows.
//! - `rtc` (LeRobot's Real-Time Chunking, [`crate::model::rtc`]; isolated workers with RTC on):
//!   each launch also sends the current chunk's rows not yet executed as the leftover, with
//!   inference delay d, and the new chunk is consumed from row d as with `skip_stale` (LeRobot's
//!   action queue drops the rows its inference delay covered). A chunk the loop waited for (the
//!   episode's first; every one at d = 0) had no delay and runs from row 0. The episode's first
//!   inference has no leftover.
//! - A chunk that is not ready when needed is a deadline miss: the step returns the hold action
//!   (the last executed action, or a fixed safe action) and the controller tries again next step.
//! - A cold-start inference (the streaming policy's first N − 1 after reset) yields a chunk of the
//!   policy's hold action, executed like any chunk: (N − 1)·E hold steps per episode.
//! - A failed inference (an unsafe chunk — NaN, Inf, out of bounds — or any worker error) never
//!   reaches the robot: the error is counted and kept ([`Controller::take_error`]), the next
//!   boundary launches again (without blocking at d ≥ 1), and every step until a chunk arrives
//!   executes the hold action, tagged [`ActionSource::Fault`]. The hold action is known finite:
//!   the last executed action (itself checked), a validated fixed one, or before any action the
//!   policy's cold-start hold for this observation.

pub mod worker;

use crate::error::{Error, Result};
use crate::model::config::ColdStartHold;
use crate::model::Observation;
use hdrhistogram::Histogram;
use serde::Serialize;
use std::sync::Arc;
use std::time::Duration;
use web_time::Instant;
use worker::{InferReply, InferRequest, Pending, PolicyInfo, PolicyWorker, RtcInputs, Session};

/// What a deadline miss executes.
#[derive(Clone, Debug, PartialEq)]
pub enum HoldAction {
    /// Repeat the last executed action (position-controlled arms then stay put).
    Last,
    /// A fixed safe action, `[action_dim]`, un-normalised.
    Fixed(Vec<f32>),
}

#[derive(Clone, Debug)]
/// How the controller runs a policy.
pub struct ControlOptions {
    /// E: actions executed from each chunk.
    pub horizon: usize,
    /// d: actions still executed from the current chunk while the next one is inferred (0 ≤ d ≤ E).
    pub delay: usize,
    /// Consume a promoted chunk from row d (FlashVLA's `skip_stale_actions`).
    pub skip_stale: bool,
    /// Guide each chunk towards the previous one's leftover (RTC), consuming it from row d.
    /// Needs a worker with RTC on ([`worker::WorkerOptions::rtc`]).
    pub rtc: bool,
    /// What a deadline miss executes.
    pub on_miss: HoldAction,
    /// The loop's nominal period, for jitter (deviation of step intervals from it).
    pub period: Option<Duration>,
    /// Seed of the session's noise stream.
    pub seed: u64,
}

impl ControlOptions {
    /// Horizon `horizon` (E) and delay `delay` (d), no skipping, hold the last action on a miss.
    pub fn new(horizon: usize, delay: usize) -> ControlOptions {
        ControlOptions {
            horizon,
            delay,
            skip_stale: false,
            rtc: false,
            on_miss: HoldAction::Last,
            period: None,
            seed: 0,
        }
    }
}

/// Where a step's action came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSource {
    /// A row of an executable chunk.
    Policy,
    /// A row of a cold-start hold chunk.
    ColdHold,
    /// No chunk was ready at the boundary: the hold action.
    DeadlineMiss,
    /// The inference for this step failed (an unsafe chunk, a worker error): the hold action.
    Fault,
}

/// One step's action.
#[derive(Clone, Debug, PartialEq)]
pub struct Action {
    /// Un-normalised, `[action_dim]`.
    pub values: Vec<f32>,
    /// Where it came from.
    pub source: ActionSource,
}

struct InFlight {
    pending: Pending<InferReply>,
    launched: Instant,
}

struct Current {
    reply: InferReply,
    /// First row executed (d with `skip_stale`, else 0).
    offset: usize,
}

/// Latency and event counters a deployment logs. Latencies in microseconds.
pub struct ControlMetrics {
    /// Launch to reply ready, queueing included.
    pub inference_us: Histogram<u64>,
    /// The worker's own time per inference.
    pub worker_us: Histogram<u64>,
    /// Time spent inside `act` (the control step's cost; stays small unless it had to wait).
    pub act_us: Histogram<u64>,
    /// Interval between consecutive `act` calls.
    pub interval_us: Histogram<u64>,
    /// |interval − period| when a period is configured.
    pub jitter_us: Histogram<u64>,
    /// First `act` of an episode to its first policy (non-hold) action.
    pub first_action_us: Histogram<u64>,
    /// Control steps taken.
    pub steps: u64,
    /// Inferences launched.
    pub inferences: u64,
    /// Executable chunks promoted.
    pub chunks: u64,
    /// Cold-start hold chunks promoted.
    pub hold_chunks: u64,
    /// Steps that found no chunk ready and held.
    pub deadline_misses: u64,
    /// Inferences slower than their budget, d control periods (needs `period`; d ≥ 1). Deadline
    /// misses come only from these.
    pub over_budget: u64,
    /// Failed inferences (unsafe chunks withheld, worker errors).
    pub errors: u64,
    /// Steps that executed the hold action because their inference failed.
    pub faults: u64,
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("valid histogram bounds")
}

fn micros(d: Duration) -> u64 {
    d.as_micros().min(u64::MAX as u128) as u64
}

impl ControlMetrics {
    fn new() -> ControlMetrics {
        ControlMetrics {
            inference_us: histogram(),
            worker_us: histogram(),
            act_us: histogram(),
            interval_us: histogram(),
            jitter_us: histogram(),
            first_action_us: histogram(),
            steps: 0,
            inferences: 0,
            chunks: 0,
            hold_chunks: 0,
            deadline_misses: 0,
            over_budget: 0,
            errors: 0,
            faults: 0,
        }
    }

    /// The counters and percentiles as plain numbers.
    pub fn report(&self) -> ControlReport {
        ControlReport {
            steps: self.steps,
            inferences: self.inferences,
            chunks: self.chunks,
            hold_chunks: self.hold_chunks,
            deadline_misses: self.deadline_misses,
            over_budget: self.over_budget,
            errors: self.errors,
            faults: self.faults,
            inference_ms: Percentiles::of(&self.inference_us),
            worker_ms: Percentiles::of(&self.worker_us),
            act_ms: Percentiles::of(&self.act_us),
            interval_ms: Percentiles::of(&self.interval_us),
            jitter_ms: Percentiles::of(&self.jitter_us),
            time_to_first_action_ms: Percentiles::of(&self.first_action_us),
        }
    }
}

/// p50/p90/p99/max/mean of a microsecond histogram, in milliseconds (`None` when empty).
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Percentiles {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

impl Percentiles {
    /// The percentiles of `h`, or `None` when it is empty.
    pub fn of(h: &Histogram<u64>) -> Option<Percentiles> {
        (!h.is_empty()).then(|| Percentiles {
            count: h.len(),
            p50: h.value_at_quantile(0.5) as f64 / 1e3,
            p90: h.value_at_quantile(0.9) as f64 / 1e3,
            p99: h.value_at_quantile(0.99) as f64 / 1e3,
            max: h.max() as f64 / 1e3,
            mean: h.mean() / 1e3,
        })
    }
}

/// [`ControlMetrics`] as plain numbers (what `--json` prints).
#[derive(Clone, Debug, Serialize)]
pub struct ControlReport {
    /// See [`ControlMetrics::steps`].
    pub steps: u64,
    /// See [`ControlMetrics::inferences`].
    pub inferences: u64,
    /// See [`ControlMetrics::chunks`].
    pub chunks: u64,
    /// See [`ControlMetrics::hold_chunks`].
    pub hold_chunks: u64,
    /// See [`ControlMetrics::deadline_misses`].
    pub deadline_misses: u64,
    /// See [`ControlMetrics::over_budget`].
    pub over_budget: u64,
    /// See [`ControlMetrics::errors`].
    pub errors: u64,
    /// See [`ControlMetrics::faults`].
    pub faults: u64,
    /// Launch to reply ready.
    pub inference_ms: Option<Percentiles>,
    /// The worker's own time per inference.
    pub worker_ms: Option<Percentiles>,
    /// Time inside `act`.
    pub act_ms: Option<Percentiles>,
    /// Between consecutive `act` calls.
    pub interval_ms: Option<Percentiles>,
    /// |interval − period|.
    pub jitter_ms: Option<Percentiles>,
    /// First `act` of an episode to its first policy action.
    pub time_to_first_action_ms: Option<Percentiles>,
}

/// The robot-side controller: one episode at a time on one worker session.
pub struct Controller {
    session: Session,
    info: PolicyInfo,
    opts: ControlOptions,
    current: Option<Current>,
    /// Rows executed from `current`.
    executed: usize,
    in_flight: Option<InFlight>,
    /// A finished inference waiting for the chunk boundary.
    ready: Option<InferReply>,
    last_action: Option<Vec<f32>>,
    episode_start: Option<Instant>,
    first_action_seen: bool,
    last_act: Option<Instant>,
    /// The latest failed inference, until taken.
    last_error: Option<Error>,
    /// An inference failed and no chunk has arrived since: hold steps are faults, and the
    /// relaunch does not block the loop (unless d = 0).
    fault_pending: bool,
    metrics: ControlMetrics,
}

impl Controller {
    /// A controller for one episode at a time on a new session of `worker`; refuses options the policy's chunk cannot serve.
    pub fn new(worker: &Arc<PolicyWorker>, opts: ControlOptions) -> Result<Controller> {
        let info = worker.info().clone();
        let (e, d, rows) = (opts.horizon, opts.delay, info.chunk_rows);
        if e == 0 {
            return Err(Error::Config("horizon E must be at least 1".into()));
        }
        if e > rows {
            return Err(Error::Config(format!(
                "horizon E = {e} exceeds the policy's chunk of {rows} actions"
            )));
        }
        if d > e {
            return Err(Error::Config(format!(
                "delay d = {d} exceeds the horizon E = {e} (need 0 ≤ d ≤ E)"
            )));
        }
        if (opts.skip_stale || opts.rtc) && d + e > rows {
            return Err(Error::Config(format!(
                "{} consumes rows [d, d + E) = [{d}, {}) but a chunk has {rows}",
                if opts.rtc { "RTC" } else { "skip_stale" },
                d + e
            )));
        }
        if opts.rtc && info.rtc.is_none() {
            return Err(Error::Config(
                "RTC needs a worker with RTC on (isolated mode, WorkerOptions::rtc)".into(),
            ));
        }
        if let HoldAction::Fixed(a) = &opts.on_miss {
            if a.len() != info.action_dim || a.iter().any(|v| !v.is_finite()) {
                return Err(Error::Config(format!(
                    "the fixed hold action needs {} finite values, got {}",
                    info.action_dim,
                    a.len()
                )));
            }
        }
        Ok(Controller {
            session: worker.session(opts.seed),
            info,
            opts,
            current: None,
            executed: 0,
            in_flight: None,
            ready: None,
            last_action: None,
            episode_start: None,
            first_action_seen: false,
            last_act: None,
            last_error: None,
            fault_pending: false,
            metrics: ControlMetrics::new(),
        })
    }

    /// What the worker says about its policy.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// The options in force.
    pub fn options(&self) -> &ControlOptions {
        &self.opts
    }

    /// Counters and latency histograms so far.
    pub fn metrics(&self) -> &ControlMetrics {
        &self.metrics
    }

    /// The latest failed inference's error (an unsafe chunk, a worker error), if not yet taken.
    /// `act` never returns these: it executes the hold action instead ([`ActionSource::Fault`]).
    pub fn take_error(&mut self) -> Option<Error> {
        self.last_error.take()
    }

    /// Whether an inference is running (launched, its reply not yet taken).
    pub fn in_flight(&self) -> bool {
        self.in_flight.is_some()
    }

    /// Takes a finished inference's reply if there is one (never blocks); returns whether a chunk
    /// now waits for the next boundary. An inference that failed reports its error here (and is
    /// not kept for [`Controller::take_error`]).
    pub fn poll_ready(&mut self) -> Result<bool> {
        self.poll()?;
        Ok(self.ready.is_some())
    }

    /// Whether the next `act` will launch an inference, i.e. reads its observation (a simulator
    /// may skip rendering otherwise and pass a stale one).
    pub fn needs_observation(&self) -> bool {
        let (e, d) = (self.opts.horizon, self.opts.delay);
        let boundary = self.current.is_none() || self.executed >= e;
        let idle = self.in_flight.is_none() && self.ready.is_none();
        (boundary && (idle || d == e)) || (d > 0 && self.executed == e - d && idle)
    }

    /// One control step: the action to execute now. Errors are the caller's (a bad observation
    /// or buffer; the schedule is untouched); a failed inference is not an error here but a
    /// finite hold action tagged [`ActionSource::Fault`].
    pub fn act(&mut self, obs: &Observation) -> Result<Action> {
        let mut values = vec![0.0; self.info.action_dim];
        let source = self.act_into(obs, &mut values)?;
        Ok(Action { values, source })
    }

    /// [`Controller::act`] into a caller's `[action_dim]` buffer.
    pub fn act_into(&mut self, obs: &Observation, out: &mut [f32]) -> Result<ActionSource> {
        if out.len() != self.info.action_dim {
            return Err(Error::Input(format!(
                "action buffer holds {} values, the policy has {} action dims",
                out.len(),
                self.info.action_dim
            )));
        }
        self.validate(obs)?;
        let now = Instant::now();
        if let Some(prev) = self.last_act.replace(now) {
            let dt = now - prev;
            self.metrics.interval_us.saturating_record(micros(dt));
            if let Some(p) = self.opts.period {
                let dev = dt.abs_diff(p);
                self.metrics.jitter_us.saturating_record(micros(dev));
            }
        }
        self.episode_start.get_or_insert(now);
        self.metrics.steps += 1;
        let r = self.step(obs, out);
        self.metrics.act_us.saturating_record(micros(now.elapsed()));
        if let Ok(src) = r {
            self.last_action = Some(out.to_vec());
            if src == ActionSource::Policy && !self.first_action_seen {
                self.first_action_seen = true;
                let t = self.episode_start.expect("set above").elapsed();
                self.metrics.first_action_us.saturating_record(micros(t));
            }
        }
        r
    }

    /// Ends the episode: drops the chunk and any in-flight result, resets the policy's stream
    /// (waits for the worker to take the reset, i.e. for an in-flight inference to end).
    pub fn reset(&mut self) -> Result<()> {
        self.in_flight = None;
        self.ready = None;
        self.current = None;
        self.executed = 0;
        self.last_action = None;
        self.episode_start = None;
        self.first_action_seen = false;
        self.last_act = None;
        self.last_error = None;
        self.fault_pending = false;
        self.session.reset().wait()
    }

    /// Rejects what the policy would reject, before it can disturb the schedule.
    fn validate(&self, obs: &Observation) -> Result<()> {
        crate::model::check_state_and_tokens(self.info.state_dim, self.info.vocab_size, obs)
    }

    fn launch(&mut self, obs: &Observation) {
        self.metrics.inferences += 1;
        let mut req = InferRequest::new(obs.clone());
        req.rtc = self.leftover();
        self.in_flight = Some(InFlight {
            pending: self.session.infer(req),
            launched: Instant::now(),
        });
    }

    /// With RTC: the current chunk's rows not yet executed, as the next inference's leftover
    /// (LeRobot's `ActionQueue.get_left_over`). None before the first chunk or for a hold chunk.
    fn leftover(&self) -> Option<RtcInputs> {
        let cur = self
            .current
            .as_ref()
            .filter(|c| self.opts.rtc && !c.reply.hold)?;
        let r = &cur.reply;
        let from = (cur.offset + self.executed).min(r.rows);
        Some(RtcInputs {
            leftover: r.actions[from * r.action_dim..].to_vec(),
            inference_delay: self.opts.delay,
            execution_horizon: None,
        })
    }

    fn finish(&mut self, r: Result<InferReply>, launched: Instant) -> Result<()> {
        match r {
            Ok(reply) => {
                let lat = reply.finished.saturating_duration_since(launched);
                self.metrics.inference_us.saturating_record(micros(lat));
                if let Some(p) = self.opts.period {
                    let d = self.opts.delay as u32;
                    if d > 0 && lat > p * d {
                        self.metrics.over_budget += 1;
                    }
                }
                self.metrics
                    .worker_us
                    .saturating_record(micros(reply.infer));
                self.ready = Some(reply);
                Ok(())
            }
            Err(e) => {
                self.metrics.errors += 1;
                Err(e)
            }
        }
    }

    /// [`Controller::poll`] for `act`: a failure is kept, not returned.
    fn poll_or_fault(&mut self) {
        if let Err(e) = self.poll() {
            self.fault(e);
        }
    }

    fn fault(&mut self, e: Error) {
        self.fault_pending = true;
        self.last_error = Some(e);
    }

    /// Moves a finished in-flight inference to `ready` (errors surface here, once).
    fn poll(&mut self) -> Result<()> {
        if let Some(f) = &mut self.in_flight {
            if let Some(r) = f.pending.try_take() {
                let launched = f.launched;
                self.in_flight = None;
                self.finish(r, launched)?;
            }
        }
        Ok(())
    }

    fn wait_in_flight(&mut self) -> Result<()> {
        if let Some(f) = self.in_flight.take() {
            let r = f.pending.wait();
            self.finish(r, f.launched)?;
        }
        Ok(())
    }

    fn step(&mut self, obs: &Observation, out: &mut [f32]) -> Result<ActionSource> {
        let (e, d) = (self.opts.horizon, self.opts.delay);
        self.poll_or_fault();
        if self.current.is_none() || self.executed >= e {
            let idle = self.in_flight.is_none() && self.ready.is_none();
            if idle {
                // Nothing running: launch now (episode start, d = 0, after a failure) and wait,
                // unless a failure is being recovered from at d ≥ 1: then the loop holds
                // instead of blocking, and the new chunk is taken at a later step.
                self.launch(obs);
            }
            let waited = (idle && !self.fault_pending) || d == 0;
            if waited {
                if let Err(err) = self.wait_in_flight() {
                    self.fault(err);
                }
            }
            match self.ready.take() {
                Some(reply) => self.promote(reply, waited),
                None => {
                    self.hold_into(obs, out);
                    if self.fault_pending {
                        self.metrics.faults += 1;
                        return Ok(ActionSource::Fault);
                    }
                    self.metrics.deadline_misses += 1;
                    return Ok(ActionSource::DeadlineMiss);
                }
            }
        }
        if d > 0 && self.executed == e - d && self.in_flight.is_none() && self.ready.is_none() {
            self.launch(obs);
        }
        let cur = self.current.as_ref().expect("promoted above");
        out.copy_from_slice(cur.reply.row(cur.offset + self.executed));
        self.executed += 1;
        Ok(if cur.reply.hold {
            ActionSource::ColdHold
        } else {
            ActionSource::Policy
        })
    }

    /// Makes `reply` the current chunk; `waited`: the loop blocked on it (no delay to skip).
    fn promote(&mut self, reply: InferReply, waited: bool) {
        self.fault_pending = false;
        if reply.hold {
            self.metrics.hold_chunks += 1;
        } else {
            self.metrics.chunks += 1;
        }
        let offset = if self.opts.skip_stale || (self.opts.rtc && !waited) {
            self.opts.delay
        } else {
            0
        };
        self.current = Some(Current { reply, offset });
        self.executed = 0;
    }

    /// The hold action, known finite: a validated fixed action, the last executed one (from a
    /// checked chunk), or before any action the policy's own cold-start hold for `obs`.
    fn hold_into(&self, obs: &Observation, out: &mut [f32]) {
        match (&self.opts.on_miss, &self.last_action) {
            (HoldAction::Fixed(a), _) => out.copy_from_slice(a),
            (HoldAction::Last, Some(a)) => out.copy_from_slice(a),
            (HoldAction::Last, None) => match self.info.cold_start {
                ColdStartHold::ZeroDelta => out.fill(0.0),
                // The (validated, finite) state in action space, as the cold start holds it.
                ColdStartHold::CurrentState => {
                    for (i, o) in out.iter_mut().enumerate() {
                        *o = obs.state.get(i).copied().unwrap_or(0.0);
                    }
                }
            },
        }
        // Belt and braces: nothing above can be non-finite, and nothing non-finite leaves here.
        if out.iter().any(|v| !v.is_finite()) {
            out.fill(0.0);
        }
    }
}
