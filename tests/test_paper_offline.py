"""The paper geometry offline: the stand-in tokenizer (its shapes, never used where a real processor is there), the
dataset in the LeRobot LIBERO schema, its one-line errors, bench.py's memory helpers; `-m slow`: the chain
csd.py -> lfm.py -> sim_eval.py at the paper preset with random weights, as the README runs it."""
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import csd
import data
import lfm
import model
from analysis import bench
from xsvla import backbone, lerobot

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def libero_ds(tmp_path_factory) -> str:
    return str(lerobot.write_libero_standin(tmp_path_factory.mktemp("libero") / "ds", episodes=3, frames=8))


def test_stand_in_tokenizer_has_smolvlm2s_ids_and_turns_a_libero_frame_into_64_tokens_at_512px():
    tok = backbone.build_standin_tokenizer([csd.EVAL_PROMPT])
    assert len(tok) == 49280 == backbone.SMOLVLM2_256M["text_config"]["vocab_size"]
    for token, i in (("<|endoftext|>", 0), ("<|im_start|>", 1), ("<|im_end|>", 2), ("<global-img>", 49152),
                     ("<row_1_col_1>", 49153), ("<row_6_col_6>", 49188), ("<fake_token_around_image>", 49189),
                     ("<image>", 49190), ("<end_of_utterance>", 49279)):
        assert tok.convert_tokens_to_ids(token) == i, token
    assert (tok.pad_token_id, tok.bos_token_id, tok.eos_token_id) == (2, 1, 49279)  # config pad_token_id 2
    assert tok.backend_tokenizer.to_str() == backbone.build_standin_tokenizer([csd.EVAL_PROMPT]).backend_tokenizer.to_str()
    prompt = csd.student_prompt(lerobot.LIBERO_STANDIN_TASKS[0], "paper")
    assert len(tok(prompt)["input_ids"]) < 1.5 * len(prompt.split())  # about a token a word, as SmolLM2's BPE
    proc = backbone.build_processor(tok, 512, 64)
    proc.image_processor.do_image_splitting = False  # as csd.load_student sets it
    assert backbone.is_standin(proc) and not backbone.is_standin(backbone.build_tiny_tokenizer())
    enc = csd.encode(proc, [np.zeros((256, 256, 3), np.uint8)], [prompt])  # a 256 px LIBERO frame
    assert tuple(enc["pixel_values"].shape) == (1, 1, 3, 512, 512) and int((enc["input_ids"] == 49190).sum()) == 64


def test_a_real_processor_is_used_before_the_stand_in(tmp_path, monkeypatch, capsys):
    """A folder's saved processor and the hub's (here a stub for snapshot_download) are loaded, never replaced by the
    stand-in; the stand-in comes only when neither can be had, and says so in one line."""
    folder = tmp_path / "saved"
    vlm, proc = backbone.load_vlm("tiny", 64)
    vlm.config.save_pretrained(folder)
    proc.save_pretrained(folder)
    capsys.readouterr()
    got_vlm, got = backbone.load_vlm(str(folder), pretrained=False)  # random weights, the folder's own processor
    assert not backbone.is_standin(got) and len(got.tokenizer) == backbone.TINY_VOCAB
    assert got_vlm.config.vision_config.image_size == 64 and "stand-in" not in capsys.readouterr().out
    paper = backbone.SmolVLMConfig(**backbone.SMOLVLM2_256M)
    import huggingface_hub
    monkeypatch.setattr(huggingface_hub, "snapshot_download", lambda repo, **kw: str(folder))
    hub = backbone.random_vlm_processor(backbone.PAPER_VLM, paper)
    assert not backbone.is_standin(hub) and len(hub.tokenizer) == backbone.TINY_VOCAB
    assert "stand-in" not in capsys.readouterr().out
    with pytest.raises(ValueError, match="does not fit the model"):  # the paper preset takes it (and refuses it)
        model.XSVLA(model.XSVLAConfig.preset("paper", pretrained=False))
    with pytest.raises(SystemExit, match="does not fit the model"):  # and so does csd.py's paper student
        csd.load_student(backbone.PAPER_VLM, 0, 0, pretrained=False)

    def offline(repo, **kw):
        raise OSError("no network")
    monkeypatch.setattr(huggingface_hub, "snapshot_download", offline)
    standin = backbone.random_vlm_processor(backbone.PAPER_VLM, paper)
    lines = [l for l in capsys.readouterr().out.splitlines() if "stand-in" in l]
    assert backbone.is_standin(standin) and len(lines) == 1 and "not reachable: OSError" in lines[0]
    standin.save_pretrained(tmp_path / "standin")
    assert backbone.is_standin(backbone.load_processor(tmp_path / "standin"))  # loading one says so again
    assert "stand-in tokenizer (loaded from" in capsys.readouterr().out
    backbone.load_processor(tmp_path / "standin")  # the same folder again (lfm.py --init csd.ckpt does): no second line
    assert "stand-in" not in capsys.readouterr().out


def test_libero_schema_dataset_reads_back_and_reaches_the_tower_at_512px(libero_ds):
    ds = lerobot.LeRobotDataset(libero_ds)
    assert {k: (f["dtype"], f["shape"]) for k, f in ds.features.items() if k in lerobot.libero_features()} == \
        {k: (f["dtype"], f["shape"]) for k, f in lerobot.libero_features().items()}
    assert ds.fps == 10 and ds.image(lerobot.LIBERO_IMAGE_KEYS[1], 0).shape == (256, 256, 3)
    assert ds.column(lerobot.STATE_KEY).shape == (24, 8) and ds.column(lerobot.ACTION_KEY).dtype == np.float32
    chunks = data.ChunkDataset(ds, 50, image_size=512)  # the paper preset's chunk and image size
    item = chunks[0]
    assert tuple(item["images"].shape) == (2, 3, 512, 512) and item["action_is_pad"].sum() == 50 - 8


def test_missing_keys_stop_each_stage_with_one_line(libero_ds, tmp_path):
    with pytest.raises(SystemExit) as e:
        lfm.main(["--smoke", "--dataset", libero_ds, "--out", str(tmp_path / "x.ckpt"),
                  "--image_keys", "observation.images.image,observation.images.wrist_image"])
    assert "'observation.images.wrist_image'" in str(e.value) and "--image_keys" in str(e.value)
    assert "\n" not in str(e.value)
    with pytest.raises(SystemExit) as e:
        csd.main(["--smoke", "--dataset", libero_ds, "--out", str(tmp_path / "c.ckpt"), "--image_key", "image"])
    assert "no feature 'image'" in str(e.value) and "\n" not in str(e.value)
    real = lerobot.DatasetWriter(tmp_path / "real", lerobot.libero_features(16))  # the real schema: no annotations
    real.add_episode({lerobot.LIBERO_IMAGE_KEYS[0]: np.zeros((3, 16, 16, 3), np.uint8),
                      lerobot.LIBERO_IMAGE_KEYS[1]: np.zeros((3, 16, 16, 3), np.uint8),
                      lerobot.STATE_KEY: np.zeros((3, 8)), lerobot.ACTION_KEY: np.zeros((3, 7))}, "a task")
    with pytest.raises(SystemExit, match=r"no 'annotation.target_center'.*--teacher Qwen/Qwen3-VL-4B-Instruct"):
        csd.main(["--smoke", "--dataset", str(real.close()), "--out", str(tmp_path / "r.ckpt")])


def test_bench_largest_batch_search_and_cpu_peak():
    assert bench.largest_batch(lambda b: b <= 37, 1024) == (37, False)
    assert bench.largest_batch(lambda b: b <= 5000, 1024) == (1024, True)
    assert bench.largest_batch(lambda b: b <= 1, 64) == (1, False)
    cpu = torch.device("cpu")
    bench.reset_peak(cpu)
    base = bench.peak_mb(cpu)
    block = torch.ones(256 * 2 ** 20, dtype=torch.uint8)  # 256 MiB, touched
    assert bench.peak_mb(cpu) > base + 200
    del block
    bench.reset_peak(cpu)
    assert bench.peak_mb(cpu) < base + 100  # the reset forgets the freed block


def readme_offline_chain() -> list[list[str]]:
    """The command lines of the README's offline block ("Before renting a GPU"), comments cut, bench.py's left out."""
    text = (ROOT / "README.md").read_text().split("**Before renting a GPU**")[1]
    block = text.split("```bash\n")[1].split("```")[0]
    lines = [shlex.split(line.split("#")[0]) for line in block.splitlines() if line.startswith("python ")]
    return [argv[1:] for argv in lines if "analysis.bench" not in argv]


@pytest.mark.slow
def test_paper_chain_offline(tmp_path):
    """The README's offline chain, command for command, at the paper preset with random weights and the stand-in
    tokenizer: stage 1 (4 steps), stage 2 from it (4 steps), one closed-loop episode on LIBERO and on the tabletop."""
    steps = readme_offline_chain()
    assert [a[0] for a in steps] == ["-m", "csd.py", "lfm.py", "sim_eval.py"] and "--pretrained" in steps[1]
    steps.append([*steps[-1][:4], "tabletop_spatial", *steps[-1][5:]])  # "and tabletop_spatial"
    try:
        import libero  # noqa: F401 (requirements-libero.txt)
    except ImportError:
        steps.pop(-2)
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}
    out = {}
    for argv in steps:
        script = argv if argv[0] == "-m" else [str(ROOT / argv[0]), *argv[1:]]
        t0, log = time.time(), tmp_path / "step.log"
        with open(log, "w") as fh:  # wait4: the step's own peak resident set (its waited-for workers included)
            proc = subprocess.Popen([sys.executable, *script], cwd=tmp_path, env=env, stdout=fh, stderr=subprocess.STDOUT)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
        text = log.read_text()
        assert proc.returncode == 0, f"{argv}: {text[-4000:]}"
        out[argv[0]] = out.get(argv[0], "") + text
        print(f"{' '.join(argv)}: {time.time() - t0:.0f} s, peak RSS {usage.ru_maxrss / 1024:.0f} MiB")
    assert "stand-in tokenizer (built" in out["csd.py"] and "stand-in tokenizer (loaded" in out["lfm.py"]
    assert "stand-in tokenizer (loaded" in out["sim_eval.py"]
    meta = json.loads((tmp_path / "lfm.ckpt/config.json").read_text())
    assert (meta["xsvla"]["image_size"], meta["xsvla"]["num_vlm_layers"], meta["xsvla"]["chunk_size"]) == (512, 16, 50)
    assert meta["vlm_config"]["text_config"]["vocab_size"] == 49280
    stats = json.loads((tmp_path / "lfm.ckpt/stats.json").read_text())
    assert len(stats["observation.state"]["mean"]) == 8 and len(stats["action"]["std"]) == 7
    results = sorted((tmp_path / "runs/sim_eval").glob("*_model.json"))
    assert len(results) == len(steps) - 3
    for path in results:
        assert sum(s["episodes"] for s in json.loads(path.read_text())["suites"].values()) == 1
