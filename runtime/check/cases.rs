//! The case builders: one kernel launch at one shape, its inputs resident, and its twin's answer.

use super::{compare_rows, sample_rows, Case};
use crate::error::Result;
use crate::gpu::{DType, Gpu, Tensor, WeightStorage};
use crate::kernels::attention::{self, AttentionShape, SuffixKeys};
use crate::kernels::linear::{self, Epilogue, Linear, LinearPath};
use crate::kernels::norm::{self, Modulation, ModulationCpu, Norm, NormKind, WeightMode};
use crate::kernels::{embed, flow, rope, Dispatch, LevelTable, LevelTableCpu};
use crate::util::{compare, SplitMix};

/// A linear case: x [m, k], W [n (2n for GLU), k] stored as `dtype` where the device keeps
/// weights, bias, and the epilogue.
#[allow(clippy::too_many_arguments)]
pub fn linear_case(
    gpu: &Gpu,
    m: usize,
    n: usize,
    k: usize,
    dtype: DType,
    epi: Epilogue,
    path: LinearPath,
    seed: u64,
) -> Result<Case> {
    linear_case_in(gpu, gpu.weight_storage(), m, n, k, dtype, epi, path, seed)
}

/// [`linear_case`] with the weights in `storage`.
#[allow(clippy::too_many_arguments)]
pub fn linear_case_in(
    gpu: &Gpu,
    storage: WeightStorage,
    m: usize,
    n: usize,
    k: usize,
    dtype: DType,
    epi: Epilogue,
    path: LinearPath,
    seed: u64,
) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let w_rows = if epi.is_glu() { 2 * n } else { n };
    let x = rng.vec(m * k, 1.0);
    let w = rng.vec(w_rows * k, 1.0 / (k as f32).sqrt());
    let b = rng.vec(w_rows, 0.1);
    let init = rng.vec(m * n, 1.0);
    let n_levels = 4;
    let table = rng.vec(n_levels * n, 1.0);
    let levels: Vec<u32> = (0..m).map(|i| (i % n_levels) as u32).collect();
    let xt = gpu.upload(&x, &[m, k])?;
    let wt = gpu.upload_weight_as(&w, &[w_rows, k], dtype, storage)?;
    let bt = gpu.upload(&b, &[w_rows])?;
    let out = gpu.upload(&init, &[m, n])?;
    let tt = gpu.upload(&table, &[n_levels, n])?;
    let lt = gpu.upload_u32(&levels, &[m])?;
    let gate = LevelTable {
        table: &tt,
        levels: &lt,
        row_stride: n,
        col_offset: 0,
    };
    let d = linear::linear(
        gpu,
        &Linear {
            x: &xt,
            w: &wt,
            bias: Some(&bt),
            out: &out,
            epilogue: epi,
            gate: Some(gate),
            level_bias: None,
            x_cols: None,
        },
        path,
    )?;
    let rows = sample_rows(m, 8);
    let w_stored: Vec<f32> = w.iter().map(|&v| dtype.round(v)).collect();
    let mut want = Vec::with_capacity(rows.len() * n);
    for &r in &rows {
        let mut o = init[r * n..(r + 1) * n].to_vec();
        let g = LevelTableCpu {
            table: &table,
            levels: &levels[r..r + 1],
            row_stride: n,
            col_offset: 0,
        };
        linear::linear_ref(
            &x[r * k..(r + 1) * k],
            &w_stored,
            Some(&b),
            1,
            k,
            epi,
            Some(g),
            None,
            &mut o,
        );
        want.extend(o);
    }
    // f32 accumulation over K terms against an f64 twin: the absolute tolerance grows with √K.
    let (atol, rtol) = (1e-4 * ((k as f32).sqrt() / 4.0).max(1.0), 1e-4);
    // The variant the launcher chose, from its label "linear[<entry> <parameters> MxNxK ...]":
    // the entry point and its tile, split or block height.
    let is_shape = |w: &str| {
        let parts: Vec<&str> = w.split('x').collect();
        parts.len() == 3 && parts.iter().all(|p| p.parse::<usize>().is_ok())
    };
    let entry = d.label["linear[".len()..]
        .split(' ')
        .take_while(|w| !is_shape(w))
        .collect::<Vec<_>>()
        .join(" ");
    Ok(Case {
        kernel: format!("linear/{entry}/{}", epi.name()),
        shape: format!("M={m} N={n} K={k} {} {}", dtype.name(), storage.name()),
        dispatches: vec![d],
        verify: Box::new(move |gpu, ds| {
            gpu.write(&out, &init)?;
            gpu.run(ds)?;
            compare_rows(gpu, &out, &rows, n, &want, atol, rtol)
        }),
        atol,
        rtol,
    })
}

/// A norm case over [m, d]; `modulated` adds an adaRMS/FiLM table lookup.
pub fn norm_case(
    gpu: &Gpu,
    m: usize,
    d: usize,
    kind: NormKind,
    wm: WeightMode,
    modulated: bool,
    seed: u64,
) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let x = rng.vec(m * d, 2.0);
    let w = rng.vec(d, 1.0);
    let b = rng.vec(d, 1.0);
    let n_levels = 5;
    let table = rng.vec(n_levels * 3 * d, 0.5);
    let levels: Vec<u32> = (0..m).map(|i| (i % n_levels) as u32).collect();
    let xt = gpu.upload(&x, &[m, d])?;
    let out = gpu.zeros(&[m, d])?;
    let wt = gpu.upload(&w, &[d])?;
    let bt = gpu.upload(&b, &[d])?;
    let tt = gpu.upload(&table, &[n_levels, 3 * d])?;
    let lt = gpu.upload_u32(&levels, &[m])?;
    let bias = kind == NormKind::Layer;
    let eps = if wm == WeightMode::OnePlus {
        norm::GEMMA_EPS
    } else {
        norm::LLAMA_EPS
    };
    let dsp = norm::norm(
        gpu,
        &Norm {
            x: &xt,
            out: &out,
            kind,
            weight_mode: wm,
            weight: (wm != WeightMode::None).then_some(&wt),
            bias: bias.then_some(&bt),
            modulation: modulated.then_some(Modulation {
                table: &tt,
                levels: &lt,
                row_stride: 3 * d,
                scale_offset: 0,
                shift_offset: d,
            }),
            eps,
        },
    )?;
    let want = norm::norm_ref(
        &x,
        d,
        kind,
        wm,
        (wm != WeightMode::None).then_some(&w[..]),
        bias.then_some(&b[..]),
        modulated.then_some(ModulationCpu {
            table: &table,
            levels: &levels,
            row_stride: 3 * d,
            scale_offset: 0,
            shift_offset: d,
        }),
        eps,
    );
    let rows: Vec<usize> = (0..m).collect();
    Ok(Case {
        kernel: format!(
            "norm/{kind:?}/{wm:?}{}",
            if modulated { "+mod" } else { "" }
        )
        .to_lowercase(),
        shape: format!("M={m} D={d}"),
        dispatches: vec![dsp],
        verify: Box::new(move |gpu, ds| {
            gpu.run(ds)?;
            compare_rows(gpu, &out, &rows, d, &want, 1e-4, 1e-4)
        }),
        atol: 1e-4,
        rtol: 1e-4,
    })
}

/// A case whose dispatches write `out`, compared whole with `want`. `reset` restores an input the
/// dispatch updates in place before each verification.
#[allow(clippy::too_many_arguments)]
fn whole_output_case(
    kernel: &str,
    shape: String,
    dispatches: Vec<Dispatch>,
    out: Tensor,
    want: Vec<f32>,
    reset: Option<(Tensor, Vec<f32>)>,
    atol: f32,
    rtol: f32,
) -> Case {
    Case {
        kernel: kernel.to_string(),
        shape,
        dispatches,
        verify: Box::new(move |gpu, ds| {
            if let Some((t, v)) = &reset {
                gpu.write(t, v)?;
            }
            gpu.run(ds)?;
            Ok(compare(&gpu.read(&out)?, &want, atol, rtol))
        }),
        atol,
        rtol,
    }
}

/// A RoPE case's shape: `rows` of a packed QKV buffer, `hq` query and `hkv` K/V heads of `d`,
/// base `theta`, `axes` positions a row.
#[derive(Clone, Copy, Debug)]
pub struct RopeShape {
    pub rows: usize,
    pub hq: usize,
    pub hkv: usize,
    pub d: usize,
    pub theta: f32,
    pub axes: usize,
}

/// RoPE on the q|k heads of a packed QKV buffer `[rows, (hq + 2·hkv)·d]`, `axes` positions a row.
pub fn rope_case(gpu: &Gpu, shape: RopeShape, seed: u64) -> Result<Case> {
    let RopeShape {
        rows,
        hq,
        hkv,
        d,
        theta,
        axes,
    } = shape;
    let mut rng = SplitMix::new(seed);
    let stride = (hq + 2 * hkv) * d;
    let x = rng.vec(rows * stride, 1.0);
    // One axis: a prompt's positions; two: (h, w) patch ids, w fastest, as a vision grid.
    let positions: Vec<u32> = (0..(rows * axes) as u32)
        .map(|i| match axes {
            1 => 3 + 2 * i,
            _ => (i / 2) / 8 * (1 - i % 2) + (i / 2) % 8 * (i % 2),
        })
        .collect();
    let max_pos = positions.iter().max().map_or(1, |&p| p as usize + 1);
    let table = rope::RopeTable::sectioned(gpu, theta, d, axes, max_pos)?;
    let xt = gpu.upload(&x, &[rows, stride])?;
    let pt = gpu.upload_u32(&positions, &[rows * axes])?;
    let dsp = rope::rope(
        gpu,
        &rope::Rope {
            x: &xt,
            positions: &pt,
            table: &table,
            n_rows: rows,
            head_dim: d,
            n_heads: hq + hkv,
            head_start: 0,
            col_offset: 0,
        },
    )?;
    let mut want = x.clone();
    rope::rope_ref_axes(
        &mut want,
        stride,
        &positions,
        axes,
        theta,
        d,
        0..hq + hkv,
        0,
    );
    Ok(whole_output_case(
        "rope",
        format!("rows={rows} heads={hq}+{hkv} d={d} axes={axes}"),
        vec![dsp],
        xt.clone(),
        want,
        Some((xt, x)),
        1e-4,
        1e-4,
    ))
}

/// The sinusoidal time embedding of `m` noise levels at width `dim`.
pub fn time_embedding_case(gpu: &Gpu, m: usize, dim: usize) -> Result<Case> {
    let t: Vec<f32> = (0..m).map(|i| (i + 1) as f32 / m as f32).collect();
    let table = embed::TimeFreqTable::new(gpu, dim, embed::MIN_PERIOD, embed::MAX_PERIOD)?;
    let tt = gpu.upload(&t, &[m])?;
    let out = gpu.zeros(&[m, dim])?;
    let dsp = embed::time_embedding(gpu, &tt, &table, &out)?;
    let want = embed::time_embedding_ref(&t, dim, embed::MIN_PERIOD, embed::MAX_PERIOD);
    Ok(whole_output_case(
        "embed/time",
        format!("M={m} D={dim}"),
        vec![dsp],
        out,
        want,
        None,
        1e-4,
        1e-4,
    ))
}

/// Token-embedding gather ×√D from a `[vocab, dim]` table stored as `dtype`.
pub fn gather_case(
    gpu: &Gpu,
    m: usize,
    vocab: usize,
    dim: usize,
    dtype: DType,
    seed: u64,
) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let table = rng.vec(vocab * dim, 1.0);
    let ids: Vec<u32> = (0..m).map(|_| rng.below(vocab) as u32).collect();
    let scale = (dim as f32).sqrt();
    let tt = gpu.upload_weight(&table, &[vocab, dim], dtype)?;
    let it = gpu.upload_u32(&ids, &[m])?;
    let out = gpu.zeros(&[m, dim])?;
    let dsp = embed::gather(gpu, &it, &tt, scale, &out)?;
    let stored: Vec<f32> = table.iter().map(|&v| dtype.round(v)).collect();
    let want = embed::gather_ref(&ids, &stored, dim, scale);
    Ok(whole_output_case(
        "embed/gather",
        format!("M={m} V={vocab} D={dim} {}", dtype.name()),
        vec![dsp],
        out,
        want,
        None,
        1e-4,
        1e-4,
    ))
}

/// Patch embedding: im2col of a `[3, size, size]` image, then the linear kernel with the conv
/// weight `[dim, 3·p·p]`; checked against the two twins composed on the CPU.
pub fn patch_embed_case(
    gpu: &Gpu,
    size: usize,
    patch: usize,
    dim: usize,
    seed: u64,
) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let image = rng.vec(3 * size * size, 1.0);
    let kdim = 3 * patch * patch;
    let np = (size / patch) * (size / patch);
    let w = rng.vec(dim * kdim, 0.1);
    let b = rng.vec(dim, 0.1);
    let it = gpu.upload(&image, &[3, size, size])?;
    let patches = gpu.zeros(&[np, kdim])?;
    let wt = gpu.upload_weight(&w, &[dim, kdim], DType::F32)?;
    let bt = gpu.upload(&b, &[dim])?;
    let out = gpu.zeros(&[np, dim])?;
    let d1 = embed::im2col(gpu, &it, patch, &patches)?;
    let d2 = linear::linear(
        gpu,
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
    )?;
    let cols = embed::im2col_ref(&image, 3, size, size, patch);
    let mut want = vec![0.0; np * dim];
    linear::linear_ref(
        &cols,
        &w,
        Some(&b),
        np,
        kdim,
        Epilogue::None,
        None,
        None,
        &mut want,
    );
    let atol = 1e-4 * ((kdim as f32).sqrt() / 4.0).max(1.0);
    Ok(whole_output_case(
        "embed/patch (im2col+linear)",
        format!("{size}x{size} p={patch} D={dim}"),
        vec![d1, d2],
        out,
        want,
        None,
        atol,
        1e-4,
    ))
}

/// SmolVLA's pixel shuffle of a `side × side` token grid of width `dim`, factor `s` (exact).
pub fn pixel_shuffle_case(gpu: &Gpu, side: usize, dim: usize, s: usize, seed: u64) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let seq = side * side;
    let x = rng.vec(seq * dim, 1.0);
    let xt = gpu.upload(&x, &[seq, dim])?;
    let out = gpu.zeros(&[seq / (s * s), dim * s * s])?;
    let dsp = embed::pixel_shuffle(gpu, &xt, s, &out)?;
    let want = embed::pixel_shuffle_ref(&x, seq, dim, s);
    Ok(whole_output_case(
        "embed/pixel-shuffle",
        format!("{side}x{side}x{dim} s={s}"),
        vec![dsp],
        out,
        want,
        None,
        0.0,
        0.0,
    ))
}

/// One streaming flow step (Euler, pop slot 0, shift, Philox noise into the tail) on an
/// `n × c × a` buffer.
pub fn flow_case(gpu: &Gpu, n: usize, c: usize, a: usize, seed: u64) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let x = rng.vec(n * c * a, 1.0);
    let v = rng.vec(n * c * a, 1.0);
    let delta = vec![1.0 / n as f32; n];
    let state = flow::FlowState::new(seed, 7, n as u32);
    let sb = flow::FlowStateBuffer::new(gpu, &state);
    let xt = gpu.upload(&x, &[n * c, a])?;
    let vt = gpu.upload(&v, &[n * c, a])?;
    let dt = gpu.upload(&delta, &[n])?;
    let xo = gpu.zeros(&[n * c, a])?;
    let popped = gpu.zeros(&[c, a])?;
    let mode = flow::FlowMode::Shift(flow::Noise::Philox);
    let dsp = flow::flow_step(
        gpu,
        &flow::FlowStep {
            x_in: &xt,
            v: &vt,
            delta: &dt,
            x_out: &xo,
            popped: Some(&popped),
            n_slots: n,
            mode,
            state: &sb,
            guide: None,
        },
    )?;
    let (want_x, want_pop) = flow::flow_step_ref(
        &x,
        &v,
        &delta,
        n,
        flow::FlowMode::Shift(flow::Noise::Philox),
        &state,
        None,
    );
    let want: Vec<f32> = want_pop.into_iter().chain(want_x).collect();
    Ok(Case {
        kernel: "flow/step+pop+shift+philox".into(),
        shape: format!("N={n} C={c} A={a}"),
        dispatches: vec![dsp],
        verify: Box::new(move |gpu, ds| {
            gpu.run(ds)?;
            let got: Vec<f32> = gpu
                .read(&popped)?
                .into_iter()
                .chain(gpu.read(&xo)?)
                .collect();
            Ok(compare(&got, &want, 1e-4, 1e-4))
        }),
        atol: 1e-4,
        rtol: 1e-4,
    })
}

/// Attention at `shape`: queries (and the suffix K/V) read from one packed QKV buffer
/// `[rows, (Hq + 2·Hkv)·d]` as the expert produces it, prefix K/V from a separate per-layer cache.
pub fn attention_case(gpu: &Gpu, name: &str, shape: AttentionShape, seed: u64) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let (hq, hkv, d) = (shape.n_heads, shape.n_kv_heads, shape.head_dim);
    let rows = shape.n_queries();
    let stride = (hq + 2 * hkv) * d;
    let qkv = rng.vec(rows * stride, 1.0);
    let p = shape.prefix_len.max(1);
    let pk = rng.vec(p * hkv * d, 1.0);
    let pv = rng.vec(p * hkv * d, 1.0);
    let qkv_t = gpu.upload(&qkv, &[rows, stride])?;
    let pk_t = gpu.upload(&pk, &[p, hkv * d])?;
    let pv_t = gpu.upload(&pv, &[p, hkv * d])?;
    let out = gpu.zeros(&[rows, hq * d])?;
    let view = |t, offset, stride| attention::View {
        tensor: t,
        offset,
        stride,
    };
    let has_prefix = shape.prefix_len > 0 && !shape.queries_are_prefix;
    // Prefix self-attention (vision tower, VLM prefill) takes its keys from its own QKV rows.
    let (pkv, pvv) = if shape.queries_are_prefix {
        (
            Some(view(&qkv_t, hq * d, stride)),
            Some(view(&qkv_t, (hq + hkv) * d, stride)),
        )
    } else if has_prefix {
        (Some(view(&pk_t, 0, hkv * d)), Some(view(&pv_t, 0, hkv * d)))
    } else {
        (None, None)
    };
    let suffix = shape.suffix_len > 0 && shape.suffix_keys != SuffixKeys::None;
    let (skv, svv) = if suffix {
        (
            Some(view(&qkv_t, hq * d, stride)),
            Some(view(&qkv_t, (hq + hkv) * d, stride)),
        )
    } else {
        (None, None)
    };
    let dsp = attention::attention(
        gpu,
        &attention::Attention {
            q: view(&qkv_t, 0, stride),
            prefix_k: pkv,
            prefix_v: pvv,
            suffix_k: skv,
            suffix_v: svv,
            out: &out,
            shape,
        },
    )?;
    let cview = |data, offset, stride| attention::ViewCpu {
        data,
        offset,
        stride,
    };
    let (cpk, cpv) = if shape.queries_are_prefix {
        (
            Some(cview(&qkv[..], hq * d, stride)),
            Some(cview(&qkv[..], (hq + hkv) * d, stride)),
        )
    } else if has_prefix {
        (
            Some(cview(&pk[..], 0, hkv * d)),
            Some(cview(&pv[..], 0, hkv * d)),
        )
    } else {
        (None, None)
    };
    let (csk, csv) = if suffix {
        (
            Some(cview(&qkv[..], hq * d, stride)),
            Some(cview(&qkv[..], (hq + hkv) * d, stride)),
        )
    } else {
        (None, None)
    };
    let mut want = vec![0.0; rows * hq * d];
    attention::attention_ref(
        &attention::AttentionCpu {
            q: cview(&qkv[..], 0, stride),
            prefix_k: cpk,
            prefix_v: cpv,
            suffix_k: csk,
            suffix_v: csv,
            shape,
        },
        &mut want,
    );
    let keys = if shape.queries_are_prefix {
        shape.prefix_len
    } else {
        shape.prefix_len + shape.suffix_len
    };
    Ok(whole_output_case(
        &format!("attention/{name}"),
        format!("Hq={hq} Hkv={hkv} d={d} q={rows} keys={keys}"),
        vec![dsp],
        out,
        want,
        None,
        1e-4,
        1e-4,
    ))
}

/// A streaming expert layer's attention: `n·c` suffix tokens in chunk-causal blocks of `c` after a
/// `prefix`-token observation (SmolVLA: state token in block 1, suffix blocks from 2).
#[allow(clippy::too_many_arguments)]
pub fn streaming_attention_shape(
    hq: usize,
    hkv: usize,
    d: usize,
    prefix: usize,
    n: usize,
    c: usize,
    state_token: bool,
    cross: bool,
) -> AttentionShape {
    AttentionShape {
        n_heads: hq,
        n_kv_heads: hkv,
        head_dim: d,
        prefix_len: prefix,
        prefix_valid: prefix,
        suffix_len: n * c,
        suffix_valid: n * c,
        block_len: c,
        suffix_block_base: if state_token { 2 } else { 1 },
        prefix_tail_block1: state_token,
        suffix_head: 0,
        suffix_keys: if cross {
            SuffixKeys::None
        } else {
            SuffixKeys::UpToOwnBlock
        },
        queries_are_prefix: false,
        scale: 1.0 / (d as f32).sqrt(),
    }
}

/// Bidirectional self-attention over `tokens` prefix tokens (vision tower, VLM prefill).
pub fn prefix_attention_shape(
    heads: usize,
    kv_heads: usize,
    d: usize,
    tokens: usize,
) -> AttentionShape {
    AttentionShape {
        n_heads: heads,
        n_kv_heads: kv_heads,
        head_dim: d,
        prefix_len: tokens,
        prefix_valid: tokens,
        suffix_len: 0,
        suffix_valid: 0,
        block_len: 1,
        suffix_block_base: 1,
        prefix_tail_block1: false,
        suffix_head: 0,
        suffix_keys: SuffixKeys::UpToOwnBlock,
        queries_are_prefix: true,
        scale: 1.0 / (d as f32).sqrt(),
    }
}

/// One isolated Euler step with RTC guidance (the guide bound, g ≠ 0) on a `rows × a` chunk.
pub fn flow_guided_case(gpu: &Gpu, rows: usize, a: usize, seed: u64) -> Result<Case> {
    let mut rng = SplitMix::new(seed);
    let len = rows * a;
    let (x, v) = (rng.vec(len, 1.0), rng.vec(len, 1.0));
    let mut guide = rng.vec(len, 1.0);
    guide.extend((0..len).map(|i| 1.0 - (i / a) as f32 / rows as f32));
    let delta = [0.1f32];
    let state = flow::FlowState::euler(seed, 1, 1).guided(0.7, 4.2);
    let sb = flow::FlowStateBuffer::new(gpu, &state);
    let xt = gpu.upload(&x, &[rows, a])?;
    let vt = gpu.upload(&v, &[rows, a])?;
    let dt = gpu.upload(&delta, &[1])?;
    let gt = gpu.upload(&guide, &[2, rows, a])?;
    let xo = gpu.zeros(&[rows, a])?;
    let dsp = flow::flow_step(
        gpu,
        &flow::FlowStep {
            x_in: &xt,
            v: &vt,
            delta: &dt,
            x_out: &xo,
            popped: None,
            n_slots: 1,
            mode: flow::FlowMode::Euler,
            state: &sb,
            guide: Some(&gt),
        },
    )?;
    let (want, _) = flow::flow_step_ref(
        &x,
        &v,
        &delta,
        1,
        flow::FlowMode::Euler,
        &state,
        Some(&guide),
    );
    Ok(whole_output_case(
        "flow/euler+rtc",
        format!("H={rows} A={a}"),
        vec![dsp],
        xo,
        want,
        None,
        1e-4,
        1e-4,
    ))
}
