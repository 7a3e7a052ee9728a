"""analysis/train_studies.py: lfm.py's run with the study options through TrainConfig.objective -- k flow draws per
prefix, the random image shift -- each recorded, repeatable under a seed, and lfm.py's own run at their defaults."""
import json
import math

import pytest
import torch

import lfm
import model as M
from analysis import train_studies
from synthetic import SMALL, make_batch, write_random_dataset

TASKS = ["pick up the red cube and place it on the plate", "put the blue cylinder in the bowl"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> str:
    return write_random_dataset(tmp_path_factory.mktemp("ds") / "tiny_demos", 4, 12, TASKS)


def run(main, dataset, out, *flags):
    """One in-process smoke run (one torch thread, so that runs compare exactly) -> its training lines."""
    main(["--smoke", "--dataset", dataset, "--out", str(out), "--threads", "1", *flags])
    path = out.with_name(out.name + ".metrics.jsonl")
    return [m for m in map(json.loads, path.read_text().splitlines()) if "loss" in m]


def test_flow_samples_average_draws_over_one_prefix():
    """K (tau, eps) draws per encoded prefix: the flow loss is exactly the mean of the K single-draw losses."""
    torch.manual_seed(0)
    policy = M.XSVLA(M.XSVLAConfig.preset("tiny", **SMALL)).eval()
    batch, K = make_batch(policy, B=2), 3
    B, S, A = batch["actions"].shape
    g = torch.Generator().manual_seed(0)
    eps, tau = torch.randn(B * K, S, A, generator=g), torch.rand(B * K, generator=g)
    with torch.no_grad():
        together = train_studies.flow_draws_loss(policy, batch, 0.0, K, eps=eps, tau=tau, z_mode="zero")[1]
        apart = [policy(batch, eps=eps[k::K], tau=tau[k::K], z_mode="zero")[1]["flow_loss"] for k in range(K)]
    torch.testing.assert_close(together["flow_loss"], torch.stack(apart).mean(), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(apart[0], apart[1])  # the draws differ


def test_at_their_defaults_the_studies_are_lfm_py_itself(dataset, tmp_path):
    plain = run(lfm.main, dataset, tmp_path / "plain.ckpt")
    study = run(train_studies.main, dataset, tmp_path / "study.ckpt")
    assert [m["loss"] for m in plain] == [m["loss"] for m in study]
    raw = json.loads((tmp_path / "study.ckpt" / "config.json").read_text())["train_config"]
    assert raw["command"].startswith("python -m analysis.train_studies ")
    assert (raw["flow_samples"], raw["random_shift"]) == (1, 0)


def test_flow_samples_train_and_are_recorded(dataset, tmp_path):
    out = tmp_path / "k4.ckpt"
    lines = run(train_studies.main, dataset, out, "--no_latent", "--steps", "2", "--flow_samples", "4")
    raw = json.loads((out / "config.json").read_text())
    assert raw["train_config"]["flow_samples"] == 4 and raw["train_config"]["data_layouts"] is None  # not tabletop
    assert all(math.isfinite(m["flow_loss"]) for m in lines)
    assert M.XSVLA.from_pretrained(str(out)).cfg.use_latent is False  # an lfm.py policy
    with pytest.raises(SystemExit, match="--flow_samples 0: expected a positive integer"):
        run(train_studies.main, dataset, tmp_path / "k0.ckpt", "--flow_samples", "0")


def test_random_shift_changes_the_training_images_and_repeats_under_a_seed(dataset, tmp_path):
    first = [run(train_studies.main, dataset, tmp_path / f"{i}.ckpt", "--random_shift", "3", "--steps", "2")[0]["loss"]
             for i in range(2)]
    plain = run(lfm.main, dataset, tmp_path / "plain.ckpt", "--steps", "2")[0]["loss"]
    assert first[0] == first[1] != plain  # the same draws for a seed; not the unshifted run's loss
    with pytest.raises(SystemExit, match="--random_shift -1"):
        run(train_studies.main, dataset, tmp_path / "bad.ckpt", "--random_shift", "-1")
    with pytest.raises(SystemExit):  # lfm.py itself has no study flag
        run(lfm.main, dataset, tmp_path / "none.ckpt", "--random_shift", "3")
