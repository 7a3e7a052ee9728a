"""Stage 1 of XS-VLA: Coarse-Grained Spatial Distillation (CSD) — teacher labels, the student, its learning curve.

Implements Method §Stage 1 and App. A.1 of the paper (its values as it states them):
1. a teacher gives the image-plane center (x, y) in [0, 1000] and a confidence c of the object to manipulate
   next; annotations with c >= 0.5 are kept;
2. the center is quantised to the 3x3 vocabulary: r = min(floor(3y/1001), 2), q = min(floor(3x/1001), 2);
3. the student VLM (full model with its LM head) learns the label by teacher-forced cross-entropy on the label
   tokens only, L_CSD = -1/L sum_j log p(s_j | I, l, s_<j), label smoothing 0.1; episodes split 80/20, every
   5th training frame, capped sqrt inverse-frequency sampling, flip with left/right swap, photometric jitter;
4. the learning curve: every `--eval_every` steps (and at the last) App. B's scoring (greedy generation, the
   leading-label parser, micro accuracy) on a fixed subset of App. B's natural manifest (500 held-out frames,
   seed 42) and as many training frames -> {"heldout_micro", "train_micro"} records in metrics.jsonl.
The full App. B diagnostics of a checkpoint (both manifests, the majority baseline, the untrained model, per-task
and per-class tables) are analysis/csd_eval.py.

Teachers (xsvla/teacher.py, with the 3x3 vocabulary and the label store): `oracle` (default) reads the simulator's
recorded annotation.target_center / target_visible (ground truth standing in for a VLM; `--teacher_noise p`
replaces a fraction p of labels with a wrong one, as a real teacher errs: the paper's agreed with humans 72 % of
the time); a hub id or folder runs Qwen3-VL.

Presets: the fields' defaults are App. A.1 (`paper`). `--preset auto` (default) is `tiny` for `--vlm tiny` and
`paper` otherwise. `tiny` is a CPU budget and prints what it changes at start: 3,000 steps, batch 16, lr 3e-4 with
100 warmup steps and cosine decay to 10 %, the vision tower trained (a random-init tower has nothing to preserve),
half of the training samples on App. B's eval prompt (a student with no language pretraining does not carry a
label from one prompt to another), the curve every 500 steps on 128 + 128 frames. `--budget 1h` (tiny only, as in
lfm.py) gives it 12,000 steps. `--smoke`: a few steps in seconds, then save. Why each change: docs/EXPERIMENTS.md.
Training runs under bf16 autocast on CUDA and on a CPU with bf16 matmuls (runtime.use_bf16, shared with lfm.py),
in fp32 otherwise; csd_config.json records which; the curve runs in fp32.

Choices where the paper is silent (the teacher's are in xsvla/teacher.py): the teacher labels only the frames CSD
uses (training frames at the stride, every held-out frame); the training prompt is "The robot needs to
<instruction>. " + the paper's localisation prompt, after the image, in the model's chat template; the label tokens
are " " + label with no end token (which is why the paper's student copies prompt text after its label); a flipped
frame also swaps the words left/right in its instruction ("the cube left of the plate" would otherwise name
another cube); `--image_only` asks "What does this image show?" and trains on the fixed answer "robot
manipulation" (App. ablation: same images, no instruction, no position); for `--vlm tiny` the tokenizer also
learns the prompts and the dataset's instructions (backbone.load_vlm's extra_corpus; the checkpoint carries it);
each batch runs as two forward passes, its rows grouped by length (`length_groups`: the same loss and gradient,
without padding the training prompt's rows to App. B's longer prompt).

    python csd.py                                   # oracle labels -> tiny student -> csd.ckpt/
    python csd.py --smoke                           # a few steps, seconds
    python csd.py --budget 1h                       # the longer CPU budget (about 50 CPU-minutes)
    python -m analysis.csd_eval --ckpt csd.ckpt     # App. B diagnostics -> runs/csd_eval/
    python csd.py --dataset HuggingFaceVLA/libero --max_episodes 100 --teacher Qwen/Qwen3-VL-4B-Instruct \\
        --vlm HuggingFaceTB/SmolVLM2-256M-Video-Instruct  # paper scale
    torchrun --nproc_per_node 8 csd.py --vlm HuggingFaceTB/SmolVLM2-256M-Video-Instruct ...
    python csd.py --preset paper --pretrained false --smoke --dataset demos/libero_standin  # paper geometry offline
`--pretrained false`: the student's geometry with random weights and, without the hub, a stand-in tokenizer
(xsvla/backbone.py; announced): a shape, dtype and memory check of the paper scale, its numbers meaningless.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import shutil
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

import data
from model import count_params
from sim import record
from xsvla import augment, backbone, lerobot, runtime
from xsvla.teacher import (EVAL_PROMPT, IMAGE_ONLY_PROMPT, IMAGE_ONLY_TARGET, LABELS, TRAIN_PROMPT, LabelStore,
                           flip_label, label_frames, make_teacher, tokenizer_corpus)


# ----------------------------------------------------------------------------- the student's answers
def parse_label(text: str) -> str | None:
    """Leading-label parser (App. B): the label the normalised generation begins with, else None."""
    t = re.sub(r"\s+", " ", text.strip().lower()).lstrip(" \"'`*:.-")
    return next((lab for lab in sorted(LABELS, key=len, reverse=True) if t.startswith(lab)), None)  # longest first


# ----------------------------------------------------------------------------- config
@dataclass
class CSDConfig:
    """Stage 1's flags. Every default is the paper's value (App. A.1, App. B), or where it is silent the named
    source's; a preset (PRESETS) lists what it changes."""
    # what to train
    preset: str = "auto"  # auto (tiny for --vlm tiny, else paper) | tiny | paper
    vlm: str = "tiny"  # student: "tiny" (or tiny64 ..., backbone.TINY_GEOMETRIES) or a SmolVLM hub id / folder
    #                    (the paper preset: SmolVLM2-256M)
    pretrained: bool = True  # false: random weights from the student's config, with the hub processor or a
    #                          stand-in (the offline shape check)
    image_only: bool = False  # the "image-only pretrain" ablation (no instruction, no position labels)
    # data
    dataset: str = record.DEFAULT_DATASET  # LeRobot dataset folder or hub id (the default is recorded if missing)
    image_key: str = lerobot.LIBERO_IMAGE_KEYS[0]  # the camera the teacher and student see (agentview)
    max_episodes: int = 0  # use the first N episodes (0 = all; the paper labels 100 LIBERO episodes)
    holdout_frac: float = 0.2  # last 20 % of the episodes held out (App. A.1: 0-79 / 80-99)
    frame_stride: int = 5  # every 5th frame of the training episodes (App. A.1)
    # teacher and labels (§Stage 1)
    teacher: str = "oracle"  # oracle | a Qwen3-VL hub id or folder
    teacher_noise: float = 0.0  # oracle only: fraction of labels replaced by a wrong one
    teacher_batch: int = 8  # teacher generation batch
    labels: str = ""  # label store path ("" = <dataset>/annotations/<teacher>.parquet)
    min_confidence: float = 0.5  # accept an annotation iff c >= this (App. A.1: 0.5)
    # loss and augmentation
    weight_cap: float = 10.0  # cap of the sqrt inverse-frequency weight (App. A.1: 10)
    label_smoothing: float = 0.1  # on the label-token cross-entropy (App. A.1)
    flip_prob: float = 0.5  # horizontal flip with label swap (App. A.1: 0.5)
    jitter: bool = True  # photometric jitter: brightness, contrast, saturation, hue, sharpness (App. A.1)
    eval_prompt_frac: float = 0.0  # share of training samples on App. B's eval prompt instead (paper 0; tiny 0.5)
    # optimisation
    budget: str = "default"  # named budget for the tiny preset on the 2-core CPU: default (3,000 steps) | 1h (12,000)
    steps: int = 10_000  # optimisation steps (App. A.1; tiny 3,000)
    batch_size: int = 4  # per process (App. A.1; tiny 16)
    lr: float = 1e-4  # AdamW learning rate (App. A.1; tiny 3e-4)
    weight_decay: float = 1e-2  # AdamW weight decay (App. A.1)
    grad_clip: float = 10.0  # max grad norm (App. A.1)
    warmup_steps: int = 0  # linear warmup (paper none; tiny 100)
    schedule: str = "constant"  # constant (paper) | cosine (to 10 % of lr at the last step; tiny) after warmup
    freeze_vision: bool = True  # freeze the vision encoder (App. A.1); the tiny presets train it
    image_size: int = 0  # student image size (0 = the model's own)
    # learning curve (App. B's scoring)
    eval_every: int = 2000  # learning curve: held-out / training accuracy every N steps and at the last (0 = off)
    eval_every_frames: int = 200  # learning curve: frames per sample (held-out and training; tiny presets 128)
    eval_prompt: str = "paper"  # learning curve: paper (App. B eval prompt) | train (the training prompt)
    eval_batch: int = 8  # generation batch (App. B: 8)
    eval_max_new_tokens: int = 16  # greedy new tokens (App. B: 16)
    natural_size: int = 500  # natural manifest size (App. B: 500)
    natural_seed: int = 42  # natural manifest seed (App. B: 42)
    # checkpoints and logs
    out: str = "csd.ckpt"  # output checkpoint folder (Hugging Face layout)
    save_every: int = 2000  # checkpoint interval in steps (App. A.1)
    log_every: int = 25  # metrics.jsonl interval (steps)
    # run control
    resume: bool = False  # continue from --out's training state
    stop_after: int = 0  # stop (and save) once this step is reached, as if interrupted; 0 = run to `steps`
    smoke: bool = False  # a few steps with tiny batches (seconds), then save: for tests and quick checks
    seed: int = 0  # sampling, augmentation and init seed
    device: str = "auto"  # auto | cpu | cuda
    dtype: str = "auto"  # auto | fp32 | bf16 (training autocast); auto = bf16 on cuda and on a CPU with bf16 matmuls

    def __post_init__(self):
        if self.preset not in PRESETS and self.preset != "auto":
            raise ValueError(f"--preset {self.preset}: expected auto or one of {', '.join(PRESETS)}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"--schedule {self.schedule}: expected constant or cosine")
        if self.dtype not in ("auto", "fp32", "bf16"):
            raise ValueError(f"--dtype {self.dtype}: expected auto, fp32 or bf16")
        if self.eval_prompt not in ("paper", "train"):
            raise ValueError(f"--eval_prompt {self.eval_prompt}: expected paper or train")
        for k in ("steps", "batch_size", "frame_stride", "save_every", "log_every", "eval_batch", "eval_every_frames"):
            if getattr(self, k) < 1:
                raise ValueError(f"--{k} must be >= 1, got {getattr(self, k)}")
        for k in ("flip_prob", "eval_prompt_frac", "teacher_noise"):
            if not 0 <= getattr(self, k) <= 1:
                raise ValueError(f"--{k} must be in [0, 1], got {getattr(self, k)}")
        if self.eval_every < 0:
            raise ValueError(f"--eval_every must be >= 0 (0 = no learning curve), got {self.eval_every}")


PRESETS = {  # each lists only what it changes from the fields' defaults (App. A.1)
    "paper": {"vlm": backbone.PAPER_VLM},  # App. A.1's student, SmolVLM2-256M-Video-Instruct
    "tiny": {"steps": 3000, "batch_size": 16, "lr": 3e-4, "warmup_steps": 100, "schedule": "cosine",
             "freeze_vision": False, "save_every": 1000, "eval_prompt_frac": 0.5, "eval_every": 500,
             "eval_every_frames": 128},
}
BUDGETS = {"default": {}, "1h": {"steps": 12000, "save_every": 2000}}  # named CPU budgets of the tiny preset
SMOKE = {"steps": 4, "batch_size": 2, "warmup_steps": 0, "save_every": 4, "log_every": 1, "eval_every": 4,
         "eval_every_frames": 4, "eval_max_new_tokens": 3}  # --smoke: on top of the preset, unless a flag says otherwise


def auto_preset(given: dict) -> str:
    preset = given.get("preset", "auto")
    return ("tiny" if given.get("vlm", "tiny") in backbone.TINY_GEOMETRIES else "paper") if preset == "auto" else preset


def parse_config(argv=None, cls=None, doc: str = __doc__, presets=PRESETS) -> tuple[CSDConfig, dict]:
    """CSDConfig (or a subclass: analysis/csd_eval.py's) from flat flags; the preset fills what was not given."""
    cfg, given = runtime.parse(cls or CSDConfig, argv, presets, doc, preset_of=auto_preset)
    if cfg.budget not in BUDGETS:
        raise SystemExit(f"--budget {cfg.budget!r}: expected one of {', '.join(BUDGETS)}")
    if cfg.budget != "default" and auto_preset(given) != "tiny":
        raise SystemExit(f"--budget {cfg.budget}: the named budgets are for the tiny preset on the CPU")
    say = print if int(os.environ.get("RANK", "0")) == 0 else None
    layers = {f"budget {cfg.budget}": BUDGETS[cfg.budget], "--smoke": SMOKE if cfg.smoke else {}}
    return runtime.fill_layers(cfg, layers, given, say), given


# ----------------------------------------------------------------------------- frames and labels
def select_episodes(ds, cfg: CSDConfig) -> tuple[list[int], list[int]]:
    """Episode positions for training / held out: a fixed split of the first max_episodes (0 = all)."""
    n = ds.num_episodes if cfg.max_episodes <= 0 else min(cfg.max_episodes, ds.num_episodes)
    return data.split_episodes(n, cfg.holdout_frac)


def frame_indices(ds, episodes: list[int], stride: int = 1) -> np.ndarray:
    """Dataset indices of the frames of `episodes` whose frame_index % stride == 0."""
    fr = ds.column("frame_index")
    idx = [np.arange(ds.episodes[e]["from_index"], ds.episodes[e]["to_index"]) for e in episodes]
    idx = np.concatenate(idx) if idx else np.zeros(0, np.int64)
    return idx[fr[idx] % stride == 0]


def prepare_labels(cfg: CSDConfig, ds, device) -> tuple[LabelStore, list, list]:
    """Label the frames CSD uses (training frames at the stride, all held-out frames) and split them."""
    train_eps, held_eps = select_episodes(ds, cfg)
    tr, he = frame_indices(ds, train_eps, cfg.frame_stride), frame_indices(ds, held_eps, 1)
    new_teacher = lambda: make_teacher(cfg.teacher, cfg.teacher_noise, device, cfg.teacher_batch, cfg.seed)
    teacher = new_teacher() if cfg.teacher == "oracle" else None
    name = teacher.name if teacher else Path(cfg.teacher).name
    store = LabelStore(cfg.labels or LabelStore.default_path(ds.root, name)).load()
    ep, fr = ds.column("episode_index"), ds.column("frame_index")
    need = np.concatenate([tr, he])
    if any((ep[i], fr[i]) not in store for i in need):
        teacher = teacher or new_teacher()
        store = label_frames(ds, teacher, need, store, cfg.image_key, cfg.min_confidence)
    else:
        print(f"labels: reusing {store.path} ({len(store)} frames, teacher {name})")
    return store, store.accepted(ds, tr), store.accepted(ds, he)


def sampling_weights(labels: list[str]) -> np.ndarray:
    """Capped square-root inverse frequency per sample: w = min(sqrt(n_max / n_class), 10) (App. A.1), float64 (N,)."""
    _, inverse, counts = np.unique(np.asarray(labels, dtype=str), return_inverse=True, return_counts=True)
    per_class = np.minimum(np.sqrt(counts.max() / counts), 10.0)
    return per_class[inverse]


def flip_instruction(text: str) -> str:
    """The instruction for the mirrored image: the words left and right swapped ("the cube left of the plate")."""
    return re.sub(r"\b(left|right)\b", lambda m: {"left": "right", "right": "left"}[m.group(1)], text)


def augment_frame(img: np.ndarray, label: str, instruction: str, rng: np.random.Generator, flip_prob: float, jitter: bool):
    """Flip with p (label and instruction mirrored), then photometric jitter; no other geometric transform."""
    if rng.random() < flip_prob:
        img, label, instruction = augment.hflip(img), flip_label(label), flip_instruction(instruction)
    if jitter:
        img = augment.photometric_jitter(img, rng)
    return img, label, instruction


# ----------------------------------------------------------------------------- student batches and loss
def student_prompt(instruction: str, mode: str) -> str:
    """train: image + instruction + the paper's localisation prompt; paper: App. B's eval prompt; image_only."""
    if mode == "image_only":
        return IMAGE_ONLY_PROMPT
    if mode == "paper":
        return EVAL_PROMPT.format(instruction=instruction.rstrip(". "))
    return f"The robot needs to {instruction.rstrip('. ')}. {TRAIN_PROMPT}"


def chat_text(processor, prompt: str) -> str:
    """The user turn (one image, then the prompt) and the assistant opening, in the model's chat template."""
    tok = processor.tokenizer
    tpl = getattr(processor, "chat_template", None) or tok.chat_template
    msg = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
    return tok.apply_chat_template(msg, chat_template=tpl, add_generation_prompt=True, tokenize=False)


def encode(processor, images: list[np.ndarray], prompts: list[str], padding_side: str = "left") -> dict:
    processor.tokenizer.padding_side = padding_side
    return dict(processor(text=[chat_text(processor, p) for p in prompts], images=[[im] for im in images],
                          return_tensors="pt", padding=True))


def make_train_batch(processor, images, prompts, targets) -> dict:
    """Prompt tokens then " " + target tokens, right-padded; labels = -100 except on the target tokens.

    input_ids / attention_mask / labels: (B, T); pixel_values: (B, 1, 3, S, S)."""
    enc = encode(processor, images, prompts, "right")
    tok = processor.tokenizer
    seqs, labs = [], []
    for ids, m, t in zip(enc["input_ids"], enc["attention_mask"], targets):
        prefix = ids[m.bool()].tolist()
        tgt = tok(" " + t, add_special_tokens=False)["input_ids"]
        seqs.append(prefix + tgt)
        labs.append([-100] * len(prefix) + tgt)
    T, pad = max(map(len, seqs)), tok.pad_token_id if tok.pad_token_id is not None else 0
    batch = {k: v for k, v in enc.items() if k not in ("input_ids", "attention_mask")}
    batch["input_ids"] = torch.tensor([s + [pad] * (T - len(s)) for s in seqs])
    batch["attention_mask"] = torch.tensor([[1] * len(s) + [0] * (T - len(s)) for s in seqs])
    batch["labels"] = torch.tensor([s + [-100] * (T - len(s)) for s in labs])
    return batch


def csd_loss(logits: torch.Tensor, labels: torch.Tensor, label_smoothing: float = 0.1) -> torch.Tensor:
    """L_CSD: per sample the mean over its L label tokens of the smoothed CE of p(s_j | I, l, s_<j), then
    the batch mean. logits (B, T, V) predict token t+1 at t; labels (B, T), -100 outside the label."""
    tgt = labels[:, 1:]  # (B, T-1)
    mask = tgt != -100
    ce = F.cross_entropy(logits[:, :-1].float().transpose(1, 2), tgt.clamp(min=0), reduction="none",
                         label_smoothing=label_smoothing)  # (B, T-1)
    per_sample = (ce * mask).sum(1) / mask.sum(1).clamp(min=1)
    return per_sample.mean()


def length_groups(batch: dict) -> list[dict]:
    """The batch's rows in at most two groups of similar length, each trimmed to its own longest row.

    A batch mixes the training prompt and App. B's (about 54 and 109 tokens with the tiny tokenizer), so one
    tensor padded to the longest row spends about 15 % of the text model on padding. Padding is on the right,
    after every real token, so trimming it changes no logit that the loss reads."""
    n = batch["attention_mask"].sum(1)  # (B,) real tokens per row
    cut = (n.min() + n.max()) / 2
    groups = []
    for rows in (n <= cut, n > cut):
        if rows.any():
            T = int(n[rows].max())
            groups.append({k: v[rows][:, :T] if k in ("input_ids", "attention_mask", "labels") else v[rows]
                           for k, v in batch.items()})
    return groups


def backward_step(net, batch: dict, label_smoothing: float, amp, sync_last_only: bool = False) -> torch.Tensor:
    """Forward and backward each length group; return L_CSD over the whole batch (detached).

    Each group's mean is weighted by its share of the rows, so loss and gradient are the full batch's mean.
    sync_last_only: under DistributedDataParallel, reduce the gradients once, after the last group."""
    groups, total, loss = length_groups(batch), len(batch["labels"]), 0.0
    for k, g in enumerate(groups):
        labels = g.pop("labels")
        quiet = net.no_sync() if sync_last_only and k < len(groups) - 1 else contextlib.nullcontext()
        with quiet:
            with amp:
                logits = net(**g).logits  # (b, T_group, V)
            part = csd_loss(logits, labels, label_smoothing) * (len(labels) / total)
            part.backward()
        loss = loss + part.detach()
    return loss


# ----------------------------------------------------------------------------- training
def load_student(name: str, image_size: int, seed: int, corpus=(), pretrained: bool = True):
    """(vlm, processor) from backbone.load_vlm: "tiny" (seeded random init; its tokenizer also learns `corpus`, the
    prompts and instructions, so they cost fewer tokens), a hub id or a CSD checkpoint (its own tokenizer);
    pretrained=False: random weights, and where no real processor can be had a stand-in that also learns `corpus`."""
    torch.manual_seed(seed)
    try:
        vlm, proc = backbone.load_vlm(name, image_size or None, extra_corpus=tuple(corpus), pretrained=pretrained) \
            if name in backbone.TINY_GEOMETRIES or not pretrained else backbone.load_vlm(name, image_size or None)
        proc.image_processor.do_image_splitting = False  # one image at the model's size (SmolVLA feeds it so)
        return vlm, proc
    except OSError as e:
        raise SystemExit(f"--vlm {name}: not a SmolVLM folder or reachable hub id ({str(e).splitlines()[0][:200]})")
    except ValueError as e:  # pretrained=False on a name it cannot build, a processor that does not fit the model
        raise SystemExit(f"--vlm {name}: {e}") from None


def set_trainable(vlm, freeze_vision: bool) -> tuple[int, int]:
    """Freeze the vision encoder (paper) or not; returns (trainable, frozen) parameter counts."""
    vision = vlm.model.vision_model
    for p in vision.parameters():
        p.requires_grad_(not freeze_vision)
    return count_params(vlm)


def save_checkpoint(vlm, processor, out: Path, cfg: CSDConfig, step: int, optimizer=None, log_path=None,
                    command: str = "", precision: str = "fp32"):
    """csd.ckpt/, atomically (runtime.atomic_dir): save_pretrained of the VLM and the processor (Hugging Face layout),
    csd_config.json (the config, the step, the command and the precision it trained in), metrics.jsonl and
    training_state.pt (optimizer + step, for --resume)."""
    with runtime.atomic_dir(out) as tmp:
        vlm.save_pretrained(tmp)
        processor.save_pretrained(tmp)
        config = {**dataclasses.asdict(cfg), "step": step, "command": command, "precision": precision}
        (tmp / "csd_config.json").write_text(json.dumps(config, indent=2))
        if optimizer is not None:
            torch.save({"step": step, "optimizer": optimizer.state_dict()}, tmp / "training_state.pt")
        if log_path is not None and Path(log_path).exists():
            shutil.copy2(log_path, tmp / "metrics.jsonl")


def train_batch(ds, items, weights, processor, cfg: CSDConfig, step: int, rank: int) -> dict:
    """One batch, a pure function of (seed, rank, step): sampling and augmentation replay exactly on --resume.
    Its own streams, apart from the model's step seed (runtime.step_seed), as lfm.py's data order is."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + rank * 7919 + step)
    rng = np.random.default_rng([cfg.seed, rank, step])
    pick = torch.multinomial(weights, cfg.batch_size, replacement=True, generator=g).tolist()
    tasks = ds.column("task_index")
    images, prompts, targets = [], [], []
    for j in pick:
        i, label = items[j]
        img, label, instr = augment_frame(ds.image(cfg.image_key, i), label, ds.tasks[int(tasks[i])], rng,
                                          cfg.flip_prob, cfg.jitter)
        images.append(img)
        mode = "paper" if rng.random() < cfg.eval_prompt_frac else "train"
        prompts.append(student_prompt(instr, "image_only" if cfg.image_only else mode))
        targets.append(IMAGE_ONLY_TARGET if cfg.image_only else label)
    return make_train_batch(processor, images, prompts, targets)


def labels_on_all_ranks(cfg: CSDConfig, ds, device, rank: int, world: int) -> tuple[list, list]:
    """Rank 0 labels (and records the embedded dataset if needed); the others then read the store it wrote."""
    items = held = None
    if rank == 0:
        _, items, held = prepare_labels(cfg, ds, device)
    if world > 1:
        torch.distributed.barrier()
        if rank > 0:
            _, items, held = prepare_labels(cfg, ds, device)
    if not items:
        raise SystemExit(f"--dataset {cfg.dataset}: no accepted labels in the training episodes")
    return items, held


def build_student(cfg: CSDConfig, ds, device, resume: bool):
    """-> vlm, processor, trainable params, AdamW (state restored on --resume), start step."""
    out = Path(cfg.out)
    vlm, processor = load_student(str(out) if resume else cfg.vlm, cfg.image_size, cfg.seed,
                                  tokenizer_corpus(ds.tasks), cfg.pretrained or resume)
    vlm.to(device).train()
    n_train, n_frozen = set_trainable(vlm, cfg.freeze_vision)
    if cfg.freeze_vision:
        vlm.model.vision_model.eval()  # frozen parts stay in eval mode
    params = [p for p in vlm.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if resume:
        st = torch.load(out / "training_state.pt", map_location=device, weights_only=True)
        opt.load_state_dict(st["optimizer"])
        start = int(st["step"])
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"student {cfg.vlm}: {n_train / 1e6:.2f}M trainable, {n_frozen / 1e6:.2f}M frozen parameters"
              + (f"; resuming at step {start}" if resume else ""))
    return vlm, processor, params, opt, start


def open_log(out: Path, resume: bool, start: int) -> Path:
    """The live metrics.jsonl beside --out (copied into each checkpoint); on --resume, cut to <= start."""
    log_path = out.with_name(out.name + ".metrics.jsonl")
    src = log_path if log_path.exists() else out / "metrics.jsonl"
    lines = src.read_text().splitlines() if resume and src.exists() else []
    log_path.write_text("".join(l + "\n" for l in lines if json.loads(l)["step"] <= start))
    return log_path


# ----------------------------------------------------------------------------- the learning curve (App. B's scoring)
def natural_manifest(ds, held: list[tuple[int, str]], cfg: CSDConfig) -> list[dict]:
    """App. B's natural manifest: natural_size unique held-out frames, uniform, default_rng(natural_seed).
    Rows: dataset index, episode, frame, label."""
    rng = np.random.default_rng(cfg.natural_seed)
    pick = sorted(rng.choice(len(held), min(cfg.natural_size, len(held)), replace=False).tolist())
    return [manifest_row(ds, *held[j]) for j in pick]


def manifest_row(ds, i: int, label: str) -> dict:
    return {"index": int(i), "episode_index": int(ds.column("episode_index")[i]),
            "frame_index": int(ds.column("frame_index")[i]), "label": label}


@torch.no_grad()
def predict(vlm, processor, ds, manifest: list[dict], cfg: CSDConfig, device, desc: str) -> list[str]:
    """Greedy generations (eval_max_new_tokens new tokens, batch eval_batch, no test-time augmentation)."""
    vlm.eval()
    tasks, outs = ds.column("task_index"), []
    mode = "image_only" if cfg.image_only else ("paper" if cfg.eval_prompt == "paper" else "train")
    for s in tqdm(range(0, len(manifest), cfg.eval_batch), desc=desc, unit="batch", leave=False):
        rows = manifest[s:s + cfg.eval_batch]
        images = [ds.image(cfg.image_key, r["index"]) for r in rows]
        prompts = [student_prompt(ds.tasks[int(tasks[r["index"]])], mode) for r in rows]
        enc = {k: v.to(device) for k, v in encode(processor, images, prompts, "left").items()}
        pad = processor.tokenizer.pad_token_id
        gen = vlm.generate(**enc, max_new_tokens=cfg.eval_max_new_tokens, do_sample=False, pad_token_id=pad)
        outs += processor.tokenizer.batch_decode(gen[:, enc["input_ids"].shape[1]:], skip_special_tokens=True)
    return outs


def score(refs: list[str], preds: list[str | None]) -> dict:
    """Micro accuracy, macro over the reference classes present, per-class, prediction counts, confusion."""
    present = [lab for lab in LABELS if lab in refs]
    per = {lab: {"n": refs.count(lab), "correct": sum(r == p == lab for r, p in zip(refs, preds))} for lab in present}
    for v in per.values():
        v["acc"] = v["correct"] / v["n"]
    cols = list(LABELS) + ["unparsed"]
    conf = [[sum(r == a and (p or "unparsed") == b for r, p in zip(refs, preds)) for b in cols] for a in LABELS]
    correct = sum(r == p for r, p in zip(refs, preds))
    return {"n": len(refs), "correct": correct, "micro": correct / max(len(refs), 1),
            "macro": float(np.mean([v["acc"] for v in per.values()])) if per else 0.0, "per_class": per,
            "pred_dist": dict(Counter(p or "unparsed" for p in preds).most_common()),
            "confusion": {"rows": list(LABELS), "cols": cols, "counts": conf}}


def curve_samples(ds, items: list[tuple[int, str]], held: list[tuple[int, str]], cfg: CSDConfig) -> dict[str, list[dict]]:
    """The fixed frames of csd.py's learning curve (--eval_every): n = eval_every_frames held-out frames spread
    evenly over the natural manifest (so each is a frame analysis/csd_eval.py scores; evenly rather than the
    first n, which lie in the first few held-out episodes), and n training frames drawn once with
    default_rng(natural_seed), unaugmented. Rows as the manifests' (dataset index, episode, frame, label)."""
    natural = natural_manifest(ds, held, cfg)
    n = min(cfg.eval_every_frames, len(natural), len(items))
    pick = sorted(np.random.default_rng(cfg.natural_seed).choice(len(items), n, replace=False).tolist())
    train = [manifest_row(ds, *items[j]) for j in pick]
    return {"heldout": [natural[j * len(natural) // n] for j in range(n)], "train": train}


def sample_accuracy(vlm, processor, ds, samples: dict[str, list[dict]], cfg: CSDConfig, device) -> dict:
    """{"<name>_micro": accuracy} per sample, scored as App. B scores: predict (greedy, cfg's eval prompt),
    the leading-label parser, score. Leaves vlm in eval mode (the caller restores train mode)."""
    out = {}
    for name, man in samples.items():
        preds = [parse_label(t) for t in predict(vlm, processor, ds, man, cfg, device, f"curve {name}")]
        out[f"{name}_micro"] = round(score([r["label"] for r in man], preds)["micro"], 4)
    return out


def curve_frames(cfg: CSDConfig, ds, items, held) -> dict[str, list[dict]]:
    """The learning curve's fixed held-out and training frames (curve_samples); {} when it is off."""
    if cfg.eval_every == 0:
        return {}
    if cfg.image_only:  # the student never sees a position label, so its localisation accuracy is 0 by design
        print("csd: --image_only: no learning curve (--eval_every ignored)")
        return {}
    if not held:
        print("csd: no accepted labels in the held-out episodes: no learning curve (--eval_every ignored)")
        return {}
    samples = curve_samples(ds, items, held, cfg)
    print(f"csd: learning curve every {cfg.eval_every} steps on {len(samples['heldout'])} held-out + "
          f"{len(samples['train'])} training frames")
    return samples


def curve_point(vlm, processor, ds, samples, cfg: CSDConfig, device, step: int, log_path: Path) -> dict:
    """One point of the learning curve -> metrics.jsonl: held-out and training micro accuracy, scored as App. B
    scores (sample_accuracy). The RNG is forked (training does not see it) and train mode restored."""
    t0 = time.time()
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        acc = sample_accuracy(vlm, processor, ds, samples, cfg, device)
    vlm.train()
    if cfg.freeze_vision:
        vlm.model.vision_model.eval()  # as build_student left it
    rec = {"step": step, "heldout_micro": acc["heldout_micro"], "train_micro": acc["train_micro"],
           "eval_frames": len(samples["heldout"]), "eval_s": round(time.time() - t0, 1)}
    with open(log_path, "a") as f:
        f.write(json.dumps(rec) + "\n")
    return rec


def log_step(log_path: Path, step: int, loss, gnorm, lr: float, t0: float, c0: float) -> dict:
    """One metrics.jsonl record; cpu_s is the process's CPU time, the honest figure on a shared machine."""
    rec = {"step": step, "loss": round(loss.item(), 5), "grad_norm": round(gnorm.item(), 4), "lr": lr,
           "elapsed_s": round(time.time() - t0, 1), "cpu_s": round(time.process_time() - c0, 1)}
    with open(log_path, "a") as f:
        f.write(json.dumps(rec) + "\n")
    return rec


def train(cfg: CSDConfig, command: str = "") -> Path:
    rank, world, device = runtime.init_distributed(cfg.device)
    if cfg.dataset == record.DEFAULT_DATASET and rank == 0:
        record.ensure_embedded_dataset(cfg.dataset)
    if world > 1:
        torch.distributed.barrier()
    ds = lerobot.LeRobotDataset(cfg.dataset, required_features=[cfg.image_key])
    items, held = labels_on_all_ranks(cfg, ds, device, rank, world)
    out = Path(cfg.out)
    resume = cfg.resume and (out / "training_state.pt").exists()
    if cfg.resume and not resume:
        raise SystemExit(f"--resume: {out}/training_state.pt not found (train without --resume first)")
    vlm, processor, params, opt, start = build_student(cfg, ds, device, resume)
    net = vlm if world == 1 else torch.nn.parallel.DistributedDataParallel(
        vlm, device_ids=[device.index] if device.type == "cuda" else None)
    labels = [lab for _, lab in items]
    weights = torch.as_tensor(sampling_weights(labels), dtype=torch.float64)
    bf16 = runtime.use_bf16(cfg.dtype, device)
    precision = "bf16" if bf16 else "fp32"
    if rank == 0:
        print(f"csd: {len(items)} training frames {dict(Counter(labels))}, {len(held)} held-out; "
              f"{world} process(es) on {device}, {'bf16 autocast' if bf16 else 'fp32'}")
    log_path = open_log(out, resume, start) if rank == 0 else None
    curve = curve_frames(cfg, ds, items, held) if rank == 0 else {}
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)
    stop = min(cfg.steps, cfg.stop_after) if cfg.stop_after else cfg.steps
    t0, c0, step, done = time.time(), time.process_time(), start, start
    bar = tqdm(range(start, stop), desc="csd", unit="step", disable=rank > 0, initial=start, total=stop)
    postfix = {}
    with runtime.sigterm_as_interrupt():  # a scheduler's preemption saves like Ctrl-C
        try:
            for step in bar:
                for grp in opt.param_groups:
                    grp["lr"] = runtime.lr_at(step, cfg.lr, 0.1 * cfg.lr, cfg.warmup_steps, cfg.steps, cfg.schedule)
                batch = {k: v.to(device) for k, v in train_batch(ds, items, weights, processor, cfg, step, rank).items()}
                torch.manual_seed(runtime.step_seed(cfg.seed, step, rank))  # dropout, if any (lfm.py's rule)
                opt.zero_grad(set_to_none=True)
                loss = backward_step(net, batch, cfg.label_smoothing, amp, sync_last_only=world > 1)
                gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                opt.step()
                done = step + 1
                if rank == 0 and (done % cfg.log_every == 0 or done == stop):
                    rec = log_step(log_path, done, loss, gnorm, opt.param_groups[0]["lr"], t0, c0)
                    postfix.update(loss=f"{rec['loss']:.4f}", gnorm=f"{rec['grad_norm']:.2f}", lr=f"{rec['lr']:.1e}")
                    bar.set_postfix(postfix)
                if curve and (done % cfg.eval_every == 0 or done == stop):
                    point = curve_point(vlm, processor, ds, curve, cfg, device, done, log_path)
                    postfix.update(heldout=f"{100 * point['heldout_micro']:.0f}%",
                                   train_acc=f"{100 * point['train_micro']:.0f}%")
                    bar.set_postfix(postfix)
                if rank == 0 and (done % cfg.save_every == 0 or done == stop):
                    save_checkpoint(vlm, processor, out, cfg, done, opt, log_path, command, precision)
        except KeyboardInterrupt:  # Ctrl-C / SIGTERM: keep every finished step, then stop
            if rank == 0 and done > start:
                save_checkpoint(vlm, processor, out, cfg, done, opt, log_path, command, precision)
            raise SystemExit(f"csd: interrupted after step {done}; saved to {out} (continue with --resume)")
    if world > 1:
        torch.distributed.barrier()
    if rank == 0:
        print(f"csd: {done} steps ({(done - start) / max(time.time() - t0, 1e-9):.2f} steps/s) -> {out}")
    return out


def main(argv=None):
    cfg, _ = parse_config(argv)
    try:
        return train(cfg, runtime.command_line("csd.py", argv))
    except lerobot.DatasetError as e:  # one line naming the file and the feature, not a traceback
        raise SystemExit(f"csd.py: {e}") from None


if __name__ == "__main__":
    main()
