"""A LeRobot peer (ACT, Diffusion Policy, ... trained by `lerobot-train` on demos/tabletop) scored by sim_eval.py's
protocol: the same 400 init states, noise seeds, step limits, workers and results JSON as an XS-VLA checkpoint.

LeRobot cannot share this project's environment (it pins its own torch), so each worker starts
analysis/peer_server.py in the peer environment (requirements-peers.txt, `.venv-peers/` by default) and drives it
over a pipe: per episode a reset (the instruction, and the episode seed for torch's RNG there), per step the
state and both camera frames (the recording's keys: observation.images.image the agentview, image2 the wrist),
per step one action back. The server runs the checkpoint as LeRobot's own evaluation does (its saved pre- and
post-processors, `select_action` with the policy's own action queue); this side clips the action to [-1, 1], as
sim_eval.py's ModelPolicy does. The results JSON's checkpoint records the LeRobot version, the policy type and
config, its train_config.json (rerun with `lerobot-train --config_path=<that file>`) and the command to do so.
The timing's cpu_s counts this side's processes only; the policy's own CPU time is spent in the servers.

    python -m analysis.peer_eval --ckpt outputs/act/checkpoints/last/pretrained_model --workers 2 \\
        --json results/sim/act_lerobot.json
    python -m analysis.peer_eval --ckpt ... --peer_python /path/to/venv/bin/python --n_action_steps 10
"""
import json
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import data
import sim_eval
from analysis.peer_server import read_message, write_message
from xsvla.lerobot import LIBERO_IMAGE_KEYS, STATE_KEY

SERVER = Path(__file__).with_name("peer_server.py")
CAMERAS = dict(zip(LIBERO_IMAGE_KEYS, ("agentview_image", "wrist_image")))  # dataset key -> observation key


@dataclass
class PeerEvalConfig(sim_eval.EvalConfig):
    ckpt: str = "outputs/train/checkpoints/last/pretrained_model"  # LeRobot checkpoint folder (lerobot-train's)
    peer_python: str = ".venv-peers/bin/python"  # the peer environment's interpreter (requirements-peers.txt)
    prog = "-m analysis.peer_eval"

    def __post_init__(self):
        super().__post_init__()
        if self.policy != "model":
            raise SystemExit(f"--policy {self.policy}: peer_eval scores a LeRobot checkpoint (--policy model)")
        if self.num_steps:
            raise SystemExit("--num_steps: a LeRobot policy keeps its own sampler settings")
        if not Path(self.peer_python).is_file():
            raise SystemExit(f"--peer_python {self.peer_python}: no interpreter there; install the peer environment "
                             f"(python -m venv .venv-peers && .venv-peers/bin/pip install -r requirements-peers.txt)")

    def load_policy(self, device: str):
        if device != "cpu":
            raise SystemExit(f"--device {device}: peer_eval runs the LeRobot policy on the CPU")
        return PeerPolicy(self.ckpt, self.peer_python, self.threads or 1, self.n_action_steps, self.binary_gripper)

    def checkpoint_record(self) -> dict:
        path = Path(self.ckpt)
        if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
            raise SystemExit(f"--ckpt {path}: no LeRobot checkpoint there (expected config.json and "
                             f"model.safetensors, as in lerobot-train's checkpoints/<step>/pretrained_model)")
        config = json.loads((path / "config.json").read_text())
        train = path / "train_config.json"
        train_config = json.loads(train.read_text()) if train.is_file() else None
        versions = subprocess.run([self.peer_python, "-c", "import importlib.metadata as m; "
                                   "print(m.version('lerobot'), m.version('torch'))"],
                                  capture_output=True, text=True)
        if versions.returncode:
            raise SystemExit(f"--peer_python {self.peer_python}: no LeRobot there ({versions.stderr.strip()[-200:]})")
        lerobot_version, torch_version = versions.stdout.split()
        return {"path": str(path.resolve()), "model_config": None, "train_config": None,
                "n_action_steps": self.n_action_steps or config.get("n_action_steps"),
                "lerobot": {"version": lerobot_version, "torch": torch_version, "policy": config.get("type"),
                            "config": config, "train_config": train_config,
                            "train_command": f"lerobot-train --config_path={train.resolve()}" if train_config else None}}


class PeerPolicy:
    """sim_eval's closed-loop policy interface around analysis/peer_server.py running in the peer environment."""

    def __init__(self, ckpt: str, python: str, threads: int = 1, n_action_steps: int = 0,
                 binary_gripper: bool = False):
        self.binary_gripper = binary_gripper
        self.log = tempfile.TemporaryFile()  # the server's stderr (LeRobot's warnings), quoted when it fails
        self.proc = subprocess.Popen([python, str(SERVER), ckpt, "--threads", str(threads),
                                      "--n_action_steps", str(n_action_steps)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log)
        self.info = self._receive()
        features = self.info["input_features"]
        missing = [k for k in features if k not in CAMERAS and k != STATE_KEY]
        if missing:
            raise SystemExit(f"--ckpt {ckpt}: the policy wants {', '.join(missing)}, which the tabletop suite has not "
                             f"(it gives {STATE_KEY} and {', '.join(CAMERAS)})")
        self.cameras = {k: tuple(v["shape"]) for k, v in features.items() if k in CAMERAS}  # key -> (3, H, W)

    def _receive(self) -> dict:
        msg = read_message(self.proc.stdout)
        head = msg[0] if msg else {"error": f"the server exited with code {self.proc.wait()}"}
        if "error" in head:
            self.log.seek(0)
            tail = self.log.read().decode(errors="replace").strip().splitlines()[-3:]
            raise RuntimeError(f"peer policy server: {head['error']}" + ("\n" + "\n".join(tail) if tail else ""))
        return head

    def _call(self, head: dict, body: bytes = b"") -> dict:
        write_message(self.proc.stdin, head, body)
        return self._receive()

    def wants_images(self) -> bool:
        return True  # the server's policy reads every step's frames (Diffusion Policy keeps an observation history)

    def reset(self, env, seed: int):
        self._call({"op": "reset", "seed": seed, "task": env.instruction})

    def act(self, obs: dict, env) -> np.ndarray:
        frames = {k: np.ascontiguousarray(data.resize_image(obs[CAMERAS[k]], shape[1]))  # (H, W, 3) uint8
                  for k, shape in self.cameras.items()}
        head = {"op": "act", "state": np.asarray(obs["state"], np.float64).tolist(),
                "images": {k: list(f.shape) for k, f in frames.items()}}
        action = np.clip(np.asarray(self._call(head, b"".join(f.tobytes() for f in frames.values()))["action"],
                                    np.float32), -1.0, 1.0)  # (7,)
        if self.binary_gripper:
            action[-1] = 1.0 if action[-1] > 0 else -1.0
        return action

    def __del__(self):
        proc = getattr(self, "proc", None)
        if proc is not None and proc.poll() is None:
            proc.stdin.close()  # end of input: the server exits 0
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def main(argv: list[str] | None = None) -> dict | None:
    argv = sys.argv[1:] if argv is None else argv
    return sim_eval.run_eval(PeerEvalConfig.from_args(argv), argv)


if __name__ == "__main__":
    main()
