"""The LeRobot plugin (lerobot_policy_flashvla): discovered the way LeRobot 0.6.1 discovers
third-party policies, and through LeRobot's own select_action loop (preprocessor ->
select_action -> postprocessor, what lerobot-eval and lerobot-record run) its actions equal
LeRobot's native SmolVLA and pi0.5 on the tiny fixtures."""

import numpy as np
import pytest
import torch

import flashvla_rs
from conftest import BACKENDS, device_of, fixture, read_inputs
import lerobot_native


def test_lerobot_discovers_the_plugin():
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # imports every installed lerobot_policy_* distribution
    assert "flashvla" in PreTrainedConfig.get_known_choices()
    from lerobot_policy_flashvla import FlashVLAConfig
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    assert get_policy_class("flashvla") is FlashVLAPolicy
    cfg = make_policy_config("flashvla", checkpoint=str(fixture("smolvla_tiny")), backend="cpu", device="cpu")
    assert isinstance(cfg, FlashVLAConfig) and cfg.type == "flashvla"
    pre, post = make_pre_post_processors(cfg)
    assert [type(s).__name__ for s in pre.steps] == [
        "RenameObservationsProcessorStep", "AddBatchDimensionProcessorStep", "DeviceProcessorStep"]


def raw_observations(d, steps):
    """The fixture's observation, the state drifting step by step (so every inference sees a
    different prefix), as a robot or env hands them to LeRobot: CHW float images in [0, 1], the
    raw state, the task."""
    tensors, meta = read_inputs(d / "inputs.safetensors")
    out = []
    for k in range(steps):
        o = {n: torch.from_numpy(v.copy()) for n, v in tensors.items() if n.startswith("observation.images.")}
        o["observation.state"] = torch.from_numpy(tensors["observation.state"] + 0.05 * k)
        o["task"] = meta["task"]
        out.append(o)
    return out


def run_loop(policy, pre, post, observations, seed):
    """LeRobot's select_action loop; noise from torch's global generator at `seed`."""
    torch.manual_seed(seed)
    policy.reset()
    actions = []
    for o in observations:
        batch = pre({k: (v.clone() if torch.is_tensor(v) else v) for k, v in o.items()})
        with torch.no_grad():
            a = policy.select_action(batch)
        actions.append(post(a)[0].numpy().copy())
    return np.stack(actions)


def plugin(d, backend, **kw):
    from lerobot.policies.factory import make_policy_config, make_pre_post_processors
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    cfg = make_policy_config("flashvla", checkpoint=str(d), backend=device_of(backend), device="cpu", **kw)
    p = FlashVLAPolicy(cfg)
    pre, post = make_pre_post_processors(cfg)
    return p, pre, post


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["smolvla_tiny", "pi05_tiny"])
def test_plugin_actions_equal_lerobot_native_select_action(name, backend):
    d = fixture(name)
    native, npre, npost = lerobot_native.load(d)
    fp, fpre, fpost = plugin(d, backend)
    chunk = native.config.n_action_steps
    assert fp.n_action_steps == chunk
    obs = raw_observations(d, 2 * chunk + 2)  # three inferences, the last one part-used
    want = run_loop(native, npre, npost, obs, seed=123)
    got = run_loop(fp, fpre, fpost, obs, seed=123)
    assert got.shape == want.shape
    err = np.abs(got - want).max()
    assert err <= 1e-4, f"max abs err {err} against LeRobot's native {name}"
    # The comparison can fail: other noise (another seed) moves the actions far beyond 1e-4.
    other = run_loop(fp, fpre, fpost, obs, seed=124)
    assert np.abs(other - want).max() > 1e-2
    # A reset restarts the episode: the same seed gives the same actions again.
    np.testing.assert_array_equal(run_loop(fp, fpre, fpost, obs, seed=123), got)


def test_plugin_n_action_steps_pops_part_of_each_chunk():
    d = fixture("smolvla_tiny")
    native, npre, npost = lerobot_native.load(d)
    native.config.n_action_steps = 2
    native.reset()
    fp, fpre, fpost = plugin(d, "cpu", n_action_steps=2)
    obs = raw_observations(d, 5)
    want = run_loop(native, npre, npost, obs, seed=9)
    got = run_loop(fp, fpre, fpost, obs, seed=9)
    assert np.abs(got - want).max() <= 1e-4


@pytest.mark.parametrize("backend", BACKENDS)
def test_plugin_streams_flashvla_checkpoints_one_chunk_per_inference(backend):
    d = fixture("smolvla_flashvla_tiny")
    fp, fpre, fpost = plugin(d, backend, seed=4)
    assert fp.streaming
    c = fp.n_action_steps
    wheel = flashvla_rs.Policy(d, device=device_of(backend))
    n = wheel.num_slots
    ticks = n + 2
    obs = raw_observations(d, ticks * c)
    got = run_loop(fp, fpre, fpost, obs, seed=0)
    # The same stream straight from the wheel: one tick per c actions.
    s = wheel.streamer(seed=4)
    s.reset()
    want, kinds = [], []
    for t in range(ticks):
        o = {k: v.numpy() if torch.is_tensor(v) else v for k, v in obs[t * c].items()}
        step = s.step(o)
        kinds.append(step.kind)
        want.append(step.actions)
    assert kinds == ["hold"] * (n - 1) + ["chunk"] * 3
    np.testing.assert_array_equal(got, np.concatenate(want))
    # reset(): a new episode, the cold start again.
    again = run_loop(fp, fpre, fpost, obs, seed=0)
    np.testing.assert_array_equal(again, got)


def test_plugin_bad_batches_raise_and_the_policy_stays_usable():
    d = fixture("smolvla_tiny")
    fp, fpre, fpost = plugin(d, "cpu")
    obs = raw_observations(d, 1)[0]
    bad = dict(obs)
    del bad["task"]
    with pytest.raises(ValueError, match="no `task`"):
        fp.select_action(fpre(bad))
    bad = {**obs, "observation.state": torch.zeros(2)}
    with pytest.raises(flashvla_rs.InputError):
        fp.select_action(fpre(bad))
    assert fp.select_action(fpre(obs)).shape == (1, 4)


def test_plugin_from_pretrained_takes_a_checkpoint_dir_and_saves_its_config(tmp_path):
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    d = fixture("pi05_tiny")
    p = FlashVLAPolicy.from_pretrained(d, config=None)
    assert p.config.checkpoint == str(d) and not p.streaming
    p.config.backend = "cpu"
    p.save_pretrained(tmp_path)
    q = FlashVLAPolicy.from_pretrained(tmp_path)
    assert q.config.checkpoint == str(d) and q.config.type == "flashvla"


def lerobot_eval_setup(monkeypatch, argv):
    """What lerobot-eval does before its rollout loop, with LeRobot's own code: its CLI
    (`parser.wrap` over `EvalPipelineConfig`: plugins, `--policy.path`, draccus), then
    `make_policy(cfg.policy, env_cfg=cfg.env)` and `make_pre_post_processors` with the eval's
    processor overrides. Returns (policy, preprocessor, postprocessor)."""
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # lerobot-eval's entry point does this first
    monkeypatch.setattr("sys.argv", ["lerobot-eval", "--env.type=pusht", *argv])

    @parser.wrap()
    def eval_main(cfg: EvalPipelineConfig):
        policy = make_policy(cfg=cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map)
        policy.eval()
        pre, post = make_pre_post_processors(
            policy_cfg=cfg.policy,
            pretrained_path=cfg.policy.pretrained_path,
            preprocessor_overrides={
                "device_processor": {"device": str(policy.config.device)},
                "rename_observations_processor": {"rename_map": cfg.rename_map},
            },
        )
        return policy, pre, post

    return eval_main()


def test_lerobot_eval_cli_builds_the_plugin_from_type_and_from_path(monkeypatch, tmp_path):
    """`--policy.type=flashvla --policy.checkpoint=DIR`, and `--policy.path=` a directory the plugin
    saved, through lerobot-eval's own CLI and factories; both act like the plugin built directly."""
    from lerobot_policy_flashvla.modeling_flashvla import FlashVLAPolicy

    d = fixture("smolvla_tiny")
    obs = raw_observations(d, 7)
    fp, fpre, fpost = plugin(d, "cpu", n_action_steps=3)
    want = run_loop(fp, fpre, fpost, obs, seed=21)

    policy, pre, post = lerobot_eval_setup(monkeypatch, [
        "--policy.type=flashvla", f"--policy.checkpoint={d}", "--policy.backend=cpu", "--policy.device=cpu",
        "--policy.n_action_steps=3"])
    assert isinstance(policy, FlashVLAPolicy) and policy.n_action_steps == 3
    np.testing.assert_array_equal(run_loop(policy, pre, post, obs, seed=21), want)

    fp.save_pretrained(tmp_path)
    assert {"config.json", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        p.name for p in tmp_path.iterdir()}
    policy, pre, post = lerobot_eval_setup(monkeypatch, [f"--policy.path={tmp_path}"])
    assert isinstance(policy, FlashVLAPolicy) and policy.n_action_steps == 3
    assert policy.config.checkpoint == str(d)
    np.testing.assert_array_equal(run_loop(policy, pre, post, obs, seed=21), want)


def test_lerobot_cli_rejects_a_flashvla_policy_without_a_checkpoint(monkeypatch):
    with pytest.raises(ValueError, match="needs a checkpoint directory"):
        lerobot_eval_setup(monkeypatch, ["--policy.type=flashvla", "--policy.device=cpu"])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["smolvla_tiny", "pi05_tiny"])
def test_plugin_rtc_equals_lerobot_native_rtc(name, backend):
    """Two inferences the way LeRobot's RTC loop runs them: a plain chunk, then one guided
    towards its rows from d on (the leftover), through LeRobot's native policy with an
    RTCConfig and through the plugin with the same one. The native leftover is normalised (its
    predict_action_chunk's space), the plugin's un-normalised (its own); the post-processed
    actions must agree."""
    from lerobot.configs import RTCAttentionSchedule
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    rtc = RTCConfig(prefix_attention_schedule=RTCAttentionSchedule.LINEAR, max_guidance_weight=10.0,
                    execution_horizon=4)
    d = fixture(name)
    native, npre, npost = lerobot_native.load(d)
    native.config.rtc_config = rtc
    native.init_rtc_processor()
    fp, fpre, fpost = plugin(d, backend, mode="isolated", rtc_config=rtc)
    assert fp.supports_rtc()
    o1, o2 = raw_observations(d, 2)
    shape = (1, fp.flashvla.chunk_size, fp.flashvla.max_action_dim)
    gen = torch.Generator().manual_seed(5)
    n1, n2 = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)
    delay = 2

    def run(policy, pre, post):
        with torch.no_grad():
            first = policy.predict_action_chunk(pre(dict(o1)), noise=n1.clone())
            second = policy.predict_action_chunk(pre(dict(o2)), noise=n2.clone(), inference_delay=delay,
                                                 prev_chunk_left_over=first[0, delay:].clone())
        return post(first)[0].numpy(), post(second)[0].numpy()

    want_plain, want = run(native, npre, npost)
    got_plain, got = run(fp, fpre, fpost)
    assert np.abs(got_plain - want_plain).max() <= 1e-4
    err = np.abs(got - want).max()
    assert err <= 1e-4, f"RTC chunk: max abs err {err} against LeRobot's native {name}"
    # The guidance did something: without the leftover the second chunk differs.
    with torch.no_grad():
        unguided = fpost(fp.predict_action_chunk(fpre(dict(o2)), noise=n2.clone()))[0].numpy()
    assert np.abs(unguided - want).max() > 1e-2
