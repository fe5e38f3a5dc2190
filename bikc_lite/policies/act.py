"""ACT, the paper's fourth baseline: Action Chunking with Transformers (Zhao et al. 2023).

A conditional VAE over action chunks of ``k = act.chunk_size`` steps:

- **style encoder** (training only): a transformer encoder over the tokens
  ``[CLS, joints, a_t, ..., a_{t+k-1}]`` (fixed 1-D sine positions, padded actions masked);
  the CLS output gives ``(mu, log sigma^2)`` of the style variable ``z`` (``latent_dim``).
- **policy**: a transformer encoder over ``[z, joints, observation tokens]`` (state: the state
  projected into ``policy.state_tokens`` tokens; image: ResNet feature-map cells with 2-D sine
  positions, the memory of the keypose predictor), and a transformer decoder whose ``k``
  learned queries each read out one future action.
- **loss**: L1 on the non-padded actions + ``beta`` KL(q(z | a, q) || N(0, I)).
- **inference**: ``z = 0`` (the prior's mean); chunks are executed with temporal ensembling
  (:class:`TemporalEnsemble`, used by every execution loop) or open-loop.

Differences from the original implementation, none of which the BiKC paper specifies: the
decoder's queries are its input and positions are added once to the input tokens (torch's
layers), not DETR's zero input with queries and positions added at every layer; actions are min-max normalized like the other policies'
(ACT standardizes them); the image trunk is this project's GroupNorm ResNet, trained from scratch.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..aloha import QPOS_DIM
from .encoders import ObsSpec, observation_token_layers, observation_tokens


def sine_positions_1d(n: int, d: int) -> torch.Tensor:
    """Fixed sinusoidal positions ``(n, d)``: sin / cos of pos / 10000^(2i/d) (Vaswani et al. 2017)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(-math.log(10000.0) * torch.arange(0, d, 2, dtype=torch.float32) / d)
    out = torch.zeros(n, d)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq[: d // 2])
    return out


def kl_to_standard_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, diag exp(logvar)) || N(0, I)) per sample ``(B,)``.

    = -1/2 sum_i (1 + logvar_i - mu_i^2 - exp(logvar_i)), summed over the latent dimensions.
    """
    return -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(dim=-1)


def ensemble_actions(predictions: np.ndarray, m: float) -> np.ndarray:
    """ACT's temporal ensembling of the predictions for one step.

    ``predictions`` ``(n, D)``: the actions that the n chunks still covering this step give for
    it, oldest first. Returns sum_i w_i a_i / sum_i w_i with w_i = exp(-m i), i = 0 the oldest
    (so m > 0 favours older predictions, as in ACT).
    """
    p = np.asarray(predictions, dtype=np.float64)
    if p.ndim != 2 or len(p) == 0:
        raise ValueError(f"predictions must be (n >= 1, D), got shape {p.shape}")
    w = np.exp(-m * np.arange(len(p)))
    return (w[:, None] * p).sum(0) / w.sum()


class TemporalEnsemble:
    """ACT's temporal ensembling over time: the chunks received so far, each with the step it
    starts at, and the action of a step from all of them that still cover it (:func:`ensemble_actions`).
    The one implementation both execution loops use (the paused :class:`~bikc_lite.policies.policy.Policy`
    and the real-time :class:`~bikc_lite.realtime.RealTimePolicy`)."""

    def __init__(self, m: float):
        self.m = float(m)
        self.chunks: list[tuple[int, np.ndarray]] = []

    def add(self, start: int, chunk: np.ndarray) -> None:
        """A chunk whose first action is for step ``start`` (added in the order the chunks arrive)."""
        self.chunks.append((int(start), chunk))

    def action(self, t: int) -> np.ndarray | None:
        """The ensembled action for step ``t`` (chunks that end before ``t`` are dropped), or None when
        no chunk covers ``t``."""
        self.chunks = [(s, c) for s, c in self.chunks if s + len(c) > t]
        if not self.chunks:
            return None
        return ensemble_actions(np.stack([c[t - s] for s, c in self.chunks]), self.m)


class ACTModel(nn.Module):
    """ACT's CVAE for normalized chunks ``(B, k, 14)`` given one observation (see the module doc).

    Shares the trajectory generators' interface: :meth:`loss` ``(batch, step, total_steps)`` ->
    (loss, info) and :meth:`sample` ``(obs, target_keypose=None)`` -> ``(B, k, 14)`` in [-1, 1];
    observation dicts hold an ``H_o`` history ``(B, H_o, ...)`` of which ACT reads the last step.
    """

    uses_keypose = False

    def __init__(self, spec: ObsSpec, policy_cfg, cfg):
        super().__init__()
        d, k = cfg.hidden, cfg.chunk_size
        self.spec, self.cfg, self.horizon = spec, cfg, int(k)
        self.open_loop_steps = int(k)
        """Actions executed per query when not ensembling: the whole chunk."""
        self.calls = 0

        def encoder(layers):
            layer = nn.TransformerEncoderLayer(d, cfg.heads, cfg.ffn, cfg.dropout, batch_first=True)
            return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)

        # style encoder q(z | joints, actions)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.style_qpos = nn.Linear(QPOS_DIM, d)
        self.style_action = nn.Linear(QPOS_DIM, d)
        self.register_buffer("style_pos", sine_positions_1d(k + 2, d)[None], persistent=False)
        self.style_encoder = encoder(cfg.enc_layers)
        self.to_latent = nn.Linear(d, 2 * cfg.latent_dim)
        # policy: encoder over [z, joints, observation tokens], decoder with k queries
        trunk, proj = observation_token_layers(spec, policy_cfg, d)
        if trunk is not None:
            self.trunk = trunk
        self.obs_tokens = proj
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.qpos_in = nn.Linear(QPOS_DIM, d)
        n_state = policy_cfg.state_tokens if spec.mode == "state" else 0
        self.token_pos = nn.Parameter(torch.zeros(1, 2 + n_state, d))
        """Learned positions of the z and joints tokens (and of the state tokens; image cells carry 2-D sine positions)."""
        self.encoder = encoder(cfg.enc_layers)
        # NOTE(bikc): ACT's queries are the decoder's input and positions are added once at the input (torch's layers); ACT/DETR add them at every layer.
        dec = nn.TransformerDecoderLayer(d, cfg.heads, cfg.ffn, cfg.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec, cfg.dec_layers)
        self.queries = nn.Parameter(torch.randn(1, k, d) * 0.02)
        self.head = nn.Linear(d, QPOS_DIM)
        self._d = d

    def encode_style(self, qpos: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor | None = None):
        """``(mu, logvar)`` ``(B, latent_dim)`` of q(z | joints ``(B, 14)``, chunk ``(B, k, 14)``)."""
        b = qpos.shape[0]
        tok = torch.cat([self.cls.expand(b, -1, -1), self.style_qpos(qpos)[:, None], self.style_action(actions)], 1)
        mask = None
        if is_pad is not None:
            mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=qpos.device), is_pad.bool()], 1)
        out = self.style_encoder(tok + self.style_pos, src_key_padding_mask=mask)
        mu, logvar = self.to_latent(out[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def forward(self, obs: dict, z: torch.Tensor) -> torch.Tensor:
        """Chunk ``(B, k, 14)`` (normalized, unclamped) from a current-step observation dict and ``z``."""
        tok = observation_tokens(self.spec, getattr(self, "trunk", None), self.obs_tokens, obs, self._d)
        head = torch.stack([self.latent_in(z), self.qpos_in(obs["qpos"])], 1)
        n = self.token_pos.shape[1]
        mem = torch.cat([head, tok], 1)
        mem = torch.cat([mem[:, :n] + self.token_pos, mem[:, n:]], 1)
        mem = self.encoder(mem)
        out = self.decoder(self.queries.expand(mem.shape[0], -1, -1), mem)
        return self.head(out)

    @staticmethod
    def _current(obs: dict) -> dict:
        return {key: v[:, -1] for key, v in obs.items()}

    def loss(self, batch: dict, step: int = 0, total_steps: int = 1, rng: torch.Generator | None = None):
        """L1 over the non-padded actions + beta * mean KL; info ``{'l1', 'kl'}`` (floats)."""
        obs = self._current(batch["obs"])
        actions, pad = batch["action"], batch.get("action_is_pad")
        mu, logvar = self.encode_style(obs["qpos"], actions, pad)
        eps = torch.randn(mu.shape, generator=rng, device=mu.device) if rng is not None else torch.randn_like(mu)
        z = mu + (0.5 * logvar).exp() * eps
        err = F.l1_loss(self(obs, z), actions, reduction="none")
        if pad is not None:
            keep = (~pad.bool()).unsqueeze(-1).to(err.dtype)
            l1 = (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp_min(1)
        else:
            l1 = err.mean()
        kl = kl_to_standard_normal(mu, logvar).mean()
        return l1 + self.cfg.kl_weight * kl, {"l1": l1.item(), "kl": kl.item()}

    @torch.no_grad()
    def sample(self, obs: dict, target_keypose: torch.Tensor | None = None, *,
               rng: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """One chunk per batch element at z = 0, ``(B, k, 14)`` clamped to [-1, 1] (one network call)."""
        self.calls += 1
        cur = self._current(obs)
        z = torch.zeros(cur["qpos"].shape[0], self.cfg.latent_dim, device=cur["qpos"].device)
        return self(cur, z).clamp(-1, 1)


def build_act(spec: ObsSpec, preset) -> ACTModel:
    """A freshly initialized ACT for ``spec`` with ``preset.act`` sizes (observation tokens as ``preset.policy``)."""
    return ACTModel(spec, preset.policy, preset.act)
