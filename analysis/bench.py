"""Speed and memory of the XS-VLA policy: parameters, one action chunk, one train step.

chunk_latency_s: one chunk at batch 1 -- prefix encoded once plus all `num_steps` Euler steps of the expert -- in
fp32, under bf16 autocast, and with the weights cast to bf16 once ("bf16_weights", the deployment form; the
action head stays fp32 in both bf16 modes). train_step_s: forward + backward + AdamW step at `--batch 8`, both
precisions, and in fp32 with `--flow_samples` (tau, eps) draws per encoded prefix; train_throughput turns each
into frames (prefixes) and flow-matching draws per second. `--csd tiny64w` adds csd_train_step_s: stage 1's student
step (csd.py's batch of 16 images, its two prompts and a label), both precisions. matmul_tflops and load_avg_1min say how busy the machine was while timing.
Random weights (`pretrained=False`), so `--preset paper` needs no download. The last line printed is one JSON
object.

Run: python -m analysis.bench --preset tiny      python -m analysis.bench --preset paper --repeats 3
     python -m analysis.bench --preset tiny --csd tiny64w
"""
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
from xsvla import backbone, runtime


@dataclass
class BenchConfig:
    preset: str = "tiny"      # XSVLAConfig preset: tiny | paper
    device: str = "auto"      # auto -> cuda if available, else cpu
    threads: int = 0          # torch CPU threads (0: torch's default)
    batch: int = 8            # train-step batch size
    repeats: int = 5          # timed repeats after one warm-up; the median is reported
    train: bool = True        # also time the train step
    flow_samples: int = 4     # and the fp32 train step with this many (tau, eps) draws per prefix (lfm.py --flow_samples)
    csd: str = ""             # also time a CSD student step for this tiny geometry (csd.py's batch; e.g. tiny64w)
    csd_batch: int = 16       # that step's batch (the tiny CSD presets' 16)
    seed: int = 0             # weights, inputs


def parse_args(argv=None) -> BenchConfig:
    return runtime.parse(BenchConfig, argv, doc=__doc__)[0]


def make_batch(policy, B: int, device):
    cfg = policy.cfg
    if policy.processor is not None:
        tokens, mask = policy.tokenize(["pick up the red cube left of the plate and place it in the bowl"] * B)
    else:  # paper geometry with random weights has no tokenizer: random ids of a typical instruction length
        tokens, mask = torch.randint(10, 1000, (B, 16)), torch.ones(B, 16, dtype=torch.bool)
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
    latency = {}
    for precision in ("fp32", "bf16"):
        def chunk():
            with autocast(precision, device):
                return policy.sample_actions(one, eps=noise)
        latency[precision] = round(timed(chunk, bc.repeats, device), 4)
        print(f"chunk latency {precision}: {latency[precision]:.4f} s ({policy.cfg.num_steps} Euler steps)")
    train, throughput = {}, {}
    if bc.train:
        policy.train()
        batch = make_batch(policy, bc.batch, device)
        opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
        for precision, k in (("fp32", 1), ("bf16", 1), ("fp32", bc.flow_samples)):
            def step():
                with autocast(precision, device):
                    loss, _ = policy(batch, kl_weight=1e-3, flow_samples=k)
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
    # bf16 weights: the deployment form on a bf16-capable CPU/GPU -- the autocast above re-casts every weight at
    # every call; here they are cast once (the action head stays fp32, as in training). Measured last because it
    # changes the model in place.
    policy.eval().to(torch.bfloat16)
    policy.action_out.float()
    with torch.inference_mode():
        latency["bf16_weights"] = round(timed(lambda: chunk_bf16(policy, one, noise, device), bc.repeats, device), 4)
    print(f"chunk latency bf16 weights: {latency['bf16_weights']:.4f} s")
    extra = {}
    if bc.csd:
        step_s, seq = csd_step_s(bc.csd, bc.csd_batch, bc.repeats, device)
        extra = {"csd_train_step_s": step_s, "csd_student": bc.csd, "csd_batch": bc.csd_batch, "csd_seq_len": seq}
    calibration = matmul_tflops(device)
    print(f"matmul TFLOP/s: {calibration}")
    peak = (torch.cuda.max_memory_allocated(device) / 2 ** 20 if device.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    print(json.dumps({"preset": bc.preset, "params_total": n_total, "params_trainable": n_train,
                      "chunk_latency_s": latency, "train_step_s": train, "train_throughput": throughput,
                      "batch": bc.batch,
                      "peak_memory_mb": round(peak, 1), "device": name, "threads": torch.get_num_threads(),
                      "num_steps": policy.cfg.num_steps, "chunk_size": policy.cfg.chunk_size,
                      **extra, "matmul_tflops": calibration, "load_avg_1min": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
