"""flashvla_rs, the wheel: its actions against `flashvla predict` (bit for bit), streaming
episodes, bad inputs, memory over many ticks, the GIL, and the async controller."""

import threading
import time

import numpy as np
import pytest
from safetensors.numpy import save_file

import flashvla_rs
from conftest import BACKENDS, device_of, fixture, observation, predict, read_inputs, rss_bytes


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["smolvla_tiny", "pi05_tiny", "smolvla_tiny_bf16", "pi05_tiny_bf16"])
def test_isolated_chunk_equals_flashvla_predict(tmp_path, name, backend):
    d = fixture(name)
    out = predict(d, d / "inputs.safetensors", tmp_path / "out.safetensors", "--mode", "isolated",
                  "--backend", backend)
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    assert policy.backend == backend
    tensors, meta = read_inputs(d / "inputs.safetensors")
    chunk = policy.predict_action_chunk(observation(tensors, meta), noise=tensors["noise"])
    assert chunk.dtype == np.float32 and chunk.shape == out["action"].shape
    np.testing.assert_array_equal(chunk, out["action"])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["smolvla_tiny", "pi05_tiny"])
def test_task_string_and_uint8_frames_equal_flashvla_predict(tmp_path, name, backend):
    """The prompt built and tokenized from the task (pi0.5: the state binned into it), and u8 HWC
    camera frames, through both paths; Philox noise from a seed instead of given noise."""
    d = fixture(name)
    tensors, meta = read_inputs(d / "inputs.safetensors")
    edited = {"observation.state": tensors["observation.state"]}
    for k, v in tensors.items():
        if k.startswith("observation.images."):
            edited[k] = np.ascontiguousarray((v.transpose(1, 2, 0) * 255).round().astype(np.uint8))
    inputs = tmp_path / "in.safetensors"
    save_file(edited, str(inputs), metadata={"task": meta["task"]})
    out = predict(d, inputs, tmp_path / "out.safetensors", "--mode", "isolated", "--backend", backend,
                  "--seed", "11")
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    chunk = policy.predict_action_chunk({**edited, "task": meta["task"]}, seed=11)
    np.testing.assert_array_equal(chunk, out["action"])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["smolvla_flashvla_tiny", "pi05_flashvla_tiny"])
def test_streamed_chunk_equals_flashvla_predict(tmp_path, name, backend):
    d = fixture(name)
    ticks = 5
    out = predict(d, d / "inputs.safetensors", tmp_path / "out.safetensors", "--mode", "streaming",
                  "--backend", backend, "--ticks", str(ticks), "--seed", "3")
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    assert policy.streaming and ticks >= policy.num_slots
    tensors, meta = read_inputs(d / "inputs.safetensors")
    obs = observation(tensors, meta)
    s = policy.streamer(seed=3)
    s.reset(noise=tensors["noise"])
    for _ in range(ticks):
        step = s.step(obs)
    assert step.kind == "chunk"
    np.testing.assert_array_equal(step.actions, out["action"])


def streaming_episode(s, obs, ticks):
    return [s.step(obs) for _ in range(ticks)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_streaming_episode_reset_second_episode(backend):
    d = fixture("smolvla_flashvla_tiny")
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    tensors, meta = read_inputs(d / "inputs.safetensors")
    obs = observation(tensors, meta, use_tokens=False)
    n = policy.num_slots
    s = policy.streamer(seed=5)
    s.reset()
    assert s.is_cold
    first = streaming_episode(s, obs, n + 3)
    assert [st.kind for st in first] == ["hold"] * (n - 1) + ["chunk"] * 4
    assert first[0].actions.shape == (policy.stream_chunk_size, policy.action_dim)
    # The hold action is the same every cold tick; the chunks move on.
    np.testing.assert_array_equal(first[0].actions, first[1].actions)
    assert not np.array_equal(first[n - 1].actions, first[n].actions)
    s.reset()
    assert s.is_cold
    second = streaming_episode(s, obs, n + 3)
    # Same seed, same observation: the second episode repeats the first exactly.
    for a, b in zip(first, second):
        assert a.kind == b.kind
        np.testing.assert_array_equal(a.actions, b.actions)


def test_stock_checkpoint_refuses_to_stream_with_flashvla_message():
    policy = flashvla_rs.Policy(fixture("smolvla_tiny"), device="cpu")
    with pytest.raises(flashvla_rs.ConfigError, match="streaming needs a FlashVLA checkpoint"):
        policy.streamer()


def test_bad_inputs_raise_clear_exceptions_and_the_objects_stay_usable():
    d = fixture("smolvla_tiny")
    policy = flashvla_rs.Policy(d, device="cpu")
    tensors, meta = read_inputs(d / "inputs.safetensors")
    good = observation(tensors, meta, use_tokens=False)
    noise = tensors["noise"]
    want = policy.predict_action_chunk(good, noise=noise)
    img = "observation.images.top"
    cases = [
        ({k: v for k, v in good.items() if k != "observation.state"}, flashvla_rs.InputError,
         "no `observation.state`"),
        ({**good, "observation.state": np.zeros(3, np.float32)}, flashvla_rs.InputError, "state"),
        ({**good, "observation.images.nope": good[img]}, flashvla_rs.InputError,
         "camera `observation.images.nope` is not one this policy knows"),
        ({**good, img: np.zeros((4, 20, 12), np.float32)}, flashvla_rs.InputError, "expected floats"),
        ({**good, img: np.zeros((2, 3, 20, 12), np.float32)}, flashvla_rs.InputError, "batch of 2"),
        ({**good, "task": ["a", "b"]}, flashvla_rs.InputError, "list of 2 items"),
        ({**good, "task": 3}, flashvla_rs.InputError, "`task` must be a string"),
        ({**good, "observation.state": "not numbers"}, flashvla_rs.InputError, "cannot be read as a float32"),
        ({k: v for k, v in good.items() if k != "task"}, flashvla_rs.InputError, "neither `task`"),
    ]
    for obs, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            policy.predict_action_chunk(obs, noise=noise)
    with pytest.raises(TypeError, match="an observation is a dict"):
        policy.predict_action_chunk([1, 2, 3])
    with pytest.raises(flashvla_rs.InputError, match="invalid input: noise"):
        policy.predict_action_chunk(good, noise=np.zeros(5, np.float32))
    with pytest.raises(flashvla_rs.InputError):
        policy.predict_action_chunk(good, noise=np.full_like(noise, 1e30))
    with pytest.raises(flashvla_rs.FlashVLAError, match="bad checkpoint|No such file|I/O error"):
        flashvla_rs.Policy("/nonexistent/checkpoint", device="cpu")
    # Still usable, and still the same answer.
    np.testing.assert_array_equal(policy.predict_action_chunk(good, noise=noise), want)

    sp = flashvla_rs.Policy(fixture("smolvla_flashvla_tiny"), device="cpu")
    s = sp.streamer()
    s.reset()
    with pytest.raises(flashvla_rs.InputError):
        s.step({**good, "observation.state": np.zeros(2, np.float32)})
    with pytest.raises(flashvla_rs.InputError):
        s.reset(noise=np.zeros(3, np.float32))
    assert s.step(good).kind == "hold"


def test_integer_states_are_exact_or_refused_by_value():
    # Arrays are read in their own dtype: integers f32 holds exactly give what the same floats
    # give; others are refused naming the key, the element and the value (issue 26).
    d = fixture("smolvla_tiny")
    policy = flashvla_rs.Policy(d, device="cpu")
    tensors, meta = read_inputs(d / "inputs.safetensors")
    good = observation(tensors, meta, use_tokens=False)
    noise = tensors["noise"]
    n = good["observation.state"].shape[-1]
    ints = np.arange(n, dtype=np.int64) - 2
    want = policy.predict_action_chunk({**good, "observation.state": ints.astype(np.float32)}, noise=noise)
    for state in (ints, ints.astype(np.int16)[None], ints.tolist()):
        got = policy.predict_action_chunk({**good, "observation.state": state}, noise=noise)
        np.testing.assert_array_equal(got, want)
    big = np.zeros(n, np.uint64)
    big[1] = 2**64 - 1
    with pytest.raises(flashvla_rs.InputError,
                       match="`observation.state` element 1 is 18446744073709551615"):
        policy.predict_action_chunk({**good, "observation.state": big}, noise=noise)
    huge = np.zeros(n, np.float64)
    huge[0] = 1e300
    with pytest.raises(flashvla_rs.InputError, match="element 0 is 1e300, beyond f32's range"):
        policy.predict_action_chunk({**good, "observation.state": huge}, noise=noise)


def test_numpy_inputs_are_read_in_place_when_the_layout_allows():
    from flashvla_rs._native import _reads_in_place

    a = np.zeros((3, 20, 12), np.float32)
    assert _reads_in_place(a, "float32")
    assert _reads_in_place(np.zeros((20, 12, 3), np.uint8), "uint8")
    assert not _reads_in_place(a.transpose(0, 2, 1), "float32")  # not C-contiguous
    assert not _reads_in_place(a.astype(np.float64), "float32")  # wrong dtype
    assert not _reads_in_place(a.tolist(), "float32")


@pytest.mark.parametrize("backend", BACKENDS)
def test_many_ticks_keep_memory_flat(backend):
    d = fixture("smolvla_flashvla_tiny")
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    tensors, meta = read_inputs(d / "inputs.safetensors")
    obs = observation(tensors, meta, use_tokens=False)
    s = policy.streamer()
    s.reset()
    for _ in range(100):  # warm-up: allocator pools, pipeline caches
        s.step(obs)
    before = rss_bytes()
    for i in range(600):
        s.step(obs)
        if i % 50 == 0:
            s.reset()
    grown = rss_bytes() - before
    assert grown < 4 << 20, f"RSS grew by {grown / 2**20:.1f} MiB over 600 ticks"


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_gil_is_released_during_inference(backend):
    """A Python thread keeps running while the main thread is inside an inference."""
    d = fixture("pi05_tiny")
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    tensors, meta = read_inputs(d / "inputs.safetensors")
    obs = observation(tensors, meta)
    policy.predict_action_chunk(obs, seed=1)  # builds the plan
    stamps, stop = [], threading.Event()

    def tick():
        while not stop.is_set():
            stamps.append(time.perf_counter())

    t = threading.Thread(target=tick)
    t.start()
    time.sleep(0.02)
    inside = []
    for _ in range(5):
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, seed=1)
        t1 = time.perf_counter()
        inside.append(sum(1 for x in stamps if t0 < x < t1))
    stop.set()
    t.join()
    # Holding the GIL, the Rust call would leave the thread no bytecode to run: ~0 stamps.
    assert max(inside) > 100, f"stamps taken during inference: {inside}"


def test_controller_act_metrics_reset():
    d = fixture("smolvla_flashvla_tiny")
    tensors, meta = read_inputs(d / "inputs.safetensors")
    obs = observation(tensors, meta, use_tokens=False)
    ctl = flashvla_rs.Controller(d, horizon=2, delay=1, device="cpu", period=0.005)
    sources = []
    # act() never waits, so on a loaded machine the first steps may all be deadline misses: run
    # at least 40 steps, and on until a policy action has arrived (60 s at most).
    deadline = time.monotonic() + 60
    while len(sources) < 40 or ("policy" not in sources and time.monotonic() < deadline):
        action, src = ctl.act(obs)
        assert action.shape == (4,) and action.dtype == np.float32
        sources.append(src)
        time.sleep(0.005)
    assert "policy" in sources and "cold_hold" in sources, sources
    assert set(sources) <= {"policy", "cold_hold", "deadline_miss"}
    m = ctl.metrics()
    assert m["steps"] == len(sources) and m["inferences"] >= 1
    assert m["deadline_misses"] == sources.count("deadline_miss")
    assert set(m) >= {"chunks", "hold_chunks", "deadline_misses", "act_ms", "inference_ms"}
    ctl.reset()
    _, src = ctl.act(obs)
    assert src == "cold_hold"
    with pytest.raises(flashvla_rs.ConfigError, match="horizon E = 99 exceeds"):
        flashvla_rs.Controller(d, horizon=99, delay=1, device="cpu")
    with pytest.raises(flashvla_rs.InputError):
        ctl.act({**obs, "observation.state": np.zeros(1, np.float32)})
    ctl.act(obs)


def test_auto_falls_back_to_the_cpu_twins_without_a_gpu_driver():
    """With every GPU driver hidden from the loaders, device="auto" loads on the CPU twins (and
    says so in the same chunk the twins give), while device="gpu" is the clear GpuError."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "VK_ICD_FILENAMES": "/nonexistent/icd.json",
           "VK_DRIVER_FILES": "/nonexistent/icd.json",
           "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl.json"}
    env.pop("FLASHVLA_BACKEND", None)
    env.pop("FLASHVLA_ADAPTER", None)
    script = """
import sys, numpy as np, flashvla_rs
sys.path.insert(0, sys.argv[2])
from conftest import observation, read_inputs
d = sys.argv[1]
auto = flashvla_rs.Policy(d, device="auto")
twins = flashvla_rs.Policy(d, device="cpu")
t, m = read_inputs(d + "/inputs.safetensors")
o = observation(t, m)
a = auto.predict_action_chunk(o, noise=t["noise"])
b = twins.predict_action_chunk(o, noise=t["noise"])
np.testing.assert_array_equal(a, b)
print("auto:", auto.backend)
try:
    flashvla_rs.Policy(d, device="gpu")
    print("gpu: loaded")
except flashvla_rs.GpuError as e:
    print("gpu: GpuError", e)
"""
    here = os.path.dirname(os.path.abspath(__file__))
    r = subprocess.run([sys.executable, "-c", script, str(fixture("smolvla_tiny")), here],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "auto: cpu" in r.stdout, r.stdout
    assert "gpu: GpuError" in r.stdout and "no adapter" in r.stdout, r.stdout


@pytest.mark.parametrize("backend", BACKENDS)
def test_rtc_matches_lerobots_real_time_chunking(backend):
    """predict_action_chunk(..., inference_delay, prev_chunk_left_over, execution_horizon) against
    LeRobot's own RTC on the tiny SmolVLA (tools/make_lerobot_fixtures.py: rtc.safetensors, one
    case per prefix schedule). The wheel speaks un-normalised actions both ways, so the fixture's
    normalised leftover and chunk are un-normalised with the checkpoint's action statistics."""
    import json

    from safetensors import safe_open

    d = fixture("smolvla_tiny")
    policy = flashvla_rs.Policy(d, device=device_of(backend))
    tensors, meta = read_inputs(d / "inputs.safetensors")
    obs = observation(tensors, meta)
    with safe_open(d / "policy_postprocessor_step_0_unnormalizer_processor.safetensors", "np") as f:
        mean, std = f.get_tensor("action.mean"), f.get_tensor("action.std")
    with safe_open(d / "rtc.safetensors", "np") as f:
        cases = json.loads(f.metadata()["cases"])
        rtc = {k: f.get_tensor(k) for k in f.keys()}
    plain = policy.predict_action_chunk(obs, noise=tensors["noise"])
    for i, c in enumerate(cases):
        policy.set_rtc(c["schedule"].upper(), c["max_guidance_weight"], c["execution_horizon"])
        left = rtc[f"case{i}.leftover"] * std + mean
        chunk = policy.predict_action_chunk(
            obs, noise=tensors["noise"], inference_delay=c["inference_delay"],
            prev_chunk_left_over=left[None], execution_horizon=c["request_horizon"])
        want = rtc[f"case{i}.action.normalized"] * std + mean
        np.testing.assert_allclose(chunk, want, atol=1e-4, rtol=0, err_msg=f"case {i}: {c}")
        assert np.abs(chunk - plain).max() > 0.1, f"case {i} barely guided"
    with pytest.raises(flashvla_rs.InputError, match="needs inference_delay"):
        policy.predict_action_chunk(obs, noise=tensors["noise"], prev_chunk_left_over=left)
    with pytest.raises(flashvla_rs.InputError, match=r"expected \[rows, 4\]"):
        policy.predict_action_chunk(obs, noise=tensors["noise"], inference_delay=1,
                                    prev_chunk_left_over=np.zeros((2, 3), np.float32))
    with pytest.raises(flashvla_rs.InputError, match="RTC prefix schedule `cosine`"):
        policy.set_rtc("cosine")
    with pytest.raises(flashvla_rs.InputError, match="max_guidance_weight"):
        policy.set_rtc("linear", 0.0)
    # Still usable, and without a leftover still the plain chunk.
    np.testing.assert_array_equal(policy.predict_action_chunk(obs, noise=tensors["noise"]), plain)
