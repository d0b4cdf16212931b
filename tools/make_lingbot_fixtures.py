#!/usr/bin/env python3
"""Tiny random LingBot-VLA fixtures for flashvla (issue 29), from tools/lingbot_reference.py.

    ~/lingbot-ref/bin/python tools/make_lingbot_fixtures.py [lingbot_tiny] [lingbot_flashvla]

Jobs: `lingbot_tiny` writes lingbot_tiny/ and lingbot_tiny_bf16/ (isolated decoding),
`lingbot_flashvla` writes lingbot_flashvla_tiny/ and lingbot_flashvla_tiny_bf16/ (FlashVLA
streaming); all by default. The venv is transformers 4.51.3 (the version LingBot vendors) over flashvla-dev's torch, as
tools/make_qwen_tower_fixture.py describes. Fixed seeds; CI does not run this, the Rust tests
read the committed files. The script asserts its sanity checks (below) before writing.

## The model (both fixtures)

VLM (Qwen2.5-VL text decoder): width 64, 2 layers, 4 query / 2 K/V heads of 16, MLP 96, vocab
300, q/k/v bias. Expert (Qwen2): width 32, 2 layers, the same heads, MLP 48, adanorm_time +
old_adanorm norms. Tower: depth 2, width 32, 2 heads, MLP 40, patch 2, temporal patch 2, merge 2,
8-px windows (2×2 merged units, 4 windows a view), full attention in block 1, out 64. Views
16×16 → 64 patches → 16 tokens; 3 views, the third masked. Prompt 24 tokens, 9 valid, right-
padded with id 299. State 7 and action 6 real dims, zero-padded to 75 (transform.prepare_state
pads on the right with zeros). Chunk 50, 10 Euler steps. Prefix 3·16 + 24 = 72 tokens, suffix
1 + 50. Weights: norm gains 1 ± 0.1, biases ±0.1, weights U(±1/√fan_in), the FiLM γ/β linears
U(±0.3/√fan_in) with biases ±0.05 (LingBot zero-inits them; here they must matter).

## tests/fixtures/lingbot/lingbot_tiny/ (f32) and lingbot_tiny_bf16/

- `model.safetensors`: the policy's state_dict under LingBot's own key names (what
  LingbotVlaPolicy.state_dict() gives and the deploy server loads with strict=True), f32 or
  bf16: `model.qwenvl_with_expert.qwenvl.visual.*`, `model.qwenvl_with_expert.qwenvl.model.*`
  (embed_tokens, layers, norm; no lm_head), `model.qwenvl_with_expert.qwen_expert.model.*`
  (layers with `{input,post_attention}_layernorm.{weight,gamma.*,beta.*}`, norm; no
  embed_tokens, no lm_head), `model.{state_proj,action_in_proj,action_out_proj,
  action_time_mlp_in,action_time_mlp_out}.{weight,bias}`.
- `config.json`: the policy config as LingBot's deploy sees it after merging: a LeRobot PI0Config
  (`"type": "pi0"`) with the fields LingBot reads (chunk_size / n_action_steps, max_state_dim,
  max_action_dim, tokenizer_max_length, num_steps, use_cache, attention_implementation, ...)
  plus the attributes LingBot's trainer sets on it from its yaml (adanorm_time, old_adanorm,
  split_gate_liner, nosplit_gate_liner, separate_time_proj, final_norm_adanorm, norm_qkv,
  use_lm_head, vocab_size, action_dim, loss_type, tokenizer_path, vlm_causal, qwenvl_bos) and
  the data section's `norm_type`. Two choices, because the real files are not like this:
  * LingBot does not keep the Qwen2.5-VL config in its checkpoint: it reads
    `AutoConfig.from_pretrained(tokenizer_path)`, the Qwen2.5-VL-3B-Instruct directory. So the
    tiny one sits as that directory would, in `qwen2_5_vl/config.json` (HF 4.51.3's
    save_pretrained: text fields at the top, `vision_config` nested, `rope_theta` 1e6 and
    `rope_scaling.mrope_section` kept to show they are not used), and `tokenizer_path` says
    `"qwen2_5_vl"`, relative to the checkpoint. No tokenizer files there (ids are given).
  * The real expert's dims are hard-coded (QwenvlWithExpertConfig's default
    `qwen_expert_config`: 768, 36 layers, 16/2 × 128, MLP 2752). The tiny expert cannot be, so
    `config.json` carries `qwen_expert_config`, the field name LingBot's config class uses. A
    loader should use it when present and the hard-coded dims otherwise.
  In the real release the LingBot-specific fields come from `lingbotvla_cli.yaml` three
  directories above the checkpoint (deploy/lingbot_robotwin_policy.py:QwenPiServer.load_vla),
  not from config.json.
- `flashvla_reference.json`: the tiny dims spelled out plainly, and the fixture's facts.
- `inputs.safetensors`: `image.{base_0_rgb,left_wrist_0_rgb,right_wrist_0_rgb}` [3,16,16] f32,
  already CLIP-normalised (what Qwen's processor sees after its rescale and normalise);
  `image_mask` [3] int64 (1, 1, 0); `state` [75] f32 (normalised, zero-padded); `prompt.ids`
  [24] int64; `prompt.mask` [24] int64; `noise` [50, 75] f32. Images, state and noise are
  rounded to bf16 values so both fixtures share the same inputs exactly.
- `outputs.safetensors` (all f32; in the bf16 fixture the values are bf16 except the K/V):
  `actions` [50, 75] (model space, before unnormalisation, all 75 columns; LingBot keeps the
  first action_dim), `velocity.0` [50, 75] (the first Euler step's), `image_tokens` [48, 64]
  (the tower's output, view after view, the masked view included as computed from its pixels),
  `prefix.positions` [72] and `suffix.positions` [51] (int64), `prefix.valid` [72] (int64),
  `prefix.k.L` / `prefix.v.L` [72, 2·16] for L = 0, 1 (after RoPE, f32 as LingBot caches them,
  rows of invalid tokens included: those are LingBot's values, whose attention rows saw nothing
  and came out uniform; compare valid rows only), `pixel_values` [3, 64, 24] (the processor's
  patchify, merge order), `times` [10] (the Euler times actually used). Metadata: `dt`, versions.

## tests/fixtures/lingbot/lingbot_flashvla_tiny/ (f32, job `lingbot_flashvla`)

FlashVLA streaming on the same tiny LingBot (seed 2030), as tools/make_lerobot_fixtures.py's
`_stream`. `config.json` is lingbot_tiny's with `chunk_size` 4 (C, actions per slot; also
`n_action_steps`), `num_buffer_slots` 3 (N) and `cold_start_mode` "zero_delta"; no norm_stats.json
(identity). The buffer x holds N·C action tokens (slot j = tokens jC … jC+C−1); at reset slot 0
is `noise0`, the rest zeros. Tick k has real = min(k+1, N) real slots at t = (N − real + 1 + i)/N
(slot i < real, cold) or (i+1)/N (steady), padded slots at 1; each token takes its slot's t. One
expert pass over [state_proj(state) ; the N·C buffer tokens, each action_time_mlp_out(silu(
action_time_mlp_in([action_in_proj(x) ‖ emb(t)])))], every FiLM norm conditioned per token on its
own t (the state token on slot 0's), positions P_valid for the state and P_valid + 1 + i for buffer
token i, against the cached prefix K/V; the state sees the valid prefix and itself, a token of slot
j the valid prefix, the state and the real slots 0..j (chunk-wise causal); padded slots are keys for
no one (their own rows follow the same rule and are never read). v = action_out_proj of the buffer
rows, x ← x − v/N; then cold: slots > real zeroed, slot real ← fresh[k]; steady: pop slot 0, shift
left, last slot ← fresh[k]. N + 1 = 4 ticks; chunks pop at ticks 2 and 3. `inputs.safetensors` as
lingbot_tiny's but `noise` = noise0 [C, 75]; `outputs.safetensors`: `noise.fresh` [4, C, 75],
`tick.{k}.v` [N·C, 75], `tick.{k}.action` [C, 6] (k ≥ N−1). noise0 / fresh are bf16-exact.
Checks (asserted): slot 0 equals the isolated C-token pass at its t (4.8e-7) and the first chunk
isolated decoding of noise0 on t = 1, 2/3, 1/3 (2.4e-7), while slot 1 (1.9e-1) and the second
chunk (9.2e-2) differ from their isolated counterparts; junk in padded slots changes nothing (0);
changing fresh[3] or fresh[1] leaves every popped chunk bit-identical (fresh[1] moves v by 0.88),
changing noise0 moves the later chunk (6.8e-2); a new state moves the chunks (4.8e-2).

## tests/fixtures/lingbot/lingbot_flashvla_tiny_bf16/ (job `lingbot_flashvla`)

The same checkpoint (seed 2030, the same weights) with `model.safetensors` in bf16 as
lingbot_tiny_bf16 stores it (the policy `.to(bf16)`), the same config.json and side files
(`qwen2_5_vl/config.json` says `torch_dtype` bfloat16, `flashvla_reference.json` dtype bfloat16
plus `stream.time_dtype` / `stream.precision`), the same `inputs.safetensors` and `noise.fresh`.
The stream runs the policy in bf16 as lingbot_tiny_bf16's isolated run does (weights and
activations bf16, q/k/v upcast to f32 for RoPE and attention, the prefix K/V f32, norms
normalising in f32, FiLM in f32, ...) EXCEPT the time values, which flashvla defines as fixed
fractions, not accumulated bf16 steps: the slot times t (1/N, 2/N, ..., the cold-start ones, 1.0)
and the step 1/N are exact f32 values; the sinusoidal embedding is computed from the f32 t and
then cast to bf16 (as LingBot casts it); x stays f32 between ticks (cast to bf16 at
action_in_proj; fresh noise is bf16-exact anyway) and the update is x ← x − f32(v)/N. Outputs as
lingbot_flashvla_tiny's, f32: `tick.{k}.v` the f32 values of the bf16 velocities, `tick.{k}.action`
the f32 x after the update (not rounded to bf16). Against the f32 stream (printed): max |Δv| per
tick 1.5e-2, 1.7e-2, 1.9e-2, 1.8e-2 (mean ≈ 4e-3), max |Δaction| 5.7e-3 (tick 2), 5.3e-3 (tick 3),
asserted < 5e-2 and < 2e-2; tick 0's slot 0 equals the isolated bf16 C-token pass at t = 1, and the
first chunk the isolated bf16 decoding of noise0 on the f32 schedule (0, asserted < 1e-2).

## Sanity checks of lingbot_tiny (asserted; the numbers are printed)

Actions finite and not small (mean |a| 0.87, mean |a − noise| 0.37); one γ weight changed by
0.5 → the actions move by 1.2e-2 (FiLM is live); the masked view's pixels changed → the actions
are bit-identical (unmasking it moves them by 0.37); the cached prefix + expert pass equals the
one-pass joint forward (0); the VLM stream equals HF's own Qwen2_5_VLModel run with θ = 10,000
and LingBot's mask (0, hidden states and cached K/V); bf16 within 5e-2 of f32 on the same time
schedule (4.6e-2 max, 4.5e-3 mean). Against the plain f32 run the bf16 actions differ by up to
0.68: LingBot's bf16 t (0.8984375 for 0.9, …) turns the 4e-3-period sinusoid by ~2.5 rad, so a
bf16 runtime must round t (and dt) to bf16 as LingBot does to meet the bf16 fixture.

## Confirmed in LingBot's code (Robbyant/lingbot-vla@61ef6b14)

modeling_lingbot_vla.py unless said otherwise.
- QwenvlWithExpertModel.__init__: the VLM is `Qwen2_5_VLForConditionalGeneration` built from
  `AutoConfig.from_pretrained(tokenizer_path)`; the expert `Qwen2ForCausalLM` from the
  hard-coded `qwen_expert_config`; `qwen_expert.model.embed_tokens` deleted;
  LingbotVlaPolicy.__init__ deletes `qwenvl.lm_head` (unless use_lm_head) and
  `qwen_expert.lm_head`. Rotary `inv_freq` buffers are non-persistent: no such keys.
- Qwen2Attention / Qwen2_5_VLAttention (qwenvl_in_vla.py): q/k/v bias, o_proj none; both MLPs
  bias-free SwiGLU.
- replace_lnorm_with_adanorm (old_adanorm): every `Qwen2RMSNorm` of the expert (input and
  post-attention) becomes `OldAdaRMSNorm(width, cond_dim=width)`; the final norm is a
  `FixQwen2RMSNorm`, another class, so it stays plain. OldAdaRMSNorm.forward: x̂ in f32,
  `weight · x̂` in f32, `(1 + γ(c)) · h + β(c)` in f32, then cast; eps the default 1e-6; γ/β zero-
  initialised (an untrained FiLM is the identity). With old_adanorm the layer has no gate.
- QwenvlWithExpertModel.forward: per layer, both streams' q/k/v (input norm, projections), upcast
  to f32, concatenated, `apply_rope` on q and k, K/V cached after RoPE (handle_kv_cache, so f32),
  attention (utils.our_eager_attention_forward: GQA repeat, scale head_dim^-0.5, masked scores
  −2.3819763e38, softmax f32), then per stream o_proj on the attention output cast to the weight
  dtype, residual, post norm, MLP, residual. Both final norms are applied (the VLM's is unused).
- utils.apply_rope: 1D half-split RoPE with max_wavelength 10,000 in f32, whatever the config's
  rope_theta (1e6) or mrope_section say.
- FlowMatching.embed_prefix: [image tokens ; text embeddings] (unscaled), pad = [image mask per
  token ; text mask], marks all 0 (vlm_causal False): one bidirectional block.
- FlowMatching.embed_suffix: [state_proj(state) ; action tokens], `att_masks[:, :2] = True`: the
  state is a block of its own (it does not see the actions), the actions one block seeing the
  prefix, the state and each other. Time: create_sinusoidal_pos_embedding(t, proj_width, 4e-3,
  4.0), cast to the state's dtype; tokens = action_time_mlp_out(silu(action_time_mlp_in(
  [action_in_proj(x_t) ‖ emb]))); the norms' condition is the raw embedding. proj_width is the
  expert's width (FlowMatching.__init__), all five projections have biases.
- utils.create_sinusoidal_pos_embedding: fraction = linspace(0, 1, dim/2), period = min ·
  (max/min)^fraction, angle = 2π/period · t, [sin ; cos].
- FlowMatching.sample_actions / predict_velocity: the prefix pass once (positions cumsum − 1,
  prefix mask); dt = −1/num_steps and t = 1 as tensors of the state's dtype, `while t >= −dt/2`;
  suffix positions = Σ prefix_pad + cumsum − 1; mask [prefix_pad ; suffix blocks]; v =
  action_out_proj(last n_action_steps rows); x += dt · v. In bf16 dt = −0.10009765625 and t runs
  1.0, 0.8984375, 0.796875, …, 0.0952 (still 10 steps).
- FlowMatching.forward: x_t = t · noise + (1 − t) · actions, target u = noise − actions.
- transform.prepare_state / prepare_action: zero padding on the right to max_*_dim;
  prepare_images: views in IMAGE_KEYS order, a missing one is `np.zeros_like(pixel_values)`
  (zeros after normalisation) with mask False; prepare_language: "<bos>" prepended and "\\n"
  appended if missing, right-padded / truncated to tokenizer_max_length (24 in the yaml, 48 the
  trainer's default).
- deploy/lingbot_robotwin_policy.py: the whole policy `.to(bfloat16)` by default, images and
  state cast to bf16, noise drawn inside sample_actions (bf16), attention_implementation forced
  to eager, strict load; images pass `/255.` then `*255` and `.to(uint8)` (truncation) before
  Qwen's processor; actions[:, :action_dim] then unnormalised.

## Where this differs from docs/lingbot.md, or adds to it

- The expert's FiLM norms do not follow the "normalised in f32, cast back, then multiplied by
  the weight" rule the doc gives for RMSNorm: OldAdaRMSNorm multiplies the weight into the f32
  x̂ and casts once at the end (matters in bf16). The VLM's, the tower's and the expert's final
  norm do follow it.
- The prefix K/V cache is f32 even when the policy runs in bf16 (q/k/v are upcast before RoPE).
- In bf16 not only t but dt is rounded (−0.10009765625); x_t is updated in bf16. The rounded t
  changes the time embedding a lot (its shortest period is 4e-3): see the sanity checks.
- LingBot's tower attention is flash-attention-2 (`_from_config(..., use_flash_attention_2=True)`
  in qwenvl_in_vla.py), whose f32 path casts q/k/v to bf16: a "f32" LingBot run has bf16 tower
  attention. These fixtures use HF's eager tower (exact f32; bf16 in the bf16 fixture).
- Attention rows of invalid tokens (masked view, prompt padding) see nothing and come out as a
  uniform average, not zeros; they are never read by valid tokens.

## Not determined

The released checkpoint's config.json and stored dtype (not in the repository); whether the
released post-train checkpoints use 24 prompt tokens (the yaml) or another length; Qwen's
tokenisation of the literal "<bos>" (no Qwen tokenizer offline: prompt ids here are made up).
"""

import copy
import json
import os
import sys

import torch
import torch.nn.functional as F
import transformers
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import lingbot_reference as ref  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "lingbot")
SOURCE = "Robbyant/lingbot-vla@61ef6b14"

TEXT = dict(hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
            vocab_size=300, rms_norm_eps=1e-6, hidden_act="silu", max_position_embeddings=512,
            rope_theta=1_000_000.0, rope_scaling={"type": "mrope", "mrope_section": [2, 3, 3]},
            tie_word_embeddings=True, use_sliding_window=False)
VISION = dict(depth=2, hidden_size=32, num_heads=2, intermediate_size=40, patch_size=2, temporal_patch_size=2,
              spatial_merge_size=2, window_size=8, fullatt_block_indexes=[1], out_hidden_size=64, in_channels=3,
              hidden_act="silu", tokens_per_second=2)
EXPERT = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
              head_dim=16, rms_norm_eps=1e-6, hidden_act="silu", model_type="qwen2", vocab_size=300,
              rope_theta=1_000_000.0, max_position_embeddings=512)
IMAGE, CHUNK, MAX_DIM, STATE_DIM, ACTION_DIM, STEPS = 16, 50, 75, 7, 6, 10
PROMPT_LEN, PROMPT_VALID, PAD_ID = 24, 9, 299
IMAGE_MASK = [1, 1, 0]
CLIP_MEAN = torch.tensor([0.48145466, 0.4578275, 0.40821073])
CLIP_STD = torch.tensor([0.26862954, 0.26130258, 0.27577711])


def bf16_exact(x):
    return x.to(torch.bfloat16).float()


def randomize(policy, gen):
    """Away from LingBot's init (zero FiLM, unit norms, zero biases)."""
    u = lambda shape, a: (torch.rand(shape, generator=gen) * 2 - 1) * a  # noqa: E731
    with torch.no_grad():
        for name, p in policy.named_parameters():
            film = ".gamma." in name or ".beta." in name
            if name.endswith("norm.weight") or name.endswith("layernorm.weight") or name.endswith(
                    ("norm1.weight", "norm2.weight", "ln_q.weight")):
                p.copy_(1.0 + u(p.shape, 0.1))
            elif film and name.endswith("bias"):
                p.copy_(u(p.shape, 0.05))
            elif name.endswith("bias"):
                p.copy_(u(p.shape, 0.1))
            else:
                p.copy_(u(p.shape, (0.3 if film else 1.0) / p[0].numel() ** 0.5))


def make_inputs(gen):
    images = {}
    for v in ref.VIEWS:
        rgb = torch.rand((3, IMAGE, IMAGE), generator=gen)
        images[f"image.{v}"] = bf16_exact((rgb - CLIP_MEAN[:, None, None]) / CLIP_STD[:, None, None])
    state = torch.zeros(MAX_DIM)
    state[:STATE_DIM] = torch.rand(STATE_DIM, generator=gen) * 2.4 - 1.2  # bounds_99 space, a little past ±1
    ids = torch.full((PROMPT_LEN,), PAD_ID, dtype=torch.int64)
    ids[:PROMPT_VALID] = torch.randint(0, PAD_ID, (PROMPT_VALID,), generator=gen)
    mask = (torch.arange(PROMPT_LEN) < PROMPT_VALID).to(torch.int64)
    noise = bf16_exact(torch.randn((CHUNK, MAX_DIM), generator=gen))
    return {**images, "image_mask": torch.tensor(IMAGE_MASK, dtype=torch.int64), "state": bf16_exact(state),
            "prompt.ids": ids, "prompt.mask": mask, "noise": noise}


def run(policy, inputs, schedule_dtype=None):
    pv = torch.stack([ref.patchify(inputs[f"image.{v}"], VISION) for v in ref.VIEWS])
    out = ref.sample_actions(policy, pv, inputs["image_mask"], inputs["prompt.ids"], inputs["prompt.mask"],
                             inputs["state"], inputs["noise"], schedule_dtype)
    out["pixel_values"] = pv
    return out


def outputs_of(out):
    pre = out["prefix"]
    o = {"actions": out["actions"].float(), "velocity.0": out["velocities"][0].float(),
         "image_tokens": pre["image_tokens"].reshape(-1, pre["image_tokens"].shape[-1]).float(),
         "prefix.positions": pre["positions"], "suffix.positions": out["suffix_positions"],
         "prefix.valid": pre["pad"].to(torch.int64), "pixel_values": out["pixel_values"],
         "times": torch.tensor(out["times"], dtype=torch.float32)}
    for i, (k, v) in enumerate(pre["kv"]):
        o[f"prefix.k.{i}"] = k.reshape(k.shape[0], -1)
        o[f"prefix.v.{i}"] = v.reshape(v.shape[0], -1)
    return {k: v.contiguous() for k, v in o.items()}


def check_vlm_against_hf(policy, prefix):
    """The reference's own joint forward, VLM stream alone, against HF's Qwen2_5_VLModel.forward
    on the same prefix: M-RoPE with the 1D positions in all three sections and rope_theta set to
    LingBot's 10,000 is LingBot's 1D RoPE, and a 4D additive mask is LingBot's block mask. The
    hidden states and HF's cached (post-RoPE) K/V must agree."""
    from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VLRotaryEmbedding

    vlm = copy.deepcopy(policy.vlm)
    vlm.config.rope_theta = ref.ROPE_THETA
    vlm.rotary_emb = Qwen2_5_VLRotaryEmbedding(vlm.config)
    P = prefix["pad"].shape[0]
    mask = ref.block_mask(prefix["pad"], torch.zeros(P, dtype=torch.long))
    additive = torch.where(mask, 0.0, torch.finfo(torch.float32).min)[None, None]
    with torch.no_grad():
        hf = vlm(inputs_embeds=prefix["embs"][None], attention_mask=additive,
                 position_ids=prefix["positions"][None, None].expand(3, 1, P), use_cache=True, return_dict=True)
        mine, _, kv = ref.joint_layers(policy, prefix["embs"], None, None, prefix["positions"], mask)
    worst = (hf.last_hidden_state[0] - mine).abs().max().item()
    for i, (k, v) in enumerate(kv):
        hk = hf.past_key_values.key_cache[i][0].transpose(0, 1)
        hv = hf.past_key_values.value_cache[i][0].transpose(0, 1)
        worst = max(worst, (hk - k).abs().max().item(), (hv - v).abs().max().item())
    print(f"VLM stream vs HF's Qwen2_5_VLModel (θ = 1e4, 1D positions): max |Δ| {worst:.3e}")
    assert worst < 1e-5


def policy_config():
    return {
        "type": "pi0",
        "n_obs_steps": 1,
        "chunk_size": CHUNK,
        "n_action_steps": CHUNK,
        "max_state_dim": MAX_DIM,
        "max_action_dim": MAX_DIM,
        "action_dim": ACTION_DIM,
        "resize_imgs_with_padding": [IMAGE, IMAGE],
        "empty_cameras": 0,
        "tokenizer_max_length": PROMPT_LEN,
        "proj_width": EXPERT["hidden_size"],
        "num_steps": STEPS,
        "use_cache": True,
        "attention_implementation": "eager",
        "freeze_vision_encoder": False,
        "train_expert_only": False,
        "train_state_proj": True,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
        "input_features": {
            "observation.images.cam_high": {"type": "VISUAL", "shape": [3, IMAGE, IMAGE]},
            "observation.images.cam_left_wrist": {"type": "VISUAL", "shape": [3, IMAGE, IMAGE]},
            "observation.images.cam_right_wrist": {"type": "VISUAL", "shape": [3, IMAGE, IMAGE]},
            "observation.state": {"type": "STATE", "shape": [STATE_DIM]},
        },
        "output_features": {"action": {"type": "ACTION", "shape": [ACTION_DIM]}},
        # Set by LingBot's trainer (build_foundation_model / the yaml), read by its modeling code.
        "tokenizer_path": "qwen2_5_vl",
        "vocab_size": TEXT["vocab_size"],
        "use_lm_head": False,
        "adanorm_time": True,
        "old_adanorm": True,
        "split_gate_liner": False,
        "nosplit_gate_liner": False,
        "separate_time_proj": False,
        "final_norm_adanorm": False,
        "norm_qkv": False,
        "enable_expert_vision": False,
        "expert_vision_type": None,
        "align_params": {},
        "loss_type": "L1_fm",
        "vlm_causal": False,
        "qwenvl_bos": False,
        "norm_type": "bounds_99_woclip",
        # Hard-coded in the real model (QwenvlWithExpertConfig): given here for the tiny one.
        "qwen_expert_config": EXPERT,
    }


def reference_json(dtype):
    hd = TEXT["hidden_size"] // TEXT["num_attention_heads"]
    tokens = (IMAGE // VISION["patch_size"] // VISION["spatial_merge_size"]) ** 2
    return {
        "family": "lingbot", "source": SOURCE, "dtype": dtype,
        "vlm": {"width": TEXT["hidden_size"], "layers": TEXT["num_hidden_layers"], "heads": TEXT["num_attention_heads"],
                "kv_heads": TEXT["num_key_value_heads"], "head_dim": hd, "mlp": TEXT["intermediate_size"],
                "vocab": TEXT["vocab_size"], "rms_eps": 1e-6, "qkv_bias": True},
        "expert": {"width": EXPERT["hidden_size"], "layers": EXPERT["num_hidden_layers"],
                   "heads": EXPERT["num_attention_heads"], "kv_heads": EXPERT["num_key_value_heads"],
                   "head_dim": EXPERT["head_dim"], "mlp": EXPERT["intermediate_size"], "rms_eps": 1e-6,
                   "qkv_bias": True, "norms": "(1 + gamma(c)) * (w * xhat) + beta(c), gamma/beta Linear(width, width)",
                   "final_norm": "plain RMSNorm"},
        "vision": {"depth": VISION["depth"], "width": VISION["hidden_size"], "heads": VISION["num_heads"],
                   "head_dim": VISION["hidden_size"] // VISION["num_heads"], "mlp": VISION["intermediate_size"],
                   "patch": VISION["patch_size"], "temporal_patch": VISION["temporal_patch_size"],
                   "merge": VISION["spatial_merge_size"], "window_px": VISION["window_size"],
                   "fullatt_blocks": VISION["fullatt_block_indexes"], "out": VISION["out_hidden_size"],
                   "image": IMAGE, "patches_per_view": (IMAGE // VISION["patch_size"]) ** 2,
                   "patch_values": 3 * VISION["temporal_patch_size"] * VISION["patch_size"] ** 2,
                   "tokens_per_view": tokens},
        "views": list(ref.VIEWS), "image_mask": IMAGE_MASK,
        "prompt": {"length": PROMPT_LEN, "valid": PROMPT_VALID, "pad_id": PAD_ID},
        "state_dim": STATE_DIM, "action_dim": ACTION_DIM, "max_state_dim": MAX_DIM, "max_action_dim": MAX_DIM,
        "chunk": CHUNK, "num_steps": STEPS,
        "time": {"width": EXPERT["hidden_size"], "min_period": ref.MIN_PERIOD, "max_period": ref.MAX_PERIOD,
                 "order": "sin, cos"},
        "rope": {"kind": "1d half-split", "theta": ref.ROPE_THETA, "positions": "cumsum(valid) - 1, prefix then suffix"},
        "prefix_len": len(ref.VIEWS) * tokens + PROMPT_LEN, "suffix_len": 1 + CHUNK,
        "suffix": "[state token (own block) ; chunk action tokens (one block)]",
        "flow": "x_t = t*noise + (1-t)*a; t from 1, dt = -1/num_steps, x += dt*v",
    }


def write_checkpoint(d, policy, dtype, config, reference):
    """model.safetensors, config.json, qwen2_5_vl/config.json and flashvla_reference.json."""
    os.makedirs(os.path.join(d, "qwen2_5_vl"), exist_ok=True)
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, os.path.join(d, "model.safetensors"),
              metadata={"format": "pt"})
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    qdir = os.path.join(d, "qwen2_5_vl")
    policy.model.qwenvl_with_expert.qwenvl.config.save_pretrained(qdir)
    with open(os.path.join(qdir, "config.json")) as f:
        qc = json.load(f)
    # As the released Qwen2.5-VL-3B-Instruct file writes them (HF rewrites "mrope" to "default"
    # on load and records a private flag).
    qc.pop("_attn_implementation_autoset", None)
    qc["rope_scaling"] = dict(TEXT["rope_scaling"])
    qc["architectures"] = ["Qwen2_5_VLForConditionalGeneration"]
    qc["torch_dtype"] = dtype
    with open(os.path.join(qdir, "config.json"), "w") as f:
        json.dump(qc, f, indent=2, sort_keys=True)
    with open(os.path.join(d, "flashvla_reference.json"), "w") as f:
        json.dump(reference, f, indent=1)


def listing(d):
    return ", ".join(f"{n} {os.path.getsize(os.path.join(d, n)) // 1024} KB"
                     for n in sorted(os.listdir(d)) if os.path.isfile(os.path.join(d, n)))


def write(d, policy, inputs, out, dtype):
    write_checkpoint(d, policy, dtype, policy_config(), reference_json(dtype))
    save_file(inputs, os.path.join(d, "inputs.safetensors"))
    meta = {"generator": "tools/make_lingbot_fixtures.py", "reference": "tools/lingbot_reference.py", "source": SOURCE,
            "transformers": transformers.__version__, "torch": torch.__version__, "dtype": dtype, "dt": repr(out["dt"])}
    save_file(outputs_of(out), os.path.join(d, "outputs.safetensors"), metadata=meta)
    print(f"wrote {d}: {listing(d)}")


def lingbot_tiny():
    assert transformers.__version__ == "4.51.3", f"want transformers 4.51.3, have {transformers.__version__}"
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2029)
    policy = ref.LingbotPolicy(TEXT, VISION, EXPERT, CHUNK, MAX_DIM, MAX_DIM, STEPS).eval()
    randomize(policy, gen)
    inputs = make_inputs(gen)
    out = run(policy, inputs)
    a = out["actions"]

    # Sanity checks.
    assert torch.isfinite(a).all()
    size = a.abs().mean().item()
    moved = (a - inputs["noise"]).abs().mean().item()
    print(f"actions: mean |a| {size:.3f}, mean |a - noise| {moved:.3f}, times {out['times']}")
    assert size > 0.1 and moved > 0.1

    film = copy.deepcopy(policy)
    with torch.no_grad():
        film.expert.layers[0].input_layernorm.gamma.weight[3, 20] += 0.5  # column 20: a cosine (sines of t on the 0.1 grid can vanish)
    d_film = (run(film, inputs)["actions"] - a).abs().max().item()
    print(f"one gamma weight +0.5: max |Δactions| {d_film:.3e}")
    assert d_film > 1e-4

    other = dict(inputs)
    other["image.right_wrist_0_rgb"] = bf16_exact(torch.randn((3, IMAGE, IMAGE), generator=gen))
    d_mask = (run(policy, other)["actions"] - a).abs().max().item()
    print(f"masked view's pixels changed: max |Δactions| {d_mask:.3e}")
    assert d_mask == 0.0
    d_unmask = run(policy, {**other, "image_mask": torch.tensor([1, 1, 1])})["actions"]
    print(f"(the same view unmasked moves them by {(d_unmask - a).abs().max().item():.3e})")

    check_vlm_against_hf(policy, out["prefix"])

    t = torch.tensor(0.37)
    vj = ref.joint_velocity(policy, out["prefix"], inputs["state"], inputs["noise"], t)
    vc, _ = ref.velocity(policy, out["prefix"], inputs["state"], inputs["noise"], t)
    print(f"cached prefix + expert pass vs one joint pass: max |Δv| {(vj - vc).abs().max().item():.3e}")
    assert (vj - vc).abs().max().item() < 1e-5

    policy16 = copy.deepcopy(policy).to(torch.bfloat16)
    out16 = run(policy16, inputs)
    d16 = (out16["actions"].float() - a).abs().max().item()
    print(f"bf16 vs f32 actions: max |Δ| {d16:.3e}; bf16 times {out16['times']}, dt {out16['dt']}")
    # Most of that is LingBot's bf16 time schedule, not bf16 arithmetic: t = 0.8984375 for 0.9
    # turns the 4e-3-period sinusoid by 2π/4e-3 · 0.0016 ≈ 2.5 rad. Against the f32 policy on
    # the same (bf16-rounded) schedule:
    a_sched = run(policy, inputs, schedule_dtype=torch.bfloat16)["actions"]
    d16s = (out16["actions"].float() - a_sched).abs().max().item()
    print(f"bf16 vs f32 on the bf16 schedule: max |Δ| {d16s:.3e} (mean {(out16['actions'].float() - a_sched).abs().mean().item():.3e})")
    assert d16s < 5e-2

    write(os.path.join(OUT, "lingbot_tiny"), policy, inputs, out, "float32")
    write(os.path.join(OUT, "lingbot_tiny_bf16"), policy16, inputs, out16, "bfloat16")
    keys = list(policy.state_dict())
    print(f"{len(keys)} tensors")


# ---------------------------------------------------------------------------------------------
# FlashVLA streaming on LingBot (the `lingbot_flashvla` job); see the docstring.

FV_SLOTS, FV_CHUNK = 3, 4  # N slots of C actions


def stream_times(k, n):
    """Tick k's slot times and real-slot count: cold (k + 1 < N) slot i < real at
    (N − real + 1 + i)/N, the padded ones at 1; steady slot i at (i + 1)/N."""
    real = min(k + 1, n)
    if real < n:
        return [(n - real + 1 + i) / n if i < real else 1.0 for i in range(n)], real
    return [(i + 1) / n for i in range(n)], real


def stream_mask(prefix_pad, n, c, real):
    """[1 + N·C, P + 1 + N·C]: everyone sees the valid prefix; the state token sees itself; a
    buffer token of slot j sees the state and every token of the real slots 0..j. Tokens of padded
    slots (j >= real) are keys for no one; as queries they follow the same rule (their rows are
    never read)."""
    S = 1 + n * c
    slot = torch.arange(n * c) // c
    own = torch.zeros(S, S, dtype=torch.bool)
    own[:, 0] = True
    own[1:, 1:] = (slot[None, :] <= slot[:, None]) & (slot[None, :] < real)
    own[0, 1:] = False
    return torch.cat([prefix_pad[None, :].expand(S, -1), own], dim=1)


def stream_velocity(policy, prefix, state, x, t_tok, n, real):
    """One expert pass over [state token ; N·C buffer tokens], per-token time; returns v
    [N·C, max_action_dim] (the buffer rows only) in the policy's dtype. x and state are cast to
    the policy's dtype; the time embedding is computed from the f32 t_tok and then cast."""
    m = policy.model
    w = m.action_in_proj.out_features
    emb = torch.stack([ref.sinusoidal(t, w) for t in t_tok]).to(policy.dtype)  # [N·C, W], each token its f32 t
    act = m.action_in_proj(x.to(policy.dtype))
    fused = m.action_time_mlp_out(F.silu(m.action_time_mlp_in(torch.cat([act, emb], -1))))
    suffix = torch.cat([m.state_proj(state.to(policy.dtype))[None], fused])
    cond = torch.cat([emb[:1], emb])  # the state token is conditioned on slot 0's t
    pos = prefix["pad"].long().sum() + torch.arange(suffix.shape[0])  # state at P_valid, token i at P_valid + 1 + i
    mask = stream_mask(prefix["pad"], n, x.shape[0] // n, real)
    _, out, _ = ref.joint_layers(policy, None, suffix, cond, pos, mask, cache=prefix["kv"])
    return m.action_out_proj(out[1:])


@torch.no_grad()
def stream(policy, prefix, state, noise0, fresh, n):
    """`len(fresh)` ticks from a reset whose slot 0 holds `noise0`, as tools/make_lerobot_fixtures.py's
    `_stream`. Returns every tick's v (f32) and the popped chunks (None while cold). x stays f32
    between ticks and the update is x − v/N with v cast to f32, whatever the policy's dtype."""
    c, a = noise0.shape
    x = torch.zeros(n * c, a)
    x[:c] = noise0
    vs, chunks = [], []
    for k in range(fresh.shape[0]):
        t_slot, real = stream_times(k, n)
        t_tok = torch.tensor([t_slot[i // c] for i in range(n * c)], dtype=torch.float32)
        v = stream_velocity(policy, prefix, state, x, t_tok, n, real).float()
        vs.append(v.clone())
        x = x - v / n
        if real < n:
            x[(real + 1) * c:] = 0
            x[real * c:(real + 1) * c] = fresh[k]
            chunks.append(None)
        else:
            chunks.append(x[:c].clone())
            nxt = torch.zeros_like(x)
            nxt[:(n - 1) * c] = x[c:]
            nxt[(n - 1) * c:] = fresh[k]
            x = nxt
    return vs, chunks


def flashvla_config():
    c = policy_config()
    c["chunk_size"] = FV_CHUNK
    c["n_action_steps"] = FV_CHUNK
    c["num_buffer_slots"] = FV_SLOTS
    c["cold_start_mode"] = "zero_delta"
    return c


def flashvla_reference_json(ticks, dtype="float32"):
    n, c = FV_SLOTS, FV_CHUNK
    r = reference_json(dtype)
    r["chunk"] = c
    r["suffix_len"] = 1 + n * c
    r["suffix"] = "[state token ; N*C buffer tokens, chunk-wise causal over the real slots]"
    r["stream"] = {
        "num_slots": n, "chunk_size": c, "ticks": ticks, "cold_start_mode": "zero_delta",
        "times": "cold (real < N): slot i < real at (N - real + 1 + i)/N, padded slots 1.0; steady: (i + 1)/N",
        "state_token": "state_proj(state), FiLM-conditioned on slot 0's t",
        "mask": "state sees valid prefix + itself; slot j sees valid prefix, state, real slots 0..j; "
                "padded slots are keys for no one",
        "positions": "state at P_valid, buffer token i at P_valid + 1 + i",
        "update": "x -= v/N; cold: slots > real zeroed, slot real <- fresh[k]; "
                  "steady: pop slot 0, shift left, last slot <- fresh[k]",
        "chunks_from_tick": n - 1,
    }
    if dtype != "float32":
        r["stream"]["time_dtype"] = "float32"
        r["stream"]["precision"] = (
            "policy in " + dtype + " (weights, activations; q/k/v f32 for RoPE and attention, norms normalise "
            "in f32); slot times t and the step 1/N exact f32, the time embedding computed from the f32 t then "
            "cast to " + dtype + "; x kept f32 between ticks (cast to " + dtype + " at action_in_proj), "
            "x -= float32(v)/N")
    return r


def write_stream(d, policy, dtype, job, inputs, fresh, vs, chunks, ticks):
    n, c = FV_SLOTS, FV_CHUNK
    popped = [k for k, ch in enumerate(chunks) if ch is not None]
    write_checkpoint(d, policy, dtype, flashvla_config(), flashvla_reference_json(ticks, dtype))
    save_file(inputs, os.path.join(d, "inputs.safetensors"))
    out = {"noise.fresh": fresh.contiguous()}
    for k, v in enumerate(vs):
        out[f"tick.{k}.v"] = v.float().contiguous()
    for k in popped:
        out[f"tick.{k}.action"] = chunks[k][:, :ACTION_DIM].float().contiguous()
    meta = {"generator": "tools/make_lingbot_fixtures.py", "job": job,
            "reference": "tools/lingbot_reference.py", "source": SOURCE, "transformers": transformers.__version__,
            "torch": torch.__version__, "dtype": dtype, "slots": str(n), "chunk": str(c), "ticks": str(ticks)}
    if dtype != "float32":
        meta["time_dtype"] = "float32"
    save_file(out, os.path.join(d, "outputs.safetensors"), metadata=meta)
    print(f"wrote {d}: {listing(d)}; {ticks} ticks, chunks at {popped}")


def lingbot_flashvla():
    assert transformers.__version__ == "4.51.3", f"want transformers 4.51.3, have {transformers.__version__}"
    n, c = FV_SLOTS, FV_CHUNK
    ticks = n + 1
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2030)
    policy = ref.LingbotPolicy(TEXT, VISION, EXPERT, c, MAX_DIM, MAX_DIM, STEPS).eval()
    randomize(policy, gen)
    inputs = make_inputs(gen)
    noise0 = bf16_exact(torch.randn((c, MAX_DIM), generator=gen))
    fresh = bf16_exact(torch.randn((ticks, c, MAX_DIM), generator=gen))
    inputs["noise"] = noise0

    def prefix_of(pol, inp):
        pv = torch.stack([ref.patchify(inp[f"image.{v}"], VISION) for v in ref.VIEWS])
        with torch.no_grad():
            return ref.prefix_pass(pol, pv.to(pol.dtype), inp["image_mask"], inp["prompt.ids"], inp["prompt.mask"])

    prefix = prefix_of(policy, inputs)
    vs, chunks = stream(policy, prefix, inputs["state"], noise0, fresh, n)
    popped = [k for k, ch in enumerate(chunks) if ch is not None]
    assert popped == list(range(n - 1, ticks))

    # Sanity checks.
    assert all(torch.isfinite(v).all() for v in vs)
    acts = torch.stack([chunks[k][:, :ACTION_DIM] for k in popped])
    print(f"stream: chunks at ticks {popped}, mean |a| {acts.abs().mean().item():.3f}, "
          f"mean |v| {torch.stack(vs).abs().mean().item():.3f}")
    assert acts.abs().mean().item() > 0.1

    # Slot 0 only sees itself and the state, at slot 0's t: it is the isolated pass over C tokens.
    # The other slots see the slots before them: they are not.
    x = torch.zeros(n * c, MAX_DIM)
    x[:c] = noise0
    with torch.no_grad():
        worst_same, worst_diff = 0.0, []
        # Tick 1 (cold, 2 real slots): replay the buffer of tick 1 from tick 0's update.
        x1 = x - vs[0] / n
        x1[2 * c:] = 0
        x1[c:2 * c] = fresh[0]
        for k, xb in ((0, x), (1, x1)):
            t_slot, real = stream_times(k, n)
            for j in range(real):
                v_iso, _ = ref.velocity(policy, prefix, inputs["state"], xb[j * c:(j + 1) * c],
                                        torch.tensor(t_slot[j], dtype=torch.float32))
                d = (vs[k][j * c:(j + 1) * c] - v_iso).abs().max().item()
                if j == 0:
                    worst_same = max(worst_same, d)
                else:
                    worst_diff.append(d)
    print(f"slot 0 vs the isolated C-token pass at its t (ticks 0, 1): max |Δv| {worst_same:.3e}; "
          f"tick 1 slot 1 vs its isolated pass: max |Δv| {worst_diff[0]:.3e}")
    assert worst_same < 1e-5 and min(worst_diff) > 1e-3

    # Every chunk runs through t = 1, (N−1)/N, …, 1/N. The first one (noise0, slot 0 throughout)
    # sees no other slot: it is isolated decoding of noise0 on that schedule (x −= v/N). The
    # second (fresh[0]) saw slot 0 on the way: it is not isolated decoding of fresh[0].
    def isolated(pol, pre, noise):
        """x f32 between steps, the pass in the policy's dtype at the f32 t, x −= f32(v)/N."""
        xi = noise.clone()
        with torch.no_grad():
            for i in range(n):
                v_iso, _ = ref.velocity(pol, pre, inputs["state"].to(pol.dtype), xi.to(pol.dtype),
                                        torch.tensor((n - i) / n, dtype=torch.float32))
                xi = xi - v_iso.float() / n
        return xi

    d_first = (isolated(policy, prefix, noise0)[:, :ACTION_DIM] - chunks[n - 1][:, :ACTION_DIM]).abs().max().item()
    d_second = (isolated(policy, prefix, fresh[0])[:, :ACTION_DIM] - chunks[n][:, :ACTION_DIM]).abs().max().item()
    print(f"first chunk vs isolated {n}-step decoding of noise0: max |Δ| {d_first:.3e}; second chunk vs "
          f"isolated decoding of fresh[0]: max |Δ| {d_second:.3e} (it saw slot 0)")
    assert d_first < 1e-5 and d_second > 1e-3

    # Padded slots are invisible: junk in them at tick 0 leaves the real slot's v unchanged.
    junk = x.clone()
    junk[c:] = torch.randn((n - 1) * c, MAX_DIM, generator=gen)
    t_slot, real = stream_times(0, n)
    t_tok = torch.tensor([t_slot[i // c] for i in range(n * c)], dtype=torch.float32)
    with torch.no_grad():
        vj = stream_velocity(policy, prefix, inputs["state"], junk, t_tok, n, real)
    d_pad = (vj[:c] - vs[0][:c]).abs().max().item()
    print(f"junk in the padded slots at tick 0: max |Δv| of slot 0 {d_pad:.3e}")
    assert d_pad == 0.0

    # Causality: a later slot's noise never changes an earlier popped chunk.
    for j in (ticks - 1, 1):
        f2 = fresh.clone()
        f2[j] = torch.randn((c, MAX_DIM), generator=gen)
        vs2, ch2 = stream(policy, prefix, inputs["state"], noise0, f2, n)
        d_pop = max((ch2[k] - chunks[k]).abs().max().item() for k in popped)
        d_v = max((a - b).abs().max().item() for a, b in zip(vs2, vs))
        print(f"fresh[{j}] changed: popped chunks max |Δ| {d_pop:.3e} (velocities move by {d_v:.3e})")
        assert d_pop == 0.0 and (j == ticks - 1 or d_v > 1e-3)
    # ...while an earlier one does change later chunks.
    _, ch3 = stream(policy, prefix, inputs["state"], torch.randn((c, MAX_DIM), generator=gen), fresh, n)
    d_later = (ch3[n] - chunks[n]).abs().max().item()
    print(f"noise0 changed: the chunk popped at tick {n} (from fresh[0]) moves by {d_later:.3e}")
    assert d_later > 1e-3

    # The state token matters.
    state2 = inputs["state"].clone()
    state2[:STATE_DIM] = bf16_exact(torch.rand(STATE_DIM, generator=gen) * 2.4 - 1.2)
    _, ch4 = stream(policy, prefix, state2, noise0, fresh, n)
    d_state = max((ch4[k] - chunks[k]).abs().max().item() for k in popped)
    print(f"state changed: popped chunks max |Δ| {d_state:.3e}")
    assert d_state > 1e-3

    # The bf16 stream: the same policy `.to(bf16)` as lingbot_tiny_bf16's, the same inputs and
    # fresh noise, but the slot times and 1/N exact f32 and x f32 between ticks (see the docstring).
    policy16 = copy.deepcopy(policy).to(torch.bfloat16)
    prefix16 = prefix_of(policy16, inputs)
    vs16, chunks16 = stream(policy16, prefix16, inputs["state"], noise0, fresh, n)
    assert [k for k, ch in enumerate(chunks16) if ch is not None] == popped
    assert all(torch.isfinite(v).all() for v in vs16)
    worst_v16 = worst_a16 = 0.0
    for k in range(ticks):
        dv = (vs16[k] - vs[k]).abs()
        line = f"bf16 stream vs f32, tick {k}: max |Δv| {dv.max().item():.3e} (mean {dv.mean().item():.3e})"
        worst_v16 = max(worst_v16, dv.max().item())
        if chunks[k] is not None:
            da = (chunks16[k][:, :ACTION_DIM] - chunks[k][:, :ACTION_DIM]).abs()
            line += f", max |Δaction| {da.max().item():.3e} (mean {da.mean().item():.3e})"
            worst_a16 = max(worst_a16, da.max().item())
        print(line)
    assert worst_v16 < 5e-2 and worst_a16 < 2e-2
    # As in f32: tick 0's slot 0 (t = 1) is the isolated bf16 C-token pass, and the first chunk the
    # isolated bf16 decoding of noise0 on the same f32 schedule (x f32 between steps).
    with torch.no_grad():
        v_iso16, _ = ref.velocity(policy16, prefix16, inputs["state"].to(torch.bfloat16), noise0.to(torch.bfloat16),
                                  torch.tensor(stream_times(0, n)[0][0], dtype=torch.float32))
    d_slot16 = (vs16[0][:c] - v_iso16.float()).abs().max().item()
    d_first16 = (isolated(policy16, prefix16, noise0)[:, :ACTION_DIM] - chunks16[n - 1][:, :ACTION_DIM]).abs().max().item()
    print(f"bf16: tick 0 slot 0 vs the isolated bf16 C-token pass: max |Δv| {d_slot16:.3e}; first chunk vs "
          f"isolated bf16 decoding of noise0: max |Δ| {d_first16:.3e}")
    assert d_slot16 < 1e-2 and d_first16 < 1e-2

    write_stream(os.path.join(OUT, "lingbot_flashvla_tiny"), policy, "float32", "lingbot_flashvla",
                 inputs, fresh, vs, chunks, ticks)
    write_stream(os.path.join(OUT, "lingbot_flashvla_tiny_bf16"), policy16, "bfloat16", "lingbot_flashvla",
                 inputs, fresh, vs16, chunks16, ticks)


JOBS = {"lingbot_tiny": lingbot_tiny, "lingbot_flashvla": lingbot_flashvla}


def main():
    for what in sys.argv[1:] or list(JOBS):
        JOBS[what]()


if __name__ == "__main__":
    main()
