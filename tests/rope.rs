//! RoPE kernel vs its CPU twin: model head sizes and thetas, positions up to ~1100, packed QKV rows
//! where only q|k are rotated (v must stay bit-identical), column offsets, and bad launches.

mod common;
use common::{gpu, F32_TOL};
use flashvla::kernels::rope::{cos_sin, inv_freq, rope, rope_ref, Rope, RopeTable};
use flashvla::util::{assert_close, SplitMix};

const MAX_POSITIONS: usize = 1200;

/// Where the rotated heads sit in a row, and how many rows get rotated.
struct Case {
    rows: usize,
    n_rows: usize,
    row_stride: usize,
    head_dim: usize,
    n_heads: usize,
    head_start: usize,
    col_offset: usize,
    theta: f32,
}

fn positions(rng: &mut SplitMix, n: usize) -> Vec<u32> {
    // Always include the first and last table rows and a late prompt position.
    let fixed = [0u32, MAX_POSITIONS as u32 - 1, 1100];
    (0..n)
        .map(|i| match fixed.get(i) {
            Some(&p) => p,
            None => rng.below(MAX_POSITIONS) as u32,
        })
        .collect()
}

/// Runs one case; checks the rotated columns against the twin at f32 tolerance and every other
/// element of `x` for bit-identity.
fn run_case(c: &Case, rng: &mut SplitMix) {
    let g = gpu();
    let x = rng.vec(c.rows * c.row_stride, 2.0);
    let pos = positions(rng, c.n_rows);
    let table = RopeTable::new(g, c.theta, c.head_dim, MAX_POSITIONS).unwrap();
    table.check_positions(&pos).unwrap();
    let xt = g.upload(&x, &[c.rows, c.row_stride]).unwrap();
    let pt = g.upload_u32(&pos, &[c.n_rows]).unwrap();
    let d = rope(
        g,
        &Rope {
            x: &xt,
            positions: &pt,
            table: &table,
            n_rows: c.n_rows,
            head_dim: c.head_dim,
            n_heads: c.n_heads,
            head_start: c.head_start,
            col_offset: c.col_offset,
        },
    )
    .unwrap();
    g.run(&[&d]).unwrap();
    let got = g.read(&xt).unwrap();

    let mut want = x.clone();
    rope_ref(
        &mut want[..c.n_rows * c.row_stride],
        c.row_stride,
        &pos,
        c.theta,
        c.head_dim,
        c.n_heads,
        c.head_start,
        c.col_offset,
    );
    let what = format!(
        "rope d={} heads {}+{} at col {} theta {} rows {}/{} stride {}",
        c.head_dim, c.head_start, c.n_heads, c.col_offset, c.theta, c.n_rows, c.rows, c.row_stride
    );
    assert_close(&what, &got, &want, F32_TOL, F32_TOL);
    let lo = c.col_offset + c.head_start * c.head_dim;
    let hi = lo + c.n_heads * c.head_dim;
    for (i, (&a, &b)) in got.iter().zip(&x).enumerate() {
        let (row, col) = (i / c.row_stride, i % c.row_stride);
        if row >= c.n_rows || col < lo || col >= hi {
            assert_eq!(
                a.to_bits(),
                b.to_bits(),
                "{what}: untouched element [{row}, {col}] changed"
            );
        }
    }
}

#[test]
fn packed_qkv_rotates_q_and_k_and_leaves_v_bit_identical() {
    let mut rng = SplitMix::new(11);
    // (head_dim, theta, q heads, kv heads, rows): SmolVLA expert/VLM, Gemma (π0.5), small ones.
    for (head_dim, theta, nq, nkv, rows) in [
        (64, 100000.0, 15, 5, 41),
        (64, 10000.0, 8, 1, 19),
        (256, 10000.0, 8, 1, 9),
        (72, 100000.0, 4, 2, 17),
        (2, 10000.0, 3, 1, 7),
        (4, 100000.0, 2, 2, 5),
        (6, 10000.0, 1, 1, 3),
    ] {
        run_case(
            &Case {
                rows,
                n_rows: rows,
                row_stride: (nq + 2 * nkv) * head_dim,
                head_dim,
                n_heads: nq + nkv,
                head_start: 0,
                col_offset: 0,
                theta,
            },
            &mut rng,
        );
    }
}

#[test]
fn offsets_head_ranges_and_partial_rows() {
    let mut rng = SplitMix::new(12);
    // Only the k heads of a packed row (head_start = q heads), odd column offsets, fewer rotated
    // rows than the buffer holds.
    run_case(
        &Case {
            rows: 12,
            n_rows: 12,
            row_stride: 20 * 64,
            head_dim: 64,
            n_heads: 5,
            head_start: 10,
            col_offset: 0,
            theta: 100000.0,
        },
        &mut rng,
    );
    for _ in 0..12 {
        let head_dim = 2 * (1 + rng.below(40));
        let n_heads = 1 + rng.below(4);
        let head_start = rng.below(3);
        let col_offset = rng.below(9);
        let rows = 1 + rng.below(30);
        let n_rows = 1 + rng.below(rows);
        let row_stride = col_offset + (head_start + n_heads) * head_dim + rng.below(7);
        run_case(
            &Case {
                rows,
                n_rows,
                row_stride,
                head_dim,
                n_heads,
                head_start,
                col_offset,
                theta: if rng.below(2) == 0 { 10000.0 } else { 100000.0 },
            },
            &mut rng,
        );
    }
}

#[test]
fn table_follows_the_hf_definition() {
    let g = gpu();
    let (theta, d) = (10000f32, 64);
    let freqs = inv_freq(theta, d);
    for (c, &f) in freqs.iter().enumerate() {
        let exact = (theta as f64).powf(-2.0 * c as f64 / d as f64);
        assert!(((f as f64 - exact) / exact).abs() < 1e-6, "inv_freq[{c}]");
    }
    // The angle is the f32 product, as in HF: at position 1000 it differs from the f64 angle.
    let (cos, sin) = cos_sin(1000, freqs[1]);
    let angle = 1000f32 * freqs[1];
    assert_eq!(
        (cos, sin),
        ((angle as f64).cos() as f32, (angle as f64).sin() as f32)
    );
    let table = RopeTable::new(g, theta, d, 50).unwrap();
    let got = g.read(&table.cos_sin).unwrap();
    for pos in 0..50u32 {
        for (c, &f) in freqs.iter().enumerate() {
            let (cos, sin) = cos_sin(pos, f);
            let i = (pos as usize * d / 2 + c) * 2;
            assert_eq!((got[i], got[i + 1]), (cos, sin), "table[{pos}, {c}]");
        }
    }
}

#[test]
fn positions_past_the_table_are_rejected_on_the_host_and_clamped_on_the_gpu() {
    let g = gpu();
    let (d, n) = (8, 16);
    let table = RopeTable::new(g, 10000.0, d, n).unwrap();
    let e = table
        .check_positions(&[3, 15, 16, 2])
        .unwrap_err()
        .to_string();
    assert!(e.contains("16") && e.contains("row 2"), "{e}");
    let mut rng = SplitMix::new(13);
    let x = rng.vec(2 * d, 1.0);
    let xt = g.upload(&x, &[2, d]).unwrap();
    let pt = g.upload_u32(&[40, n as u32 - 1], &[2]).unwrap();
    let dispatch = rope(
        g,
        &Rope {
            x: &xt,
            positions: &pt,
            table: &table,
            n_rows: 2,
            head_dim: d,
            n_heads: 1,
            head_start: 0,
            col_offset: 0,
        },
    )
    .unwrap();
    g.run(&[&dispatch]).unwrap();
    let got = g.read(&xt).unwrap();
    let mut want = x.clone();
    rope_ref(&mut want, d, &[n as u32 - 1; 2], 10000.0, d, 1, 0, 0);
    assert_close("clamped position", &got, &want, F32_TOL, F32_TOL);
}

#[test]
fn bad_launches_are_errors_naming_the_kernel() {
    let g = gpu();
    for d in [0, 7] {
        let e = RopeTable::new(g, 10000.0, d, 8).err().unwrap().to_string();
        assert!(e.contains("rope") && e.contains("head_dim"), "{e}");
    }
    let table = RopeTable::new(g, 10000.0, 8, 8).unwrap();
    let x = g.zeros(&[4, 24]).unwrap();
    let pos = g.upload_u32(&[0; 4], &[4]).unwrap();
    let pos3 = g.upload_u32(&[0; 3], &[3]).unwrap();
    let base = Rope {
        x: &x,
        positions: &pos,
        table: &table,
        n_rows: 4,
        head_dim: 8,
        n_heads: 3,
        head_start: 0,
        col_offset: 0,
    };
    let err = |r: &Rope| rope(g, r).err().expect("launch must fail").to_string();
    let e = err(&Rope {
        head_dim: 6,
        ..base
    });
    assert!(e.contains("rope") && e.contains("head_dim 6"), "{e}");
    let e = err(&Rope {
        col_offset: 1,
        ..base
    });
    assert!(
        e.contains("rope") && e.contains("[4, 24]") && e.contains("25"),
        "{e}"
    );
    let e = err(&Rope {
        head_start: 1,
        n_heads: 3,
        ..base
    });
    assert!(e.contains("rope") && e.contains("32"), "{e}");
    let e = err(&Rope {
        positions: &pos3,
        ..base
    });
    assert!(e.contains("rope") && e.contains("positions"), "{e}");
    let e = err(&Rope { n_rows: 5, ..base });
    assert!(e.contains("rope") && e.contains("5 rows"), "{e}");
    let e = err(&Rope { n_heads: 0, ..base });
    assert!(e.contains("rope"), "{e}");
    let flat = g.zeros(&[96]).unwrap();
    let e = err(&Rope { x: &flat, ..base });
    assert!(e.contains("rope") && e.contains("[96]"), "{e}");
    // The runtime stays usable after errors.
    let ok = rope(g, &base).unwrap();
    g.run(&[&ok]).unwrap();
}

/// Qwen2.5-VL's vision RoPE as HF writes it (`Qwen2_5_VisionRotaryEmbedding(head_dim / 2)`,
/// `rot_pos_emb`, `apply_rotary_pos_emb_vision`): `r = cat(h·f, w·f)` with
/// `f = 1/θ^(2j/(d/2))`, `emb = cat(r, r)`, `y = x·cos(emb) + rotate_half(x)·sin(emb)`, written
/// out here without the sectioned table so the twin and the kernel are held to the definition.
fn hf_vision_rope(x: &[f32], d: usize, h: u32, w: u32, theta: f32) -> Vec<f32> {
    let q = d / 4;
    let f: Vec<f32> = (0..q)
        .map(|j| 1.0 / theta.powf((2 * j) as f32 / (d / 2) as f32))
        .collect();
    let r: Vec<f32> = f
        .iter()
        .map(|&f| h as f32 * f)
        .chain(f.iter().map(|&f| w as f32 * f))
        .collect();
    let emb: Vec<f64> = r.iter().chain(&r).map(|&a| a as f64).collect();
    let rotate_half: Vec<f32> = (0..d)
        .map(|i| {
            if i < d / 2 {
                -x[i + d / 2]
            } else {
                x[i - d / 2]
            }
        })
        .collect();
    (0..d)
        .map(|i| x[i] * emb[i].cos() as f32 + rotate_half[i] * emb[i].sin() as f32)
        .collect()
}

#[test]
fn two_axis_rope_is_qwen25_vl_vision_rope() {
    use flashvla::kernels::rope::rope_ref_axes;
    let g = gpu();
    let mut rng = SplitMix::new(29);
    // (head_dim, heads, rows): Qwen2.5-VL's vision heads (1280 / 16 = 80), small and odd ones.
    for (d, heads, rows) in [(80, 16, 20), (8, 3, 7), (12, 2, 5), (4, 1, 3), (80, 2, 64)] {
        let theta = 10000.0;
        let stride = 3 * heads * d; // a packed q|k|v row; q and k rotate
        let x = rng.vec(rows * stride, 2.0);
        // (h, w) patch ids up to a 36-patch grid side (504 px at 14 px patches).
        let pos: Vec<u32> = (0..2 * rows).map(|_| rng.below(36) as u32).collect();
        let table = RopeTable::sectioned(g, theta, d, 2, 36).unwrap();
        let xt = g.upload(&x, &[rows, stride]).unwrap();
        let pt = g.upload_u32(&pos, &[2 * rows]).unwrap();
        let launch = Rope {
            x: &xt,
            positions: &pt,
            table: &table,
            n_rows: rows,
            head_dim: d,
            n_heads: 2 * heads,
            head_start: 0,
            col_offset: 0,
        };
        g.run(&[&rope(g, &launch).unwrap()]).unwrap();
        let got = g.read(&xt).unwrap();
        let mut twin = x.clone();
        rope_ref_axes(&mut twin, stride, &pos, 2, theta, d, 0..2 * heads, 0);
        let mut want = x.clone();
        for row in 0..rows {
            for head in 0..2 * heads {
                let at = row * stride + head * d;
                let y = hf_vision_rope(&x[at..at + d], d, pos[2 * row], pos[2 * row + 1], theta);
                want[at..at + d].copy_from_slice(&y);
            }
        }
        let what = format!("2-axis rope d={d} heads={heads} rows={rows}");
        assert_close(&format!("{what}: twin vs HF"), &twin, &want, 1e-5, 1e-5);
        assert_close(
            &format!("{what}: kernel vs twin"),
            &got,
            &twin,
            F32_TOL,
            F32_TOL,
        );
        // v stays bit-identical.
        for row in 0..rows {
            let v = row * stride + 2 * heads * d..(row + 1) * stride;
            assert_eq!(got[v.clone()], x[v], "{what}: v changed");
        }
    }
    // Axes that do not split the channel pairs evenly, and too few positions, are refused.
    assert!(RopeTable::sectioned(g, 10000.0, 6, 2, 8).is_err());
    let table = RopeTable::sectioned(g, 10000.0, 8, 2, 8).unwrap();
    let xt = g.upload(&[0.0; 16], &[2, 8]).unwrap();
    let pt = g.upload_u32(&[0, 1], &[2]).unwrap();
    let e = rope(
        g,
        &Rope {
            x: &xt,
            positions: &pt,
            table: &table,
            n_rows: 2,
            head_dim: 8,
            n_heads: 1,
            head_start: 0,
            col_offset: 0,
        },
    )
    .err()
    .expect("2 rows of 2 axes need 4 positions");
    assert!(e.to_string().contains("positions"), "{e}");
}
