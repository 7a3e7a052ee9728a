"""sim_eval.py: the closed-loop protocol, anchors (expert / random), worker invariance, schema, faults, videos, LIBERO."""
import copy
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import data
import sim_eval
from sim import libero_env, record, results_format, tabletop, video
from xsvla import lerobot, runtime

HAVE_LIBERO = importlib.util.find_spec("libero") is not None
libero = pytest.mark.skipif(not HAVE_LIBERO, reason="LIBERO not installed (pip install -r requirements-libero.txt)")


def run(tmp_path, *flags, name="r.json"):
    workers = [] if "--workers" in flags else ["--workers", "1"]  # in this process unless a test asks for a pool
    out = sim_eval.main([*flags, *workers, "--json", str(tmp_path / name), "--quiet"])
    assert json.loads((tmp_path / name).read_text()) == json.loads(json.dumps(out))  # what was written
    return out


def episodes(out):
    return [ep for s in out["suites"].values() for t in s["tasks"] for ep in t["results"]]


def test_expert_scores_high_and_results_validate(tmp_path):
    out = run(tmp_path, "--policy", "expert", "--suite", "tabletop_all", "--episodes_per_task", "2", "--workers", "2")
    assert list(out["suites"]) == list(tabletop.SUITES)
    for name, s in out["suites"].items():
        assert s["episodes"] == 20 and s["success"] >= 0.95, (name, s["success"], s["failures"])
        assert s["steps_per_episode"] < tabletop.STEP_LIMITS[name]
        assert len(s["tasks"]) == 10 and s["tasks"][3]["instruction"] == tabletop.SUITES[name][3].instruction
    for ep in episodes(out):
        assert ep["init_state"] == ep["episode"] % 50 and ep["reason"] in ("none", "wrong_object", "nothing_grasped",
                                                                          "dropped", "other", "timeout")
        assert ep["success"] == (ep["reason"] == "none")
    assert out["config"]["eval"]["policy"] == "expert" and out["config"]["checkpoint"] is None
    assert out["layouts"] == "libero" and out["train_layouts"] is None and "layouts_note" not in out
    assert out["timing"]["steps"] == sum(ep["steps"] for ep in episodes(out)) and out["timing"]["sim_s"] > 0
    results_format.validate_results(out)
    for path, value in ((("suites", "tabletop_goal", "ci95"), [0.0, 0.5]),  # no longer brackets the success
                        (("suites", "tabletop_long", "tasks", 0, "results", 1, "steps"), "12"),
                        (("average",), 0.1), (("suites", "tabletop_object", "failures"), {"other": 5})):
        bad = copy.deepcopy(out)
        node = bad
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        with pytest.raises(ValueError, match="^results"):
            results_format.validate_results(bad)


def test_demo_layouts_replay_the_recorded_layouts(tmp_path):
    ds = str(record.record(str(tmp_path / "demos"), suite="tabletop_goal", episodes_per_task=2, workers=0, image_size=16))
    out = run(tmp_path, "--policy", "expert", "--suite", "tabletop_goal", "--tasks", "3", "--episodes_per_task", "2",
              "--demo_layouts", str(ds))
    s = out["suites"]["tabletop_goal"]
    assert s["success"] == 1.0 and "approach" not in s  # the approach: analysis/approach_eval.py
    assert [ep["init_state"] for ep in episodes(out)] == [-1, -1]
    recorded = lerobot.LeRobotDataset(ds)
    env = tabletop.make_env("tabletop_goal", 3, render=False)
    for ep in (m for m in recorded.episodes if m["task_id"] == 3):  # the job's layout is the recording's
        env.reset(seed=int(ep["seed"]))
        frame = recorded[ep["dataset_from_index"]]
        assert np.allclose(env.state(), np.asarray(frame[lerobot.STATE_KEY]), atol=1e-5)
    with pytest.raises(SystemExit, match="fewer than --episodes_per_task"):
        run(tmp_path, "--policy", "expert", "--suite", "tabletop_goal", "--tasks", "3", "--episodes_per_task", "3",
            "--demo_layouts", str(ds))
    with pytest.raises(SystemExit, match="cannot read"):
        run(tmp_path, "--policy", "expert", "--suite", "tabletop_goal", "--demo_layouts", str(tmp_path / "none"))


def test_a_protocol_mismatch_is_said(tmp_path, tiny_ckpt, capsys):
    """A checkpoint trained on one layout protocol and evaluated on the other: the table and the JSON say so."""
    ckpt = tmp_path / "random_trained.ckpt"
    shutil.copytree(tiny_ckpt, ckpt)
    raw = json.loads((ckpt / "config.json").read_text())
    raw["train_config"]["data_layouts"] = "random"
    (ckpt / "config.json").write_text(json.dumps(raw))
    flags = ["--ckpt", str(ckpt), "--suite", "tabletop_goal", "--tasks", "0", "--episodes_per_task", "1",
             "--max_steps", "3"]
    out = run(tmp_path, *flags)
    assert out["layouts"] == "libero" and out["train_layouts"] == "random"
    assert "trained on layouts=random" in out["layouts_note"] and out["layouts_note"] in capsys.readouterr().out
    out = run(tmp_path, *flags, "--layouts", "random")
    assert out["layouts"] == "random" and "layouts_note" not in out
    with pytest.raises(SystemExit, match="--layouts 'fixed': expected one of libero, random"):
        sim_eval.main(["--layouts", "fixed"])


def test_a_plain_run_is_rank_0_of_1_and_keeps_its_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - 1))
    try:
        assert runtime.init_distributed(None) == (0, 1, None)  # sim_eval.py's call: no device, threads untouched
        assert torch.get_num_threads() == max(1, threads - 1) and not torch.distributed.is_initialized()
    finally:
        torch.set_num_threads(threads)


def test_random_policy_scores_near_zero(tmp_path):
    out = run(tmp_path, "--policy", "random", "--suite", "tabletop_all", "--episodes_per_task", "1", "--workers", "2")
    assert all(s["success"] <= 0.1 for s in out["suites"].values()), {k: s["success"] for k, s in out["suites"].items()}
    assert out["average"] <= 0.05
    for name, s in out["suites"].items():  # failures run to the suite's step limit and are all counted
        failed = [ep for t in s["tasks"] for ep in t["results"] if not ep["success"]]
        assert all(ep["steps"] == sim_eval.step_limit(name) for ep in failed)
        assert sum(s["failures"].values()) == len(failed) and "sim_error" not in s["failures"]


def test_model_policy_same_results_for_1_and_2_workers(tmp_path, tiny_ckpt):
    flags = ["--ckpt", tiny_ckpt, "--suite", "tabletop_object", "--tasks", "0,7", "--episodes_per_task", "2",
             "--max_steps", "20", "--threads", "1", "--seed", "3"]
    one = run(tmp_path, *flags, "--workers", "1", name="w1.json")
    two = run(tmp_path, *flags, "--workers", "2", name="w2.json")
    assert one["suites"] == two["suites"]
    eps = episodes(one)
    assert [(e["episode"], e["init_state"]) for e in eps] == [(0, 3), (1, 4)] * 2
    assert len({e["seed"] for e in eps}) == 4 and all(e["steps"] == 20 for e in eps)
    ck = one["config"]["checkpoint"]
    assert ck["train_config"]["note"] == "random init" and ck["model_config"]["chunk_size"] == 16


def test_model_wrapper_batch_queue_and_clipping(tiny_ckpt, monkeypatch):
    """Eval mode once, images (1, 2, 3, S, S) in [0, 1], normalised state, chunk executed n_action_steps at a time,
    unnormalised and clipped, queue cleared on reset, same noise for the same episode seed."""
    policy = sim_eval.load_checkpoint(tiny_ckpt, "cpu")
    wrapper = sim_eval.ModelPolicy(policy, n_action_steps=5)
    assert not policy.training
    calls, real = [], policy.sample_actions

    def spy(batch, eps=None, num_steps=None, z=None):
        calls.append((batch, eps, z))
        return real(batch, eps=eps, num_steps=num_steps, z=z) * 0 + torch.linspace(-3, 3, 7)  # normalised chunk
    monkeypatch.setattr(policy, "sample_actions", spy)
    env = tabletop.make_env("tabletop_spatial", 2)
    obs, _ = env.reset(options={"init_state": 0})
    wrapper.reset(env, seed=11)
    acts = [wrapper.act(obs, env) for _ in range(12)]
    assert len(calls) == 3  # ceil(12 / 5)
    b = calls[0][0]
    assert b["images"].shape == (1, 2, 3, 128, 128) and 0 <= b["images"].min() and b["images"].max() <= 1
    assert torch.allclose(b["state"][0], torch.from_numpy(obs["state"]) / 0.1)
    assert torch.equal(b["images"][0, 1], torch.from_numpy(obs["wrist_image"]).permute(2, 0, 1) / 255.0)
    np.testing.assert_allclose(acts[0], np.clip(np.linspace(-3, 3, 7) * 0.5, -1, 1), atol=1e-6)
    wrapper.reset(env, seed=11)
    wrapper.act(obs, env)
    assert len(calls) == 4 and torch.equal(calls[3][1], calls[0][1])  # queue cleared, noise reproducible
    assert all(c[2] is None for c in calls)  # the paper's z = 0 (sample_actions' default)
    binary = sim_eval.ModelPolicy(policy, n_action_steps=5, binary_gripper=True)
    binary.reset(env, seed=11)
    got = binary.act(obs, env)
    np.testing.assert_allclose(got[:-1], acts[0][:-1], atol=1e-6)  # the arm's commands untouched
    assert acts[0][-1] == pytest.approx(1.0) and got[-1] == 1.0  # clipped +1.5 -> +1 either way
    monkeypatch.setattr(policy, "sample_actions", 
                        lambda batch, eps=None, num_steps=None, z=None: torch.full((1, policy.cfg.chunk_size, 7),
                                                                                     -0.1))
    binary.reset(env, seed=11)
    continuous = sim_eval.ModelPolicy(policy, n_action_steps=5)
    continuous.reset(env, seed=11)
    g_bin, g_cont = binary.act(obs, env)[-1], continuous.act(obs, env)[-1]
    assert -1 < g_cont < 0 and g_bin == -1.0  # a half-open command: executed as is, or as "open"


def inject_fault(monkeypatch, kind):
    """The simulator of the episode on init state 1 fails at its third step: raises, or returns a NaN state."""
    reset, step = tabletop.TabletopEnv.reset, tabletop.TabletopEnv.step

    def faulty_reset(self, seed=None, options=None):
        self.faulty = (options or {}).get("init_state") == 1
        return reset(self, seed, options)

    def faulty_step(self, action):
        out = step(self, action)
        if self.faulty and self.steps == 3:
            if kind == "nan":
                out[0]["state"] = np.full_like(out[0]["state"], np.nan)
            else:
                raise RuntimeError("injected simulator fault")
        return out
    monkeypatch.setattr(tabletop.TabletopEnv, "reset", faulty_reset)
    monkeypatch.setattr(tabletop.TabletopEnv, "step", faulty_step)


def test_simulator_fault_is_recorded_and_the_rest_complete(tmp_path, monkeypatch):
    flags = ["--policy", "random", "--suite", "tabletop_spatial", "--tasks", "4", "--episodes_per_task", "3",
             "--max_steps", "15"]
    clean = episodes(run(tmp_path, *flags, name="clean.json"))
    for kind, reason in (("error", "sim_error"), ("nan", "nonfinite_state")):
        with monkeypatch.context() as m:
            inject_fault(m, kind)
            eps = episodes(run(tmp_path, *flags, name="f.json"))
        assert eps[1]["reason"] == reason and not eps[1]["success"] and eps[1]["steps"] == (2 if kind == "error" else 3)
        assert ("injected" in eps[1]["error"]) if kind == "error" else ("non-finite" in eps[1]["error"])
        assert [eps[0], eps[2]] == [clean[0], clean[2]]  # the others run on, on a rebuilt env, unchanged

    def broken_reset(self, seed=None, options=None):
        raise RuntimeError("mujoco exploded")
    original = tabletop.TabletopEnv.reset
    tabletop.TabletopEnv.reset = lambda self, seed=None, options=None: (
        broken_reset(self) if options["init_state"] == 2 else original(self, seed, options))
    try:
        eps = episodes(run(tmp_path, *flags, name="reset.json"))
    finally:
        tabletop.TabletopEnv.reset = original
    assert eps[2]["reason"] == "sim_error" and "mujoco exploded" in eps[2]["error"] and eps[2]["steps"] == 0
    assert eps[:2] == clean[:2]


def test_videos_and_contact_sheet(tmp_path):
    import av
    out = run(tmp_path, "--policy", "expert", "--suite", "tabletop_goal", "--tasks", "8", "--episodes_per_task", "2",
              "--video_dir", str(tmp_path / "vid"))
    for ep in episodes(out):
        with av.open(str(tmp_path / "vid" / "tabletop_goal" / f"task08_ep{ep['episode']:02d}.mp4")) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        assert len(frames) == ep["steps"] + video.EpisodeVideo.FPS  # every step + 1 s showing the outcome
        assert frames[0].shape == (256 + video.EpisodeVideo.BAND, 512, 3)
    from PIL import Image
    sheet = Image.open(tmp_path / "vid" / "tabletop_goal_contact_sheet.png")
    assert sheet.size[0] == 2 * 256 and sheet.size[1] > 100


def test_wilson_interval_and_clear_errors(tmp_path):
    assert results_format.wilson(10, 10) == (pytest.approx(0.7225, abs=1e-4), 1.0)
    assert results_format.wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    lo, hi = results_format.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    with pytest.raises(SystemExit, match="--suite 'tabletop_foo': unknown"):
        sim_eval.main(["--suite", "tabletop_foo"])
    with pytest.raises(SystemExit, match="lfm.py"):
        sim_eval.main(["--ckpt", str(tmp_path / "missing.ckpt")])
    (tmp_path / "bad.ckpt").mkdir()
    (tmp_path / "bad.ckpt" / "config.json").write_text("{}")
    with pytest.raises(SystemExit, match="cannot load as an XS-VLA checkpoint"):
        sim_eval.load_checkpoint(str(tmp_path / "bad.ckpt"), "cpu")
    with pytest.raises(SystemExit, match="tabletop_\\* suites only"):
        sim_eval.main(["--policy", "expert", "--suite", "libero_goal"])
    with pytest.raises(SystemExit, match="task ids must be in"):
        sim_eval.main(["--policy", "random", "--suite", "tabletop_goal", "--tasks", "12"])
    with pytest.raises(SystemExit, match="task ids must be in"):
        sim_eval.main(["--policy", "random", "--suite", "tabletop_goal", "--tasks", "1,x"])


def test_missing_libero_is_one_clear_message(monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "libero", None)  # import fails as if not installed
    monkeypatch.setitem(sys.modules, "libero.libero", None)
    with pytest.raises(SystemExit, match="requirements-libero.txt"):
        sim_eval.main(["--policy", "random", "--suite", "libero_spatial"])


def test_flags_help_is_the_field_comment(capsys):
    with pytest.raises(SystemExit):
        sim_eval.parse_args(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "init state (seed + e) % 50" in out and "--quiet no progress bar" in out


def test_quat2axisangle():
    half = np.pi / 4  # 90 degrees about z
    np.testing.assert_allclose(libero_env.quat2axisangle([0, 0, np.sin(half), np.cos(half)]), [0, 0, np.pi / 2])
    np.testing.assert_allclose(libero_env.quat2axisangle([0, 0, 0, 1]), [0, 0, 0])
    np.testing.assert_allclose(libero_env.quat2axisangle([1, 0, 0, 0]), [np.pi, 0, 0])  # 180 about x


@libero
def test_libero_observation_mapping_and_orientation():
    """Images = renderer output rotated 180 degrees = the upright camera view mirrored left-right (LeRobot LIBERO);
    state = eef pos + axis-angle(eef quat) + gripper qpos; 50 fixed init states; reset reproducible."""
    import mujoco
    from robosuite.utils.transform_utils import quat2axisangle
    env = libero_env.LiberoEnv("libero_spatial", 0, image_size=128, settle_steps=0)
    try:
        assert len(env.init_states) == 50 and env.max_episode_steps == 220
        obs, _ = env.reset(seed=0, options={"init_state": 7})
        raw = env.raw
        assert np.array_equal(obs["agentview_image"], raw["agentview_image"][::-1, ::-1])
        assert np.array_equal(obs["wrist_image"], raw["robot0_eye_in_hand_image"][::-1, ::-1])
        want = np.concatenate([raw["robot0_eef_pos"], quat2axisangle(raw["robot0_eef_quat"].copy()),
                               raw["robot0_gripper_qpos"]])
        np.testing.assert_allclose(obs["state"], want, rtol=1e-6, atol=1e-6)
        sim = env.env.env.sim
        renderer = mujoco.Renderer(sim.model._model, 128, 128)
        renderer.update_scene(sim.data._data, camera="agentview")
        upright = renderer.render().astype(np.float32)  # MuJoCo's own renderer: row 0 = top of the view
        renderer.close()
        diff = {name: np.abs(obs["agentview_image"] - img).mean() for name, img in
                {"as_is": upright, "vflip": upright[::-1], "mirror": upright[:, ::-1], "rot180": upright[::-1, ::-1]}.items()}
        assert min(diff, key=diff.get) == "mirror" and 2 * diff["mirror"] < min(diff["as_is"], diff["rot180"]), diff
        again, _ = env.reset(seed=0, options={"init_state": 7})
        np.testing.assert_allclose(again["state"], obs["state"], atol=1e-6)
        obs2, r, done, trunc, info = env.step(np.zeros(7))
        assert obs2["state"].shape == (8,) and info["success"] is False and env.failure_reason() == "timeout"
    finally:
        env.close()


@libero
def test_libero_smoke_rollout_every_suite(tmp_path, tiny_ckpt):
    out = run(tmp_path, "--ckpt", tiny_ckpt, "--suite", "libero_all", "--tasks", "0", "--episodes_per_task", "1",
              "--max_steps", "3", "--render_size", "128", "--workers", "2")
    assert list(out["suites"]) == list(libero_env.LIBERO_STEP_LIMITS)
    for name, s in out["suites"].items():
        ep = s["tasks"][0]["results"][0]
        assert ep["steps"] == 3 and ep["reason"] == "timeout" and ep["error"] is None, (name, ep)
        assert s["init_states_per_task"] == 1  # --episodes_per_task 1 lowers the default 50
        assert s["tasks"][0]["instruction"] == libero_env.libero_task_names(name)[0]


def test_torchrun_shards_episodes_and_gathers_the_same_results(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path
    flags = ["--policy", "random", "--suite", "tabletop_goal", "--tasks", "0,5", "--episodes_per_task", "3",
             "--max_steps", "12", "--quiet"]
    single = run(tmp_path, *flags, name="single.json")
    repo = Path(sim_eval.__file__).resolve().parent
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(repo / "sim_eval.py"), *flags, "--json", str(tmp_path / "ddp.json")]
    proc = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = json.loads((tmp_path / "ddp.json").read_text())
    assert ddp["config"]["world_size"] == 2 and ddp["suites"] == single["suites"]


def _group_members(pgid: int) -> list[int]:
    """Live processes of one process group (Linux /proc); zombies count as gone."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":  # fields: state, ppid, pgrp, ...
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_sigterm_stops_the_workers_and_writes_nothing(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    repo = Path(sim_eval.__file__).resolve().parent
    out = tmp_path / "r.json"
    cmd = [sys.executable, str(repo / "sim_eval.py"), "--policy", "random", "--suite", "tabletop_all",
           "--episodes_per_task", "50", "--workers", "2", "--quiet", "--json", str(out)]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.time() + 120
        while len(_group_members(proc.pid)) < 3 and time.time() < deadline:  # the parent and its two workers
            time.sleep(0.2)
        assert len(_group_members(proc.pid)) >= 3, "the worker pool never started"
        time.sleep(2)  # let the workers take their first jobs
        proc.send_signal(signal.SIGTERM)  # to the parent only, as a scheduler or `kill` sends it
        _, err = proc.communicate(timeout=60)
        deadline = time.time() + 20
        while _group_members(proc.pid) and time.time() < deadline:
            time.sleep(0.2)
        assert _group_members(proc.pid) == [], "workers outlived their parent"
        assert proc.returncode != 0 and "interrupted after" in err.strip().splitlines()[-1], err[-2000:]
        assert not out.exists()
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_pool_workers_free_their_renderers_and_exit_quietly(tmp_path, tiny_ckpt, capfd):
    """Left to the interpreter's exit hooks, each rendering worker printed an EGL_NOT_INITIALIZED traceback."""
    run(tmp_path, "--ckpt", tiny_ckpt, "--suite", "tabletop_spatial", "--tasks", "0,1", "--episodes_per_task", "1",
        "--max_steps", "2", "--workers", "2")
    assert "Traceback" not in capfd.readouterr().err
