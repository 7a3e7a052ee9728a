"""What a training sample is, for both stages: the episode split, normalisation stats, the Normalizer, and
stage 2's action chunks.

Implements the data side of the paper: the demonstrations both stages train on (Method §Stage 2, App. A.2:
action chunks A_t = a_{t:t+k} with padded actions past an episode's end masked) and stage 1's episode split
(Method §Stage 1, App. A.1; paper: 0-79 / 80-99). The datasets themselves are LeRobot v3.0 / v2.1 folders or hub
ids, read by xsvla/lerobot.py; the embedded one is recorded by sim/record.py. Stage 1's sampling weights are in
csd.py, the augmentations of both stages in xsvla/augment.py, the teacher labels in xsvla/teacher.py.

Choices where the paper is silent: actions past an episode's end repeat the last action and are flagged in
action_is_pad (SmolVLA/lerobot); normalisation is mean/std with std clamped at 1e-3 (lerobot's MEAN_STD, which
adds 1e-8); the held-out episodes are the last 20 % (recorded episodes cycle through the tasks, so every task is
in both parts).
"""
from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from xsvla.lerobot import ACTION_KEY, DatasetError, LIBERO_IMAGE_KEYS, LeRobotDataset, STATE_KEY


# ----------------------------------------------------------------------------- stats, normalisation
def compute_stats(ds: LeRobotDataset, keys) -> dict:
    """{key: {"mean", "std", "min", "max", "count"}} as lists; cameras per channel, pixels in [0, 1],
    shape (3, 1, 1) as lerobot stores them, over <= 500 evenly spaced frames."""
    stats = {}
    for k in keys:
        if k in ds.image_keys:
            pick = np.linspace(0, len(ds) - 1, min(len(ds), 500)).astype(int)
            acc = np.zeros((4, 3))  # sum, sum of squares, min, max
            acc[2], n = np.inf, 0
            for i in pick:
                px = ds.image(k, int(i)).reshape(-1, 3).astype(np.float64) / 255.0
                acc[0] += px.sum(0)
                acc[1] += (px * px).sum(0)
                acc[2], acc[3], n = np.minimum(acc[2], px.min(0)), np.maximum(acc[3], px.max(0)), n + len(px)
            mean, std = acc[0] / n, np.sqrt(np.maximum(acc[1] / n - (acc[0] / n) ** 2, 0))
            lo, hi, shape = acc[2], acc[3], (3, 1, 1)
        else:
            x = ds.column(k).astype(np.float64).reshape(len(ds), -1)
            mean, std, lo, hi, n, shape = x.mean(0), x.std(0), x.min(0), x.max(0), len(x), x.shape[1:]
        stats[k] = {"mean": mean.reshape(shape).tolist(), "std": std.reshape(shape).tolist(),
                    "min": lo.reshape(shape).tolist(), "max": hi.reshape(shape).tolist(), "count": [int(n)]}
    return stats


def norm_stats(ds: LeRobotDataset, keys, say=None) -> dict:
    """Per-dim normalisation stats keyed by feature name (mean, std, min, max): meta/stats.json where it has them
    for every key, else computed from the data (`say`, if given, is told so: it takes a while)."""
    have = ds.stats and all(k in ds.stats and "mean" in ds.stats[k] and "std" in ds.stats[k] for k in keys)
    if not have and say:
        say(f"computing normalisation stats for {', '.join(keys)} ({len(ds)} frames)")
    stats = {k: ds.stats[k] for k in keys} if have else compute_stats(ds, keys)
    return {k: {s: v for s, v in d.items() if s in ("mean", "std", "min", "max")} for k, d in stats.items()}


class Normalizer:
    """x_norm = (x - mean) / max(std, 1e-3) per feature key; numpy or torch in, same type out."""

    def __init__(self, stats: dict, min_std: float = 1e-3):
        self.stats = stats
        self._ms = {k: (np.asarray(v["mean"], np.float32), np.maximum(np.asarray(v["std"], np.float32), min_std))
                    for k, v in stats.items() if isinstance(v, dict) and "mean" in v and "std" in v}

    def _get(self, key, x):
        if key not in self._ms:
            raise KeyError(f"no normalisation stats for '{key}' (have: {', '.join(sorted(self._ms))})")
        mean, std = self._ms[key]
        if torch.is_tensor(x):
            as_t = lambda v: torch.as_tensor(v, dtype=x.dtype, device=x.device)
            return as_t(mean), as_t(std)
        return mean, std

    def normalize(self, key: str, x):
        mean, std = self._get(key, x)
        return (x - mean) / std

    def unnormalize(self, key: str, x):
        mean, std = self._get(key, x)
        return x * std + mean


# ----------------------------------------------------------------------------- action chunks (stage 2)
def split_episodes(num_episodes: int, holdout_frac: float = 0.2) -> tuple[list[int], list[int]]:
    """Fixed split by episode: the first (1 - holdout_frac) train, the rest held out (paper: 0-79 / 80-99)."""
    if not 0.0 <= holdout_frac < 1.0:
        raise ValueError(f"holdout_frac must be in [0, 1), got {holdout_frac}")
    n_train = num_episodes - int(round(num_episodes * holdout_frac))
    if num_episodes > 1 and holdout_frac > 0:
        n_train = min(max(n_train, 1), num_episodes - 1)
    return list(range(n_train)), list(range(n_train, num_episodes))


def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    if img.shape[0] == size and img.shape[1] == size:
        return img
    return np.asarray(Image.fromarray(img).resize((size, size), Image.Resampling.BILINEAR))


class ChunkDataset(torch.utils.data.Dataset):
    """Frame t -> images, normalised state, the normalised action chunk a_{t:t+k} and its pad mask.

    Past the episode's end the chunk repeats the last action and action_is_pad is True there
    (the flow loss masks those steps out, as SmolVLA does)."""

    def __init__(self, ds: LeRobotDataset, chunk_size: int, image_keys=LIBERO_IMAGE_KEYS, state_key: str = STATE_KEY,
                 action_key: str = ACTION_KEY, episodes: list[int] | None = None, stats: dict | None = None,
                 image_size: int = 128):
        missing = [k for k in (*image_keys, state_key, action_key) if k not in ds.features]
        if missing:
            raise DatasetError(f"{ds.root}: dataset has no feature {missing} (it has: {', '.join(sorted(ds.features))})")
        self.ds, self.chunk_size, self.image_size = ds, int(chunk_size), int(image_size)
        self.image_keys, self.state_key, self.action_key = list(image_keys), state_key, action_key
        self.stats = stats if stats is not None else norm_stats(ds, [state_key, action_key])
        self.normalizer = Normalizer(self.stats)
        chosen = ds.episodes if episodes is None else [ds.episodes[e] for e in episodes]
        self.indices = np.concatenate([np.arange(e["from_index"], e["to_index"]) for e in chosen] or [np.zeros(0, int)])
        self._end = np.zeros(len(ds), np.int64)  # frame -> first frame past its episode
        for e in ds.episodes:
            self._end[e["from_index"]:e["to_index"]] = e["to_index"]
        self._state = ds.column(state_key).astype(np.float32).reshape(len(ds), -1)
        self._action = ds.column(action_key).astype(np.float32).reshape(len(ds), -1)
        self.state_dim, self.action_dim = self._state.shape[1], self._action.shape[1]

    def __len__(self) -> int:
        return len(self.indices)

    def state_and_chunk(self, i: int) -> dict:
        """Frame i -> its normalised state, the normalised action chunk from i and the chunk's pad mask."""
        steps = np.arange(i, i + self.chunk_size)
        is_pad = steps >= self._end[i]
        actions = self._action[np.minimum(steps, self._end[i] - 1)]  # (chunk, action_dim)
        return {"state": torch.from_numpy(self.normalizer.normalize(self.state_key, self._state[i])),
                "actions": torch.from_numpy(self.normalizer.normalize(self.action_key, actions)),
                "action_is_pad": torch.from_numpy(is_pad)}

    def __getitem__(self, j: int) -> dict:
        i = int(self.indices[j])
        imgs = np.stack([resize_image(self.ds.image(k, i), self.image_size) for k in self.image_keys])  # (n_cam, S, S, 3)
        imgs = np.ascontiguousarray(imgs.transpose(0, 3, 1, 2), dtype=np.float32) * np.float32(1 / 255)
        return {"images": torch.from_numpy(imgs),  # (n_cam, 3, S, S) in [0, 1]
                **self.state_and_chunk(i),
                "task": self.ds.tasks[int(self.ds._task_index[i])],
                "episode_index": int(self.ds.column("episode_index")[i]),
                "frame_index": int(self.ds.column("frame_index")[i])}
