"""The conveyor frontier: success against belt speed and inference delay, read from the summary
JSON that ``bench/conveyor_frontier.py --summary`` writes (docs/conveyor_frontier.json).

The summary holds ``{"episodes", "seed", "policies": {kind: {speed: {execution: cell}}}}`` with
speeds as strings ("0.250") and executions named ``paused``, ``async_paper``, ``blocking_paper``,
``async_measured``, ``blocking_measured``, ``async_d<N>`` and ``blocking_d<N>`` (N control steps of
delay); each cell has ``success``, ``low``, ``high`` (95% Wilson) and ``episodes``.

- :func:`load` reads and checks a summary;
- :func:`markdown_table` is the table of docs/results.md and notebook 07;
- :func:`plot_frontier` draws success against belt speed (paper latencies) and against the injected
  delay (at the fastest belt);
- :func:`findings` states what the measurements say about the paper's speed claim.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from .report import PAPER_NAMES
from .report_plots import KIND_COLORS, TABLE_KINDS

SUMMARY = Path(__file__).resolve().parents[1] / "docs" / "conveyor_frontier.json"
"""The measured frontier this version ships (made by bench/conveyor_frontier.py; read by notebook 07)."""
EXECUTION_TITLES = {"paused": "paused", "async_paper": "async, paper", "blocking_paper": "blocking, paper",
                    "async_measured": "async, measured", "blocking_measured": "blocking, measured"}
"""Column titles of the fixed executions; ``async_dN`` / ``blocking_dN`` read 'async d=N' / 'blocking d=N'."""


def load(path) -> dict:
    """The summary at ``path``; a ValueError names what is missing."""
    s = json.loads(Path(path).read_text())
    for key in ("episodes", "seed", "policies"):
        if key not in s:
            raise ValueError(f"{path}: not a conveyor frontier summary (no {key!r}); write it with "
                             f"bench/conveyor_frontier.py --summary")
    return s


def _title(label: str) -> str:
    m = re.fullmatch(r"(async|blocking)_d(\d+)", label)
    return f"{m.group(1)} d={m.group(2)}" if m else EXECUTION_TITLES.get(label, label)


def _delay(label: str) -> int | None:
    m = re.fullmatch(r"(?:async|blocking)_d(\d+)", label)
    return int(m.group(1)) if m else None


def _order(label: str) -> tuple:
    fixed = list(EXECUTION_TITLES)
    if label in fixed:
        return (fixed.index(label), 0)
    return (len(fixed) + label.startswith("blocking"), _delay(label) or 0)


def kinds_of(summary: dict) -> list[str]:
    """The policies of the summary, in the paper's column order."""
    return sorted(summary["policies"], key=lambda k: TABLE_KINDS.index(k) if k in TABLE_KINDS else len(TABLE_KINDS))


def markdown_table(summary: dict) -> str:
    """One row per policy and belt speed, one column per execution: success % [95% interval]."""
    labels = sorted({lab for by_speed in summary["policies"].values() for row in by_speed.values() for lab in row},
                    key=_order)
    lines = ["| policy | belt (m/s) | " + " | ".join(_title(lab) for lab in labels) + " |",
             "|---|---|" + "---|" * len(labels)]
    for kind in kinds_of(summary):
        for speed, row in sorted(summary["policies"][kind].items(), key=lambda kv: float(kv[0])):
            cells = [(f"{100 * row[lab]['success']:.0f} [{100 * row[lab]['low']:.0f}, {100 * row[lab]['high']:.0f}]"
                      if lab in row else "") for lab in labels]
            lines.append(f"| {PAPER_NAMES.get(kind, kind)} | {float(speed):.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _line(ax, xs, cells, kind, style, label):
    ys = [100 * c["success"] for c in cells]
    err = [[100 * (c["success"] - c["low"]) for c in cells], [100 * (c["high"] - c["success"]) for c in cells]]
    ax.errorbar(xs, ys, yerr=err, fmt=style, color=KIND_COLORS.get(kind), capsize=2, lw=1.3, ms=4, label=label)


def plot_frontier(summary: dict):
    """Success against belt speed at the paper's latencies, asynchronous (left) and blocking
    (middle), each beside the paused run (dotted); right: success against the injected delay at the
    fastest belt, asynchronous (solid) and blocking (dashed), d = 0 being the paused run and the
    paper's latency of the kind counted at its delay (d = 1, or 5 for DP-10). Bars: 95%
    Wilson intervals; the policies' points are spread a little along x so that their bars stay
    apart. Returns the figure."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    fastest = max(float(s) for by_speed in summary["policies"].values() for s in by_speed)
    kinds = kinds_of(summary)
    for i, kind in enumerate(kinds):
        by_speed = summary["policies"][kind]
        speeds = sorted(by_speed, key=float)
        shift = 3.0 * (i - (len(kinds) - 1) / 2)  # mm/s on the speed axes, 0.15 steps on the delay axis
        name = PAPER_NAMES.get(kind, kind)
        for ax, label in zip(axes[:2], ("async_paper", "blocking_paper")):
            for lab, style, tag in ((label, "o-", name), ("paused", "^:", None)):
                have = [s for s in speeds if lab in by_speed[s]]
                if have:
                    _line(ax, [1000 * float(s) + shift for s in have], [by_speed[s][lab] for s in have], kind, style, tag)
        row = next((by_speed[s] for s in speeds if abs(float(s) - fastest) < 1e-9), {})
        for mode, style in (("async", "o-"), ("blocking", "s--")):
            at = {_delay(lab): cell for lab, cell in row.items() if lab.startswith(mode + "_d")}
            paper = row.get(f"{mode}_paper")
            if paper is not None and paper.get("delay_mean") is not None:
                at.setdefault(round(paper["delay_mean"]), paper)  # the paper's latency is a delay too (d = 1 or 5)
            if at and "paused" in row:
                ds = sorted(at)
                _line(axes[2], [shift / 20 + d for d in [0] + ds], [row["paused"]] + [at[d] for d in ds],
                      kind, style, f"{name}, {mode}")
    for ax, title in zip(axes[:2], ("asynchronous", "blocking")):
        ax.set(xlabel="belt speed (mm/s)", ylabel="success (%)", ylim=(-5, 105),
               title=f"{title}, at the paper's latencies (dotted: paused)")
    axes[2].set(xlabel="injected delay d (control steps of 20 ms)", ylabel="success (%)", ylim=(-5, 105),
                title=f"belt at {1000 * fastest:.0f} mm/s: async (solid), blocking (dashed); d = 0 is paused")
    for ax in axes:
        ax.title.set_fontsize(9)
    axes[0].legend(fontsize=8, loc="lower left")
    if not axes[2].get_legend_handles_labels()[0]:
        axes[2].text(0.5, 0.5, "no injected delays measured", ha="center", transform=axes[2].transAxes, color="0.4")
    fig.suptitle(f"the conveyor frontier: {summary['episodes']} episodes per point, seeds {summary['seed']}"
                 f"..{summary['seed'] + summary['episodes'] - 1}", fontsize=11)
    fig.tight_layout()
    return fig


def findings(summary: dict, slow: str = "dp", fast: str = "bikc") -> list[str]:
    """Sentences on the paper's speed claim from the measured cells: at which belt speed ``slow``
    (DP-10) at its paper latency falls below 50% asynchronously, and ``fast`` (BiKC) there; else the
    fastest speed measured, with both policies' asynchronous and blocking rates."""
    p = summary["policies"]
    if slow not in p or fast not in p:
        return [f"the summary lacks {slow!r} or {fast!r}"]
    n_s, n_f = PAPER_NAMES.get(slow, slow), PAPER_NAMES.get(fast, fast)
    speeds = sorted(set(p[slow]) & set(p[fast]), key=float)
    pct = lambda cell: f"{100 * cell['success']:.0f}% [{100 * cell['low']:.0f}, {100 * cell['high']:.0f}]"  # noqa: E731
    out = []
    below = [s for s in speeds if "async_paper" in p[slow][s] and p[slow][s]["async_paper"]["success"] < 0.5]
    if below:
        s = below[0]
        f = p[fast][s].get("async_paper")
        out.append(f"{n_s} at its paper latency falls below 50% asynchronously at {1000 * float(s):.0f} mm/s "
                   f"({pct(p[slow][s]['async_paper'])}); {n_f} there: {pct(f) if f else 'not measured'}.")
        if "paused" in p[slow][s]:
            out.append(f"Paused, the same {n_s} reaches {pct(p[slow][s]['paused'])} at that speed, so the drop "
                       f"{'is' if p[slow][s]['paused']['success'] >= 0.5 else 'is not only'} the latency's.")
    elif speeds:
        s = speeds[-1]
        a = {k: p[k][s] for k in (slow, fast)}
        parts = [f"{PAPER_NAMES.get(k, k)} {pct(r['async_paper'])} asynchronously, "
                 f"{pct(r['blocking_paper']) if 'blocking_paper' in r else '-'} blocking, "
                 f"{pct(r['paused']) if 'paused' in r else '-'} paused" for k, r in a.items() if "async_paper" in r]
        out.append(f"No measured belt speed brings {n_s} at its paper latency below 50% asynchronously; at the "
                   f"fastest, {1000 * float(s):.0f} mm/s: " + "; ".join(parts) + ".")
    return out
