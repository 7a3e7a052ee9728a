"""The embedded suite's scripted demonstrator: three operator styles following waypoint tables (tabletop.py's
module docstring, "Expert", has the design; the project's design notes, "The embedded tabletop suite").

It reads privileged simulator state (object poses), so it is the demonstrator and the upper anchor, never a
policy under test. record.py records it into the LeRobot dataset; sim_eval.py runs it as `--policy expert`.

Run (also the env's task list and speed bench):
    python -m sim.expert --list
    python -m sim.expert --expert --suite all --episodes 5 --seed 0
    python -m sim.expert --bench
"""
import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from sim.tabletop import (ACTION_SCALE_M, ACTION_SCALE_YAW, EXPERT_STYLES, GRASP_Z, HALF, LAYOUTS, PLATE_H,
                          STEP_LIMITS, SUITES, make_env)
from xsvla import runtime

# ----------------------------------------------------------------------------- operator styles and waypoints
@dataclass(frozen=True)
class Style:
    side: float  # x offset (m) of the approach hover point from the object: the side the gripper comes from
    yaw: float  # gripper yaw during the task (rad); fingers close along x at 0, along y at pi/2
    hover: float  # approach height (m, eef z) above which the gripper lines up before descending
    carry: float  # transport height (m, eef z)
    speed: float  # m per control step along a segment
    close: int  # steps waited with the gripper closing before lifting
    open: int  # steps waited with the gripper opening after placing
    pause: int  # steps the operator hesitates above the object before going in


STYLES = (Style(side=-0.08, yaw=np.pi / 2, hover=0.14, carry=0.17, speed=0.0145, close=5, open=4, pause=0),
          Style(side=0.08, yaw=np.pi / 2, hover=0.19, carry=0.2, speed=0.0105, close=9, open=6, pause=3),
          Style(side=0.0, yaw=0.0, hover=0.25, carry=0.24, speed=0.0085, close=13, open=8, pause=10))

# Waypoint tables (ACT scripted_policy style). "to": the reference point, resolved when the row starts:
# target / dest (the sub-task's object / destination), behind / pushed (push start / end), here (stay).
# "z": named height; "side": add the style's side offset; "wait": hold for the style's dwell.
PICK = [{"to": "target", "side": True, "z": "hover", "grip": -1},  # line up on the style's side, above
        {"to": "here", "wait": "pause", "grip": -1},  # hesitate (style-dependent)
        {"to": "target", "z": "pregrasp", "grip": -1},  # slide in over the object, fingertips above its top
        {"to": "target", "z": "grasp", "grip": -1},  # descend around the object
        {"to": "here", "wait": "close", "grip": 1},  # close the fingers
        {"to": "here", "z": "carry", "grip": 1}]  # lift
PLACE = [{"to": "dest", "z": "carry", "grip": 1},  # transport
         {"to": "dest", "z": "place", "grip": 1},  # lower onto the destination
         {"to": "here", "wait": "open", "grip": -1},  # release
         {"to": "here", "z": "retreat", "grip": -1}]  # back off upwards
PUSH = [{"to": "behind", "side": True, "z": "hover", "grip": 1},
        {"to": "behind", "z": "push", "grip": 1},
        {"to": "pushed", "z": "push", "grip": 1},
        {"to": "here", "z": "retreat", "grip": 1}]
HOLD = [{"to": "here", "wait": "hold", "grip": 1}]
TABLES = {"on": PICK + PLACE, "in": PICK + PLACE, "stack": PICK + PLACE, "push": PUSH, "lift": PICK + HOLD}


class ScriptedExpert:
    """Privileged expert: follows the style's waypoint tables with linear interpolation, 20 Hz."""

    def __init__(self, style, seed=None, grasp_offset=0.0):
        """grasp_offset: metres along the finger pads' face by which the descent onto an object to pick misses its
        center (0: centred, the recorded demonstrations; record.py --grasp_jitter, grasp_probe.py --handover)."""
        if not 0 <= style < len(STYLES):
            raise ValueError(f"style must be in [0, {len(STYLES)}) ({EXPERT_STYLES}), got {style}")
        rng = np.random.default_rng(seed)
        base = STYLES[style]
        jitter = lambda v, s: v + rng.uniform(-s, s) if seed is not None else v
        self.style = dataclasses.replace(base, side=jitter(base.side, 0.01), hover=jitter(base.hover, 0.01),
                                         speed=jitter(base.speed, base.speed * 0.08))
        self.grasp_offset = float(grasp_offset)

    def reset(self, env, subtasks=None):
        """subtasks: override the task's sub-tasks (a counterfactual operator, e.g. one that picks a distractor)."""
        self.subtasks = env.task.subtasks if subtasks is None else tuple(subtasks)
        self.rows = [(i, row) for i, sub in enumerate(self.subtasks) for row in TABLES[sub[0]]]
        self.row, self.k, self.path, self.planned = -1, 0, None, None

    def _height(self, name, env, sub):
        st = self.style
        if name == "place":
            kind, _, dest = sub
            surface = {"on": PLATE_H, "in": 0.01}.get(kind)
            surface = env.data.xpos[env.body[dest]][2] + HALF if surface is None else surface
            return surface + GRASP_Z + 0.012
        return {"hover": st.hover, "pregrasp": 2 * HALF + 0.035, "grasp": GRASP_Z, "carry": st.carry,
                "push": GRASP_Z - 0.005,
                "retreat": max(st.hover, 0.15)}[name]

    def _start_row(self, env):
        sub_i, row = self.rows[self.row]
        sub = self.subtasks[sub_i]
        eef = env.data.qpos[:3].copy() if self.planned is None else self.planned  # own plan, not the shared eef
        obj = env.data.xpos[env.body[sub[1]]]
        ref = {"target": obj[:2], "here": eef[:2],
               "dest": env.data.xpos[env.body[sub[2]]][:2] if sub[2] in env.body else obj[:2],
               "behind": obj[:2] + [0, HALF + 0.035], "pushed": env.init_pos[sub[1]][:2] - [0, 0.08]}[row["to"]]
        goal = np.array([*ref, self._height(row["z"], env, sub) if "z" in row else eef[2]])
        goal[0] += self.style.side if row.get("side") else 0.0
        if row["to"] == "target" and row.get("z") in ("pregrasp", "grasp"):  # the fingers close along (cos, sin) yaw
            goal[:2] += self.grasp_offset * np.array([-np.sin(self.style.yaw), np.cos(self.style.yaw)])
        if "wait" in row:
            st = self.style
            n = max(1, {"close": st.close, "open": st.open, "pause": st.pause, "hold": 10}[row["wait"]])
        else:
            n = max(3, int(np.ceil(np.linalg.norm(goal - eef) / self.style.speed)),
                    int(np.ceil(abs(self.style.yaw - env.data.qpos[3]) / (0.6 * ACTION_SCALE_YAW))))
        self.path, self.planned, self.k = (eef, goal, n), goal, 0

    def act(self, env):
        if (self.row < 0 or self.k >= self.path[2]) and self.row + 1 < len(self.rows):
            self.row += 1  # time-indexed: rows chain planned waypoints, so each operator keeps its own clock
            self._start_row(env)
        start, goal, n = self.path
        self.k += 1
        wp = start + (goal - start) * min(self.k / n, 1.0)
        a = np.zeros(7, dtype=np.float32)
        a[:3] = np.clip((wp - env.data.qpos[:3]) / ACTION_SCALE_M, -1, 1)
        a[5] = np.clip((self.style.yaw - env.data.qpos[3]) / ACTION_SCALE_YAW, -1, 1)
        a[6] = self.rows[self.row][1]["grip"]
        return a


# ----------------------------------------------------------------------------- expert check
def rollout(env, experts, seed=None, init_state=None):
    """One episode driven by the experts' per-step mean action (one expert: that expert; all three styles: the
    mean-seeking strawman, each expert keeping its own clock). Returns (success, steps, failure_reason)."""
    env.reset(seed=seed, options=None if init_state is None else {"init_state": init_state})
    for e in experts:
        e.reset(env)
    for t in range(env.max_episode_steps):
        _, _, terminated, truncated, info = env.step(np.mean([e.act(env) for e in experts], axis=0))
        if terminated or truncated:
            break
    return bool(info["success"]), t + 1, env.failure_reason()


def check_expert(suite, episodes, seed, progress=None, layouts="libero"):
    """Every style and the style-averaged policy on `episodes` demo seeds of each task of `suite`."""
    by_style, averaged, steps = {s: [] for s in EXPERT_STYLES}, [], []
    for task_id in range(len(SUITES[suite])):
        env = make_env(suite, task_id, render=False, layouts=layouts)
        for ep in range(seed, seed + episodes):
            for s, name in enumerate(EXPERT_STYLES):
                ok, n, _ = rollout(env, [ScriptedExpert(s, seed=ep)], seed=ep)
                by_style[name].append(ok)
                steps.append(n)
            experts = [ScriptedExpert(s, seed=ep) for s in range(len(EXPERT_STYLES))]
            averaged.append(rollout(env, experts, seed=ep)[0])
            if progress is not None:
                progress.update(1)
                progress.set_postfix(suite=suite, success=np.mean([v for l in by_style.values() for v in l]),
                                     averaged=np.mean(averaged))
    return {"success": float(np.mean([v for l in by_style.values() for v in l])),
            "by_style": {k: float(np.mean(v)) for k, v in by_style.items()},
            "averaged_styles": float(np.mean(averaged)), "steps_per_episode": float(np.mean(steps))}


# ----------------------------------------------------------------------------- bench, CLI
def bench(steps=400, image_size=128):
    """Control steps per second in one process (wall clock and CPU time), without and with both cameras."""
    out = {}
    for render in (False, True):
        env = make_env("tabletop_long", 0, image_size=image_size, render=render)
        expert = ScriptedExpert(0, seed=0)
        env.reset(seed=0)
        expert.reset(env)
        env.step(expert.act(env))  # warm-up (renderer context creation)
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(steps):
            env.step(expert.act(env))
        key = "render" if render else "no_render"
        out[f"steps_per_s_{key}"] = steps / (time.perf_counter() - wall)
        out[f"steps_per_cpu_s_{key}"] = steps / (time.process_time() - cpu)
        env.close()
    return out


@dataclass
class CLIConfig:
    list: bool = False  # print suites, tasks and instructions
    expert: bool = False  # run the scripted expert check and print one JSON line
    bench: bool = False  # print env steps/s (no rendering, and two 128 px cameras) as JSON
    suite: str = "all"  # a suite name or "all"
    episodes: int = 2  # episodes per task and style for --expert
    seed: int = 0  # first demonstration seed for --expert
    image_size: int = 128  # camera resolution for --bench
    layouts: str = "libero"  # the layout protocol for --expert: libero (one scene per task, perturbed) | random

    def __post_init__(self):
        if self.layouts not in LAYOUTS:
            raise SystemExit(f"--layouts must be one of {', '.join(LAYOUTS)}, got {self.layouts!r}")
        if self.suite != "all" and self.suite not in SUITES:
            raise SystemExit(f"--suite must be 'all' or one of {list(SUITES)}, got {self.suite!r}")
        if self.episodes < 1:
            raise SystemExit(f"--episodes must be >= 1, got {self.episodes}")


def parse_args(argv=None):
    return runtime.parse(CLIConfig, argv, doc=__doc__)[0]


def main(argv=None):
    cfg = parse_args(argv)
    suites = list(SUITES) if cfg.suite == "all" else [cfg.suite]
    if cfg.list:
        for s in suites:
            print(f"{s} (step limit {STEP_LIMITS[s]})")
            for i, t in enumerate(SUITES[s]):
                print(f"  {i}: {t.instruction}")
    if cfg.bench:
        print(json.dumps(bench(image_size=cfg.image_size)))
    if cfg.expert:
        with tqdm(total=sum(len(SUITES[s]) for s in suites) * cfg.episodes, desc="expert") as bar:
            result = {s: check_expert(s, cfg.episodes, cfg.seed, bar, layouts=cfg.layouts) for s in suites}
        print(json.dumps({"layouts": cfg.layouts, **result}))
    if not (cfg.list or cfg.bench or cfg.expert):
        raise SystemExit("nothing to do: pass --list, --expert or --bench")


if __name__ == "__main__":
    main()
