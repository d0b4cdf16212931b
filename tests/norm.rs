//! Norm kernels vs their CPU twin: RMS (Llama/Gemma), LayerNorm with bias, FiLM/adaRMS modulation.

mod common;
use common::{gpu, F32_TOL};
use flashvla::kernels::norm::*;
use flashvla::util::{assert_close, SplitMix};

fn run(
    m: usize,
    d: usize,
    kind: NormKind,
    wm: WeightMode,
    bias: bool,
    modulate: bool,
    rng: &mut SplitMix,
) {
    let g = gpu();
    // An offset mean makes LayerNorm's centring matter.
    let x: Vec<f32> = rng.vec(m * d, 2.0).iter().map(|v| v + 0.7).collect();
    let w = rng.vec(d, 1.0);
    let b = rng.vec(d, 1.0);
    let n_levels = 4;
    let stride = 3 * d + 1;
    let table = rng.vec(n_levels * stride, 0.5);
    // Include an out-of-range level: it must clamp to the last row, not read garbage.
    let levels: Vec<u32> = (0..m)
        .map(|i| if i == 1 { 99 } else { (i % n_levels) as u32 })
        .collect();
    let xt = g.upload(&x, &[m, d]).unwrap();
    let out = g.zeros(&[m, d]).unwrap();
    let wt = g.upload(&w, &[d]).unwrap();
    let bt = g.upload(&b, &[d]).unwrap();
    let tt = g.upload(&table, &[n_levels, stride]).unwrap();
    let lt = g.upload_u32(&levels, &[m]).unwrap();
    let eps = if wm == WeightMode::OnePlus {
        GEMMA_EPS
    } else {
        LLAMA_EPS
    };
    let modulation = modulate.then_some(Modulation {
        table: &tt,
        levels: &lt,
        row_stride: stride,
        scale_offset: d + 1,
        shift_offset: 0,
    });
    let dsp = norm(
        g,
        &Norm {
            x: &xt,
            out: &out,
            kind,
            weight_mode: wm,
            weight: (wm != WeightMode::None).then_some(&wt),
            bias: bias.then_some(&bt),
            modulation,
            eps,
        },
    )
    .unwrap();
    g.run(&[&dsp]).unwrap();
    let got = g.read(&out).unwrap();
    let want = norm_ref(
        &x,
        d,
        kind,
        wm,
        (wm != WeightMode::None).then_some(&w[..]),
        bias.then_some(&b[..]),
        modulate.then_some(ModulationCpu {
            table: &table,
            levels: &levels,
            row_stride: stride,
            scale_offset: d + 1,
            shift_offset: 0,
        }),
        eps,
    );
    assert_close(
        &format!("norm {kind:?} {wm:?} bias={bias} mod={modulate} {m}x{d}"),
        &got,
        &want,
        F32_TOL,
        F32_TOL,
    );
}

#[test]
fn all_variants_match_twin() {
    let mut rng = SplitMix::new(11);
    for kind in [NormKind::Rms, NormKind::Layer] {
        for wm in [WeightMode::None, WeightMode::Plain, WeightMode::OnePlus] {
            for bias in [false, true] {
                for modulate in [false, true] {
                    run(5, 70, kind, wm, bias, modulate, &mut rng);
                }
            }
        }
    }
}

#[test]
fn model_widths_and_awkward_sizes() {
    let mut rng = SplitMix::new(12);
    for d in [1, 3, 63, 65, 720, 1024, 1152, 2048] {
        run(
            3,
            d,
            NormKind::Rms,
            WeightMode::OnePlus,
            false,
            d % 2 == 0,
            &mut rng,
        );
        run(
            2,
            d,
            NormKind::Layer,
            WeightMode::Plain,
            true,
            false,
            &mut rng,
        );
    }
}

#[test]
fn bad_launches_are_errors() {
    let g = gpu();
    let x = g.zeros(&[2, 8]).unwrap();
    let out = g.zeros(&[2, 7]).unwrap();
    let e = norm(
        g,
        &Norm {
            x: &x,
            out: &out,
            kind: NormKind::Rms,
            weight_mode: WeightMode::None,
            weight: None,
            bias: None,
            modulation: None,
            eps: 1e-6,
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("norm") && e.contains("[2, 7]"), "{e}");
    let out = g.zeros(&[2, 8]).unwrap();
    let w = g.zeros(&[9]).unwrap();
    let e = norm(
        g,
        &Norm {
            x: &x,
            out: &out,
            kind: NormKind::Rms,
            weight_mode: WeightMode::Plain,
            weight: Some(&w),
            bias: None,
            modulation: None,
            eps: 1e-6,
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("weight") && e.contains("[9]"), "{e}");
    let e = norm(
        g,
        &Norm {
            x: &x,
            out: &out,
            kind: NormKind::Rms,
            weight_mode: WeightMode::None,
            weight: None,
            bias: None,
            modulation: None,
            eps: 0.0,
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("eps"), "{e}");
    let ok = norm(
        g,
        &Norm {
            x: &x,
            out: &out,
            kind: NormKind::Rms,
            weight_mode: WeightMode::None,
            weight: None,
            bias: None,
            modulation: None,
            eps: 1e-6,
        },
    )
    .unwrap();
    g.run(&[&ok]).unwrap();
}
