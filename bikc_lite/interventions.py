"""Keypose interventions: what a BiKC policy does when it is given another target keypose.

The paper's claim is that conditioning the generator on a predicted keypose makes each stage
reliable. Whether the generator *follows* the keypose it is given is measured by replacing the
predictor's output in closed loop (``eval --keypose MODE [--keypose-noise S]``):

- ``predicted``: the policy's own predictor (what the paper runs), optionally with noise;
- ``frozen``: the first predicted target is never replaced (the arrival test never passes);
- ``oracle``: the targets are the keyposes the scripted demonstrator passes through from the
  same initial state (the merged keyposes of a demonstration recorded for the episode's seed,
  with the task's keypose settings), in order, one per switch; after the last, the last again.
  With ``order`` ('A' or 'B', Insertion) the demonstration is recorded one arm first in that order
  (``demos --order``): the keyposes of one order given to a policy trained on both tells whether the
  generator executes the order its keyposes describe.

``noise`` S adds independent N(0, S^2) radians to the six arm joints of each arm of every target
(the grippers are left alone), from a generator seeded by the episode's seed, so the generator's
own noise stream is unchanged by it. With ``arrival='clean'`` the arrival test compares the joints
with the target before the noise (the generator alone sees the noisy one); by default it compares
them with the target the generator is given, as the policy would.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .aloha import ARM_JOINTS

KEYPOSE_MODES = ("predicted", "frozen", "oracle")
"""Valid ``--keypose`` modes."""


@dataclass(frozen=True)
class KeyposeIntervention:
    """Where BiKC's targets come from in closed loop (see the module doc)."""

    mode: str = "predicted"
    noise: float = 0.0
    """Standard deviation (rad) added to the 12 arm joints of every target."""
    arrival: str = "target"
    """What the arrival test compares the joints with: 'target' (what the generator is given) or 'clean'
    (the target before the noise)."""
    order: str | None = None
    """'oracle' only: the demonstrated order whose keyposes are given ('A', 'B'; None: the task's default schedule)."""

    def __post_init__(self):
        if self.mode not in KEYPOSE_MODES:
            raise ValueError(f"keypose mode must be one of {', '.join(KEYPOSE_MODES)}, got {self.mode!r}")
        if self.arrival not in ("target", "clean"):
            raise ValueError(f"keypose arrival must be 'target' or 'clean', got {self.arrival!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"keypose noise must be a number of radians >= 0, got {self.noise!r}")
        if self.order is not None:
            if self.order not in ("A", "B"):
                raise ValueError(f"keypose order must be 'A' or 'B' (one arm first, as in demos --order), "
                                 f"got {self.order!r}")
            if self.mode != "oracle":
                raise ValueError(f"a keypose order applies to the oracle's targets only, not to mode {self.mode!r}")

    @property
    def frozen(self) -> bool:
        return self.mode == "frozen"

    def describe(self) -> dict:
        out = {"mode": self.mode, "noise_rad": float(self.noise), "arrival": self.arrival}
        if self.order is not None:
            out["order"] = self.order
        return out

    def start(self, task: str, seed: int) -> dict:
        """The episode's state: the noise generator and, for 'oracle', the demonstrated keyposes ``(M, 14)``."""
        state = {"rng": np.random.default_rng([int(seed), 7919])}
        if self.mode == "oracle":
            state["oracle"] = demonstrated_keyposes(task, seed, self.order)
        return state

    def target(self, state: dict, index: int, predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``index``-th target of the episode (0 = the first) from the predictor's ``predicted``, raw
        ``(14,)``: (what the generator is given, what the arrival test compares the joints with)."""
        if self.mode == "oracle":
            ks = state["oracle"]
            clean = np.array(ks[min(index, len(ks) - 1)], dtype=np.float64)
        else:
            clean = np.array(predicted, dtype=np.float64)
        given = clean.copy()
        if self.noise > 0:
            arms = list(ARM_JOINTS)
            given[arms] += state["rng"].normal(0.0, self.noise, len(arms))
        return given, (clean if self.arrival == "clean" else given)


@functools.lru_cache(maxsize=256)
def demonstrated_keyposes(task: str, seed: int, order: str | None = None) -> np.ndarray:
    """The merged keyposes ``(M, 14)`` (joint positions at t_1 .. t_M) of a scripted demonstration from ``seed``
    in ``order`` (None: the task's default schedule; see ``demos --order``), cached per process, read-only."""
    from .keypose_config import KeyposeConfig
    from .keyposes_cli import episode_keyposes
    from .sim.scripted import Demonstrator

    demo = Demonstrator(task, order=order)
    try:
        ep = demo.record(int(seed))
    finally:
        demo.close()
    merged = episode_keyposes(ep, KeyposeConfig.for_task(task)).merged
    out = np.asarray(ep.qpos, dtype=np.float64)[merged[1:]]
    out.setflags(write=False)
    return out
