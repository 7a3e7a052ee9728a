"""The conventions that decide a LIBERO figure (the README's table in "Paper scale"), each value the code owns pinned:
image turn, state layout, gripper sign, settle steps, step limits, init states per task, actions per chunk, the
normalisation floor; and checkpoints written when the paper preset executed its whole chunk."""
import importlib.util
import inspect
import json

import numpy as np
import pytest
import torch

import data
import model
import sim_eval
from sim import libero_env
from xsvla import lerobot

libero = pytest.mark.skipif(importlib.util.find_spec("libero") is None,
                            reason="LIBERO not installed (pip install -r requirements-libero.txt)")


def test_images_turn_180_degrees_and_state_is_pos_axis_angle_fingers():
    rng = np.random.default_rng(0)
    raw = {"agentview_image": rng.integers(0, 255, (4, 6, 3), dtype=np.uint8),
           "robot0_eye_in_hand_image": rng.integers(0, 255, (4, 6, 3), dtype=np.uint8),
           "robot0_eef_pos": np.array([0.1, 0.2, 0.3]), "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
           "robot0_gripper_qpos": np.array([0.04, -0.04])}
    obs = libero_env.libero_obs(raw)
    assert np.array_equal(obs["agentview_image"], np.rot90(raw["agentview_image"], 2))  # 180 degrees, not a flip
    assert np.array_equal(obs["wrist_image"], np.rot90(raw["robot0_eye_in_hand_image"], 2))
    np.testing.assert_allclose(obs["state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04], atol=1e-7)
    assert obs["state"].dtype == np.float32
    assert lerobot.LIBERO_IMAGE_KEYS == ("observation.images.image", "observation.images.image2")
    assert [lerobot.libero_features()[k]["shape"] for k in (lerobot.STATE_KEY, lerobot.ACTION_KEY)] == [[8], [7]]


def test_settle_steps_send_open_gripper_and_step_limits_are_openpis():
    assert libero_env.LIBERO_SETTLE_ACTION.tolist() == [0, 0, 0, 0, 0, 0, -1]  # -1 opens
    assert sim_eval.EvalConfig().settle_steps == 10
    assert inspect.signature(libero_env.LiberoEnv).parameters["settle_steps"].default == 10
    assert inspect.signature(libero_env.LiberoEnv).parameters["image_size"].default == 256
    assert libero_env.LIBERO_STEP_LIMITS == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300,
                                             "libero_10": 520}
    assert sim_eval.EvalConfig().binary_gripper is False  # the command is executed as predicted, not its sign


def test_libero_runs_every_init_state_by_default_tabletop_keeps_ten():
    assert libero_env.LIBERO_INIT_STATES == 50
    assert sim_eval.EvalConfig(suite="libero_spatial").episodes_per_task == 50
    assert sim_eval.EvalConfig(suite="libero_all").episodes_per_task == 50
    assert sim_eval.EvalConfig(suite="tabletop_all").episodes_per_task == 10
    assert sim_eval.EvalConfig(suite="libero_goal", episodes_per_task=3).episodes_per_task == 3  # the flag lowers it
    with pytest.raises(SystemExit, match="--episodes_per_task must be >= 1, got -1"):
        sim_eval.EvalConfig(suite="libero_goal", episodes_per_task=-1)


@libero
def test_libero_jobs_cover_each_tasks_50_init_states_once():
    jobs = sim_eval.make_jobs(sim_eval.EvalConfig(suite="libero_spatial", policy="random", seed=7))
    assert len(jobs) == 500  # 10 tasks x 50
    for t in range(10):
        assert sorted(j["init_state"] for j in jobs if j["task_id"] == t) == list(range(50))


def test_paper_executes_10_of_50_tiny_8_of_16():
    paper, tiny = model.XSVLAConfig.preset("paper"), model.XSVLAConfig.preset("tiny")
    assert (paper.chunk_size, paper.n_action_steps, paper.image_size) == (50, 10, 512)
    assert (tiny.chunk_size, tiny.n_action_steps) == (16, 8)
    assert model.XSVLAConfig.preset("paper", n_action_steps=50).n_action_steps == 50  # --n_action_steps overrides


def test_normalisation_floors_std_at_1e3():
    norm = data.Normalizer({lerobot.STATE_KEY: {"mean": [1.0, 0.0], "std": [0.0, 2.0]}})
    np.testing.assert_allclose(norm.normalize(lerobot.STATE_KEY, np.array([1.001, 4.0], np.float32)), [1.0, 2.0],
                               rtol=1e-4)


def test_old_checkpoints_execute_what_they_recorded_and_say_so():
    tiny = model.XSVLAConfig.preset("tiny").to_dict()
    assert model.as_recorded({"xsvla": tiny, "train_config": {"preset": "tiny"}}) == (tiny, "")
    old = {**model.XSVLAConfig().to_dict(), "n_action_steps": 50}  # a paper checkpoint from before the change
    cfg, note = model.as_recorded({"xsvla": old, "train_config": {"preset": "paper"}})
    assert cfg["n_action_steps"] == 50
    assert note == ("executes 50 actions per chunk, as its config.json records; the paper preset now executes 10 "
                    "(sim_eval.py --n_action_steps N overrides it)")
    bare = {k: v for k, v in old.items() if k != "n_action_steps"}
    cfg, note = model.as_recorded({"xsvla": {**bare, "chunk_size": 30}, "train_config": {"preset": "paper"}})
    assert cfg["n_action_steps"] == 30 and "its whole chunk (its config.json records none)" in note
    assert model.as_recorded({"xsvla": model.XSVLAConfig().to_dict()}) == (model.XSVLAConfig().to_dict(), "")


def test_old_checkpoint_loads_and_evaluates_with_its_50(tmp_path, capsys):
    torch.manual_seed(0)
    policy = model.XSVLA(model.XSVLAConfig.preset("tiny", chunk_size=50, n_action_steps=50))
    stats = {lerobot.STATE_KEY: {"mean": [0.0] * 8, "std": [0.1] * 8},
             lerobot.ACTION_KEY: {"mean": [0.0] * 7, "std": [0.5] * 7}}
    ckpt = tmp_path / "old.ckpt"
    policy.save_pretrained(ckpt, stats=stats, train_config={"preset": "paper"})
    capsys.readouterr()
    assert sim_eval.ModelPolicy(sim_eval.load_checkpoint(str(ckpt), "cpu")).n_action_steps == 50
    said = [line for line in capsys.readouterr().out.splitlines() if "actions per chunk" in line]
    assert said == [f"{ckpt}: executes 50 actions per chunk, as its config.json records; the paper preset now "
                    f"executes 10 (sim_eval.py --n_action_steps N overrides it)"]
    flags = ["--ckpt", str(ckpt), "--suite", "tabletop_goal", "--tasks", "0", "--episodes_per_task", "2",
             "--max_steps", "2", "--workers", "1", "--quiet"]
    kept = sim_eval.main([*flags, "--json", str(tmp_path / "kept.json")])
    lowered = sim_eval.main([*flags, "--n_action_steps", "10", "--json", str(tmp_path / "ten.json")])
    assert kept["config"]["checkpoint"]["n_action_steps"] == 50
    assert json.loads((tmp_path / "ten.json").read_text())["config"]["checkpoint"]["n_action_steps"] == 10
    assert lowered["suites"]["tabletop_goal"]["init_states_per_task"] == 2


@libero
@pytest.mark.slow
def test_libero_smoke_run_records_50_init_states_by_default(tmp_path):
    """sim_eval.py's LIBERO default, one task, one step an episode: all 50 init states (about 2.5 min on 2 cores)."""
    out = sim_eval.main(["--policy", "random", "--suite", "libero_spatial", "--tasks", "0", "--max_steps", "1",
                         "--settle_steps", "0", "--render_size", "32", "--workers", "2", "--quiet",
                         "--json", str(tmp_path / "r.json")])
    s = out["suites"]["libero_spatial"]
    assert s["episodes"] == 50 and s["init_states_per_task"] == 50
    assert sorted(ep["init_state"] for ep in s["tasks"][0]["results"]) == list(range(50))
