"""tabletop.py: suites build and render, init states reproduce, success/failure checks, expert multimodality,
target_center annotation. Run: python -m pytest tests/test_tabletop.py -x -q"""
import numpy as np
import pytest

from sim import expert as E
from sim import tabletop as T


def run(env, policy, steps=None):
    info = {}
    for _ in range(steps or env.max_episode_steps):
        _, _, term, trunc, info = env.step(policy(env))
        if term or trunc:
            break
    return info


def test_suite_contract():
    assert list(T.SUITES) == ["tabletop_spatial", "tabletop_object", "tabletop_goal", "tabletop_long"]
    assert set(T.STEP_LIMITS) == set(T.SUITES) and T.STEP_LIMITS["tabletop_long"] > T.STEP_LIMITS["tabletop_goal"]
    assert len(T.EXPERT_STYLES) == 3 and T.NUM_INIT_STATES == 50
    for suite, tasks in T.SUITES.items():
        assert len(tasks) == 10 and len({t.instruction for t in tasks}) == 10, suite
        assert all(len(t.objects) >= 3 for t in tasks), "every scene has distractors"
    for t in T.SUITES["tabletop_spatial"]:  # identical-looking objects: only the layout names the target
        assert len({(shape, col) for _, shape, col in t.objects}) == 1
    assert all(len(t.subtasks) == 2 for t in T.SUITES["tabletop_long"])


@pytest.mark.parametrize("suite", list(T.SUITES))
def test_renders_nonblank_and_reproducible(suite):
    env_a, env_b = T.make_env(suite, 3, image_size=96), T.make_env(suite, 3, image_size=96)
    obs_a, info_a = env_a.reset(options={"init_state": 7})
    obs_b, _ = env_b.reset(seed=123, options={"init_state": 7})  # the init state wins over the seed
    for key in ("agentview_image", "wrist_image"):
        assert obs_a[key].shape == (96, 96, 3) and obs_a[key].dtype == np.uint8
        assert obs_a[key].std() > 20, f"{key} looks blank"
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    assert obs_a["state"].shape == (8,) and obs_a["state"].dtype == np.float32
    np.testing.assert_array_equal(env_a.data.qpos, env_b.data.qpos)
    obs_c, _ = env_b.reset(options={"init_state": 8})
    assert not np.array_equal(obs_a["agentview_image"], obs_c["agentview_image"])
    env_b.reset(options={"init_state": 7})
    a = np.array([0.3, -0.2, -0.5, 0, 0, 0.4, 1.0])
    for _ in range(5):  # stepping stays deterministic
        oa, ob = env_a.step(a)[0], env_b.step(a)[0]
    np.testing.assert_array_equal(oa["agentview_image"], ob["agentview_image"])
    np.testing.assert_array_equal(oa["state"], ob["state"])
    assert set(info_a) >= {"success", "target_center", "target_visible", "subtask", "instruction", "grasped"}
    env_a.close()
    env_b.close()


@pytest.mark.parametrize("layouts", T.LAYOUTS)
def test_demo_seeds_disjoint_from_eval_states(layouts):
    env = T.make_env("tabletop_object", 0, render=False, layouts=layouts)
    evals = []
    for i in range(T.NUM_INIT_STATES):
        env.reset(options={"init_state": i})
        evals.append(env.data.qpos.copy())
    for seed in range(20):
        env.reset(seed=seed)
        q = env.data.qpos.copy()
        assert min(np.abs(q - e).max() for e in evals) > 1e-3
        env.reset(seed=seed)  # a demo seed reproduces its layout too
        np.testing.assert_array_equal(env.data.qpos, q)
    with pytest.raises(ValueError, match="init_state"):
        env.reset(options={"init_state": T.NUM_INIT_STATES})
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(6))


def _kind(task, name):
    return "receptacle" if name in task.receptacles else "obj"


def test_nominal_scenes_keep_their_rules():
    """Every task's nominal scene names exactly its objects and receptacles and keeps the task's rule (for Spatial:
    the relation picks exactly the target among three identical cubes); Goal shares one scene, every other suite
    has a scene per task (so the instruction still has to be read)."""
    for suite, tasks in T.SUITES.items():
        for t in tasks:
            names = {n for n, _, _ in t.objects} | set(t.receptacles)
            assert set(t.scene) == names, t.name
            assert T.scene_ok(t, {n: np.array(xy) for n, xy in t.scene.items()}), t.name
        scenes = {tuple(sorted(t.scene.items())) for t in tasks}
        assert len(scenes) == (1 if suite == "tabletop_goal" else 10), suite
    t = T.SUITES["tabletop_spatial"][0]  # the cube left of the plate: moving a distractor there breaks the rule
    moved = {**{n: np.array(xy) for n, xy in t.scene.items()}, "cube_b": np.array(t.scene["cube_a"]) + [0, 0.01]}
    assert not T.scene_ok(t, moved)


def test_libero_perturbations_stay_in_their_boxes_and_keep_the_rule():
    for tasks in T.SUITES.values():
        for t in tasks:
            for stream, seed in [(0, i) for i in range(0, 50, 7)] + [(1, s) for s in range(0, 700, 100)]:
                pos, yaw = T.sample_layout(t, T._episode_rng(t, stream, seed))
                assert T.scene_ok(t, pos), (t.name, stream, seed)
                for n, xy in t.scene.items():
                    assert np.abs(pos[n] - xy).max() <= T.PERTURB[_kind(t, n)] + 1e-12, (t.name, n)
                assert all(abs(yaw[n]) <= T.PERTURB["yaw"] + 1e-12 and (shape == "cube" or yaw[n] == 0)
                           for n, shape, _ in t.objects)
    env = T.make_env("tabletop_object", 3, render=False)  # the env places them so, cubes turned about z
    env.reset(options={"init_state": 5})
    pos, yaw = T.sample_layout(env.task, T._episode_rng(env.task, 0, 5))
    for n, shape, _ in env.task.objects:
        np.testing.assert_allclose(env.data.xpos[env.body[n]][:2], pos[n], atol=2e-3)
        w, z = env.data.xquat[env.body[n]][[0, 3]]
        assert abs(2 * np.arctan2(z, w) - yaw[n]) < 0.02
    assert len({round(v, 6) for v in yaw.values()}) > 1


# x, y of the first two objects, recorded on the suite's first version (before the protocols had names)
RANDOM_LAYOUTS = [("tabletop_spatial", 3, {"options": {"init_state": 7}}, [0.080951, 0.041544, -0.190497, 0.180553]),
                  ("tabletop_object", 0, {"seed": 5}, [0.173332, -0.173932, -0.154271, -0.139221]),
                  ("tabletop_long", 9, {"options": {"init_state": 49}}, [0.144205, -0.209764, 0.22697, -0.04735]),
                  ("tabletop_goal", 2, {"seed": 11}, [-0.163656, -0.107842, 0.003221, -0.073807])]


@pytest.mark.parametrize("suite, task_id, reset, xy", RANDOM_LAYOUTS)
def test_random_layouts_are_the_earlier_ones(suite, task_id, reset, xy):
    env = T.make_env(suite, task_id, render=False, layouts="random")
    env.reset(**reset)
    q = env.data.qpos
    np.testing.assert_allclose([q[6], q[7], q[13], q[14]], xy, atol=2e-6)
    np.testing.assert_allclose(q[9:13], [1, 0, 0, 0], atol=1e-5)  # unturned


def test_bad_layouts_is_one_clear_error():
    with pytest.raises(ValueError, match="layouts must be one of \\('libero', 'random'\\), got 'fixed'"):
        T.make_env("tabletop_goal", 0, render=False, layouts="fixed")
    with pytest.raises(ValueError, match="layouts must be one of"):
        T.sample_layout(T.SUITES["tabletop_goal"][0], np.random.default_rng(0), "fixed")
    with pytest.raises(SystemExit, match="--layouts must be one of libero, random"):
        E.main(["--expert", "--layouts", "fixed"])


@pytest.mark.parametrize("layouts", T.LAYOUTS)
@pytest.mark.parametrize("suite", list(T.SUITES))
def test_expert_succeeds_do_nothing_fails(suite, layouts):
    for task_id, style in ((1, 0), (6, 2)):
        env = T.make_env(suite, task_id, render=False, layouts=layouts)
        ok, steps, reason = E.rollout(env, [E.ScriptedExpert(style, seed=5)], init_state=4)
        assert ok and reason == "none" and steps < env.max_episode_steps, (suite, task_id, style, reason)
    env.reset(options={"init_state": 4})
    info = run(env, lambda e: np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert not info["success"] and env.failure_reason() == "nothing_grasped"


def test_failure_reasons_wrong_object_and_dropped():
    env = T.make_env("tabletop_object", 0, render=False)  # "put the red cube in the basket"
    env.reset(options={"init_state": 2})
    expert = E.ScriptedExpert(1, seed=0)
    expert.reset(env, subtasks=[("in", "red_cylinder", "basket")])  # an operator who picks the distractor
    info = run(env, expert.act)
    assert not info["success"] and env.failure_reason() == "wrong_object"
    env.reset(options={"init_state": 2})
    expert.reset(env)
    for _ in range(300):  # follow the expert until the target is lifted, then let go mid-air
        info = env.step(expert.act(env))[4]
        if info["grasped"] == "red_cube" and env.data.xpos[env.body["red_cube"]][2] > 0.12:
            break
    assert info["grasped"] == "red_cube"
    info = run(env, lambda e: np.array([0, 0, 0, 0, 0, 0, -1.0]), steps=30)
    assert not info["success"] and env.failure_reason() == "dropped"


@pytest.mark.parametrize("layouts", T.LAYOUTS)
def test_averaged_styles_fail(layouts):
    """Multimodality: the per-step mean of the three styles' actions loses >= 30 points against every style."""
    per_style, averaged = np.zeros(3), []
    cases = [("tabletop_object", 0), ("tabletop_goal", 2), ("tabletop_spatial", 5)]
    for suite, task_id in cases:
        env = T.make_env(suite, task_id, render=False, layouts=layouts)
        for seed in (0, 1):
            for s in range(3):
                per_style[s] += E.rollout(env, [E.ScriptedExpert(s, seed=seed)], seed=seed)[0]
            averaged.append(E.rollout(env, [E.ScriptedExpert(s, seed=seed) for s in range(3)], seed=seed)[0])
    per_style /= 2 * len(cases)
    print("by style", per_style, "averaged", np.mean(averaged))
    assert per_style.min() >= 0.8 and np.mean(averaged) <= per_style.min() - 0.3


def test_target_center_on_target_pixels():
    env = T.make_env("tabletop_object", 0, image_size=128)  # target: the red cube
    obs, info = env.reset(options={"init_state": 0})
    assert info["target_visible"] and np.all((info["target_center"] >= 0) & (info["target_center"] <= 1000))
    x, y = (info["target_center"] / 1000 * 128).astype(int)
    patch = obs["agentview_image"][y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
    assert np.all(patch[:, 0] > 120) and np.all(patch[:, 1] < 80) and np.all(patch[:, 2] < 80), patch


def test_long_task_target_switches():
    env = T.make_env("tabletop_long", 0, render=False)
    env.reset(options={"init_state": 1})
    expert = E.ScriptedExpert(0, seed=1)
    expert.reset(env)
    first, centers, info = env.task.subtasks[0][1], [], {}
    for _ in range(env.max_episode_steps):
        _, _, term, _, info = env.step(expert.act(env))
        centers.append((info["subtask"], info["target_center"].copy(), info["target_visible"]))
        if term:
            break
    assert info["success"]
    before = [c for s, c, v in centers if s == 0]
    after = [c for s, c, v in centers if s == 1]
    assert before and after and env.target_name() != first
    assert np.linalg.norm(after[0] - before[-1]) > 30  # the annotation jumps to the second object


def test_long_task_wrong_second_object():
    """Failure analysis restarts per sub-task: first step right, then the distractor -> wrong_object."""
    env = T.make_env("tabletop_long", 0, render=False)  # red cube -> basket, then blue cylinder -> plate
    env.reset(options={"init_state": 3})
    expert = E.ScriptedExpert(1, seed=3)
    expert.reset(env, subtasks=[env.task.subtasks[0], ("on", "red_cylinder", "plate")])
    info = run(env, expert.act)
    assert info["subtask"] == 1 and not info["success"] and env.failure_reason() == "wrong_object"
