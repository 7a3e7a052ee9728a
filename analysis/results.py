"""results/RESULTS.md, results/success.png and the README's headline table, regenerated from results/*.json.

Reads (every input optional: a missing file is a row or line marked "not run"; a malformed one stops the run with
a one-line message naming the file, before anything is written):
    results/sim/<variant>.json        exactly what `sim_eval.py --json` writes (checked by sim.results_format.validate_results).
        The paper's ablation rows (Table 2), after the two anchors, on the default protocol (layouts=libero), each
        evaluated with `python sim_eval.py --ckpt CKPT --json results/sim/<variant>.json` (10 episodes/task, seed 0):
          expert.json      sim_eval.py --policy expert (scripted, privileged state)     upper anchor
          random.json      sim_eval.py --policy random                                  lower anchor
          vanilla.json     lfm.py --init none --no_latent                               SmolVLA-style baseline
          lfm_only.json    lfm.py --init none
          image_only.json  csd.py --image_only --out csd_image_only.ckpt; lfm.py --init csd_image_only.ckpt
          csd_only.json    lfm.py --init csd.ckpt --no_latent
          xsvla.json       csd.py; lfm.py --init csd.ckpt                               the README pipeline
        Beside them the current best run of a row (e.g. vanilla_3h.json); every other run is a study, filed by the
        question it answered: results/studies/<question>/*.json, or results/superseded/<question>/*.json once a
        later protocol or setting replaced it (results/README.md), e.g. superseded/random_layouts/<variant>_random.json,
        the same rows on layouts=random (the suite's first protocol). All of them are in RESULTS.md, after the
        table's rows, sorted by file stem: a row is its stem wherever the file lives.
    results/claims.json               the claim lines, one record per claim (the format: analysis/claims.py)
    results/csd/<name>/results.json   `python -m analysis.csd_eval --ckpt CKPT --eval_out results/csd/<name>` (csd_eval.py), with its
        confusion_{natural,balanced}.png beside it; "default" first.
    results/latent/latent.json        latent_probe.py: probe_accuracy, chance, majority, n_train, n_test
        [, state_only_accuracy, checkpoint, command], with latent.png beside it; results/latent_*/latent.json
        (other checkpoints' probes) join it in one comparison table.
Writes:
    results/RESULTS.md                the tables under a "# Results" title (also printed to stdout)
    results/success.png               success per suite, one row per run on all four suites: rate and 95 % Wilson
                                      interval (PIL)
    results/ablation.json             Table 2's rows at the level of training seeds (ablation_summary): each row's
                                      seeds in results/sim/ (average, suites, commands), mean and 95 % t interval
                                      over seeds, the paper's comparisons tested with the seed as the unit, and
                                      the latent's own test (operator_summary: studies/operators/, one operator's
                                      demonstrations against three, vanilla and LFM only, seeds as the unit)
    README.md                         the text between <!-- results:begin --> and <!-- results:end -->: the paper's
                                      rows (the anchors, Table 2's ablation, HEADLINE, and LONGER's budgets), one
                                      per variant with its seeds pooled (mean, t interval over seeds, each seed's
                                      average, the paper's LIBERO average), the figure and a link to RESULTS.md;
                                      without the markers it is left alone

The results JSON's format (what `sim_eval.py --json` writes) is sim/results_format.py's.

Choices:
- Cells are whole percent "success [lo, hi]", the interval the JSON's Wilson ci95. Avg is the JSON's average (the
  mean of the suites, the paper's "Avg."); its interval is Wilson on the episodes pooled over the suites, the same
  rate whenever every suite has the same number of episodes, as the protocol gives. Steps/episode are pooled too.
- Failures are pooled over the suites, as fractions of the failed episodes: tabletop.failure_reason()'s
  wrong_object / nothing_grasped / dropped, and "other" for the rest (other, timeout, sim_error, nonfinite_state).
- The claim lines (results/claims.json) compare two rows' success and say whether their 95 % intervals overlap;
  where both sides ran the same episodes (file by file: suite, task, episode seed, init state) they add the episodes
  won by one side only and the exact two-sided McNemar p-value on them. Pooled files count as one sample either way, so
  neither figure holds the seed-to-seed spread of training.
- The seed table and results/ablation.json take each training seed as one sample (analysis/seeds.py): the mean
  and t interval over seeds, Welch's test and the exact permutation test over seeds, the smallest difference
  detectable at the pooled seed-to-seed spread; the pooled-episode McNemar test stays as a secondary column.
- Paper numbers (PAPER_LIBERO, csd_report.PAPER_CSD) are LIBERO and Qwen3-VL-4B labels: a different benchmark and teacher.

Run:
    python -m analysis.results                        # results/ -> results/RESULTS.md, results/success.png, README block
    python -m analysis.results --readme ""            # leave the README alone
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import statistics
from dataclasses import dataclass
from pathlib import Path

from analysis import claims, seeds
from analysis.csd_report import code, csd_md, pct, table
from sim.results_format import GRASP_STAGES, NUM, REACHED, check_schema, validate_results, wilson
from xsvla import runtime

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
HEADLINE = {  # file stem -> row label: the anchors, then the paper's ablation order (Table 2), on the default protocol
    "expert": "scripted expert (anchor)", "random": "random policy (anchor)",
    "vanilla": "vanilla: no CSD, w/o LFM", "lfm_only": "LFM only", "image_only": "image-only pretraining + LFM",
    "csd_only": "CSD w/o LFM", "xsvla": "XS-VLA: CSD + LFM"}
LONGER = {"vanilla_3h": "vanilla, --budget 3h", "lfm_only_3h_ema": "LFM only, --budget 3h",
          "xsvla_3h": "XS-VLA, --budget 3h"}  # the README's rows
# beyond the default budget: the best run of a row where a longer budget beat the default one
VARIANTS = {**HEADLINE, **{f"{k}_random": v for k, v in HEADLINE.items()}}  # and the same rows on layouts=random
README_ROWS = {**HEADLINE, **LONGER}
SEED_ROW = re.compile(r"(.+)_s(\d+)")  # <row>_s<N>: training seed N of a row (seed 0 keeps the plain stem)
# The latent's own test (studies/operators/): vanilla and LFM only trained on one operator's and on all three
# operators' demonstrations of the same layouts of one suite, op_<suite>_<1op|3op>_<vanilla|latent>_s<N>
OPERATOR_RUN = re.compile(r"op_([a-z]+)_(1op|3op)_(vanilla|latent)_s(\d+)")
OPERATOR_ARMS = {("1op", "vanilla"): "vanilla, one operator", ("3op", "vanilla"): "vanilla, three operators",
                 ("1op", "latent"): "LFM only, one operator", ("3op", "latent"): "LFM only, three operators"}
CLAIMS_FILE = Path(__file__).resolve().parents[1] / "results" / "claims.json"  # wherever the command runs from
SIM_FOLDERS = ("sim", "studies", "superseded")  # under --results: the sim_eval.py files (results/README.md)
COLUMNS = ("Spatial", "Object", "Goal", "Long")
SUFFIX = {"spatial": "Spatial", "object": "Object", "goal": "Goal", "long": "Long", "10": "Long"}  # tabletop_/libero_
FAILURES = ("wrong_object", "nothing_grasped", "dropped", "other")
ABLATION = ("vanilla", "lfm_only", "image_only", "csd_only", "xsvla")  # Table 2's rows, each on several seeds
COMPARISONS = (("lfm_only", "vanilla", "LFM only vs vanilla"), ("csd_only", "vanilla", "CSD w/o LFM vs vanilla"),
               ("xsvla", "vanilla", "XS-VLA vs vanilla"), ("xsvla", "lfm_only", "XS-VLA vs LFM only (what CSD adds)"),
               ("xsvla", "csd_only", "XS-VLA vs CSD w/o LFM (what LFM adds)"))  # the paper's comparisons (Table 2)
# train_config fields that may differ between the seeds of one row (where a run was written or ran, not what it
# learnt); every other field is the recipe, and a row whose seeds disagree on one is marked
RUN_ONLY = {"seed", "out", "metrics", "command", "init_command", "init", "threads", "num_workers", "device", "dtype",
            "precision", "resume", "step", "diagnose"}
# Paper, LIBERO, success % and steps/episode. Per suite: Table 1 "Main results on LIBERO" (tab:main_results; the
# vanilla row is Vanilla SmolVLA (0.25B)). Avg. and steps: Table 2 "Ablation study on LIBERO" (tab:ablation_libero),
# which gives no per-suite split for the middle three rows and no steps for vanilla ("-").
PAPER_LIBERO = {  # variant: (paper's name, Spatial, Object, Goal, Long, Avg, steps / episode); None = not reported
    "vanilla": ("Vanilla SmolVLA-0.25B", 87.0, 93.0, 88.0, 63.0, 82.8, None),
    "lfm_only": ("XS-VLA w/ LFM only", None, None, None, None, 87.4, 174.51),
    "image_only": ("XS-VLA w/ image-only pretrain", None, None, None, None, 87.0, 173.85),
    "csd_only": ("XS-VLA w/o LFM", None, None, None, None, 88.8, 177.90),
    "xsvla": ("XS-VLA", 93.0, 91.0, 88.0, 89.0, 90.3, 172.54)}


_SCORE = {"n": int, "correct": int, "micro": NUM, "macro": NUM, "per_class": {str: {"n": int, "correct": int}}}
CSD_SCHEMA = {"checkpoint": str, "manifests": {str: {"n": int, "majority_label": str, "model": _SCORE,
                                                      "majority": _SCORE, "untrained": _SCORE}}}
FIG_W, FIG_LABEL_W, FIG_TOP, FIG_ROW_H = 1000, 300, 60, 22  # the figure: width, label column, header, row height
FIG_COLORS = {"anchor": (120, 120, 120), "paper": (228, 26, 28), "other": (55, 126, 184)}  # ColorBrewer Set1


@dataclass
class ResultsConfig:
    results: str = "results"  # input (sim/, studies/, superseded/, csd/, latent/); RESULTS.md, success.png go here
    readme: str = "README.md"  # README whose results block is replaced ("" skips)
    claims: str = ""  # the claim lines ("": this repository's results/claims.json; format: analysis/claims.py)


@dataclass
class Run:
    stem: str  # file stem under results/sim/, studies/ or superseded/
    label: str  # row label
    path: Path | None = None  # None: not run
    d: dict | None = None  # the sim_eval.py results


# ----------------------------------------------------------------------------- reading
def checked(path: Path, check, what: str):
    """The JSON at path, passed through check; either failure is one line naming the file."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: cannot read as JSON ({' '.join(str(e).split())})")
    try:
        check(d)
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise SystemExit(f"{path}: not {what} ({' '.join(str(e).split())})")
    return d


def load_sim(*folders: Path) -> list[Run]:
    """Every *.json under the folders (at any depth), known variants in the table's order (not run where the file is
    missing), then other stems sorted. A row is its file stem wherever the file lives, so a stem is one file."""
    files = {}
    for p in sorted(p for f in folders if f.is_dir() for p in f.rglob("*.json")):
        if p.stem in files:
            raise SystemExit(f"{p}: the row {p.stem} is also {files[p.stem]}; a file stem names one row")
        files[p.stem] = p
    seeds = {k: sorted((s for s in files if (m := SEED_ROW.fullmatch(s)) and m[1] == k), key=lambda s: int(s.rsplit("_s", 1)[1]))
             for k in {**VARIANTS, **LONGER}}
    known = [Run(t, labels[k] + (f", seed {t.rsplit('_s', 1)[1]}" if t != k else ""))
             for labels in (VARIANTS, LONGER) for k in labels for t in [k, *seeds[k]]]
    runs = known + [Run(s, s) for s in sorted(set(files) - {r.stem for r in known})]
    for r in runs:
        if r.stem in files:
            r.path, r.d = files[r.stem], checked(files[r.stem], validate_results, "a sim_eval.py results file")
    return runs


def load_csd(folder: Path) -> list[tuple[Path, dict]]:
    paths = sorted(folder.glob("*/results.json"), key=lambda p: (p.parent.name != "default", p.parent.name))
    return [(p, checked(p, lambda d: check_schema(d, CSD_SCHEMA), "a csd_eval.py results file")) for p in paths]


def load_latents(root: Path) -> list[tuple[Path, dict]]:
    """results/latent/latent.json first (the default policy's), then any results/latent_*/latent.json."""
    paths = sorted(root.glob("latent*/latent.json"), key=lambda p: (p.parent.name != "latent", p.parent.name))
    schema = {"probe_accuracy": NUM, "chance": NUM}
    return [(p, checked(p, lambda d: check_schema(d, schema), "a latent_probe.py results file")) for p in paths]


# ----------------------------------------------------------------------------- numbers
def columns(d: dict) -> dict[str, dict]:
    """"Spatial" / ... -> that suite's summary."""
    return {SUFFIX[s.rsplit("_", 1)[-1]]: v for s, v in d["suites"].items() if s.rsplit("_", 1)[-1] in SUFFIX}


def tally(d: dict, col: str) -> tuple[int, int] | None:
    """(successes, episodes) of one column of a file ("Avg": all four suites), None where the file lacks it."""
    cols = columns(d)
    if (len(cols) != len(COLUMNS)) if col == "Avg" else (col not in cols):
        return None
    eps = [ep for c, s in cols.items() if col in ("Avg", c) for t in s["tasks"] for ep in t["results"]]
    return sum(bool(ep["success"]) for ep in eps), len(eps)


def rates(d: dict) -> dict[str, tuple[float, float, float]]:
    """Column -> (success, lo, hi) for the suites present and "Avg" when all four are."""
    cols = columns(d)
    out = {c: (s["success"], *s["ci95"]) for c, s in cols.items()}
    if len(cols) == len(COLUMNS):
        out["Avg"] = (d["average"], *wilson(*tally(d, "Avg")))
    return out


def steps_per_episode(d: dict) -> float:
    n = sum(s["episodes"] for s in d["suites"].values())
    return sum(s["steps_per_episode"] * s["episodes"] for s in d["suites"].values()) / max(n, 1)


def failure_counts(d: dict) -> dict[str, int]:
    c = dict.fromkeys(FAILURES, 0)
    for s in d["suites"].values():
        for reason, n in s["failures"].items():
            c[reason if reason in c else "other"] += n
    return c


def failure_fractions(d: dict) -> dict[str, float]:
    c = failure_counts(d)
    return {k: v / max(sum(c.values()), 1) for k, v in c.items()}


def cell(r: tuple[float, float, float] | None) -> str:
    return "not run" if r is None else f"{pct(r[0])} [{pct(r[1])}, {pct(r[2])}]"


def training(d: dict) -> str:
    """The training budget of a row, from the checkpoint's recorded lfm.py train_config."""
    ckpt = d["config"]["checkpoint"]
    if ckpt is None:
        return f"none (--policy {d['config']['eval'].get('policy', '?')})"
    if ckpt.get("lerobot"):  # analysis/peer_eval.py: a LeRobot checkpoint and its train_config.json
        peer, tc = ckpt["lerobot"], ckpt["lerobot"].get("train_config") or {}
        return (f"lerobot-train {peer['version']}, {peer['policy']}, {tc.get('steps')} steps, "
                f"batch {tc.get('batch_size')}, seed {tc.get('seed')}")
    tc = ckpt.get("train_config")
    if not tc:
        return f"not recorded in {ckpt.get('path')}"
    steps, done = tc.get("steps"), tc.get("step", tc.get("steps"))
    hold = tc.get("holdout_frac", 0.1)
    planned = tc.get("stop_after") and tc.get("stop_after") == done
    stopped = "stopped by --stop_after" if planned else "a save before its end"
    vlm = (ckpt.get("model_config") or {}).get("vlm")  # a named geometry (--vlm tiny64) when it is not the init
    init = f"init {tc.get('init')}" + (f" (vlm {vlm})" if vlm not in (None, "tiny", tc.get("init")) else "")
    parts = [f"preset {tc.get('preset')}", init, f"data {tc.get('dataset')}"
             + ("" if hold == 0.1 else f" (holdout_frac {hold})"), "no latent" if tc.get("no_latent") else "latent",
             f"{done} steps" + (f" of {steps} ({stopped})" if done != steps else ""),
             f"batch {tc.get('batch_size')}" + (f" x {tc['world_size']} ranks" if tc.get("world_size", 1) > 1 else ""),
             f"seed {tc.get('seed')}", *([f"random shift {tc['random_shift']} px"] if tc.get("random_shift") else [])]
    return ", ".join(parts + ([f"budget {tc['budget']}"] if tc.get("budget") else []))


# ----------------------------------------------------------------------------- markdown
def ablation_md(runs: list[Run]) -> list[str]:
    rows = []
    for r in runs:
        if r.d is None:
            rows.append([r.label, "", "not run", *[""] * 6])
            continue
        rt = rates(r.d)
        eps = sum(s["episodes"] for s in r.d["suites"].values())
        rows.append([r.label, r.d["layouts"], *(cell(rt.get(c)) for c in (*COLUMNS, "Avg")),
                     f"{steps_per_episode(r.d):.1f}", str(eps)])
    return table(["variant", "layouts", *COLUMNS, "Avg", "steps / episode", "episodes"], rows)


def readme_key(stem: str) -> tuple[str, int] | None:
    """(README row, training seed) of a file stem: the row's own stem is seed 0, <row>_s<N> seed N; None otherwise."""
    m = SEED_ROW.fullmatch(stem)
    return (stem, 0) if stem in README_ROWS else (m[1], int(m[2])) if m and m[1] in README_ROWS else None


def seed_rows_md(runs: list[Run]) -> list[str]:
    """The README's table: one row per variant (and protocol), its training seeds pooled: the mean over seeds of each
    suite's and of the average success, the 95 % t interval of the average over seeds (analysis/seeds.py; none below
    two seeds), each seed's average, and the paper's LIBERO average beside it."""
    groups: dict[tuple[str, str], dict[int, Run]] = {}
    for r in runs:
        key = readme_key(r.stem) if r.d else None
        if key:
            groups.setdefault((key[0], r.d["layouts"]), {})[key[1]] = r
    pc = lambda v: f"{100 * v:.1f}"
    rows = []
    for k, label in README_ROWS.items():
        found = [(lay, dict(sorted(g.items()))) for (kk, lay), g in groups.items() if kk == k]
        if not found and k in HEADLINE:
            rows.append([label, "not run", *[""] * 8])
        for lay, g in found:
            rs, avgs = [rates(r.d) for r in g.values()], [r.d["average"] for r in g.values()]
            suite = lambda c: statistics.fmean(rt[c][0] for rt in rs) if all(c in rt for rt in rs) else None
            iv = seeds.interval(avgs)
            anchor = k in ("expert", "random")
            rows.append([label + ("" if lay == "libero" else f" (layouts {lay})"),
                         "-" if anchor else ", ".join(map(str, g)),
                         *("-" if suite(c) is None else pct(suite(c)) for c in COLUMNS), pc(statistics.fmean(avgs)),
                         f"[{pc(iv[1])}, {pc(iv[2])}]" if iv else "-",
                         "-" if anchor else ", ".join(pc(a) for a in avgs),
                         f"{PAPER_LIBERO[k][5]:.1f}" if k in PAPER_LIBERO else "-"])
    return table(["variant", "training seeds", *COLUMNS, "Avg", "95 % interval over seeds", "Avg per seed",
                  "paper (LIBERO) Avg"], rows)


def failures_md(runs: list[Run]) -> list[str]:
    rows = []
    for r in (r for r in runs if r.d):
        c, f = failure_counts(r.d), failure_fractions(r.d)
        eps = sum(s["episodes"] for s in r.d["suites"].values())
        rows.append([r.label, f"{sum(c.values())} / {eps}", *(f"{pct(f[k])} % ({c[k]})" for k in FAILURES)])
    return table(["variant", "failed / episodes", "wrong object grasped", "nothing grasped", "dropped", "other"], rows)


def approach_md(runs: list[Run]) -> list[str]:
    """Where the gripper went first (analysis/approach_eval.py's tabletop records), for the rows that recorded it."""
    rows = []
    for r in (r for r in runs if r.d and all(s.get("approach") for s in r.d["suites"].values())):
        a = [s["approach"] for s in r.d["suites"].values()]
        n = sum(x[k] for x in a for k in REACHED)
        cms = [ep["target_cm"] for s in r.d["suites"].values() for t in s["tasks"] for ep in t["results"]
               if ep.get("target_cm") is not None]
        med = f"{statistics.median(cms):.1f}" if cms else "n/a"
        rows.append([r.label, *(f"{pct(sum(x[k] for x in a) / n)} %" for k in REACHED), med])
    if not rows:
        return ["No results file records the approach analysis yet (python -m analysis.approach_eval records it).", ""]
    return [*table(["variant", "reached the named object first", "reached another object first", "reached none",
                    "median closest approach to the named object (cm)"], rows),
            "The same first column per suite, for the rows that ran all four (Goal keeps one layout for every "
            "episode, up to 1.5 cm of jitter per axis; the other suites draw a new layout each time):", "",
            *approach_by_suite_md(runs)]


def approach_by_suite_md(runs: list[Run]) -> list[str]:
    """Reached the named object first, % per suite: the rows that ran all four suites and recorded the approach."""
    rows = []
    for r in (r for r in runs if r.d and all(s.get("approach") for s in r.d["suites"].values())):
        cols = columns(r.d)
        if len(cols) == len(COLUMNS):
            a = {c: s["approach"] for c, s in cols.items()}
            rows.append([r.label, *(f"{pct(a[c]['target'] / sum(a[c][k] for k in REACHED))} %" for c in COLUMNS)])
    return table(["variant", *COLUMNS], rows)


def grasp_md(runs: list[Run]) -> list[str]:
    """How far the grasp of the named object got (pick tasks), for the rows that recorded it."""
    rows = []
    for r in (r for r in runs if r.d and any((s.get("approach") or {}).get("grasp") for s in r.d["suites"].values())):
        eps = [ep for s in r.d["suites"].values() for t in s["tasks"] for ep in t["results"] if ep.get("grasp")]
        low = [ep["low_cm"] for ep in eps if ep.get("low_cm") is not None]
        share = lambda k: f"{pct(k / len(eps))} %"
        let_go = share(sum(ep["grasp"] == "pinched" and ep["let_go"] for ep in eps)) \
            if all("let_go" in ep for ep in eps) else "not recorded"
        stages = [share(sum(ep["grasp"] == k for ep in eps)) for k in GRASP_STAGES]  # ... pinched, lifted
        pinch = [ep["pinch_cm"] for ep in eps if ep.get("pinch_cm") is not None]
        rows.append([r.label, str(len(eps)), *stages[:-1], let_go, stages[-1],
                     f"{statistics.median(low):.1f}" if low else "n/a",
                     "not recorded" if not any("pinch_cm" in ep for ep in eps)
                     else f"{statistics.median(pinch):.1f} ({len(pinch)})" if pinch else "n/a"])
    if not rows:
        return ["No results file records the grasp stages yet (python -m analysis.approach_eval records them).", ""]
    return table(["variant", "pick episodes", "never lowered over it", "lowered, never closed there",
                  "closed there, not pinched", "pinched, not lifted", "of which let go first", "lifted",
                  "median lowest eef height over it (cm)",
                  "median offset from its center at the first pinch (cm; episodes)"], rows)


def paper_md() -> list[str]:
    fmt = lambda v, f="{:.1f}": "-" if v is None else f.format(v)
    rows = [[VARIANTS[k], v[0], *(fmt(x) for x in v[1:6]), fmt(v[6], "{:.2f}")] for k, v in PAPER_LIBERO.items()]
    return table(["variant", "paper's name", *COLUMNS, "Avg", "steps / episode"], rows)


def claim_side(files: dict[str, dict], side: str | tuple[str, ...], col: str) -> tuple[str, tuple | None, str]:
    """One side of a claim: its name, (success, lo, hi) and how it is printed. A tuple of stems is pooled: the
    episodes of every file added up (several evaluation seeds of one policy), the interval Wilson on the sum."""
    if isinstance(side, str):
        r = rates(files[side]).get(col) if side in files else None
        return side, r, cell(r)
    counts = [tally(files[s], col) if s in files else None for s in side]
    if None in counts:
        return f"({' + '.join(side)})", None, cell(None)
    k, n = map(sum, zip(*counts))
    r = (k / n, *wilson(k, n))
    return f"({' + '.join(side)})", r, f"{cell(r)} ({k} of {n})"


def outcomes(files: dict[str, dict], side: str | tuple[str, ...], col: str) -> dict | None:
    """Each episode's success keyed by (file's place in the side, suite, task, episode seed, init state), to pair two
    sides evaluated on the same episodes; None where a file is missing."""
    stems = (side,) if isinstance(side, str) else side
    if any(s not in files for s in stems):
        return None
    return {(i, c, t["task_id"], ep["seed"], ep["init_state"]): bool(ep["success"]) for i, s in enumerate(stems)
            for c, v in columns(files[s]).items() if col in ("Avg", c) for t in v["tasks"] for ep in t["results"]}


def mcnemar(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value: the discordant pairs b, c against Binomial(b + c, 1/2)."""
    n = b + c
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2 ** n) if n else 1.0


def row_seeds(runs: list[Run], row: str) -> list[tuple[int, Run]]:
    """(training seed, run) of one ablation row: its files under results/sim/ (seed 0 the plain stem, seed N
    <row>_s<N>), sorted by seed; a file whose checkpoint trained with another seed than its stem says stops the run."""
    out = []
    for r in runs:
        key = readme_key(r.stem)
        if r.d is None or r.path.parent.name != "sim" or not key or key[0] != row:
            continue
        seed, ckpt = key[1], r.d["config"]["checkpoint"]
        trained = ckpt["train_config"].get("seed") if ckpt else None
        if trained != seed:
            raise SystemExit(f"{r.path}: its stem names training seed {seed}, its checkpoint trained with {trained}")
        out.append((seed, r))
    return sorted(out, key=lambda x: x[0])


def recipe(d: dict) -> dict:
    """What a run's stage 2 learnt from: its train_config less RUN_ONLY, and whether it started from a CSD student."""
    tc = d["config"]["checkpoint"]["train_config"]
    return {**{k: v for k, v in tc.items() if k not in RUN_ONLY}, "from_student": tc.get("init", "none") != "none"}


def ablation_summary(runs: list[Run]) -> dict:
    """results/ablation.json: per row its seeds (average, suites, commands), mean and 95 % t interval over seeds;
    per comparison of the paper the difference of means with tests whose unit is the seed (analysis/seeds.py),
    and the pooled episodes as a secondary figure."""
    rows, values, stems = {}, {}, {}
    for row in ABLATION:
        found = row_seeds(runs, row)
        values[row], stems[row] = [r.d["average"] for _, r in found], {s: r.stem for s, r in found}
        recipes = [recipe(r.d) for _, r in found]
        common = set.intersection(*(set(rc) for rc in recipes)) if recipes else set()  # a field a file predates
        differ = sorted(k for k in common if any(rc[k] != recipes[0][k] for rc in recipes))  # or outlived: not compared
        iv = seeds.interval(values[row])
        rows[row] = {
            "label": HEADLINE[row], "n_seeds": len(found), "mean": statistics.fmean(values[row]) if found else None,
            "sd": statistics.stdev(values[row]) if len(found) > 1 else None, "ci95": list(iv[1:]) if iv else None,
            "recipe_differs_in": differ,
            "seeds": [{"seed": s, "file": r.path.as_posix(), "average": r.d["average"],
                       "suites": {c: v[0] for c, v in rates(r.d).items() if c != "Avg"},
                       "precision": tc.get("precision"),
                       "commands": [c for c in (tc.get("init_command"), tc.get("command"), r.d["config"]["command"])
                                    if c]}
                      for s, r in found for tc in [r.d["config"]["checkpoint"]["train_config"]]]}
    sd = seeds.pooled_sd(list(values.values()))
    files = {r.stem: r.d for r in runs if r.d}
    comparisons = []
    for a, b, what in COMPARISONS:
        va, vb = values[a], values[b]
        rec = {"a": a, "b": b, "measures": what, "paper_points": round(PAPER_LIBERO[a][5] - PAPER_LIBERO[b][5], 1),
               "n_a": len(va), "n_b": len(vb),
               "points": 100 * (statistics.fmean(va) - statistics.fmean(vb)) if va and vb else None,
               "welch_p": seeds.welch_p(va, vb), "permutation_p": seeds.permutation_p(va, vb),
               "permutation_floor": seeds.permutation_floor(len(va), len(vb)) if va and vb else None,
               "detectable_points": None, "detectable_points_3_seeds": None, "pooled_episodes": None}
        if sd:
            d = seeds.detectable(sd, len(va), len(vb)) if va and vb else None
            rec["detectable_points"] = 100 * d if d else None
            rec["detectable_points_3_seeds"] = 100 * seeds.detectable(sd, 3, 3)
        shared = sorted(stems[a].keys() & stems[b].keys())
        if shared:  # the same seeds on both sides, each pair on the same episodes: McNemar over all of them
            oa = outcomes(files, tuple(stems[a][s] for s in shared), "Avg")
            ob = outcomes(files, tuple(stems[b][s] for s in shared), "Avg")
            if oa and oa.keys() == ob.keys():
                only_a, only_b = sum(oa[k] and not ob[k] for k in oa), sum(ob[k] and not oa[k] for k in oa)
                rec["pooled_episodes"] = {"seeds": shared, "episodes": len(oa), "a_successes": sum(oa.values()),
                                          "b_successes": sum(ob.values()), "mcnemar_p": mcnemar(only_a, only_b)}
        comparisons.append(rec)
    return {"unit": "training seed (both stages' --seed); a sample is one seed's average over its 400 episodes",
            "seed_sd_pooled": sd, "alpha": seeds.ALPHA, "power": seeds.POWER, "rows": rows,
            "comparisons": comparisons, "operator_test": operator_summary(runs)}


def seeds_md(summary: dict) -> list[str]:
    """RESULTS.md's seed-level table and tests (the same figures as results/ablation.json)."""
    pc = lambda v: "-" if v is None else f"{100 * v:.1f}"
    pv = lambda v: "-" if v is None else f"{v:.2g}"
    rows = [[r["label"], str(r["n_seeds"]), ", ".join(f"{100 * s['average']:.1f}" for s in r["seeds"]) or "not run",
             pc(r["mean"]), f"[{pc(r['ci95'][0])}, {pc(r['ci95'][1])}]" if r["ci95"] else "-",
             ", ".join(r["recipe_differs_in"]) or "-"] for r in summary["rows"].values()]
    tests = [[c["measures"], f"{c['n_a']} vs {c['n_b']}", "-" if c["points"] is None else f"{c['points']:+.1f}",
              pv(c["welch_p"]), f"{pv(c['permutation_p'])} (floor {pv(c['permutation_floor'])})",
              *("-" if v is None else "> 100" if v > 100 else f"{v:.0f}"
                for v in (c["detectable_points"], c["detectable_points_3_seeds"])),
              f"{c['paper_points']:+.1f}",
              "-" if not c["pooled_episodes"] else f"{c['pooled_episodes']['a_successes']} vs "
              f"{c['pooled_episodes']['b_successes']} of {c['pooled_episodes']['episodes']}, McNemar p = "
              f"{c['pooled_episodes']['mcnemar_p']:.2g}"] for c in summary["comparisons"]]
    sd = summary["seed_sd_pooled"]
    return [*table(["row (results/sim/)", "seeds", "average % per seed", "mean %", "95 % interval over seeds",
                    "recipe differs between seeds in"], rows),
            f"Seed-to-seed standard deviation, pooled over the rows with two or more seeds: "
            f"{'-' if sd is None else f'{100 * sd:.1f} points'}. Tests take the seed as the unit (analysis/seeds.py); "
            "the pooled-episode McNemar test, last column, measures evaluation noise only.", "",
            *table(["comparison", "seeds", "difference (points)", "Welch p", "exact permutation p",
                    "detectable at these seeds", "detectable at 3 + 3 seeds", "paper (LIBERO)",
                    "pooled episodes (secondary)"], tests)]


def operator_summary(runs: list[Run]) -> dict | None:
    """The latent's own test, which the paper argues (Sec. 3.2: the latent absorbs the demonstrators' differences)
    and never runs: each arm's success per training seed, and with the seed as the unit what three operators cost
    each variant (one operator minus three, per seed) and how much of vanilla's cost the latent removes. None
    before any run; a second suite in the files stops the run (the arms must share the episodes)."""
    cells, suites = {}, set()
    for r in runs:
        m = OPERATOR_RUN.fullmatch(r.stem)
        if r.d is None or not m:
            continue
        suites.add(m[1])
        cells.setdefault((m[2], m[3]), {})[int(m[4])] = (r.d["average"], r.path.as_posix())
    if not cells:
        return None
    if len(suites) > 1:
        raise SystemExit(f"results: operator-test runs on several suites ({', '.join(sorted(suites))}); one suite a test")
    arms = {}
    for key, label in OPERATOR_ARMS.items():
        found = dict(sorted(cells.get(key, {}).items()))
        vals = [v for v, _ in found.values()]
        iv = seeds.interval(vals)
        arms[f"{key[0]}_{key[1]}"] = {"label": label, "seeds": {s: {"success": v, "file": f} for s, (v, f) in found.items()},
                                      "mean": statistics.fmean(vals) if vals else None, "ci95": list(iv[1:]) if iv else None}

    def cost(variant: str) -> dict[int, float]:  # per seed: one operator's success minus three operators'
        one, three = cells.get(("1op", variant), {}), cells.get(("3op", variant), {})
        return {s: one[s][0] - three[s][0] for s in sorted(one.keys() & three.keys())}

    costs = {v: cost(v) for v in ("vanilla", "latent")}
    cv, cl = list(costs["vanilla"].values()), list(costs["latent"].values())
    v3 = [v for v, _ in cells.get(("3op", "vanilla"), {}).values()]
    l3 = [v for v, _ in cells.get(("3op", "latent"), {}).values()]
    test = lambda a, b: {"points": 100 * (statistics.fmean(a) - statistics.fmean(b)) if a and b else None,
                         "n": [len(a), len(b)], "welch_p": seeds.welch_p(a, b), "permutation_p": seeds.permutation_p(a, b)}
    return {"suite": suites.pop(), "unit": "training seed; a sample is one seed's success over the suite's episodes",
            "arms": arms,
            "cost_of_three_operators": {v: {"per_seed": c, "mean_points": 100 * statistics.fmean(c.values()) if c else None}
                                        for v, c in costs.items()},
            "cost_removed_by_the_latent": test(cv, cl),  # vanilla's cost minus the latent's, seeds as samples
            "latent_vs_vanilla_three_operators": test(l3, v3)}


def n_seeds(per_seed) -> str:
    """'1 seed', '3 seeds': the count of training seeds a mean rests on."""
    return f"{len(per_seed)} seed" + ("" if len(per_seed) == 1 else "s")


def operators_md(summary: dict | None) -> list[str]:
    """RESULTS.md's table of the latent's own test (the figures of results/ablation.json's operator_test)."""
    if not summary:
        return ["Not run yet (results/studies/operators/, op_<suite>_<1op|3op>_<vanilla|latent>_s<N>).", ""]
    pc = lambda v: "-" if v is None else f"{100 * v:.1f}"
    pv = lambda v: "-" if v is None else f"{v:.2g}"
    rows = [[a["label"], ", ".join(map(str, a["seeds"])) or "not run",
             ", ".join(pc(x["success"]) for x in a["seeds"].values()) or "-", pc(a["mean"]),
             f"[{pc(a['ci95'][0])}, {pc(a['ci95'][1])}]" if a["ci95"] else "-"] for a in summary["arms"].values()]
    pt = lambda v: "-" if v is None else f"{v:+.1f}"
    cost, removed, vs = (summary["cost_of_three_operators"], summary["cost_removed_by_the_latent"],
                         summary["latent_vs_vanilla_three_operators"])
    return [f"Suite {summary['suite']}: one operator's demonstrations against all three operators' on the same layouts. "
            "The paper's argument predicts that three operators cost vanilla success and that the latent removes much "
            "of that cost. Tests take the training seed as the unit.", "",
            *table(["arm", "training seeds", "success % per seed", "mean %", "95 % interval over seeds"], rows),
            f"What three operators cost (one operator minus three, mean over the seeds with both): vanilla "
            f"{pt(cost['vanilla']['mean_points'])} points ({n_seeds(cost['vanilla']['per_seed'])}), LFM only "
            f"{pt(cost['latent']['mean_points'])} ({n_seeds(cost['latent']['per_seed'])}). The latent removes "
            f"{pt(removed['points'])} points of it (Welch p {pv(removed['welch_p'])}, exact permutation p "
            f"{pv(removed['permutation_p'])}); on three operators LFM only against vanilla {pt(vs['points'])} points "
            f"(Welch p {pv(vs['welch_p'])}, permutation p {pv(vs['permutation_p'])}).", ""]


def load_claims(path: Path) -> list[claims.Claim]:
    """The claims file (analysis/claims.py's format); a malformed one is one line naming it."""
    return claims.parse(checked(path, lambda d: claims.parse(d, PAPER_LIBERO), "a claims file"), PAPER_LIBERO)


def claims_md(runs: list[Run], claim_list) -> list[str]:
    """One line per claims.Claim, then which rows meet the project's bar."""
    files = {r.stem: r.d for r in runs if r.d}
    lines = []
    for c in claim_list:
        a, b, what, col, pair = c.a, c.b, c.measures, c.column, c.paper
        paper = (f"paper, LIBERO: {PAPER_LIBERO[pair[0]][5] - PAPER_LIBERO[pair[1]][5]:+.1f} average" if pair
                 else "not measured in the paper")
        (na, ra, ca), (nb, rb, cb) = claim_side(files, a, col), claim_side(files, b, col)
        if ra is None or rb is None:
            lines.append(f"- {what} ({na} - {nb}): not run ({paper})")
            continue
        (pa, la, ha), (pb, lb, hb) = ra, rb
        overlap = "intervals overlap" if la <= hb and lb <= ha else "intervals disjoint"
        where = "average" if col == "Avg" else col
        oa, ob = outcomes(files, a, col), outcomes(files, b, col)
        if oa and oa.keys() == ob.keys():  # the same episodes: the discordant pairs say more than two intervals
            only_a, only_b = sum(oa[k] and not ob[k] for k in oa), sum(ob[k] and not oa[k] for k in oa)
            overlap += f"; paired: {only_a} vs {only_b} episodes won by one side only, McNemar p = " \
                       f"{mcnemar(only_a, only_b):.2g}"
        lines.append(f"- {what} ({na} - {nb}): {100 * (pa - pb):+.1f} points {where}, "
                     f"{ca} vs {cb}, {overlap} ({paper})")
    bar = [r.stem for r in runs if r.d and r.d["config"]["checkpoint"] and "Avg" in rates(r.d)
           and rates(r.d)["Avg"][0] >= 0.8 and min(v[0] for v in rates(r.d).values()) >= 0.6]
    return [*lines, f"- the project's bar (average >= 80 %, every suite >= 60 %): met by {', '.join(bar) or 'no row'}", ""]


def latent_md(latents: list[tuple[Path, dict]], link) -> list[str]:
    if not latents:
        return ["Latent probe: not run (`python -m analysis.latent_probe` writes results/latent/latent.json)", ""]
    out = latent_detail_md(*latents[0], link)
    if len(latents) > 1:  # every probed checkpoint side by side
        num = lambda d, k, f: f(d[k]) if isinstance(d.get(k), (int, float)) and not isinstance(d[k], bool) else "-"
        rows = [[checkpoint_name(d), num(d, "kl", lambda v: f"{v:.3f}"), num(d, "active_dims", str),
                 num(d, "probe_accuracy", lambda v: pct(v, 1) + " %"),
                 num(d, "state_only_accuracy", lambda v: pct(v, 1) + " %"),
                 num(d, "actions_only_accuracy", lambda v: pct(v, 1) + " %"),
                 num(d, "untrained_encoder_accuracy", lambda v: pct(v, 1) + " %"), probed_episodes(d),
                 num(d, "seed", str), link(p)] for p, d in latents]
        out += table(["checkpoint", "KL (nats)", "active dims", "probe on mu", "state alone", "action chunk alone",
                      "untrained encoder", "episodes probed", "probe seed", "file"], rows)
    return out


def probed_episodes(d: dict) -> str:
    """latent_probe.py's split: the episodes lfm.py held out, all of them (seen in training) where none were, or
    all of another recording's."""
    what = {"heldout": "held-out", "train": "training (none held out)",
            "other": "another recording (none trained on)"}.get(d.get("split"), "-")
    return what + (f", {Path(d['dataset']).name}" if isinstance(d.get("dataset"), str) else "")


def checkpoint_name(d: dict) -> str:
    ck = d.get("checkpoint")
    return Path(ck["path"]).name if isinstance(ck, dict) and "path" in ck else str(ck) if ck else "?"


def latent_detail_md(path: Path, d: dict, link) -> list[str]:
    has = lambda k: isinstance(d.get(k), (int, float)) and not isinstance(d.get(k), bool)
    line = (f"Linear probe predicting the operator style from the CVAE posterior means: held-out accuracy "
            f"**{pct(d['probe_accuracy'], 1)} %** against chance {pct(d['chance'], 1)} %")
    bal = d.get("balanced_accuracy")
    if isinstance(bal, dict) and isinstance(bal.get("mu"), (int, float)):
        line += f" (balanced over the styles {pct(bal['mu'], 1)} %)"
    line += "".join(f", {what} {pct(d[k], 1)} %" for k, what in (("majority", "majority class"),
        ("state_only_accuracy", "the same probe on the state alone"),
        ("actions_only_accuracy", "on the action chunk alone")) if has(k))
    sizes = ", ".join(f"{k} {d[k]}" for k in ("n_train", "n_test") if has(k))
    out = [line + (f" ({sizes})" if sizes else "") + f"; {link(path)}.", ""]
    ck = d.get("checkpoint")
    ck = f"`{checkpoint_name(d)}`" + (f" at step {ck.get('step', '?')} (kl_weight {ck.get('kl_weight', '?')})"
                                      if isinstance(ck, dict) and "path" in ck else "")
    source = [f"checkpoint {ck}" if "checkpoint" in d else "", f"command {code(d['command'])}"
              if "command" in d else ""]
    out += [f"Source: {', '.join(x for x in source if x)}.", ""] if any(source) else []
    png = path.parent / "latent.png"
    return out + ([f"![latent means, 2-D projection by operator]({link(png)})", ""] if png.is_file() else [])


def provenance_md(runs: list[Run], link) -> list[str]:
    rows = []
    for r in runs:
        if r.d is None:
            rows.append([r.label, "not run", "", "", ""])
            continue
        ev = r.d["config"]["eval"]
        command = code(r.d["config"]["command"]) + f" ({ev.get('episodes_per_task')} ep/task, seed {ev.get('seed')})"
        rows.append([r.label, link(r.path), command, training(r.d), f"{r.d['timing'].get('wall_s', 0) / 60:.1f} min"])
    return table(["variant", "file", "evaluation command", "training (lfm.py train_config)", "eval wall time"], rows)


def four_suites(r: Run) -> bool:
    """A run on all four tabletop suites (or a paper row not run yet): the README's tables and the figure."""
    return r.d is None or len(columns(r.d)) == len(COLUMNS)


def readme_row(stem: str) -> bool:
    """A row of the README's table: the anchors, the paper's ablation rows, the longer budgets, and their seeds."""
    return readme_key(stem) is not None


def readme_md(runs, results_dir: Path, base: Path) -> str:
    """The README's one table: the paper's rows (the anchors and Table 2's ablation, 10 episodes per task on all
    four suites), the figure, and where the rest is; links relative to base (the README's folder)."""
    link = lambda p: Path(os.path.relpath(p, base)).as_posix()
    shown = [r for r in runs if readme_row(r.stem) and four_suites(r)]
    rest = sum(r.d is not None for r in runs) - sum(r.d is not None for r in shown)
    return "\n".join([
        f"<!-- generated by `python -m analysis.results` from {results_dir.as_posix()}/; edit the JSON, not this text -->", "",
        "Success % on the embedded tabletop suites, 400 episodes (10 per task) per training seed on the default "
        "protocol (layouts libero: one scene per task, perturbed), each suite's and the average's mean over a row's "
        "seeds; the paper's column is its LIBERO average (Table 2: a different benchmark, model scale and teacher). "
        "Each seed's own row with Wilson intervals, and the tests between rows: RESULTS.md.", "",
        *seed_rows_md(shown),
        f"![success per suite and variant]({link(results_dir / 'success.png')})", "",
        f"Every table (failure reasons, approach and grasp analysis, the claims, App. B's CSD diagnostics, the latent "
        f"probe, how each row was produced) and {rest} more run{'s' * (rest != 1)}: "
        f"[results/RESULTS.md]({link(results_dir / 'RESULTS.md')}).", ""])


def render(runs, csd, latent, results_dir: Path, base: Path, claim_list=(), summary=None) -> str:
    """results/RESULTS.md: every table, the claim lines those of claim_list; links relative to base (the folder of
    the file it goes into)."""
    link = lambda p: Path(os.path.relpath(p, base)).as_posix()
    summary = summary or ablation_summary(runs)
    return "\n".join([
        f"<!-- generated by `python -m analysis.results` from {results_dir.as_posix()}/; edit the JSON, not this text -->", "",
        "### Closed-loop success on the embedded tabletop suites", "",
        "Success % [95 % Wilson interval]; 10 episodes per task unless the episodes column says otherwise.", "",
        *ablation_md(runs),
        f"![success per suite and variant]({link(results_dir / 'success.png')})", "",
        "### Why episodes fail (fractions of the failed episodes, all suites pooled)", "", *failures_md(runs),
        "### Where the gripper went first (grounding: was the named object the first one approached?)", "",
        "An object counts as reached when the gripper is within 3 cm of its center horizontally (7 cm for push "
        "tasks) and lowered below pregrasp height; the closest approach is measured while lowered.", "",
        *approach_md(runs),
        "How far the grasp of the named object (the first sub-task's) got, in the pick tasks (all but push): lowered "
        "within 3 cm of it, the gripper commanded closed there, both fingers on its sides (fingers closed on its top "
        "face touch it too and do not count), lifted 2.5 cm; \"let go first\": the gripper was commanded open "
        "while it pinched the object, before ever lifting it. The expert grasps with the eef 5 cm above the "
        "object's base, centred on it; the offset at the first pinch is the eef's horizontal distance from the "
        "object's center (files written since it was recorded).", "", *grasp_md(runs),
        "### Paper, LIBERO — a different benchmark (Tables 1 and 2)", "", *paper_md(),
        "### The ablation at the level of training seeds", "", *seeds_md(summary),
        "### The latent's own test: one operator against three", "", *operators_md(summary.get("operator_test")),
        "### Claims, embedded suite against the paper", "", *claims_md(runs, claim_list),
        "### CSD diagnostics (App. B) beside the paper's", "", *csd_md(csd, link),
        "### Latent analysis (not in the paper)", "", *latent_md(latent, link),
        "### How each row was produced", "", *provenance_md(runs, link)])


# ----------------------------------------------------------------------------- figure
def figure_xy(row: int, col: int, value: float) -> tuple[float, float]:
    """Pixel of `value` (0-1) in panel `col` (the suites, then Avg) of the figure's row `row`."""
    pw = (FIG_W - FIG_LABEL_W) / (len(COLUMNS) + 1)
    return FIG_LABEL_W + col * pw + 20 + value * (pw - 40), FIG_TOP + (row + 0.5) * FIG_ROW_H


def success_png(runs: list[Run], path: Path):
    """One row per run on all four suites, one panel per suite and Avg: the success rate as a dot, its 95 % Wilson
    interval as a line. Anchors grey, the paper's ablation rows red, the other runs blue."""
    from PIL import Image, ImageDraw, ImageFont
    font = ImageFont.load_default(size=14)
    ran = [r for r in runs if r.d and four_suites(r)]
    height = FIG_TOP + FIG_ROW_H * max(len(ran), 1) + 40
    img = Image.new("RGB", (FIG_W, height), "white")
    d = ImageDraw.Draw(img)
    d.text((FIG_W / 2, 10), "Success per suite, runs on all four suites (dot: success; line: 95 % Wilson interval)",
           fill="black", font=font, anchor="mt")
    bottom = FIG_TOP + FIG_ROW_H * max(len(ran), 1)
    for i in range(0, len(ran), 2):  # alternate rows shaded, to follow a row across the panels
        d.rectangle((0, FIG_TOP + i * FIG_ROW_H, FIG_W, FIG_TOP + (i + 1) * FIG_ROW_H), fill=(244, 244, 244))
    for col, name in enumerate((*COLUMNS, "Avg")):
        d.text(((figure_xy(0, col, 0)[0] + figure_xy(0, col, 1)[0]) / 2, FIG_TOP - 22), name, fill="black",
               font=font, anchor="mt")
        for v in (0, 0.5, 1):
            x = figure_xy(0, col, v)[0]
            d.line((x, FIG_TOP, x, bottom), fill=(0, 0, 0) if v == 0 else (200, 200, 200))
            d.text((x, bottom + 6), f"{100 * v:.0f}", fill="black", font=font, anchor="mt")
    for row, r in enumerate(ran):
        color = FIG_COLORS["anchor" if r.stem.split("_")[0] in ("expert", "random") else "paper" if readme_row(r.stem) else "other"]
        tag = f" ({r.d['layouts']})" if r.d else ""  # the protocol: the anchors ran on both
        d.text((8, figure_xy(row, 0, 0)[1]), r.label[:40 - len(tag)] + tag, fill="black", font=font, anchor="lm")
        for col, name in enumerate((*COLUMNS, "Avg")):
            p, lo, hi = rates(r.d)[name]
            (x_lo, y), (x_hi, _), (x, _) = (figure_xy(row, col, v) for v in (lo, hi, p))
            d.line((x_lo, y, x_hi, y), fill="black", width=2)
            d.ellipse((x - 4, y - 4, x + 4, y + 4), fill=color)
    if not ran:
        d.text((FIG_W / 2, FIG_TOP + FIG_ROW_H / 2), "no sim_eval.py results on all four suites yet", fill="black",
               font=font, anchor="mm")
    img.save(path)


# ----------------------------------------------------------------------------- main
def update_readme(path: Path, body: str) -> None:
    text = path.read_text() if path.is_file() else ""
    if BEGIN not in text or END not in text.split(BEGIN, 1)[1]:
        print(f"{path}: no {BEGIN} ... {END} markers; README left untouched")
        return
    head, rest = text.split(BEGIN, 1)
    path.write_text(f"{head}{BEGIN}\n{body}\n{END}{rest.split(END, 1)[1]}")
    print(f"results block -> {path}")


def main(argv: list[str] | None = None) -> str:
    cfg = parse_args(argv)
    root = Path(cfg.results)
    runs, csd, latent = load_sim(*(root / f for f in SIM_FOLDERS)), load_csd(root / "csd"), load_latents(root)
    claim_list = load_claims(Path(cfg.claims) if cfg.claims else CLAIMS_FILE)
    root.mkdir(parents=True, exist_ok=True)
    success_png(runs, root / "success.png")
    summary = ablation_summary(runs)
    (root / "ablation.json").write_text(json.dumps(summary, indent=1) + "\n")
    body = render(runs, csd, latent, root, root, claim_list, summary)
    (root / "RESULTS.md").write_text("# Results\n\n" + body)
    print(body)
    print(f"tables -> {root / 'RESULTS.md'}, figure -> {root / 'success.png'}, seeds -> {root / 'ablation.json'}")
    if cfg.readme:
        readme = Path(cfg.readme)
        update_readme(readme, readme_md(runs, root, readme.parent))
    return body


def parse_args(argv: list[str] | None = None) -> ResultsConfig:
    return runtime.parse(ResultsConfig, argv, doc=__doc__)[0]


if __name__ == "__main__":
    main()
