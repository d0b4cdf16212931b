"""LeRobot's own SmolVLA and pi0.5 policies loaded from the tiny fixtures, offline, the way
tools/make_lerobot_fixtures.py built them: the fixture's local tokenizer stands in for the hub one,
SmolVLA's processor for its two special-token ids, and pi0.5's Gemma variants take the shrunken
dims its flashvla.json records."""

import contextlib
import importlib.util
import os
import types

import transformers

from conftest import ROOT


def _generator():
    spec = importlib.util.spec_from_file_location("make_lerobot_fixtures", ROOT / "tools" / "make_lerobot_fixtures.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


@contextlib.contextmanager
def _cwd(d):
    old = os.getcwd()
    os.chdir(d)
    try:
        yield
    finally:
        os.chdir(old)


def _use_tokenizer(path):
    tok = transformers.PreTrainedTokenizerFast(tokenizer_file=str(path), bos_token="<bos>", eos_token="<eos>",
                                               pad_token="<pad>", unk_token="<unk>")
    transformers.AutoTokenizer.from_pretrained = lambda *a, **k: tok


def load(d):
    """(policy, preprocessor, postprocessor) of LeRobot's native policy for fixture dir `d`."""
    import json

    from lerobot.policies.factory import make_pre_post_processors

    family = json.load(open(d / "config.json"))["type"]
    if family == "smolvla":
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy as cls

        _use_tokenizer(d / "tiny_smolvlm" / "tokenizer.json")
        transformers.AutoProcessor.from_pretrained = lambda *a, **k: types.SimpleNamespace(
            tokenizer=types.SimpleNamespace(fake_image_token_id=298, global_image_token_id=299))
    elif family == "pi05":
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as cls

        _use_tokenizer(d / "tokenizer.json")
        _generator()._tiny_pi05_factories()
    else:
        raise ValueError(f"no native LeRobot policy for {family}")
    with _cwd(d):  # SmolVLA's vlm_model_name is relative to the checkpoint
        policy = cls.from_pretrained(str(d)).eval()
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(d))
    return policy, pre, post
