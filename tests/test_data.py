"""data.py: LeRobot v3.0 write/read (images in parquet, MP4), v2.1, validation, stats, chunks, CSD helpers."""
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import data
from sim import record
from xsvla import lerobot

SIZE = 16
LENGTHS = (5, 7, 4)
TASKS = ("pick the red cube", "put the blue cube on the plate", "pick the red cube")


def synthetic_episodes(seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for n in LENGTHS:
        eps.append({
            lerobot.LIBERO_IMAGE_KEYS[0]: rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
            lerobot.LIBERO_IMAGE_KEYS[1]: rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
            lerobot.STATE_KEY: rng.standard_normal((n, 8)).astype(np.float32),
            lerobot.ACTION_KEY: rng.uniform(-1, 1, (n, 7)).astype(np.float32),
            lerobot.TARGET_CENTER_KEY: rng.uniform(0, 1000, (n, 2)).astype(np.float32),
            lerobot.TARGET_VISIBLE_KEY: rng.random(n) > 0.3,
        })
    return eps


def write_synthetic(root, features=None, eps=None):
    eps = eps or synthetic_episodes()
    w = lerobot.DatasetWriter(root, features or record.tabletop_features(SIZE))
    for e, (frames, task) in enumerate(zip(eps, TASKS)):
        w.add_episode(frames, task, operator_id=e % 3, operator_style=f"style{e % 3}")
    return w.close(), eps


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("synth") / "ds")


def test_v3_layout_on_disk(synth):
    root, _ = synth
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == lerobot.FPS
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(LENGTHS) and info["total_tasks"] == 2
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    assert info["features"][lerobot.STATE_KEY]["shape"] == [8]
    assert info["features"][lerobot.LIBERO_IMAGE_KEYS[0]]["dtype"] == "image"
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert tasks["task"].to_pylist() == ["pick the red cube", "put the blue cube on the plate"]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in eps] == [0, 5, 12] and eps[1]["tasks"] == [TASKS[1]]
    img_type = pq.read_schema(root / "data/chunk-000/file-000.parquet").field(lerobot.LIBERO_IMAGE_KEYS[0]).type
    assert img_type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def test_v3_reads_back_frame_exact(synth):
    root, eps = synth
    ds = lerobot.LeRobotDataset(root, required_features=[lerobot.STATE_KEY, lerobot.ACTION_KEY, *lerobot.LIBERO_IMAGE_KEYS])
    assert (len(ds), ds.num_episodes, ds.tasks) == (sum(LENGTHS), 3, list(TASKS[:2]))
    assert [e["operator_style"] for e in ds.episodes] == ["style0", "style1", "style2"]
    assert [(e["from_index"], e["to_index"]) for e in ds.episodes] == [(0, 5), (5, 12), (12, 16)]
    i = 0
    for e, frames in enumerate(eps):
        for t in range(LENGTHS[e]):
            item = ds[i]
            for k, v in frames.items():
                np.testing.assert_array_equal(item[k], v[t], err_msg=k)
            assert item["task"] == TASKS[e] and item["episode_index"] == e and item["frame_index"] == t
            assert item["index"] == i and item["timestamp"] == np.float32(t / lerobot.FPS)
            i += 1
    np.testing.assert_array_equal(ds.column(lerobot.ACTION_KEY), np.concatenate([f[lerobot.ACTION_KEY] for f in eps]))


def test_stats(synth):
    root, eps = synth
    ds = lerobot.LeRobotDataset(root)
    state = np.concatenate([f[lerobot.STATE_KEY] for f in eps]).astype(np.float64)
    for stats in (ds.stats, data.compute_stats(ds, [lerobot.STATE_KEY])):
        np.testing.assert_allclose(stats[lerobot.STATE_KEY]["mean"], state.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(stats[lerobot.STATE_KEY]["std"], state.std(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(stats[lerobot.STATE_KEY]["min"], state.min(0), rtol=1e-6)
        assert stats[lerobot.STATE_KEY]["count"] == [sum(LENGTHS)]
    img = data.compute_stats(ds, [lerobot.LIBERO_IMAGE_KEYS[0]])[lerobot.LIBERO_IMAGE_KEYS[0]]
    px = np.concatenate([f[lerobot.LIBERO_IMAGE_KEYS[0]] for f in eps]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.asarray(img["mean"]).reshape(3), px.mean(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(img["std"]).reshape(3), px.std(0), rtol=1e-5)
    assert np.asarray(img["max"]).shape == (3, 1, 1) and img["count"] == [px.shape[0]]


def copy_dataset(root, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


def test_truncated_parquet_is_one_clear_error(synth, tmp_path):
    root = copy_dataset(synth[0], tmp_path)
    f = root / "data/chunk-000/file-000.parquet"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(lerobot.DatasetError, match=r"file-000\.parquet.*not a valid parquet") as e:
        lerobot.LeRobotDataset(root)
    assert e.value.__cause__ is None and "\n" not in str(e.value)


def test_missing_feature_is_one_clear_error(synth, tmp_path):
    with pytest.raises(lerobot.DatasetError, match=r"info\.json.*no feature 'observation\.images\.wrist'"):
        lerobot.LeRobotDataset(synth[0], required_features=["observation.images.wrist"])
    root = copy_dataset(synth[0], tmp_path)
    f = root / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(f).drop_columns([lerobot.ACTION_KEY]), f)
    with pytest.raises(lerobot.DatasetError, match=r"file-000\.parquet.*'action' is missing"):
        lerobot.LeRobotDataset(root)


def test_wrong_shape_is_one_clear_error(synth, tmp_path):
    bad = synthetic_episodes()[:1]
    bad[0][lerobot.STATE_KEY] = np.zeros((LENGTHS[0], 9), np.float32)
    with pytest.raises(lerobot.DatasetError, match=r"'observation\.state': episode rows have 9 values, expected shape \[8\]"):
        write_synthetic(tmp_path / "bad", eps=bad)
    root = copy_dataset(synth[0], tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][lerobot.STATE_KEY]["shape"] = [9]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(lerobot.DatasetError, match=r"'observation\.state' has shape \(8,\), info\.json says \[9\]"):
        lerobot.LeRobotDataset(root)
    info["features"][lerobot.STATE_KEY]["shape"] = [8]
    info["features"][lerobot.LIBERO_IMAGE_KEYS[1]]["shape"] = [32, 32, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(lerobot.DatasetError, match=r"'observation\.images\.image2' frames are \(16, 16, 3\)"):
        lerobot.LeRobotDataset(root)


def test_hub_id_offline_is_one_clear_error(monkeypatch):
    import huggingface_hub.constants
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(lerobot.DatasetError, match=r"'nobody-xsvla/no-such-dataset' is not a local folder and could not"):
        lerobot.LeRobotDataset("nobody-xsvla/no-such-dataset")
    with pytest.raises(lerobot.DatasetError, match="not a local folder nor a hub id"):
        lerobot.LeRobotDataset("no/such/folder")


def test_v21_reader(tmp_path):
    root, eps = tmp_path / "v21", synthetic_episodes(1)
    feats = record.tabletop_features(SIZE)
    tmpl = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    (root / "meta").mkdir(parents=True)
    index = 0
    for e, frames in enumerate(eps):  # write each episode with the v3 writer, then move its parquet
        sub = lerobot.DatasetWriter(tmp_path / f"ep{e}", feats)
        sub.add_episode(frames, TASKS[e])
        sub.close()
        t = pq.read_table(tmp_path / f"ep{e}/data/chunk-000/file-000.parquet")
        n = t.num_rows
        t = t.set_column(t.schema.get_field_index("episode_index"), "episode_index", pa.array([e] * n, pa.int64()))
        t = t.set_column(t.schema.get_field_index("index"), "index", pa.array(range(index, index + n), pa.int64()))
        t = t.set_column(t.schema.get_field_index("task_index"), "task_index", pa.array([(0, 1, 0)[e]] * n, pa.int64()))
        path = root / tmpl.format(episode_chunk=0, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t, path)
        index += n
    info = {"codebase_version": "v2.1", "fps": 20, "chunks_size": 1000, "total_episodes": 3, "data_path": tmpl,
            "video_path": None, "features": feats}
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS[:2])))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e, "tasks": [TASKS[e]], "length": n}) + "\n" for e, n in enumerate(LENGTHS)))
    ds = lerobot.LeRobotDataset(root, required_features=[lerobot.STATE_KEY])
    assert ds.version == "v2.1" and len(ds) == sum(LENGTHS) and ds.stats is None
    item = ds[LENGTHS[0] + 2]  # episode 1, frame 2
    np.testing.assert_array_equal(item[lerobot.LIBERO_IMAGE_KEYS[0]], eps[1][lerobot.LIBERO_IMAGE_KEYS[0]][2])
    np.testing.assert_array_equal(item[lerobot.ACTION_KEY], eps[1][lerobot.ACTION_KEY][2])
    assert item["task"] == TASKS[1] and ds[len(ds) - 1]["task"] == TASKS[2]


def write_mp4(path, frames, fps):
    import av
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps, options={"crf": "0", "g": "4"})
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv444p"
        for img in frames:
            c.mux(s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        c.mux(s.encode(None))


def test_v3_mp4_reader(tmp_path):
    """Two episodes in one MP4 per camera, located by from_timestamp, as lerobot v3.0 stores them."""
    root, eps, fps, size = tmp_path / "vid", synthetic_episodes(2), 20, 32
    rng = np.random.default_rng(3)
    colours = rng.integers(0, 256, (sum(LENGTHS), 3))  # each frame a distinct flat colour + a moving bar
    video = np.repeat(np.repeat(colours[:, None, None, :], size, 1), size, 2).astype(np.uint8)
    for i in range(len(video)):
        video[i, :, i % size] = 255
    feats = {k: v for k, v in record.tabletop_features(SIZE).items() if k not in lerobot.LIBERO_IMAGE_KEYS}
    write_synthetic(root, feats, [{k: v for k, v in e.items() if k not in lerobot.LIBERO_IMAGE_KEYS} for e in eps])
    key = lerobot.LIBERO_IMAGE_KEYS[0]
    write_mp4(root / lerobot.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0), video, fps)
    info = json.loads((root / "meta/info.json").read_text())
    info["video_path"] = lerobot.VIDEO_PATH
    info["features"][key] = {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"],
                             "info": {"video.fps": fps, "video.codec": "h264"}}
    (root / "meta/info.json").write_text(json.dumps(info))
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    rows, start = pq.read_table(ep_path).to_pylist(), 0
    for r in rows:
        r.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                  f"videos/{key}/from_timestamp": start / fps, f"videos/{key}/to_timestamp": (start + r["length"]) / fps})
        start += r["length"]
    pq.write_table(pa.Table.from_pylist(rows), ep_path)
    ds = lerobot.LeRobotDataset(root, required_features=[key])
    for i in range(len(ds)):
        err = np.abs(ds.image(key, i).astype(int) - video[i]).mean()
        assert err < 3.0, (i, err)
    assert ds[7][key].shape == (size, size, 3)
    shutil.rmtree(root / "videos")
    with pytest.raises(lerobot.DatasetError, match=r"missing video file .*file-000\.mp4"):
        lerobot.LeRobotDataset(root)


def test_chunk_dataset_pads_at_episode_end_and_normalises(synth):
    root, eps = synth
    ds = lerobot.LeRobotDataset(root)
    cd = data.ChunkDataset(ds, chunk_size=4, image_keys=lerobot.LIBERO_IMAGE_KEYS, episodes=[1, 2], image_size=8)
    assert len(cd) == LENGTHS[1] + LENGTHS[2]
    item = cd[LENGTHS[1] - 2]  # episode 1, frame 5 of 7: two real actions, then two pads
    assert item["images"].shape == (2, 3, 8, 8) and item["images"].dtype == torch.float32
    assert 0.0 <= item["images"].min() and item["images"].max() <= 1.0
    assert item["action_is_pad"].tolist() == [False, False, True, True]
    assert (item["episode_index"], item["frame_index"]) == (1, 5)
    norm = cd.normalizer
    actions = norm.unnormalize(lerobot.ACTION_KEY, item["actions"]).numpy()
    np.testing.assert_allclose(actions[:2], eps[1][lerobot.ACTION_KEY][5:7], atol=1e-5)
    np.testing.assert_allclose(actions[2:], eps[1][lerobot.ACTION_KEY][[6, 6]], atol=1e-5)  # repeat the last
    state = norm.unnormalize(lerobot.STATE_KEY, item["state"]).numpy()
    np.testing.assert_allclose(state, eps[1][lerobot.STATE_KEY][5], atol=1e-5)
    x = np.random.default_rng(0).standard_normal((5, 8)).astype(np.float32)
    assert abs(norm.normalize(lerobot.STATE_KEY, x).std() - x.std() / np.mean(ds.stats[lerobot.STATE_KEY]["std"])) < 1.0
    np.testing.assert_allclose(norm.unnormalize(lerobot.STATE_KEY, norm.normalize(lerobot.STATE_KEY, x)), x, atol=1e-5)
    const = data.Normalizer({"a": {"mean": [2.0], "std": [0.0]}})  # std clamped away from 0
    assert np.isfinite(const.normalize("a", np.array([2.5]))).all()
    batch = next(iter(torch.utils.data.DataLoader(cd, batch_size=3, num_workers=0)))
    assert batch["actions"].shape == (3, 4, 7) and batch["action_is_pad"].dtype == torch.bool


def test_split_episodes():
    assert data.split_episodes(100) == (list(range(80)), list(range(80, 100)))
    train, held = data.split_episodes(7, 0.2)
    assert sorted(train + held) == list(range(7)) and len(held) == 1 and not set(train) & set(held)
    assert data.split_episodes(2) == ([0], [1])
