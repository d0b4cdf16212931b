"""π0.5-FlashVLA in PyTorch, built on LeRobot 0.6.1's own `PI05Policy`: the family parts
`objective.py` needs, and π0.5's checkpoints in the layout flashvla streams.

FlashVLA adds no tensor to π0.5: it reuses `time_mlp_in/out`, `action_in/out_proj` and every
expert norm's adaRMS `dense`. What changes is their input, one time (and so one condition) per
token instead of one per sample, and the attention mask. LeRobot's `PiGemmaRMSNorm` takes a
[B, D] condition; `install_per_token_cond` lets the expert norms take FlashVLA's [B, L, D] one too
(as the reference swaps its norm class), which leaves their parameters and the [B, D] path as they
are.
"""

import json
import os
import shutil
import sys
import tempfile

import torch
import torch.nn.functional as F

from . import objective, packing

FLASHVLA_FIELDS = ("num_buffer_slots", "cold_start_mode", "chunk_causal")
# What the fine-tune reads of a π0.5 config.json (LeRobot's defaults would silently stand in).
REQUIRED = ("chunk_size", "max_action_dim", "max_state_dim", "paligemma_variant", "action_expert_variant",
            "input_features", "output_features")
# LeRobot 0.6.1's joint π0.5 forward reshapes the attention output to 8 query heads.
QUERY_HEADS = 8
# Files a π0.5 checkpoint may carry beside LeRobot's own: flashvla's architecture (shrunken dims)
# and a tokenizer.
EXTRA_FILES = ("flashvla.json", "tokenizer.json")


def install_per_token_cond(policy):
    """Every adaRMS norm of the expert accepts a per-token condition [B, L, D]."""
    from lerobot.policies.pi_gemma import PiGemmaRMSNorm

    class PerTokenAdaRMS(PiGemmaRMSNorm):
        def forward(self, x, cond=None):
            if cond is None or self.dense is None or cond.dim() != 3:
                return super().forward(x, cond)
            normed = self._norm(x)
            scale, shift, gate = self.dense(cond).chunk(3, dim=-1)
            normed = normed * (1 + scale.float()) + shift.float()
            return normed.to(x.dtype), gate.to(x.dtype)

    ex = policy.model.paligemma_with_expert.gemma_expert.model
    norms = [ex.norm] + [n for layer in ex.layers for n in (layer.input_layernorm, layer.post_attention_layernorm)]
    for norm in norms:
        if not isinstance(norm, PiGemmaRMSNorm) or norm.dense is None:
            raise ValueError("this π0.5 expert has no adaRMS norms (a π0 checkpoint?): FlashVLA's π0.5 needs them")
        norm.__class__ = PerTokenAdaRMS


def prefix(policy, batch):
    """π0.5's prefix: images and the prompt (the state is tokenised into it); every mark 0."""
    images, img_masks = policy._preprocess_images(batch)
    return policy.model.embed_prefix(images, img_masks, batch["observation.language.tokens"],
                                     batch["observation.language.attention_mask"])


def embed(policy, x, t_tok, keep):
    """The buffer's tokens (`action_in_proj`) and its per-token adaRMS condition
    SiLU(time_mlp_out(SiLU(time_mlp_in(emb(t))))), both zeroed on pads."""
    from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

    m, cfg = policy.model, policy.config
    b, t, _ = x.shape
    width = m.action_in_proj.out_features
    emb = create_sinusoidal_pos_embedding(t_tok.reshape(-1), width, cfg.min_period, cfg.max_period, device=x.device)
    emb = emb.to(x.dtype).reshape(b, t, width)
    cond = F.silu(m.time_mlp_out(F.silu(m.time_mlp_in(emb)))) * keep
    return m.action_in_proj(x) * keep, cond


def expert(policy, prefix_embs, suffix, cond, mask, pos):
    """PaliGemma and the expert over [prefix ; suffix] under the boolean mask; the suffix velocity."""
    from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

    m = policy.model
    (_, out), _ = m.paligemma_with_expert.forward(
        attention_mask=prepare_attention_masks_4d(mask), position_ids=pos, past_key_values=None,
        inputs_embeds=[prefix_embs, suffix], use_cache=False, adarms_cond=[None, cond])
    return m.action_out_proj(out.to(torch.float32))


@torch.no_grad()
def tick_velocity(policy, batch, n, c, x, real, chunk_causal=True, encoded=None):
    """One streaming tick as an inference call over [prefix ; buffer] (the prefix recomputed:
    the same function as a cached prefill), `real` real slots at their inference times."""
    prefix_embs, prefix_pad, prefix_marks = prefix(policy, batch)
    t, tok_real = objective.tick_inputs(n, c, real)
    keep = tok_real.to(torch.float32)[None, :, None]
    suffix, cond = embed(policy, x[None], t, keep)
    mask = packing.inference_mask(prefix_pad.numpy(), prefix_marks.numpy(), n, c, real, chunk_causal)
    p = prefix_pad.long()
    pos = torch.cat([torch.cumsum(p, 1) - 1, p.sum(-1)[:, None] + torch.cumsum(tok_real[None].long(), dim=1) - 1], 1)
    return expert(policy, prefix_embs, suffix, cond, torch.from_numpy(mask), pos)[0]


_SELF = sys.modules[__name__]


def flashvla_loss(policy, batch, n, c, draws, chunk_causal=True, reduction="mean"):
    """`objective.flashvla_loss` for π0.5."""
    return objective.flashvla_loss(_SELF, policy, batch, n, c, draws, chunk_causal, reduction)


# ---------------------------------------------------------------------------------------------
# Checkpoints: LeRobot's π0.5 layout, plus FlashVLA's fields in config.json.


def read_config(d):
    """A π0.5 or π0.5-FlashVLA checkpoint's config.json as LeRobot's `PI05Config`, and FlashVLA's
    fields (empty for stock)."""
    from lerobot.configs.policies import PreTrainedConfig

    d = os.path.abspath(d)
    with open(os.path.join(d, "config.json")) as f:
        c = json.load(f)
    if c.get("type") not in ("pi05", "pi05-flashvla"):
        raise ValueError(f"{d}: config type {c.get('type')!r} is not a π0.5 checkpoint")
    missing = [k for k in REQUIRED if k not in c]
    if missing:
        raise ValueError(f"{d}/config.json lacks {missing}, which FlashVLA's π0.5 fine-tune needs: use the "
                         "config.json LeRobot writes for π0.5 (PI05Config.save_pretrained, or LeRobot's openpi "
                         "conversion)")
    extra = {k: c.pop(k) for k in FLASHVLA_FIELDS if k in c}
    if c["type"] == "pi05-flashvla":
        packing.require_stream_fields(d, extra)
    c["type"] = "pi05"
    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(c, f)
        cfg = PreTrainedConfig.from_pretrained(tmp)
    cfg.source_dir = d  # where EXTRA_FILES are copied from on save
    return cfg, extra


def build_policy(cfg, streaming):
    """LeRobot's PI05Policy for `cfg`, its expert norms taking per-token conditions."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    policy = PI05Policy(cfg)
    pwe = policy.model.paligemma_with_expert
    heads = {"VLM": pwe.paligemma.config.text_config.num_attention_heads,
             "expert": pwe.gemma_expert.config.num_attention_heads}
    odd = {k: v for k, v in heads.items() if v != QUERY_HEADS}
    if odd:
        raise ValueError(f"LeRobot 0.6.1's π0.5 forward assumes {QUERY_HEADS} query heads (Gemma 2B's and 300M's); "
                         f"this checkpoint has {odd}: only π0.5's own head layout trains through it")
    install_per_token_cond(policy)
    return policy


def load_weights(policy, d):
    """`d`/model.safetensors into `policy`: every stored tensor a parameter; missing only the ones
    LeRobot's save drops because they are tied to a stored one."""
    from safetensors.torch import load_file

    state = load_file(os.path.join(d, "model.safetensors"))
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shapes that differ from the config's
        raise ValueError(f"{d}: its tensors do not fit its config.json: {str(e).splitlines()[1:3]}") from None
    params = dict(policy.named_parameters(remove_duplicate=False))
    stored = {id(params[k]) for k in state if k in params}
    untied = [k for k in missing if k not in params or id(params[k]) not in stored]
    if unexpected or untied:
        raise ValueError(f"{d}: checkpoint/model mismatch: missing {untied[:5]}, unexpected {unexpected[:5]}")


def make_processors(cfg, dataset_stats):
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

    return make_pi05_pre_post_processors(cfg, dataset_stats=dataset_stats)


def save_checkpoint(policy, pre, post, d, slots, chunk_causal, cold_start_mode="zero_delta"):
    """Writes `policy` as the π0.5-FlashVLA checkpoint flashvla streams: LeRobot's
    `save_pretrained` of the policy and its processors, `type: pi05-flashvla` with the buffer
    settings, and the init's flashvla.json / tokenizer.json. Atomic."""
    tmp = d.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    pre.save_pretrained(tmp)
    post.save_pretrained(tmp)
    src = getattr(policy.config, "source_dir", None)
    for f in EXTRA_FILES:
        if src and os.path.isfile(os.path.join(src, f)):
            shutil.copy(os.path.join(src, f), tmp)
    p = os.path.join(tmp, "config.json")
    with open(p) as f:
        c = json.load(f)
    c.pop("source_dir", None)
    c.update(type="pi05-flashvla", num_buffer_slots=slots, cold_start_mode=cold_start_mode, chunk_causal=chunk_causal)
    with open(p, "w") as f:
        json.dump(c, f, indent=4)
    shutil.rmtree(d, ignore_errors=True)
    os.replace(tmp, d)
    return d
