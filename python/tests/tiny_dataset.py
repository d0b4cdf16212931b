"""Tiny LeRobot v3 datasets for the training tests, written with LeRobot's own
`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize` (PNG frames, no video)."""

import numpy as np


def make(root, cameras, state_dim, action_dim, episodes=3, length=16, tasks=("pick up the cube",), seed=0, fps=10):
    """A dataset at `root`: `cameras` {key: (H, W)}, smooth random states and actions (so the
    normaliser's statistics are ordinary), one task per episode in turn. Returns the dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {k: {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
                for k, (h, w) in cameras.items()}
    features["observation.state"] = {"dtype": "float32", "shape": (state_dim,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    ds = LeRobotDataset.create("flashvla/tiny-test", fps=fps, features=features, root=str(root), use_videos=False)
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        state = rng.normal(size=state_dim).astype(np.float32)
        for _ in range(length):
            state = (state + 0.1 * rng.normal(size=state_dim)).astype(np.float32)
            frame = {k: rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for k, (h, w) in cameras.items()}
            frame["observation.state"] = state
            frame["action"] = (state[:action_dim] + 0.05 * rng.normal(size=action_dim)).astype(np.float32) \
                if action_dim <= state_dim else rng.normal(size=action_dim).astype(np.float32)
            frame["task"] = tasks[e % len(tasks)]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds
