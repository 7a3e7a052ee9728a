"""model.py: flow convention, KL, cached sampling, truncation/freezing/gradients, save/load, CSD transfer, presets;
backbone.py: the tiny geometries, the tokenizer's reproducibility, the paper config."""
import hashlib
import json

import numpy as np
import pytest
import torch

import model as M
from synthetic import SMALL, make_batch
from xsvla import backbone

TINY_TOKENIZER_SHA256 = "57ad23fe3126d2076ff222632e9eb99737ec1c2cc8aedae5b375643d7437b559"  # tokenizers 0.23.3


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return M.XSVLA(M.XSVLAConfig.preset("tiny", **SMALL)).eval()


# --- flow convention: A_tau = (1 - tau) eps + tau A, tau 0 -> 1 ------------------------------------------------
def test_flow_convention_integrates_analytic_fields():
    x0 = torch.zeros(3, 2)
    const = lambda x, tau: torch.full_like(x, 2.5)  # noqa: E731
    assert torch.equal(M.integrate(const, x0, 8), x0 + 2.5)  # dt = 1/8 is exact in binary: no rounding at all
    assert torch.allclose(M.integrate(const, x0, 10), x0 + 2.5, atol=1e-6)
    quad = lambda x, tau: 3 * tau[:, None] ** 2 * torch.ones_like(x)  # noqa: E731  integral over [0, 1] is 1
    assert torch.allclose(M.integrate(quad, x0, 10, "midpoint"), x0 + 1, atol=1e-2)
    # Euler from tau = 0 evaluates the left end of each step: sum_k 0.1 * 3 (k/10)^2 = 0.855 (1 - tau would differ)
    assert torch.allclose(M.integrate(quad, x0, 10, "euler"), x0 + 0.855, atol=1e-5)


def test_interpolation_endpoints_and_beta_tau():
    eps, A = torch.randn(4, 8, 7), torch.randn(4, 8, 7)
    a0, u = M.interpolate(eps, A, torch.zeros(4))
    a1, _ = M.interpolate(eps, A, torch.ones(4))
    assert torch.equal(a0, eps) and torch.equal(a1, A) and torch.equal(u, A - eps)
    cfg = M.XSVLAConfig()
    torch.manual_seed(3)
    t1 = M.sample_tau(10000, cfg)
    torch.manual_seed(3)
    assert torch.equal(t1, M.sample_tau(10000, cfg))
    assert (t1 > 0).all() and (t1 < 1).all() and t1.max() <= cfg.tau_max
    assert t1.mean() < 0.45  # Beta(1, 1.5) mean 0.4: SmolVLA's emphasis on the noisy end, in our convention


# --- KL and the deployment latent ------------------------------------------------------------------------------
def test_kl_zero_at_prior_positive_elsewhere():
    zero = torch.zeros(5, 8)
    assert M.kl_divergence(zero, zero).item() == 0.0
    assert M.kl_divergence(zero + 0.3, zero).item() > 0 and M.kl_divergence(zero, zero - 0.5).item() > 0


def test_free_nats_floor_the_kl_term_and_stop_its_pull_below(policy):
    """loss = flow + w * max(KL, kl_free_nats): under the floor the KL term is a constant, with no gradient."""
    batch, w = make_batch(policy, B=2), 0.5
    eps, tau = torch.randn_like(batch["actions"]), torch.full((2,), 0.3)

    def cvae_grads(weight):
        torch.manual_seed(0)  # the same posterior draw each time
        loss, m = policy(batch, kl_weight=weight, eps=eps, tau=tau)
        policy.zero_grad(set_to_none=True)
        loss.backward()
        return loss, m, torch.cat([p.grad.flatten() for p in policy.cvae.parameters()])

    policy.train()
    try:
        for free in (0.0, 1e6):
            policy.cfg.kl_free_nats = free
            loss, m, g = cvae_grads(w)
            assert m["kl"] > 0 and torch.isclose(loss, m["flow_loss"] + w * max(m["kl"], torch.tensor(free)))
            same = torch.allclose(g, cvae_grads(0.0)[2], rtol=0, atol=1e-12)  # against the flow loss alone
            assert same == (free > 0)
    finally:
        policy.cfg.kl_free_nats = 0.0
        policy.zero_grad(set_to_none=True)
        policy.eval()
    with pytest.raises(ValueError, match="kl_free_nats must be >= 0"):
        M.XSVLAConfig(kl_free_nats=-1.0)


def test_z_dropout_feeds_z_zero_in_training_only():
    torch.manual_seed(0)
    policy = M.XSVLA(M.XSVLAConfig.preset("tiny", z_dropout=1.0, **SMALL))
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
    with pytest.raises(ValueError, match="z_dropout must be in"):
        M.XSVLAConfig.preset("tiny", z_dropout=1.5)


def test_latent_and_no_latent_arms_share_initial_weights_and_each_steps_noise(monkeypatch):
    """At one seed the ablation's arms differ by the latent alone: every module both have starts the same, and a
    training step draws the same flow noise and time in both (z is drawn after them)."""
    arms = {}
    for use_latent in (True, False):
        torch.manual_seed(0)
        arms[use_latent] = M.XSVLA(M.XSVLAConfig.preset("tiny", use_latent=use_latent, **SMALL)).train()
    with_z, without = arms[True].state_dict(), arms[False].state_dict()
    assert set(without) < set(with_z) and all(torch.equal(v, with_z[k]) for k, v in without.items())
    seen, real = [], M.interpolate
    monkeypatch.setattr(M, "interpolate", lambda eps, A, tau: seen.append((eps, tau)) or real(eps, A, tau))
    batch = make_batch(arms[True])
    for policy in arms.values():
        torch.manual_seed(1)
        policy(batch, kl_weight=1.0)
    (eps_z, tau_z), (eps, tau) = seen
    assert torch.equal(eps_z, eps) and torch.equal(tau_z, tau)


def test_inference_bypasses_cvae_and_uses_z_zero(policy):
    seen = []
    h1 = policy.cvae.register_forward_hook(lambda *a: seen.append("cvae"))
    h2 = policy.z_proj.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].clone()))
    try:
        policy.sample_actions(make_batch(policy), num_steps=2)
    finally:
        h1.remove(), h2.remove()
    assert "cvae" not in [s for s in seen if isinstance(s, str)]
    assert len(seen) >= 1 and all(torch.equal(z, torch.zeros_like(z)) for z in seen)


def test_sample_actions_z_defaults_to_zero_and_is_used(policy):
    batch, noise = make_batch(policy), torch.randn(2, policy.cfg.chunk_size, policy.cfg.action_dim)
    default = policy.sample_actions(batch, eps=noise, num_steps=2)
    zeros = torch.zeros(2, policy.cfg.latent_dim)
    assert torch.equal(default, policy.sample_actions(batch, eps=noise, num_steps=2, z=zeros))
    other = policy.sample_actions(batch, eps=noise, num_steps=2, z=torch.randn(2, policy.cfg.latent_dim) * 3)
    assert not torch.allclose(default, other)  # the z token reaches the expert
    blind = M.XSVLA(M.XSVLAConfig.preset("tiny", use_latent=False, **SMALL))
    with pytest.raises(ValueError, match="use_latent=False"):
        blind.sample_actions(make_batch(blind), num_steps=1, z=zeros)


def test_sample_noise_is_the_chunk_noise_sample_actions_starts_from(policy):
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    eps = policy.sample_noise(3, g1)
    assert eps.shape == (3, policy.cfg.chunk_size, policy.cfg.action_dim)
    assert torch.equal(eps, policy.sample_noise(3, g2))  # reproducible from its generator
    batch = make_batch(policy)
    torch.manual_seed(1)
    drawn = policy.sample_actions(batch, num_steps=2)
    torch.manual_seed(1)
    assert torch.equal(drawn, policy.sample_actions(batch, eps=policy.sample_noise(2), num_steps=2))


def test_cached_prefix_equals_recomputed_prefix(policy):
    batch, noise = make_batch(policy), torch.randn(2, policy.cfg.chunk_size, policy.cfg.action_dim)
    cached = policy.sample_actions(batch, eps=noise)
    z = torch.zeros(2, policy.cfg.latent_dim)  # the reference: the prefix recomputed at every field evaluation
    field = lambda x, tau: policy.velocity(policy.encode_prefix(batch, z), x, tau)
    recomputed = M.integrate(field, noise.float(), policy.cfg.num_steps, policy.cfg.integrator)
    assert torch.allclose(cached, recomputed, atol=1e-5)
    assert torch.equal(cached, policy.sample_actions(batch, eps=noise))  # deterministic given the noise


# --- truncation, freezing, gradients ---------------------------------------------------------------------------
def test_truncation_keeps_exactly_n_layers():
    vlm, _ = backbone.load_vlm("tiny", 64)
    M.truncate_text_layers(vlm, 3)
    assert len(vlm.model.text_model.layers) == 3 and vlm.config.text_config.num_hidden_layers == 3
    with pytest.raises(ValueError, match="num_vlm_layers=5"):
        M.truncate_text_layers(vlm, 5)


def test_gradients_frozen_none_trainable_finite():
    torch.manual_seed(0)
    p = M.XSVLA(M.XSVLAConfig.preset("tiny", freeze_vision=True, **SMALL)).train()
    assert not p.vlm.vision_model.training  # frozen parts stay in eval mode
    loss, metrics = p(make_batch(p), kl_weight=0.5)
    assert {"loss", "flow_loss", "kl"} <= set(metrics) and metrics["kl"] > 0
    loss.backward()
    frozen = [n for n, q in p.named_parameters() if not q.requires_grad]
    assert any(n.startswith("vlm.vision_model.") for n in frozen)
    assert all(q.grad is None for q in p.parameters() if not q.requires_grad)
    bad = [n for n, q in p.named_parameters() if q.requires_grad and (q.grad is None or not q.grad.isfinite().all())]
    assert bad == []


def test_padded_actions_do_not_count(policy, monkeypatch):
    batch = make_batch(policy)
    noise, tau = torch.randn_like(batch["actions"]), torch.full((2,), 0.3)
    monkeypatch.setattr(policy, "velocity", lambda prefix, x, t: torch.zeros_like(x))  # loss sees only the target
    base, _ = policy(batch, eps=noise, tau=tau, z_mode="zero")
    batch["actions"][0, -3:] += 100.0  # padded steps only
    moved, _ = policy(batch, eps=noise, tau=tau, z_mode="zero")
    assert torch.equal(base, moved)
    batch["actions"][0, 0] += 100.0  # a real step
    assert policy(batch, eps=noise, tau=tau, z_mode="zero")[0] > base + 1


# --- checkpoints and transfer ----------------------------------------------------------------------------------
def test_save_load_reproduces_actions_bit_for_bit(policy, tmp_path):
    stats = {"observation.state": {"mean": [0.0] * 8, "std": [1.0] * 8}, "action": {"mean": np.zeros(7)}}
    policy.save_pretrained(tmp_path / "ckpt", stats=stats, train_config={"steps": 2})
    policy.save_pretrained(tmp_path / "ckpt", stats=stats)  # overwriting an existing checkpoint is atomic too
    loaded = M.XSVLA.from_pretrained(tmp_path / "ckpt").eval()
    batch, noise = make_batch(policy), torch.randn(2, policy.cfg.chunk_size, policy.cfg.action_dim)
    assert torch.equal(policy.sample_actions(batch, eps=noise), loaded.sample_actions(batch, eps=noise))
    assert loaded.stats["observation.state"]["std"] == [1.0] * 8
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["xsvla"]["chunk_size"] == 8
    with pytest.raises(ValueError, match="action_dim = 7"):
        policy.save_pretrained(tmp_path / "bad", stats={"action": {"mean": [0.0] * 6}})


def test_named_tiny_geometries_set_the_image_tokens(tmp_path):
    for name, n, width, vwidth, depth in (("tiny", 16, 128, 128, 2), ("tiny64", 64, 128, 128, 2),
                                          ("tiny64p8", 64, 128, 128, 2), ("tiny64w", 64, 256, 128, 2),
                                          ("tiny64p8w", 64, 256, 128, 2), ("tiny64ww", 64, 256, 256, 2),
                                          ("tiny64w3", 64, 384, 128, 2)):
        vlm, proc = backbone.load_vlm(name)
        assert backbone.image_seq_len(vlm.config) == n == proc.image_seq_len  # tokens per 128 px camera
        assert vlm.config.text_config.hidden_size == width  # text model width
        assert vlm.config.vision_config.hidden_size == vwidth  # vision tower width
        assert len(vlm.model.vision_model.encoder.layers) == depth  # vision tower layers
    torch.manual_seed(0)
    p = M.XSVLA(M.XSVLAConfig.preset("tiny", vlm="tiny64", **SMALL)).eval()  # 64 px: 4x4 patches, no shuffle
    assert p.vlm_config.scale_factor == 1 and backbone.image_seq_len(p.vlm_config) == 16
    p.save_pretrained(tmp_path / "ckpt")
    loaded = M.XSVLA.from_pretrained(tmp_path / "ckpt").eval()  # rebuilt from config.json: the geometry travels
    batch, noise = make_batch(p), torch.randn(2, p.cfg.chunk_size, p.cfg.action_dim)
    assert loaded.vlm_config.scale_factor == 1
    assert torch.equal(p.sample_actions(batch, eps=noise), loaded.sample_actions(batch, eps=noise))


def test_tiny_tokenizer_is_reproduced_exactly():
    a, b = backbone.build_tiny_tokenizer(["Return only the label"]), backbone.build_tiny_tokenizer(["Return only the label"])
    assert a.backend_tokenizer.to_str() == b.backend_tokenizer.to_str() and len(a) == backbone.TINY_VOCAB
    base = backbone.build_tiny_tokenizer().backend_tokenizer.to_str().encode()  # pinned: same bytes in every process
    assert hashlib.sha256(base).hexdigest() == TINY_TOKENIZER_SHA256
    _, proc = backbone.load_vlm("tiny", 64)
    text = proc.tokenizer.apply_chat_template([{"role": "user", "content": [{"type": "image"}, {"type": "text",
                                               "text": "pick up the cube"}]}], add_generation_prompt=True,
                                              tokenize=False)
    ids = proc(text=[text], images=[[np.zeros((64, 64, 3), np.uint8)]], return_tensors="pt")["input_ids"]
    assert (ids == 3).sum() == 4  # 4x4 patches, pixel shuffle 2 -> 4 image tokens


def test_load_csd_backbone_copies_reports_and_refuses(tmp_path):
    torch.manual_seed(1)
    csd, proc = backbone.load_vlm("tiny", 64, extra_corpus=["Identify the physical object"])
    csd.save_pretrained(tmp_path / "csd")
    proc.save_pretrained(tmp_path / "csd")
    p = M.XSVLA(M.XSVLAConfig.preset("tiny", num_vlm_layers=2, **SMALL))
    report = M.load_csd_backbone(p, tmp_path / "csd")
    src = csd.state_dict()
    for name in ("vision_model.embeddings.patch_embedding.weight", "connector.modality_projection.proj.weight",
                 "text_model.embed_tokens.weight", "text_model.layers.1.mlp.down_proj.weight"):
        assert "vlm." + name in report["copied"] and torch.equal(p.vlm.state_dict()[name], src["model." + name])
    reasons = dict(report["skipped"])
    assert "LM head" in reasons["lm_head.weight"]
    assert "beyond num_vlm_layers=2" in reasons["model.text_model.layers.3.mlp.up_proj.weight"]
    assert any(n.startswith("expert.") for n in report["policy_only"])
    assert p.processor.tokenizer.backend_tokenizer.to_str() == proc.tokenizer.backend_tokenizer.to_str()
    other, other_proc = backbone.load_vlm("tiny", 32)  # 2x2 patches: the position table does not fit
    other.save_pretrained(tmp_path / "bad")
    other_proc.save_pretrained(tmp_path / "bad")
    with pytest.raises(ValueError, match=r"position_embedding.weight has shape \(4, 128\).*expects \(16, 128\)"):
        M.load_csd_backbone(p, tmp_path / "bad")
    p.save_pretrained(tmp_path / "policy")  # a policy checkpoint is refused before anything is built from it
    with pytest.raises(ValueError, match="not a SmolVLM checkpoint"):
        M.load_csd_backbone(p, tmp_path / "policy")


def test_check_stats_ignores_count_and_refuses_wrong_dims():
    cfg = M.XSVLAConfig.preset("tiny", **SMALL)
    ok = {"observation.state": {"mean": [0.0] * cfg.state_dim, "count": [7]},
          "action": {"std": [1.0] * cfg.action_dim, "count": [7]}}
    M.check_stats(ok, cfg)
    with pytest.raises(ValueError, match=r"stats\['action'\]\['std'\] has 3 values"):
        M.check_stats({"action": {"std": [1.0] * 3}}, cfg)
    with pytest.raises(ValueError, match=r"no normalisation stats for 'action' \(have: \['observation.state'\]\)"):
        M.check_stats({"observation.state": ok["observation.state"]}, cfg, "observation.state", "action")
    with pytest.raises(ValueError, match=r"stats\['joints'\]\['mean'\] has 8 values, but action_dim = 7"):
        M.check_stats({"joints": {"mean": [0.0] * 8}}, cfg, action_key="joints")  # named by the key, not the suffix


def test_paper_preset_builds_from_config_without_download(capsys):
    vlm, processor = backbone.load_vlm(backbone.PAPER_VLM, pretrained=False)  # offline here: the stand-in, announced
    assert backbone.is_standin(processor) and "stand-in tokenizer (built" in capsys.readouterr().out
    assert round(sum(q.numel() for q in vlm.parameters()) / 1e6, 1) == 256.5
    p = M.XSVLA(M.XSVLAConfig.preset("paper", pretrained=False), vlm)
    assert len(p.vlm.text_model.layers) == 16 and len(p.expert) == 16
    assert p.expert[0].q_proj.in_features == 432 and not p.expert[0].cross and p.expert[1].cross
