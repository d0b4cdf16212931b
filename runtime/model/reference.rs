//! The whole policy on the kernels' CPU twins: [`super::forward`] run by [`Eager`]. Slow, exact,
//! and the oracle the GPU plan is tested against.

use super::eager::Eager;
use super::forward::{self, Conditioning, PrefixInputs, PrefixKv};
use super::ops::{HostTensor, Ops};
use super::time::TimeTables;
use super::PrefixLayout;
use crate::config::vision::{check_image, VisionConfig};
use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::kernels::attention::SuffixKeys;
use crate::weights::schema::{resolve, HostSide, HostStore, PolicyWeights, VisionWeights};
use crate::weights::WeightSource;

/// A policy's weights on the host, resolved for the CPU twins.
pub struct Oracle {
    cfg: PolicyConfig,
    weights: PolicyWeights<HostTensor>,
    host: HostSide,
}

/// Per expert layer, the prefix K/V its queries attend to (see [`PrefixKv`]).
pub struct PrefixCache {
    /// Prefix tokens.
    pub len: usize,
    /// One entry per expert layer.
    pub kv: Vec<PrefixKv<HostTensor>>,
    /// Each VLM layer's own post-RoPE K/V, `[P, kv_heads·head_dim]` (what LeRobot caches).
    vlm_kv: Vec<(Vec<f32>, Vec<f32>)>,
    /// LingBot: the suffix state token's expert row.
    state_row: Option<HostTensor>,
}

impl PrefixCache {
    /// VLM layer `i`'s post-RoPE keys, `[P, kv_heads·head_dim]`.
    pub fn vlm_k(&self, i: usize) -> &[f32] {
        &self.vlm_kv[i].0
    }
    /// VLM layer `i`'s values.
    pub fn vlm_v(&self, i: usize) -> &[f32] {
        &self.vlm_kv[i].1
    }
}

/// What one expert pass is asked to do, beyond the weights: which noise level each suffix token
/// is at, and the suffix mask (its block length and which suffix keys a query sees). Every suffix
/// token is attended as valid: padded (cold-start) slots come after the real ones, so chunk-wise
/// causality (or the ablation's block-diagonal mask) already hides them.
#[derive(Clone, Debug)]
pub struct SuffixSpec {
    /// One level index per suffix token.
    pub levels: Vec<u32>,
    /// Suffix tokens per attention block.
    pub block_len: usize,
    /// Which suffix keys a query sees.
    pub suffix_keys: SuffixKeys,
}

impl Oracle {
    /// Resolves `cfg`'s weights from `src`.
    pub fn new(cfg: &PolicyConfig, src: &dyn WeightSource) -> Result<Oracle> {
        Oracle::with_progress(cfg, src, &mut |_| {})
    }

    /// [`Oracle::new`], reporting each tensor's name as it is read.
    pub fn with_progress(
        cfg: &PolicyConfig,
        src: &dyn WeightSource,
        progress: &mut dyn FnMut(&str),
    ) -> Result<Oracle> {
        cfg.validate()?;
        let (weights, host) = resolve(cfg, src, &mut HostStore, progress)?;
        Ok(Oracle {
            cfg: cfg.clone(),
            weights,
            host,
        })
    }

    /// The config.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The host-side weights (token table, time conditioning).
    pub fn host(&self) -> &HostSide {
        &self.host
    }

    /// The time-conditioning tables at noise levels `t`.
    pub fn time_tables(&self, t: &[f32]) -> TimeTables {
        TimeTables::new(&self.cfg, &self.host, t)
    }

    /// VLM prefill: the prefix embedding (image tokens of each camera, the prompt ×√width,
    /// SmolVLA's state token), then the layers whose K/V the expert reads. `state` is normalised
    /// and padded to max_state_dim; images are model-ready.
    pub fn prefill(
        &self,
        images: &[Vec<f32>],
        tokens: &[u32],
        state: &[f32],
    ) -> Result<PrefixCache> {
        let cfg = &self.cfg;
        let o = &mut Eager;
        let layout = PrefixLayout::new(cfg, images.len(), tokens.len());
        let width = cfg.vlm.width;
        let table = &self.host.embed_tokens.data;
        let mut rows = Vec::with_capacity(tokens.len().max(1) * width);
        for &t in tokens {
            rows.extend_from_slice(&table[t as usize * width..(t as usize + 1) * width]);
        }
        rows.resize(tokens.len().max(1) * width, 0.0);
        let state_rows = cfg.state_token.then(|| {
            let p = layout.len;
            let mut r = vec![0.0; p * cfg.max_state_dim];
            r[(p - 1) * cfg.max_state_dim..].copy_from_slice(state);
            HostTensor::new(&[p, cfg.max_state_dim], r)
        });
        let inputs = PrefixInputs {
            prompt_rows: HostTensor::new(&[tokens.len().max(1), width], rows),
            state_rows,
            suffix_state: cfg
                .suffix_state
                .then(|| HostTensor::new(&[1, cfg.max_state_dim], state.to_vec())),
        };
        let mut h = forward::embed_prefix(o, cfg, &self.weights, &layout, &inputs)?;
        let state_row = forward::suffix_state_row(o, &self.weights, &inputs)?;
        if let (Some(v), Some(vw)) = (&cfg.vision, &self.weights.vision) {
            for (c, img) in images.iter().enumerate() {
                let t = encode_image(v, vw, img)?;
                forward::add_image_tokens(o, v, &layout, c, &t, &mut h)?;
            }
        }
        let (kv, qkv) = forward::vlm_layers(o, cfg, &self.weights, h)?;
        let (hq, hkv, d) = (cfg.vlm.num_heads, cfg.vlm.num_kv_heads, cfg.vlm.head_dim);
        let p = layout.len;
        let cols = |t: &HostTensor, from: usize| -> Vec<f32> {
            let stride = t.shape[1];
            (0..p)
                .flat_map(|r| t.data[r * stride + from..r * stride + from + hkv * d].iter())
                .copied()
                .collect()
        };
        let vlm_kv = qkv
            .iter()
            .map(|t| (cols(t, hq * d), cols(t, (hq + hkv) * d)))
            .collect();
        Ok(PrefixCache {
            len: p,
            kv,
            vlm_kv,
            state_row,
        })
    }

    /// One expert pass over the suffix tokens `x` (`[T, max_action_dim]`, normalised actions at
    /// the noise levels of `spec.levels`): the velocity `[T, max_action_dim]`.
    pub fn expert(
        &self,
        tables: &TimeTables,
        prefix: &PrefixCache,
        x: &[f32],
        spec: &SuffixSpec,
    ) -> Result<Vec<f32>> {
        let cfg = &self.cfg;
        let o = &mut Eager;
        let (t, a, width) = (spec.levels.len(), cfg.max_action_dim, cfg.expert.width);
        if x.len() != t * a {
            return Err(Error::Input(format!(
                "{} buffer values for {t} tokens of {a}",
                x.len()
            )));
        }
        let n_levels = tables.t.len();
        let norm_table = (tables.site_stride > 0).then(|| {
            HostTensor::new(
                &[n_levels, tables.norm.len() / n_levels],
                tables.norm.clone(),
            )
        });
        let atb = (!tables.action_time_bias.is_empty())
            .then(|| HostTensor::new(&[n_levels, width], tables.action_time_bias.clone()));
        // A suffix state token takes the first action token's level.
        let levels: Vec<u32> = match &prefix.state_row {
            Some(_) => spec.levels[..1]
                .iter()
                .chain(&spec.levels)
                .copied()
                .collect(),
            None => spec.levels.clone(),
        };
        let cond = Conditioning::<Eager> {
            levels: &levels,
            norm_table: norm_table.as_ref(),
            site_stride: tables.site_stride,
            action_time_bias: atb.as_ref(),
        };
        let x = HostTensor::new(&[t, a], x.to_vec());
        let mut h = o.zeros(&[t, width])?;
        forward::embed_suffix(o, &self.weights, &x, &mut h)?;
        let shape = forward::expert_attention(cfg, prefix.len, t, spec.block_len, spec.suffix_keys);
        let state = prefix.state_row.as_ref();
        let v = forward::expert(o, cfg, &self.weights, &cond, &prefix.kv, h, state, shape)?;
        Ok(v.data)
    }

    /// The tower + connector on one model-ready image; see [`encode_image`].
    pub fn encode_image(&self, image: &[f32]) -> Result<Vec<f32>> {
        match (&self.cfg.vision, &self.weights.vision) {
            (Some(v), Some(w)) => Ok(encode_image(v, w, image)?.data),
            _ => Err(Error::Input("this policy has no vision tower".into())),
        }
    }
}

/// The tower + connector on the kernels' CPU twins: `[3, S, S]` → `[tokens, out_dim]`, unscaled.
pub fn encode_image(
    cfg: &VisionConfig,
    w: &VisionWeights<HostTensor>,
    image: &[f32],
) -> Result<HostTensor> {
    check_image(cfg, image)?;
    let s = cfg.image_size;
    let img = HostTensor::new(&[3, s, s], image.to_vec());
    forward::vision_tower(&mut Eager, cfg, w, &img)
}
