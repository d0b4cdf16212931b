//! The policy's forward pass, written once against [`Ops`]: the vision tower ([`super::towers`]), the prefix
//! (embedding and VLM prefill) and the action expert. [`super::eager::Eager`] runs it on the CPU
//! twins; the GPU step plan records it (`plan::recorder`).
//!
//! Phases are separate functions because the plan runs them at different times: the prefix
//! embedding and each camera's tower once per observation, the VLM layers after them, the expert
//! every tick (its input projection recorded once per ping-pong buffer).

use super::ops::{
    linear_new, Attention, Levels, Linear, Modulation, Norm, Ops, Shaped, Stage, View,
};
pub use super::towers::vision_tower;
use super::PrefixLayout;
use crate::config::vision::VisionConfig;
use crate::config::{PolicyConfig, PromptScale, StackConfig, TimeConditioning};
use crate::error::Result;
use crate::kernels::attention::{AttentionShape, SuffixKeys};
use crate::kernels::linear::Epilogue;
use crate::kernels::norm::{NormKind, WeightMode};
use crate::weights::schema::{ExpertAttention, ExpertLayer, PolicyWeights, VlmLayer};

/// Per expert layer, where its queries find the prefix K/V: views into the VLM layer's packed
/// QKV output (self/joint layers) or the expert's projections of them (cross layers).
pub struct PrefixKv<T> {
    /// Keys, values, and the element offset of head 0 within their rows.
    pub k: T,
    /// See `k`.
    pub k_offset: usize,
    /// See `k`.
    pub v: T,
    /// See `k`.
    pub v_offset: usize,
    /// Elements between rows of `k` and `v`.
    pub stride: usize,
}

impl<T> PrefixKv<T> {
    fn views<O: Ops<T = T>>(&self) -> (View<'_, O>, View<'_, O>) {
        (
            View {
                tensor: &self.k,
                offset: self.k_offset,
                stride: self.stride,
            },
            View {
                tensor: &self.v,
                offset: self.v_offset,
                stride: self.stride,
            },
        )
    }
}

/// The prefix self-attention of the VLM prefill: bidirectional over `p` tokens, except that
/// SmolVLA's trailing state token sits in a block of its own (it sees the prompt; the prompt does
/// not see it).
pub fn prefill_attention(cfg: &PolicyConfig, p: usize) -> AttentionShape {
    let s = &cfg.vlm;
    AttentionShape {
        n_heads: s.num_heads,
        n_kv_heads: s.num_kv_heads,
        head_dim: s.head_dim,
        prefix_len: p,
        prefix_valid: p,
        suffix_len: 0,
        suffix_valid: 0,
        block_len: 1,
        suffix_block_base: 1,
        prefix_tail_block1: cfg.state_token,
        suffix_head: 0,
        suffix_keys: SuffixKeys::UpToOwnBlock,
        queries_are_prefix: true,
        scale: 1.0 / (s.head_dim as f32).sqrt(),
    }
}

/// An expert self/joint layer's attention: `t` action tokens in blocks of `block_len` after a
/// `p`-token prefix (and, with [`PolicyConfig::suffix_state`], the state token ahead of them in
/// a block of its own), seeing `suffix_keys` of the suffix. Cross layers use the same shape with
/// [`SuffixKeys::None`].
pub fn expert_attention(
    cfg: &PolicyConfig,
    p: usize,
    t: usize,
    block_len: usize,
    suffix_keys: SuffixKeys,
) -> AttentionShape {
    let s = &cfg.expert;
    let head = usize::from(cfg.suffix_state);
    AttentionShape {
        n_heads: s.num_heads,
        n_kv_heads: s.num_kv_heads,
        head_dim: s.head_dim,
        prefix_len: p,
        prefix_valid: p,
        suffix_len: head + t,
        suffix_valid: head + t,
        block_len,
        suffix_block_base: if cfg.state_token { 2 } else { 1 },
        prefix_tail_block1: cfg.state_token,
        suffix_head: head,
        suffix_keys,
        queries_are_prefix: false,
        scale: 1.0 / (s.head_dim as f32).sqrt(),
    }
}

/// Layer `qkv`'s packed Q|K|V projection of normed `x` (plus its bias, if the stack has one),
/// RoPE applied to the q and k heads.
#[allow(clippy::too_many_arguments)]
fn qkv_rope<O: Ops>(
    o: &mut O,
    x: &O::T,
    qkv: &O::T,
    bias: Option<&O::T>,
    s: &StackConfig,
    positions: &O::Idx,
    table: &O::Rope,
) -> Result<O::T> {
    let stride = (s.num_heads + 2 * s.num_kv_heads) * s.head_dim;
    let mut out = linear_new(o, Linear::new(x, qkv, bias, Epilogue::None), stride)?;
    o.rope(&mut out, positions, table, s.num_heads + s.num_kv_heads)?;
    Ok(out)
}

/// The gated MLP on normed `x`, added into the residual stream `h` (plain or gated residual).
#[allow(clippy::too_many_arguments)]
fn mlp<O: Ops>(
    o: &mut O,
    x: &O::T,
    gate_up: &O::T,
    down: &O::T,
    s: &StackConfig,
    residual: Epilogue,
    gate: Option<Levels<'_, O>>,
    h: &mut O::T,
) -> Result<()> {
    let m = linear_new(o, Linear::new(x, gate_up, None, s.glu()), s.mlp_dim)?;
    let down = Linear {
        gate,
        ..Linear::new(&m, down, None, residual)
    };
    o.linear(down, h)
}

/// The RMS norm of a stack (its weight convention) with optional modulation.
fn rms<'a, O: Ops>(
    o: &mut O,
    x: &O::T,
    weight_mode: WeightMode,
    weight: Option<&O::T>,
    modulation: Option<Modulation<'a, O>>,
    eps: f32,
) -> Result<O::T> {
    o.norm(Norm {
        x,
        kind: NormKind::Rms,
        weight_mode,
        weight,
        bias: None,
        modulation,
        eps,
    })
}

/// The per-observation inputs of the prefix, in the layout [`PrefixLayout`] describes.
pub struct PrefixInputs<T> {
    /// `[max(text rows, 1), width]`: the prompt's token-embedding rows (gathered on the host from
    /// the token table, which stays there).
    pub prompt_rows: T,
    /// SmolVLA: `[P, max_state_dim]`, the normalised state in the last row, zeros elsewhere.
    pub state_rows: Option<T>,
    /// LingBot: `[1, max_state_dim]`, the normalised state (the suffix state token's input).
    pub suffix_state: Option<T>,
}

/// LingBot: the suffix state token's expert row `state_proj(state)` `[1, expert width]`, once
/// per observation (none for the other families).
pub fn suffix_state_row<O: Ops>(
    o: &mut O,
    w: &PolicyWeights<O::T>,
    inputs: &PrefixInputs<O::T>,
) -> Result<Option<O::T>> {
    let (Some(sp), Some(state)) = (&w.suffix_state_proj, &inputs.suffix_state) else {
        return Ok(None);
    };
    o.stage(Stage::part("prefix.state"));
    let lin = Linear::new(state, &sp.weight, Some(&sp.bias), Epilogue::None);
    linear_new(o, lin, sp.weight.rows()).map(Some)
}

/// The prefix embedding `h [P, width]`: the prompt's rows (×√width, [`PromptScale`]) after the image rows, zeros
/// where images go, and (SmolVLA) the state token's projection in the last row. Image tokens
/// are added by [`add_image_tokens`].
pub fn embed_prefix<O: Ops>(
    o: &mut O,
    cfg: &PolicyConfig,
    w: &PolicyWeights<O::T>,
    layout: &PrefixLayout,
    inputs: &PrefixInputs<O::T>,
) -> Result<O::T> {
    let (p, width) = (layout.len, cfg.vlm.width);
    let (image_rows, text_rows) = (layout.image_rows, layout.text_rows);
    o.stage(Stage::part("prefix.embed"));
    // Image and state rows get out-of-range ids: the gather writes zeros there.
    let ids: Vec<u32> = (0..p)
        .map(|r| {
            if r >= image_rows && r < image_rows + text_rows {
                (r - image_rows) as u32
            } else {
                u32::MAX
            }
        })
        .collect();
    let ids = o.indices(&ids)?;
    let mut h = o.zeros(&[p, width])?;
    let scale = match cfg.prompt_scale {
        PromptScale::SqrtWidth => (width as f32).sqrt(),
        PromptScale::One => 1.0,
    };
    o.gather(&ids, &inputs.prompt_rows, scale, false, &mut h)?;
    if let (Some(sp), Some(rows)) = (&w.state_proj, &inputs.state_rows) {
        // The state projection over every row (zeros but the last), its bias only on the last
        // row through its two-level bias table: one dispatch, and the rows it adds to stay exact.
        let levels = o.indices(&(0..p).map(|i| u32::from(i + 1 == p)).collect::<Vec<_>>())?;
        let lin = Linear {
            level_bias: Some(Levels {
                table: &sp.bias_levels,
                levels: &levels,
                row_stride: width,
                col_offset: 0,
            }),
            ..Linear::new(rows, &sp.weight, None, Epilogue::Residual)
        };
        o.linear(lin, &mut h)?;
    }
    Ok(h)
}

/// Adds camera `camera`'s tower output, ×the family's scale, into its rows of the prefix `h`.
pub fn add_image_tokens<O: Ops>(
    o: &mut O,
    cfg: &VisionConfig,
    layout: &PrefixLayout,
    camera: usize,
    tokens: &O::T,
    h: &mut O::T,
) -> Result<()> {
    let t = cfg.tokens();
    o.stage(Stage::layer("prefix.image", camera));
    let ids: Vec<u32> = (0..layout.len)
        .map(|r| {
            if r >= camera * t && r < (camera + 1) * t {
                (r - camera * t) as u32
            } else {
                u32::MAX
            }
        })
        .collect();
    let ids = o.indices(&ids)?;
    o.gather(&ids, tokens, cfg.connector.output_scale(), true, h)
}

/// Each expert layer's prefix K/V, and each VLM layer's packed post-RoPE Q|K|V.
pub type PrefillOutput<T> = (Vec<PrefixKv<T>>, Vec<T>);

/// The VLM layers over the prefix `h`.
pub fn vlm_layers<O: Ops>(
    o: &mut O,
    cfg: &PolicyConfig,
    w: &PolicyWeights<O::T>,
    mut h: O::T,
) -> Result<PrefillOutput<O::T>>
where
    O::T: Clone,
{
    let s = &cfg.vlm;
    let p = h.rows();
    let (hq, hkv, d) = (s.num_heads, s.num_kv_heads, s.head_dim);
    let stride = (hq + 2 * hkv) * d;
    let positions = o.indices(&(0..p as u32).collect::<Vec<_>>())?;
    let table = o.rope_table(s.rope_theta, d, 1, p.max(1))?;
    let shape = prefill_attention(cfg, p);
    let mut kv = Vec::with_capacity(w.vlm.len());
    let mut qkvs = Vec::with_capacity(w.vlm.len());
    for (i, (l, e)) in w.vlm.iter().zip(&w.expert).enumerate() {
        o.stage(Stage::layer("vlm", i));
        let x = rms(
            o,
            &h,
            s.norm_weight_mode(),
            Some(&l.input_norm),
            None,
            s.rms_norm_eps,
        )?;
        let qkv = qkv_rope(o, &x, &l.qkv, l.qkv_bias.as_ref(), s, &positions, &table)?;
        kv.push(match &e.attention {
            ExpertAttention::Cross { k, v, .. } => {
                // The expert's own projections of this layer's K and V.
                let mut ck = o.zeros(&[p, hkv * d])?;
                let mut cv = o.zeros(&[p, hkv * d])?;
                let kp = Linear {
                    x_cols: Some((hq * d, hkv * d)),
                    ..Linear::new(&qkv, k, None, Epilogue::None)
                };
                o.linear(kp, &mut ck)?;
                let vp = Linear {
                    x_cols: Some(((hq + hkv) * d, hkv * d)),
                    ..Linear::new(&qkv, v, None, Epilogue::None)
                };
                o.linear(vp, &mut cv)?;
                PrefixKv {
                    k: ck,
                    k_offset: 0,
                    v: cv,
                    v_offset: 0,
                    stride: hkv * d,
                }
            }
            ExpertAttention::Joint { .. } => PrefixKv {
                k: qkv.clone(),
                k_offset: hq * d,
                v: qkv.clone(),
                v_offset: (hq + hkv) * d,
                stride,
            },
        });
        // Later VLM computation reaches no expert layer.
        if i + 1 < w.expert.len() {
            vlm_block_rest(o, s, l, &qkv, shape, &mut h)?;
        }
        qkvs.push(qkv);
    }
    Ok((kv, qkvs))
}

/// A VLM layer after its QKV: attention, output projection, MLP, into `h`.
fn vlm_block_rest<O: Ops>(
    o: &mut O,
    s: &StackConfig,
    l: &VlmLayer<O::T>,
    qkv: &O::T,
    shape: AttentionShape,
    h: &mut O::T,
) -> Result<()> {
    let (hq, hkv, d) = (s.num_heads, s.num_kv_heads, s.head_dim);
    let stride = (hq + 2 * hkv) * d;
    let mut attn = o.zeros(&[h.rows(), hq * d])?;
    let view = |offset| View {
        tensor: qkv,
        offset,
        stride,
    };
    let a = Attention {
        q: view(0),
        prefix_k: Some(view(hq * d)),
        prefix_v: Some(view((hq + hkv) * d)),
        suffix_k: None,
        suffix_v: None,
        shape,
    };
    o.attention(a, &mut attn)?;
    o.linear(Linear::new(&attn, &l.o_proj, None, Epilogue::Residual), h)?;
    let x = rms(
        o,
        h,
        s.norm_weight_mode(),
        Some(&l.post_norm),
        None,
        s.rms_norm_eps,
    )?;
    mlp(o, &x, &l.gate_up, &l.down, s, Epilogue::Residual, None, h)
}

/// What the noise levels contribute to an expert pass: each token's level, and the per-level
/// tables the time conditioning was folded into at load.
pub struct Conditioning<'a, O: Ops> {
    /// One level index per suffix token.
    pub levels: &'a O::Idx,
    /// `[levels, sites · site_stride]`: per norm site scale, shift (and adaRMS's gate).
    pub norm_table: Option<&'a O::T>,
    /// Values per site in `norm_table`.
    pub site_stride: usize,
    /// SmolVLA: `[levels, width]`, the time half of `action_time_mlp_in` and its bias.
    pub action_time_bias: Option<&'a O::T>,
}

/// The expert's input projection of the action buffer `x [T, max_action_dim]` into `h`.
pub fn embed_suffix<O: Ops>(
    o: &mut O,
    w: &PolicyWeights<O::T>,
    x: &O::T,
    h: &mut O::T,
) -> Result<()> {
    let a = &w.action_in;
    o.stage(Stage::part("expert.in"));
    o.linear(Linear::new(x, &a.weight, Some(&a.bias), Epilogue::None), h)
}

/// The expert over the action tokens after [`embed_suffix`] (`h [T, width]`): the velocity
/// `[T, max_action_dim]`. `suffix` is the self/joint layers' attention shape. With a suffix
/// state token (`state_row`, [`suffix_state_row`]) the pass runs over `[state ; actions]`:
/// `cond.levels` then has an entry for the state row first.
#[allow(clippy::too_many_arguments)]
pub fn expert<O: Ops>(
    o: &mut O,
    cfg: &PolicyConfig,
    w: &PolicyWeights<O::T>,
    cond: &Conditioning<'_, O>,
    prefix: &[PrefixKv<O::T>],
    h: O::T,
    state_row: Option<&O::T>,
    suffix: AttentionShape,
) -> Result<O::T> {
    let s = &cfg.expert;
    let (width, hq, d) = (s.width, s.num_heads, s.head_dim);
    // The action rows move down one behind the state row (zero until it is added).
    let actions = h.rows();
    let h = match state_row {
        Some(_) => {
            let shift = o.indices(
                &[u32::MAX]
                    .into_iter()
                    .chain(0..actions as u32)
                    .collect::<Vec<_>>(),
            )?;
            let mut shifted = o.zeros(&[actions + 1, width])?;
            o.gather(&shift, &h, 1.0, false, &mut shifted)?;
            shifted
        }
        None => h,
    };
    let t = h.rows();
    let adarms = cfg.time_conditioning == TimeConditioning::AdaRms;
    o.stage(Stage::part("expert.in"));
    let mut hs = match (&w.action_time, cond.action_time_bias) {
        // SmolVLA: SiLU(W_action·a + [W_time·emb(t) + b](level)), then action_time_mlp_out.
        (Some(at), Some(atb)) if !adarms => {
            let mut h1 = o.zeros(&[t, width])?;
            let lin = Linear {
                level_bias: Some(Levels {
                    table: atb,
                    levels: cond.levels,
                    row_stride: width,
                    col_offset: 0,
                }),
                ..Linear::new(&h, &at.action_in, None, Epilogue::Silu)
            };
            o.linear(lin, &mut h1)?;
            let out = &at.out;
            linear_new(
                o,
                Linear::new(&h1, &out.weight, Some(&out.bias), Epilogue::None),
                width,
            )?
        }
        _ => h,
    };
    if let Some(state) = state_row {
        // The state row bypasses the action-time MLP: clear it, then add state_proj(state).
        let keep = o.indices(
            &[u32::MAX]
                .into_iter()
                .chain(1..t as u32)
                .collect::<Vec<_>>(),
        )?;
        let mut rows = o.zeros(&[t, width])?;
        o.gather(&keep, &hs, 1.0, false, &mut rows)?;
        let first = o.indices(
            &std::iter::once(0)
                .chain(std::iter::repeat_n(u32::MAX, t - 1))
                .collect::<Vec<_>>(),
        )?;
        o.gather(&first, state, 1.0, true, &mut rows)?;
        hs = rows;
    }
    // Two sites per layer, and the final norm's where it is modulated.
    let final_modulated = cfg.time_conditioning.final_norm_modulated();
    let row_stride = (2 * s.depth + usize::from(final_modulated)) * cond.site_stride;
    let modulation = |site: usize| {
        cond.norm_table.map(|table| Modulation {
            table,
            levels: cond.levels,
            row_stride,
            scale_offset: site * cond.site_stride,
            shift_offset: site * cond.site_stride + width,
        })
    };
    let gate = |site: usize| {
        cond.norm_table.map(|table| Levels {
            table,
            levels: cond.levels,
            row_stride,
            col_offset: site * cond.site_stride + 2 * width,
        })
    };
    let residual = if adarms {
        Epilogue::GatedResidual
    } else {
        Epilogue::Residual
    };
    // adaRMS norms have no gain: the modulation replaces it.
    let wm = if adarms {
        WeightMode::None
    } else {
        s.norm_weight_mode()
    };
    let p = suffix.prefix_len;
    let positions = o.indices(&(0..t as u32).map(|i| p as u32 + i).collect::<Vec<_>>())?;
    let cross_positions = o.indices(&(0..t as u32).collect::<Vec<_>>())?;
    let table = o.rope_table(s.rope_theta, d, 1, p + t)?;
    let mut attn = o.zeros(&[t, hq * d])?;
    for (i, (l, kv)) in w.expert.iter().zip(prefix).enumerate() {
        o.stage(Stage::layer("expert", i));
        let x = rms(
            o,
            &hs,
            wm,
            l.input_norm.as_ref(),
            modulation(2 * i),
            s.rms_norm_eps,
        )?;
        expert_attention_layer(
            o,
            s,
            l,
            kv,
            &x,
            (&positions, &cross_positions),
            &table,
            suffix,
            &mut attn,
        )?;
        let out = Linear {
            gate: gate(2 * i),
            ..Linear::new(&attn, &l.o_proj, None, residual)
        };
        o.linear(out, &mut hs)?;
        let x = rms(
            o,
            &hs,
            wm,
            l.post_norm.as_ref(),
            modulation(2 * i + 1),
            s.rms_norm_eps,
        )?;
        mlp(
            o,
            &x,
            &l.gate_up,
            &l.down,
            s,
            residual,
            gate(2 * i + 1),
            &mut hs,
        )?;
    }
    o.stage(Stage::part("expert.out"));
    let x = rms(
        o,
        &hs,
        wm,
        w.expert_norm.as_ref(),
        modulation(2 * s.depth).filter(|_| final_modulated),
        s.rms_norm_eps,
    )?;
    let x = match state_row {
        // The velocity is the action rows'.
        Some(_) => {
            let rows = o.indices(&(1..t as u32).collect::<Vec<_>>())?;
            let mut out = o.zeros(&[actions, width])?;
            o.gather(&rows, &x, 1.0, false, &mut out)?;
            out
        }
        None => x,
    };
    let a = &w.action_out;
    linear_new(
        o,
        Linear::new(&x, &a.weight, Some(&a.bias), Epilogue::None),
        cfg.max_action_dim,
    )
}

/// One expert layer's attention of normed `x` into `attn`: cross layers see the prefix only
/// (their queries rotated from position 0), self/joint layers the prefix and the suffix.
#[allow(clippy::too_many_arguments)]
fn expert_attention_layer<O: Ops>(
    o: &mut O,
    s: &StackConfig,
    l: &ExpertLayer<O::T>,
    kv: &PrefixKv<O::T>,
    x: &O::T,
    (positions, cross_positions): (&O::Idx, &O::Idx),
    table: &O::Rope,
    suffix: AttentionShape,
    attn: &mut O::T,
) -> Result<()> {
    let (hq, hkv, d) = (s.num_heads, s.num_kv_heads, s.head_dim);
    let (pk, pv) = kv.views::<O>();
    match &l.attention {
        ExpertAttention::Cross { q, .. } => {
            let mut q = linear_new(o, Linear::new(x, q, None, Epilogue::None), hq * d)?;
            o.rope(&mut q, cross_positions, table, hq)?;
            let a = Attention {
                q: View {
                    tensor: &q,
                    offset: 0,
                    stride: hq * d,
                },
                prefix_k: Some(pk),
                prefix_v: Some(pv),
                suffix_k: None,
                suffix_v: None,
                shape: AttentionShape {
                    suffix_keys: SuffixKeys::None,
                    ..suffix
                },
            };
            o.attention(a, attn)
        }
        ExpertAttention::Joint { qkv, bias } => {
            let stride = (hq + 2 * hkv) * d;
            let qkv = qkv_rope(o, x, qkv, bias.as_ref(), s, positions, table)?;
            let view = |offset| View {
                tensor: &qkv,
                offset,
                stride,
            };
            let a = Attention {
                q: view(0),
                prefix_k: Some(pk),
                prefix_v: Some(pv),
                suffix_k: Some(view(hq * d)),
                suffix_v: Some(view((hq + hkv) * d)),
                shape: suffix,
            };
            o.attention(a, attn)
        }
    }
}
