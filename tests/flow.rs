//! Flow step and Gaussian RNG vs their CPU twins: every runtime step mode (euler, shift, cold) on
//! every noise source, the runtime pop flag, padding slots, shapes that are not multiples of the
//! 4-element Philox block, exact slot movement, one fixed ping-pong plan driven through a cold
//! start into the steady state by rewriting the state alone, and the noise's statistics.

mod common;
use common::{gpu, F32_TOL};
use flashvla::kernels::flow::{
    flow_step, flow_step_ref, gaussian, gaussian_ref, philox4x32_10, philox_bits, FlowMode,
    FlowState, FlowStateBuffer, FlowStep, Noise, StepMode,
};
use flashvla::util::{assert_close, SplitMix};
use flashvla::Tensor;

/// The dispatch's build-time noise source.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Source {
    None,
    Philox,
    Buffer,
}

fn gpu_mode(src: Source, noise: &Tensor) -> FlowMode<&Tensor> {
    match src {
        Source::None => FlowMode::Euler,
        Source::Philox => FlowMode::Shift(Noise::Philox),
        Source::Buffer => FlowMode::Shift(Noise::Buffer(noise)),
    }
}

fn cpu_mode(src: Source, noise: &[f32]) -> FlowMode<&[f32]> {
    match src {
        Source::None => FlowMode::Euler,
        Source::Philox => FlowMode::Shift(Noise::Philox),
        Source::Buffer => FlowMode::Shift(Noise::Buffer(noise)),
    }
}

const MODES: [StepMode; 3] = [StepMode::Euler, StepMode::Shift, StepMode::Cold];

/// One step at `[n·c, a]` against the twin, for each state in `states`, all through one dispatch
/// (the state is rewritten between runs). Outputs are reset to NaN before every run so an
/// unwritten element fails; with the pop flag clear, `popped` must stay NaN.
fn check_steps(
    (n, c, a): (usize, usize, usize),
    src: Source,
    bind_popped: bool,
    guided: bool,
    states: &[FlowState],
    rng: &mut SplitMix,
) {
    let g = gpu();
    let len = n * c * a;
    let x = rng.vec(len, 1.0);
    let v = rng.vec(len, 1.0);
    let delta = rng.vec(n, 0.5);
    let noise = rng.vec(c * a, 1.0);
    let xt = g.upload(&x, &[n * c, a]).unwrap();
    let vt = g.upload(&v, &[n * c, a]).unwrap();
    let dt = g.upload(&delta, &[n]).unwrap();
    let nt = g.upload(&noise, &[c, a]).unwrap();
    let out = g.zeros(&[n * c, a]).unwrap();
    let popped = g.zeros(&[c, a]).unwrap();
    // RTC guide: a target near x's scale, weights in [0, 1] (some exactly 0 and 1).
    let mut guide = rng.vec(len, 1.0);
    guide.extend((0..len).map(|i| match i % 5 {
        0 => 0.0,
        1 => 1.0,
        _ => (rng.next_u64() % 1000) as f32 / 1000.0,
    }));
    let gt = g.upload(&guide, &[2, n * c, a]).unwrap();
    let sb = FlowStateBuffer::new(g, &states[0]);
    let d = flow_step(
        g,
        &FlowStep {
            x_in: &xt,
            v: &vt,
            delta: &dt,
            x_out: &out,
            popped: bind_popped.then_some(&popped),
            n_slots: n,
            mode: gpu_mode(src, &nt),
            state: &sb,
            guide: guided.then_some(&gt),
        },
    )
    .unwrap();
    for state in states {
        sb.write(g, state).unwrap();
        g.write(&out, &vec![f32::NAN; len]).unwrap();
        g.write(&popped, &vec![f32::NAN; c * a]).unwrap();
        g.run(&[&d]).unwrap();
        let (want, want_pop) = flow_step_ref(
            &x,
            &v,
            &delta,
            n,
            cpu_mode(src, &noise),
            state,
            guided.then_some(&guide[..]),
        );
        let what = format!(
            "flow {:?} src={src:?} N={n} C={c} A={a} n_valid={} pop={} bound={bind_popped} \
             guide={guided} g={} t={}",
            state.step_mode().unwrap(),
            state.n_valid,
            state.pop,
            state.guidance,
            state.guide_time
        );
        assert_close(&what, &g.read(&out).unwrap(), &want, F32_TOL, F32_TOL);
        assert_eq!(want_pop.is_empty(), !state.pops(), "{what}: twin's popped");
        let got_pop = g.read(&popped).unwrap();
        if bind_popped && state.pops() {
            assert_close(
                &format!("{what} popped"),
                &got_pop,
                &want_pop,
                F32_TOL,
                F32_TOL,
            );
        } else {
            assert!(got_pop.iter().all(|z| z.is_nan()), "{what}: popped written");
        }
    }
}

#[test]
fn step_matches_twin_in_every_mode_and_awkward_shape() {
    let mut rng = SplitMix::new(11);
    for src in [Source::None, Source::Philox, Source::Buffer] {
        for bind_popped in [false, true] {
            for (n, c, a) in [(3, 5, 7), (4, 10, 32), (1, 3, 4), (1, 1, 1), (5, 2, 3)] {
                let mut states = Vec::new();
                for (k, mode) in MODES.into_iter().enumerate() {
                    // Cold: every n_valid from 0 (fresh slot 0) to N+1 (no fresh slot). Otherwise
                    // full buffer, one padding slot, only slot 0 valid, and all padding.
                    let valid: Vec<u32> = if mode == StepMode::Cold {
                        (0..=n as u32 + 1).collect()
                    } else {
                        vec![n as u32, n as u32 - 1, 1, 0]
                    };
                    for (i, n_valid) in valid.into_iter().enumerate() {
                        let tick = rng.next_u64() as u32;
                        let pop = (i + k) % 2 == 0;
                        states.push(FlowState::with(rng.next_u64(), tick, n_valid, mode, pop));
                    }
                }
                check_steps((n, c, a), src, bind_popped, false, &states, &mut rng);
            }
        }
    }
}

/// RTC guidance: a dispatch with a guide bound, against the twin, at the isolated decoder's
/// shape (one slot, Euler) and at awkward multi-slot shapes in every mode; g = 0 must be the
/// plain step, and a dispatch without a guide ignores the state's guidance.
#[test]
fn guided_step_matches_twin() {
    let mut rng = SplitMix::new(23);
    for (n, c, a) in [(1, 6, 8), (1, 7, 3), (1, 1, 1), (3, 5, 7), (2, 50, 32)] {
        let mut states = Vec::new();
        for mode in MODES {
            for (t, gw) in [(1.0, 10.0), (0.6666667, 3.7), (0.1, 0.05), (0.5, 0.0)] {
                let pop = rng.next_u64().is_multiple_of(2);
                let state = FlowState::with(rng.next_u64(), 3, n as u32, mode, pop);
                states.push(state.guided(t, gw));
            }
        }
        check_steps((n, c, a), Source::None, true, true, &states, &mut rng);
        check_steps((n, c, a), Source::Philox, false, false, &states, &mut rng);
    }
    // g = 0 with a guide bound is bit-for-bit the unguided twin.
    let (x, v, delta) = (rng.vec(12, 1.0), rng.vec(12, 1.0), [0.25]);
    let guide = rng.vec(24, 1.0);
    let plain = FlowState::euler(1, 1, 1);
    let with = flow_step_ref(&x, &v, &delta, 1, FlowMode::Euler, &plain, Some(&guide));
    let without = flow_step_ref(&x, &v, &delta, 1, FlowMode::Euler, &plain, None);
    assert_eq!(with, without);
}

#[test]
fn state_constructors_pick_mode_and_pop() {
    let s = FlowState::new(9, 7, 4);
    assert_eq!(s, FlowState::steady(9, 7, 4));
    assert_eq!((s.step_mode().unwrap(), s.pops()), (StepMode::Shift, true));
    let c = FlowState::cold(9, 7, 2);
    assert_eq!((c.step_mode().unwrap(), c.pops()), (StepMode::Cold, false));
    let e = FlowState::euler(9, 7, 2);
    assert_eq!((e.step_mode().unwrap(), e.pops()), (StepMode::Euler, false));
    assert!(e.with_pop(true).pops());
    assert_eq!(
        FlowState::with(9, 7, 2, StepMode::Cold, false),
        c,
        "with() is the general constructor"
    );
    assert_eq!(std::mem::size_of::<FlowState>() % 16, 0);
}

/// Exact slot movement with delta = 0 (y_i = x_i exactly, also under a fused multiply-add), all
/// modes through one dispatch.
#[test]
fn modes_move_slots_exactly() {
    let g = gpu();
    let (n, c, a) = (4, 3, 5);
    let s = c * a;
    let mut rng = SplitMix::new(12);
    let x = rng.vec(n * s, 1.0);
    let v = rng.vec(n * s, 1.0);
    let noise = rng.vec(s, 1.0);
    let xt = g.upload(&x, &[n * c, a]).unwrap();
    let vt = g.upload(&v, &[n * c, a]).unwrap();
    let nt = g.upload(&noise, &[c, a]).unwrap();
    let zero = g.zeros(&[n]).unwrap();
    let out = g.zeros(&[n * c, a]).unwrap();
    let popped = g.zeros(&[c, a]).unwrap();
    let sb = FlowStateBuffer::new(g, &FlowState::steady(5, 1, n as u32));
    let step = |mode| FlowStep {
        x_in: &xt,
        v: &vt,
        delta: &zero,
        x_out: &out,
        popped: Some(&popped),
        n_slots: n,
        mode,
        state: &sb,
        guide: None,
    };
    let d = flow_step(g, &step(FlowMode::Shift(Noise::Buffer(&nt)))).unwrap();
    let run = |state: FlowState| {
        sb.write(g, &state).unwrap();
        g.write(&popped, &vec![f32::NAN; s]).unwrap();
        g.run(&[&d]).unwrap();
        (g.read(&out).unwrap(), g.read(&popped).unwrap())
    };

    // Shift: slot i ← x_{i+1}, tail ← noise, popped ← x_0.
    let (got, pop) = run(FlowState::steady(5, 1, n as u32));
    for i in 0..n - 1 {
        assert_eq!(
            got[i * s..(i + 1) * s],
            x[(i + 1) * s..(i + 2) * s],
            "slot {i}"
        );
    }
    assert_eq!(got[(n - 1) * s..], noise[..], "tail slot");
    assert_eq!(pop, x[..s], "popped slot 0");

    // Euler with delta = 0 is the identity, slot for slot; pop on here too.
    let (got, pop) = run(FlowState::euler(5, 1, n as u32).with_pop(true));
    assert_eq!(got, x);
    assert_eq!(pop, x[..s]);

    // Shift padding: with 2 valid slots, slot 0 = x_1 and zeros up to the noise slot.
    let (got, pop) = run(FlowState::steady(5, 1, 2));
    assert_eq!(got[..s], x[s..2 * s]);
    assert!(got[s..(n - 1) * s].iter().all(|&z| z == 0.0));
    assert_eq!(got[(n - 1) * s..], noise[..]);
    assert_eq!(pop, x[..s]);

    // Cold: slots < n_valid keep x, slot n_valid gets the noise, later slots are 0, no pop.
    for n_valid in 0..=n {
        let (got, pop) = run(FlowState::cold(5, 1, n_valid as u32));
        for i in 0..n {
            let slot = &got[i * s..(i + 1) * s];
            if i < n_valid {
                assert_eq!(
                    slot,
                    &x[i * s..(i + 1) * s],
                    "cold n_valid={n_valid} slot {i}"
                );
            } else if i == n_valid {
                assert_eq!(slot, &noise[..], "cold n_valid={n_valid}: fresh slot {i}");
            } else {
                assert!(
                    slot.iter().all(|&z| z == 0.0),
                    "cold n_valid={n_valid} slot {i}"
                );
            }
        }
        assert!(
            pop.iter().all(|z| z.is_nan()),
            "cold n_valid={n_valid} popped"
        );
    }
}

/// COLD's fresh slot `n_valid` and SHIFT's tail slot hold the same Philox values for one state,
/// bit for bit, and those are the first C·A values of `gaussian` at that (seed, tick).
#[test]
fn cold_and_shift_draw_the_same_philox_slot() {
    let g = gpu();
    let (n, c, a) = (5, 3, 7);
    let s = c * a;
    let mut rng = SplitMix::new(14);
    let x = g.upload(&rng.vec(n * s, 1.0), &[n * c, a]).unwrap();
    let v = g.upload(&rng.vec(n * s, 1.0), &[n * c, a]).unwrap();
    let delta = g.upload(&rng.vec(n, 0.5), &[n]).unwrap();
    let out = g.zeros(&[n * c, a]).unwrap();
    let (seed, tick) = (0xabcd_0123_4567_89ef, 31);
    let sb = FlowStateBuffer::new(g, &FlowState::steady(seed, tick, n as u32));
    let d = flow_step(
        g,
        &FlowStep {
            x_in: &x,
            v: &v,
            delta: &delta,
            x_out: &out,
            popped: None,
            n_slots: n,
            mode: FlowMode::Shift(Noise::Philox),
            state: &sb,
            guide: None,
        },
    )
    .unwrap();
    g.run(&[&d]).unwrap();
    let tail = g.read(&out).unwrap()[(n - 1) * s..].to_vec();
    let want = gpu_noise(s, &FlowState::steady(seed, tick, 0));
    assert_eq!(tail, want, "shift tail vs gaussian");
    assert_close(
        "shift tail vs twin",
        &tail,
        &gaussian_ref(seed, tick, s),
        F32_TOL,
        F32_TOL,
    );
    for n_valid in 0..n {
        sb.write(g, &FlowState::cold(seed, tick, n_valid as u32))
            .unwrap();
        g.run(&[&d]).unwrap();
        let got = g.read(&out).unwrap();
        assert_eq!(
            got[n_valid * s..(n_valid + 1) * s],
            tail[..],
            "cold n_valid={n_valid}"
        );
        assert!(got[(n_valid + 1) * s..].iter().all(|&z| z == 0.0));
    }
}

/// A streaming plan: two dispatches built once (a→b, b→a) sharing one state buffer, driven through
/// a whole cold start (COLD, n_valid = 1 .. N−1, no pop) and then steady ticks (SHIFT, pop) —
/// each tick only rewrites the state. Every tick must match the twin, and the noise follow the tick.
fn drive_plan(src: Source) {
    let g = gpu();
    let (n, c, a) = (4, 3, 5); // S = 15: not a multiple of the Philox block
    let (len, s) = (n * c * a, c * a);
    let mut rng = SplitMix::new(13);
    let seed = 0xfeed_f00d;
    let v = rng.vec(len, 1.0);
    let delta = [0.1, 0.2, 0.3, 0.4];
    let noise = rng.vec(s, 1.0);
    let bufs = [g.zeros(&[n * c, a]).unwrap(), g.zeros(&[n * c, a]).unwrap()];
    let vt = g.upload(&v, &[n * c, a]).unwrap();
    let dt = g.upload(&delta, &[n]).unwrap();
    let nt = g.upload(&noise, &[c, a]).unwrap();
    let popped = g.zeros(&[c, a]).unwrap();
    // The initial buffer uses tick 0 (only slot 0 is valid at the first cold tick); steps count
    // from 1 so no slot repeats.
    let sb = FlowStateBuffer::new(g, &FlowState::cold(seed, 0, 1));
    g.run(&[&gaussian(g, &bufs[0], &sb).unwrap()]).unwrap();
    let mut x = gaussian_ref(seed, 0, len);
    let plan: Vec<_> = (0..2)
        .map(|i| {
            flow_step(
                g,
                &FlowStep {
                    x_in: &bufs[i],
                    v: &vt,
                    delta: &dt,
                    x_out: &bufs[1 - i],
                    popped: Some(&popped),
                    n_slots: n,
                    mode: gpu_mode(src, &nt),
                    state: &sb,
                    guide: None,
                },
            )
            .unwrap()
        })
        .collect();
    g.write(&popped, &vec![f32::NAN; s]).unwrap();
    let steady_ticks = 4;
    let mut tails = Vec::new();
    for tick in 1..n as u32 + steady_ticks {
        let cold = tick < n as u32;
        let state = if cold {
            FlowState::cold(seed, tick, tick)
        } else if tick == n as u32 + steady_ticks - 1 {
            // The last tick shrinks the valid region, which the same dispatch must also honour.
            FlowState::steady(seed, tick, 1)
        } else {
            FlowState::steady(seed, tick, n as u32)
        };
        sb.write(g, &state).unwrap();
        let i = (tick as usize - 1) % 2;
        g.write(&bufs[1 - i], &vec![f32::NAN; len]).unwrap();
        g.run(&[&plan[i]]).unwrap();
        let (want, want_pop) =
            flow_step_ref(&x, &v, &delta, n, cpu_mode(src, &noise), &state, None);
        let got = g.read(&bufs[1 - i]).unwrap();
        let what = format!("{src:?} tick {tick} {state:?}");
        assert_close(&what, &got, &want, F32_TOL, F32_TOL);
        let got_pop = g.read(&popped).unwrap();
        let fresh = if cold { tick as usize } else { n - 1 };
        if cold {
            assert!(
                got_pop.iter().all(|z| z.is_nan()),
                "{what}: popped during cold start"
            );
            assert!(
                got[(fresh + 1) * s..].iter().all(|&z| z == 0.0),
                "{what}: padding"
            );
        } else {
            assert_close(
                &format!("{what} popped"),
                &got_pop,
                &want_pop,
                F32_TOL,
                F32_TOL,
            );
        }
        if tick == n as u32 - 1 {
            // The cold start has filled the buffer: no slot is padding any more.
            for k in 0..n {
                assert!(
                    got[k * s..(k + 1) * s].iter().any(|&z| z != 0.0),
                    "{what}: slot {k}"
                );
            }
        }
        tails.push(got[fresh * s..(fresh + 1) * s].to_vec());
        x = want;
    }
    for (i, t) in tails.iter().enumerate().skip(1) {
        if src == Source::Philox {
            assert_ne!(t, &tails[i - 1], "tick {} reused tick {}'s noise", i + 1, i);
        } else {
            assert_eq!(t, &noise, "tick {}: fresh slot is the noise buffer", i + 1);
        }
    }
}

#[test]
fn one_plan_runs_the_cold_start_then_the_steady_state() {
    drive_plan(Source::Philox);
    drive_plan(Source::Buffer);
}

#[test]
fn philox_bits_are_bit_exact() {
    let g = gpu();
    let len = 4 * 1000 + 3;
    let out = g.upload_u32(&vec![0; len], &[len]).unwrap();
    // seed 0, tick 0: block 0 is Random123's all-zero known answer.
    let sb = FlowStateBuffer::new(g, &FlowState::steady(0, 0, 0));
    let d = philox_bits(g, &out, &sb).unwrap();
    g.run(&[&d]).unwrap();
    assert_eq!(
        g.read_u32(&out).unwrap()[..4],
        [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
    );
    for state in [
        FlowState::steady(0xdead_beef_0123_4567, 9, 0),
        FlowState::steady(u64::MAX, u32::MAX, 0),
    ] {
        sb.write(g, &state).unwrap();
        g.run(&[&d]).unwrap();
        let want: Vec<u32> = (0..len.div_ceil(4))
            .flat_map(|b| philox4x32_10([b as u32, state.tick, 0, 0], state.key))
            .take(len)
            .collect();
        assert_eq!(g.read_u32(&out).unwrap(), want, "{state:?}");
    }
}

fn gpu_noise(len: usize, state: &FlowState) -> Vec<f32> {
    let g = gpu();
    let out = g.zeros(&[len]).unwrap();
    let d = gaussian(g, &out, &FlowStateBuffer::new(g, state)).unwrap();
    g.run(&[&d]).unwrap();
    g.read(&out).unwrap()
}

/// Not bit-exact: the twin evaluates Box–Muller in f64, the GPU in f32 with its own log/sin/cos
/// (WGSL only bounds their error), so values agree to a few ULPs of r ≤ 5.8.
#[test]
fn gaussian_matches_twin() {
    for (seed, tick, len) in [(1u64, 0u32, 100_003usize), (0x1234_5678_9abc_def0, 77, 7)] {
        let got = gpu_noise(len, &FlowState::steady(seed, tick, 0));
        let want = gaussian_ref(seed, tick, len);
        assert_close(
            &format!("gaussian seed={seed:#x} tick={tick}"),
            &got,
            &want,
            F32_TOL,
            F32_TOL,
        );
    }
}

#[test]
fn same_key_repeats_and_any_key_word_changes_the_noise() {
    let len = 4096;
    let base = FlowState::steady(0x0000_0001_0000_0001, 3, 0);
    let a = gpu_noise(len, &base);
    assert_eq!(
        a,
        gpu_noise(len, &base),
        "same (seed, tick) must repeat exactly"
    );
    for other in [
        FlowState::steady(0x0000_0001_0000_0002, 3, 0), // low seed word
        FlowState::steady(0x0000_0002_0000_0001, 3, 0), // high seed word
        FlowState::steady(0x0000_0001_0000_0001, 4, 0), // tick
    ] {
        let b = gpu_noise(len, &other);
        let equal = a.iter().zip(&b).filter(|(x, y)| x == y).count();
        assert!(
            equal < len / 100,
            "{other:?}: {equal} of {len} values unchanged"
        );
    }
}

#[test]
fn gaussian_statistics_on_a_million_samples() {
    let n = 1_000_000;
    let z = gpu_noise(n, &FlowState::steady(2024, 1, 0));
    let nf = n as f64;
    let moment = |k: i32| z.iter().map(|&v| (v as f64).powi(k)).sum::<f64>() / nf;
    let (mean, m2, m4) = (moment(1), moment(2), moment(4));
    let var = m2 - mean * mean;
    // 5 standard errors of each estimator under N(0, 1): var(z) = 1, var(z²) = 2, var(z⁴) = 96.
    assert!(mean.abs() < 5.0 / nf.sqrt(), "mean {mean}");
    assert!(
        (var - 1.0).abs() < 5.0 * (2.0 / nf).sqrt(),
        "variance {var}"
    );
    assert!(
        (m4 - 3.0).abs() < 5.0 * (96.0 / nf).sqrt(),
        "fourth moment {m4}"
    );
    let p3 = 0.002_699_796;
    let tail = z.iter().filter(|v| v.abs() > 3.0).count() as f64 / nf;
    assert!(
        (tail - p3).abs() < 5.0 * (p3 * (1.0 - p3) / nf).sqrt(),
        "P(|z| > 3) = {tail}"
    );
    let neg = z.iter().filter(|&&v| v < 0.0).count() as f64 / nf;
    assert!(
        (neg - 0.5).abs() < 5.0 * 0.5 / nf.sqrt(),
        "P(z < 0) = {neg}"
    );
    // Neighbours share a Philox block (and pairs a Box–Muller draw) yet must be uncorrelated.
    let lag1 = z.windows(2).map(|w| (w[0] * w[1]) as f64).sum::<f64>() / (nf - 1.0);
    assert!(lag1.abs() < 5.0 / nf.sqrt(), "lag-1 correlation {lag1}");
    assert!(z.iter().all(|v| v.is_finite() && v.abs() < 5.8));
}

#[test]
fn bad_launches_are_errors_naming_the_kernel() {
    let g = gpu();
    let (n, c, a) = (3, 2, 4);
    let x = g.zeros(&[n * c, a]).unwrap();
    let v = g.zeros(&[n * c, a]).unwrap();
    let out = g.zeros(&[n * c, a]).unwrap();
    let delta = g.zeros(&[n]).unwrap();
    let noise = g.zeros(&[c, a]).unwrap();
    let sb = FlowStateBuffer::new(g, &FlowState::steady(1, 1, n as u32));
    let ok = FlowStep {
        x_in: &x,
        v: &v,
        delta: &delta,
        x_out: &out,
        popped: None,
        n_slots: n,
        mode: FlowMode::Shift(Noise::Buffer(&noise)),
        state: &sb,
        guide: None,
    };
    let err = |step: FlowStep| -> String {
        let e = flow_step(g, &step)
            .err()
            .expect("launch must fail")
            .to_string();
        assert!(e.contains("flow"), "{e}");
        e
    };
    let e = err(FlowStep { x_out: &x, ..ok });
    assert!(e.contains("x_out") && e.contains("x_in"), "{e}");
    let e = err(FlowStep {
        popped: Some(&noise),
        ..ok
    });
    assert!(e.contains("popped") && e.contains("noise"), "{e}");
    let v_bad = g.zeros(&[n * c, a + 1]).unwrap();
    let e = err(FlowStep { v: &v_bad, ..ok });
    assert!(
        e.contains("v ") && e.contains("[6, 5]") && e.contains("[6, 4]"),
        "{e}"
    );
    let delta_bad = g.zeros(&[n + 1]).unwrap();
    let e = err(FlowStep {
        delta: &delta_bad,
        ..ok
    });
    assert!(e.contains("delta") && e.contains("[4]"), "{e}");
    let noise_bad = g.zeros(&[c + 1, a]).unwrap();
    let e = err(FlowStep {
        mode: FlowMode::Shift(Noise::Buffer(&noise_bad)),
        ..ok
    });
    assert!(e.contains("noise") && e.contains("[3, 4]"), "{e}");
    let e = err(FlowStep { n_slots: 0, ..ok });
    assert!(e.contains("N=0"), "{e}");
    let e = err(FlowStep { n_slots: 4, ..ok });
    assert!(e.contains("[6, 4]") && e.contains("N=4"), "{e}");
    let empty = g.zeros(&[n * c, 0]).unwrap();
    let e = err(FlowStep { x_in: &empty, ..ok });
    assert!(e.contains("[6, 0]"), "{e}");
    let popped_bad = g.zeros(&[c, a + 1]).unwrap();
    let e = err(FlowStep {
        popped: Some(&popped_bad),
        ..ok
    });
    assert!(e.contains("popped") && e.contains("[2, 5]"), "{e}");
    let e = err(FlowStep {
        guide: Some(&noise),
        ..ok
    });
    assert!(e.contains("guide") && e.contains("[2, 6, 4]"), "{e}");

    let u = g.upload_u32(&[0; 8], &[8]).unwrap();
    let e = gaussian(g, &u, &sb).err().unwrap().to_string();
    assert!(e.contains("flow") && e.contains("f32"), "{e}");
    let e = philox_bits(g, &x, &sb).err().unwrap().to_string();
    assert!(e.contains("flow") && e.contains("u32"), "{e}");
    let e = gaussian(g, &g.zeros(&[0]).unwrap(), &sb)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("flow") && e.contains("[0]"), "{e}");

    // Bad states: refused on upload and on rewrite (the buffer keeps its previous state).
    let mut bad_mode = FlowState::cold(1, 1, 1);
    bad_mode.mode = 3;
    let e = FlowStateBuffer::try_new(g, &bad_mode)
        .err()
        .expect("mode 3 must be refused")
        .to_string();
    assert!(e.contains("flow") && e.contains("mode 3"), "{e}");
    let e = sb.write(g, &bad_mode).err().unwrap().to_string();
    assert!(e.contains("flow") && e.contains("mode"), "{e}");
    let mut bad_pop = FlowState::steady(1, 1, 1);
    bad_pop.pop = 2;
    let e = sb.write(g, &bad_pop).err().unwrap().to_string();
    assert!(e.contains("flow") && e.contains("pop"), "{e}");
    let bad_guidance = FlowState::euler(1, 1, 1).guided(0.5, f32::NAN);
    let e = sb.write(g, &bad_guidance).err().unwrap().to_string();
    assert!(e.contains("flow") && e.contains("guidance"), "{e}");
    assert!(
        std::panic::catch_unwind(|| flow_step_ref(
            &[0.0; 3],
            &[0.0; 3],
            &[0.0],
            1,
            FlowMode::Euler,
            &bad_pop,
            None
        ))
        .is_err(),
        "the twin refuses a bad state"
    );

    // The runtime stays usable after errors.
    g.run(&[&flow_step(g, &ok).unwrap()]).unwrap();
}
