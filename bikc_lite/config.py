"""Dataclass configs and the three presets (``smoke``, ``lesson``, ``paper``).

One switch picks every size in the project: the environment variable
``BIKC_LITE_PRESET`` or the ``preset=`` argument of :func:`get_preset`.

- ``smoke``: seconds per notebook; used by the tests and CI. Proves the code runs,
  not that it learns.
- ``lesson`` (default): CPU-sized models and step counts that still learn.
- ``paper``: the paper's sizes (Appendix B), meant for a GPU.

Numbers live here, never as literals scattered through notebooks. Every field has a
docstring (the string literal right below it) saying what it means.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field

PRESET_ENV = "BIKC_LITE_PRESET"
DEFAULT_PRESET = "lesson"


@dataclass(frozen=True)
class ConsistencyConfig:
    """Consistency-model settings (paper Sec. 3, Sec. 4.3 and Appendix A; iCT)."""

    sigma_min: float = 0.002
    """epsilon, the smallest noise level; f(x, sigma_min) = x by construction."""
    sigma_max: float = 80.0
    """Largest noise level; one-step sampling starts from N(0, sigma_max^2 I)."""
    sigma_data: float = 0.5
    """Data standard deviation assumed by the boundary scalings c_skip, c_out, c_in."""
    rho: float = 7.0
    """Karras discretization exponent."""
    s0: int = 10
    """Initial number of discretization intervals of the step curriculum N(k)."""
    s1: int = 160
    """Final number of discretization intervals (paper: 160; iCT uses 1280)."""
    huber_c_scale: float = 0.00054
    """Pseudo-Huber c = huber_c_scale * sqrt(dim), dim = elements per sample (iCT)."""
    index_sampling: str = "uniform"
    """How the pair index n is drawn: 'uniform' (paper, Appendix A) or 'lognormal' (iCT)."""
    lognormal_mean: float = -1.1
    """P_mean of iCT's lognormal index distribution (only with index_sampling='lognormal')."""
    lognormal_std: float = 2.0
    """P_std of iCT's lognormal index distribution (only with index_sampling='lognormal')."""
    noise_input_scale: float = 250.0
    """The network's noise input is noise_input_scale * ln(sigma) (iCT: 1000 * 0.25)."""
    two_step_sigma: float = 0.821
    """Intermediate noise level of two-step sampling (iCT's CIFAR-10 choice)."""


@dataclass(frozen=True)
class DiffusionConfig:
    """DDPM / DDIM settings of the Diffusion Policy baseline (paper Appendix B)."""

    train_steps: int = 100
    """Number of DDPM diffusion steps T used in training."""
    beta_schedule: str = "squaredcos_cap_v2"
    """Noise schedule; only the squared-cosine schedule (betas capped at 0.999) is implemented."""
    prediction: str = "epsilon"
    """What the network predicts; only 'epsilon' is implemented, as in Diffusion Policy."""
    clip_sample: bool = True
    """Clip the predicted clean sample (and the output) to [-1, 1] at every step."""
    eval_steps: int = 10
    """DDIM steps at inference (paper: 10 in simulation)."""


@dataclass(frozen=True)
class ToyConfig:
    """Sizes of the 2-D toy experiments of notebook 01 and ``python -m bikc_lite toy``."""

    hidden: int = 256
    """Width of the MLP denoiser."""
    blocks: int = 3
    """Number of residual MLP blocks."""
    emb_dim: int = 64
    """Size of the sinusoidal noise-level embedding."""
    train_samples: int = 20000
    """Training set size (fresh seeded draw from the toy distribution)."""
    eval_samples: int = 4000
    """Held-out samples for the sliced Wasserstein distance."""
    ct_steps: int = 6000
    """Consistency-training steps (K of the curriculum is this number)."""
    ddpm_steps: int = 6000
    """DDPM training steps."""
    batch_size: int = 512
    """Batch size for both models."""
    lr: float = 1e-3
    """Peak AdamW learning rate (cosine decay to zero after a short warm-up)."""
    warmup_steps: int = 200
    """Linear warm-up steps of the learning rate."""
    swd_projections: int = 256
    """Random 1-D projections of the sliced Wasserstein distance."""
    timing_repeats: int = 20
    """Repeats when timing one sampled batch (the median is reported)."""


@dataclass(frozen=True)
class DemoConfig:
    """Scripted-demonstration settings used by notebooks (the CLI takes its own flags)."""

    episodes: int = 50
    """Demonstrations per task that the notebooks generate when none exist."""
    seed: int = 0
    """Seed of the first demonstration; episode i uses seed + i."""
    camera: str = "top"
    """Camera stored with image observations."""
    image_size: tuple[int, int] = (240, 320)
    """(height, width) of stored images."""
    video_size: tuple[int, int] = (240, 320)
    """(height, width) of videos shown in notebooks."""


@dataclass(frozen=True)
class Preset:
    """All settings of one preset."""

    name: str
    """'smoke', 'lesson' or 'paper'."""
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    """Consistency-model settings."""
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    """DDPM/DDIM baseline settings."""
    toy: ToyConfig = field(default_factory=ToyConfig)
    """2-D toy experiment sizes."""
    demos: DemoConfig = field(default_factory=DemoConfig)
    """Scripted-demonstration settings."""

    def replace(self, **changes) -> "Preset":
        """Return a copy with top-level fields replaced (sub-configs are frozen dataclasses)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-dict form, stored with every result and checkpoint."""
        return dataclasses.asdict(self)


def _smoke() -> Preset:
    return Preset(
        name="smoke",
        toy=ToyConfig(hidden=64, blocks=2, emb_dim=32, train_samples=2000, eval_samples=500,
                      ct_steps=60, ddpm_steps=60, batch_size=128, warmup_steps=10,
                      swd_projections=32, timing_repeats=3),
        demos=DemoConfig(episodes=2, image_size=(120, 160), video_size=(120, 160)),
    )


def _lesson() -> Preset:
    return Preset(name="lesson")


def _paper() -> Preset:
    # NOTE(bikc): the paper has no toy experiments; 'paper' only enlarges them for a GPU.
    return Preset(
        name="paper",
        toy=ToyConfig(hidden=512, blocks=4, emb_dim=128, train_samples=100000,
                      eval_samples=10000, ct_steps=40000, ddpm_steps=40000, batch_size=1024,
                      swd_projections=512),
        demos=DemoConfig(episodes=50, image_size=(480, 640), video_size=(240, 320)),
    )


PRESETS = {"smoke": _smoke, "lesson": _lesson, "paper": _paper}


def preset_name(preset: str | None = None) -> str:
    """Resolve a preset name: the argument, else ``$BIKC_LITE_PRESET``, else 'lesson'.

    Raises ValueError naming the valid presets when the name is unknown.
    """
    name = preset if preset is not None else os.environ.get(PRESET_ENV, "") or DEFAULT_PRESET
    name = name.strip().lower()
    if name not in PRESETS:
        source = "argument" if preset is not None else f"${PRESET_ENV}"
        raise ValueError(f"unknown preset {name!r} (from the {source}); "
                         f"valid presets: {', '.join(PRESETS)}")
    return name


def get_preset(preset: str | None = None) -> Preset:
    """Return the :class:`Preset` named by the argument or ``$BIKC_LITE_PRESET`` (default 'lesson')."""
    return PRESETS[preset_name(preset)]()
