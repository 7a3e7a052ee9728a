"""The embedded demonstrations: the tabletop suite's scripted operators recorded into a LeRobot v3.0 dataset.

Every task of the chosen suites is attempted `episodes_per_task` times by expert.ScriptedExpert, the three
operator styles rotating across repetitions and tasks; failed demonstrations are discarded (counted in
meta/info.json's "tabletop" block with the recording config). Each frame keeps both cameras (PNG), the state,
the action, and the simulator's annotation of the current sub-task's target (annotation.target_center /
target_visible), which CSD's oracle teacher reads. Each episode's row in meta/episodes names its suite, task_id,
seed and operator: lerobot's task table keys by instruction, which three pairs of tasks share. Episodes are written
repetition-major, so data.split_episodes' held-out tail covers every task. Workers are spawned processes, each with
its own environments (EGL contexts do not survive a fork). `--styles` records a subset of the operators on the same
layouts (the seeds do not depend on it): `--styles right_mid` is the single-operator control for the multi-operator
default. `--layouts` picks the layout protocol (tabletop.py's module docstring, "Layouts"): libero, the default, or
random; meta/info.json records it.

`--action_noise s` records DART-style demonstrations (Laskey et al. 2017, "DART: Noise Injection for Robust
Imitation Learning"): the simulator executes the operator's action plus temporally correlated Gaussian noise
(OU, std s in action units, step correlation NOISE_CORR, on dx, dy, dz and dyaw; never the gripper), while the
dataset records the operator's own action at the state it reached, i.e. how it recovers. The paper trains on
LIBERO's human demonstrations, which carry their own drift and corrections; the scripted operators are exact, so
without noise a policy never sees a state off their paths. Default 0: no noise. With action chunks it hurt: the
labels after a frame correct noise not yet drawn at it (docs/EXPERIMENTS.md, "Demonstrations whose grasps land off
centre").
`--grasp_jitter d` keeps the recording exact but makes the operators' grasps imprecise instead: each episode's
descents onto an object end an offset drawn uniformly from [-d, d] m along the finger pads' face (expert.py's
grasp_offset; stored per episode as `grasp_offset`), so off-centre pinches that are held appear in the data.
Default 0: centred, the recording behind the README's default figures.

    python -m sim.record --suite all --episodes_per_task 10 --out demos/tabletop --workers 2
    python -m sim.record --suite tabletop_spatial --episodes_per_task 10 --styles right_mid --out demos/spatial100_1op
    python -m sim.record --suite tabletop_goal --tasks 0 --episodes_per_task 20 --out demos/goal0
    python -m sim.record --suite tabletop_spatial --episodes_per_task 10 --grasp_jitter 0.04 --out demos/spatial100_aim4
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim import expert, tabletop
from sim.tabletop import EXPERT_STYLES
from xsvla import runtime
from xsvla.lerobot import (ACTION_KEY, FPS, INDEX_KEYS, LIBERO_IMAGE_KEYS, STATE_KEY, TARGET_CENTER_KEY,
                           TARGET_VISIBLE_KEY, DatasetWriter, encode_png, image_stats, stats_frame_indices)

DEFAULT_DATASET = "demos/tabletop"  # relative to the current dir; the embedded dataset (gitignored)
DEFAULT_EPISODES_PER_TASK = 10
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "axis_angle_x", "axis_angle_y", "axis_angle_z", "finger_l", "finger_r"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


def tabletop_features(image_size: int) -> dict:
    """info.json features of a recorded tabletop dataset (index columns included)."""
    img = {"dtype": "image", "shape": [image_size, image_size, 3], "names": ["height", "width", "channels"]}
    feats = {
        LIBERO_IMAGE_KEYS[0]: dict(img), LIBERO_IMAGE_KEYS[1]: dict(img),
        STATE_KEY: {"dtype": "float32", "shape": [8], "names": STATE_NAMES},
        ACTION_KEY: {"dtype": "float32", "shape": [7], "names": ACTION_NAMES},
        TARGET_CENTER_KEY: {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        TARGET_VISIBLE_KEY: {"dtype": "bool", "shape": [1], "names": None},
    }
    for k in INDEX_KEYS:
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    return feats


def recorded_layouts(info: dict) -> str | None:
    """The layout protocol (tabletop.LAYOUTS) a dataset's meta/info.json records: its "layouts" key; "random" for a
    tabletop recording made before the protocols had names (they all used it); None for any other dataset."""
    return info.get("layouts", "random" if "tabletop" in info else None)


def ensure_embedded_dataset(path: str | Path = DEFAULT_DATASET) -> Path:
    """The embedded tabletop dataset at path, recorded with the defaults if it is missing."""
    path = Path(path)
    if (path / "meta/info.json").exists():
        layouts = recorded_layouts(json.loads((path / "meta/info.json").read_text()))
        if layouts != "libero":
            raise SystemExit(f"embedded dataset {path} was recorded on layouts={layouts!r}, the defaults use 'libero': "
                             f"delete it to re-record, or pass it with --dataset to train on it anyway")
        return path
    print(f"embedded dataset {path} is missing: recording it with the defaults (a few minutes)")
    return record(str(path))


@dataclass
class RecordConfig:
    out: str = DEFAULT_DATASET  # output dataset folder (must not exist)
    suite: str = "all"  # a tabletop suite name or "all"
    tasks: str = ""  # comma-separated task ids to record (default: every task of the suite(s))
    episodes_per_task: int = DEFAULT_EPISODES_PER_TASK  # demonstrations attempted per task
    seed: int = 0  # base demonstration seed (tabletop keeps these layouts off the 50 eval init states)
    workers: int = 2  # worker processes, each with its own environments (0: in this process)
    image_size: int = 128  # camera resolution (square)
    styles: str = "all"  # operator styles, rotating: "all" or comma-separated names / ids of tabletop.EXPERT_STYLES
    action_noise: float = 0.0  # DART noise std (action units) on the executed motion; 0: none (module docstring)
    grasp_jitter: float = 0.0  # grasp offsets drawn from [-d, d] m along the pads' face; 0: centred (module docstring)
    layouts: str = "libero"  # layout protocol: libero (one scene per task, perturbed) | random (anywhere on the table)

    def __post_init__(self):
        self.style_ids()  # fail on a bad name before anything is recorded
        if self.layouts not in tabletop.LAYOUTS:
            raise ValueError(f"layouts must be one of {', '.join(tabletop.LAYOUTS)}, got {self.layouts!r}")
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.image_size < 16:
            raise ValueError(f"image_size must be >= 16, got {self.image_size}")
        if not 0 <= self.action_noise <= 1:
            raise ValueError(f"action_noise must be in [0, 1] (action units), got {self.action_noise}")
        if not 0 <= self.grasp_jitter <= 0.045:
            raise ValueError(f"grasp_jitter must be in [0, 0.045] m (an object's half width), got {self.grasp_jitter}")

    def style_ids(self) -> tuple[int, ...]:
        """--styles as operator ids; "all" = every style (the default multi-operator recording)."""
        if self.styles == "all":
            return tuple(range(len(EXPERT_STYLES)))
        ids = []
        for s in (x.strip() for x in self.styles.split(",")):
            if s.isdigit() and int(s) < len(EXPERT_STYLES):
                ids.append(int(s))
            elif s in EXPERT_STYLES:
                ids.append(EXPERT_STYLES.index(s))
            else:
                names = ", ".join(EXPERT_STYLES)
                raise ValueError(f"--styles {self.styles!r}: {s!r} is not a style id or one of {names}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"--styles {self.styles!r}: a style is listed twice")
        return tuple(ids)


NOISE_CORR = 0.8  # DART noise: per-step correlation of the OU process (about 5 steps, 0.25 s at 20 Hz)
NOISE_DIMS = [0, 1, 2, 5]  # dx, dy, dz, dyaw; the gripper command is executed as the operator gives it


class ActionNoise:
    """Stationary Ornstein-Uhlenbeck noise for the executed action: n <- c n + std sqrt(1 - c^2) xi, so every step's
    noise has std `std` and correlation NOISE_CORR with the last. Seeded per episode, so a recording repeats."""

    def __init__(self, std: float, seed: int):
        self.std, self.rng, self.n = std, np.random.default_rng([seed, 1]), np.zeros(len(NOISE_DIMS))

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self.std == 0:
            return action
        xi = self.rng.standard_normal(len(NOISE_DIMS))
        self.n = NOISE_CORR * self.n + self.std * np.sqrt(1 - NOISE_CORR ** 2) * xi
        executed = action.copy()
        executed[NOISE_DIMS] = np.clip(action[NOISE_DIMS] + self.n, -1, 1)
        return executed


_ENVS: dict = {}  # per worker process: (suite, task_id, image_size, layouts) -> env


def close_envs(envs) -> None:
    """Free environments' renderers now (an EGL context freed at interpreter exit prints errors)."""
    for env in list(envs):
        env.close()
        renderer = getattr(env, "renderer", None)
        if renderer is not None:
            renderer.close()
            env.renderer = None


def _record_one(job: dict) -> dict:
    """Run one scripted demonstration; frames hold PNG bytes (encoded here, in the worker), and the cameras' stats
    come from the raw frames lerobot samples (so the writer decodes none)."""
    key = (job["suite"], job["task_id"], job["image_size"], job["layouts"])
    if key not in _ENVS:
        _ENVS[key] = tabletop.make_env(job["suite"], job["task_id"], image_size=job["image_size"],
                                       layouts=job["layouts"])
    env = _ENVS[key]
    offset = float(np.random.default_rng([job["seed"], 2]).uniform(-1, 1)) * job["grasp_jitter"]
    operator = expert.ScriptedExpert(job["style"], seed=job["seed"], grasp_offset=offset)
    noise = ActionNoise(job["action_noise"], seed=job["seed"])  # its own stream: the layout and style jitter stay
    obs, info = env.reset(seed=job["seed"])
    operator.reset(env)
    cols = {k: [] for k in (*LIBERO_IMAGE_KEYS, STATE_KEY, ACTION_KEY, TARGET_CENTER_KEY, TARGET_VISIBLE_KEY)}
    success, shown = False, []
    for _ in range(env.max_episode_steps):
        action = np.asarray(operator.act(env), np.float32)
        shown.append((obs["agentview_image"], obs["wrist_image"]))
        cols[LIBERO_IMAGE_KEYS[0]].append(encode_png(obs["agentview_image"]))
        cols[LIBERO_IMAGE_KEYS[1]].append(encode_png(obs["wrist_image"]))
        cols[STATE_KEY].append(np.asarray(obs["state"], np.float32))
        cols[ACTION_KEY].append(action)
        cols[TARGET_CENTER_KEY].append(np.asarray(info["target_center"], np.float32))
        cols[TARGET_VISIBLE_KEY].append(bool(info["target_visible"]))
        obs, _, terminated, truncated, info = env.step(noise(action))  # recorded: the operator's own action
        if info["success"]:
            success = True
            break
        if terminated or truncated:
            break
    frames = {k: (v if k in LIBERO_IMAGE_KEYS else np.stack(v)) for k, v in cols.items()}
    pick = stats_frame_indices(len(shown))
    stats = {k: image_stats(np.stack([shown[i][c] for i in pick])) for c, k in enumerate(LIBERO_IMAGE_KEYS)}
    return {**job, "success": success, "task": env.instruction, "frames": frames, "camera_stats": stats,
            "grasp_offset": offset}


def record_jobs(cfg: RecordConfig) -> list[dict]:
    """Episodes in recording order: repetition-major, so every task recurs every 40 episodes
    and the held-out tail of split_episodes covers every task; styles rotate across both."""
    suites = list(tabletop.SUITES) if cfg.suite == "all" else [cfg.suite]
    bad = [s for s in suites if s not in tabletop.SUITES]
    if bad:
        raise SystemExit(f"--suite {bad[0]}: unknown (expected 'all' or one of {', '.join(tabletop.SUITES)})")
    ids = [t.strip() for t in cfg.tasks.split(",")] if cfg.tasks else None
    n = min(len(tabletop.SUITES[s]) for s in suites)
    if ids is not None and not all(t.isdigit() and int(t) < n for t in ids):
        raise SystemExit(f"--tasks {cfg.tasks}: task ids must be in [0, {n})")
    chosen = None if ids is None else {int(t) for t in ids}
    tasks = [(s, t) for s in suites for t in range(len(tabletop.SUITES[s])) if chosen is None or t in chosen]
    styles, jobs = cfg.style_ids(), []
    for rep in range(cfg.episodes_per_task):
        for pos, (s, t) in enumerate(tasks):
            jobs.append({"suite": s, "task_id": t, "style": styles[(rep + pos) % len(styles)],
                         "seed": cfg.seed * 1_000_000 + len(jobs), "image_size": cfg.image_size,
                         "action_noise": cfg.action_noise, "grasp_jitter": cfg.grasp_jitter, "layouts": cfg.layouts})
    return jobs


def record(out: str = DEFAULT_DATASET, suite: str = "all", tasks: str = "",
           episodes_per_task: int = DEFAULT_EPISODES_PER_TASK, seed: int = 0, workers: int = 2, image_size: int = 128,
           styles: str = "all",
           action_noise: float = 0.0, grasp_jitter: float = 0.0, layouts: str = "libero") -> Path:
    """Record scripted multi-style demonstrations into a LeRobot v3.0 dataset; keep successes only."""
    cfg = RecordConfig(out, suite, tasks, episodes_per_task, seed, workers, image_size, styles, action_noise,
                       grasp_jitter, layouts)
    out_path = Path(cfg.out)
    if (out_path / "meta/info.json").exists():
        raise SystemExit(f"--out {out_path}: a dataset is already there (delete it or choose another folder)")
    jobs = record_jobs(cfg)
    tmp = out_path.with_name(out_path.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    writer = DatasetWriter(tmp, tabletop_features(cfg.image_size), fps=FPS)
    discarded, t0 = 0, time.time()
    pool = mp.get_context("spawn").Pool(cfg.workers) if cfg.workers > 0 else None
    try:
        results = pool.imap(_record_one, jobs) if pool else map(_record_one, jobs)
        bar = tqdm(results, total=len(jobs), desc="record", unit="ep")
        for r in bar:
            if not r["success"]:
                discarded += 1
            else:
                extra = {"grasp_offset": r["grasp_offset"]} if cfg.grasp_jitter else {}
                writer.add_episode(r["frames"], r["task"], r["camera_stats"], suite=r["suite"], task_id=r["task_id"],
                                   seed=r["seed"], operator_id=r["style"],
                                   operator_style=tabletop.EXPERT_STYLES[r["style"]], **extra)
            bar.set_postfix(kept=len(writer.episodes), discarded=discarded, frames=writer.num_frames)
    finally:
        if pool:
            pool.terminate()
        else:
            close_envs(_ENVS.values())
            _ENVS.clear()
    if not writer.episodes:
        raise SystemExit(f"record: all {len(jobs)} demonstrations failed; nothing written")
    writer.close()
    info_path = tmp / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["layouts"] = cfg.layouts  # recorded_layouts reads it
    info["tabletop"] = {**dataclasses.asdict(cfg), "attempted": len(jobs), "discarded": discarded}
    info_path.write_text(json.dumps(info, indent=4))
    if out_path.exists():
        shutil.rmtree(out_path)
    tmp.rename(out_path)
    size = sum(f.stat().st_size for f in out_path.rglob("*") if f.is_file()) / 2**20
    print(f"recorded {len(writer.episodes)} episodes, {writer.num_frames} frames -> {out_path} "
          f"({size:.1f} MiB, {time.time() - t0:.0f} s); discarded {discarded} failed demonstrations")
    return out_path


def main(argv=None):
    cfg, _ = runtime.parse(RecordConfig, argv, doc=__doc__)
    try:
        record(**dataclasses.asdict(cfg))
    except ValueError as e:
        raise SystemExit(f"record.py: {e}") from None


if __name__ == "__main__":
    main()
