#!/usr/bin/env python3
"""A compact PyTorch reference of LingBot-VLA's policy forward (issue 29), for any (tiny) dims.

Written from reading Robbyant/lingbot-vla@61ef6b14 (`lingbotvla/models/vla/pi0/
modeling_lingbot_vla.py`, `qwenvl_in_vla.py`, `utils.py`, `lingbotvla/data/vla_data/
transform.py`, `deploy/lingbot_robotwin_policy.py`); none of its code is imported or copied.
What each piece follows is said where it is built; docs/lingbot.md has the facts and
tools/make_lingbot_fixtures.py's docstring the list of what was confirmed where.

- Vision tower and VLM weights: Hugging Face transformers 4.51.3 (the version LingBot vendors)
  `Qwen2_5_VLForConditionalGeneration`, whose `visual` and `model` (the text decoder) are used as
  modules, eager attention, `lm_head` deleted as LingBot deletes it. The tower runs as HF's
  `Qwen2_5_VisionTransformerPretrainedModel.forward` on `pixel_values` from HF's
  `Qwen2VLImageProcessor` with resize / rescale / normalise off (`patchify`, checked against a
  by-hand patchify).
- The joint VLM + expert forward is written here: every VLM layer i with expert layer i, each
  stream its own input norm and q/k/v, one attention over [prefix ; suffix] in f32, each stream
  its own o_proj and MLP (`joint_layers`).
- The expert is written here (`Expert*`), with LingBot's `adanorm_time` + `old_adanorm` norms
  (`FilmRMSNorm`), and the suffix, time embedding and Euler loop are LingBot's `embed_suffix`,
  `predict_velocity` and `sample_actions`.

Dtypes follow LingBot's deploy (`QwenPiServer(use_bf16=True)`: the whole policy `.to(bf16)`,
images, state and noise in bf16): weights in the policy's dtype, q/k/v upcast to f32 before
RoPE, attention in f32 (so the cached prefix K/V is f32 even in bf16), o_proj input cast back;
all norms normalise in f32; time and dt are tensors of the policy's dtype. Run in f32 the same
code is plain f32 (LingBot's own f32 run would still use flash-attention-2 inside the tower,
which drops to bf16: not reproduced here, the eager f32 tower is the exact function).

    ~/lingbot-ref/bin/python tools/lingbot_reference.py   # a self-check on random tiny dims
"""

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

BIG_NEG = -2.3819763e38  # LingBot's masked-score fill (utils.our_eager_attention_forward)
ROPE_THETA = 10_000.0  # utils.apply_rope's max_wavelength; the config's rope_theta is unused
MIN_PERIOD, MAX_PERIOD = 4e-3, 4.0  # FlowMatching.embed_suffix
VIEWS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")  # transform.IMAGE_KEYS


# ---------------------------------------------------------------------------------------------
# Norms


def rms_normalize(x, eps):
    """x / rms(x), computed in f32 (returns f32)."""
    x = x.float()
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)


class RMSNorm(nn.Module):
    """Qwen's RMSNorm as HF and LingBot write it: normalise in f32, cast back to the input
    dtype, then times the weight."""

    def __init__(self, width, eps=1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(width))
        self.eps = eps

    def forward(self, x):
        return self.weight * rms_normalize(x, self.eps).to(x.dtype)


class FilmRMSNorm(nn.Module):
    """LingBot's `OldAdaRMSNorm` (adanorm_time + old_adanorm): y = (1 + γ(c)) · (w · x̂) + β(c),
    γ and β two Linear(cond, width) with biases of the raw sinusoidal time embedding c. Unlike
    the plain norm, w multiplies the f32 x̂ (so w · x̂ is f32), the FiLM is done in f32 and only
    the result is cast back; eps is the module default 1e-6, not the config's."""

    def __init__(self, width, cond_width, eps=1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(width))
        self.gamma = nn.Linear(cond_width, width)
        self.beta = nn.Linear(cond_width, width)
        self.eps = eps

    def forward(self, x, cond):
        h = self.weight * rms_normalize(x, self.eps)
        gamma = self.gamma(cond).float()
        beta = self.beta(cond).float()
        return ((1 + gamma) * h + beta).to(x.dtype)


# ---------------------------------------------------------------------------------------------
# The action expert: a Qwen2 stack without embeddings or lm_head (both deleted by LingBot).


class ExpertAttention(nn.Module):
    def __init__(self, width, heads, kv_heads, head_dim):
        super().__init__()
        self.q_proj = nn.Linear(width, heads * head_dim, bias=True)
        self.k_proj = nn.Linear(width, kv_heads * head_dim, bias=True)
        self.v_proj = nn.Linear(width, kv_heads * head_dim, bias=True)
        self.o_proj = nn.Linear(heads * head_dim, width, bias=False)


class ExpertMLP(nn.Module):
    def __init__(self, width, hidden):
        super().__init__()
        self.gate_proj = nn.Linear(width, hidden, bias=False)
        self.up_proj = nn.Linear(width, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, width, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class ExpertLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        w = c["hidden_size"]
        self.self_attn = ExpertAttention(w, c["num_attention_heads"], c["num_key_value_heads"], c["head_dim"])
        self.mlp = ExpertMLP(w, c["intermediate_size"])
        # The time condition is the sinusoidal embedding over the expert width (cond_dim = width).
        self.input_layernorm = FilmRMSNorm(w, w)
        self.post_attention_layernorm = FilmRMSNorm(w, w)


class ExpertModel(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.layers = nn.ModuleList(ExpertLayer(c) for _ in range(c["num_hidden_layers"]))
        # FixQwen2RMSNorm: `replace_lnorm_with_adanorm` (old_adanorm) only swaps Qwen2RMSNorm
        # instances, so the final norm stays plain, with the config's eps.
        self.norm = RMSNorm(c["hidden_size"], c.get("rms_norm_eps", 1e-6))


# ---------------------------------------------------------------------------------------------
# The policy, laid out so that its state_dict has LingBot's key names.


def build_qwenvl(text_cfg, vision_cfg):
    """HF's Qwen2.5-VL (4.51.3 layout: `.visual`, `.model` = the text decoder), eager attention,
    without `lm_head` (LingbotVlaPolicy.__init__ deletes it unless use_lm_head)."""
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    # Copies: HF's config rewrites rope_scaling's "mrope" to "default" in the dict it is given.
    cfg = Qwen2_5_VLConfig(**copy.deepcopy(text_cfg), vision_config=copy.deepcopy(vision_cfg))
    cfg._attn_implementation = "eager"
    cfg.vision_config._attn_implementation = "eager"
    qwenvl = Qwen2_5_VLForConditionalGeneration(cfg)
    del qwenvl.lm_head
    return qwenvl


class QwenvlWithExpert(nn.Module):
    def __init__(self, text_cfg, vision_cfg, expert_cfg):
        super().__init__()
        self.qwenvl = build_qwenvl(text_cfg, vision_cfg)
        self.qwen_expert = nn.Module()
        self.qwen_expert.model = ExpertModel(expert_cfg)


class FlowMatching(nn.Module):
    def __init__(self, text_cfg, vision_cfg, expert_cfg, max_state_dim, max_action_dim):
        super().__init__()
        self.qwenvl_with_expert = QwenvlWithExpert(text_cfg, vision_cfg, expert_cfg)
        w = expert_cfg["hidden_size"]  # proj_width = the expert's width
        self.state_proj = nn.Linear(max_state_dim, w)
        self.action_in_proj = nn.Linear(max_action_dim, w)
        self.action_out_proj = nn.Linear(w, max_action_dim)
        self.action_time_mlp_in = nn.Linear(2 * w, w)
        self.action_time_mlp_out = nn.Linear(w, w)


class LingbotPolicy(nn.Module):
    """`LingbotVlaPolicy`: its only submodule is `model` (FlowMatching), so every key starts
    with `model.`."""

    def __init__(self, text_cfg, vision_cfg, expert_cfg, chunk_size=50, max_state_dim=75, max_action_dim=75,
                 num_steps=10):
        super().__init__()
        self.model = FlowMatching(text_cfg, vision_cfg, expert_cfg, max_state_dim, max_action_dim)
        self.chunk_size = chunk_size
        self.max_action_dim = max_action_dim
        self.num_steps = num_steps
        self.vision_cfg = vision_cfg

    # Short-hands.
    @property
    def visual(self):
        return self.model.qwenvl_with_expert.qwenvl.visual

    @property
    def vlm(self):
        return self.model.qwenvl_with_expert.qwenvl.model

    @property
    def expert(self):
        return self.model.qwenvl_with_expert.qwen_expert.model

    @property
    def dtype(self):
        return self.model.state_proj.weight.dtype


# ---------------------------------------------------------------------------------------------
# Images


def patchify(image, vision_cfg):
    """pixel_values [P, 3·T·p·p] of one already-normalised [3, S, S] image through HF's
    Qwen2VLImageProcessor with resize / rescale / normalise off (what LingBot's processor call
    does after its own rescale and CLIP normalisation), checked against `patchify_by_hand`."""
    from transformers import Qwen2VLImageProcessor

    proc = Qwen2VLImageProcessor(
        do_resize=False, do_rescale=False, do_normalize=False, do_convert_rgb=False,
        patch_size=vision_cfg["patch_size"], temporal_patch_size=vision_cfg["temporal_patch_size"],
        merge_size=vision_cfg["spatial_merge_size"])
    out = proc(images=[image.float().numpy()], input_data_format="channels_first", return_tensors="pt")
    pv = out["pixel_values"].float()
    mine = patchify_by_hand(image.float(), vision_cfg)
    assert torch.equal(pv, mine), "HF's patchify and the by-hand one differ"
    return pv


def patchify_by_hand(image, vision_cfg):
    """Rows in merge order (merged-unit row, unit column, then the m×m patches of the unit
    row-major); columns (channel, temporal tap, py, px). A still image is T identical frames."""
    p, t, m = vision_cfg["patch_size"], vision_cfg["temporal_patch_size"], vision_cfg["spatial_merge_size"]
    c, h, w = image.shape
    gh, gw = h // p, w // p
    x = image.reshape(c, gh // m, m, p, gw // m, m, p)  # c, uh, mh, py, uw, mw, px
    x = x.permute(1, 4, 2, 5, 0, 3, 6)  # uh, uw, mh, mw, c, py, px
    x = x[..., None, :, :].expand(*x.shape[:5], t, p, p)  # ..., c, T, py, px
    return x.reshape(gh * gw, c * t * p * p)


def embed_images(policy, pixel_values):
    """The tower over all views at once (FlowMatching.embed_prefix → embed_image): grid_thw
    [1, g, g] per view with g = sqrt(patches) (LingBot assumes square views); every view is its own
    sequence in the full-attention blocks. Returns [views, tokens, out_hidden]."""
    n, P, _ = pixel_values.shape
    g = int(math.isqrt(P))
    grid = torch.tensor([[1, g, g]] * n)
    out = policy.visual(pixel_values.reshape(n * P, -1).to(policy.dtype), grid_thw=grid)
    return out.reshape(n, -1, out.shape[-1])


# ---------------------------------------------------------------------------------------------
# Masks, positions, RoPE, attention


def block_mask(pad, marks):
    """big_vision's / LingBot's make_att_2d_masks for one sample: token i sees token j when j is
    valid, i is valid and cumsum(marks)[j] <= cumsum(marks)[i]."""
    c = torch.cumsum(marks.long(), 0)
    return (c[None, :] <= c[:, None]) & pad[None, :] & pad[:, None]


def rope(x, pos):
    """LingBot's utils.apply_rope: 1D, half-split, θ = 10,000, in f32. x [L, H, D], pos [L]."""
    d2 = x.shape[-1] // 2
    inv = 1.0 / ROPE_THETA ** ((2.0 / x.shape[-1]) * torch.arange(d2, dtype=torch.float32))
    ang = pos.float()[:, None, None] * inv
    sin, cos = ang.sin(), ang.cos()
    x = x.float()
    a, b = x[..., :d2], x[..., d2:]
    return torch.cat([a * cos - b * sin, b * cos + a * sin], dim=-1)


def attend(q, k, v, mask):
    """LingBot's eager attention in f32: K/V heads repeated for their query groups, scores
    scaled by 1/sqrt(head_dim), masked scores set to BIG_NEG (a row with nothing to see becomes
    uniform, as LingBot's does), softmax in f32. q [Lq, H, D], k/v [Lk, KV, D] → [Lq, H·D]."""
    g = q.shape[1] // k.shape[1]
    k = k.repeat_interleave(g, dim=1)
    v = v.repeat_interleave(g, dim=1)
    s = torch.einsum("qhd,khd->hqk", q, k) * q.shape[-1] ** -0.5
    s = torch.where(mask[None], s, torch.tensor(BIG_NEG, dtype=s.dtype))
    o = torch.einsum("hqk,khd->qhd", s.softmax(-1), v)
    return o.reshape(q.shape[0], -1)


# ---------------------------------------------------------------------------------------------
# The joint forward (QwenvlWithExpertModel.forward)


def _qkv(layer, h, head_dim):
    a = layer.self_attn
    shape = (h.shape[0], -1, head_dim)
    return (a.q_proj(h).view(shape).float(), a.k_proj(h).view(shape).float(), a.v_proj(h).view(shape).float())


def joint_layers(policy, prefix, suffix, cond, positions, mask, cache=None):
    """Every VLM layer i with expert layer i. `prefix` [P, Dv] or None, `suffix` [S, De] or None,
    `cond` the time embedding [De] (expert norms), `positions` [len] and `mask` [len, keys] for
    the tokens given (keys: the cached prefix first, when `cache` is given). Returns the two
    streams after their final norms and, per layer, the (K, V) of the tokens given, after RoPE,
    f32, [len, kv_heads, head_dim]."""
    vlm, expert = policy.vlm, policy.expert
    head_dim = vlm.config.hidden_size // vlm.config.num_attention_heads
    kv = []
    for i in range(len(vlm.layers)):
        qs, ks, vs = [], [], []
        if prefix is not None:
            lv = vlm.layers[i]
            for t, x in zip((qs, ks, vs), _qkv(lv, lv.input_layernorm(prefix), head_dim)):
                t.append(x)
        if suffix is not None:
            le = expert.layers[i]
            for t, x in zip((qs, ks, vs), _qkv(le, le.input_layernorm(suffix, cond), head_dim)):
                t.append(x)
        q, k, v = torch.cat(qs), torch.cat(ks), torch.cat(vs)
        q, k = rope(q, positions), rope(k, positions)
        kv.append((k, v))
        if cache is not None:
            k, v = torch.cat([cache[i][0], k]), torch.cat([cache[i][1], v])
        att = attend(q, k, v, mask)
        start, outs = 0, []
        for x, layer, film in ((prefix, vlm.layers[i], False), (suffix, expert.layers[i] if suffix is not None else None, True)):
            if x is None:
                outs.append(None)
                continue
            o = layer.self_attn.o_proj(att[start:start + x.shape[0]].to(layer.self_attn.o_proj.weight.dtype))
            start += x.shape[0]
            h = o + x
            n = layer.post_attention_layernorm(h, cond) if film else layer.post_attention_layernorm(h)
            outs.append(layer.mlp(n) + h)
        prefix, suffix = outs
    prefix = vlm.norm(prefix) if prefix is not None else None
    suffix = expert.norm(suffix) if suffix is not None else None
    return prefix, suffix, kv


# ---------------------------------------------------------------------------------------------
# Prefix, suffix, sampling (FlowMatching.embed_prefix / embed_suffix / sample_actions)


def sinusoidal(t, width):
    """create_sinusoidal_pos_embedding: periods 4e-3 … 4.0 over width/2 frequencies (linspace
    fraction), angle = 2π/period · t, [sin ; cos]; computed in f32 (t may be bf16) and cast to
    the policy's dtype by the caller."""
    frac = torch.linspace(0.0, 1.0, width // 2, dtype=torch.float32)
    period = MIN_PERIOD * (MAX_PERIOD / MIN_PERIOD) ** frac
    ang = (2 * math.pi / period) * t.reshape(1)
    return torch.cat([ang.sin(), ang.cos()])


def embed_prefix(policy, image_tokens, image_mask, ids, lang_mask):
    """[views·tokens + text, Dv] embeddings and the pad mask: a masked view keeps its tokens, all
    invalid; text embeddings unscaled; one bidirectional block (marks all 0)."""
    n, T, _ = image_tokens.shape
    lang = policy.vlm.embed_tokens(ids)
    embs = torch.cat([image_tokens.reshape(n * T, -1), lang])
    pad = torch.cat([image_mask.bool().repeat_interleave(T), lang_mask.bool()])
    return embs, pad


def embed_suffix(policy, state, x_t, t):
    """[state_proj(state) ; action_time_mlp_out(silu(action_time_mlp_in([action_in_proj(x_t) ‖
    emb])))] and the raw time embedding (the expert norms' condition)."""
    m = policy.model
    emb = sinusoidal(t, m.action_in_proj.out_features).to(policy.dtype)
    act = m.action_in_proj(x_t)
    fused = m.action_time_mlp_out(F.silu(m.action_time_mlp_in(torch.cat([act, emb.expand(act.shape[0], -1)], -1))))
    return emb, torch.cat([m.state_proj(state)[None], fused])


def suffix_mask(prefix_pad, suffix_len):
    """The expert pass's mask [S, P + S]: every suffix token sees the valid prefix; in the suffix
    the state (mark 1) sees only itself, the actions (mark 1 on the first) see the state and each
    other. The prefix never sees the suffix (it is computed before, on its own)."""
    marks = torch.zeros(suffix_len, dtype=torch.long)
    marks[:2] = 1
    own = block_mask(torch.ones(suffix_len, dtype=torch.bool), marks)
    return torch.cat([prefix_pad[None, :].expand(suffix_len, -1), own], dim=1)


def prefix_pass(policy, pixel_values, image_mask, ids, lang_mask):
    """The prefix once per observation: image tokens, embeddings, positions cumsum(valid) − 1, the
    bidirectional mask, and every layer's (K, V) after RoPE."""
    tokens = embed_images(policy, pixel_values)
    embs, pad = embed_prefix(policy, tokens, image_mask, ids, lang_mask)
    pos = torch.cumsum(pad.long(), 0) - 1
    mask = block_mask(pad, torch.zeros_like(pad, dtype=torch.long))
    _, _, kv = joint_layers(policy, embs, None, None, pos, mask)
    return dict(image_tokens=tokens, embs=embs, pad=pad, positions=pos, kv=kv)


def velocity(policy, prefix, state, x_t, t):
    """predict_velocity: one expert pass against the cached prefix K/V."""
    cond, suffix = embed_suffix(policy, state, x_t, t)
    S = suffix.shape[0]
    pos = prefix["pad"].long().sum() + torch.arange(S)  # offsets + cumsum(all-valid) − 1
    _, out, _ = joint_layers(policy, None, suffix, cond, pos, suffix_mask(prefix["pad"], S), cache=prefix["kv"])
    return policy.model.action_out_proj(out[-policy.chunk_size:]), pos


@torch.no_grad()
def sample_actions(policy, pixel_values, image_mask, ids, lang_mask, state, noise, schedule_dtype=None):
    """sample_actions: Euler from t = 1 with dt = −1/num_steps, both tensors of the policy's
    dtype (so in bf16 t runs 1.0, 0.8984375, … and dt = −0.10009765625), looping while
    t >= −dt/2; x_t = t·noise + (1 − t)·a, so v ≈ noise − a and x ← x + dt·v. Returns the
    actions [chunk, max_action_dim] (model space) with what was seen on the way.
    `schedule_dtype` (not LingBot's: a testing aid) makes t and dt follow another dtype's
    rounding, e.g. an f32 policy on the bf16 schedule."""
    dtype = policy.dtype
    prefix = prefix_pass(policy, pixel_values.to(dtype), image_mask, ids, lang_mask)
    sd = schedule_dtype or dtype
    dt = torch.tensor(-1.0 / policy.num_steps, dtype=sd)
    t = torch.tensor(1.0, dtype=sd)
    x = noise.to(dtype).clone()
    vs, times = [], []
    while t >= -dt / 2:
        v, suffix_pos = velocity(policy, prefix, state.to(dtype), x, t.to(dtype) if sd != dtype else t)
        vs.append(v)
        times.append(t.item())
        x = x + dt.to(dtype) * v
        t = t + dt
    return dict(actions=x, velocities=vs, times=times, dt=dt.item(), prefix=prefix, suffix_positions=suffix_pos)


@torch.no_grad()
def joint_velocity(policy, prefix, state, x_t, t):
    """The training-style pass (FlowMatching.forward): prefix and suffix through the layers
    together in one attention under the full mask, no cache. Equal to `velocity` because the
    prefix never sees the suffix; a check of the split."""
    cond, suffix = embed_suffix(policy, state, x_t, t)
    P, S = prefix["pad"].shape[0], suffix.shape[0]
    pad = torch.cat([prefix["pad"], torch.ones(S, dtype=torch.bool)])
    marks = torch.zeros(P + S, dtype=torch.long)
    marks[P:P + 2] = 1
    pos = torch.cumsum(pad.long(), 0) - 1
    _, out, _ = joint_layers(policy, prefix["embs"], suffix, cond, pos, block_mask(pad, marks))
    return policy.model.action_out_proj(out[-policy.chunk_size:])


if __name__ == "__main__":
    torch.manual_seed(0)
    text = dict(hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
                num_key_value_heads=2, vocab_size=300, rms_norm_eps=1e-6)
    vision = dict(depth=2, hidden_size=32, num_heads=2, intermediate_size=40, patch_size=2, temporal_patch_size=2,
                  spatial_merge_size=2, window_size=8, fullatt_block_indexes=[1], out_hidden_size=64)
    expert = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4,
                  num_key_value_heads=2, head_dim=16, rms_norm_eps=1e-6)
    pol = LingbotPolicy(text, vision, expert).eval()
    pv = torch.stack([patchify(torch.randn(3, 16, 16), vision) for _ in VIEWS])
    ids = torch.randint(0, 300, (24,))
    lm = torch.arange(24) < 9
    out = sample_actions(pol, pv, torch.tensor([1, 1, 0]), ids, lm, torch.randn(75), torch.randn(50, 75))
    s, x = torch.randn(75), torch.randn(50, 75)
    vj = joint_velocity(pol, out["prefix"], s, x, torch.tensor(0.5))
    vc, _ = velocity(pol, out["prefix"], s, x, torch.tensor(0.5))
    print("actions", tuple(out["actions"].shape), "finite:", bool(torch.isfinite(out["actions"]).all()),
          "| cached vs joint velocity:", (vj - vc).abs().max().item())
