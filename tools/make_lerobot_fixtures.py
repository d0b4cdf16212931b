#!/usr/bin/env python3
"""Fixtures made with LeRobot's own code (lerobot==0.6.1), offline: no hub access.

`processors`: LeRobot's SmolVLA and pi0.5 pre/post-processor pipelines, built from their configs
with known dataset statistics and saved with `save_pretrained` (the `policy_preprocessor.json`,
`policy_postprocessor.json`, stats safetensors and `config.json` a real checkpoint carries).
Beside them, `expected.safetensors` holds a raw state and action and what LeRobot's normalizer /
unnormalizer steps make of them, so the Rust loader is held to LeRobot's arithmetic (including
zero-range features, which take `eps`).

Tokenizers are not fetched: the tokenizer step is built around a stand-in (its JSON only stores
the tokenizer's name), and the steps exercised here never call it.

`prompts`: prompt ids through each family's whole preprocessor, with a tiny local tokenizer.

`smolvla`, `smolvla_bf16`, `pi05`, `pi05_bf16`: tiny random policies built by LeRobot, saved with
`save_pretrained` and run through preprocessor -> predict_action_chunk(noise) -> postprocessor,
with the prefix K/V of every layer and the first velocity captured (see `_run_isolated`).

`pi05_flashvla`, `pi05_flashvla_bf16`, `smolvla_flashvla`: FlashVLA's streaming fine-tunes of
those policies and a PyTorch reference of its streaming tick built from LeRobot's modules (see
`_stream`), run for N + 1 ticks with fixed noise.

Run one job or several: `python tools/make_lerobot_fixtures.py pi05 pi05_flashvla`; all by
default. Outputs land in tests/fixtures/lerobot/.

Needs Python >= 3.12: `pip install "lerobot[smolvla,pi]==0.6.1" "torch<2.12"`.
"""

import importlib
import os
import shutil
import sys

import torch
import torch.nn.functional as F
import transformers
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "lerobot")


class _NoTokenizer:
    def __call__(self, *a, **k):
        raise RuntimeError("the fixture generator has no tokenizer")


def processors():
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.processor.converters import create_transition
    from lerobot.lerobot_types import TransitionKey

    transformers.AutoTokenizer.from_pretrained = lambda *a, **k: _NoTokenizer()
    feats_in = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(6,)),
        "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 32, 32)),
    }
    feats_out = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(5,))}
    g = torch.Generator().manual_seed(5)

    def stat(n):
        lo = -1 - torch.rand(n, generator=g)
        hi = 1 + torch.rand(n, generator=g)
        s = {"mean": torch.randn(n, generator=g) * 0.3, "std": 0.5 + torch.rand(n, generator=g),
             "q01": lo, "q99": hi, "min": lo - 0.5, "max": hi + 0.5}
        # One feature with a zero spread: LeRobot substitutes eps.
        s["std"][1] = 0.0
        s["q99"][2] = s["q01"][2]
        return s

    stats = {"observation.state": stat(6), "action": stat(5)}
    for name, cls, mod in [
        ("smolvla", SmolVLAConfig, "lerobot.policies.smolvla.processor_smolvla"),
        ("pi05", PI05Config, "lerobot.policies.pi05.processor_pi05"),
    ]:
        cfg = cls(input_features=feats_in, output_features=feats_out, device="cpu")
        make = getattr(importlib.import_module(mod), f"make_{name}_pre_post_processors")
        pre, post = make(cfg, dataset_stats=stats)
        d = os.path.join(OUT, f"{name}_processors")
        shutil.rmtree(d, ignore_errors=True)
        pre.save_pretrained(d)
        post.save_pretrained(d)
        cfg.save_pretrained(d)

        norm = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
        unnorm = next(s for s in post.steps if type(s).__name__ == "UnnormalizerProcessorStep")
        state = torch.randn(6, generator=g) * 2
        action = torch.randn(5, generator=g) * 2
        t = norm(create_transition(observation={"observation.state": state[None]}, action=action[None]))
        state_n = t[TransitionKey.OBSERVATION]["observation.state"][0]
        action_n = t[TransitionKey.ACTION][0]
        z = torch.randn(5, generator=g)
        t = unnorm(create_transition(action=z[None]))
        save_file(
            {"state.raw": state, "state.normalized": state_n.contiguous(), "action.raw": action,
             "action.normalized": action_n.contiguous(), "action.z": z,
             "action.z_unnormalized": t[TransitionKey.ACTION][0].contiguous()},
            os.path.join(d, "expected.safetensors"),
        )
        print(f"wrote {d}: {sorted(os.listdir(d))}")


def tiny_tokenizer(path):
    """A small SentencePiece-style BPE with PaliGemma's habit of a leading <bos>."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

    corpus = [
        "pick up the black bowl and place it on the plate", "open the top drawer of the cabinet",
        "put the cream cheese in the bowl", "Task: , State: ;\nAction: ", "push the plate to the front",
    ] + [" ".join(str(i) for i in range(k, 256, 7)) for k in range(7)]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    tok.decoder = decoders.Metaspace()
    tok.train_from_iterator(corpus, trainers.BpeTrainer(
        vocab_size=300, special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"]))
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    tok.save(path)


def use_tiny_tokenizer(path):
    """Writes the tiny tokenizer to `path` and makes it the one every LeRobot step loads."""
    from transformers import PreTrainedTokenizerFast

    tiny_tokenizer(path)
    hf_tok = PreTrainedTokenizerFast(tokenizer_file=path, bos_token="<bos>", eos_token="<eos>",
                                     pad_token="<pad>", unk_token="<unk>")
    transformers.AutoTokenizer.from_pretrained = lambda *a, **k: hf_tok
    return hf_tok


def prompts():
    """Prompt token ids through LeRobot's whole preprocessor for each family (normalizer, pi0.5's
    state-in-prompt step, newline step, tokenizer step), with a tiny local tokenizer standing in
    for the hub one. Tasks include underscores, newlines, stray spaces and overlong text."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    d = os.path.join(OUT, "prompts")
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    tok_path = os.path.join(d, "tokenizer.json")
    use_tiny_tokenizer(tok_path)
    feats_in = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,))}
    feats_out = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}
    # Quantile stats chosen so the normalised state hits the bin edges and both ends.
    q01, q99 = -torch.ones(8), torch.ones(8)
    stats = {"observation.state": {"mean": torch.zeros(8), "std": torch.ones(8), "q01": q01, "q99": q99},
             "action": {"mean": torch.zeros(2), "std": torch.ones(2), "q01": -torch.ones(2), "q99": torch.ones(2)}}
    state = torch.tensor([-1.5, -1.0, -0.9921875, 0.0, 0.5, 0.9921875, 1.0, 2.0])
    tasks = ["  pick_up the black\nbowl ", "open the top drawer " * 12]
    tensors, meta = {}, {}
    for fam in ["smolvla", "pi05"]:
        if fam == "smolvla":
            cfg = SmolVLAConfig(input_features={**feats_in, "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 8, 8))},
                                output_features=feats_out, device="cpu")
            pre, _ = make_smolvla_pre_post_processors(cfg, dataset_stats=stats)
        else:
            cfg = PI05Config(input_features={**feats_in, "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 8, 8))},
                             output_features=feats_out, device="cpu", tokenizer_max_length=40)
            pre, _ = make_pi05_pre_post_processors(cfg, dataset_stats=stats)
        meta[f"{fam}.max_length"] = str(cfg.tokenizer_max_length)
        for i, task in enumerate(tasks):
            out = pre({"observation.state": state.clone(), "task": task,
                       "observation.images.top": torch.zeros(3, 8, 8)})
            ids = out["observation.language.tokens"][0]
            mask = out["observation.language.attention_mask"][0].bool()
            tensors[f"{fam}.{i}.ids"] = ids[mask].to(torch.int64).contiguous()
            tensors[f"{fam}.{i}.padded_len"] = torch.tensor([ids.shape[0]], dtype=torch.int64)
            meta[f"task.{i}"] = task
    tensors["state.raw"] = state
    save_file(tensors, os.path.join(d, "expected.safetensors"), metadata=meta)
    print(f"wrote {d}: {sorted(os.listdir(d))}")


def _randomize(module, gen):
    """Non-trivial weights everywhere (LeRobot zero-inits some layers): norms near identity,
    everything else U(±1/√fan_in)."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * (torch.rand(p.shape, generator=gen) - 0.5))
            elif "norm" in name:
                p.copy_(0.1 * (torch.rand(p.shape, generator=gen) - 0.5))
            else:
                fan_in = p.shape[-1] if p.dim() > 1 else p.shape[0]
                p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) / fan_in**0.5)


def _cache_kv(cache):
    """Per layer (K, V) of an HF cache object, copied."""
    if hasattr(cache, "layers"):
        return [(l.keys.detach().clone(), l.values.detach().clone()) for l in cache.layers]
    return [(k.detach().clone(), v.detach().clone()) for k, v in zip(cache.key_cache, cache.value_cache)]


def _spy(model, forward_owner):
    """Captures the prefix K/V of every layer (the first forward with prefix embeddings), which
    prefix tokens are valid (masked: prompt padding, empty cameras) and the first velocity (`v0`)
    while LeRobot runs."""
    captured = {}
    fwd = forward_owner.forward

    def spy_forward(*a, **k):
        out = fwd(*a, **k)
        if "prefix" not in captured and k.get("inputs_embeds", [None])[0] is not None:
            captured["prefix"] = _cache_kv(out[1])
        return out

    forward_owner.forward = spy_forward
    step = model.denoise_step

    def spy_step(*a, **k):
        v = step(*a, **k)
        captured.setdefault("v0", v.detach().clone())
        return v

    model.denoise_step = spy_step
    embed = model.embed_prefix

    def spy_embed(*a, **k):
        out = embed(*a, **k)
        captured.setdefault("prefix_pad", out[1][0].detach().clone())
        return out

    model.embed_prefix = spy_embed

    def undo():
        forward_owner.forward = fwd
        model.denoise_step = step
        model.embed_prefix = embed

    return captured, undo


def _save_inputs(d, batch, images, state, task, noise):
    ids = batch["observation.language.tokens"][0]
    mask = batch["observation.language.attention_mask"][0]
    save_file({**images, "observation.state": state,
               "observation.language.tokens": ids.to(torch.int64).contiguous(),
               "observation.language.attention_mask": mask.to(torch.int64).contiguous(),
               "noise": noise[0].contiguous()},
              os.path.join(d, "inputs.safetensors"), metadata={"task": task})
    return int(mask.sum())


def _meta(job, **extra):
    return {"generator": f"tools/make_lerobot_fixtures.py {job}", "lerobot": __import__("lerobot").__version__,
            "torch": torch.__version__, **{k: str(v) for k, v in extra.items()}}


def _run_isolated(job, d, policy, forward_owner, pre, post, images, state, task, noise):
    """LeRobot's preprocessor -> predict_action_chunk(noise) -> postprocessor, with the prefix
    K/V of every layer ([kv_heads, P, head_dim], post-RoPE, LeRobot's whole prefix including any
    masked tokens; `prefix.valid` [P] marks the valid ones) and the first velocity captured on the
    way."""
    captured, undo = _spy(policy.model, forward_owner)
    batch = pre({**{k: v.clone() for k, v in images.items()}, "observation.state": state.clone(), "task": task})
    with torch.no_grad():
        normalized = policy.predict_action_chunk(batch, noise=noise.clone())
    undo()
    action = post(normalized)
    valid = _save_inputs(d, batch, images, state, task, noise)
    out = {"action": action[0].contiguous(), "action.normalized": normalized[0].contiguous(),
           "v0": captured["v0"][0].float().contiguous(),
           "prefix.valid": captured["prefix_pad"].to(torch.int64).contiguous()}
    for i, (k, v) in enumerate(captured["prefix"]):
        out[f"prefix.{i}.k"] = k[0].float().contiguous()
        out[f"prefix.{i}.v"] = v[0].float().contiguous()
    save_file(out, os.path.join(d, "outputs.safetensors"), metadata=_meta(job, prompt_valid=valid))
    print(f"wrote {d}: {sorted(os.listdir(d))}; action {tuple(action.shape)}")
    if not d.endswith("_bf16"):
        _run_rtc(job, d, policy, batch, noise, normalized)


# RTC cases (`_run_rtc`): schedule, max guidance weight, the config's execution horizon, the
# request's horizon (None: the config's), the inference delay, and the leftover: rows of the
# plain chunk from this row on ("shift") or that many rows of random normalised actions.
RTC_CASES = [
    ("LINEAR", 10.0, 4, None, 2, ("shift", 1)),
    ("EXP", 5.0, 4, 6, 1, ("random", 3)),
    ("ZEROS", 10.0, 3, None, 3, ("random", 6)),
    ("ONES", 2.5, 5, None, 0, ("random", 4)),
]


def _run_rtc(job, d, policy, batch, noise, normalized):
    """LeRobot's Real-Time Chunking through its own `predict_action_chunk(batch, noise,
    inference_delay=, prev_chunk_left_over=, execution_horizon=)` for each of RTC_CASES, on the
    same observation and noise as the plain chunk. Writes `rtc.safetensors`: per case the
    leftover (normalised, [rows, action_dim]) and the normalised chunk; the settings are in its
    metadata (`cases`, JSON)."""
    import json

    from lerobot.configs import RTCAttentionSchedule
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    gen = torch.Generator().manual_seed(77)
    out, cases = {}, []
    for i, (schedule, max_w, horizon, request_horizon, delay, (kind, n)) in enumerate(RTC_CASES):
        if kind == "shift":
            left = normalized[0, n:].clone()
        else:
            left = torch.randn((n, normalized.shape[-1]), generator=gen)
        policy.config.rtc_config = RTCConfig(
            prefix_attention_schedule=RTCAttentionSchedule[schedule], max_guidance_weight=max_w,
            execution_horizon=horizon)
        policy.init_rtc_processor()
        with torch.no_grad():
            chunk = policy.predict_action_chunk(
                batch, noise=noise.clone(), inference_delay=delay, prev_chunk_left_over=left[None],
                execution_horizon=request_horizon)
        out[f"case{i}.leftover"] = left.contiguous()
        out[f"case{i}.action.normalized"] = chunk[0].contiguous()
        cases.append(dict(schedule=schedule.lower(), max_guidance_weight=max_w, execution_horizon=horizon,
                          request_horizon=request_horizon, inference_delay=delay))
        # Guidance must have changed the chunk, or the case proves nothing.
        assert not torch.allclose(chunk, normalized), f"RTC case {i} left the chunk unchanged"
    policy.config.rtc_config = None
    policy.init_rtc_processor()
    save_file(out, os.path.join(d, "rtc.safetensors"), metadata={**_meta(job), "cases": json.dumps(cases)})
    print(f"wrote {d}/rtc.safetensors: {len(cases)} cases")


def _smolvla(d, bf16=False, chunk=6, film=False):
    """A tiny random SmolVLA built by LeRobot from a local SmolVLM config (no hub), saved with
    save_pretrained (the VLM config and tokenizer in `tiny_smolvlm/`, which `vlm_model_name`
    names). One real camera plus `empty_cameras=1`: LeRobot adds an `empty_camera_0` feature that
    is never sent, and fills it with its masked empty image. With `film`, FlashVLA's additions are
    installed first (see `_install_film`)."""
    import types

    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
    from transformers import SmolVLMConfig

    shutil.rmtree(d, ignore_errors=True)
    vlm_dir = os.path.join(d, "tiny_smolvlm")
    os.makedirs(vlm_dir)
    SmolVLMConfig(
        vision_config=dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2,
                           num_attention_heads=2, patch_size=4, image_size=16),
        text_config=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16,
                         vocab_size=300, rms_norm_eps=1e-5, max_position_embeddings=512),
        scale_factor=2,
    ).save_pretrained(vlm_dir)
    tok_path = os.path.join(vlm_dir, "tokenizer.json")
    use_tiny_tokenizer(tok_path)
    # SmolVLA reads two special-token ids off the processor; nothing else of it is used.
    transformers.AutoProcessor.from_pretrained = lambda *a, **k: types.SimpleNamespace(
        tokenizer=types.SimpleNamespace(fake_image_token_id=298, global_image_token_id=299))

    cwd = os.getcwd()
    os.chdir(d)  # vlm_model_name is relative to the checkpoint, as flashvla resolves it
    try:
        cfg = SmolVLAConfig(
            vlm_model_name="tiny_smolvlm", load_vlm_weights=False, num_vlm_layers=4,
            self_attn_every_n_layers=2, expert_width_multiplier=0.75, resize_imgs_with_padding=(16, 16),
            chunk_size=chunk, n_action_steps=chunk, max_state_dim=8, max_action_dim=8, num_steps=3,
            device="cpu", empty_cameras=1,
            input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
                            "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 20, 12))},
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))})
        gen = torch.Generator().manual_seed(2026)
        policy = SmolVLAPolicy(cfg).eval()
    finally:
        os.chdir(cwd)
    film_state = _install_film(policy) if film else None
    _randomize(policy, gen)
    if bf16:
        # LeRobot's mixed-precision load: the pretrained VLM (vision tower, connector, text
        # model) comes in as bf16 (`torch_dtype="bfloat16"`), the expert and projections f32.
        policy.model.vlm_with_expert.vlm.to(torch.bfloat16)
    stats = {"observation.state": {"mean": torch.randn(5, generator=gen) * 0.2, "std": 0.5 + torch.rand(5, generator=gen)},
             "action": {"mean": torch.randn(4, generator=gen) * 0.2, "std": 0.5 + torch.rand(4, generator=gen)}}
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(d)
    pre.save_pretrained(d)
    post.save_pretrained(d)
    images = {"observation.images.top": torch.rand((3, 20, 12), generator=gen)}
    state = torch.randn(5, generator=gen)
    return policy, cfg, pre, post, images, state, gen, film_state


def smolvla_policy(bf16=False):
    """The tiny SmolVLA through LeRobot's whole isolated pipeline. Writes the checkpoint,
    `inputs.safetensors` in `flashvla predict`'s format (metadata `task`), and
    `outputs.safetensors`: `action`, `action.normalized`, `prefix.{i}.k/v` and `v0`."""
    d = os.path.join(OUT, "smolvla_tiny_bf16" if bf16 else "smolvla_tiny")
    policy, cfg, pre, post, images, state, gen, _ = _smolvla(d, bf16)
    noise = torch.randn((1, cfg.chunk_size, cfg.max_action_dim), generator=gen)
    cwd = os.getcwd()
    os.chdir(d)
    try:
        _run_isolated("smolvla", d, policy, policy.model.vlm_with_expert, pre, post, images, state,
                      "pick up the black bowl", noise)
    finally:
        os.chdir(cwd)


# Tiny π0.5 dims. LeRobot builds π0.5 from two named Gemma variants (gemma_2b, gemma_300m) and a
# PaliGemma config whose vocab, vision MLP and projector width it hard-codes to the real model's;
# the generator swaps in these dims so the fixture stays small. The checkpoint then says
# gemma_2b / gemma_300m, and carries a flashvla.json "architecture" that gives the real dims, as
# any shrunken variant would.
PI05_VLM = dict(width=64, depth=3, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16)
PI05_EXPERT = dict(width=32, depth=3, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16)
PI05_VISION = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=2,
                   patch_size=4, image_size=16)
PI05_VOCAB = 300


def _pinned(cfg, values):
    """`cfg` with `values` set and later writes to those attributes ignored (LeRobot overwrites
    them with the full-size model's numbers right after making the config)."""
    for k, v in values.items():
        setattr(cfg, k, v)
    base = type(cfg)

    class Pinned(base):
        def __setattr__(self, k, v):
            super().__setattr__(k, values.get(k, v))

    Pinned.__name__ = base.__name__
    cfg.__class__ = Pinned
    return cfg


def _tiny_pi05_factories():
    from lerobot.policies.pi05 import modeling_pi05 as m
    from transformers.models.auto import CONFIG_MAPPING

    def paligemma():
        c = CONFIG_MAPPING["paligemma"]()
        _pinned(c.text_config, {"vocab_size": PI05_VOCAB})
        _pinned(c.vision_config, {**PI05_VISION, "projection_dim": PI05_VLM["width"]})
        _pinned(c, {"_vocab_size": PI05_VOCAB, "image_token_index": PI05_VOCAB - 1})
        return c

    def gemma(**kw):
        return CONFIG_MAPPING["gemma"](**{**kw, "vocab_size": PI05_VOCAB})

    m.CONFIG_MAPPING = {"paligemma": paligemma, "gemma": gemma}
    m.get_gemma_config = lambda v: m.GemmaConfig(**(PI05_VLM if v == "gemma_2b" else PI05_EXPERT))


def _pi05(d, bf16=False, chunk=6):
    """A tiny random π0.5 built by LeRobot (`PI05Policy`, dims shrunk as above) and saved with
    save_pretrained, plus the flashvla.json that describes the shrunken dims. Two cameras, listed
    out of alphabetical order, the second wider than tall, so both of π0.5's centred paddings and
    the camera order are exercised. With `bf16`, LeRobot's own `dtype="bfloat16"` load:
    everything bf16 but the vision path and the norms."""
    import json

    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    tok_path = os.path.join(d, "tokenizer.json")
    use_tiny_tokenizer(tok_path)
    _tiny_pi05_factories()
    cfg = PI05Config(
        dtype="bfloat16" if bf16 else "float32", chunk_size=chunk, n_action_steps=chunk, max_state_dim=8,
        max_action_dim=8, num_inference_steps=3, image_resolution=(16, 16), tokenizer_max_length=40,
        device="cpu", empty_cameras=1,
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
                        "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 20, 12)),
                        "observation.images.side": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 10, 18))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))})
    gen = torch.Generator().manual_seed(2027)
    policy = PI05Policy(cfg).eval()
    _randomize(policy, gen)
    if bf16:
        # _randomize wrote f32 values into bf16 parameters: redo LeRobot's own split.
        policy.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
    lo = -1 - torch.rand(5, generator=gen)
    stats = {"observation.state": {"q01": lo, "q99": lo + 2 + torch.rand(5, generator=gen),
                                   "mean": torch.zeros(5), "std": torch.ones(5)},
             "action": {"q01": -1 - torch.rand(4, generator=gen), "q99": 1 + torch.rand(4, generator=gen),
                        "mean": torch.zeros(4), "std": torch.ones(4)}}
    pre, post = make_pi05_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(d)
    pre.save_pretrained(d)
    post.save_pretrained(d)
    with open(os.path.join(d, "flashvla.json"), "w") as f:
        json.dump({"architecture": {"vlm": {**PI05_VLM, "vocab_size": PI05_VOCAB},
                                    "expert": PI05_EXPERT, "vision": PI05_VISION}}, f, indent=1)
    images = {"observation.images.top": torch.rand((3, 20, 12), generator=gen),
              "observation.images.side": torch.rand((3, 10, 18), generator=gen)}
    state = torch.randn(5, generator=gen) * 1.5
    return policy, cfg, pre, post, images, state, gen


PI05_TASK = "put_the cream cheese\nin the bowl "


def pi05_policy(bf16=False):
    """The tiny π0.5 through LeRobot's whole isolated pipeline (quantile normalisation, the
    state-in-prompt step, the tokenizer padding to `tokenizer_max_length`); the same outputs as
    the SmolVLA job."""
    d = os.path.join(OUT, "pi05_tiny_bf16" if bf16 else "pi05_tiny")
    policy, cfg, pre, post, images, state, gen = _pi05(d, bf16)
    noise = torch.randn((1, cfg.chunk_size, cfg.max_action_dim), generator=gen)
    _run_isolated("pi05", d, policy, policy.model.paligemma_with_expert, pre, post, images, state,
                  PI05_TASK, noise)
    # The side camera absent (empty_cameras = 1): LeRobot's empty image, mask off.
    batch = pre({"observation.images.top": images["observation.images.top"].clone(),
                 "observation.state": state.clone(), "task": PI05_TASK})
    with torch.no_grad():
        normalized = policy.predict_action_chunk(batch, noise=noise.clone())
    extra = {"no_side.action": post(normalized)[0].contiguous()}
    path = os.path.join(d, "outputs.safetensors")
    from safetensors.torch import load_file
    from safetensors import safe_open
    with safe_open(path, "pt") as f:
        meta = f.metadata()
    save_file({**load_file(path), **extra}, path, metadata=meta)


# ---------------------------------------------------------------------------------------------
# FlashVLA streaming: a PyTorch reference of the streaming tick, built from LeRobot's modules.
#
# One tick advances N slots of C actions together: slot i at its own time t_i, all N·C tokens in
# one expert pass under the chunk-wise causal mask (block mark 1 on each slot's first token), per
# token time conditioning, padded slots zeroed and masked; Euler x <- x - v/N; then (cold start,
# tick k < N-1, k+1 real slots) fresh noise into slot k+1, or (steady) pop slot 0, shift left,
# fresh noise into slot N-1. The prefix (images, prompt, state) is LeRobot's own prefill.


def _per_token_adarms():
    """LeRobot's adaRMS norm takes one condition per sample and broadcasts it; FlashVLA feeds one
    per token ([B, T, D]). Same formula, the modulation just is not unsqueezed."""
    from lerobot.policies.pi_gemma import PiGemmaRMSNorm

    if getattr(PiGemmaRMSNorm, "_per_token", False):
        return
    broadcast = PiGemmaRMSNorm.forward

    def forward(self, x, cond=None):
        if cond is None or self.dense is None or cond.dim() != 3:
            return broadcast(self, x, cond)
        scale, shift, gate = self.dense(cond).chunk(3, dim=-1)
        normed = self._norm(x) * (1 + scale.float()) + shift.float()
        return normed.to(x.dtype), gate.to(x.dtype)

    PiGemmaRMSNorm.forward = forward
    PiGemmaRMSNorm._per_token = True


class _FiLMNorm(torch.nn.Module):
    """SmolVLA-FlashVLA's expert norm: the pretrained RMSNorm (`weight`) followed by FiLM from the
    time condition, y = rms(x)·w·(1 + scale) + shift, [scale, shift] = dense(cond); no gate. The
    condition (one per token) is set on the shared `state` before each expert pass."""

    def __init__(self, base, state):
        super().__init__()
        self.weight = base.weight
        self.eps = getattr(base, "variance_epsilon", getattr(base, "eps", 1e-6))
        self.base = [base]  # not a submodule: its weight is this module's `weight`
        self.dense = torch.nn.Linear(base.weight.shape[0], 2 * base.weight.shape[0])
        self.state = state

    def forward(self, x):
        y = self.base[0](x)
        cond = self.state["cond"]
        scale, shift = self.dense(cond).chunk(2, dim=-1)
        return (y.float() * (1 + scale.float()) + shift.float()).to(y.dtype)


def _install_film(policy):
    """FlashVLA's additions to SmolVLA (`use_adarms_time_cond`): `time_mlp_in/out` and a FiLM
    `dense` in every expert norm (both per-layer norms and the final one)."""
    m = policy.model
    w = m.vlm_with_expert.expert_hidden_size
    state = {"cond": None}
    m.time_mlp_in = torch.nn.Linear(w, w)
    m.time_mlp_out = torch.nn.Linear(w, w)
    ex = m.vlm_with_expert.lm_expert
    for layer in ex.layers:
        layer.input_layernorm = _FiLMNorm(layer.input_layernorm, state)
        layer.post_attention_layernorm = _FiLMNorm(layer.post_attention_layernorm, state)
    ex.norm = _FiLMNorm(ex.norm, state)
    return state


def _capture_prefix(policy, modeling, batch):
    """LeRobot's own prefill for `batch`: runs predict_action_chunk with the Euler loop swapped
    for a single call that records the denoise step's prefix arguments."""
    got = {}
    real_step, real_euler = policy.model.denoise_step, modeling.euler_integrate

    def record(**k):
        got.update(k)
        return torch.zeros_like(k["x_t"])

    def once(denoise, noise, num_steps, **kw):
        denoise(noise, torch.ones(noise.shape[0]))
        return noise

    policy.model.denoise_step = record
    modeling.euler_integrate = once
    try:
        with torch.no_grad():
            policy.predict_action_chunk(batch, noise=torch.zeros(1, policy.config.chunk_size, policy.config.max_action_dim))
    finally:
        policy.model.denoise_step, modeling.euler_integrate = real_step, real_euler
    return got["prefix_pad_masks"], got["past_key_values"]


def _velocity(family, policy, prefix_pad, past_kv, x, t_tok, pad_tok, film_state):
    """One expert pass over the whole buffer with per-token times and the chunk-wise causal mask."""
    from lerobot.policies.common.vla_utils import (clone_past_key_values, create_sinusoidal_pos_embedding,
                                                   make_att_2d_masks, prepare_attention_masks_4d)

    m, cfg = policy.model, policy.config
    C = cfg.chunk_size
    nc = x.shape[1]
    pad = pad_tok[None]  # [1, NC] bool
    keep = pad[..., None].to(x.dtype)
    width = m.action_in_proj.out_features
    emb = create_sinusoidal_pos_embedding(t_tok, width, cfg.min_period, cfg.max_period, device=x.device)
    emb = emb.to(x.dtype)[None]  # [1, NC, W]
    cond = F.silu(m.time_mlp_out(F.silu(m.time_mlp_in(emb)))) * keep
    act = m.action_in_proj(x)
    if family == "smolvla":
        tokens = m.action_time_mlp_out(F.silu(m.action_time_mlp_in(torch.cat([act, emb], dim=2)))) * keep
        film_state["cond"] = cond
    else:
        tokens = act * keep
    marks = torch.tensor([[1 if i % C == 0 else 0 for i in range(nc)]])
    p = prefix_pad.shape[1]
    full = torch.cat([prefix_pad[:, None, :].expand(1, nc, p), make_att_2d_masks(pad, marks)], dim=2)
    pos = prefix_pad.sum(-1)[:, None] + torch.cumsum(pad.long(), dim=1) - 1
    if family == "smolvla":
        out, _ = m.vlm_with_expert.forward(attention_mask=full, position_ids=pos, past_key_values=past_kv,
                                           inputs_embeds=[None, tokens], use_cache=cfg.use_cache)
        if past_kv is not None:
            past_kv.crop(p)
    else:
        m.paligemma_with_expert.gemma_expert.model.config._attn_implementation = "eager"
        out, _ = m.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(full), position_ids=pos,
            past_key_values=clone_past_key_values(past_kv), inputs_embeds=[None, tokens], use_cache=False,
            adarms_cond=[None, cond])
    return m.action_out_proj(out[1].to(torch.float32))


def _stream(family, policy, modeling, batch, n, noise0, fresh, ticks, film_state=None):
    """`ticks` streaming ticks from a reset whose slot 0 holds `noise0`; tick k's fresh slot takes
    `fresh[k]`. Returns the velocity of every tick and the chunks popped (None while cold)."""
    cfg = policy.config
    C, A = cfg.chunk_size, cfg.max_action_dim
    prefix_pad, past_kv = _capture_prefix(policy, modeling, batch)
    x = torch.zeros(1, n * C, A)
    x[:, :C] = noise0
    vs, chunks = [], []
    for k in range(ticks):
        real = min(k + 1, n)
        if real < n:  # cold start: the first k+1 slots are real, at the reference's times
            t_slot = [(n - real + 1 + i) / n if i < real else 1.0 for i in range(n)]
        else:
            t_slot = [(i + 1) / n for i in range(n)]
        t_tok = torch.tensor([t_slot[i // C] for i in range(n * C)], dtype=torch.float32)
        pad_tok = torch.tensor([i // C < real for i in range(n * C)])
        with torch.no_grad():
            v = _velocity(family, policy, prefix_pad, past_kv, x, t_tok, pad_tok, film_state)
        vs.append(v[0].clone())
        x = x - v / n
        if real < n:
            x[:, (real + 1) * C:] = 0
            x[:, real * C:(real + 1) * C] = fresh[k]
            chunks.append(None)
        else:
            chunks.append(x[0, :C].clone())
            nxt = torch.zeros_like(x)
            nxt[:, :(n - 1) * C] = x[:, C:]
            nxt[:, (n - 1) * C:] = fresh[k]
            x = nxt
    return vs, chunks


def _flashvla_config(d, kind, n, cold_start="zero_delta", extra=None):
    """The saved LeRobot config, re-typed as FlashVLA's streaming variant."""
    import json

    p = os.path.join(d, "config.json")
    with open(p) as f:
        c = json.load(f)
    c["type"] = kind
    c["num_buffer_slots"] = n
    c["cold_start_mode"] = cold_start
    c.update(extra or {})
    with open(p, "w") as f:
        json.dump(c, f, indent=4)


def _run_streaming(job, d, family, policy, modeling, pre, post, images, state, task, gen, n, film_state=None):
    cfg = policy.config
    C, A = cfg.chunk_size, cfg.max_action_dim
    ticks = n + 1  # the cold start, the first chunk, one shift
    noise0 = torch.randn((C, A), generator=gen)
    fresh = torch.randn((ticks, C, A), generator=gen)
    batch = pre({**{k: v.clone() for k, v in images.items()}, "observation.state": state.clone(), "task": task})
    vs, chunks = _stream(family, policy, modeling, batch, n, noise0, fresh, ticks, film_state)
    dim = cfg.output_features["action"].shape[0]
    _save_inputs(d, batch, images, state, task, noise0[None])
    out = {"noise.fresh": fresh.contiguous()}
    for k, v in enumerate(vs):
        out[f"tick.{k}.v"] = v.contiguous()
    for k, c in enumerate(chunks):
        if c is not None:
            normalized = c[:, :dim].contiguous()
            out[f"tick.{k}.action.normalized"] = normalized
            out[f"tick.{k}.action"] = post(normalized[None])[0].contiguous()
    save_file(out, os.path.join(d, "outputs.safetensors"), metadata=_meta(job, slots=n, ticks=ticks))
    print(f"wrote {d}: {sorted(os.listdir(d))}; {ticks} ticks, chunks at {[k for k, c in enumerate(chunks) if c is not None]}")


def pi05_flashvla(bf16=False):
    """A `pi05-flashvla` checkpoint (FlashVLA adds no tensors to π0.5: it reuses time_mlp_* and the
    adaRMS dense layers with per-token times) and the reference stream: `noise` (slot 0 at
    reset) in the inputs, `noise.fresh` [ticks, C, A] and per tick `tick.{k}.v` (the velocity over
    the whole buffer) and, from tick N−1 on, `tick.{k}.action(.normalized)`. With `bf16`,
    LeRobot's `dtype="bfloat16"` load, as `pi05_bf16`."""
    from lerobot.policies.pi05 import modeling_pi05

    d = os.path.join(OUT, "pi05_flashvla_tiny_bf16" if bf16 else "pi05_flashvla_tiny")
    n = 3
    policy, cfg, pre, post, images, state, gen = _pi05(d, bf16=bf16, chunk=4)
    _per_token_adarms()
    _flashvla_config(d, "pi05-flashvla", n, extra={"state_cond": False})
    _run_streaming("pi05_flashvla", d, "pi05", policy, modeling_pi05, pre, post, images, state, PI05_TASK, gen, n)


def smolvla_flashvla():
    """A `smolvla-flashvla` checkpoint (SmolVLA + time_mlp_* + a FiLM dense in every expert norm)
    and its reference stream, as `pi05_flashvla`."""
    from lerobot.policies.smolvla import modeling_smolvla

    d = os.path.join(OUT, "smolvla_flashvla_tiny")
    n = 3
    policy, cfg, pre, post, images, state, gen, film = _smolvla(d, chunk=4, film=True)
    _flashvla_config(d, "smolvla-flashvla", n, extra={"use_adarms_time_cond": True})
    cwd = os.getcwd()
    os.chdir(d)
    try:
        _run_streaming("smolvla_flashvla", d, "smolvla", policy, modeling_smolvla, pre, post, images, state,
                       "pick up the black bowl", gen, n, film)
    finally:
        os.chdir(cwd)


if __name__ == "__main__":
    jobs = {"processors": processors, "prompts": prompts, "smolvla": smolvla_policy,
            "smolvla_bf16": lambda: smolvla_policy(bf16=True), "pi05": pi05_policy,
            "pi05_bf16": lambda: pi05_policy(bf16=True), "pi05_flashvla": pi05_flashvla,
            "pi05_flashvla_bf16": lambda: pi05_flashvla(bf16=True),
            "smolvla_flashvla": smolvla_flashvla}
    for what in sys.argv[1:] or list(jobs):
        jobs[what]()
