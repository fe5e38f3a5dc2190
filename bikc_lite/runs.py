"""Trained runs on disk for the lessons: find a checkpoint of a preset or train it, and its held-out data.

- :func:`run_folder`: ``data_root()/runs/<task>/<policy>``, where lesson policies live;
- :func:`checkpoint_preset`, :func:`load_or_train`: load a checkpoint trained with exactly
  this preset (name and every setting), task, policy and observation mode, else train one;
- :func:`default_source`, :func:`get_policy`: where a lesson's policy comes from: the shipped
  one (``data/pretrained``, :mod:`bikc_lite.pretrained`), one trained at the preset, or a
  folder of the student's own runs;
- :func:`heldout_sets`: the validation episodes of the split training used, as datasets
  normalized with the checkpoint's own normalizer;
- :func:`shipped_record`, :func:`evaluate_lesson`: a shipped policy's recorded evaluation where
  it answers the lesson's question exactly, with its first seeds run again live;
- :func:`lesson_device`, :func:`lesson_obs`, :func:`lesson_demos`: where the lessons train and
  run (a GPU when there is one), which observations they use (``$BIKC_LITE_OBS``), and the
  demos of that observation mode.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Sequence

from .config import PRESETS, TRAINING_SECTIONS, Preset, get_preset, preset_from_dict
from .utils import data_root


OBS_ENV = "BIKC_LITE_OBS"
"""Environment variable choosing the lessons' observations: 'state' (default) or 'image'."""


def lesson_device() -> str:
    """'cuda' when torch sees a GPU, else 'cpu': where the lessons train and where their policies act."""
    from .policies.policy import default_device

    return default_device()


def lesson_obs() -> str:
    """The lessons' observation mode: ``$BIKC_LITE_OBS`` ('state' or 'image'), 'state' when unset.

    'image' is the paper's setting (the preset's camera, e.g. with ``BIKC_LITE_PRESET=paper`` on
    a GPU); 'state' (joints and object poses) is what the lesson preset trains in minutes on a CPU.
    """
    from .policies.encoders import OBS_MODES

    mode = os.environ.get(OBS_ENV, "").strip() or "state"
    if mode not in OBS_MODES:
        raise ValueError(f"${OBS_ENV}={mode!r}: expected one of {', '.join(OBS_MODES)}")
    return mode


def lesson_demos(task: str, preset: Preset, obs_mode: str = "state", *, order: str | None = None,
                 progress: bool = False) -> Path:
    """The folder of the preset's scripted demos of ``task`` for ``obs_mode``, generated when missing.

    State demos live in ``data/demos/<task>``; image demos also store the preset's camera at
    ``preset.demos.image_size`` (``data/demos/<task>_<camera>_<H>x<W>``), which is what a policy
    with image observations trains on.
    """
    from .policies.encoders import OBS_MODES
    from .sim.demos import default_demo_dir, ensure_demos

    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode {obs_mode!r}: expected one of {', '.join(OBS_MODES)}")
    camera = preset.policy.camera if obs_mode == "image" else None
    size = tuple(preset.demos.image_size) if camera else None
    folder = default_demo_dir(task, camera, size, order=order)
    ensure_demos(task, preset.demos.episodes, preset.demos.seed, folder, camera=camera, image_size=size,
                 progress=progress, order=order)
    return folder


def run_folder(task: str, kind: str, order: str | None = None, belt_speed: float | None = None) -> Path:
    """``data_root()/runs/<task>/<kind>``, where trained lesson policies live (``<task>_order_<order>``
    for policies learned from one-arm-first Insertion demos, ``<task>_belt<mm/s>`` for demos with the
    belt at other than the task's default speed)."""
    from .sim.demos import belt_suffix

    name = task if order is None else f"{task}_order_{order}"
    return data_root() / "runs" / (name + belt_suffix(task, belt_speed)) / kind


def demos_belt_speed(task: str, demos) -> float | None:
    """The belt speed the episodes in the folder ``demos`` were recorded at (None for a task without a belt)."""
    from .aloha import task_spec
    from .data import list_episodes
    from .sim.demos import belt_speed_of

    return belt_speed_of(list_episodes(Path(demos)), task) if task_spec(task).belt_speed else None


def checkpoint_preset(folder) -> str | None:
    """Preset name stored in ``folder/policy.json`` (None when there is no readable checkpoint)."""
    meta = Path(folder) / "policy.json"
    if not (meta.is_file() and (Path(folder) / "policy.pt").is_file()):
        return None
    try:
        return json.loads(meta.read_text())["preset"]["name"]
    except (ValueError, KeyError, TypeError):
        return None


def _matches(folder: Path, task: str, kind: str, obs_mode: str, preset: Preset) -> bool:
    """True when ``folder`` holds a policy of this task/kind/obs trained with exactly this preset's
    training settings (the sections of :data:`~bikc_lite.config.TRAINING_SECTIONS`; evaluation
    settings such as epsilon are applied when the policy is loaded)."""
    if checkpoint_preset(folder) != preset.name:
        return False
    meta = json.loads((folder / "policy.json").read_text())
    try:  # compared after migration, so a checkpoint of an earlier version with the same settings matches
        stored = preset_from_dict(meta["preset"])
    except (KeyError, TypeError, ValueError):
        return False
    return _trains_alike(stored, preset) and (meta.get("task"), meta.get("kind"), meta.get("obs")) == (task, kind, obs_mode)


def _trains_alike(a: Preset, b: Preset) -> bool:
    """Whether ``a`` and ``b`` agree on every section that changes what ``train`` produces."""
    return all(getattr(a, s) == getattr(b, s) for s in TRAINING_SECTIONS)


def same_recipe(preset: Preset) -> str | None:
    """The name of the built-in preset that trains exactly like ``preset``, or None.

    Compares the sections that change what ``train`` produces (:data:`TRAINING_SECTIONS`), so a
    policy trained as ``lesson`` with ``--steps 40000`` is recognised as the ``reference`` recipe.
    Its own name wins when it still matches.
    """
    for name in sorted(PRESETS, key=lambda n: n != preset.name):   # its own name first
        if _trains_alike(PRESETS[name](), preset):
            return name
    return None


def _train_report(folder: Path, policy) -> dict:
    """``folder/train.json``, or the training info the checkpoint itself stores when it is missing."""
    path = Path(folder) / "train.json"
    return json.loads(path.read_text()) if path.is_file() else dict(policy.train_info)


def _set_flags(report: dict) -> str:
    """The run's ``--set`` overrides as they appear on its command line (' --set a=1 --set b=2'), or ''."""
    return "".join(f" --set {o}" for o in report.get("overrides") or ())


def load_or_train(task: str, kind: str, demos, preset: Preset | None = None, *, obs_mode: str = "state",
                  seed: int = 0, progress: bool = False, order: str | None = None, device: str | None = None):
    """A trained policy of ``kind`` for ``task``: loaded when a matching checkpoint exists, else trained.

    Looks in ``run_folder(task, kind)`` and then in ``<that>_<preset>`` for a checkpoint with
    the same preset (name and every setting), task, policy and observation mode. Otherwise trains one with
    :func:`bikc_lite.train.train_policy` on ``demos`` (preset-sized) and saves it in
    ``run_folder(task, kind)`` when that holds no policy yet, else in ``<that>_<preset>``
    (so a checkpoint of another preset is never overwritten). Training runs on
    :func:`lesson_device` (a GPU when there is one); the policy is returned on ``device``
    (default: the same).

    Returns ``(policy, report, message)``: the report is ``train.json`` (or the policy's
    stored training info) and the message says what happened.
    """
    from .policies import load_policy
    from .train import train_policy

    preset = preset or get_preset()
    main = run_folder(task, kind, order, demos_belt_speed(task, demos))  # a policy per belt speed of the demos
    alt = main.with_name(f"{kind}_{preset.name}")
    for folder in (main, alt):
        if _matches(folder, task, kind, obs_mode, preset):
            policy = load_policy(folder, task=task, obs_mode=obs_mode, kind=kind, device=device or lesson_device())
            policy.keypose_threshold = preset.eval.keypose_threshold  # this preset's evaluation rule
            policy.action_smoothing = preset.eval.action_smoothing
            return policy, _train_report(folder, policy), f"loaded {kind} ({preset.name} preset) from {folder}"
    # never write into a folder that holds anything (another preset's policy, or a run in progress)
    out = main if not main.exists() or not any(main.iterdir()) else alt
    print(f"no {preset.name} checkpoint of {kind} for {task} in {main}: training one "
          f"({preset.train.generator_steps} generator steps) ...", flush=True)
    t0 = time.perf_counter()
    policy, report = train_policy(task, kind, demos, out, preset=preset, obs_mode=obs_mode, seed=seed,
                                  progress=progress, overwrite=out == alt, device=lesson_device())
    if device is not None:
        policy.to(device)
    return policy, report, (f"trained {kind} ({preset.name} preset) in {time.perf_counter() - t0:.1f} s; "
                            f"saved to {out}")


SOURCE_ENV = "BIKC_LITE_POLICIES"
"""Environment variable naming the lessons' policy source ('pretrained', 'train' or a folder)."""
SHIPPED_PRESETS = ("lesson", "reference")
"""Presets whose notebooks load the shipped policies by default (they share every network size)."""


def default_source(preset: Preset | None = None, order: str | None = None, obs_mode: str = "state") -> str:
    """``$BIKC_LITE_POLICIES`` when set, else 'pretrained' for the lesson and reference presets
    with state observations when the project ships policies (of demos in ``order``, when given),
    else 'train' (the shipped policies all see states)."""
    import os

    from . import pretrained

    env = os.environ.get(SOURCE_ENV, "").strip()
    if env:
        return env
    preset = preset or get_preset()
    shipped = preset.name in SHIPPED_PRESETS and obs_mode == "state" and pretrained.available(order=order)
    return "pretrained" if shipped else "train"


def get_policy(task: str, kind: str, demos, preset: Preset | None = None, *, source: str = "train",
               obs_mode: str = "state", seed: int = 0, progress: bool = False, order: str | None = None,
               device: str | None = None):
    """The policy a lesson uses, from ``source``; returns ``(policy, report, message)`` like :func:`load_or_train`.

    ``device``: where the returned policy's networks live (default :func:`lesson_device`, a GPU
    when there is one; a notebook that feeds its own CPU batches to the networks asks for 'cpu').

    - ``'pretrained'``: the shipped policy of this task and kind (hashes checked; its own
      evaluation settings, so the notebook reproduces the manifest's numbers);
    - ``'train'``: :func:`load_or_train` at ``preset`` (trains when no matching checkpoint exists);
    - a folder: ``<folder>/<task>/<kind>`` (the layout of ``data/runs`` and ``data/pretrained``)
      or, when ``folder`` itself is a checkpoint of this task and kind, that checkpoint.

    ``order`` ('A', 'B', 'both'): the policy learned from one-arm-first Insertion demos of that
    order (``demos`` must then be such a folder; the shipped one is ``data/pretrained/<task>_order_<order>``).
    """
    from . import pretrained
    from .policies import load_policy

    if source == "train":
        return load_or_train(task, kind, demos, preset, obs_mode=obs_mode, seed=seed, progress=progress, order=order,
                             device=device)
    if source == "pretrained":
        e = pretrained.entry(task, kind, order=order)
        from .aloha import task_spec
        from .sim.demos import belt_suffix

        speed = demos_belt_speed(task, demos) if demos is not None and Path(demos).is_dir() else None
        shipped = e.get("belt_speed", task_spec(task).belt_speed)  # entries without one: the task's default
        if speed is not None and shipped is not None and abs(float(speed) - float(shipped)) > 1e-9:
            suffix = belt_suffix(task, shipped)
            raise ValueError(f"the shipped {task}/{kind} policy was trained with the belt at {float(shipped):.3f} m/s, "
                             f"these demos at {float(speed):.3f} m/s; use demos recorded at its speed (`demos --task "
                             f"{task}" + (f" --belt-speed {float(shipped):g}" if suffix else "") + "`) or "
                             f"source='train' to train policies at {float(speed):.3f} m/s")
        if e["obs"] != obs_mode:
            raise ValueError(f"the shipped {task}/{kind} policy sees {e['obs']!r} observations, not {obs_mode!r}; "
                             f"use source='train' for {obs_mode!r}")
        policy, e = pretrained.load(task, kind, device=device or lesson_device(), order=order)
        folder = pretrained.policy_dir(task, kind, order=order)
        report = _train_report(folder, policy)
        r = e["results"]
        recipe = same_recipe(policy.preset)
        named = f"{e['preset']} preset" + (f" = the {recipe} recipe" if recipe and recipe != e["preset"] else "")
        named += _set_flags(report)   # e.g. the denoising term
        return policy, report, (f"loaded the shipped {kind} ({named}, {e['steps']['generator']} generator "
                                f"steps, {100 * r['overall_success']:.0f}% on seeds {r['seed']}.."
                                f"{r['seed'] + r['episodes'] - 1}) from {folder}")
    root = Path(source).expanduser()
    folder = root / pretrained.folder_name(task, order) / kind
    if not (folder / "policy.json").is_file():
        if (root / "policy.json").is_file():
            folder = root
        else:
            raise FileNotFoundError(f"policy source {source!r}: neither {folder} nor {root} holds a checkpoint "
                                    f"(expected 'pretrained', 'train' or a folder with <task>/<policy>/policy.json)")
    policy = load_policy(folder, task=task, kind=kind, obs_mode=obs_mode, device=device or lesson_device())
    report = _train_report(folder, policy)
    return policy, report, f"loaded {kind} ({policy.preset.name} preset{_set_flags(report)}) from your folder {folder}"


def heldout_sets(task: str, demos, obs_keys: Sequence[str], normalizer, preset: Preset | None = None,
                 seed: int = 0) -> dict:
    """The validation episodes of the split :func:`bikc_lite.train.train_policy` used (by episode).

    Returns ``{"files", "episodes", "keypose": KeyposeDataset, "traj": TrajectoryDataset}``,
    both datasets normalized with ``normalizer`` (the checkpoint's own).
    """
    from . import datasets as ds
    from .data import list_episodes

    preset = preset or get_preset()
    files = [Path(p) for p in list_episodes(Path(demos))]  # the order make_datasets splits
    _, val_files = ds.split_episodes(files, preset.train.val_fraction, seed)
    if not val_files:
        raise ValueError(f"{demos}: the split leaves no validation episode (need at least 2 demos)")
    eps = ds.load_demo_episodes(val_files, obs_keys, task=task)
    pc = preset.policy
    return {"files": val_files, "episodes": eps,
            "keypose": ds.KeyposeDataset(eps, obs_keys, normalizer),
            "traj": ds.TrajectoryDataset(eps, obs_keys, normalizer, pc.obs_horizon, pc.horizon)}


EXECUTION_KEYS = ("keypose_threshold", "first_keypose_threshold", "action_smoothing", "temporal_ensemble",
                  "keypose_joints", "sampling_steps", "keypose_sampling", "keypose_intervention")
"""The ``eval --json`` fields that say how a policy's chunks were executed (:func:`shipped_record` compares them)."""


def shipped_record(task: str, kind: str, policy, episodes: int, seed: int, steps: int, *,
                   order: str | None = None, belt_speed: float | None = None) -> dict | None:
    """The shipped policy's recorded evaluation (its ``eval.json``) when it answers exactly this question, else None.

    Exactly: the same first seed, number of episodes and episode length, and the execution ``policy``
    has now (:data:`EXECUTION_KEYS`: switching thresholds, smoothing, ensembling, sampling steps, no
    keypose intervention), and on a belt the same speed (``belt_speed``; None: the task's default).
    A record written before a field existed counts as that field's default, None. The record is of the shipped files themselves (``pretrained add`` evaluates the stored
    copy, one episode at a time), and :func:`bikc_lite.pretrained.load` checks their hashes.
    """
    from . import pretrained
    from .aloha import task_spec
    from .evaluate import json_report

    path = pretrained.policy_dir(task, kind, order=order) / "eval.json"
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    now = json_report({"task": task}, policy, "")
    if (record.get("task"), record.get("seed"), record.get("episodes"), record.get("steps")) != (task, seed, episodes, steps):
        return None
    if any(record.get(k) != now[k] for k in EXECUTION_KEYS):
        return None
    speed = task_spec(task).belt_speed if belt_speed is None else belt_speed
    if speed and (record.get("belt_speed") is None or abs(float(record["belt_speed"]) - float(speed)) > 1e-9):
        return None
    return record


def evaluate_lesson(policy, task: str, kind: str, episodes: int, seed: int, *, steps: int, source: str,
                    live: int = 10, order: str | None = None, timed_episodes: int = 0, **kw) -> tuple[dict, list]:
    """The closed-loop results a lesson shows: ``(report, rollouts)``.

    With ``source='pretrained'`` and a :func:`shipped_record` of exactly these ``episodes``, the rates
    are the record's and only the first ``live`` seeds run here, in lockstep: their rollouts (for
    videos and plots) and this machine's times (the first ``timed_episodes`` again one at a time,
    :func:`bikc_lite.evaluate.evaluate_policy`). The report then has ``"recorded": True`` and
    ``"live"``: the live episodes' max rewards and success, to compare with the record's first
    seeds. Otherwise all ``episodes`` run here in lockstep (``"recorded": False``). ``kw`` goes to
    :func:`bikc_lite.evaluate.evaluate_policy` (videos, frame_stride, belt_speed, ...).
    """
    from .evaluate import TIME_KEYS, evaluate_policy

    if live < 1:
        raise ValueError(f"live must be at least 1 episode, got {live}")
    record = (shipped_record(task, kind, policy, episodes, seed, steps, order=order, belt_speed=kw.get("belt_speed"))
              if source == "pretrained" else None)
    n = episodes if record is None else min(live, episodes)
    rep, rollouts = evaluate_policy(policy, task, n, seed, steps=steps, progress=False, batch=n,
                                    timed_episodes=min(timed_episodes, n), **kw)
    if record is None:
        return {**rep, "recorded": False}, rollouts
    times = {k: rep[k] for k in TIME_KEYS + ("timed_episodes",) if k in rep}
    live_part = {"episodes": n, "max_reward_per_episode": rep["max_reward_per_episode"],
                 "overall_success": rep["overall_success"]}
    return {**record, **times, "recorded": True, "live": live_part}, rollouts


def describe_lesson_eval(report: dict) -> str:
    """One line on where :func:`evaluate_lesson`'s rates come from, and how the live episodes compare."""
    n = report["episodes"]
    first = f"seeds {report['seed']}..{report['seed'] + n - 1}"
    if not report.get("recorded"):
        return f"{n} episodes run here ({first})"
    live = report["live"]
    k = live["episodes"]
    same = sum(a == b for a, b in zip(live["max_reward_per_episode"], report["max_reward_per_episode"][:k]))
    return (f"{n} episodes from the shipped policy's recorded evaluation ({first}); the first {k} run again here: "
            f"{100 * live['overall_success']:.0f}% of {k}, the same max reward as the record on {same} of {k}")
