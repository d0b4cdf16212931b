#!/usr/bin/env python3
"""Reference outputs for flashvla's Qwen2.5-VL vision tower (LingBot-VLA's), from Hugging Face
transformers 4.51.3 — the version LingBot-VLA vendors — and its own modules:
`Qwen2VLImageProcessor` (patchify only) then `Qwen2_5_VisionTransformerPretrainedModel`. Tiny
random configurations, built offline, eager attention, f32.

Writes tests/fixtures/lingbot/qwen_tower_{16,24}.safetensors holding the weights under
flashvla's canonical names (`vision.*`: HF's names with `blocks.N.` → `layers.N.` and
`patch_embed.proj.weight` → `patch_embed.weight`, the raw Conv3d kernel [D, 3, T, p, p]), the
input image (`input.image`, [3, S, S] in [-2, 2], standing for an already CLIP-normalised image),
the reference output (`expected.tokens`, [(S/p/2)², out], in merge order as HF returns it) and
two debugging tensors in window order: `debug.embedded` (the patch embedding after HF's window
reorder, what block 0 sees) and `debug.blocks` (the last block's output, what the merger sees).
The config sits in the metadata, in flashvla's format.

    ~/lingbot-ref/bin/python tools/make_qwen_tower_fixture.py [16] [24]

The venv: `~/flashvla-dev/bin/python -m venv ~/lingbot-ref`, then
`~/lingbot-ref/bin/pip install "transformers==4.51.3" "numpy==2.2.6" pillow` (pulls tokenizers
0.21.4, huggingface-hub 0.36.2, safetensors 0.8.0), and only then borrow flashvla-dev's torch
without reinstalling it: `echo ~/flashvla-dev/lib/python3.12/site-packages >
~/lingbot-ref/lib/python3.12/site-packages/flashvla-dev-torch.pth`. A .pth line is appended to
sys.path after the venv's own site-packages, so transformers 4.51.3 shadows flashvla-dev's 5.x
(check: `~/lingbot-ref/bin/python -c "import transformers, torch; print(transformers.__version__,
torch.__version__)"` → `4.51.3 2.11.0+cu130`). numpy is pinned to flashvla-dev's so torch sees
the numpy it was installed with. CI does not run this; it runs the Rust test against the
committed fixtures.

What HF 4.51.3's modeling_qwen2_5_vl.py does (checked by reading it; the cheap ones are also
asserted below):
- RMSNorm (`Qwen2RMSNorm`, norm1/norm2/merger.ln_q): eps 1e-6 hard-coded in the modules (not
  read from the config); x cast to f32, x · rsqrt(mean(x²) + eps), cast back to the input dtype,
  *then* times the weight (so in bf16 the weight product is done in bf16; f32 here).
- Vision RoPE: `Qwen2_5_VisionRotaryEmbedding(head_dim // 2)`, θ = 10000, so head_dim/4
  frequencies f_i = θ^(-2i/(head_dim/2)) = θ^(-4i/head_dim), i < head_dim/4. A patch at (h, w)
  gets the angles cat(h·f, w·f) (head_dim/2 of them, h section then w section, the same f for
  both); `emb = cat(angles, angles)` over head_dim and q·cos + rotate_half(q)·sin with
  rotate_half(x) = cat(-x[d/2:], x[:d/2]), in f32, on q and k of every head. The (h, w) ids are
  the patch's row and column in the patch grid.
- Attention: one qkv Linear (with bias), rows split as (3, heads, head_dim); scores
  q·kᵀ / sqrt(head_dim), mask = finfo(f32).min outside the block-diagonal of cu_seqlens
  (windows in window-attention blocks, the whole image in `fullatt_block_indexes` blocks),
  softmax in f32, then proj (with bias). Pre-norm residual blocks: x + attn(norm1(x)), then
  x + mlp(norm2(x)).
- MLP: down(act(gate(x)) · up(x)), all three Linear with bias, act = ACT2FN[hidden_act] =
  SiLU for "silu".
- Merger: ln_q (RMSNorm, eps 1e-6) on each of the D-wide rows, then `.view(-1, 4·D)`, i.e. 4
  consecutive rows in window order (one merge unit: its 2×2 patches row-major) concatenated,
  then Linear(4D, 4D) → `nn.GELU()` (exact erf, approximate="none") → Linear(4D, out). The
  merged rows are then put back in merge (row-major unit) order by argsort(window_index).
- Patch embedding: `view(-1, 3, T, p, p)` of each pixel_values row, then Conv3d with stride =
  kernel and no bias; the processor's columns are (channel, temporal, py, px), and a still
  image is duplicated to T = 2 frames. Rows come in merge order: unit row, unit column, then
  the 2×2 patches of the unit row-major.
- Windows: `window_size // spatial_merge_size // patch_size` merged units a side; a grid side
  that is a multiple of it still gets one padding window, empty and dropped by
  unique_consecutive.
"""

import json
import math
import os
import sys

import torch
import transformers
from safetensors.torch import save_file
from transformers import Qwen2VLImageProcessor
from transformers.models.qwen2_5_vl.configuration_qwen2_5_vl import Qwen2_5_VLVisionConfig
from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import (
    Qwen2_5_VisionTransformerPretrainedModel,
    Qwen2_5_VLVisionAttention,
    Qwen2RMSNorm,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "lingbot")
TRANSFORMERS = "4.51.3"

COMMON = dict(hidden_size=32, intermediate_size=40, patch_size=2, temporal_patch_size=2, spatial_merge_size=2,
              window_size=8, hidden_act="silu", in_channels=3)
CASES = {
    # 8×8 patches, 4×4 merged units, 2×2 windows of 16 patches, 16 tokens.
    "16": dict(seed=1616, image_size=16, depth=3, num_heads=2, out_hidden_size=48, fullatt_block_indexes=[1]),
    # 12×12 patches, 6×6 merged units, 3×3 windows of 16 patches, 36 tokens.
    "24": dict(seed=2424, image_size=24, depth=4, num_heads=4, out_hidden_size=40, fullatt_block_indexes=[0, 3]),
}


def canonical_name(k, depth):
    """HF's state-dict key → flashvla's canonical vision name (None: unknown, an error)."""
    if k == "patch_embed.proj.weight":
        return "vision.patch_embed.weight"
    if k.startswith("blocks."):
        n, rest = k.removeprefix("blocks.").split(".", 1)
        known = {"norm1.weight", "norm2.weight", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight",
                 "attn.proj.bias"} | {f"mlp.{m}.{t}" for m in ("gate_proj", "up_proj", "down_proj")
                                      for t in ("weight", "bias")}
        return f"vision.layers.{n}.{rest}" if int(n) < depth and rest in known else None
    if k in {"merger.ln_q.weight", "merger.mlp.0.weight", "merger.mlp.0.bias", "merger.mlp.2.weight",
             "merger.mlp.2.bias"}:
        return "vision." + k
    return None


def randomize(module, gen):
    # Away from the default init (unit norms, zero biases, N(0, 0.02) weights): RMSNorm gains
    # 1 ± 0.1, biases ±0.1, weights uniform ±1/sqrt(fan_in), so a mix-up cannot pass.
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "norm" in name or "ln_q" in name:
                p.copy_(1.0 + 0.2 * (torch.rand(p.shape, generator=gen) - 0.5))
            elif name.endswith("bias"):
                p.copy_(0.2 * (torch.rand(p.shape, generator=gen) - 0.5))
            else:
                fan_in = p[0].numel()
                p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) / fan_in**0.5)


def check_facts(tower, cfg):
    """The facts of the docstring that can be read off the modules."""
    head_dim = cfg.hidden_size // cfg.num_heads
    norms = [m for m in tower.modules() if isinstance(m, Qwen2RMSNorm)]
    assert len(norms) == 2 * cfg.depth + 1 and all(m.variance_epsilon == 1e-6 for m in norms)
    assert all(isinstance(b.attn, Qwen2_5_VLVisionAttention) for b in tower.blocks), "not eager attention"
    assert all(isinstance(b.mlp.act_fn, torch.nn.SiLU) for b in tower.blocks)
    gelu = tower.merger.mlp[1]
    assert isinstance(gelu, torch.nn.GELU) and gelu.approximate == "none"
    f = 10000.0 ** (-torch.arange(0, head_dim // 2, 2, dtype=torch.float32) / (head_dim // 2))
    assert tower.rotary_pos_emb.inv_freq.shape == (head_dim // 4,)
    torch.testing.assert_close(tower.rotary_pos_emb.inv_freq, f, rtol=0, atol=0)


def patchify(image, p, t, m):
    """By hand: [3, S, S] → [(S/p)², 3·t·p·p], rows in merge order, columns (c, t, py, px)."""
    c, s, _ = image.shape
    g = s // p
    x = image[None].expand(t, c, s, s)  # the still frame, duplicated to t frames
    x = x.reshape(t, c, g // m, m, p, g // m, m, p)  # t, c, uh, mh, py, uw, mw, px
    x = x.permute(2, 5, 3, 6, 1, 0, 4, 7)  # uh, uw, mh, mw, c, t, py, px
    return x.reshape(g * g, c * t * p * p)


def build(name):
    case = CASES[name]
    size = case["image_size"]
    gen = torch.Generator().manual_seed(case["seed"])
    cfg = Qwen2_5_VLVisionConfig(**COMMON, depth=case["depth"], num_heads=case["num_heads"],
                                 out_hidden_size=case["out_hidden_size"],
                                 fullatt_block_indexes=case["fullatt_block_indexes"])
    cfg._attn_implementation = "eager"
    tower = Qwen2_5_VisionTransformerPretrainedModel(cfg).float().eval()
    check_facts(tower, cfg)
    randomize(tower, gen)

    tensors = {}
    state = tower.state_dict()
    print(f"case {name}: HF state dict keys: {list(state)}")
    for k, v in state.items():
        canon = canonical_name(k, cfg.depth)
        if canon is None:
            sys.exit(f"unmapped HF key {k!r}")
        tensors[canon] = v.detach().float().contiguous()
    expected = {"vision.patch_embed.weight", "vision.merger.ln_q.weight"} | {
        f"vision.merger.mlp.{i}.{t}" for i in (0, 2) for t in ("weight", "bias")} | {
        f"vision.layers.{n}.{k}" for n in range(cfg.depth) for k in (
            "norm1.weight", "norm2.weight", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias",
            *(f"mlp.{m}.{t}" for m in ("gate_proj", "up_proj", "down_proj") for t in ("weight", "bias")))}
    if set(tensors) != expected:
        sys.exit(f"weight names: missing {sorted(expected - set(tensors))}, extra {sorted(set(tensors) - expected)}")
    d, p, t = cfg.hidden_size, cfg.patch_size, cfg.temporal_patch_size
    assert tensors["vision.patch_embed.weight"].shape == (d, 3, t, p, p)

    image = torch.rand((3, size, size), generator=gen) * 4 - 2
    proc = Qwen2VLImageProcessor(do_resize=False, do_rescale=False, do_normalize=False, do_convert_rgb=False,
                                 patch_size=p, temporal_patch_size=t, merge_size=cfg.spatial_merge_size)
    batch = proc(images=image.numpy(), return_tensors="pt", input_data_format="channels_first")
    pixel_values, grid_thw = batch["pixel_values"], batch["image_grid_thw"]
    g = size // p
    assert grid_thw.tolist() == [[1, g, g]], grid_thw
    assert pixel_values.dtype == torch.float32 and pixel_values.shape == (g * g, 3 * t * p * p)
    assert torch.equal(pixel_values, patchify(image, p, t, cfg.spatial_merge_size)), "processor ≠ by-hand patchify"

    seen = {}
    hooks = [tower.blocks[0].register_forward_pre_hook(lambda m, a: seen.setdefault("embedded", a[0].clone())),
             tower.merger.register_forward_pre_hook(lambda m, a: seen.setdefault("blocks", a[0].clone()))]
    with torch.no_grad():
        tokens = tower(pixel_values, grid_thw=grid_thw)
        # The window reorder, redone by hand: block 0 sees the embedding in window order.
        window_index, _ = tower.get_window_index(grid_thw)
        unit = tower.spatial_merge_unit
        embedded = tower.patch_embed(pixel_values).reshape(-1, unit, d)[window_index].reshape(-1, d)
    for h in hooks:
        h.remove()
    torch.testing.assert_close(seen["embedded"], embedded, rtol=0, atol=0)
    n_tokens = (g // cfg.spatial_merge_size) ** 2
    assert tokens.shape == (n_tokens, cfg.out_hidden_size) and seen["blocks"].shape == (g * g, d)

    tensors["input.image"] = image.contiguous()
    tensors["expected.tokens"] = tokens.float().contiguous()
    tensors["debug.embedded"] = seen["embedded"].float().contiguous()
    tensors["debug.blocks"] = seen["blocks"].float().contiguous()
    vision_config = {
        "hidden_size": d, "intermediate_size": cfg.intermediate_size, "num_hidden_layers": cfg.depth,
        "num_attention_heads": cfg.num_heads, "patch_size": p, "image_size": size, "layer_norm_eps": 1e-6,
        "tower": {"kind": "qwen2_5", "temporal_patch_size": t, "spatial_merge_size": cfg.spatial_merge_size,
                  "window_size": cfg.window_size, "fullatt_block_indexes": list(cfg.fullatt_block_indexes)},
        "connector": {"kind": "patch_merger", "out_dim": cfg.out_hidden_size},
    }
    meta = {"vision_config": json.dumps(vision_config, separators=(",", ":")),
            "generator": "tools/make_qwen_tower_fixture.py", "torch": torch.__version__,
            "transformers": transformers.__version__}
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, f"qwen_tower_{name}.safetensors")
    save_file(tensors, path, metadata=meta)
    print(f"wrote {path}: {len(tensors)} tensors, tokens {tuple(tokens.shape)}, "
          f"{math.ceil(os.path.getsize(path) / 1024)} KiB")


if __name__ == "__main__":
    if transformers.__version__ != TRANSFORMERS:
        sys.exit(f"needs transformers {TRANSFORMERS} (LingBot-VLA's), found {transformers.__version__}; "
                 "see the docstring for the venv")
    for name in sys.argv[1:] or list(CASES):
        build(name)
