//! Policies: the typed config, canonical checkpoints, the precomputed time conditioning, and the
//! forward pass. [`reference`] runs the whole policy on the kernels' CPU twins — slow, exact, and
//! the oracle the GPU path is tested against.

pub mod config;
pub mod demo;
pub mod image;
pub mod layouts;
pub mod processor;
pub mod prompt;
pub mod reference;
pub mod vision;
pub mod weights;

use crate::error::{Error, Result};
use crate::gpu::DType;
use crate::kernels::attention::{AttentionShape, SuffixKeys};
use crate::kernels::{embed, linear};
use config::{Family, PolicyConfig, TimeConditioning};
use std::collections::HashMap;
use weights::Checkpoint;

/// Where weights come from, one tensor at a time: a checkpoint (memory-mapped), in-memory
/// tensors, or a deterministic random generator (benchmarks). Loading goes through it tensor by
/// tensor, so a 3.4 B-parameter policy never sits in host memory as f32 all at once.
pub trait WeightSource {
    /// The tensor's values in f32, exactly as stored (its shape is the schema's).
    fn values(&self, name: &str) -> Result<Vec<f32>>;
    /// How the tensor is stored (the GPU keeps that precision).
    fn stored(&self, name: &str) -> Result<DType>;
}

impl WeightSource for Checkpoint {
    fn values(&self, name: &str) -> Result<Vec<f32>> {
        self.f32(name)
    }
    fn stored(&self, name: &str) -> Result<DType> {
        self.dtype(name)
    }
}

/// A matrix the kernels want in another arrangement than the checkpoint's, built from stored
/// tensors.
enum Pack {
    /// Rows of the parts, in order (Q|K|V in one matrix, gate|up in one: one dispatch each).
    Rows(Vec<String>),
    /// The same values under another shape (the patch convolution as an im2col GEMM matrix).
    Same(String),
    /// Columns `from..to` of a matrix (SmolVLA's action_time_mlp_in: its action half is a GEMM,
    /// its time half folds into a per-level bias).
    Columns { of: String, from: usize, to: usize },
}

impl Pack {
    fn parts(&self) -> Vec<&str> {
        match self {
            Pack::Rows(p) => p.iter().map(String::as_str).collect(),
            Pack::Same(n) | Pack::Columns { of: n, .. } => vec![n],
        }
    }
}

/// Every packed tensor of `cfg`: (name, shape, how).
fn packs(cfg: &PolicyConfig) -> Vec<(String, Vec<usize>, Pack)> {
    let shapes: HashMap<String, Vec<usize>> = weights::schema(cfg).into_iter().collect();
    let rows = |names: Vec<String>| -> (Vec<usize>, Pack) {
        let r: usize = names.iter().map(|n| shapes[n][0]).sum();
        let mut shape = shapes[&names[0]].clone();
        shape[0] = r;
        (shape, Pack::Rows(names))
    };
    let mut out = Vec::new();
    for stack in ["vlm", "expert"] {
        for i in 0..cfg.expert.depth {
            let p = format!("{stack}.layers.{i}");
            if !(stack == "expert" && weights::is_cross_layer(cfg, i)) {
                let qkv = ["q", "k", "v"].map(|x| format!("{p}.self_attn.{x}_proj.weight"));
                let (shape, pack) = rows(qkv.to_vec());
                out.push((format!("{p}.self_attn.qkv.weight"), shape, pack));
            }
            let gu = ["gate", "up"].map(|x| format!("{p}.mlp.{x}_proj.weight"));
            let (shape, pack) = rows(gu.to_vec());
            out.push((format!("{p}.mlp.gate_up.weight"), shape, pack));
        }
    }
    if let Some(v) = &cfg.vision {
        let d = v.hidden_size;
        for l in 0..v.num_hidden_layers {
            let p = format!("vision.layers.{l}.self_attn");
            for kind in ["weight", "bias"] {
                let parts = ["q", "k", "v"].map(|x| format!("{p}.{x}_proj.{kind}"));
                let (shape, pack) = rows(parts.to_vec());
                out.push((format!("{p}.qkv.{kind}"), shape, pack));
            }
        }
        // The patch convolution as a GEMM: [D, 3, p, p] viewed as [D, 3·p·p] (im2col order).
        let conv = &shapes["vision.patch_embedding.weight"];
        let cols = conv.iter().product::<usize>() / d;
        out.push((
            "vision.patch_matrix.weight".into(),
            vec![d, cols],
            Pack::Same("vision.patch_embedding.weight".into()),
        ));
        out.push((
            "vision.patch_matrix.bias".into(),
            vec![d],
            Pack::Same("vision.patch_embedding.bias".into()),
        ));
    }
    if cfg.family == Family::Smolvla {
        let w = cfg.expert.width;
        for (half, from) in [("action", 0), ("time", w)] {
            out.push((
                format!("action_time_mlp_in.{half}.weight"),
                vec![w, w],
                Pack::Columns {
                    of: "action_time_mlp_in.weight".into(),
                    from,
                    to: from + w,
                },
            ));
        }
    }
    out
}

fn pack_values(src: &dyn WeightSource, shape: &[usize], pack: &Pack) -> Result<Vec<f32>> {
    Ok(match pack {
        Pack::Rows(parts) => {
            let mut v = Vec::with_capacity(shape.iter().product());
            for p in parts {
                v.extend(src.values(p)?);
            }
            v
        }
        Pack::Same(n) => src.values(n)?,
        Pack::Columns { of, from, to } => {
            let full = src.values(of)?;
            let cols = full.len() / shape[0];
            (0..shape[0])
                .flat_map(|r| full[r * cols + from..r * cols + to].to_vec())
                .collect()
        }
    })
}

/// Tensors only the host reads: the time conditioning, folded into [`TimeTables`] at load, and
/// the token table, whose prompt rows each observation gathers and uploads.
fn host_only(name: &str) -> bool {
    name.starts_with("time_mlp_")
        || name.contains(".dense.")
        || name == "action_time_mlp_in.time.weight"
        || name == "action_time_mlp_in.bias"
        || name == "vlm.embed_tokens.weight"
}

/// What a [`HostWeights`] holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HostScope {
    /// Every tensor and every packed matrix: the CPU-twin backend.
    All,
    /// Only what the host itself reads when the GPU holds the model: the time conditioning and
    /// the token table.
    HostSide,
}

/// Visits, one at a time, every tensor a GPU holds for `cfg` — (name, shape, stored dtype,
/// values) — reading each from `src` only when it is visited. Packed matrices replace their
/// parts, and the host-only tensors stay off it, so nothing is uploaded twice.
pub fn for_each_gpu_tensor(
    cfg: &PolicyConfig,
    src: &dyn WeightSource,
    mut visit: impl FnMut(&str, &[usize], DType, Vec<f32>) -> Result<()>,
) -> Result<()> {
    let packs = packs(cfg);
    let consumed: std::collections::HashSet<&str> =
        packs.iter().flat_map(|(_, _, p)| p.parts()).collect();
    for (name, shape) in weights::schema(cfg) {
        if consumed.contains(name.as_str()) || host_only(&name) {
            continue;
        }
        visit(&name, &shape, src.stored(&name)?, src.values(&name)?)?;
    }
    for (name, shape, pack) in &packs {
        if host_only(name) {
            continue;
        }
        let stored = src.stored(pack.parts()[0])?;
        visit(name, shape, stored, pack_values(src, shape, pack)?)?;
    }
    Ok(())
}

/// Weights on the host in f32 (exactly the stored values), plus the packed matrices the kernels
/// want (see [`Pack`]), for `scope`.
pub struct HostWeights {
    map: HashMap<String, HostTensor>,
}

struct HostTensor {
    shape: Vec<usize>,
    data: Vec<f32>,
    /// How the checkpoint stored it (a packed matrix takes its parts' dtype).
    stored: DType,
}

impl WeightSource for HostWeights {
    fn values(&self, name: &str) -> Result<Vec<f32>> {
        self.map
            .get(name)
            .map(|t| t.data.clone())
            .ok_or_else(|| Error::Input(format!("missing tensor {name}")))
    }
    fn stored(&self, name: &str) -> Result<DType> {
        self.map
            .get(name)
            .map(|t| t.stored)
            .ok_or_else(|| Error::Input(format!("missing tensor {name}")))
    }
}

/// In-memory tensors rounded to one stored dtype (random weights for tests and the demo).
struct TensorMap<'a> {
    tensors: &'a std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    stored: DType,
}

impl WeightSource for TensorMap<'_> {
    fn values(&self, name: &str) -> Result<Vec<f32>> {
        let (_, v) = self
            .tensors
            .get(name)
            .ok_or_else(|| Error::Input(format!("missing tensor {name}")))?;
        Ok(v.iter().map(|&x| self.stored.round(x)).collect())
    }
    fn stored(&self, _: &str) -> Result<DType> {
        Ok(self.stored)
    }
}

impl HostWeights {
    pub fn load(ck: &Checkpoint) -> Result<HostWeights> {
        HostWeights::from_source(&ck.config, ck, HostScope::All)
    }

    /// The tensors of `scope` from `src`, each read once.
    pub fn from_source(
        cfg: &PolicyConfig,
        src: &dyn WeightSource,
        scope: HostScope,
    ) -> Result<HostWeights> {
        let keep = |name: &str| scope == HostScope::All || host_only(name);
        let mut map = HashMap::new();
        let tensors: Vec<(String, Vec<usize>, Option<Pack>)> = weights::schema(cfg)
            .into_iter()
            .map(|(n, s)| (n, s, None))
            .chain(packs(cfg).into_iter().map(|(n, s, p)| (n, s, Some(p))))
            .collect();
        for (name, shape, pack) in tensors {
            if !keep(&name) {
                continue;
            }
            let (data, stored) = match &pack {
                None => (src.values(&name)?, src.stored(&name)?),
                Some(p) => (pack_values(src, &shape, p)?, src.stored(p.parts()[0])?),
            };
            map.insert(
                name,
                HostTensor {
                    shape,
                    data,
                    stored,
                },
            );
        }
        Ok(HostWeights { map })
    }

    /// Weights from in-memory tensors (e.g. random ones for benchmarks), each rounded to and
    /// recorded as `stored`, exactly as if read from a checkpoint holding that dtype.
    pub fn from_tensors(
        cfg: &PolicyConfig,
        tensors: std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>,
        stored: DType,
    ) -> Result<HostWeights> {
        for (name, shape) in weights::schema(cfg) {
            let (s, _) = tensors
                .get(&name)
                .ok_or_else(|| Error::Input(format!("missing tensor {name}")))?;
            if *s != shape {
                return Err(Error::Input(format!("{name} is {s:?}, expected {shape:?}")));
            }
        }
        let src = TensorMap {
            tensors: &tensors,
            stored,
        };
        HostWeights::from_source(cfg, &src, HostScope::All)
    }

    pub fn get(&self, name: &str) -> &[f32] {
        &self
            .map
            .get(name)
            .unwrap_or_else(|| panic!("weight {name} was validated at load"))
            .data
    }

    /// Every tensor (name, shape, stored dtype), packed ones included.
    pub fn entries(&self) -> Vec<(String, Vec<usize>, DType)> {
        let mut v: Vec<_> = self
            .map
            .iter()
            .map(|(n, t)| (n.clone(), t.shape.clone(), t.stored))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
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

/// Everything the time conditioning contributes, computed once per noise level: FlashVLA runs a
/// fixed grid of levels, so the time MLP and every norm's dense layer leave the hot path.
pub struct TimeTables {
    /// The noise level t of each level index.
    pub t: Vec<f32>,
    /// `[levels, sites · k · width]`: per norm site, `k` blocks of `width` (scale, shift[, gate]);
    /// empty without adaRMS/FiLM.
    pub norm: Vec<f32>,
    /// Values per site (`k · width`): 3·width for adaRMS, 2·width for FiLM, 0 otherwise.
    pub site_stride: usize,
    /// SmolVLA: `[levels, width]` = time half of action_time_mlp_in · emb(t) + its bias.
    pub action_time_bias: Vec<f32>,
}

impl TimeTables {
    pub fn new(cfg: &PolicyConfig, w: &HostWeights, t: &[f32]) -> TimeTables {
        let width = cfg.expert.width;
        let n = t.len();
        let emb = embed::time_embedding_ref(t, width, cfg.min_period, cfg.max_period);
        let lin = |x: &[f32], name: &str, rows: usize, epi: linear::Epilogue| -> Vec<f32> {
            let mut out = vec![0.0; n * rows];
            let k = x.len() / n;
            let bias = format!("{name}.bias");
            linear::linear_ref(
                x,
                w.get(&format!("{name}.weight")),
                Some(w.get(&bias)),
                n,
                k,
                epi,
                None,
                None,
                &mut out,
            );
            out
        };
        let k = match cfg.time_conditioning {
            TimeConditioning::AdaRms => 3,
            TimeConditioning::ConcatFilm => 2,
            TimeConditioning::Concat => 0,
        };
        let mut norm = Vec::new();
        if k > 0 {
            // cond = SiLU(time_mlp_out(SiLU(time_mlp_in(emb(t))))): note the trailing SiLU.
            let h = lin(&emb, "time_mlp_in", width, linear::Epilogue::Silu);
            let cond = lin(&h, "time_mlp_out", width, linear::Epilogue::Silu);
            let sites = norm_sites(cfg);
            let per_site: Vec<Vec<f32>> = sites
                .iter()
                .map(|s| {
                    lin(
                        &cond,
                        &format!("{s}.dense"),
                        k * width,
                        linear::Epilogue::None,
                    )
                })
                .collect();
            for l in 0..n {
                for site in &per_site {
                    norm.extend_from_slice(&site[l * k * width..(l + 1) * k * width]);
                }
            }
        }
        let mut action_time_bias = Vec::new();
        if cfg.family == Family::Smolvla {
            let mut out = vec![0.0; n * width];
            linear::linear_ref(
                &emb,
                w.get("action_time_mlp_in.time.weight"),
                Some(w.get("action_time_mlp_in.bias")),
                n,
                width,
                linear::Epilogue::None,
                None,
                None,
                &mut out,
            );
            action_time_bias = out;
        }
        TimeTables {
            t: t.to_vec(),
            norm,
            site_stride: k * width,
            action_time_bias,
        }
    }
}

/// What one expert pass is asked to do, beyond the weights: which noise level each suffix token is
/// at, and the suffix mask (its block length and which suffix keys a query sees). Every suffix
/// token is attended as valid: padded (cold-start) slots come after the real ones, so chunk-wise
/// causality (or the ablation's block-diagonal mask) already hides them.
#[derive(Clone, Debug)]
pub struct SuffixSpec {
    pub levels: Vec<u32>,
    pub block_len: usize,
    pub suffix_keys: SuffixKeys,
}

/// A tokenised observation for the prefix: prompt token ids and the raw state.
#[derive(Clone, Debug, Default)]
pub struct Observation {
    /// Model-ready camera images, `[3, S, S]` in [−1, 1] each (see [`image::prepare`]), of the
    /// cameras present, in the policy's camera order; empty for policies without a vision tower.
    /// Up to `empty_cameras` cameras may be absent ([`select_cameras`]).
    pub images: Vec<Vec<f32>>,
    pub tokens: Vec<u32>,
    pub state: Vec<f32>,
}

/// Where each part of a prefix goes: the image tokens of the cameras present, then the prompt,
/// then (SmolVLA) the state token. An absent camera's tokens are left out, so the layout follows
/// the observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PrefixLayout {
    pub cameras: usize,
    pub image_rows: usize,
    pub text_rows: usize,
    pub len: usize,
}

impl PrefixLayout {
    pub fn new(cfg: &PolicyConfig, cameras: usize, text_tokens: usize) -> PrefixLayout {
        let image_rows = cfg.vision.as_ref().map_or(0, |v| v.tokens() * cameras);
        PrefixLayout {
            cameras,
            image_rows,
            text_rows: text_tokens,
            len: image_rows + text_tokens + usize::from(cfg.state_token),
        }
    }
}

/// Picks the observation's images in the policy's camera order: `find(camera)` gives a camera's
/// image or `None` when it is absent. Up to `empty_cameras` may be absent: LeRobot fills them
/// with an empty image whose mask is off, so no other token sees its tokens and, as positions
/// skip masked tokens, leaving them out of the prefix is exact. More absent cameras, or none
/// present, is an error naming them.
pub fn select_cameras<T>(
    cameras: &[String],
    empty_cameras: usize,
    mut find: impl FnMut(&str) -> Result<Option<T>>,
) -> Result<Vec<T>> {
    let mut out = Vec::new();
    let mut missing = Vec::new();
    for cam in cameras {
        match find(cam)? {
            Some(x) => out.push(x),
            None => missing.push(cam.as_str()),
        }
    }
    if missing.len() > empty_cameras || out.is_empty() {
        let list = missing
            .iter()
            .map(|c| format!("`{c}`"))
            .collect::<Vec<_>>()
            .join(", ");
        return Err(Error::Input(format!(
            "missing camera {list} (the policy takes {}; {})",
            cameras.join(", "),
            match empty_cameras {
                0 => "every one is required".to_string(),
                k => format!("up to {k} may be absent (empty_cameras), at least one present"),
            }
        )));
    }
    Ok(out)
}

/// The raw state's length and finiteness.
pub fn check_state(state_dim: usize, state: &[f32]) -> Result<()> {
    if state.len() != state_dim {
        return Err(Error::Input(format!(
            "state has {} values, the policy expects {state_dim}",
            state.len()
        )));
    }
    if let Some(i) = state.iter().position(|x| !x.is_finite()) {
        return Err(Error::Input(format!("state[{i}] is {}", state[i])));
    }
    Ok(())
}

/// The state and prompt checks every entry point shares (the policy, the async controller before
/// it launches anything): state length and finiteness, a non-empty in-vocabulary prompt.
pub fn check_state_and_tokens(
    state_dim: usize,
    vocab_size: usize,
    obs: &Observation,
) -> Result<()> {
    check_state(state_dim, &obs.state)?;
    if obs.tokens.is_empty() {
        return Err(Error::Input("the prompt has no tokens".into()));
    }
    if obs.tokens.len() > config::limits::PROMPT_TOKENS {
        return Err(Error::Input(format!(
            "the prompt has {} tokens; flashvla takes at most {}",
            obs.tokens.len(),
            config::limits::PROMPT_TOKENS
        )));
    }
    embed::check_ids(&obs.tokens, vocab_size)
}

/// Largest |normalised state| accepted (see [`prepare_state`]).
pub const MAX_NORMALIZED_STATE: f32 = 1e6;

/// Checks an observation against the config; returns the normalised, zero-padded state.
pub fn prepare_state(cfg: &PolicyConfig, obs: &Observation) -> Result<Vec<f32>> {
    check_state_and_tokens(cfg.state_dim, cfg.vocab_size, obs)?;
    match &cfg.vision {
        None if !obs.images.is_empty() => {
            return Err(Error::Input(format!(
                "{} images given, but this policy has no vision tower",
                obs.images.len()
            )))
        }
        Some(v) => {
            let n = cfg.cameras.len();
            if obs.images.len() > n
                || obs.images.len() + cfg.empty_cameras < n
                || obs.images.is_empty()
            {
                return Err(Error::Input(format!(
                    "{} images given, the policy takes {n} ({}){}",
                    obs.images.len(),
                    cfg.cameras.join(", "),
                    if cfg.empty_cameras > 0 {
                        format!(", of which up to {} may be absent", cfg.empty_cameras)
                    } else {
                        String::new()
                    }
                )));
            }
            for (i, img) in obs.images.iter().enumerate() {
                vision::check_image(v, img).map_err(|e| Error::Input(format!("image {i}: {e}")))?;
            }
        }
        None => {}
    }
    let mut s: Vec<f32> = obs
        .state
        .iter()
        .enumerate()
        .map(|(i, &x)| cfg.state_norm.normalize(i, x))
        .collect();
    // A finite state far outside the statistics (3e38 once turned every action into NaN):
    // refused here, by index. No trained policy has seen a state millions of σ (or ranges) away.
    if let Some(i) = s.iter().position(|z| !(z.abs() <= MAX_NORMALIZED_STATE)) {
        return Err(Error::Input(format!(
            "state[{i}] = {} is {} once normalised with the policy's statistics (at most ±{MAX_NORMALIZED_STATE:e})",
            obs.state[i], s[i]
        )));
    }
    s.resize(cfg.max_state_dim, 0.0);
    Ok(s)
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
        suffix_keys: SuffixKeys::UpToOwnBlock,
        queries_are_prefix: true,
        scale: 1.0 / (s.head_dim as f32).sqrt(),
    }
}

/// An expert self/joint layer's attention: `t` suffix tokens in blocks of `block_len` after a
/// `p`-token prefix, seeing `suffix_keys` of the suffix. Cross layers use the same shape with
/// [`SuffixKeys::None`].
pub fn expert_attention(
    cfg: &PolicyConfig,
    p: usize,
    t: usize,
    block_len: usize,
    suffix_keys: SuffixKeys,
) -> AttentionShape {
    let s = &cfg.expert;
    AttentionShape {
        n_heads: s.num_heads,
        n_kv_heads: s.num_kv_heads,
        head_dim: s.head_dim,
        prefix_len: p,
        prefix_valid: p,
        suffix_len: t,
        suffix_valid: t,
        block_len,
        suffix_block_base: if cfg.state_token { 2 } else { 1 },
        prefix_tail_block1: cfg.state_token,
        suffix_keys,
        queries_are_prefix: false,
        scale: 1.0 / (s.head_dim as f32).sqrt(),
    }
}

impl config::StackConfig {
    /// The gated MLP's epilogue.
    pub fn glu(&self) -> linear::Epilogue {
        match self.activation {
            config::Activation::GeluTanh => linear::Epilogue::GeGlu,
            config::Activation::Silu => linear::Epilogue::SwiGlu,
        }
    }

    /// How this stack's RMSNorm applies its weight.
    pub fn norm_weight_mode(&self) -> crate::kernels::norm::WeightMode {
        match self.norm {
            config::NormStyle::Gemma => crate::kernels::norm::WeightMode::OnePlus,
            config::NormStyle::Llama => crate::kernels::norm::WeightMode::Plain,
        }
    }
}
