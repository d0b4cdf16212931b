#!/usr/bin/env python3
"""Reference outputs for flashvla's SigLIP vision tower + connectors, from Hugging Face
transformers' own modules (what LeRobot's SmolVLA and pi0.5 run): `SiglipVisionModel`, then
SmolVLM's `Idefics3Connector` (pixel shuffle + bias-free projection) or PaliGemma's
`multi_modal_projector` linear. Tiny random configurations, built offline.

Writes tests/fixtures/vision_{smolvla,pi05}.safetensors holding the weights under flashvla's
canonical names (`vision.*`), the input image (`input.image`, [3, S, S] in [-1, 1]) and the
reference output (`expected.tokens`, [tokens, out_dim]); the config sits in the metadata.

Needs Python >= 3.12 with torch and transformers (e.g. `pip install "lerobot[smolvla,pi]==0.6.1"
"torch<2.12"`). CI does not run this; it runs the Rust test against the committed fixtures.
"""

import json
import os
import sys

import torch
from safetensors.torch import save_file
from transformers import Idefics3Config, SiglipVisionConfig, SiglipVisionModel
from transformers.models.idefics3.modeling_idefics3 import Idefics3Connector

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures")


def tower_tensors(model):
    """SiglipVisionModel state dict → flashvla's canonical vision names."""
    out = {}
    for k, v in model.state_dict().items():
        k = k.removeprefix("vision_model.")
        k = k.replace("embeddings.patch_embedding", "patch_embedding")
        k = k.replace("embeddings.position_embedding", "position_embedding")
        k = k.replace("encoder.layers.", "layers.")
        if k.startswith("head.") or k == "embeddings.position_ids":
            continue
        out["vision." + k] = v.detach().float().contiguous()
    return out


def randomize(module, gen):
    # Away from the default init: LayerNorms with non-trivial gains and biases, so a mix-up of
    # weight and bias cannot pass.
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "layer_norm" in name or "layernorm" in name:
                if name.endswith("weight"):
                    p.copy_(1.0 + 0.2 * (torch.rand(p.shape, generator=gen) - 0.5))
                else:
                    p.copy_(0.1 * (torch.rand(p.shape, generator=gen) - 0.5))
            else:
                fan_in = p.shape[-1] if p.dim() > 1 else p.shape[0]
                p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) / fan_in**0.5)


def build(kind):
    gen = torch.Generator().manual_seed(1234 if kind == "smolvla" else 4321)
    if kind == "smolvla":
        vc = SiglipVisionConfig(hidden_size=32, intermediate_size=48, num_hidden_layers=2,
                                num_attention_heads=2, patch_size=4, image_size=16,
                                hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6)
        connector = {"kind": "pixel_shuffle", "scale": 2, "out_dim": 64}
    else:
        vc = SiglipVisionConfig(hidden_size=24, intermediate_size=40, num_hidden_layers=2,
                                num_attention_heads=2, patch_size=3, image_size=15,
                                hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6)
        connector = {"kind": "linear", "out_dim": 64}
    vc._attn_implementation = "eager"
    tower = SiglipVisionModel(vc).eval()
    randomize(tower, gen)
    tensors = tower_tensors(tower)
    if kind == "smolvla":
        cc = Idefics3Config(vision_config=vc.to_dict(), text_config={"hidden_size": 64}, scale_factor=2)
        head = Idefics3Connector(cc).eval()
        randomize(head, gen)
        tensors["vision.connector.weight"] = head.modality_projection.proj.weight.detach().contiguous()
    else:
        head = torch.nn.Linear(vc.hidden_size, 64, bias=True)
        randomize(head, gen)
        tensors["vision.connector.weight"] = head.weight.detach().contiguous()
        tensors["vision.connector.bias"] = head.bias.detach().contiguous()

    image = torch.rand((1, 3, vc.image_size, vc.image_size), generator=gen) * 2 - 1
    with torch.no_grad():
        feats = tower(pixel_values=image).last_hidden_state  # post_layernorm applied
        tokens = head(feats)[0]
    tensors["input.image"] = image[0].contiguous()
    tensors["expected.tokens"] = tokens.contiguous()
    cfg = {
        "hidden_size": vc.hidden_size, "intermediate_size": vc.intermediate_size,
        "num_hidden_layers": vc.num_hidden_layers, "num_attention_heads": vc.num_attention_heads,
        "patch_size": vc.patch_size, "image_size": vc.image_size,
        "layer_norm_eps": vc.layer_norm_eps, "connector": connector,
    }
    meta = {"vision_config": json.dumps(cfg), "generator": "tools/make_vision_fixtures.py",
            "torch": torch.__version__, "transformers": __import__("transformers").__version__}
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, f"vision_{kind}.safetensors")
    save_file(tensors, path, metadata=meta)
    print(f"wrote {path}: {len(tensors)} tensors, tokens {tuple(tokens.shape)}")


def preprocessing():
    """LeRobot's own image preparation: SmolVLA's `resize_with_pad` (left/top) and pi0.5's
    `resize_with_pad_torch` (centred, clamped), each followed by x*2-1, at model sizes 16 and 15."""
    from lerobot.policies.common.vla_utils import resize_with_pad, resize_with_pad_torch

    gen = torch.Generator().manual_seed(77)
    inputs = {
        "in.f32": torch.rand((3, 37, 23), generator=gen),
        "in.small": torch.rand((3, 7, 5), generator=gen),
        "in.u8": torch.randint(0, 256, (30, 50, 3), generator=gen, dtype=torch.uint8),
    }
    out = dict(inputs)
    for name, x in inputs.items():
        chw = x.permute(2, 0, 1).float() / 255.0 if x.dtype == torch.uint8 else x
        smol = resize_with_pad(chw[None], 16, 16, pad_value=0)[0] * 2.0 - 1.0
        pi = resize_with_pad_torch(chw.permute(1, 2, 0)[None], 15, 15)[0].permute(2, 0, 1) * 2.0 - 1.0
        out[f"smolvla.{name.removeprefix('in.')}"] = smol.contiguous()
        out[f"pi05.{name.removeprefix('in.')}"] = pi.contiguous()
    path = os.path.join(OUT, "image_prep.safetensors")
    save_file({k: v.contiguous() for k, v in out.items()}, path,
              metadata={"generator": "tools/make_vision_fixtures.py", "torch": torch.__version__})
    print(f"wrote {path}")


if __name__ == "__main__":
    for kind in sys.argv[1:] or ["smolvla", "pi05", "preprocessing"]:
        preprocessing() if kind == "preprocessing" else build(kind)
