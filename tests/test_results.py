"""results.py: table numbers, "not run" rows, malformed files, the README block, the figure, failure fractions."""
import dataclasses
import json
import statistics

import pytest
from PIL import Image

import sim_eval
from analysis import approach_eval, results
from sim import results_format

REASONS = ("wrong_object", "nothing_grasped", "dropped", "timeout")  # timeout counts as "other"


def sim_json(successes: dict[str, int], train_config: dict | None = None, n: int = 10, approach: bool = False,
             grasp: bool = False, let_go: bool = False) -> dict:
    """What sim_eval.py --json writes for n episodes of task 0 per suite, built with sim_eval.summarize itself
    (approach: what python -m analysis.approach_eval --json writes)."""
    suite = next(iter(successes)) if len(successes) == 1 else "tabletop_all"
    cls = approach_eval.ApproachEvalConfig if approach else sim_eval.EvalConfig
    cfg = cls(suite=suite, policy="model" if train_config else "random", episodes_per_task=n)
    eps = [{"suite": s, "task_id": 0, "episode": e, "seed": e, "init_state": e, "steps": 100 + e, "success": e < k,
            "reason": "none" if e < k else REASONS[e % len(REASONS)], "error": None}
           for s, k in successes.items() for e in range(n)]
    if approach:  # a newer file: successes reached the target; failures alternate other / none
        for ep in eps:
            ep["reached"] = "target" if ep["success"] else ("other", "none")[ep["episode"] % 2]
            ep["target_cm"] = None if ep["reached"] == "none" else float(ep["episode"])
    if grasp:  # newer still: successes lifted it; failures cycle through the other stages; the long suite is push
        for ep in eps:
            pick = ep["suite"] != "tabletop_long"
            ep["grasp"] = None if not pick else "lifted" if ep["success"] else results_format.GRASP_STAGES[ep["episode"] % 4]
            ep["low_cm"] = None if not pick or ep["grasp"] == "far" else 5.0 + ep["episode"]
            if let_go:  # newest: episode 7's pinch let go
                ep["let_go"] = None if not pick else ep["grasp"] == "pinched" and ep["episode"] == 7
    ckpt = {"path": "/x/lfm.ckpt", "model_config": {}, "train_config": train_config} if train_config else None
    config = {"command": "sim_eval.py --ckpt lfm.ckpt --json results/sim/x.json", "eval": dataclasses.asdict(cfg),
              "world_size": 1, "versions": {}, "checkpoint": ckpt}
    out = sim_eval.summarize(cfg, eps, config, {"wall_s": 120.0})
    results_format.validate_results(out)
    return out


ALL = {"tabletop_spatial": 3, "tabletop_object": 10, "tabletop_goal": 0, "tabletop_long": 5}
TRAIN = {"preset": "tiny", "init": "csd.ckpt", "no_latent": True, "steps": 3000, "step": 1500, "batch_size": 32,
         "seed": 0}


def write(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))


def row(md: str, label: str) -> list[str]:
    line = next(line for line in md.splitlines() if line.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


@pytest.fixture
def tree(tmp_path):
    write(tmp_path / "results/sim/csd_only.json", sim_json(ALL, TRAIN))
    write(tmp_path / "results/sim/expert.json", sim_json({s: 10 for s in ALL}))
    write(tmp_path / "results/sim/reduced_csd3000_lfm1000.json", sim_json({"tabletop_spatial": 1}, TRAIN))
    return tmp_path


def test_ablation_table_numbers_and_not_run_rows(tree):
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert row(md, "CSD w/o LFM")[1:9] == ["libero", "30 [11, 60]", "100 [72, 100]", "0 [0, 28]", "50 [24, 76]",
                                           "45 [31, 60]", "104.5", "40"]  # Avg: mean 45 %, Wilson on 18/40 pooled
    assert row(md, "scripted expert (anchor)")[6] == "100 [91, 100]"
    for label in ("random policy (anchor)", "vanilla: no CSD, w/o LFM", "LFM only", "XS-VLA: CSD + LFM"):
        assert row(md, label)[2] == "not run"
    extra = row(md, "reduced_csd3000_lfm1000")  # an unknown stem comes after the known rows, one suite only
    assert extra[1:7] == ["libero", "10 [2, 40]", "not run", "not run", "not run", "not run"]
    assert md.index("| reduced_csd3000_lfm1000 |") > md.index("| XS-VLA: CSD + LFM |")
    budget = row(md.split("How each row was produced")[1], "CSD w/o LFM")
    assert "1500 steps of 3000 (a save before its end)" in budget[3] and "no latent" in budget[3] and "batch 32" in budget[3]
    assert "not run (paper, LIBERO: +6.0 average)" in md  # csd_only - vanilla: vanilla missing
    assert "82.8" in row(md.split("a different benchmark")[1], "vanilla: no CSD, w/o LFM")
    assert (tree / "results/RESULTS.md").read_text() == "# Results\n\n" + md


def test_training_names_a_backbone_geometry_only_when_the_init_does_not():
    d = sim_json({"tabletop_spatial": 1}, {**TRAIN, "init": "none"})
    assert "init none," in results.training(d)
    d["config"]["checkpoint"]["model_config"] = {"vlm": "tiny64"}  # lfm.py --init none --vlm tiny64
    assert "init none (vlm tiny64)," in results.training(d)
    d = sim_json({"tabletop_spatial": 1}, TRAIN)
    d["config"]["checkpoint"]["model_config"] = {"vlm": "csd.ckpt"}  # the backbone came from the init
    assert "init csd.ckpt," in results.training(d) and "(vlm" not in results.training(d)
    assert "shift" not in results.training(d)  # the default, no augmentation, is not named
    d = sim_json({"tabletop_spatial": 1}, {**TRAIN, "random_shift": 8})
    assert "seed 0, random shift 8 px" in results.training(d)
    d = sim_json({"tabletop_spatial": 1}, {**TRAIN, "stop_after": 1500})  # a planned stop, not an interruption
    assert "1500 steps of 3000 (stopped by --stop_after)" in results.training(d)
    d = sim_json({"tabletop_spatial": 1}, {**TRAIN, "stop_after": 2000})  # interrupted before its planned stop
    assert "1500 steps of 3000 (a save before its end)" in results.training(d)


def test_one_suite_claim_compares_that_suite(tree):
    write(tree / "results/sim/spatial100_6k.json", sim_json({"tabletop_spatial": 3}, TRAIN))
    write(tree / "results/sim/spatial100_6k_vanilla.json", sim_json({"tabletop_spatial": 1}, TRAIN))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert ("- CSD without LFM, spatial suite, new layouts (spatial100_6k - spatial100_6k_vanilla): +20.0 points "
            "Spatial, 30 [11, 60] vs 10 [2, 40], intervals overlap; paired: 2 vs 0 episodes won by one side only, McNemar "
            "p = 0.5 (paper, LIBERO: +6.0 average)") in md
    assert "its training layouts (spatial100_6k_train_layouts - spatial100_6k_vanilla_train_layouts): not run" in md
    write(tree / "results/sim/spatial100_aim4_6k_vanilla.json", sim_json({"tabletop_spatial": 2}, TRAIN))
    write(tree / "results/sim/spatial100_6k_vanilla_r2.json", sim_json({"tabletop_spatial": 1}, TRAIN))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])  # a comparison the paper does not make
    assert ("new layouts (spatial100_aim4_6k_vanilla - spatial100_6k_vanilla_r2): +10.0 points Spatial, 20 [6, 51] "
            "vs 10 [2, 40], intervals overlap; paired: 1 vs 0 episodes won by one side only, McNemar p = 1 (not "
            "measured in the paper)") in md
    write(tree / "results/sim/spatial100_6k_vanilla_r2.json", sim_json({"tabletop_spatial": 2}, TRAIN, n=20))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])  # other episodes: no pairing
    assert ("new layouts (spatial100_aim4_6k_vanilla - spatial100_6k_vanilla_r2): +10.0 points Spatial, 20 [6, 51] "
            "vs 10 [3, 30], intervals overlap (not measured in the paper)") in md


def test_pooled_claim_adds_up_the_episodes_of_each_file(tree):
    stem, base = "spatial100_aim4_6k_tiny64wcsd", "spatial100_aim4_6k_tiny64wvanilla"
    for suffix, k_csd, k_base in (("", 3, 1), ("_seed10", 2, 0), ("_seed20", 1, 0)):
        write(tree / f"results/sim/{stem}{suffix}.json", sim_json({"tabletop_spatial": k_csd}, TRAIN))
        write(tree / f"results/sim/{base}{suffix}.json", sim_json({"tabletop_spatial": k_base}, TRAIN))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    pooled = next(line for line in md.splitlines() if "new layouts 0-39 of each task pooled" in line)
    assert f"({stem} + {stem}_seed10 + {stem}_seed20) - ({base} + {base}_seed10 + {base}_seed20)" in pooled
    # 6 of 30 against 1 of 30, Wilson on the sums (not the mean of three files' rates or intervals)
    assert pooled.endswith("+16.7 points Spatial, 20 [10, 37] (6 of 30) vs 3 [1, 17] (1 of 30), intervals overlap; "
                           "paired: 5 vs 0 episodes won by one side only, McNemar p = 0.062 (paper, LIBERO: +6.0 "
                           "average)")
    assert results.mcnemar(17, 7) == pytest.approx(0.06391, abs=1e-5) and results.mcnemar(0, 0) == 1.0
    assert results.mcnemar(3, 3) == 1.0 and results.mcnemar(0, 7) == pytest.approx(2 / 128)
    (tree / f"results/sim/{base}_seed20.json").unlink()  # one file missing: the pooled side is not run
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    pooled = next(line for line in md.splitlines() if "new layouts 0-39 of each task pooled" in line)
    assert pooled.endswith(f"{base}_seed20)): not run (paper, LIBERO: +6.0 average)")
    assert results.tally(sim_json(ALL, TRAIN), "Avg") == (18, 40)
    assert results.tally(sim_json(ALL, TRAIN), "Goal") == (0, 10)
    assert results.tally(sim_json({"tabletop_spatial": 1}, TRAIN), "Avg") is None


def test_approach_table_only_for_files_that_record_it(tree):
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert "No results file records the approach analysis yet" in md  # old files still load
    write(tree / "results/sim/xsvla.json", sim_json(ALL, TRAIN, approach=True))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    cells = row(md.split("Where the gripper went first")[1], "XS-VLA: CSD + LFM")
    # 18 of 40 succeed (target); of the 22 failures, odd episodes "none", even "other"
    other = sum(e % 2 == 0 for k in ALL.values() for e in range(k, 10))
    assert cells[1:4] == [f"{100 * 18 / 40:.0f} %", f"{100 * other / 40:.0f} %", f"{100 * (22 - other) / 40:.0f} %"]
    per_suite = row(md.split("The same first column per suite")[1], "XS-VLA: CSD + LFM")
    assert per_suite[1:] == ["30 %", "100 %", "0 %", "50 %"]  # ALL's successes out of 10, Spatial ... Long
    d = sim_json(ALL, TRAIN, approach=True)
    d["suites"]["tabletop_goal"]["approach"]["none"] += 1
    with pytest.raises(ValueError, match="approach: does not count every episode"):
        results_format.validate_results(d)


def test_grasp_table_counts_the_pick_episodes_stage_by_stage(tree):
    write(tree / "results/sim/xsvla.json", sim_json(ALL, TRAIN, approach=True))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert "No results file records the grasp stages yet" in md  # files with the approach but no grasp
    write(tree / "results/sim/xsvla.json", sim_json(ALL, TRAIN, approach=True, grasp=True))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    cells = row(md.split("How far the grasp")[1], "XS-VLA: CSD + LFM")
    picks = {s: k for s, k in ALL.items() if s != "tabletop_long"}  # 30 pick episodes, 13 lifted by success
    fails = [e % 4 for k in picks.values() for e in range(k, 10)]
    want = [fails.count(i) + (13 if i == 4 else 0) for i in range(5)]
    pct = [f"{100 * w / 30:.0f} %" for w in want]
    assert cells[1] == "30" and cells[2:6] == pct[:4] and cells[6] == "not recorded" and cells[7] == pct[4]
    low = sorted(5.0 + e for k in picks.values() for e in range(10) if e < k or e % 4)
    assert float(cells[8]) == pytest.approx(statistics.median(low), abs=0.05)
    write(tree / "results/sim/xsvla.json", sim_json(ALL, TRAIN, approach=True, grasp=True, let_go=True))
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    let_go = sum(k <= 7 for k in picks.values())  # episode 7 failed, so ended "pinched"
    cells = row(md.split("How far the grasp")[1], "XS-VLA: CSD + LFM")
    assert cells[6] == f"{100 * let_go / 30:.0f} %" != "0 %" and cells[9] == "not recorded"
    d = sim_json(ALL, TRAIN, approach=True, grasp=True, let_go=True)
    eps = [ep for s in d["suites"].values() for t in s["tasks"] for ep in t["results"] if ep.get("grasp")]
    for i, ep in enumerate(eps):  # offsets 0, 1, 2, ... cm for the pinched and lifted episodes, null for the rest
        ep["pinch_cm"] = float(i) if ep["grasp"] in ("pinched", "lifted") else None
    write(tree / "results/sim/xsvla.json", d)
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    held = [float(i) for i, ep in enumerate(eps) if ep["grasp"] in ("pinched", "lifted")]
    assert row(md.split("How far the grasp")[1], "XS-VLA: CSD + LFM")[9] == \
        f"{statistics.median(held):.1f} ({len(held)})"
    d = sim_json(ALL, TRAIN, approach=True, grasp=True)
    d["suites"]["tabletop_goal"]["approach"]["grasp"]["far"] += 1
    with pytest.raises(ValueError, match="grasp: does not count every pick episode"):
        results_format.validate_results(d)
    d = sim_json(ALL, TRAIN, approach=True, grasp=True, let_go=True)
    d["suites"]["tabletop_goal"]["approach"]["pinched_let_go"] += 1
    with pytest.raises(ValueError, match="pinched_let_go: disagrees"):
        results_format.validate_results(d)


def test_failure_fractions_add_up(tree):
    d = sim_json(ALL, TRAIN)
    counts, fractions = results.failure_counts(d), results.failure_fractions(d)
    assert sum(counts.values()) == 40 - 18 and sum(fractions.values()) == pytest.approx(1.0)
    assert counts["other"] == sum(e % 4 == 3 for k in ALL.values() for e in range(k, 10))  # the timeouts
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    cells = row(md.split("Why episodes fail")[1], "CSD w/o LFM")
    assert cells[1] == "22 / 40" and sum(int(c.split("(")[1].rstrip(")")) for c in cells[2:]) == 22


def test_malformed_files_are_one_line_naming_the_file(tree):
    bad = tree / "results/sim/xsvla.json"
    write(bad, "{not json")
    with pytest.raises(SystemExit, match="xsvla.json: cannot read as JSON") as e:
        results.main(["--results", str(tree / "results"), "--readme", ""])
    assert "\n" not in str(e.value)
    d = sim_json(ALL, TRAIN)
    d["suites"]["tabletop_goal"]["failures"] = {}  # no longer counts every failed episode
    write(bad, d)
    with pytest.raises(SystemExit, match="xsvla.json: not a sim_eval.py results file"):
        results.main(["--results", str(tree / "results"), "--readme", ""])
    write(tree / "results/latent/latent.json", {"chance": 0.33})
    bad.unlink()
    with pytest.raises(SystemExit, match="latent.json: not a latent_probe.py results file"):
        results.main(["--results", str(tree / "results"), "--readme", ""])


def test_claims_file_is_read_in_order_and_a_bad_record_named(tree):
    write(tree / "results/studies/q/a.json", sim_json({"tabletop_spatial": 4}, TRAIN))  # found by stem at any depth
    write(tree / "results/superseded/q/b.json", sim_json({"tabletop_spatial": 1}, TRAIN))
    rec = {"a": ["a", "csd_only"], "b": "b", "measures": "pooled a vs b", "column": "Spatial", "paper": None}
    claims_file = tree / "claims.json"
    write(claims_file, {"groups": [{"question": "q", "claims": [rec, {**rec, "a": "a", "measures": "a vs b",
                                                                      "paper": ["csd_only", "vanilla"]}]}]})
    md = results.main(["--results", str(tree / "results"), "--readme", "", "--claims", str(claims_file)])
    lines = md.split("### Claims")[1].splitlines()[2:4]
    assert lines[0] == ("- pooled a vs b ((a + csd_only) - b): +25.0 points Spatial, 35 [18, 57] (7 of 20) vs "
                        "10 [2, 40], intervals overlap (not measured in the paper)")
    assert lines[1].startswith("- a vs b (a - b): +30.0 points Spatial")
    assert lines[1].endswith("(paper, LIBERO: +6.0 average)")  # the record's paper pair
    write(claims_file, {"groups": [{"question": "q", "claims": [rec, {**rec, "column": "avg"}]}]})
    with pytest.raises(SystemExit, match=r"claims.json: not a claims file \(groups\[0\].claims\[1\]: column 'avg'"):
        results.main(["--results", str(tree / "results"), "--readme", "", "--claims", str(claims_file)])
    write(tree / "results/sim/b.json", sim_json({"tabletop_spatial": 1}, TRAIN))  # one stem, two files
    with pytest.raises(SystemExit, match="the row b is also"):
        results.main(["--results", str(tree / "results"), "--readme", ""])


def test_readme_block_replaced_rest_unchanged(tree, capsys):
    readme = tree / "README.md"
    head, tail = "# XS-VLA\n\nintro\n", "\n## After\n\noutro\n"
    readme.write_text(f"{head}{results.BEGIN}\nold numbers\n{results.END}{tail}")
    md = results.main(["--results", str(tree / "results"), "--readme", str(readme)])
    text = readme.read_text()
    assert text.startswith(head + results.BEGIN + "\n") and text.endswith(results.END + tail)
    assert "old numbers" not in text  # one row per variant, its seeds pooled; the paper's LIBERO average beside it
    assert row(text, "CSD w/o LFM") == ["CSD w/o LFM", "0", "30", "100", "0", "50", "45.0", "-", "45.0", "88.8"]
    assert row(text, "LFM only")[1] == "not run" and row(text, "scripted expert (anchor)")[1] == "-"
    assert "| reduced_csd3000_lfm1000 |" in md and "| reduced_csd3000_lfm1000 |" not in text  # one suite only
    assert "1 more run: [results/RESULTS.md](results/RESULTS.md)" in text  # the README holds the paper's rows only
    assert "(results/success.png)" in text and "(success.png)" in md  # links relative to each file
    results.main(["--results", str(tree / "results"), "--readme", str(readme)])
    assert readme.read_text() == text  # idempotent
    readme.write_text("no markers here\n")
    capsys.readouterr()
    results.main(["--results", str(tree / "results"), "--readme", str(readme)])
    assert readme.read_text() == "no markers here\n" and "README left untouched" in capsys.readouterr().out


def test_figure_one_row_per_four_suite_run(tree):
    results.main(["--results", str(tree / "results"), "--readme", ""])
    img = Image.open(tree / "results/success.png").convert("RGB")
    rows = [r for r in results.load_sim(tree / "results/sim") if r.d and results.four_suites(r)]
    assert [r.stem for r in rows] == ["expert", "csd_only"]  # the one-suite run has no row
    assert img.size == (results.FIG_W, results.FIG_TOP + 2 * results.FIG_ROW_H + 40)
    px = lambda row, col, v: img.getpixel(tuple(round(c) for c in results.figure_xy(row, col, v)))
    assert px(0, 0, 1.0) == results.FIG_COLORS["anchor"]  # the expert: 100 % on Spatial
    assert px(1, 0, 0.3) == results.FIG_COLORS["paper"]  # csd_only: 3 of 10 on Spatial
    assert px(1, 1, 1.0) == results.FIG_COLORS["paper"] and px(1, 4, 0.45) == results.FIG_COLORS["paper"]
    assert px(1, 0, 0.9) != results.FIG_COLORS["paper"]  # no dot where the rate is not


def test_results_md_keeps_every_csd_table_and_the_readme_none(tree):
    def res(ckpt, micro, dataset="demos/tabletop"):
        k = round(500 * micro)
        score = {"n": 500, "correct": k, "micro": micro, "macro": micro / 2,
                 "per_class": {"center": {"n": 500, "correct": k}}}
        man = {"n": 500, "majority_label": "center", "model": score, "majority": {**score, "micro": 0.15},
               "untrained": score}
        return {"checkpoint": ckpt, "dataset": dataset, "manifests": {"natural": man}}
    for name, ckpt, micro in (("default", "csd.ckpt", 0.378), ("a_best", "best.ckpt", 0.724),
                              ("b_mid", "mid.ckpt", 0.5)):
        write(tree / f"results/csd/{name}/results.json", res(ckpt, micro))
    write(tree / "results/csd/b_mid/results.md", "# mid\n")
    readme = tree / "README.md"
    readme.write_text(f"{results.BEGIN}\n{results.END}\n")
    full = results.main(["--results", str(tree / "results"), "--readme", str(readme)])
    text = readme.read_text()
    md = full  # every checkpoint's summary row, in load order (default first)
    assert row(md, "`csd.ckpt`")[:6] == ["`csd.ckpt`", "demos/tabletop", "random", "37.8 / 18.9", "-", "15.0"]
    assert row(md, "`mid.ckpt`")[3] == "50.0 / 25.0"
    assert md.index("| `csd.ckpt` |") < md.index("| `best.ckpt` |") < md.index("| `mid.ckpt` |")
    assert row(md, "`mid.ckpt`")[-1] == "csd/b_mid/results.md"  # its own markdown where there is one (from results/)
    assert row(md, "`best.ckpt`")[-1] == "csd/a_best/results.json"
    heads = lambda md: [line for line in md.splitlines() if line.startswith("#### `")]
    assert len(heads(full)) == 3  # RESULTS.md: every checkpoint's full tables
    assert heads(text) == [] and "| `csd.ckpt` |" not in text  # README: the headline table only
    assert "(results/RESULTS.md)" in text


def test_csd_and_latent_sections_beside_the_paper(tree):
    score = lambda k, n: {"n": n, "correct": k, "micro": k / n, "macro": k / n,
                          "per_class": {"center": {"n": n, "correct": k, "acc": k / n}}}
    m = {"n": 500, "majority_label": "center", "model": score(189, 500), "majority": score(89, 500),
         "untrained": score(0, 500), "per_task": {  # csd_eval's rows per (suite, instruction) -> the per-suite table
             "model": [{"suite": "tabletop_goal", "task": "put the red cube in the basket", "n": 40, "correct": 30},
                       {"suite": "tabletop_object", "task": "put the red cube in the basket", "n": 10, "correct": 1},
                       {"suite": "tabletop_object", "task": "put the green cube in the basket", "n": 10, "correct": 2},
                       {"suite": None, "task": "open the drawer", "n": 5, "correct": 5}],
             "untrained": [{"suite": "tabletop_object", "task": "put the red cube in the basket", "n": 10,
                            "correct": 0}]},
         "by_line_distance": [{"from": 0, "to": 25, "n": 8, "correct": 2}, {"from": 25, "to": 50, "n": 0, "correct": 0}],
         "by_step": [{"step": 1, "n": 10, "correct": 6, "other_step": 3}, {"step": 2, "n": 0, "correct": 0, "other_step": 0}],
         "around_switch": [{"from": None, "to": -60, "n": 4, "correct": 1, "other_step": 2},
                           {"from": 0, "to": 20, "n": 0, "correct": 0, "other_step": 0},
                           {"from": 60, "to": None, "n": 2, "correct": 2, "other_step": 0}]}
    write(tree / "results/csd/default/results.json", {"checkpoint": "csd.ckpt", "untrained_model": "tiny",
                                                       "manifests": {"natural": m}})
    Image.new("RGB", (4, 4)).save(tree / "results/csd/default/confusion_natural.png")
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert row(md, "CSD student") == ["CSD student", "189/500", "37.8 %", "37.8 %", "267/500", "53.4 %", "60.7 %"]
    assert row(md, "center")[1:] == ["500", "189", "37.8 %", "195", "82", "42.1 %"]
    assert row(md, "bottom center")[1:4] == ["-", "-", "-"]  # a class only the paper has
    assert "(csd/default/confusion_natural.png)" in md and "Latent probe: not run" in md
    assert row(md, "tabletop_object") == ["tabletop_object", "20", "3/20 (15.0 %)", "0/10 (0.0 %)"]
    assert row(md, "tabletop_goal") == ["tabletop_goal", "40", "30/40 (75.0 %)", "-"]
    assert row(md, "open the drawer")[1:3] == ["5", "5/5 (100.0 %)"]  # no suite recorded: the task's own row
    assert md.index("| tabletop_object |") < md.index("| tabletop_goal |") < md.index("| open the drawer |")
    assert row(md, "0-25") == ["0-25", "8", "2/8 (25.0 %)"] and row(md, "25-50") == ["25-50", "0", "-"]
    assert row(md, "1 (first object)") == ["1 (first object)", "10", "6/10 (60.0 %)", "3 of 4"]
    assert row(md, "2 (second object)")[1:3] == ["0", "-"]
    assert row(md, "< -60") == ["< -60", "4", "1/4 (25.0 %)", "2 of 3"] and row(md, "0 to 19")[1:3] == ["0", "-"]
    assert row(md, ">= 60")[2] == "2/2 (100.0 %)"
    assert row(md, "untrained (tiny)")[1] == "0/500" and "| suite | frames | CSD student | untrained (tiny) |" in md
    assert "Prediction distribution" not in md  # optional: a results.json without them renders the rest
    m["model"]["pred_dist"], m["paired"] = {"center": 300, "top left": 200}, {"only_A": 189, "only_B": 0}
    write(tree / "results/csd/default/results.json", {"checkpoint": "csd.ckpt", "untrained_model": "b.ckpt",
                                                       "compare": True, "manifests": {"natural": m}})
    md = results.main(["--results", str(tree / "results"), "--readme", ""])  # --compare's model B is not "untrained"
    assert row(md, "compared (b.ckpt)")[1:] == ["0/500", "0.0 %", "0.0 %", "-", "-", "-"]  # the paper has no such B
    assert "untrained (" not in md
    assert "Prediction distribution (student): center 300, top left 200" in md
    assert "Paired (A = CSD student, B = compared (b.ckpt)): only_A 189, only_B 0" in md
    write(tree / "results/latent/latent.json", {"probe_accuracy": 0.62, "chance": 1 / 3, "n_test": 90})
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert "**62.0 %** against chance 33.3 %" in md and "n_test 90" in md
    assert "| checkpoint | KL (nats)" not in md  # one probe: no comparison table
    write(tree / "results/latent_b/latent.json", {"probe_accuracy": 0.5, "chance": 1 / 3, "kl": 0.25,
                                                  "active_dims": 3, "checkpoint": {"path": "/x/b.ckpt"},
                                                  "split": "train", "dataset": "demos/spatial",
                                                  "untrained_encoder_accuracy": 0.4, "seed": 1})
    md = results.main(["--results", str(tree / "results"), "--readme", ""])
    assert "**62.0 %** against chance 33.3 %" in md  # results/latent stays the one described
    assert row(md, "b.ckpt") == ["b.ckpt", "0.250", "3", "50.0 %", "-", "-", "40.0 %",
                                 "training (none held out), spatial", "1", "latent_b/latent.json"]
    assert row(md, "?")[3] == "62.0 %"


def test_a_rows_training_seeds_and_longer_budgets_join_the_readme_table_after_it(tree):
    write(tree / "results/sim/csd_only_s2.json", sim_json(ALL, {**TRAIN, "seed": 2}))
    write(tree / "results/sim/csd_only_s1.json", sim_json({**ALL, "tabletop_goal": 10}, {**TRAIN, "seed": 1}))
    write(tree / "results/studies/budgets/vanilla_3h.json", sim_json(ALL, {**TRAIN, "steps": 16000}))
    write(tree / "results/studies/budgets/vanilla_1h_s1.json", sim_json(ALL, TRAIN))  # not a README row
    runs = results.load_sim(*(tree / "results" / f for f in results.SIM_FOLDERS))
    md = results.readme_md(runs, tree / "results", tree)
    labels = [line.split("|")[1].strip() for line in md.splitlines() if line.startswith("| ") and "---" not in line]
    csd = row(md, "CSD w/o LFM")  # the three seeds are one row: means per suite and average, interval over seeds
    assert labels.count("CSD w/o LFM") == 1 and csd[1] == "0, 1, 2" and csd[8] == "45.0, 70.0, 45.0"
    assert csd[4] == "33" and csd[6] == "53.3" and csd[7] == "[17.5, 89.2]"  # mean 53.3, t(2) 4.30 x 14.4 / sqrt 3
    assert row(md, "vanilla, --budget 3h")[1:3] == ["0", "30"] and labels.index("vanilla, --budget 3h") > labels.index("CSD w/o LFM")
    assert not any("vanilla_1h" in l for l in labels)


def test_ablation_json_takes_the_training_seed_as_the_unit(tree):
    # two seeds of XS-VLA (CSD-initialised) and two of vanilla (results/sim/), one of them at another step count
    xs = {**TRAIN, "init": "csd.ckpt", "no_latent": False}
    write(tree / "results/sim/xsvla.json", sim_json({**ALL, "tabletop_goal": 10}, xs))
    write(tree / "results/sim/xsvla_s1.json", sim_json(ALL, {**xs, "seed": 1}))
    van = {**TRAIN, "init": "none"}
    write(tree / "results/sim/vanilla.json", sim_json({**ALL, "tabletop_object": 9}, van))
    write(tree / "results/sim/vanilla_s1.json", sim_json({**ALL, "tabletop_spatial": 0}, {**van, "seed": 1, "steps": 10}))
    write(tree / "results/superseded/x/xsvla_s2.json", sim_json(ALL, {**xs, "seed": 2}))  # not a current row
    results.main(["--results", str(tree / "results"), "--readme", ""])
    summary = json.loads((tree / "results/ablation.json").read_text())
    rows = summary["rows"]
    assert [s["seed"] for s in rows["xsvla"]["seeds"]] == [0, 1] and rows["lfm_only"]["n_seeds"] == 0
    assert rows["xsvla"]["mean"] == pytest.approx(statistics.fmean([28 / 40, 18 / 40]))
    assert rows["vanilla"]["recipe_differs_in"] == ["steps"] and rows["xsvla"]["recipe_differs_in"] == []
    cmp = next(c for c in summary["comparisons"] if (c["a"], c["b"]) == ("xsvla", "vanilla"))
    assert cmp["points"] == pytest.approx(100 * (23 / 40 - 16 / 40)) and cmp["paper_points"] == 7.5
    assert cmp["permutation_p"] == pytest.approx(1 / 3) and cmp["permutation_floor"] == pytest.approx(1 / 3)
    assert cmp["pooled_episodes"] == {"seeds": [0, 1], "episodes": 80, "a_successes": 46, "b_successes": 32,
                                      "mcnemar_p": pytest.approx(results.mcnemar(14, 0))}
    assert summary["seed_sd_pooled"] > 0 and cmp["detectable_points_3_seeds"] > 0
    assert "### The ablation at the level of training seeds" in (tree / "results/RESULTS.md").read_text()
    write(tree / "results/sim/xsvla_s1.json", sim_json(ALL, xs))  # seed 0's checkpoint under seed 1's name
    with pytest.raises(SystemExit, match="training seed 1, its checkpoint trained with 0"):
        results.main(["--results", str(tree / "results"), "--readme", ""])


def test_operator_test_costs_and_what_the_latent_removes_per_seed(tree):
    assert "Not run yet" in results.operators_md(None)[0]
    goal = lambda k: sim_json({"tabletop_goal": k}, {**TRAIN, "init": "none"})
    # successes of 10 per arm and seed: vanilla loses 6 and 4 to three operators, the latent 1 and 2
    for seed, (v1, v3, l1, l3) in enumerate([(9, 3, 8, 7), (8, 4, 6, 4)]):
        for arm, k in (("1op_vanilla", v1), ("3op_vanilla", v3), ("1op_latent", l1), ("3op_latent", l3)):
            write(tree / f"results/studies/operators/op_goal_{arm}_s{seed}.json", goal(k))
    results.main(["--results", str(tree / "results"), "--readme", ""])
    op = json.loads((tree / "results/ablation.json").read_text())["operator_test"]
    assert op["suite"] == "goal" and list(op["arms"]["3op_latent"]["seeds"]) == ["0", "1"]
    assert op["arms"]["1op_vanilla"]["mean"] == pytest.approx(0.85)
    cost = op["cost_of_three_operators"]
    assert cost["vanilla"]["mean_points"] == pytest.approx(50.0) and cost["latent"]["mean_points"] == pytest.approx(15.0)
    assert op["cost_removed_by_the_latent"]["points"] == pytest.approx(35.0)
    assert op["cost_removed_by_the_latent"]["permutation_p"] == pytest.approx(1 / 3)  # 2 + 2 seeds: the floor
    assert op["latent_vs_vanilla_three_operators"]["points"] == pytest.approx(20.0)
    md = (tree / "results/RESULTS.md").read_text()
    assert "| LFM only, three operators | 0, 1 | 70.0, 40.0 | 55.0 |" in md and "removes +35.0 points" in md
    write(tree / "results/studies/operators/op_spatial_1op_vanilla_s0.json", goal(5))  # a second suite
    with pytest.raises(SystemExit, match="several suites"):
        results.main(["--results", str(tree / "results"), "--readme", ""])
