//! The whole policy on the kernels' CPU twins, op for op in the order the GPU plan runs them.

use super::config::{PolicyConfig, TimeConditioning};
use super::{weights::is_cross_layer, HostWeights, SuffixSpec, TimeTables};
use crate::kernels::attention::{attention_ref, AttentionCpu, AttentionShape, SuffixKeys, ViewCpu};
use crate::kernels::linear::{linear_ref, Epilogue};
use crate::kernels::norm::{norm_ref, ModulationCpu, NormKind, WeightMode};
use crate::kernels::rope::rope_ref;
use crate::kernels::{embed, LevelTableCpu};

/// Per expert layer, the K/V its queries attend to in the prefix: the VLM layer's post-RoPE K/V
/// (self/joint layers) or the expert's k/v projections of them (SmolVLA cross layers).
pub struct PrefixCache {
    pub len: usize,
    pub k: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
    /// Each VLM layer's own post-RoPE K/V, `[P, kv_heads·head_dim]` (what LeRobot caches).
    pub vlm_k: Vec<Vec<f32>>,
    pub vlm_v: Vec<Vec<f32>>,
}

/// The gated MLP of layer `pre` on normed `x`, added into the residual stream `h` (plain or
/// gated residual, as `epi`/`gate` say).
fn mlp(
    x: &[f32],
    w: &HostWeights,
    pre: &str,
    s: &super::config::StackConfig,
    epi: Epilogue,
    gate: Option<LevelTableCpu>,
    h: &mut [f32],
) {
    let m = lin(
        x,
        s.mlp_dim,
        w.get(&format!("{pre}.mlp.gate_up.weight")),
        None,
        s.glu(),
    );
    linear_ref(
        &m,
        w.get(&format!("{pre}.mlp.down_proj.weight")),
        None,
        x.len() / s.width,
        s.mlp_dim,
        epi,
        gate,
        None,
        h,
    );
}

/// Layer `pre`'s packed Q|K|V projection of normed `x`, with RoPE applied to the q and k heads
/// at `positions`.
fn qkv_rope(
    x: &[f32],
    w: &HostWeights,
    pre: &str,
    s: &super::config::StackConfig,
    positions: &[u32],
) -> Vec<f32> {
    let (hq, hkv, d) = (s.num_heads, s.num_kv_heads, s.head_dim);
    let stride = (hq + 2 * hkv) * d;
    let mut qkv = lin(
        x,
        stride,
        w.get(&format!("{pre}.self_attn.qkv.weight")),
        None,
        Epilogue::None,
    );
    rope_ref(&mut qkv, stride, positions, s.rope_theta, d, hq + hkv, 0, 0);
    qkv
}

fn lin(x: &[f32], rows: usize, w: &[f32], bias: Option<&[f32]>, epi: Epilogue) -> Vec<f32> {
    let k = w.len() / (if epi.is_glu() { 2 * rows } else { rows });
    let m = x.len() / k;
    let mut out = vec![0.0; m * rows];
    linear_ref(x, w, bias, m, k, epi, None, None, &mut out);
    out
}

/// VLM prefill: token embeddings ×√width (and SmolVLA's state token), then the layers whose K/V
/// the expert reads. `state` is normalised and padded to max_state_dim.
pub fn prefill(
    cfg: &PolicyConfig,
    w: &HostWeights,
    images: &[Vec<f32>],
    tokens: &[u32],
    state: &[f32],
) -> PrefixCache {
    let s = &cfg.vlm;
    let width = s.width;
    // [image tokens of each camera, × the family's scale][text tokens × √width][state].
    let mut h = Vec::new();
    if let Some(v) = &cfg.vision {
        let scale = v.connector.output_scale();
        for img in images {
            let t = super::vision::encode_ref(v, w, img).expect("images are checked at observe");
            h.extend(t.iter().map(|x| x * scale));
        }
    }
    h.extend(embed::gather_ref(
        tokens,
        w.get("vlm.embed_tokens.weight"),
        width,
        (width as f32).sqrt(),
    ));
    if cfg.state_token {
        h.extend(lin(
            state,
            width,
            w.get("state_proj.weight"),
            Some(w.get("state_proj.bias")),
            Epilogue::None,
        ));
    }
    let p = h.len() / width;
    let positions: Vec<u32> = (0..p as u32).collect();
    let (hq, hkv, d) = (s.num_heads, s.num_kv_heads, s.head_dim);
    let stride = (hq + 2 * hkv) * d;
    let shape = crate::model::prefill_attention(cfg, p);
    let mut cache = PrefixCache {
        len: p,
        k: Vec::new(),
        v: Vec::new(),
        vlm_k: Vec::new(),
        vlm_v: Vec::new(),
    };
    for i in 0..cfg.expert.depth {
        let pre = format!("vlm.layers.{i}");
        let x = norm_ref(
            &h,
            width,
            NormKind::Rms,
            s.norm_weight_mode(),
            Some(w.get(&format!("{pre}.input_layernorm.weight"))),
            None,
            None,
            s.rms_norm_eps,
        );
        let qkv = qkv_rope(&x, w, &pre, s, &positions);
        let k: Vec<f32> = (0..p)
            .flat_map(|r| {
                qkv[r * stride + hq * d..r * stride + (hq + hkv) * d]
                    .iter()
                    .copied()
            })
            .collect();
        let v: Vec<f32> = (0..p)
            .flat_map(|r| {
                qkv[r * stride + (hq + hkv) * d..(r + 1) * stride]
                    .iter()
                    .copied()
            })
            .collect();
        cache.vlm_k.push(k.clone());
        cache.vlm_v.push(v.clone());
        if is_cross_layer(cfg, i) {
            let ex = format!("expert.layers.{i}.self_attn");
            cache.k.push(lin(
                &k,
                hkv * d,
                w.get(&format!("{ex}.k_proj.weight")),
                None,
                Epilogue::None,
            ));
            cache.v.push(lin(
                &v,
                hkv * d,
                w.get(&format!("{ex}.v_proj.weight")),
                None,
                Epilogue::None,
            ));
        } else {
            cache.k.push(k);
            cache.v.push(v);
        }
        if i + 1 == cfg.expert.depth {
            break; // later VLM computation reaches no expert layer
        }
        let view = |off| ViewCpu {
            data: &qkv[..],
            offset: off,
            stride,
        };
        let mut attn = vec![0.0; p * hq * d];
        attention_ref(
            &AttentionCpu {
                q: view(0),
                prefix_k: Some(view(hq * d)),
                prefix_v: Some(view((hq + hkv) * d)),
                suffix_k: None,
                suffix_v: None,
                shape,
            },
            &mut attn,
        );
        linear_ref(
            &attn,
            w.get(&format!("{pre}.self_attn.o_proj.weight")),
            None,
            p,
            hq * d,
            Epilogue::Residual,
            None,
            None,
            &mut h,
        );
        let x = norm_ref(
            &h,
            width,
            NormKind::Rms,
            s.norm_weight_mode(),
            Some(w.get(&format!("{pre}.post_attention_layernorm.weight"))),
            None,
            None,
            s.rms_norm_eps,
        );
        mlp(&x, w, &pre, s, Epilogue::Residual, None, &mut h);
    }
    cache
}

/// One expert pass over the suffix tokens `x` (`[T, max_action_dim]`, normalised actions at the
/// noise levels of `spec.levels`): returns the velocity `[T, max_action_dim]`.
pub fn expert(
    cfg: &PolicyConfig,
    w: &HostWeights,
    tables: &TimeTables,
    prefix: &PrefixCache,
    x: &[f32],
    spec: &SuffixSpec,
) -> Vec<f32> {
    let s = &cfg.expert;
    let width = s.width;
    let t = spec.levels.len();
    let (hq, hkv, d) = (s.num_heads, s.num_kv_heads, s.head_dim);
    let mut h = lin(
        x,
        width,
        w.get("action_in_proj.weight"),
        Some(w.get("action_in_proj.bias")),
        Epilogue::None,
    );
    if cfg.time_conditioning != TimeConditioning::AdaRms {
        // SmolVLA: SiLU(W_action·a + [W_time·emb(t) + b](level)), then action_time_mlp_out.
        let lb = LevelTableCpu {
            table: &tables.action_time_bias,
            levels: &spec.levels,
            row_stride: width,
            col_offset: 0,
        };
        let mut h1 = vec![0.0; t * width];
        linear_ref(
            &h,
            w.get("action_time_mlp_in.action.weight"),
            None,
            t,
            width,
            Epilogue::Silu,
            None,
            Some(lb),
            &mut h1,
        );
        h = lin(
            &h1,
            width,
            w.get("action_time_mlp_out.weight"),
            Some(w.get("action_time_mlp_out.bias")),
            Epilogue::None,
        );
    }
    let adarms = cfg.time_conditioning == TimeConditioning::AdaRms;
    let film = tables.site_stride > 0;
    let n_sites = super::norm_sites(cfg).len();
    let row_stride = n_sites * tables.site_stride;
    let modulation = |site: usize| {
        film.then_some(ModulationCpu {
            table: &tables.norm,
            levels: &spec.levels,
            row_stride,
            scale_offset: site * tables.site_stride,
            shift_offset: site * tables.site_stride + width,
        })
    };
    let gate = |site: usize| LevelTableCpu {
        table: &tables.norm,
        levels: &spec.levels,
        row_stride,
        col_offset: site * tables.site_stride + 2 * width,
    };
    let norm = |h: &[f32], site: usize, name: &str| {
        let (wm, weight) = if adarms {
            (WeightMode::None, None)
        } else {
            (s.norm_weight_mode(), Some(w.get(&format!("{name}.weight"))))
        };
        norm_ref(
            h,
            width,
            NormKind::Rms,
            wm,
            weight,
            None,
            modulation(site),
            s.rms_norm_eps,
        )
    };
    let residual = |site: usize| {
        if adarms {
            (Epilogue::GatedResidual, Some(gate(site)))
        } else {
            (Epilogue::Residual, None)
        }
    };
    let positions: Vec<u32> = (0..t as u32).map(|i| prefix.len as u32 + i).collect();
    let cross_positions: Vec<u32> = (0..t as u32).collect();
    let base = crate::model::expert_attention(cfg, prefix.len, t, spec.block_len, spec.suffix_keys);
    for i in 0..s.depth {
        let pre = format!("expert.layers.{i}");
        let x = norm(&h, 2 * i, &format!("{pre}.input_layernorm"));
        let pk = ViewCpu {
            data: &prefix.k[i],
            offset: 0,
            stride: hkv * d,
        };
        let pv = ViewCpu {
            data: &prefix.v[i],
            offset: 0,
            stride: hkv * d,
        };
        let mut attn = vec![0.0; t * hq * d];
        if is_cross_layer(cfg, i) {
            let mut q = lin(
                &x,
                hq * d,
                w.get(&format!("{pre}.self_attn.q_proj.weight")),
                None,
                Epilogue::None,
            );
            rope_ref(&mut q, hq * d, &cross_positions, s.rope_theta, d, hq, 0, 0);
            let shape = AttentionShape {
                suffix_keys: SuffixKeys::None,
                ..base
            };
            attention_ref(
                &AttentionCpu {
                    q: ViewCpu {
                        data: &q,
                        offset: 0,
                        stride: hq * d,
                    },
                    prefix_k: Some(pk),
                    prefix_v: Some(pv),
                    suffix_k: None,
                    suffix_v: None,
                    shape,
                },
                &mut attn,
            );
        } else {
            let stride = (hq + 2 * hkv) * d;
            let qkv = qkv_rope(&x, w, &pre, s, &positions);
            let view = |off| ViewCpu {
                data: &qkv[..],
                offset: off,
                stride,
            };
            attention_ref(
                &AttentionCpu {
                    q: view(0),
                    prefix_k: Some(pk),
                    prefix_v: Some(pv),
                    suffix_k: Some(view(hq * d)),
                    suffix_v: Some(view((hq + hkv) * d)),
                    shape: base,
                },
                &mut attn,
            );
        }
        let (epi, g) = residual(2 * i);
        linear_ref(
            &attn,
            w.get(&format!("{pre}.self_attn.o_proj.weight")),
            None,
            t,
            hq * d,
            epi,
            g,
            None,
            &mut h,
        );
        let x = norm(&h, 2 * i + 1, &format!("{pre}.post_attention_layernorm"));
        let (epi, g) = residual(2 * i + 1);
        mlp(&x, w, &pre, s, epi, g, &mut h);
    }
    let x = norm(&h, 2 * s.depth, "expert.norm");
    lin(
        &x,
        cfg.max_action_dim,
        w.get("action_out_proj.weight"),
        Some(w.get("action_out_proj.bias")),
        Epilogue::None,
    )
}
