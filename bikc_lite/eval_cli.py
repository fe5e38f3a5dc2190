"""The ``eval`` command line: its options (the evaluation settings shared with ``diagnose``), the checks
made before any rollout, real-time wrapping, and the results file, summary and videos.

The rollouts and the report are :mod:`bikc_lite.evaluate`'s (called through the module, so tests
can replace :func:`~bikc_lite.evaluate.evaluate_policy`).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Sequence

from . import evaluate as E
from .aloha import task_names, task_spec
from .config import EvalConfig
from .evaluate import check_batch, check_workers, json_report, rollout_steps
from .utils import check_writable, write_json, write_json_or_print


def demo_seeds_of(checkpoint_meta: dict) -> set[int]:
    """Seeds of the demonstrations a checkpoint was trained on (from the demos' summary.json)."""
    demos = (checkpoint_meta.get("train") or {}).get("demos")
    if not demos:
        return set()
    summary = Path(demos) / "summary.json"
    if not summary.is_file():
        return set()
    s = json.loads(summary.read_text())
    return set(range(int(s["seed"]), int(s["seed"]) + int(s["episodes"])))


def add_settings_arguments(p) -> None:
    """The evaluation settings of a loaded policy, one option set for ``eval`` and ``diagnose``
    (:func:`apply_settings` checks and applies them)."""
    p.add_argument("--epsilon", type=float, default=None,
                   help="BiKC keypose switching threshold (default: the checkpoint preset's eval.keypose_threshold)")
    p.add_argument("--epsilon-first", type=float, default=None,
                   help="BiKC: a separate threshold for arriving at the first predicted target only, e.g. 0.3 "
                        "(default: the checkpoint preset's eval.first_keypose_threshold, unset: --epsilon for all)")
    p.add_argument("--action-smoothing", type=int, default=None, metavar="W",
                   help="moving-average window applied to each chunk before execution, odd, 1 = off "
                        "(default: the checkpoint preset's eval.action_smoothing)")
    p.add_argument("--keypose-joints", default=None, choices=("all", "arms"),
                   help="BiKC's arrival test on all 14 joints (the paper) or the 12 arm joints "
                        "(default: the checkpoint preset's eval.keypose_joints)")
    p.add_argument("--no-ensemble", action="store_true",
                   help="ACT: execute each chunk open-loop, one query every k steps (default: the checkpoint "
                        "preset's eval.temporal_ensemble, a query every step)")
    p.add_argument("--sampling-steps", type=int, default=None, metavar="K",
                   help="network calls per chunk: K-step consistency sampling for BiKC and CP (default 1, the paper's), "
                        "K DDIM steps for DP (default diffusion.eval_steps); ACT has one")
    p.add_argument("--keypose-sampling", default=None, choices=("sample", "mode"),
                   help="BiKC with a modal keypose head (policy.predictor_head bins or consistency): draw each new "
                        "target (sample) or take the head's most probable one (mode) (default: the checkpoint "
                        "preset's eval.keypose_sampling)")
    p.add_argument("--keypose", default=None, choices=("predicted", "frozen", "oracle"),
                   help="BiKC intervention: where the targets come from: the predictor (default), the first prediction "
                        "never replaced (frozen), or the keyposes of a scripted demonstration from the same seed (oracle)")
    p.add_argument("--keypose-noise", type=float, default=None, metavar="RAD",
                   help="BiKC intervention: Gaussian noise (std, rad) added to the 12 arm joints of every target")
    p.add_argument("--keypose-order", default=None, choices=("A", "B"),
                   help="with --keypose oracle on Insertion: the keyposes of a demonstration recorded in this order "
                        "(A = left arm first, B = right arm first; default: both arms together)")


def check_settings(*, epsilon=None, epsilon_first=None, action_smoothing=None, keypose_joints=None,
                   no_ensemble: bool = False, sampling_steps=None, keypose=None, keypose_noise=None,
                   keypose_order=None, keypose_sampling=None, task: str | None = None) -> None:
    """The value checks of :func:`apply_settings`, for before a policy is loaded (with ``task``, the
    evaluation's, also whether ``keypose_order`` exists for it)."""
    from .policies import check_smoothing
    from .policies.policy import check_sampling_steps

    for flag, v in (("--epsilon", epsilon), ("--epsilon-first", epsilon_first)):
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{flag} must be a finite number > 0, got {v}")
    if keypose_joints is not None and keypose_joints not in ("all", "arms"):
        raise ValueError(f"--keypose-joints must be 'all' or 'arms', got {keypose_joints!r}")
    if action_smoothing is not None:
        check_smoothing(action_smoothing)
    if keypose_sampling is not None:
        from .policies.policy import check_keypose_sampling

        check_keypose_sampling(keypose_sampling)
    if sampling_steps is not None:
        check_sampling_steps(sampling_steps, "--sampling-steps")
    if keypose is not None or keypose_noise is not None or keypose_order is not None:
        intervention(keypose, keypose_noise, keypose_order)
    if keypose_order is not None and task is not None:
        _check_keypose_order(task, keypose_order)


def _check_keypose_order(task: str, order: str) -> None:
    from .sim.scripted import check_order

    try:
        check_order(task, order)
    except ValueError as exc:
        raise ValueError(f"--keypose-order: {exc}") from None


def intervention(keypose=None, keypose_noise=None, keypose_order=None):
    """The :class:`~bikc_lite.interventions.KeyposeIntervention` of ``--keypose`` / ``--keypose-noise`` /
    ``--keypose-order`` (None when none is given)."""
    from .interventions import KeyposeIntervention

    if keypose is None and keypose_noise is None and keypose_order is None:
        return None
    if keypose_order is not None and keypose != "oracle":
        raise ValueError(f"--keypose-order needs --keypose oracle (it picks the demonstration whose keyposes the "
                         f"oracle gives); got --keypose {keypose or 'predicted (the default)'}")
    try:
        return KeyposeIntervention(keypose or "predicted", 0.0 if keypose_noise is None else float(keypose_noise),
                                   order=keypose_order)
    except ValueError as exc:
        raise ValueError(f"--keypose / --keypose-noise / --keypose-order: {exc}") from None


def apply_settings(policy, **settings) -> None:
    """Check the evaluation settings (each None: the checkpoint preset's) and set them on ``policy``:
    ``epsilon``, ``epsilon_first``, ``action_smoothing``, ``keypose_joints``, ``no_ensemble``,
    ``sampling_steps``, the options of :func:`add_settings_arguments` by their names (also for notebooks)."""
    check_settings(**settings, task=policy.task)
    get = settings.get
    if get("sampling_steps") is not None:
        from .policies.registry import KINDS

        if not KINDS[policy.kind].samples_chunks:
            raise ValueError(f"--sampling-steps does not apply to {KINDS[policy.kind].title} (one decoder pass per chunk)")
        policy.sampling_steps = get("sampling_steps")
    if get("action_smoothing") is not None:
        policy.action_smoothing = get("action_smoothing")
    if get("epsilon") is not None:
        policy.keypose_threshold = float(get("epsilon"))
    if get("epsilon_first") is not None:
        policy.first_keypose_threshold = float(get("epsilon_first"))
    if get("no_ensemble"):
        policy.temporal_ensemble = False
    if get("keypose_joints") is not None:
        policy.keypose_joints = get("keypose_joints")
    if get("keypose_sampling") is not None:
        if not getattr(policy, "modal_keypose", False):
            raise ValueError(f"--keypose-sampling applies to BiKC with a modal keypose head (policy.predictor_head "
                             f"bins or consistency); this {policy.kind} policy's predictor is "
                             f"{getattr(getattr(policy, 'predictor', None), 'head_kind', 'absent')}")
        policy.keypose_sampling = get("keypose_sampling")
    iv = intervention(get("keypose"), get("keypose_noise"), get("keypose_order"))
    if iv is not None:
        if getattr(policy, "predictor", None) is None:
            raise ValueError(f"--keypose, --keypose-noise and --keypose-order apply to BiKC (a policy with a keypose "
                             f"predictor), not {policy.kind}")
        policy.keypose_intervention = iv
        policy.reset()


def settings_of(args) -> dict:
    """The :func:`apply_settings` keywords of parsed ``eval`` / ``diagnose`` options."""
    return {k: getattr(args, k) for k in ("epsilon", "epsilon_first", "action_smoothing", "keypose_joints",
                                          "no_ensemble", "sampling_steps", "keypose", "keypose_noise", "keypose_order",
                                          "keypose_sampling")}


def add_arguments(p) -> None:
    p.add_argument("--task", required=True, help=" | ".join(task_names()))
    p.add_argument("--checkpoint", required=True, help="folder written by `train`")
    p.add_argument("--episodes", type=int, default=None, help="rollouts (default: the checkpoint preset's eval.episodes, 50)")
    p.add_argument("--seed", type=int, default=None,
                   help="first evaluation seed (default: the checkpoint preset's eval.seed, 1000)")
    p.add_argument("--steps", type=int, default=None,
                   help="steps per rollout (default: the task's, 400 transfer, 500 insertion, capped by eval.max_steps)")
    p.add_argument("--json", required=True, help="where to write the results")
    p.add_argument("--videos", type=int, default=0, help="record the first K rollouts")
    p.add_argument("--video-dir", default=None, help="folder for the videos (default: beside --json)")
    add_settings_arguments(p)
    p.add_argument("--realtime", action="store_true",
                   help="the world does not wait: inference time costs control steps (bikc_lite/realtime.py)")
    p.add_argument("--latency", default="measured", metavar="measured|paper|MS",
                   help="with --realtime: each call's measured time, the paper's GPU latency of this policy "
                        "(BiKC 26, CP 23, DP 114, ACT 26 ms), or a fixed number of ms")
    p.add_argument("--lead", type=int, default=0, help="with --realtime: request each chunk this many steps early")
    p.add_argument("--blocking", action="store_true",
                   help="with --realtime: a synchronous loop, the arm holds still during each inference and then "
                        "executes the chunk from its start (default: it goes on executing while the next chunk is computed)")
    p.add_argument("--batch", type=int, default=None, metavar="N",
                   help="step N episodes in lockstep with one batched generator call (paused, or --realtime "
                        "with a fixed --latency; the same episodes, each with its own noise and delays; latencies "
                        "become those of batched calls). "
                        f"Default: the whole block, at most {E.AUTO_BATCH['state']} episodes at once "
                        f"({E.AUTO_BATCH['image']} with image observations); 1 with --realtime --latency measured; "
                        "--batch 1 measures one episode's latency per call")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="evaluate the seeds in N parallel processes of one math thread each (not with "
                        "--realtime --latency measured)")
    p.add_argument("--belt-speed", type=float, default=None, metavar="M/S",
                   help="tasks with a belt (conveyor): its speed; default: the speed of the demos the policy was "
                        "trained on (the task's 0.074 for policies that do not record one)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --json file and existing videos of the same seeds")
    p.add_argument("--no-progress", action="store_true")


def _video_paths(vdir: Path, seed: int, episodes: int, videos: int) -> list[Path]:
    """The files ``eval --videos`` writes: one ``rollout_seed<seed>.mp4`` per recorded rollout."""
    return [vdir / f"rollout_seed{seed + i}.mp4" for i in range(max(0, min(videos, episodes)))]


def check_video_outputs(paths: Sequence[Path], vdir: Path, *, overwrite: bool, label: str) -> None:
    """Before any rollout: ``vdir`` is (or can become) a writable folder and no video in ``paths``
    clashes with an existing file (replaced only with ``overwrite``). ``label`` names the folder
    in the errors (the flag it came from)."""
    if not paths:
        return
    if vdir.exists() and not vdir.is_dir():
        raise NotADirectoryError(f"{label} {vdir} is a file, not a folder; choose a folder for the videos")
    folders = [p for p in paths if p.is_dir()]
    if folders:
        raise IsADirectoryError(f"video path {folders[0]} is a folder; move it away or choose another {label}")
    clash = [p.name for p in paths if p.exists()]
    if clash and not overwrite:
        raise FileExistsError(f"{label} {vdir} already holds {', '.join(clash)}; pass --overwrite to replace "
                              f"{'it' if len(clash) == 1 else 'them'}, or choose another --video-dir")
    check_writable(paths[0], overwrite=True, what=f"video file (in {label})")


def summary_lines(report: dict) -> list[str]:
    """The two lines ``eval`` prints: per-stage success and overall; latency per chunk."""
    names = report["stage_names"]
    rates = ", ".join(f"{n} {100 * report['stage_success'][n]:.0f}%" if report["stage_success"][n] is not None
                      else f"{n} -" for n in names)
    lat = report["latency_ms"]
    ms = "-" if lat["mean"] is None else (f"p50 {lat['p50']:.2f} ms, p95 {lat['p95']:.2f} ms, max {lat['max']:.2f} ms, "
                                          f"mean {lat['mean']:.2f} ms")
    kp = (report.get("latency_ms_by_call") or {}).get("with_keypose") or {}
    if kp.get("n"):
        ms += f" (the {kp['n']} calls that also predicted a keypose: p50 {kp['p50']:.2f} ms, max {kp['max']:.2f} ms)"
    overall = f"overall {100 * report['overall_success']:.0f}% of {report['episodes']}"
    if report.get("belt_speed") is not None:
        overall += f", belt at {report['belt_speed']:.3f} m/s"
    batch = report.get("batch", 1)
    per = (f"latency per batched call ({batch} episodes in lockstep; not one robot's latency: --batch 1 measures it)"
           if batch > 1 else "latency per chunk")
    lines = [f"{report['policy']} on {report['task']}: {rates}; {overall}", f"{per}: {ms}"]
    if "realtime" in report:
        rt = report["realtime"]
        lines.append(f"real time, {rt.get('execution', 'asynchronous')} ({'measured' if rt['latency_ms'] == 'measured' else str(rt['latency_ms']) + ' ms'} "
                     f"latency, lead {rt['lead']}): delay mean {rt['delay_steps']['mean']:.2f} / max "
                     f"{rt['delay_steps']['max']} steps, {rt['idle_steps_per_episode']:.1f} idle steps and "
                     f"{rt['dropped_actions_per_episode']:.1f} dropped actions per episode, "
                     f"episode {report['duration_s']['mean']:.1f} s of wall time")
    if "modes" in report:
        h, won = report["modes"]["histogram"], report["modes"]["success_by_mode"]
        lines.append("grasp order (bikc_lite/modes.py): " + ", ".join(f"{m} {h[m]} ({won[m]} successful)" for m in h))
        if "reach_histogram" in report["modes"]:
            lines.append("reach order (which gripper opened first): "
                         + ", ".join(f"{m} {v}" for m, v in report["modes"]["reach_histogram"].items()))
    return lines


def _check_args(args) -> Path:
    """What can be checked before loading anything; returns the --json path."""
    out = check_writable(args.json, overwrite=args.overwrite, what="--json", flag="--overwrite")
    task_spec(args.task)
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be a positive number of steps per rollout, got {args.steps}")
    if not args.realtime and (args.latency != "measured" or args.lead or args.blocking):
        raise ValueError("--latency, --lead and --blocking only apply with --realtime")
    if args.realtime and args.blocking and args.lead:
        raise ValueError("--lead does not apply to --blocking (the arm waits for every chunk)")
    if getattr(args, "belt_speed", None) is not None:
        from .sim.tasks import check_belt_speed

        check_belt_speed(args.task, args.belt_speed)
    return out


def belt_speed_for(policy, task: str, asked: float | None) -> float | None:
    """The belt speed to evaluate ``policy`` at on ``task`` (None: the task has no belt): ``asked``, or the
    speed of the demos it was trained on (``train.json``'s belt_speed; the task's default when it records
    none). Says so on stderr when the two differ: a policy evaluated at a speed it never saw."""
    from .sim.tasks import check_belt_speed

    default = task_spec(task).belt_speed
    if not default:
        return None
    trained = policy.train_info.get("belt_speed", default) if policy.train_info.get("task") in (None, task) else None
    speed = check_belt_speed(task, trained if asked is None else asked)
    if trained is not None and abs(float(trained) - speed) > 1e-9:
        print(f"note: this policy was trained on demos with the belt at {float(trained):.3f} m/s; evaluating it at "
              f"{speed:.3f} m/s", file=sys.stderr)
    return speed


def realtime_wrapped(policy, latency: str, lead: int = 0, blocking: bool = False):
    """``policy`` executed in real time (:mod:`bikc_lite.realtime`): ``latency`` 'measured', 'paper' (the
    kind's Table 2 latency) or a number of ms; asynchronous, or with ``blocking`` synchronous."""
    from .realtime import PAPER_LATENCY_MS, BlockingPolicy, RealTimePolicy

    if latency == "measured":
        ms = None
    elif latency == "paper":
        ms = PAPER_LATENCY_MS[policy.kind]
    else:
        try:
            ms = float(latency)
        except ValueError:
            raise ValueError(f"--latency must be 'measured', 'paper' or a number of ms, got {latency!r}") from None
    return BlockingPolicy(policy, latency_ms=ms) if blocking else RealTimePolicy(policy, latency_ms=ms, lead=lead)


def _seeds(args, ec) -> tuple[int, int]:
    episodes = ec.episodes if args.episodes is None else args.episodes
    seed = ec.seed if args.seed is None else args.seed
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    if seed < 0 or seed + episodes - 1 > 2**32 - 1:
        raise ValueError(f"--seed {seed} with {episodes} episodes uses seeds {seed}..{seed + episodes - 1}; "
                         f"seeds must lie in 0..2**32 - 1")
    from .policies import read_checkpoint_meta

    clash = demo_seeds_of(read_checkpoint_meta(args.checkpoint)) & set(range(seed, seed + episodes))
    if clash:
        raise ValueError(f"evaluation seeds {min(clash)}..{max(clash)} were demonstration seeds of this checkpoint; "
                         f"choose --seed outside them (e.g. {EvalConfig.seed})")
    return episodes, seed


def _video_plan(args, out: Path, seed: int, episodes: int) -> Path:
    vdir = Path(args.video_dir) if args.video_dir else out.parent / (out.stem + "_videos")
    videos = _video_paths(vdir, seed, episodes, args.videos)
    if any(v.resolve() == out.resolve() for v in videos):
        raise ValueError(f"--json {out} is also the path of a video; choose another --json or --video-dir")
    check_video_outputs(videos, vdir, overwrite=args.overwrite,
                        label="--video-dir" if args.video_dir else f"video folder (beside --json {out})")
    if videos:
        from .viz import _ensure_ffmpeg

        _ensure_ffmpeg()  # a missing encoder is said now, not after the rollouts
    return vdir


def _write_results(out: Path, report: dict, recorded: list, vdir: Path, overwrite: bool) -> None:
    """The JSON first (printed in full to stdout if it cannot be written), then the summary, the
    videos last: neither a failing video nor a closed stdout (`| head`) loses a result."""
    from .viz import save_video

    try:
        write_json_or_print(out, report)
    except OSError:
        print("\n".join(summary_lines(report)), flush=True)
        raise
    for line in summary_lines(report):
        print(line, flush=True)
    print(f"wrote {out}")
    written = []
    try:
        for path, frames in recorded:
            written.append(str(save_video(path, frames, fps=50, overwrite=overwrite)))
    except BaseException:
        report["videos"] = written  # the JSON lists only the videos that exist
        with contextlib.suppress(OSError):
            write_json(out, report)
        print(f"note: the results are in {out}; only {len(written)} of {len(recorded)} videos were written",
              file=sys.stderr)
        raise
    if recorded:
        print(f"wrote {len(recorded)} video{'s' if len(recorded) > 1 else ''} in {vdir}")


def main(args) -> int:
    from .policies import load_policy

    # Everything that can be checked is checked here, before the (minutes of) rollouts.
    out = _check_args(args)
    check_settings(**settings_of(args), task=args.task)
    policy = load_policy(args.checkpoint, task=args.task)
    apply_settings(policy, **settings_of(args))
    if args.realtime:
        policy = realtime_wrapped(policy, args.latency, args.lead, args.blocking)
    check_workers(args.workers, policy)
    episodes, seed = _seeds(args, policy.preset.eval)
    args.batch = E.auto_batch(policy, episodes) if args.batch is None else check_batch(args.batch, policy)
    steps = rollout_steps(args.task, policy.preset.eval, args.steps)
    vdir = _video_plan(args, out, seed, episodes)
    report, rollouts = E.evaluate_policy(policy, args.task, episodes, seed, steps=steps,
                                       videos=args.videos, progress=not args.no_progress, batch=args.batch,
                                       workers=args.workers,
                                       belt_speed=belt_speed_for(policy, args.task, args.belt_speed))
    report = json_report(report, policy, str(Path(args.checkpoint).resolve()))
    recorded = [(vdir / f"rollout_seed{r.seed}.mp4", r.frames) for r in rollouts if r.frames]
    if args.videos:
        report["videos"] = [str(path) for path, _ in recorded]
    _write_results(out, report, recorded, vdir, args.overwrite)
    return 0
