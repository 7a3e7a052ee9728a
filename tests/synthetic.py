"""Random inputs for the tests (no simulator needed): a LeRobot-format dataset, a model batch."""
import numpy as np
import torch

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


SMALL = dict(image_size=64, chunk_size=8, n_action_steps=4, latent_dim=8, cvae_layers=1, cvae_ff=256)  # tiny, smaller


def make_batch(policy, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg = policy.cfg
    tokens, mask = policy.tokenize(["pick up the red cube left of the plate", "push the blue ball"][:B])
    pad = torch.zeros(B, cfg.chunk_size, dtype=torch.bool)
    pad[0, -3:] = True  # episode ended 3 steps before the chunk's end
    return dict(images=torch.rand(B, cfg.num_cameras, 3, cfg.image_size, cfg.image_size, generator=g),
                lang_tokens=tokens, lang_mask=mask, state=torch.randn(B, cfg.state_dim, generator=g),
                actions=torch.randn(B, cfg.chunk_size, cfg.action_dim, generator=g), action_is_pad=pad)
