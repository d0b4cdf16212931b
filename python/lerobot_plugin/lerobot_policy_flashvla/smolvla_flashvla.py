"""SmolVLA-FlashVLA in PyTorch, built on LeRobot 0.6.1's own `SmolVLAPolicy`: FlashVLA's additions
to SmolVLA, its multi-buffer training objective and its streaming tick.

- `install_film` adds what FlashVLA adds to SmolVLA (`use_adarms_time_cond`): `time_mlp_in/out`
  and a zero-initialised FiLM `dense` in every expert norm, y = rms(x)·w·(1 + scale) + shift.
- `prefix`, `embed`, `expert` and `tick_velocity` (one streaming tick as an inference call over
  LeRobot's KV cache) are what `objective.py` needs of a family; `flashvla_loss` and
  `packed_velocity` are its objective and packed forward over SmolVLA.
- `load_checkpoint` / `save_checkpoint` read and write the layout flashvla streams: LeRobot's
  SmolVLA checkpoint with `type: smolvla-flashvla` and the buffer settings.

The plugin's training side (`trainable.py`) and `train/` (the shipped Meta-World checkpoints) both
train with `flashvla_loss`; the shipped checkpoints were trained with `BatchDraws`.
"""

import json
import os
import shutil
import sys
import tempfile
import types

import torch
import torch.nn.functional as F

from . import objective, packing

# What FlashVLA adds to LeRobot's SmolVLA config.json (read by flashvla; stripped before LeRobot's
# own config class parses the file).
FLASHVLA_FIELDS = ("num_buffer_slots", "cold_start_mode", "use_adarms_time_cond", "chunk_causal")
COLD_START_MODES = ("zero_delta", "current_state")


def patch_processor(vocab_size):
    """SmolVLA reads two special-token ids off the VLM's processor and nothing else; a local VLM
    folder without processor files gets the ids of the vocabulary's top two tokens (where the
    project's tiny tokenizers reserve them). A VLM with processor files keeps LeRobot's path."""
    import transformers

    if getattr(transformers.AutoProcessor.from_pretrained, "_flashvla", False):
        return
    original = transformers.AutoProcessor.from_pretrained

    def from_pretrained(name, *a, **k):
        if os.path.isdir(name) and not any(
                os.path.exists(os.path.join(name, f)) for f in ("processor_config.json", "preprocessor_config.json")):
            return types.SimpleNamespace(tokenizer=types.SimpleNamespace(
                fake_image_token_id=vocab_size - 2, global_image_token_id=vocab_size - 1))
        return original(name, *a, **k)

    from_pretrained._flashvla = True
    transformers.AutoProcessor.from_pretrained = from_pretrained


# ---------------------------------------------------------------------------------------------
# FlashVLA's FiLM time conditioning for SmolVLA.


class FiLMNorm(torch.nn.Module):
    """SmolVLA-FlashVLA's expert norm: the pretrained RMSNorm (`weight`) followed by FiLM from the
    per-token time condition, y = rms(x)·w·(1 + scale) + shift, [scale, shift] = dense(cond), no
    gate. `dense` starts at zero, so a fresh install leaves the stock policy unchanged. The
    condition is set on the shared `state` before each expert pass."""

    def __init__(self, base, state):
        super().__init__()
        self.weight = base.weight
        self.eps = getattr(base, "variance_epsilon", getattr(base, "eps", 1e-6))
        self.base = [base]  # not a submodule: its weight is this module's `weight`
        width = base.weight.shape[0]
        self.dense = torch.nn.Linear(width, 2 * width)
        torch.nn.init.zeros_(self.dense.weight)
        torch.nn.init.zeros_(self.dense.bias)
        self.state = state

    def forward(self, x):
        y = self.base[0](x)
        scale, shift = self.dense(self.state["cond"]).chunk(2, dim=-1)
        return (y.float() * (1 + scale.float()) + shift.float()).to(y.dtype)


def install_film(policy):
    """Adds `time_mlp_in/out` (LeRobot's Linear init) and a FiLM `dense` to every expert norm
    (both per-layer norms and the final one), under the names flashvla reads. Returns the shared
    condition slot."""
    m = policy.model
    w = m.vlm_with_expert.expert_hidden_size
    state = {"cond": None}
    m.time_mlp_in = torch.nn.Linear(w, w)
    m.time_mlp_out = torch.nn.Linear(w, w)
    ex = m.vlm_with_expert.lm_expert
    for layer in ex.layers:
        layer.input_layernorm = FiLMNorm(layer.input_layernorm, state)
        layer.post_attention_layernorm = FiLMNorm(layer.post_attention_layernorm, state)
    ex.norm = FiLMNorm(ex.norm, state)
    policy.film_state = state
    return state


def embed(policy, x, t_tok, keep):
    """The suffix embedding of a buffer with per-token times: SmolVLA's own action/time MLP (the
    concat path) and the FiLM condition, both zeroed on pads. The condition is set on the FiLM
    norms' shared slot (returned None: `expert` needs nothing more)."""
    from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

    m, cfg = policy.model, policy.config
    b, t, _ = x.shape
    width = m.vlm_with_expert.expert_hidden_size
    emb = create_sinusoidal_pos_embedding(t_tok.reshape(-1), width, cfg.min_period, cfg.max_period, device=x.device)
    emb = emb.to(x.dtype).reshape(b, t, width)
    tokens = m.action_time_mlp_out(F.silu(m.action_time_mlp_in(torch.cat([m.action_in_proj(x), emb], dim=2)))) * keep
    policy.film_state["cond"] = F.silu(m.time_mlp_out(F.silu(m.time_mlp_in(emb)))) * keep
    return tokens, None


def prefix(policy, batch):
    """SmolVLA's prefix: images, language, the state token (its block mark 1)."""
    images, img_masks = policy.prepare_images(batch)
    state = policy.prepare_state(batch)
    return policy.model.embed_prefix(images, img_masks, batch["observation.language.tokens"],
                                     batch["observation.language.attention_mask"], state=state)


def expert(policy, prefix_embs, suffix, cond, mask, pos):
    """The VLM and the expert over [prefix ; suffix] under the boolean mask; the suffix velocity."""
    m = policy.model
    (_, out), _ = m.vlm_with_expert.forward(attention_mask=mask, position_ids=pos, past_key_values=None,
                                            inputs_embeds=[prefix_embs, suffix], use_cache=False)
    return m.action_out_proj(out.to(torch.float32))


@torch.no_grad()
def encode(policy, batch):
    """The observation's prefix, prefilled into LeRobot's KV cache: what every tick on it reuses."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    m = policy.model
    prefix_embs, prefix_pad, prefix_marks = prefix(policy, batch)
    pre2d = make_att_2d_masks(prefix_pad, prefix_marks)
    _, past = m.vlm_with_expert.forward(attention_mask=pre2d, position_ids=torch.cumsum(prefix_pad, 1) - 1,
                                        past_key_values=None, inputs_embeds=[prefix_embs, None], use_cache=True)
    return prefix_pad, prefix_marks, past


@torch.no_grad()
def tick_velocity(policy, batch, n, c, x, real, chunk_causal=True, encoded=None):
    """One streaming tick as an inference call: LeRobot's prefill into its KV cache (or `encoded`,
    from `encode`), then one expert pass over the buffer `x` [N·C, A] with `real` real slots at
    their inference times, under the chunk-wise causal mask (block-diagonal for the ablation)."""
    m, cfg = policy.model, policy.config
    prefix_pad, prefix_marks, past = encoded or encode(policy, batch)
    t, tok_real = objective.tick_inputs(n, c, real)
    keep = tok_real.to(torch.float32)[None, :, None]
    suffix, _ = embed(policy, x[None], t, keep)
    full = packing.inference_mask(prefix_pad.numpy(), prefix_marks.numpy(), n, c, real, chunk_causal)
    p = prefix_pad.shape[1]
    pos = prefix_pad.sum(-1)[:, None] + torch.cumsum(tok_real[None].long(), dim=1) - 1
    out, _ = m.vlm_with_expert.forward(attention_mask=torch.from_numpy(full[:, p:]), position_ids=pos,
                                       past_key_values=past, inputs_embeds=[None, suffix], use_cache=cfg.use_cache)
    return m.action_out_proj(out[1].to(torch.float32))[0]


# The objective and the stream over this family (train/ and the plugin train with this loss).
_SELF = sys.modules[__name__]
BatchDraws, KeyedDraws, TorchStream = objective.BatchDraws, objective.KeyedDraws, objective.TorchStream


def flashvla_loss(policy, batch, n, c, draws, chunk_causal=True, reduction="mean"):
    """`objective.flashvla_loss` for SmolVLA."""
    return objective.flashvla_loss(_SELF, policy, batch, n, c, draws, chunk_causal, reduction)


def packed_velocity(policy, batch, n, c, x, chunk_causal=True):
    """`objective.packed_velocity` for SmolVLA."""
    return objective.packed_velocity(_SELF, policy, batch, n, c, x, chunk_causal)


# ---------------------------------------------------------------------------------------------
# Checkpoints: LeRobot's SmolVLA layout, plus FlashVLA's fields in config.json.


def read_config(d):
    """A SmolVLA or SmolVLA-FlashVLA checkpoint's config.json as LeRobot's `SmolVLAConfig` (a
    relative `vlm_model_name` resolved against `d`), and FlashVLA's fields (empty for stock)."""
    from lerobot.configs.policies import PreTrainedConfig

    d = os.path.abspath(d)
    with open(os.path.join(d, "config.json")) as f:
        c = json.load(f)
    if c.get("type") not in ("smolvla", "smolvla-flashvla"):
        raise ValueError(f"{d}: config type {c.get('type')!r} is not a SmolVLA checkpoint")
    extra = {k: c.pop(k) for k in FLASHVLA_FIELDS if k in c}
    if c["type"] == "smolvla-flashvla":
        packing.require_stream_fields(d, extra)
    c["type"] = "smolvla"
    vlm = os.path.join(d, c["vlm_model_name"])
    if os.path.isdir(vlm):
        c["vlm_model_name"] = vlm
    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(c, f)
        cfg = PreTrainedConfig.from_pretrained(tmp)
    return cfg, extra


def build_policy(cfg, streaming):
    """LeRobot's SmolVLAPolicy for `cfg`, with FlashVLA's additions when `streaming`."""
    import transformers
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    patch_processor(transformers.AutoConfig.from_pretrained(cfg.vlm_model_name).text_config.vocab_size)
    policy = SmolVLAPolicy(cfg)
    if streaming:
        install_film(policy)
    return policy


def load_weights(policy, d):
    """`d`/model.safetensors into `policy`, strictly: every tensor of the file is a parameter and
    the other way round (LeRobot's save drops tied tensors only)."""
    from safetensors.torch import load_file

    state = load_file(os.path.join(d, "model.safetensors"))
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shapes that differ from the config's
        raise ValueError(f"{d}: its tensors do not fit its config.json: {str(e).splitlines()[1:3]}") from None
    if unexpected or missing:
        raise ValueError(f"{d}: checkpoint/model mismatch: missing {missing[:5]}, unexpected {unexpected[:5]}")


def load_processors(d, vlm_dir):
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.processor.pipeline import PolicyProcessorPipeline

    over = {"device_processor": {"device": "cpu"}}
    if vlm_dir is not None:
        over["tokenizer_processor"] = {"tokenizer_name": vlm_dir}
    pre = PolicyProcessorPipeline.from_pretrained(d, config_filename="policy_preprocessor.json", overrides=over)
    post = PolicyProcessorPipeline.from_pretrained(d, config_filename="policy_postprocessor.json",
                                                   overrides={"device_processor": {"device": "cpu"}},
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    return pre, post


def load_checkpoint(d):
    """A SmolVLA or SmolVLA-FlashVLA checkpoint in PyTorch: LeRobot's SmolVLAPolicy (with FiLM for
    `smolvla-flashvla`) and its processors. Returns (policy, pre, post); a FlashVLA checkpoint's
    policy carries `flashvla` = {slots, chunk_causal, cold_start_mode}."""
    d = os.path.abspath(d)
    cfg, extra = read_config(d)
    streaming = "num_buffer_slots" in extra
    policy = build_policy(cfg, streaming)
    if streaming:
        policy.flashvla = {"slots": extra["num_buffer_slots"], "chunk_causal": extra["chunk_causal"],
                           "cold_start_mode": extra["cold_start_mode"]}
    load_weights(policy, d)
    policy.eval()
    vlm = cfg.vlm_model_name if os.path.isdir(cfg.vlm_model_name) else None
    pre, post = load_processors(d, vlm)
    return policy, pre, post


def make_processors(cfg, dataset_stats):
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    return make_smolvla_pre_post_processors(cfg, dataset_stats=dataset_stats)


VLM_DIR = "vlm"


def save_checkpoint(policy, pre, post, d, slots, chunk_causal, cold_start_mode="zero_delta", vlm_dir_name=VLM_DIR):
    """Writes `policy` (a SmolVLA with FlashVLA's additions) as the checkpoint flashvla streams:
    LeRobot's `save_pretrained` of the policy and its processors, `type: smolvla-flashvla` with
    the buffer settings, and a local VLM folder (config and tokenizer) copied inside under
    `vlm_dir_name` and named relative to the checkpoint. Atomic: a half-written `d` never exists."""
    tmp = d.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    pre.save_pretrained(tmp)
    post.save_pretrained(tmp)
    vlm = policy.config.vlm_model_name
    name = vlm
    if os.path.isdir(vlm):
        name = vlm_dir_name
        os.makedirs(os.path.join(tmp, name))
        for f in os.listdir(vlm):
            if f.endswith(".json"):  # the config and the tokenizer, never weights
                shutil.copy(os.path.join(vlm, f), os.path.join(tmp, name))
    p = os.path.join(tmp, "config.json")
    with open(p) as f:
        c = json.load(f)
    c.update(type="smolvla-flashvla", vlm_model_name=name, num_buffer_slots=slots, cold_start_mode=cold_start_mode,
             use_adarms_time_cond=True, chunk_causal=chunk_causal)
    with open(p, "w") as f:
        json.dump(c, f, indent=4)
    p = os.path.join(tmp, "policy_preprocessor.json")
    with open(p) as f:
        spec = json.load(f)
    for step in spec["steps"]:
        if step.get("registry_name") == "tokenizer_processor":
            step["config"]["tokenizer_name"] = name
    with open(p, "w") as f:
        json.dump(spec, f, indent=2)
    shutil.rmtree(d, ignore_errors=True)
    os.replace(tmp, d)
    return d
