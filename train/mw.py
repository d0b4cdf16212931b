"""Meta-World v3 for flashvla's demonstrations and closed-loop evaluation (no torch here).

One `Task` per Meta-World environment: the goal-observable variant (the 39-number state includes the
goal, which a 64-pixel camera barely shows), seeded resets that really are seeded, and a fast
offscreen camera. Measured pitfalls this wrapper exists for (`shared/reference/simulation.md`):
- `reset(seed=...)` is ignored: the env is seeded with `env.seed(s)` before `reset()`;
- with the frozen random vector every reset gives the same layout, so it is unfrozen and seeded;
- gymnasium's renderer costs 120-160 ms a frame; a `mujoco.Renderer` sized to the image with
  anti-aliasing, shadows and reflections off costs a few ms;
- Meta-World's corner cameras render upside down, so frames are flipped to the upright view;
- EGL complains at exit unless renderers are closed, hence `close()`.

Both the recorder (`record_demos.py`) and the evaluation (`eval/closed_loop.py`) use this module,
so a policy is evaluated on exactly the observations it was trained on.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

# A plain-language instruction per task: the prompt the policy is trained and evaluated with.
# `train.py` trains the tiny tokenizer on exactly these prompts, so this dict stays as the shipped
# easy-task checkpoints were made with; further tasks' prompts go in MULTI_STAGE_PROMPTS.
TASK_PROMPTS = {
    "reach-v3": "reach the goal",
    "push-v3": "push the puck to the goal",
    "button-press-topdown-v3": "press the button down",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "window-open-v3": "slide the window open",
    "door-open-v3": "open the door",
    "pick-place-v3": "pick up the puck and place it at the goal",
}

# Meta-World's multi-stage tasks: the hard protocol's (eval/configs/hard.json) and its candidates'.
MULTI_STAGE_PROMPTS = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "disassemble-v3": "pick the nut up off the peg",
    "pick-place-wall-v3": "pick up the puck, pass the wall and place it at the goal",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "stick-push-v3": "grasp the stick and push the box with it",
    "bin-picking-v3": "move the puck from one bin into the other",
    "peg-insert-side-v3": "insert the peg into the hole sideways",
    "box-close-v3": "grasp the lid and close the box",
    "hammer-v3": "hammer the nail into the wall",
    "basketball-v3": "dunk the ball into the basket",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
}

PROMPTS = {**TASK_PROMPTS, **MULTI_STAGE_PROMPTS}  # every known task's prompt

# Scripted experts whose class name does not follow the task's name.
EXPERT_CLASSES = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}

STATE_DIM = 39
ACTION_DIM = 4
FPS = 80  # Meta-World's control rate (frame_skip 5 at 2.5 ms)
MAX_STEPS = 500  # Meta-World's own episode limit
CAMERA = "corner"
IMAGE_KEY = "observation.images.corner"


def _expert_class(task):
    import metaworld.policies as policies

    name = EXPERT_CLASSES.get(task) or (
        "Sawyer" + "".join(p.capitalize() for p in task.removesuffix("-v3").split("-")) + "V3Policy")
    return getattr(policies, name)


class Task:
    """One Meta-World task with a camera of `image_size` pixels (0 for none)."""

    def __init__(self, name, image_size=64):
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as envs

        key = f"{name}-goal-observable"
        if key not in envs:
            raise ValueError(f"unknown Meta-World v3 task {name!r}; known: {sorted(k.removesuffix('-goal-observable') for k in envs)}")
        if name not in PROMPTS:
            raise ValueError(f"task {name!r} has no prompt in mw.PROMPTS; add one")
        self.name = name
        self.prompt = PROMPTS[name]
        self.env = envs[key]()
        self.env.model.vis.quality.offsamples = 0
        self.image_size = image_size
        self.renderer = None
        if image_size:
            self.renderer = mujoco.Renderer(self.env.model, image_size, image_size)
            self.renderer._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.expert = _expert_class(name)()

    def reset(self, seed):
        """Starts the episode of `seed` (the same seed gives the same layout); returns the state."""
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.seed(int(seed))
        obs, _ = self.env.reset()
        return obs.astype(np.float32)

    def step(self, action):
        """One control period; returns (state, success, truncated)."""
        a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        obs, _, _, truncated, info = self.env.step(a)
        return obs.astype(np.float32), bool(info["success"]), bool(truncated)

    def image(self):
        """The camera frame, [H, W, 3] uint8, upright."""
        self.renderer.update_scene(self.env.data, camera=CAMERA)
        return np.ascontiguousarray(self.renderer.render()[::-1])

    def expert_action(self, state):
        return np.asarray(self.expert.get_action(state), dtype=np.float32)

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()


def expert_episode(task, seed, noise_std=0.0, max_steps=MAX_STEPS, observe=None):
    """The scripted expert's episode of `seed` as the demonstrations run it; returns
    (success, steps). With `noise_std` > 0 the executed action is the expert's plus Gaussian noise
    (DART-style), seeded per episode; `observe(state, label)` sees every step's state and the
    expert's clean action before it is executed. Stops at the first success, at `max_steps` or at
    Meta-World's own limit."""
    rng = np.random.default_rng([seed, 7])
    state = task.reset(seed)
    steps = 0
    for steps in range(1, max_steps + 1):
        label = task.expert_action(state)
        if observe is not None:
            observe(state, label)
        executed = label + (rng.normal(0.0, noise_std, size=label.shape).astype(np.float32) if noise_std else 0.0)
        state, success, truncated = task.step(executed)
        if success:
            return True, steps
        if truncated:
            break
    return False, steps
