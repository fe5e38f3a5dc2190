"""Dataclass configs and the four presets (``smoke``, ``lesson``, ``reference``, ``paper``).

One switch picks every size in the project: the environment variable
``BIKC_LITE_PRESET`` or the ``preset=`` argument of :func:`get_preset`.

- ``smoke``: seconds per notebook; used by the tests and CI. Proves the code runs,
  not that it learns.
- ``lesson`` (default): CPU-sized models and step counts that still learn, with a fixed,
  coarser consistency-training noise grid (11 points up to sigma 10) that learns faster there.
- ``reference``: the lesson's networks, noise grid and evaluation, trained 8x longer
  (40 000 generator steps, about an hour per policy on one CPU core): the CPU recipe whose
  results Table 1 in docs/results.md reports and whose policies ship in ``data/pretrained``.
- ``paper``: the paper's sizes (Appendix B), meant for a GPU.

Numbers live here, never as literals scattered through notebooks; :func:`bikc_lite.cli.override`
changes single fields (``train --set section.field=value``). Every field has a
docstring (the string literal right below it) saying what it means.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field

PRESET_ENV = "BIKC_LITE_PRESET"
DEFAULT_PRESET = "lesson"


CONSISTENCY_TRAININGS = ("ct", "ect")
"""Valid values of ``consistency.training``: the paper's discrete CT, or continuous ECT."""


def _require(section: str, checks) -> None:
    """Raise one ValueError naming the first field whose value is out of range: ``checks`` are
    (field, value, ok, expected) tuples."""
    for name, value, ok, expected in checks:
        if not ok:
            raise ValueError(f"{section}.{name} must be {expected}, got {value!r}")


@dataclass(frozen=True)
class ConsistencyConfig:
    """Consistency-model settings (paper Sec. 3, Sec. 4.3 and Appendix A; iCT)."""

    sigma_min: float = 0.002
    """epsilon, the smallest noise level; f(x, sigma_min) = x by construction."""
    sigma_max: float = 80.0
    """Largest noise level; one-step sampling starts from N(0, sigma_max^2 I)."""
    sigma_data: float = 0.5
    """Data standard deviation assumed by the boundary scalings c_skip, c_out, c_in."""
    sigma_skip: float | None = None
    """Scale of the skip term: c_skip = sigma_skip^2 / ((sigma - sigma_min)^2 + sigma_skip^2) with c_out
    EDM's unit-target rule (consistency.skip_scalings); None: the paper's scalings (sigma_skip = sigma_data)."""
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
    """Intermediate noise level of two-step sampling (iCT's CIFAR-10 choice); with training='ct' it is
    snapped to the nearest level of the final training grid, the only levels the network was trained at."""
    training: str = "ct"
    """'ct': the paper's consistency training on the discrete Karras grid with the N(k) curriculum;
    'ect': continuous-sigma consistency training whose gap t - r shrinks during training and that
    starts as denoising (r = 0), as Easy Consistency Tuning (Geng et al. 2024)."""
    ect_stages: int = 8
    """'ect' only: the gap halves (q = 2) this many times over the run; stage 0 is pure denoising."""
    ect_mean: float = -1.1
    """'ect' only: ln t ~ N(ect_mean, ect_std^2), t clipped to [sigma_min, sigma_max] (ECT's P_mean)."""
    ect_std: float = 2.0
    """'ect' only: the std of ln t (ECT's P_std)."""
    ect_warmup_fraction: float | None = None
    """'ect' only: the share of the run that is stage 0 (denoising, a warm start of the same network);
    the rest is split equally into the stages 1 .. ect_stages - 1. None: all stages are equal."""
    ect_top_fraction: float = 0.0
    """'ect' only: the fraction of each batch trained at exactly t = sigma_max, the level one-step sampling starts from."""

    def __post_init__(self):
        _require("consistency", [
            ("sigma_min", self.sigma_min, 0 < self.sigma_min < self.sigma_max, "> 0 and below sigma_max"),
            ("sigma_data", self.sigma_data, self.sigma_data > 0, "> 0"),
            ("sigma_skip", self.sigma_skip, self.sigma_skip is None or self.sigma_skip > 0, "None or > 0"),
            ("rho", self.rho, self.rho > 0, "> 0"),
            ("s0", self.s0, self.s0 >= 1, ">= 1"),
            ("s1", self.s1, self.s1 >= self.s0, f">= s0 ({self.s0})"),
            ("huber_c_scale", self.huber_c_scale, self.huber_c_scale > 0, "> 0"),
            ("index_sampling", self.index_sampling, self.index_sampling in ("uniform", "lognormal"), "'uniform' or 'lognormal'"),
            ("lognormal_std", self.lognormal_std, self.lognormal_std > 0, "> 0"),
            ("two_step_sigma", self.two_step_sigma, self.sigma_min < self.two_step_sigma < self.sigma_max,
             f"between sigma_min and sigma_max ({self.sigma_min}, {self.sigma_max})"),
            ("training", self.training, self.training in CONSISTENCY_TRAININGS, "'ct' or 'ect'"),
            ("ect_stages", self.ect_stages, self.ect_stages >= 1, ">= 1"),
            ("ect_std", self.ect_std, self.ect_std > 0, "> 0"),
            ("ect_warmup_fraction", self.ect_warmup_fraction,
             self.ect_warmup_fraction is None or 0 <= self.ect_warmup_fraction < 1, "None or in [0, 1)"),
            ("ect_top_fraction", self.ect_top_fraction, 0 <= self.ect_top_fraction <= 1, "in [0, 1]")])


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
    """DDIM steps at inference, of the DP baseline and the toys' default DDIM sampler (paper: 10 in simulation)."""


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
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    """Consistency settings of the toys: always the paper's (curriculum 10 -> 160, sigma_max 80), whatever the policies use."""


@dataclass(frozen=True)
class DemoConfig:
    """Scripted-demonstration settings: the defaults of the ``demos`` command and of the notebooks."""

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
class PolicyConfig:
    """Sizes of the policies: trajectory generator, keypose predictor, encoders (paper Sec. 4.3, Appendix B)."""

    horizon: int = 16
    """H, actions per generated chunk (sub-trajectory horizon)."""
    obs_horizon: int = 2
    """H_o, observation steps the generator sees."""
    action_horizon: int = 8
    """H_a, actions of each chunk executed before the next inference."""
    down_dims: tuple[int, ...] = (256, 512, 1024)
    """Channels of the 1-D UNet's levels (paper: 256-512-1024)."""
    noise_emb_dim: int = 128
    """Size of the noise-level (diffusion-step) embedding."""
    keypose_hidden: int = 512
    """Hidden width of the target-keypose MLP (official code: 14 -> 512 -> 128)."""
    keypose_emb_dim: int = 128
    """Size of the target-keypose embedding fed to FiLM."""
    kernel_size: int = 5
    """Temporal convolution kernel of the UNet."""
    n_groups: int = 8
    """GroupNorm groups in the UNet and the ResNet."""
    state_feat_dim: int = 64
    """Per-step feature size of the state encoder."""
    image_feat_dim: int = 64
    """Per-step image feature size (after global pooling and a linear layer)."""
    resnet_widths: tuple[int, ...] = (64, 128, 256, 512)
    """Stage widths of the ResNet18-style image trunk (ResNet18: 64-128-256-512)."""
    camera: str = "top"
    """Camera of image observations."""
    image_size: tuple[int, int] = (240, 320)
    """(height, width) images are resized to before the encoder (paper DownRes 240x320)."""
    predictor_dim: int = 256
    """d_model of the keypose predictor's transformer decoder."""
    predictor_heads: int = 4
    """Attention heads of the keypose predictor."""
    predictor_layers: int = 4
    """Decoder layers of the keypose predictor."""
    predictor_ffn: int = 1024
    """Feed-forward width of the keypose predictor."""
    predictor_dropout: float = 0.1
    """Dropout of the keypose predictor."""
    state_tokens: int = 4
    """Memory tokens made from a state observation (the image mode uses feature-map cells)."""

    def __post_init__(self):
        _require("policy", [
            ("horizon", self.horizon, self.horizon >= 1, ">= 1"),
            ("obs_horizon", self.obs_horizon, self.obs_horizon >= 1, ">= 1"),
            ("action_horizon", self.action_horizon, 1 <= self.action_horizon <= self.horizon,
             f"between 1 and the chunk's horizon ({self.horizon})"),
            ("down_dims", self.down_dims, len(self.down_dims) >= 1 and all(d >= self.n_groups and d % self.n_groups == 0
                                                                          for d in self.down_dims),
             f"one or more channel counts, each a multiple of n_groups ({self.n_groups})"),
            ("kernel_size", self.kernel_size, self.kernel_size >= 1 and self.kernel_size % 2 == 1, "an odd number >= 1"),
            ("predictor_dropout", self.predictor_dropout, 0 <= self.predictor_dropout < 1, "in [0, 1)")])


@dataclass(frozen=True)
class ACTConfig:
    """The ACT baseline (Zhao et al. 2023, "Action Chunking with Transformers"): a CVAE over action chunks.

    Defaults are ACT's simulation settings; the generator steps come from ``train.generator_steps``.
    """

    chunk_size: int = 100
    """k, actions predicted per query (ACT: 100 at 50 Hz)."""
    hidden: int = 512
    """d_model of every transformer."""
    ffn: int = 3200
    """Feed-forward width."""
    heads: int = 8
    """Attention heads."""
    enc_layers: int = 4
    """Layers of the observation encoder (and of the CVAE's style encoder)."""
    dec_layers: int = 1
    """Layers of the chunk decoder (ACT builds 7 but reads the output of the first; LeRobot sets 1)."""
    latent_dim: int = 32
    """Size of the style variable z."""
    kl_weight: float = 10.0
    """beta of the loss L1 + beta * KL."""
    dropout: float = 0.1
    """Dropout of the transformers."""
    lr: float = 1e-5
    """Peak AdamW learning rate of ACT (ACT: 1e-5; the other policies use ``train.lr``)."""
    batch_size: int = 8
    """Batch size of ACT (ACT: 8)."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings of ``python -m bikc_lite train`` (paper Sec. 4.3, Appendix B)."""

    batch_size: int = 64
    """Batch size of both models (paper: 64)."""
    lr: float = 1e-4
    """Peak AdamW learning rate (paper: 1e-4, cosine to 0)."""
    weight_decay: float = 1e-6
    """AdamW weight decay (paper: 1e-6)."""
    warmup_steps: int = 500
    """Linear warm-up steps before the cosine decay."""
    generator_steps: int = 156250
    """Training steps of the trajectory generator (paper: 500 epochs of 50 x 400 windows at batch 64)."""
    predictor_steps: int = 156250
    """Training steps of BiKC's keypose predictor (the same 500 epochs)."""
    val_fraction: float = 0.1
    """Fraction of episodes held out for the validation loss (split by episode)."""
    val_every: int = 1000
    """Steps between validation losses."""
    val_batches: int = 8
    """Validation batches per evaluation (fixed windows)."""
    checkpoint_every: int = 5000
    """Steps between resumable checkpoints."""
    ema_power: float = 0.75
    """Weights used for inference are an EMA with decay 1 - (1 + step)^-ema_power (Diffusion Policy's EMAModel; 0 = no EMA)."""
    ema_max_decay: float = 0.9999
    """Upper bound of the EMA decay."""

    def __post_init__(self):
        _require("train", [
            ("batch_size", self.batch_size, self.batch_size >= 1, ">= 1"),
            ("lr", self.lr, self.lr > 0, "> 0"),
            ("weight_decay", self.weight_decay, self.weight_decay >= 0, ">= 0"),
            ("warmup_steps", self.warmup_steps, self.warmup_steps >= 0, ">= 0"),
            ("generator_steps", self.generator_steps, self.generator_steps >= 1, ">= 1"),
            ("predictor_steps", self.predictor_steps, self.predictor_steps >= 1, ">= 1"),
            ("val_fraction", self.val_fraction, 0 <= self.val_fraction < 1, "in [0, 1)"),
            ("val_every", self.val_every, self.val_every >= 1, ">= 1"),
            ("val_batches", self.val_batches, self.val_batches >= 0, ">= 0"),
            ("checkpoint_every", self.checkpoint_every, self.checkpoint_every >= 1, ">= 1"),
            ("ema_power", self.ema_power, self.ema_power >= 0, ">= 0 (0 = no EMA)"),
            ("ema_max_decay", self.ema_max_decay, 0 <= self.ema_max_decay < 1, "in [0, 1)")])


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation settings: the defaults of the ``eval`` command and of the notebooks."""

    episodes: int = 50
    """Rollouts per policy and task (paper: 50)."""
    seed: int = 1000
    """First evaluation seed; demos use seeds 0..49, so these are unseen (LeRobot's 1000 + i)."""
    videos: int = 4
    """Rollouts recorded as videos in notebook 06."""
    max_steps: int | None = None
    """Cap on the rollout length (None: 400 for Transfer, 500 for Insertion, as ACT)."""
    keypose_threshold: float = 0.15
    """epsilon of BiKC's online loop: switch to the next target when ||q - target||_2 (raw 14-D joints) < this (official: 0.25..0.35)."""
    first_keypose_threshold: float | None = None
    """epsilon for arriving at the first predicted target only (the grasp keypose), later targets use keypose_threshold; None: keypose_threshold for every target (the paper's single epsilon)."""
    keypose_joints: str = "all"
    """Which joints BiKC's arrival test compares: 'all' 14 (the paper's ||q - k||) or 'arms', the 12 arm joints without the grippers."""
    action_smoothing: int = 1
    """Window (steps, odd) of a centered moving average applied along time to every generated chunk before it is executed; 1 = off (the paper)."""
    temporal_ensemble: bool = True
    """ACT only: query every step and average all predictions for the current step (ACT's temporal ensembling); False: execute each chunk open-loop, one query every k steps."""
    ensemble_m: float = 0.01
    """ACT only: m of the ensembling weights w_i = exp(-m i), i = 0 the oldest prediction."""


@dataclass(frozen=True)
class Preset:
    """All settings of one preset."""

    name: str
    """'smoke', 'lesson', 'reference' or 'paper'."""
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    """Consistency-training settings of the policies (BiKC, CP); the toys have their own (``toy.consistency``)."""
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    """DDPM/DDIM baseline settings."""
    toy: ToyConfig = field(default_factory=ToyConfig)
    """2-D toy experiment sizes."""
    demos: DemoConfig = field(default_factory=DemoConfig)
    """Scripted-demonstration settings."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """Policy network sizes."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Policy training settings."""
    act: ACTConfig = field(default_factory=ACTConfig)
    """Sizes and training settings of the ACT baseline."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Closed-loop evaluation sizes."""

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
        policy=PolicyConfig(down_dims=(16, 32, 64), noise_emb_dim=16, keypose_hidden=32, keypose_emb_dim=16,
                            state_feat_dim=16, image_feat_dim=16, resnet_widths=(8, 16, 16, 32),
                            image_size=(48, 64), predictor_dim=32, predictor_heads=2, predictor_layers=1,
                            predictor_ffn=64, predictor_dropout=0.0, state_tokens=2),
        train=TrainConfig(batch_size=16, lr=1e-3, warmup_steps=5, generator_steps=20, predictor_steps=20,
                          val_every=10, val_batches=1, checkpoint_every=10),
        eval=EvalConfig(episodes=2, videos=2, max_steps=40),
        act=ACTConfig(chunk_size=8, hidden=32, ffn=64, heads=2, enc_layers=1, dec_layers=1, latent_dim=8,
                      dropout=0.0, lr=1e-3, batch_size=16),
    )


def _lesson() -> Preset:
    # NOTE(bikc): lesson policies are CPU-sized (UNet 32-64-128, 2-layer d=128 predictor, 5000 steps at lr 1e-3); the paper trains 500 epochs at lr 1e-4.
    # NOTE(bikc): lesson CT keeps N = 11 points all run (s0 = s1 = 10) and sigma_max = 10 (paper: 10 -> 160, 80): at 5000 steps it fits 2.4x closer (docs/results.md).
    return Preset(
        name="lesson",
        consistency=ConsistencyConfig(s0=10, s1=10, sigma_max=10.0),
        # the toys at a classroom budget: width 128, batch 256, 4000 steps each (one-step CT still covers 8/8 modes)
        toy=ToyConfig(hidden=128, batch_size=256, ct_steps=4000, ddpm_steps=4000, timing_repeats=5),
        policy=PolicyConfig(down_dims=(32, 64, 128), noise_emb_dim=64, keypose_hidden=128, keypose_emb_dim=64,
                            state_feat_dim=64, image_feat_dim=64, resnet_widths=(16, 32, 64, 128),
                            image_size=(96, 128), predictor_dim=128, predictor_heads=4, predictor_layers=2,
                            predictor_ffn=256, predictor_dropout=0.0, state_tokens=4),
        train=TrainConfig(batch_size=64, lr=1e-3, warmup_steps=200, generator_steps=5000, predictor_steps=3000,
                          val_every=500, val_batches=4, checkpoint_every=1000),
        # NOTE(bikc): lesson ACT is CPU-sized (chunk 50, d = 128, 2 encoder layers, batch 16, lr 1e-4) so that a step costs about a BiKC generator step; ACT's sim settings are the 'paper' preset's.
        act=ACTConfig(chunk_size=50, hidden=128, ffn=512, heads=4, enc_layers=2, dec_layers=1, latent_dim=32,
                      kl_weight=10.0, dropout=0.1, lr=1e-4, batch_size=16),
        # NOTE(bikc): lesson policies execute each chunk smoothed by a 9-step moving average (paper: as sampled): Transfer BiKC 50% -> 90% on seeds 1000-1049 with the same checkpoint (docs/results.md).
        eval=EvalConfig(action_smoothing=9),
    )


def _reference() -> Preset:
    """The lesson preset with the generator trained for 40 000 steps instead of 5000.

    Field by field, only ``train.generator_steps`` differs from ``lesson``: the same UNet
    (32-64-128), predictor (2 layers, d = 128, 3000 steps), fixed CT grid (N = 11, sigma_max
    = 10), lr 1e-3 cosine with 200 warm-up steps, batch 64, EMA, switching threshold 0.15
    and the 9-step smoothing of executed chunks. The longer run is what Insertion needs:
    with the same sizes its BiKC reaches 25% at 15 000 steps and 45% at 40 000 (docs/results.md).
    """
    # NOTE(bikc): the reference recipe trains 40 000 generator steps at batch 64 (142 epochs of the 45 training demos' windows); the paper trains 500 epochs at lr 1e-4 with its larger networks.
    lesson = _lesson()
    return lesson.replace(name="reference", train=dataclasses.replace(lesson.train, generator_steps=40000))


def _paper() -> Preset:
    # NOTE(bikc): the paper has no toy experiments; 'paper' only enlarges them for a GPU.
    return Preset(
        name="paper",
        toy=ToyConfig(hidden=512, blocks=4, emb_dim=128, train_samples=100000,
                      eval_samples=10000, ct_steps=40000, ddpm_steps=40000, batch_size=1024,
                      swd_projections=512),
        demos=DemoConfig(episodes=50, image_size=(480, 640), video_size=(240, 320)),
    )


PRESETS = {"smoke": _smoke, "lesson": _lesson, "reference": _reference, "paper": _paper}
SECTIONS = tuple(f.name for f in dataclasses.fields(Preset) if f.name != "name")
"""The sub-config fields of :class:`Preset`: consistency, diffusion, toy, demos, policy, train, eval."""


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


_SECTION_CLASSES = {"consistency": ConsistencyConfig, "diffusion": DiffusionConfig, "toy": ToyConfig,
                    "demos": DemoConfig, "policy": PolicyConfig, "train": TrainConfig, "eval": EvalConfig,
                    "act": ACTConfig}


def _from_dict(cls, values: dict):
    """A config dataclass from its :func:`dataclasses.asdict` form (lists -> tuples, nested configs rebuilt)."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        nested = f.default_factory if f.default_factory is not dataclasses.MISSING else None
        if isinstance(nested, type) and dataclasses.is_dataclass(nested) and isinstance(v, dict):
            v = _from_dict(nested, v)  # a config inside a config (toy.consistency)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    return cls(**kwargs)


def _migrate(d: dict) -> dict:
    """Presets stored by earlier versions: policy.keypose_threshold -> eval.keypose_threshold,
    policy.ddim_steps -> diffusion.eval_steps (the value each consumer now reads); a section
    added since (``act``) is taken from the named preset as this version defines it, so an
    older checkpoint of a preset still matches that preset."""
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    if "act" not in d and d.get("name") in PRESETS:
        d["act"] = dataclasses.asdict(PRESETS[d["name"]]().act)
    pol = d.get("policy", {})
    if "keypose_threshold" in pol:
        d.setdefault("eval", {})["keypose_threshold"] = pol.pop("keypose_threshold")
    if "ddim_steps" in pol:
        d.setdefault("diffusion", {})["eval_steps"] = pol.pop("ddim_steps")
    return d


def preset_from_dict(d: dict) -> Preset:
    """Rebuild a :class:`Preset` from :meth:`Preset.to_dict` output (e.g. read from a checkpoint).

    Lists become tuples again; presets stored by earlier versions are migrated; unknown
    fields raise a TypeError naming them.
    """
    d = _migrate(d)
    kwargs = {key: _from_dict(_SECTION_CLASSES[key], d[key]) for key in SECTIONS if key in d}
    return Preset(name=d["name"], **kwargs)


TRAINING_SECTIONS = ("consistency", "diffusion", "policy", "train", "act")
"""The sections that change what ``train`` produces (``train --set`` accepts only these)."""
