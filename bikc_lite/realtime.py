"""Real-time execution: the world does not wait while a chunk is computed.

In the paper's simulated experiments (and in ``eval`` by default) the simulation pauses during
inference, so a slow policy loses nothing. :class:`RealTimePolicy` wraps a
:class:`~bikc_lite.policies.Policy` so that inference time costs control steps:

- a chunk requested at step ``t_r`` is computed from the observation of ``t_r`` and predicts
  actions for steps ``t_r, t_r + 1, ...``;
- it arrives ``d`` control steps later, ``d = floor(latency / dt)`` (an inference shorter than
  one 20 ms control period still meets the current step's deadline); while it is being
  computed the robot keeps executing the chunk it has, or holds its last action when that one
  has run out (an *idle* step);
- on arrival its first ``d`` actions belong to the past and are dropped: step ``t`` executes
  ``chunk[t - t_r]``;
- the next chunk is requested ``H_a - lead`` steps after the previous request (``lead`` = 0
  and zero latency give exactly the paused schedule), never while one is still being computed.

The latency is the measured wall time of each inference call, or a fixed model (e.g. the
paper's GPU latencies: BiKC 26 ms, CP 23 ms, DP 114 ms, ACT 26 ms), so that machines of
different speed give comparable results.
"""

from __future__ import annotations

import math

import numpy as np

from .aloha import DT

PAPER_LATENCY_MS = {"bikc": 26.0, "cp": 23.0, "dp": 114.0, "act": 26.0}
"""Inference time per chunk on the paper's real-robot computer (its Table 2), by policy kind."""


def delay_steps(latency_ms: float, dt: float = DT) -> int:
    """Control steps that pass during an inference of ``latency_ms``: floor(latency / dt), at least 0."""
    if not (latency_ms >= 0 and math.isfinite(latency_ms)):
        raise ValueError(f"latency must be a finite number of ms >= 0, got {latency_ms!r}")
    return int(latency_ms // (dt * 1000.0))


class RealTimePolicy:
    """A policy executed in real time (see the module doc); the rest of its interface passes through.

    ``latency_ms``: None = the measured time of each call, else this fixed value. ``lead``:
    steps by which each request comes before the ``H_a``-step cadence (0 <= lead < H_a).
    Per episode, :meth:`episode_stats` gives the delays, idle steps and dropped actions.
    """

    def __init__(self, policy, *, latency_ms: float | None = None, lead: int = 0, dt: float = DT):
        if getattr(policy, "ensembling", False):
            raise ValueError("real-time evaluation runs each chunk open-loop; turn ACT's temporal ensembling off "
                             "(eval --no-ensemble)")
        period = policy.steps_per_chunk
        if not (isinstance(lead, int) and 0 <= lead < period):
            raise ValueError(f"lead must be an integer in 0..{period - 1} (steps before the {period}-step cadence), got {lead!r}")
        if latency_ms is not None:
            delay_steps(latency_ms, dt)  # checks the value
        self.policy, self.latency_ms, self.lead, self.dt = policy, latency_ms, lead, dt
        self.period = period - lead
        self.reset()

    def __getattr__(self, name):  # obs_mode, latencies_ms, keypose_events, target_keypose, ...
        return getattr(self.policy, name)

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self._step = 0
        self._chunk: np.ndarray | None = None
        self._t_chunk = 0
        self._pending: tuple[int, int, np.ndarray] | None = None  # (arrival step, request step, chunk)
        self._next_request = 0
        self._last: np.ndarray | None = None
        self.delays: list[int] = []
        self.idle_steps = 0
        self.dropped = 0

    def select_action(self, obs: dict) -> np.ndarray:
        """The action for this control step (see the module doc)."""
        t = self._step
        self.policy.observe(obs)
        if self._pending is not None and t >= self._pending[0]:
            _, self._t_chunk, self._chunk = self._pending
            self._pending = None
        if self._pending is None and t >= self._next_request:
            chunk = self.policy.predict_action_chunk()
            ms = self.policy.latencies_ms[-1] if self.latency_ms is None else self.latency_ms
            d = delay_steps(ms, self.dt)
            self.delays.append(d)
            self.dropped += min(d, len(chunk))
            self._next_request = t + self.period
            if d == 0:
                self._chunk, self._t_chunk = chunk, t
            else:
                self._pending = (t + d, t, chunk)
        if self._chunk is not None and t - self._t_chunk < len(self._chunk):
            action = self._chunk[t - self._t_chunk]
        else:  # nothing to execute yet, or the chunk ran out: hold
            self.idle_steps += 1
            action = self._last if self._last is not None else np.asarray(obs["qpos"], dtype=np.float64)
        self._last = np.asarray(action)
        self._step += 1
        return self._last

    def episode_stats(self) -> dict:
        """``{"delays": [d per request], "idle_steps", "dropped_actions"}`` of the episode so far."""
        return {"delays": list(self.delays), "idle_steps": self.idle_steps, "dropped_actions": self.dropped}
