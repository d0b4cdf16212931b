//! The vision towers on one model-ready image, written against [`Ops`] like the rest of the
//! forward pass ([`super::forward`]): SigLIP (SmolVLA, π0.5) and Qwen2.5-VL (LingBot-VLA).

use super::ops::{linear_new, Attention, Linear, Norm, Ops, Shaped, Stage, View};
use super::windows::WindowLayout;
use crate::config::vision::{Connector, Tower, VisionConfig};
use crate::error::Result;
use crate::kernels::linear::Epilogue;
use crate::kernels::norm::{NormKind, WeightMode};
use crate::weights::schema::vision::{QwenWeights, SiglipWeights, VisionWeights};
use crate::weights::schema::Affine;

/// Qwen2.5-VL's vision RoPE base (HF `VisionRotaryEmbedding`'s default; the config has none).
const QWEN_VISION_ROPE_THETA: f32 = 10_000.0;

/// The tower and connector on one model-ready image `[3, S, S]`: `[tokens, out_dim]`, unscaled
/// (the prefix applies [`Connector::output_scale`]).
pub fn vision_tower<O: Ops>(
    o: &mut O,
    cfg: &VisionConfig,
    w: &VisionWeights<O::T>,
    image: &O::T,
) -> Result<O::T> {
    match w {
        VisionWeights::Siglip(w) => siglip(o, cfg, w, image),
        VisionWeights::Qwen(w) => qwen(o, cfg, w, image),
    }
}

/// The SigLIP tower and its connector.
fn siglip<O: Ops>(
    o: &mut O,
    cfg: &VisionConfig,
    w: &SiglipWeights<O::T>,
    image: &O::T,
) -> Result<O::T> {
    let (d, inter, n) = (cfg.hidden_size, cfg.intermediate_size, cfg.patches());
    o.stage(Stage::part("vision.embed"));
    let cols = o.im2col(image, cfg.patch_size)?;
    // h = position embedding + (patches · Wᵀ + b).
    let ids = o.indices(&(0..n as u32).collect::<Vec<_>>())?;
    let mut h = o.zeros(&[n, d])?;
    o.gather(&ids, &w.position, 1.0, false, &mut h)?;
    let patch = Linear::new(
        &cols,
        &w.patch.weight,
        Some(&w.patch.bias),
        Epilogue::Residual,
    );
    o.linear(patch, &mut h)?;
    let layer_norm = |o: &mut O, x: &O::T, a: &Affine<O::T>| {
        o.norm(Norm {
            x,
            kind: NormKind::Layer,
            weight_mode: WeightMode::Plain,
            weight: Some(&a.weight),
            bias: Some(&a.bias),
            modulation: None,
            eps: cfg.layer_norm_eps,
        })
    };
    let shape = cfg.attention_shape();
    for (i, l) in w.layers.iter().enumerate() {
        o.stage(Stage::layer("vision", i));
        let x = layer_norm(o, &h, &l.norm1)?;
        let qkv = linear_new(
            o,
            Linear::new(&x, &l.qkv.weight, Some(&l.qkv.bias), Epilogue::None),
            3 * d,
        )?;
        let mut attn = o.zeros(&[n, d])?;
        o.attention(packed_attention(&qkv, d, shape), &mut attn)?;
        let out = Linear::new(&attn, &l.out.weight, Some(&l.out.bias), Epilogue::Residual);
        o.linear(out, &mut h)?;
        let x = layer_norm(o, &h, &l.norm2)?;
        let m = linear_new(
            o,
            Linear::new(&x, &l.fc1.weight, Some(&l.fc1.bias), Epilogue::GeluTanh),
            inter,
        )?;
        let fc2 = Linear::new(&m, &l.fc2.weight, Some(&l.fc2.bias), Epilogue::Residual);
        o.linear(fc2, &mut h)?;
    }
    o.stage(Stage::part("vision.connector"));
    let y = layer_norm(o, &h, &w.post_norm)?;
    let out_dim = cfg.connector.out_dim();
    match cfg.connector {
        Connector::PixelShuffle { scale, .. } => {
            let sh = o.pixel_shuffle(&y, scale)?;
            linear_new(
                o,
                Linear::new(&sh, &w.connector, None, Epilogue::None),
                out_dim,
            )
        }
        Connector::Linear { .. } | Connector::PatchMerger { .. } => {
            let bias = w.connector_bias.as_ref();
            linear_new(
                o,
                Linear::new(&y, &w.connector, bias, Epilogue::None),
                out_dim,
            )
        }
    }
}

/// Self-attention over packed Q|K|V rows `[rows, 3·D]` (head `h` of Q at `h·head_dim`, of K at
/// `D + h·head_dim`, of V at `2D + …`): the keys are the prefix's where the queries are
/// (SigLIP), else the suffix's (Qwen's windows).
fn packed_attention<O: Ops>(
    qkv: &O::T,
    d: usize,
    shape: crate::kernels::attention::AttentionShape,
) -> Attention<'_, O> {
    let view = |offset| View {
        tensor: qkv,
        offset,
        stride: 3 * d,
    };
    let (k, v) = (Some(view(d)), Some(view(2 * d)));
    let prefix = shape.queries_are_prefix;
    Attention {
        q: view(0),
        prefix_k: if prefix { k } else { None },
        prefix_v: if prefix { v } else { None },
        suffix_k: if prefix { None } else { k },
        suffix_v: if prefix { None } else { v },
        shape,
    }
}

/// Qwen2.5-VL's tower and patch merger. The patches run in window order; each block attends
/// within its window (the whole image at `fullatt_block_indexes`); the merger concatenates each
/// merge unit's patches, which window order keeps consecutive; its tokens go back to merge order.
fn qwen<O: Ops>(
    o: &mut O,
    cfg: &VisionConfig,
    w: &QwenWeights<O::T>,
    image: &O::T,
) -> Result<O::T> {
    let Tower::Qwen2_5 {
        ref fullatt_block_indexes,
        ..
    } = cfg.tower
    else {
        unreachable!("Qwen weights resolve from a qwen2_5 tower only")
    };
    let (d, n, g, merge) = (cfg.hidden_size, cfg.patches(), cfg.grid(), cfg.merge());
    let window = cfg.window_units().unwrap_or(1);
    let layout = WindowLayout::new(g, g, merge, window)?;
    o.stage(Stage::part("vision.embed"));
    // im2col rows are row-major over the patch grid; gather them into window order.
    let cols = o.im2col(image, cfg.patch_size)?;
    let order: Vec<u32> = layout
        .positions
        .iter()
        .map(|&[y, x]| y * g as u32 + x)
        .collect();
    let mut rows = o.zeros(&[n, cols.cols()])?;
    let order = o.indices(&order)?;
    o.gather(&order, &cols, 1.0, false, &mut rows)?;
    let mut h = linear_new(o, Linear::new(&rows, &w.patch, None, Epilogue::None), d)?;
    let flat: Vec<u32> = layout.positions.iter().flatten().copied().collect();
    let positions = o.indices(&flat)?;
    let table = o.rope_table(QWEN_VISION_ROPE_THETA, cfg.head_dim(), 2, g)?;
    let rms = |o: &mut O, x: &O::T, weight: &O::T| {
        o.norm(Norm {
            x,
            kind: NormKind::Rms,
            weight_mode: WeightMode::Plain,
            weight: Some(weight),
            bias: None,
            modulation: None,
            eps: cfg.layer_norm_eps,
        })
    };
    // Windows are equal (validated): one block each.
    let windowed = cfg.window_attention_shape(layout.window_lens()[0]);
    let full = cfg.window_attention_shape(n);
    for (i, l) in w.layers.iter().enumerate() {
        o.stage(Stage::layer("vision", i));
        let x = rms(o, &h, &l.norm1)?;
        let qkv = Linear::new(&x, &l.qkv.weight, Some(&l.qkv.bias), Epilogue::None);
        let mut qkv = linear_new(o, qkv, 3 * d)?;
        o.rope(&mut qkv, &positions, &table, 2 * cfg.num_attention_heads)?;
        let shape = if fullatt_block_indexes.contains(&i) {
            full
        } else {
            windowed
        };
        let mut attn = o.zeros(&[n, d])?;
        o.attention(packed_attention(&qkv, d, shape), &mut attn)?;
        let proj = Linear::new(
            &attn,
            &l.proj.weight,
            Some(&l.proj.bias),
            Epilogue::Residual,
        );
        o.linear(proj, &mut h)?;
        let x = rms(o, &h, &l.norm2)?;
        let gate_up = Linear::new(
            &x,
            &l.gate_up.weight,
            Some(&l.gate_up.bias),
            Epilogue::SwiGlu,
        );
        let m = linear_new(o, gate_up, cfg.intermediate_size)?;
        let down = Linear::new(&m, &l.down.weight, Some(&l.down.bias), Epilogue::Residual);
        o.linear(down, &mut h)?;
    }
    o.stage(Stage::part("vision.connector"));
    let y = rms(o, &h, &w.merger_norm)?;
    let (units, merged) = (n / (merge * merge), d * merge * merge);
    let y = o.reshape(&y, &[units, merged])?;
    let m = &w.merger_in;
    let z = linear_new(
        o,
        Linear::new(&y, &m.weight, Some(&m.bias), Epilogue::GeluErf),
        merged,
    )?;
    let m = &w.merger_out;
    let out_dim = cfg.connector.out_dim();
    let tokens = linear_new(
        o,
        Linear::new(&z, &m.weight, Some(&m.bias), Epilogue::None),
        out_dim,
    )?;
    let restore = o.indices(&layout.restore())?;
    let mut out = o.zeros(&[units, out_dim])?;
    o.gather(&restore, &tokens, 1.0, false, &mut out)?;
    Ok(out)
}
