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

Needs Python >= 3.12: `pip install "lerobot[smolvla,pi]==0.6.1" "torch<2.12"`.
"""

import importlib
import os
import shutil
import sys

import torch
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


def prompts():
    """Prompt token ids through LeRobot's whole preprocessor for each family (normalizer, pi0.5's
    state-in-prompt step, newline step, tokenizer step), with a tiny local tokenizer standing in
    for the hub one. Tasks include underscores, newlines, stray spaces and overlong text."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
    from transformers import PreTrainedTokenizerFast

    d = os.path.join(OUT, "prompts")
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    tok_path = os.path.join(d, "tokenizer.json")
    tiny_tokenizer(tok_path)
    hf_tok = PreTrainedTokenizerFast(tokenizer_file=tok_path, bos_token="<bos>", eos_token="<eos>",
                                     pad_token="<pad>", unk_token="<unk>")
    transformers.AutoTokenizer.from_pretrained = lambda *a, **k: hf_tok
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


def smolvla_policy(bf16=False):
    """A tiny random SmolVLA built by LeRobot from a local SmolVLM config (no hub), saved with
    save_pretrained, and run through LeRobot's preprocessor -> predict_action_chunk(noise) ->
    postprocessor. Writes the checkpoint directory (with the VLM config and tokenizer in
    `tiny_smolvlm/`, which `vlm_model_name` names), `inputs.safetensors` in `flashvla predict`'s
    format (metadata `task`), and `outputs.safetensors`: `action`, `action.normalized`, the
    prefix K/V of every VLM layer (`prefix.{i}.k/v`, [kv_heads, P, head_dim], post-RoPE) and the
    first Euler step's velocity (`v0`)."""
    import types

    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig

    d = os.path.join(OUT, "smolvla_tiny_bf16" if bf16 else "smolvla_tiny")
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
    tiny_tokenizer(tok_path)
    hf_tok = PreTrainedTokenizerFast(tokenizer_file=tok_path, bos_token="<bos>", eos_token="<eos>",
                                     pad_token="<pad>", unk_token="<unk>")
    transformers.AutoTokenizer.from_pretrained = lambda *a, **k: hf_tok
    # SmolVLA reads two special-token ids off the processor; nothing else of it is used.
    transformers.AutoProcessor.from_pretrained = lambda *a, **k: types.SimpleNamespace(
        tokenizer=types.SimpleNamespace(fake_image_token_id=298, global_image_token_id=299))

    cwd = os.getcwd()
    os.chdir(d)  # vlm_model_name is relative to the checkpoint, as flashvla resolves it
    try:
        cfg = SmolVLAConfig(
            vlm_model_name="tiny_smolvlm", load_vlm_weights=False, num_vlm_layers=4,
            self_attn_every_n_layers=2, expert_width_multiplier=0.75, resize_imgs_with_padding=(16, 16),
            chunk_size=6, n_action_steps=6, max_state_dim=8, max_action_dim=8, num_steps=3, device="cpu",
            input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
                            "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 20, 12))},
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))})
        gen = torch.Generator().manual_seed(2026)
        policy = SmolVLAPolicy(cfg).eval()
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

        image = torch.rand((3, 20, 12), generator=gen)
        state = torch.randn(5, generator=gen)
        task = "pick up the black bowl"
        noise = torch.randn((1, cfg.chunk_size, cfg.max_action_dim), generator=gen)

        captured = {}
        model = policy.model
        fwd = model.vlm_with_expert.forward

        def spy_forward(*a, **k):
            out = fwd(*a, **k)
            if "prefix" not in captured and k.get("inputs_embeds", [None])[0] is not None:
                captured["prefix"] = _cache_kv(out[1])
            return out

        model.vlm_with_expert.forward = spy_forward
        step = model.denoise_step

        def spy_step(*a, **k):
            v = step(*a, **k)
            captured.setdefault("v0", v.detach().clone())
            return v

        model.denoise_step = spy_step
        batch = pre({"observation.images.top": image.clone(), "observation.state": state.clone(), "task": task})
        with torch.no_grad():
            normalized = policy.predict_action_chunk(batch, noise=noise.clone())
        action = post(normalized)
    finally:
        os.chdir(cwd)

    ids = batch["observation.language.tokens"][0]
    save_file({"observation.images.top": image, "observation.state": state,
               "observation.language.tokens": ids.to(torch.int64).contiguous(),
               "observation.language.attention_mask": batch["observation.language.attention_mask"][0].to(torch.int64).contiguous(),
               "noise": noise[0].contiguous()},
              os.path.join(d, "inputs.safetensors"), metadata={"task": task})
    out = {"action": action[0].contiguous(), "action.normalized": normalized[0].contiguous(),
           "v0": captured["v0"][0].contiguous()}
    for i, (k, v) in enumerate(captured["prefix"]):
        out[f"prefix.{i}.k"] = k[0].contiguous()
        out[f"prefix.{i}.v"] = v[0].contiguous()
    save_file(out, os.path.join(d, "outputs.safetensors"),
              metadata={"generator": "tools/make_lerobot_fixtures.py smolvla",
                        "lerobot": __import__("lerobot").__version__, "torch": torch.__version__})
    print(f"wrote {d}: {sorted(os.listdir(d))}; action {tuple(action.shape)}")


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
    from transformers import GemmaConfig, PaliGemmaConfig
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
    real = m.get_gemma_config
    m.get_gemma_config = lambda v: m.GemmaConfig(**(PI05_VLM if v == "gemma_2b" else PI05_EXPERT))
    return real


def pi05_policy(bf16=False):
    """A tiny random π0.5 built by LeRobot (`PI05Policy`, dims shrunk as above), saved with
    save_pretrained, and run through LeRobot's preprocessor (quantile normalisation, the
    state-in-prompt step, the tokenizer with padding to `tokenizer_max_length`) ->
    predict_action_chunk(noise) -> postprocessor. Two cameras, the second narrower than tall, so
    both of π0.5's centred paddings are exercised. Same outputs as the SmolVLA job: `action`,
    `action.normalized`, `prefix.{i}.k/v` ([kv_heads, P, head_dim], LeRobot's padded prefix:
    images then the padded prompt) and `v0`. With `bf16`, LeRobot's own `dtype="bfloat16"`
    load: everything bf16 but the vision path and the norms."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
    from transformers import PreTrainedTokenizerFast
    import json

    d = os.path.join(OUT, "pi05_tiny_bf16" if bf16 else "pi05_tiny")
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    tok_path = os.path.join(d, "tokenizer.json")
    tiny_tokenizer(tok_path)
    hf_tok = PreTrainedTokenizerFast(tokenizer_file=tok_path, bos_token="<bos>", eos_token="<eos>",
                                     pad_token="<pad>", unk_token="<unk>")
    transformers.AutoTokenizer.from_pretrained = lambda *a, **k: hf_tok
    _tiny_pi05_factories()
    cfg = PI05Config(
        dtype="bfloat16" if bf16 else "float32", chunk_size=6, n_action_steps=6, max_state_dim=8,
        max_action_dim=8, num_inference_steps=3, image_resolution=(16, 16), tokenizer_max_length=40,
        device="cpu",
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
    task = "put_the cream cheese\nin the bowl "
    noise = torch.randn((1, cfg.chunk_size, cfg.max_action_dim), generator=gen)

    captured = {}
    model = policy.model
    fwd = model.paligemma_with_expert.forward

    def spy_forward(*a, **k):
        out = fwd(*a, **k)
        if "prefix" not in captured and k.get("inputs_embeds", [None])[0] is not None:
            captured["prefix"] = _cache_kv(out[1])
        return out

    model.paligemma_with_expert.forward = spy_forward
    step = model.denoise_step

    def spy_step(*a, **k):
        v = step(*a, **k)
        captured.setdefault("v0", v.detach().clone())
        return v

    model.denoise_step = spy_step
    batch = pre({**{k: v.clone() for k, v in images.items()}, "observation.state": state.clone(), "task": task})
    with torch.no_grad():
        normalized = policy.predict_action_chunk(batch, noise=noise.clone())
    action = post(normalized)

    ids = batch["observation.language.tokens"][0]
    mask = batch["observation.language.attention_mask"][0]
    save_file({**images, "observation.state": state,
               "observation.language.tokens": ids.to(torch.int64).contiguous(),
               "observation.language.attention_mask": mask.to(torch.int64).contiguous(),
               "noise": noise[0].contiguous()},
              os.path.join(d, "inputs.safetensors"), metadata={"task": task})
    out = {"action": action[0].contiguous(), "action.normalized": normalized[0].contiguous(),
           "v0": captured["v0"][0].float().contiguous()}
    for i, (k, v) in enumerate(captured["prefix"]):
        out[f"prefix.{i}.k"] = k[0].float().contiguous()
        out[f"prefix.{i}.v"] = v[0].float().contiguous()
    save_file(out, os.path.join(d, "outputs.safetensors"),
              metadata={"generator": "tools/make_lerobot_fixtures.py pi05", "prompt_valid": str(int(mask.sum())),
                        "lerobot": __import__("lerobot").__version__, "torch": torch.__version__})
    print(f"wrote {d}: {sorted(os.listdir(d))}; action {tuple(action.shape)}; prompt {int(mask.sum())}/{mask.shape[0]}")


if __name__ == "__main__":
    jobs = {"processors": processors, "prompts": prompts, "smolvla": smolvla_policy,
            "smolvla_bf16": lambda: smolvla_policy(bf16=True), "pi05": pi05_policy,
            "pi05_bf16": lambda: pi05_policy(bf16=True)}
    for what in sys.argv[1:] or list(jobs):
        jobs[what]()
