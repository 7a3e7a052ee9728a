"""XS-VLA policy: truncated SmolVLM backbone, CVAE latent intent, latent flow-matching action expert.

Implements the paper's Method §Stage 2 and App. A.1 "Transfer" / App. A.2 (each value with its section below):
  backbone   SmolVLMForConditionalGeneration (transformers; loaded by xsvla/backbone.py from a hub id, a folder or a
             tiny geometry), text model cut to its first `num_vlm_layers` layers (`truncate_text_layers`), LM head
             discarded; `load_csd_backbone` copies a stage-1 checkpoint.
  CVAE       q(z | A, c): [CLS] + detached state + detached chunk -> d_model 256, sinusoidal positions,
             time-major pre-LN encoder, linear head -> (mu, logvar), z = mu + exp(logvar / 2) * eps.
             Inference bypasses it: z = 0 (the prior mean).
  prefix     per-camera image tokens (vision tower + pixel-shuffle connector), instruction tokens, a state token
             (MLP), a z token (linear); encoded once by the truncated VLM; its per-layer keys/values are what the
             expert reads.
  expert     one layer per VLM layer, width `expert_width_ratio` x VLM (SmolVLA: 0.75). Layer i is joint
             self-attention when i % self_attn_every == 0 (suffix attends to [prefix K/V of VLM layer i; its own
             K/V]), otherwise cross-attention (suffix queries attend to the prefix K/V of VLM layer i, projected
             to the expert by its own k/v projections). SmolVLA-style; the expert layers are written here.
  flow       THE PAPER'S CONVENTION (the opposite of SmolVLA/openpi):
                 A_tau = (1 - tau) * eps + tau * A,   u = A - eps,   tau = 0 noise, tau = 1 data,
             Euler from tau = 0 to tau = 1. Loss = lambda_fm * Huber_delta(v - u) over unpadded action elements
             + kl_weight * max(KL(q || N(0, I)), kl_free_nats)   (kl_free_nats 0: the plain KL).

Choices where the paper is silent (source in brackets):
  - tau ~ 0.999 * Beta(1.0, 1.5): SmolVLA draws t = 0.001 + 0.999 * Beta(1.5, 1.0) with t = 1 noise; tau = 1 - t,
    and 1 - Beta(a, b) = Beta(b, a), so this is the same distribution in the paper's convention [SmolVLA].
  - image and language embeddings are multiplied by sqrt(hidden) before the VLM (`embed_scale`) [SmolVLA].
  - flow-time embedding: sinusoid of tau (periods 4e-3 .. 4), concatenated with the action embedding, then
    Linear -> SiLU -> Linear [SmolVLA]. Expert MLP width: SmolVLA's rounding of 8/3 x width to a multiple of 256.
  - rotary positions: prefix tokens are numbered over unpadded tokens; suffix tokens continue after the prefix
    (joint layers rotate the suffix q/k there). Cross-attention queries are not rotated (the projected prefix keys
    are not in a rotary frame) -- SmolVLA rotates them from 0.
  - KL: summed over latent dims, averaged over the batch [ACT]. Huber delta 1.0 (torch default).
  - VLM parameters that cannot reach the loss (last text layer's q/o projections, MLP and post-attention norm; the
    final norm) are frozen, so every trainable parameter gets a gradient (DDP-safe) [SmolVLA freezes similarly].
  - CVAE: latent 32, 4 layers, 8 heads, FFN 3200, dropout 0.1, padded chunk steps masked, final LayerNorm [ACT];
    the tiny preset keeps d_model 256 with 2 layers and FFN 1024.

Attention mask (prefix-LM, SmolVLA/pi0 style). Blocks: 0 = images + instruction, 1 = state + z; a token attends
to the unpadded tokens of its own and earlier blocks. Worked example, 1 image token, 2 instruction tokens of which
the second is padding, state s, latent z, 2 action tokens a1 a2 (rows attend to columns):
             img  l1  pad  s   z  | a1  a2
      img     1    1   0   0   0  |  -   -        the VLM prefix never sees the suffix, so it is encoded
      l1      1    1   0   0   0  |  -   -        once by the VLM (public forward, 4-D boolean mask) and its
      pad     1    1   0   0   0  |  -   -        per-layer K/V cache reused for every Euler step;
      s       1    1   0   1   1  |  -   -        padded keys are masked, padded query rows are harmless
      z       1    1   0   1   1  |  -   -
      a1      1    1   0   1   1  |  1   1        joint layers: actions see the prefix and each other;
      a2      1    1   0   1   1  |  1   1        cross layers: only the prefix columns.

Shape letters: B batch, N cameras, S chunk (suffix tokens), P prefix tokens, L instruction tokens, D VLM width,
E expert width, A action_dim, Z latent_dim, Hq/Hk query/key-value heads, hd head dim.
Run: `python -m pytest tests/test_model.py`, `python -m analysis.bench --preset tiny`.
"""
import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn
from transformers import SmolVLMConfig, SmolVLMForConditionalGeneration

from xsvla.backbone import PAPER_VLM, load_processor, load_vlm

# ----------------------------------------------------------------------------------------------- config
PRESETS = {"paper": {},  # each lists only what it changes from XSVLAConfig's defaults (the paper's)
           # the embedded default; chunk 16 with 8 executed (docs/EXPERIMENTS.md: neither 4 nor all 16 beat 8 clearly)
           # z dropout 0.5: without it z = 0 drifts out of what the decoder saw (docs/EXPERIMENTS.md, the KL probe)
           "tiny": dict(vlm="tiny", num_vlm_layers=4, chunk_size=16, n_action_steps=8, image_size=128,
                        cvae_layers=2, cvae_ff=1024, z_dropout=0.5)}


@dataclass
class XSVLAConfig:
    vlm: str = PAPER_VLM              # SmolVLM2-256M (Sec. 4); "tiny" (backbone.TINY_GEOMETRIES), a hub id or a folder
    pretrained: bool = True           # False: random weights from the embedded geometry (no download; tests, bench)
    num_vlm_layers: int = 16          # retained text layers: the first 16 of SmolVLM2's 30 (App. A.1 Transfer)
    chunk_size: int = 50              # k, actions per chunk [silent; SmolVLA 50]
    n_action_steps: int = 10          # actions executed per chunk before predicting again [silent; SmolVLA's LIBERO
    # setting: its paper's Table 13 gives 82.8 % with 10 executed against 51.8 % with all 50]
    state_dim: int = 8                # proprioceptive state (tabletop and LIBERO: 8)
    action_dim: int = 7               # [dx, dy, dz, droll, dpitch, dyaw, gripper]
    num_cameras: int = 2              # agentview + wrist
    image_size: int = 512             # square camera images fed to the vision tower (SmolVLM2's 512)
    max_lang_len: int = 48            # instruction tokens [silent; SmolVLA 48]
    embed_scale: bool = True          # multiply image/language embeddings by sqrt(D) [silent; SmolVLA]
    use_latent: bool = True           # False: no CVAE, no z token ("w/o LFM", vanilla SmolVLA-style policy)
    latent_dim: int = 32              # z [silent; ACT 32]
    cvae_d_model: int = 256           # App. A.2
    cvae_layers: int = 4              # CVAE encoder layers [silent; ACT 4]
    cvae_heads: int = 8               # [silent; ACT 8]
    cvae_ff: int = 3200               # CVAE feed-forward width [silent; ACT 3200]
    cvae_dropout: float = 0.1         # App. A.2 names dropout; value [ACT 0.1]
    z_dropout: float = 0.0            # training only: this fraction of samples gets z = 0, not its posterior draw, so
                                      # the deployment z = 0 is an input the decoder trains on [not in the paper, 0;
                                      # classifier-free guidance drops its condition the same way]
    expert_width_ratio: float = 0.75  # expert width / VLM width [SmolVLA 0.75]
    self_attn_every: int = 2          # N: joint self-attention every N-th expert layer [silent; SmolVLA 2]
    num_steps: int = 10               # Euler steps at inference [silent; SmolVLA 10]
    integrator: str = "euler"         # "euler" (paper/SmolVLA) or "midpoint" (2 expert calls per step)
    beta_alpha: float = 1.0           # tau ~ tau_max * Beta(alpha, beta) [SmolVLA's Beta(1.5, 1) in our convention]
    beta_beta: float = 1.5
    tau_max: float = 0.999            # SmolVLA's 0.001 offset, converted
    huber_delta: float = 1.0          # H_delta threshold [silent; torch default]
    lambda_fm: float = 1.0            # weight of the flow loss
    kl_free_nats: float = 0.0         # KL term floored at this many nats, max(KL, free): below it z is free [silent;
                                      # 0 = the plain KL; free bits, Kingma et al. 2016; DreamerV2's free nats]
    freeze_vision: bool = False       # App. A.2: everything trains in stage 2; True freezes the vision tower

    def __post_init__(self):
        c = self
        checks = [(c.num_vlm_layers >= 1, f"num_vlm_layers must be >= 1, got {c.num_vlm_layers}"),
                  (0 < c.n_action_steps <= c.chunk_size,
                   f"need 0 < n_action_steps <= chunk_size, got {c.n_action_steps} and {c.chunk_size}"),
                  (min(c.state_dim, c.action_dim, c.num_cameras, c.latent_dim) >= 1,
                   "state_dim, action_dim, num_cameras, latent_dim must be >= 1"),
                  (0 < c.expert_width_ratio <= 1, f"expert_width_ratio must be in (0, 1], got {c.expert_width_ratio}"),
                  (c.self_attn_every >= 1, f"self_attn_every must be >= 1, got {c.self_attn_every}"),
                  (c.integrator in ("euler", "midpoint"), f"integrator must be euler|midpoint, got {c.integrator!r}"),
                  (c.beta_alpha > 0 and c.beta_beta > 0, "beta_alpha and beta_beta must be > 0"),
                  (0 < c.tau_max <= 1, f"tau_max must be in (0, 1], got {c.tau_max}"),
                  (c.kl_free_nats >= 0, f"kl_free_nats must be >= 0, got {c.kl_free_nats}"),
                  (0 <= c.z_dropout <= 1, f"z_dropout must be in [0, 1], got {c.z_dropout}"),
                  (c.num_steps >= 1, f"num_steps must be >= 1, got {c.num_steps}")]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"XSVLAConfig: {msg}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "XSVLAConfig":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        return cls.from_dict({**PRESETS[name], **overrides})

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "XSVLAConfig":
        """The config from a dict (config.json's "xsvla"); a field it lacks takes its default."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"XSVLAConfig has no field(s) {sorted(unknown)}")
        return cls(**d)


# ----------------------------------------------------------------------------------------------- helpers
def count_params(module: nn.Module) -> tuple[int, int]:
    """(trainable, frozen) parameter counts."""
    train = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return train, sum(p.numel() for p in module.parameters()) - train


def truncate_text_layers(vlm, n: int):
    """Keep the first n text layers (App. A.1: 16 for SmolVLM2); asserts the result and reports the count."""
    text = vlm.model.text_model if hasattr(vlm, "lm_head") else vlm.text_model
    total = len(text.layers)
    if not 1 <= n <= total:
        raise ValueError(f"num_vlm_layers={n}, but the text model has {total} layers")
    before = sum(count_params(vlm))
    text.layers = text.layers[:n]
    text.config.num_hidden_layers = n  # LlamaModel iterates layers[:config.num_hidden_layers]; cache sized from it
    assert len(text.layers) == n and text.config.num_hidden_layers == n
    after = sum(count_params(vlm))
    print(f"truncate_text_layers: {total} -> {n} text layers, {before / 1e6:.1f}M -> {after / 1e6:.1f}M parameters")
    return vlm


def prefix_kv(text_model, embeds, mask, position_ids) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Run the VLM text model on the prefix; per-layer (keys, values) (B, Hk, P, hd), after rotary embedding.
    The one place that touches transformers' cache API (5.27: `out.cache`, DynamicCache.layers[i].keys/.values)."""
    out = text_model(inputs_embeds=embeds, attention_mask=mask, position_ids=position_ids, use_cache=True)
    return [(layer.keys, layer.values) for layer in out.cache.layers]


# ----------------------------------------------------------------------------------------------- flow & CVAE
def sample_tau(batch_size: int, cfg: XSVLAConfig, device=None) -> torch.Tensor:
    """tau ~ tau_max * Beta(alpha, beta), in (0, tau_max); reproducible under torch.manual_seed."""
    beta = torch.distributions.Beta(torch.tensor(cfg.beta_alpha), torch.tensor(cfg.beta_beta))
    return (cfg.tau_max * beta.sample((batch_size,))).to(device)


def interpolate(eps, actions, tau):
    """A_tau = (1 - tau) eps + tau A, and the target field u = A - eps (tau: (B,))."""
    t = tau.view(-1, *([1] * (actions.dim() - 1)))
    return (1 - t) * eps + t * actions, actions - eps


def integrate(field, x0, num_steps: int, method: str = "euler"):
    """Integrate dx/dtau = field(x, tau) from tau = 0 (noise) to tau = 1 (data) on a uniform grid."""
    x, dt = x0, 1.0 / num_steps
    for k in range(num_steps):
        tau = torch.full((x.shape[0],), k * dt, device=x.device, dtype=torch.float32)
        if method == "euler":
            x = x + dt * field(x, tau)
        else:  # midpoint
            x = x + dt * field(x + 0.5 * dt * field(x, tau), tau + 0.5 * dt)
    return x


def masked_mean(x, keep):
    """Mean of x (B, S, A) over the steps where keep (B, S) is true (padded steps past an episode's end are not)."""
    w = keep[..., None].to(x.dtype)  # (B, S, 1)
    return (x * w).sum() / (w.sum() * x.shape[-1]).clamp(min=1)


def kl_divergence(mu, logvar):
    """KL(N(mu, exp(logvar)) || N(0, I)): summed over latent dims, mean over the batch."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()


def sinusoid(x, dim: int, min_period: float, max_period: float):
    """(...,) -> (..., dim): [sin, cos] of x at geometrically spaced periods."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=x.device)
    angle = x.double()[..., None] * (2 * math.pi / (min_period * (max_period / min_period) ** frac))
    return torch.cat([angle.sin(), angle.cos()], -1).float()


class CVAEEncoder(nn.Module):
    """App. A.2: [CLS] + detached state + detached chunk -> d_model, sinusoidal positions, time-major pre-LN."""

    def __init__(self, cfg: XSVLAConfig):
        super().__init__()
        d = cfg.cvae_d_model
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.state_in, self.action_in = nn.Linear(cfg.state_dim, d), nn.Linear(cfg.action_dim, d)
        pos = sinusoid(torch.arange(cfg.chunk_size + 2), d, 1.0, 10000.0)  # fixed, (2+S, d)
        self.register_buffer("pos", pos[:, None], persistent=False)  # (2+S, 1, d)
        layer = nn.TransformerEncoderLayer(d, cfg.cvae_heads, cfg.cvae_ff, cfg.cvae_dropout, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.cvae_layers, norm=nn.LayerNorm(d), enable_nested_tensor=False)
        self.head = nn.Linear(d, 2 * cfg.latent_dim)

    def forward(self, state, actions, action_is_pad):
        B = state.shape[0]
        x = torch.cat([self.cls.expand(B, -1, -1), self.state_in(state.detach())[:, None],
                       self.action_in(actions.detach())], 1)  # (B, 2+S, d)
        x = x.transpose(0, 1) + self.pos  # time-major (2+S, B, d)
        pad = torch.cat([torch.zeros(B, 2, dtype=torch.bool, device=x.device), action_is_pad], 1)
        h = self.encoder(x, src_key_padding_mask=pad)[0]  # [CLS] (B, d)
        mu, logvar = self.head(h).float().chunk(2, -1)
        return mu, logvar


# ----------------------------------------------------------------------------------------------- expert
def rotate(x, cos, sin):
    """Llama rotary embedding: x (B, H, T, hd), cos/sin (B, T, hd)."""
    x1, x2 = x.chunk(2, -1)
    return x * cos[:, None] + torch.cat([-x2, x1], -1) * sin[:, None]


class ExpertLayer(nn.Module):
    """Pre-RMSNorm Llama-style block; attends to the prefix K/V of its VLM layer (joint or cross)."""

    def __init__(self, width: int, heads: int, kv_heads: int, head_dim: int, ff: int, cross: bool, eps: float):
        super().__init__()
        self.cross, self.heads, self.kv_heads, self.head_dim = cross, heads, kv_heads, head_dim
        kv_in = kv_heads * head_dim if cross else width  # cross: projects the VLM's K/V; joint: the suffix
        self.norm1, self.norm2 = nn.RMSNorm(width, eps=eps), nn.RMSNorm(width, eps=eps)
        self.q_proj = nn.Linear(width, heads * head_dim, bias=False)
        self.k_proj = nn.Linear(kv_in, kv_heads * head_dim, bias=False)
        self.v_proj = nn.Linear(kv_in, kv_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(heads * head_dim, width, bias=False)
        self.gate, self.up = nn.Linear(width, ff, bias=False), nn.Linear(width, ff, bias=False)
        self.down = nn.Linear(ff, width, bias=False)

    def forward(self, h, k_pre, v_pre, prefix_pad, rope):
        B, S, _ = h.shape
        x = self.norm1(h)
        q = self.q_proj(x).view(B, S, self.heads, self.head_dim).transpose(1, 2)  # (B, Hq, S, hd)
        if self.cross:
            P = k_pre.shape[2]
            k = self.k_proj(k_pre.transpose(1, 2).reshape(B, P, -1).to(x.dtype))
            v = self.v_proj(v_pre.transpose(1, 2).reshape(B, P, -1).to(x.dtype))
            k, v = (t.view(B, P, self.kv_heads, self.head_dim).transpose(1, 2) for t in (k, v))  # (B, Hk, P, hd)
            mask = prefix_pad[:, None, None, :]  # (B, 1, 1, P)
        else:
            k = self.k_proj(x).view(B, S, self.kv_heads, self.head_dim).transpose(1, 2)
            v = self.v_proj(x).view(B, S, self.kv_heads, self.head_dim).transpose(1, 2)
            q, k = rotate(q, *rope), rotate(k, *rope)
            k, v = torch.cat([k_pre.to(k.dtype), k], 2), torch.cat([v_pre.to(v.dtype), v], 2)  # (B, Hk, P+S, hd)
            mask = torch.cat([prefix_pad, prefix_pad.new_ones(B, S)], 1)[:, None, None, :]  # (B, 1, 1, P+S)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=True)  # (B, Hq, S, hd)
        h = h + self.o_proj(att.transpose(1, 2).reshape(B, S, -1))
        x = self.norm2(h)
        return h + self.down(F.silu(self.gate(x)) * self.up(x))


def expert_ff(width: int) -> int:
    return 256 * math.ceil(4 * int(2 * width / 3) / 256)  # SmolVLA's Llama-style rounding


class Prefix(NamedTuple):
    kv: list          # per VLM layer (keys, values), (B, Hk, P, hd)
    pad: torch.Tensor  # (B, P) bool, True = real token
    next_pos: torch.Tensor  # (B,) first rotary position of the suffix


# ----------------------------------------------------------------------------------------------- policy
class XSVLA(nn.Module):
    def __init__(self, cfg: XSVLAConfig, vlm=None, processor=None):
        super().__init__()
        self.cfg = cfg
        if vlm is None:
            vlm, processor = load_vlm(cfg.vlm, cfg.image_size, pretrained=cfg.pretrained)
        if vlm.config.vision_config.image_size != cfg.image_size:
            raise ValueError(f"VLM vision image_size {vlm.config.vision_config.image_size} != cfg.image_size "
                             f"{cfg.image_size}")
        truncate_text_layers(vlm, cfg.num_vlm_layers)
        self.vlm_config = vlm.config
        self.vlm = vlm.model  # SmolVLMModel: vision_model, connector, text_model; the LM head is discarded
        self.processor, self.stats = processor, None
        tc = vlm.config.text_config
        D, E = tc.hidden_size, int(tc.hidden_size * cfg.expert_width_ratio)
        self.state_proj = nn.Sequential(nn.Linear(cfg.state_dim, D), nn.SiLU(), nn.Linear(D, D))
        self.action_in = nn.Linear(cfg.action_dim, E)
        self.time_mlp = nn.Sequential(nn.Linear(2 * E, E), nn.SiLU(), nn.Linear(E, E))
        self.expert = nn.ModuleList(
            ExpertLayer(E, tc.num_attention_heads, tc.num_key_value_heads, tc.head_dim, expert_ff(E),
                        cross=i % cfg.self_attn_every != 0, eps=tc.rms_norm_eps) for i in range(cfg.num_vlm_layers))
        self.expert_norm = nn.RMSNorm(E, eps=tc.rms_norm_eps)
        self.action_out = nn.Linear(E, cfg.action_dim)
        # the latent's modules last, so that at one seed a policy with and one without them start from the same
        # weights everywhere else (the ablation's arms differ by the latent alone)
        self.cvae = CVAEEncoder(cfg) if cfg.use_latent else None
        self.z_proj = nn.Linear(cfg.latent_dim, D) if cfg.use_latent else None
        last = f"text_model.layers.{cfg.num_vlm_layers - 1}."
        self._freeze(["text_model.norm."] + [last + s for s in ("self_attn.q_proj", "self_attn.o_proj", "mlp.",
                                                                 "post_attention_layernorm")])
        if cfg.freeze_vision:
            self._freeze(["vision_model."])

    def _freeze(self, prefixes: list[str]):
        for prefix in prefixes:
            hits = [p for n, p in self.vlm.named_parameters() if n.startswith(prefix)]
            if not hits:
                raise ValueError(f"freeze: no VLM parameter matches {prefix!r}")
            for p in hits:
                p.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.freeze_vision:
            self.vlm.vision_model.eval()  # frozen parts stay in eval mode
        return self

    def tokenize(self, instructions: list[str]):
        """-> lang_tokens (B, L) long, lang_mask (B, L) bool (right-padded to the longest, at most max_lang_len)."""
        if self.processor is None:
            raise ValueError("XSVLA.tokenize: no processor (a checkpoint saved without its processor files)")
        texts = [s.strip() + "\n" for s in instructions]  # newline-terminated, as SmolVLA does
        out = self.processor.tokenizer(texts, padding="longest", truncation=True, max_length=self.cfg.max_lang_len,
                                       return_tensors="pt")
        return out["input_ids"], out["attention_mask"].bool()

    # -- prefix: images, instruction, state, z -> per-layer K/V of the truncated VLM
    def embed_prefix(self, batch: dict, z):
        images = batch["images"]  # (B, N, 3, H, W) in [0, 1]
        B = images.shape[0]
        if images.shape[1:] != (self.cfg.num_cameras, 3, self.cfg.image_size, self.cfg.image_size):
            raise ValueError(f"batch['images'] has shape {tuple(images.shape)}, expected (B, {self.cfg.num_cameras}, "
                             f"3, {self.cfg.image_size}, {self.cfg.image_size})")
        pixels = (images * 2 - 1).flatten(0, 1)  # SigLIP normalisation to [-1, 1]
        img = self.vlm.connector(self.vlm.vision_model(pixel_values=pixels).last_hidden_state)  # (B*N, T, D)
        img = img.reshape(B, -1, img.shape[-1])  # (B, N*T, D)
        lang = self.vlm.text_model.get_input_embeddings()(batch["lang_tokens"])  # (B, L, D)
        if self.cfg.embed_scale:
            img, lang = img * math.sqrt(img.shape[-1]), lang * math.sqrt(lang.shape[-1])
        extra = [self.state_proj(batch["state"])[:, None]] + ([self.z_proj(z)[:, None]] if z is not None else [])
        embeds = torch.cat([img, lang] + [e.to(img.dtype) for e in extra], 1)  # (B, P, D)
        ones = torch.ones(B, img.shape[1], dtype=torch.bool, device=img.device)
        pad = torch.cat([ones, batch["lang_mask"].bool(), ones[:, :len(extra)]], 1)  # (B, P)
        block = torch.zeros(pad.shape[1], dtype=torch.long, device=pad.device)
        block[-len(extra):] = 1  # 0 = images + instruction, 1 = state + z
        return embeds, pad, block

    def encode_prefix(self, batch: dict, z) -> Prefix:
        embeds, pad, block = self.embed_prefix(batch, z)
        mask = (block[None, :, None] >= block[None, None, :]) & pad[:, None, :]  # (B, P, P): row i sees column j
        pos = (pad.long().cumsum(1) - 1).clamp(min=0)  # rotary positions over real tokens
        kv = prefix_kv(self.vlm.text_model, embeds, mask[:, None], pos)
        return Prefix(kv, pad, pad.sum(1))

    # -- suffix: noisy actions + tau -> velocity
    def velocity(self, prefix: Prefix, x_tau, tau):
        """v_theta(A_tau, o, z, tau): x_tau (B, S, A), tau (B,) -> (B, S, A) in fp32."""
        B, S, _ = x_tau.shape
        act = self.action_in(x_tau)  # (B, S, E)
        t = sinusoid(tau, act.shape[-1], 4e-3, 4.0).to(act.dtype)[:, None].expand(B, S, -1)
        h = self.time_mlp(torch.cat([act, t], -1))  # (B, S, E)
        pos = prefix.next_pos[:, None] + torch.arange(S, device=h.device)  # (B, S)
        rope = self.vlm.text_model.rotary_emb(h, pos)  # (cos, sin) each (B, S, hd), the VLM's own frame
        for layer, (k, v) in zip(self.expert, prefix.kv):
            h = layer(h, k, v, prefix.pad, rope)
        h = self.expert_norm(h)
        with torch.autocast(h.device.type, enabled=False):  # action head in fp32
            return self.action_out(h.float())

    def forward(self, batch: dict, kl_weight: float | torch.Tensor = 0.0, eps=None, tau=None, z_mode: str = "posterior"):
        """L = lambda_FM * Huber(v_theta(A_tau, o, z, tau) - u) + lambda_KL * KL(q(z | A, c) || N(0, I))  (§Stage 2)
        -> (loss, metrics). eps (B, S, A) and tau (B,) are drawn here unless given (paired diagnostics pass both)."""
        A, pad = batch["actions"], batch["action_is_pad"]  # (B, S, A), (B, S)
        eps = self.sample_noise(len(A), device=A.device) if eps is None else eps  # noise and time before z, so that
        tau = sample_tau(len(A), self.cfg, A.device) if tau is None else tau  # both arms of the ablation draw them
        z, mu, logvar = self.latent(batch, z_mode)  # (B, Z) | None
        return self.loss(self.encode_prefix(batch, z), A, pad, eps, tau, mu, logvar, kl_weight)

    def loss(self, prefix: Prefix, A, pad, eps, tau, mu, logvar, kl_weight) -> tuple[torch.Tensor, dict]:
        """The objective of §Stage 2 on an encoded prefix: A_tau = (1 - tau) eps + tau A, u = A - eps, the Huber flow
        loss over real (unpadded) steps, and the KL of the posterior (mu, logvar; None without a latent)."""
        A_tau, u = interpolate(eps, A, tau)
        v = self.velocity(prefix, A_tau, tau)
        l_fm = masked_mean(F.huber_loss(v, u.float(), reduction="none", delta=self.cfg.huber_delta), ~pad)
        l_kl = kl_divergence(mu, logvar) if mu is not None else l_fm.new_zeros(())
        loss = self.cfg.lambda_fm * l_fm + kl_weight * l_kl.clamp(min=self.cfg.kl_free_nats)  # free nats: no pull below
        metrics = {"loss": loss.detach(), "flow_loss": l_fm.detach(), "kl": l_kl.detach()}
        if mu is not None:
            metrics["mu"] = mu.detach()
        return loss, metrics

    def latent(self, batch: dict, z_mode: str):
        """z for the prefix -> (z, mu, logvar); None where the policy has no latent (use_latent=False) and mu, logvar
        None outside "posterior". z_mode: "posterior" (training: z = mu + sigma * eps', the reparameterisation; in
        training mode a fraction cfg.z_dropout of them is 0),
        "zero" (z = 0, the deployment latent) or "prior" (z ~ N(0, I): a diagnostic -- a collapsed decoder trained on
        posterior samples has only seen z with norm near sqrt(latent_dim), never near 0, so "prior" separates that
        typical-set effect from information)."""
        if z_mode not in ("posterior", "zero", "prior"):
            raise ValueError(f"z_mode must be 'posterior', 'zero' or 'prior', got {z_mode!r}")
        if not self.cfg.use_latent:
            return None, None, None
        A = batch["actions"]
        if z_mode == "zero":
            return A.new_zeros(len(A), self.cfg.latent_dim), None, None
        if z_mode == "prior":
            return torch.randn(len(A), self.cfg.latent_dim, device=A.device, dtype=A.dtype), None, None
        mu, logvar = self.cvae(batch["state"], A, batch["action_is_pad"])
        z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
        if self.training and self.cfg.z_dropout > 0:  # z dropout: these samples train with the deployment z = 0
            z = z.masked_fill(torch.rand(len(z), 1, device=z.device) < self.cfg.z_dropout, 0.0)  # (B, Z)
        return z, mu, logvar

    def sample_noise(self, n: int, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
        """eps ~ N(0, I) of shape (n, S, A), the flow's noise end (tau = 0): where sampling starts and what training
        interpolates from. Drawn from generator on its own device (from the global stream on device without one)
        and returned on device, so a seeded CPU generator gives the same chunk noise on any device."""
        shape = (n, self.cfg.chunk_size, self.cfg.action_dim)
        if generator is None:
            return torch.randn(shape, device=device)
        return torch.randn(shape, generator=generator, device=generator.device).to(device)

    @torch.no_grad()
    def sample_actions(self, batch: dict, eps=None, num_steps: int | None = None, z=None):
        """Deployment (§Stage 2): CVAE bypassed, z = 0; prefix K/V computed once; Euler from tau = 0 (noise) to 1.
        eps (B, S, A) is the starting noise (drawn here unless given); z (B, Z) replaces the zeros for analysis."""
        B, dev = len(batch["state"]), batch["state"].device
        if z is not None and not self.cfg.use_latent:
            raise ValueError("sample_actions: z given to a policy with use_latent=False (no z token)")
        if self.cfg.use_latent and z is None:
            z = torch.zeros(B, self.cfg.latent_dim, device=dev)
        eps = self.sample_noise(B, device=dev) if eps is None else eps
        prefix = self.encode_prefix(batch, z)
        return integrate(lambda A_tau, tau: self.velocity(prefix, A_tau, tau), eps.float(),
                         num_steps or self.cfg.num_steps, self.cfg.integrator)

    def encode_latent(self, batch: dict):
        """CVAE posterior (mu, logvar) (B, Z) for analysis."""
        if self.cvae is None:
            raise ValueError("encode_latent: this policy has use_latent=False (no CVAE)")
        return self.cvae(batch["state"], batch["actions"], batch["action_is_pad"])

    # -- checkpoints (Hugging Face layout)
    def save_pretrained(self, out_dir, stats: dict | None = None, train_config: dict | None = None):
        """config.json (XSVLAConfig + VLM config + train config), model.safetensors, stats.json, processor files,
        into out_dir (lfm.py writes it inside runtime.atomic_dir, so a cut save never leaves half a checkpoint)."""
        out = Path(out_dir)
        stats = self.stats if stats is None else stats
        if stats is not None:
            check_stats(stats, self.cfg)
        out.mkdir(parents=True, exist_ok=True)
        meta = {"xsvla": self.cfg.to_dict(), "vlm_config": self.vlm_config.to_dict(),
                "train_config": train_config or {}}
        (out / "config.json").write_text(json.dumps(meta, indent=2, default=str))
        save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}, out / "model.safetensors")
        if stats is not None:
            plain = {k: {s: torch.as_tensor(v).tolist() for s, v in d.items()} for k, d in stats.items()}
            (out / "stats.json").write_text(json.dumps(plain, indent=1))
        if self.processor is not None:
            self.processor.save_pretrained(out)

    @classmethod
    def from_pretrained(cls, ckpt_dir, device="cpu") -> "XSVLA":
        """Rebuild from config.json alone (no download); weights, stats and processor from the folder."""
        ckpt = Path(ckpt_dir)
        if not (ckpt / "config.json").exists():
            raise FileNotFoundError(f"{ckpt}: no config.json (expected a folder written by XSVLA.save_pretrained)")
        meta = json.loads((ckpt / "config.json").read_text())
        recorded, note = as_recorded(meta)
        if note:
            print(f"{ckpt}: {note}")
        cfg = XSVLAConfig.from_dict(recorded)
        vlm = SmolVLMForConditionalGeneration(SmolVLMConfig.from_dict(meta["vlm_config"]))
        processor = load_processor(ckpt) if (ckpt / "processor_config.json").exists() else None
        policy = cls(cfg, vlm, processor)
        policy.load_state_dict(load_file(ckpt / "model.safetensors"))
        if (ckpt / "stats.json").exists():
            policy.stats = json.loads((ckpt / "stats.json").read_text())
            check_stats(policy.stats, cfg)
        return policy.to(device)


def as_recorded(meta: dict) -> tuple[dict, str]:
    """config.json's "xsvla" with the actions executed per chunk it was written with, and a one-line note where that
    differs from its preset's default today (a paper checkpoint written while that was 50, the whole chunk, keeps
    50), else "". A config.json without the field executes its whole chunk, the rule it predates."""
    d, preset = dict(meta["xsvla"]), (meta.get("train_config") or {}).get("preset")
    default = PRESETS.get(preset, {}).get("n_action_steps", XSVLAConfig.n_action_steps)
    recorded = "n_action_steps" in d
    d.setdefault("n_action_steps", d.get("chunk_size", XSVLAConfig.chunk_size))
    if d["n_action_steps"] == default:
        return d, ""
    return d, (f"executes {d['n_action_steps']} actions per chunk, " +
               ("as its config.json records" if recorded else "its whole chunk (its config.json records none)") +
               (f"; the {preset} preset now executes {default}" if preset else f"; the default is now {default}") +
               " (sim_eval.py --n_action_steps N overrides it)")


def load_policy(path, device="cpu", want: dict | None = None) -> XSVLA:
    """The one policy loader: XSVLA.from_pretrained with the checks that turn a wrong folder into one clear message
    (no checkpoint, not loadable, config fields other than `want`, no normalisation stats for state and action)."""
    if not (Path(path) / "config.json").is_file():
        raise SystemExit(f"--ckpt {path}: no checkpoint there (expected a folder with config.json written by "
                         f"`python lfm.py`)")
    try:
        policy = XSVLA.from_pretrained(path, device=str(device))
    except Exception as e:
        raise SystemExit(f"--ckpt {path}: cannot load as an XS-VLA checkpoint ({type(e).__name__}: {e})")
    bad = {k: getattr(policy.cfg, k) for k, v in (want or {}).items() if getattr(policy.cfg, k) != v}
    if bad:
        raise SystemExit(f"--ckpt {path}: incompatible ({bad}; expected {want})")
    missing = [k for k in ("state", "action") if not any(n.endswith(k) for n in policy.stats or {})]
    if missing:
        raise SystemExit(f"--ckpt {path}: no normalisation stats for {missing} in the checkpoint (stats.json)")
    return policy


def check_stats(stats: dict, cfg: XSVLAConfig, state_key: str | None = None, action_key: str | None = None):
    """Normalisation stats keyed by feature name; state/action entries must have state_dim/action_dim values. The
    entries named `state_key` and `action_key` must be there, and are state and action whatever their names."""
    stats = stats or {}
    for key in (state_key, action_key):
        if key is not None and key not in stats:
            raise ValueError(f"no normalisation stats for {key!r} (have: {sorted(stats)})")
    for name, entry in stats.items():
        want = ("state_dim", cfg.state_dim) if name == state_key or name.endswith("state") else \
               ("action_dim", cfg.action_dim) if name == action_key or name.split(".")[-1] in ("action", "actions") \
               else None
        for stat, value in entry.items() if want else ():
            if stat == "count":  # a frame count (data.compute_stats, meta/stats.json), not a per-dim value
                continue
            n = torch.as_tensor(value).numel()
            if n != want[1]:
                raise ValueError(f"stats[{name!r}][{stat!r}] has {n} values, but {want[0]} = {want[1]}")


def load_csd_backbone(policy: XSVLA, csd_dir) -> dict:
    """App. A.1 Transfer: theta_VLM(0) <- theta_CSD for the vision tower, connector, embeddings and the retained text
    layers; the LM head and truncated layers are skipped. The policy takes the checkpoint's processor.
    -> {"copied": [names], "skipped": [(name, reason)], "policy_only": [policy names the checkpoint lacks]}."""
    meta_path = Path(csd_dir) / "config.json"
    model_type = json.loads(meta_path.read_text()).get("model_type") if meta_path.exists() else None
    if model_type != "smolvlm":  # checked first: from_pretrained on another config can allocate a huge default model
        raise ValueError(f"load_csd_backbone: {csd_dir} is not a SmolVLM checkpoint (config.json model_type "
                         f"{model_type!r}, expected 'smolvlm': a csd.ckpt/ written by csd.py)")
    csd = SmolVLMForConditionalGeneration.from_pretrained(csd_dir, dtype=torch.float32)
    own = policy.vlm.state_dict()
    copied, skipped, plan = [], [], []
    n = policy.cfg.num_vlm_layers
    for name, tensor in csd.state_dict().items():
        parts = name.split(".")
        if name.startswith("lm_head."):
            skipped.append((name, "LM head discarded (App. A.1)"))
        elif parts[1:3] == ["text_model", "layers"] and int(parts[3]) >= n:
            skipped.append((name, f"text layer beyond num_vlm_layers={n} (truncated)"))
        elif name.removeprefix("model.") not in own:
            skipped.append((name, "no counterpart in the policy"))
        elif own[name.removeprefix("model.")].shape != tensor.shape:
            raise ValueError(f"load_csd_backbone: {name} has shape {tuple(tensor.shape)} in {csd_dir}, the policy "
                             f"expects {tuple(own[name.removeprefix('model.')].shape)}")
        else:
            plan.append((name.removeprefix("model."), tensor))
    with torch.no_grad():
        for target, tensor in plan:
            own[target].copy_(tensor)
            copied.append("vlm." + target)
    policy.processor = load_processor(csd_dir)
    have = set(copied)
    return {"copied": copied, "skipped": skipped,
            "policy_only": [k for k in policy.state_dict() if k not in have]}


def format_transfer_report(report: dict, source: str) -> str:
    """load_csd_backbone's report in a few lines: what was copied from `source`, what was not, and why."""
    lines = [f"transfer report ({source} -> policy VLM): copied {len(report['copied'])} tensors, "
             f"skipped {len(report['skipped'])}"]
    by_reason: dict[str, list[str]] = {}
    for name, reason in report["skipped"]:
        by_reason.setdefault(str(reason), []).append(name)
    groups = [(f"skipped ({reason})", names) for reason, names in by_reason.items()]
    groups += [(k, list(v)) for k, v in report.items() if k not in ("copied", "skipped")]
    lines += [f"  {what}: {len(names)}: {', '.join(map(str, names[:3]))}{' ...' if len(names) > 3 else ''}"
              for what, names in groups]
    return "\n".join(lines)
