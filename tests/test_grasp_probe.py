"""grasp_probe.py: the phases around the first grasp, the state perturbation, and a run on a tiny policy."""
import json

import numpy as np
import pytest
import torch

import data
import grasp_probe
import lfm
from synthetic import write_random_dataset


def test_phases_follow_the_recorded_gripper_and_height():
    grip = np.array([-1, -1, -1, -1, -1, -1, -1, 1, 1, 1, 1, 1, -1, -1], float)
    z = np.array([.1, .1, .1, .1, .1, .1, .05, .05, .055, .058, .07, .09, .09, .1])
    got = grasp_probe.grasp_phases(grip, z)
    assert got == [(2, "before"), (3, "before"), (4, "before"), (5, "before"), (6, "before"),
                   (7, "dwell"), (8, "dwell"), (9, "dwell"), (10, "carry"), (11, "carry")]  # ends at the open
    assert grasp_probe.grasp_phases(-np.ones(5), np.zeros(5)) == []  # never closes (a push)


def test_perturb_moves_only_height_and_fingers():
    stats = {data.STATE_KEY: {"mean": np.zeros(8), "std": np.full(8, 0.5)}}
    norm = data.Normalizer(stats)
    raw = torch.tensor([[0.1, 0.2, 0.05, 0, 0, 1.5, 0.045, 0.07]])
    out = norm.unnormalize(data.STATE_KEY, grasp_probe.perturb(norm.normalize(data.STATE_KEY, raw), norm, 0.03, 0.06))
    assert torch.allclose(out, torch.tensor([[0.1, 0.2, 0.08, 0, 0, 1.5, 0.06, 0.07]]), atol=1e-6)


def test_probe_counts_every_phase_frame_and_repeats(tmp_path):
    ds = write_random_dataset(tmp_path / "demos", 3, 12, ["pick up the red cube"])
    lfm.main(["--smoke", "--dataset", ds, "--out", str(tmp_path / "p.ckpt"), "--threads", "1", "--no_latent"])
    d = data.LeRobotDataset(ds)
    grip, z = d.column(data.ACTION_KEY)[:, -1], d.column(data.STATE_KEY)[:, 2]
    want = [ph for e in d.episodes
            for _, ph in grasp_probe.grasp_phases(grip[e["from_index"]:e["to_index"]], z[e["from_index"]:e["to_index"]])]
    args = ["--ckpt", str(tmp_path / "p.ckpt"), "--dataset", ds, "--batch_size", "4"]
    a = grasp_probe.main([*args, "--json", str(tmp_path / "a.json")])
    assert {ph: a[ph]["frames"] for ph in grasp_probe.PHASES} == {ph: want.count(ph) for ph in grasp_probe.PHASES}
    assert sum(a[ph]["frames"] for ph in grasp_probe.PHASES) > 0
    assert json.loads((tmp_path / "a.json").read_text()) == a and grasp_probe.main(args)["dwell"] == a["dwell"]
    with pytest.raises(SystemExit, match="no checkpoint"):
        grasp_probe.main(["--ckpt", str(tmp_path / "none"), "--dataset", ds])
