"""App. B of the paper ("Evaluation of Coarse-Grained Spatial Distillation"): a stage-1 checkpoint on held-out
episodes.

Two manifests of held-out frames (natural: 500 frames, default_rng(42); balanced: 100 per class with >= 100
frames, default_rng(43)), saved to `--eval_out` and reused when they exist there (or a pointer there names a
shared copy: read_manifests), so every model is scored on the same frames; greedy generation (16 new tokens,
batch 8) read by the leading-label parser (csd.parse_label); micro / macro accuracy, per-class and per-task
accuracy, accuracy by the target's distance to the grid lines and, for two-step instructions, by step (step_switch: where the target jumps to the second object),
prediction distribution and confusion against the majority-class baseline and a model B: the untrained model
(the base `--vlm`; tiny: the same seeded random init), or `--compare`'s checkpoint, with a paired comparison
(results.json keeps B's scores under "untrained" and says which B it was in "compare"); written as
results.json, results.md (csd_report.run_md: the README's tables beside the paper's), confusion_*.png and
samples_*.jsonl, and the checkpoint's learning curve (csd.py --eval_every) as curve.jsonl. The scoring itself
(natural manifest, predict, score) is csd.py's, which its learning curve shares.

The flags are csd.py's (CSDConfig: dataset, teacher, prompts...) plus the ones below; the settings that define the
student's data (FROM_CHECKPOINT) come from the checkpoint's csd_config.json unless given:

    python -m analysis.csd_eval --ckpt csd.ckpt                        # -> runs/csd_eval/
    python -m analysis.csd_eval --ckpt csd.ckpt --compare other.ckpt --eval_out runs/csd_vs_other
"""
from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from analysis.csd_report import baseline_label, run_md
from sim import record
from xsvla import lerobot, runtime
from xsvla.teacher import quantize, tokenizer_corpus
from csd import (LABELS, CSDConfig, load_student, manifest_row, natural_manifest, parse_config, parse_label, predict,
                 prepare_labels, score)


@dataclass
class DiagnosticsConfig(CSDConfig):
    ckpt: str = "csd.ckpt"  # the stage-1 checkpoint to score
    eval_out: str = "runs/csd_eval"  # diagnostics folder (manifests are saved here and reused)
    balanced_per_class: int = 100  # balanced manifest frames per class (App. B: 100)
    balanced_seed: int = 43  # balanced manifest seed (App. B: 43)
    compare: str = ""  # model B of the paired comparison ("" = the untrained --vlm)


def make_manifests(ds, held: list[tuple[int, str]], cfg) -> dict[str, list[dict]]:
    """natural: csd.natural_manifest (natural_size frames, seed 42); balanced: balanced_per_class of each class with
    at least that many held-out frames, seed 43. Rows: dataset index, episode, frame, label."""
    rng, balanced = np.random.default_rng(cfg.balanced_seed), []
    for lab in LABELS:
        pool = [h for h in held if h[1] == lab]
        if len(pool) >= cfg.balanced_per_class:
            balanced += [manifest_row(ds, *pool[j]) for j in sorted(rng.choice(len(pool), cfg.balanced_per_class, replace=False))]
    return {"natural": natural_manifest(ds, held, cfg), "balanced": balanced}


def read_manifests(path: Path) -> dict:
    """A saved manifests.json: {"dataset", "num_frames", "manifests"}, or a pointer {"dataset", "num_frames",
    "same_as": path relative to its folder} to a shared copy of the same frames (results/csd/shared_manifests/:
    runs scored on one recording keep one copy); the pointer's dataset and frame count must be the copy's."""
    saved = json.loads(path.read_text())
    if "same_as" not in saved:
        return saved
    shared = path.parent / saved["same_as"]
    if not shared.is_file():
        raise SystemExit(f"{path}: same_as {saved['same_as']} is not a file (looked for {shared})")
    copy = json.loads(shared.read_text())
    if (copy.get("dataset"), copy.get("num_frames")) != (saved.get("dataset"), saved.get("num_frames")):
        raise SystemExit(f"{path}: names {saved.get('dataset')} ({saved.get('num_frames')} frames) but its same_as "
                         f"{shared} holds {copy.get('dataset')} ({copy.get('num_frames')} frames)")
    return copy


def load_manifests(ds, held, cfg: DiagnosticsConfig, folder: Path) -> dict[str, list[dict]]:
    """The saved manifests in folder (so every model is scored on the same frames), else new ones, saved (over a
    pointer to a shared copy, never into the copy)."""
    path = folder / "manifests.json"
    if path.exists():
        saved = read_manifests(path)
        if saved.get("dataset") == str(ds.root) and saved.get("num_frames") == len(ds):
            print(f"eval: reusing manifests {path}")
            return saved["manifests"]
        print(f"eval: {path} belongs to another dataset; writing new manifests")
    man = make_manifests(ds, held, cfg)
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"dataset": str(ds.root), "num_frames": len(ds), "manifests": man}, indent=1))
    return man


def per_task(refs: list[str], preds: list[str | None], groups: list[tuple[str | None, str]]) -> list[dict]:
    """Rows {"suite", "task", "n", "correct"} of one manifest, one per (suite, instruction) in first-seen order;
    suite is the episode's `suite` in meta/episodes (the embedded recordings have it; else None). results.py sums
    them per suite: a student that memorises Goal's fixed layout scores there and nowhere else."""
    out: dict[tuple, dict] = {}
    for r, p, (suite, task) in zip(refs, preds, groups):
        v = out.setdefault((suite, task), {"suite": suite, "task": task, "n": 0, "correct": 0})
        v["n"] += 1
        v["correct"] += r == p
    return list(out.values())


GRID_LINES = (1001 / 3, 2002 / 3)  # where teacher.quantize's cells meet on each axis (floor(3v / 1001) changes)
LINE_BINS = (0, 25, 50, 100, 200, 1001)  # distance bins, in the teacher's 0-1000 units


def line_distance(x: float, y: float) -> float:
    """Distance of the teacher's point to the nearest line between two 3x3 cells, on either axis."""
    return min(abs(v - g) for v in (x, y) for g in GRID_LINES)


def by_line_distance(refs: list[str], preds: list[str | None], dists: list[float]) -> list[dict]:
    """Rows {"from", "to", "n", "correct"}: accuracy by line_distance. A student that finds the named object but
    places it loosely errs near the lines; one that looks at the wrong object errs as often far from them."""
    rows = []
    for lo, hi in zip(LINE_BINS, LINE_BINS[1:]):
        hit = [r == p for r, p, d in zip(refs, preds, dists) if lo <= d < hi]
        rows.append({"from": lo, "to": hi, "n": len(hit), "correct": sum(hit)})
    return rows


STEP_JUMP = 60  # teacher units between consecutive frames: the target changed object, it did not move
SWITCH_BINS = (-60, -20, 0, 20, 60)  # frame offsets from the switch that around_switch's rows begin at (with -inf)


def step_switch(track: list[tuple[int, float, float]]) -> tuple[int, str, str] | None:
    """For a two-step instruction ("... and then ..."), its episode's recorded target track [(frame, x, y)] in
    frame order -> (the first frame of step 2, step 1's label just before it, step 2's label at it), or None
    without a jump. A carried object moves a few units a frame; the target jumps when the first object is placed
    and the earliest unfinished step names the second, so the first jump of more than STEP_JUMP units between
    two consecutive frames is the switch (a teacher's labels skip frames, across which the carried object moves
    too: score_checkpoint reads the recorded annotation.target_center, every frame)."""
    for (f0, x0, y0), (f1, x1, y1) in zip(track, track[1:]):
        if f1 == f0 + 1 and math.hypot(x1 - x0, y1 - y0) > STEP_JUMP:
            return f1, quantize(x0, y0), quantize(x1, y1)
    return None


def by_step(refs: list[str], preds: list[str | None], frames: list[int], switches: list[tuple | None]) -> list[dict]:
    """Rows {"step", "n", "correct", "other_step"} over the frames of two-step episodes (switch known): accuracy
    before and after the switch, and how many errors name the other step's object where it stood at the switch
    (before: the second object, not yet touched; after: the first, just placed). The rest look elsewhere. The sums
    of around_switch's bins on either side of 0 (one of SWITCH_BINS)."""
    bins = around_switch(refs, preds, frames, switches)
    sides = ((1, [b for b in bins if b["to"] is not None and b["to"] <= 0]),
             (2, [b for b in bins if b["from"] is not None and b["from"] >= 0]))
    return [{"step": s, **{k: sum(b[k] for b in part) for k in ("n", "correct", "other_step")}} for s, part in sides]


def around_switch(refs: list[str], preds: list[str | None], frames: list[int], switches: list[tuple | None]) -> list[dict]:
    """by_step's frames binned by their offset from the switch (frame - switch frame, SWITCH_BINS): rows {"from",
    "to", "n", "correct", "other_step"}, "from" None for the open first bin and "to" None for the last."""
    edges = [None, *SWITCH_BINS, None]
    rows = [{"from": a, "to": b, "n": 0, "correct": 0, "other_step": 0} for a, b in zip(edges, edges[1:])]
    for r, p, f, sw in zip(refs, preds, frames, switches):
        if sw is None:
            continue
        row = rows[sum(f - sw[0] >= e for e in SWITCH_BINS)]
        row["n"] += 1
        row["correct"] += r == p
        row["other_step"] += r != p and p == (sw[2] if f < sw[0] else sw[1])
    return rows


def paired(refs, a, b) -> dict:
    ca, cb = [r == p for r, p in zip(refs, a)], [r == p for r, p in zip(refs, b)]
    return {"only_A": sum(x and not y for x, y in zip(ca, cb)), "only_B": sum(y and not x for x, y in zip(ca, cb)),
            "both": sum(x and y for x, y in zip(ca, cb)), "neither": sum(not x and not y for x, y in zip(ca, cb))}


def confusion_png(conf: dict, path: Path, title: str):
    """The confusion matrix (rows: reference, columns: prediction), shaded by row fraction, with counts."""
    from PIL import Image, ImageDraw
    rows, cols, counts = conf["rows"], conf["cols"], np.asarray(conf["counts"], float)
    cell, left, top = 46, 110, 120
    img = Image.new("RGB", (left + cell * len(cols) + 10, top + cell * len(rows) + 10), "white")
    d = ImageDraw.Draw(img)
    d.text((4, 4), title + "  (rows: reference, columns: prediction)", fill="black")
    for j, c in enumerate(cols):
        for k, word in enumerate(c.split()[-2:]):  # "top left" on two lines
            d.text((left + j * cell + 3, top - 30 + 13 * k), word, fill="black")
    frac = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    for i, r in enumerate(rows):
        d.text((4, top + i * cell + cell // 2 - 5), r, fill="black")
        for j in range(len(cols)):
            v = int(255 - 200 * frac[i, j])
            box = (left + j * cell, top + i * cell, left + (j + 1) * cell - 1, top + (i + 1) * cell - 1)
            d.rectangle(box, fill=(v, v, 255), outline=(200, 200, 200))
            if counts[i, j]:
                d.text((box[0] + 6, box[1] + cell // 2 - 5), str(int(counts[i, j])), fill="black" if v > 120 else "white")
    img.save(path)


FROM_CHECKPOINT = ("vlm", "dataset", "image_key", "teacher", "teacher_noise", "labels", "min_confidence",
                   "max_episodes", "holdout_frac", "image_only", "image_size", "seed", "pretrained")


def score_checkpoint(cfg: DiagnosticsConfig, given: dict | None = None) -> dict:
    """App. B on the held-out episodes: checkpoint vs the untrained model (or --compare) vs the majority class."""
    ckpt = Path(cfg.ckpt)
    if not (ckpt / "config.json").exists():
        raise SystemExit(f"--ckpt {ckpt}: not a checkpoint folder (no config.json)")
    saved = json.loads((ckpt / "csd_config.json").read_text()) if (ckpt / "csd_config.json").exists() else {}
    cfg = dataclasses.replace(cfg, **{k: saved[k] for k in FROM_CHECKPOINT if k in saved and k not in (given or {})})
    device = runtime.resolve_device(cfg.device)
    ds = lerobot.LeRobotDataset(cfg.dataset, required_features=[cfg.image_key])
    store, _, held = prepare_labels(cfg, ds, device)
    if not held:
        raise SystemExit(f"--ckpt {ckpt}: no accepted labels in the held-out episodes of {cfg.dataset}")
    folder = Path(cfg.eval_out)
    manifests = load_manifests(ds, held, cfg, folder)
    base = cfg.compare or cfg.vlm
    untrained = load_student(base, cfg.image_size, cfg.seed, tokenizer_corpus(ds.tasks),
                             cfg.pretrained or bool(cfg.compare))
    models = {"model": load_student(str(ckpt), 0, cfg.seed), "untrained": untrained}
    res = {"checkpoint": str(ckpt), "untrained_model": base, "compare": bool(cfg.compare), "dataset": str(ds.root),
           "layouts": record.recorded_layouts(ds.info), "teacher": cfg.teacher, "eval_prompt": cfg.eval_prompt,
           "manifests": {}}
    suite, task_index = {e["episode_index"]: e.get("suite") for e in ds.episodes}, ds.column("task_index")
    switch = {}  # two-step episodes of the manifests: where the target moves to the second object (embedded data:
    if lerobot.TARGET_CENTER_KEY in ds.features:  # the simulator's target of every frame; a teacher skips some)
        centers, episode = ds.column(lerobot.TARGET_CENTER_KEY), ds.column("episode_index")
        episodes = {x["episode_index"]: x for x in ds.episodes}
        for e in {r["episode_index"] for man in manifests.values() for r in man}:
            if " and then " in " ".join(episodes[e].get("tasks", [])):
                switch[e] = step_switch([(f, *centers[i]) for f, i in enumerate(np.flatnonzero(episode == e))])
    for name, man in manifests.items():
        if not man:
            continue
        refs, raw = [r["label"] for r in man], {}
        for key, (vlm, proc) in models.items():
            raw[key] = predict(vlm.to(device), proc, ds, man, cfg, device, f"eval {name} {key}")
        preds = {k: [parse_label(t) for t in v] for k, v in raw.items()}
        major = Counter(refs).most_common(1)[0][0]
        m = {"n": len(man), "majority_label": major, "majority": score(refs, [major] * len(refs)),
             **{k: score(refs, preds[k]) for k in raw}, "paired": paired(refs, preds["model"], preds["untrained"])}
        m["unparsed"] = {k: sum(p is None for p in v) for k, v in preds.items()}
        groups = [(suite.get(r["episode_index"]), ds.tasks[int(task_index[r["index"]])]) for r in man]
        m["per_task"] = {k: per_task(refs, preds[k], groups) for k in ("model", "untrained")}
        points = [store.get(r["episode_index"], r["frame_index"]) for r in man]  # None: not in this label store
        dists = [line_distance(v["x"], v["y"]) if v else -1.0 for v in points]  # -1 falls in no bin
        m["by_line_distance"] = by_line_distance(refs, preds["model"], dists)
        switches = [switch.get(r["episode_index"]) for r in man]
        if any(switches):
            frames = [r["frame_index"] for r in man]
            m["by_step"] = by_step(refs, preds["model"], frames, switches)
            m["around_switch"] = around_switch(refs, preds["model"], frames, switches)
        res["manifests"][name] = m
        with open(folder / f"samples_{name}.jsonl", "w") as f:
            for j, r in enumerate(man):
                f.write(json.dumps({**r, **{f"raw_{k}": raw[k][j] for k in raw}, **{f"pred_{k}": preds[k][j] for k in raw}}) + "\n")
        confusion_png(m["model"]["confusion"], folder / f"confusion_{name}.png", f"{ckpt.name}, {name} manifest")
        print(f"eval {name}: micro {100 * m['model']['micro']:.1f} % macro {100 * m['model']['macro']:.1f} % | majority "
              f"{100 * m['majority']['micro']:.1f} % | {baseline_label(res)} {100 * m['untrained']['micro']:.1f} %")
    (folder / "results.json").write_text(json.dumps(res, indent=2))
    (folder / "results.md").write_text(run_md(res))
    log = ckpt / "metrics.jsonl"  # the checkpoint's learning curve (csd.py --eval_every) travels with its scores
    curve = [line for line in log.read_text().splitlines() if '"heldout_micro"' in line] if log.exists() else []
    if curve:
        (folder / "curve.jsonl").write_text("\n".join(curve) + "\n")
    print(f"eval: -> {folder}/results.json, results.md, confusion_*.png, samples_*.jsonl"
          + (", curve.jsonl" if curve else ""))
    return res


def main(argv=None) -> dict:
    cfg, given = parse_config(argv, DiagnosticsConfig, __doc__, presets=None)  # the training presets change no App. B setting
    try:
        return score_checkpoint(cfg, given)
    except lerobot.DatasetError as e:
        raise SystemExit(f"csd_eval: {e}") from None


if __name__ == "__main__":
    main()
