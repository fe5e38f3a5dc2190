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


from .config_sections import (  # noqa: E402,F401  (the sections; re-exported)
    CONSISTENCY_TRAININGS, ACTConfig, ConsistencyConfig, DemoConfig, DiffusionConfig, EvalConfig, PolicyConfig,
    ToyConfig, TrainConfig, _require,
)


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
