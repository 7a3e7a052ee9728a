"""Speed and memory of the XS-VLA policy: parameters, one action chunk, one train step, the largest batch that fits.

chunk_latency_s: one chunk at batch 1 -- prefix encoded once plus all `num_steps` Euler steps of the expert -- in
fp32, under bf16 autocast, and with the weights cast to bf16 once ("bf16_weights", the deployment form; the
action head stays fp32 in both bf16 modes); inference_peak_mb the peak memory of each (the paper: about 1,600 MB
of GPU memory at inference; on a CPU the bf16_weights figure, measured after the train steps, keeps the memory they
left resident). train_step_s: forward + backward + AdamW step at `--batch 8`, both precisions, and in
fp32 with `--flow_samples` (tau, eps) draws per encoded prefix; train_throughput turns each into frames (prefixes)
and flow-matching draws per second. train_memory (`--memory`): the train step in the training scripts' precision
(runtime.use_bf16) at batch 1 and at the largest batch that fits, each with its peak memory. On CUDA the largest
batch is searched (doubling until out of memory, then bisection) and timed; on a CPU, where running out of memory
kills the process, it is estimated from batches 1 and 2 (peak linear in the batch) against MemAvailable and not
run. Peak memory: CUDA torch.cuda.max_memory_allocated (tensors; "reserved" adds the caching allocator's slack,
neither counts the CUDA context); CPU the process's peak resident set (VmHWM, reset through /proc/self/clear_refs
after glibc's malloc_trim before each measurement: weights, optimiser state, activations and the Python process).
`--csd tiny64w` adds csd_train_step_s: stage 1's student step (csd.py's batch of 16 images, its two prompts and a
label), both precisions. matmul_tflops and load_avg_1min say how busy the machine was while timing.
Random weights (`pretrained=False`), so `--preset paper` needs no download (the paper geometry tokenises with the
hub's processor where it is cached, else with the announced stand-in: backbone.build_standin_tokenizer). The last
line printed is one JSON object.

Run: python -m analysis.bench --preset tiny      python -m analysis.bench --preset paper --repeats 3
     python -m analysis.bench --preset tiny --csd tiny64w
"""
import ctypes
import gc
import json
import os
import platform
import re
import resource
import statistics
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import csd
import model as M
from analysis import train_studies
from xsvla import backbone, runtime


@dataclass
class BenchConfig:
    preset: str = "tiny"      # XSVLAConfig preset: tiny | paper
    device: str = "auto"      # auto -> cuda if available, else cpu
    threads: int = 0          # torch CPU threads (0: torch's default)
    batch: int = 8            # train-step batch size
    repeats: int = 5          # timed repeats after one warm-up; the median is reported
    train: bool = True        # also time the train step
    flow_samples: int = 4     # and the fp32 train step with this many (tau, eps) draws per prefix (analysis/train_studies.py)
    csd: str = ""             # also time a CSD student step for this tiny geometry (csd.py's batch; e.g. tiny64w)
    csd_batch: int = 16       # that step's batch (the tiny CSD presets' 16)
    memory: bool = True       # also the train step at batch 1 and the largest batch that fits, with peak memory
    max_batch: int = 1024     # CUDA: stop the largest-batch search here
    seed: int = 0             # weights, inputs


def parse_args(argv=None) -> BenchConfig:
    return runtime.parse(BenchConfig, argv, doc=__doc__)[0]


def make_batch(policy, B: int, device):
    cfg = policy.cfg
    tokens, mask = policy.tokenize(["pick up the black bowl between the plate and the ramekin and place it on the plate"] * B)
    batch = dict(images=torch.rand(B, cfg.num_cameras, 3, cfg.image_size, cfg.image_size), lang_tokens=tokens,
                 lang_mask=mask, state=torch.randn(B, cfg.state_dim),
                 actions=torch.randn(B, cfg.chunk_size, cfg.action_dim),
                 action_is_pad=torch.zeros(B, cfg.chunk_size, dtype=torch.bool))
    return {k: v.to(device) for k, v in batch.items()}


def timed(fn, repeats: int, device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def cpu_name() -> str:
    """e.g. "cpu (AMD EPYC; AVX2; bf16 matmul no)": figures from two CPUs of this project differ by the last part."""
    cpuinfo = Path("/proc/cpuinfo")
    models = re.findall(r"^model name\s*:\s*(.+)$", cpuinfo.read_text(), re.M) if cpuinfo.is_file() else []
    model = models[0].strip() if models else platform.processor() or "unknown"
    bf16 = "yes" if runtime.cpu_bf16_matmul() else "no"
    return f"cpu ({model}; {torch.backends.cpu.get_cpu_capability()}; bf16 matmul {bf16})"


def chunk_bf16(policy, batch: dict, noise, device):
    with torch.autocast(device.type, dtype=torch.bfloat16):  # casts inputs to match the bf16 weights
        return policy.sample_actions(batch, eps=noise)


def matmul_tflops(device) -> dict:
    """Calibration measured in the same process: a 2048x2048 matmul's TFLOP/s per precision (a shared or
    throttled machine shows here first; this CPU's quiet figures are about 0.23 fp32 and 1.7 bf16)."""
    out = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = (torch.randn(2048, 2048, device=device, dtype=dtype) for _ in range(2))
        out[name] = round(2 * 2048 ** 3 / timed(lambda: a @ b, 5, device) / 1e12, 3)
    return out


def csd_step_s(name: str, batch: int, repeats: int, device) -> tuple[dict, int]:
    """Stage 1's train step, as csd.py runs it, per precision: a student of the named tiny geometry (its tokenizer
    taught the prompts, as csd.py's is), a batch of random camera images, half with the training prompt and half
    with App. B's (the tiny presets' eval_prompt_frac 0.5), and a label; L_CSD, backward, AdamW. -> ({prec: s}, T)."""
    if name not in backbone.TINY_GEOMETRIES:
        raise SystemExit(f"--csd {name!r}: expected one of {', '.join(backbone.TINY_GEOMETRIES)} (a paper-size student "
                         "needs its hub processor)")
    instruction = "put the red cube left of the plate in the basket"
    vlm, proc = csd.load_student(name, 0, 0, [csd.TRAIN_PROMPT, csd.EVAL_PROMPT, instruction])
    vlm.to(device).train()
    size = vlm.config.vision_config.image_size
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(batch)]
    prompts = [csd.student_prompt(instruction, ("train", "paper")[i % 2]) for i in range(batch)]  # half and half
    b = {k: v.to(device) for k, v in csd.make_train_batch(proc, images, prompts, ["bottom left"] * batch).items()}
    opt = torch.optim.AdamW([p for p in vlm.parameters() if p.requires_grad], lr=1e-5)
    out = {}
    for precision in ("fp32", "bf16"):
        def step():
            csd.backward_step(vlm, dict(b), 0.1, autocast(precision, device))
            opt.step()
            opt.zero_grad(set_to_none=True)
        out[precision] = round(timed(step, repeats, device), 4)
        print(f"csd step {name} {precision} (batch {batch}, {b['labels'].shape[1]} tokens): {out[precision]:.4f} s")
    return out, b["labels"].shape[1]


def reset_peak(device):
    """Start a peak-memory measurement (see peak_mb)."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    elif CLEAR_REFS.is_file():
        if LIBC is not None:
            LIBC.malloc_trim(0)  # hand freed heap back first, so the resident set is what is live
        CLEAR_REFS.write_text("5")  # resets VmHWM to the current resident set (Linux >= 4.0)


CLEAR_REFS = Path("/proc/self/clear_refs")
try:
    LIBC = ctypes.CDLL("libc.so.6")  # glibc's malloc_trim
except OSError:
    LIBC = None


def peak_mb(device) -> float:
    """Peak since reset_peak, MiB: CUDA max_memory_allocated; CPU VmHWM (ru_maxrss, the lifetime peak, without /proc)."""
    if device.type == "cuda":
        return round(torch.cuda.max_memory_allocated(device) / 2 ** 20, 1)
    status = Path("/proc/self/status")
    found = re.search(r"^VmHWM:\s+(\d+) kB", status.read_text(), re.M) if status.is_file() else None
    kb = int(found.group(1)) if found else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kb / 1024, 1)


def memory_note(device) -> str:
    if device.type == "cuda":
        return "torch.cuda.max_memory_allocated (tensors; not the CUDA context)"
    return "peak resident set of the process (VmHWM, reset via /proc/self/clear_refs)" if CLEAR_REFS.is_file() \
        else "ru_maxrss (lifetime peak of the process)"


def available_mb() -> float:
    """MemAvailable (Linux), MiB: what the kernel can hand out without swapping."""
    found = re.search(r"^MemAvailable:\s+(\d+) kB", Path("/proc/meminfo").read_text(), re.M)
    return int(found.group(1)) / 1024 if found else float("nan")


def train_step_at(policy, B: int, precision: str, repeats: int, device) -> dict:
    """{"batch", "step_s", "peak_mb"}: a fresh AdamW (its state counted in the peak), one warm-up step, the median
    of `repeats` timed steps (repeats 0: the one step, untimed); raises torch.cuda.OutOfMemoryError when B does not
    fit."""
    policy.train()
    batch = make_batch(policy, B, device)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)

    def step():
        with autocast(precision, device):
            loss, _ = policy(batch, kl_weight=1e-3)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    reset_peak(device)
    try:
        step_s = round(timed(step, repeats, device), 4) if repeats else step()
        return {"batch": B, "step_s": step_s, "peak_mb": peak_mb(device)}
    finally:
        opt.zero_grad(set_to_none=True)
        del opt, batch
        gc.collect()


def saved_activations_mb(policy, B: int, precision: str, device) -> float:
    """MiB of the distinct tensors autograd keeps for the backward of one forward at batch B (weights included):
    the memory that grows with the batch, without the allocator's noise that a resident-set difference carries."""
    policy.train()
    batch, seen = make_batch(policy, B, device), {}

    def pack(t):
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), autocast(precision, device):
        policy(batch, kl_weight=1e-3)
    return sum(seen.values()) / 2 ** 20


def fits(policy, B: int, precision: str, device) -> bool:
    """CUDA: whether one train step at batch B runs without running out of memory."""
    try:
        train_step_at(policy, B, precision, 0, device)
        return True
    except torch.cuda.OutOfMemoryError:
        return False
    finally:
        torch.cuda.empty_cache()


def largest_batch(fits, max_batch: int) -> tuple[int, bool]:
    """The largest B <= max_batch with fits(B), given fits(1) and that fitting is monotone: doubling, then bisection
    between the last fit and the first miss. -> (B, whether max_batch itself fit)."""
    ok, bad = 1, None
    while bad is None and ok < max_batch:
        nxt = min(2 * ok, max_batch)
        ok, bad = (nxt, None) if fits(nxt) else (ok, nxt)
    while bad is not None and bad - ok > 1:
        mid = (ok + bad) // 2
        ok, bad = (mid, bad) if fits(mid) else (ok, mid)
    return ok, bad is None


def train_memory(policy, bc: BenchConfig, device) -> dict:
    """The train step at batch 1 and at the largest batch that fits, with peak memory (see the module docstring)."""
    bf16 = runtime.use_bf16("auto", device)
    precision = "bf16" if bf16 else "fp32"
    out = {"precision": precision, "measure": memory_note(device)}
    out["batch_1"] = train_step_at(policy, 1, precision, bc.repeats, device)
    print(f"train step {precision} batch 1: {out['batch_1']['step_s']:.4f} s, peak {out['batch_1']['peak_mb']:.0f} MiB")
    if device.type == "cuda":
        B, capped = largest_batch(lambda b: fits(policy, b, precision, device), bc.max_batch)
        out["largest"] = {**train_step_at(policy, B, precision, bc.repeats, device), "how": "measured",
                          "capped_at_max_batch": capped}
        out["total_mb"] = round(torch.cuda.get_device_properties(device).total_memory / 2 ** 20, 1)
    else:
        two = train_step_at(policy, 2, precision, max(1, bc.repeats // 2), device)
        out["batch_2"] = two
        saved = saved_activations_mb(policy, 2, precision, device) - saved_activations_mb(policy, 1, precision, device)
        per_sample = max(two["peak_mb"] - out["batch_1"]["peak_mb"], saved, 1.0)
        reset_peak(device)
        budget = peak_mb(device) + 0.9 * available_mb()  # what is resident now plus 90 % of what is free
        B = max(1, 1 + int((budget - out["batch_1"]["peak_mb"]) // per_sample))
        out["largest"] = {"batch": B, "peak_mb_estimated": round(out["batch_1"]["peak_mb"] + (B - 1) * per_sample, 1),
                          "mb_per_sample": round(per_sample, 1),
                          "how": "estimated, not run: peak linear in the batch (MiB a sample: the larger of the peak "
                                 "difference of batches 1 and 2 and of their saved activations) against 90 % of "
                                 "MemAvailable"}
    big = out["largest"]
    print(f"train step {precision} largest batch {big['batch']} ({big['how']}): peak "
          f"{big.get('peak_mb', big.get('peak_mb_estimated')):.0f} MiB" + (f", {big['step_s']:.4f} s" if "step_s" in big else ""))
    return out


def autocast(precision: str, device):
    return torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext()


def main():
    bc = parse_args()
    if bc.threads > 0:
        torch.set_num_threads(bc.threads)
    device = torch.device("cuda" if bc.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if bc.device == "auto" else bc.device))
    torch.manual_seed(bc.seed)
    t0 = time.perf_counter()
    policy = M.XSVLA(M.XSVLAConfig.preset(bc.preset, pretrained=False)).to(device)
    build_s = time.perf_counter() - t0
    n_train, n_frozen = M.count_params(policy)
    n_total = n_train + n_frozen
    print(f"{bc.preset}: {n_total / 1e6:.1f}M parameters ({n_train / 1e6:.1f}M trainable), built in {build_s:.1f} s")
    one = make_batch(policy, 1, device)
    noise = policy.sample_noise(1, device=device)
    policy.eval()
    latency, inference_peak = {}, {}
    for precision in ("fp32", "bf16"):
        def chunk():
            with autocast(precision, device):
                return policy.sample_actions(one, eps=noise)
        reset_peak(device)
        latency[precision] = round(timed(chunk, bc.repeats, device), 4)
        inference_peak[precision] = peak_mb(device)
        print(f"chunk latency {precision}: {latency[precision]:.4f} s ({policy.cfg.num_steps} Euler steps), "
              f"peak {inference_peak[precision]:.0f} MiB")
    train, throughput, train_peak = {}, {}, None
    if bc.train:
        policy.train()
        batch = make_batch(policy, bc.batch, device)
        opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
        reset_peak(device)
        for precision, k in (("fp32", 1), ("bf16", 1), ("fp32", bc.flow_samples)):
            def step():
                with autocast(precision, device):
                    loss = (policy(batch, kl_weight=1e-3) if k == 1 else
                            train_studies.flow_draws_loss(policy, batch, 1e-3, k))[0]
                loss.backward()
                opt.step()
                opt.zero_grad(set_to_none=True)
            key = precision if k == 1 else f"{precision}_flow_samples_{k}"
            train[key] = round(timed(step, max(1, bc.repeats // 2), device), 4)
            # samples/s: frames (prefixes encoded) and flow-matching draws (tau, eps) per second
            throughput[key] = {"frames_per_s": round(bc.batch / train[key], 1),
                               "flow_draws_per_s": round(bc.batch * k / train[key], 1)}
            print(f"train step {key} (batch {bc.batch}): {train[key]:.4f} s; {throughput[key]['frames_per_s']} "
                  f"frames/s, {throughput[key]['flow_draws_per_s']} flow draws/s")
        train_peak = peak_mb(device)
        del opt, batch
    memory = train_memory(policy, bc, device) if bc.memory else {}
    # bf16 weights: the deployment form on a bf16-capable CPU/GPU -- the autocast above re-casts every weight at
    # every call; here they are cast once (the action head stays fp32, as in training). Measured last because it
    # changes the model in place.
    policy.eval().to(torch.bfloat16)
    policy.action_out.float()
    reset_peak(device)
    with torch.inference_mode():
        latency["bf16_weights"] = round(timed(lambda: chunk_bf16(policy, one, noise, device), bc.repeats, device), 4)
    inference_peak["bf16_weights"] = peak_mb(device)
    print(f"chunk latency bf16 weights: {latency['bf16_weights']:.4f} s, peak {inference_peak['bf16_weights']:.0f} MiB "
          f"(paper: about 1,600 MB of GPU memory at inference)")
    extra = {}
    if bc.csd:
        step_s, seq = csd_step_s(bc.csd, bc.csd_batch, bc.repeats, device)
        extra = {"csd_train_step_s": step_s, "csd_student": bc.csd, "csd_batch": bc.csd_batch, "csd_seq_len": seq}
    calibration = matmul_tflops(device)
    print(f"matmul TFLOP/s: {calibration}")
    peaks = [*inference_peak.values(), train_peak, *(v.get("peak_mb") for v in memory.values() if isinstance(v, dict))]
    peak = max(p for p in peaks if p is not None)  # the run's peak: the largest of the measured ones
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    print(json.dumps({"preset": bc.preset, "params_total": n_total, "params_trainable": n_train,
                      "chunk_latency_s": latency, "inference_peak_mb": inference_peak, "paper_inference_mb": 1600,
                      "train_step_s": train, "train_throughput": throughput, "batch": bc.batch, "train_peak_mb": train_peak,
                      "train_memory": memory,
                      "memory_measure": memory_note(device),
                      "peak_memory_mb": round(peak, 1), "device": name, "threads": torch.get_num_threads(),
                      "num_steps": policy.cfg.num_steps, "chunk_size": policy.cfg.chunk_size,
                      **extra, "matmul_tflops": calibration, "load_avg_1min": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
