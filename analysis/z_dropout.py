"""z dropout (not in the paper): lfm.py's training with z = 0 for a fraction of the training samples.

At inference the paper fixes z = 0, an input a decoder trained only on posterior samples never sees (in 32
dimensions a sample's norm is near sqrt(32)). z dropout replaces the posterior z of a fraction `z_dropout` of the
training samples by 0, as classifier-free guidance drops its condition, so the deployment z = 0 is an input the
decoder has seen; the KL still covers every sample. The study asks whether that closes the z = 0 gap of lfm.py's
held-out diagnostic without emptying the latent (docs/EXPERIMENTS.md, "Dropping z on half the samples").

  ZDropoutConfig  model.XSVLAConfig + the z_dropout field, recorded in the checkpoint's config.json
  ZDropoutXSVLA   model.XSVLA whose latent() applies the dropout in training (posterior z only); eval mode, the
                  diagnostics and sample_actions are model.XSVLA's
  main            lfm.py's own training, resume and --diagnose with that policy: every lfm.py flag, plus
                  --z_dropout

A checkpoint written with z_dropout > 0 loads only through this module (ZDropoutXSVLA.from_pretrained): model.py's
loader refuses it with one line naming this file, so no product path mistakes it for the paper's model.

    python -m analysis.z_dropout --z_dropout 0.5 --init none --dataset demos/tabletop_30_aim4 --out runs/zdrop05.ckpt
    python -m analysis.z_dropout --out runs/zdrop05.ckpt --resume      # continue it (same data order)
    python -m analysis.z_dropout --out runs/zdrop05.ckpt --diagnose    # held-out flow loss: posterior z, z = 0, prior
"""
from dataclasses import dataclass

import torch

import lfm
import model


@dataclass
class ZDropoutConfig(model.XSVLAConfig):
    z_dropout: float = 0.0  # [not in the paper] training only: this fraction of samples gets z = 0, not its posterior z

    def __post_init__(self):
        super().__post_init__()
        if not 0 <= self.z_dropout <= 1:
            raise ValueError(f"XSVLAConfig: z_dropout must be in [0, 1], got {self.z_dropout}")


class ZDropoutXSVLA(model.XSVLA):
    """model.XSVLA trained with z dropout: in training mode a fraction cfg.z_dropout of the posterior z become 0."""
    config_class = ZDropoutConfig

    def latent(self, batch: dict, z_mode: str):
        z, mu, logvar = super().latent(batch, z_mode)
        if self.training and z_mode == "posterior" and z is not None and self.cfg.z_dropout > 0:
            z = z.masked_fill(torch.rand(len(z), 1, device=z.device) < self.cfg.z_dropout, 0.0)  # (B, Z)
        return z, mu, logvar


def main(argv=None):
    return lfm.main(argv, policy_cls=ZDropoutXSVLA, prog="-m analysis.z_dropout")


if __name__ == "__main__":
    main()
