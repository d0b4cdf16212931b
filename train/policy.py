"""The tiny SmolVLA the Meta-World policies are, built from LeRobot 0.6.1's own modules, and
FlashVLA's additions to it: FiLM time conditioning in the expert norms and the multi-buffer packed
objective.

- `make_vlm` writes a small SmolVLM config and a tokenizer trained on the task prompts into a local
  folder, which `SmolVLAConfig.vlm_model_name` names, since the hub is not reachable.
- `build` makes LeRobot's `SmolVLAPolicy` and its pre/post-processors from a run config and the
  dataset's features and statistics. The stock run trains it with LeRobot's own `forward`.
- `install_film` adds what FlashVLA adds to SmolVLA (`use_adarms_time_cond`): `time_mlp_in/out`
  and a zero-initialised FiLM `dense` in every expert norm, y = rms(x)·w·(1 + scale) + shift.
- `flashvla_loss` is the multi-buffer joint objective over the packed sample of `packing.py`.
- `velocity` is one streaming tick's expert pass over a single buffer (the inference call); the
  exporter checks that each packed config reproduces it, which ties the training objective to the
  tick flashvla runs.
"""

import json
import os
import types

import numpy as np
import torch
import torch.nn.functional as F
import transformers

import packing

# Tokens the tokenizer reserves at the top of the vocabulary for SmolVLM's image markers (unused:
# add_image_special_tokens is off, but SmolVLA reads their ids at construction).
SPECIAL = ["<pad>", "<eos>", "<bos>", "<unk>"]


def _patch_processor(vocab_size):
    """SmolVLA reads two special-token ids off the VLM's processor and nothing else; a local tiny
    VLM has no processor files, so hand it the ids (as the project's fixture generator does)."""
    transformers.AutoProcessor.from_pretrained = lambda *a, **k: types.SimpleNamespace(
        tokenizer=types.SimpleNamespace(fake_image_token_id=vocab_size - 2, global_image_token_id=vocab_size - 1))


def make_vlm(vlm_dir, dims, prompts):
    """Writes the tiny SmolVLM config and a tokenizer for `prompts` into `vlm_dir`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig

    os.makedirs(vlm_dir, exist_ok=True)
    v, t = dims["vision"], dims["text"]
    SmolVLMConfig(
        vision_config=dict(hidden_size=v["width"], intermediate_size=v["mlp"], num_hidden_layers=v["layers"],
                           num_attention_heads=v["heads"], patch_size=v["patch"], image_size=v["image_size"]),
        text_config=dict(hidden_size=t["width"], intermediate_size=t["mlp"], num_hidden_layers=t["layers"],
                         num_attention_heads=t["heads"], num_key_value_heads=t["kv_heads"], head_dim=t["head_dim"],
                         vocab_size=t["vocab"], rms_norm_eps=1e-5, max_position_embeddings=512),
        scale_factor=v["pixel_shuffle"],
    ).save_pretrained(vlm_dir)
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    tok.decoder = decoders.Metaspace()
    # The prompts as the preprocessor sends them (with the newline it appends), so every word of a
    # known task is one or a few tokens.
    corpus = [p + "\n" for p in prompts] * 4
    tok.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=t["vocab"] - 2, special_tokens=SPECIAL))
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    if tok.get_vocab_size() > t["vocab"] - 2:
        raise ValueError(f"tokenizer has {tok.get_vocab_size()} tokens; text vocab {t['vocab']} is too small")
    hf = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                 unk_token="<unk>")
    hf.save_pretrained(vlm_dir)
    # flashvla reads tokenizer.json from here too; save_pretrained writes it.
    assert os.path.exists(os.path.join(vlm_dir, "tokenizer.json"))


def policy_config(run, features, vlm_dir):
    from lerobot.configs.types import FeatureType
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    m = run["model"]
    inputs = {k: f for k, f in features.items() if f.type in (FeatureType.VISUAL, FeatureType.STATE)}
    outputs = {k: f for k, f in features.items() if f.type == FeatureType.ACTION}
    return apply_optim(SmolVLAConfig(
        vlm_model_name=vlm_dir, load_vlm_weights=False, num_vlm_layers=m["text"]["layers"],
        self_attn_every_n_layers=2, expert_width_multiplier=m["expert_width_multiplier"],
        resize_imgs_with_padding=(m["vision"]["image_size"],) * 2,
        chunk_size=run["chunk_size"], n_action_steps=run["n_action_steps"],
        max_state_dim=m["max_state_dim"], max_action_dim=m["max_action_dim"], num_steps=run.get("num_steps", 10),
        tokenizer_max_length=m["tokenizer_max_length"], device="cpu",
        freeze_vision_encoder=False, train_expert_only=False, train_state_proj=True,
        input_features=inputs, output_features=outputs), run)


def apply_optim(cfg, run):
    """The run's optimiser and schedule on the policy config, whose presets build them (LeRobot's
    AdamW and cosine decay with warmup)."""
    o = run["optim"]
    cfg.optimizer_lr = o["lr"]
    cfg.optimizer_weight_decay = o["weight_decay"]
    cfg.optimizer_grad_clip_norm = o["grad_clip"]
    cfg.scheduler_warmup_steps = o["warmup"]
    cfg.scheduler_decay_steps = run["steps"]
    cfg.scheduler_decay_lr = o["lr"] * o["final_lr_ratio"]
    return cfg


def build(cfg, dataset_stats):
    """LeRobot's SmolVLAPolicy for `cfg` (the VLM folder must exist) and its processors."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    vocab = transformers.AutoConfig.from_pretrained(cfg.vlm_model_name).text_config.vocab_size
    _patch_processor(vocab)
    policy = SmolVLAPolicy(cfg)
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=dataset_stats)
    return policy, pre, post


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


def _embed_buffer(policy, x, t_tok, keep):
    """The suffix embedding of a buffer with per-token times: SmolVLA's own action/time MLP (the
    concat path) and the FiLM condition, both zeroed on pads."""
    from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

    m, cfg = policy.model, policy.config
    b, t, _ = x.shape
    width = m.vlm_with_expert.expert_hidden_size
    emb = create_sinusoidal_pos_embedding(t_tok.reshape(-1), width, cfg.min_period, cfg.max_period, device=x.device)
    emb = emb.to(x.dtype).reshape(b, t, width)
    tokens = m.action_time_mlp_out(F.silu(m.action_time_mlp_in(torch.cat([m.action_in_proj(x), emb], dim=2)))) * keep
    policy.film_state["cond"] = F.silu(m.time_mlp_out(F.silu(m.time_mlp_in(emb)))) * keep
    return tokens


def _prefix(policy, batch):
    images, img_masks = policy.prepare_images(batch)
    state = policy.prepare_state(batch)
    return policy.model.embed_prefix(images, img_masks, batch["observation.language.tokens"],
                                     batch["observation.language.attention_mask"], state=state)


def flashvla_loss(policy, batch, n, c, rng, generator, chunk_causal=True):
    """The multi-buffer joint flow-matching loss on a preprocessed batch whose `action` holds the
    N·C future actions: all N cold-start configurations packed into each sample, isolated from
    each other; per-chunk Beta times; MSE(ε − a, v) averaged over real, in-episode tokens."""
    m = policy.model
    prefix_embs, prefix_pad, prefix_marks = _prefix(policy, batch)
    actions = policy.prepare_action(batch)
    b, _, a = actions.shape
    is_pad = batch["action_is_pad"].cpu().numpy()
    targets, loss_mask = packing.packed_targets(actions.detach().cpu().numpy(), is_pad, n, c)
    t_tok = packing.token_times(packing.sample_times(rng, b, n), c)
    _, _, real = packing.suffix_layout(n, c)
    mask = packing.packed_attention_mask(prefix_pad.cpu().numpy(), prefix_marks.cpu().numpy(), n, c, chunk_causal)
    pos = packing.packed_positions(prefix_pad.cpu().numpy(), n, c)

    dev = actions.device
    target = torch.from_numpy(targets).to(dev)
    t = torch.from_numpy(t_tok).to(dev, torch.float32)
    noise = torch.randn(target.shape, generator=generator).to(dev)
    x_t = t[..., None] * noise + (1 - t[..., None]) * target
    keep = torch.from_numpy(np.broadcast_to(real, (b, len(real))).copy()).to(dev, torch.float32)[..., None]
    suffix = _embed_buffer(policy, x_t, t, keep)
    (_, out), _ = m.vlm_with_expert.forward(
        attention_mask=torch.from_numpy(mask).to(dev), position_ids=torch.from_numpy(pos).to(dev),
        past_key_values=None, inputs_embeds=[prefix_embs, suffix], use_cache=False)
    v = m.action_out_proj(out.to(torch.float32))
    lm = torch.from_numpy(loss_mask).to(dev, torch.float32)[..., None]
    dims = policy.config.action_feature.shape[0]
    err = F.mse_loss(noise - target, v, reduction="none")[..., :dims] * lm
    return err.sum() / (lm.sum() * dims).clamp_min(1)


@torch.no_grad()
def packed_velocity(policy, batch, n, c, x, chunk_causal=True):
    """The packed training forward at inference times: config k holds `x[k]` ([N·C, A], its pads
    zero) at the times of cold-start call k (k+1 real slots; the steady state for k = N-1).
    Returns the velocity [N, N·C, A] per config. Batch of one."""
    m = policy.model
    prefix_embs, prefix_pad, prefix_marks = _prefix(policy, batch)
    _, _, real = packing.suffix_layout(n, c)
    t_slot = np.stack([packing.inference_times(n, k + 1) for k in range(n)])[None]
    t = torch.from_numpy(packing.token_times(t_slot, c)).to(torch.float32)
    keep = torch.from_numpy(real.copy()).to(torch.float32)[None, :, None]
    suffix = _embed_buffer(policy, x.reshape(1, n * n * c, -1), t, keep)
    mask = packing.packed_attention_mask(prefix_pad.numpy(), prefix_marks.numpy(), n, c, chunk_causal)
    pos = packing.packed_positions(prefix_pad.numpy(), n, c)
    (_, out), _ = m.vlm_with_expert.forward(
        attention_mask=torch.from_numpy(mask), position_ids=torch.from_numpy(pos), past_key_values=None,
        inputs_embeds=[prefix_embs, suffix], use_cache=False)
    return m.action_out_proj(out.to(torch.float32)).reshape(n, n * c, -1)


@torch.no_grad()
def tick_velocity(policy, batch, n, c, x, real, chunk_causal=True):
    """One streaming tick as an inference call: LeRobot's prefill into its KV cache, then one expert
    pass over the buffer `x` [N·C, A] with `real` real slots at their inference times, under the
    chunk-wise causal mask (block-diagonal for the ablation). The way the fixtures' reference tick
    runs, with the suffix over the cached prefix."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    m, cfg = policy.model, policy.config
    prefix_embs, prefix_pad, prefix_marks = _prefix(policy, batch)
    pre2d = make_att_2d_masks(prefix_pad, prefix_marks)
    _, past = m.vlm_with_expert.forward(attention_mask=pre2d, position_ids=torch.cumsum(prefix_pad, 1) - 1,
                                        past_key_values=None, inputs_embeds=[prefix_embs, None], use_cache=True)
    t = torch.tensor(np.repeat(packing.inference_times(n, real), c), dtype=torch.float32)[None]
    tok_real = torch.arange(n * c) // c < real
    keep = tok_real.to(torch.float32)[None, :, None]
    suffix = _embed_buffer(policy, x[None], t, keep)
    full = packing.inference_mask(prefix_pad.numpy(), prefix_marks.numpy(), n, c, real, chunk_causal)
    p = prefix_pad.shape[1]
    pos = prefix_pad.sum(-1)[:, None] + torch.cumsum(tok_real[None].long(), dim=1) - 1
    out, _ = m.vlm_with_expert.forward(attention_mask=torch.from_numpy(full[:, p:]), position_ids=pos,
                                       past_key_values=past, inputs_embeds=[None, suffix], use_cache=cfg.use_cache)
    return m.action_out_proj(out[1].to(torch.float32))[0]


# ---------------------------------------------------------------------------------------------
# Checkpoints: LeRobot's layout with the VLM folder inside, names relative to the checkpoint.

VLM_DIR = "tiny_smolvlm"
# What a FlashVLA run adds to LeRobot's SmolVLA config.json (read by flashvla; stripped before
# LeRobot's own config class parses the file).
FLASHVLA_FIELDS = ("num_buffer_slots", "cold_start_mode", "use_adarms_time_cond", "chunk_causal")


def write_run_config(d, run):
    """Rewrites a freshly saved checkpoint `d` so that it names its VLM folder relative to itself
    and, for a FlashVLA run, declares the streaming variant flashvla reads."""
    p = os.path.join(d, "config.json")
    with open(p) as f:
        c = json.load(f)
    c["vlm_model_name"] = VLM_DIR
    if run["kind"] != "stock":
        c["type"] = "smolvla-flashvla"
        c["num_buffer_slots"] = run["slots"]
        c["cold_start_mode"] = "zero_delta"
        c["use_adarms_time_cond"] = True
        # flashvla's streaming mask: chunk-wise causal, or block-diagonal for the ablation.
        c["chunk_causal"] = run["kind"] == "flashvla"
    with open(p, "w") as f:
        json.dump(c, f, indent=4)
    p = os.path.join(d, "policy_preprocessor.json")
    with open(p) as f:
        pre = json.load(f)
    for step in pre["steps"]:
        if step.get("registry_name") == "tokenizer_processor":
            step["config"]["tokenizer_name"] = VLM_DIR
    with open(p, "w") as f:
        json.dump(pre, f, indent=2)


def load_checkpoint(d):
    """A checkpoint written by `train.py` back into PyTorch: LeRobot's SmolVLAPolicy (with
    FlashVLA's FiLM additions for `smolvla-flashvla`) and its processors, strictly (every tensor of
    the file is a parameter and the other way round). Returns (policy, pre, post); a FlashVLA
    checkpoint's policy carries `flashvla` = {slots, chunk_causal}."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.processor.pipeline import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from safetensors.torch import load_file

    d = os.path.abspath(d)
    with open(os.path.join(d, "config.json")) as f:
        c = json.load(f)
    streaming = c["type"] == "smolvla-flashvla"
    extra = {k: c.pop(k) for k in FLASHVLA_FIELDS if k in c}
    c["type"] = "smolvla"
    vlm = os.path.join(d, c["vlm_model_name"])
    c["vlm_model_name"] = vlm
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(c, f)
        cfg = PreTrainedConfig.from_pretrained(tmp)
    vocab = transformers.AutoConfig.from_pretrained(vlm).text_config.vocab_size
    _patch_processor(vocab)
    policy = SmolVLAPolicy(cfg)
    if streaming:
        install_film(policy)
        policy.flashvla = {"slots": extra["num_buffer_slots"], "chunk_causal": extra.get("chunk_causal", True)}
    state = load_file(os.path.join(d, "model.safetensors"))
    missing, unexpected = policy.load_state_dict(state, strict=False)
    # LeRobot's save drops tied/shared tensors only; anything else missing is a broken checkpoint.
    if unexpected or missing:
        raise ValueError(f"{d}: checkpoint/model mismatch: missing {missing[:5]}, unexpected {unexpected[:5]}")
    policy.eval()
    over = {"tokenizer_processor": {"tokenizer_name": vlm}, "device_processor": {"device": "cpu"}}
    pre = PolicyProcessorPipeline.from_pretrained(d, config_filename="policy_preprocessor.json", overrides=over)
    post = PolicyProcessorPipeline.from_pretrained(d, config_filename="policy_postprocessor.json",
                                                   overrides={"device_processor": {"device": "cpu"}},
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    return policy, pre, post
