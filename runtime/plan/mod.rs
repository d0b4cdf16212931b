//! The GPU step plan ("graph replay" in wgpu): every buffer, pipeline and bind group of a policy's
//! prefill and expert pass is created once; a tick re-encodes the same dispatch list into one
//! compute pass and submits once. What changes per tick — the tokens' noise levels and the flow
//! step's state (mode, tick, valid slots) — goes into fixed buffers through `queue.write_buffer`.
//!
//! The action buffer ping-pongs between two tensors (the flow step moves slots, so it cannot work
//! in place): the plan holds the expert input and flow dispatches for both directions and shares
//! everything in between. Dispatches depend on the prefix length P (attention extents,
//! positions), so they are rebuilt when an observation's P differs from the last one; the action
//! buffer survives that.

pub mod vision;

use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Tensor};
use crate::kernels::attention::{self, AttentionShape, SuffixKeys, View};
use crate::kernels::flow::{self, FlowMode, FlowState, FlowStateBuffer, FlowStep, Noise};
use crate::kernels::linear::{self, Epilogue, Linear, LinearPath};
use crate::kernels::norm::{self, Modulation, Norm, NormKind, WeightMode};
use crate::kernels::rope::{self, Rope, RopeTable};
use crate::kernels::{embed, Dispatch, LevelTable};
use crate::model::config::{PolicyConfig, TimeConditioning};
use crate::model::weights::is_cross_layer;
use crate::model::{norm_sites, HostWeights, PrefixLayout, TimeTables, WeightSource};
use std::collections::HashMap;

/// The policy's weights on the device: matrices in their stored precision (bf16 stays bf16),
/// vectors in f32.
pub struct GpuWeights {
    map: HashMap<String, Tensor>,
}

impl GpuWeights {
    /// Uploads `cfg`'s GPU tensors from `src`, one at a time, matrices in their stored precision.
    pub fn upload(gpu: &Gpu, cfg: &PolicyConfig, src: &dyn WeightSource) -> Result<GpuWeights> {
        let mut map = HashMap::new();
        crate::model::for_each_gpu_tensor(cfg, src, |name, shape, stored, data| {
            let t = if shape.len() == 2 {
                // f16 needs SHADER_F16; without it f32 holds the same values exactly.
                let dt = match stored {
                    DType::F16 if !gpu.caps.f16 => DType::F32,
                    d => d,
                };
                gpu.upload_weight(&data, shape, dt)?
            } else {
                gpu.upload(&data, shape)?
            };
            map.insert(name.to_string(), t);
            Ok(())
        })?;
        Ok(GpuWeights { map })
    }
    /// Bytes held on the GPU, all weight tensors.
    pub fn bytes(&self) -> u64 {
        self.map.values().map(|t| t.bytes()).sum()
    }

    fn get(&self, name: &str) -> &Tensor {
        self.map
            .get(name)
            .unwrap_or_else(|| panic!("weight {name} was validated at load"))
    }
}

/// Builds dispatches into a list, allocating their outputs.
struct Builder<'g> {
    gpu: &'g Gpu,
    list: Vec<Dispatch>,
}

impl<'g> Builder<'g> {
    /// Layer `pre`'s packed Q|K|V projection of normed `x`, with RoPE applied to the q and k heads
    /// at `positions`.
    fn qkv(
        &mut self,
        x: &Tensor,
        w: &GpuWeights,
        pre: &str,
        s: &crate::model::config::StackConfig,
        positions: &Tensor,
        table: &RopeTable,
    ) -> Result<Tensor> {
        let stride = (s.num_heads + 2 * s.num_kv_heads) * s.head_dim;
        let qkv = self.lin(
            x,
            w.get(&format!("{pre}.self_attn.qkv.weight")),
            None,
            Epilogue::None,
            stride,
        )?;
        self.rope(&qkv, positions, table, s.num_heads + s.num_kv_heads)?;
        Ok(qkv)
    }

    /// The gated MLP of layer `pre` on normed `x`, added into the residual stream `h` (through
    /// `epi`/`gate`: plain or gated residual).
    #[allow(clippy::too_many_arguments)]
    fn mlp(
        &mut self,
        x: &Tensor,
        w: &GpuWeights,
        pre: &str,
        s: &crate::model::config::StackConfig,
        epi: Epilogue,
        gate: Option<LevelTable>,
        h: &Tensor,
    ) -> Result<()> {
        let m = self.lin(
            x,
            w.get(&format!("{pre}.mlp.gate_up.weight")),
            None,
            s.glu(),
            s.mlp_dim,
        )?;
        self.lin_into(
            &m,
            None,
            w.get(&format!("{pre}.mlp.down_proj.weight")),
            None,
            epi,
            gate,
            None,
            h,
        )
    }

    fn lin(
        &mut self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        epi: Epilogue,
        rows: usize,
    ) -> Result<Tensor> {
        let out = self.gpu.zeros(&[x.shape[0], rows])?;
        self.lin_into(x, None, w, bias, epi, None, None, &out)?;
        Ok(out)
    }
    #[allow(clippy::too_many_arguments)]
    fn lin_into(
        &mut self,
        x: &Tensor,
        x_cols: Option<(usize, usize)>,
        w: &Tensor,
        bias: Option<&Tensor>,
        epi: Epilogue,
        gate: Option<LevelTable>,
        level_bias: Option<LevelTable>,
        out: &Tensor,
    ) -> Result<()> {
        let d = linear::linear(
            self.gpu,
            &Linear {
                x,
                w,
                bias,
                out,
                epilogue: epi,
                gate,
                level_bias,
                x_cols,
            },
            LinearPath::Auto,
        )?;
        self.list.push(d);
        Ok(())
    }
    /// An RMS norm (Llama/Gemma weight, optional FiLM/adaRMS modulation) into a new tensor.
    fn norm(
        &mut self,
        x: &Tensor,
        wm: WeightMode,
        weight: Option<&Tensor>,
        modulation: Option<Modulation>,
        eps: f32,
    ) -> Result<Tensor> {
        self.norm_op(x, NormKind::Rms, wm, weight, None, modulation, eps)
    }
    /// A LayerNorm with weight and bias (SigLIP) into a new tensor.
    fn layer_norm(
        &mut self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        eps: f32,
    ) -> Result<Tensor> {
        let wm = WeightMode::Plain;
        self.norm_op(x, NormKind::Layer, wm, Some(weight), Some(bias), None, eps)
    }
    #[allow(clippy::too_many_arguments)]
    fn norm_op(
        &mut self,
        x: &Tensor,
        kind: NormKind,
        weight_mode: WeightMode,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        modulation: Option<Modulation>,
        eps: f32,
    ) -> Result<Tensor> {
        let out = self.gpu.zeros(&x.shape)?;
        let d = norm::norm(
            self.gpu,
            &Norm {
                x,
                out: &out,
                kind,
                weight_mode,
                weight,
                bias,
                modulation,
                eps,
            },
        )?;
        self.list.push(d);
        Ok(out)
    }
    fn rope(
        &mut self,
        x: &Tensor,
        positions: &Tensor,
        table: &RopeTable,
        n_heads: usize,
    ) -> Result<()> {
        let d = rope::rope(
            self.gpu,
            &Rope {
                x,
                positions,
                table,
                n_rows: x.shape[0],
                head_dim: table.head_dim,
                n_heads,
                head_start: 0,
                col_offset: 0,
            },
        )?;
        self.list.push(d);
        Ok(())
    }
    fn attention(&mut self, a: attention::Attention) -> Result<()> {
        let d = attention::attention(self.gpu, &a)?;
        self.list.push(d);
        Ok(())
    }
}

/// The prefix's per-layer K/V as the expert reads them: views into the VLM layer's packed QKV
/// output (self/joint layers) or the expert's projections of them (cross layers).
struct PrefixKv {
    k: Tensor,
    k_off: usize,
    v: Tensor,
    v_off: usize,
    stride: usize,
}

/// The prefill: per observation, from token ids (and the state) to every expert layer's prefix K/V.
struct Prefill {
    layout: PrefixLayout,
    /// The prompt's token-embedding rows, written per observation from the host's table.
    prompt_rows: Tensor,
    state_rows: Option<Tensor>,
    /// Text gather (+ the state row): writes every prefix row, zeros where images go.
    embed: Vec<Dispatch>,
    /// Per camera: its tower output added into its rows (run after the tower, per image).
    image_gathers: Vec<Dispatch>,
    /// The VLM layers.
    dispatches: Vec<Dispatch>,
    kv: Vec<PrefixKv>,
    /// Kept alive with the dispatches that bind them.
    _keep: Vec<Tensor>,
}

impl Prefill {
    fn build(
        gpu: &Gpu,
        cfg: &PolicyConfig,
        w: &GpuWeights,
        layout: PrefixLayout,
        vision: Option<&vision::VisionEncoder>,
    ) -> Result<Prefill> {
        let p = layout.len;
        let s = &cfg.vlm;
        let (width, hq, hkv, d) = (s.width, s.num_heads, s.num_kv_heads, s.head_dim);
        let stride = (hq + 2 * hkv) * d;
        let mut b = Builder {
            gpu,
            list: Vec::new(),
        };
        let mut keep = Vec::new();
        // The token table stays on the host (π0.5's is 1 GB, more than one storage binding on
        // many adapters): each observation writes its prompt's rows into `prompt_rows`, and a
        // fixed gather places them ×√width after the image rows. Image and state rows get
        // out-of-range ids, so the gather writes zeros there; the tower outputs and the state
        // projection then add into those rows.
        let (image_rows, text_rows) = (layout.image_rows, layout.text_rows);
        let ids: Vec<u32> = (0..p)
            .map(|r| {
                if r >= image_rows && r < image_rows + text_rows {
                    (r - image_rows) as u32
                } else {
                    u32::MAX
                }
            })
            .collect();
        let ids = gpu.upload_u32(&ids, &[p])?;
        let prompt_rows = gpu.zeros(&[text_rows.max(1), width])?;
        let h = gpu.zeros(&[p, width])?;
        b.list.push(embed::gather(
            gpu,
            &ids,
            &prompt_rows,
            (width as f32).sqrt(),
            &h,
        )?);
        let mut state_rows = None;
        if cfg.state_token {
            let rows = gpu.zeros(&[p, cfg.max_state_dim])?;
            let mut tbl = vec![0.0; width];
            tbl.extend(gpu.read(w.get("state_proj.bias"))?);
            let table = gpu.upload(&tbl, &[2, width])?;
            let lv: Vec<u32> = (0..p).map(|i| u32::from(i + 1 == p)).collect();
            let levels = gpu.upload_u32(&lv, &[p])?;
            let lb = LevelTable {
                table: &table,
                levels: &levels,
                row_stride: width,
                col_offset: 0,
            };
            b.lin_into(
                &rows,
                None,
                w.get("state_proj.weight"),
                None,
                Epilogue::Residual,
                None,
                Some(lb),
                &h,
            )?;
            keep.extend([table, levels]);
            state_rows = Some(rows);
        }
        let embed = std::mem::take(&mut b.list);
        // Image tokens: present camera c's rows [c·T, (c+1)·T) take its tower output, × the
        // family's scale, added onto the zeros the text gather left there.
        let mut image_gathers = Vec::new();
        if let (Some(vc), Some(enc)) = (&cfg.vision, vision) {
            let t = vc.tokens();
            for c in 0..layout.cameras {
                let ids: Vec<u32> = (0..p)
                    .map(|r| {
                        if r >= c * t && r < (c + 1) * t {
                            (r - c * t) as u32
                        } else {
                            u32::MAX
                        }
                    })
                    .collect();
                let ids = gpu.upload_u32(&ids, &[p])?;
                image_gathers.push(embed::gather_into(
                    gpu,
                    &ids,
                    enc.output(),
                    vc.connector.output_scale(),
                    &h,
                    true,
                )?);
                keep.push(ids);
            }
        }
        let positions = gpu.upload_u32(&(0..p as u32).collect::<Vec<_>>(), &[p])?;
        let table = RopeTable::new(gpu, s.rope_theta, d, p.max(1))?;
        let shape = crate::model::prefill_attention(cfg, p);
        let mut kv = Vec::new();
        for i in 0..cfg.expert.depth {
            let pre = format!("vlm.layers.{i}");
            let x = b.norm(
                &h,
                s.norm_weight_mode(),
                Some(w.get(&format!("{pre}.input_layernorm.weight"))),
                None,
                s.rms_norm_eps,
            )?;
            let qkv = b.qkv(&x, w, &pre, s, &positions, &table)?;
            if is_cross_layer(cfg, i) {
                let ex = format!("expert.layers.{i}.self_attn");
                let ck = gpu.zeros(&[p, hkv * d])?;
                let cv = gpu.zeros(&[p, hkv * d])?;
                b.lin_into(
                    &qkv,
                    Some((hq * d, hkv * d)),
                    w.get(&format!("{ex}.k_proj.weight")),
                    None,
                    Epilogue::None,
                    None,
                    None,
                    &ck,
                )?;
                b.lin_into(
                    &qkv,
                    Some(((hq + hkv) * d, hkv * d)),
                    w.get(&format!("{ex}.v_proj.weight")),
                    None,
                    Epilogue::None,
                    None,
                    None,
                    &cv,
                )?;
                kv.push(PrefixKv {
                    k: ck,
                    k_off: 0,
                    v: cv,
                    v_off: 0,
                    stride: hkv * d,
                });
            } else {
                kv.push(PrefixKv {
                    k: qkv.clone(),
                    k_off: hq * d,
                    v: qkv.clone(),
                    v_off: (hq + hkv) * d,
                    stride,
                });
            }
            if i + 1 < cfg.expert.depth {
                let attn = gpu.zeros(&[p, hq * d])?;
                let view = |off| View {
                    tensor: &qkv,
                    offset: off,
                    stride,
                };
                b.attention(attention::Attention {
                    q: view(0),
                    prefix_k: Some(view(hq * d)),
                    prefix_v: Some(view((hq + hkv) * d)),
                    suffix_k: None,
                    suffix_v: None,
                    out: &attn,
                    shape,
                })?;
                b.lin_into(
                    &attn,
                    None,
                    w.get(&format!("{pre}.self_attn.o_proj.weight")),
                    None,
                    Epilogue::Residual,
                    None,
                    None,
                    &h,
                )?;
                let x = b.norm(
                    &h,
                    s.norm_weight_mode(),
                    Some(w.get(&format!("{pre}.post_attention_layernorm.weight"))),
                    None,
                    s.rms_norm_eps,
                )?;
                b.mlp(&x, w, &pre, s, Epilogue::Residual, None, &h)?;
            }
        }
        keep.extend([h, positions, table.cos_sin.clone(), ids]);
        Ok(Prefill {
            layout,
            prompt_rows,
            state_rows,
            embed,
            image_gathers,
            dispatches: b.list,
            kv,
            _keep: keep,
        })
    }
}

/// Which suffix mask and how many tokens: the streaming buffer or the isolated chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeKind {
    Streaming,
    Isolated,
}

/// P-independent state of a decoder: the ping-pong action buffer, per-tick inputs, tables.
struct Buffers {
    tokens: usize,
    n_slots: usize,
    x: [Tensor; 2],
    popped: Tensor,
    levels: Tensor,
    delta: Tensor,
    noise: Tensor,
    state: FlowStateBuffer,
    norm_table: Option<Tensor>,
    action_time_bias: Option<Tensor>,
    site_stride: usize,
    block_len: usize,
    suffix_keys: SuffixKeys,
    /// Readback ring: tick k copies its popped chunk into slot k % RING, so the host can read
    /// tick k while tick k + 1 runs.
    staging: Vec<wgpu::Buffer>,
    in_use: Vec<bool>,
}

/// Readback slots (ticks that may be in flight with a pending readback).
pub const RING: usize = 2;
// Readback slots are keyed by the ping-pong parity of the action buffer.
const _: () = assert!(
    RING == 2,
    "gpu::native::Replay assumes two slots, one per parity"
);

/// A submitted tick whose popped chunk (if any) has not been read yet.
#[must_use = "collect the tick to read its chunk and free its readback slot"]
pub struct Ticket {
    slot: usize,
    /// The wgpu submission, or `None` for a natively replayed tick (its slot names its fence).
    submission: Option<wgpu::SubmissionIndex>,
    pops: bool,
}

/// The expert pass + flow step dispatches for one prefix length.
struct ExpertPass {
    /// Expert input for the buffer in x[0] / x[1].
    first: [Dispatch; 2],
    middle: Vec<Dispatch>,
    /// Flow step x[0]→x[1] / x[1]→x[0], with Philox or caller noise.
    flow_philox: [Dispatch; 2],
    flow_noise: [Dispatch; 2],
    _keep: Vec<Tensor>,
}

impl ExpertPass {
    /// A wgpu command encoder holding the tick's pass (see [`ExpertPass::encode`]).
    fn encoder(&self, gpu: &Gpu, cur: usize, caller_noise: bool) -> wgpu::CommandEncoder {
        let mut enc = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("tick"),
            });
        {
            let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
            self.encode(&mut cp, cur, caller_noise);
        }
        enc
    }

    /// The tick's dispatch list for the buffer in x[`cur`], with caller noise or Philox.
    fn encode(&self, cp: &mut wgpu::ComputePass<'_>, cur: usize, caller_noise: bool) {
        self.first[cur].encode(cp);
        for d in &self.middle {
            d.encode(cp);
        }
        let flows = if caller_noise {
            &self.flow_noise
        } else {
            &self.flow_philox
        };
        flows[cur].encode(cp);
    }
}

/// A policy's decoder on the GPU: prefill + expert pass + flow step, replayed per tick.
pub struct GpuDecoder {
    kind: DecodeKind,
    bufs: Buffers,
    prefill: Option<Prefill>,
    /// The vision tower (built at the first observation of a policy with cameras).
    vision: Option<vision::VisionEncoder>,
    pass: Option<ExpertPass>,
    /// The pass recorded for native Vulkan replay (built at the first tick after the pass).
    native: Option<crate::gpu::native::Replay>,
    /// The native replay failed to build once: stay on the wgpu path.
    native_off: bool,
    cur: usize,
    /// Host time of the last tick's encoding alone, and of encoding + submit.
    pub last_encode: std::time::Duration,
    pub last_encode_submit: std::time::Duration,
    /// Wall time of the last observation's vision towers (all cameras) and of its VLM prefill.
    pub last_vision: std::time::Duration,
    pub last_prefill: std::time::Duration,
}

impl GpuDecoder {
    pub fn new(
        gpu: &Gpu,
        cfg: &PolicyConfig,
        host: &HostWeights,
        kind: DecodeKind,
    ) -> Result<GpuDecoder> {
        let a = cfg.max_action_dim;
        let (tokens, n_slots, t_levels, block_len, suffix_keys, delta) = match kind {
            DecodeKind::Streaming => {
                let (n, c) = (cfg.stream.num_slots, cfg.stream.chunk_size);
                let t: Vec<f32> = (0..n).map(|l| (l + 1) as f32 / n as f32).collect();
                let keys = cfg.stream.suffix_keys();
                (n * c, n, t, c, keys, vec![1.0 / n as f32; n])
            }
            DecodeKind::Isolated => {
                let (h, s) = (cfg.isolated.chunk_size, cfg.isolated.num_steps);
                let t: Vec<f32> = (0..s).map(|i| (s - i) as f32 / s as f32).collect();
                let block_len = match cfg.family {
                    crate::model::config::Family::Pi05 => h,
                    crate::model::config::Family::Smolvla => 1,
                };
                (
                    h,
                    1,
                    t,
                    block_len,
                    SuffixKeys::UpToOwnBlock,
                    vec![1.0 / s as f32],
                )
            }
        };
        let tables = TimeTables::new(cfg, host, &t_levels);
        let slot = tokens / n_slots * a;
        let bytes = (slot * 4) as u64;
        let staging = (0..RING)
            .map(|_| {
                gpu.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("popped readback"),
                    size: bytes.max(16),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            })
            .collect();
        let n_levels = t_levels.len();
        let bufs = Buffers {
            tokens,
            n_slots,
            x: [gpu.zeros(&[tokens, a])?, gpu.zeros(&[tokens, a])?],
            popped: gpu.zeros(&[tokens / n_slots, a])?,
            levels: gpu.upload_u32(&vec![0; tokens], &[tokens])?,
            delta: gpu.upload(&delta, &[n_slots])?,
            noise: gpu.zeros(&[tokens / n_slots, a])?,
            state: FlowStateBuffer::try_new(gpu, &FlowState::euler(0, 0, n_slots as u32))?,
            norm_table: (tables.site_stride > 0)
                .then(|| gpu.upload(&tables.norm, &[n_levels, tables.norm.len() / n_levels]))
                .transpose()?,
            action_time_bias: (!tables.action_time_bias.is_empty())
                .then(|| gpu.upload(&tables.action_time_bias, &[n_levels, cfg.expert.width]))
                .transpose()?,
            site_stride: tables.site_stride,
            block_len,
            suffix_keys,
            staging,
            in_use: vec![false; RING],
        };
        Ok(GpuDecoder {
            kind,
            bufs,
            prefill: None,
            vision: None,
            pass: None,
            native: None,
            native_off: false,
            cur: 0,
            last_encode: Default::default(),
            last_encode_submit: Default::default(),
            last_vision: Default::default(),
            last_prefill: Default::default(),
        })
    }

    /// Writes the observation's prompt rows (gathered from the host's token table) and state,
    /// runs the vision tower per camera and the prefill; rebuilds the dispatches first when the
    /// prefix layout changed.
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        gpu: &Gpu,
        cfg: &PolicyConfig,
        w: &GpuWeights,
        host: &HostWeights,
        images: &[Vec<f32>],
        tokens: &[u32],
        state: &[f32],
    ) -> Result<()> {
        if let (Some(vc), None) = (&cfg.vision, &self.vision) {
            self.vision = Some(vision::VisionEncoder::new(gpu, vc, w)?);
        }
        let layout = PrefixLayout::new(cfg, images.len(), tokens.len());
        let p = layout.len;
        if self.prefill.as_ref().map(|pf| pf.layout) != Some(layout) {
            // The replay binds the old pass's buffers: drop it first (it waits for its ticks).
            self.native = None;
            let pf = Prefill::build(gpu, cfg, w, layout, self.vision.as_ref())?;
            self.pass = Some(self.build_pass(gpu, cfg, w, &pf)?);
            self.prefill = Some(pf);
        }
        let pf = self.prefill.as_ref().expect("built above");
        let table = host.get("vlm.embed_tokens.weight");
        let width = cfg.vlm.width;
        let mut rows = Vec::with_capacity(tokens.len() * width);
        for &t in tokens {
            // Ids were checked against the vocabulary with the rest of the observation.
            rows.extend_from_slice(&table[t as usize * width..(t as usize + 1) * width]);
        }
        gpu.write_buffer(&pf.prompt_rows.buffer, 0, bytemuck::cast_slice(&rows));
        if cfg.state_token {
            let mut rows = vec![0.0; p * cfg.max_state_dim];
            rows[(p - 1) * cfg.max_state_dim..].copy_from_slice(state);
            gpu.write(pf.state_rows.as_ref().expect("state token"), &rows)?;
        }
        let t0 = std::time::Instant::now();
        let embed: Vec<&Dispatch> = pf.embed.iter().collect();
        gpu.run(&embed)?;
        if let Some(enc) = &self.vision {
            for (img, add) in images.iter().zip(&pf.image_gathers) {
                enc.run_with(gpu, img, &[add])?;
            }
        }
        let t1 = std::time::Instant::now();
        let refs: Vec<&Dispatch> = pf.dispatches.iter().collect();
        gpu.run(&refs)?;
        self.last_vision = t1 - t0;
        self.last_prefill = t1.elapsed();
        Ok(())
    }

    fn build_pass(
        &self,
        gpu: &Gpu,
        cfg: &PolicyConfig,
        w: &GpuWeights,
        pf: &Prefill,
    ) -> Result<ExpertPass> {
        let s = &cfg.expert;
        let bufs = &self.bufs;
        let (width, hq, hkv, d, t) = (
            s.width,
            s.num_heads,
            s.num_kv_heads,
            s.head_dim,
            bufs.tokens,
        );
        let mut b = Builder {
            gpu,
            list: Vec::new(),
        };
        let mut keep = Vec::new();
        let h = gpu.zeros(&[t, width])?;
        let first = [0, 1].map(|i| {
            linear::linear(
                gpu,
                &Linear {
                    x: &bufs.x[i],
                    w: w.get("action_in_proj.weight"),
                    bias: Some(w.get("action_in_proj.bias")),
                    out: &h,
                    epilogue: Epilogue::None,
                    gate: None,
                    level_bias: None,
                    x_cols: None,
                },
                LinearPath::Auto,
            )
        });
        let [f0, f1] = first;
        let first = [f0?, f1?];
        let adarms = cfg.time_conditioning == TimeConditioning::AdaRms;
        let hs = if adarms {
            h.clone()
        } else {
            let atb = bufs.action_time_bias.as_ref().expect("smolvla table");
            let lb = LevelTable {
                table: atb,
                levels: &bufs.levels,
                row_stride: width,
                col_offset: 0,
            };
            let h1 = gpu.zeros(&[t, width])?;
            b.lin_into(
                &h,
                None,
                w.get("action_time_mlp_in.action.weight"),
                None,
                Epilogue::Silu,
                None,
                Some(lb),
                &h1,
            )?;
            let out = b.lin(
                &h1,
                w.get("action_time_mlp_out.weight"),
                Some(w.get("action_time_mlp_out.bias")),
                Epilogue::None,
                width,
            )?;
            keep.push(h1);
            out
        };
        let row_stride = norm_sites(cfg).len() * bufs.site_stride;
        let modulation = |site: usize| {
            bufs.norm_table.as_ref().map(|tbl| Modulation {
                table: tbl,
                levels: &bufs.levels,
                row_stride,
                scale_offset: site * bufs.site_stride,
                shift_offset: site * bufs.site_stride + width,
            })
        };
        let gate = |site: usize| {
            bufs.norm_table.as_ref().map(|tbl| LevelTable {
                table: tbl,
                levels: &bufs.levels,
                row_stride,
                col_offset: site * bufs.site_stride + 2 * width,
            })
        };
        let res = if adarms {
            Epilogue::GatedResidual
        } else {
            Epilogue::Residual
        };
        let norm_w = |name: &str| {
            if adarms {
                (WeightMode::None, None)
            } else {
                (s.norm_weight_mode(), Some(w.get(&format!("{name}.weight"))))
            }
        };
        let positions = gpu.upload_u32(
            &(0..t as u32)
                .map(|i| pf.layout.len as u32 + i)
                .collect::<Vec<_>>(),
            &[t],
        )?;
        let cross_positions = gpu.upload_u32(&(0..t as u32).collect::<Vec<_>>(), &[t])?;
        let table = RopeTable::new(gpu, s.rope_theta, d, pf.layout.len + t)?;
        let base =
            crate::model::expert_attention(cfg, pf.layout.len, t, bufs.block_len, bufs.suffix_keys);
        let attn = gpu.zeros(&[t, hq * d])?;
        for i in 0..s.depth {
            let pre = format!("expert.layers.{i}");
            let (wm, nw) = norm_w(&format!("{pre}.input_layernorm"));
            let x = b.norm(&hs, wm, nw, modulation(2 * i), s.rms_norm_eps)?;
            let kv = &pf.kv[i];
            let pk = View {
                tensor: &kv.k,
                offset: kv.k_off,
                stride: kv.stride,
            };
            let pv = View {
                tensor: &kv.v,
                offset: kv.v_off,
                stride: kv.stride,
            };
            if is_cross_layer(cfg, i) {
                let q = b.lin(
                    &x,
                    w.get(&format!("{pre}.self_attn.q_proj.weight")),
                    None,
                    Epilogue::None,
                    hq * d,
                )?;
                b.rope(&q, &cross_positions, &table, hq)?;
                let shape = AttentionShape {
                    suffix_keys: SuffixKeys::None,
                    ..base
                };
                b.attention(attention::Attention {
                    q: View {
                        tensor: &q,
                        offset: 0,
                        stride: hq * d,
                    },
                    prefix_k: Some(pk),
                    prefix_v: Some(pv),
                    suffix_k: None,
                    suffix_v: None,
                    out: &attn,
                    shape,
                })?;
                keep.push(q);
            } else {
                let stride = (hq + 2 * hkv) * d;
                let qkv = b.qkv(&x, w, &pre, s, &positions, &table)?;
                let view = |off| View {
                    tensor: &qkv,
                    offset: off,
                    stride,
                };
                b.attention(attention::Attention {
                    q: view(0),
                    prefix_k: Some(pk),
                    prefix_v: Some(pv),
                    suffix_k: Some(view(hq * d)),
                    suffix_v: Some(view((hq + hkv) * d)),
                    out: &attn,
                    shape: base,
                })?;
                keep.push(qkv);
            }
            b.lin_into(
                &attn,
                None,
                w.get(&format!("{pre}.self_attn.o_proj.weight")),
                None,
                res,
                gate(2 * i),
                None,
                &hs,
            )?;
            let (wm, nw) = norm_w(&format!("{pre}.post_attention_layernorm"));
            let x = b.norm(&hs, wm, nw, modulation(2 * i + 1), s.rms_norm_eps)?;
            b.mlp(&x, w, &pre, s, res, gate(2 * i + 1), &hs)?;
        }
        let (wm, nw) = norm_w("expert.norm");
        let x = b.norm(&hs, wm, nw, modulation(2 * s.depth), s.rms_norm_eps)?;
        let v = b.lin(
            &x,
            w.get("action_out_proj.weight"),
            Some(w.get("action_out_proj.bias")),
            Epilogue::None,
            cfg.max_action_dim,
        )?;
        let flow = |from: usize, mode: FlowMode<&Tensor>| {
            flow::flow_step(
                gpu,
                &FlowStep {
                    x_in: &bufs.x[from],
                    v: &v,
                    delta: &bufs.delta,
                    x_out: &bufs.x[1 - from],
                    popped: Some(&bufs.popped),
                    n_slots: bufs.n_slots,
                    mode,
                    state: &bufs.state,
                },
            )
        };
        let flow_philox = [
            flow(0, FlowMode::Shift(Noise::Philox))?,
            flow(1, FlowMode::Shift(Noise::Philox))?,
        ];
        let flow_noise = [
            flow(0, FlowMode::Shift(Noise::Buffer(&bufs.noise)))?,
            flow(1, FlowMode::Shift(Noise::Buffer(&bufs.noise)))?,
        ];
        keep.extend([
            h,
            hs,
            positions,
            cross_positions,
            table.cos_sin.clone(),
            attn,
            v,
        ]);
        Ok(ExpertPass {
            first,
            middle: b.list,
            flow_philox,
            flow_noise,
            _keep: keep,
        })
    }

    /// Replaces the action buffer (`[tokens, max_action_dim]`).
    pub fn set_buffer(&mut self, gpu: &Gpu, data: &[f32]) -> Result<()> {
        gpu.write(&self.bufs.x[self.cur], data)
    }

    pub fn read_buffer(&self, gpu: &Gpu) -> Result<Vec<f32>> {
        gpu.read(&self.bufs.x[self.cur])
    }

    /// Number of dispatches one tick encodes (a linear's `pack_x` counts as one).
    pub fn dispatches_per_tick(&self) -> usize {
        self.pass.as_ref().map_or(0, |p| {
            p.middle.iter().map(Dispatch::count).sum::<usize>() + 2
        })
    }

    /// One tick, synchronously: [`GpuDecoder::submit`] then [`GpuDecoder::collect`].
    pub fn tick(
        &mut self,
        gpu: &Gpu,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        out: Option<&mut [f32]>,
    ) -> Result<()> {
        let t = self.submit(gpu, levels, state, noise, out.is_some())?;
        self.collect(gpu, t, out)
    }

    /// Writes the tick's levels and flow state, encodes the pass and submits it once, without
    /// waiting. With `pop`, the popped chunk is copied into the next readback slot; at most
    /// [`RING`] such ticks may be outstanding.
    pub fn submit(
        &mut self,
        gpu: &Gpu,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        pop: bool,
    ) -> Result<Ticket> {
        if self.pass.is_none() {
            return Err(Error::Input("step() before the first observe()".into()));
        }
        if levels.len() != self.bufs.tokens {
            return Err(Error::Input(format!(
                "{} token levels for {} tokens",
                levels.len(),
                self.bufs.tokens
            )));
        }
        if self.native.is_none() && !self.native_off && gpu.native().is_some() {
            match self.record_native(gpu) {
                Ok(r) => self.native = Some(r),
                Err(e) => {
                    eprintln!("flashvla: native Vulkan replay unavailable ({e}); using wgpu");
                    self.native_off = true;
                }
            }
        }
        let pass = self.pass.as_ref().expect("checked above");
        // Tick k starts from x[k % 2] and pops into readback slot k % 2: one parity keys the
        // ping-pong buffer, the readback slot and (natively) the inputs and the fence.
        let slot = self.cur;
        if pop && self.bufs.in_use[slot] {
            return Err(Error::Input(format!(
                "more than {RING} ticks with an uncollected chunk"
            )));
        }
        let submission = if let Some(r) = &mut self.native {
            state.check()?;
            let started = std::time::Instant::now();
            let inputs = crate::gpu::native::TickInputs {
                levels: Some(bytemuck::cast_slice(levels)),
                state: Some(bytemuck::bytes_of(state)),
                noise: noise.map(bytemuck::cast_slice),
            };
            r.submit(gpu, slot, inputs, noise.is_some(), pop)?;
            // Nothing is encoded: the tick's host cost is the input copy and the submit.
            self.last_encode = std::time::Duration::ZERO;
            self.last_encode_submit = started.elapsed();
            None
        } else {
            gpu.write_buffer(&self.bufs.levels.buffer, 0, bytemuck::cast_slice(levels));
            self.bufs.state.write(gpu, state)?;
            if let Some(n) = noise {
                gpu.write_buffer(&self.bufs.noise.buffer, 0, bytemuck::cast_slice(n));
            }
            let bytes = self.bufs.popped.bytes();
            let staging = &self.bufs.staging[slot];
            let (idx, times) = gpu.scoped("tick", || {
                let started = std::time::Instant::now();
                let mut enc = pass.encoder(gpu, self.cur, noise.is_some());
                if pop {
                    enc.copy_buffer_to_buffer(&self.bufs.popped.buffer, 0, staging, 0, bytes);
                }
                let cmd = enc.finish();
                let encoded = started.elapsed();
                let idx = gpu.submit([cmd]);
                (idx, (encoded, started.elapsed()))
            })?;
            (self.last_encode, self.last_encode_submit) = times;
            Some(idx)
        };
        self.cur = 1 - self.cur;
        if pop {
            self.bufs.in_use[slot] = true;
        }
        Ok(Ticket {
            slot,
            submission,
            pops: pop,
        })
    }

    /// Records the current pass for native replay: per parity and noise source, the same
    /// dispatch list [`ExpertPass::encode`] encodes.
    fn record_native(&self, gpu: &Gpu) -> Result<crate::gpu::native::Replay> {
        use crate::gpu::native::{Replay, ReplaySpec, TickInputs};
        let pass = self.pass.as_ref().expect("a pass before the first tick");
        let list = |cur: usize, caller_noise: bool| -> Vec<&Dispatch> {
            let flows = if caller_noise {
                &pass.flow_noise
            } else {
                &pass.flow_philox
            };
            std::iter::once(&pass.first[cur])
                .chain(&pass.middle)
                .chain(std::iter::once(&flows[cur]))
                .collect()
        };
        Replay::new(
            gpu,
            &ReplaySpec {
                lists: [
                    [list(0, false), list(0, true)],
                    [list(1, false), list(1, true)],
                ],
                inputs: TickInputs {
                    levels: &self.bufs.levels.buffer,
                    state: &self.bufs.state.buffer,
                    noise: &self.bufs.noise.buffer,
                },
                popped: &self.bufs.popped.buffer,
                popped_bytes: self.bufs.popped.bytes(),
            },
        )
    }

    /// How ticks reach the GPU: `"vulkan-native"` (recorded once, replayed) or `"wgpu"`
    /// (re-encoded every tick). Native replay starts at the first tick on a Vulkan device.
    pub fn replay(&self) -> &'static str {
        if self.native.is_some() {
            "vulkan-native"
        } else {
            "wgpu"
        }
    }

    /// Allows (the default) or forbids native replay; call between ticks. Forbidding it makes
    /// every later tick re-encode through wgpu (for comparison and for debugging).
    pub fn allow_native(&mut self, on: bool) {
        self.native_off = !on;
        if !on {
            self.native = None;
        }
    }

    /// Waits for `t` and, if it popped, reads its chunk (`[C · max_action_dim]`) into `out`.
    pub fn collect(&mut self, gpu: &Gpu, t: Ticket, out: Option<&mut [f32]>) -> Result<()> {
        let Some(submission) = t.submission else {
            // Natively replayed: its fence, its mapped readback.
            let r = self.native.as_mut().ok_or_else(|| {
                Error::Input("a tick was collected after observe() rebuilt the plan".into())
            })?;
            r.wait(t.slot)?;
            if t.pops {
                self.bufs.in_use[t.slot] = false;
                if let Some(out) = out {
                    r.read(t.slot, out)?;
                }
            }
            return Ok(());
        };
        gpu.wait(submission.clone())?;
        if !t.pops {
            return Ok(());
        }
        self.bufs.in_use[t.slot] = false;
        let Some(out) = out else { return Ok(()) };
        let gpu_err = |e: String| Error::Gpu {
            context: "readback".into(),
            message: e,
        };
        let staging = &self.bufs.staging[t.slot];
        let slice = staging.slice(..self.bufs.popped.bytes());
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        gpu.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: None,
            })
            .map_err(|e| gpu_err(e.to_string()))?;
        rx.recv()
            .map_err(|e| gpu_err(e.to_string()))?
            .map_err(|e| gpu_err(e.to_string()))?;
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| gpu_err(format!("{e:?}")))?;
            out.copy_from_slice(bytemuck::cast_slice(&view));
        }
        staging.unmap();
        Ok(())
    }

    /// Host cost of encoding one tick's pass alone, best of `reps` (encoded, never submitted):
    /// separates flashvla's + wgpu's encoding from the submit and from a CPU adapter's worker
    /// threads still winding down after the previous tick.
    pub fn measure_encode(&self, gpu: &Gpu, reps: usize) -> Result<std::time::Duration> {
        let pass = self
            .pass
            .as_ref()
            .ok_or_else(|| Error::Input("no plan built yet: observe() first".into()))?;
        let mut best = std::time::Duration::MAX;
        for _ in 0..reps.max(1) {
            let started = std::time::Instant::now();
            let cmd = pass.encoder(gpu, self.cur, false).finish();
            best = best.min(started.elapsed());
            drop(cmd);
        }
        Ok(best)
    }

    pub fn kind(&self) -> DecodeKind {
        self.kind
    }
}
