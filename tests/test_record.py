"""record.py: a tiny real recording reads back frame-exact against a re-run; the recording's guards."""
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from analysis import approach_eval
from sim import expert, record, tabletop
from xsvla import lerobot


def test_record_reads_back_frame_exact(tmp_path):
    """A tiny real recording (one suite, one demo per task, 2 worker processes) against a re-run."""
    out = record.record(str(tmp_path / "rec"), suite="tabletop_spatial", episodes_per_task=1, seed=3, workers=2,
                      image_size=32)
    ds = lerobot.LeRobotDataset(out, required_features=[*lerobot.LIBERO_IMAGE_KEYS, lerobot.STATE_KEY, lerobot.ACTION_KEY,
                                                     lerobot.TARGET_CENTER_KEY, lerobot.TARGET_VISIBLE_KEY])
    info = json.loads((out / "meta/info.json").read_text())
    assert ds.num_episodes >= 1 and info["tabletop"]["attempted"] == 10 and info["layouts"] == "libero"
    assert ds.num_episodes + info["tabletop"]["discarded"] == 10
    seeds = [e["seed"] for e in ds.episodes]
    assert len(set(seeds)) == len(seeds) and all(e["operator_style"] == tabletop.EXPERT_STYLES[e["operator_id"]]
                                                 for e in ds.episodes)
    ep = ds.episodes[0]
    env = tabletop.make_env(ep["suite"], ep["task_id"], image_size=32)
    operator = expert.ScriptedExpert(ep["operator_id"], seed=ep["seed"])
    obs, inf = env.reset(seed=ep["seed"])
    operator.reset(env)
    for i in range(ep["from_index"], ep["to_index"]):
        item = ds[i]
        action = operator.act(env)
        np.testing.assert_array_equal(item[lerobot.ACTION_KEY], action)
        np.testing.assert_array_equal(item[lerobot.STATE_KEY], obs["state"])
        np.testing.assert_array_equal(item[lerobot.LIBERO_IMAGE_KEYS[0]], obs["agentview_image"])
        np.testing.assert_array_equal(item[lerobot.LIBERO_IMAGE_KEYS[1]], obs["wrist_image"])
        np.testing.assert_array_equal(item[lerobot.TARGET_CENTER_KEY], inf["target_center"])
        assert item[lerobot.TARGET_VISIBLE_KEY] == inf["target_visible"] and item["task"] == env.instruction
        obs, _, _, _, inf = env.step(action)
    assert inf["success"]  # the last recorded action completed the task
    record.close_envs([env])
    row = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    for key in lerobot.LIBERO_IMAGE_KEYS:  # the workers' camera stats: lerobot's sample of the frames recorded
        pick = ep["from_index"] + lerobot.stats_frame_indices(ep["length"])
        for name, value in lerobot.image_stats(np.stack([ds.image(key, int(i)) for i in pick])).items():
            np.testing.assert_allclose(row[f"stats/{key}/{name}"], value, rtol=1e-12, err_msg=f"{key} {name}")
        sampled = sum(len(lerobot.stats_frame_indices(e["length"])) for e in ds.episodes)
        assert ds.stats[key]["count"] == [sampled]  # lerobot-train reads meta/stats.json's entry of every camera


def test_record_refuses_an_existing_dataset_and_an_unknown_suite(tmp_path):
    out = record.record(str(tmp_path / "rec"), suite="tabletop_goal", episodes_per_task=1, workers=0, image_size=16)
    with pytest.raises(SystemExit, match="already there"):
        record.record(str(out), suite="tabletop_goal", episodes_per_task=1, workers=0, image_size=16)
    with pytest.raises(SystemExit, match="--suite tabletop_nope: unknown"):
        record.main(["--suite", "tabletop_nope", "--out", str(tmp_path / "other"), "--workers", "0"])
    with pytest.raises(SystemExit, match="episodes_per_task must be >= 1"):
        record.main(["--episodes_per_task", "0", "--out", str(tmp_path / "other")])
    assert record.ensure_embedded_dataset(out) == out  # present: not re-recorded
    with pytest.raises(SystemExit, match="layouts must be one of libero, random, got 'fixed'"):
        record.main(["--layouts", "fixed", "--out", str(tmp_path / "other")])
    info_path = out / "meta/info.json"  # a recording from before the protocols had names: the random one
    info = json.loads(info_path.read_text())
    del info["layouts"]
    info_path.write_text(json.dumps(info))
    assert record.recorded_layouts(info) == "random" and record.recorded_layouts({"features": {}}) is None
    with pytest.raises(SystemExit, match="recorded on layouts='random'"):
        record.ensure_embedded_dataset(out)  # the defaults never train on the other protocol silently


def test_styles_choose_the_operators_on_the_same_layouts():
    every = record.record_jobs(record.RecordConfig(suite="tabletop_spatial", episodes_per_task=3))
    one = record.record_jobs(record.RecordConfig(suite="tabletop_spatial", episodes_per_task=3, styles="right_mid"))
    two = record.record_jobs(record.RecordConfig(suite="tabletop_spatial", episodes_per_task=3, styles="2,0"))
    assert [j["seed"] for j in every] == [j["seed"] for j in one] == [j["seed"] for j in two]  # same layouts
    assert {j["style"] for j in one} == {1} and [j["style"] for j in two[:3]] == [2, 0, 2]
    some = record.record_jobs(record.RecordConfig(suite="tabletop_goal", tasks="0,7", episodes_per_task=3))
    assert [(j["task_id"]) for j in some] == [0, 7] * 3
    with pytest.raises(SystemExit, match="--tasks 0,10: task ids must be in"):
        record.record_jobs(record.RecordConfig(suite="tabletop_goal", tasks="0,10"))
    assert [j["style"] for j in every[:4]] == [0, 1, 2, 0]  # the default rotation, unchanged
    with pytest.raises(SystemExit, match="--styles 'slow': 'slow' is not a style id"):
        record.main(["--styles", "slow", "--out", "unused"])
    with pytest.raises(SystemExit, match="listed twice"):
        record.main(["--styles", "1,right_mid", "--out", "unused"])


def test_action_noise_is_a_stationary_correlated_process_on_the_motion_only():
    noise, a = record.ActionNoise(0.5, seed=0), np.zeros(7, np.float32)
    a[6] = 1.0
    n = np.stack([noise(a) for _ in range(20000)])
    assert np.all(n[:, [3, 4]] == 0) and np.all(n[:, 6] == 1)  # roll, pitch, gripper as given
    motion = n[:, record.NOISE_DIMS]
    assert np.allclose(motion[2000:].mean(0), 0, atol=0.05) and np.allclose(motion[2000:].std(0), 0.5, atol=0.05)
    lag1 = np.mean([np.corrcoef(motion[1000:-1, k], motion[1001:, k])[0, 1] for k in range(4)])
    assert abs(lag1 - record.NOISE_CORR) < 0.03
    again = record.ActionNoise(0.5, seed=0)
    np.testing.assert_array_equal(np.stack([again(a) for _ in range(5)]), n[:5])  # seeded per episode
    assert record.ActionNoise(0.0, seed=0)(a) is a
    with pytest.raises(SystemExit, match="action_noise must be in"):
        record.main(["--action_noise", "1.5", "--out", "unused"])


def test_a_noisy_recording_keeps_the_operators_action_at_the_state_it_reached():
    """DART: the simulator ran action + noise, the dataset holds the operator's action; replayed step by step."""
    cfg = record.RecordConfig(suite="tabletop_spatial", episodes_per_task=1, image_size=16, action_noise=0.5)
    job = record.record_jobs(cfg)[0]
    noisy, clean = record._record_one(job), record._record_one({**job, "action_noise": 0.0})
    env = tabletop.make_env(job["suite"], job["task_id"], image_size=16)
    operator, noise = expert.ScriptedExpert(job["style"], seed=job["seed"]), record.ActionNoise(0.5, job["seed"])
    obs, _ = env.reset(seed=job["seed"])
    operator.reset(env)
    for state, action in zip(noisy["frames"][lerobot.STATE_KEY], noisy["frames"][lerobot.ACTION_KEY]):
        np.testing.assert_array_equal(state, obs["state"])
        np.testing.assert_array_equal(action, operator.act(env))
        obs, *_ = env.step(noise(action))
    n = min(len(noisy["frames"][lerobot.STATE_KEY]), len(clean["frames"][lerobot.STATE_KEY]))
    drift = np.abs(noisy["frames"][lerobot.STATE_KEY][:n, :3] - clean["frames"][lerobot.STATE_KEY][:n, :3]).max()
    assert drift > 0.005  # the noise moved the arm off the clean path (metres)
    record.close_envs([env] + list(record._ENVS.values()))
    record._ENVS.clear()


def test_grasp_jitter_moves_the_recorded_pinch_off_centre():
    cfg = record.RecordConfig(suite="tabletop_spatial", episodes_per_task=1, image_size=16, grasp_jitter=0.03)
    job = record.record_jobs(cfg)[0]
    env = record._ENVS[(job["suite"], job["task_id"], 16, "libero")] = tabletop.make_env(  # it tracks the pinch
        job["suite"], job["task_id"], image_size=16, env_class=approach_eval.TrackedTabletopEnv)
    r = record._record_one(job)
    assert r["success"] and 0.005 < abs(r["grasp_offset"]) <= 0.03
    assert abs(env.pinch_xy - abs(r["grasp_offset"])) < 0.01  # the pinch lands where the operator aimed (m)
    assert record._record_one(job)["grasp_offset"] == r["grasp_offset"]  # drawn per episode, from its seed
    assert record._record_one({**job, "grasp_jitter": 0.0})["grasp_offset"] == 0 and env.pinch_xy < 0.005
    record.close_envs(record._ENVS.values())
    record._ENVS.clear()
    with pytest.raises(SystemExit, match="grasp_jitter must be in"):
        record.main(["--grasp_jitter", "0.05", "--out", "unused"])
