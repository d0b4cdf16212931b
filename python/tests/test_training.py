"""The plugin's training side (issue 28): `lerobot-train --policy.type=flashvla --policy.init=DIR`
fine-tunes a SmolVLA or π0.5 checkpoint into a streaming FlashVLA one on a LeRobot v3 dataset.

- Its loss is train/'s loss (the recipe the shipped Meta-World checkpoints were trained with) on
  the same batch, draws and weights.
- lerobot-train's saved checkpoint (tiny SmolVLA, tiny π0.5) streams in flashvla as it is,
  chunk for chunk what the plugin's PyTorch stream decodes from the same noise.
- Two processes under `accelerate launch --cpu` end where one process with the same global batch
  ends, and a run stopped at a checkpoint resumes to where an unbroken run ends.
- Datasets that don't fit the policy are errors that say what to change, before any step.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import flashvla_rs
import lerobot_policy_flashvla  # noqa: F401  (registers the `flashvla` policy type)
import tiny_dataset
from conftest import ROOT, fixture

FIXTURE = fixture("smolvla_tiny")  # LeRobot's layout: top camera 20x12, state 5, action 4 (max 8)
CAMERAS = {"observation.images.top": (20, 12)}
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false", "OMP_NUM_THREADS": "1",
       "WANDB_MODE": "disabled"}


@pytest.fixture(scope="session")
def smolvla(tmp_path_factory):
    """The tiny SmolVLA fixture as a user's checkpoint holds it: its VLM folder with the tokenizer
    files LeRobot's tokenizer step loads (the fixture keeps only tokenizer.json, which flashvla
    reads; LeRobot's loader also wants tokenizer_config.json with the special tokens)."""
    import shutil

    import transformers

    d = tmp_path_factory.mktemp("init") / "smolvla_tiny"
    shutil.copytree(FIXTURE, d)
    tok = transformers.PreTrainedTokenizerFast(tokenizer_file=str(d / "tiny_smolvlm" / "tokenizer.json"),
                                               bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                               unk_token="<unk>")
    tok.save_pretrained(str(d / "tiny_smolvlm"))
    return d


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    tiny_dataset.make(root, CAMERAS, state_dim=5, action_dim=4, episodes=3, length=16,
                      tasks=("pick up the cube", "open the drawer"))
    return root


def train_args(dataset, out, steps, init, *extra, batch=2, lr=1e-3):
    return ["--policy.type=flashvla", f"--policy.init={init}", "--policy.device=cpu", "--policy.push_to_hub=false",
            "--policy.num_buffer_slots=2", "--policy.chunk_size=3", "--policy.scheduler_warmup_steps=1",
            "--policy.scheduler_decay_steps=10", f"--policy.optimizer_lr={lr}",
            "--dataset.repo_id=flashvla/tiny-test", f"--dataset.root={dataset}", f"--output_dir={out}",
            f"--steps={steps}", f"--batch_size={batch}", f"--save_freq={steps}", "--log_freq=1",
            "--num_workers=0", "--seed=3", "--wandb.enable=false", *extra]


def lerobot_train(args, launcher=()):
    cmd = [*launcher, "-m", "lerobot.scripts.lerobot_train", *args] if launcher else \
        [sys.executable, "-m", "lerobot.scripts.lerobot_train", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=600)
    return r


def trained(args, launcher=()):
    r = lerobot_train(args, launcher)
    assert r.returncode == 0, f"lerobot-train failed:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    return r


def pretrained(out, step):
    return Path(out) / "checkpoints" / f"{step:06d}" / "pretrained_model"


def weights(out, step):
    return load_file(str(pretrained(out, step) / "flashvla_checkpoint" / "model.safetensors"))


def max_diff(a, b):
    assert a.keys() == b.keys()
    return max((a[k].double() - b[k].double()).abs().max().item() for k in a)


# ---------------------------------------------------------------------------------------------
# One recipe: the plugin's loss is train/'s.


def test_plugin_loss_equals_the_train_recipe_loss_on_the_same_batch_draws_and_weights():
    sys.path.insert(0, str(ROOT / "train"))
    import policy as P  # train/policy.py
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot_policy_flashvla import FlashVLAConfig
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    ck = ROOT / "weights" / "metaworld-flashvla"
    ref, pre, _ = P.load_checkpoint(ck)
    ref.train()
    n, c = ref.flashvla["slots"], ref.config.chunk_size
    g = torch.Generator().manual_seed(1)
    b = 3
    raw = {"observation.images.corner": torch.rand((b, 3, 64, 64), generator=g),
           "observation.state": torch.randn((b, 39), generator=g), "action": torch.randn((b, n * c, 4), generator=g),
           "action_is_pad": torch.zeros((b, n * c), dtype=torch.bool),
           "task": ["push the puck to the goal", "reach the goal", "open the drawer"]}
    raw["action_is_pad"][1, 20:] = True  # one sample ends inside the buffer
    batch = pre(raw)
    for causal in (True, False):
        cfg = FlashVLAConfig(init=str(ck), num_buffer_slots=n, chunk_size=c, chunk_causal=causal,
                             key_generation="batch", seed=11, device="cpu",
                             input_features={"observation.images.corner": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                                             "observation.state": PolicyFeature(FeatureType.STATE, (39,))},
                             output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
        plugin = FlashVLAPolicy(cfg, dataset_stats=None)
        plugin.train()
        got, _ = plugin.forward(dict(batch))
        draws = P.BatchDraws(np.random.default_rng(11), torch.Generator().manual_seed(11))
        want = P.flashvla_loss(ref, dict(batch), n, c, draws, chunk_causal=causal)
        assert got.item() == want.item(), (causal, got.item(), want.item())
        got.backward()
        want.backward()
        grads = {k: p.grad for k, p in plugin.torch_model.policy.named_parameters() if p.grad is not None}
        ref_grads = {k: p.grad for k, p in ref.named_parameters() if p.grad is not None}
        assert max_diff(grads, ref_grads) == 0.0
        ref.zero_grad()


# ---------------------------------------------------------------------------------------------
# lerobot-train end to end, and the exported checkpoint in flashvla.


@pytest.fixture(scope="module")
def fine_tune(dataset, smolvla, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "one"
    r = trained(train_args(dataset, out, 3, smolvla))
    return out, r


def test_lerobot_train_fine_tunes_a_tiny_smolvla_into_a_flashvla_checkpoint(fine_tune, smolvla):
    out, r = fine_tune
    d = pretrained(out, 3)
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["type"] == "flashvla" and cfg["init"] == "flashvla_checkpoint"
    inner = json.loads((d / "flashvla_checkpoint" / "config.json").read_text())
    assert inner["type"] == "smolvla-flashvla"
    assert (inner["num_buffer_slots"], inner["chunk_size"], inner["chunk_causal"]) == (2, 3, True)
    # Training moved the weights, FlashVLA's additions included (the FiLM dense starts at zero).
    init = load_file(str(smolvla / "model.safetensors"))
    new = weights(out, 3)
    shared = [k for k in init if k in new]
    assert len(shared) == len(init)
    assert max(abs(init[k] - new[k]).max().item() for k in shared) > 1e-4
    film = [k for k in new if k.endswith("input_layernorm.dense.weight")]
    assert film and max(new[k].abs().max().item() for k in film) > 0
    assert "loss" in r.stdout + r.stderr


def stream_gap(torch_policy, pre, post, rs, dataset, ticks, c, cameras):
    """Both streams over `ticks` dataset frames from the same noise (slot 0 and each fresh slot):
    the plugin's PyTorch stream through LeRobot's processors, and flashvla's streamer on the raw
    frames. Returns the largest action difference and which ticks were cold-start holds."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    a = rs.max_action_dim
    streamer = rs.streamer(seed=0)
    ds = LeRobotDataset("flashvla/tiny-test", root=str(dataset))
    gen = torch.Generator().manual_seed(5)
    noise0 = torch.randn((c, a), generator=gen)
    torch_policy.reset()
    torch_policy.torch_model.stream.reset(noise0)
    streamer.reset(noise0.numpy())
    worst, holds = 0.0, []
    for k in range(ticks):
        item = ds[k * 2]
        raw = {key: item[key] for key in [*cameras, "observation.state"]}
        fresh = torch.randn((c, a), generator=gen)
        torch_policy.torch_model.stream.set_next_noise(fresh)
        streamer.set_next_noise(fresh.numpy())
        with torch.no_grad():
            mine = post(torch_policy.predict_action_chunk(pre({**raw, "task": item["task"]})))[0].numpy()
        step = streamer.step({**{key: v.numpy() for key, v in raw.items()}, "task": item["task"]})
        worst = max(worst, float(np.abs(mine - step.actions).max()))
        holds.append(step.is_hold)
    return worst, holds


def test_the_fine_tune_streams_in_flashvla_as_the_plugins_pytorch_stream_does(fine_tune, dataset):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    out, _ = fine_tune
    d = pretrained(out, 3)
    # The PyTorch stream: LeRobot's own loading of the saved folder (--policy.path).
    torch_policy = FlashVLAPolicy.from_pretrained(str(d))
    assert torch_policy.torch_model is not None
    pre, post = make_pre_post_processors(torch_policy.config, pretrained_path=str(d))
    # flashvla on the same folder (it follows `init` to flashvla_checkpoint/).
    rs = flashvla_rs.Policy(str(d), device="cpu")
    assert rs.streaming
    worst, holds = stream_gap(torch_policy, pre, post, rs, dataset, ticks=5, c=3, cameras=list(CAMERAS))
    assert holds == [True, False, False, False, False]  # N - 1 = 1 cold tick
    assert worst <= 1e-4, worst


TINY_TRAIN = ROOT / "python" / "tests" / "tiny_lerobot_train.py"


def test_a_tiny_pi05_fine_tunes_and_streams_in_flashvla_as_in_pytorch(tmp_path):
    """π0.5 through the same path: LeRobot's PI05Policy with per-token adaRMS conditions. The init
    is the tiny π0.5 fixture's recipe with 8 query heads (LeRobot's joint training forward
    hard-codes π0.5's 8), made and saved by LeRobot in a process of its own."""
    import transformers

    import lerobot_native
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    init = tmp_path / "pi05_tiny"  # cameras top 20x12 and side 10x18, state 5, action 4 (max 8)
    r = subprocess.run([sys.executable, str(TINY_TRAIN), "--make-init", str(init)], capture_output=True, text=True,
                       env=ENV, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    data = tmp_path / "data"
    tiny_dataset.make(data, {"observation.images.top": (20, 12), "observation.images.side": (10, 18)},
                      state_dim=5, action_dim=4, episodes=3, length=16)
    out = tmp_path / "run"
    env = {**ENV, "FLASHVLA_TEST_TOKENIZER": str(init / "tokenizer.json")}
    r = subprocess.run([sys.executable, str(TINY_TRAIN), *train_args(data, out, 3, init)], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=600)
    assert r.returncode == 0, f"lerobot-train failed:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"
    d = pretrained(out, 3)
    inner = json.loads((d / "flashvla_checkpoint" / "config.json").read_text())
    assert inner["type"] == "pi05-flashvla" and (inner["num_buffer_slots"], inner["chunk_size"]) == (2, 3)
    start, new = load_file(str(init / "model.safetensors")), weights(out, 3)
    assert max(abs(start[k] - new[k]).max().item() for k in start if k in new) > 1e-4

    gen = lerobot_native._generator()
    gen.PI05_VLM = {**gen.PI05_VLM, "num_heads": 8}
    gen.PI05_EXPERT = {**gen.PI05_EXPERT, "num_heads": 8}
    gen._tiny_pi05_factories()
    original = transformers.AutoTokenizer.from_pretrained
    lerobot_native._use_tokenizer(init / "tokenizer.json")
    try:
        torch_policy = FlashVLAPolicy.from_pretrained(str(d))
        pre, post = make_pre_post_processors(torch_policy.config, pretrained_path=str(d))
    finally:
        transformers.AutoTokenizer.from_pretrained = original
    rs = flashvla_rs.Policy(str(d), device="cpu", tokenizer=str(init / "tokenizer.json"))
    assert rs.streaming
    worst, holds = stream_gap(torch_policy, pre, post, rs, data, ticks=4, c=3,
                              cameras=["observation.images.top", "observation.images.side"])
    assert holds == [True, False, False, False]
    assert worst <= 1e-4, worst


# ---------------------------------------------------------------------------------------------
# Distributed and resumable.


def test_two_processes_under_accelerate_equal_one_process_with_the_same_global_batch(dataset, smolvla, tmp_path):
    """At the recipe's learning rate (1e-4): Adam scales each element's step to about lr whatever
    its gradient, so float-order noise in the all-reduced gradients shows as ~1e-2·lr."""
    trained(train_args(dataset, tmp_path / "one", 2, smolvla, batch=4, lr=1e-4))
    # torchrun's launcher (accelerate's --cpu launcher is single-process without MPI); the run
    # itself is on the CPU (--policy.device=cpu: Accelerator(cpu=True), gloo).
    launcher = [sys.executable, "-m", "accelerate.commands.launch", "--num_processes", "2", "--multi_gpu",
                "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no"]
    two = trained(train_args(dataset, tmp_path / "two", 2, smolvla, batch=2, lr=1e-4), launcher)
    assert "Effective batch size: 2 x 2 = 4" in two.stdout + two.stderr, two.stderr[-3000:]
    diff = max_diff(weights(tmp_path / "one", 2), weights(tmp_path / "two", 2))
    assert diff <= 1e-5, diff


def test_a_stopped_run_resumes_from_its_checkpoint_to_where_an_unbroken_run_ends(dataset, smolvla, tmp_path):
    import shutil

    run = tmp_path / "run"
    trained(train_args(dataset, run, 4, smolvla, "--save_freq=2"))
    # The run as a kill after its step-2 checkpoint leaves it ...
    stopped = tmp_path / "stopped"
    shutil.copytree(run, stopped, symlinks=True)
    shutil.rmtree(stopped / "checkpoints" / "000004")
    (stopped / "checkpoints" / "last").unlink()
    # ... resumed: the model, optimiser, scheduler, data order and FlashVLA's draws go on from 2.
    cfg = pretrained(stopped, 2) / "train_config.json"
    trained(["--resume=true", f"--config_path={cfg}", f"--output_dir={stopped}"])
    diff = max_diff(weights(run, 4), weights(stopped, 4))
    assert diff <= 1e-6, diff


# ---------------------------------------------------------------------------------------------
# Bad input: errors that say what to change, before any training step.


def misfit(case, dataset, smolvla, tmp_path):
    """(dataset root, config overrides, init, the words the error must hold) of one bad case."""
    data, over = dataset, {}
    if case == "action_dim":
        data = tmp_path / "d"
        tiny_dataset.make(data, CAMERAS, state_dim=5, action_dim=9, episodes=2)
    elif case == "state_dim":
        data = tmp_path / "d"
        tiny_dataset.make(data, CAMERAS, state_dim=12, action_dim=4, episodes=2)
    elif case == "camera":
        data = tmp_path / "d"
        tiny_dataset.make(data, {"observation.images.wrist": (20, 12)}, state_dim=5, action_dim=4, episodes=2)
    elif case == "horizon":
        over = {"num_buffer_slots": 6, "chunk_size": 4}  # 24 future actions > 16 frames an episode
    init = {"not_a_checkpoint": tmp_path}.get(case, smolvla)
    if case in ("pi05_fields", "pi05_heads"):
        import shutil

        init, over = tmp_path / "pi05", {"num_buffer_slots": 2, "chunk_size": 3}
        shutil.copytree(fixture("pi05_tiny"), init)  # 4 query heads
        if case == "pi05_fields":
            cfg = json.loads((init / "config.json").read_text())
            del cfg["max_action_dim"], cfg["chunk_size"]
            (init / "config.json").write_text(json.dumps(cfg))
        data = tmp_path / "d"
        tiny_dataset.make(data, {"observation.images.top": (20, 12), "observation.images.side": (10, 18)},
                          state_dim=5, action_dim=4, episodes=2)
    want = {"action_dim": "max_action_dim", "state_dim": "max_state_dim", "camera": "camera_map",
            "horizon": "lower num_buffer_slots or chunk_size", "pi05_fields": "lacks ['chunk_size', 'max_action_dim']",
            "pi05_heads": "assumes 8 query heads", "not_a_checkpoint": "not a checkpoint directory"}[case]
    return data, over, init, want


@pytest.mark.parametrize("case", ["action_dim", "state_dim", "camera", "horizon", "pi05_fields", "pi05_heads",
                                  "not_a_checkpoint"])
def test_a_dataset_or_init_that_does_not_fit_is_an_error_naming_the_fix(case, dataset, smolvla, tmp_path):
    """LeRobot's make_policy, as lerobot-train calls it before its first step."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config

    data, over, init, want = misfit(case, dataset, smolvla, tmp_path)
    if case.startswith("pi05"):
        import lerobot_native

        lerobot_native._generator()._tiny_pi05_factories()  # the fixture's dims (4 query heads)
    cfg = make_policy_config("flashvla", init=str(init), device="cpu", **over)
    meta = LeRobotDatasetMetadata("flashvla/tiny-test", root=str(data))
    with pytest.raises(ValueError) as e:
        make_policy(cfg, ds_meta=meta)
    assert want in str(e.value), e.value


def test_lerobot_train_stops_on_a_misfit_before_its_first_step(dataset, smolvla, tmp_path):
    data, _, init, want = misfit("camera", dataset, smolvla, tmp_path)
    r = lerobot_train(train_args(data, tmp_path / "out", 1, init))
    assert r.returncode != 0
    assert want in r.stderr, r.stderr[-4000:]
    assert not (tmp_path / "out" / "checkpoints").exists()
