"""Figures of the evaluation (notebooks 06-08): Table 1 as bars beside the paper's, where episodes end,
and BiKC's predicted target keyposes in a closed-loop rollout against the executed joints.

The numbers they show come from :mod:`bikc_lite.report` (intervals, paper values), which re-exports
these functions.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from .report import (PAPER_NAMES, PAPER_TABLE1, TASK_TITLES, max_reward_histogram, overall_with_interval,
                     paper_overall)


def targets_over_time(events: Sequence, steps: int, dim: int = 14) -> np.ndarray:
    """The target keypose in force at each step, ``(steps, dim)``; NaN before the first event.

    events: ``Rollout.targets``, ``[(step, target (dim,), deviation), ...]`` in step order;
    the target of an event holds from its step until the next event's.
    """
    out = np.full((steps, dim), np.nan)
    evs = sorted(events, key=lambda e: e[0])
    for i, (s, target, _) in enumerate(evs):
        end = evs[i + 1][0] if i + 1 < len(evs) else steps
        out[int(s):int(end)] = np.asarray(target, dtype=np.float64)
    return out


def deviation_over_time(qpos: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``||q_t - target_t||_2`` per step, ``(T,)``, from ``qpos (T, 14)`` and :func:`targets_over_time`."""
    return np.linalg.norm(np.asarray(qpos, dtype=np.float64) - targets, axis=1)


def plot_rollout_keyposes(rollout, joints: Sequence[int] = (0, 6, 7, 13), *, epsilon: float | None = None,
                          action_horizon: int | None = None, joint_names: Sequence[str] | None = None,
                          title: str = ""):
    """BiKC's target keyposes against the actual joints over one rollout; returns the figure.

    One panel per joint of ``joints`` (the observed ``rollout.qpos[:, j]`` and the target in
    force, a step function) and a last panel with ``||q_t - target_t||`` and the threshold
    ``epsilon``; dashed lines mark the keypose switches (the events after the first), dots
    the deviation at each new chunk (every ``action_horizon`` steps), where the rule is checked.
    """
    import matplotlib.pyplot as plt

    qpos = np.asarray(rollout.qpos)
    T = len(qpos)
    tg = targets_over_time(rollout.targets, T, qpos.shape[1])
    dev = deviation_over_time(qpos, tg)
    switches = [int(e[0]) for e in rollout.targets[1:]]
    fig, axes = plt.subplots(len(joints) + 1, 1, figsize=(10, 1.6 * (len(joints) + 1) + 0.6), sharex=True)
    for ax, j in zip(axes[:-1], joints):
        ax.plot(qpos[:, j], color="0.45", lw=1.3, label="actual joint q_t")
        arm_colour = "tab:green" if j < qpos.shape[1] // 2 else "tab:orange"  # left arm green, right orange
        ax.step(np.arange(T), tg[:, j], where="post", color=arm_colour, lw=1.6, label="target keypose in force")
        ax.set_ylabel(joint_names[j] if joint_names else f"joint {j}")
    axes[-1].plot(dev, color="tab:blue", lw=1.2, label="||q_t - target||")
    if action_horizon:
        ks = np.arange(0, T, action_horizon)
        axes[-1].plot(ks, dev[ks], ".", color="tab:blue", ms=4, label="checked at a new chunk")
    if epsilon is not None:
        axes[-1].axhline(epsilon, color="tab:red", ls=":", label=f"threshold δ = {epsilon:g}")
    axes[-1].set_ylabel("deviation")
    for ax in axes:
        for s in switches:
            ax.axvline(s, color="tab:purple", ls="--", lw=0.8)
    axes[0].legend(fontsize=8, ncol=2, loc="upper center", bbox_to_anchor=(0.5, 1.55))
    axes[-1].legend(fontsize=8, ncol=3, loc="upper right")
    axes[-1].set_xlabel("step t (dashed: keypose switches)" if switches else "step t (no keypose switch in this episode)")
    if title:
        fig.suptitle(title, y=1.0)
    fig.tight_layout()
    return fig


def plot_receding_horizon(rollout, action_horizon: int, horizon: int, delta: float, *,
                          window: tuple[int, int] | None = None, title: str = ""):
    """BiKC's online loop on one rollout as a timeline (the paper's Fig. 1, bottom half).

    Top row: every chunk, as a bar over the ``horizon`` steps it predicts (light) and the
    ``action_horizon`` steps that ran (dark); one chunk starts every ``action_horizon`` steps.
    Middle row: at each chunk start the arrival test ``||q_t - target|| < delta`` against the
    target in force until then; filled where it passed, which is where the rollout recorded a
    switch. Bottom row: the index j of the target keypose k_j in force, with the
    switches. ``window`` = (first, last) step shown (default: the whole rollout). Returns the figure.
    """
    import matplotlib.pyplot as plt

    qpos = np.asarray(rollout.qpos)
    T = len(qpos)
    lo, hi = window or (0, T)
    lo, hi = max(0, int(lo)), min(T, int(hi))
    index = np.full(T, np.nan)
    for j, (s_, _, _) in enumerate(sorted(rollout.targets, key=lambda e: e[0])):
        index[int(s_):] = j + 1
    starts = np.arange(0, T, action_horizon)
    fig, axes = plt.subplots(3, 1, figsize=(10, 3.6), sharex=True, gridspec_kw={"height_ratios": [1.3, 0.7, 1]})
    labelled = False
    for n, s_ in enumerate(starts):
        if s_ + horizon < lo or s_ > hi:
            continue
        y = n % 2
        axes[0].barh(y, horizon, left=s_, height=0.8, color="tab:blue", alpha=0.18,
                     label=None if labelled else f"predicted, not executed (last {horizon - action_horizon})")
        axes[0].barh(y, min(action_horizon, T - s_), left=s_, height=0.8, color="tab:blue", alpha=0.75,
                     label=None if labelled else f"executed (first {action_horizon})")
        labelled = True
    axes[0].set_yticks([])
    axes[0].legend(fontsize=7, ncol=2, loc="lower right", bbox_to_anchor=(1.0, 1.0), frameon=False)
    axes[0].set_ylabel("chunks", rotation=0, ha="right", va="center")
    checked = starts[starts > 0]
    # the test at step s compares q_s with the target in force *before* s; the recorded switches are
    # the chunk starts where it passed (each pass takes a new target)
    switched = {int(e[0]) for e in rollout.targets[1:]}
    ok = np.array([int(c) in switched for c in checked], dtype=bool)
    axes[1].plot(checked[ok], np.zeros(ok.sum()), "o", color="tab:green", ms=5, label="arrived: new target")
    axes[1].plot(checked[~ok], np.zeros((~ok).sum()), "o", mfc="white", mec="0.5", ms=5, label="not yet")
    axes[1].set_yticks([])
    axes[1].set_ylabel(f"test < δ={delta:g}", rotation=0, ha="right", va="center")
    axes[1].legend(fontsize=7, ncol=2, loc="upper right", frameon=False)
    axes[2].step(np.arange(T), index, where="post", color="tab:purple")
    for s_, _, _ in rollout.targets[1:]:
        for ax in axes:
            ax.axvline(int(s_), color="tab:purple", ls="--", lw=0.8)
    axes[2].set_ylabel("target k_j", rotation=0, ha="right", va="center")
    shown = index[lo:hi + 1] if len(index[lo:hi + 1]) else index
    axes[2].set_yticks(range(int(np.nanmin(shown)), int(np.nanmax(shown)) + 1))  # targets are whole numbers
    axes[2].set_ylim(np.nanmin(shown) - 0.5, np.nanmax(shown) + 0.5)
    axes[2].set_xlabel(f"step t (a chunk of {horizon} every {action_horizon} steps; dashed: a new target)")
    axes[2].set_xlim(lo, hi)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


KIND_COLORS = {"act": "0.55", "dp": "tab:blue", "cp": "tab:purple", "bikc": "tab:red"}
"""One colour per policy in the evaluation figures, apart from the arms' green (left) and orange (right)."""
TABLE_KINDS = ("act", "dp", "cp", "bikc")
"""The policies the evaluation figures draw, in the paper's column order, when present."""


def _at_ceiling(by_kind: Mapping[str, Mapping], kinds: Sequence[str]) -> bool:
    """Whether every policy's every episode reached the last stage (a panel with nothing to compare)."""
    present = [by_kind[k] for k in kinds if k in by_kind]
    return bool(present) and all(min(r["max_reward_per_episode"]) >= r["stage_rewards"][-1] for r in present)


def _panels(reports: Mapping[str, Mapping[str, Mapping]], kinds: Sequence[str]):
    """The tasks to draw (those not at the ceiling, or all when every one is) and a note naming the others."""
    shown = {t: r for t, r in reports.items() if not _at_ceiling(r, kinds)} or dict(reports)
    left = [TASK_TITLES.get(t, t) for t in reports if t not in shown]
    note = (f"not drawn: {', '.join(left)} (every policy succeeded in every episode)" if left else "")
    return shown, note


def plot_table1(reports: Mapping[str, Mapping[str, Mapping]], kinds: Sequence[str] = TABLE_KINDS,
                paper: Mapping = PAPER_TABLE1):
    """Bars of our conditional per-stage success and overall success (with the 95% Wilson interval)
    per task and policy (those of ``kinds`` present), a white dot at each cumulative rate, and the
    paper's values as black diamonds (its overall under both readings: filled, the product of its
    stage rates; hollow, its last stage's rate). A task where every policy succeeded in every episode
    is left out and named in the figure. Returns the figure."""
    import matplotlib.pyplot as plt

    shown, note = _panels(reports, kinds)
    fig, axes = plt.subplots(1, len(shown), figsize=(6.6 * len(shown), 3.6), squeeze=False)
    for ax, (task, by_kind) in zip(axes[0], shown.items()):
        present = [k for k in kinds if k in by_kind]
        width = 0.8 / max(1, len(present))
        names = list(next(iter(by_kind.values()))["stage_names"])
        x = np.arange(len(names) + 1)
        for i, k in enumerate(present):
            r, color = by_kind[k], KIND_COLORS.get(k)
            cond = [np.nan if r["stage_success"][n] is None else 100 * r["stage_success"][n] for n in names]
            cum = [100 * r["stage_success_cumulative"][n] for n in names]
            rate, lo, hi = overall_with_interval(r)
            xs = x + (i - (len(present) - 1) / 2) * width
            ax.bar(xs, cond + [100 * rate], width, color=color, label=f"{PAPER_NAMES.get(k, k)} (ours)", alpha=0.9)
            ax.plot(xs[:-1], cum, "o", mfc="white", mec="k", ms=4, mew=0.8,
                    label="cumulative (ours)" if i == 0 else None)
            ax.errorbar(xs[-1], 100 * rate, yerr=[[100 * max(0.0, rate - lo)], [100 * max(0.0, hi - rate)]],
                        color="k", capsize=3, lw=1)
            m = PAPER_NAMES.get(k, k)
            if m in paper.get(task, {}):
                ax.plot(xs, list(paper[task][m]) + [100 * paper_overall(task, m, paper)], "D", color="k", ms=4,
                        label="paper (overall: product)" if i == 0 else None)
                ax.plot(xs[-1], paper[task][m][-1], "D", mfc="white", mec="k", ms=4,
                        label="paper overall: last stage" if i == 0 else None)
        ax.set_xticks(x, names + ["overall"])
        ax.set(ylim=(0, 105), ylabel="success (%)",
               title=f"{TASK_TITLES.get(task, task)}: conditional per stage, overall with 95% interval")
        ax.title.set_fontsize(10)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # beside the bars, never on them
    if note:
        fig.text(0.01, 0.01, note, fontsize=8, color="0.35")
    fig.tight_layout(rect=(0, 0.04 if note else 0, 1, 1))
    return fig


def plot_max_rewards(reports: Mapping[str, Mapping[str, Mapping]], kinds: Sequence[str] = TABLE_KINDS):
    """Per task, the episodes of each policy at each maximum reward 0..4 (grouped bars); a task where
    every episode reached the last stage is left out and named. Returns the figure."""
    import matplotlib.pyplot as plt

    shown, note = _panels(reports, kinds)
    fig, axes = plt.subplots(1, len(shown), figsize=(6.2 * len(shown), 3.0), squeeze=False)
    for ax, (task, by_kind) in zip(axes[0], shown.items()):
        present = [k for k in kinds if k in by_kind]
        width = 0.8 / max(1, len(present))
        x = np.arange(5)
        for i, k in enumerate(present):
            ax.bar(x + (i - (len(present) - 1) / 2) * width, max_reward_histogram(by_kind[k]), width,
                   color=KIND_COLORS.get(k), label=PAPER_NAMES.get(k, k))
        ax.set_xticks(x, [str(v) for v in x])
        ax.set(xlabel="maximum staged reward of the episode", ylabel="episodes",
               title=f"{TASK_TITLES.get(task, task)}: where episodes end")
        ax.legend(fontsize=8)
    if note:
        fig.text(0.01, 0.01, note, fontsize=8, color="0.35")
    fig.tight_layout(rect=(0, 0.05 if note else 0, 1, 1))
    return fig
