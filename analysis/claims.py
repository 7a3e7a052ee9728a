"""The comparisons results.py prints as claim lines, one per question the write-up (docs/EXPERIMENTS.md) argues.

Each is (row a, row b, what a - b measures, the column compared, the paper's pair of results.PAPER_LIBERO rows or
None where the paper makes no such comparison). A row is a file stem under results/sim/ or a tuple of stems pooled
(results.claim_side). results.py prints a - b in points with both 95 % intervals and, where the two sides ran the
same episodes, the paired count and McNemar test.
"""


def new_layouts(stem: str) -> tuple[str, ...]:
    """One policy's files on init states 0-9, 10-19 (--seed 10) and 20-39 (--seed 20), pooled in a claim."""
    return stem, f"{stem}_seed10", f"{stem}_seed20"


def all_layouts(stem: str) -> tuple[str, ...]:
    """One policy's files on its training layouts and on new layouts 0-39, pooled in a claim."""
    return (f"{stem}_train_layouts",) + new_layouts(stem)


CLAIMS = (
    ("xsvla", "vanilla", "the full method against the baseline (CSD and LFM together)", "Avg", ("xsvla", "vanilla")),
    ("csd_only", "vanilla", "CSD without LFM", "Avg", ("csd_only", "vanilla")),
    ("xsvla", "lfm_only", "CSD with LFM", "Avg", ("xsvla", "lfm_only")),
    ("xsvla", "image_only", "spatial labels vs image-only pretraining", "Avg", ("xsvla", "image_only")),
    ("lfm_only", "vanilla", "LFM without CSD", "Avg", ("lfm_only", "vanilla")),
    ("xsvla", "csd_only", "LFM with CSD", "Avg", ("xsvla", "csd_only")),
    ("image_only", "lfm_only", "image-only pretraining vs none, both with LFM", "Avg", ("image_only", "lfm_only")),
    # the latent's own test: one Goal task, 20 demonstrations by one operator (record.py --styles right_mid) or by
    # the three on the same layouts, 1,200 steps at lr 3e-4, one thread; each side pools its 20 training layouts
    # and 20 new init states
    (("probe_goal0_3op_latent_train_layouts", "probe_goal0_3op_latent"),
     ("probe_goal0_3op_train_layouts", "probe_goal0_3op"), "LFM without CSD, one Goal task, three operators",
     "Goal", ("lfm_only", "vanilla")),
    (("probe_goal0_1op_latent_train_layouts", "probe_goal0_1op_latent"),
     ("probe_goal0_1op_train_layouts", "probe_goal0_1op"), "LFM without CSD, one Goal task, one operator",
     "Goal", ("lfm_only", "vanilla")),
    (("probe_goal0_1op_train_layouts", "probe_goal0_1op"), ("probe_goal0_3op_train_layouts", "probe_goal0_3op"),
     "one operator vs three, no latent, one Goal task", "Goal", None),
    (("probe_goal0_1op_latent_train_layouts", "probe_goal0_1op_latent"),
     ("probe_goal0_3op_latent_train_layouts", "probe_goal0_3op_latent"),
     "one operator vs three, with the latent, one Goal task", "Goal", None),
    # stage 2's peak learning rate: the tiny preset's 1e-3 (cosine to 1e-4) against 3e-4 (cosine to 3e-5), its value
    # before, same 3,000 steps; then the paper's comparisons at 3e-4
    ("xsvla", "xsvla_lr3e-4", "lr 1e-3 vs 3e-4, the full method", "Avg", None),
    ("vanilla", "vanilla_lr3e-4", "lr 1e-3 vs 3e-4, the baseline", "Avg", None),
    ("csd_only", "csd_only_lr3e-4", "lr 1e-3 vs 3e-4, CSD w/o LFM", "Avg", None),
    ("lfm_only", "lfm_only_lr3e-4", "lr 1e-3 vs 3e-4, LFM only", "Avg", None),
    ("xsvla_lr3e-4", "vanilla_lr3e-4", "the full method against the baseline, both at lr 3e-4", "Avg",
     ("xsvla", "vanilla")),
    ("csd_only_lr3e-4", "vanilla_lr3e-4", "CSD without LFM, both at lr 3e-4", "Avg", ("csd_only", "vanilla")),
    ("xsvla_lr3e-4", "lfm_only_lr3e-4", "CSD with LFM, both at lr 3e-4", "Avg", ("xsvla", "lfm_only")),
    ("lfm_only_lr3e-4", "vanilla_lr3e-4", "LFM without CSD, both at lr 3e-4", "Avg", ("lfm_only", "vanilla")),
    ("xsvla_lr3e-4", "csd_only_lr3e-4", "LFM with CSD, both at lr 3e-4", "Avg", ("xsvla", "csd_only")),
    # the same on layouts=random, the suite's first protocol (every object anywhere on the table)
    ("csd_only_random", "vanilla_random", "CSD without LFM, layouts=random", "Avg", ("csd_only", "vanilla")),
    ("xsvla_random", "lfm_only_random", "CSD with LFM, layouts=random", "Avg", ("xsvla", "lfm_only")),
    ("xsvla_random", "image_only_random", "spatial labels vs image-only pretraining, layouts=random", "Avg",
     ("xsvla", "image_only")),
    ("lfm_only_random", "vanilla_random", "LFM without CSD, layouts=random", "Avg", ("lfm_only", "vanilla")),
    ("xsvla_random", "csd_only_random", "LFM with CSD, layouts=random", "Avg", ("xsvla", "csd_only")),
    # the named budgets: --budget 1h (5,000 steps) and 3h (16,000 steps); first on the default protocol at the
    # preset's lr, then the earlier runs on layouts=random at lr 3e-4
    ("lfm_only_1h", "vanilla_1h", "LFM without CSD, --budget 1h", "Avg", ("lfm_only", "vanilla")),
    ("lfm_only_1h", "lfm_only", "--budget 1h vs the default 3,000 steps, LFM only", "Avg", None),
    ("vanilla_1h", "vanilla", "--budget 1h vs the default 3,000 steps, the baseline", "Avg", None),
    ("vanilla_1h_s1", "vanilla_1h", "run to run: the baseline at --budget 1h trained with --seed 1 vs seed 0", "Avg",
     None),
    ("vanilla_3h", "vanilla_1h", "--budget 3h vs 1h, the baseline", "Avg", None),
    ("vanilla_3h_step12000", "vanilla_3h_step8000", "the baseline's --budget 3h run, its save at step 12,000 vs "
     "8,000", "Avg", None),
    ("vanilla_3h", "vanilla_3h_step12000", "the baseline's --budget 3h run, its end (16,000) vs its save at 12,000",
     "Avg", None),
    # LFM only at --budget 3h with lambda_KL 10 and z dropout 0.5, trained with --ema_decay 0.999: the average it saved
    # and its trained weights (one run), then against vanilla at the same budget (seed 0 each: one run a side)
    ("lfm_only_3h_ema", "lfm_only_3h", "the weights' average (--ema_decay 0.999) vs the trained weights, LFM only at "
     "--budget 3h (lambda_KL 10, z dropout 0.5), one run", "Avg", None),
    ("lfm_only_3h", "vanilla_3h", "LFM only (lambda_KL 10, z dropout 0.5) vs the baseline, both --budget 3h, one "
     "seed each", "Avg", ("lfm_only", "vanilla")),
    # the same LFM-only command on training seed 1 (its saved average): two seeds of one recipe, the seed spread
    ("lfm_only_3h_ema_s1", "lfm_only_3h_ema", "training seed 1 vs seed 0 of one recipe, LFM only at --budget 3h "
     "(lambda_KL 10, z dropout 0.5, --ema_decay 0.999): the spread between seeds, not a difference of recipes",
     "Avg", None),
    ("vanilla_3h_eval_random", "vanilla_1h_eval_random", "--budget 3h vs 1h, the baseline, both evaluated on "
     "layouts=random", "Avg", None),
    ("csd_only_random_1h", "vanilla_random_1h", "CSD without LFM, --budget 1h, layouts=random, lr 3e-4", "Avg",
     ("csd_only", "vanilla")),
    ("csd_only_random_3h", "vanilla_random_3h", "CSD without LFM, --budget 3h, layouts=random, lr 3e-4", "Avg",
     ("csd_only", "vanilla")),
    ("xsvla_random_3h", "csd_only_random_3h", "LFM with CSD, --budget 3h, layouts=random, lr 3e-4", "Avg",
     ("xsvla", "csd_only")),
    # the spatial suite alone, 100 demonstrations, 6,000 steps, nothing held out (docs/EXPERIMENTS.md)
    ("spatial100_6k_train_layouts", "spatial100_6k_vanilla_train_layouts",
     "CSD without LFM, spatial suite, its training layouts", "Spatial", ("csd_only", "vanilla")),
    ("spatial100_6k", "spatial100_6k_vanilla", "CSD without LFM, spatial suite, new layouts", "Spatial",
     ("csd_only", "vanilla")),
    ("spatial100_6k_latent_train_layouts", "spatial100_6k_train_layouts",
     "LFM with CSD, spatial suite, its training layouts", "Spatial", ("xsvla", "csd_only")),
    # the same with 64 image tokens per camera and the 69.6 % student csd_tiny64_12k.ckpt
    ("spatial100_6k_tiny64csd_train_layouts", "spatial100_6k_tiny64_vanilla_train_layouts",
     "CSD without LFM, spatial suite, 64 image tokens, its training layouts", "Spatial", ("csd_only", "vanilla")),
    ("spatial100_6k_tiny64csd", "spatial100_6k_tiny64_vanilla", "CSD without LFM, spatial suite, 64 image tokens, "
     "new layouts", "Spatial", ("csd_only", "vanilla")),
    # the demonstrations themselves: operators whose grasps land up to 4 cm off centre (record.py --grasp_jitter)
    ("spatial100_aim4_6k_vanilla_train_layouts", "spatial100_6k_vanilla_r2_train_layouts",
     "off-centre grasps in the demonstrations, spatial suite, its training layouts", "Spatial", None),
    ("spatial100_aim4_6k_vanilla", "spatial100_6k_vanilla_r2", "off-centre grasps in the demonstrations, spatial "
     "suite, new layouts", "Spatial", None),
    # CSD on the off-centre recording: the 66.2 % wide 64-token student against no CSD (16 tokens: two changes)
    ("spatial100_aim4_6k_tiny64wcsd_train_layouts", "spatial100_aim4_6k_vanilla_train_layouts",
     "CSD without LFM (64-token wide student vs none at 16 tokens), off-centre grasps, spatial suite, its training "
     "layouts", "Spatial", ("csd_only", "vanilla")),
    ("spatial100_aim4_6k_tiny64wcsd", "spatial100_aim4_6k_vanilla", "CSD without LFM (64-token wide student vs "
     "none at 16 tokens), off-centre grasps, spatial suite, new layouts", "Spatial", ("csd_only", "vanilla")),
    # the clean pair: the same 64-token wide geometry without CSD, same schedule, stopped at the same step (5,239)
    ("spatial100_aim4_6k_tiny64wcsd_train_layouts", "spatial100_aim4_6k_tiny64wvanilla_train_layouts",
     "CSD without LFM (same 64-token wide geometry), off-centre grasps, spatial suite, its training layouts",
     "Spatial", ("csd_only", "vanilla")),
    ("spatial100_aim4_6k_tiny64wcsd", "spatial100_aim4_6k_tiny64wvanilla", "CSD without LFM (same 64-token wide "
     "geometry), off-centre grasps, spatial suite, new layouts", "Spatial", ("csd_only", "vanilla")),
    ("spatial100_aim4_6k_tiny64wcsd_seed10", "spatial100_aim4_6k_tiny64wvanilla_seed10", "CSD without LFM (same "
     "64-token wide geometry), off-centre grasps, spatial suite, new layouts 10-19 of each task (--seed 10)",
     "Spatial", ("csd_only", "vanilla")),
    ("spatial100_aim4_6k_tiny64wcsd_seed20", "spatial100_aim4_6k_tiny64wvanilla_seed20", "CSD without LFM (same "
     "64-token wide geometry), off-centre grasps, spatial suite, new layouts 20-39 of each task (--seed 20)",
     "Spatial", ("csd_only", "vanilla")),
    (new_layouts("spatial100_aim4_6k_tiny64wcsd"), new_layouts("spatial100_aim4_6k_tiny64wvanilla"), "CSD without "
     "LFM (same 64-token wide geometry), off-centre grasps, spatial suite, new layouts 0-39 of each task pooled",
     "Spatial", ("csd_only", "vanilla")),
    # a second training seed of the no-CSD side (lfm.py --seed 1: another random init and data order)
    ("spatial100_aim4_6k_tiny64wvanilla_s1_train_layouts", "spatial100_aim4_6k_tiny64wvanilla_train_layouts",
     "run to run: the same no-CSD recipe trained with --seed 1 vs seed 0, spatial suite, its training layouts",
     "Spatial", None),
    ("spatial100_aim4_6k_tiny64wcsd_train_layouts", "spatial100_aim4_6k_tiny64wvanilla_s1_train_layouts",
     "CSD without LFM (same 64-token wide geometry) vs the no-CSD seed-1 run, spatial suite, its training layouts",
     "Spatial", ("csd_only", "vanilla")),
    (new_layouts("spatial100_aim4_6k_tiny64wcsd"), new_layouts("spatial100_aim4_6k_tiny64wvanilla_s1"), "CSD "
     "without LFM (same 64-token wide geometry) vs the no-CSD seed-1 run, spatial suite, new layouts 0-39 pooled",
     "Spatial", ("csd_only", "vanilla")),
    # a second seed of the CSD side (csd.py --seed 1 student, lfm.py --seed 1), and both seeds of each side pooled
    ("spatial100_aim4_6k_tiny64wcsd_s1_train_layouts", "spatial100_aim4_6k_tiny64wcsd_train_layouts",
     "run to run: the CSD recipe with seed 1 in both stages vs seed 0, spatial suite, its training layouts",
     "Spatial", None),
    (new_layouts("spatial100_aim4_6k_tiny64wcsd_s1"), new_layouts("spatial100_aim4_6k_tiny64wcsd"), "run to run: "
     "the CSD recipe with seed 1 in both stages vs seed 0, spatial suite, new layouts 0-39 pooled", "Spatial", None),
    (tuple(f"spatial100_aim4_6k_tiny64wcsd{s}_train_layouts" for s in ("", "_s1")),
     tuple(f"spatial100_aim4_6k_tiny64wvanilla{s}_train_layouts" for s in ("", "_s1")), "CSD without LFM (same "
     "64-token wide geometry), two training seeds a side pooled, spatial suite, its training layouts", "Spatial",
     ("csd_only", "vanilla")),
    (sum((new_layouts(f"spatial100_aim4_6k_tiny64wcsd{s}") for s in ("", "_s1")), ()),
     sum((new_layouts(f"spatial100_aim4_6k_tiny64wvanilla{s}") for s in ("", "_s1")), ()), "CSD without LFM (same "
     "64-token wide geometry), two training seeds a side pooled, spatial suite, new layouts 0-39", "Spatial",
     ("csd_only", "vanilla")),
    # XS-VLA on the same setup: the CSD seed-0 run with the latent on (same student, recording, schedule, seed)
    ("spatial100_aim4_6k_tiny64wxsvla_train_layouts", "spatial100_aim4_6k_tiny64wcsd_train_layouts", "LFM with CSD "
     "(the CSD seed-0 run with the latent on), off-centre grasps, spatial suite, its training layouts", "Spatial",
     ("xsvla", "csd_only")),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla"), new_layouts("spatial100_aim4_6k_tiny64wcsd"), "LFM with CSD "
     "(the CSD seed-0 run with the latent on), off-centre grasps, spatial suite, new layouts 0-39 pooled", "Spatial",
     ("xsvla", "csd_only")),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla"),
     sum((new_layouts(f"spatial100_aim4_6k_tiny64wcsd{s}") for s in ("", "_s1")), ()), "LFM with CSD (one seed) vs "
     "the two CSD seeds pooled, off-centre grasps, spatial suite, new layouts 0-39", "Spatial", ("xsvla", "csd_only")),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla"),
     sum((new_layouts(f"spatial100_aim4_6k_tiny64wvanilla{s}") for s in ("", "_s1")), ()), "XS-VLA (CSD + LFM, one "
     "seed) vs the two no-CSD, no-latent seeds pooled, off-centre grasps, spatial suite, new layouts 0-39", "Spatial",
     ("xsvla", "vanilla")),
    # the same XS-VLA checkpoint sampled with z ~ N(0, I) per chunk instead of the paper's z = 0 (analysis.prior_eval)
    ("spatial100_aim4_6k_tiny64wxsvla_zprior_train_layouts", "spatial100_aim4_6k_tiny64wxsvla_train_layouts",
     "z ~ N(0, I) vs z = 0 at inference, the XS-VLA checkpoint above, spatial suite, its training layouts",
     "Spatial", None),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla_zprior"), new_layouts("spatial100_aim4_6k_tiny64wxsvla"),
     "z ~ N(0, I) vs z = 0 at inference, the XS-VLA checkpoint above, spatial suite, new layouts 0-39 pooled",
     "Spatial", None),
    (all_layouts("spatial100_aim4_6k_tiny64wxsvla_zprior"), all_layouts("spatial100_aim4_6k_tiny64wxsvla"),
     "z ~ N(0, I) vs z = 0 at inference, the XS-VLA checkpoint above, spatial suite, training and new layouts pooled",
     "Spatial", None),
    # LFM without CSD: the no-CSD seed-0 run with the latent on (same geometry, recording, schedule, seed)
    ("spatial100_aim4_6k_tiny64wlfm_train_layouts", "spatial100_aim4_6k_tiny64wvanilla_train_layouts", "LFM without "
     "CSD (the no-CSD seed-0 run with the latent on), off-centre grasps, spatial suite, its training layouts",
     "Spatial", ("lfm_only", "vanilla")),
    (new_layouts("spatial100_aim4_6k_tiny64wlfm"), new_layouts("spatial100_aim4_6k_tiny64wvanilla"), "LFM without "
     "CSD (the no-CSD seed-0 run with the latent on), off-centre grasps, spatial suite, new layouts 0-39 pooled",
     "Spatial", ("lfm_only", "vanilla")),
    (new_layouts("spatial100_aim4_6k_tiny64wlfm"),
     sum((new_layouts(f"spatial100_aim4_6k_tiny64wvanilla{s}") for s in ("", "_s1")), ()), "LFM without CSD (one "
     "seed) vs the two no-CSD, no-latent seeds pooled, off-centre grasps, spatial suite, new layouts 0-39", "Spatial",
     ("lfm_only", "vanilla")),
    ("spatial100_aim4_6k_tiny64wxsvla_train_layouts", "spatial100_aim4_6k_tiny64wlfm_train_layouts", "CSD with LFM "
     "(both runs with the latent on, seed 0), off-centre grasps, spatial suite, its training layouts", "Spatial",
     ("xsvla", "lfm_only")),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla"), new_layouts("spatial100_aim4_6k_tiny64wlfm"), "CSD with LFM "
     "(both runs with the latent on, seed 0), off-centre grasps, spatial suite, new layouts 0-39 pooled", "Spatial",
     ("xsvla", "lfm_only")),
    # the LFM-only checkpoint sampled with z ~ N(0, I) (analysis/prior_eval.py), and both latent runs that way
    ("spatial100_aim4_6k_tiny64wlfm_zprior_train_layouts", "spatial100_aim4_6k_tiny64wlfm_train_layouts",
     "z ~ N(0, I) vs z = 0 at inference, the LFM-only checkpoint above, spatial suite, its training layouts",
     "Spatial", None),
    (new_layouts("spatial100_aim4_6k_tiny64wlfm_zprior"), new_layouts("spatial100_aim4_6k_tiny64wlfm"),
     "z ~ N(0, I) vs z = 0 at inference, the LFM-only checkpoint above, spatial suite, new layouts 0-39 pooled",
     "Spatial", None),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla_zprior"), new_layouts("spatial100_aim4_6k_tiny64wlfm_zprior"),
     "CSD with LFM, both sampled with z ~ N(0, I), off-centre grasps, spatial suite, new layouts 0-39 pooled",
     "Spatial", ("xsvla", "lfm_only")),
    (sum((all_layouts(f"spatial100_aim4_6k_tiny64w{n}_zprior") for n in ("xsvla", "lfm")), ()),
     sum((all_layouts(f"spatial100_aim4_6k_tiny64w{n}") for n in ("xsvla", "lfm")), ()), "z ~ N(0, I) vs z = 0 at "
     "inference, both latent checkpoints (XS-VLA, LFM only), spatial suite, training and new layouts pooled",
     "Spatial", None),
    # image-only pretraining + LFM: the XS-VLA recipe with the image-only student (csd.py --image_only)
    ("spatial100_aim4_6k_tiny64wxsvla_train_layouts", "spatial100_aim4_6k_tiny64wimage_only_train_layouts",
     "spatial labels vs image-only pretraining (both with the latent), off-centre grasps, spatial suite, its training "
     "layouts", "Spatial", ("xsvla", "image_only")),
    (new_layouts("spatial100_aim4_6k_tiny64wxsvla"), new_layouts("spatial100_aim4_6k_tiny64wimage_only"), "spatial "
     "labels vs image-only pretraining (both with the latent), off-centre grasps, spatial suite, new layouts 0-39 "
     "pooled", "Spatial", ("xsvla", "image_only")),
    ("spatial100_aim4_6k_tiny64wxsvla", "spatial100_aim4_6k_tiny64wimage_only", "spatial labels vs image-only "
     "pretraining (both with the latent), off-centre grasps, spatial suite, new layouts 0-9 (sim_eval.py's seed 0)",
     "Spatial", ("xsvla", "image_only")),
    ("spatial100_aim4_6k_tiny64wimage_only_train_layouts", "spatial100_aim4_6k_tiny64wlfm_train_layouts", "image-only "
     "pretraining vs none (both with the latent), off-centre grasps, spatial suite, its training layouts", "Spatial",
     ("image_only", "lfm_only")),
    ("spatial100_aim4_6k_tiny64wimage_only", "spatial100_aim4_6k_tiny64wlfm", "image-only pretraining vs none (both "
     "with the latent), off-centre grasps, spatial suite, new layouts 0-9 (sim_eval.py's seed 0)", "Spatial",
     ("image_only", "lfm_only")),
    (new_layouts("spatial100_aim4_6k_tiny64wimage_only"), new_layouts("spatial100_aim4_6k_tiny64wlfm"), "image-only "
     "pretraining vs none (both with the latent), off-centre grasps, spatial suite, new layouts 0-39 pooled",
     "Spatial", ("image_only", "lfm_only")),
    (all_layouts("spatial100_aim4_6k_tiny64wimage_only"), all_layouts("spatial100_aim4_6k_tiny64wlfm"), "image-only "
     "pretraining vs none (both with the latent), off-centre grasps, spatial suite, training and new layouts pooled",
     "Spatial", ("image_only", "lfm_only")),
    # the spatial recipe on all four suites (off-centre recording demos/tabletop_30_aim4, tiny64w student, 5,239 steps)
    ("tabletop30_aim4_6k_tiny64wxsvla_zprior", "tabletop30_aim4_6k_tiny64wxsvla", "z ~ N(0, I) vs z = 0 at "
     "inference, the full-suite XS-VLA checkpoint (off-centre recording, tiny64w student)", "Avg", None),
    ("tabletop30_aim4_6k_tiny64wxsvla", "tabletop30_aim4_6k_tiny64wcsd", "LFM with CSD, the spatial recipe on all "
     "four suites (off-centre recording, tiny64w eval-prompt-only student, 5,239 steps, seed 0)", "Avg",
     ("xsvla", "csd_only")),
    ("tabletop30_aim4_6k_tiny64wcsd", "tabletop30_aim4_6k_tiny64wvanilla", "CSD without LFM (same tiny64w geometry "
     "both sides), the spatial recipe on all four suites (off-centre recording, 5,239 steps, seed 0)", "Avg",
     ("csd_only", "vanilla")),
    ("tabletop30_aim4_6k_tiny64wcsd_demo_layouts_5ep", "tabletop30_aim4_6k_tiny64wvanilla_demo_layouts_5ep",
     "CSD without LFM (same tiny64w geometry both sides), the spatial recipe on all four suites, its training "
     "layouts (5 per task)", "Avg", ("csd_only", "vanilla")))
