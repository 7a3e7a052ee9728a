"""Closed-loop evaluation of an XS-VLA policy on the embedded tabletop suites or on real LIBERO.

Implements the paper's benchmark protocol (§Experiments "Evaluation", SmolVLA's protocol): 10 episodes per task
with a fixed seed (on LIBERO every one of a task's 50 init states, 500 episodes a suite, as openpi's and OpenVLA's
LIBERO evaluations run them), success rate per suite and their average, average environment steps per episode (the
ablation table's "Avg. Steps / Episode"). `--policy expert` (tabletop only) and `--policy random` run the scripted
expert and uniform random actions through the same loop, as upper and lower anchors.

Protocol (choices where the paper is silent, with their source):
- Episode e of task t uses fixed init state (seed + e) % 50 of that task (LIBERO ships 50 per task; the tabletop
  suite has tabletop.NUM_INIT_STATES = 50) and seed SeedSequence(seed, crc32(suite), t, e) for the flow noise,
  the random actions and the expert's style (seed % 3) and jitter.
- The policy is put in eval mode once. Each call to sample_actions yields a chunk (z = 0, Euler over tau, from
  the flow noise of the episode's generator; analysis/prior_eval.py runs this loop with z ~ N(0, I)); the
  first n_action_steps actions are unnormalised with the checkpoint's stats, clipped to [-1, 1] and executed from
  an action queue that is cleared at every episode start (SmolVLA's select_action queue). `--binary_gripper`
  executes the gripper command's sign instead, as OpenVLA's LIBERO evaluation does (off by default: SmolVLA's
  LeRobot evaluation executes the value; a tabletop command in between opens the fingers proportionally).
  Without --video_dir the tabletop cameras are rendered only when a new chunk is predicted (same pixels,
  n_action_steps x less render).
- Per-suite step limits: tabletop.STEP_LIMITS; LIBERO 220 / 280 / 300 / 520 (spatial / object / goal / 10, the
  limits of openpi's LIBERO evaluation). Steps counted are policy steps (LIBERO's settling steps excluded).
- LIBERO (libero_env.py): env.reset(), set_init_state(init_states[i]), 10 no-op steps (action [0,0,0,0,0,0,-1],
  LIBERO's and LeRobot's num_steps_wait) before the policy acts; success is env.check_success().
  Observation mapping to the LeRobot LIBERO dataset (HuggingFaceVLA/libero): images = the renderer's
  agentview_image / robot0_eye_in_hand_image rotated 180 degrees (img[::-1, ::-1], as LIBERO's and openpi's eval
  code do; robosuite reads OpenGL rows bottom-up, so the result is the camera view upright and mirrored left-right),
  state (8,) = robot0_eef_pos (3) + axis-angle of robot0_eef_quat (x, y, z, w) (3) + robot0_gripper_qpos (2),
  action (7,) = OSC delta pose (6) + gripper (-1 open, +1 close).
- Robustness: an exception inside the simulator (reset or step) or a non-finite state ends that episode as a
  failure with reason "sim_error" / "nonfinite_state" and the message in "error"; the run goes on and that env is
  rebuilt. An exception inside the policy is a bug and stops the run.
- Failure reasons: tabletop env.failure_reason() ("wrong_object", "nothing_grasped", "dropped", "other");
  LIBERO has no such analysis: "timeout".
- Per episode the results JSON records episode, init_state, seed, steps, success, reason and error. Studies
  extend the protocol through EvalConfig's methods, never its loop: load_policy() and checkpoint_record()
  (analysis/prior_eval.py, z ~ N(0, I) per chunk; analysis/peer_eval.py, a LeRobot policy served over a pipe);
  env_class(), episode_fields() and suite_fields() (analysis/approach_eval.py: which object the gripper reached
  first and how far its grasp got; results files written before that moved carry those fields from this script).
- --layouts libero|random (tabletop; sim/tabletop.py's docstring): the layout protocol, "libero" by default. The
  results JSON records it ("layouts") beside the checkpoint's demonstrations' protocol ("train_layouts", from
  lfm.py's train config), and a "layouts_note" (also printed) when the two differ.
- --demo_layouts DATASET (tabletop only): episode e of a task replays the layout of that task's e-th recorded
  demonstration in DATASET (its first episodes, inside lfm.py's training split) instead of init state e: does the
  policy solve the layouts it was trained on? (init_state is then -1 in the records.)
- Parallel: --workers W processes (spawn; by default one per CPU core, one on a GPU), each with its own simulators
  and policy and torch.set_num_threads(1);
  under torchrun the episode list is sharded over ranks (gloo) and gathered with all_gather_object. Every episode
  is a pure function of (suite, task, episode, seed), so results are identical for any W or world size.
  Ctrl-C or SIGTERM stops every worker and writes nothing (one line says how many episodes had finished).
- 95 % interval: Wilson score interval on the suite's successes (episodes pooled across tasks).

Results JSON: --json, default runs/sim_eval/<suite>_<policy>.json; its format, schema and checks live in
sim/results_format.py (RESULTS_SCHEMA, validate_results); results.py reads these files into the README's tables.
Videos (--video_dir): sim/video.py.

Run:
    python sim_eval.py --ckpt lfm.ckpt                                   # all four tabletop suites, 10 ep/task
    python sim_eval.py --policy expert --suite tabletop_all              # the scripted-expert anchor
    python sim_eval.py --ckpt lfm.ckpt --suite libero_spatial --video_dir videos   # real LIBERO (GPU machine)
    torchrun --nproc_per_node 4 sim_eval.py --ckpt lfm.ckpt --suite libero_all
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import multiprocessing.util
import os
import signal
import sys
import time
import zlib
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco
import numpy as np
import torch
from tqdm import tqdm

import data
import model
from sim import expert, record, tabletop
from sim.libero_env import LIBERO_INIT_STATES, LIBERO_STEP_LIMITS, LiberoEnv, import_libero, libero_task_names
from sim.results_format import EPISODE_OPTIONAL, EPISODE_SCHEMA, format_table, layouts_note, validate_results, wilson
from sim.video import EpisodeVideo, contact_sheet
from xsvla import lerobot, runtime

POLICIES = ("model", "expert", "random")


@dataclass
class EvalConfig:
    ckpt: str = "lfm.ckpt"  # policy checkpoint folder written by lfm.py (--policy model)
    suite: str = "tabletop_all"  # tabletop_{spatial,object,goal,long,all} or libero_{spatial,object,goal,10,all}
    policy: str = "model"  # model | expert (scripted, tabletop only) | random (uniform in [-1, 1])
    episodes_per_task: int = 0  # 0: the suite's protocol, 10 a tabletop task (paper), a LIBERO task's 50 init states
    tasks: str = ""  # comma-separated task ids to run (default: every task of the suite)
    seed: int = 0  # episode e uses init state (seed + e) % 50 and a noise seed derived from it
    workers: int = 0  # local worker processes, each with its own simulators and policy (0: one per core; GPU: 1)
    threads: int = 0  # torch threads per process (0: 1 when workers > 1 or under torchrun, else torch's default)
    n_action_steps: int = 0  # actions executed per predicted chunk (0: the checkpoint's)
    num_steps: int = 0  # Euler steps per chunk (0: the checkpoint's)
    binary_gripper: bool = False  # execute the gripper command's sign (+1 close, -1 open; OpenVLA's LIBERO eval)
    max_steps: int = 0  # cap on the per-episode steps below the suite limit (0: suite limit; for smoke runs)
    render_size: int = 0  # simulator camera resolution (0: suite default, tabletop 128, LIBERO 256)
    settle_steps: int = 10  # LIBERO no-op steps before the policy acts (LIBERO's evaluation convention)
    device: str = "auto"  # auto | cpu | cuda
    video_dir: str = ""  # one MP4 per episode and a contact sheet PNG per suite go here
    json: str = ""  # results path (default runs/sim_eval/<suite>_<policy>.json)
    layouts: str = "libero"  # tabletop layout protocol: libero (one scene per task, perturbed) | random (LIBERO: its own)
    demo_layouts: str = ""  # LeRobot dataset folder: replay its recorded layouts per task (training-layout check)
    quiet: bool = False  # no progress bar

    prog = "sim_eval.py"  # the script its results' command names (a class attribute, not a flag)

    # the extension points of this protocol: a study's config subclass overrides these methods (and prog)
    def load_policy(self, device: str):
        """The closed-loop policy of --policy model: ModelPolicy around lfm.py's checkpoint (analysis/prior_eval.py:
        its own wrapper; analysis/peer_eval.py: a LeRobot checkpoint served from its own environment)."""
        return ModelPolicy(load_checkpoint(self.ckpt, device), self.n_action_steps, self.num_steps, device,
                           self.binary_gripper)

    def checkpoint_record(self) -> dict:
        """What the results record of --ckpt (--policy model), read without loading weights; the clear "no
        checkpoint" exit before any worker starts."""
        check_checkpoint(self.ckpt)
        raw = json.loads((Path(self.ckpt) / "config.json").read_text())
        return {"path": str(Path(self.ckpt).resolve()), "model_config": raw.get("xsvla"),
                "train_config": raw.get("train_config") or None,
                "n_action_steps": self.n_action_steps or model.as_recorded(raw)[0]["n_action_steps"]}  # executed

    @classmethod
    def from_args(cls, argv: list[str] | None = None) -> "EvalConfig":
        """The flags of this config class (a study's subclass adds its own), with its module's docstring as --help."""
        return runtime.parse(cls, argv, doc=sys.modules[cls.__module__].__doc__ or "")[0]

    def env_class(self) -> type:
        """The tabletop simulator class: tabletop.TabletopEnv (analysis/approach_eval.py: a subclass that also
        tracks the approach); LIBERO's is always libero_env.LiberoEnv."""
        return tabletop.TabletopEnv

    def episode_fields(self, env) -> dict:
        """A study's fields of one episode's record, read off its simulator after the rollout (None where the
        simulator failed to build or reset; written where results_format.EPISODE_OPTIONAL names them): none."""
        return {}

    def suite_fields(self, records: list[dict]) -> dict:
        """A study's fields of one suite's summary, from its episodes' records: none."""
        return {}

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise SystemExit(f"--policy {self.policy!r}: expected one of {', '.join(POLICIES)}")
        expand_suites(self.suite)  # validates
        if self.policy == "expert" and self.suite.startswith("libero"):
            raise SystemExit("--policy expert: the scripted expert exists for tabletop_* suites only")
        if self.workers == 0:  # each worker runs one torch thread, so one per core keeps every core busy
            gpu = self.device != "cpu" and torch.cuda.is_available()
            local = int(os.environ.get("LOCAL_WORLD_SIZE", os.environ.get("WORLD_SIZE", "1")))
            self.workers = 1 if gpu else max(1, (os.cpu_count() or 1) // local)
        if self.episodes_per_task == 0:  # LIBERO: each init state once (openpi's and OpenVLA's num_trials_per_task)
            self.episodes_per_task = LIBERO_INIT_STATES if self.suite.startswith("libero") else 10
        for name in ("episodes_per_task", "workers"):
            if getattr(self, name) < 1:
                raise SystemExit(f"--{name} must be >= 1, got {getattr(self, name)}")
        for name in ("threads", "n_action_steps", "num_steps", "max_steps", "render_size", "settle_steps"):
            if getattr(self, name) < 0:
                raise SystemExit(f"--{name} must be >= 0, got {getattr(self, name)}")
        if self.layouts not in tabletop.LAYOUTS:
            raise SystemExit(f"--layouts {self.layouts!r}: expected one of {', '.join(tabletop.LAYOUTS)}")
        if self.demo_layouts and not self.suite.startswith("tabletop"):
            raise SystemExit("--demo_layouts: recorded layouts exist for tabletop_* suites only")
        if self.device not in ("auto", "cpu", "cuda"):
            raise SystemExit(f"--device {self.device!r}: expected auto, cpu or cuda")


def expand_suites(name: str) -> list[str]:
    tab, lib = list(tabletop.SUITES), list(LIBERO_STEP_LIMITS)
    table = {**{s: [s] for s in tab + lib}, "tabletop_all": tab, "libero_all": lib}
    if name not in table:
        raise SystemExit(f"--suite {name!r}: unknown; expected one of {', '.join(table)}")
    return table[name]


def step_limit(suite: str) -> int:
    return LIBERO_STEP_LIMITS[suite] if suite in LIBERO_STEP_LIMITS else tabletop.STEP_LIMITS[suite]


def episode_seed(seed: int, suite: str, task_id: int, episode: int) -> int:
    """Per-episode seed: a pure function of the episode's identity, so any sharding gives the same run."""
    return int(np.random.SeedSequence([seed, zlib.crc32(suite.encode()), task_id, episode]).generate_state(1)[0])


# ----------------------------------------------------------------------------- environments (LIBERO: libero_env.py)
def make_env(suite: str, task_id: int, cfg: EvalConfig, render: bool):
    if suite in LIBERO_STEP_LIMITS:
        return LiberoEnv(suite, task_id, cfg.render_size or 256, cfg.settle_steps)
    return tabletop.make_env(suite, task_id, image_size=cfg.render_size or 128, render=render, layouts=cfg.layouts,
                             env_class=cfg.env_class())


def task_names(suite: str) -> list[str]:
    return libero_task_names(suite) if suite in LIBERO_STEP_LIMITS else [t.instruction for t in tabletop.SUITES[suite]]


# ----------------------------------------------------------------------------- policies
class BlindPolicy:
    """Policies that never look at the cameras (the simulator then renders nothing without --video_dir)."""
    def wants_images(self) -> bool:  # whether the next act() looks at the camera images
        return False


class RandomPolicy(BlindPolicy):
    """Uniform random actions in [-1, 1]^7, seeded per episode."""
    def reset(self, env, seed: int):
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict, env) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 7).astype(np.float32)


class ExpertPolicy(BlindPolicy):
    """expert.ScriptedExpert (privileged sim state); operator style and jitter from the episode seed."""
    def reset(self, env, seed: int):
        self.expert = expert.ScriptedExpert(seed % len(tabletop.EXPERT_STYLES), seed=seed)
        self.expert.reset(env)

    def act(self, obs: dict, env) -> np.ndarray:
        return self.expert.act(env)


def check_checkpoint(path: str):
    if not (Path(path) / "config.json").is_file():
        raise SystemExit(f"--ckpt {path}: no checkpoint there (expected a folder with config.json written by "
                         f"`python lfm.py`); train one or pass --policy expert|random")


def load_checkpoint(path: str, device: str):
    """model.load_policy, for the simulators' 8-D state, 7-D action and two cameras."""
    check_checkpoint(path)
    return model.load_policy(path, device, want={"state_dim": 8, "action_dim": 7, "num_cameras": 2})


class ModelPolicy:
    """XS-VLA closed-loop wrapper: obs -> batch -> sample_actions -> unnormalise -> clip -> action queue."""
    def __init__(self, policy, n_action_steps: int = 0, num_steps: int = 0, device: str = "cpu",
                 binary_gripper: bool = False):
        self.policy, self.cfg, self.device, self.binary_gripper = policy, policy.cfg, device, binary_gripper
        self.n_action_steps = n_action_steps or self.cfg.n_action_steps
        if not 1 <= self.n_action_steps <= self.cfg.chunk_size:
            raise SystemExit(f"--n_action_steps {self.n_action_steps}: must be in [1, chunk_size={self.cfg.chunk_size}]")
        self.num_steps = num_steps or None
        self.norm = data.Normalizer(policy.stats)
        self.policy.eval()  # once; never inside the per-step call
        self.queue: deque = deque()

    def wants_images(self) -> bool:
        return not self.queue  # only when a new chunk is predicted

    def reset(self, env, seed: int):
        self.queue.clear()
        self.gen = torch.Generator().manual_seed(seed)
        tokens, mask = self.policy.tokenize([env.instruction])  # (1, L), (1, L)
        self.lang = (tokens.to(self.device), mask.to(self.device))

    def batch(self, obs: dict) -> dict:
        S = self.cfg.image_size
        imgs = np.stack([data.resize_image(obs[k], S) for k in ("agentview_image", "wrist_image")])  # (2, S, S, 3)
        images = torch.from_numpy(imgs).permute(0, 3, 1, 2).float().div(255.0)[None]  # (1, n_cam, 3, S, S)
        state = self.norm.normalize(lerobot.STATE_KEY, torch.from_numpy(np.asarray(obs["state"], np.float32)))  # (8,)
        return {"images": images.to(self.device), "state": state[None].to(self.device),  # (1, state_dim)
                "lang_tokens": self.lang[0], "lang_mask": self.lang[1]}

    def sample_chunk(self, batch: dict) -> torch.Tensor:
        """One normalised chunk (1, chunk, action_dim) from the episode's flow noise, with the paper's z = 0."""
        noise = self.policy.sample_noise(1, self.gen, self.device)
        return self.policy.sample_actions(batch, eps=noise, num_steps=self.num_steps)

    def act(self, obs: dict, env) -> np.ndarray:
        if not self.queue:
            chunk = self.sample_chunk(self.batch(obs))  # (1, chunk, action_dim)
            chunk = self.norm.unnormalize(lerobot.ACTION_KEY, chunk[0].float().cpu()).clamp(-1.0, 1.0)
            if self.binary_gripper:  # a command between -1 and 1 half-opens the fingers; its sign decides instead
                chunk[:, -1] = torch.where(chunk[:, -1] > 0, 1.0, -1.0)
            self.queue.extend(chunk[: self.n_action_steps].numpy())
        return self.queue.popleft()


def build_policy(cfg: EvalConfig):
    """The closed-loop policy of cfg; for --policy model, cfg.load_policy() on this rank's device."""
    if cfg.policy != "model":
        return ExpertPolicy() if cfg.policy == "expert" else RandomPolicy()
    local = int(os.environ.get("LOCAL_RANK", 0)) % max(1, torch.cuda.device_count())  # torchrun: one GPU per rank
    return cfg.load_policy(str(runtime.resolve_device(cfg.device, local)))  # the training scripts' device rule


# ----------------------------------------------------------------------------- episodes
def demo_seeds(path: str, episodes_per_task: int, layouts: str) -> dict:
    """{(suite, task_id): [layout seed of each of its first episodes_per_task recordings]} from a tabletop dataset."""
    try:
        ds = lerobot.LeRobotDataset(path)
    except Exception as e:
        raise SystemExit(f"--demo_layouts {path}: cannot read a LeRobot dataset there ({type(e).__name__}: {e})")
    meta = ds.episodes
    if not meta or "seed" not in meta[0]:
        raise SystemExit(f"--demo_layouts {path}: its episodes record no 'seed' (not a tabletop recording)")
    if record.recorded_layouts(ds.info) != layouts:
        raise SystemExit(f"--demo_layouts {path}: recorded on layouts={record.recorded_layouts(ds.info)!r}, the run "
                         f"uses --layouts {layouts}: pass the dataset's, so that its seeds replay its layouts")
    n_train = len(data.split_episodes(len(meta), 0.1)[0])  # lfm.py's default split
    out, late = {}, 0
    for ep in meta:  # sorted by episode_index
        seeds = out.setdefault((ep["suite"], ep["task_id"]), [])
        if len(seeds) < episodes_per_task:
            seeds.append(int(ep["seed"]))
            late += ep["episode_index"] >= n_train
    if late:
        print(f"--demo_layouts: note: {late} of the chosen recordings lie in lfm.py's default held-out 10 %",
              file=sys.stderr)
    return out


def make_jobs(cfg: EvalConfig) -> list[dict]:
    """Every episode of the run in (suite, task, episode) order, with its init state and seed."""
    jobs, layouts = [], demo_seeds(cfg.demo_layouts, cfg.episodes_per_task, cfg.layouts) if cfg.demo_layouts \
        else None
    for s in expand_suites(cfg.suite):
        n_tasks = len(task_names(s))
        ids = [int(t) for t in cfg.tasks.split(",") if t.strip().isdigit()] if cfg.tasks else list(range(n_tasks))
        if not ids or len(ids) != len(cfg.tasks.split(",") if cfg.tasks else ids) or max(ids) >= n_tasks:
            raise SystemExit(f"--tasks {cfg.tasks}: task ids must be in [0, {n_tasks}) for {s}")
        jobs += [{"suite": s, "task_id": t, "episode": e, "init_state": (cfg.seed + e) % 50,
                  "seed": episode_seed(cfg.seed, s, t, e)} for t in ids for e in range(cfg.episodes_per_task)]
    if layouts is not None:
        for j in jobs:
            seeds = layouts.get((j["suite"], j["task_id"]), [])
            if len(seeds) < cfg.episodes_per_task:
                raise SystemExit(f"--demo_layouts {cfg.demo_layouts}: {j['suite']} task {j['task_id']} has "
                                 f"{len(seeds)} recordings, fewer than --episodes_per_task {cfg.episodes_per_task}")
            j.update(init_state=-1, layout_seed=seeds[j["episode"]])
    return jobs


def job_key(r: dict) -> tuple:
    return [*tabletop.SUITES, *LIBERO_STEP_LIMITS].index(r["suite"]), r["task_id"], r["episode"]


_W: dict = {}  # per-process worker state: cfg, policy, the current env, setup time


def _worker_init(cfg: EvalConfig):
    if cfg.threads or cfg.workers > 1 or int(os.environ.get("WORLD_SIZE", "1")) > 1:
        torch.set_num_threads(cfg.threads or 1)
    t0 = time.perf_counter()
    _W.update(cfg=cfg, policy=build_policy(cfg), key=None, env=None)
    _W["setup_s"] = time.perf_counter() - t0


def _get_env(suite: str, task_id: int):
    """The worker keeps one simulator (jobs arrive task by task); a new task replaces it."""
    if _W["key"] != (suite, task_id):
        _drop_env()
        t0 = time.perf_counter()
        _W["env"] = make_env(suite, task_id, _W["cfg"], render=bool(_W["cfg"].video_dir))
        _W["key"], _W["setup_s"] = (suite, task_id), _W["setup_s"] + time.perf_counter() - t0
    return _W["env"]


def _drop_env():
    env, _W["env"], _W["key"] = _W.get("env"), None, None
    for closable in (getattr(env, "renderer", None), env):  # free GL contexts now, not at interpreter exit
        try:
            closable.close()
        except Exception:
            pass


def _error(ex: Exception) -> str:
    return f"{type(ex).__name__}: {ex}"[:300]


def run_job(job: dict) -> dict:
    """One episode -> its result record (+ private timing / thumbnail fields starting with '_')."""
    cfg, policy = _W["cfg"], _W["policy"]
    s, t, e = job["suite"], job["task_id"], job["episode"]
    res = {**job, "steps": 0, "success": False, "reason": "other", "error": None, "_policy_s": 0.0, "_sim_s": 0.0}
    t0 = time.perf_counter()
    try:
        env = _get_env(s, t)
        if "layout_seed" in job:  # --demo_layouts: the recorded demonstration's layout
            obs, _ = env.reset(seed=job["layout_seed"])
        else:
            obs, _ = env.reset(seed=job["seed"], options={"init_state": job["init_state"]})
    except Exception as ex:  # simulator build / reset failure
        _drop_env()
        return {**res, **cfg.episode_fields(None), "reason": "sim_error", "error": _error(ex),
                "_sim_s": time.perf_counter() - t0}
    res["_sim_s"] += time.perf_counter() - t0
    video = EpisodeVideo(Path(cfg.video_dir) / s / f"task{t:02d}_ep{e:02d}.mp4", env.instruction) \
        if cfg.video_dir else None
    policy.reset(env, job["seed"])
    obs = rollout(env, policy, obs, min(step_limit(s), cfg.max_steps or 10**9), res, video)
    res.update(cfg.episode_fields(env))
    if video:
        res["_thumb"] = video.close(obs, res["success"], res["reason"], res["steps"])
    return res


def rollout(env, policy, obs: dict, limit: int, res: dict, video) -> dict:
    """Closed loop until success, the step limit or a simulator fault; fills res; returns the last observation."""
    for step in range(1, limit + 1):
        if video:
            video.add(obs, f"step {step - 1}")
        t0 = time.perf_counter()
        if "agentview_image" not in obs and policy.wants_images():  # tabletop without video renders lazily
            obs = {**obs, "agentview_image": env.render_camera("agentview"), "wrist_image": env.render_camera("wrist")}
        t1 = time.perf_counter()
        action = np.asarray(policy.act(obs, env), dtype=np.float32)  # (7,); a policy error is a bug: not caught
        t2 = time.perf_counter()
        try:
            obs, _, _, _, info = env.step(action)
        except Exception as ex:
            res.update(steps=step - 1, reason="sim_error", error=_error(ex))
            _drop_env()
            return obs
        finally:
            res["_sim_s"] += time.perf_counter() - t2 + t1 - t0
            res["_policy_s"] += t2 - t1
        res["steps"] = step
        if not np.all(np.isfinite(obs["state"])):
            res.update(reason="nonfinite_state", error=f"non-finite state at step {step}")
            _drop_env()
            return obs
        if info["success"]:
            res.update(success=True, reason="none")
            return obs
    reason = env.failure_reason()
    res["reason"] = "timeout" if reason == "none" else reason  # tabletop says "none" only on success
    return obs


def run_local(cfg: EvalConfig, jobs: list[dict], desc: str = "eval") -> list[dict]:
    """Run jobs in this process (workers == 1) or in a spawn pool; results sorted by episode key.

    Ctrl-C or SIGTERM stops the workers at once and exits with one line; no partial JSON is written (a partial
    table would read as a finished one)."""
    results, ok = [], 0
    bar = tqdm(total=len(jobs), desc=desc, unit="ep", disable=cfg.quiet)
    pool = None
    try:
        with runtime.sigterm_as_interrupt():
            if cfg.workers > 1:
                pool = mp.get_context("spawn").Pool(cfg.workers, _pool_init, (cfg,))
                chunk = max(1, min(cfg.episodes_per_task, len(jobs) // (2 * cfg.workers)))  # whole tasks where possible
                it = pool.imap_unordered(_run_job_timed, jobs, chunksize=chunk)
            else:
                _worker_init(cfg)
                it = map(_run_job_timed, jobs)
            for r in it:
                results.append(r)
                ok += r["success"]
                bar.update(1)
                bar.set_postfix(success=f"{ok / len(results):.2f}", steps=r["steps"], last=r["reason"])
    except KeyboardInterrupt:
        if pool is not None:
            pool.terminate()  # close() + join() alone would wait for every queued episode
        raise SystemExit(f"sim_eval: interrupted after {len(results)} of {len(jobs)} episodes; nothing written")
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
        else:
            _drop_env()
    return sorted(results, key=job_key)


def _pool_init(cfg: EvalConfig):
    """A pool worker leaves Ctrl-C to its parent, which terminates the pool (no traceback per worker), and frees
    its simulator's GL context on a clean exit, before the interpreter's own exit hooks have torn EGL down (left
    to those, the renderer's finalizer printed an EGL_NOT_INITIALIZED traceback from every worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    mp.util.Finalize(None, _drop_env, exitpriority=0)
    _worker_init(cfg)


def _run_job_timed(job: dict) -> dict:
    c0 = time.process_time()
    r = run_job(job)
    r["_cpu_s"] = time.process_time() - c0  # CPU seconds of this process: the load-independent cost
    r["_setup_s"], _W["setup_s"] = _W["setup_s"], 0.0  # setup time charged to the job that paid it
    return r


def run_episodes(cfg: EvalConfig) -> list[dict]:
    """All episodes of the run: sharded over torchrun ranks, each shard over local workers, gathered everywhere."""
    rank, world, _ = runtime.init_distributed(None)  # gloo under torchrun; the workers set their own threads
    mine = run_local(cfg, make_jobs(cfg)[rank::world], f"eval[{rank}/{world}]" if world > 1 else "eval")
    if world == 1:
        return mine
    gathered = [None] * world
    torch.distributed.all_gather_object(gathered, mine)
    return sorted([r for part in gathered for r in part], key=job_key)


# ----------------------------------------------------------------------------- results
def summarize(cfg: EvalConfig, results: list[dict], config: dict, timing: dict) -> dict:
    suites = {}
    for s in expand_suites(cfg.suite):
        rs = [r for r in results if r["suite"] == s]
        names, tasks = task_names(s), []
        for t in sorted({r["task_id"] for r in rs}):
            tr = [r for r in rs if r["task_id"] == t]
            tasks.append({"task_id": t, "instruction": names[t], "episodes": len(tr),
                          "success": sum(r["success"] for r in tr) / len(tr),
                          "steps_per_episode": sum(r["steps"] for r in tr) / len(tr),
                          "results": [{k: r[k] for k in (*EPISODE_SCHEMA, *EPISODE_OPTIONAL) if k in r} for r in tr]})
        k = sum(r["success"] for r in rs)
        inits = None if cfg.demo_layouts else min(len({r["init_state"] for r in t["results"]}) for t in tasks)
        suites[s] = {"success": k / len(rs), "ci95": list(wilson(k, len(rs))), "episodes": len(rs),
                     "init_states_per_task": inits,
                     "steps_per_episode": sum(r["steps"] for r in rs) / len(rs),
                     "failures": dict(sorted(Counter(r["reason"] for r in rs if not r["success"]).items())),
                     "tasks": tasks, **cfg.suite_fields(rs)}
    average = sum(v["success"] for v in suites.values()) / len(suites)
    tabletop_run = all(s in tabletop.SUITES for s in suites)
    train = ((config.get("checkpoint") or {}).get("train_config") or {}).get("data_layouts")
    out = {"layouts": cfg.layouts if tabletop_run else "libero", "train_layouts": train, "suites": suites,
           "average": average, "config": config, "timing": timing}
    if layouts_note(out):
        out["layouts_note"] = layouts_note(out)
    return out


def run_config(cfg: EvalConfig, argv: list[str], ckpt: dict | None) -> dict:
    """Command line, flags, versions, the checkpoint's record (cfg.checkpoint_record())."""
    versions = {"python": sys.version.split()[0], "torch": torch.__version__, "mujoco": mujoco.__version__}
    return {"command": runtime.command_line(cfg.prog, argv), "eval": dataclasses.asdict(cfg),
            "world_size": int(os.environ.get("WORLD_SIZE", "1")), "versions": versions, "checkpoint": ckpt}


def main(argv: list[str] | None = None) -> dict | None:
    """The command line -> run_eval (a study's entry point does the same with its EvalConfig subclass)."""
    argv = sys.argv[1:] if argv is None else argv
    return run_eval(EvalConfig.from_args(argv), argv)


def run_eval(cfg: EvalConfig, argv: list[str]) -> dict | None:
    """The evaluation cfg describes -> its results (rank 0; None elsewhere), written to --json and printed."""
    ckpt = cfg.checkpoint_record() if cfg.policy == "model" else None  # before any worker starts
    if any(s in LIBERO_STEP_LIMITS for s in expand_suites(cfg.suite)):
        import_libero()
    t0 = time.perf_counter()
    results = run_episodes(cfg)
    wall = time.perf_counter() - t0
    rank, world, _ = runtime.init_distributed(None)  # the group run_episodes joined
    if world > 1:
        torch.distributed.destroy_process_group()
    if rank != 0:
        return None
    steps = sum(r["steps"] for r in results)
    pol, sim, setup, cpu = (sum(r[k] for r in results) for k in ("_policy_s", "_sim_s", "_setup_s", "_cpu_s"))
    timing = {"wall_s": wall, "setup_s": setup, "policy_s": pol, "sim_s": sim, "cpu_s": cpu, "steps": steps,
              "policy_ms_per_step": 1e3 * pol / max(steps, 1), "sim_ms_per_step": 1e3 * sim / max(steps, 1),
              "episodes_per_min": 60 * len(results) / max(wall, 1e-9)}
    out = summarize(cfg, results, run_config(cfg, argv, ckpt), timing)
    validate_results(out)
    if cfg.video_dir:
        for s in out["suites"]:
            thumbs = {(r["task_id"], r["episode"]): r["_thumb"] for r in results
                      if r["suite"] == s and r.get("_thumb") is not None}
            contact_sheet(thumbs, Path(cfg.video_dir) / f"{s}_contact_sheet.png", cfg.episodes_per_task)
    path = Path(cfg.json or f"runs/sim_eval/{cfg.suite}_{cfg.policy}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(format_table(out))
    print(f"results -> {path}")
    return out


def parse_args(argv: list[str] | None = None) -> EvalConfig:
    return EvalConfig.from_args(argv)


if __name__ == "__main__":
    main()
