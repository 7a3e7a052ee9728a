"""latent_probe.py: the probe on separable and on random features, the stratified by-episode split, the chunks
it encodes, and the script end to end on a smoke checkpoint (JSON keys, PNG size); a --no_latent checkpoint
stops with one clear message. Tiny synthetic dataset (12 episodes, 3 styles) and 4-step lfm.py smoke runs."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import data
import lfm
import model
from synthetic import write_random_dataset
from analysis import latent_probe as lp
from xsvla import lerobot

STYLES = ("left_low_fast", "right_mid", "top_high_slow")
TASKS = ["pick up the red cube and place it on the plate", "put the blue cylinder in the bowl"]
N_EPISODES, T = 12, 14


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> str:
    """12 episodes x 14 frames of 32 px frames, styles rotating as the recorder's (episode % 3)."""
    return write_random_dataset(tmp_path_factory.mktemp("ds") / "tiny_demos", N_EPISODES, T, TASKS, STYLES)


def smoke(dataset, out, *flags) -> Path:
    lfm.main(["--smoke", "--dataset", dataset, "--out", str(out), "--threads", "1", "--holdout_frac", "0.5", *flags])
    return out


@pytest.fixture(scope="module")
def ckpt(dataset, tmp_path_factory) -> Path:
    return smoke(dataset, tmp_path_factory.mktemp("lfm") / "lfm.ckpt")


@pytest.fixture(scope="module")
def result(ckpt, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("latent")
    return lp.main(["--ckpt", str(ckpt), "--out", str(out), "--stride", "3"]), out


def blobs(n: int, sep: float, seed: int):
    """3 Gaussian classes in 6-D, class means sep apart on separate axes."""
    g = torch.Generator().manual_seed(seed)
    y = torch.arange(n) % 3
    x = torch.randn(n, 6, generator=g)
    x[torch.arange(n), y] += sep
    return x, y


def test_probe_separates_separable_features_and_is_at_chance_on_noise():
    x, y = blobs(600, 8.0, 0)
    r = lp.probe(x[:300], y[:300], x[300:], y[300:], 3)
    assert r["accuracy"] > 0.99 and min(r["per_class"]) > 0.97
    g = torch.Generator().manual_seed(1)
    noise, labels = torch.randn(3300, 20, generator=g), torch.randint(0, 3, (3300,), generator=g)
    r = lp.probe(noise[:300], labels[:300], noise[300:], labels[300:], 3)
    assert abs(r["accuracy"] - 1 / 3) < 0.05  # 3000 test points: a 1/3 rate has sd 0.009
    # the probe is invariant to a per-feature affine rescaling (features are standardised)
    x2 = x * torch.tensor([1e3, 1e-3, 5, 1, 1, 1]) + 7
    assert lp.probe(x2[:300], y[:300], x2[300:], y[300:], 3)["accuracy"] > 0.99


def test_split_is_by_episode_disjoint_stratified_and_seeded():
    styles = [STYLES[i % 3] for i in range(13)]  # 5 / 4 / 4 episodes per style
    tr, te = lp.split_by_episode(styles, seed=0)
    assert not set(tr) & set(te) and sorted(tr + te) == list(range(13))
    for s, n in zip(STYLES, (5, 4, 4)):
        assert sum(styles[i] == s for i in tr) == (n + 1) // 2 and sum(styles[i] == s for i in te) == n // 2
    assert lp.split_by_episode(styles, seed=0) == (tr, te)
    assert any(lp.split_by_episode(styles, seed=k) != (tr, te) for k in range(1, 5))
    with pytest.raises(SystemExit, match="'right_mid' has 1 episode"):
        lp.split_by_episode(["left_low_fast", "left_low_fast", "right_mid"], seed=0)


def test_heldout_episodes_are_lfms():
    assert lp.heldout_episodes(400, 0.1) == (list(range(360, 400)), "heldout")
    assert lp.heldout_episodes(12, 0.5)[0] == data.split_episodes(12, 0.5)[1]
    assert lp.heldout_episodes(5, 0.0) == (list(range(5)), "train")
    assert lp.heldout_episodes(5, 0.0, other_recording=True) == (list(range(5)), "other")
    assert lp.heldout_episodes(400, 0.1, other_recording=True)[0] == list(range(400))


def test_other_recording_is_told_from_the_checkpoints_own(tmp_path):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    a = str(tmp_path / "a")
    assert not lp.is_other_recording("", a) and not lp.is_other_recording(a, None)  # no --dataset / not recorded
    assert not lp.is_other_recording(a, a) and not lp.is_other_recording(str(tmp_path / "b" / ".." / "a"), a)
    assert lp.is_other_recording(str(tmp_path / "b"), a) and lp.is_other_recording("org/hub_id", a)


def test_chunks_match_chunkdataset_without_images(dataset, ckpt):
    ds = lerobot.LeRobotDataset(dataset)
    policy = model.XSVLA.from_pretrained(str(ckpt))
    k = policy.cfg.chunk_size
    chunks = lp.StateActionChunks(ds, k, lerobot.STATE_KEY, lerobot.ACTION_KEY, [6, 7], policy.stats, stride=3)
    ref = data.ChunkDataset(ds, k, episodes=[6, 7], stats=policy.stats, image_size=32)
    assert len(chunks) == 2 * len(range(0, T, 3))
    for j, i in ((0, 0), (1, 3), (4, 12), (5, 14)):  # chunk j is frame i of episodes 6, 7 (frame 12: 2 real steps)
        a, b = chunks[j], ref[i]
        assert a["episode_pos"] == 6 + i // T and b["frame_index"] == (i % T)
        for key in ("state", "actions", "action_is_pad"):
            assert torch.equal(a[key], b[key]), key
    assert int((~chunks[4]["action_is_pad"]).sum()) == 2 and "images" not in chunks[0]


def test_untrained_encoder_control_is_seeded_fresh_and_leaves_the_global_generator(dataset, ckpt):
    ds = lerobot.LeRobotDataset(dataset)
    policy = model.XSVLA.from_pretrained(str(ckpt)).eval()
    chunks = lp.StateActionChunks(ds, policy.cfg.chunk_size, lerobot.STATE_KEY, lerobot.ACTION_KEY, [6, 7], policy.stats, 3)
    after = []
    for seed in (0, 1):
        torch.manual_seed(123)
        a = lp.encode_all(policy, chunks, batch_size=4, seed=seed)
        after.append(torch.rand(3))
    assert torch.equal(*after)  # the control's seed does not leak into the global generator
    a, b, c = (lp.encode_all(policy, chunks, 4, seed=s) for s in (0, 0, 1))
    assert a["mu_untrained"].shape == a["mu"].shape
    assert torch.equal(a["mu_untrained"], b["mu_untrained"]) and torch.equal(a["mu"], c["mu"])  # seeded; mu fixed
    assert not torch.allclose(a["mu_untrained"], c["mu_untrained"])  # another seed, another random encoder
    assert not torch.allclose(a["mu_untrained"], a["mu"])  # not the trained encoder


def test_end_to_end_writes_json_and_png(result, dataset):
    res, out = result
    saved = json.loads((out / "latent.json").read_text())
    keys = {"probe_accuracy", "chance", "majority", "n_train", "n_test", "n_episodes_train", "n_episodes_test",
            "state_only_accuracy", "actions_only_accuracy", "untrained_encoder_accuracy", "per_style", "explained_variance", "checkpoint",
            "command", "seed", "stride"}
    assert keys <= set(saved) and saved["probe_accuracy"] == res["probe_accuracy"]
    # held out by lfm.py: episodes 6..11, 2 per style -> 1 per style on each side; 5 chunks each at stride 3
    assert saved["split"] == "heldout" and saved["n_episodes_train"] == saved["n_episodes_test"] == 3
    assert sorted(saved["episodes_train"] + saved["episodes_test"]) == list(range(6, 12))
    assert saved["n_train"] == saved["n_test"] == 3 * len(range(0, T, 3))
    assert saved["chance"] == pytest.approx(1 / 3) and saved["majority"] == pytest.approx(1 / 3)
    assert set(saved["per_style"]) == set(STYLES) and all(v["n_test"] == 5 for v in saved["per_style"].values())
    for key in ("probe_accuracy", "state_only_accuracy", "actions_only_accuracy", "untrained_encoder_accuracy"):
        assert 0.0 <= saved[key] <= 1.0
    per = [v["accuracy"] for v in saved["per_style"].values()]  # equal test counts: balanced = plain accuracy
    assert saved["balanced_accuracy"]["mu"] == pytest.approx(np.mean(per)) == pytest.approx(saved["probe_accuracy"])
    ev = saved["explained_variance"]
    assert len(ev) == 2 and ev[0] >= ev[1] > 0 and sum(ev) <= 1 + 1e-9
    assert saved["checkpoint"]["steps"] == 4 and saved["checkpoint"]["kl_weight"] == lfm.TrainConfig.kl_weight
    assert saved["stride"] == 3 and saved["seed"] == 0 and "--stride 3" in saved["command"]
    assert saved["dataset"] == str(lerobot.LeRobotDataset(dataset).root)  # the checkpoint's dataset by default
    with Image.open(out / "latent.png") as im:
        assert im.size == (800, 800) and im.mode == "RGB"
        assert len(np.unique(np.asarray(im).reshape(-1, 3), axis=0)) > 3  # points and text drawn, not blank


def test_no_latent_checkpoint_is_a_clear_exit(dataset, tmp_path):
    out = smoke(dataset, tmp_path / "fm.ckpt", "--no_latent", "--steps", "1")
    with pytest.raises(SystemExit, match="use_latent=False .*no CVAE"):
        lp.main(["--ckpt", str(out), "--out", str(tmp_path / "r")])
    with pytest.raises(SystemExit, match="not a checkpoint folder"):
        lp.main(["--ckpt", str(tmp_path / "missing")])
