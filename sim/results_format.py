"""The format of sim_eval.py's results JSON, shared by its writer (sim_eval.py) and its reader (results.py): the
schema, the checks run before a file is written and again when it is read, the Wilson interval and the text table
sim_eval.py prints.

The format (`sim_eval.py --json`; RESULTS_SCHEMA, checked by validate_results):
    {"layouts": "libero" | "random",         # the layout protocol (tabletop.LAYOUTS; LIBERO suites: "libero")
     "train_layouts": str | null,            # the checkpoint's demonstrations' protocol (null: not recorded)
     "suites": {suite: {"success": float, "ci95": [lo, hi], "steps_per_episode": float, "episodes": int,
                        "init_states_per_task": int | null,  # the fewest distinct init states a task ran (newer
                                                             # files; null: --demo_layouts replayed recordings)
                        "failures": {reason: int},
                        "tasks": [{"task_id": int, "instruction": str, "success": float,
                                   "steps_per_episode": float, "episodes": int,
                                   "results": [{"episode": int, "seed": int, "init_state": int, "steps": int,
                                                "success": bool, "reason": str, "error": str | null,
                                                "reached": str | null, "target_cm": float | null,
                                                "grasp": str | null, "low_cm": float | null,
                                                "let_go": bool | null, "pinch_cm": float | null}]}]}},
                        "approach": null | {"target": int, "other": int, "none": int, "median_target_cm": float,
                                            "grasp": {stage: int} (pick tasks' episodes; newer files)}}},
     "average": float,                       # mean of the suites' success rates (the paper's "Avg.")
     "config": {"command": str, "eval": {...flags...}, "world_size": int, "versions": {...},
                "checkpoint": null | {"path": str, "model_config": {...}, "train_config": {...} | null,
                                      "n_action_steps": int (actions executed per chunk; newer files),
                                      "lerobot": {...} (analysis/peer_eval.py: a LeRobot checkpoint's version,
                                                  policy, config, train_config, train_command)}},
     "timing": {"wall_s", "setup_s", "policy_s", "sim_s", "cpu_s", "steps", "policy_ms_per_step",
                "sim_ms_per_step", "episodes_per_min"}}
    # policy_s / sim_s / setup_s: wall seconds summed over processes (sim includes rendering); cpu_s: their CPU time

Optional fields. The approach (per episode reached ... pinch_cm, per suite approach) is written by
analysis/approach_eval.py, sim_eval.py's protocol on an env that tracks it; sim_eval.py wrote it itself before the
tracking moved there (the earliest of those files: reached / target_cm only, then grasp / low_cm, let_go, pinch_cm).
sim_eval.py's own files now lack it, and so do the oldest, which may also lack init_states_per_task and the
checkpoint's n_action_steps. All validate, and results.py marks what a file does not record.
"""
import math
import statistics

NUM, NULLSTR = (int, float), (str, type(None))  # schema types: a number, a string or null


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval for k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    p, z2 = k / n, z * z
    center = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return (0.0 if k == 0 else max(0.0, center - half)), (1.0 if k == n else min(1.0, center + half))


EPISODE_SCHEMA = {"episode": int, "seed": int, "init_state": int, "steps": int, "success": bool, "reason": str,
                  "error": NULLSTR}
REACHED = ("target", "other", "none")  # approach_eval's approach()["reached"] values, in table order
GRASP_STAGES = ("far", "over", "closed", "pinched", "lifted")  # how far the grasp of the target got, in table order
EPISODE_OPTIONAL = {"reached": NULLSTR, "target_cm": (int, float, type(None)),  # tabletop approach (newer files)
                    "grasp": NULLSTR, "low_cm": (int, float, type(None)),  # and its grasp stage (newer still)
                    "let_go": (bool, type(None)),  # and whether it let go of the pinched target (newer)
                    "pinch_cm": (int, float, type(None))}  # and how far off its center it was pinched (newest)
TASK_SCHEMA = {"task_id": int, "instruction": str, "success": NUM, "steps_per_episode": NUM, "episodes": int,
               "results": [EPISODE_SCHEMA]}
SUITE_SCHEMA = {"success": NUM, "ci95": [NUM], "steps_per_episode": NUM, "episodes": int, "failures": {str: int},
                "tasks": [TASK_SCHEMA]}  # optional "approach": null | {...} (newer files)
RESULTS_SCHEMA = {"layouts": str, "suites": {str: SUITE_SCHEMA}, "average": NUM, "timing": dict,
                  "config": {"command": str, "eval": dict, "world_size": int, "versions": dict,
                             "checkpoint": (dict, type(None))}}


def check_schema(value, schema, where: str = "results"):
    """value against a schema of types, [item schema], {str: value schema} or {key: schema} -> ValueError."""
    if isinstance(schema, list):
        if not isinstance(value, list):
            raise ValueError(f"{where}: expected a list, got {type(value).__name__}")
        for i, v in enumerate(value):
            check_schema(v, schema[0], f"{where}[{i}]")
    elif isinstance(schema, dict):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object, got {type(value).__name__}")
        if str in schema:
            for k, v in value.items():
                check_schema(v, schema[str], f"{where}.{k}")
        for k, sub in ((k, sub) for k, sub in schema.items() if k is not str):
            if k not in value:
                raise ValueError(f"{where}: missing '{k}'")
            check_schema(value[k], sub, f"{where}.{k}")
    elif not isinstance(value, schema) or (isinstance(value, bool) and bool not in  # a bool is an int: say so
                                           (schema if isinstance(schema, tuple) else (schema,))):
        raise ValueError(f"{where}: expected {schema}, got {type(value).__name__} {value!r}")


def validate_results(d: dict) -> None:
    """RESULTS_SCHEMA (the module docstring's) plus the counts agreeing with the episode records."""
    check_schema(d, RESULTS_SCHEMA)
    for name, s in d["suites"].items():
        eps = [ep for t in s["tasks"] for ep in t["results"]]
        k = sum(ep["success"] for ep in eps)
        if len(eps) != s["episodes"] or abs(s["success"] - k / max(len(eps), 1)) > 1e-9:
            raise ValueError(f"results.suites.{name}: episodes/success disagree with the episode records")
        if len(s["ci95"]) != 2 or not 0.0 <= s["ci95"][0] <= s["success"] <= s["ci95"][1] <= 1.0:
            raise ValueError(f"results.suites.{name}.ci95: {s['ci95']} does not bracket success {s['success']}")
        if sum(s["failures"].values()) != len(eps) - k:
            raise ValueError(f"results.suites.{name}.failures: does not count every failed episode")
        n_init = s.get("init_states_per_task")
        if n_init is not None and n_init != min(len({ep["init_state"] for ep in t["results"]}) for t in s["tasks"]):
            raise ValueError(f"results.suites.{name}.init_states_per_task: {n_init} disagrees with the episode records")
        for i, ep in enumerate(eps):
            check_schema({k: v for k, v in ep.items() if k in EPISODE_OPTIONAL},
                         {k: t for k, t in EPISODE_OPTIONAL.items() if k in ep}, f"results.suites.{name} episode {i}")
        a = s.get("approach")
        if a is not None and (not isinstance(a, dict) or sum(a.get(k, -1) for k in REACHED)
                              != len(eps)):
            raise ValueError(f"results.suites.{name}.approach: does not count every episode")
        g = (a or {}).get("grasp")
        if g is not None and sum(g.get(k, 0) for k in GRASP_STAGES) != sum(ep.get("grasp") is not None for ep in eps):
            raise ValueError(f"results.suites.{name}.approach.grasp: does not count every pick episode")
        if g is not None and "pinched_let_go" in a and a["pinched_let_go"] != sum(
                ep.get("grasp") == "pinched" and bool(ep.get("let_go")) for ep in eps):
            raise ValueError(f"results.suites.{name}.approach.pinched_let_go: disagrees with the episode records")
    if d["suites"] and abs(d["average"] - sum(s["success"] for s in d["suites"].values()) / len(d["suites"])) > 1e-9:
        raise ValueError("results.average: not the mean of the suites' success rates")


def layouts_note(d: dict) -> str | None:
    """A line when the checkpoint's demonstrations and the evaluation used different layout protocols."""
    train = d.get("train_layouts")
    if train is None or train == d["layouts"]:
        return None
    return f"note: the policy was trained on layouts={train} demonstrations and is evaluated on layouts={d['layouts']}"


def format_table(d: dict) -> str:
    lines = [f"layouts: {d['layouts']}"] + [n for n in [layouts_note(d)] if n]
    for name, s in d["suites"].items():
        lo, hi = s["ci95"]
        inits = f", {s['init_states_per_task']} init states a task" if s.get("init_states_per_task") else ""
        lines.append(f"\n{name}: success {s['success']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]  "
                     f"steps/episode {s['steps_per_episode']:.1f}  ({s['episodes']} episodes{inits})")
        lines.append(f"  {'task':>4}  {'success':>7}  {'steps':>6}  instruction")
        for t in s["tasks"]:
            k = sum(ep["success"] for ep in t["results"])
            lines.append(f"  {t['task_id']:>4}  {k:>3}/{t['episodes']:<3}  {t['steps_per_episode']:>6.1f}  "
                         f"{t['instruction']}")
        fails = ", ".join(f"{k} {v}" for k, v in s["failures"].items()) or "none"
        lines.append(f"  failures by reason: {fails}")
        if s.get("approach"):
            a, cm = s["approach"], s["approach"]["median_target_cm"]
            lines.append(f"  first object reached: target {a['target']}, other {a['other']}, none {a['none']}; "
                         f"median closest approach to the target " + ("n/a" if cm is None else f"{cm:.1f} cm"))
        if (s.get("approach") or {}).get("grasp"):
            lines.append("  grasp of the target (pick episodes): " +
                         ", ".join(f"{k} {s['approach']['grasp'][k]}" for k in GRASP_STAGES) +
                         (f" (pinched: let go {s['approach']['pinched_let_go']})" if "pinched_let_go" in s["approach"]
                          else ""))
            mp = s["approach"].get("median_pinch_cm")
            if mp:
                show = lambda v: "n/a" if v is None else f"{v:.1f} cm"
                lines.append(f"  median offset from the target's center at the first pinch: episodes that let go "
                             f"{show(mp['let_go'])}, that did not {show(mp['kept'])}")
    tm = d["timing"]
    lines.append(f"\naverage success over {len(d['suites'])} suite(s): {d['average']:.3f}   "
                 f"wall {tm['wall_s']:.0f} s (policy {tm['policy_s']:.0f} s, simulator {tm['sim_s']:.0f} s, "
                 f"setup {tm['setup_s']:.0f} s, summed over processes; {tm['cpu_s']:.0f} CPU s)")
    return "\n".join(lines)


def approach_summary(rs: list[dict]) -> dict | None:
    """Counts of the first object reached and the median closest approach to the target (tabletop only); for the
    pick tasks (newer files) how far the grasp of the target got, as counts per GRASP_STAGES, and how many of the
    episodes that ended "pinched" had let go of it ("pinched_let_go"), and the median offset from the target's center at
    the first pinch of the episodes that let go of it and of those that did not ("median_pinch_cm": newest files)."""
    if not rs or any(r.get("reached") is None for r in rs):
        return None
    cms = [r["target_cm"] for r in rs if r["target_cm"] is not None]
    out = {k: sum(r["reached"] == k for r in rs) for k in REACHED}
    grasp = [r["grasp"] for r in rs if r.get("grasp") is not None]
    if grasp:
        out["grasp"] = {k: grasp.count(k) for k in GRASP_STAGES}
        out["pinched_let_go"] = sum(r["grasp"] == "pinched" and bool(r.get("let_go")) for r in rs)
        med = lambda v: float(statistics.median(v)) if v else None
        pinch = [(r["pinch_cm"], bool(r["let_go"])) for r in rs if r.get("pinch_cm") is not None]
        out["median_pinch_cm"] = {"let_go": med([c for c, g in pinch if g]), "kept": med([c for c, g in pinch if not g])}
    return {**out, "median_target_cm": float(statistics.median(cms)) if cms else None}
