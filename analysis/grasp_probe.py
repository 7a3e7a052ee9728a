"""Does the policy hold the grasps it was trained on? Its gripper command on the demonstrations' own frames.

Closed-loop rollouts show policies that pinch the named cube and then command the gripper open before
lifting it ("let go first" in the grasp table of analysis/approach_eval.py's records). This asks whether that is a
misfit of the demonstrated grasps or a reaction to states the demonstrations never show. Method (numbered as it
runs):
  1. The policy (model.load_policy) and a tabletop-format LeRobot dataset; every frame is built exactly
     as lfm.py trains on it (data.ChunkDataset with the checkpoint's stats and image size).
  2. Phases around each episode's first grasp, from the recorded gripper command (+1 closes, -1 opens) and the
     eef height (state[2]), by `grasp_phases`: "before" = the 5 frames before the first close command; "dwell" =
     from it while the eef is within 1 cm of its height there; "carry" = the closed frames after, up to the first
     open command. Episodes that never close (push tasks) add nothing.
  3. On every phase frame the policy samples one chunk (z = 0, flow noise from --seed, batched) and the first
     command's sign is read, as sim_eval.py executes it: the share of frames where it opens, per phase.
  4. --dz and --fingers perturb the dwell frames' state before sampling (eef height raised by dz metres; both
     finger openings raised to at least F metres), to ask which input a closed-loop let-go could be reading.
  --handover D instead runs the simulator: on each recorded episode's layout (its `seed`), the scripted expert
  grasps the named object with its eef moved D metres along the finger pads' face (0 = centred, as recorded),
  and the policy takes over at the first pinch for --handover_steps steps: how often does it let go of a grasp
  it did not make, as a function of how far off centre that grasp is?

    python -m analysis.grasp_probe --ckpt lfm.ckpt --dataset demos/tabletop
    python -m analysis.grasp_probe --ckpt runs/spatial100.ckpt --dataset demos/spatial100 --dz 0.03 --json probe.json
    python -m analysis.grasp_probe --ckpt runs/spatial100.ckpt --dataset demos/spatial100 --handover 0.03
"""
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import data
import model
import sim_eval
from analysis.approach_eval import TrackedTabletopEnv
from sim import record, tabletop
from sim.expert import ScriptedExpert
from xsvla import lerobot, runtime

PHASES = ("before", "dwell", "carry")
BEFORE, DWELL_DZ = 5, 0.01  # frames before the first close; eef rise (m) that ends the dwell


@dataclass
class ProbeConfig:
    ckpt: str = "lfm.ckpt"  # policy checkpoint folder written by lfm.py
    dataset: str = record.DEFAULT_DATASET  # tabletop-format LeRobot dataset (gripper last in the action)
    dz: float = 0.0  # raise the eef height of the dwell frames' state by this many metres
    fingers: float = 0.0  # raise both finger openings of the dwell frames' state to at least this (m); 0 = off
    handover: float = -1.0  # >= 0: the expert grasps this far off centre (m), then the policy drives; < 0 = off
    handover_steps: int = 80  # policy steps after the handover
    episodes: int = 0  # --handover: the first N recorded episodes' layouts; 0 = all
    batch_size: int = 64  # frames per sample_actions call
    seed: int = 0  # flow noise
    json: str = ""  # also write the result here


def grasp_phases(grip: np.ndarray, z: np.ndarray) -> list[tuple[int, str]]:
    """(frame, phase) around the first grasp of one episode: grip (T,) recorded gripper commands, z (T,) eef height."""
    closed = np.nonzero(grip > 0)[0]
    if not len(closed):
        return []
    c = int(closed[0])
    opened = np.nonzero(grip[c:] < 0)[0]
    end = c + int(opened[0]) if len(opened) else len(grip)
    return [(t, "before" if t < c else "dwell" if z[t] - z[c] < DWELL_DZ else "carry")
            for t in range(max(0, c - BEFORE), end)]


def perturb(state: torch.Tensor, norm: data.Normalizer, dz: float, fingers: float) -> torch.Tensor:
    """Normalised (B, 8) states with the eef height raised by dz and the finger openings raised to >= fingers."""
    raw = norm.unnormalize(lerobot.STATE_KEY, state)
    raw[:, 2] += dz
    raw[:, 6:8] = raw[:, 6:8].clamp(min=fingers)
    return norm.normalize(lerobot.STATE_KEY, raw)


def probe(cfg: ProbeConfig) -> dict:
    policy = model.load_policy(cfg.ckpt).eval()  # 1.
    ds = lerobot.LeRobotDataset(cfg.dataset, required_features=[lerobot.STATE_KEY, lerobot.ACTION_KEY])
    chunks = data.ChunkDataset(ds, policy.cfg.chunk_size, stats=policy.stats, image_size=policy.cfg.image_size)
    norm = data.Normalizer(policy.stats)
    grip, z = ds.column(lerobot.ACTION_KEY)[:, -1], ds.column(lerobot.STATE_KEY)[:, 2]
    frames = [(e["from_index"] + t, ph) for e in ds.episodes  # 2.
              for t, ph in grasp_phases(grip[e["from_index"]:e["to_index"]], z[e["from_index"]:e["to_index"]])]
    if not frames:
        raise SystemExit(f"--dataset {cfg.dataset}: no episode closes the gripper (action[-1] > 0)")
    position = {int(i): j for j, i in enumerate(chunks.indices)}
    gen, opens = torch.Generator().manual_seed(cfg.seed), []
    with torch.no_grad():
        for s in tqdm(range(0, len(frames), cfg.batch_size), desc="grasp probe", unit="batch"):  # 3.
            part = frames[s:s + cfg.batch_size]
            items = torch.utils.data.default_collate([chunks[position[i]] for i, _ in part])
            dwell = torch.tensor([ph == "dwell" for _, ph in part])
            state = torch.where(dwell[:, None], perturb(items["state"], norm, cfg.dz, cfg.fingers), items["state"])  # 4.
            tokens, mask = policy.tokenize(list(items["task"]))
            noise = policy.sample_noise(len(part), gen)  # (B, chunk, action_dim)
            chunk = policy.sample_actions({"images": items["images"], "state": state, "lang_tokens": tokens,
                                           "lang_mask": mask}, eps=noise)  # (B, chunk, action_dim)
            opens += (norm.unnormalize(lerobot.ACTION_KEY, chunk[:, 0].float())[:, -1] < 0).tolist()
    res = {"checkpoint": cfg.ckpt, "dataset": cfg.dataset, "dz": cfg.dz, "fingers": cfg.fingers, "seed": cfg.seed}
    for ph in PHASES:
        got = [o for o, (_, p) in zip(opens, frames) if p == ph]
        res[ph] = {"frames": len(got), "open": sum(got), "open_frac": round(sum(got) / max(len(got), 1), 4)}
    print(json.dumps(res))
    return res


def handover(cfg: ProbeConfig) -> dict:
    """--handover: the expert pinches, the policy holds (or not); counts over the recorded layouts."""
    policy = sim_eval.ModelPolicy(sim_eval.load_checkpoint(cfg.ckpt, "cpu"))
    eps = lerobot.LeRobotDataset(cfg.dataset).episodes
    if not eps or "seed" not in eps[0]:
        raise SystemExit(f"--dataset {cfg.dataset}: its episodes record no layout 'seed' (not a tabletop recording)")
    rows, envs = [], {}
    for ep in tqdm(eps[:cfg.episodes or None], desc="handover", unit="ep"):
        key = (ep["suite"], int(ep["task_id"]))
        if key not in envs:
            envs[key] = tabletop.make_env(*key, render=False, env_class=TrackedTabletopEnv)
        env = envs[key]
        if env.task.subtasks[0][0] == "push":
            continue
        obs, _ = env.reset(seed=int(ep["seed"]))
        ex = ScriptedExpert(int(ep.get("operator_id", 0)), seed=int(ep["seed"]), grasp_offset=cfg.handover)
        ex.reset(env)
        for _ in range(env.max_episode_steps):
            obs, _, _, _, info = env.step(ex.act(env))
            if np.isfinite(env.pinch_xy):  # the first pinch (TrackedTabletopEnv's grasp tracking)
                break
        else:
            rows.append(None)  # the expert's offset grasp never pinched
            continue
        policy.reset(env, cfg.seed)
        for _ in range(cfg.handover_steps):
            if policy.wants_images():
                obs = {**obs, "agentview_image": env.render_camera("agentview"), "wrist_image": env.render_camera("wrist")}
            obs, _, _, _, info = env.step(policy.act(obs, env))
        rows.append({**env.approach(), "success": bool(info["success"])})
    for env in envs.values():
        env.close()  # free the renderers now: an EGL context freed at interpreter exit prints a traceback
    held = [r for r in rows if r is not None]
    res = {"checkpoint": cfg.ckpt, "dataset": cfg.dataset, "handover_cm": round(100 * cfg.handover, 2),
           "handover_steps": cfg.handover_steps, "pick_episodes": len(rows), "pinched": len(held),
           "let_go": sum(bool(r["let_go"]) for r in held), "lifted": sum(r["grasp"] == "lifted" for r in held),
           "success": sum(r["success"] for r in held),
           "median_pinch_cm": float(np.median([r["pinch_cm"] for r in held])) if held else None}
    print(json.dumps(res))
    return res


def main(argv=None) -> dict:
    cfg, _ = runtime.parse(ProbeConfig, argv, doc=__doc__)
    try:
        res = handover(cfg) if cfg.handover >= 0 else probe(cfg)
        if cfg.json:
            Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
            Path(cfg.json).write_text(json.dumps(res, indent=1) + "\n")
        return res
    except lerobot.DatasetError as e:
        raise SystemExit(f"grasp_probe.py: {e}") from None


if __name__ == "__main__":
    main()
