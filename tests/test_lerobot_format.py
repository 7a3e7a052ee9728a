"""xsvla/lerobot.py's writer against what lerobot's own v3.0 writer stores, field by field, without lerobot: the
info.json keys, the meta/episodes columns (flattened per-episode stats included), meta/stats.json (cameras per
channel on lerobot's subsample of frames, quantiles), the per-episode stats aggregating to the dataset's, and the
reader on recordings written before those fields."""
import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from sim import record
from xsvla import lerobot

# Expected layout, read from lerobot v0.4.4 (tag v0.4.4, commit 8fff0fde7c79f23a93d845d1a50e985de01f8b8a):
# src/lerobot/datasets/utils.py create_empty_dataset_info -> info.json's keys
INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"}
# src/lerobot/datasets/utils.py DEFAULT_FEATURES -> the index columns every dataset declares
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                  "task_index": "int64"}
# src/lerobot/datasets/lerobot_dataset.py LeRobotDatasetMetadata.save_episode, _save_episode_metadata and
# LeRobotDataset._save_episode_data -> one meta/episodes row (videos/<key>/... only for video features)
EPISODE_COLUMNS = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                   "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"]
# src/lerobot/datasets/compute_stats.py RunningQuantileStats.get_statistics with DEFAULT_QUANTILES; flattened into
# the row as flatten_dict({"stats": episode_stats}) does (utils.py): "stats/<feature>/<stat>"
STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
BINS = 5000  # RunningQuantileStats' num_quantile_bins

SIZE = 16
LENGTHS = (150, 7, 1)  # 150 frames: lerobot samples 100 of them; 1 frame: its stats without a histogram
# two tasks share an instruction (as three pairs of the 40 tabletop tasks do): lerobot's task table keys by string
TASKS = (("tabletop_spatial", 0, "pick the red cube"), ("tabletop_goal", 2, "put the cube on the plate"),
         ("tabletop_object", 5, "pick the red cube"))


def lerobot_sample(n: int) -> np.ndarray:
    """compute_stats.py sample_indices / estimate_num_samples (min 100, max 10,000, power 0.75)."""
    num = max(min(100, n), min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, num)).astype(int)


def episodes(seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for n in LENGTHS:
        img = rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)
        img[..., 2] = rng.integers(40, 200, (n, SIZE, SIZE), dtype=np.uint8)  # a channel with its own range
        eps.append({lerobot.LIBERO_IMAGE_KEYS[0]: img,
                    lerobot.LIBERO_IMAGE_KEYS[1]: rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
                    lerobot.STATE_KEY: rng.standard_normal((n, 8)).astype(np.float32),
                    lerobot.ACTION_KEY: rng.uniform(-1, 1, (n, 7)).astype(np.float32),
                    lerobot.TARGET_CENTER_KEY: rng.uniform(0, 1000, (n, 2)).astype(np.float32),
                    lerobot.TARGET_VISIBLE_KEY: rng.random(n) > 0.3})
    return eps


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root, eps = tmp_path_factory.mktemp("fmt") / "ds", episodes()
    w = lerobot.DatasetWriter(root, record.tabletop_features(SIZE))
    for i, (frames, (suite, task_id, task)) in enumerate(zip(eps, TASKS)):
        # episode 1 as the recorder gives it: PNG bytes, and one camera's stats from its raw frames
        cams = {k: list(map(lerobot.encode_png, frames[k])) for k in lerobot.LIBERO_IMAGE_KEYS} if i == 1 else {}
        key = lerobot.LIBERO_IMAGE_KEYS[0]
        given = {key: lerobot.image_stats(frames[key][lerobot_sample(LENGTHS[i])])} if i == 1 else None
        w.add_episode({**frames, **cams}, task, given, suite=suite, task_id=task_id)
    w.close()
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    return root, eps, rows, json.loads((root / "meta/stats.json").read_text())


def test_info_json_has_lerobots_keys_and_features(ds):
    root = ds[0]
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 2)
    assert info["splits"] == {"train": "0:3"} and info["video_path"] is None
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    for k, dtype in INDEX_FEATURES.items():
        assert (info["features"][k]["dtype"], info["features"][k]["shape"]) == (dtype, [1])
    for k in lerobot.LIBERO_IMAGE_KEYS:  # image (not video) features carry no "info" block in lerobot's writer
        f = info["features"][k]
        assert f["dtype"] == "image" and f["shape"] == [SIZE, SIZE, 3] and "info" not in f
        assert f["names"] == ["height", "width", "channels"]  # utils.py hw_to_dataset_features


def test_episode_rows_have_lerobots_columns_and_our_task_ids(ds):
    root, eps, rows, _ = ds
    features = json.loads((root / "meta/info.json").read_text())["features"]
    stats_cols = {f"stats/{k}/{s}" for k in features for s in STAT_KEYS}
    for i, r in enumerate(rows):
        assert list(r)[:7] == EPISODE_COLUMNS[:7] and set(EPISODE_COLUMNS) | stats_cols <= set(r)
        assert {c for c in r if c.startswith("stats/")} == stats_cols
        assert (r["episode_index"], r["length"], r["tasks"]) == (i, LENGTHS[i], [TASKS[i][2]])
        assert (r["dataset_from_index"], r["dataset_to_index"]) == (sum(LENGTHS[:i]), sum(LENGTHS[:i + 1]))
        assert (r["data/chunk_index"], r["data/file_index"], r["meta/episodes/chunk_index"]) == (0, 0, 0)
        assert (r["suite"], r["task_id"]) == TASKS[i][:2]  # the task, where task_index cannot tell shared ones apart
    assert pq.read_table(root / "meta/tasks.parquet")["task"].to_pylist() == [TASKS[0][2], TASKS[1][2]]
    assert pq.read_table(root / "data/chunk-000/file-000.parquet")["task_index"].to_pylist()[-1] == 0
    read = lerobot.LeRobotDataset(root)  # the reader keeps the ids, not the stats columns (as load_episodes)
    assert [(e["suite"], e["task_id"]) for e in read.episodes] == [t[:2] for t in TASKS]
    assert not any(c.startswith("stats/") for e in read.episodes for c in e)


def within_a_bin(q, x, name):
    """A histogram quantile lies within one bin of the sample where the cumulative count reaches q * n."""
    x = np.sort(x)
    k = max(math.ceil(QUANTILES[name] * len(x)), 1)
    assert abs(q - x[k - 1]) <= (x[-1] - x[0]) / BINS + 1e-9, (name, q, x[k - 1])


def test_camera_stats_are_lerobots_on_its_sampled_frames(ds):
    _, eps, rows, _ = ds
    for i, (frames, r) in enumerate(zip(eps, rows)):
        for key in lerobot.LIBERO_IMAGE_KEYS:
            pick = lerobot_sample(LENGTHS[i])
            assert len(pick) == min(LENGTHS[i], 100)
            px = frames[key][pick].reshape(-1, 3).astype(np.float64) / 255.0  # no downsampling below 300 px
            got = {s: np.asarray(r[f"stats/{key}/{s}"]) for s in STAT_KEYS}
            assert all(v.shape == (3, 1, 1) for s, v in got.items() if s != "count")
            assert got["count"].tolist() == [len(pick)]
            np.testing.assert_array_equal(got["min"].ravel(), px.min(0))
            np.testing.assert_array_equal(got["max"].ravel(), px.max(0))
            np.testing.assert_allclose(got["mean"].ravel(), px.mean(0), rtol=1e-12)
            np.testing.assert_allclose(got["std"].ravel(), px.std(0), rtol=1e-9)
            for name in QUANTILES:
                for c in range(3):
                    within_a_bin(got[name][c, 0, 0], px[:, c], name)
            assert 0 <= got["min"].min() and got["max"].max() <= 1


def test_numeric_stats_per_episode(ds):
    _, eps, rows, _ = ds
    for frames, r in zip(eps, rows):
        x = frames[lerobot.STATE_KEY].astype(np.float64)
        got = {s: np.asarray(r[f"stats/{lerobot.STATE_KEY}/{s}"]) for s in STAT_KEYS}
        assert got["count"].tolist() == [len(x)] and got["mean"].shape == (8,)
        np.testing.assert_allclose(got["mean"], x.mean(0), rtol=1e-12)
        np.testing.assert_allclose(got["std"], x.std(0), atol=1e-12)
        for name in QUANTILES:
            if len(x) == 1:  # compute_stats.py _compute_basic_stats: one sample, every quantile is the mean
                np.testing.assert_array_equal(got[name], x[0])
            else:
                for d in range(8):
                    within_a_bin(got[name][d], x[:, d], name)
    assert np.asarray(rows[0]["stats/frame_index/max"]).tolist() == [LENGTHS[0] - 1]


def test_dataset_stats_aggregate_the_episodes(ds):
    """compute_stats.py aggregate_feature_stats (v0.4.4): count-weighted means and quantiles, pooled variance."""
    _, eps, rows, stats = ds
    assert set(stats) == set(json.loads((ds[0] / "meta/info.json").read_text())["features"])
    for key, got in stats.items():
        assert set(got) == STAT_KEYS, key
        ep = {s: np.stack([np.asarray(r[f"stats/{key}/{s}"], np.float64) for r in rows]) for s in STAT_KEYS}
        n = ep["count"][:, 0]
        w = (n / n.sum()).reshape(-1, *[1] * (ep["mean"].ndim - 1))
        mean = (w * ep["mean"]).sum(0)
        np.testing.assert_allclose(got["mean"], mean, rtol=1e-9, atol=1e-12, err_msg=key)
        var = (w * (ep["std"] ** 2 + (ep["mean"] - mean) ** 2)).sum(0)
        np.testing.assert_allclose(got["std"], np.sqrt(var), rtol=1e-6, atol=1e-9, err_msg=key)
        np.testing.assert_array_equal(got["min"], ep["min"].min(0), err_msg=key)
        np.testing.assert_array_equal(got["max"], ep["max"].max(0), err_msg=key)
        assert got["count"] == [int(n.sum())]
        for name in QUANTILES:
            np.testing.assert_allclose(got[name], (w * ep[name]).sum(0), rtol=1e-12, atol=1e-12, err_msg=key)
    cam = stats[lerobot.LIBERO_IMAGE_KEYS[0]]
    assert np.asarray(cam["mean"]).shape == (3, 1, 1) and cam["count"] == [100 + 7 + 1]
    assert cam["min"][2] == [[40 / 255]] and cam["max"][2] == [[199 / 255]]


def test_state_and_action_stats_are_exact_over_every_frame(ds):
    """mean / std / min / max / count over every frame (the policy's normalisation), as the writer always kept them:
    float64 sums per episode, then over episodes."""
    _, eps, _, stats = ds
    for key in (lerobot.STATE_KEY, lerobot.ACTION_KEY):
        a = [e[key].astype(np.float64) for e in eps]
        s, ss = a[0].sum(0), (a[0] * a[0]).sum(0)
        for x in a[1:]:
            s, ss = s + x.sum(0), ss + (x * x).sum(0)
        n = sum(LENGTHS)
        mean = s / n
        assert stats[key]["mean"] == mean.tolist() and stats[key]["count"] == [n]
        assert stats[key]["std"] == np.sqrt(np.maximum(ss / n - mean * mean, 0.0)).tolist()
        assert stats[key]["min"] == np.concatenate(a).min(0).tolist()
        assert stats[key]["max"] == np.concatenate(a).max(0).tolist()


def test_camera_stats_given_on_other_frames_are_refused(tmp_path):
    frames = episodes()[1]
    w = lerobot.DatasetWriter(tmp_path / "ds", record.tabletop_features(SIZE))
    key = lerobot.LIBERO_IMAGE_KEYS[0]
    with pytest.raises(lerobot.DatasetError, match=r"camera_stats\['observation\.images\.image'\] counts 3 frames"):
        w.add_episode(frames, "pick the red cube", {key: lerobot.image_stats(frames[key][:3])})


def test_large_frames_are_strided_as_lerobot_does():
    """auto_downsample_height_width: a side of 300 px or more, stride int(longest side / 150)."""
    frames = np.random.default_rng(1).integers(0, 256, (2, 320, 300, 3), dtype=np.uint8)
    got = lerobot.image_stats(frames)
    px = frames[:, ::2, ::2].reshape(-1, 3) / 255.0
    np.testing.assert_allclose(got["mean"].ravel(), px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(got["std"].ravel(), px.std(0), rtol=1e-9)


def test_reader_takes_a_recording_without_the_new_fields(ds, tmp_path):
    """A recording from before per-episode and camera stats: episode rows without stats/ columns, stats.json with
    mean / std / min / max / count for the numeric features only."""
    root, eps, _, stats = ds
    old = tmp_path / "old"
    (old / "meta/episodes/chunk-000").mkdir(parents=True)
    (old / "data").symlink_to(root / "data")
    for f in ("info.json", "tasks.parquet"):
        (old / "meta" / f).write_bytes((root / "meta" / f).read_bytes())
    t = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    t = t.select([c for c in t.column_names if not c.startswith("stats/")])
    pq.write_table(t, old / "meta/episodes/chunk-000/file-000.parquet")
    plain = {k: {s: v[s] for s in ("mean", "std", "min", "max", "count")} for k, v in stats.items()
             if k not in lerobot.LIBERO_IMAGE_KEYS}
    (old / "meta/stats.json").write_text(json.dumps(plain))
    read = lerobot.LeRobotDataset(old, required_features=[lerobot.STATE_KEY, *lerobot.LIBERO_IMAGE_KEYS])
    assert read.num_episodes == 3 and read.stats == plain and read.episodes[2]["suite"] == TASKS[2][0]
    key = lerobot.LIBERO_IMAGE_KEYS[0]
    np.testing.assert_array_equal(read[LENGTHS[0]][key], eps[1][key][0])


def test_histogram_quantiles_read_lerobots_histogram():
    """Ten samples 0..9 (bins 9/5000 wide): the median is read at the top of 4's bin (the 5th sample fills it), q10
    falls in the first bin, which RunningQuantileStats answers with its lower edge, min - 1e-10."""
    q = dict(zip(lerobot.QUANTILE_KEYS, lerobot.histogram_quantiles(np.arange(10.0), np.ones(10), 0.0, 9.0)))
    assert q["q01"] == q["q10"] == -1e-10
    assert 4 < q["q50"] <= 4 + 9 / BINS and 8 < q["q90"] <= 8 + 9 / BINS
