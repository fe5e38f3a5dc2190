"""The keypose predictor g_w(o_t, k_j) -> k_{j+1} (paper Sec. 4.1, eq. keypose_loss).

Memory tokens: the observation (state: one linear map split into ``state_tokens`` tokens;
image: ResNet feature-map cells projected to d plus a 2-D sine position embedding), one
token of the current joints and one of the last keypose, each plus a type embedding
(0 observation, 1 joints, 2 last keypose). One learned query attends to them through
``predictor_layers`` pre-norm transformer decoder layers; LayerNorm -> Linear(d, 14) gives
the next keypose (normalized joints). Trained with the mean squared error.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..aloha import QPOS_DIM
from .encoders import ObsSpec, observation_token_layers, observation_tokens


class DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer that keeps its cross-attention weights.

    q <- q + SelfAttn(LN(q)); q <- q + CrossAttn(LN(q), mem); q <- q + FFN(LN(q)).
    """

    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.n1, self.n2, self.n3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, mem: torch.Tensor):
        """q ``(B, Q, d)``, mem ``(B, M, d)`` -> (q ``(B, Q, d)``, cross-attention ``(B, Q, M)`` averaged over heads)."""
        h = self.n1(q)
        q = q + self.drop(self.self_attn(h, h, h, need_weights=False)[0])
        out, w = self.cross_attn(self.n2(q), mem, mem, need_weights=True)
        q = q + self.drop(out)
        q = q + self.drop(self.ffn(self.n3(q)))
        return q, w


class KeyposePredictor(nn.Module):
    """g_w(o_t, k_j) -> k_{j+1}, normalized 14-D keyposes (see the module doc)."""

    TYPES = ("observation", "joints", "last keypose")

    def __init__(self, spec: ObsSpec, cfg):
        super().__init__()
        d = cfg.predictor_dim
        self.spec, self.cfg = spec, cfg
        trunk, proj = observation_token_layers(spec, cfg, d)
        if trunk is not None:
            self.trunk = trunk
        self.obs_tokens = proj
        self.qpos_token = nn.Linear(QPOS_DIM, d)
        self.keypose_token = nn.Linear(QPOS_DIM, d)
        self.type_emb = nn.Embedding(3, d)
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.layers = nn.ModuleList([DecoderLayer(d, cfg.predictor_heads, cfg.predictor_ffn, cfg.predictor_dropout)
                                     for _ in range(cfg.predictor_layers)])
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, QPOS_DIM))

    def memory(self, obs: dict, last_keypose: torch.Tensor) -> torch.Tensor:
        """Memory tokens ``(B, M, d)``: observation tokens, then joints, then last keypose.

        obs: current-step dict (``qpos (B, 14)``, ``object_poses (B, D)`` or images ``(B, 3, H, W)``);
        last_keypose: ``(B, 14)`` normalized.
        """
        tok = observation_tokens(self.spec, getattr(self, "trunk", None), self.obs_tokens, obs,
                                 self.cfg.predictor_dim)
        tok = tok + self.type_emb.weight[0]
        q = (self.qpos_token(obs["qpos"]) + self.type_emb.weight[1]).unsqueeze(1)
        k = (self.keypose_token(last_keypose) + self.type_emb.weight[2]).unsqueeze(1)
        return torch.cat([tok, q, k], dim=1)

    def forward(self, obs: dict, last_keypose: torch.Tensor, *, return_attention: bool = False):
        """The next keypose ``(B, 14)`` [and the query's attention ``(B, layers, M)``]."""
        mem = self.memory(obs, last_keypose)
        q = self.query.expand(mem.shape[0], -1, -1)
        weights = []
        for layer in self.layers:
            q, w = layer(q, mem)
            weights.append(w[:, 0])
        out = self.head(q[:, 0])
        return (out, torch.stack(weights, dim=1)) if return_attention else out

    def loss(self, batch: dict) -> torch.Tensor:
        """Mean squared error to the normalized next keypose (eq. keypose_loss, mean over elements)."""
        return F.mse_loss(self(batch["obs"], batch["last_keypose"]), batch["target_keypose"])
