//! Flow step and Gaussian RNG vs their CPU twins: both modes, both noise sources, padding slots,
//! shapes that are not multiples of the 4-element Philox block, exact slot movement, per-tick
//! state rewritten under a fixed dispatch, and the noise's statistics.

mod common;
use common::{gpu, F32_TOL};
use flashvla::kernels::flow::{
    flow_step, flow_step_ref, gaussian, gaussian_ref, philox4x32_10, philox_bits, FlowMode,
    FlowState, FlowStateBuffer, FlowStep, Noise,
};
use flashvla::util::{assert_close, SplitMix};
use flashvla::Tensor;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Euler,
    Philox,
    Buffer,
}

fn gpu_mode(kind: Kind, noise: &Tensor) -> FlowMode<&Tensor> {
    match kind {
        Kind::Euler => FlowMode::Euler,
        Kind::Philox => FlowMode::Shift(Noise::Philox),
        Kind::Buffer => FlowMode::Shift(Noise::Buffer(noise)),
    }
}

fn cpu_mode(kind: Kind, noise: &[f32]) -> FlowMode<&[f32]> {
    match kind {
        Kind::Euler => FlowMode::Euler,
        Kind::Philox => FlowMode::Shift(Noise::Philox),
        Kind::Buffer => FlowMode::Shift(Noise::Buffer(noise)),
    }
}

/// One step at `[n·c, a]` against the twin. Outputs start as NaN so an unwritten element fails.
fn check_step(
    n: usize,
    c: usize,
    a: usize,
    kind: Kind,
    pop: bool,
    n_valid: u32,
    rng: &mut SplitMix,
) {
    let g = gpu();
    let len = n * c * a;
    let x = rng.vec(len, 1.0);
    let v = rng.vec(len, 1.0);
    let delta = rng.vec(n, 0.5);
    let noise = rng.vec(c * a, 1.0);
    let state = FlowState::new(rng.next_u64(), rng.next_u64() as u32, n_valid);
    let xt = g.upload(&x, &[n * c, a]).unwrap();
    let vt = g.upload(&v, &[n * c, a]).unwrap();
    let dt = g.upload(&delta, &[n]).unwrap();
    let nt = g.upload(&noise, &[c, a]).unwrap();
    let out = g.upload(&vec![f32::NAN; len], &[n * c, a]).unwrap();
    let popped = g.upload(&vec![f32::NAN; c * a], &[c, a]).unwrap();
    let sb = FlowStateBuffer::new(g, &state);
    let d = flow_step(
        g,
        &FlowStep {
            x_in: &xt,
            v: &vt,
            delta: &dt,
            x_out: &out,
            popped: pop.then_some(&popped),
            n_slots: n,
            mode: gpu_mode(kind, &nt),
            state: &sb,
        },
    )
    .unwrap();
    g.run(&[&d]).unwrap();
    let (want, want_pop) = flow_step_ref(&x, &v, &delta, n, cpu_mode(kind, &noise), &state);
    let what = format!("flow {kind:?} N={n} C={c} A={a} n_valid={n_valid} pop={pop}");
    assert_close(&what, &g.read(&out).unwrap(), &want, F32_TOL, F32_TOL);
    if pop {
        assert_close(
            &format!("{what} popped"),
            &g.read(&popped).unwrap(),
            &want_pop,
            F32_TOL,
            F32_TOL,
        );
    }
}

#[test]
fn step_matches_twin_in_every_mode_and_awkward_shape() {
    let mut rng = SplitMix::new(11);
    for kind in [Kind::Euler, Kind::Philox, Kind::Buffer] {
        for pop in [false, true] {
            for (n, c, a) in [(3, 5, 7), (4, 10, 32), (1, 3, 4), (1, 1, 1), (5, 2, 3)] {
                // Full buffer, one padding slot, only slot 0 valid, and all padding.
                let mut valid = vec![n as u32, n as u32 - 1, 1, 0];
                valid.sort_unstable_by(|a, b| b.cmp(a));
                valid.dedup();
                for n_valid in valid {
                    check_step(n, c, a, kind, pop, n_valid, &mut rng);
                }
            }
        }
    }
}

#[test]
fn shift_moves_each_slot_down_by_exactly_one() {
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
    // delta = 0 makes y_i = x_i exactly (also under a fused multiply-add), so slots compare bitwise.
    let zero = g.zeros(&[n]).unwrap();
    let out = g.zeros(&[n * c, a]).unwrap();
    let popped = g.zeros(&[c, a]).unwrap();
    let sb = FlowStateBuffer::new(g, &FlowState::new(5, 1, n as u32));
    let step = |mode| FlowStep {
        x_in: &xt,
        v: &vt,
        delta: &zero,
        x_out: &out,
        popped: Some(&popped),
        n_slots: n,
        mode,
        state: &sb,
    };
    let d = flow_step(g, &step(FlowMode::Shift(Noise::Buffer(&nt)))).unwrap();
    g.run(&[&d]).unwrap();
    let got = g.read(&out).unwrap();
    for i in 0..n - 1 {
        assert_eq!(
            got[i * s..(i + 1) * s],
            x[(i + 1) * s..(i + 2) * s],
            "slot {i}"
        );
    }
    assert_eq!(got[(n - 1) * s..], noise[..], "tail slot");
    assert_eq!(g.read(&popped).unwrap(), x[..s], "popped slot 0");

    // Euler with delta = 0 is the identity, slot for slot.
    let d = flow_step(g, &step(FlowMode::Euler)).unwrap();
    g.run(&[&d]).unwrap();
    assert_eq!(g.read(&out).unwrap(), x);
    assert_eq!(g.read(&popped).unwrap(), x[..s]);

    // Padding: with 2 valid slots, the shift leaves slot 0 = x_1 and zeros up to the noise slot.
    sb.write(g, &FlowState::new(5, 1, 2));
    let d = flow_step(g, &step(FlowMode::Shift(Noise::Buffer(&nt)))).unwrap();
    g.run(&[&d]).unwrap();
    let got = g.read(&out).unwrap();
    assert_eq!(got[..s], x[s..2 * s]);
    assert!(got[s..(n - 1) * s].iter().all(|&z| z == 0.0));
    assert_eq!(got[(n - 1) * s..], noise[..]);
}

#[test]
fn philox_bits_are_bit_exact() {
    let g = gpu();
    let len = 4 * 1000 + 3;
    let out = g.upload_u32(&vec![0; len], &[len]).unwrap();
    // seed 0, tick 0: block 0 is Random123's all-zero known answer.
    let sb = FlowStateBuffer::new(g, &FlowState::new(0, 0, 0));
    let d = philox_bits(g, &out, &sb).unwrap();
    g.run(&[&d]).unwrap();
    assert_eq!(
        g.read_u32(&out).unwrap()[..4],
        [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
    );
    for state in [
        FlowState::new(0xdead_beef_0123_4567, 9, 0),
        FlowState::new(u64::MAX, u32::MAX, 0),
    ] {
        sb.write(g, &state);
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
        let got = gpu_noise(len, &FlowState::new(seed, tick, 0));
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
    let base = FlowState::new(0x0000_0001_0000_0001, 3, 0);
    let a = gpu_noise(len, &base);
    assert_eq!(
        a,
        gpu_noise(len, &base),
        "same (seed, tick) must repeat exactly"
    );
    for other in [
        FlowState::new(0x0000_0001_0000_0002, 3, 0), // low seed word
        FlowState::new(0x0000_0002_0000_0001, 3, 0), // high seed word
        FlowState::new(0x0000_0001_0000_0001, 4, 0), // tick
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
    let z = gpu_noise(n, &FlowState::new(2024, 1, 0));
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

/// A streaming plan: two dispatches built once (a→b, b→a) sharing one state buffer; each tick
/// only rewrites the state. The noise must follow the tick, and every tick must match the twin.
#[test]
fn rewriting_the_state_drives_a_fixed_ping_pong_plan() {
    let g = gpu();
    let (n, c, a) = (3, 4, 6);
    let (len, s) = (n * c * a, c * a);
    let mut rng = SplitMix::new(13);
    let seed = 0xfeed_f00d;
    let v = rng.vec(len, 1.0);
    let delta = [0.1, 0.2, 0.3];
    let bufs = [g.zeros(&[n * c, a]).unwrap(), g.zeros(&[n * c, a]).unwrap()];
    let vt = g.upload(&v, &[n * c, a]).unwrap();
    let dt = g.upload(&delta, &[n]).unwrap();
    let popped = g.zeros(&[c, a]).unwrap();
    // The initial buffer uses tick 0; steps count from 1 so no slot repeats.
    let sb = FlowStateBuffer::new(g, &FlowState::new(seed, 0, n as u32));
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
                    mode: FlowMode::Shift(Noise::Philox),
                    state: &sb,
                },
            )
            .unwrap()
        })
        .collect();
    let mut tails = Vec::new();
    for tick in 1..=4u32 {
        // The last tick shrinks the valid region, which the same dispatch must also honour.
        let state = FlowState::new(seed, tick, if tick == 4 { 1 } else { n as u32 });
        sb.write(g, &state);
        let i = (tick as usize - 1) % 2;
        g.run(&[&plan[i]]).unwrap();
        let (want, want_pop) =
            flow_step_ref(&x, &v, &delta, n, FlowMode::Shift(Noise::Philox), &state);
        let got = g.read(&bufs[1 - i]).unwrap();
        assert_close(&format!("tick {tick}"), &got, &want, F32_TOL, F32_TOL);
        assert_close(
            &format!("tick {tick} popped"),
            &g.read(&popped).unwrap(),
            &want_pop,
            F32_TOL,
            F32_TOL,
        );
        tails.push(got[(n - 1) * s..].to_vec());
        x = want;
    }
    for (i, t) in tails.iter().enumerate().skip(1) {
        assert_ne!(t, &tails[i - 1], "tick {} reused tick {}'s noise", i + 1, i);
    }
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
    let sb = FlowStateBuffer::new(g, &FlowState::new(1, 1, n as u32));
    let ok = FlowStep {
        x_in: &x,
        v: &v,
        delta: &delta,
        x_out: &out,
        popped: None,
        n_slots: n,
        mode: FlowMode::Shift(Noise::Buffer(&noise)),
        state: &sb,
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

    // The runtime stays usable after errors.
    g.run(&[&flow_step(g, &ok).unwrap()]).unwrap();
}
