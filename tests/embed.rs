//! Embed kernels vs their CPU twins: the flow-time embedding (against the f64 reference), the
//! token gather for every table dtype (and out-of-range ids), im2col (plus an end-to-end check that
//! im2col + linear is a naive stride-p conv2d) and the Idefics3 pixel shuffle.

mod common;
use common::{gpu, F32_TOL};
use flashvla::kernels::embed::{
    check_ids, gather, gather_ref, im2col, im2col_ref, pixel_shuffle, pixel_shuffle_ref,
    time_embedding, time_embedding_ref, TimeFreqTable, MAX_PERIOD, MIN_PERIOD,
};
use flashvla::kernels::linear::{linear, Epilogue, Linear, LinearPath};
use flashvla::util::{assert_close, SplitMix};
use flashvla::{DType, WeightStorage};

fn gpu_time_embedding(t: &[f32], dim: usize) -> Vec<f32> {
    let g = gpu();
    let table = TimeFreqTable::new(g, dim, MIN_PERIOD, MAX_PERIOD).unwrap();
    let tt = g.upload(t, &[t.len()]).unwrap();
    let out = g.zeros(&[t.len(), dim]).unwrap();
    let d = time_embedding(g, &tt, &table, &out).unwrap();
    g.run(&[&d]).unwrap();
    g.read(&out).unwrap()
}

#[test]
fn time_embedding_matches_the_f64_reference() {
    let mut rng = SplitMix::new(21);
    // The flow-matching range [0, 1]: its ends, tenths, the grids of N-step Euler integration, and
    // random values.
    let mut t: Vec<f32> = vec![0.0, 1.0];
    t.extend((0..=10).map(|k| 0.1 * k as f32));
    for n in [3, 7, 10, 50] {
        t.extend((1..n).map(|i| i as f32 / n as f32));
    }
    t.extend((0..16).map(|_| rng.uniform(0.0, 1.0)));
    // The phase reduction does not depend on t ≤ 1.
    t.extend([-1.0, 2.5, 10.0]);
    for dim in [720, 1024, 6, 4, 2] {
        let got = gpu_time_embedding(&t, dim);
        let want = time_embedding_ref(&t, dim, MIN_PERIOD, MAX_PERIOD);
        assert_close(
            &format!("time embedding D={dim}"),
            &got,
            &want,
            F32_TOL,
            F32_TOL,
        );
    }
}

#[test]
fn time_embedding_reference_has_the_known_values() {
    use std::f64::consts::PI;
    // D = 4: periods 4e-3 and 4; at t = 0.25 the phases are 125π and π/8.
    let e = time_embedding_ref(&[0.25], 4, MIN_PERIOD, MAX_PERIOD);
    let want = [0.0, (PI / 8.0).sin(), -1.0, (PI / 8.0).cos()];
    for (a, b) in e.iter().zip(want) {
        assert!((*a as f64 - b).abs() < 1e-6, "{e:?} vs {want:?}");
    }
    // D = 2: one frequency, the shortest period (linspace(0, 1, 1) = [0]).
    let e = time_embedding_ref(&[0.001], 2, MIN_PERIOD, MAX_PERIOD);
    assert!((e[0] - 1.0).abs() < 1e-6 && e[1].abs() < 1e-6, "{e:?}");
}

fn dtypes() -> Vec<DType> {
    let mut v = vec![DType::F32, DType::Bf16];
    if gpu().caps().f16 {
        v.push(DType::F16);
    }
    v
}

/// The accumulating gather (image tokens added into a prefix): out += table[id]·scale, and ids
/// past the table add nothing.
#[test]
fn gather_accumulates_onto_existing_rows() {
    let g = gpu();
    let mut rng = SplitMix::new(23);
    let (vocab, dim) = (9, 21);
    let table = rng.vec(vocab * dim, 1.0);
    let ids: Vec<u32> = vec![u32::MAX, 3, 0, 8, u32::MAX, 2];
    let base = rng.vec(ids.len() * dim, 1.0);
    let tt = g.upload(&table, &[vocab, dim]).unwrap();
    let it = g.upload_u32(&ids, &[ids.len()]).unwrap();
    let out = g.upload(&base, &[ids.len(), dim]).unwrap();
    let d = flashvla::kernels::embed::gather_into(g, &it, &tt, 1.5, &out, true).unwrap();
    g.run(&[&d]).unwrap();
    let add = gather_ref(&ids, &table, dim, 1.5);
    let want: Vec<f32> = base.iter().zip(&add).map(|(a, b)| a + b).collect();
    assert_close("gather +=", &g.read(&out).unwrap(), &want, F32_TOL, F32_TOL);
}

#[test]
fn gather_every_dtype_and_out_of_range_ids() {
    let g = gpu();
    let mut rng = SplitMix::new(22);
    // Rows past 8 and texture rows of texels (300 × 64 bf16 = 2400 texels): both storages' indexing.
    for (vocab, dim) in [(50, 37), (300, 64), (7, 1)] {
        for (dtype, storage) in dtypes()
            .into_iter()
            .flat_map(|d| [(d, WeightStorage::Buffer), (d, WeightStorage::Texture)])
        {
            let table = rng.vec(vocab * dim, 1.0);
            let mut ids: Vec<u32> = (0..29).map(|_| rng.below(vocab) as u32).collect();
            ids.extend([0, vocab as u32 - 1, vocab as u32, u32::MAX]);
            let scale = (dim as f32).sqrt();
            let tt = g
                .upload_weight_as(&table, &[vocab, dim], dtype, storage)
                .unwrap();
            let it = g.upload_u32(&ids, &[ids.len()]).unwrap();
            let out = g
                .upload(&vec![7.0; ids.len() * dim], &[ids.len(), dim])
                .unwrap();
            let d = gather(g, &it, &tt, scale, &out).unwrap();
            g.run(&[&d]).unwrap();
            let got = g.read(&out).unwrap();
            // Against the table the GPU holds (rounded to the storage dtype): f32 tolerance.
            let rounded: Vec<f32> = table.iter().map(|&v| dtype.round(v)).collect();
            let want = gather_ref(&ids, &rounded, dim, scale);
            let what = format!(
                "gather V={vocab} D={dim} {} {}",
                dtype.name(),
                storage.name()
            );
            assert_close(&what, &got, &want, F32_TOL, F32_TOL);
            // Ids past the vocabulary are zero rows.
            assert!(
                got[(ids.len() - 2) * dim..].iter().all(|&v| v == 0.0),
                "{what}"
            );
            let e = check_ids(&ids, vocab).unwrap_err().to_string();
            assert!(
                e.contains(&format!("token id {vocab} at position {}", ids.len() - 2)),
                "{e}"
            );
            check_ids(&ids[..ids.len() - 2], vocab).unwrap();
        }
    }
}

#[test]
fn im2col_matches_its_twin() {
    let g = gpu();
    let mut rng = SplitMix::new(23);
    for (c, h, w, p) in [
        (3, 28, 42, 14),
        (1, 4, 6, 2),
        (2, 9, 3, 3),
        (3, 5, 5, 1),
        (4, 8, 8, 8),
    ] {
        let image = rng.vec(c * h * w, 1.0);
        let it = g.upload(&image, &[c, h, w]).unwrap();
        let out = g.zeros(&[(h / p) * (w / p), c * p * p]).unwrap();
        let d = im2col(g, &it, p, &out).unwrap();
        g.run(&[&d]).unwrap();
        assert_eq!(
            g.read(&out).unwrap(),
            im2col_ref(&image, c, h, w, p),
            "im2col C={c} H={h} W={w} p={p}"
        );
    }
}

/// Naive `Conv2d(c → d, kernel p, stride p)` with bias; returns `[d, H/p, W/p]`.
#[allow(clippy::too_many_arguments)]
fn conv2d(
    image: &[f32],
    weight: &[f32],
    bias: &[f32],
    c: usize,
    h: usize,
    w: usize,
    d: usize,
    p: usize,
) -> Vec<f32> {
    let (oh, ow) = (h / p, w / p);
    let mut out = vec![0f32; d * oh * ow];
    for o in 0..d {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut s = bias[o] as f64;
                for ch in 0..c {
                    for ky in 0..p {
                        for kx in 0..p {
                            let wv = weight[((o * c + ch) * p + ky) * p + kx] as f64;
                            let iv = image[(ch * h + oy * p + ky) * w + ox * p + kx] as f64;
                            s += wv * iv;
                        }
                    }
                }
                out[(o * oh + oy) * ow + ox] = s as f32;
            }
        }
    }
    out
}

#[test]
fn im2col_then_linear_is_a_strided_conv2d() {
    let g = gpu();
    let mut rng = SplitMix::new(24);
    let (c, h, w, p, d) = (3, 28, 42, 14, 40);
    let image = rng.vec(c * h * w, 1.0);
    let weight = rng.vec(d * c * p * p, 0.1); // PyTorch [D, C, p, p]
    let bias = rng.vec(d, 0.5);
    let (n, k) = ((h / p) * (w / p), c * p * p);
    let it = g.upload(&image, &[c, h, w]).unwrap();
    let patches = g.zeros(&[n, k]).unwrap();
    let wt = g.upload_weight(&weight, &[d, k], DType::F32).unwrap();
    let bt = g.upload(&bias, &[d]).unwrap();
    let out = g.zeros(&[n, d]).unwrap();
    let cols = im2col(g, &it, p, &patches).unwrap();
    let lin = linear(
        g,
        &Linear {
            x: &patches,
            w: &wt,
            bias: Some(&bt),
            out: &out,
            epilogue: Epilogue::None,
            gate: None,
            level_bias: None,
            x_cols: None,
        },
        LinearPath::Auto,
    )
    .unwrap();
    g.run(&[&cols, &lin]).unwrap();
    let got = g.read(&out).unwrap();
    // The conv output is [D, patches]; the linear one is its transpose.
    let conv = conv2d(&image, &weight, &bias, c, h, w, d, p);
    let want: Vec<f32> = (0..n * d).map(|i| conv[(i % d) * n + i / d]).collect();
    // f32 accumulation over K terms vs f64: the same sqrt(K) scaling as the linear tests.
    let atol = (F32_TOL * (k as f32).sqrt() / 4.0).max(F32_TOL);
    assert_close("im2col + linear vs conv2d", &got, &want, atol, F32_TOL);
}

#[test]
fn pixel_shuffle_matches_the_hf_steps() {
    let g = gpu();
    let mut rng = SplitMix::new(25);
    // (side, D, s): small awkward ones, identity, and SmolVLA's 32×32 grid with s = 4.
    for (side, dim, s) in [(4, 3, 2), (6, 5, 3), (8, 8, 4), (5, 3, 1), (32, 96, 4)] {
        let seq = side * side;
        let x = rng.vec(seq * dim, 1.0);
        let xt = g.upload(&x, &[seq, dim]).unwrap();
        let out = g.zeros(&[seq / (s * s), dim * s * s]).unwrap();
        let d = pixel_shuffle(g, &xt, s, &out).unwrap();
        g.run(&[&d]).unwrap();
        assert_eq!(
            g.read(&out).unwrap(),
            pixel_shuffle_ref(&x, seq, dim, s),
            "pixel shuffle seq={seq} D={dim} s={s}"
        );
    }
}

#[test]
fn bad_launches_are_errors_naming_the_kernel() {
    let g = gpu();
    let expect = |r: flashvla::Result<flashvla::kernels::Dispatch>, needles: &[&str]| {
        let e = r.err().expect("launch must fail").to_string();
        assert!(e.contains("embed"), "{e}");
        for n in needles {
            assert!(e.contains(n), "{e} should mention {n}");
        }
    };
    for dim in [0, 7] {
        let e = TimeFreqTable::new(g, dim, MIN_PERIOD, MAX_PERIOD)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("embed") && e.contains(&dim.to_string()), "{e}");
    }
    let table = TimeFreqTable::new(g, 8, MIN_PERIOD, MAX_PERIOD).unwrap();
    let t = g.zeros(&[3]).unwrap();
    let t2 = g.zeros(&[3, 1]).unwrap();
    expect(
        time_embedding(g, &t, &table, &g.zeros(&[3, 6]).unwrap()),
        &["[3, 6]", "[3, 8]"],
    );
    expect(
        time_embedding(g, &t2, &table, &g.zeros(&[3, 8]).unwrap()),
        &["[3, 1]"],
    );

    let tab = g
        .upload_weight(&[0.0; 10 * 4], &[10, 4], DType::Bf16)
        .unwrap();
    let ids = g.upload_u32(&[1, 2], &[2]).unwrap();
    let ids_f = g.zeros(&[2]).unwrap();
    expect(
        gather(g, &ids, &tab, 1.0, &g.zeros(&[2, 5]).unwrap()),
        &["[2, 5]", "[2, 4]"],
    );
    expect(
        gather(g, &ids_f, &tab, 1.0, &g.zeros(&[2, 4]).unwrap()),
        &["ids", "u32"],
    );
    let tab_u = g.upload_u32(&[0; 40], &[10, 4]).unwrap();
    expect(
        gather(g, &ids, &tab_u, 1.0, &g.zeros(&[2, 4]).unwrap()),
        &["u32", "[10, 4]"],
    );

    let img = g.zeros(&[3, 10, 12]).unwrap();
    expect(
        im2col(g, &img, 4, &g.zeros(&[6, 48]).unwrap()),
        &["[3, 10, 12]", "4×4"],
    );
    expect(
        im2col(g, &img, 2, &g.zeros(&[30, 11]).unwrap()),
        &["[30, 11]", "[30, 12]"],
    );
    expect(
        im2col(
            g,
            &g.zeros(&[10, 12]).unwrap(),
            2,
            &g.zeros(&[30, 4]).unwrap(),
        ),
        &["[10, 12]"],
    );

    let out = g.zeros(&[3, 8]).unwrap();
    expect(
        pixel_shuffle(g, &g.zeros(&[12, 2]).unwrap(), 2, &out),
        &["[12, 2]"],
    );
    expect(
        pixel_shuffle(g, &g.zeros(&[9, 2]).unwrap(), 2, &out),
        &["[9, 2]", "scale 2"],
    );
    expect(
        pixel_shuffle(g, &g.zeros(&[16, 2]).unwrap(), 2, &out),
        &["[3, 8]", "[4, 8]"],
    );
    // The runtime stays usable after errors.
    let ok = pixel_shuffle(
        g,
        &g.zeros(&[16, 2]).unwrap(),
        2,
        &g.zeros(&[4, 8]).unwrap(),
    )
    .unwrap();
    g.run(&[&ok]).unwrap();
}
