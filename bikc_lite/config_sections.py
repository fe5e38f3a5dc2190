"""The sections of a preset, one dataclass each (:mod:`bikc_lite.config` assembles them into
:class:`~bikc_lite.config.Preset` and defines the four presets). Every field has a docstring (the
string literal right below it) saying what it means; each class checks its values in ``__post_init__``."""

from __future__ import annotations

from dataclasses import dataclass, field


CONSISTENCY_TRAININGS = ("ct", "ect", "cd")
"""Valid values of ``consistency.training``: the paper's discrete CT, continuous ECT, or distillation
from a diffusion teacher (CD)."""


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
    denoise_weight: float = 0.0
    """'ct' only: weight of a denoising term added to each pair's loss, lambda_d d(f(x + sigma_hi z, sigma_hi), x)
    / c_out(sigma_hi): the student point's distance to the clean chunk itself, in the network's output units
    (after Consistency Trajectory Models' auxiliary denoising loss, which there trains a separate denoiser
    output; here it acts on the one-step map and pulls it toward the mean of the modes). 0: the paper's loss."""
    denoise_max_sigma: float | None = None
    """With denoise_weight > 0: the denoising term only on pairs whose upper level is at most this (None: on
    all). The clean-chunk target is the consistency function's own only where the noisy chunk pins down
    its mode; at larger sigma it pulls a multimodal generator toward the mean of its modes (a diffusion loss
    on the low-noise levels only, as improved latent consistency training, Dao et al. 2025)."""
    denoise_decay: float | None = None
    """With denoise_weight > 0: the term's weight falls linearly from denoise_weight at step 0 to 0 at this
    fraction f of the run (in (0, 1]; step k of K has weight denoise_weight (1 - k / (f K))) and stays 0
    after, so a run with f < 1 ends on the paper's loss alone (with f = 1 the last step keeps 1/K of the
    weight): the denoising pull toward the clean chunk as a start, as Easy Consistency Tuning starts from
    denoising. None: the weight is constant."""
    teacher: str | None = None
    """'cd' only: the checkpoint folder of a trained diffusion policy of the same task, observations and
    demos (``dp`` for a CP student, ``kdp``, the keypose-conditioned one, for a BiKC student) whose DDIM
    step between the two levels of each pair of CT's grid gives the consistency target."""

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
            ("denoise_weight", self.denoise_weight,
             self.denoise_weight >= 0 and (self.denoise_weight == 0 or self.training == "ct"),
             ">= 0, and 0 unless training='ct'"),
            ("denoise_max_sigma", self.denoise_max_sigma,
             self.denoise_max_sigma is None or (self.denoise_max_sigma > 0 and self.denoise_weight > 0),
             "None, or > 0 together with denoise_weight > 0"),
            ("denoise_decay", self.denoise_decay,
             self.denoise_decay is None or (0 < self.denoise_decay <= 1 and self.denoise_weight > 0),
             f"None, or in (0, 1] together with denoise_weight > 0 (denoise_weight is {self.denoise_weight})"),
            ("two_step_sigma", self.two_step_sigma, self.sigma_min < self.two_step_sigma < self.sigma_max,
             f"between sigma_min and sigma_max ({self.sigma_min}, {self.sigma_max})"),
            ("training", self.training, self.training in CONSISTENCY_TRAININGS, "'ct', 'ect' or 'cd'"),
            ("teacher", self.teacher, (self.teacher is not None) == (self.training == "cd"),
             "a diffusion policy's checkpoint folder with training='cd' (and only then)"),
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
    predictor_head: str = "mse"
    """How the keypose predictor turns its query into the next keypose: 'mse' (the paper's regressor), 'bins'
    (k-means bins + offsets, a discrete choice of mode) or 'consistency' (a consistency model over the keypose)."""
    predictor_bins: int = 16
    """'bins' head: number of k-means bins K over the training keyposes."""
    predictor_offset_weight: float = 10.0
    """'bins' head: weight of the offset's squared error beside the bin's cross-entropy."""
    predictor_offsets: str = "linear"
    """'bins' head: each bin's offset from one linear map of the query per bin ('linear', Behavior Transformers) or from one MLP of the query and the bin shared by every bin ('conditioned')."""
    predictor_head_width: int = 256
    """Hidden width of the 'consistency' head's MLP denoiser and of the 'conditioned' offsets' MLP."""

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
            ("predictor_dropout", self.predictor_dropout, 0 <= self.predictor_dropout < 1, "in [0, 1)"),
            ("predictor_head", self.predictor_head, self.predictor_head in ("mse", "bins", "consistency"),
             "one of mse, bins, consistency"),
            ("predictor_bins", self.predictor_bins, isinstance(self.predictor_bins, int) and self.predictor_bins >= 2,
             "a whole number >= 2"),
            ("predictor_offset_weight", self.predictor_offset_weight, self.predictor_offset_weight >= 0, ">= 0"),
            ("predictor_offsets", self.predictor_offsets, self.predictor_offsets in ("linear", "conditioned"),
             "'linear' or 'conditioned'"),
            ("predictor_head_width", self.predictor_head_width, self.predictor_head_width >= 1, ">= 1")])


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
    keypose_sampling: str = "sample"
    """BiKC with a modal keypose head ('bins', 'consistency'): draw each new target from the head ('sample') or take its most probable answer ('mode'); each target is drawn once, when it is needed, and kept until arrival."""
    action_smoothing: int = 1
    """Window (steps, odd) of a centered moving average applied along time to every generated chunk before it is executed; 1 = off (the paper)."""
    temporal_ensemble: bool = True
    """ACT only: query every step and average all predictions for the current step (ACT's temporal ensembling); False: execute each chunk open-loop, one query every k steps."""
    ensemble_m: float = 0.01
    """ACT only: m of the ensembling weights w_i = exp(-m i), i = 0 the oldest prediction."""
