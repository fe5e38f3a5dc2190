"""The evaluation settings that ``evaluate_policy`` and ``eval`` check: how many episodes step in
lockstep (``batch``) and how many processes share them (``workers``); both are 1 in real time timed
by each call's measured latency (a fixed latency, e.g. the paper's, does not depend on the CPU)."""

from __future__ import annotations


def is_realtime(policy) -> bool:
    from .realtime import BlockingPolicy, RealTimePolicy

    return isinstance(policy, (RealTimePolicy, BlockingPolicy))


def is_measured_realtime(policy) -> bool:
    """Whether ``policy`` runs in real time with each call's measured wall time as its latency."""
    return is_realtime(policy) and policy.latency_ms is None


def _check_count(value, flag: str, unit: str, policy, why: str) -> int:
    """A whole number >= 1 for ``flag``, and 1 when ``policy`` runs in real time at its measured
    latency (``why`` says why)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{flag} must be a whole number of {unit} >= 1, got {value!r}")
    if value > 1 and policy is not None and is_measured_realtime(policy):
        raise ValueError(f"{flag} applies to paused evaluation and to a fixed --latency only: {why}; "
                         f"drop {flag}, or give --latency in ms (or 'paper')")
    return value


def check_workers(workers, policy=None) -> int:
    """A valid number of evaluation processes: an integer >= 1, and 1 for real time at the measured latency."""
    return _check_count(workers, "--workers", "processes", policy,
                        "parallel processes would share the CPU that real-time execution measures each robot's "
                        "latency on")


AUTO_BATCH = {"state": 50, "image": 10}
"""The most episodes ``eval`` steps in lockstep by default, by observation mode (each image episode
keeps a renderer of its own)."""


def auto_batch(policy, episodes: int) -> int:
    """``eval``'s default batch: the whole block of ``episodes`` up to :data:`AUTO_BATCH`, 1 in real time
    at the measured latency."""
    if is_measured_realtime(policy):
        return 1
    return max(1, min(int(episodes), AUTO_BATCH.get(getattr(policy, "obs_mode", "state"), 1)))


def check_batch(batch, policy=None) -> int:
    """A valid rollout batch: an integer >= 1, and 1 for real time at the measured latency (one robot's)."""
    return _check_count(batch, "--batch", "episodes", policy,
                        "real-time execution (--realtime) measures one robot's latency per call, which a batched "
                        "call does not have")
