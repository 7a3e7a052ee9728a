"""Does the CVAE latent of Latent Flow Matching organise the demonstrators? A linear probe and a 2-D projection.

What the paper does not measure: the embedded demonstrations come from three scripted operators
(tabletop.EXPERT_STYLES: left_low_fast, right_mid, top_high_slow; each episode's style is in the episodes
metadata, `operator_style`). If the posterior q(z | A, c) encodes "how to move", its means mu should tell the
operators apart. This script measures that on episodes the policy never trained on.

Method (numbered as it runs):
  1. The policy is loaded with model.load_policy; a checkpoint trained with --no_latent has no CVAE
     and stops with one message. State and action chunks are normalised with the checkpoint's own stats
     (policy.stats, keyed by feature name), as lfm.py trained it; the state/action keys, the dataset (unless
     --dataset is given) and holdout_frac come from the checkpoint's train_config.
  2. Episodes: the ones lfm.py held out for its z = 0 diagnostic, data.split_episodes(num_episodes, holdout_frac)
     as lfm.py `setup` calls it (positions in ds.episodes). The recording is repetition-major, so this tail
     covers every task, and styles rotate through it. With holdout_frac 0 the checkpoint trained on every episode;
     the probe then runs on all of them and says so (`split: "train"`). A --dataset that is another recording
     than the checkpoint's (e.g. the same suite recorded with another --seed) is probed whole (`split: "other"`).
  3. Every --stride-th frame of those episodes (frames 0, stride, 2 stride, ... of each episode; stride 4 keeps
     neighbouring chunks, which overlap by 12 of 16 steps, from being near-duplicates) -> the normalised state,
     the normalised action chunk a_{t:t+k} and its pad mask exactly as data.ChunkDataset builds them, but without
     decoding any image (the CVAE sees only state and actions) -> mu of the posterior, CVAE in eval mode (no
     dropout), CPU, no_grad, batched.
  4. Linear probe: multinomial logistic regression on standardised features (train-half mean/std), mean
     cross-entropy + l2 * |W|^2, fitted to convergence with L-BFGS from zero in float64 (deterministic). Train and
     test halves are split BY EPISODE, stratified by style (each style's episodes shuffled with --seed, half to
     each side), so no chunk of a test episode, nor its overlapping neighbours, is seen in training.
     Reported: held-out accuracy vs chance 1/3 and vs the majority-style rate of the test half; per-style
     accuracy (recall). Controls with the same probe and split:
       - state_only_accuracy: the normalised state alone. The CVAE's input includes the state and the operators
         differ in where the arm is (side, height), so mu could separate styles by copying the state; the latent
         says something beyond that only where it beats this control.
       - actions_only_accuracy: the flattened normalised action chunk alone (k x 7 values): an upper reference of
         what the CVAE's input carries about the operator.
       - untrained_encoder_accuracy: mu of the same CVAE architecture freshly initialised (torch.manual_seed(--seed))
         on the same chunks. mu is a nonlinear function of state and chunk, and the probe standardises it, so even
         a collapsed latent (mu variance near 0) can be linearly separable; training organised the operators only
         as far as the trained mu beats this random function of the same input.
     Also reported: active latent dims (Var over chunks of mu_d > 0.01, Burda et al. 2016) and the mean KL to
     N(0, I), to tell a collapsed latent from an uninformative one.
  5. 2-D projection: PCA (SVD of the centred mu, raw units: the latent's own geometry) of all held-out chunks,
     a scatter coloured by style with a legend and the probe accuracy in the title, drawn with PIL
     -> <out>/latent.png (800 x 800).
  6. <out>/latent.json (keys in `write_results`) and a one-paragraph summary on stdout.

    python -m analysis.latent_probe --ckpt lfm.ckpt                     # -> results/latent/latent.json, latent.png
    python -m analysis.latent_probe --ckpt lfm.ckpt --stride 1 --seed 1 --out results/latent_s1
"""
from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import data
import model
from sim import record
from xsvla import lerobot, runtime

STYLE_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]


@dataclass
class ProbeConfig:
    ckpt: str = "lfm.ckpt"  # policy checkpoint folder written by lfm.py (with the CVAE: not --no_latent)
    dataset: str = ""  # LeRobot dataset folder or hub id; "" = the checkpoint's training dataset
    out: str = "results/latent"  # folder for latent.json and latent.png
    stride: int = 4  # every stride-th frame of each held-out episode becomes one chunk
    seed: int = 0  # the by-episode train/test split of the probe
    style_key: str = "operator_style"  # per-episode metadata column with the operator's style
    l2: float = 1e-2  # probe weight penalty on standardised features (mean cross-entropy + l2 * |W|^2)
    batch_size: int = 256  # chunks per CVAE forward pass

    def __post_init__(self):
        if self.stride < 1:
            raise SystemExit(f"--stride must be >= 1, got {self.stride}")
        if self.l2 < 0:
            raise SystemExit(f"--l2 must be >= 0, got {self.l2}")
        if self.batch_size < 1:
            raise SystemExit(f"--batch_size must be >= 1, got {self.batch_size}")


# ----------------------------------------------------------------------------- 1. checkpoint
def load_policy(ckpt: str) -> tuple[model.XSVLA, dict]:
    """The policy (eval mode, CPU) and its train_config; a checkpoint without the CVAE is one clear SystemExit."""
    path = Path(ckpt) / "config.json"
    if not path.is_file():
        raise SystemExit(f"latent_probe.py: --ckpt {ckpt}: not a checkpoint folder (no config.json); "
                         f"train one with `python lfm.py`")
    meta = json.loads(path.read_text())
    if "xsvla" not in meta:
        raise SystemExit(f"latent_probe.py: --ckpt {ckpt}: config.json is not an lfm.py policy checkpoint "
                         f"(model_type {meta.get('model_type')!r}; a csd.ckpt is stage 1)")
    if not meta["xsvla"].get("use_latent", True):
        raise SystemExit(f"latent_probe.py: --ckpt {ckpt}: use_latent=False (trained with --no_latent): "
                         f"it has no CVAE, so there is no latent to probe")
    policy = model.load_policy(ckpt).eval()
    return policy, meta.get("train_config") or {}


# ----------------------------------------------------------------------------- 2. episodes and styles
def heldout_episodes(num_episodes: int, holdout_frac: float, other_recording: bool = False) -> tuple[list[int], str]:
    """The positions lfm.py held out (data.split_episodes, as lfm.py setup calls it); all episodes if none were,
    or if the dataset is another recording than the checkpoint trained on (split "other": none of it was seen)."""
    if other_recording:
        return list(range(num_episodes)), "other"
    _, held = data.split_episodes(num_episodes, holdout_frac)
    return (held, "heldout") if held else (list(range(num_episodes)), "train")


def is_other_recording(dataset: str, trained_on: str | None) -> bool:
    """Whether --dataset names another recording than the checkpoint's train_config one (paths compared resolved)."""
    if not dataset or not trained_on:
        return False
    same = lambda a, b: a == b or (Path(a).exists() and Path(b).exists() and Path(a).resolve() == Path(b).resolve())
    return not same(dataset, trained_on)


def episode_styles(ds: lerobot.LeRobotDataset, episodes: list[int], key: str) -> list[str]:
    """The operator style of each episode position, from the episodes metadata."""
    have = sorted(set().union(*(e.keys() for e in ds.episodes)))
    missing = [ds.episodes[p]["episode_index"] for p in episodes if ds.episodes[p].get(key) is None]
    if missing:
        raise SystemExit(f"latent_probe.py: dataset {ds.root}: episode(s) {missing[:5]} have no '{key}' in "
                         f"meta/episodes (columns: {', '.join(have)}); choose one with --style_key")
    return [str(ds.episodes[p][key]) for p in episodes]


def split_by_episode(styles: list[str], seed: int) -> tuple[list[int], list[int]]:
    """Indices into `styles` (one per episode) -> (train, test): per style, its episodes shuffled with seed, the
    first ceil(n / 2) train and the rest test, so every style is on both sides."""
    rng = np.random.default_rng(seed)
    train, test = [], []
    for s in sorted(set(styles)):
        eps = [i for i, t in enumerate(styles) if t == s]
        if len(eps) < 2:
            raise SystemExit(f"latent_probe.py: style {s!r} has {len(eps)} episode(s) among those probed; need "
                             f"at least 2 per style to have it on both sides of the probe's split")
        eps = [eps[j] for j in rng.permutation(len(eps))]
        cut = (len(eps) + 1) // 2
        train += eps[:cut]
        test += eps[cut:]
    return sorted(train), sorted(test)


# ----------------------------------------------------------------------------- 3. chunks and mu (no images)
class StateActionChunks(data.ChunkDataset):
    """data.ChunkDataset without cameras: every stride-th frame -> normalised state, action chunk, pad mask."""

    def __init__(self, ds, chunk_size, state_key, action_key, episodes, stats, stride: int):
        super().__init__(ds, chunk_size, (), state_key, action_key, episodes, stats)
        self.indices = np.concatenate([np.arange(ds.episodes[p]["from_index"], ds.episodes[p]["to_index"], stride)
                                       for p in episodes] or [np.zeros(0, int)])
        self._episode_pos = np.zeros(len(ds), np.int64)  # frame -> position of its episode in ds.episodes
        for p, e in enumerate(ds.episodes):
            self._episode_pos[e["from_index"]:e["to_index"]] = p

    def __getitem__(self, j: int) -> dict:
        i = int(self.indices[j])
        return {**self.state_and_chunk(i), "episode_pos": int(self._episode_pos[i])}


@torch.no_grad()
def encode_all(policy: model.XSVLA, chunks: StateActionChunks, batch_size: int,
               seed: int = 0) -> dict[str, torch.Tensor]:
    """mu, logvar (N, Z), mu_untrained (N, Z: the untrained-encoder control), the inputs state (N, state_dim) and
    flattened actions (N, S * A), episode_pos (N,)."""
    loader = torch.utils.data.DataLoader(chunks, batch_size=batch_size, shuffle=False)
    with torch.random.fork_rng():  # the control's init, seeded, without touching the global generator
        torch.manual_seed(seed)
        untrained = model.CVAEEncoder(policy.cfg).to(next(policy.cvae.parameters()).dtype).eval()
    out = {k: [] for k in ("mu", "logvar", "mu_untrained", "state", "actions", "episode_pos")}
    for b in tqdm(loader, desc="encode mu", unit="batch", leave=False):
        mu, logvar = policy.encode_latent(b)
        mu0 = untrained(b["state"], b["actions"], b["action_is_pad"])[0]
        for k, v in (("mu", mu), ("logvar", logvar), ("mu_untrained", mu0), ("state", b["state"]),
                     ("actions", b["actions"].flatten(1)), ("episode_pos", b["episode_pos"])):
            out[k].append(v.float() if v.is_floating_point() else v)
    return {k: torch.cat(v) for k, v in out.items()}


# ----------------------------------------------------------------------------- 4. linear probe
def fit_probe(x: torch.Tensor, y: torch.Tensor, n_classes: int, l2: float = 1e-2, max_iter: int = 500):
    """Multinomial logistic regression; x (N, F) is standardised with its own mean/std. -> predict(x) -> (N,)."""
    x = x.double()
    mean, std = x.mean(0), x.std(0).clamp(min=1e-6)
    xs = (x - mean) / std
    W = torch.zeros(x.shape[1], n_classes, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(n_classes, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([W, b], lr=1, max_iter=max_iter, tolerance_grad=1e-9, tolerance_change=1e-12,
                            history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(xs @ W + b, y) + l2 * (W * W).sum()
        loss.backward()
        return loss
    with torch.enable_grad():
        opt.step(closure)
    W, b = W.detach(), b.detach()
    return lambda z: (((z.double() - mean) / std) @ W + b).argmax(1)


def probe(x_train, y_train, x_test, y_test, n_classes: int, l2: float = 1e-2) -> dict:
    """Held-out accuracy and per-class accuracy (recall) of the probe fitted on the train half."""
    pred = fit_probe(x_train, y_train, n_classes, l2)(x_test)
    hit = (pred == y_test).double()
    per = [float(hit[y_test == c].mean()) if (y_test == c).any() else float("nan") for c in range(n_classes)]
    seen = [a for a in per if a == a]  # classes present in the test half
    return {"accuracy": float(hit.mean()), "balanced_accuracy": sum(seen) / max(len(seen), 1), "per_class": per}


# ----------------------------------------------------------------------------- 5. projection and figure
def pca_2d(x: torch.Tensor) -> tuple[torch.Tensor, list[float]]:
    """(N, F) -> the first two principal-component scores (N, 2) and their explained-variance fractions."""
    xc = x.double() - x.double().mean(0)
    _, s, vh = torch.linalg.svd(xc, full_matrices=False)
    var = s * s
    return (xc @ vh[:2].T).float(), (var[:2] / var.sum().clamp(min=1e-30)).tolist()


def scatter_png(xy: np.ndarray, labels: np.ndarray, names: list[str], path: Path, title: str, ev: list[float],
                size: int = 800, seed: int = 0):
    """Scatter of xy coloured by label (drawn in a shuffled order, so no style hides another), legend, title."""
    from PIL import Image, ImageDraw, ImageFont
    font = ImageFont.load_default(size=15)
    small = ImageFont.load_default(size=13)
    img = Image.new("RGB", (size, size), "white")
    d = ImageDraw.Draw(img)
    left, top, right, bottom = 60, 60, size - 20, size - 50
    d.rectangle((left, top, right, bottom), outline=(120, 120, 120))
    d.text((left, 12), title, fill="black", font=font)
    d.text(((left + right) // 2 - 60, bottom + 18), f"PC1 ({100 * ev[0]:.1f} % var)", fill="black", font=small)
    d.text((8, (top + bottom) // 2), f"PC2\n{100 * ev[1]:.1f} %", fill="black", font=small)
    if len(xy):
        lo, hi = xy.min(0), xy.max(0)
        span = np.where(hi - lo > 0, hi - lo, 1.0)
        px = left + 10 + (xy[:, 0] - lo[0]) / span[0] * (right - left - 20)
        py = bottom - 10 - (xy[:, 1] - lo[1]) / span[1] * (bottom - top - 20)  # y up
        for i in np.random.default_rng(seed).permutation(len(xy)):
            c = STYLE_COLOURS[int(labels[i]) % len(STYLE_COLOURS)]
            d.ellipse((px[i] - 3, py[i] - 3, px[i] + 3, py[i] + 3), fill=c, outline=tuple(v // 2 for v in c))
    for k, name in enumerate(names):  # legend, top right inside the axes
        y = top + 10 + 20 * k
        c = STYLE_COLOURS[k % len(STYLE_COLOURS)]
        d.rectangle((right - 190, y, right - 180, y + 10), fill=c)
        d.text((right - 172, y - 3), f"{name} ({int((labels == k).sum())})", fill="black", font=small)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


# ----------------------------------------------------------------------------- 6. run
def run_probes(enc: dict, y: torch.Tensor, train_mask: torch.Tensor, n_classes: int, l2: float) -> dict:
    """The probe on mu, and the state-only, actions-only and untrained-encoder controls, with the same split."""
    te = ~train_mask
    return {name: probe(enc[key][train_mask], y[train_mask], enc[key][te], y[te], n_classes, l2)
            for name, key in (("mu", "mu"), ("state_only", "state"), ("actions_only", "actions"),
                              ("untrained_encoder", "mu_untrained"))}


def summary(res: dict) -> str:
    ck, ba = res["checkpoint"], res["balanced_accuracy"]
    per = ", ".join(f"{s} {100 * v['accuracy']:.0f} %" for s, v in res["per_style"].items())
    return (f"Latent probe of {ck['path']} (step {ck['step']} of {ck['steps']}, kl_weight {ck['kl_weight']}): on "
            f"{res['n_episodes_train'] + res['n_episodes_test']} {res['split']} episodes ({res['n_train']} train / "
            f"{res['n_test']} test chunks, stride {res['stride']}, split by episode with seed {res['seed']}), a linear "
            f"probe on the CVAE posterior mean predicts the operator style with {100 * res['probe_accuracy']:.1f} % "
            f"accuracy (balanced {100 * ba['mu']:.1f} %) against chance {100 * res['chance']:.1f} % and a test-half "
            f"majority rate of {100 * res['majority']:.1f} % (per style: {per}). The same probe reaches "
            f"{100 * res['state_only_accuracy']:.1f} % (balanced {100 * ba['state_only']:.1f} %) on the normalised "
            f"state alone (what the arm's position gives away) and {100 * res['actions_only_accuracy']:.1f} % "
            f"(balanced {100 * ba['actions_only']:.1f} %) on the action chunk alone (what the CVAE's input carries), "
            f"and {100 * res['untrained_encoder_accuracy']:.1f} % (balanced {100 * ba['untrained_encoder']:.1f} %) on "
            f"the mu of the same encoder untrained (what a random function of that input gives away). "
            f"mu has {res['active_dims']} of {res['latent_dim']} active dims (total variance "
            f"{res['mu_total_variance']:.2g}) and a mean KL of {res['kl']:.3f} nats; its first two principal "
            f"components explain {100 * sum(res['explained_variance']):.1f} % of its variance ({res['png']}).")


def open_data(cfg: ProbeConfig, policy, tc: dict) -> tuple[lerobot.LeRobotDataset, str, str]:
    """The dataset (--dataset, else the checkpoint's) and the state/action keys the checkpoint trained on."""
    state_key, action_key = tc.get("state_key", lerobot.STATE_KEY), tc.get("action_key", lerobot.ACTION_KEY)
    for key in (state_key, action_key):
        if key not in policy.stats:
            raise SystemExit(f"latent_probe.py: --ckpt {cfg.ckpt}: no normalisation stats for '{key}' "
                             f"(have: {sorted(policy.stats)})")
    try:
        ds = lerobot.LeRobotDataset(cfg.dataset or tc.get("dataset") or record.DEFAULT_DATASET,
                                 required_features=[state_key, action_key])
    except lerobot.DatasetError as e:
        raise SystemExit(f"latent_probe.py: {e}") from None
    return ds, state_key, action_key


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    cfg = parse_args(argv)
    policy, tc = load_policy(cfg.ckpt)  # 1.
    ds, state_key, action_key = open_data(cfg, policy, tc)
    holdout_frac = float(tc.get("holdout_frac", 0.1))
    other = is_other_recording(cfg.dataset, tc.get("dataset"))
    episodes, split = heldout_episodes(ds.num_episodes, holdout_frac, other)  # 2.
    styles = episode_styles(ds, episodes, cfg.style_key)
    names = sorted(set(styles))  # tabletop.EXPERT_STYLES is in this (alphabetical) order
    tr_idx, te_idx = split_by_episode(styles, cfg.seed)
    chunks = StateActionChunks(ds, policy.cfg.chunk_size, state_key, action_key, episodes, policy.stats, cfg.stride)
    enc = encode_all(policy, chunks, cfg.batch_size, cfg.seed)  # 3.
    style_of = {p: names.index(s) for p, s in zip(episodes, styles)}
    y = torch.tensor([style_of[int(p)] for p in enc["episode_pos"]])
    train_pos = {episodes[i] for i in tr_idx}
    train_mask = torch.tensor([int(p) in train_pos for p in enc["episode_pos"]], dtype=torch.bool)
    probes = run_probes(enc, y, train_mask, len(names), cfg.l2)  # 4.
    xy, ev = pca_2d(enc["mu"])  # 5.
    out = Path(cfg.out)
    title = (f"CVAE posterior mean, PCA of {len(y)} chunks of {len(episodes)} {split} episodes - linear probe "
             f"{100 * probes['mu']['accuracy']:.1f} % (chance {100 / len(names):.1f} %)")
    scatter_png(xy.numpy(), y.numpy(), names, out / "latent.png", title, ev, seed=cfg.seed)
    ep_ids = lambda idx: [int(ds.episodes[episodes[i]]["episode_index"]) for i in idx]
    res = results(probes, enc, y, train_mask, names, ev, cfg, tc) | {
        "n_episodes_train": len(tr_idx), "n_episodes_test": len(te_idx),
        "command": " ".join(["python", "-m", "analysis.latent_probe", *argv]), "split": split, "dataset": str(ds.root),
        "layouts": record.recorded_layouts(ds.info), "episodes_train": ep_ids(tr_idx), "episodes_test": ep_ids(te_idx), "png": str(out / "latent.png")}
    write_results(res, out)  # 6.
    print(summary(res))
    return res


def results(probes: dict, enc: dict, y, train_mask, names: list[str], ev: list[float], cfg: ProbeConfig,
            tc: dict) -> dict:
    """The numbers of latent.json that come from the probes and the encoded chunks."""
    y_test = y[~train_mask]
    var_mu = enc["mu"].var(0) if len(y) > 1 else torch.zeros(enc["mu"].shape[1])
    per_style = {s: {"accuracy": probes["mu"]["per_class"][k], "n_test": int((y_test == k).sum()),
                     "state_only": probes["state_only"]["per_class"][k],
                     "actions_only": probes["actions_only"]["per_class"][k],
                     "untrained_encoder": probes["untrained_encoder"]["per_class"][k]} for k, s in enumerate(names)}
    ckpt = {"path": str(Path(cfg.ckpt).resolve()), "steps": tc.get("steps"), "step": tc.get("step"),
            "kl_weight": tc.get("kl_weight"), "holdout_frac": float(tc.get("holdout_frac", 0.1)),
            "train_config": {k: tc.get(k) for k in ("steps", "kl_weight", "kl_warmup_steps", "init", "seed",
                                                    "dataset")}}
    return {"probe_accuracy": probes["mu"]["accuracy"], "chance": 1.0 / len(names),
            "majority": float(torch.bincount(y_test, minlength=len(names)).max()) / max(len(y_test), 1),
            "n_train": int(train_mask.sum()), "n_test": int((~train_mask).sum()),
            "state_only_accuracy": probes["state_only"]["accuracy"],
            "actions_only_accuracy": probes["actions_only"]["accuracy"],
            "untrained_encoder_accuracy": probes["untrained_encoder"]["accuracy"], "per_style": per_style,
            "balanced_accuracy": {k: v["balanced_accuracy"] for k, v in probes.items()},  # mean per-style recall
            "explained_variance": ev, "checkpoint": ckpt, "seed": cfg.seed, "stride": cfg.stride, "styles": names,
            "l2": cfg.l2, "latent_dim": int(enc["mu"].shape[1]), "active_dims": int((var_mu > 0.01).sum()),
            "mu_total_variance": float(var_mu.sum()),
            "kl": float(model.kl_divergence(enc["mu"], enc["logvar"])) if len(y) else 0.0}


def write_results(res: dict, out: Path):
    """<out>/latent.json: probe_accuracy, chance, majority, n_train, n_test (chunks), n_episodes_train,
    n_episodes_test, state_only_accuracy, actions_only_accuracy, untrained_encoder_accuracy, per_style,
    explained_variance (2 PCs), checkpoint (path, steps, step, kl_weight, holdout_frac, train_config), command,
    seed, stride, and the context keys balanced_accuracy (mu / state_only / actions_only / untrained_encoder),
    split, dataset, styles, l2, episodes_train/test, latent_dim, active_dims, mu_total_variance, kl, png."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "latent.json").write_text(json.dumps(res, indent=2))


def parse_args(argv: list[str] | None = None) -> ProbeConfig:
    return runtime.parse(ProbeConfig, argv, doc=__doc__)[0]


if __name__ == "__main__":
    main()
