"""Stage 2 of XS-VLA: Latent Flow Matching (LFM) training, from a CSD checkpoint to a policy.

Implements Method §Stage 2 and App. A.2 of the paper, with the transfer of App. A.1:
  theta_VLM(0) <- theta_CSD                      (--init csd.ckpt: model.load_csd_backbone)
  A_tau = (1 - tau) * eps + tau * A,  u = A - eps,  tau ~ Beta          (in model.XSVLA.forward)
  L_FM  = Huber_delta(v_theta(A_tau, o, z, tau) - u), padded steps masked (in model.XSVLA.forward)
  L_KL  = KL(q(z | A, c) || N(0, I))
  L     = lambda_FM * L_FM + lambda_KL(step) * L_KL,  lambda_KL linear from 0 over the first
          kl_warmup_steps (10,000 at paper scale), lambda_FM = 1.
Everything (vision, language, expert, CVAE) trains end to end. At inference z = 0, so the
held-out flow loss is logged with the posterior z, with z = 0 (the "z = 0 gap") and with a prior
sample (z_diagnostic): a decoder that leans on z shows both gaps; a collapsed latent shows a KL near 0
and no prior gap, and may still show a z = 0 gap (z = 0 is not a norm its decoder saw in training).

    python lfm.py --init csd.ckpt                        # embedded default (tiny) -> lfm.ckpt/
    python lfm.py --init none --out lfm_only.ckpt        # "LFM only": vanilla backbone
    python lfm.py --init csd.ckpt --no_latent --out csd_fm.ckpt   # "w/o LFM": plain flow matching
    python lfm.py --resume                               # continue lfm.ckpt/ with the same data order
    python lfm.py --smoke                                # a few steps, seconds
    python lfm.py --init csd.ckpt --budget 3h --out lfm_3h.ckpt   # 16,000 steps, at most about 3 h on the 2-core CPU
    python lfm.py --out lfm.ckpt --diagnose              # held-out flow loss: posterior z, z = 0, z ~ N(0, I)
    torchrun --nproc_per_node 8 lfm.py --preset paper --dataset HuggingFaceVLA/libero --init csd.ckpt

Choices where the paper is silent (named, with their source):
- optimiser AdamW, betas (0.9, 0.95), eps 1e-8, grad-norm clip 10, linear warmup then cosine
  decay to min_lr at the last step (SmolVLA's recipe, TrainConfig's defaults: lr 1e-4 -> 2.5e-6,
  1,000 warmup steps, weight decay 1e-10, batch 32 per process; the tiny preset prints what it
  changes). lambda_FM = 1 (only the ratio
  to lambda_KL matters; model flag --lambda_fm). The final lambda_KL = 10 is ACT's kl_weight (the
  paper gives only the warmup length; ACT's CVAE uses the same reductions, KL summed over the latent
  and averaged over the batch). In a probe of lambda_KL from 3e-3 to 10 (docs/EXPERIMENTS.md) the
  latent is bistable at 3e-3 and may leak the chunk through z; from 1e-2 up it is empty by step 500,
  and the tiny preset's z dropout (model.XSVLAConfig.z_dropout, not in the paper) keeps z = 0 an input
  the decoder trains on.
- bf16 autocast on CUDA and on a CPU with AMX or AVX-512 BF16 (runtime.cpu_bf16_matmul), fp32
  elsewhere, where bf16 would be converted and is slower (--dtype to force; the rule is
  runtime.use_bf16, which csd.py shares; the checkpoint records the precision it trained in).
- the tiny preset keeps the paper's ratio of KL warmup to training length (10k / 160k = 1/16)
  and says so at start.
- held-out diagnostics use the last `holdout_frac` of the episodes (data.split_episodes); the
  policy trains on the rest. `--holdout_frac 0` trains on every episode and then reports the
  diagnostic on training frames (labelled as such).
- data order is a pure function of (seed, step, rank) (runtime.StepBatchSampler): epoch e is a permutation seeded by
  (seed, e), step k of the epoch takes its k-th global batch and rank r its r-th slice; the
  model's random draws (tau, eps, z noise, dropout) are seeded by (seed, step, rank). So a
  resumed run repeats an uninterrupted one exactly on CPU (same thread count), and the order
  does not depend on the number of DataLoader workers.
- `--batch_size` is per process; the effective batch is batch_size x world size.
- `--ema_decay d` (off by default, as in SmolVLA): the checkpoint holds an exponential moving average of the
  weights (make_ema: torch's AveragedModel, decay min(d, (1 + n) / (10 + n)) after n updates, TensorFlow's rule),
  which sim_eval.py then loads and the held-out diagnostic scores (eval_*; the trained weights as eval_raw_*);
  the trained weights live in the training state, so --resume continues them exactly.
- no image augmentation by default (SmolVLA's; the paper names none for stage 2). `--random_shift N`
  moves each training image by up to N px (augment.random_shift, DrQ's), a study flag.
"""
import contextlib
import dataclasses
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

import data
import model
from sim import record
from xsvla import augment, lerobot, runtime

# ----------------------------------------------------------------------------- config
PAPER_STEPS, PAPER_KL_WARMUP = 160_000, 10_000  # App. A.2

def _kl_warmup_ratio(cfg) -> int:
    """The paper's KL warmup / training length, 10k / 160k, kept at any length (the tiny preset's rule)."""
    return max(1, round(cfg.steps * PAPER_KL_WARMUP / PAPER_STEPS))


# Each preset lists only what it changes from TrainConfig's defaults (the paper's, App. A.2 / SmolVLA); a value may be
# a function of the config resolved so far. tiny is sized for <= 45 min on a 2-core CPU (docs/MEASUREMENTS.md); its
# kl_weight is the paper preset's. Its peak lr 1e-3 (cosine to 1e-4) won a three-point sweep on one suite and, on
# the full suite, doubled the vanilla row and lifted XS-VLA from 11 % to 16.5 % against 3e-4 (docs/EXPERIMENTS.md).
# It decodes in the training process and gives every core to torch: with one loader worker beside one thread the
# step ran at 44 samples/s, with two threads and none at 80 (docs/MEASUREMENTS.md).
PRESETS = {
    "paper": {},
    "tiny": dict(steps=3000, lr=1e-3, min_lr=1e-4, warmup_steps=100, weight_decay=1e-2,
                 kl_warmup_steps=_kl_warmup_ratio, eval_every=250, eval_batches=4, save_every=250, num_workers=0),
}
# Named CPU budgets for the tiny preset: at most 1 h / 3 h on a 2-core CPU at 1.5 steps/s (batch 32;
# docs/MEASUREMENTS.md). `default` is the preset's own.
BUDGETS = {"default": {}, "1h": dict(steps=5000), "3h": dict(steps=16000)}
SMOKE = dict(steps=4, batch_size=2, warmup_steps=2, eval_every=2, eval_batches=1, save_every=2, num_workers=0)


@dataclass
class TrainConfig:
    preset: str = "tiny"  # model and training preset: tiny (the embedded default; it prints what it changes) | paper
    init: str = "none"  # stage-1 checkpoint folder (csd.ckpt/) whose backbone initialises the VLM, or "none"
    no_latent: bool = False  # "w/o LFM": no CVAE, no z token (standard SmolVLA flow matching)
    dataset: str = record.DEFAULT_DATASET  # LeRobot dataset folder or hub id; the embedded one is recorded if missing
    image_keys: str = ",".join(lerobot.LIBERO_IMAGE_KEYS)  # comma-separated camera features, in model order
    state_key: str = lerobot.STATE_KEY  # proprioceptive state feature
    action_key: str = lerobot.ACTION_KEY  # action feature
    holdout_frac: float = 0.1  # last fraction of episodes held out for the z = 0 diagnostic (0: none)
    out: str = "lfm.ckpt"  # checkpoint folder (written atomically)
    metrics: str = ""  # metrics.jsonl path; "" = <out>.metrics.jsonl beside out (as csd.py), copied into each checkpoint
    budget: str = "default"  # named budget for the tiny preset on the 2-core CPU: default (3,000 steps) | 1h | 3h
    steps: int = PAPER_STEPS  # optimiser steps in total (App. A.2: 160,000)
    stop_after: int = 0  # stop (and save) once this step is reached, as if interrupted; 0 = run to `steps`
    batch_size: int = 32  # per process [silent; SmolVLA 32]
    lr: float = 1e-4  # peak learning rate [silent; SmolVLA 1e-4]
    min_lr: float = 2.5e-6  # lr at the last step, the cosine floor [silent; SmolVLA 2.5e-6]
    warmup_steps: int = 1000  # linear lr warmup [silent; SmolVLA 1,000]
    weight_decay: float = 1e-10  # AdamW weight decay [silent; SmolVLA 1e-10]
    grad_clip: float = 10.0  # max global grad norm [silent; SmolVLA 10]
    flow_samples: int = 1  # (tau, eps) draws per encoded prefix, loss their mean (XSVLA.forward) [silent; SmolVLA 1]
    random_shift: int = 0  # stage-2 image augmentation: random shift of up to N px per image (paper silent, SmolVLA 0)
    kl_weight: float = 10.0  # lambda_KL after warmup [silent; ACT's 10; at 3e-3 the latent may leak the chunk]
    kl_warmup_steps: int = PAPER_KL_WARMUP  # lambda_KL linear warmup from 0 (App. A.2: 10,000)
    ema_decay: float = 0.0  # >0: save and evaluate an exponential moving average of the weights with this decay
    #                         (ema_decay_at); the raw weights train and resume [silent; 0 = none, as SmolVLA]
    eval_every: int = 5000  # held-out z / z = 0 diagnostic interval (steps)
    eval_batches: int = 8  # held-out batches per diagnostic
    save_every: int = 10_000  # checkpoint interval (steps)
    num_workers: int = 4  # DataLoader worker processes decoding images
    threads: int = 0  # torch threads per training process on CPU; 0 = cores / processes - workers, at least 1
    seed: int = 0  # data order and model noise
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    dtype: str = "auto"  # auto | fp32 | bf16 (autocast); auto = bf16 on cuda and on a CPU with bf16 matmuls
    resume: bool = False  # continue from the checkpoint in --out (same data order)
    smoke: bool = False  # a few steps with tiny batches (seconds), for tests and quick checks
    diagnose: bool = False  # no training: the held-out z diagnostic of --out's checkpoint, printed as one JSON line

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"--preset {self.preset!r}: expected one of {', '.join(PRESETS)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"--device {self.device!r}: expected auto, cpu or cuda")
        if self.dtype not in ("auto", "fp32", "bf16"):
            raise ValueError(f"--dtype {self.dtype!r}: expected auto, fp32 or bf16")
        if self.random_shift < 0:
            raise ValueError(f"--random_shift {self.random_shift}: expected a number of pixels >= 0")
        if not 0.0 <= self.holdout_frac < 1.0:
            raise ValueError(f"--holdout_frac {self.holdout_frac}: expected a value in [0, 1)")
        if self.flow_samples < 1:
            raise ValueError(f"--flow_samples {self.flow_samples}: expected a positive integer")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"--ema_decay {self.ema_decay}: expected a value in [0, 1) (0: no averaging)")

    def layers(self) -> dict:
        """What fills the fields not given, later layers winning: the preset, the named budget, --smoke."""
        if self.budget not in BUDGETS:
            raise ValueError(f"--budget {self.budget!r}: expected one of {', '.join(BUDGETS)}")
        if self.budget != "default" and self.preset != "tiny":
            raise ValueError(f"--budget {self.budget}: the named budgets are for --preset tiny on the CPU")
        return {f"preset {self.preset}": PRESETS[self.preset], f"budget {self.budget}": BUDGETS[self.budget],
                "--smoke": SMOKE if self.smoke else {}}

    def resolved(self, given=None, say=None) -> "TrainConfig":
        """The layers fill every field the command line did not give (given: the flag names; None = every field
        that differs from its default, for configs built in code); say(line) reports each layer's changes."""
        defaults = {f.name: f.default for f in fields(TrainConfig)}
        given = {k for k, v in dataclasses.asdict(self).items() if v != defaults[k]} if given is None else set(given)
        cfg = runtime.fill_layers(self, self.layers(), given, say)
        for k in ("steps", "batch_size", "eval_every", "eval_batches", "save_every"):
            if getattr(cfg, k) < 1:
                raise ValueError(f"--{k} {getattr(cfg, k)}: expected a positive integer")
        return cfg


MODEL_FLAGS_SKIP = {"use_latent", "state_dim", "action_dim", "num_cameras"}  # set from --no_latent and the dataset


def parse_args(argv=None, model_config=model.XSVLAConfig) -> tuple[TrainConfig, dict]:
    """Flat flags from TrainConfig and from model_config (model.XSVLAConfig, or a study's subclass) -> (the resolved
    TrainConfig, the model flags given). The preset, budget and --smoke fill what the command line did not give,
    and say what they change; model flags default to the model preset's values."""
    cfg, given = runtime.parse(TrainConfig, argv, doc=__doc__, also=model_config, also_skip=MODEL_FLAGS_SKIP)
    train = {f.name for f in fields(TrainConfig)}
    try:
        cfg = cfg.resolved({k for k in given if k in train}, print if int(os.environ.get("RANK", "0")) == 0 else None)
    except ValueError as e:
        raise SystemExit(f"lfm.py: {e}") from None
    return cfg, {k: v for k, v in given.items() if k not in train}


# ----------------------------------------------------------------------------- schedules (pure)
def kl_weight_at(step: int, kl_weight: float, warmup_steps: int) -> float:
    """lambda_KL for the update with 0-based index `step`: 0 at step 0, linear to kl_weight at warmup_steps."""
    if warmup_steps <= 0:
        return kl_weight
    return kl_weight * min(1.0, step / warmup_steps)


def ema_decay_at(updates: int, decay: float) -> float:
    """The averaging decay after `updates` averaged steps: min(decay, (1 + n) / (10 + n)), so that the first averages
    are not dominated by the initial weights [TensorFlow's ExponentialMovingAverage with num_updates]."""
    return min(decay, (1 + updates) / (10 + updates))


def make_ema(policy, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """An averaged copy of the policy (torch's AveragedModel), updated with ema_decay_at after each step."""
    def lerp(averaged, current, n):  # AveragedModel's multi_avg_fn: (averaged params, current params, updates so far)
        torch._foreach_lerp_(averaged, current, 1.0 - ema_decay_at(int(n), decay))
    return torch.optim.swa_utils.AveragedModel(policy, multi_avg_fn=lerp)


# ----------------------------------------------------------------------------- data
def open_dataset(cfg: TrainConfig, image_keys: list[str], rank: int) -> lerobot.LeRobotDataset:
    """The training dataset, validated for the features the policy needs before anything trains."""
    if cfg.dataset == record.DEFAULT_DATASET:
        if rank == 0:
            record.ensure_embedded_dataset(cfg.dataset)
        if dist.is_initialized():
            dist.barrier()
    needed = [*image_keys, cfg.state_key, cfg.action_key]
    try:
        ds = lerobot.LeRobotDataset(cfg.dataset)
    except (lerobot.DatasetError, ValueError) as e:
        raise SystemExit(f"lfm.py: {e}") from None
    missing = [k for k in needed if k not in ds.features]
    if missing:
        raise SystemExit(f"lfm.py: dataset {ds.root} has no feature {', '.join(map(repr, missing))} "
                         f"(it has: {', '.join(sorted(ds.features))}); choose with --image_keys/--state_key/--action_key")
    return ds


def check_stats(stats: dict, mcfg, state_key: str, action_key: str, where: str):
    """Stats must exist for state and action and have the model's dims."""
    for key, dim in ((state_key, mcfg.state_dim), (action_key, mcfg.action_dim)):
        if key not in (stats or {}):
            raise SystemExit(f"lfm.py: {where}: no normalisation stats for '{key}' (have: {sorted(stats or {})})")
        got = int(np.asarray(stats[key]["mean"]).size)
        if got != dim:
            raise SystemExit(f"lfm.py: {where}: stats for '{key}' have {got} dims, the model expects {dim}")


def to_device(items: dict, policy, device) -> dict:
    """Collated ChunkDataset items -> the model's batch (instructions tokenised here, tensors on device)."""
    tokens, mask = policy.tokenize(list(items["task"]))
    nb = device.type == "cuda"
    keys = ("images", "state", "actions", "action_is_pad")
    return {**{k: items[k].to(device, non_blocking=nb) for k in keys},
            "lang_tokens": tokens.to(device), "lang_mask": mask.to(device)}


# ----------------------------------------------------------------------------- policy and checkpoints
TRAIN_STATE = "training_state.pt"  # optimizer state and step, inside the checkpoint folder (weights_only load)


def check_init(init: str):
    """--init must be a SmolVLM checkpoint folder (csd.ckpt/), checked before anything is built from it."""
    path = Path(init) / "config.json"
    if not path.exists():
        raise SystemExit(f"lfm.py: --init {init}: not a checkpoint folder (no config.json); "
                         f"run `python csd.py` first or pass --init none")
    meta = json.loads(path.read_text())
    if meta.get("model_type") != "smolvlm":
        hint = "; it is an lfm.py policy checkpoint: continue it with --out and --resume" if "xsvla" in meta else ""
        raise SystemExit(f"lfm.py: --init {init}: config.json has model_type {meta.get('model_type')!r}, expected "
                         f"'smolvlm' (a csd.ckpt/ written by csd.py){hint}")


def build_policy(cfg: TrainConfig, overrides: dict, ds, image_keys: list[str], stats: dict, policy_cls=model.XSVLA):
    """policy_cls (XSVLA) for this dataset's dims; --init loads the VLM from the stage-1 checkpoint and reports the
    transfer (App. A.1: theta_VLM(0) <- theta_CSD; the checkpoint's geometry and tokenizer, so no hub download)."""
    dims = dict(state_dim=ds.dim(cfg.state_key), action_dim=ds.dim(cfg.action_key),
                num_cameras=len(image_keys), use_latent=not cfg.no_latent)
    init = cfg.init if cfg.init.lower() != "none" else None
    if init:
        check_init(init)
    try:
        fill = {k: v for k, v in model.PRESETS[cfg.preset].items() if k not in overrides and not (init and k == "vlm")}
        if fill:
            print(f"model preset {cfg.preset}: " + ", ".join(f"{k} {getattr(model.XSVLAConfig, k)} -> {v}"
                                                            for k, v in fill.items()))
        mcfg = policy_cls.config_class.preset(cfg.preset, **({"vlm": init} if init else {}), **overrides, **dims)
        check_stats(stats, mcfg, cfg.state_key, cfg.action_key, f"dataset {ds.root}")
        torch.manual_seed(cfg.seed)  # the random parts (tiny VLM, expert, CVAE) start the same for a seed
        policy = policy_cls(mcfg)
        if init:
            print(model.format_transfer_report(model.load_csd_backbone(policy, init), init))
    except (TypeError, ValueError, OSError) as e:
        raise SystemExit(f"lfm.py: building the policy{f' from --init {init}' if init else ''}: {e}") from None
    policy.stats = stats
    return policy


def save_checkpoint(out: Path, policy, optimizer, step: int, train_config: dict, metrics_path: Path, extra=None):
    """out/ atomically (runtime.atomic_dir): the policy (XSVLA.save_pretrained), the optimizer and step (and `extra`,
    the raw weights where the saved policy is their average), the metrics."""
    with runtime.atomic_dir(out) as tmp:
        policy.save_pretrained(tmp, stats=policy.stats, train_config={**train_config, "step": step})
        torch.save({"step": step, "optimizer": optimizer.state_dict(), **(extra or {})}, tmp / TRAIN_STATE)
        if metrics_path.exists():
            shutil.copyfile(metrics_path, tmp / "metrics.jsonl")


def load_for_resume(out: Path, device, policy_cls=model.XSVLA):
    """(policy, training state) from out/ (or the previous copy if a save was cut between its renames)."""
    old = out.with_name(f".{out.name}.old")
    ckpt = out if (out / TRAIN_STATE).exists() else old if (old / TRAIN_STATE).exists() else None
    if ckpt is None:
        raise SystemExit(f"lfm.py: --resume: no training checkpoint in {out} (no {TRAIN_STATE}); "
                         f"start without --resume")
    policy = model.load_policy(ckpt, device, policy_cls=policy_cls)
    state = torch.load(ckpt / TRAIN_STATE, map_location=device, weights_only=True)
    return policy, state


def make_optimizer(policy, cfg: TrainConfig) -> torch.optim.Optimizer:
    params = [p for p in policy.parameters() if p.requires_grad]
    return torch.optim.AdamW(params, lr=cfg.lr, betas=(0.9, 0.95), eps=1e-8, weight_decay=cfg.weight_decay, fused=True)


def param_counts(policy) -> str:
    train, frozen = model.count_params(policy)
    return f"{train / 1e6:.2f}M trainable, {frozen / 1e6:.2f}M frozen"


# ----------------------------------------------------------------------------- the z = 0 diagnostic
@torch.no_grad()
def z_diagnostic(policy, batches, n_batches: int, seed: int, autocast) -> dict:
    """Held-out flow loss with the posterior z, with z = 0 and with z ~ N(0, I) (paired: the same tau and eps), and
    the action error of sample_actions (z = 0, as deployed), in normalised units. z0_gap is z = 0 against the
    posterior; zprior_gap is a prior sample against the posterior (no information about the chunk, but the norm
    the decoder saw in training): a collapsed latent shows zprior_gap ~ 0 whatever z0_gap is."""
    was_training = policy.training
    policy.eval()
    out = {"flow_loss_z": 0.0, "flow_loss_z0": 0.0, "flow_loss_zprior": 0.0, "kl": 0.0, "action_mse_z0": 0.0}
    with torch.random.fork_rng(devices=[]):
        for i, b in enumerate(batches):
            torch.manual_seed(seed + i)
            actions = b["actions"]  # (B, S, A)
            tau = model.sample_tau(actions.shape[0], policy.cfg, actions.device)  # (B,)
            eps = policy.sample_noise(len(actions), device=actions.device)  # (B, S, A)
            modes = ("posterior", "zero", "prior") if policy.cfg.use_latent else ("posterior",)
            with autocast():
                m = {mode: policy(b, eps=eps, tau=tau, z_mode=mode)[1] for mode in modes}  # paired: same tau, eps
                pred = policy.sample_actions(b, eps=eps).float()
            err = model.masked_mean((pred - actions) ** 2, ~b["action_is_pad"])
            flow = {mode: m.get(mode, m["posterior"])["flow_loss"] for mode in ("posterior", "zero", "prior")}
            for k, v in (("flow_loss_z", flow["posterior"]), ("flow_loss_z0", flow["zero"]),
                         ("flow_loss_zprior", flow["prior"]), ("kl", m["posterior"]["kl"]), ("action_mse_z0", err)):
                out[k] += float(v) / n_batches
    out["z0_gap"] = out["flow_loss_z0"] / max(out["flow_loss_z"], 1e-12) - 1.0
    out["zprior_gap"] = out["flow_loss_zprior"] / max(out["flow_loss_z"], 1e-12) - 1.0
    policy.train(was_training)
    return out


# ----------------------------------------------------------------------------- training
class NonFiniteLoss(Exception):
    pass


class Trainer:
    """One visible training loop; rank 0 logs and writes, every rank trains its shard."""

    def __init__(self, cfg, policy, optimizer, train_ds, eval_set, device, rank, world, start, bf16, commands=None,
                 ema=None):
        self.cfg, self.policy, self.opt, self.train_ds = cfg, policy, optimizer, train_ds
        self.ema = ema  # AveragedModel (make_ema) when --ema_decay > 0: what is saved and evaluated
        self.commands = commands or {}  # this run's command line and the stage-1 run's (--init), saved with each step
        self.eval_set, self.device, self.rank, self.world, self.step = eval_set, device, rank, world, start
        self.bf16 = bf16
        self.net = policy
        if world > 1:
            ids = [device.index] if device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(policy, device_ids=ids, find_unused_parameters=True)
        self.params = [p for p in policy.parameters() if p.requires_grad]
        self.out = Path(cfg.out)
        self.metrics_path = Path(cfg.metrics) if cfg.metrics else self.out.with_name(self.out.name + ".metrics.jsonl")
        self.last_saved = start if cfg.resume else None
        self.totals = {"time": 0.0, "wait": 0.0, "samples": 0}

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()

    def open_metrics(self):
        """Fresh run: empty file. Resume: keep the lines up to the resumed step (drop any written after it)."""
        if self.rank != 0:
            return None
        self.metrics_path.parent.mkdir(parents=True, exist_ok=True)
        keep = []
        if self.cfg.resume and self.metrics_path.exists():
            keep = [l for l in self.metrics_path.read_text().splitlines() if l.strip() and json.loads(l)["step"] <= self.step]
        self.metrics_path.write_text("".join(l + "\n" for l in keep))
        return self.metrics_path.open("a")

    def log(self, fh, record: dict):
        if fh is not None:
            fh.write(json.dumps(record) + "\n")
            fh.flush()

    def train_step(self, items) -> dict:
        cfg, step = self.cfg, self.step
        batch = to_device(items, self.policy, self.device)
        lr = runtime.lr_at(step, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.steps)
        klw = kl_weight_at(step, cfg.kl_weight, cfg.kl_warmup_steps)
        for g in self.opt.param_groups:
            g["lr"] = lr
        torch.manual_seed(runtime.step_seed(cfg.seed, step, self.rank))
        batch["images"] = augment.random_shift(batch["images"], cfg.random_shift)
        with self.autocast():
            loss, m = self.net(batch, kl_weight=klw, flow_samples=self.cfg.flow_samples)
        vals = torch.stack([loss.detach().float(), m["flow_loss"].detach().float(),
                            m["kl"].detach().float() if "kl" in m else torch.zeros((), device=loss.device)])
        if self.world > 1:
            dist.all_reduce(vals)
            vals = vals / self.world
        if not torch.isfinite(vals).all():
            raise NonFiniteLoss(f"loss {vals[0].item()} (flow {vals[1].item()}, kl {vals[2].item()})")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
        if not torch.isfinite(gnorm):
            raise NonFiniteLoss(f"grad norm {gnorm.item()} (loss {vals[0].item()})")
        self.opt.step()
        if self.ema is not None:
            self.ema.update_parameters(self.policy)
        self.step += 1
        loss_v, flow_v, kl_v = vals.tolist()
        return {"step": self.step, "loss": loss_v, "flow_loss": flow_v, "kl": kl_v, "kl_weight": klw, "lr": lr,
                "grad_norm": float(gnorm)}

    def save(self):
        if self.rank == 0:
            run = {"world_size": self.world, "data_layouts": record.recorded_layouts(self.train_ds.ds.info),
                   "precision": "bf16" if self.bf16 else "fp32", **self.commands}
            saved, extra = self.policy, None
            if self.ema is not None:  # the average is the policy; the raw weights go on training after a resume
                saved, extra = self.ema.module, {"weights": self.policy.state_dict(), "ema_decay": self.cfg.ema_decay,
                                                 "ema_updates": int(self.ema.n_averaged)}
            save_checkpoint(self.out, saved, self.opt, self.step, dataclasses.asdict(self.cfg) | run,
                            self.metrics_path, extra)
        self.last_saved = self.step

    def held_out_eval(self, policy=None) -> dict:
        """z_diagnostic() on the fixed diagnostic frames (eval_batches_for) of `policy`, by default the one saved
        (the average with --ema_decay, else the trained weights), as it is now."""
        if policy is None:
            policy = self.ema.module if self.ema is not None else self.policy
        held_ds, index_lists = self.eval_set
        batches = (to_device(torch.utils.data.default_collate([held_ds[i] for i in idx]), policy, self.device)
                   for idx in index_lists)
        return z_diagnostic(policy, batches, len(index_lists), seed=12345, autocast=self.autocast)

    def run_eval(self, fh, bar):
        if self.rank != 0 or not self.eval_set[1]:
            return
        ev = self.held_out_eval()
        split = "heldout" if self.cfg.holdout_frac > 0 else "train"
        raw = {} if self.ema is None else {f"eval_raw_{k}": v for k, v in self.held_out_eval(self.policy).items()}
        self.log(fh, {"step": self.step, "eval_split": split, **{f"eval_{k}": v for k, v in ev.items()}, **raw})
        bar.write(f"step {self.step} eval ({split}): flow z {ev['flow_loss_z']:.4f}  z=0 {ev['flow_loss_z0']:.4f}  "
                  f"gap {100 * ev['z0_gap']:+.1f}% (prior z {100 * ev['zprior_gap']:+.1f}%)  kl {ev['kl']:.3f}  action mse z=0 {ev['action_mse_z0']:.4f}")

    def run(self, stop: int):
        cfg = self.cfg
        sampler = runtime.StepBatchSampler(len(self.train_ds), cfg.batch_size, cfg.seed, self.step, stop, self.rank, self.world)
        loader = iter(runtime.make_loader(self.train_ds, sampler, cfg.num_workers, self.device))
        fh = self.open_metrics()
        bar = tqdm(total=stop, initial=self.step, desc="lfm", unit="step", disable=self.rank != 0, dynamic_ncols=True)
        self.policy.train()
        try:
            while self.step < stop:
                t0 = time.perf_counter()
                items = next(loader)
                t1 = time.perf_counter()
                rec = self.train_step(items)
                dt, wait = time.perf_counter() - t0, t1 - t0
                n = cfg.batch_size * self.world
                self.totals = {"time": self.totals["time"] + dt, "wait": self.totals["wait"] + wait,
                               "samples": self.totals["samples"] + n}
                rec.update(samples_per_s=n / dt, data_wait_frac=wait / dt)
                self.log(fh, rec)
                bar.update(1)
                latent = {} if cfg.no_latent else dict(kl=f"{rec['kl']:.3f}", klw=f"{rec['kl_weight']:.2g}")
                bar.set_postfix(loss=f"{rec['loss']:.4f}", flow=f"{rec['flow_loss']:.4f}", **latent,
                                lr=f"{rec['lr']:.2g}", gn=f"{rec['grad_norm']:.2f}",
                                sps=f"{rec['samples_per_s']:.1f}", wait=f"{rec['data_wait_frac']:.0%}")
                if self.step % cfg.eval_every == 0 or self.step == stop:
                    self.run_eval(fh, bar)
                if self.step % cfg.save_every == 0 and self.step != stop:
                    self.save()
            self.save()
        except KeyboardInterrupt:
            bar.write(f"interrupted at step {self.step}: saving {self.out} before exiting")
            self.save()
            raise SystemExit(130)
        except NonFiniteLoss as e:
            kept = f"the last good checkpoint is {self.out} (step {self.last_saved})" if self.last_saved is not None \
                else "no checkpoint was written by this run"
            raise SystemExit(f"lfm.py: non-finite value at step {self.step + 1}: {e}; stopped without saving; {kept}") from None
        finally:
            bar.close()
            if fh is not None:
                fh.close()


def resume_policy(cfg: TrainConfig, overrides: dict, ds, image_keys: list[str], device, policy_cls=model.XSVLA):
    """The checkpoint in --out and its training state, checked against this run's data and flags."""
    policy, state = load_for_resume(Path(cfg.out), device, policy_cls)
    where = f"--resume {cfg.out}"
    check_stats(policy.stats, policy.cfg, cfg.state_key, cfg.action_key, where)
    want = {"use_latent": not cfg.no_latent, "num_cameras": len(image_keys),
            "state_dim": ds.dim(cfg.state_key), "action_dim": ds.dim(cfg.action_key)}
    bad = {k: (getattr(policy.cfg, k), v) for k, v in want.items() if getattr(policy.cfg, k) != v}
    if bad:
        raise SystemExit(f"lfm.py: {where}: the checkpoint does not fit this run "
                         f"({', '.join(f'{k}: checkpoint {a}, run {b}' for k, (a, b) in bad.items())})")
    return policy, state


def eval_batches_for(held_ds, n_batches: int, batch_size: int) -> list[list[int]]:
    """Fixed held-out frames, evenly spaced: the same frames at every diagnostic (decoded each time, not kept)."""
    n = min(len(held_ds), n_batches * batch_size)
    idx = np.linspace(0, len(held_ds) - 1, n).astype(int).tolist() if n else []
    return [idx[i:i + batch_size] for i in range(0, n, batch_size)]


def setup(cfg: TrainConfig, overrides: dict, rank: int, world: int, device, command: str = "",
          policy_cls=model.XSVLA) -> Trainer:
    """Data, policy (fresh, --init, or --resume), optimiser: everything checked before the first step. policy_cls:
    model.XSVLA, or a study's subclass of it."""
    say = print if rank == 0 else (lambda *a, **k: None)
    image_keys = [k.strip() for k in cfg.image_keys.split(",") if k.strip()]
    ds = open_dataset(cfg, image_keys, rank)
    train_eps, held_eps = data.split_episodes(ds.num_episodes, cfg.holdout_frac)
    start, state = 0, None
    if cfg.resume:
        policy, state = resume_policy(cfg, overrides, ds, image_keys, device, policy_cls)
        start = int(state["step"])
        say(f"resuming {cfg.out} at step {start}" + (f" (model flags {sorted(overrides)} ignored: the checkpoint's "
                                                    f"config is used)" if overrides else ""))
    else:
        stats = data.norm_stats(ds, [cfg.state_key, cfg.action_key], say=print) if rank == 0 or world == 1 else None
        if world > 1:
            holder = [stats]
            dist.broadcast_object_list(holder, src=0)
            stats = holder[0]
        with contextlib.redirect_stdout(sys.stdout if rank == 0 else open(os.devnull, "w")):
            policy = build_policy(cfg, overrides, ds, image_keys, stats, policy_cls)
    policy.to(device)
    mcfg = policy.cfg
    make = lambda eps: data.ChunkDataset(ds, mcfg.chunk_size, image_keys, cfg.state_key, cfg.action_key, eps,
                                         policy.stats, mcfg.image_size)
    train_ds, held_ds = make(train_eps), make(held_eps or train_eps)
    ema = None
    if cfg.ema_decay > 0:
        ema = make_ema(policy, cfg.ema_decay)  # on --resume, the checkpoint's weights: the average so far
        if state is not None:
            if "weights" not in state:
                raise SystemExit(f"lfm.py: --resume {cfg.out}: the checkpoint trained without --ema_decay; "
                                 f"resume it without the flag")
            policy.load_state_dict(state["weights"])
            ema.n_averaged.fill_(int(state["ema_updates"]))
    elif state is not None and "weights" in state and not cfg.diagnose:  # --diagnose reads the saved average
        raise SystemExit(f"lfm.py: --resume {cfg.out}: the checkpoint averages its weights; resume it with "
                         f"--ema_decay {state['ema_decay']}")
    optimizer = make_optimizer(policy, cfg)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
    bf16 = runtime.use_bf16(cfg.dtype, device)
    say(f"dataset {ds.root}: {ds.num_episodes} episodes, {len(ds)} frames; train {len(train_eps)} episodes "
        f"({len(train_ds)} frames), held out {len(held_eps)} episodes ({len(held_ds) if held_eps else 0} frames)")
    say(f"policy: {param_counts(policy)}; use_latent={mcfg.use_latent}; chunk {mcfg.chunk_size}; "
        f"device {device}, {'bf16 autocast' if bf16 else 'fp32'}, {torch.get_num_threads()} threads")
    say(f"steps {cfg.steps}, batch {cfg.batch_size} x {world} processes = effective batch {cfg.batch_size * world}; "
        f"lr {cfg.lr} (warmup {cfg.warmup_steps}, cosine to {cfg.min_lr}); lambda_KL {cfg.kl_weight} warmed up over "
        f"{cfg.kl_warmup_steps} steps" + (f" (paper: {PAPER_KL_WARMUP} of {PAPER_STEPS}; {cfg.preset} keeps that ratio)"
                                          if callable(PRESETS[cfg.preset].get("kl_warmup_steps")) else ""))
    eval_set = (held_ds, eval_batches_for(held_ds, cfg.eval_batches, cfg.batch_size))
    init_cfg = Path(cfg.init) / "csd_config.json"
    commands = {"command": command, "init_command": json.loads(init_cfg.read_text()).get("command", "")
                if cfg.init.lower() != "none" and init_cfg.is_file() else ""}
    return Trainer(cfg, policy, optimizer, train_ds, eval_set, device, rank, world, start, bf16, commands, ema)


def diagnose(cfg: TrainConfig, overrides: dict, policy_cls=model.XSVLA) -> dict:
    """`--diagnose`: z_diagnostic() for an existing checkpoint, on the run's held-out frames."""
    if not (Path(cfg.out) / TRAIN_STATE).is_file():
        raise SystemExit(f"--diagnose: {cfg.out} is not an lfm.py checkpoint (no {TRAIN_STATE}); pass it with --out")
    trainer = setup(cfg, overrides, 0, 1, runtime.resolve_device(cfg.device), policy_cls=policy_cls)
    res = {"checkpoint": cfg.out, "step": trainer.step, "split": "heldout" if cfg.holdout_frac > 0 else "train",
           "frames": sum(len(i) for i in trainer.eval_set[1]), **trainer.held_out_eval()}
    print(json.dumps(res))
    return res


def main(argv=None, policy_cls=model.XSVLA, prog: str = "lfm.py"):
    """Stage 2 as the flags say. policy_cls: the policy class trained (a study's subclass of model.XSVLA brings its
    config's flags); prog: the script named in the command saved with the checkpoint."""
    cfg, overrides = parse_args(argv, policy_cls.config_class)
    if cfg.diagnose:
        return diagnose(dataclasses.replace(cfg, resume=True), overrides, policy_cls)
    rank, world, device = runtime.init_distributed(cfg.device, cfg.threads, cfg.num_workers)
    try:
        with runtime.sigterm_as_interrupt():
            trainer = setup(cfg, overrides, rank, world, device, runtime.command_line(prog, argv), policy_cls)
            stop = min(cfg.steps, cfg.stop_after) if cfg.stop_after else cfg.steps
            if trainer.step >= stop:
                print(f"{cfg.out} is already at step {trainer.step} (>= {stop}); nothing to do")
                return trainer
            trainer.run(stop)
            if world > 1:
                dist.barrier()
            t = trainer.totals
            if rank == 0:
                print(f"done: step {trainer.step} -> {cfg.out}; {t['samples'] / max(t['time'], 1e-9):.1f} samples/s, "
                      f"data wait {100 * t['wait'] / max(t['time'], 1e-9):.1f}% of step time; metrics {trainer.metrics_path}")
            return trainer
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
