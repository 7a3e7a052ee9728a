"""analysis/z_dropout.py: z = 0 for the dropped samples in training only; lfm.py's training with it; its checkpoints
load through it and nowhere else, while an older config recording z_dropout 0 loads anywhere."""
import json

import pytest
import torch

import lfm
import model as M
from analysis.z_dropout import ZDropoutConfig, ZDropoutXSVLA, main
from synthetic import SMALL, make_batch, write_random_dataset


def test_z_dropout_feeds_z_zero_in_training_only():
    torch.manual_seed(0)
    policy = ZDropoutXSVLA(ZDropoutConfig.preset("tiny", z_dropout=1.0, **SMALL))
    batch, noise, tau = make_batch(policy), torch.randn(2, policy.cfg.chunk_size, policy.cfg.action_dim), torch.rand(2)
    flow = lambda mode: policy(batch, eps=noise, tau=tau, z_mode=mode)[1]["flow_loss"]
    policy.train()
    dropped, zero = flow("posterior"), flow("zero")
    assert torch.equal(dropped, zero)  # every sample's z replaced by 0
    policy.eval()
    assert not torch.allclose(flow("posterior"), flow("zero"))  # diagnostics keep the posterior z
    policy.cfg.z_dropout = 0.0
    policy.train()
    assert not torch.allclose(flow("posterior"), zero)
    with pytest.raises(ValueError, match="z_dropout"):
        ZDropoutConfig.preset("tiny", z_dropout=1.5)


def test_config_drops_a_zero_z_dropout_and_refuses_another():
    old = {**M.XSVLAConfig.preset("tiny").to_dict(), "z_dropout": 0.0}  # what older checkpoints record
    assert M.XSVLAConfig.from_dict(old) == M.XSVLAConfig.preset("tiny")
    with pytest.raises(ValueError, match=r"^XSVLAConfig: z_dropout 0.5 is a study option.*analysis/z_dropout.py"):
        M.XSVLAConfig.from_dict({**old, "z_dropout": 0.5})
    assert ZDropoutConfig.from_dict({**old, "z_dropout": 0.5}).z_dropout == 0.5


def test_trains_with_lfm_and_its_checkpoint_loads_only_through_it(tmp_path):
    ds = write_random_dataset(tmp_path / "demos", 4, 12, ["pick up the red cube", "push the blue ball"])
    out = tmp_path / "zdrop.ckpt"
    main(["--smoke", "--z_dropout", "0.5", "--dataset", ds, "--out", str(out), "--threads", "1"])
    meta = json.loads((out / "config.json").read_text())
    assert meta["xsvla"]["z_dropout"] == 0.5
    assert meta["train_config"]["command"].startswith("python -m analysis.z_dropout --smoke --z_dropout 0.5")
    with pytest.raises(SystemExit, match="z_dropout 0.5 is a study option") as e:
        M.load_policy(out)
    assert "\n" not in str(e.value)  # one line
    policy = M.load_policy(out, policy_cls=ZDropoutXSVLA)
    assert isinstance(policy, ZDropoutXSVLA) and policy.cfg.z_dropout == 0.5
    res = main(["--smoke", "--out", str(out), "--dataset", ds, "--diagnose", "--threads", "1"])  # lfm.py's resume path
    assert res["step"] == 4 and res["flow_loss_z0"] > 0


def test_lfm_points_a_z_dropout_flag_to_this_module():
    with pytest.raises(SystemExit, match="analysis.z_dropout"):
        lfm.parse_args(["--z_dropout", "0.5"])
    assert lfm.parse_args(["--smoke"])[0].smoke  # and parses the paper's flags as before
