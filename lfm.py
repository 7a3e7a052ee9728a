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
    python lfm.py --init csd.ckpt --budget 3h --out lfm_3h.ckpt   # 16,000 steps (the default: 10,000)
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
- `--ema_decay d` (off in the paper preset, as in SmolVLA; the tiny preset's 0.999): the checkpoint holds an
  exponential moving average of the weights (make_ema: torch's AveragedModel, decay min(d, (1 + n) / (10 + n)) after
  n updates, TensorFlow's rule), which sim_eval.py then loads and the held-out diagnostic scores (eval_*; the
  trained weights as eval_raw_*); the trained weights live in the training state, so --resume continues them exactly.
- no image augmentation (SmolVLA's; the paper names none for stage 2).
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
from xsvla import backbone, lerobot, runtime
from xsvla.teacher import tokenizer_corpus

# ----------------------------------------------------------------------------- config
PAPER_STEPS, PAPER_KL_WARMUP = 160_000, 10_000  # App. A.2

def _kl_warmup_ratio(cfg) -> int:
    """The paper's KL warmup / training length, 10k / 160k, kept at any length (the tiny preset's rule)."""
    return max(1, round(cfg.steps * PAPER_KL_WARMUP / PAPER_STEPS))


# Each preset lists only what it changes from TrainConfig's defaults (the paper's); a value may be a function of the
# config resolved so far. tiny is the embedded default: with csd.py, one hour of training on a 2-core CPU with bf16
# matmuls (docs/MEASUREMENTS.md); it saves and evaluates the average of the weights and holds out 10 of the 400
# recorded episodes for its curves (its lr, average and loader choices: docs/EXPERIMENTS.md, "Stage 2"). Its
# kl_weight is the paper preset's.
PRESETS = {
    "paper": {},
    "tiny": dict(steps=10_000, lr=1e-3, min_lr=1e-4, warmup_steps=100, weight_decay=1e-2,
                 kl_warmup_steps=_kl_warmup_ratio, ema_decay=0.999, holdout_frac=0.025, eval_every=1000,
                 eval_batches=4, save_every=500, num_workers=0),
}
# Named step counts for the tiny preset, each named for the time it took on the slowest 2-core CPU measured (fp32,
# 1.5 steps/s at batch 32; docs/MEASUREMENTS.md). `default` is the preset's own (10,000 steps: one hour with csd.py
# where the CPU multiplies bf16, about two in fp32); `1h` is the earlier default's hour, now shorter than it, kept so
# that the logged runs rerun.
BUDGETS = {"default": {}, "1h": dict(steps=5000), "3h": dict(steps=16000)}
SMOKE = dict(steps=4, batch_size=2, warmup_steps=2, eval_every=2, eval_batches=1, save_every=2, num_workers=0)


@dataclass
class TrainConfig:
    """Stage 2's flags. Every default is the paper's value (App. A.2) or, where the paper is silent, the named
    source's (SmolVLA's for the optimiser, ACT's for lambda_KL); a preset (PRESETS) lists what it changes."""
    # what to train
    preset: str = "tiny"  # model and training preset: tiny (the embedded default; it prints what it changes) | paper
    init: str = "none"  # stage-1 checkpoint folder (csd.ckpt/) whose backbone initialises the VLM, or "none"
    no_latent: bool = False  # "w/o LFM": no CVAE, no z token (standard SmolVLA flow matching)
    # data
    dataset: str = record.DEFAULT_DATASET  # LeRobot dataset folder or hub id; the embedded one is recorded if missing
    image_keys: str = ",".join(lerobot.LIBERO_IMAGE_KEYS)  # comma-separated camera features, in model order
    state_key: str = lerobot.STATE_KEY  # proprioceptive state feature
    action_key: str = lerobot.ACTION_KEY  # action feature
    holdout_frac: float = 0.1  # last fraction of episodes held out for the z = 0 diagnostic (0: none)
    # optimisation
    budget: str = "default"  # named step count for the tiny preset: default (10,000 steps) | 1h (5,000) | 3h (16,000)
    steps: int = PAPER_STEPS  # optimiser steps in total (App. A.2: 160,000)
    batch_size: int = 32  # per process [silent; SmolVLA 32]
    lr: float = 1e-4  # peak learning rate [silent; SmolVLA 1e-4]
    min_lr: float = 2.5e-6  # lr at the last step, the cosine floor [silent; SmolVLA 2.5e-6]
    warmup_steps: int = 1000  # linear lr warmup [silent; SmolVLA 1,000]
    weight_decay: float = 1e-10  # AdamW weight decay [silent; SmolVLA 1e-10]
    grad_clip: float = 10.0  # max global grad norm [silent; SmolVLA 10]
    ema_decay: float = 0.0  # >0: save and evaluate an exponential moving average of the weights with this decay
    #                         (ema_decay_at); the raw weights train and resume [silent; 0 = none, as SmolVLA]
    # latent
    kl_weight: float = 10.0  # lambda_KL after warmup [silent; ACT's 10; at 3e-3 the latent may leak the chunk]
    kl_warmup_steps: int = PAPER_KL_WARMUP  # lambda_KL linear warmup from 0 (App. A.2: 10,000)
    # evaluation and checkpoints
    eval_every: int = 5000  # held-out z / z = 0 diagnostic interval (steps)
    eval_batches: int = 8  # held-out batches per diagnostic
    save_every: int = 10_000  # checkpoint interval (steps)
    out: str = "lfm.ckpt"  # checkpoint folder (written atomically)
    metrics: str = ""  # metrics.jsonl path; "" = <out>.metrics.jsonl beside out (as csd.py), copied into each
    #                    checkpoint
    # run control
    stop_after: int = 0  # stop (and save) once this step is reached, as if interrupted; 0 = run to `steps`
    num_workers: int = 4  # DataLoader worker processes decoding images
    threads: int = 0  # torch threads per training process on CPU; 0 = cores / processes - workers, at least 1
    seed: int = 0  # data order and model noise
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    dtype: str = "auto"  # auto | fp32 | bf16 (autocast); auto = bf16 on cuda and on a CPU with bf16 matmuls
    resume: bool = False  # continue from the checkpoint in --out (same data order)
    smoke: bool = False  # a few steps with tiny batches (seconds), for tests and quick checks
    diagnose: bool = False  # no training: the held-out z diagnostic of --out's checkpoint, printed as one JSON line
    prog = "lfm.py"  # the script its checkpoints' command names (a class attribute, not a flag)

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"--preset {self.preset!r}: expected one of {', '.join(PRESETS)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"--device {self.device!r}: expected auto, cpu or cuda")
        if self.dtype not in ("auto", "fp32", "bf16"):
            raise ValueError(f"--dtype {self.dtype!r}: expected auto, fp32 or bf16")
        if not 0.0 <= self.holdout_frac < 1.0:
            raise ValueError(f"--holdout_frac {self.holdout_frac}: expected a value in [0, 1)")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"--ema_decay {self.ema_decay}: expected a value in [0, 1) (0: no averaging)")

    def objective(self, policy) -> torch.nn.Module:
        """What each step calls as net(batch, kl_weight=...) -> (loss, metrics): the policy itself, whose forward is
        the paper's loss. A study's config subclass returns a wrapper around it (analysis/train_studies.py)."""
        return policy

    @classmethod
    def from_args(cls, argv=None) -> tuple["TrainConfig", dict]:
        """Flat flags from the config's fields and from model.XSVLAConfig -> (the resolved config, the model flags
        given). The preset, budget and --smoke fill what the command line did not give, and say what they change;
        model flags default to the model preset's values."""
        cfg, given = runtime.parse(cls, argv, doc=sys.modules[cls.__module__].__doc__ or "", also=model.XSVLAConfig,
                                   also_skip=MODEL_FLAGS_SKIP)
        train = {f.name for f in fields(cls)}
        try:
            say = print if int(os.environ.get("RANK", "0")) == 0 else None
            cfg = cfg.resolved({k for k in given if k in train}, say)
        except ValueError as e:
            raise SystemExit(f"{cls.prog}: {e}") from None
        return cfg, {k: v for k, v in given.items() if k not in train}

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
        defaults = {f.name: f.default for f in fields(self)}
        given = {k for k, v in dataclasses.asdict(self).items() if v != defaults[k]} if given is None else set(given)
        cfg = runtime.fill_layers(self, self.layers(), given, say)
        for k in ("steps", "batch_size", "eval_every", "eval_batches", "save_every"):
            if getattr(cfg, k) < 1:
                raise ValueError(f"--{k} {getattr(cfg, k)}: expected a positive integer")
        return cfg


MODEL_FLAGS_SKIP = {"use_latent", "state_dim", "action_dim", "num_cameras"}  # set from --no_latent and the dataset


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
    """model.check_stats (stats for state and action, with the model's dims) as a one-line error."""
    try:
        model.check_stats(stats, mcfg, state_key, action_key)
    except ValueError as e:
        raise SystemExit(f"lfm.py: {where}: {e}") from None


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


def build_policy(cfg: TrainConfig, overrides: dict, ds, image_keys: list[str], stats: dict):
    """The XSVLA policy for this dataset's dims; --init loads the VLM from the stage-1 checkpoint and reports the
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
        mcfg = model.XSVLAConfig.preset(cfg.preset, **({"vlm": init} if init else {}), **overrides, **dims)
        check_stats(stats, mcfg, cfg.state_key, cfg.action_key, f"dataset {ds.root}")
        torch.manual_seed(cfg.seed)  # the random parts (tiny VLM, expert, CVAE) start the same for a seed
        # without --init, the VLM's tokenizer learns what the CSD student's learns (the prompts and this dataset's
        # instructions), so every row of the embedded default tokenizes alike and differs only in its weights
        vlm = None if init else backbone.load_vlm(mcfg.vlm, mcfg.image_size, extra_corpus=tokenizer_corpus(ds.tasks),
                                                  pretrained=mcfg.pretrained)
        policy = model.XSVLA(mcfg, *(vlm or ()))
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


def load_for_resume(out: Path, device):
    """(policy, training state) from out/ (or the previous copy if a save was cut between its renames)."""
    old = out.with_name(f".{out.name}.old")
    ckpt = out if (out / TRAIN_STATE).exists() else old if (old / TRAIN_STATE).exists() else None
    if ckpt is None:
        raise SystemExit(f"lfm.py: --resume: no training checkpoint in {out} (no {TRAIN_STATE}); "
                         f"start without --resume")
    policy = model.load_policy(ckpt, device)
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


@dataclass
class Run:
    """What setup() checked and built before the first step."""
    policy: model.XSVLA
    optimizer: torch.optim.Optimizer
    ema: torch.optim.swa_utils.AveragedModel | None  # make_ema, with --ema_decay: what is saved and evaluated
    train_ds: data.ChunkDataset
    eval_set: tuple  # (held-out ChunkDataset, its fixed diagnostic frames: eval_batches_for)
    start: int  # the step to start from (> 0 on --resume)
    device: torch.device
    bf16: bool
    commands: dict  # this run's command line and the stage-1 run's (--init), saved with each checkpoint

    @property
    def saved(self):
        """The policy a checkpoint holds: the average of the weights with --ema_decay, else the trained weights."""
        return self.ema.module if self.ema is not None else self.policy

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()


def metrics_path(cfg: TrainConfig) -> Path:
    out = Path(cfg.out)
    return Path(cfg.metrics) if cfg.metrics else out.with_name(out.name + ".metrics.jsonl")


def open_metrics(path: Path, resume: bool, step: int):
    """Fresh run: an empty file. Resume: the lines up to the resumed step kept, any written after it dropped."""
    path.parent.mkdir(parents=True, exist_ok=True)
    keep = []
    if resume and path.exists():
        keep = [l for l in path.read_text().splitlines() if l.strip() and json.loads(l)["step"] <= step]
    path.write_text("".join(l + "\n" for l in keep))
    return path.open("a")


def save(cfg: TrainConfig, run: Run, step: int, world: int):
    """The checkpoint of `step` into --out (rank 0 calls it): the saved policy, the optimiser, and with
    --ema_decay the trained weights, so that --resume goes on training them."""
    info = {"world_size": world, "data_layouts": record.recorded_layouts(run.train_ds.ds.info),
            "precision": "bf16" if run.bf16 else "fp32", **run.commands}
    extra = None if run.ema is None else {"weights": run.policy.state_dict(), "ema_decay": cfg.ema_decay,
                                          "ema_updates": int(run.ema.n_averaged)}
    save_checkpoint(Path(cfg.out), run.saved, run.optimizer, step, dataclasses.asdict(cfg) | info, metrics_path(cfg),
                    extra)


def held_out_eval(run: Run, policy=None) -> dict:
    """z_diagnostic() on the fixed diagnostic frames of `policy` (by default the saved one), as it is now."""
    policy = run.saved if policy is None else policy
    held_ds, index_lists = run.eval_set
    batches = (to_device(torch.utils.data.default_collate([held_ds[i] for i in idx]), policy, run.device)
               for idx in index_lists)
    return z_diagnostic(policy, batches, len(index_lists), seed=12345, autocast=run.autocast)


def log_eval(cfg: TrainConfig, run: Run, step: int, fh, bar):
    """The held-out diagnostic as a metrics line and a progress-bar line (with --ema_decay, of both weights)."""
    ev = held_out_eval(run)
    split = "heldout" if cfg.holdout_frac > 0 else "train"
    raw = {} if run.ema is None else {f"eval_raw_{k}": v for k, v in held_out_eval(run, run.policy).items()}
    write_line(fh, {"step": step, "eval_split": split, **{f"eval_{k}": v for k, v in ev.items()}, **raw})
    bar.write(f"step {step} eval ({split}): flow z {ev['flow_loss_z']:.4f}  z=0 {ev['flow_loss_z0']:.4f}  "
              f"gap {100 * ev['z0_gap']:+.1f}% (prior z {100 * ev['zprior_gap']:+.1f}%)  kl {ev['kl']:.3f}  "
              f"action mse z=0 {ev['action_mse_z0']:.4f}")


def write_line(fh, record: dict):
    if fh is not None:
        fh.write(json.dumps(record) + "\n")
        fh.flush()


def train(cfg: TrainConfig, run: Run, stop: int, rank: int, world: int) -> dict:
    """The loop, from run.start to `stop`: each step L = lambda_FM * L_FM + lambda_KL(step) * L_KL (XSVLA.forward) on
    one batch and a clipped AdamW update; the held-out diagnostic every eval_every steps, a checkpoint every
    save_every and at the end; Ctrl-C or SIGTERM saves the finished steps first. Rank 0 logs and writes; every rank
    trains its slice of the batch. -> {"step", "time", "wait", "samples"} (seconds in steps, in data, frames)."""
    policy, opt, device = run.policy, run.optimizer, run.device
    net = cfg.objective(policy)
    net = net if world == 1 else torch.nn.parallel.DistributedDataParallel(
        net, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
    params = [p for p in policy.parameters() if p.requires_grad]
    sampler = runtime.StepBatchSampler(len(run.train_ds), cfg.batch_size, cfg.seed, run.start, stop, rank, world)
    loader = iter(runtime.make_loader(run.train_ds, sampler, cfg.num_workers, device))
    fh = open_metrics(metrics_path(cfg), cfg.resume, run.start) if rank == 0 else None
    bar = tqdm(total=stop, initial=run.start, desc="lfm", unit="step", disable=rank != 0, dynamic_ncols=True)
    step, last_saved = run.start, (run.start if cfg.resume else None)
    totals = {"time": 0.0, "wait": 0.0, "samples": 0}
    policy.train()
    try:
        while step < stop:
            # the batch; this step's learning rate and lambda_KL (App. A.2)
            t0 = time.perf_counter()
            items = next(loader)
            wait = time.perf_counter() - t0
            batch = to_device(items, policy, device)
            lr = runtime.lr_at(step, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.steps)
            klw = kl_weight_at(step, cfg.kl_weight, cfg.kl_warmup_steps)
            for g in opt.param_groups:
                g["lr"] = lr
            # forward (tau, eps and z drawn from this step's seed), backward, clipped update
            torch.manual_seed(runtime.step_seed(cfg.seed, step, rank))
            with run.autocast():
                loss, m = net(batch, kl_weight=klw)
            vals = torch.stack([loss.detach().float(), m["flow_loss"].detach().float(),
                                m["kl"].detach().float() if "kl" in m else torch.zeros((), device=loss.device)])
            if world > 1:
                dist.all_reduce(vals)
                vals = vals / world
            if not torch.isfinite(vals).all():
                raise NonFiniteLoss(f"loss {vals[0].item()} (flow {vals[1].item()}, kl {vals[2].item()})")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            if not torch.isfinite(gnorm):
                raise NonFiniteLoss(f"grad norm {gnorm.item()} (loss {vals[0].item()})")
            opt.step()
            if run.ema is not None:
                run.ema.update_parameters(policy)
            step += 1
            # log
            dt, n = time.perf_counter() - t0, cfg.batch_size * world
            totals = {"time": totals["time"] + dt, "wait": totals["wait"] + wait, "samples": totals["samples"] + n}
            loss_v, flow_v, kl_v = vals.tolist()
            write_line(fh, {"step": step, "loss": loss_v, "flow_loss": flow_v, "kl": kl_v, "kl_weight": klw, "lr": lr,
                            "grad_norm": float(gnorm), "samples_per_s": n / dt, "data_wait_frac": wait / dt})
            bar.update(1)
            latent = {} if cfg.no_latent else dict(kl=f"{kl_v:.3f}", klw=f"{klw:.2g}")
            bar.set_postfix(loss=f"{loss_v:.4f}", flow=f"{flow_v:.4f}", **latent, lr=f"{lr:.2g}",
                            gn=f"{float(gnorm):.2f}", sps=f"{n / dt:.1f}", wait=f"{wait / dt:.0%}")
            # evaluate and save
            if rank == 0 and run.eval_set[1] and (step % cfg.eval_every == 0 or step == stop):
                log_eval(cfg, run, step, fh, bar)
            if step % cfg.save_every == 0 and step != stop:
                if rank == 0:
                    save(cfg, run, step, world)
                last_saved = step
        if rank == 0:
            save(cfg, run, step, world)
    except KeyboardInterrupt:
        bar.write(f"interrupted at step {step}: saving {cfg.out} before exiting")
        if rank == 0:
            save(cfg, run, step, world)
        raise SystemExit(130)
    except NonFiniteLoss as e:
        kept = f"the last good checkpoint is {cfg.out} (step {last_saved})" if last_saved is not None \
            else "no checkpoint was written by this run"
        raise SystemExit(f"lfm.py: non-finite value at step {step + 1}: {e}; stopped without saving; {kept}") from None
    finally:
        bar.close()
        if fh is not None:
            fh.close()
    return {"step": step, **totals}


def resume_policy(cfg: TrainConfig, overrides: dict, ds, image_keys: list[str], device):
    """The checkpoint in --out and its training state, checked against this run's data and flags."""
    policy, state = load_for_resume(Path(cfg.out), device)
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


def setup(cfg: TrainConfig, overrides: dict, rank: int, world: int, device, command: str = "") -> Run:
    """Data, policy (fresh, --init, or --resume), optimiser: everything checked before the first step."""
    say = print if rank == 0 else (lambda *a, **k: None)
    image_keys = [k.strip() for k in cfg.image_keys.split(",") if k.strip()]
    ds = open_dataset(cfg, image_keys, rank)
    train_eps, held_eps = data.split_episodes(ds.num_episodes, cfg.holdout_frac)
    start, state = 0, None
    if cfg.resume:
        policy, state = resume_policy(cfg, overrides, ds, image_keys, device)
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
            policy = build_policy(cfg, overrides, ds, image_keys, stats)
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
                raise SystemExit(f"lfm.py: --resume {cfg.out}: the checkpoint trained without averaging its weights; "
                                 f"resume it with --ema_decay 0")
            if state["ema_decay"] != cfg.ema_decay:
                raise SystemExit(f"lfm.py: --resume {cfg.out}: the checkpoint averages its weights with decay "
                                 f"{state['ema_decay']}; resume it with --ema_decay {state['ema_decay']}")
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
    return Run(policy, optimizer, ema, train_ds, eval_set, start, device, bf16, commands)


def diagnose(cfg: TrainConfig, overrides: dict) -> dict:
    """`--diagnose`: z_diagnostic() for an existing checkpoint, on the run's held-out frames."""
    if not (Path(cfg.out) / TRAIN_STATE).is_file():
        raise SystemExit(f"--diagnose: {cfg.out} is not an lfm.py checkpoint (no {TRAIN_STATE}); pass it with --out")
    run = setup(cfg, overrides, 0, 1, runtime.resolve_device(cfg.device))
    res = {"checkpoint": cfg.out, "step": run.start, "split": "heldout" if cfg.holdout_frac > 0 else "train",
           "frames": sum(len(i) for i in run.eval_set[1]), **held_out_eval(run)}
    print(json.dumps(res))
    return res


def main(argv=None):
    """Stage 2 as the flags say."""
    cfg, overrides = TrainConfig.from_args(argv)
    return run_training(cfg, overrides, argv)


def run_training(cfg: TrainConfig, overrides: dict, argv=None) -> dict:
    """Train (or with --diagnose score) as cfg says; the command line is saved with the checkpoint."""
    if cfg.diagnose:
        return diagnose(dataclasses.replace(cfg, resume=True), overrides)
    rank, world, device = runtime.init_distributed(cfg.device, cfg.threads, cfg.num_workers)
    try:
        with runtime.sigterm_as_interrupt():
            run = setup(cfg, overrides, rank, world, device, runtime.command_line(cfg.prog, argv))
            stop = min(cfg.steps, cfg.stop_after) if cfg.stop_after else cfg.steps
            if run.start >= stop:
                print(f"{cfg.out} is already at step {run.start} (>= {stop}); nothing to do")
                return {"step": run.start}
            t = train(cfg, run, stop, rank, world)
            if world > 1:
                dist.barrier()
            if rank == 0:
                print(f"done: step {t['step']} -> {cfg.out}; {t['samples'] / max(t['time'], 1e-9):.1f} samples/s, "
                      f"data wait {100 * t['wait'] / max(t['time'], 1e-9):.1f}% of step time; "
                      f"metrics {metrics_path(cfg)}")
            return t
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
