"""Per-dimension min/max normalization, the part of every checkpoint that maps raw units to the network's.

Fitted on the training episodes only (:func:`bikc_lite.datasets.fit_normalizer`) and saved
in ``policy.json``; loading a policy needs only this module, not the datasets.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch


class Normalizer:
    """Per-dimension min/max normalization to [-1, 1] (Diffusion Policy convention).

    y = (x - c) * s with c = (max + min) / 2 and s = 2 / (max - min), so min -> -1 and
    max -> +1; a dimension whose range is below ``eps`` gets s = 1 (y = x - c, 0 on the
    training data). Inverse: x = y / s + c. Works on NumPy arrays and torch tensors whose
    last axis is the feature axis.
    """

    def __init__(self, stats: dict[str, dict[str, np.ndarray]] | None = None, eps: float = 1e-6):
        self.eps = float(eps)
        self.stats: dict[str, dict[str, np.ndarray]] = {}
        for key, st in (stats or {}).items():
            lo, hi = np.asarray(st["min"], dtype=np.float64), np.asarray(st["max"], dtype=np.float64)
            if lo.shape != hi.shape or lo.ndim != 1:
                raise ValueError(f"Normalizer stats for {key!r}: min {lo.shape} and max {hi.shape} must be equal 1-D shapes")
            if np.any(hi < lo):
                raise ValueError(f"Normalizer stats for {key!r}: max < min in some dimension")
            self.stats[key] = {"min": lo, "max": hi}

    @classmethod
    def fit(cls, data: dict[str, Sequence[np.ndarray] | np.ndarray], eps: float = 1e-6) -> "Normalizer":
        """Fit min/max per key over arrays ``(N, D)`` (or a list of ``(T_i, D)`` arrays)."""
        stats = {}
        for key, arrays in data.items():
            arrays = [arrays] if isinstance(arrays, np.ndarray) else list(arrays)
            if not arrays:
                raise ValueError(f"Normalizer.fit: no data for {key!r}")
            x = np.concatenate([np.asarray(a, dtype=np.float64).reshape(len(a), -1) for a in arrays])
            if not np.all(np.isfinite(x)):
                raise ValueError(f"Normalizer.fit: {key!r} contains NaN or inf")
            stats[key] = {"min": x.min(0), "max": x.max(0)}
        return cls(stats, eps)

    def _params(self, key: str):
        if key not in self.stats:
            raise KeyError(f"Normalizer has no statistics for {key!r}; it has {sorted(self.stats)}")
        lo, hi = self.stats[key]["min"], self.stats[key]["max"]
        rng = hi - lo
        scale = np.where(rng < self.eps, 1.0, 2.0 / np.where(rng < self.eps, 1.0, rng))
        return (hi + lo) / 2.0, scale

    def _apply(self, key, x, inverse: bool):
        center, scale = self._params(key)
        if x.shape[-1] != center.shape[0]:
            raise ValueError(f"Normalizer[{key!r}] expects last dimension {center.shape[0]}, got shape {tuple(x.shape)}")
        if isinstance(x, torch.Tensor):
            c = torch.as_tensor(center, dtype=x.dtype, device=x.device)
            s = torch.as_tensor(scale, dtype=x.dtype, device=x.device)
        else:
            x = np.asarray(x, dtype=np.float64)
            c, s = center, scale
        return x / s + c if inverse else (x - c) * s

    def normalize(self, key: str, x):
        """Map raw values of ``key`` (``(..., D)``) to the normalized space."""
        return self._apply(key, x, inverse=False)

    def unnormalize(self, key: str, y):
        """Inverse of :meth:`normalize`."""
        return self._apply(key, y, inverse=True)

    def keys(self) -> list[str]:
        return list(self.stats)

    def state_dict(self) -> dict:
        """JSON-ready statistics, stored inside checkpoints."""
        return {"eps": self.eps, "stats": {k: {"min": v["min"].tolist(), "max": v["max"].tolist()}
                                           for k, v in self.stats.items()}}

    @classmethod
    def from_state_dict(cls, state: dict) -> "Normalizer":
        if "stats" not in state:
            raise ValueError("not a Normalizer state: missing 'stats'")
        return cls(state["stats"], state.get("eps", 1e-6))

    def save(self, path) -> Path:
        """Write the statistics as JSON, atomically."""
        from .utils import write_json
        return write_json(path, {"normalizer": self.state_dict()})

    @classmethod
    def load(cls, path) -> "Normalizer":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"normalizer file {path} does not exist")
        with open(path) as f:
            obj = json.load(f)
        if "normalizer" not in obj:
            raise ValueError(f"{path} holds no 'normalizer' entry")
        return cls.from_state_dict(obj["normalizer"])

    def same_as(self, other: "Normalizer") -> bool:
        """True when ``other`` holds the same keys and (to float tolerance) the same statistics."""
        if sorted(self.keys()) != sorted(other.keys()):
            return False
        return all(np.allclose(self.stats[k][m], other.stats[k][m]) for k in self.keys() for m in ("min", "max"))
