"""Process setup for the training scripts (csd.py, lfm.py): the device, the torchrun process group, CPU threads,
SIGTERM handled like Ctrl-C so that an interrupted run keeps its finished steps, and (lfm.py) a data order that is
a pure function of (seed, step, rank), so that a resumed run repeats an uninterrupted one.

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


# ----------------------------------------------------------------------------- the data order across processes
def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """Seed of the model's random draws (tau, eps, z noise, dropout) at one step on one rank."""
    return (seed * 1_000_003 + step) * 1024 + rank


class StepBatchSampler(torch.utils.data.Sampler):
    """Batches of dataset indices for steps [start, stop) on one rank: a pure function of (seed, step, rank)."""

    def __init__(self, n: int, batch_size: int, seed: int, start: int, stop: int, rank: int = 0, world: int = 1):
        self.n, self.batch_size, self.seed, self.start, self.stop = n, batch_size, seed, start, stop
        self.rank, self.world, self._order = rank, world, (-1, None)
        self.per_epoch = n // (batch_size * world)
        if self.per_epoch < 1:
            raise SystemExit(f"{n} training frames cannot fill one batch of {batch_size} x {world} processes")

    def epoch_order(self, epoch: int) -> torch.Tensor:
        if self._order[0] != epoch:  # one permutation per epoch, seeded by (seed, epoch)
            self._order = (epoch, torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 7919 + epoch)))
        return self._order[1]

    def batch(self, step: int) -> list[int]:
        epoch, k = divmod(step, self.per_epoch)
        g0 = (k * self.world + self.rank) * self.batch_size
        return self.epoch_order(epoch)[g0:g0 + self.batch_size].tolist()

    def __iter__(self):
        for step in range(self.start, self.stop):
            yield self.batch(step)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)


def _worker_init(_):
    torch.set_num_threads(1)
    # Ctrl-C and SIGTERM are the main process's to handle (it saves, then shuts the workers down): a signal sent to
    # the whole group (Ctrl-C, `pkill -f lfm.py`, a scheduler) must not kill a worker first and crash the step.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def make_loader(ds, sampler, workers: int, device) -> torch.utils.data.DataLoader:
    """ds in the sampler's batches; worker processes (0: none) decode with one thread each and leave signals to the
    main process."""
    kw = dict(num_workers=workers, pin_memory=device.type == "cuda", worker_init_fn=_worker_init)
    if workers > 0:
        kw.update(prefetch_factor=4, persistent_workers=False)
    return torch.utils.data.DataLoader(ds, batch_sampler=sampler, **kw)
