//! Packed linear kernel vs its CPU twin: every epilogue, every weight dtype, both paths, both weight
//! storages (buffer and texture), and shapes that are not tile multiples (M not a multiple of 16 or
//! 4, N not a multiple of 64, K not of 4 or 8).

mod common;
use common::{gpu, F32_TOL, HALF_TOL};
use flashvla::kernels::linear::{linear, linear_ref, Epilogue, Linear, LinearPath};
use flashvla::kernels::{LevelTable, LevelTableCpu};
use flashvla::util::{assert_close, SplitMix};
use flashvla::{DType, SharedTile, Tensor, WeightStorage};

struct Case {
    m: usize,
    n: usize,
    k: usize,
    epi: Epilogue,
    dtype: DType,
    path: LinearPath,
    bias: bool,
}

fn run_case(c: &Case, rng: &mut SplitMix) {
    let g = gpu();
    let w_rows = if c.epi.is_glu() { 2 * c.n } else { c.n };
    let x = rng.vec(c.m * c.k, 1.0);
    let w = rng.vec(w_rows * c.k, 0.5);
    let b = rng.vec(w_rows, 0.5);
    let init = rng.vec(c.m * c.n, 1.0);
    let n_levels = 3;
    let table = rng.vec(n_levels * (2 * c.n + 5), 1.0);
    let levels: Vec<u32> = (0..c.m).map(|i| (i % n_levels) as u32).collect();
    let gate_cpu = LevelTableCpu {
        table: &table,
        levels: &levels,
        row_stride: 2 * c.n + 5,
        col_offset: c.n + 3,
    };

    for storage in [WeightStorage::Buffer, WeightStorage::Texture] {
        let xt = g.upload(&x, &[c.m, c.k]).unwrap();
        let wt = g
            .upload_weight_as(&w, &[w_rows, c.k], c.dtype, storage)
            .unwrap();
        let bt = g.upload(&b, &[w_rows]).unwrap();
        let out = g.upload(&init, &[c.m, c.n]).unwrap();
        let tt = g.upload(&table, &[table.len()]).unwrap();
        let lt = g.upload_u32(&levels, &[c.m]).unwrap();
        let gate = LevelTable {
            table: &tt,
            levels: &lt,
            row_stride: gate_cpu.row_stride,
            col_offset: gate_cpu.col_offset,
        };
        let d = linear(
            g,
            &Linear {
                x: &xt,
                w: &wt,
                bias: c.bias.then_some(&bt),
                out: &out,
                epilogue: c.epi,
                gate: Some(gate),
                level_bias: None,
                x_cols: None,
            },
            c.path,
        )
        .unwrap();
        assert_eq!(
            d.label.contains("texture"),
            storage == WeightStorage::Texture,
            "{}",
            d.label
        );
        g.run(&[&d]).unwrap();
        let got = g.read(&out).unwrap();

        // Reference with the weights the GPU actually holds (rounded to the storage dtype): f32 tolerance.
        let w_rounded: Vec<f32> = w.iter().map(|&v| c.dtype.round(v)).collect();
        let reference = |w: &[f32]| {
            let mut want = init.clone();
            linear_ref(
                &x,
                w,
                c.bias.then_some(&b[..]),
                c.m,
                c.k,
                c.epi,
                Some(gate_cpu),
                None,
                &mut want,
            );
            want
        };
        let want = reference(&w_rounded);
        let what = format!(
            "linear {:?} {}x{}x{} {:?} {} {}",
            c.path,
            c.m,
            c.n,
            c.k,
            c.epi,
            c.dtype.name(),
            storage.name()
        );
        // Accumulating K terms in f32 vs f64: scale the absolute tolerance with sqrt(K).
        let atol = F32_TOL * (c.k as f32).sqrt().max(1.0) / 4.0;
        assert_close(&what, &got, &want, atol.max(F32_TOL), F32_TOL);
        if c.dtype != DType::F32 {
            // And against the full-precision weights: the 16-bit storage tolerance.
            let want32 = reference(&w);
            let scale = want32.iter().fold(0f32, |a, v| a.max(v.abs())).max(1.0);
            assert_close(
                &format!("{what} vs f32 weights"),
                &got,
                &want32,
                HALF_TOL * scale,
                HALF_TOL,
            );
        }
    }
}

/// A launch with no bias, gate, level bias or column window.
fn plain<'a>(x: &'a Tensor, w: &'a Tensor, out: &'a Tensor, epilogue: Epilogue) -> Linear<'a> {
    Linear {
        x,
        w,
        bias: None,
        out,
        epilogue,
        gate: None,
        level_bias: None,
        x_cols: None,
    }
}

fn dtypes() -> Vec<DType> {
    let mut v = vec![DType::F32, DType::Bf16];
    if gpu().caps().f16 {
        v.push(DType::F16);
    }
    v
}

#[test]
fn every_epilogue_and_dtype_on_both_paths() {
    let mut rng = SplitMix::new(1);
    for dtype in dtypes() {
        for epi in Epilogue::ALL {
            for (m, path) in [
                (5, LinearPath::SmallM),
                (1, LinearPath::Auto),
                (37, LinearPath::Tiled),
            ] {
                run_case(
                    &Case {
                        m,
                        n: 70,
                        k: 36,
                        epi,
                        dtype,
                        path,
                        bias: true,
                    },
                    &mut rng,
                );
            }
        }
    }
}

#[test]
fn random_awkward_shapes() {
    let mut rng = SplitMix::new(2);
    for i in 0..24 {
        let m = 1 + rng.below(70);
        let n = 1 + rng.below(150);
        let k = 1 + rng.below(140);
        let epi = Epilogue::ALL[rng.below(Epilogue::ALL.len())];
        let ds = dtypes();
        let dtype = ds[rng.below(ds.len())];
        let path = if m <= 8 && i % 2 == 0 {
            LinearPath::SmallM
        } else {
            LinearPath::Tiled
        };
        run_case(
            &Case {
                m,
                n,
                k,
                epi,
                dtype,
                path,
                bias: i % 3 != 0,
            },
            &mut rng,
        );
    }
}

#[test]
fn every_block_height_and_glu_alignment() {
    // The tiled path's block height follows M (linear::tile_rows: on CPU adapters 4, 8, 9 or 10
    // rows; 4 on GPUs); GLU weights whose up half starts mid-row-block (N % 4 != 0) take per-row
    // texture lines. Each M here picks another height on CPU adapters, M = 50 leaves no spare row
    // and 61 leaves four; the label says which height ran.
    let g = gpu();
    let mut rng = SplitMix::new(9);
    let mut heights = std::collections::BTreeSet::new();
    for (m, n) in [(3, 22), (8, 21), (44, 36), (50, 19), (61, 40)] {
        for epi in [Epilogue::SwiGlu, Epilogue::Residual] {
            run_case(
                &Case {
                    m,
                    n,
                    k: 72,
                    epi,
                    dtype: DType::Bf16,
                    path: LinearPath::Tiled,
                    bias: true,
                },
                &mut rng,
            );
        }
        let x = g.upload(&vec![0.5; m * 72], &[m, 72]).unwrap();
        let w = g
            .upload_weight(&vec![0.25; n * 72], &[n, 72], DType::Bf16)
            .unwrap();
        let out = g.zeros(&[m, n]).unwrap();
        let d = linear(g, &plain(&x, &w, &out, Epilogue::None), LinearPath::Tiled).unwrap();
        let rows = d
            .label
            .split("-row")
            .next()
            .and_then(|s| s.rsplit(' ').next());
        heights.insert(rows.unwrap_or("?").to_string());
    }
    let c = g.caps();
    let want: &[&str] = if c.is_cpu && c.subgroup && c.subgroup_min_size == c.subgroup_max_size {
        &["10", "4", "8", "9"]
    } else {
        &["4"]
    };
    assert_eq!(heights.iter().map(String::as_str).collect::<Vec<_>>(), want);
}

#[test]
fn rows_too_long_for_a_texture_line_go_to_a_buffer() {
    // A texture line holds 8 rows of one weight-row block; a row longer than the device's line
    // limit cannot, so upload_weight keeps that matrix in a buffer (upload_weight_as(Texture)
    // refuses it) and the GEMM reads it from there.
    let g = gpu();
    let max = g.device().limits().max_texture_dimension_2d as usize;
    // f32: 4 values per texel and 8 rows per line, so K = max / 2 + 8 needs max + 16 texels.
    let k = max / 2 + 8;
    let (m, n) = (3, 5);
    let mut rng = SplitMix::new(11);
    let x = rng.vec(m * k, 1.0);
    let w = rng.vec(n * k, 0.05);
    let xt = g.upload(&x, &[m, k]).unwrap();
    let wt = g.upload_weight(&w, &[n, k], DType::F32).unwrap();
    assert!(wt.texture.is_none());
    let e = g
        .upload_weight_as(&w, &[n, k], DType::F32, WeightStorage::Texture)
        .expect_err("a row longer than a texture line")
        .to_string();
    assert!(e.contains("FLASHVLA_WEIGHTS=buffer"), "{e}");
    let out = g.zeros(&[m, n]).unwrap();
    let d = linear(g, &plain(&xt, &wt, &out, Epilogue::None), LinearPath::Tiled).unwrap();
    g.run(&[&d]).unwrap();
    let mut want = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            want[i * n + j] = (0..k).map(|t| x[i * k + t] * w[j * k + t]).sum();
        }
    }
    assert_close("long rows", &g.read(&out).unwrap(), &want, F32_TOL, F32_TOL);
}

#[test]
fn long_k_takes_narrow_strips() {
    // K long enough that a 128-column strip of weights passes 512 KiB: CPU adapters cut the
    // strips to 64 columns (linear::strip_blocks). Awkward M and N, GLU and not, both 16-bit and
    // f32 weights, so the narrow-strip indexing meets every edge.
    let mut rng = SplitMix::new(5);
    for (m, n, k, epi, dtype) in [
        (13, 150, 1100, Epilogue::None, DType::F32),
        (41, 77, 2300, Epilogue::SwiGlu, DType::Bf16),
        (6, 200, 2100, Epilogue::GatedResidual, DType::Bf16),
    ] {
        run_case(
            &Case {
                m,
                n,
                k,
                epi,
                dtype,
                path: LinearPath::Tiled,
                bias: true,
            },
            &mut rng,
        );
    }
}

#[test]
fn rows_past_the_staging_texture_read_x_from_the_buffer() {
    // The tiled GEMM with texture weights stages x in a texture of M rows (pack_x); more rows
    // than a texture holds fall back to reading x from its buffer. Narrow K and N keep it small.
    let g = gpu();
    let m = g.device().limits().max_texture_dimension_2d as usize + 3;
    let (n, k) = (9, 12);
    let mut rng = SplitMix::new(8);
    let x = rng.vec(m * k, 1.0);
    let w = rng.vec(n * k, 0.5);
    let xt = g.upload(&x, &[m, k]).unwrap();
    let wt = g
        .upload_weight_as(&w, &[n, k], DType::Bf16, WeightStorage::Texture)
        .unwrap();
    let out = g.zeros(&[m, n]).unwrap();
    let d = linear(g, &plain(&xt, &wt, &out, Epilogue::None), LinearPath::Tiled).unwrap();
    assert!(
        d.label.contains("texture") && !d.label.contains("x-staged"),
        "{}",
        d.label
    );
    g.run(&[&d]).unwrap();
    let w_rounded: Vec<f32> = w.iter().map(|&v| DType::Bf16.round(v)).collect();
    let mut want = vec![0.0; m * n];
    linear_ref(
        &x,
        &w_rounded,
        None,
        m,
        k,
        Epilogue::None,
        None,
        None,
        &mut want,
    );
    assert_close(
        "unstaged texture GEMM",
        &g.read(&out).unwrap(),
        &want,
        F32_TOL,
        F32_TOL,
    );
}

#[test]
fn expert_sized_projection() {
    // SmolVLA expert QKV (720 → 15·64 + 2·5·64 = 1600) at a streaming tick's 40 tokens.
    let mut rng = SplitMix::new(3);
    run_case(
        &Case {
            m: 40,
            n: 1600,
            k: 720,
            epi: Epilogue::None,
            dtype: DType::Bf16,
            path: LinearPath::Auto,
            bias: false,
        },
        &mut rng,
    );
    run_case(
        &Case {
            m: 4,
            n: 96,
            k: 1024,
            epi: Epilogue::GeGlu,
            dtype: DType::F32,
            path: LinearPath::Auto,
            bias: false,
        },
        &mut rng,
    );
}

#[test]
fn bad_launches_are_errors_naming_the_kernel() {
    let g = gpu();
    let x = g.zeros(&[4, 8]).unwrap();
    let w = g
        .upload_weight(&vec![0.0; 6 * 9], &[6, 9], DType::F32)
        .unwrap();
    let out = g.zeros(&[4, 6]).unwrap();
    let e = linear(g, &plain(&x, &w, &out, Epilogue::None), LinearPath::Auto)
        .err()
        .expect("K mismatch must fail");
    let msg = e.to_string();
    assert!(
        msg.contains("linear") && msg.contains("[6, 9]") && msg.contains("[4, 8]"),
        "{msg}"
    );

    let w = g.upload_weight(&[0.0; 6 * 8], &[6, 8], DType::F32).unwrap();
    let wrong_out = g.zeros(&[4, 5]).unwrap();
    let e = linear(
        g,
        &plain(&x, &w, &wrong_out, Epilogue::None),
        LinearPath::Auto,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("out") && e.contains("[4, 5]"), "{e}");
    let e = linear(
        g,
        &plain(&x, &w, &out, Epilogue::GatedResidual),
        LinearPath::Auto,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("gate"), "{e}");
    let big = g.zeros(&[9, 8]).unwrap();
    let out9 = g.zeros(&[9, 6]).unwrap();
    let e = linear(
        g,
        &plain(&big, &w, &out9, Epilogue::None),
        LinearPath::SmallM,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("small-M"), "{e}");
    // The runtime stays usable after errors.
    let ok = linear(g, &plain(&x, &w, &out, Epilogue::None), LinearPath::Auto).unwrap();
    g.run(&[&ok]).unwrap();
}

#[test]
fn level_bias_is_added_per_token_before_the_activation() {
    let g = gpu();
    let mut rng = SplitMix::new(9);
    for (m, n, k, epi) in [
        (6, 33, 20, Epilogue::Silu),
        (40, 70, 32, Epilogue::None),
        (3, 10, 8, Epilogue::SwiGlu),
    ] {
        let w_rows = if epi.is_glu() { 2 * n } else { n };
        let x = rng.vec(m * k, 1.0);
        let w = rng.vec(w_rows * k, 0.5);
        let b = rng.vec(w_rows, 0.5);
        let table = rng.vec(4 * (n + 2), 1.0);
        let levels: Vec<u32> = (0..m).map(|i| (i % 4) as u32).collect();
        let xt = g.upload(&x, &[m, k]).unwrap();
        let wt = g.upload_weight(&w, &[w_rows, k], DType::F32).unwrap();
        let bt = g.upload(&b, &[w_rows]).unwrap();
        let out = g.zeros(&[m, n]).unwrap();
        let tt = g.upload(&table, &[4, n + 2]).unwrap();
        let lt = g.upload_u32(&levels, &[m]).unwrap();
        let lb = LevelTable {
            table: &tt,
            levels: &lt,
            row_stride: n + 2,
            col_offset: 2,
        };
        let d = linear(
            g,
            &Linear {
                x: &xt,
                w: &wt,
                bias: Some(&bt),
                out: &out,
                epilogue: epi,
                gate: None,
                level_bias: Some(lb),
                x_cols: None,
            },
            LinearPath::Auto,
        )
        .unwrap();
        g.run(&[&d]).unwrap();
        let mut want = vec![0.0; m * n];
        let lbc = LevelTableCpu {
            table: &table,
            levels: &levels,
            row_stride: n + 2,
            col_offset: 2,
        };
        linear_ref(&x, &w, Some(&b), m, k, epi, None, Some(lbc), &mut want);
        assert_close(
            &format!("level bias {m}x{n}x{k} {epi:?}"),
            &g.read(&out).unwrap(),
            &want,
            2e-4,
            F32_TOL,
        );
    }
    // A gate and a level bias cannot share the table bindings.
    let x = g.zeros(&[2, 4]).unwrap();
    let w = g.upload_weight(&[0.0; 12], &[3, 4], DType::F32).unwrap();
    let out = g.zeros(&[2, 3]).unwrap();
    let tt = g.zeros(&[3]).unwrap();
    let lt = g.upload_u32(&[0, 0], &[2]).unwrap();
    let t = LevelTable {
        table: &tt,
        levels: &lt,
        row_stride: 3,
        col_offset: 0,
    };
    let e = linear(
        g,
        &Linear {
            x: &x,
            w: &w,
            bias: None,
            out: &out,
            epilogue: Epilogue::GatedResidual,
            gate: Some(t),
            level_bias: Some(t),
            x_cols: None,
        },
        LinearPath::Auto,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("level bias"), "{e}");
}

#[test]
fn x_column_window_reads_part_of_a_wider_row() {
    let g = gpu();
    let mut rng = SplitMix::new(10);
    // (offset, K, row stride): vec4-aligned and not.
    let paths = [
        LinearPath::Auto,
        LinearPath::Shared(SharedTile::T32x32),
        LinearPath::Skinny(2),
    ];
    for ((off, k, stride, m, n), path) in [
        (8, 16, 40, 5, 9),
        (3, 10, 17, 12, 20),
        (64, 32, 128, 40, 70),
    ]
    .into_iter()
    .flat_map(|c| paths.map(|p| (c, p)))
    {
        let wide = rng.vec(m * stride, 1.0);
        let w = rng.vec(n * k, 0.5);
        let xt = g.upload(&wide, &[m, stride]).unwrap();
        let wt = g.upload_weight(&w, &[n, k], DType::Bf16).unwrap();
        let out = g.zeros(&[m, n]).unwrap();
        let d = linear(
            g,
            &Linear {
                x: &xt,
                w: &wt,
                bias: None,
                out: &out,
                epilogue: Epilogue::None,
                gate: None,
                level_bias: None,
                x_cols: Some((off, k)),
            },
            path,
        )
        .unwrap();
        g.run(&[&d]).unwrap();
        let x: Vec<f32> = (0..m)
            .flat_map(|r| wide[r * stride + off..r * stride + off + k].to_vec())
            .collect();
        let wr: Vec<f32> = w.iter().map(|&v| DType::Bf16.round(v)).collect();
        let mut want = vec![0.0; m * n];
        linear_ref(&x, &wr, None, m, k, Epilogue::None, None, None, &mut want);
        assert_close(
            &format!("x window {off}+{k} of {stride}, {path:?}"),
            &g.read(&out).unwrap(),
            &want,
            F32_TOL,
            F32_TOL,
        );
    }
    let xt = g.zeros(&[2, 8]).unwrap();
    let wt = g.upload_weight(&[0.0; 12], &[3, 4], DType::F32).unwrap();
    let out = g.zeros(&[2, 3]).unwrap();
    let e = linear(
        g,
        &Linear {
            x: &xt,
            w: &wt,
            bias: None,
            out: &out,
            epilogue: Epilogue::None,
            gate: None,
            level_bias: None,
            x_cols: Some((6, 4)),
        },
        LinearPath::Auto,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("do not fit"), "{e}");
}

#[test]
fn gpu_class_variants_match_the_twin() {
    // gemm_shared at each tile and skinny at each split, against the twin: every epilogue in
    // bf16, and the other dtypes on a plain and a GLU epilogue; shapes that are not tile
    // multiples (M past one tile, N not a multiple of 8, K not of 4 or 16), both storages.
    let mut rng = SplitMix::new(21);
    let mut paths: Vec<(LinearPath, usize)> = SharedTile::ALL
        .into_iter()
        .map(|t| (LinearPath::Shared(t), 70))
        .collect();
    paths.extend([1u8, 2, 4].map(|s| (LinearPath::Skinny(s), 37)));
    for (path, m) in paths {
        for dtype in dtypes() {
            let epis: &[Epilogue] = if dtype == DType::Bf16 {
                &Epilogue::ALL
            } else {
                &[Epilogue::None, Epilogue::SwiGlu]
            };
            for &epi in epis {
                run_case(
                    &Case {
                        m,
                        n: 45,
                        k: 150,
                        epi,
                        dtype,
                        path,
                        bias: epi != Epilogue::None,
                    },
                    &mut rng,
                );
            }
        }
    }
}

#[test]
fn gpu_class_random_awkward_shapes() {
    let mut rng = SplitMix::new(22);
    for i in 0..16 {
        let k = 1 + rng.below(300);
        let n = 1 + rng.below(90);
        let path = match i % 4 {
            0 => LinearPath::Shared(SharedTile::ALL[rng.below(3)]),
            1 => LinearPath::Skinny([1, 2, 4][rng.below(3)]),
            2 => LinearPath::Skinny(4),
            _ => LinearPath::Shared(SharedTile::T32x32),
        };
        let m = match path {
            LinearPath::Skinny(_) => 1 + rng.below(64),
            _ => 1 + rng.below(140),
        };
        let ds = dtypes();
        run_case(
            &Case {
                m,
                n,
                k,
                epi: Epilogue::ALL[rng.below(Epilogue::ALL.len())],
                dtype: ds[rng.below(ds.len())],
                path,
                bias: i % 3 != 0,
            },
            &mut rng,
        );
    }
}

#[test]
fn gpu_class_paths_the_device_or_problem_cannot_take_are_errors() {
    let g = gpu();
    let x = g.zeros(&[70, 8]).unwrap();
    let w = g.upload_weight(&[0.0; 6 * 8], &[6, 8], DType::F32).unwrap();
    let out = g.zeros(&[70, 6]).unwrap();
    let e = linear(
        g,
        &plain(&x, &w, &out, Epilogue::None),
        LinearPath::Skinny(1),
    )
    .err()
    .expect("70 rows are past skinny")
    .to_string();
    assert!(e.contains("linear") && e.contains("64"), "{e}");
    let x10 = g.zeros(&[10, 8]).unwrap();
    let out10 = g.zeros(&[10, 6]).unwrap();
    let e = linear(
        g,
        &plain(&x10, &w, &out10, Epilogue::None),
        LinearPath::Skinny(3),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("1, 2 or 4"), "{e}");
    if !g.caps().coop_f32_8x8 {
        let e = linear(g, &plain(&x, &w, &out, Epilogue::None), LinearPath::Coop)
            .err()
            .expect("no cooperative matrices on this device")
            .to_string();
        assert!(e.contains("cooperative"), "{e}");
    }
}

/// The exact-GELU epilogue's erf is a fit in the shader: held to libm's erf across the range
/// activations reach, tightly enough that the tails (gelu(−8) ≈ −5e-15) keep their relative
/// accuracy, on every path.
#[test]
fn gelu_erf_follows_the_exact_erf() {
    use flashvla::kernels::linear::gelu_erf;
    let g = gpu();
    // out[m, j] = gelu(x[m] · w[j]) with k = 4 (x = [v, 0, 0, 0]) and w[j] = [1 + j/8, …].
    let vals: Vec<f32> = (0..=480).map(|i| -12.0 + i as f32 * 0.05).collect();
    let (m, k, n) = (vals.len(), 4, 8);
    let x: Vec<f32> = vals.iter().flat_map(|&v| [v, 0.0, 0.0, 0.0]).collect();
    let w: Vec<f32> = (0..n)
        .flat_map(|j| [1.0 + j as f32 / 8.0, 0.0, 0.0, 0.0])
        .collect();
    let want: Vec<f32> = vals
        .iter()
        .flat_map(|&v| (0..n).map(move |j| gelu_erf(v * (1.0 + j as f32 / 8.0))))
        .collect();
    let xt = g.upload(&x, &[m, k]).unwrap();
    let wt = g.upload_weight(&w, &[n, k], DType::F32).unwrap();
    for path in [LinearPath::Auto, LinearPath::Tiled] {
        let out = g.zeros(&[m, n]).unwrap();
        let d = linear(g, &plain(&xt, &wt, &out, Epilogue::GeluErf), path).unwrap();
        g.run(&[&d]).unwrap();
        let got = g.read(&out).unwrap();
        for (i, (&a, &b)) in got.iter().zip(&want).enumerate() {
            let tol = 1e-7 + 2e-6 * b.abs();
            assert!(
                (a - b).abs() <= tol,
                "{path:?}: gelu_erf({}) = {a}, exact {b}",
                vals[i / n] * (1.0 + (i % n) as f32 / 8.0)
            );
        }
    }
    // The twin itself against known values: gelu(1) = 0.8413447460685429, gelu(−3) =
    // −0.004049694, (x/2)(1 + erf(x/√2)).
    assert!((gelu_erf(1.0) as f64 - 0.841_344_746_068_542_9).abs() < 1e-7);
    assert!((gelu_erf(-3.0) as f64 + 0.004_049_694_1).abs() < 1e-9);
}
