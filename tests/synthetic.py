"""A random LeRobot-format dataset for the training tests (no simulator needed)."""
import numpy as np

from sim import record
from xsvla import lerobot


def write_random_dataset(root, n_episodes: int, frames: int, tasks: list[str], styles=None, size: int = 32) -> str:
    """n_episodes x frames of random size-px images, states, actions and targets; task ep % len(tasks), operator
    ep % 3 (the recorder's rotation), operator_style styles[ep % 3] when styles are given."""
    rng = np.random.default_rng(0)
    writer = lerobot.DatasetWriter(root, record.tabletop_features(size))
    for ep in range(n_episodes):
        t = frames
        cols = {lerobot.LIBERO_IMAGE_KEYS[0]: rng.integers(0, 255, (t, size, size, 3), dtype=np.uint8),
                lerobot.LIBERO_IMAGE_KEYS[1]: rng.integers(0, 255, (t, size, size, 3), dtype=np.uint8),
                lerobot.STATE_KEY: rng.normal(size=(t, 8)).astype(np.float32),
                lerobot.ACTION_KEY: np.clip(rng.normal(size=(t, 7)), -1, 1).astype(np.float32),
                lerobot.TARGET_CENTER_KEY: rng.uniform(0, 1000, (t, 2)).astype(np.float32),
                lerobot.TARGET_VISIBLE_KEY: np.ones(t, bool)}
        style = {} if styles is None else {"operator_style": styles[ep % 3]}
        writer.add_episode(cols, tasks[ep % len(tasks)], operator_id=ep % 3, **style)
    writer.close()
    return str(root)
