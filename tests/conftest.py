"""Shared test setup: headless MuJoCo rendering, the repo root on sys.path, CPU only; a tiny policy checkpoint."""
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest  # noqa: E402  (below: after the environment and sys.path above)
import torch  # noqa: E402

import model  # noqa: E402
from xsvla import lerobot  # noqa: E402


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """A random-init tiny policy saved the way lfm.py saves one (config, weights, stats, processor)."""
    torch.manual_seed(0)
    policy = model.XSVLA(model.XSVLAConfig.preset("tiny"))
    stats = {lerobot.STATE_KEY: {"mean": [0.0] * 8, "std": [0.1] * 8},
             lerobot.ACTION_KEY: {"mean": [0.0] * 7, "std": [0.5] * 7}}
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    policy.save_pretrained(path, stats=stats, train_config={"steps": 0, "note": "random init"})
    return str(path)
