"""One demonstration in memory with its merged keyposes (:class:`StagedEpisode`), the unit the
datasets of :mod:`bikc_lite.datasets` are built from, and the check of a keypose sequence."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .aloha import ARM_JOINTS, MAX_JOINT_ABS
from .keyposes import check_joint_arrays


@dataclass
class StagedEpisode:
    """One demonstration in memory with its merged keyposes (stages), the part the datasets use."""

    qpos: np.ndarray
    """``(T, 14)`` joint positions q_t (the keyposes are rows of it)."""
    action: np.ndarray
    """``(T, 14)`` actions a_t."""
    keyposes: np.ndarray
    """``(M+1,)`` merged keypose steps, t_0 = 0 < ... < t_M = T-1."""
    obs: dict = field(default_factory=dict)
    """Extra observation arrays by name, each ``(T, ...)``: 'qvel', 'object_poses', 'images/<camera>'."""
    name: str = ""
    """Where it came from (file name), for error messages."""
    keypose_config: dict | None = None
    """The keypose settings that found :attr:`keyposes` (None: unknown)."""
    keypose_source: str = "given"
    """'stored' (read from the file), 'computed' (found while loading) or 'given'."""
    attrs: dict = field(default_factory=dict)
    """What the file records of how it was made: its ``seed`` and, for two-order demos, its ``order``."""

    def __post_init__(self):
        try:
            self.qpos, self.action = check_joint_arrays(self.qpos, self.action, min_steps=1)
        except ValueError as exc:
            raise ValueError(f"episode {self.name!r}: {exc}") from None
        worst = float(np.abs(self.qpos[:, list(ARM_JOINTS)]).max())
        if worst > MAX_JOINT_ABS:
            raise ValueError(f"episode {self.name!r}: an arm joint reaches {worst:.3g} rad (more than "
                             f"{MAX_JOINT_ABS:g}): the physics exploded while it was recorded; remove it")
        T = len(self.qpos)
        for key, arr in self.obs.items():
            if len(arr) != T:
                raise ValueError(f"episode {self.name!r}: observation {key!r} has {len(arr)} steps, qpos has {T}")
        self.keyposes = check_keyposes(self.keyposes, T, self.name)

    @property
    def length(self) -> int:
        return len(self.qpos)

    def observation(self, key: str) -> np.ndarray:
        """The ``(T, ...)`` array of observation ``key`` ('qpos' or a key of :attr:`obs`)."""
        if key == "qpos":
            return self.qpos
        if key not in self.obs:
            raise KeyError(f"episode {self.name!r} has no observation {key!r}; it has: qpos, {', '.join(self.obs) or '-'}")
        return self.obs[key]


def check_keyposes(keyposes, length: int, name: str = "") -> np.ndarray:
    """Validate merged keypose steps: ints, strictly increasing, first 0, last T-1, at least 2."""
    k = np.asarray(keyposes)
    where = f"episode {name!r}: " if name else ""
    if k.ndim != 1 or k.size < 2:
        raise ValueError(f"{where}keyposes must be a 1-D array of at least 2 steps (0 and T-1), got shape {k.shape}")
    if not np.issubdtype(k.dtype, np.integer):
        if not np.all(k == np.round(k)):
            raise ValueError(f"{where}keyposes must be integer steps, got {k.tolist()}")
        k = k.astype(np.int64)
    k = k.astype(np.int64)
    if np.any(np.diff(k) <= 0):
        raise ValueError(f"{where}keyposes must be strictly increasing, got {k.tolist()}")
    if k[0] != 0 or k[-1] != length - 1:
        raise ValueError(f"{where}keyposes must start at 0 and end at T-1 = {length - 1}, got {k.tolist()}")
    return k
