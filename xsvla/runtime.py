"""What every script shares: the one dataclass-to-flags parser, the device and precision rule, the torchrun
process group and CPU threads, SIGTERM handled like Ctrl-C (an interrupted run keeps its finished steps), the one
learning-rate schedule, the one atomic checkpoint writer, and a data order that is a pure function of (seed, step,
rank), so that a resumed run repeats an uninterrupted one.

Flags: `--name value` per field of a config dataclass, flat (no dotted namespaces); a bool flag alone means true and
`--name false` / `--name 0` turns it off; the help is the field's trailing comment. A preset fills the fields the
command line did not give and prints what it changed, so a run says where it departs from the paper's defaults.

torchrun sets WORLD_SIZE, RANK, LOCAL_RANK and LOCAL_WORLD_SIZE; a plain run is rank 0 of 1. On CPU each process
gets cores / local processes - its loader workers threads (at least 1): oversubscribed cores stall every parallel
op (a tiny training step runs many times slower with two threads per core; docs/MEASUREMENTS.md).
"""
import argparse
import contextlib
import dataclasses
import inspect
import math
import os
import re
import shlex
import shutil
import signal
import sys
import typing
from pathlib import Path

import torch
import torch.distributed as dist


# ----------------------------------------------------------------------------- flags
def flag_bool(s: str) -> bool:
    """The true/false parser of every bool flag (with nargs="?", const=True a bare flag is true)."""
    if s.lower() in ("1", "true", "yes", "y"):
        return True
    if s.lower() in ("0", "false", "no", "n"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def flag_type(hint):
    """A field's type hint -> argparse type: int | None -> int; bool -> flag_bool; tuples and the like -> None."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    base = args[0] if len(args) == 1 else hint
    if base is bool:
        return flag_bool
    return base if base in (int, float, str) else None


def field_help(cls) -> dict[str, str]:
    """{field: its trailing comment} for a dataclass and its bases (the comments are the flags' help)."""
    out = {}
    for c in reversed(cls.__mro__[:-1]):
        if dataclasses.is_dataclass(c):  # a field's comment and its continuation lines ("#" then an indent)
            src = inspect.getsource(c)
            for name, first, more in re.findall(r"^    (\w+): [^#\n]*#\s*(.*)\n((?: +#  +.*\n)*)", src, re.M):
                out[name] = " ".join([first] + [l.strip().lstrip("#").strip() for l in more.splitlines()])
    return out


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The docstring as written; a bool flag shown as `--name` (it also takes true / false)."""

    def _format_action_invocation(self, action):
        return ", ".join(action.option_strings) if action.type is flag_bool else super()._format_action_invocation(action)

    def _format_args(self, action, default_metavar):
        return "[true|false]" if action.type is flag_bool else super()._format_args(action, default_metavar)


def add_flags(p: argparse.ArgumentParser, cls, skip=(), default=argparse.SUPPRESS, note: str = "") -> list[str]:
    """--name per field of cls that argparse can type (not in skip); -> the names added."""
    hints, helps, names = typing.get_type_hints(cls), field_help(cls), []
    for f in dataclasses.fields(cls):
        typ = flag_type(hints[f.name])
        if f.name in skip or typ is None:
            continue
        kw = dict(nargs="?", const=True) if typ is flag_bool else {}
        text = helps.get(f.name, "") + (f" ({note})" if note else f" (default {f.default!r})")
        p.add_argument(f"--{f.name}", type=typ, default=default, help=text.replace("%", "%%"), **kw)
        names.append(f.name)
    return names


def parse(cls, argv=None, presets: dict | None = None, doc: str = "", preset_of=None, also=None, also_skip=()):
    """Flags from the dataclass cls -> (cls instance, {flag: value} as given on the command line).

    presets: {name: {field: value}}, each listing only what it changes from the fields' defaults (the paper's);
    the preset (field `preset`, or preset_of(given) for an "auto" choice) fills the fields the command line did
    not give, and says so. also: a second dataclass whose given flags come back in `given` only (lfm.py's model
    flags, which default to the model preset's values)."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0], epilog="\n".join(doc.split("\n")[1:]),
                                formatter_class=HelpFormatter)
    names = add_flags(p, cls)
    if also is not None:
        add_flags(p, also, skip={*names, *also_skip}, note="model; default: the preset's value")
    given = vars(p.parse_args(argv))
    name = None
    if presets:
        name = preset_of(given) if preset_of else given.get("preset", getattr(cls, "preset"))
        if name not in presets:
            raise SystemExit(f"--preset {name}: expected one of {', '.join(presets)}")
    try:
        cfg = cls(**{k: v for k, v in given.items() if k in names})
        if name is not None:
            say = print if os.environ.get("RANK", "0") == "0" else None
            cfg = dataclasses.replace(fill_layers(cfg, {f"preset {name}": presets[name]}, given, say), preset=name)
        return cfg, given
    except ValueError as e:
        prog = Path(sys.argv[0]).name if cls.__module__ == "__main__" else cls.__module__.split(".")[-1] + ".py"
        raise SystemExit(f"{prog}: {e}") from None


def fill_layers(cfg, layers: dict, given=(), say=None):
    """cfg with the fields not in `given` (the flags the command line gave) filled from each layer in turn, later
    layers winning: {layer name: {field: value}}, e.g. a preset, a named budget, --smoke. A value that is a function
    is a rule computed from the final values, after every layer (lfm.py's KL warmup, a fraction of the steps).
    say(line) reports each layer's changes: "preset tiny: steps 160000 -> 3000, lr 0.0001 -> 0.001"."""
    rules = []
    for layer, values in layers.items():
        cfg = _fill(layer, cfg, {k: v for k, v in values.items() if k not in given and not callable(v)}, say)
        rules += [(layer, k, v) for k, v in values.items() if k not in given and callable(v)]
    for layer, k, rule in rules:
        cfg = _fill(layer, cfg, {k: rule(cfg)}, say)
    return cfg


def _fill(layer: str, cfg, values: dict, say=None):
    changed = {k: v for k, v in values.items() if v != getattr(cfg, k)}
    if changed and say:
        say(f"{layer}: " + ", ".join(f"{k} {getattr(cfg, k)} -> {v}" for k, v in changed.items()))
    return dataclasses.replace(cfg, **values)


# ----------------------------------------------------------------------------- device and precision
def cpu_bf16_matmul() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX tiles or AVX-512 BF16); without either, oneDNN converts."""
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # torch.cpu's own checks (private, hence getattr)
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


def use_bf16(dtype: str, device: torch.device) -> bool:
    """--dtype auto | fp32 | bf16 (autocast) for lfm.py and csd.py. auto: bf16 on CUDA where supported, and on a
    CPU with bf16 matmuls (cpu_bf16_matmul), at either scale: the paper geometry's step about 3.5x fp32 with AMX, the
    tiny policy's lfm.py loop 1.2x and the tiny CSD step 1.3-1.6x with AVX-512 BF16, at the same held-out loss
    (docs/MEASUREMENTS.md). fp32 elsewhere: on an AVX2-only CPU bf16 is converted, 2-16x slower (the tiny train step
    6.6 s against 0.40 s in fp32 on one such EPYC)."""
    if dtype != "auto":
        return dtype == "bf16"
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return cpu_bf16_matmul()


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


def init_distributed(device_name: str | None, threads: int = 0,
                     loader_workers: int = 0) -> tuple[int, int, torch.device | None]:
    """(rank, world size, device); under torchrun one process group, joined once (a later call finds it), nccl on
    GPU and gloo on CPU.

    threads: torch threads per process on CPU, 0 = the rule in the module docstring. device_name None: rank and
    world only, on gloo, with no device bound and the threads left alone (sim_eval.py, whose episode workers pick
    both); the device is then None."""
    world, rank, local = (int(os.environ.get(k, d)) for k, d in (("WORLD_SIZE", 1), ("RANK", 0), ("LOCAL_RANK", 0)))
    device = None if device_name is None else resolve_device(device_name, local)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device is not None and device.type == "cuda" else "gloo")
    if device is not None and device.type == "cpu":
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
        torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // local_world - loader_workers))
    return rank, world, device


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def command_line(script: str, argv: list[str] | None) -> str:
    """The command that started this run, as a user would type it (saved in checkpoints and results)."""
    return " ".join(["python", script, *map(shlex.quote, sys.argv[1:] if argv is None else argv)])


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


# ----------------------------------------------------------------------------- schedule and checkpoints
def lr_at(step: int, lr: float, min_lr: float, warmup_steps: int, total_steps: int, schedule: str = "cosine") -> float:
    """Learning rate for the update with 0-based index `step`: linear warmup to lr, then constant, or cosine to
    min_lr at the last step (total_steps - 1)."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    if schedule == "constant":
        return lr
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - 1 - warmup_steps))
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * progress))


@contextlib.contextmanager
def atomic_dir(out: str | Path):
    """with atomic_dir(out) as tmp: write a complete checkpoint into tmp; on success it replaces out in one rename
    (the old copy is kept as .<name>.old until then), so a reader never sees half a checkpoint."""
    out = Path(out)
    tmp, old = out.with_name(f".{out.name}.tmp-{os.getpid()}"), out.with_name(f".{out.name}.old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        out.rename(old)
    tmp.rename(out)
    shutil.rmtree(old, ignore_errors=True)
