"""Static figures of the method's data: keyposes on a demo, a T_traj window, the predictor's
trace and attention, sampled chunks. Each function takes arrays or datasets and returns a
matplotlib figure (nothing is computed here that the module of the method does not provide).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .aloha import ARMS, GRIPPER_INDEX, JOINT_LABELS_14, task_spec
from .datasets import StagedEpisode, stage_table, trajectory_indices
from .keyposes import KeyposeConfig, KeyposeResult, check_joint_arrays, ee_speed


ARM_COLORS = {"left": "tab:green", "right": "tab:orange"}  # the paper's Fig. 5 colours
_EVENT_MARKERS = {"open_onset": "^", "close_end": "v", "stall": "s", "proximity": "D", "height": "P"}


def plot_keyposes(qpos: np.ndarray, action: np.ndarray, result: KeyposeResult, ee: np.ndarray | None = None,
                  cfg: KeyposeConfig | None = None, title: str = ""):
    """Gripper, joint and end-effector-speed curves of one episode with its keyposes.

    Top: both grippers' position (solid) and command (dotted) with each arm's events
    (marker per heuristic). Middle: the 12 arm joints with the merged keyposes as
    vertical lines. Bottom (when ``ee`` ``(T, 2, 3)`` is given): end-effector speeds and the
    stall threshold. Returns the matplotlib figure.
    """
    import matplotlib.pyplot as plt

    cfg = cfg or KeyposeConfig()
    qpos, action = check_joint_arrays(qpos, action)
    T = len(qpos)
    rows = 3 if ee is not None else 2
    fig, axes = plt.subplots(rows, 1, figsize=(11, 2.4 * rows + 0.6), sharex=True)
    t = np.arange(T)
    ax = axes[0]
    for arm in ARMS:
        g, c = GRIPPER_INDEX[arm], ARM_COLORS[arm]
        ax.plot(t, qpos[:, g], color=c, lw=1.6, label=f"{arm} gripper position")
        ax.plot(t, action[:, g], color=c, lw=1.0, ls=":", label=f"{arm} gripper command")
        for name, steps in result.events.get(arm, {}).items():
            steps = np.asarray(steps, dtype=int)
            if steps.size:
                ax.scatter(steps, qpos[steps, g], marker=_EVENT_MARKERS.get(name, "o"), s=60, color=c,
                           edgecolor="k", zorder=5, label=f"{arm}: {name}")
    ax.set_ylabel("gripper (0 closed, 1 open)")
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, 1.42))
    ax = axes[1]
    for arm, cols in (("left", range(0, 6)), ("right", range(7, 13))):
        for j in cols:
            ax.plot(t, qpos[:, j], color=ARM_COLORS[arm], lw=0.8, alpha=0.8)
    ax.set_ylabel("arm joints (rad)")
    if ee is not None:
        ax = axes[2]
        for k, arm in enumerate(ARMS):
            ax.plot(t, ee_speed(ee[:, k], cfg.dt, cfg.stall_window), color=ARM_COLORS[arm], lw=1.2,
                    label=f"{arm} end-effector speed")
        if cfg.stall and cfg.stall_arms:
            who = " and ".join(cfg.stall_arms)
            ax.axhline(cfg.stall_speed, color="k", ls="--", lw=0.8,
                       label=f"stall threshold {cfg.stall_speed:g} m/s ({who} arm)")
        else:
            ax.set_title("motion-stall heuristic off for this task: speeds shown for reference only", fontsize=8)
        ax.set_ylim(0, max(0.3, 4 * cfg.stall_speed))  # the start-up transient would squash the rest
        ax.set_ylabel("speed (m/s)")
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes:
        for j, s in enumerate(result.merged):
            ax.axvline(s, color="tab:purple", lw=1.0, alpha=0.7)
    for j, s in enumerate(result.merged):
        axes[1].text(s, axes[1].get_ylim()[1], f" k{j}", color="tab:purple", va="top", fontsize=8)
    axes[-1].set_xlabel("step t")
    if title:
        fig.suptitle(title, y=1.0)
    fig.tight_layout()
    return fig


def plot_traj_window(episode: StagedEpisode, t: int, obs_horizon: int = 2, horizon: int = 16,
                     joints: Sequence[int] = (1, 2, 13), span: int = 60):
    """Picture of the T_traj sample at step ``t``: the recorded actions around it, the stage
    boundaries, the observed history, the H actions of the window with the padded ones
    marked, and the target keypose. Returns the matplotlib figure."""
    import matplotlib.pyplot as plt

    idx = trajectory_indices(episode.keyposes, episode.length, obs_horizon, horizon)
    st = stage_table(episode.keyposes, episode.length)
    lo, hi = max(0, t - span // 3), min(episode.length, t + horizon + span // 2)
    fig, axes = plt.subplots(len(joints), 1, figsize=(10, 1.9 * len(joints) + 0.5), sharex=True)
    axes = np.atleast_1d(axes)
    steps = np.arange(lo, hi)
    win = t + np.arange(horizon)
    for ax, j in zip(axes, joints):
        ax.plot(steps, episode.action[lo:hi, j], color="0.6", lw=1, label="recorded actions a_t")
        ax.plot(idx["obs"][t], episode.qpos[idx["obs"][t], j], "o", color="tab:blue", label=f"observed q (H_o={obs_horizon})")
        a = episode.action[idx["action"][t], j]
        pad = idx["is_pad"][t]
        ax.plot(win[~pad], a[~pad], "s", color="tab:green", ms=4, label="window actions")
        if pad.any():
            ax.plot(win[pad], a[pad], "x", color="tab:red", ms=6, label="padded with a_{t_{j+1}-1}")
            ax.axvspan(win[pad][0] - 0.5, win[-1] + 0.5, color="tab:red", alpha=0.08)
        tgt = int(idx["target"][t])
        ax.plot([tgt], [episode.qpos[tgt, j]], "*", color="tab:purple", ms=14, label="target keypose k_{j+1}")
        for k in episode.keyposes:
            if lo <= k < hi:
                ax.axvline(k, color="tab:purple", lw=0.8, ls="--")
        ax.set_ylabel(JOINT_LABELS_14[j])
    axes[0].legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, 1.55))
    axes[-1].set_xlabel(f"step (window at t={t}, stage {int(st['stage'][t])} ends at {int(st['end'][t])})")
    fig.tight_layout()
    return fig


def plot_keypose_trace(trace: dict, joints: Sequence[int] = (0, 7, 8, 13), title: str = ""):
    """Joints over time: the observed q_t, the true next keypose (a step function) and the
    predicted one at every step, with the keypose steps marked. Returns the figure."""
    import matplotlib.pyplot as plt

    T = len(trace["qpos"])
    fig, axes = plt.subplots(len(joints), 1, figsize=(10, 1.7 * len(joints) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, j in zip(axes, joints):
        ax.plot(trace["qpos"][:, j], color="0.6", lw=1.2, label="observed joint q_t")
        ax.step(np.arange(T), trace["target"][:, j], where="post", color="tab:purple", lw=1.5,
                label="true next keypose k_{j+1}")
        ax.plot(trace["pred"][:, j], color="tab:orange", lw=1, label="predicted g_w(o_t, k_j)")
        for k in trace["keyposes"]:
            ax.axvline(k, color="tab:purple", ls="--", lw=0.7)
        ax.set_ylabel(JOINT_LABELS_14[j])
    axes[0].legend(fontsize=8, ncol=3, loc="upper center", bbox_to_anchor=(0.5, 1.5))
    axes[-1].set_xlabel("step t (dashed: keypose steps)")
    if title:
        fig.suptitle(title, y=1.0)
    fig.tight_layout()
    return fig


def plot_attention(per_stage: dict[int, np.ndarray], task: str, n_obs_tokens: int):
    """Stacked bars: for each stage and decoder layer, the share of attention on each token type."""
    import matplotlib.pyplot as plt

    types = (f"observation ({n_obs_tokens} tokens)", "joints", "last keypose")
    colors = ("tab:blue", "tab:green", "tab:purple")
    stages = sorted(per_stage)
    layers = per_stage[stages[0]].shape[0]
    fig, axes = plt.subplots(1, layers, figsize=((1.3 * len(stages) + 1.2) * layers + 2.5, 3.2), squeeze=False,
                             sharey=True)
    for li, ax in enumerate(axes[0]):
        bottom = np.zeros(len(stages))
        for ti in range(3):
            v = np.array([per_stage[s][li, ti] for s in stages])
            ax.bar(range(len(stages)), v, bottom=bottom, color=colors[ti], label=types[ti])
            bottom += v
        ax.set_xticks(range(len(stages)), [task_spec(task).stage_label(s).replace(" -> ", "\n-> ") for s in stages], fontsize=8)
        ax.set_title(f"decoder layer {li}")
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("share of the query's attention")
    axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return fig


def plot_chunks(batch: dict, chunks: dict, normalizer, item: int = 0, joints: Sequence[int] = (0, 7, 8, 13),
                keyposes: dict | None = None, title: str = ""):
    """One window: the demonstrated chunk (padded steps marked) against sampled chunks.

    chunks: ``{label: (S, B, H, 14)}`` normalized samples; keyposes: ``{label: (14,)}`` raw
    target keyposes drawn as dotted levels (the stage may end after the chunk does); a target
    outside the chunks' range is an arrow at the axis edge with its value. Returns the figure.
    """
    import matplotlib.pyplot as plt

    H = batch["action"].shape[1]
    demo = normalizer.unnormalize("action", batch["action"][item].double().numpy())
    pad = batch["action_is_pad"][item].numpy().astype(bool)
    fig, axes = plt.subplots(1, len(joints), figsize=(3.3 * len(joints), 3.6), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, j in zip(axes[0], joints):
        ax.plot(np.arange(H), demo[:, j], "k-", lw=2, label="demonstrated $a_t \\ldots a_{t+H-1}$")
        if pad.any():
            ax.plot(np.arange(H)[pad], demo[pad, j], "kx", ms=5, label="padded (stage end)")
        for ci, (label, s) in enumerate(chunks.items()):
            raw = normalizer.unnormalize("action", s[:, item].double().numpy())
            for k in range(raw.shape[0]):
                ax.plot(np.arange(H), raw[k, :, j], color=colors[(ci + 1) % len(colors)], lw=1, alpha=0.7,
                        label=label if k == 0 else None)
        lo, hi = ax.get_ylim()  # the chunks' range: the target keypose must not squash it
        names = list(chunks)
        for ci, (label, kp) in enumerate((keyposes or {}).items()):
            # the target is where the stage ends, which may be many steps past this chunk: a level, not a point.
            # A target named like a chunk is that chunk's condition: its colour, and one legend entry for all such
            paired = label in chunks
            color = colors[((names.index(label) if paired else len(chunks) + ci) + 1) % len(colors)]
            label = None if paired else label
            if lo <= kp[j] <= hi:
                ax.axhline(kp[j], color=color, ls=":", lw=1.5, label=label)
            else:  # off the chunks' range: an arrow at the edge pointing to it, with its value
                up = kp[j] > hi
                edge = hi if up else lo
                drop = 18 + 11 * ci  # each target's label at its own height, so that neighbours never overlap
                ax.annotate(f"{kp[j]:.2f}", xy=(0.97 - 0.12 * ci, edge), xycoords=("axes fraction", "data"),
                            xytext=(0, -drop if up else drop), textcoords="offset points", ha="center",
                            va="top" if up else "bottom", color=color, fontsize=8,
                            arrowprops=dict(arrowstyle="->", color=color, lw=1.2))
                ax.plot([], [], color=color, ls=":", lw=1.5, label=label)
        ax.set_ylim(lo, hi)
        ax.set_title(JOINT_LABELS_14[j], fontsize=9)
        ax.set_xlabel("chunk step")
    if any(k in chunks for k in keyposes or {}):
        axes[0][0].plot([], [], color="0.4", ls=":", lw=1.5, label="dotted, same colour: the chunk's target keypose")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    rows = int(np.ceil(len(labels) / min(4, len(labels))))
    fig.tight_layout(rect=(0, 0.07 * rows + 0.02, 1, 1))
    return fig


def absorbed_by(step: int, merged: Sequence[int]) -> int:
    """The merged keypose that a removed step was merged into: the next kept one at or after it
    (the later of two close keyposes survives), or step 0 when the step lies closer to step 0
    than to that one (step 0 always survives and takes the place of a keypose right after it)."""
    merged = np.asarray(merged, dtype=int)
    later = merged[merged >= step]
    nxt = int(later[0]) if later.size else int(merged[-1])
    if merged[0] == 0 and not (merged[(merged > 0) & (merged < step)]).size and step < nxt - step:
        return 0
    return nxt


def plot_merge_timeline(result: KeyposeResult, min_gap: int | None = None, *, title: str = ""):
    """The bimanual merge as a timeline (the paper's Fig. 2): each arm's keypose steps on its own
    row, their union below, and the merged keyposes after the gap rule on the last row.

    A union step that the gap rule removed is drawn hollow, with an arrow to the kept keypose
    that absorbed it (:func:`absorbed_by`). Returns the figure.
    """
    import matplotlib.pyplot as plt

    left, right, merged = (np.asarray(x, dtype=int) for x in (result.left, result.right, result.merged))
    union = np.union1d(left, right)
    T = int(result.length or (union.max() + 1 if union.size else 1))
    fig, ax = plt.subplots(figsize=(10, 2.6))
    rows = {"left arm": (3, left, ARM_COLORS["left"]), "right arm": (2, right, ARM_COLORS["right"]),
            "union": (1, union, "0.35"), "merged": (0, merged, "tab:purple")}
    for name, (y, steps, color) in rows.items():
        ax.hlines(y, 0, T - 1, color="0.85", lw=1)
        if name == "union":
            kept = np.isin(steps, merged)
            ax.plot(steps[kept], np.full(kept.sum(), y), "o", color=color, ms=6)
            ax.plot(steps[~kept], np.full((~kept).sum(), y), "o", mfc="white", mec=color, ms=6,
                    label="removed by the gap rule" if (~kept).any() else None)
            for s_ in steps[~kept]:
                ax.annotate("", (absorbed_by(int(s_), merged), 0.1), (s_, y - 0.1),
                            arrowprops=dict(arrowstyle="->", color="0.5", lw=0.8))
        else:
            ax.plot(steps, np.full(len(steps), y), "o" if name != "merged" else "D", color=color, ms=6)
    for j, s_ in enumerate(merged):
        ax.text(s_, -0.45, f"k{j}", ha="center", va="top", fontsize=8, color="tab:purple")
    ax.set_yticks([rows[n][0] for n in rows], list(rows))
    ax.set_ylim(-0.9, 3.5)
    ax.set_xlabel("step t" + (f"  (gap rule: keyposes closer than {min_gap} steps merge)" if min_gap else ""))
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0), frameon=False)
    ax.set_title(title or "bimanual keypose merging", fontsize=10, loc="right")
    fig.tight_layout()
    return fig


def _count(n: int, noun: str) -> str:
    """'1 idle step', '3 idle steps', '0 actions'."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def plot_realtime_timeline(tl: dict, chunk_len: int, title: str = "", ax=None):
    """The chunks of a real-time rollout against control steps (:func:`bikc_lite.realtime.timeline`).

    One row per request k: a grey bar from the request to the chunk's arrival (inference; the
    world moves on meanwhile), red crosses on the first d actions of the chunk (they were meant
    for steps that have passed and are dropped), filled cells on the actions that ran, and
    hollow cells on the chunk's actions that a newer chunk replaced. The bottom row marks idle
    steps (nothing left to execute: the arm holds still). Returns the figure.
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    req, ex = tl["requests"], tl["executed"]
    if ax is None:
        fig, ax = plt.subplots(figsize=(11, 0.45 * len(req) + 1.4))
    else:
        fig = ax.figure
    ran = {(e[0], e[1]) for e in ex if e is not None}
    colors = plt.get_cmap("tab10")
    steps = len(ex)
    for k, (t0, t1) in enumerate(req):
        y = len(req) - k
        if t1 > t0:
            ax.add_patch(Rectangle((t0, y - 0.35), t1 - t0, 0.7, color="0.8", hatch="///", lw=0))
        for i in range(chunk_len):
            t = t0 + i
            if t >= steps:
                break
            if t < t1:
                ax.plot(t + 0.5, y, "x", color="tab:red", ms=5)
            elif (k, i) in ran:
                ax.add_patch(Rectangle((t + 0.08, y - 0.3), 0.84, 0.6, color=colors(k % 10)))
            else:
                ax.add_patch(Rectangle((t + 0.08, y - 0.3), 0.84, 0.6, fill=False, ec=colors(k % 10), lw=0.6))
        ax.text(-0.6, y, f"chunk {k}", ha="right", va="center", fontsize=8)
    for t, e in enumerate(ex):
        if e is None:
            ax.add_patch(Rectangle((t + 0.08, -0.3), 0.84, 0.6, color="tab:red", alpha=0.6))
    ax.text(-0.6, 0, "idle", ha="right", va="center", fontsize=8)
    ax.set_xlim(-0.5, steps + 0.5)
    ax.set_ylim(-0.8, len(req) + 0.8)
    ax.set_yticks([])
    ax.set_xlabel("control step (20 ms each)")
    d = sorted(set(b - a for a, b in req))
    delays = ("delay " if len(d) == 1 else "delays ") + ", ".join(map(str, d))
    ax.set_title(title or f"{delays} {'step' if d == [1] else 'steps'}: "
                          f"{_count(sum(tl['dropped']), 'action')} dropped, "
                          f"{_count(tl['idle_steps'], 'idle step')} in {steps}", fontsize=10)
    fig.tight_layout()
    return fig
