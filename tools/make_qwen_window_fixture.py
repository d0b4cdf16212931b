#!/usr/bin/env python3
"""The patch layout of Qwen2.5-VL's vision tower, as HF transformers computes it, for
tests/fixtures/lingbot/qwen_windows.json (LingBot-VLA's tower, issue 29).

For each patch grid (h, w) of one image, 14-px patches, ×2 spatial merge and 112-px windows (the
released Qwen2.5-VL and LingBot-VLA settings):
- `window_index`: the merged units (2×2 patches, row-major over the merged grid) in the order
  the window-attention blocks see them (`get_window_index`);
- `cu_window_seqlens`: the windows' patch boundaries (after `unique_consecutive`, as `forward`
  does: empty padding windows vanish);
- `pos`: each patch's (h, w) RoPE ids in that order (`rot_pos_emb`'s ids, reordered by
  `window_index` as `forward` reorders the embeddings).

    ~/flashvla-dev/bin/python tools/make_qwen_window_fixture.py

Needs transformers with Qwen2.5-VL (≥ 4.49); the version is recorded in the fixture.
"""

import json
import os

import torch
import transformers
from transformers.models.qwen2_5_vl.configuration_qwen2_5_vl import Qwen2_5_VLVisionConfig
from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VisionTransformerPretrainedModel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "lingbot", "qwen_windows.json")
# Patch grids: 224² (16 × 16, the LingBot views), sides that are not multiples of the 8-patch
# window, thin and tiny ones.
GRIDS = [(16, 16), (12, 20), (6, 10), (8, 8), (2, 2), (18, 4), (10, 26)]


def main():
    cfg = Qwen2_5_VLVisionConfig(depth=1, hidden_size=16, intermediate_size=32, num_heads=2, out_hidden_size=16,
                                 patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=112,
                                 fullatt_block_indexes=[0])
    tower = Qwen2_5_VisionTransformerPretrainedModel._from_config(cfg)
    # The rotary embedding's frequency table, replaced by the identity: rot_pos_emb then returns
    # the (h, w) ids themselves.
    tower.rotary_pos_emb.forward = lambda n: torch.arange(n, dtype=torch.float32)[:, None]
    cases = []
    for h, w in GRIDS:
        thw = torch.tensor([[1, h, w]])
        ids = tower.rot_pos_emb(thw).round().to(torch.int64)  # [h·w, 2] in merge order
        window_index, cu = tower.get_window_index(thw)
        cu = torch.unique_consecutive(torch.tensor(cu, dtype=torch.int64))
        unit = tower.spatial_merge_unit
        pos = ids.reshape(-1, unit, 2)[window_index].reshape(-1, 2)
        cases.append({"grid": [h, w], "window_index": window_index.tolist(), "cu_window_seqlens": cu.tolist(),
                      "pos": pos.tolist()})
    meta = {"transformers": transformers.__version__, "patch_size": 14, "spatial_merge_size": 2,
            "window_size": 112, "made_by": "tools/make_qwen_window_fixture.py"}
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump({"meta": meta, "cases": cases}, f)
        f.write("\n")
    print(f"wrote {OUT}: {len(cases)} grids, transformers {transformers.__version__}")


if __name__ == "__main__":
    main()
