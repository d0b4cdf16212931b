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


if __name__ == "__main__":
    for what in sys.argv[1:] or ["processors", "prompts"]:
        {"processors": processors, "prompts": prompts}[what]()
