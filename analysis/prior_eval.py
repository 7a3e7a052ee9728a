"""Closed loop with z ~ N(0, I) per chunk instead of the paper's z = 0: does the deployment z = 0 itself cost a policy?

A decoder trained on posterior samples of a collapsed latent (posterior = prior) has seen z with norm near
sqrt(latent_dim), never near 0, so z = 0 is an input outside its training; lfm.py's held-out diagnostic shows
that as a z = 0 gap with no prior gap. This runs sim_eval.py's protocol unchanged (its flags, episodes, seeds,
workers and results JSON) with one difference, in the closed-loop wrapper: each chunk's z is drawn from N(0, I),
from the episode's generator after that chunk's flow noise, so the noise is the one sim_eval.py draws for the same
episode and the two runs pair episode by episode. It runs on analysis/approach_eval.py's tracked env, so its
files carry the approach and grasp records, as they did when this was `sim_eval.py --latent prior`, and
`--latent zero` is approach_eval's run (sim_eval.py's, with those records) from this entry point. The results JSON
records "latent" in its "eval" flags; sim_eval.py's results format, its checks and analysis/results.py's tables
read it as they read sim_eval.py's own, and the files written when this was `sim_eval.py --latent prior` the same
way.

    python -m analysis.prior_eval --ckpt lfm.ckpt --workers 2 --json results/studies/zprior/lfm_zprior.json
    python -m analysis.prior_eval --ckpt runs/spatial100.ckpt --suite tabletop_spatial --demo_layouts demos/spatial100
"""
import sys
from dataclasses import dataclass

import torch

import sim_eval
from analysis.approach_eval import ApproachEvalConfig


@dataclass
class PriorEvalConfig(ApproachEvalConfig):
    latent: str = "prior"  # z at inference: prior (z ~ N(0, I) per chunk) | zero (the paper's: approach_eval's run)
    prog = "-m analysis.prior_eval"

    def load_policy(self, device: str):
        if self.latent == "zero":
            return super().load_policy(device)
        return PriorZPolicy(sim_eval.load_checkpoint(self.ckpt, device), self.n_action_steps, self.num_steps, device,
                            self.binary_gripper)

    def __post_init__(self):
        if self.latent not in ("zero", "prior"):
            raise SystemExit(f"--latent {self.latent!r}: expected zero or prior")
        self.json = self.json or f"runs/sim_eval/{self.suite}_z{self.latent}.json"  # before approach_eval's default
        super().__post_init__()
        if self.policy != "model":
            raise SystemExit(f"--policy {self.policy}: prior_eval samples a checkpoint's latent (--policy model)")


class PriorZPolicy(sim_eval.ModelPolicy):
    """sim_eval.ModelPolicy with z ~ N(0, I) for every chunk, drawn from the episode's generator after its noise."""
    def __init__(self, policy, *args, **kwargs):
        if not policy.cfg.use_latent:
            raise SystemExit("--latent prior: this checkpoint has no latent (trained with --no_latent)")
        super().__init__(policy, *args, **kwargs)

    def sample_chunk(self, batch: dict) -> torch.Tensor:
        noise = self.policy.sample_noise(1, self.gen, self.device)  # first, as sim_eval.py draws it
        z = torch.randn((1, self.cfg.latent_dim), generator=self.gen).to(self.device)  # (1, Z)
        return self.policy.sample_actions(batch, eps=noise, num_steps=self.num_steps, z=z)


def main(argv: list[str] | None = None) -> dict | None:
    argv = sys.argv[1:] if argv is None else argv
    return sim_eval.run_eval(PriorEvalConfig.from_args(argv), argv)


if __name__ == "__main__":
    main()
