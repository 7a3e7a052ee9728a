"""Stage-2 training studies: lfm.py's run with one change to each step's loss, through TrainConfig.objective.

- `--flow_samples K`: K (tau, eps) draws per encoded prefix, the flow loss their mean: the same expectation at
  lower variance, for the price of the expert alone (the prefix is most of a step) [SmolVLA: 1 draw]. It learned
  one Goal task faster per step and did not pay off on the full suite (docs/EXPERIMENTS.md).
- `--random_shift N`: each training image moved by up to N px before the forward (augment.random_shift, DrQ's);
  the paper names no stage-2 augmentation, SmolVLA none.

Everything else is lfm.py's (its flags, presets, data order, checkpoints, --resume); the draws come from the same
per-step seed, so with both options at their defaults a run is lfm.py's own. Checkpoints are lfm.py policies
(sim_eval.py loads them as any other) and record both options in their train_config.

    python -m analysis.train_studies --init none --no_latent --flow_samples 4 --out runs/vanilla_fs4.ckpt
    python -m analysis.train_studies --init none --no_latent --random_shift 8 --out runs/vanilla_shift8.ckpt
"""
from dataclasses import dataclass

import torch

import lfm
import model
from xsvla import augment


def repeat_prefix(p: model.Prefix, k: int) -> model.Prefix:
    """Each sample's prefix k times in a row: row b * k + j is sample b."""
    r = lambda t: t.repeat_interleave(k, 0)
    return model.Prefix([(r(key), r(val)) for key, val in p.kv], r(p.pad), r(p.next_pos))


def flow_draws_loss(policy: model.XSVLA, batch: dict, kl_weight, k: int, eps=None, tau=None, z_mode="posterior"):
    """XSVLA.forward with k draws of (tau, eps) per sample on one encoded prefix -> (loss, metrics); eps
    (B * k, S, A) and tau (B * k,) are drawn here unless given, row b * k + j being draw j of sample b."""
    A, pad = batch["actions"], batch["action_is_pad"]  # (B, S, A), (B, S)
    n = len(A) * k  # noise and time before z, as XSVLA.forward draws them
    eps = policy.sample_noise(n, device=A.device) if eps is None else eps
    tau = model.sample_tau(n, policy.cfg, A.device) if tau is None else tau
    z, mu, logvar = policy.latent(batch, z_mode)
    prefix = repeat_prefix(policy.encode_prefix(batch, z), k)
    return policy.loss(prefix, A.repeat_interleave(k, 0), pad.repeat_interleave(k, 0), eps, tau, mu, logvar,
                       kl_weight)


class StudyObjective(torch.nn.Module):
    """The policy's loss with the study's changes: images shifted, then k flow draws per prefix."""

    def __init__(self, policy: model.XSVLA, flow_samples: int, random_shift: int):
        super().__init__()
        self.policy, self.flow_samples, self.random_shift = policy, flow_samples, random_shift

    def forward(self, batch: dict, kl_weight=0.0):
        batch = {**batch, "images": augment.random_shift(batch["images"], self.random_shift)}
        if self.flow_samples == 1:
            return self.policy(batch, kl_weight=kl_weight)
        return flow_draws_loss(self.policy, batch, kl_weight, self.flow_samples)


@dataclass
class StudyConfig(lfm.TrainConfig):
    flow_samples: int = 1  # (tau, eps) draws per encoded prefix, the flow loss their mean [silent; SmolVLA 1]
    random_shift: int = 0  # each training image shifted by up to N px (DrQ's random shift) [silent; SmolVLA 0]
    prog = "-m analysis.train_studies"

    def __post_init__(self):
        super().__post_init__()
        if self.flow_samples < 1:
            raise ValueError(f"--flow_samples {self.flow_samples}: expected a positive integer")
        if self.random_shift < 0:
            raise ValueError(f"--random_shift {self.random_shift}: expected a number of pixels >= 0")

    def objective(self, policy) -> torch.nn.Module:
        return StudyObjective(policy, self.flow_samples, self.random_shift)


def main(argv=None):
    cfg, overrides = StudyConfig.from_args(argv)
    return lfm.run_training(cfg, overrides, argv)


if __name__ == "__main__":
    main()
