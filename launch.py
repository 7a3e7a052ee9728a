"""Process setup shared by the training scripts (csd.py, lfm.py): the device, the torchrun process group, CPU
threads, and SIGTERM handled like Ctrl-C so that an interrupted run keeps its finished steps.

torchrun sets WORLD_SIZE, RANK, LOCAL_RANK and LOCAL_WORLD_SIZE; a plain run is rank 0 of 1. On CPU each process
gets cores / local processes - its loader workers threads (at least 1): oversubscribed cores stall every parallel
op (lfm.py measured a tiny training step 17x slower with two threads per core).
"""
import contextlib
import os
import signal

import torch
import torch.distributed as dist


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """auto | cpu | cuda -> this process's device (cuda:LOCAL_RANK); a one-line error where CUDA is asked and absent."""
    if name not in ("auto", "cpu", "cuda"):
        raise SystemExit(f"--device {name!r}: expected auto, cpu or cuda")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device is available")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def init_distributed(device_name: str, threads: int = 0, loader_workers: int = 0) -> tuple[int, int, torch.device]:
    """(rank, world size, device); under torchrun one process group, nccl on GPU and gloo on CPU.

    threads: torch threads per process on CPU, 0 = the rule in the module docstring."""
    world, rank, local = (int(os.environ.get(k, d)) for k, d in (("WORLD_SIZE", 1), ("RANK", 0), ("LOCAL_RANK", 0)))
    device = resolve_device(device_name, local)
    if world > 1:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if device.type == "cpu":
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
        torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // local_world - loader_workers))
    return rank, world, device


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Inside, SIGTERM (torchrun passing on Ctrl-C, a scheduler's preemption) raises KeyboardInterrupt like Ctrl-C,
    so the training loop's `except KeyboardInterrupt` saves; the previous handler is restored on leaving."""
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
