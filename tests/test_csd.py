"""csd.py and teacher.py: quantisation, flip table, sampling weights, label-token loss, parsers, the Qwen3-VL teacher path on a
tiny random model, a 2-step run that resumes, two processes under torchrun, the learning curve (eval does not disturb training); csd_eval.py: `python -m analysis.csd_eval` on a tiny dataset."""
import contextlib
import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

import csd
from analysis import csd_eval
from sim import record
from xsvla import backbone, lerobot, runtime, teacher

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- fixtures
TWO_STEP = "pick up the red cube and then push the red cube"  # the last (held-out) episode's: csd_eval's steps


def _write_dataset(root, episodes=5, frames=12, size=64, seed=0):
    """A LeRobot dataset of coloured squares whose centers are the oracle targets (a few not visible)."""
    rng = np.random.default_rng(seed)
    w = lerobot.DatasetWriter(root, record.tabletop_features(size))
    for e in range(episodes):
        imgs, xy = np.full((frames, size, size, 3), 128, np.uint8), np.zeros((frames, 2), np.float32)
        for t in range(frames):
            cx, cy = rng.integers(6, size - 6, 2)
            imgs[t, cy - 5:cy + 5, cx - 5:cx + 5] = (230, 20, 20)
            xy[t] = (cx * 1000 / size, cy * 1000 / size)
        vis = np.ones(frames, bool)
        vis[-1] = False
        w.add_episode({lerobot.LIBERO_IMAGE_KEYS[0]: imgs, lerobot.LIBERO_IMAGE_KEYS[1]: imgs,
                       lerobot.STATE_KEY: np.zeros((frames, 8)), lerobot.ACTION_KEY: np.zeros((frames, 7)),
                       lerobot.TARGET_CENTER_KEY: xy, lerobot.TARGET_VISIBLE_KEY: vis},
                      task=TWO_STEP if e == episodes - 1 else ["pick up the red cube", "push the red cube"][e % 2])
    return w.close()


@pytest.fixture(scope="module")
def tiny_ds(tmp_path_factory):
    return _write_dataset(tmp_path_factory.mktemp("csd") / "ds")


@pytest.fixture(scope="module")
def student():
    return backbone.load_vlm("tiny", extra_corpus=[csd.TRAIN_PROMPT])


# ----------------------------------------------------------------------------- labels
def test_quantize_grid_boundaries():
    col = {0: 0, 333: 0, 334: 1, 667: 1, 668: 2, 1000: 2}
    for v, q in col.items():
        assert teacher.quantize(v, 500) == teacher.LABELS[3 + q]  # middle row, column q
        assert teacher.quantize(500, v) == teacher.LABELS[3 * q + 1]  # center column, row q
    assert teacher.quantize(0, 0) == "top left" and teacher.quantize(1000, 1000) == "bottom right"
    assert teacher.quantize(500, 500) == "center" and teacher.LABELS[4] == "center"
    assert teacher.LABELS == ("top left", "top center", "top right", "middle left", "center", "middle right",
                          "bottom left", "bottom center", "bottom right")
    for lab in teacher.LABELS:
        assert teacher.quantize(*teacher.cell_center(lab)) == lab
    with pytest.raises(ValueError):
        teacher.quantize(-1, 500)


def test_flip_table():
    expect = {"top left": "top right", "middle left": "middle right", "bottom left": "bottom right",
              "top center": "top center", "center": "center", "bottom center": "bottom center"}
    for a, b in expect.items():
        assert teacher.flip_label(a) == b and teacher.flip_label(b) == a
    with pytest.raises(ValueError):
        teacher.flip_label("left")
    img = np.zeros((4, 6, 3), np.uint8)
    img[:, 0] = 255  # a bright left column
    instr = "pick up the cube left of the plate and place it on the right plate"
    out, lab, text = csd.augment_frame(img, "middle left", instr, np.random.default_rng(0), flip_prob=1.0, jitter=False)
    assert lab == "middle right" and out[:, -1].min() == 255 and out[:, 0].max() == 0
    assert text == "pick up the cube right of the plate and place it on the left plate"
    out, lab, text = csd.augment_frame(img, "middle left", instr, np.random.default_rng(0), flip_prob=0.0, jitter=True)
    assert lab == "middle left" and text == instr and out.shape == img.shape


def test_sampling_weights_sqrt_inverse_frequency_capped_at_10():
    labels = ["center"] * 400 + ["top left"] * 100 + ["bottom right"] * 1
    w = csd.sampling_weights(labels)
    assert w.shape == (501,)
    np.testing.assert_allclose(w[:400], 1.0)
    np.testing.assert_allclose(w[400:500], 2.0)  # sqrt(400 / 100)
    np.testing.assert_allclose(w[500], 10.0)  # sqrt(400) = 20, capped


# ----------------------------------------------------------------------------- parsers
def test_parse_teacher_output_tolerant_of_form_strict_about_meaning():
    ok = teacher.parse_teacher_output('```json\n{"x": 512, "y": "250", "confidence": 0.9}\n```')
    assert ok == {"x": 512.0, "y": 250.0, "confidence": 0.9}
    assert teacher.parse_teacher_output('The object is here: {"x": 1000, "y": 0, "confidence": 1} done.')["x"] == 1000
    assert teacher.parse_teacher_output('{"point_2d": [10, 20], "confidence": 0.7}')["y"] == 20
    reasons = Counter()
    bad = ["", "top left", '{"x": 10, "y": 20}', '{"x": 1001, "y": 5, "confidence": 0.9}',
           '{"x": -1, "y": 5, "confidence": 0.9}', '{"x": 5, "y": 5, "confidence": 1.5}',
           '{"x": NaN, "y": 5, "confidence": 0.9}', '{"x": "abc", "y": 5, "confidence": 0.9}',
           '{"x": true, "y": 5, "confidence": 0.9}', '{"x": 5, "y": 5, "confidence": Infinity}', "{x: 5, y: 5}"]
    for text in bad:
        assert teacher.parse_teacher_output(text, reasons) is None, text
    assert sum(reasons.values()) == len(bad)
    assert reasons["no_json"] == 3 and reasons["xy_out_of_range"] == 2 and reasons["not_a_number"] == 4


def test_parse_label_leading_label():
    assert csd.parse_label("middle right\", 'bottom center', 'bottom right'. Return only") == "middle right"
    assert csd.parse_label("  'Bottom  Center'") == "bottom center"
    assert csd.parse_label("center") == "center"
    assert csd.parse_label(" top leftmiddle left") == "top left"  # begins with the label: read (App. B)
    assert csd.parse_label("top top center") is None and csd.parse_label("middle") is None
    assert csd.parse_label("the label is top left") is None and csd.parse_label("") is None


# ----------------------------------------------------------------------------- loss
def test_loss_covers_only_label_tokens(student):
    vlm, proc = student
    imgs = [np.zeros((64, 64, 3), np.uint8)] * 2
    prompts = [csd.student_prompt("pick up the red cube", "train")] * 2
    batch = csd.make_train_batch(proc, imgs, prompts, ["top left", "center"])
    labels = batch["labels"]
    for row, ids, target in zip(labels, batch["input_ids"], ["top left", "center"]):
        pos = (row != -100).nonzero().flatten()
        assert proc.tokenizer.decode(ids[pos]) == " " + target  # exactly the label tokens, no end token
        assert pos.max() == batch["attention_mask"][0].sum() - 1 or row[pos.max() + 1:].eq(-100).all()
    torch.manual_seed(0)
    logits = torch.randn(*labels.shape, 50).requires_grad_()
    labs = labels.clamp(max=49).masked_fill(labels == -100, -100)
    loss = csd.csd_loss(logits, labs, 0.1)
    loss.backward()
    tgt_pos = torch.zeros_like(labs, dtype=torch.bool)
    tgt_pos[:, :-1] = labs[:, 1:] != -100  # logits at t predict token t + 1
    assert logits.grad[~tgt_pos].abs().max() == 0 and logits.grad[tgt_pos].abs().sum() > 0
    manual = []
    for b in range(2):
        t = tgt_pos[b].nonzero().flatten()
        manual.append(torch.nn.functional.cross_entropy(logits[b, t], labs[b, t + 1], label_smoothing=0.1))
    torch.testing.assert_close(loss, torch.stack(manual).mean())


def test_length_groups_trim_padding_and_keep_the_batch_loss_and_gradient(student):
    vlm, proc = student
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(4)]
    prompts = [csd.student_prompt("pick up the red cube", m) for m in ("train", "paper", "paper", "paper")]
    batch = csd.make_train_batch(proc, imgs, prompts, ["top left", "center", "bottom right", "center"])
    groups = csd.length_groups(batch)
    n = batch["attention_mask"].sum(1)
    assert len(groups) == 2 and [len(g["labels"]) for g in groups] == [1, 3]  # unequal: the weighting shows
    assert [g["input_ids"].shape[1] for g in groups] == [int(n[0]), batch["input_ids"].shape[1]]
    pad = lambda b: int((b["attention_mask"] == 0).sum())
    assert sum(map(pad, groups)) <= 8 and pad(batch) > 40  # only the labels' length differences stay padded
    assert len(csd.length_groups(csd.make_train_batch(proc, imgs[:2], prompts[:1] * 2, ["top left"] * 2))) == 1
    vlm.train()
    params = [p for p in vlm.parameters() if p.requires_grad]

    def grads(fn):
        vlm.zero_grad(set_to_none=True)
        loss = fn()
        return loss.detach(), [p.grad.clone() for p in params]
    b = {k: v for k, v in batch.items() if k != "labels"}
    joint = grads(lambda: (lambda l: (l.backward(), l)[1])(csd.csd_loss(vlm(**b).logits, batch["labels"], 0.1)))
    split = grads(lambda: csd.backward_step(vlm, dict(batch), 0.1, contextlib.nullcontext()))
    torch.testing.assert_close(split[0], joint[0], rtol=1e-5, atol=1e-6)  # the full batch's mean, not a group's
    for a, c in zip(split[1], joint[1]):
        torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-6)


def test_image_only_batches_carry_no_instruction_and_no_position(tiny_ds, student):
    _, proc = student
    ds = lerobot.LeRobotDataset(tiny_ds)
    items = [(i, "top left") for i in range(8)]
    weights = torch.ones(8, dtype=torch.float64)
    for image_only, target in ((True, " robot manipulation"), (False, None)):
        cfg = csd.CSDConfig(image_only=image_only, batch_size=3)
        batch = csd.train_batch(ds, items, weights, proc, cfg, step=0, rank=0)
        for ids, labs in zip(batch["input_ids"], batch["labels"]):
            text = proc.tokenizer.decode(ids[labs == -100])
            assert ("red cube" in text) != image_only
            said = proc.tokenizer.decode(labs[labs != -100])
            assert said == target if image_only else said in (" top left", " top right")  # flipped or not


# ----------------------------------------------------------------------------- Qwen3-VL teacher
def _tiny_qwen(folder):
    """A random Qwen3-VL (2 layers, 64 wide) with a locally trained tokenizer, saved like a hub checkpoint."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
    special = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
               "<|image_pad|>", "<|video_pad|>"]
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer, tok.decoder = pre_tokenizers.ByteLevel(add_prefix_space=False), decoders.ByteLevel()
    tok.train_from_iterator(['{"x": 500, "y": 250, "confidence": 0.9}', teacher.TEACHER_PROMPT], trainers.BpeTrainer(
        vocab_size=300, special_tokens=special, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    template = ("{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
                "{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}"
                "{% endif %}{% endfor %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
    hf = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                 chat_template=template)
    ids = {s: hf.convert_tokens_to_ids(s) for s in special}
    cfg = Qwen3VLConfig(
        text_config=dict(vocab_size=len(hf), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, pad_token_id=ids["<|endoftext|>"],
                         rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3],
                                          "mrope_interleaved": True}),
        vision_config=dict(depth=2, hidden_size=64, intermediate_size=128, num_heads=4, patch_size=16,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=64,
                           num_position_embeddings=64, deepstack_visual_indexes=[1]),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(cfg).save_pretrained(folder)
    hf.save_pretrained(folder)
    Qwen2VLImageProcessorPil(patch_size=16, merge_size=2, temporal_patch_size=2, min_pixels=32 * 32,
                             max_pixels=64 * 64).save_pretrained(folder)
    (folder / "chat_template.jinja").write_text(template)
    return folder


def test_qwen_teacher_tiny_end_to_end(tiny_ds, tmp_path):
    qwen = teacher.load_qwen_teacher(str(_tiny_qwen(tmp_path / "qwen")), torch.device("cpu"), batch_size=4)
    ds = lerobot.LeRobotDataset(tiny_ds)
    prompt = qwen.prompt("pick up the red cube")
    assert "<|image_pad|>" in prompt and "pick up the red cube" in prompt and prompt.endswith("assistant\n")
    texts = qwen.generate([ds.image(lerobot.LIBERO_IMAGE_KEYS[0], i) for i in range(3)], [ds.tasks[0]] * 3)
    assert len(texts) == 3 and texts == qwen.generate([ds.image(lerobot.LIBERO_IMAGE_KEYS[0], i) for i in range(3)],
                                                         [ds.tasks[0]] * 3)  # greedy: deterministic
    canned = iter(['{"x": 900, "y": 100, "confidence": 0.8}', '{"x": 10, "y": 10, "confidence": 0.2}', "garbage"] * 10)
    qwen.generate = lambda images, instr: [next(canned) for _ in images]  # what a real teacher might print
    store = teacher.LabelStore(tmp_path / "labels.parquet")
    teacher.label_frames(ds, qwen, np.arange(6), store, lerobot.LIBERO_IMAGE_KEYS[0])
    rows = [store.get(0, f) for f in range(6)]
    assert [r["label"] for r in rows] == ["top right", None, None] * 2  # c >= 0.5 kept, low c and garbage rejected
    assert rows[0]["teacher"] == "qwen" and qwen.reasons["no_json"] == 2
    reloaded = teacher.LabelStore(tmp_path / "labels.parquet").load()
    assert len(reloaded) == 6 and reloaded.get(0, 0)["x"] == 900


# ----------------------------------------------------------------------------- training and eval
def _flags(ds, out, steps, *extra):
    return ["--dataset", str(ds), "--out", str(out), "--steps", str(steps), "--batch_size", "2", "--log_every", "1",
            "--save_every", "2", "--warmup_steps", "2", "--schedule", "constant",
            "--frame_stride", "2", "--eval_every", "0", *extra]  # no learning curve unless a test asks


def _records(out):
    return [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]


def _losses(out):
    return [r["loss"] for r in _records(out) if "loss" in r]  # not the learning-curve records


@pytest.fixture(scope="module")
def trained(tiny_ds, tmp_path_factory):
    """4 straight steps -> a.ckpt (shared by the resume and eval tests)."""
    out = tmp_path_factory.mktemp("run") / "a.ckpt"
    csd.main(_flags(tiny_ds, out, 4))
    return out


def test_ctrl_c_saves_the_finished_steps_and_resume_matches_straight(tiny_ds, trained, tmp_path, monkeypatch):
    calls, real = [], csd.backward_step

    def interrupted_on_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)
    monkeypatch.setattr(csd, "backward_step", interrupted_on_third)
    out = tmp_path / "c.ckpt"
    with pytest.raises(SystemExit, match="interrupted after step 2"):
        csd.main(_flags(tiny_ds, out, 4, "--save_every", "100"))  # no scheduled save before the interrupt
    assert json.loads((out / "csd_config.json").read_text())["step"] == 2
    monkeypatch.setattr(csd, "backward_step", real)
    csd.main(_flags(tiny_ds, out, 4, "--resume", "true"))
    np.testing.assert_allclose(_losses(out), _losses(trained), rtol=1e-4)


def test_torchrun_two_processes_gloo(tiny_ds, tmp_path):
    """Two processes under torchrun (gloo): the length groups' no_sync path trains, saves once, logs once."""
    out = tmp_path / "ddp.ckpt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(csd.__file__)), *_flags(tiny_ds, out, 2)]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "2 process(es)" in r.stdout and json.loads((out / "csd_config.json").read_text())["step"] == 2
    assert [r["step"] for r in _records(out) if "loss" in r] == [1, 2]  # only rank 0 wrote


def test_two_steps_then_resume_matches_four_straight(tiny_ds, trained, tmp_path):
    csd.main(_flags(tiny_ds, tmp_path / "b.ckpt", 4, "--stop_after", "1"))  # stops after 1 step
    assert len(_losses(tmp_path / "b.ckpt")) == 1
    csd.main(_flags(tiny_ds, tmp_path / "b.ckpt", 2, "--resume", "true"))  # to step 2
    csd.main(_flags(tiny_ds, tmp_path / "b.ckpt", 4, "--resume", "true"))  # to step 4
    a, b = _losses(trained), _losses(tmp_path / "b.ckpt")
    assert len(a) == len(b) == 4
    np.testing.assert_allclose(a, b, rtol=1e-4)
    ckpt = trained
    assert (ckpt / "config.json").exists() and (ckpt / "model.safetensors").exists()
    saved = json.loads((ckpt / "csd_config.json").read_text())
    assert saved["step"] == 4 and saved["command"].startswith("python csd.py ")  # lfm.py copies it into its own
    vlm, proc = backbone.load_vlm(str(ckpt))  # Hugging Face layout: loads back with from_pretrained
    assert proc.tokenizer("center")["input_ids"]
    with pytest.raises(SystemExit):
        csd.main(_flags(tiny_ds, tmp_path / "none.ckpt", 2, "--resume", "true"))


def test_dtype_picks_the_autocast_and_bf16_trains_on_cpu(tiny_ds, tmp_path, capsys, monkeypatch):
    cpu = torch.device("cpu")
    assert runtime.use_bf16("auto", cpu) == runtime.cpu_bf16_matmul()  # AMX / AVX-512 BF16 only
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert runtime.cpu_bf16_matmul() and runtime.use_bf16("auto", cpu)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert not runtime.use_bf16("auto", cpu)  # an AVX2-only CPU: bf16 would be converted, fp32
    assert runtime.use_bf16("bf16", cpu) and not runtime.use_bf16("fp32", cpu)
    capsys.readouterr()
    csd.main(_flags(tiny_ds, tmp_path / "bf16.ckpt", 4, "--dtype", "bf16"))
    assert "bf16 autocast" in capsys.readouterr().out
    assert json.loads((tmp_path / "bf16.ckpt" / "csd_config.json").read_text())["precision"] == "bf16"
    csd.main(_flags(tiny_ds, tmp_path / "fp32.ckpt", 4, "--dtype", "fp32"))  # auto may be either on this CPU
    fp32, bf16 = _losses(tmp_path / "fp32.ckpt"), _losses(tmp_path / "bf16.ckpt")
    assert len(bf16) == 4 and all(np.isfinite(bf16))
    assert bf16 != fp32  # the autocast was on: bf16 rounding changes the losses ...
    np.testing.assert_allclose(bf16, fp32, rtol=0.05)  # ... of the same batches, a little
    with pytest.raises(SystemExit, match="--dtype fp16"):
        csd.parse_config(["--dtype", "fp16"])


def test_saved_manifests_follow_a_pointer_to_their_shared_copy(tmp_path):
    for p in sorted((ROOT / "results/csd").glob("*/manifests.json")):  # the committed runs: each resolves
        assert set(csd_eval.read_manifests(p)["manifests"]) == {"natural", "balanced"}, p
    shared = {"dataset": "demos/x", "num_frames": 7, "manifests": {"natural": [{"index": 3}], "balanced": []}}
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared/x.json").write_text(json.dumps(shared))
    run = tmp_path / "run" / "manifests.json"
    run.parent.mkdir()
    run.write_text(json.dumps({"dataset": "demos/x", "num_frames": 7, "same_as": "../shared/x.json"}))

    class Dataset:  # what load_manifests asks of a dataset: its root and length
        root, __len__ = Path("demos/x"), lambda self: 7

    assert csd_eval.load_manifests(Dataset(), [], None, run.parent) == shared["manifests"]
    assert "same_as" in json.loads(run.read_text())  # reused, the pointer left as it was
    run.write_text(json.dumps({"dataset": "demos/x", "num_frames": 8, "same_as": "../shared/x.json"}))
    with pytest.raises(SystemExit, match="8 frames.* holds demos/x \\(7 frames\\)"):
        csd_eval.read_manifests(run)
    run.write_text(json.dumps({"dataset": "demos/x", "num_frames": 7, "same_as": "../shared/gone.json"}))
    with pytest.raises(SystemExit, match="same_as ../shared/gone.json is not a file"):
        csd_eval.read_manifests(run)


def test_eval_writes_manifests_and_metrics(trained, tmp_path):
    out = tmp_path / "eval"
    flags = ["--ckpt", str(trained), "--eval_out", str(out), "--natural_size", "10", "--balanced_per_class", "4",
             "--eval_max_new_tokens", "4"]
    res = csd_eval.main(flags)
    man = json.loads((out / "manifests.json").read_text())["manifests"]
    assert len(man["natural"]) == 10 and len({r["index"] for r in man["natural"]}) == 10
    assert all(r["episode_index"] == 4 for r in man["natural"])  # the held-out episode (last 20 %)
    counts = Counter(r["label"] for r in man["balanced"])
    assert set(counts.values()) <= {4}
    nat = res["manifests"]["natural"]
    refs = [r["label"] for r in man["natural"]]
    assert nat["majority"]["correct"] == Counter(refs).most_common(1)[0][1]
    assert nat["majority"] == csd.score(refs, [nat["majority_label"]] * len(refs))
    assert nat["paired"]["only_A"] + nat["paired"]["only_B"] + nat["paired"]["both"] + nat["paired"]["neither"] == 10
    assert sum(map(sum, nat["model"]["confusion"]["counts"])) == 10
    # the held-out episode 4 is the two-step one; this dataset's episodes name no suite
    assert nat["per_task"]["model"] == [{"suite": None, "task": TWO_STEP, "n": 10, "correct": nat["model"]["correct"]}]
    steps = nat["by_step"]  # its square jumps every frame: step 2 begins at the first jump, frame 1 or soon after
    assert sum(b["n"] for b in steps) == 10 and sum(b["correct"] for b in steps) == nat["model"]["correct"]
    assert "Two-step instructions (\"... and then ...\"), by step" in (out / "results.md").read_text()
    for f in ("results.json", "results.md", "confusion_natural.png", "samples_natural.jsonl"):
        assert (out / f).exists(), f
    assert not (out / "curve.jsonl").exists()  # trained with the curve off: no curve to copy
    lines = nat["by_line_distance"]
    assert sum(b["n"] for b in lines) == 10 and sum(b["correct"] for b in lines) == nat["model"]["correct"]
    samples = [json.loads(l) for l in (out / "samples_natural.jsonl").read_text().splitlines()]
    assert len(samples) == 10 and "raw_model" in samples[0] and "raw_untrained" in samples[0]
    assert res["compare"] is False and "| untrained (tiny) |" in (out / "results.md").read_text()
    res2 = csd_eval.main(flags)  # the saved manifests are reused: identical frames, identical scores
    assert res2["manifests"]["natural"]["model"] == nat["model"]
    # --compare: model B is that checkpoint, named as compared; the checkpoint against itself agrees frame by frame
    res3 = csd_eval.main(flags + ["--compare", str(trained)])
    n3 = res3["manifests"]["natural"]
    assert res3["compare"] is True and n3["untrained"] == n3["model"] == nat["model"]
    assert n3["paired"]["only_A"] == n3["paired"]["only_B"] == 0 and n3["paired"]["both"] == nat["model"]["correct"]
    assert f"| compared ({trained}) |" in (out / "results.md").read_text()


# ----------------------------------------------------------------------------- learning curve
def test_learning_curve_presets():
    for argv, every, frames in (([], 500, 128), (["--budget", "1h"], 500, 128), (["--preset", "paper"], 2000, 200)):
        cfg, _ = csd.parse_config(argv)
        assert (cfg.eval_every, cfg.eval_every_frames) == (every, frames), argv
    assert csd.parse_config(["--budget", "1h"])[0].steps == 12000 and csd.parse_config([])[0].steps == 3000
    assert csd.parse_config(["--budget", "1h", "--steps", "500"])[0].steps == 500  # a flag beats the budget
    with pytest.raises(SystemExit):
        csd.parse_config(["--eval_every", "-1"])
    with pytest.raises(SystemExit, match="--budget '3h': expected one of default, 1h"):
        csd.parse_config(["--budget", "3h"])
    with pytest.raises(SystemExit, match="for the tiny preset"):
        csd.parse_config(["--preset", "paper", "--budget", "1h"])


def test_image_only_has_no_learning_curve(tiny_ds):
    ds = lerobot.LeRobotDataset(tiny_ds)
    cfg = csd.CSDConfig(dataset=str(tiny_ds), eval_every=3, eval_every_frames=4)
    _, items, held = csd.prepare_labels(cfg, ds, torch.device("cpu"))
    assert len(csd.curve_frames(cfg, ds, items, held)["heldout"]) == 4
    cfg.image_only = True  # it never sees a position label: localisation accuracy would be 0 by construction
    assert csd.curve_frames(cfg, ds, items, held) == {}


def test_bool_flags_alone_mean_true_and_reject_nonsense():
    assert csd.parse_config(["--resume"])[0].resume is True  # runtime.flag_bool, as in lfm.py and bench.py
    assert csd.parse_config(["--resume", "false"])[0].resume is False
    assert csd.parse_config(["--jitter", "0"])[0].jitter is False
    with pytest.raises(SystemExit):
        csd.parse_config(["--resume", "maybe"])


def test_learning_curve_records_and_training_undisturbed(tiny_ds, trained, tmp_path):
    on = tmp_path / "on.ckpt"  # `trained` is the same 4 steps with the curve off
    csd.main(_flags(tiny_ds, on, 4, "--eval_every", "3", "--eval_every_frames", "4", "--eval_max_new_tokens", "3"))
    assert not [r for r in _records(trained) if "heldout_micro" in r]
    curve = [r for r in _records(on) if "heldout_micro" in r]
    assert [r["step"] for r in curve] == [3, 4]  # every 3 steps, and the last step
    for r in curve:
        assert set(r) == {"step", "heldout_micro", "train_micro", "eval_frames", "eval_s"} and r["eval_frames"] == 4
        assert 0 <= r["heldout_micro"] <= 1 and 0 <= r["train_micro"] <= 1 and r["eval_s"] >= 0
    assert len(_losses(on)) == 4 and _losses(on) == _losses(trained)  # eval neither reorders data nor touches the RNG
    assert json.loads((on / "csd_config.json").read_text())["eval_every"] == 3
    ev = tmp_path / "eval"  # csd_eval copies the checkpoint's curve beside its scores
    csd_eval.main(["--ckpt", str(on), "--eval_out", str(ev), "--natural_size", "4", "--balanced_per_class", "2",
              "--eval_max_new_tokens", "3"])
    assert [json.loads(l) for l in (ev / "curve.jsonl").read_text().splitlines()] == curve


def test_curve_point_scores_fixed_frames_and_restores_training_state(tiny_ds, trained, tmp_path):
    ds = lerobot.LeRobotDataset(tiny_ds)
    cfg = csd.CSDConfig(dataset=str(tiny_ds), eval_every_frames=4, eval_max_new_tokens=4, freeze_vision=True)
    _, items, held = csd.prepare_labels(cfg, ds, torch.device("cpu"))
    samples = csd.curve_samples(ds, items, held, cfg)
    natural = csd.natural_manifest(ds, held, cfg)
    assert [r["index"] for r in samples["heldout"]] == [natural[j]["index"] for j in (0, 2, 5, 8)]  # spread, 11 frames
    assert len({r["index"] for r in samples["train"]}) == 4 and {r["episode_index"] for r in samples["train"]} <= {0, 1, 2, 3}
    assert all(r["label"] == dict(items)[r["index"]] for r in samples["train"])
    assert samples == csd.curve_samples(ds, items, held, cfg)  # fixed: the same frames at every point
    vlm, proc = csd.load_student(str(trained), 0, 0)
    vlm.train()
    state = torch.get_rng_state()
    log = tmp_path / "m.jsonl"
    rec = csd.curve_point(vlm, proc, ds, samples, cfg, torch.device("cpu"), 7, log)
    assert torch.equal(torch.get_rng_state(), state)
    assert vlm.training and vlm.model.text_model.training and not vlm.model.vision_model.training  # frozen: eval
    assert json.loads(log.read_text()) == rec and rec["step"] == 7 and rec["eval_frames"] == 4
    raw = csd.predict(vlm, proc, ds, samples["heldout"], cfg, torch.device("cpu"), "check")
    refs = [r["label"] for r in samples["heldout"]]
    assert rec["heldout_micro"] == round(csd.score(refs, [csd.parse_label(t) for t in raw])["micro"], 4)


def test_label_store_round_trip(tmp_path):
    path = teacher.LabelStore.default_path(tmp_path / "ds", "Qwen/Qwen3-VL-4B-Instruct")
    assert path == tmp_path / "ds/annotations/Qwen_Qwen3-VL-4B-Instruct.parquet"
    store = teacher.LabelStore(path)
    store.put(3, 10, 100.0, 900.0, 0.9, "bottom left", "oracle")
    store.put(0, 5, 500.0, 500.0, 0.2, None, "oracle")  # rejected: kept so a re-run skips it
    store.save()
    back = teacher.LabelStore(path).load()
    assert len(back) == 2 and (3, 10) in back and (1, 1) not in back
    assert back.get(3, 10) == {"episode_index": 3, "frame_index": 10, "x": 100.0, "y": 900.0,
                               "confidence": pytest.approx(0.9), "label": "bottom left", "teacher": "oracle"}
    assert back.get(0, 5)["label"] is None and back.get(9, 9) is None


def test_line_distance_measures_to_the_quantisation_boundaries():
    assert csd_eval.line_distance(500, 500) == pytest.approx(500 - 1001 / 3)  # the center of the middle cell
    assert csd_eval.line_distance(333, 900) == pytest.approx(1001 / 3 - 333)  # 333 | 334 is where cells change
    assert teacher.quantize(1001 / 3 - 1e-6, 500)[-4:] == "left" and teacher.quantize(1001 / 3, 500) == "center"
    assert csd_eval.line_distance(0, 1000) == pytest.approx(1000 - 2002 / 3)  # the nearest line, either axis
    rows = csd_eval.by_line_distance(["center", "center", "top left"], ["center", None, "top left"], [10, 30, 700])
    assert [(b["from"], b["to"], b["n"], b["correct"]) for b in rows] == [
        (0, 25, 1, 1), (25, 50, 1, 0), (50, 100, 0, 0), (100, 200, 0, 0), (200, 1001, 1, 1)]


def test_two_step_switch_and_the_errors_that_name_the_other_step():
    # the first object carried right (40 units a frame) and placed at x 740; the target then jumps to the second
    track = [(0, 620, 100), (1, 660, 100), (2, 700, 100), (3, 740, 100), (4, 740, 900), (5, 745, 900)]
    assert csd_eval.step_switch(track) == (4, "top right", "bottom right")
    assert csd_eval.step_switch(track[:4]) is None  # carried, never jumped
    assert csd_eval.step_switch([(0, 100, 100), (5, 900, 900)]) is None  # a jump only between consecutive frames
    sw = (4, "top right", "bottom right")
    refs = ["top left", "top left", "top right", "bottom right", "bottom right", "center"]
    preds = ["top left", "bottom right", "center", "top right", "bottom right", "top left"]
    rows = csd_eval.by_step(refs, preds, [0, 1, 2, 4, 5, 3], [sw, sw, sw, sw, sw, None])  # the last: no switch
    assert rows == [{"step": 1, "n": 3, "correct": 1, "other_step": 1},  # frame 1 named the second object
                    {"step": 2, "n": 2, "correct": 1, "other_step": 1}]  # frame 4 still the placed first one
    far = [0, 1, 2, 4, 5 + 80, 3]  # frame 85: 81 frames after the switch, in the last bin
    rows = csd_eval.around_switch(refs, preds, far, [sw, sw, sw, sw, sw, None])
    assert [(b["from"], b["to"]) for b in rows] == [(None, -60), (-60, -20), (-20, 0), (0, 20), (20, 60), (60, None)]
    assert [(b["n"], b["correct"], b["other_step"]) for b in rows] == [
        (0, 0, 0), (0, 0, 0), (3, 1, 1), (1, 0, 1), (0, 0, 0), (1, 1, 0)]  # -4..-2; frame 4 is offset 0
