"""lfm.py: smoke checkpoint, exact resume, torchrun (gloo), --init transfer report, schedules, loss composition,
clear errors (missing feature, non-finite loss), Ctrl-C saving. Tiny preset on a tiny synthetic dataset."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import csd
import data
import lfm
import model
from synthetic import write_random_dataset
from analysis import bench
from xsvla import backbone, lerobot, runtime
from xsvla.teacher import tokenizer_corpus

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["pick up the red cube and place it on the plate", "put the blue cylinder in the bowl"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> str:
    """4 episodes x 12 frames of 32 px frames written with lerobot.DatasetWriter (no simulator needed)."""
    return write_random_dataset(tmp_path_factory.mktemp("ds") / "tiny_demos", 4, 12, TASKS)


@pytest.fixture(scope="module")
def straight(dataset, tmp_path_factory) -> Path:
    """An uninterrupted 4-step smoke run (2 DataLoader workers)."""
    out = tmp_path_factory.mktemp("straight") / "a.ckpt"
    run(dataset, out, "--num_workers", "2")
    return out


def run(dataset, out, *flags):
    """One in-process lfm.py run; one torch thread, so every run here computes identically (and fast on 2 cores)."""
    return lfm.main(["--smoke", "--dataset", dataset, "--out", str(out), "--threads", "1", *flags])


def metrics(out) -> list[dict]:
    path = Path(out).with_name(Path(out).name + ".metrics.jsonl")
    return [json.loads(l) for l in path.read_text().splitlines()]


def train_lines(out) -> list[dict]:
    return [m for m in metrics(out) if "loss" in m]


def test_schedules_exact():
    # lambda_KL: 0 at step 0, linear to the target at the warmup's end, constant after (paper: 10,000 steps)
    assert [lfm.kl_weight_at(s, 0.01, 10_000) for s in (0, 1, 2500, 5000, 10_000, 160_000)] == \
        pytest.approx([0.0, 1e-6, 0.0025, 0.005, 0.01, 0.01], rel=1e-12, abs=0)
    assert lfm.kl_weight_at(0, 0.5, 0) == 0.5
    # lr: linear warmup to the peak, cosine to min_lr at the last step
    assert [runtime.lr_at(s, 1e-3, 1e-5, 4, 14) for s in (0, 1, 3)] == [2.5e-4, 5e-4, 1e-3]
    assert runtime.lr_at(4, 1e-3, 1e-5, 4, 14) == 1e-3
    assert math.isclose(runtime.lr_at(8, 1e-3, 1e-5, 4, 14), 1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + math.cos(math.pi * 4 / 9)))
    assert runtime.lr_at(13, 1e-3, 1e-5, 4, 14) == 1e-5
    # the tiny preset keeps the paper's warmup / length ratio
    assert lfm.TrainConfig(steps=3200).resolved().kl_warmup_steps == 200
    assert lfm.TrainConfig(preset="paper").resolved().kl_warmup_steps == 10_000


def test_named_budgets_set_steps_and_the_kl_warmup():
    cfg = lfm.TrainConfig(budget="3h").resolved()
    assert (cfg.steps, cfg.kl_warmup_steps, cfg.budget) == (16000, 1000, "3h")  # warmup keeps 10k / 160k
    assert lfm.TrainConfig(budget="3h", steps=10).resolved().steps == 10  # an explicit flag wins
    assert lfm.TrainConfig().resolved().steps == lfm.PRESETS["tiny"]["steps"]
    with pytest.raises(ValueError, match="--budget"):
        lfm.TrainConfig(budget="2h").resolved()
    with pytest.raises(ValueError, match="--preset tiny"):
        lfm.TrainConfig(budget="3h", preset="paper").resolved()


def test_bool_flags_parse_as_in_csd_and_bench():
    assert lfm.TrainConfig.from_args(["--no_latent"])[0].no_latent is True
    assert lfm.TrainConfig.from_args(["--no_latent", "false"])[0].no_latent is False
    assert bench.parse_args(["--train"]).train is True and bench.parse_args(["--train", "0"]).train is False
    for parse, argv in ((lfm.TrainConfig.from_args, ["--resume", "maybe"]), (lfm.TrainConfig.from_args, ["--freeze_vision", "on"]),
                        (bench.parse_args, ["--train", "nope"])):
        with pytest.raises(SystemExit):  # was silently false
            parse(argv)


def test_sampler_is_a_pure_function_of_seed_step_rank():
    a = runtime.StepBatchSampler(20, 3, seed=1, start=0, stop=6)
    b = runtime.StepBatchSampler(20, 3, seed=1, start=4, stop=6)
    assert list(a)[4:] == list(b)
    epoch0 = sum(list(a)[:6], [])
    assert len(set(epoch0)) == 18  # no frame twice within an epoch
    r0, r1 = (runtime.StepBatchSampler(20, 3, seed=1, start=0, stop=3, rank=r, world=2) for r in (0, 1))
    for x, y in zip(r0, r1):
        assert not set(x) & set(y)  # ranks see disjoint shards


def test_smoke_writes_loadable_checkpoint_and_composes_the_loss(dataset, straight):
    out = straight
    policy = model.XSVLA.from_pretrained(str(out))
    assert set(policy.stats) == {lerobot.STATE_KEY, lerobot.ACTION_KEY}
    assert len(policy.stats[lerobot.STATE_KEY]["mean"]) == 8 and len(policy.stats[lerobot.ACTION_KEY]["mean"]) == 7
    assert json.loads((out / "config.json").read_text())  # the HF-layout config is there
    assert torch.load(out / lfm.TRAIN_STATE, weights_only=True)["step"] == 4
    lines = train_lines(out)
    assert [m["step"] for m in lines] == [1, 2, 3, 4]
    # smoke: kl warmup 1 step, so lambda_KL = 0 at step 0, then the preset's weight
    w = lfm.TrainConfig.kl_weight
    assert [m["kl_weight"] for m in lines] == [0.0, w, w, w]
    for m in lines:  # L = lambda_FM * L_FM + lambda_KL * L_KL with lambda_FM = 1
        assert math.isclose(m["loss"], m["flow_loss"] + m["kl_weight"] * m["kl"], rel_tol=1e-5, abs_tol=1e-7)
        assert m["kl"] > 0 and m["samples_per_s"] > 0 and 0 <= m["data_wait_frac"] <= 1
    evals = [m for m in metrics(out) if "eval_flow_loss_z0" in m]
    assert [m["step"] for m in evals] == [2, 4] and all(m["eval_split"] == "heldout" for m in evals)
    assert evals[-1]["eval_flow_loss_z"] != evals[-1]["eval_flow_loss_z0"]  # z = 0 really replaces the posterior
    batch = next(iter(torch.utils.data.DataLoader(
        data.ChunkDataset(lerobot.LeRobotDataset(dataset), policy.cfg.chunk_size, stats=policy.stats,
                          image_size=policy.cfg.image_size), batch_size=2)))
    b = lfm.to_device(batch, policy, torch.device("cpu"))
    assert policy.sample_actions(b).shape == (2, policy.cfg.chunk_size, 7)


def test_diagnose_reports_the_paired_z_losses_without_training(dataset, straight, capsys):
    before = (straight / "model.safetensors").read_bytes()
    res = run(dataset, straight, "--diagnose")
    assert res["step"] == 4 and res["split"] == "heldout" and res["frames"] > 0
    for k in ("flow_loss_z", "flow_loss_z0", "flow_loss_zprior"):
        assert math.isfinite(res[k]) and res[k] > 0
    assert res["flow_loss_zprior"] != res["flow_loss_z0"]  # a prior sample is not z = 0
    assert math.isclose(res["zprior_gap"], res["flow_loss_zprior"] / res["flow_loss_z"] - 1, rel_tol=1e-9)
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == 4
    assert (straight / "model.safetensors").read_bytes() == before  # nothing trained or written
    with pytest.raises(SystemExit, match="not an lfm.py checkpoint"):
        run(dataset, straight.parent / "missing.ckpt", "--diagnose")


def test_no_latent_loss_is_the_flow_loss(dataset, tmp_path):
    out = tmp_path / "fm.ckpt"
    run(dataset, out, "--no_latent", "--steps", "2")
    assert model.XSVLA.from_pretrained(str(out)).cfg.use_latent is False
    auto = "bf16" if runtime.use_bf16("auto", torch.device("cpu")) else "fp32"  # this CPU's rule, recorded
    assert json.loads((out / "config.json").read_text())["train_config"]["precision"] == auto
    for m in train_lines(out):
        assert m["kl"] == 0.0 and m["loss"] == m["flow_loss"]


def test_ctrl_c_saves_and_resume_gives_the_same_losses_as_a_straight_run(dataset, straight, tmp_path, monkeypatch):
    out = tmp_path / "resumed.ckpt"
    step = lfm.kl_weight_at  # called once per update, with its 0-based index

    def interrupted(i, *args):  # Ctrl-C arrives after 2 steps
        if i == 2:
            raise KeyboardInterrupt
        return step(i, *args)

    monkeypatch.setattr(lfm, "kl_weight_at", interrupted)
    with pytest.raises(SystemExit) as e:
        run(dataset, out, "--save_every", "100")
    assert e.value.code == 130
    assert torch.load(out / lfm.TRAIN_STATE, weights_only=True)["step"] == 2  # saved on the way out
    monkeypatch.setattr(lfm, "kl_weight_at", step)
    run(dataset, out, "--resume")
    keys = ("step", "loss", "flow_loss", "kl", "lr", "grad_norm")
    a = [tuple(m[k] for k in keys) for m in train_lines(straight)]
    b = [tuple(m[k] for k in keys) for m in train_lines(out)]
    assert len(a) == 4 and a == b  # exact, and independent of the number of DataLoader workers (2 vs 0)
    with pytest.raises(SystemExit) as e:
        run(dataset, tmp_path / "none.ckpt", "--resume")
    assert "--resume" in str(e.value)


def test_ema_decay_warms_up_and_averages():
    assert lfm.ema_decay_at(0, 0.999) == 0.1 and lfm.ema_decay_at(90, 0.999) == 0.91
    assert lfm.ema_decay_at(10**6, 0.999) == 0.999
    net = torch.nn.Linear(1, 1, bias=False)
    ema = lfm.make_ema(net, 0.5)
    for w in (1.0, 3.0, 5.0):
        net.weight.data.fill_(w)
        ema.update_parameters(net)
    first = 1.0 * 2 / 11 + 3.0 * 9 / 11  # the first update copies; then decay min(0.5, 2/11), then min(0.5, 3/12)
    assert math.isclose(ema.module.weight.item(), 0.25 * first + 0.75 * 5.0, rel_tol=1e-6)


def test_ema_is_what_is_saved_and_evaluated_and_resumes_exactly(dataset, tmp_path, monkeypatch):
    straight, out = tmp_path / "ema.ckpt", tmp_path / "ema_resumed.ckpt"
    run(dataset, straight, "--ema_decay", "0.9")
    state = torch.load(straight / lfm.TRAIN_STATE, weights_only=True)
    saved = model.XSVLA.from_pretrained(str(straight)).state_dict()
    assert state["ema_updates"] == 4 and state["ema_decay"] == 0.9
    assert any(not torch.equal(v, saved[k]) for k, v in state["weights"].items())  # the average, not the last weights
    evals = [m for m in metrics(straight) if "eval_flow_loss_z0" in m]
    assert all(m["eval_flow_loss_z"] != m["eval_raw_flow_loss_z"] for m in evals)  # both curves, not one twice
    step = lfm.kl_weight_at

    def interrupted(i, *args):
        if i == 2:
            raise KeyboardInterrupt
        return step(i, *args)

    monkeypatch.setattr(lfm, "kl_weight_at", interrupted)
    with pytest.raises(SystemExit):
        run(dataset, out, "--ema_decay", "0.9", "--save_every", "100")
    monkeypatch.setattr(lfm, "kl_weight_at", step)
    with pytest.raises(SystemExit, match="--ema_decay 0.9"):
        run(dataset, out, "--resume")
    run(dataset, out, "--resume", "--ema_decay", "0.9")
    resumed = model.XSVLA.from_pretrained(str(out)).state_dict()
    assert all(torch.equal(v, resumed[k]) for k, v in saved.items())
    raw = torch.load(out / lfm.TRAIN_STATE, weights_only=True)["weights"]
    assert all(torch.equal(v, raw[k]) for k, v in state["weights"].items())
    with pytest.raises(SystemExit, match="--ema_decay 1.0: expected a value in"):
        run(dataset, tmp_path / "bad.ckpt", "--ema_decay", "1")


def test_z_dropout_trains_and_is_recorded(dataset, tmp_path):
    out = tmp_path / "zdrop.ckpt"
    run(dataset, out, "--z_dropout", "0.5", "--steps", "2")
    assert json.loads((out / "config.json").read_text())["xsvla"]["z_dropout"] == 0.5
    assert model.load_policy(out).cfg.z_dropout == 0.5


def test_missing_feature_fails_before_training(dataset, tmp_path):
    out = tmp_path / "x.ckpt"
    with pytest.raises(SystemExit) as e:
        run(dataset, out, "--state_key", "observation.joint_pos")
    msg = str(e.value)
    assert "observation.joint_pos" in msg and "--state_key" in msg and "\n" not in msg
    assert not out.exists()


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(dataset, tmp_path, monkeypatch):
    out, calls = tmp_path / "nan.ckpt", {"n": 0}
    forward = model.XSVLA.forward

    def poisoned(self, batch, *args, **kwargs):
        loss, m = forward(self, batch, *args, **kwargs)
        if self.training:
            calls["n"] += 1
            if calls["n"] == 2:
                loss = loss * float("nan")
        return loss, m

    monkeypatch.setattr(model.XSVLA, "forward", poisoned)
    with pytest.raises(SystemExit) as e:
        run(dataset, out, "--save_every", "1", "--eval_every", "100")
    assert "non-finite" in str(e.value) and "step 2" in str(e.value) and "(step 1)" in str(e.value)
    assert torch.load(out / lfm.TRAIN_STATE, weights_only=True)["step"] == 1
    model.XSVLA.from_pretrained(str(out))


def test_init_from_csd_checkpoint_prints_the_transfer_report(dataset, tmp_path, capsys):
    csd = tmp_path / "csd.ckpt"
    vlm, processor = backbone.load_vlm("tiny")
    vlm.save_pretrained(csd)
    processor.save_pretrained(csd)
    (csd / "csd_config.json").write_text(json.dumps({"command": "python csd.py --steps 7"}))
    run(dataset, tmp_path / "b.ckpt", "--init", str(csd), "--steps", "1")
    text = capsys.readouterr().out
    assert "transfer report" in text and "copied" in text and "skipped" in text
    saved = json.loads((tmp_path / "b.ckpt" / "config.json").read_text())["train_config"]  # both stages' commands
    assert saved["init_command"] == "python csd.py --steps 7"
    assert saved["command"].startswith("python lfm.py --smoke") and f"--init {csd}" in saved["command"]
    with pytest.raises(SystemExit) as e:
        run(dataset, tmp_path / "c.ckpt", "--init", str(tmp_path / "nowhere"))
    assert "--init" in str(e.value)


def test_every_row_tokenizes_alike_whatever_its_initialisation(dataset, straight):
    # --init none builds the tokenizer the CSD student has on this dataset (its prompts and instructions), so the
    # ablation's rows from random weights and from a student differ in weights only
    fresh = model.XSVLA.from_pretrained(str(straight)).processor.tokenizer
    ds = lerobot.LeRobotDataset(dataset)
    _, student = csd.load_student("tiny", 32, 0, tokenizer_corpus(ds.tasks))
    bpe = lambda tok: json.loads(tok.backend_tokenizer.to_str())["model"]  # vocabulary and merges
    assert bpe(fresh) == bpe(student.tokenizer) and fresh.get_vocab() == student.tokenizer.get_vocab()
    plain = backbone.build_tiny_tokenizer()  # the tokenizer such a row had before: other ids, longer prompts
    assert fresh(TASKS[0])["input_ids"] != plain(TASKS[0])["input_ids"]
    assert len(fresh(csd.TRAIN_PROMPT)["input_ids"]) < len(plain(csd.TRAIN_PROMPT)["input_ids"])


def test_init_refuses_a_policy_checkpoint(dataset, straight, tmp_path):
    with pytest.raises(SystemExit) as e:  # checked before from_pretrained (which would build a huge default VLM)
        run(dataset, tmp_path / "d.ckpt", "--init", str(straight))
    assert "'smolvlm'" in str(e.value) and "--resume" in str(e.value)


def test_torchrun_two_processes_gloo(dataset, tmp_path):
    out = tmp_path / "ddp.ckpt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "lfm.py"), "--smoke", "--dataset", dataset, "--out", str(out), "--steps", "2"]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "effective batch 4" in r.stdout
    assert torch.load(out / lfm.TRAIN_STATE, weights_only=True)["step"] == 2
    model.XSVLA.from_pretrained(str(out))
    assert [m["step"] for m in train_lines(out)] == [1, 2]  # only rank 0 wrote


@pytest.mark.slow
@pytest.mark.parametrize("group_sigterm", [False, True])
def test_real_signal_with_workers_saves(dataset, tmp_path, group_sigterm):
    """A real Ctrl-C (SIGINT to the leader) or a SIGTERM to the whole process group (`pkill -f lfm.py`, a
    scheduler), DataLoader workers included, while they run: saved, exit code 130."""
    import signal
    import time
    out = tmp_path / "sig.ckpt"
    cmd = [sys.executable, str(ROOT / "lfm.py"), "--smoke", "--dataset", dataset, "--out", str(out), "--steps", "1000",
           "--num_workers", "2", "--save_every", "10000", "--eval_every", "10000"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=group_sigterm)
    log = tmp_path / "sig.ckpt.metrics.jsonl"
    deadline = time.time() + 200
    while time.time() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 2):
        time.sleep(0.5)
    if group_sigterm:
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, text[-2000:]
    step = torch.load(out / lfm.TRAIN_STATE, weights_only=True)["step"]
    assert step >= 2 and "interrupted at step" in text
