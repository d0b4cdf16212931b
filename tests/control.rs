//! The async controller's schedule (horizon E, delay d, skip_stale, RTC's leftover, deadline
//! misses, cold start, reset, errors) against a scripted worker whose replies say which observation they came from,
//! and the real demo policy through the worker against a directly driven `Streamer`.

use flashvla::control::worker::{
    Backend, DecodeMode, InferReply, InferRequest, PolicyInfo, PolicySource, PolicyWorker,
    RtcInputs, SessionId, Sessions, WorkerOptions,
};
use flashvla::control::{ActionSource, ControlOptions, Controller, HoldAction};
use flashvla::model::rtc::RtcConfig;
use flashvla::model::Observation;
use flashvla::{Error, Result};
use flashvla::{Policy, StreamOptions};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

const ROWS: usize = 8;
const DIM: usize = 2;

/// Replies with a chunk whose row r is `[100·obs + r, −1]`, where obs = `state[0]` of the
/// observation it was launched with. The first `cold` inferences after a reset are hold chunks
/// (rows `[−7, −7]`). With a gate, each inference waits for one permit.
struct Scripted {
    cold: u64,
    gate: Option<mpsc::Receiver<()>>,
    count: u64,
    launched: Arc<Mutex<Vec<f32>>>,
    rtc: Arc<Mutex<Vec<Option<RtcInputs>>>>,
}

impl Sessions for Scripted {
    fn infer(&mut self, _id: SessionId, _seed: u64, req: &InferRequest) -> Result<InferReply> {
        if let Some(g) = &self.gate {
            g.recv().map_err(|_| Error::Worker("gate closed".into()))?;
        }
        let id = req.obs.state[0];
        self.launched.lock().unwrap().push(id);
        self.rtc.lock().unwrap().push(req.rtc.clone());
        if req.obs.state[1] < 0.0 {
            return Err(Error::Input(format!(
                "scripted failure for observation {id}"
            )));
        }
        self.count += 1;
        let hold = self.count <= self.cold;
        let actions = (0..ROWS)
            .flat_map(|r| {
                if hold {
                    [-7.0, -7.0]
                } else {
                    [100.0 * id + r as f32, -1.0]
                }
            })
            .collect();
        Ok(InferReply {
            actions,
            rows: ROWS,
            action_dim: DIM,
            hold,
            index: self.count,
            infer: Duration::from_micros(10),
            finished: Instant::now(),
        })
    }
    fn reset(&mut self, _id: SessionId) -> Result<()> {
        self.count = 0;
        Ok(())
    }
    fn close(&mut self, _id: SessionId) {}
}

fn info() -> PolicyInfo {
    PolicyInfo::custom("scripted", ROWS, DIM, 2)
}

struct Rig {
    worker: Arc<PolicyWorker>,
    permits: Option<mpsc::Sender<()>>,
    launched: Arc<Mutex<Vec<f32>>>,
    /// Each inference's RTC inputs, in launch order.
    rtc: Arc<Mutex<Vec<Option<RtcInputs>>>>,
}

fn rig(cold: u64, gated: bool) -> Rig {
    rig_with(info(), cold, gated)
}

fn rig_with(info: PolicyInfo, cold: u64, gated: bool) -> Rig {
    let launched = Arc::new(Mutex::new(Vec::new()));
    let rtc = Arc::new(Mutex::new(Vec::new()));
    let (tx, rx) = mpsc::channel();
    let (l, r) = (Arc::clone(&launched), Arc::clone(&rtc));
    let gate = gated.then_some(rx);
    let worker = PolicyWorker::spawn_custom(info, move || Scripted {
        cold,
        gate,
        count: 0,
        launched: l,
        rtc: r,
    })
    .unwrap();
    Rig {
        worker,
        permits: gated.then_some(tx),
        launched,
        rtc,
    }
}

fn obs(id: usize) -> Observation {
    Observation {
        images: Vec::new(),
        tokens: vec![1, 2, 3],
        state: vec![id as f32, 0.0],
    }
}

/// Waits until the in-flight inference (if any) has finished: a GPU fast enough for the budget.
fn settle(c: &mut Controller) {
    let t = Instant::now();
    while c.in_flight() {
        c.poll_ready().unwrap();
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "inference never finished"
        );
        std::thread::sleep(Duration::from_micros(200));
    }
}

#[test]
fn synchronous_d0_launches_at_every_boundary_with_that_steps_observation() {
    let r = rig(0, false);
    let mut c = Controller::new(&r.worker, ControlOptions::new(3, 0)).unwrap();
    for s in 0..10 {
        let a = c.act(&obs(s)).unwrap();
        let launch = s / 3 * 3;
        assert_eq!(a.source, ActionSource::Policy);
        assert_eq!(
            a.values,
            vec![(100 * launch + s % 3) as f32, -1.0],
            "step {s}"
        );
    }
    assert_eq!(*r.launched.lock().unwrap(), vec![0.0, 3.0, 6.0, 9.0]);
    let m = c.metrics();
    assert_eq!((m.deadline_misses, m.chunks, m.inferences), (0, 4, 4));
}

#[test]
fn delay_launches_at_e_minus_d_and_swaps_after_e_actions() {
    for (e, d) in [(4, 1), (4, 2), (5, 5), (1, 1), (3, 1)] {
        let r = rig(0, false);
        let mut c = Controller::new(&r.worker, ControlOptions::new(e, d)).unwrap();
        for s in 0..4 * e + 3 {
            settle(&mut c);
            let a = c.act(&obs(s)).unwrap();
            // Chunk k ≥ 1 covers steps k·E … k·E + E − 1 and was launched d steps before.
            let k = s / e;
            let launch = if k == 0 { 0 } else { k * e - d };
            assert_eq!(a.source, ActionSource::Policy, "E={e} d={d} step {s}");
            assert_eq!(
                a.values[0],
                (100 * launch + s % e) as f32,
                "E={e} d={d} step {s}"
            );
        }
        let launched: Vec<usize> = r
            .launched
            .lock()
            .unwrap()
            .iter()
            .map(|&x| x as usize)
            .collect();
        // The episode's first launch is at step 0; chunk k's at k·E − d (d = E: step 0 again).
        let want: Vec<usize> = std::iter::once(0)
            .chain((1..).map(|k| k * e - d))
            .take(launched.len())
            .collect();
        assert_eq!(launched, want, "E={e} d={d}");
        assert!(launched.len() >= 4, "E={e} d={d}: {launched:?}");
        assert_eq!(c.metrics().deadline_misses, 0);
    }
}

#[test]
fn skip_stale_consumes_rows_d_to_d_plus_e() {
    let (e, d) = (4, 2);
    let r = rig(0, false);
    let mut o = ControlOptions::new(e, d);
    o.skip_stale = true;
    let mut c = Controller::new(&r.worker, o).unwrap();
    for s in 0..3 * e {
        settle(&mut c);
        let a = c.act(&obs(s)).unwrap();
        let k = s / e;
        let launch = if k == 0 { 0 } else { k * e - d };
        assert_eq!(a.values[0], (100 * launch + d + s % e) as f32, "step {s}");
    }
    // d + E must fit in the chunk.
    let mut o = ControlOptions::new(6, 3);
    o.skip_stale = true;
    assert!(matches!(
        Controller::new(&r.worker, o),
        Err(Error::Config(_))
    ));
}

/// RTC: every launch after the first sends the current chunk's rows not yet executed as the
/// leftover with delay d. The first chunk was waited for and runs from row 0 (launch 1, at step
/// E − d, gets its rows from E − d); later chunks run from row d, so their leftovers start at E.
#[test]
fn rtc_sends_the_leftover_and_consumes_rows_d_to_d_plus_e() {
    let (e, d) = (4, 2);
    let mut with_rtc = info();
    with_rtc.rtc = Some(RtcConfig::default());
    let r = rig_with(with_rtc, 0, false);
    let mut o = ControlOptions::new(e, d);
    o.rtc = true;
    let mut c = Controller::new(&r.worker, o).unwrap();
    for s in 0..3 * e {
        settle(&mut c);
        let a = c.act(&obs(s)).unwrap();
        let k = s / e;
        let (launch, offset) = if k == 0 { (0, 0) } else { (k * e - d, d) };
        assert_eq!(
            a.values[0],
            (100 * launch + offset + s % e) as f32,
            "step {s}"
        );
    }
    settle(&mut c);
    let rtc = r.rtc.lock().unwrap().clone();
    let launched = r.launched.lock().unwrap().clone();
    assert!(rtc.len() >= 3, "{rtc:?}");
    assert_eq!(
        rtc[0], None,
        "the episode's first inference has no leftover"
    );
    for (i, inputs) in rtc.iter().enumerate().skip(1) {
        let inputs = inputs.as_ref().expect("a leftover after the first chunk");
        assert_eq!(inputs.inference_delay, d);
        assert_eq!(inputs.execution_horizon, None);
        // The previous chunk (launched at launched[i - 1]) from row E: rows E..ROWS.
        let prev = launched[i - 1];
        let from = if i == 1 { e - d } else { e };
        let want: Vec<f32> = (from..ROWS)
            .flat_map(|r| [100.0 * prev + r as f32, -1.0])
            .collect();
        assert_eq!(inputs.leftover, want, "launch {i}");
    }
    // RTC needs a worker with RTC on, and d + E within the chunk.
    let plain = rig(0, false);
    let mut o = ControlOptions::new(e, d);
    o.rtc = true;
    let err = Controller::new(&plain.worker, o.clone()).err().unwrap();
    assert!(err.to_string().contains("RTC needs a worker"), "{err}");
    let mut o = ControlOptions::new(6, 3);
    o.rtc = true;
    assert!(matches!(
        Controller::new(&r.worker, o),
        Err(Error::Config(_))
    ));
}

#[test]
fn a_late_chunk_is_a_deadline_miss_that_holds_and_recovers() {
    for hold in [HoldAction::Last, HoldAction::Fixed(vec![0.5, 0.25])] {
        let r = rig(0, true);
        let permits = r.permits.as_ref().unwrap();
        let mut o = ControlOptions::new(2, 1);
        o.on_miss = hold.clone();
        let mut c = Controller::new(&r.worker, o).unwrap();
        permits.send(()).unwrap(); // the episode's first, synchronous inference
        assert_eq!(c.act(&obs(0)).unwrap().values, vec![0.0, -1.0]);
        // Step 1 launches observation 1 (E − d = 1) and executes row 1.
        assert_eq!(c.act(&obs(1)).unwrap().values, vec![1.0, -1.0]);
        assert!(c.in_flight());
        let t = Instant::now();
        for s in 2..5 {
            let a = c.act(&obs(s)).unwrap();
            assert_eq!(a.source, ActionSource::DeadlineMiss);
            let want = match &hold {
                HoldAction::Last => vec![1.0, -1.0],
                HoldAction::Fixed(v) => v.clone(),
            };
            assert_eq!(a.values, want);
        }
        // The control step did not wait for the stuck inference.
        assert!(t.elapsed() < Duration::from_secs(2));
        assert_eq!(c.metrics().deadline_misses, 3);
        permits.send(()).unwrap();
        settle(&mut c);
        let a = c.act(&obs(5)).unwrap();
        assert_eq!((a.source, a.values[0]), (ActionSource::Policy, 100.0));
        assert_eq!(*r.launched.lock().unwrap(), vec![0.0, 1.0]);
    }
}

#[test]
fn cold_start_inferences_become_hold_chunks_of_e_actions() {
    let (e, cold) = (3, 2);
    let r = rig(cold, false);
    let mut c = Controller::new(&r.worker, ControlOptions::new(e, 1)).unwrap();
    let mut sources = Vec::new();
    for s in 0..(cold as usize + 2) * e {
        settle(&mut c);
        let a = c.act(&obs(s)).unwrap();
        if a.source == ActionSource::ColdHold {
            assert_eq!(a.values, vec![-7.0, -7.0]);
        }
        sources.push(a.source);
    }
    let holds = sources
        .iter()
        .take_while(|&&s| s == ActionSource::ColdHold)
        .count();
    assert_eq!(holds, cold as usize * e);
    assert!(sources[holds..].iter().all(|&s| s == ActionSource::Policy));
    assert_eq!(c.metrics().hold_chunks, cold);
    assert_eq!(c.metrics().first_action_us.len(), 1);
}

#[test]
fn reset_starts_a_new_episode() {
    let r = rig(1, false);
    let mut c = Controller::new(&r.worker, ControlOptions::new(2, 1)).unwrap();
    for s in 0..6 {
        settle(&mut c);
        c.act(&obs(s)).unwrap();
    }
    c.reset().unwrap();
    // A fresh episode: launched synchronously with this observation, cold again.
    let a = c.act(&obs(40)).unwrap();
    assert_eq!(a.source, ActionSource::ColdHold);
    assert_eq!(*r.launched.lock().unwrap().last().unwrap(), 40.0);
    settle(&mut c);
    c.act(&obs(41)).unwrap();
    settle(&mut c);
    let a = c.act(&obs(42)).unwrap();
    assert_eq!((a.source, a.values[0]), (ActionSource::Policy, 4100.0));
}

#[test]
fn bad_options_and_bad_observations_are_errors_and_the_controller_stays_usable() {
    let r = rig(0, false);
    for (e, d) in [(0, 0), (ROWS + 1, 0), (3, 4)] {
        let err = Controller::new(&r.worker, ControlOptions::new(e, d)).err();
        assert!(
            matches!(err, Some(Error::Config(_))),
            "E={e} d={d}: {err:?}"
        );
    }
    let mut o = ControlOptions::new(2, 1);
    o.on_miss = HoldAction::Fixed(vec![0.0; DIM + 1]);
    assert!(matches!(
        Controller::new(&r.worker, o),
        Err(Error::Config(_))
    ));

    let mut c = Controller::new(&r.worker, ControlOptions::new(2, 1)).unwrap();
    let nan = Observation {
        images: Vec::new(),
        tokens: vec![1],
        state: vec![f32::NAN, 0.0],
    };
    let e = c.act(&nan).unwrap_err().to_string();
    assert!(e.contains("state[0] is NaN"), "{e}");
    let short = Observation {
        images: Vec::new(),
        tokens: vec![1],
        state: vec![1.0],
    };
    assert!(c.act(&short).unwrap_err().to_string().contains("expects 2"));
    let oov = Observation {
        images: Vec::new(),
        tokens: vec![999],
        state: vec![1.0, 0.0],
    };
    assert!(c.act(&oov).unwrap_err().to_string().contains("vocabulary"));
    assert!(c.act_into(&obs(0), &mut [0.0; 5]).is_err());
    // None of that disturbed the schedule.
    assert_eq!(c.act(&obs(3)).unwrap().values, vec![300.0, -1.0]);
    assert_eq!(c.metrics().inferences, 1);
}

#[test]
fn a_failed_inference_reports_once_then_the_loop_recovers() {
    let r = rig(0, false);
    let mut c = Controller::new(&r.worker, ControlOptions::new(2, 1)).unwrap();
    c.act(&obs(0)).unwrap();
    // Step 1 launches with an observation the scripted policy rejects.
    let poisoned = Observation {
        images: Vec::new(),
        tokens: vec![1],
        state: vec![1.0, -1.0],
    };
    c.act(&poisoned).unwrap();
    settle_err(&mut c);
    // The failure surfaced once; with nothing running the next boundary launches synchronously.
    let a = c.act(&obs(2)).unwrap();
    assert_eq!((a.source, a.values[0]), (ActionSource::Policy, 200.0));
    assert_eq!(c.metrics().errors, 1);
}

fn settle_err(c: &mut Controller) {
    let t = Instant::now();
    loop {
        match c.poll_ready() {
            Err(e) => {
                assert!(e.to_string().contains("scripted failure"), "{e}");
                return;
            }
            Ok(_) => assert!(t.elapsed() < Duration::from_secs(10)),
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

#[test]
fn worker_that_cannot_load_reports_the_reason() {
    let err = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir("/nonexistent/flashvla-policy".into()),
        Backend::Cpu,
    ))
    .err()
    .expect("loading a missing checkpoint fails");
    assert!(err.to_string().contains("nonexistent"), "{err}");
}

/// The demo policy through worker + controller equals the same policy's `Streamer` fed the
/// observations the schedule launched with, chunk for chunk (GPU backend, lavapipe in CI).
#[test]
fn demo_policy_through_the_controller_matches_a_direct_streamer() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
    let worker = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(dir.into()),
        Backend::Gpu,
    ))
    .unwrap();
    let info = worker.info().clone();
    assert_eq!(info.mode, DecodeMode::Streaming);
    let (e, d) = (4, 1);
    let mut o = ControlOptions::new(e, d);
    o.seed = 11;
    let mut c = Controller::new(&worker, o).unwrap();
    let demo_obs = |s: usize| Observation {
        images: Vec::new(),
        tokens: vec![3, 10, 17, (s % 200) as u32],
        state: (0..info.state_dim)
            .map(|i| (0.3 * s as f32 + i as f32).sin())
            .collect(),
    };
    let steps = (info.cold_inferences + 3) * e;
    let mut got = Vec::new();
    for s in 0..steps {
        settle(&mut c);
        got.push(c.act(&demo_obs(s)).unwrap());
    }
    assert_eq!(c.metrics().deadline_misses, 0);

    let gpu = std::sync::Arc::new(flashvla::Gpu::from_env().unwrap());
    let policy = Policy::load_on(&gpu, dir).unwrap();
    let mut st = policy.streamer(StreamOptions { seed: 11 }).unwrap();
    for (k, chunk_start) in (0..steps).step_by(e).enumerate() {
        let launch = if k == 0 { 0 } else { chunk_start - d };
        st.observe(&demo_obs(launch)).unwrap();
        let step = st.step().unwrap();
        for r in 0..e {
            let a = &got[chunk_start + r];
            assert_eq!(
                a.source == ActionSource::ColdHold,
                step.is_hold(),
                "chunk {k} row {r}"
            );
            let want = &step.actions()[r];
            for (x, y) in a.values.iter().zip(want) {
                assert!((x - y).abs() <= 1e-5, "chunk {k} row {r}: {x} vs {y}");
            }
        }
    }
}

/// Stock decoding through the worker: every inference is a whole chunk from pure noise, equal to
/// `decode_isolated` with the session's seed plus its inference count; and the session limit.
#[test]
fn isolated_sessions_and_the_session_limit() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
    let mut o = WorkerOptions::new(PolicySource::Dir(dir.into()), Backend::Cpu);
    o.mode = Some(DecodeMode::Isolated);
    o.max_sessions = 1;
    let worker = PolicyWorker::spawn(o).unwrap();
    assert_eq!(worker.info().cold_inferences, 0);
    let policy = Policy::load_cpu(dir).unwrap();
    let s = worker.session(5);
    let ob = Observation {
        images: Vec::new(),
        tokens: vec![4, 8, 15],
        state: vec![0.25; 8],
    };
    for k in 0..2u64 {
        let r = s.infer(InferRequest::new(ob.clone())).wait().unwrap();
        assert!(!r.hold);
        assert_eq!(r.rows, policy.config().isolated.chunk_size);
        let want = policy.decode_isolated(&ob, None, 5 + k).unwrap().concat();
        assert_eq!(r.actions, want, "inference {k}");
    }
    let second = worker.session(6);
    let req = InferRequest::new(ob.clone());
    let e = second.infer(req.clone()).wait().unwrap_err().to_string();
    assert!(e.contains("too many open sessions (1)"), "{e}");
    drop(s);
    assert!(second.infer(req).wait().is_ok());
}

struct Panicky;
impl Sessions for Panicky {
    fn infer(&mut self, _: SessionId, _: u64, req: &InferRequest) -> Result<InferReply> {
        if req.obs.state[0] > 0.0 {
            panic!("scripted bug");
        }
        Ok(InferReply {
            actions: vec![0.0; ROWS * DIM],
            rows: ROWS,
            action_dim: DIM,
            hold: false,
            index: 1,
            infer: Duration::ZERO,
            finished: Instant::now(),
        })
    }
    fn reset(&mut self, _: SessionId) -> Result<()> {
        Ok(())
    }
    fn close(&mut self, _: SessionId) {}
}

#[test]
fn a_panicking_inference_fails_its_request_not_the_worker() {
    let worker = PolicyWorker::spawn_custom(info(), || Panicky).unwrap();
    let s = worker.session(0);
    let req = |x: f32| {
        InferRequest::new(Observation {
            images: Vec::new(),
            tokens: vec![1],
            state: vec![x, 0.0],
        })
    };
    let e = s.infer(req(1.0)).wait().unwrap_err().to_string();
    assert!(e.contains("panicked (scripted bug)"), "{e}");
    assert!(s.infer(req(0.0)).wait().is_ok());
}
