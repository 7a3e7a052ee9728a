"""analysis/prior_eval.py: z ~ N(0, I) per chunk after the chunk's noise, sim_eval.py's protocol and results format
otherwise; its results (and older sim_eval.py --latent prior files) validate and tabulate."""
import json
from pathlib import Path

import pytest
import torch

import model
import sim_eval
from analysis import approach_eval, prior_eval, results
from sim import results_format, tabletop

ROOT = Path(__file__).resolve().parents[1]


def test_prior_wrapper_draws_z_per_chunk_after_the_noise(tiny_ckpt, monkeypatch):
    policy = sim_eval.load_checkpoint(tiny_ckpt, "cpu")
    calls, real = [], policy.sample_actions

    def spy(batch, eps=None, num_steps=None, z=None):
        calls.append((batch, eps, z))
        return real(batch, eps=eps, num_steps=num_steps, z=z)
    monkeypatch.setattr(policy, "sample_actions", spy)
    env = tabletop.make_env("tabletop_spatial", 2)
    obs, _ = env.reset(options={"init_state": 0})
    paper = sim_eval.ModelPolicy(policy, n_action_steps=5)
    paper.reset(env, seed=11)
    paper.act(obs, env)
    prior = prior_eval.PriorZPolicy(policy, n_action_steps=5)
    for _ in range(2):
        prior.reset(env, seed=11)
        prior.act(obs, env)
    (_, n1, z1), (_, n2, z2) = calls[-2:]
    assert z1.shape == (1, policy.cfg.latent_dim) and torch.equal(z1, z2) and z1.abs().sum() > 0  # per episode seed
    assert torch.equal(n1, calls[0][1])  # the chunk noise is drawn first, as with z = 0
    blind = model.XSVLA(model.XSVLAConfig.preset("tiny", use_latent=False))
    with pytest.raises(SystemExit, match="--latent prior: this checkpoint has no latent"):
        prior_eval.PriorZPolicy(blind)


def test_runs_sim_evals_protocol_and_its_results_tabulate(tmp_path, tiny_ckpt):
    flags = ["--ckpt", tiny_ckpt, "--suite", "tabletop_object", "--tasks", "0", "--episodes_per_task", "1",
             "--max_steps", "12", "--workers", "1", "--threads", "1", "--quiet"]
    zero = prior_eval.main([*flags, "--latent", "zero", "--json", str(tmp_path / "sim/zero.json")])
    paper = approach_eval.main([*flags, "--json", str(tmp_path / "sim/paper.json")])
    assert zero["suites"] == paper["suites"]  # --latent zero is approach_eval's run: sim_eval.py's, tracked
    out = prior_eval.main([*flags, "--json", str(tmp_path / "sim/prior.json")])
    assert out["config"]["eval"]["latent"] == "prior" and "latent" not in paper["config"]["eval"]
    assert out["config"]["command"].startswith("python -m analysis.prior_eval --ckpt")
    results_format.validate_results(json.loads((tmp_path / "sim/prior.json").read_text()))
    older = ROOT / "results/superseded/spatial100/spatial100_aim4_6k_tiny64wxsvla_zprior.json"  # written by sim_eval.py --latent prior
    (tmp_path / "sim/older.json").write_text(older.read_text())
    runs = {r.stem: r for r in results.load_sim(tmp_path / "sim")}
    assert {"prior", "older"} <= set(runs) and json.loads(older.read_text())["config"]["eval"]["latent"] == "prior"
    md = results.render(list(runs.values()), [], [], tmp_path, tmp_path)
    assert "| prior |" in md and "| older |" in md and "analysis.prior_eval" in md
    with pytest.raises(SystemExit, match="--latent 'mean': expected zero or prior"):
        prior_eval.main(["--latent", "mean"])
    with pytest.raises(SystemExit, match="--policy model"):
        prior_eval.main(["--policy", "random"])
