//! The one place tensor names live: the checkpoint schema (every tensor a config reads, with its
//! shape) and the typed per-layer weights it resolves into at load. After load nothing looks a
//! weight up by name: the forward pass holds [`PolicyWeights`] fields.
//!
//! Resolution packs what the kernels want packed (Q|K|V and gate|up as one matrix each, the patch
//! convolution as an im2col GEMM matrix, SmolVLA's `action_time_mlp_in` split into its action
//! half and its time half) and keeps on the host what only the host reads ([`HostSide`]: the time
//! conditioning, folded into per-level tables at load, and the token table, whose prompt rows
//! each observation gathers).

pub mod vision;
use super::HostTensor;
use super::WeightSource;
use crate::config::{Coupling, PolicyConfig, TimeConditioning};
use crate::error::Result;
use crate::gpu::DType;
pub use vision::VisionWeights;

/// Name and shape of every tensor a policy with this config reads, in a stable order.
pub fn schema(cfg: &PolicyConfig) -> Vec<(String, Vec<usize>)> {
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let mut add = |name: String, shape: &[usize]| v.push((name, shape.to_vec()));
    let (vl, ex) = (&cfg.vlm, &cfg.expert);
    let kv = vl.num_kv_heads * vl.head_dim;
    add(
        "vlm.embed_tokens.weight".into(),
        &[cfg.vocab_size, vl.width],
    );
    // Every VLM layer is required (checkpoints carry them all), though only the first
    // `expert.depth` layers' K/V are computed: nothing else of the VLM reaches the actions.
    for i in 0..vl.depth {
        let p = format!("vlm.layers.{i}");
        add(format!("{p}.input_layernorm.weight"), &[vl.width]);
        add(
            format!("{p}.self_attn.q_proj.weight"),
            &[vl.num_heads * vl.head_dim, vl.width],
        );
        add(format!("{p}.self_attn.k_proj.weight"), &[kv, vl.width]);
        add(format!("{p}.self_attn.v_proj.weight"), &[kv, vl.width]);
        if vl.qkv_bias {
            add(
                format!("{p}.self_attn.q_proj.bias"),
                &[vl.num_heads * vl.head_dim],
            );
            add(format!("{p}.self_attn.k_proj.bias"), &[kv]);
            add(format!("{p}.self_attn.v_proj.bias"), &[kv]);
        }
        add(
            format!("{p}.self_attn.o_proj.weight"),
            &[vl.width, vl.num_heads * vl.head_dim],
        );
        add(format!("{p}.post_attention_layernorm.weight"), &[vl.width]);
        add(format!("{p}.mlp.gate_proj.weight"), &[vl.mlp_dim, vl.width]);
        add(format!("{p}.mlp.up_proj.weight"), &[vl.mlp_dim, vl.width]);
        add(format!("{p}.mlp.down_proj.weight"), &[vl.width, vl.mlp_dim]);
    }
    if cfg.state_token {
        add("state_proj.weight".into(), &[vl.width, cfg.max_state_dim]);
        add("state_proj.bias".into(), &[vl.width]);
    }
    if cfg.suffix_state {
        add("state_proj.weight".into(), &[ex.width, cfg.max_state_dim]);
        add("state_proj.bias".into(), &[ex.width]);
    }
    let w = ex.width;
    let tc = cfg.time_conditioning;
    let norm_dense = tc.norm_modulations().map(|m| m * w);
    let norm_weight = tc.expert_norm_gain();
    let final_name = "expert.norm";
    let norm = |name: String, v: &mut Vec<(String, Vec<usize>)>| {
        if norm_weight {
            v.push((format!("{name}.weight"), vec![w]));
        }
        let modulated = name != final_name || tc.final_norm_modulated();
        match norm_dense {
            Some(_) if !modulated => {}
            // LingBot-VLA stores γ and β as two linears; they are packed as one dense at load.
            Some(_) if tc == TimeConditioning::ConcatEmbeddingFilm => {
                for part in ["gamma", "beta"] {
                    v.push((format!("{name}.{part}.weight"), vec![w, w]));
                    v.push((format!("{name}.{part}.bias"), vec![w]));
                }
            }
            Some(d) => {
                v.push((format!("{name}.dense.weight"), vec![d, w]));
                v.push((format!("{name}.dense.bias"), vec![d]));
            }
            None => {}
        }
    };
    for i in 0..ex.depth {
        let p = format!("expert.layers.{i}");
        norm(format!("{p}.input_layernorm"), &mut v);
        let cross = is_cross_layer(cfg, i);
        let kin = if cross { kv } else { w };
        v.push((
            format!("{p}.self_attn.q_proj.weight"),
            vec![ex.num_heads * ex.head_dim, w],
        ));
        v.push((format!("{p}.self_attn.k_proj.weight"), vec![kv, kin]));
        v.push((format!("{p}.self_attn.v_proj.weight"), vec![kv, kin]));
        if ex.qkv_bias {
            let q = ex.num_heads * ex.head_dim;
            v.push((format!("{p}.self_attn.q_proj.bias"), vec![q]));
            v.push((format!("{p}.self_attn.k_proj.bias"), vec![kv]));
            v.push((format!("{p}.self_attn.v_proj.bias"), vec![kv]));
        }
        v.push((
            format!("{p}.self_attn.o_proj.weight"),
            vec![w, ex.num_heads * ex.head_dim],
        ));
        norm(format!("{p}.post_attention_layernorm"), &mut v);
        v.push((format!("{p}.mlp.gate_proj.weight"), vec![ex.mlp_dim, w]));
        v.push((format!("{p}.mlp.up_proj.weight"), vec![ex.mlp_dim, w]));
        v.push((format!("{p}.mlp.down_proj.weight"), vec![w, ex.mlp_dim]));
    }
    norm(final_name.into(), &mut v);
    let a = cfg.max_action_dim;
    v.push(("action_in_proj.weight".into(), vec![w, a]));
    v.push(("action_in_proj.bias".into(), vec![w]));
    v.push(("action_out_proj.weight".into(), vec![a, w]));
    v.push(("action_out_proj.bias".into(), vec![a]));
    if tc.action_time_mlp() {
        v.push(("action_time_mlp_in.weight".into(), vec![w, 2 * w]));
        v.push(("action_time_mlp_in.bias".into(), vec![w]));
        v.push(("action_time_mlp_out.weight".into(), vec![w, w]));
        v.push(("action_time_mlp_out.bias".into(), vec![w]));
    }
    if tc.time_mlp() {
        for n in ["time_mlp_in", "time_mlp_out"] {
            v.push((format!("{n}.weight"), vec![w, w]));
            v.push((format!("{n}.bias"), vec![w]));
        }
    }
    if let Some(vision) = &cfg.vision {
        v.extend(vision.schema());
    }
    v
}

/// Whether expert layer `i` is a SmolVLA cross-attention layer (prefix keys only, through the
/// expert's k/v projections of the VLM's cached K/V).
pub fn is_cross_layer(cfg: &PolicyConfig, i: usize) -> bool {
    match cfg.coupling {
        Coupling::Joint => false,
        Coupling::Cross { self_attn_every_n } => !i.is_multiple_of(self_attn_every_n),
    }
}

/// Every weight tensor of `cfg` within flashvla's per-tensor limit, with checked arithmetic: the
/// config's field caps keep each product in range; this names the tensor when their combination
/// is still too large. Checked when a checkpoint opens and before any weight is resolved.
pub fn check_sizes(cfg: &PolicyConfig) -> Result<()> {
    use crate::config::{limits, product};
    for (name, shape) in schema(cfg) {
        let n = product(&name, &shape)?;
        if n > limits::TENSOR_ELEMENTS {
            return Err(crate::error::Error::Config(format!(
                "{name}: shape {shape:?} has {n} elements, beyond flashvla's limit of {} per tensor",
                limits::TENSOR_ELEMENTS
            )));
        }
    }
    Ok(())
}

/// Norm sites of the expert, in order: layer i input = 2i, layer i post-attention = 2i + 1,
/// final norm = 2·depth.
pub fn norm_sites(cfg: &PolicyConfig) -> Vec<String> {
    let mut v = Vec::new();
    for i in 0..cfg.expert.depth {
        v.push(format!("expert.layers.{i}.input_layernorm"));
        v.push(format!("expert.layers.{i}.post_attention_layernorm"));
    }
    v.push("expert.norm".into());
    v
}

/// A weight matrix and its bias.
#[derive(Clone, Debug)]
pub struct Affine<W> {
    /// `[out, in]`.
    pub weight: W,
    /// `[out]`.
    pub bias: W,
}

/// One VLM layer (only the first `expert.depth` are resolved: nothing later reaches the actions).
#[derive(Clone, Debug)]
pub struct VlmLayer<W> {
    /// RMSNorm gain before attention.
    pub input_norm: W,
    /// Packed Q|K|V projection.
    pub qkv: W,
    /// Its packed bias (`qkv_bias` stacks).
    pub qkv_bias: Option<W>,
    /// Attention output projection.
    pub o_proj: W,
    /// RMSNorm gain before the MLP.
    pub post_norm: W,
    /// Packed gate|up projection.
    pub gate_up: W,
    /// MLP output projection.
    pub down: W,
}

/// How an expert layer attends.
#[derive(Clone, Debug)]
pub enum ExpertAttention<W> {
    /// Prefix and suffix keys: the packed Q|K|V of the suffix tokens.
    Joint {
        /// Packed Q|K|V projection.
        qkv: W,
        /// Its packed bias (`qkv_bias` stacks).
        bias: Option<W>,
    },
    /// SmolVLA's cross-attention: prefix keys only, through the expert's own k/v projections of
    /// the VLM's K/V (applied in the prefill).
    Cross {
        /// Query projection.
        q: W,
        /// Projection of the VLM layer's keys.
        k: W,
        /// Projection of the VLM layer's values.
        v: W,
    },
}

/// One action-expert layer.
#[derive(Clone, Debug)]
pub struct ExpertLayer<W> {
    /// RMSNorm gains (none under adaRMS: the modulation replaces them).
    pub input_norm: Option<W>,
    /// See `input_norm`.
    pub post_norm: Option<W>,
    /// Q/K/V.
    pub attention: ExpertAttention<W>,
    /// Attention output projection.
    pub o_proj: W,
    /// Packed gate|up projection.
    pub gate_up: W,
    /// MLP output projection.
    pub down: W,
}

/// SmolVLA's action-time MLP on the GPU side: the action half of `action_time_mlp_in` (its time
/// half and bias fold into a per-level bias, [`HostSide`]) and `action_time_mlp_out`.
#[derive(Clone, Debug)]
pub struct ActionTime<W> {
    /// `action_time_mlp_in` columns `0..width`.
    pub action_in: W,
    /// `action_time_mlp_out`.
    pub out: Affine<W>,
}

/// SmolVLA's state projection. It runs over every prefix row (zeros but the state row) in one
/// dispatch, its bias added on the state row alone through a two-level bias table built here, at
/// load, so recording the forward reads nothing back from the device (the browser cannot block
/// on a readback).
#[derive(Clone, Debug)]
pub struct StateProj<W> {
    /// `[width, max_state_dim]`.
    pub weight: W,
    /// `[2 · width]`: level 0 zeros (the prompt and image rows), level 1 the bias (the state row).
    pub bias_levels: W,
}

/// Every weight the forward pass reads, resolved at load.
#[derive(Clone, Debug)]
pub struct PolicyWeights<W> {
    /// The VLM layers whose K/V the expert reads.
    pub vlm: Vec<VlmLayer<W>>,
    /// SmolVLA's state token projection.
    pub state_proj: Option<StateProj<W>>,
    /// LingBot-VLA's state projection to the expert width: the first suffix row.
    pub suffix_state_proj: Option<Affine<W>>,
    /// The expert layers.
    pub expert: Vec<ExpertLayer<W>>,
    /// The expert's final norm gain (none under adaRMS).
    pub expert_norm: Option<W>,
    /// Actions → expert width.
    pub action_in: Affine<W>,
    /// Expert width → velocity.
    pub action_out: Affine<W>,
    /// SmolVLA's action-time MLP.
    pub action_time: Option<ActionTime<W>>,
    /// The vision tower.
    pub vision: Option<VisionWeights<W>>,
}

/// Weights only the host reads.
#[derive(Clone, Debug)]
pub struct HostSide {
    /// `[vocab, width]`: each observation gathers its prompt's rows from it.
    pub embed_tokens: HostTensor,
    /// π0.5 / FlashVLA's time MLP (adaRMS and FiLM).
    pub time_mlp: Option<(Affine<HostTensor>, Affine<HostTensor>)>,
    /// Per modulated norm site ([`norm_sites`], less an unmodulated final norm), the dense layer
    /// that makes its scale/shift(/gate).
    pub norm_dense: Vec<Affine<HostTensor>>,
    /// SmolVLA: the time half of `action_time_mlp_in` and its bias.
    pub action_time_in: Option<Affine<HostTensor>>,
}

/// Where resolved weights go: what a matrix and a vector become (GPU tensors, host tensors).
pub trait Store {
    /// A resolved weight.
    type W;
    /// A 2-D weight in its stored precision.
    fn matrix(&mut self, shape: [usize; 2], stored: DType, data: Vec<f32>) -> Result<Self::W>;
    /// A vector (f32).
    fn vector(&mut self, data: Vec<f32>) -> Result<Self::W>;
}

/// Host tensors: the CPU twins' weights.
pub struct HostStore;

impl Store for HostStore {
    type W = HostTensor;
    fn matrix(&mut self, shape: [usize; 2], _: DType, data: Vec<f32>) -> Result<HostTensor> {
        Ok(HostTensor::new(&shape, data))
    }
    fn vector(&mut self, data: Vec<f32>) -> Result<HostTensor> {
        Ok(HostTensor::new(&[data.len()], data))
    }
}

/// Reads tensors from a source for a store.
struct Resolver<'a, S: Store> {
    src: &'a dyn WeightSource,
    store: &'a mut S,
    /// Called after each weight with its name, for load progress.
    progress: &'a mut dyn FnMut(&str),
}

impl<S: Store> Resolver<'_, S> {
    fn values(&mut self, name: &str) -> Result<Vec<f32>> {
        let v = self.src.values(name)?;
        (self.progress)(name);
        Ok(v)
    }
    fn host(&mut self, name: &str, shape: &[usize]) -> Result<HostTensor> {
        Ok(HostTensor::new(shape, self.values(name)?))
    }
    fn host_affine(&mut self, name: &str, out: usize, inp: usize) -> Result<Affine<HostTensor>> {
        Ok(Affine {
            weight: self.host(&format!("{name}.weight"), &[out, inp])?,
            bias: self.host(&format!("{name}.bias"), &[out])?,
        })
    }
    /// The rows of `parts` stacked into one matrix `[Σ rows, cols]`, stored as the first part.
    fn rows(&mut self, parts: &[String], cols: usize) -> Result<S::W> {
        let stored = self.src.stored(&parts[0])?;
        let mut data = Vec::new();
        for p in parts {
            data.extend(self.values(p)?);
        }
        self.store.matrix([data.len() / cols, cols], stored, data)
    }
    fn matrix(&mut self, name: &str, cols: usize) -> Result<S::W> {
        self.rows(&[name.to_string()], cols)
    }
    fn vector(&mut self, name: &str) -> Result<S::W> {
        let v = self.values(name)?;
        self.store.vector(v)
    }
    /// Rows of `parts`' biases stacked into one vector.
    fn vector_rows(&mut self, parts: &[String]) -> Result<S::W> {
        let mut data = Vec::new();
        for p in parts {
            data.extend(self.values(p)?);
        }
        self.store.vector(data)
    }
    fn affine(&mut self, name: &str, cols: usize) -> Result<Affine<S::W>> {
        Ok(Affine {
            weight: self.matrix(&format!("{name}.weight"), cols)?,
            bias: self.vector(&format!("{name}.bias"))?,
        })
    }
    /// `{q,k,v}_proj.{kind}` of `pre`.
    fn qkv_names(pre: &str, kind: &str) -> Vec<String> {
        ["q", "k", "v"]
            .map(|x| format!("{pre}.self_attn.{x}_proj.{kind}"))
            .to_vec()
    }
    fn gate_up(&mut self, pre: &str, width: usize) -> Result<S::W> {
        let parts = ["gate", "up"].map(|x| format!("{pre}.mlp.{x}_proj.weight"));
        self.rows(&parts, width)
    }
}

/// Resolves `cfg`'s weights from `src` into `store` (and the host-side tensors into host memory),
/// each tensor read once; `progress` is told each tensor's name as it is read.
pub fn resolve<S: Store>(
    cfg: &PolicyConfig,
    src: &dyn WeightSource,
    store: &mut S,
    progress: &mut dyn FnMut(&str),
) -> Result<(PolicyWeights<S::W>, HostSide)> {
    check_sizes(cfg)?;
    let mut r = Resolver {
        src,
        store,
        progress,
    };
    let (vl, ex) = (&cfg.vlm, &cfg.expert);
    let mut vlm = Vec::with_capacity(ex.depth);
    for i in 0..ex.depth {
        let pre = format!("vlm.layers.{i}");
        vlm.push(VlmLayer {
            input_norm: r.vector(&format!("{pre}.input_layernorm.weight"))?,
            qkv: r.rows(&Resolver::<S>::qkv_names(&pre, "weight"), vl.width)?,
            qkv_bias: vl
                .qkv_bias
                .then(|| r.vector_rows(&Resolver::<S>::qkv_names(&pre, "bias")))
                .transpose()?,
            o_proj: r.matrix(
                &format!("{pre}.self_attn.o_proj.weight"),
                vl.num_heads * vl.head_dim,
            )?,
            post_norm: r.vector(&format!("{pre}.post_attention_layernorm.weight"))?,
            gate_up: r.gate_up(&pre, vl.width)?,
            down: r.matrix(&format!("{pre}.mlp.down_proj.weight"), vl.mlp_dim)?,
        });
    }
    let state_proj = if cfg.state_token {
        let weight = r.matrix("state_proj.weight", cfg.max_state_dim)?;
        let mut levels = vec![0.0; vl.width];
        levels.extend(r.values("state_proj.bias")?);
        Some(StateProj {
            weight,
            bias_levels: r.store.vector(levels)?,
        })
    } else {
        None
    };
    let suffix_state_proj = cfg
        .suffix_state
        .then(|| r.affine("state_proj", cfg.max_state_dim))
        .transpose()?;
    let w = ex.width;
    let gains = cfg.time_conditioning.expert_norm_gain();
    let kv = vl.num_kv_heads * vl.head_dim;
    let mut expert = Vec::with_capacity(ex.depth);
    for i in 0..ex.depth {
        let pre = format!("expert.layers.{i}");
        let gain = |r: &mut Resolver<S>, n: &str| -> Result<Option<S::W>> {
            gains
                .then(|| r.vector(&format!("{pre}.{n}.weight")))
                .transpose()
        };
        let input_norm = gain(&mut r, "input_layernorm")?;
        let attention = if is_cross_layer(cfg, i) {
            let p = |x: &str| format!("{pre}.self_attn.{x}_proj.weight");
            ExpertAttention::Cross {
                q: r.matrix(&p("q"), w)?,
                k: r.matrix(&p("k"), kv)?,
                v: r.matrix(&p("v"), kv)?,
            }
        } else {
            ExpertAttention::Joint {
                qkv: r.rows(&Resolver::<S>::qkv_names(&pre, "weight"), w)?,
                bias: ex
                    .qkv_bias
                    .then(|| r.vector_rows(&Resolver::<S>::qkv_names(&pre, "bias")))
                    .transpose()?,
            }
        };
        let o_proj = r.matrix(
            &format!("{pre}.self_attn.o_proj.weight"),
            ex.num_heads * ex.head_dim,
        )?;
        let post_norm = gain(&mut r, "post_attention_layernorm")?;
        expert.push(ExpertLayer {
            input_norm,
            post_norm,
            attention,
            o_proj,
            gate_up: r.gate_up(&pre, w)?,
            down: r.matrix(&format!("{pre}.mlp.down_proj.weight"), ex.mlp_dim)?,
        });
    }
    let expert_norm = if gains {
        Some(r.vector("expert.norm.weight")?)
    } else {
        None
    };
    let a = cfg.max_action_dim;
    let action_in = r.affine("action_in_proj", a)?;
    let action_out = r.affine("action_out_proj", w)?;
    let mut action_time = None;
    let mut action_time_in = None;
    if cfg.time_conditioning.action_time_mlp() {
        // [W_action | W_time] · [a ‖ emb(t)]: the action half is a GEMM per tick, the time half
        // (and the bias) a per-level bias computed once.
        let stored = src.stored("action_time_mlp_in.weight")?;
        let full = r.values("action_time_mlp_in.weight")?;
        let half = |from: usize| -> Vec<f32> {
            (0..w)
                .flat_map(|row| full[row * 2 * w + from..row * 2 * w + from + w].to_vec())
                .collect()
        };
        let (action_half, time_half) = (half(0), half(w));
        action_time = Some(ActionTime {
            action_in: r.store.matrix([w, w], stored, action_half)?,
            out: r.affine("action_time_mlp_out", w)?,
        });
        action_time_in = Some(Affine {
            weight: HostTensor::new(&[w, w], time_half),
            bias: r.host("action_time_mlp_in.bias", &[w])?,
        });
    }
    let tc = cfg.time_conditioning;
    let dense = tc.norm_modulations().unwrap_or(0) * w;
    let mut time_mlp = None;
    let mut norm_dense = Vec::new();
    if tc.time_mlp() {
        time_mlp = Some((
            r.host_affine("time_mlp_in", w, w)?,
            r.host_affine("time_mlp_out", w, w)?,
        ));
    }
    if dense > 0 {
        let sites = norm_sites(cfg);
        let last = sites.len() - 1;
        for (i, site) in sites.iter().enumerate() {
            // An unmodulated final norm (LingBot-VLA) has no site in the tables.
            if i == last && !tc.final_norm_modulated() {
                continue;
            }
            norm_dense.push(if tc == TimeConditioning::ConcatEmbeddingFilm {
                let (g, b) = (
                    r.host_affine(&format!("{site}.gamma"), w, w)?,
                    r.host_affine(&format!("{site}.beta"), w, w)?,
                );
                Affine {
                    weight: HostTensor::new(&[dense, w], [g.weight.data, b.weight.data].concat()),
                    bias: HostTensor::new(&[dense], [g.bias.data, b.bias.data].concat()),
                }
            } else {
                r.host_affine(&format!("{site}.dense"), dense, w)?
            });
        }
    }
    let vision = cfg.vision.as_ref().map(|v| r.vision(v)).transpose()?;
    let embed_tokens = r.host("vlm.embed_tokens.weight", &[cfg.vocab_size, vl.width])?;
    Ok((
        PolicyWeights {
            vlm,
            state_proj,
            suffix_state_proj,
            expert,
            expert_norm,
            action_in,
            action_out,
            action_time,
            vision,
        },
        HostSide {
            embed_tokens,
            time_mlp,
            norm_dense,
            action_time_in,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::demo::{pi05_flashvla_tiny, random_tensors, smolvla_flashvla_tiny};

    /// The resolver reads exactly the schema's tensors, except the VLM layers no expert layer
    /// reads: the two lists of names cannot drift apart.
    #[test]
    fn the_resolver_reads_what_the_schema_lists() {
        let mut vision_cfg = smolvla_flashvla_tiny();
        vision_cfg.vision = Some(crate::model::demo::smolvla_vision_tiny());
        vision_cfg.cameras = vec!["top".into()];
        let mut deep = pi05_flashvla_tiny();
        deep.vlm.depth += 2;
        for cfg in [smolvla_flashvla_tiny(), deep, vision_cfg] {
            let src =
                super::super::HostWeights::from_tensors(&cfg, random_tensors(&cfg, 1), DType::F32)
                    .unwrap();
            let mut read = std::collections::BTreeSet::new();
            resolve(&cfg, &src, &mut HostStore, &mut |n| {
                read.insert(n.to_string());
            })
            .unwrap();
            let want: std::collections::BTreeSet<String> = schema(&cfg)
                .into_iter()
                .map(|(n, _)| n)
                .filter(|n| {
                    let layer = n
                        .strip_prefix("vlm.layers.")
                        .and_then(|r| r.split('.').next())
                        .and_then(|i| i.parse::<usize>().ok());
                    layer.is_none_or(|i| i < cfg.expert.depth)
                })
                .collect();
            assert_eq!(read, want, "{:?}", cfg.family);
        }
    }
}
