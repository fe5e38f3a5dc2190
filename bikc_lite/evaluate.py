"""Closed-loop evaluation in simulation (paper Sec. 5); its command line is :mod:`bikc_lite.eval_cli`.

N rollouts on seeds S, S+1, ... (never the demonstration seeds), ``eval_steps`` of the
task (:data:`bikc_lite.aloha.TASKS`: 400 for Transfer, 500 for Insertion) by default.
Per episode: the maximum staged reward, which sub-stages it reached (a stage is reached
when max reward >= its level in the task's ``stage_rewards``), the inference latency of
every chunk (predictor calls included) and the wall duration. The command's defaults
(episodes, first seed, rollout cap, BiKC's epsilon) come from the checkpoint preset's
``eval`` section (:class:`bikc_lite.config.EvalConfig`). Per-stage success as the paper reports it —
successes of a stage over successes of the stage before, so the overall rate is their
product — and cumulatively (fraction of all episodes reaching the stage).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .aloha import task_spec
from .config import EvalConfig
from .eval_settings import AUTO_BATCH, auto_batch, check_batch, check_workers, is_realtime  # noqa: F401  (the API)
from .utils import versions
from .utils import progress as progress_bar


def rollout_steps(task: str, eval_cfg: EvalConfig | None = None, steps: int | None = None) -> int:
    """Steps of one evaluation rollout: ``steps`` when given, else the task's ``eval_steps`` capped
    by ``eval_cfg.max_steps``. A ValueError for a non-positive count."""
    if steps is None:
        steps = task_spec(task).eval_steps
        cap = eval_cfg.max_steps if eval_cfg is not None else None
        steps = min(steps, cap) if cap is not None else steps
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps per rollout must be a positive integer, got {steps!r}")
    return steps


def reached_counts(max_rewards: Sequence[int], stage_rewards: Sequence[int]) -> list[int]:
    """Episodes that reached each stage (max reward >= its level): one count per stage."""
    r = np.asarray(max_rewards)
    return [int((r >= lvl).sum()) for lvl in stage_rewards]


def stage_rates(max_rewards: Sequence[int], stage_rewards: Sequence[int],
                stage_names: Sequence[str]) -> tuple[dict, dict, float]:
    """(conditional per-stage rates, cumulative rates, overall success) from per-episode max rewards.

    Stage i is reached when max reward >= stage_rewards[i]. Conditional rate of stage i =
    #reached(i) / #reached(i-1) (stage 0: over all episodes); it is None when no episode
    reached stage i-1 (zero attempts). Cumulative rate = #reached(i) / #episodes. Overall
    = cumulative rate of the last stage = product of the conditional rates.
    """
    n = len(max_rewards)
    if n == 0:
        raise ValueError("stage_rates: no episodes")
    reached = reached_counts(max_rewards, stage_rewards)
    cond, cum = {}, {}
    prev = n
    for name, k in zip(stage_names, reached):
        cond[name] = (k / prev) if prev > 0 else None
        cum[name] = k / n
        prev = k
    return cond, cum, reached[-1] / n


@dataclass
class Rollout:
    """One closed-loop episode."""

    seed: int
    rewards: list[int]
    """Staged reward per step."""
    latencies_ms: list[float]
    """Wall time of every chunk inference (predictor calls included)."""
    duration_s: float
    """Wall time of the whole episode (inference + physics + rendering)."""
    qpos: np.ndarray
    """(T, 14) joint positions observed at each step."""
    targets: list = field(default_factory=list)
    """BiKC's keypose events: (step, target (14,), deviation)."""
    frames: list = field(default_factory=list)
    """Video frames (H, W, 3) when recorded."""
    object_poses: np.ndarray | None = None
    """(T, D) object poses observed at each step (xyz + quat wxyz per object)."""
    keypose_calls: list = field(default_factory=list)
    """Per entry of ``latencies_ms``: whether that inference also predicted a keypose (BiKC)."""
    realtime: dict | None = None
    """Real-time execution only (:class:`bikc_lite.realtime.RealTimePolicy`): delays per request, idle steps, dropped actions."""

    @property
    def max_reward(self) -> int:
        return int(max(self.rewards)) if self.rewards else 0


def rollout(policy, task, seed: int, steps: int, *, record: bool = False, camera: str = "top",
            size: tuple[int, int] = (240, 320), ghost=None, frame_stride: int = 1) -> Rollout:
    """Run ``policy`` (``reset()``, ``select_action(obs)``) in ``task`` from ``reset(seed)``.

    With ``record``, frames from ``camera`` are kept, one every ``frame_stride`` steps (steps
    0, s, 2s, ...: a video shown at 1/s of the control rate then plays in real time, and each
    skipped frame saves its renders); with a ``ghost`` task (a second
    instance of the same task), BiKC's current target keypose is drawn over each frame as
    the outline of a ghost of the arms, green (left) and orange (right) (:func:`bikc_lite.viz.tint_ghost`).
    A blocking policy (:class:`bikc_lite.realtime.BlockingPolicy`) runs until it has executed
    ``steps`` actions, so its episode has ``steps`` + its idle steps world steps (at most 4 x steps).
    """
    from .viz import label_frames, tint_ghost

    if int(frame_stride) != frame_stride or frame_stride < 1:
        raise ValueError(f"frame_stride must be a whole number >= 1, got {frame_stride!r}")
    ghost_arms = ghost.arm_geoms() if ghost is not None else None
    obs = task.reset(seed)
    policy.reset(seed)
    rewards, qpos, poses, frames = [], [], [], []
    t0 = time.perf_counter()
    needs_images = getattr(policy, "obs_mode", "state") == "image"
    blocking = bool(getattr(policy, "blocking", False))
    # a blocking loop runs until the policy has executed `steps` actions (at most 4x as many world steps)
    for step in range(4 * steps if blocking else steps):
        if blocking and policy.executed >= steps:
            break
        qpos.append(np.asarray(obs["qpos"]).copy())
        poses.append(np.asarray(obs["object_poses"]).copy())
        action = policy.select_action(obs)
        obs, reward = task.step(action, images=needs_images)
        rewards.append(int(reward))
        if record and step % frame_stride == 0:
            frame = task.render(camera, *size)
            target = getattr(policy, "target_keypose", None)
            if ghost is not None and target is not None:
                ghost.set_kinematic_state(target, task.object_poses)
                frame = tint_ghost(frame, ghost.render(camera, *size), ghost.render_segmentation(camera, *size),
                                   ghost_arms)
            frames.append(frame)
    duration = time.perf_counter() - t0
    events = [(e.step, e.target, e.deviation) for e in getattr(policy, "keypose_events", [])]
    if frames:
        best = max(rewards)
        mark = "SUCCESS" if best >= task.stage_rewards[-1] else "fail"
        frames = list(label_frames(np.stack(frames), f"seed {seed}: {mark} (max reward {best})"
                                   + ("  ghost = target keypose" if ghost is not None else "")))
    stats = policy.episode_stats() if hasattr(policy, "episode_stats") else None
    lat = list(getattr(policy, "latencies_ms", []))
    calls = list(getattr(policy, "keypose_calls", []))
    calls = calls if len(calls) == len(lat) else [False] * len(lat)
    return Rollout(seed, rewards, lat, duration, np.asarray(qpos), events, frames, np.asarray(poses),
                   calls, stats)


def _batched_chunks(policy, pols: list, ids: list[int]) -> dict[int, np.ndarray]:
    """One generator call for the episodes ``pols`` whose chunk is due: each one's inputs (its keypose
    target updated), the batched sample with each one's torch generator, each one's finished chunk by id."""
    import torch

    tc = time.perf_counter()
    n_events = [len(p.keypose_events) for p in pols]
    inputs = [p.chunk_inputs() for p in pols]
    hist = {k: torch.cat([h[k] for h, _ in inputs]) for k in inputs[0][0]}
    target = torch.cat([t for _, t in inputs]) if inputs[0][1] is not None else None
    out = policy.generator.sample(hist, target, rng=[p._rng for p in pols], steps=policy.sampling_steps)
    ms = (time.perf_counter() - tc) * 1000
    chunks = {}
    for j, (i, p) in enumerate(zip(ids, pols)):
        chunks[i] = p.finish_chunk(out[j])
        p.latencies_ms.append(ms)
        p.keypose_calls.append(len(p.keypose_events) > n_events[j])
    return chunks


def rollout_batch(policy, tasks: Sequence, seeds: Sequence[int], steps: int, *, videos: int = 0,
                  camera: str = "top", size: tuple[int, int] = (240, 320), ghost=None,
                  frame_stride: int = 1) -> list[Rollout]:
    """:func:`rollout` of ``len(seeds)`` episodes stepped in lockstep, one task instance each.

    At every control step the episodes whose chunk is due (every step for ACT with temporal
    ensembling) are served by one batched generator call; each keeps its own history, action
    queue, keypose target (BiKC's arrival test and predictor run per episode) and torch
    generator, seeded as :meth:`Policy.reset` seeds it alone, so every episode draws the noise
    it would draw alone. The first ``videos`` episodes keep frames (with the ghost, as
    :func:`rollout`). Latencies are the wall times of the batched calls an episode took part
    in (not one robot's latency). A real-time wrapper with a fixed latency runs the same way
    (each episode keeps its own delays and queue; a blocking episode drops out once it has
    executed ``steps`` actions); one timed by each call's measured latency is refused.
    """
    import copy

    from .viz import label_frames, tint_ghost

    check_batch(len(seeds), policy)
    inner = policy.policy if is_realtime(policy) else policy
    if not hasattr(inner, "chunk_inputs"):
        raise ValueError(f"batched rollouts need a bikc_lite Policy, got {type(inner).__name__}: use batch 1")
    if len(tasks) != len(seeds):
        raise ValueError(f"{len(tasks)} tasks for {len(seeds)} seeds")
    needs_images = getattr(policy, "obs_mode", "state") == "image"
    blocking = bool(getattr(policy, "blocking", False))
    ghost_arms = ghost.arm_geoms() if ghost is not None else None
    agents, pols = [], []  # per episode: what steps it (the policy, or its wrapper) and the Policy inside
    for seed in seeds:
        a = copy.copy(policy)  # shares the networks and settings; reset gives it its own episode state
        if policy is not inner:  # a wrapper's copy gets its own copy of the policy inside
            a.policy = copy.copy(inner)
        a.reset(seed)
        agents.append(a)
        pols.append(a if policy is inner else a.policy)
    obs = [t.reset(s) for t, s in zip(tasks, seeds)]
    n = len(seeds)
    rewards, qpos, poses, frames = ([[] for _ in range(n)] for _ in range(4))
    t0 = time.perf_counter()
    for step in range(4 * steps if blocking else steps):
        live = [i for i in range(n) if not (blocking and agents[i].executed >= steps)]
        if not live:
            break
        due = []
        for i in live:
            qpos[i].append(np.asarray(obs[i]["qpos"]).copy())
            poses[i].append(np.asarray(obs[i]["object_poses"]).copy())
            if agents[i].begin_step(obs[i]):
                due.append(i)
        chunks = _batched_chunks(inner, [pols[i] for i in due], due) if due else {}
        for i in live:
            action = agents[i].end_step(obs[i], chunks.get(i))
            obs[i], reward = tasks[i].step(action, images=needs_images)
            rewards[i].append(int(reward))
            if i < videos and step % frame_stride == 0:
                frame = tasks[i].render(camera, *size)
                target = pols[i].target_keypose
                if ghost is not None and target is not None:
                    ghost.set_kinematic_state(target, tasks[i].object_poses)
                    frame = tint_ghost(frame, ghost.render(camera, *size), ghost.render_segmentation(camera, *size),
                                       ghost_arms)
                frames[i].append(frame)
    duration = (time.perf_counter() - t0) / n
    result = []
    for i, seed in enumerate(seeds):
        fr = frames[i]
        if fr:
            best = max(rewards[i])
            mark = "SUCCESS" if best >= tasks[i].stage_rewards[-1] else "fail"
            fr = list(label_frames(np.stack(fr), f"seed {seed}: {mark} (max reward {best})"
                                   + ("  ghost = target keypose" if ghost is not None else "")))
        events = [(e.step, e.target, e.deviation) for e in pols[i].keypose_events]
        stats = agents[i].episode_stats() if hasattr(agents[i], "episode_stats") else None
        result.append(Rollout(seed, rewards[i], list(pols[i].latencies_ms), duration, np.asarray(qpos[i]), events,
                              fr, np.asarray(poses[i]), list(pols[i].keypose_calls), stats))
    return result


def evaluate_policy(policy, task_name: str, episodes: int, seed: int = EvalConfig.seed, *,
                    steps: int | None = None, videos: int = 0, video_camera: str = "top",
                    video_size: tuple[int, int] = (240, 320), progress: bool = True,
                    on_rollout: Callable[[Rollout], None] | None = None,
                    frame_stride: int = 1, batch: int = 1, workers: int = 1,
                    belt_speed: float | None = None, timed_episodes: int = 0) -> tuple[dict, list[Rollout]]:
    """Evaluate ``policy`` on ``episodes`` seeds from ``seed``; return (report, rollouts).

    ``workers`` > 1 splits the seeds into that many contiguous blocks evaluated in parallel
    processes (the standard library's process pool), one math thread each; the rollouts are the
    same as in one process.

    The first ``videos`` rollouts keep frames, one every ``frame_stride`` steps (:func:`rollout`).
    ``batch`` > 1 steps that many episodes in lockstep with one batched generator call
    (:func:`rollout_batch`); the episodes are the same, the latencies become those of batched calls.

    ``belt_speed`` (m/s, tasks with a belt): None is the task's default; the report records it.

    ``timed_episodes`` > 0 with ``batch`` or ``workers`` > 1: the report's times (:data:`TIME_KEYS`) are those
    of the first that many episodes run again one at a time, one robot's; its success stays that of all.

    The report has the ``eval --json`` schema minus the checkpoint/policy fields the
    command adds. The first chunk inference of the first episode is excluded from the
    latency statistics (warm-up).
    """
    from .sim import make_task

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if isinstance(timed_episodes, bool) or not isinstance(timed_episodes, int) or timed_episodes < 0:
        raise ValueError(f"timed_episodes must be a whole number >= 0, got {timed_episodes!r}")
    spec = task_spec(task_name)
    steps = rollout_steps(task_name, None, steps)
    obs_mode = getattr(policy, "obs_mode", "state")
    cams, size = (), (240, 320)
    if obs_mode == "image":
        cams, size = (policy.spec.camera,), tuple(policy.spec.image_size)
    task = make_task(task_name, cameras=cams, image_size=size, belt_speed=belt_speed)
    ghost = (make_task(task_name, belt_speed=belt_speed) if videos and getattr(policy, "predictor", None) is not None
             else None)
    rollouts: list[Rollout] = []
    batch = check_batch(batch, policy)
    workers = check_workers(workers, policy)
    if workers > 1 and episodes > 1:
        rollouts = _parallel_rollouts(policy, task_name, episodes, seed, steps, min(workers, episodes), batch=batch,
                                      videos=videos, video_camera=video_camera, video_size=video_size,
                                      frame_stride=frame_stride, progress=progress, belt_speed=belt_speed)
        for r in rollouts:
            if on_rollout:
                on_rollout(r)
    elif batch > 1:
        tasks = [task] + [make_task(task_name, cameras=cams, image_size=size, belt_speed=belt_speed)
                          for _ in range(min(batch, episodes) - 1)]
        bar = progress_bar(range(0, episodes, batch), f"rollouts ({batch} at a time)", progress)
        for first in bar:
            seeds = list(range(seed + first, seed + min(episodes, first + batch)))
            for r in rollout_batch(policy, tasks[:len(seeds)], seeds, steps, videos=max(0, videos - first),
                                   camera=video_camera, size=video_size, ghost=ghost, frame_stride=frame_stride):
                rollouts.append(r)
                if on_rollout:
                    on_rollout(r)
            if progress:
                bar.set_postfix(success=f"{sum(x.max_reward >= spec.stage_rewards[-1] for x in rollouts)}/{len(rollouts)}")
    else:
        bar = progress_bar(range(episodes), "rollouts", progress)
        for i in bar:
            r = rollout(policy, task, seed + i, steps, record=i < videos, camera=video_camera, size=video_size,
                        ghost=ghost, frame_stride=frame_stride)
            rollouts.append(r)
            if on_rollout:
                on_rollout(r)
            ok = sum(x.max_reward >= spec.stage_rewards[-1] for x in rollouts)
            if progress:
                bar.set_postfix(success=f"{ok}/{len(rollouts)}")
    report = _report(policy, task_name, episodes, seed, steps, rollouts, batch=batch, workers=workers)
    if spec.belt_speed:
        report["belt_speed"] = task.belt_speed
    if timed_episodes and episodes > 1 and (batch > 1 or workers > 1):
        _robot_times(report, policy, task_name, min(timed_episodes, episodes), seed, steps, belt_speed)
    return report, rollouts


def _robot_times(report: dict, policy, task_name: str, n: int, seed: int, steps: int, belt_speed) -> None:
    """Replace ``report``'s times by those of its first ``n`` episodes run again one at a time."""
    one, _ = evaluate_policy(policy, task_name, n, seed, steps=steps, progress=False, belt_speed=belt_speed)
    for key in TIME_KEYS:
        report[key] = one[key]
    report["timed_episodes"] = n
    at_once, workers = min(report["batch"], report["episodes"]), min(report["workers"], report["episodes"])
    how = " ".join(([f"{at_once} at a time"] if at_once > 1 else []) + ([f"in {workers} processes"] if workers > 1 else []))
    report["latency_note"] = (f"success of {report['episodes']} episodes run {how}; the times are those of the "
                              f"first {n} run again one at a time")


TIME_KEYS = ("latency_ms", "latency_ms_by_call", "latency_ms_per_step", "duration_s")
"""The report entries that time the inference and the episodes (``evaluate_policy(timed_episodes=)`` replaces them)."""


def _report(policy, task_name: str, episodes: int, seed: int, steps: int, rollouts: list, *,
            batch: int, workers: int) -> dict:
    """The ``eval --json`` report of ``rollouts`` (minus the checkpoint/policy fields the command adds)."""
    spec = task_spec(task_name)
    obs_mode = getattr(policy, "obs_mode", "state")
    max_rewards = [r.max_reward for r in rollouts]
    cond, cum, overall = stage_rates(max_rewards, spec.stage_rewards, spec.stage_names)
    # the first call of the first episode is a warm-up (lazy initialisation, caches) and is left out
    lat = [ms for r in rollouts for ms in r.latencies_ms][1:]
    with_kp = [k for r in rollouts for k in r.keypose_calls][1:]
    report = {
        "task": task_name, "episodes": episodes, "seed": seed, "steps": steps, "obs": obs_mode,
        "stage_names": list(spec.stage_names),
        "stage_rewards": list(spec.stage_rewards),
        "stage_success": cond, "stage_success_cumulative": cum, "overall_success": overall,
        "max_reward_per_episode": max_rewards,
        "latency_ms": _stats(lat),
        "latency_ms_by_call": {"with_keypose": _stats([x for x, k in zip(lat, with_kp) if k]),
                               "without_keypose": _stats([x for x, k in zip(lat, with_kp) if not k])},
        "chunks_per_episode": float(np.mean([len(r.latencies_ms) for r in rollouts])),
        "latency_ms_per_step": float(np.mean([sum(r.latencies_ms) / max(1, len(r.rewards)) for r in rollouts])),
        "duration_s": {"mean": float(np.mean([r.duration_s for r in rollouts]))},
        "mujoco_version": versions()["mujoco"], "torch_version": versions()["torch"],
        "device": getattr(policy, "device", "cpu"),
        "batch": batch, "workers": workers,
    }
    if batch > 1:
        report["latency_note"] = (f"batched rollouts ({batch} episodes at a time): each latency is the wall time of "
                                  f"one batched call, not one robot's; evaluate with batch 1 for per-chunk latency")
    if spec.arm_objects is not None:
        from .modes import classify_mode, mode_report

        report["modes"] = mode_report([classify_mode(r.qpos, r.object_poses, task_name) for r in rollouts],
                                      [m >= spec.stage_rewards[-1] for m in max_rewards])
    if rollouts[0].realtime is not None:
        delays = [d for r in rollouts for d in r.realtime["delays"]]
        report["realtime"] = {
            "latency_ms": "measured" if policy.latency_ms is None else policy.latency_ms, "lead": policy.lead,
            "execution": "blocking" if getattr(policy, "blocking", False) else "asynchronous",
            "delay_steps": {"mean": float(np.mean(delays)) if delays else None, "max": max(delays, default=None)},
            "idle_steps_per_episode": float(np.mean([r.realtime["idle_steps"] for r in rollouts])),
            "world_steps_per_episode": float(np.mean([len(r.rewards) for r in rollouts])),
            "dropped_actions_per_episode": float(np.mean([r.realtime["dropped_actions"] for r in rollouts])),
            "delays_per_episode": [r.realtime["delays"] for r in rollouts]}
    return report

def _eval_block(policy, task_name, episodes, seed, steps, kw) -> list:
    import torch

    torch.set_num_threads(1)
    return evaluate_policy(policy, task_name, episodes, seed, steps=steps, progress=False, **kw)[1]


def _parallel_rollouts(policy, task_name, episodes, seed, steps, workers, *, videos, progress, **kw) -> list:
    """The rollouts of seeds seed .. seed + episodes - 1, in ``workers`` contiguous blocks, one process each."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    sizes = [episodes // workers + (i < episodes % workers) for i in range(workers)]
    starts = [sum(sizes[:i]) for i in range(workers)]
    if progress:
        print(f"rollouts: {episodes} episodes in {workers} processes of one thread each", flush=True)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futs = [pool.submit(_eval_block, policy, task_name, n, seed + a, steps,
                            {**kw, "videos": max(0, min(n, videos - a))}) for n, a in zip(sizes, starts)]
        return [r for f in futs for r in f.result()]


def json_report(report: dict, policy, checkpoint: str) -> dict:
    """The ``eval --json`` schema: :func:`evaluate_policy`'s report with the policy kind, the
    checkpoint and the evaluation settings the policy ran with."""
    report = dict(report)
    return {"task": report.pop("task"), "policy": policy.kind, "checkpoint": checkpoint, **report,
            "keypose_threshold": policy.keypose_threshold,
            "first_keypose_threshold": policy.first_keypose_threshold,
            "action_smoothing": policy.action_smoothing,
            "temporal_ensemble": policy.ensembling, "keypose_joints": policy.keypose_joints,
            "sampling_steps": getattr(policy, "sampling_steps", None),
            # recorded for a modal keypose head only (an MSE head's targets do not depend on it)
            "keypose_head": getattr(getattr(policy, "predictor", None), "head_kind", None),
            "keypose_sampling": policy.keypose_sampling if getattr(policy, "modal_keypose", False) else None,
            "keypose_intervention": (policy.keypose_intervention.describe()
                                     if getattr(policy, "keypose_intervention", None) is not None else None)}


def _stats(x: list[float]) -> dict:
    """``{"n", "mean", "p50", "p95", "max"}`` of latencies in ms (None values when there are none)."""
    if not x:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "max": None}
    return {"n": len(x), "mean": float(np.mean(x)), "p50": float(statistics.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(np.max(x))}
