"""analysis/peer_eval.py and analysis/peer_server.py: a LeRobot checkpoint driven over a pipe by sim_eval.py's
protocol. CI has no LeRobot, so the server runs here against a stand-in `lerobot` package with LeRobot's loading
API (PreTrainedConfig.from_pretrained, get_policy_class, make_pre_post_processors) whose policy answers with what
it was sent: the frames, the state, the instruction and the episode's seeded random draw travel intact."""
import json
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from analysis import peer_eval, results
from sim import results_format, tabletop

STAND_IN = {
    "lerobot/__init__.py": '__version__ = "0.0.1"\n',
    "lerobot/configs/__init__.py": "",
    "lerobot/configs/policies.py": '''
        import json, types
        from pathlib import Path

        class PreTrainedConfig:
            @classmethod
            def from_pretrained(cls, path):
                raw, cfg = json.loads((Path(path) / "config.json").read_text()), cls()
                cfg.type, cfg.n_action_steps = raw["type"], raw["n_action_steps"]
                cfg.input_features = {k: types.SimpleNamespace(type=types.SimpleNamespace(value=v["type"]),
                                                               shape=v["shape"]) for k, v in raw["input_features"].items()}
                return cfg
        ''',
    "lerobot/policies/__init__.py": "",
    "lerobot/policies/factory.py": '''
        import torch

        class EchoPolicy:
            """action = [mean agentview, mean wrist, state[0], state[1], len(task) / 100, a seeded draw, 3]."""
            @classmethod
            def from_pretrained(cls, path, config):
                return cls()
            def eval(self):
                return self
            def reset(self):
                pass
            def select_action(self, obs):
                img, wrist = obs["observation.images.image"], obs["observation.images.image2"]
                assert img.shape == (1, 3, 16, 16) and img.dtype == torch.float32 and img.max() <= 1.0
                s = obs["observation.state"][0]
                return torch.tensor([[img.mean(), wrist.mean(), s[0], s[1], len(obs["task"][0]) / 100,
                                      torch.rand(1).item(), 3.0]])

        def get_policy_class(name):
            assert name == "echo"
            return EchoPolicy

        def make_pre_post_processors(cfg, pretrained_path=None, preprocessor_overrides=None):
            assert preprocessor_overrides["device_processor"]["device"] == "cpu"
            return (lambda obs: obs), (lambda action: action)
        ''',
    "lerobot-0.0.1.dist-info/METADATA": "Metadata-Version: 2.1\nName: lerobot\nVersion: 0.0.1\n",
}


def stand_in_checkpoint(root: Path, features: dict | None = None) -> Path:
    for name, text in STAND_IN.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(textwrap.dedent(text))
    ckpt = root / "checkpoints" / "000010" / "pretrained_model"
    ckpt.mkdir(parents=True)
    features = features or {"observation.images.image": {"type": "VISUAL", "shape": [3, 16, 16]},
                            "observation.images.image2": {"type": "VISUAL", "shape": [3, 16, 16]},
                            "observation.state": {"type": "STATE", "shape": [8]}}
    (ckpt / "config.json").write_text(json.dumps({"type": "echo", "n_action_steps": 4, "input_features": features}))
    (ckpt / "train_config.json").write_text(json.dumps({"steps": 10, "batch_size": 8}))
    (ckpt / "model.safetensors").write_bytes(b"")
    return ckpt


@pytest.fixture
def peer(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # the server (this interpreter) finds the stand-in LeRobot
    return stand_in_checkpoint(tmp_path)


def test_frames_state_task_and_seed_reach_the_served_policy_and_its_action_comes_back_clipped(peer):
    policy = peer_eval.PeerPolicy(str(peer), sys.executable)
    assert policy.info["lerobot"] == "0.0.1" and policy.info["type"] == "echo"
    env = tabletop.make_env("tabletop_spatial", 1)
    obs, _ = env.reset(options={"init_state": 0})
    rng = np.random.default_rng(0)
    obs = {**obs, "agentview_image": rng.integers(0, 256, (16, 16, 3), np.uint8),
           "wrist_image": np.full((16, 16, 3), 51, np.uint8)}
    draws = []
    for _ in range(2):  # the same episode seed draws the same number there
        policy.reset(env, seed=7)
        a = policy.act(obs, env)
        draws.append(a[5])
    torch.manual_seed(7)
    expected = [obs["agentview_image"].mean() / 255, 0.2, obs["state"][0], obs["state"][1],
                len(env.instruction) / 100, torch.rand(1).item(), 1.0]  # 3.0 clipped to the action space
    assert a.shape == (7,) and a.dtype == np.float32
    np.testing.assert_allclose(a, expected, rtol=1e-5, atol=1e-6)
    assert draws[0] == draws[1]
    env.close()


def test_results_record_the_lerobot_checkpoint_and_every_episode(peer, tmp_path):
    out = tmp_path / "peer.json"
    d = peer_eval.main(["--ckpt", str(peer), "--peer_python", sys.executable, "--suite", "tabletop_spatial",
                        "--tasks", "0", "--episodes_per_task", "2", "--max_steps", "3", "--workers", "1",
                        "--render_size", "16", "--quiet", "--json", str(out)])
    saved = json.loads(out.read_text())
    results_format.validate_results(saved)
    ck = saved["config"]["checkpoint"]["lerobot"]
    assert ck["version"] == "0.0.1" and ck["policy"] == "echo" and ck["train_config"] == {"steps": 10, "batch_size": 8}
    assert ck["train_command"].startswith("lerobot-train --config_path=") and ck["torch"] == torch.__version__
    assert saved["config"]["checkpoint"]["n_action_steps"] == 4 and d["suites"]["tabletop_spatial"]["episodes"] == 2
    assert saved["config"]["command"].startswith("python -m analysis.peer_eval --ckpt")
    assert [r["steps"] for t in saved["suites"]["tabletop_spatial"]["tasks"] for r in t["results"]] == [3, 3]
    assert results.training(saved) == "lerobot-train 0.0.1, echo, 10 steps, batch 8, seed None"


def test_bad_peer_inputs_stop_with_one_line(peer, tmp_path):
    with pytest.raises(SystemExit, match="no interpreter there"):
        peer_eval.PeerEvalConfig(ckpt=str(peer), peer_python=str(tmp_path / "nope"))
    with pytest.raises(SystemExit, match="no LeRobot checkpoint there"):
        peer_eval.PeerEvalConfig(ckpt=str(tmp_path), peer_python=sys.executable).checkpoint_record()
    odd = stand_in_checkpoint(tmp_path / "odd", {"observation.images.top": {"type": "VISUAL", "shape": [3, 16, 16]}})
    with pytest.raises(SystemExit, match="wants observation.images.top"):
        peer_eval.PeerPolicy(str(odd), sys.executable)
    (peer / "config.json").write_text(json.dumps({"type": "nothing", "n_action_steps": 1, "input_features": {}}))
    with pytest.raises(RuntimeError, match="peer policy server: AssertionError"):
        peer_eval.PeerPolicy(str(peer), sys.executable)
