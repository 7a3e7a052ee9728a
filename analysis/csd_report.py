"""App. B's CSD diagnostics in markdown, ours beside the paper's: one renderer for the per-run results.md that
`python -m analysis.csd_eval` writes (csd_eval.py) and for the README's CSD section (results.py), plus the markdown primitives
both reports use.

Input: the results.json that csd_eval.score_checkpoint returns and writes (one entry per manifest: the scores of the
student, the majority baseline and model B, per class, per task, by grid-line distance, by step of two-step
instructions, the prediction distribution and the paired comparison). The paper's figures (PAPER_CSD) come from
Qwen3-VL-4B labels on LIBERO: a different teacher and benchmark, shown for reference.
"""
from __future__ import annotations

from pathlib import Path

from sim.tabletop_tasks import SUITES  # the embedded suites in their own order, then any other group as seen

# Paper, App. B: SmolVLM2-256M, CSD step 10,000, Qwen3-VL-4B labels on LIBERO episodes 80-99. (correct, n, micro %,
# macro %): tab:location-main-results (natural) and tab:balanced-model-comparison (balanced: 5 classes x 100);
# per class (n, correct): tab:location-per-class and tab:balanced-per-class.
PAPER_CSD = {
    "natural": {"untrained": (0, 500, 0.0, 0.0), "majority": (195, 500, 39.0, 12.5), "model": (267, 500, 53.4, 60.7),
                "per_class": {"center": (195, 82), "middle left": (98, 52), "bottom center": (96, 71),
                              "middle right": (62, 26), "bottom right": (43, 32), "bottom left": (2, 1),
                              "top center": (2, 1), "top right": (2, 2)}},
    "balanced": {"untrained": (0, 500, 0.0, 0.0), "majority": (100, 500, 20.0, 20.0), "model": (293, 500, 58.6, 58.6),
                 "per_class": {"bottom center": (100, 78), "bottom right": (100, 72), "middle left": (100, 52),
                               "middle right": (100, 50), "center": (100, 41)}}}


# ----------------------------------------------------------------------------- markdown primitives
def pct(x: float, digits: int = 0) -> str:
    return f"{100 * x:.{digits}f}"


def code(s: str) -> str:
    return "`" + s.replace("|", "\\|") + "`"


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    line = lambda cells: "| " + " | ".join(cells) + " |"
    return [line(header), "|" + "---|" * len(header), *map(line, rows), ""]


# ----------------------------------------------------------------------------- App. B tables
def baseline_label(res: dict) -> str:
    """Model B's row name: the untrained --vlm, or the checkpoint `python -m analysis.csd_eval --compare` named (res["compare"])."""
    return f"{'compared' if res.get('compare') else 'untrained'} ({res.get('untrained_model', '?')})"


def counts(correct: int, n: int, micro: float, macro: float) -> list[str]:
    return [f"{correct}/{n}", f"{micro:.1f} %", f"{macro:.1f} %"]


def per_class(n: int, correct: int) -> list[str]:
    return [str(n), str(correct), f"{100 * correct / n:.1f} %" if n else "-"]


def by_suite_md(per_task: dict, baseline: str) -> list[str]:
    """Accuracy of the student (and model B, named by baseline) per suite, summed from csd_eval's per-task rows; a row
    without a suite (a dataset whose episodes do not name one) stands for its task."""
    groups: dict[str, dict] = {}
    for key in ("model", "untrained"):
        for v in per_task.get(key, []):
            g = groups.setdefault(v.get("suite") or v["task"], {}).setdefault(key, [0, 0])
            g[0], g[1] = g[0] + v["correct"], g[1] + v["n"]
    order = sorted(groups, key=lambda s: list(SUITES).index(s) if s in SUITES else len(SUITES))
    acc = lambda g: f"{g[0]}/{g[1]} ({100 * g[0] / g[1]:.1f} %)" if g and g[1] else "-"
    rows = [[s, str(groups[s]["model"][1]), acc(groups[s]["model"]), acc(groups[s].get("untrained"))]
            for s in order if "model" in groups[s]]
    return ["By suite (the episode's `suite` in meta/episodes):", "",
            *table(["suite", "frames", "CSD student", baseline], rows)]


def line_distance_md(rows: list[dict]) -> list[str]:
    """The student's accuracy by its target's distance to the nearest grid line (csd_eval.by_line_distance)."""
    body = [[f"{b['from']}-{b['to']}", str(b["n"]), f"{b['correct']}/{b['n']} ({100 * b['correct'] / b['n']:.1f} %)"
             if b["n"] else "-"] for b in rows]
    return ["By the target's distance to the nearest grid line (teacher units, 0-1000): a loose placement errs near "
            "the lines, the wrong object anywhere.", "", *table(["distance", "frames", "CSD student"], body)]


def by_step_md(rows: list[dict]) -> list[str]:
    """The student on two-step instructions, before and after the target moves to the second object (csd_eval.by_step)."""
    body = [[f"{b['step']} ({('first', 'second')[b['step'] - 1]} object)", str(b["n"]),
             f"{b['correct']}/{b['n']} ({100 * b['correct'] / b['n']:.1f} %)" if b["n"] else "-",
             f"{b['other_step']} of {b['n'] - b['correct']}"] for b in rows]
    return ["Two-step instructions (\"... and then ...\"), by step: the target is the first object until it is placed, "
            "then the second.", "", *table(["step", "frames", "CSD student", "errors naming the other step's object"],
                                            body)]


def around_switch_md(rows: list[dict]) -> list[str]:
    """The same frames by their offset from the switch (csd_eval.around_switch)."""
    span = lambda b: (f"< {b['to']}" if b["from"] is None else f">= {b['from']}" if b["to"] is None
                      else f"{b['from']} to {b['to'] - 1}")
    body = [[span(b), str(b["n"]), f"{b['correct']}/{b['n']} ({100 * b['correct'] / b['n']:.1f} %)" if b["n"] else "-",
             f"{b['other_step']} of {b['n'] - b['correct']}"] for b in rows]
    return ["The same frames by their offset from the switch (frames; negative: before the first object is placed).",
            "", *table(["frames from the switch", "frames", "CSD student", "errors naming the other step's object"],
                       body)]


def manifest_md(name: str, m: dict, baseline: str) -> list[str]:
    """Scores and per-class accuracy of one manifest, ours beside the paper's ("-" where the paper has none)."""
    paper = PAPER_CSD.get(name, {})
    head = f"{name} manifest: ours {m['n']} frames, {len(m['model']['per_class'])} classes"
    head += f"; paper {paper['model'][1]} frames, {len(paper['per_class'])} classes" if paper else "; not in the paper"
    rows = [[label, *counts(m[k]["correct"], m[k]["n"], 100 * m[k]["micro"], 100 * m[k]["macro"]),
             *(counts(*paper[k]) if paper and not label.startswith("compared") else ["-"] * 3)]
            for k, label in (("untrained", baseline),
                             ("majority", f"majority ({m['majority_label']})"), ("model", "CSD student"))]
    ours, theirs = m["model"]["per_class"], paper.get("per_class", {})
    labels = [*sorted(ours, key=lambda k: -ours[k]["n"]), *(k for k in theirs if k not in ours)]
    classes = [[lab, *(per_class(ours[lab]["n"], ours[lab]["correct"]) if lab in ours else ["-"] * 3),
                *(per_class(*theirs[lab]) if lab in theirs else ["-"] * 3)] for lab in labels]
    return [head, "",
            *table(["model / baseline", "correct", "micro", "macro", "paper: correct", "micro", "macro"], rows),
            *table(["reference label", "samples", "correct", "accuracy", "paper: samples", "correct", "accuracy"],
                   classes), *(by_suite_md(m["per_task"], baseline) if "per_task" in m else []),
            *(line_distance_md(m["by_line_distance"]) if "by_line_distance" in m else []),
            *(by_step_md(m["by_step"]) if "by_step" in m else []),
            *(around_switch_md(m["around_switch"]) if "around_switch" in m else []),
            *(["Prediction distribution (student): " + ", ".join(f"{k} {v}" for k, v in m["model"]["pred_dist"].items()),
               ""] if "pred_dist" in m["model"] else []),
            *([f"Paired (A = CSD student, B = {baseline}): " + ", ".join(f"{k} {v}" for k, v in m["paired"].items()),
               ""] if "paired" in m else [])]


def csd_summary_md(csd: list[tuple[Path, dict]], link) -> list[str]:
    """One row per scored checkpoint: micro / macro on each manifest and the natural majority baseline."""
    names = [n for _, res in csd for n in res["manifests"] if n not in ("natural", "balanced")]
    names = ["natural", "balanced", *dict.fromkeys(names)]
    score = lambda m: f"{pct(m['model']['micro'], 1)} / {pct(m['model']['macro'], 1)}"
    rows = [[code(res["checkpoint"]), str(res.get("dataset", "?")), res.get("layouts", "random"),  # older: random
             *(score(res["manifests"][n]) if n in res["manifests"] else "-" for n in names),
             pct(res['manifests']['natural']['majority']['micro'], 1) if 'natural' in res['manifests'] else '-',
             link(path.with_suffix(".md") if path.with_suffix(".md").is_file() else path)] for path, res in csd]
    return table(["checkpoint", "dataset", "layouts", *(f"{n}: micro / macro %" for n in names),
                  "natural majority %", "file"], rows)


def csd_md(csd: list[tuple[Path, dict]], link) -> list[str]:
    """Every checkpoint's headline row, then its full App. B tables."""
    if not csd:
        return ["CSD diagnostics: not run (`python -m analysis.csd_eval --ckpt csd.ckpt --eval_out results/csd/default`)", ""]
    out = ["Paper: App. B, Qwen3-VL-4B labels on LIBERO episodes 80-99, SmolVLM2-256M after 10,000 CSD steps.", "",
           *csd_summary_md(csd, link)]
    for path, res in csd:
        where = f"{link(path)}; {res.get('dataset', '?')}; teacher {res.get('teacher', '?')}"
        out += [f"#### `{res['checkpoint']}` ({where})", ""]
        for name, m in res["manifests"].items():
            out += manifest_md(name, m, baseline_label(res))
            png = path.parent / f"confusion_{name}.png"
            out += [f"![confusion matrix, {name} manifest]({link(png)})", ""] if png.is_file() else []
    return out


def run_md(res: dict) -> str:
    """A checkpoint's own results.md (csd_eval.score_checkpoint): every manifest's tables, ours beside the paper's."""
    lines = [f"# CSD diagnostics: {res['checkpoint']}", ""]
    for name, m in res["manifests"].items():
        lines += [f"## {name}", "", *manifest_md(name, m, baseline_label(res))]
    return "\n".join(lines)
