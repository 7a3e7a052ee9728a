"""CSD's labels and prompts: the paper's 3x3 vocabulary, the teachers that produce it and the prompts the student
answers (Method §Stage 1, App. A.1, App. B).

A teacher gives, for one frame and its instruction, the image-plane center (x, y) in [0, 1000] of the object the
robot should manipulate next and a confidence c; `label_frames` keeps c >= 0.5 and quantises the center to one of
the nine LABELS, storing everything in a LabelStore (one parquet file) keyed by (episode_index, frame_index), so a
re-run with the same teacher reuses it. Two teachers:

- `OracleTeacher` (the embedded default): the simulator's recorded annotation.target_center / target_visible,
  ground truth standing in for a VLM; `noise` p replaces a fraction p of labels with a wrong one, as a real teacher
  errs (the paper's agreed with humans 72 % of the time).
- `QwenTeacher` (`load_qwen_teacher`, e.g. Qwen/Qwen3-VL-4B-Instruct): transformers' Qwen3-VL on the unmodified
  frame with TEACHER_PROMPT, greedy; `parse_teacher_output` turns what it prints into numbers or a counted reason.

Choices where the paper is silent: the prompt's wording (its content is the paper's); JSON is enforced by the
parser, not by constrained decoding. The student's prompts are here so that lfm.py's tokenizer can learn them
(`tokenizer_corpus`); the student's training and App. B are csd.py.
"""
from __future__ import annotations

import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from xsvla import lerobot

LABELS = ("top left", "top center", "top right", "middle left", "center", "middle right",
          "bottom left", "bottom center", "bottom right")  # row-major: rows top/middle/bottom, cols left/center/right
_FLIP = {"top left": "top right", "middle left": "middle right", "bottom left": "bottom right"}
FLIP = {**_FLIP, **{v: k for k, v in _FLIP.items()}, "top center": "top center", "center": "center",
        "bottom center": "bottom center"}
TEACHER_PROMPT = (
    'The robot has been told: "{instruction}". Find the physical object that the robot should manipulate next. '
    "Ignore the robot arm, the gripper and the destination container (plate, basket, bowl, drawer) unless one of "
    "them is itself the object to manipulate. If the instruction has several operations in sequence, choose the "
    "object of the earliest unfinished operation that is visible in this image. Answer with JSON only, exactly "
    '{{"x": <int 0-1000>, "y": <int 0-1000>, "confidence": <float 0-1>}}, where x, y are the center of that '
    "object in this image normalised to [0, 1000] (x to the right, y downwards) and confidence is how sure you are.")


# the student's prompts (Method §Stage 1: image + instruction -> one label; App. B's evaluation prompt; the image-only
# ablation's caption task). The wording is ours where the paper gives only the content.
TRAIN_PROMPT = ("Identify the physical object that the instruction asks the robot to manipulate. "
                "Return exactly one coarse position label from the predefined 3x3 spatial vocabulary.")
EVAL_PROMPT = ("Look carefully at this image. The robot needs to {instruction}. Identify the physical object that "
               "the instruction asks the robot to manipulate, not the robot arm, gripper, or destination container. "
               "Return exactly one coarse position label from this list: 'top left', 'top center', 'top right', "
               "'middle left', 'center', 'middle right', 'bottom left', 'bottom center', 'bottom right'. "
               "Return only the label and no other text.")
IMAGE_ONLY_PROMPT, IMAGE_ONLY_TARGET = "What does this image show?", "robot manipulation"


def tokenizer_corpus(instructions) -> list[str]:
    """What a tiny tokenizer learns beside its fixed vocabulary (backbone.tiny_corpus): the student's prompts and
    the dataset's instructions. csd.py and lfm.py --init none both pass it, so every row of the embedded default
    tokenizes with the same tokenizer whatever its initialisation."""
    return [TRAIN_PROMPT, EVAL_PROMPT, IMAGE_ONLY_PROMPT, IMAGE_ONLY_TARGET, *instructions]


# ----------------------------------------------------------------------------- the 3x3 vocabulary
def quantize(x: float, y: float) -> str:
    """Center (x, y) in [0, 1000] -> one of LABELS: r = min(floor(3y/1001), 2), q = min(floor(3x/1001), 2)."""
    r, q = min(math.floor(3 * y / 1001), 2), min(math.floor(3 * x / 1001), 2)
    if r < 0 or q < 0:
        raise ValueError(f"quantize: center ({x}, {y}) is outside [0, 1000]")
    return LABELS[3 * r + q]


def flip_label(label: str) -> str:
    """The label of the horizontally mirrored image: left <-> right, the center column unchanged."""
    if label not in FLIP:
        raise ValueError(f"flip_label: '{label}' is not one of {LABELS}")
    return FLIP[label]

def cell_center(label: str) -> tuple[float, float]:
    """(x, y) in [0, 1000] at the middle of a label's grid cell (quantize(*cell_center(s)) == s)."""
    k = LABELS.index(label)
    return (k % 3 + 0.5) * 1001 / 3, (k // 3 + 0.5) * 1001 / 3


# ----------------------------------------------------------------------------- teacher answers
def _number(v) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    try:
        f = float(v.strip().rstrip("%")) if isinstance(v, str) else float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def parse_teacher_output(text: str, reasons: Counter | None = None) -> dict | None:
    """Teacher text -> {"x", "y", "confidence"} or None (the reason is counted in `reasons`).

    Tolerant of form (code fences, prose around the JSON, numbers as strings, Qwen's "point_2d": [x, y]),
    strict about meaning: x, y finite in [0, 1000], confidence finite in [0, 1]."""
    def reject(why: str):
        if reasons is not None:
            reasons[why] += 1
        return None

    objs = []
    for m in re.finditer(r"\{[^{}]*\}", text or ""):
        try:
            o = json.loads(m.group(0), parse_constant=lambda c: None)  # NaN / Infinity -> None -> rejected
        except json.JSONDecodeError:
            continue
        if isinstance(o, dict):
            objs.append(o)
    if not objs:
        return reject("no_json")
    o = next((d for d in objs if ("x" in d and "y" in d) or "point_2d" in d), objs[0])
    if "point_2d" in o and "x" not in o and isinstance(o["point_2d"], (list, tuple)) and len(o["point_2d"]) == 2:
        o = {**o, "x": o["point_2d"][0], "y": o["point_2d"][1]}
    if not all(k in o for k in ("x", "y", "confidence")):
        return reject("missing_key")
    x, y, c = (_number(o[k]) for k in ("x", "y", "confidence"))
    if x is None or y is None or c is None:
        return reject("not_a_number")
    if not (0 <= x <= 1000 and 0 <= y <= 1000):
        return reject("xy_out_of_range")
    if not 0 <= c <= 1:
        return reject("confidence_out_of_range")
    return {"x": x, "y": y, "confidence": c}


# ----------------------------------------------------------------------------- teachers
class OracleTeacher:
    """Ground truth from the simulator: the recorded target center; confidence 1 if visible, else 0.

    noise p: a fraction p of the frames (seeded) get a uniformly drawn wrong label, centered in its cell."""

    def __init__(self, noise: float = 0.0, seed: int = 0):
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"--teacher_noise must be in [0, 1], got {noise}")
        self.noise, self.seed = noise, seed
        self.name = "oracle" if noise == 0 else f"oracle-noise{noise:g}-seed{seed}"

    def annotate(self, ds: lerobot.LeRobotDataset, indices: np.ndarray, image_key: str = "") -> list[dict]:
        for k in (lerobot.TARGET_CENTER_KEY, lerobot.TARGET_VISIBLE_KEY):
            if k not in ds.features:
                raise SystemExit(f"--teacher oracle: dataset {ds.root} has no '{k}' (recorded tabletop datasets "
                                 f"have it); use a VLM teacher, e.g. --teacher Qwen/Qwen3-VL-4B-Instruct")
        xy = ds.column(lerobot.TARGET_CENTER_KEY).reshape(len(ds), 2)[indices].astype(np.float64)
        vis = ds.column(lerobot.TARGET_VISIBLE_KEY).reshape(len(ds))[indices].astype(bool)
        xy = np.clip(xy, 0, 1000)
        rng = np.random.default_rng(self.seed)
        corrupt = rng.random(len(indices)) < self.noise
        shift = rng.integers(1, 9, len(indices))  # a different label, uniformly
        rows = []
        for j in range(len(indices)):
            x, y = xy[j]
            if corrupt[j]:
                x, y = cell_center(LABELS[(LABELS.index(quantize(x, y)) + shift[j]) % 9])
            rows.append({"x": float(x), "y": float(y), "confidence": 1.0 if vis[j] else 0.0})
        return rows


class QwenTeacher:
    """Qwen3-VL on the unmodified frame + instruction: greedy, fixed seed, JSON answer (Method §Stage 1)."""

    def __init__(self, model, processor, name: str, batch_size: int = 8, max_new_tokens: int = 48, seed: int = 0):
        self.model, self.processor, self.name = model.eval(), processor, name
        self.batch_size, self.max_new_tokens, self.seed = batch_size, max_new_tokens, seed
        self.reasons: Counter = Counter()

    def prompt(self, instruction: str) -> str:
        msg = [{"role": "user", "content": [{"type": "image"},
                                            {"type": "text", "text": TEACHER_PROMPT.format(instruction=instruction)}]}]
        return self.processor.apply_chat_template(msg, add_generation_prompt=True, tokenize=False)

    @torch.no_grad()
    def generate(self, images: list[np.ndarray], instructions: list[str]) -> list[str]:
        torch.manual_seed(self.seed)
        self.processor.tokenizer.padding_side = "left"
        dev = next(self.model.parameters()).device
        inputs = self.processor(text=[self.prompt(t) for t in instructions], images=list(images),
                                return_tensors="pt", padding=True).to(dev)
        out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        return self.processor.batch_decode(out[:, inputs["input_ids"].shape[1]:], skip_special_tokens=True)

    def annotate(self, ds: lerobot.LeRobotDataset, indices: np.ndarray, image_key: str) -> list[dict]:
        tasks, rows = ds.column("task_index"), []
        for s in tqdm(range(0, len(indices), self.batch_size), desc=f"teacher {self.name}", unit="batch"):
            idx = indices[s:s + self.batch_size]
            texts = self.generate([ds.image(image_key, int(i)) for i in idx], [ds.tasks[int(tasks[i])] for i in idx])
            for t in texts:
                p = parse_teacher_output(t, self.reasons)
                rows.append(p or {"x": float("nan"), "y": float("nan"), "confidence": float("nan")})
        return rows


def _qwen_processor(path: str, processor_cls):
    """AutoProcessor; without torchvision (transformers 5.27 needs it for Qwen's video processor), the same
    processor built from the checkpoint's tokenizer + image processor, with no video processor."""
    from transformers import AutoImageProcessor, AutoProcessor, AutoTokenizer
    try:
        return AutoProcessor.from_pretrained(path)
    except (AttributeError, TypeError, ValueError, ImportError) as e:
        print(f"teacher processor: AutoProcessor failed ({type(e).__name__}); building it from the tokenizer and "
              f"image processor with no video processor (install torchvision for the stock path)")
        tok = AutoTokenizer.from_pretrained(path)
        ip = AutoImageProcessor.from_pretrained(path)
        tpl = Path(path, "chat_template.jinja")
        return processor_cls(image_processor=ip, tokenizer=tok, video_processor=None,
                             chat_template=tpl.read_text() if tpl.exists() else tok.chat_template)


def image_only_qwen_processor_cls():
    """Qwen3VLProcessor that accepts video_processor=None (images only; its type check needs torchvision)."""
    from transformers import Qwen3VLProcessor

    class ImageOnlyQwen3VLProcessor(Qwen3VLProcessor):
        def check_argument_for_proper_class(self, argument_name, argument):
            if argument_name == "video_processor" and argument is None:
                return None
            return super().check_argument_for_proper_class(argument_name, argument)
    return ImageOnlyQwen3VLProcessor


def make_teacher(name: str, noise: float, device: torch.device, batch_size: int = 8, seed: int = 0):
    """"oracle" (with its label noise) or a Qwen3-VL hub id / folder; noise is the oracle's alone."""
    if name == "oracle":
        return OracleTeacher(noise, seed)
    if noise:
        raise SystemExit("--teacher_noise corrupts the oracle only (a VLM teacher errs on its own)")
    return load_qwen_teacher(name, device, batch_size, seed)


def load_qwen_teacher(name_or_path: str, device: torch.device, batch_size: int = 8, seed: int = 0) -> QwenTeacher:
    from transformers import Qwen3VLForConditionalGeneration
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    try:
        model = Qwen3VLForConditionalGeneration.from_pretrained(name_or_path, dtype=dtype).to(device)
    except OSError as e:
        raise SystemExit(f"--teacher {name_or_path}: not a Qwen3-VL checkpoint folder or reachable hub id "
                         f"({str(e).splitlines()[0][:200]})") from None
    proc = _qwen_processor(name_or_path, image_only_qwen_processor_cls())
    return QwenTeacher(model, proc, Path(name_or_path).name, batch_size=batch_size, seed=seed)


# ----------------------------------------------------------------------------- the label store
LABEL_SCHEMA = pa.schema([("episode_index", pa.int64()), ("frame_index", pa.int64()), ("x", pa.float32()),
                          ("y", pa.float32()), ("confidence", pa.float32()), ("label", pa.string()),
                          ("teacher", pa.string())])


class LabelStore:
    """Teacher annotations keyed by (episode_index, frame_index): x, y, confidence, label, teacher.

    A parquet file, by default <dataset>/annotations/<teacher>.parquet; images stay in the
    dataset. label is None for a rejected annotation (so a re-run reuses rejections too)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.rows: dict[tuple[int, int], dict] = {}

    @staticmethod
    def default_path(dataset_root: str | Path, teacher: str) -> Path:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in teacher)
        return Path(dataset_root) / "annotations" / f"{safe}.parquet"

    def load(self) -> "LabelStore":
        if self.path.exists():
            for r in lerobot.read_parquet(self.path).to_pylist():
                self.rows[(int(r["episode_index"]), int(r["frame_index"]))] = r
        return self

    def save(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rows = [self.rows[k] for k in sorted(self.rows)]
        tmp = self.path.with_suffix(".tmp")
        pq.write_table(pa.Table.from_pylist(rows, schema=LABEL_SCHEMA), tmp)
        tmp.replace(self.path)
        return self.path

    def put(self, episode_index: int, frame_index: int, x: float, y: float, confidence: float,
            label: str | None, teacher: str):
        self.rows[(int(episode_index), int(frame_index))] = {
            "episode_index": int(episode_index), "frame_index": int(frame_index), "x": float(x), "y": float(y),
            "confidence": float(confidence), "label": label, "teacher": teacher}

    def get(self, episode_index: int, frame_index: int) -> dict | None:
        return self.rows.get((int(episode_index), int(frame_index)))

    def accepted(self, ds, indices: np.ndarray) -> list[tuple[int, str]]:
        """(dataset index, label) for the frames among indices whose annotation was accepted."""
        ep, fr = ds.column("episode_index"), ds.column("frame_index")
        rows = ((int(i), self.get(ep[i], fr[i])) for i in indices)
        return [(i, r["label"]) for i, r in rows if r is not None and r["label"] is not None]

    def __contains__(self, key) -> bool:
        return (int(key[0]), int(key[1])) in self.rows

    def __len__(self) -> int:
        return len(self.rows)


def label_frames(ds, teacher, indices: np.ndarray, store: LabelStore, image_key: str,
                 min_confidence: float = 0.5, flush_every: int = 2000) -> LabelStore:
    """Annotate the frames not yet in the store (a re-run with the same teacher reuses it); accept c >= 0.5."""
    ep, fr = ds.column("episode_index"), ds.column("frame_index")
    todo = np.array([i for i in indices if (ep[i], fr[i]) not in store], dtype=np.int64)
    if len(todo) == 0:
        print(f"labels: reusing {store.path} ({len(store)} frames, teacher {teacher.name})")
        return store
    reasons: Counter = Counter()
    for s in range(0, len(todo), flush_every):
        chunk = todo[s:s + flush_every]
        rows = teacher.annotate(ds, chunk, image_key)
        for i, r in zip(chunk, rows):
            ok = math.isfinite(r["confidence"]) and r["confidence"] >= min_confidence
            if math.isfinite(r["confidence"]) and not ok:
                reasons["low_confidence"] += 1
            store.put(ep[i], fr[i], r["x"], r["y"], r["confidence"], quantize(r["x"], r["y"]) if ok else None,
                      teacher.name)
        store.save()
    reasons.update(getattr(teacher, "reasons", {}))
    n_acc = sum(1 for i in todo if store.get(ep[i], fr[i])["label"] is not None)
    print(f"labels: {teacher.name} annotated {len(todo)} frames, accepted {n_acc}, rejected "
          f"{len(todo) - n_acc} {dict(reasons)} -> {store.path}")
    return store
