"""A LeRobot policy served over a pipe: runs in the peer environment (.venv-peers, requirements-peers.txt), where
LeRobot and its own torch live, and answers analysis/peer_eval.py, which runs sim_eval.py's protocol in the project's.

It imports nothing from this project (the two environments share no packages), only numpy, torch and LeRobot, and
runs a checkpoint the way LeRobot's own evaluation does (lerobot/scripts/lerobot_eval.py): the policy and its saved
pre- and post-processors from the checkpoint folder, `policy.reset()` at an episode's start, then per step
`postprocessor(policy.select_action(preprocessor(observation)))`, the observation in LeRobot's format (each camera
(1, 3, H, W) float in [0, 1], the state (1, 8), the task as a one-item list). The policy keeps its own action queue
(ACT: n_action_steps of a chunk; Diffusion Policy: its n_obs_steps history), so every step sends the cameras.

The protocol, one message each way per call: a JSON header line, then the raw bytes its "nbytes" announces.
    server -> {"lerobot": version, "torch": version, "type": "act", "input_features": {...}, "n_action_steps": int}
    {"op": "reset", "seed": int, "task": str}                    -> {"ok": true}  (torch's RNG seeded per episode)
    {"op": "act", "state": [8 floats], "images": {key: [H, W, 3]}, "nbytes": n} + n uint8 bytes (HWC, in key
        order)                                                   -> {"action": [7 floats]}
    end of input                                                 -> exit 0
Any error answers {"error": "Type: message"} and exits 1. Protocol bytes go to the original stdout only; whatever
LeRobot prints goes to stderr.

    .venv-peers/bin/python analysis/peer_server.py CHECKPOINT [--threads 1] [--n_action_steps N]
"""
import argparse
import json
import os
import sys

import numpy as np
import torch


def read_message(stream) -> tuple[dict, bytes] | None:
    """One header and its payload from a binary stream; None at end of input."""
    line = stream.readline()
    if not line:
        return None
    head = json.loads(line)
    n = int(head.get("nbytes", 0))
    body = stream.read(n) if n else b""
    if len(body) != n:
        raise EOFError(f"expected {n} payload bytes, got {len(body)}")
    return head, body


def write_message(stream, head: dict, body: bytes = b"") -> None:
    stream.write((json.dumps({**head, "nbytes": len(body)} if body else head) + "\n").encode() + body)
    stream.flush()


def load(path: str, n_action_steps: int = 0):
    """policy, preprocessor, postprocessor, config of a LeRobot checkpoint folder (pretrained_model/), on the CPU."""
    from lerobot.configs.policies import PreTrainedConfig  # the peer environment's; absent from the project's
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path, cfg.device = path, "cpu"
    if n_action_steps:
        cfg.n_action_steps = n_action_steps
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=path,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post, cfg


def observation(head: dict, body: bytes, task: str) -> dict:
    """The message's state and camera frames as LeRobot's eval hands them to the preprocessor."""
    obs = {"observation.state": torch.tensor(head["state"], dtype=torch.float32)[None], "task": [task]}  # (1, 8)
    offset = 0
    for key, shape in head["images"].items():
        n = int(np.prod(shape))
        img = np.frombuffer(body, np.uint8, n, offset).reshape(shape)  # (H, W, 3)
        obs[key] = torch.from_numpy(img.copy()).permute(2, 0, 1).float().div(255.0)[None]  # (1, 3, H, W)
        offset += n
    return obs


def serve(path: str, threads: int, n_action_steps: int, inp, out) -> int:
    torch.set_num_threads(threads)
    import lerobot
    policy, pre, post, cfg = load(path, n_action_steps)
    features = {k: {"type": str(getattr(v.type, "value", v.type)), "shape": list(v.shape)}
                for k, v in cfg.input_features.items()}
    write_message(out, {"lerobot": lerobot.__version__, "torch": torch.__version__, "type": cfg.type,
                        "input_features": features, "n_action_steps": int(getattr(cfg, "n_action_steps", 1))})
    task = ""
    while (msg := read_message(inp)) is not None:
        head, body = msg
        if head["op"] == "reset":
            torch.manual_seed(int(head["seed"]))
            policy.reset()
            task = head["task"]
            write_message(out, {"ok": True})
        elif head["op"] == "act":
            with torch.inference_mode():
                action = post(policy.select_action(pre(observation(head, body, task))))  # (1, action_dim)
            write_message(out, {"action": action[0].float().cpu().tolist()})
        else:
            raise ValueError(f"unknown op {head['op']!r}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="LeRobot checkpoint folder (.../checkpoints/<step>/pretrained_model)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--n_action_steps", type=int, default=0, help="actions executed per chunk (0: the checkpoint's)")
    a = p.parse_args(argv)
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")  # the protocol's channel
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # anything else printed lands on stderr
    try:
        return serve(a.checkpoint, a.threads, a.n_action_steps, sys.stdin.buffer, out)
    except Exception as ex:
        write_message(out, {"error": f"{type(ex).__name__}: {ex}"[:500]})
        return 1


if __name__ == "__main__":
    sys.exit(main())
