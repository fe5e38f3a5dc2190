"""The keypose predictor g_w(o_t, k_j) -> k_{j+1} (paper Sec. 4.1, eq. keypose_loss).

Memory tokens: the observation (state: one linear map split into ``state_tokens`` tokens;
image: ResNet feature-map cells projected to d plus a 2-D sine position embedding), one
token of the current joints and one of the last keypose, each plus a type embedding
(0 observation, 1 joints, 2 last keypose). One learned query attends to them through
``predictor_layers`` pre-norm transformer decoder layers into a feature h (d).

The head (``policy.predictor_head``) turns h into the next keypose (normalized joints):

- ``mse``: LayerNorm -> Linear(d, 14), trained with the mean squared error (the paper's eq.
  keypose_loss). Its answer is the conditional mean: with two demonstrated orders, a target
  between them that neither order passes through.
- ``bins``: K keypose bins (k-means centres of the training targets) plus a per-bin offset,
  after Behavior Transformers: cross-entropy on the nearest bin, squared error of the offset on
  that bin only (``policy.predictor_offsets``: one linear map of h per bin, or one MLP of h and the
  bin shared by all bins, so that every sample teaches every bin how the object moves a keypose); at inference a bin is drawn from the softmax ('sample') or the most probable
  one taken ('mode'), and its centre plus offset is the target.
- ``consistency``: a consistency model over the 14-D keypose conditioned on h, trained with
  consistency training (:func:`bikc_lite.consistency.ct_loss`, the paper's CT without the
  denoising term) and sampled with one call from sigma_max z ('mode': z = 0), after the BiKC
  authors' follow-up, which replaced the regressor by a consistency-trained keypose model.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .. import consistency as cm
from ..aloha import QPOS_DIM
from ..nets import SinusoidalEmbedding
from .encoders import ObsSpec, observation_token_layers, observation_tokens

PREDICTOR_HEADS = ("mse", "bins", "consistency")
"""Valid ``policy.predictor_head`` values (see the module doc)."""
KEYPOSE_SAMPLING = ("sample", "mode")
"""How a modal head picks the next keypose: drawn from its distribution, or its most probable answer."""


def check_keypose_sampling(value) -> str:
    """A valid keypose sampling choice: 'sample' or 'mode'."""
    if value not in KEYPOSE_SAMPLING:
        raise ValueError(f"keypose sampling must be one of {', '.join(KEYPOSE_SAMPLING)}; got {value!r}")
    return value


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

    def __init__(self, spec: ObsSpec, cfg, consistency_cfg=None):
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
        self.head_kind = getattr(cfg, "predictor_head", "mse")
        if self.head_kind == "mse":
            self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, QPOS_DIM))
        elif self.head_kind == "bins":
            # NOTE(bikc): policy.predictor_head = 'bins' or 'consistency' replaces the paper's MSE keypose regressor by a head that can represent several next keyposes (beyond the paper).
            self.head = BinsHead(d, cfg.predictor_bins, cfg.predictor_offset_weight,
                                 getattr(cfg, "predictor_offsets", "linear"), cfg.predictor_head_width)
        elif self.head_kind == "consistency":
            if consistency_cfg is None:
                from ..config import ConsistencyConfig

                consistency_cfg = ConsistencyConfig()
            self.head = ConsistencyHead(d, cfg.predictor_head_width, consistency_cfg)
        else:
            raise ValueError(f"policy.predictor_head must be one of {', '.join(PREDICTOR_HEADS)}, got {self.head_kind!r}")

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

    def features(self, obs: dict, last_keypose: torch.Tensor):
        """The query after the decoder layers, h ``(B, d)``, and its attention ``(B, layers, M)``."""
        mem = self.memory(obs, last_keypose)
        q = self.query.expand(mem.shape[0], -1, -1)
        weights = []
        for layer in self.layers:
            q, w = layer(q, mem)
            weights.append(w[:, 0])
        return q[:, 0], torch.stack(weights, dim=1)

    def forward(self, obs: dict, last_keypose: torch.Tensor, *, return_attention: bool = False,
                sampling: str = "sample", rng: torch.Generator | None = None):
        """The next keypose ``(B, 14)`` [and the query's attention ``(B, layers, M)``].

        ``sampling`` ('sample' or 'mode') and ``rng`` (a torch generator; None: the global one) matter
        for the modal heads only; the ``mse`` head is deterministic.
        """
        h, att = self.features(obs, last_keypose)
        if self.head_kind == "mse":
            out = self.head(h)
        else:
            if sampling not in KEYPOSE_SAMPLING:
                raise ValueError(f"keypose sampling must be one of {', '.join(KEYPOSE_SAMPLING)}, got {sampling!r}")
            out = self.head.predict(h, sampling, rng)
        return (out, att) if return_attention else out

    def loss(self, batch: dict, step: int = 0, total_steps: int = 1) -> torch.Tensor:
        """The head's training loss on a T_keypose batch: the mean squared error to the normalized next
        keypose (eq. keypose_loss, mean over elements) for ``mse``; the bins' or the consistency loss
        otherwise (``step`` of ``total_steps`` drives the consistency curriculum)."""
        if self.head_kind == "mse":
            return F.mse_loss(self(batch["obs"], batch["last_keypose"]), batch["target_keypose"])
        h, _ = self.features(batch["obs"], batch["last_keypose"])
        return self.head.loss(h, batch["target_keypose"], step, total_steps)

    def prepare(self, keypose_set, seed: int = 0) -> dict:
        """Fit what the head needs from the training set before training (the bins' k-means centres);
        returns what was fitted, for train.json ({} for the other heads)."""
        if self.head_kind != "bins":
            return {}
        return self.head.fit_centers(training_targets(keypose_set), seed)


def training_targets(keypose_set) -> torch.Tensor:
    """The distinct next keyposes of a :class:`~bikc_lite.datasets.KeyposeDataset`, normalized, ``(N, 14)``:
    k_1..k_M of every episode (each counted once, however many steps lead to it)."""
    out = []
    for e, ep in enumerate(keypose_set.episodes):
        start = keypose_set.episode_start(e)
        for j in range(len(ep.keyposes) - 1):
            out.append(keypose_set[start + int(ep.keyposes[j])]["target_keypose"])
    if not out:
        raise ValueError("the keypose training set has no target keypose to fit the bins to")
    return torch.stack(out).float()


def kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 100) -> np.ndarray:
    """Lloyd's k-means of the rows of ``x`` ``(N, D)`` into ``k`` centres ``(k, D)``, k-means++ seeding
    from ``np.random.default_rng(seed)``. An empty cluster is re-seeded at the point farthest from its
    centre. With fewer distinct rows than ``k``, a ValueError."""
    x = np.asarray(x, dtype=np.float64)
    if len(np.unique(x, axis=0)) < k:
        raise ValueError(f"{k} keypose bins need at least {k} distinct training keyposes, got "
                         f"{len(np.unique(x, axis=0))}; lower policy.predictor_bins")
    rng = np.random.default_rng(seed)
    centers = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - np.asarray(centers)[None]) ** 2).sum(-1), axis=1)
        centers.append(x[rng.choice(len(x), p=d2 / d2.sum())])
    c = np.asarray(centers)
    for _ in range(iters):
        d2 = ((x[:, None] - c[None]) ** 2).sum(-1)
        lab = d2.argmin(1)
        new = c.copy()
        for j in range(k):
            members = x[lab == j]
            if len(members):
                new[j] = members.mean(0)
            else:
                new[j] = x[d2[np.arange(len(x)), lab].argmax()]
        if np.allclose(new, c):
            break
        c = new
    return c


class BinsHead(nn.Module):
    """K keypose bins plus per-bin offsets (see the module doc): logits ``(B, K)`` and offsets ``(B, K, 14)`` from h."""

    def __init__(self, d: int, bins: int, offset_weight: float, offsets: str = "linear", width: int = 256):
        super().__init__()
        self.k, self.offset_weight, self.offset_kind = int(bins), float(offset_weight), offsets
        self.register_buffer("centers", torch.zeros(self.k, QPOS_DIM))
        self.norm = nn.LayerNorm(d)
        self.logits = nn.Linear(d, self.k)
        if offsets == "linear":  # one linear map of h per bin (Behavior Transformers)
            self.offsets = nn.Linear(d, self.k * QPOS_DIM)
        else:  # 'conditioned': one MLP of [h, one-hot bin] shared by every bin
            self.offsets = nn.Sequential(nn.Linear(d + self.k, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                         nn.Linear(width, QPOS_DIM))

    def fit_centers(self, targets: torch.Tensor, seed: int) -> dict:
        c = kmeans(targets.double().numpy(), self.k, seed)
        self.centers.copy_(torch.as_tensor(c, dtype=self.centers.dtype))
        lab = self.nearest(targets.to(self.centers.dtype))
        return {"bins": self.k, "targets": int(len(targets)),
                "targets_per_bin": np.bincount(lab.numpy(), minlength=self.k).tolist()}

    def nearest(self, target: torch.Tensor) -> torch.Tensor:
        """The index of the centre nearest to each target ``(B, 14)`` -> ``(B,)``."""
        return torch.cdist(target, self.centers.to(target.dtype)).argmin(dim=1)

    def parts(self, h: torch.Tensor):
        """Logits ``(B, K)`` and every bin's offset ``(B, K, 14)``."""
        h = self.norm(h)
        if self.offset_kind == "linear":
            return self.logits(h), self.offsets(h).view(h.shape[0], self.k, QPOS_DIM)
        b = h.shape[0]
        onehot = torch.eye(self.k, dtype=h.dtype, device=h.device).expand(b, -1, -1)
        both = torch.cat([h[:, None].expand(-1, self.k, -1), onehot], dim=-1)
        return self.logits(h), self.offsets(both)

    def loss(self, h, target, step=0, total_steps=1):
        if not bool((self.centers != 0).any()):
            raise RuntimeError("the bins head has no bin centres yet: call KeyposePredictor.prepare(keypose_set) "
                               "on the training set before training it (train does)")
        logits, offsets = self.parts(h)
        lab = self.nearest(target)
        ce = F.cross_entropy(logits, lab)
        chosen = offsets[torch.arange(len(lab)), lab]
        off = F.mse_loss(chosen, target - self.centers[lab])
        return ce + self.offset_weight * off

    def probabilities(self, h: torch.Tensor) -> torch.Tensor:
        """The bins' probabilities ``(B, K)``."""
        return self.parts(h)[0].softmax(dim=1)

    def predict(self, h, sampling="sample", rng=None):
        logits, offsets = self.parts(h)
        u = torch.rand(h.shape[0], generator=rng).to(h.device) if sampling == "sample" else None
        return bins_keypose(logits, offsets, self.centers, u)


def bins_keypose(logits: torch.Tensor, offsets: torch.Tensor, centers: torch.Tensor,
                 u: torch.Tensor | None = None) -> torch.Tensor:
    """The bins head's keypose ``(B, 14)``: bin k, then ``centers[k] + offsets[:, k]``.

    logits ``(B, K)``, offsets ``(B, K, 14)``, centers ``(K, 14)``. With uniform draws ``u`` ``(B,)`` in
    [0, 1) the bin is drawn from softmax(logits) by inverting its cumulative sum (the first k whose
    cumulative probability exceeds u); with ``u`` None the most probable bin is taken.
    """
    if u is None:
        k = logits.argmax(dim=1)
    else:
        cdf = logits.float().softmax(dim=1).cumsum(dim=1)
        k = (cdf <= u.float()[:, None]).sum(dim=1).clamp(max=logits.shape[1] - 1)
    rows = torch.arange(len(k), device=logits.device)
    return centers[k] + offsets[rows, k]


class KeyposeDenoiser(nn.Module):
    """F(c_in x, noise, h) of the consistency head: an MLP over the noisy keypose ``(B, 1, 14)``, a sine
    embedding of the noise level and LayerNorm(h)."""

    def __init__(self, d: int, width: int):
        super().__init__()
        self.emb = SinusoidalEmbedding(64)
        self.norm = nn.LayerNorm(d)
        self.net = nn.Sequential(nn.Linear(QPOS_DIM + 64 + d, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, width), nn.SiLU(), nn.Linear(width, QPOS_DIM))

    def forward(self, x, noise, h):
        z = torch.cat([x.reshape(x.shape[0], -1), self.emb(noise).to(x.dtype), self.norm(h)], dim=1)
        return self.net(z).view_as(x)


class ConsistencyHead(nn.Module):
    """A consistency model over the next keypose conditioned on h (see the module doc)."""

    def __init__(self, d: int, width: int, consistency_cfg):
        super().__init__()
        # NOTE(bikc): the consistency keypose head is trained with the paper's CT loss without the generator's denoising term, whose pull toward the mean would merge the orders.
        self.cfg = dataclasses.replace(consistency_cfg, training="ct", denoise_weight=0.0, denoise_decay=None,
                                       denoise_max_sigma=None)
        self.net = KeyposeDenoiser(d, width)

    def loss(self, h, target, step=0, total_steps=1):
        return cm.ct_loss(self.net, target.unsqueeze(1), h, step, total_steps, self.cfg)[0]

    def predict(self, h, sampling="sample", rng=None):
        shape = (h.shape[0], 1, QPOS_DIM)
        if sampling == "mode":
            x = torch.zeros(shape, device=h.device)
            out = cm.denoise(self.net, x, torch.full((shape[0],), self.cfg.sigma_max, device=h.device), h, self.cfg)
            return out[:, 0].clamp(-1.0, 1.0)
        return cm.sample_onestep(self.net, shape, h, self.cfg, rng=rng, device=h.device, clip=True)[:, 0]
