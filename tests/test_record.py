"""record.py: a tiny real recording reads back frame-exact against a re-run; the recording's guards."""
import json

import numpy as np
import pytest

import data
import expert
import record
import tabletop


def test_record_reads_back_frame_exact(tmp_path):
    """A tiny real recording (one suite, one demo per task, 2 worker processes) against a re-run."""
    out = record.record(str(tmp_path / "rec"), suite="tabletop_spatial", episodes_per_task=1, seed=3, workers=2,
                      image_size=32)
    ds = data.LeRobotDataset(out, required_features=[*data.LIBERO_IMAGE_KEYS, data.STATE_KEY, data.ACTION_KEY,
                                                     data.TARGET_CENTER_KEY, data.TARGET_VISIBLE_KEY])
    info = json.loads((out / "meta/info.json").read_text())
    assert ds.num_episodes >= 1 and info["tabletop"]["attempted"] == 10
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
        np.testing.assert_array_equal(item[data.ACTION_KEY], action)
        np.testing.assert_array_equal(item[data.STATE_KEY], obs["state"])
        np.testing.assert_array_equal(item[data.LIBERO_IMAGE_KEYS[0]], obs["agentview_image"])
        np.testing.assert_array_equal(item[data.LIBERO_IMAGE_KEYS[1]], obs["wrist_image"])
        np.testing.assert_array_equal(item[data.TARGET_CENTER_KEY], inf["target_center"])
        assert item[data.TARGET_VISIBLE_KEY] == inf["target_visible"] and item["task"] == env.instruction
        obs, _, _, _, inf = env.step(action)
    assert inf["success"]  # the last recorded action completed the task
    record.close_envs([env])


def test_record_refuses_an_existing_dataset_and_an_unknown_suite(tmp_path):
    out = record.record(str(tmp_path / "rec"), suite="tabletop_goal", episodes_per_task=1, workers=0, image_size=16)
    with pytest.raises(SystemExit, match="already there"):
        record.record(str(out), suite="tabletop_goal", episodes_per_task=1, workers=0, image_size=16)
    with pytest.raises(SystemExit, match="--suite tabletop_nope: unknown"):
        record.main(["--suite", "tabletop_nope", "--out", str(tmp_path / "other"), "--workers", "0"])
    with pytest.raises(SystemExit, match="episodes_per_task must be >= 1"):
        record.main(["--episodes_per_task", "0", "--out", str(tmp_path / "other")])
    assert data.ensure_embedded_dataset(out) == out  # present: not re-recorded


def test_styles_choose_the_operators_on_the_same_layouts():
    every = record.record_jobs(record.RecordConfig(suite="tabletop_spatial", episodes_per_task=3))
    one = record.record_jobs(record.RecordConfig(suite="tabletop_spatial", episodes_per_task=3, styles="right_mid"))
    two = record.record_jobs(record.RecordConfig(suite="tabletop_spatial", episodes_per_task=3, styles="2,0"))
    assert [j["seed"] for j in every] == [j["seed"] for j in one] == [j["seed"] for j in two]  # same layouts
    assert {j["style"] for j in one} == {1} and [j["style"] for j in two[:3]] == [2, 0, 2]
    assert [j["style"] for j in every[:4]] == [0, 1, 2, 0]  # the default rotation, unchanged
    with pytest.raises(SystemExit, match="--styles 'slow': 'slow' is not a style id"):
        record.main(["--styles", "slow", "--out", "unused"])
    with pytest.raises(SystemExit, match="listed twice"):
        record.main(["--styles", "1,right_mid", "--out", "unused"])
