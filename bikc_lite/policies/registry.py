"""The policy kinds and the one place that validates names and builds a policy.

Each kind is a :class:`PolicyKind` whose ``build(spec, preset)`` returns its networks
``(generator, predictor or None)``. Adding a kind is one module with its networks and one
entry in :data:`KINDS`.

- ``bikc``: keypose predictor + keypose-conditioned consistency generator (the paper's method);
- ``cp``: the consistency generator without keypose (the paper's CP baseline);
- ``dp``: the same network trained and sampled as a diffusion model (DP, DDIM-10);
- ``kdp``: BiKC with DP's diffusion generator (keypose-conditioned, DDIM-10): not in the paper;
- ``act``: ACT's CVAE transformer over long chunks, with temporal ensembling (:mod:`.act`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch

from ..aloha import check_choice
from ..config import Preset, get_preset
from .encoders import ObsSpec, obs_spec
from .generator import build_generator
from .objectives import ConsistencyObjective, DiffusionObjective
from .policy import Policy, default_device
from .predictor import KeyposePredictor


@dataclass(frozen=True)
class PolicyKind:
    """One policy family."""

    name: str
    """Command-line name."""
    title: str
    """Column name in the paper's Table 1."""
    build: Callable[[ObsSpec, Preset], tuple[torch.nn.Module, torch.nn.Module | None]]
    """Fresh networks ``(generator, predictor or None)`` for an observation spec and a preset."""
    horizon: Callable[[Preset], int] = field(default=lambda p: p.policy.horizon)
    """Actions per training window (the chunk the generator predicts)."""
    pad: str = "stage"
    """Where a training window's actions stop (:data:`bikc_lite.datasets.PADDINGS`)."""
    train_overrides: Callable[[Preset], dict] = field(default=lambda p: {})
    """``train`` fields this kind sets itself (ACT: its own learning rate and batch size)."""
    paper_latency_ms: float | None = None
    """Inference latency per call in the paper's Table 2 (GPU), for the real-time runs at its latencies."""
    samples_chunks: bool = True
    """Whether its chunks are samples of a generator objective (the number of network calls per chunk can
    be chosen, and ``diagnose --offline`` measures them); ACT decodes one chunk deterministically."""


def _bikc(spec: ObsSpec, preset: Preset):
    gen = build_generator(spec, preset.policy, ConsistencyObjective(preset.consistency), with_keypose=True)
    return gen, KeyposePredictor(spec, preset.policy, preset.consistency)


def _cp(spec: ObsSpec, preset: Preset):
    return build_generator(spec, preset.policy, ConsistencyObjective(preset.consistency), with_keypose=False), None


def _dp(spec: ObsSpec, preset: Preset):
    objective = DiffusionObjective(preset.diffusion, preset.diffusion.eval_steps)
    return build_generator(spec, preset.policy, objective, with_keypose=False), None


def _kdp(spec: ObsSpec, preset: Preset):
    objective = DiffusionObjective(preset.diffusion, preset.diffusion.eval_steps)
    return (build_generator(spec, preset.policy, objective, with_keypose=True),
            KeyposePredictor(spec, preset.policy, preset.consistency))


def _act(spec: ObsSpec, preset: Preset):
    from .act import build_act

    return build_act(spec, preset), None


KINDS: dict[str, PolicyKind] = {
    "bikc": PolicyKind("bikc", "BiKC", _bikc, paper_latency_ms=26.0),
    "cp": PolicyKind("cp", "CP", _cp, paper_latency_ms=23.0),
    "dp": PolicyKind("dp", "DP", _dp, paper_latency_ms=114.0),
    "act": PolicyKind("act", "ACT", _act, horizon=lambda p: p.act.chunk_size, pad="episode",
                      train_overrides=lambda p: {"lr": p.act.lr, "batch_size": p.act.batch_size}, paper_latency_ms=26.0,
                      samples_chunks=False),
    # NOTE(bikc): kind kdp (not in the paper) is BiKC's predictor and keypose-conditioned UNet trained and sampled as DP (DDIM-10): a distilled BiKC's teacher and a keypose ablation of DP.
    "kdp": PolicyKind("kdp", "BiKC-DP", _kdp),
}
"""The policy kinds, by name."""
POLICY_KINDS = tuple(KINDS)
"""Valid policy names (:func:`policy_kinds` is always current)."""


def register_kind(kind: PolicyKind, *, replace: bool = False) -> PolicyKind:
    """Add a policy kind under ``kind.name``: its module builds the networks, and every command
    (train, eval, diagnose, pretrained) reads what else it needs from the entry."""
    global POLICY_KINDS
    if not kind.name.isidentifier() or kind.name != kind.name.lower():
        raise ValueError(f"a policy kind's name must be a lower-case identifier, got {kind.name!r}")
    if kind.name in KINDS and not replace:
        raise ValueError(f"policy kind {kind.name!r} is already registered")
    KINDS[kind.name] = kind
    POLICY_KINDS = tuple(KINDS)
    return kind


def unregister_kind(name: str) -> None:
    """Remove a registered kind (for tests that register a toy kind)."""
    global POLICY_KINDS
    KINDS.pop(name, None)
    POLICY_KINDS = tuple(KINDS)


def policy_kinds() -> tuple[str, ...]:
    """The registered policy kind names, in order."""
    return tuple(KINDS)


def build_networks(kind: str, task: str, obs_mode: str, preset: Preset | None = None):
    """Freshly initialized networks ``(generator, predictor or None)`` of ``kind`` for ``task`` and ``obs_mode``
    (from the current torch seed); names are validated as in :func:`build_policy`."""
    preset = preset or get_preset()
    entry = KINDS[check_choice("policy", kind, policy_kinds())]
    return entry.build(obs_spec(task, obs_mode, preset.policy), preset)


def build_policy(kind: str, task: str, obs_mode: str, normalizer, preset: Preset | None = None,
                 device: str | None = None, seed: int = 0) -> Policy:
    """A freshly initialized policy of ``kind`` for ``task`` and ``obs_mode`` (weights from ``seed``).

    Raises a ValueError naming the valid kinds, tasks or observation modes.
    """
    preset = preset or get_preset()
    check_choice("policy", kind, policy_kinds())
    obs_spec(task, obs_mode, preset.policy)  # validates before seeding
    torch.manual_seed(seed)
    generator, predictor = build_networks(kind, task, obs_mode, preset)
    return Policy(kind, task, obs_mode, preset, generator, normalizer, predictor, device or default_device(), seed=seed)
