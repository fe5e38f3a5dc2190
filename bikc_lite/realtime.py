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

ACT with temporal ensembling asks for a chunk at every step. In real time it asks whenever no
request is in flight (every step when d = 0, every d steps otherwise); each chunk joins the
ensemble when it arrives, and the action of step t is ACT's weighted mean over every arrived chunk
that covers t (w_i = exp(-m i), i = 0 the oldest). With d = 0 this is exactly the paused ACT.

:class:`BlockingPolicy` is the other way a robot can meet latency: a synchronous control loop
that stops the arm while the network runs. The world still moves; the arm holds its last action
for the ``d`` steps of each inference and then executes the chunk from its first action, as the
policy planned it. A policy that calls its network every step (ACT with temporal ensembling)
then holds ``d`` steps for every step it moves; one that calls it every ``H_a`` steps holds ``d``
steps per ``H_a``.

:func:`timeline` replays the same bookkeeping for given delays (no policy), for pictures and
exercises.

The latency is the measured wall time of each inference call, or a fixed model (e.g. the
paper's GPU latencies: BiKC 26 ms, CP 23 ms, DP 114 ms, ACT 26 ms), so that machines of
different speed give comparable results.
"""

from __future__ import annotations

import math

import numpy as np

from .aloha import DT
from .policies.act import TemporalEnsemble
from .policies.registry import KINDS

PAPER_LATENCY_MS = {name: kind.paper_latency_ms for name, kind in KINDS.items()}
"""Inference time per chunk on the paper's real-robot computer (its Table 2), by policy kind."""


def delay_steps(latency_ms: float, dt: float = DT) -> int:
    """Control steps that pass during an inference of ``latency_ms``: floor(latency / dt), at least 0."""
    if not (latency_ms >= 0 and math.isfinite(latency_ms)):
        raise ValueError(f"latency must be a finite number of ms >= 0, got {latency_ms!r}")
    return int(latency_ms // (dt * 1000.0))


def _passed_through(wrapper, name: str):
    """``wrapper.policy``'s attribute ``name`` (the wrappers' interface passes through), never for
    ``policy`` itself or dunder names, so that a wrapper being copied or unpickled (no ``policy``
    yet) raises AttributeError instead of recursing."""
    if name == "policy" or name.startswith("__"):
        raise AttributeError(name)
    return getattr(wrapper.policy, name)


class RealTimePolicy:
    """A policy executed in real time (see the module doc); the rest of its interface passes through.

    ``latency_ms``: None = the measured time of each call, else this fixed value. ``lead``:
    steps by which each request comes before the ``H_a``-step cadence (0 <= lead < H_a).
    Per episode, :meth:`episode_stats` gives the delays, idle steps and dropped actions.
    """

    def __init__(self, policy, *, latency_ms: float | None = None, lead: int = 0, dt: float = DT):
        self.ensembling = bool(getattr(policy, "ensembling", False))
        period = 1 if self.ensembling else policy.steps_per_chunk
        if self.ensembling:
            if lead != 0:
                raise ValueError("with temporal ensembling a chunk is requested at every step already; lead must be 0")
        elif not (isinstance(lead, int) and 0 <= lead < period):
            raise ValueError(f"lead must be an integer in 0..{period - 1} (steps before the {period}-step cadence), got {lead!r}")
        if latency_ms is not None:
            delay_steps(latency_ms, dt)  # checks the value
        self.policy, self.latency_ms, self.lead, self.dt = policy, latency_ms, lead, dt
        self.period = period - lead
        self.reset()

    def __getattr__(self, name):  # obs_mode, latencies_ms, keypose_events, target_keypose, ...
        return _passed_through(self, name)

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self._step = 0
        self._chunk: np.ndarray | None = None
        self._t_chunk = 0
        self._pending: tuple[int, int, np.ndarray] | None = None  # (arrival step, request step, chunk)
        self._next_request = 0
        self._last: np.ndarray | None = None
        # every arrived chunk by its request step (ACT with temporal ensembling)
        self._ensemble = TemporalEnsemble(self.policy.preset.eval.ensemble_m) if self.ensembling else None
        self.delays: list[int] = []
        self.idle_steps = 0
        self.dropped = 0
        self._requested = False

    def select_action(self, obs: dict) -> np.ndarray:
        """The action for this control step (see the module doc)."""
        self.begin_step(obs)
        return self.end_step(obs)

    def begin_step(self, obs: dict) -> bool:
        """The first half of :meth:`select_action`: the observation enters the history and a chunk
        whose delay has passed is installed. Returns whether a chunk is requested at this step (a
        batched rollout then computes it for several episodes at once and hands it to :meth:`end_step`)."""
        t = self._step
        self.policy.observe(obs)
        if self._pending is not None and t >= self._pending[0]:
            _, self._t_chunk, self._chunk = self._pending
            if self.ensembling:
                self._ensemble.add(self._t_chunk, self._chunk)
            self._pending = None
        self._requested = self._pending is None and t >= self._next_request
        return self._requested

    def end_step(self, obs: dict, chunk: np.ndarray | None = None) -> np.ndarray:
        """The second half: the requested ``chunk`` (computed here when None) is queued with its
        delay, and the action of this step returned."""
        t = self._step
        if self._requested:
            chunk = self.policy.predict_action_chunk() if chunk is None else chunk
            ms = self.policy.latencies_ms[-1] if self.latency_ms is None else self.latency_ms
            d = delay_steps(ms, self.dt)
            self.delays.append(d)
            self.dropped += min(d, len(chunk))
            self._next_request = t + self.period
            if d == 0:
                self._chunk, self._t_chunk = chunk, t
                if self.ensembling:
                    self._ensemble.add(t, chunk)
            else:
                self._pending = (t + d, t, chunk)
            self._requested = False
        if self.ensembling:
            action = self._ensemble.action(t)
            if action is None:
                action = self._hold(obs)
        elif self._chunk is not None and t - self._t_chunk < len(self._chunk):
            action = self._chunk[t - self._t_chunk]
        else:  # nothing to execute yet, or the chunk ran out: hold
            action = self._hold(obs)
        self._last = np.asarray(action)
        self._step += 1
        return self._last

    def _hold(self, obs: dict) -> np.ndarray:
        """An idle step: the last action again (the observed joints before the first one)."""
        self.idle_steps += 1
        return self._last if self._last is not None else np.asarray(obs["qpos"], dtype=np.float64)

    def episode_stats(self) -> dict:
        """``{"delays": [d per request], "idle_steps", "dropped_actions"}`` of the episode so far."""
        return {"delays": list(self.delays), "idle_steps": self.idle_steps, "dropped_actions": self.dropped}


def timeline(delays, period: int, chunk_len: int, steps: int) -> dict:
    """The bookkeeping of :class:`RealTimePolicy` without a policy: what runs at each control step.

    delays: the delay ``d`` (control steps) of each request in order, an int for all of them, or
    a sequence (its last value repeats when there are more requests); period: steps between
    requests (``H_a - lead``); chunk_len: ``H``, actions per chunk; steps: episode length.
    Same rules as the class: request k is made at ``t_k`` from the observation of ``t_k``, arrives
    at ``t_k + d_k`` (at once when ``d_k`` = 0), and from then on step t executes its action
    ``t - t_k`` while that index is ``< H``; the next request comes ``period`` steps after the
    previous one but never while one is in flight; with nothing to execute the robot holds its
    last action (idle).

    Returns ``{"executed": [(k, i) or None per step], "requests": [(t_k, t_k + d_k)],
    "dropped": [actions of each chunk never executed because they were in the past on arrival],
    "idle_steps": int}``.
    """
    if isinstance(delays, (int, np.integer)):
        delays = [int(delays)]
    delays = [int(d) for d in delays]
    if not delays or min(delays) < 0:
        raise ValueError(f"delays must be control steps >= 0, got {delays!r}")
    if period < 1 or chunk_len < 1 or steps < 0:
        raise ValueError(f"need period >= 1, chunk_len >= 1 and steps >= 0, got {period}, {chunk_len}, {steps}")
    executed, requests, dropped = [], [], []
    current = None  # (k, t_k) of the chunk being executed
    pending = None  # (k, t_k, arrival)
    next_request, idle = 0, 0
    for t in range(steps):
        if pending is not None and t >= pending[2]:
            current, pending = (pending[0], pending[1]), None
        if pending is None and t >= next_request:
            k = len(requests)
            d = delays[min(k, len(delays) - 1)]
            requests.append((t, t + d))
            dropped.append(min(d, chunk_len))
            next_request = t + period
            if d == 0:
                current = (k, t)
            else:
                pending = (k, t, t + d)
        if current is not None and t - current[1] < chunk_len:
            executed.append((current[0], t - current[1]))
        else:
            executed.append(None)
            idle += 1
    return {"executed": executed, "requests": requests, "dropped": dropped, "idle_steps": idle}


class BlockingPolicy:
    """A policy in a synchronous control loop: the arm waits while each chunk is computed.

    At a step where the wrapped policy runs its network (a new chunk, or every step for ACT's
    temporal ensembling), the call's delay ``d`` (from ``latency_ms``, or the measured time
    when None) is spent holding the last action for ``d`` control steps; then the action the
    policy returned is executed, and so on. Nothing is dropped: the arm executes exactly the
    paused policy's action sequence, stretched in time by the holds, while the world (the belt)
    moves on. ``d`` = 0 is the paused policy. ``executed`` counts the policy's actions so far:
    :func:`bikc_lite.evaluate.rollout` runs a blocking episode until it has executed the task's
    number of steps (the paper's Table 2 measures the duration of a fixed number of policy steps),
    so the holds lengthen the episode instead of cutting its end. Per episode,
    :meth:`episode_stats` gives the delays, the idle (holding) steps and 0 dropped actions.
    """

    def __init__(self, policy, *, latency_ms: float | None = None, dt: float = DT):
        if latency_ms is not None:
            delay_steps(latency_ms, dt)
        self.policy, self.latency_ms, self.lead, self.dt = policy, latency_ms, 0, dt
        self.blocking = True
        self.reset()

    def __getattr__(self, name):
        return _passed_through(self, name)

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self._pending: np.ndarray | None = None
        self._hold = 0
        self._last: np.ndarray | None = None
        self.delays: list[int] = []
        self.idle_steps = 0
        self.executed = 0
        self._phase, self._calls = "act", 0

    def select_action(self, obs: dict) -> np.ndarray:
        """The action for this control step: a held one while an inference runs, else the policy's next."""
        self.begin_step(obs)
        return self.end_step(obs)

    def begin_step(self, obs: dict) -> bool:
        """The first half of :meth:`select_action`: whether the policy's network runs at this step
        (a batched rollout then computes the chunk and hands it to :meth:`end_step`). While an
        inference is being waited for, the policy sees no observation."""
        self._phase = "hold" if self._pending is not None and self._hold > 0 else (
            "release" if self._pending is not None else "act")
        if self._phase != "act":
            return False
        self._calls = len(self.policy.latencies_ms)  # before a batched rollout's call for this step
        self.policy.observe(obs)
        return self.policy.needs_chunk

    def end_step(self, obs: dict, chunk: np.ndarray | None = None) -> np.ndarray:
        """The second half: a held action, the action whose inference has just ended, or the
        policy's next one (from ``chunk`` when given, else computed here)."""
        if self._phase == "hold":
            return self._idle(obs)
        if self._phase == "release":
            action, self._pending = self._pending, None
        else:
            action = np.asarray(self.policy.next_action(chunk), dtype=np.float64)
            if len(self.policy.latencies_ms) > self._calls:  # the network ran for this action
                ms = self.policy.latencies_ms[-1] if self.latency_ms is None else self.latency_ms
                d = delay_steps(ms, self.dt)
                self.delays.append(d)
                if d > 0:
                    self._pending, self._hold = action, d
                    return self._idle(obs)
        self._last = action
        self.executed += 1
        return action

    def _idle(self, obs: dict) -> np.ndarray:
        self._hold -= 1
        self.idle_steps += 1
        if self._last is None:
            self._last = np.asarray(obs["qpos"], dtype=np.float64)
        return self._last

    def episode_stats(self) -> dict:
        """``{"delays": [d per network call], "idle_steps", "dropped_actions": 0}`` of the episode so far."""
        return {"delays": list(self.delays), "idle_steps": self.idle_steps, "dropped_actions": 0}
