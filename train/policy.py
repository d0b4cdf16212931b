"""The tiny SmolVLA the Meta-World policies are, built from LeRobot 0.6.1's own modules, and
FlashVLA's additions to it: FiLM time conditioning in the expert norms and the multi-buffer packed
objective.

- `make_vlm` writes a small SmolVLM config and a tokenizer trained on the task prompts into a local
  folder, which `SmolVLAConfig.vlm_model_name` names, since the hub is not reachable.
- `build` makes LeRobot's `SmolVLAPolicy` and its pre/post-processors from a run config and the
  dataset's features and statistics. The stock run trains it with LeRobot's own `forward`.
- FlashVLA's additions (`install_film`), its multi-buffer objective (`flashvla_loss`, drawing
  with `BatchDraws` here) and its tick (`packed_velocity`, `tick_velocity`) are the LeRobot
  plugin's (`python/lerobot_plugin/lerobot_policy_flashvla/smolvla_flashvla.py`), which
  `lerobot-train --policy.type=flashvla` trains with: one implementation of the recipe.
"""

import json
import os
import sys

import transformers

# The plugin's source tree (train/ does not need it installed).
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python", "lerobot_plugin"))
from lerobot_policy_flashvla import smolvla_flashvla as S  # noqa: E402

# Tokens the tokenizer reserves at the top of the vocabulary for SmolVLM's image markers (unused:
# add_image_special_tokens is off, but SmolVLA reads their ids at construction).
SPECIAL = ["<pad>", "<eos>", "<bos>", "<unk>"]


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
    S.patch_processor(vocab)
    policy = SmolVLAPolicy(cfg)
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=dataset_stats)
    return policy, pre, post


# FlashVLA's additions, objective and tick: the LeRobot plugin's (one implementation for train/ and
# `lerobot-train --policy.type=flashvla`).
install_film = S.install_film
flashvla_loss = S.flashvla_loss
packed_velocity = S.packed_velocity
tick_velocity = S.tick_velocity
BatchDraws = S.BatchDraws


# ---------------------------------------------------------------------------------------------
# Checkpoints: LeRobot's layout with the VLM folder inside, names relative to the checkpoint.

VLM_DIR = "tiny_smolvlm"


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


# A checkpoint written by `train.py` back into PyTorch (LeRobot's SmolVLAPolicy, with FlashVLA's
# FiLM additions for `smolvla-flashvla`, strictly loaded) and its processors.
load_checkpoint = S.load_checkpoint
