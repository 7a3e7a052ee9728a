"""analysis/approach_eval.py: the approach and grasp tracking, and sim_eval.py's protocol unchanged beside it (the
same episodes, init states, seeds, success and steps; the approach fields added)."""
import numpy as np
import pytest

import sim_eval
from analysis import approach_eval
from sim import expert as E
from sim import record, results_format
from sim import tabletop as T
from test_tabletop import run


def tracked(suite, task_id, **kw):
    return T.make_env(suite, task_id, render=False, env_class=approach_eval.TrackedTabletopEnv, **kw)


def test_approach_names_the_object_reached_first():
    env = tracked("tabletop_object", 0)  # "put the red cube in the basket"
    env.reset(options={"init_state": 2})
    assert env.approach() == {"reached": "none", "target_cm": None, "grasp": "far", "low_cm": None,
                               "pinch_cm": None, "let_go": False}  # starts high
    expert = E.ScriptedExpert(1, seed=0)
    expert.reset(env)
    run(env, expert.act)
    a = env.approach()
    assert a["reached"] == "target" and a["target_cm"] < 1.0 and a["grasp"] == "lifted"
    assert abs(a["low_cm"] - 100 * T.GRASP_Z) < 1.0  # the expert grasps at GRASP_Z
    env.reset(options={"init_state": 2})
    expert.reset(env, subtasks=[("in", "red_cylinder", "basket")])  # an operator who picks the distractor
    run(env, expert.act)
    assert env.approach()["reached"] == "other" and env.approach()["target_cm"] > 3.0
    assert env.approach()["grasp"] == "far"


@pytest.mark.parametrize("change, stage", [("never_close", "over"), ("stay_high", "closed"), ("on_top", "closed"),
                                           ("let_go", "pinched"), (None, "lifted")])
def test_grasp_stage_says_how_far_the_grasp_got(change, stage):
    """The expert on "put the red cube in the basket", altered: fingers never close -> "over"; never below 11.5 cm
    (over the object but above its top, so closing pinches nothing) -> "closed"; held at 10.6 cm, the fingertips
    2 mm into its top, so the closing fingers slide onto its top face and both touch it -> still "closed" (a policy
    failure seen in rollouts); opens again 3 steps after pinching it and never closes -> "pinched" and let go (the
    commonest policy failure on fitted layouts); unaltered -> "lifted", not let go."""
    env = tracked("tabletop_object", 0)
    env.reset(options={"init_state": 2})
    expert = E.ScriptedExpert(1, seed=0)
    expert.reset(env)

    def policy(e):
        a = expert.act(e).copy()
        if change == "never_close":
            a[6] = -1.0
        if change == "stay_high" and e.data.qpos[2] + a[2] * T.ACTION_SCALE_M < 0.115:
            a[2] = 0.0
        if change == "on_top":  # the eef target no lower than 10.6 cm
            a[2] = max(a[2], (0.106 - e.data.qpos[2]) / T.ACTION_SCALE_M)
        if change == "let_go" and e.grasp_stage == 3:
            pinched[0] += 1
            if pinched[0] > 3:
                a[:] = 0.0
                a[6] = -1.0
        both[0] += len(e._finger_contacts().get("red_cube", ())) == 2
        return a
    both, pinched = [0], [0]
    run(env, policy, steps=120)
    assert env.approach()["grasp"] == stage
    assert (env.approach()["low_cm"] > 10.5) == (change in ("stay_high", "on_top"))
    assert (both[0] > 0) == (change in ("on_top", "let_go", None))  # on its top, both fingers did touch it
    assert env.approach()["let_go"] == (change == "let_go")
    pinch = env.approach()["pinch_cm"]  # offset from the cube's center at the first pinch: the expert's is centred
    assert (pinch is None) == (change in ("never_close", "stay_high", "on_top")) and (pinch is None or pinch < 1.0)


def test_tracking_only_reads_the_simulator():
    """The expert on TabletopEnv and on TrackedTabletopEnv, once on the named cube and once on a distractor: the same
    state, info and failure reason at every step."""
    for subtasks in (None, [("in", "red_cylinder", "basket")]):
        envs = T.make_env("tabletop_object", 0, render=False), tracked("tabletop_object", 0)
        experts = E.ScriptedExpert(1, seed=0), E.ScriptedExpert(1, seed=0)
        for env, ex in zip(envs, experts):
            env.reset(options={"init_state": 2})
            ex.reset(env, subtasks=subtasks)
        for _ in range(envs[0].max_episode_steps):
            (o1, r1, d1, t1, i1), (o2, r2, d2, t2, i2) = (env.step(ex.act(env)) for env, ex in zip(envs, experts))
            assert np.array_equal(envs[0].data.qpos, envs[1].data.qpos) and np.array_equal(o1["state"], o2["state"])
            assert (r1, d1, t1, i1["subtask"], i1["grasped"]) == (r2, d2, t2, i2["subtask"], i2["grasped"])
            np.testing.assert_array_equal(i1["target_center"], i2["target_center"])
            if d1:
                break
        assert envs[0].failure_reason() == envs[1].failure_reason() == ("none" if subtasks is None else "wrong_object")


def flags_run(main, tmp_path, name, flags):
    return main([*flags, "--workers", "1", "--quiet", "--json", str(tmp_path / name)])


def episodes(out):
    return [ep for s in out["suites"].values() for t in s["tasks"] for ep in t["results"]]


@pytest.mark.parametrize("policy", ["model", "expert"])
def test_same_episodes_as_sim_eval_with_the_approach_added(tmp_path, tiny_ckpt, policy):
    """Through both entry points: the same records, summaries and flags; sim_eval.py's records hold the paper's
    fields only, approach_eval's those and the approach."""
    flags = (["--ckpt", tiny_ckpt, "--suite", "tabletop_object", "--tasks", "0,7", "--episodes_per_task", "2",
              "--max_steps", "25", "--threads", "1", "--seed", "3"] if policy == "model" else
             ["--policy", "expert", "--suite", "tabletop_all", "--tasks", "4", "--episodes_per_task", "1"])
    paper = flags_run(sim_eval.main, tmp_path, "paper.json", flags)
    out = flags_run(approach_eval.main, tmp_path, "approach.json", flags)
    results_format.validate_results(out)
    assert list(out["suites"]) == list(paper["suites"])
    for name, s in out["suites"].items():
        p = paper["suites"][name]
        assert "approach" not in p and s["approach"] == results_format.approach_summary(
            [ep for t in s["tasks"] for ep in t["results"]]) and s["approach"]["grasp"] is not None
        assert {k: v for k, v in s.items() if k not in ("tasks", "approach")} == {k: v for k, v in p.items()
                                                                                    if k != "tasks"}
    for ep, pe in zip(episodes(out), episodes(paper), strict=True):
        assert set(pe) == set(results_format.EPISODE_SCHEMA)  # the paper's fields only
        assert {k: ep[k] for k in pe} == pe and set(ep) == set(pe) | set(approach_eval.FIELDS)
    if policy == "expert":
        assert all(ep["success"] and ep["reached"] == "target" for ep in episodes(out))
    assert out["config"]["command"].startswith("python -m analysis.approach_eval --")
    assert {**out["config"]["eval"], "json": ""} == {**paper["config"]["eval"], "json": ""}


def test_demo_layouts_replay_the_recorded_layouts_with_the_approach(tmp_path):
    ds = str(record.record(str(tmp_path / "demos"), suite="tabletop_goal", episodes_per_task=2, workers=0, image_size=16))
    out = flags_run(approach_eval.main, tmp_path, "r.json", ["--policy", "expert", "--suite", "tabletop_goal",
                                                             "--tasks", "3", "--episodes_per_task", "2",
                                                             "--demo_layouts", str(ds)])
    s = out["suites"]["tabletop_goal"]
    pinch = s["approach"].pop("median_pinch_cm")  # both lifted: none let go, and the expert pinches centred
    assert pinch["let_go"] is None and 0.0 <= pinch["kept"] < 1.0
    assert s["success"] == 1.0 and s["approach"] == {"target": 2, "other": 0, "none": 0, "median_target_cm": 0.0,
                                           "grasp": {"far": 0, "over": 0, "closed": 0, "pinched": 0, "lifted": 2},
                                           "pinched_let_go": 0}
    assert [ep["let_go"] for ep in episodes(out)] == [False, False]
    assert [ep["init_state"] for ep in episodes(out)] == [-1, -1]
