"""grasp_probe.py: the phases around the first grasp, the state perturbation, and a run on a tiny policy."""
import json

import numpy as np
import pytest
import torch

import data
import lfm
from synthetic import write_random_dataset
from analysis import grasp_probe
from sim import record
from xsvla import lerobot


def test_phases_follow_the_recorded_gripper_and_height():
    grip = np.array([-1, -1, -1, -1, -1, -1, -1, 1, 1, 1, 1, 1, -1, -1], float)
    z = np.array([.1, .1, .1, .1, .1, .1, .05, .05, .055, .058, .07, .09, .09, .1])
    got = grasp_probe.grasp_phases(grip, z)
    assert got == [(2, "before"), (3, "before"), (4, "before"), (5, "before"), (6, "before"),
                   (7, "dwell"), (8, "dwell"), (9, "dwell"), (10, "carry"), (11, "carry")]  # ends at the open
    assert grasp_probe.grasp_phases(-np.ones(5), np.zeros(5)) == []  # never closes (a push)


def test_perturb_moves_only_height_and_fingers():
    stats = {lerobot.STATE_KEY: {"mean": np.zeros(8), "std": np.full(8, 0.5)}}
    norm = data.Normalizer(stats)
    raw = torch.tensor([[0.1, 0.2, 0.05, 0, 0, 1.5, 0.045, 0.07]])
    out = norm.unnormalize(lerobot.STATE_KEY, grasp_probe.perturb(norm.normalize(lerobot.STATE_KEY, raw), norm, 0.03, 0.06))
    assert torch.allclose(out, torch.tensor([[0.1, 0.2, 0.08, 0, 0, 1.5, 0.06, 0.07]]), atol=1e-6)


def test_probe_counts_every_phase_frame_and_repeats(tmp_path):
    ds = write_random_dataset(tmp_path / "demos", 3, 12, ["pick up the red cube"])
    lfm.main(["--smoke", "--dataset", ds, "--out", str(tmp_path / "p.ckpt"), "--threads", "1", "--no_latent"])
    d = lerobot.LeRobotDataset(ds)
    grip, z = d.column(lerobot.ACTION_KEY)[:, -1], d.column(lerobot.STATE_KEY)[:, 2]
    want = [ph for e in d.episodes
            for _, ph in grasp_probe.grasp_phases(grip[e["from_index"]:e["to_index"]], z[e["from_index"]:e["to_index"]])]
    args = ["--ckpt", str(tmp_path / "p.ckpt"), "--dataset", ds, "--batch_size", "4"]
    a = grasp_probe.main([*args, "--json", str(tmp_path / "a.json")])
    assert {ph: a[ph]["frames"] for ph in grasp_probe.PHASES} == {ph: want.count(ph) for ph in grasp_probe.PHASES}
    assert sum(a[ph]["frames"] for ph in grasp_probe.PHASES) > 0
    assert json.loads((tmp_path / "a.json").read_text()) == a and grasp_probe.main(args)["dwell"] == a["dwell"]
    with pytest.raises(SystemExit, match="no checkpoint"):
        grasp_probe.main(["--ckpt", str(tmp_path / "none"), "--dataset", ds])


def test_handover_counts_the_grasps_the_policy_takes_over(tmp_path):
    ds = str(record.record(str(tmp_path / "demos"), suite="tabletop_spatial", episodes_per_task=1, workers=0,
                           image_size=16))
    lfm.main(["--smoke", "--dataset", ds, "--out", str(tmp_path / "p.ckpt"), "--threads", "1", "--no_latent"])
    args = ["--ckpt", str(tmp_path / "p.ckpt"), "--dataset", ds, "--episodes", "2", "--handover_steps", "3"]
    res = grasp_probe.main([*args, "--handover", "0"])
    assert res["pick_episodes"] == res["pinched"] == 2 and res["median_pinch_cm"] < 1.0  # the expert pinches centred
    assert 0 <= res["let_go"] <= 2 and res["lifted"] == 0  # 3 policy steps cannot lift a cube 2.5 cm
    off = grasp_probe.main([*args, "--handover", "0.03"])
    assert off["pinched"] == 2 and 2.5 < off["median_pinch_cm"] < 3.5  # the offset lands where it was asked
