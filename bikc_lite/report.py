"""The paper's Table 1 beside our own evaluation (notebook 06): tables, intervals, sentences, plots.

- :data:`PAPER_TABLE1`: the paper's simulated per-sub-stage success rates (%), copied from
  its Table 1, with ACT's column (which the paper copies from the ACT paper).
- :func:`wilson_interval`: the 95% Wilson score interval of a success rate.
- :func:`overall_with_interval`, :func:`paper_overall` (stage counts come from
  :func:`bikc_lite.evaluate.reached_counts`).
- :func:`table1_rows` / :func:`table1_markdown`: per sub-stage success (conditional, as the
  paper computes it, and cumulative), overall success with its interval and latency per
  chunk, our numbers next to the paper's.
- :func:`latency_ratio` and :func:`comparison_sentences`: sentences generated from the
  measured numbers (nothing about our results is written in advance).
- the figures (:mod:`bikc_lite.report_plots`, re-exported here): :func:`plot_table1`,
  :func:`plot_max_rewards`, and :func:`targets_over_time`, :func:`deviation_over_time`,
  :func:`plot_rollout_keyposes`: BiKC's predicted target keyposes during a closed-loop rollout
  against the actual joints.

``reports`` arguments are ``{task: {kind: report}}`` where each report is what
:func:`bikc_lite.evaluate.evaluate_policy` returns (the ``eval --json`` schema): it needs
``stage_names``, ``stage_rewards``, ``stage_success``, ``stage_success_cumulative``,
``overall_success``, ``max_reward_per_episode``, ``episodes`` and ``latency_ms``.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from .aloha import TASKS
from .evaluate import reached_counts
from .policies.registry import KINDS

PAPER_TABLE1 = {name: dict(spec.paper_table1) for name, spec in TASKS.items() if spec.paper_table1}
"""Paper Table 1, success (%) of each sub-stage (Transfer: To grasp, Lifting, Transferring;
Insertion: To grasp, To contact, To insert), averaged over 3 training seeds x 50 rollouts
(each task module's ``paper_table1``)."""

PAPER_TABLE2_CONVEYOR = {"ACT": {"Put": 95, "Pick": 0, "overall": 0.0, "latency_ms": 27.4, "duration_s": 29.3},
                         "DP": {"Put": 100, "Pick": 10, "overall": 10.0, "latency_ms": 115.6, "duration_s": 25.5},
                         "CP": {"Put": 100, "Pick": 100, "overall": 100.0, "latency_ms": 23.3, "duration_s": 18.4},
                         "BiKC": {"Put": 100, "Pick": 100, "overall": 100.0, "latency_ms": 27.8, "duration_s": 19.7}}
"""Paper Table 2, Placing and Picking on Conveyor (real robot, 20 rollouts each): success (%) of
each sub-stage (conditional), overall, inference latency per chunk (ms) and total duration (s)."""

PAPER_NAMES = {name: kind.title for name, kind in KINDS.items()}
"""Our policy kinds -> the column names of the paper's Table 1."""

TASK_TITLES = {name: spec.title for name, spec in TASKS.items()}
"""Row titles of Table 1."""

Z95 = 1.959963984540054
"""Standard normal quantile of 0.975 (two-sided 95%)."""


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a binomial rate ``successes / n`` (fractions in [0, 1]).

    centre = (p + z^2 / 2n) / (1 + z^2 / n), half-width = z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n).
    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n
    successes. ``n == 0`` gives ``(0.0, 1.0)`` (no information).
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends (no 1e-17 rounding)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def two_proportion_test(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float]:
    """Pooled two-proportion z-test of k1/n1 against k2/n2: ``(z, two-sided p)``.

    z = (p1 - p2) / sqrt(p (1 - p) (1/n1 + 1/n2)) with the pooled p = (k1 + k2) / (n1 + n2);
    p = erfc(|z| / sqrt 2). Equal rates at 0% or 100% give (0, 1).
    """
    for k, n in ((k1, n1), (k2, n2)):
        if n < 1 or not 0 <= k <= n:
            raise ValueError(f"two_proportion_test: need 0 <= successes <= n and n >= 1, got {k} of {n}")
    pooled = (k1 + k2) / (n1 + n2)
    var = pooled * (1 - pooled) * (1 / n1 + 1 / n2)
    if var == 0:
        return 0.0, 1.0
    z = (k1 / n1 - k2 / n2) / math.sqrt(var)
    return z, math.erfc(abs(z) / math.sqrt(2))


def successes(report: Mapping) -> tuple[int, int]:
    """(successes, episodes) of an ``eval`` report: episodes whose maximum reward reached the last stage."""
    r = list(report["max_reward_per_episode"])
    return sum(x >= report["stage_rewards"][-1] for x in r), len(r)



def overall_with_interval(report: Mapping) -> tuple[float, float, float]:
    """``(overall success, Wilson low, Wilson high)`` of one evaluation report (fractions)."""
    n = len(report["max_reward_per_episode"])
    k = reached_counts(report["max_reward_per_episode"], report["stage_rewards"])[-1]
    lo, hi = wilson_interval(k, n)
    return k / n, lo, hi


def results_record(reports: Mapping[str, Mapping[str, Mapping]], preset: str,
                   sources: Mapping[tuple[str, str], str] | None = None) -> dict:
    """Table 1 as data: ``{"preset", "tasks": {task: {kind: {...}}}}`` for ``results.json``.

    Per task and policy: episodes, first seed, conditional and cumulative stage rates, overall
    with its Wilson interval, latency per chunk, and where the policy came from (``sources``
    maps (task, kind) to the message of :func:`bikc_lite.runs.get_policy`), whether the rates are
    the shipped policy's recorded evaluation (:func:`bikc_lite.runs.evaluate_lesson`) or this
    run's, plus the shipped policy's manifest entry when the source was the shipped one.
    """
    from . import pretrained

    shipped = {(e["task"], e["policy"]): e for e in pretrained.read_manifest()["policies"]}
    out = {"preset": preset, "tasks": {}}
    for task, by_kind in reports.items():
        for kind, r in by_kind.items():
            overall, lo, hi = overall_with_interval(r)
            src = (sources or {}).get((task, kind))
            out["tasks"].setdefault(task, {})[kind] = {
                "episodes": r["episodes"], "seed": r["seed"], "stage_success": r["stage_success"],
                "stage_success_cumulative": r["stage_success_cumulative"], "overall_success": overall,
                "overall_wilson95": [lo, hi], "latency_ms_per_chunk": r["latency_ms"], "source": src,
                "rates_from": "the shipped policy's recorded evaluation" if r.get("recorded") else "this run",
                "manifest": shipped.get((task, kind)) if src and "shipped" in src else None}
    return out


def paper_overall(task: str, method: str, paper: Mapping = PAPER_TABLE1) -> float:
    """The paper's overall success (fraction) = product of its per-stage rates, read as conditional."""
    # NOTE(bikc): Table 1 does not say whether its rates are conditional; here they are read as conditional, so the paper's overall is their product.
    return float(np.prod([v / 100 for v in paper[task][method]]))


def latency_ratio(task_reports: Mapping[str, Mapping], slow: str = "dp", fast: str = "bikc") -> float | None:
    """Mean latency per chunk of ``slow`` over that of ``fast`` (same run); None when one is missing."""
    try:
        a, b = task_reports[slow]["latency_ms"]["mean"], task_reports[fast]["latency_ms"]["mean"]
    except KeyError:
        return None
    if a is None or b is None or b <= 0:
        return None
    return float(a) / float(b)


def _pct(x: float | None, digits: int = 0) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f}"


def table1_rows(reports: Mapping[str, Mapping[str, Mapping]], kinds: Sequence[str] = ("dp", "cp", "bikc"),
                paper: Mapping = PAPER_TABLE1) -> list[dict]:
    """Numeric rows of the comparison, one per (task, sub-stage), then 'overall' and 'latency' per task.

    Each row: ``{"task", "row", "ours": {kind: value}, "paper": {method: value}}`` where for a
    sub-stage ``value`` is ``(conditional, cumulative)`` fractions (conditional None when no
    episode attempted the stage) and the paper's is its percentage / 100; for 'overall'
    ours is ``(rate, low, high)`` (Wilson 95%) and the paper's the product of its stage
    rates; for 'latency' ours is the mean ms per chunk and the paper's None (not measured
    in simulation).
    """
    rows = []
    for task, by_kind in reports.items():
        names = next(iter(by_kind.values()))["stage_names"]
        methods = _paper_only(kinds) + [PAPER_NAMES.get(k, k) for k in kinds]
        for i, name in enumerate(names):
            rows.append({"task": task, "row": name,
                         "ours": {k: (by_kind[k]["stage_success"][name], by_kind[k]["stage_success_cumulative"][name])
                                  for k in kinds if k in by_kind},
                         "paper": {m: paper[task][m][i] / 100 for m in methods if m in paper.get(task, {})}})
        rows.append({"task": task, "row": "overall",
                     "ours": {k: overall_with_interval(by_kind[k]) for k in kinds if k in by_kind},
                     "paper": {m: paper_overall(task, m, paper) for m in methods if m in paper.get(task, {})}})
        rows.append({"task": task, "row": "latency",
                     "ours": {k: by_kind[k]["latency_ms"]["mean"] for k in kinds if k in by_kind},
                     "paper": {m: None for m in methods}})
    return rows


def table1_markdown(reports: Mapping[str, Mapping[str, Mapping]], kinds: Sequence[str] = ("dp", "cp", "bikc"),
                    paper: Mapping = PAPER_TABLE1) -> str:
    """Table 1's layout as a Markdown table: per task and sub-stage, the paper's % and ours.

    Our sub-stage cells read ``conditional (cumulative)``; the overall row gives the rate and
    its 95% Wilson interval, and the paper's overall under both readings of its table: the
    product of the stage rates (conditional) and, in brackets, the last stage's rate
    (cumulative); the last row the mean latency per chunk in ms.
    """
    rows = table1_rows(reports, kinds, paper)
    only = _paper_only(kinds)  # ACT's paper column alone when ACT was not measured here
    cols = only + [PAPER_NAMES.get(k, k) for k in kinds]
    head = ["Task", "Sub-stage"] + [f"{m} (paper)" for m in only]
    for k in kinds:
        head += [f"{PAPER_NAMES.get(k, k)} (paper)", f"{PAPER_NAMES.get(k, k)} (ours)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    last_task = None
    for r in rows:
        title = TASK_TITLES.get(r["task"], r["task"]) if r["task"] != last_task else ""
        last_task = r["task"]
        if r["row"] == "latency":
            label = "latency / chunk (ms)"
            cells = ["–"] * len(only) + sum([["–", "–" if r["ours"].get(k) is None else f"{r['ours'][k]:.2f}"]
                                               for k in kinds], [])
        elif r["row"] == "overall":
            # the paper does not say whether its stage rates are conditional: its overall is the
            # product under that reading, and its last stage's rate if they are cumulative
            label = "**overall**: paper as product (as cumulative)"
            last = {m: v[-1] / 100 for m, v in paper.get(r["task"], {}).items()}

            def both(m):
                return f"{_pct(r['paper'].get(m))} ({_pct(last.get(m))})" if m in last else "–"

            cells = [both(m) for m in only]
            for k, m in zip(kinds, cols[len(only):]):
                o = r["ours"].get(k)
                ours = "–" if o is None else f"**{_pct(o[0])}** [{_pct(o[1])}, {_pct(o[2])}]"
                cells += [both(m), ours]
        else:
            label = r["row"]
            cells = [_pct(r["paper"].get(m)) for m in only]
            for k, m in zip(kinds, cols[len(only):]):
                o = r["ours"].get(k)
                cells += [_pct(r["paper"].get(m)), "–" if o is None else f"{_pct(o[0])} ({_pct(o[1])})"]
        lines.append("| " + " | ".join([title, label] + cells) + " |")
    return "\n".join(lines)


def _paper_only(kinds: Sequence[str]) -> list[str]:
    """The paper's methods shown without a measured column of ours: ACT, unless 'act' is among ``kinds``."""
    return [] if "act" in kinds else ["ACT"]


def _join(items: Sequence[str]) -> str:
    items = list(items)
    if not items:
        return "none"
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def comparison_sentences(reports: Mapping[str, Mapping[str, Mapping]], kinds: Sequence[str] = ("dp", "cp", "bikc"),
                         paper: Mapping = PAPER_TABLE1, latency_reference: float = 114.0 / 26.0,
                         dp_label: str = "DP", recipes: Mapping[str, Mapping[str, str]] | None = None) -> list[str]:
    """Sentences on what matches the paper and what does not, generated from the measured numbers.

    Per task: which methods' overall success is consistent with the paper's (the paper's
    value inside our 95% Wilson interval) and which is above or below; the best method here
    and in the paper, and which others a two-proportion test (p < 0.05) does not separate from it;
    BiKC's weakest sub-stage here and in the paper; BiKC minus CP (the keypose's contribution) here,
    with its two-proportion test, and in the paper; and the latency ratio DP / BiKC beside
    ``latency_reference``, the paper's ratio on its real robot's computer (Table 2: DP 114 ms, BiKC
    26 ms; DP named ``dp_label``, e.g. 'DP-10'). ``recipes[task][kind]``, when given, describes how each
    policy was trained (:func:`recipe_label`); where BiKC's and CP's differ, the keypose sentence says
    that their difference is not the keypose's alone.
    """
    out = []
    for task, by_kind in reports.items():
        title = TASK_TITLES.get(task, task)
        present = [k for k in kinds if k in by_kind]
        ours = {k: overall_with_interval(by_kind[k]) for k in present}
        theirs = {k: paper_overall(task, PAPER_NAMES[k], paper) for k in present}
        out.append(_agreement_sentence(title, by_kind, present, ours, theirs))
        out.append(_best_sentence(title, by_kind, present, ours, theirs))
        if "bikc" in by_kind:
            out.append(_weakest_stage_sentence(title, by_kind["bikc"], paper[task]["BiKC"]))
        if "bikc" in by_kind and "cp" in by_kind:
            rec = (recipes or {}).get(task, {})
            out.append(_keypose_sentence(title, by_kind, ours, theirs, rec.get("bikc"), rec.get("cp")))
        ratio = latency_ratio(by_kind)
        if ratio is not None:
            side = "above" if ratio > latency_reference else "below"
            out.append(f"{title}: {dp_label}'s mean latency per chunk is {ratio:.1f}x BiKC's in the same run "
                       f"({by_kind['dp']['latency_ms']['mean']:.2f} vs {by_kind['bikc']['latency_ms']['mean']:.2f} ms), "
                       f"{side} the {latency_reference:.1f}x of the paper's real-robot computer (its Table 2); "
                       f"the paper does not measure latency in simulation.")
    return out


def _agreement_sentence(title, by_kind, present, ours, theirs) -> str:
    n = len(by_kind[present[0]]["max_reward_per_episode"])
    inside = [PAPER_NAMES[k] for k in present if ours[k][1] <= theirs[k] <= ours[k][2]]
    below = [f"{PAPER_NAMES[k]} ({_pct(ours[k][0])}% vs {_pct(theirs[k])}%)" for k in present if ours[k][2] < theirs[k]]
    above = [f"{PAPER_NAMES[k]} ({_pct(ours[k][0])}% vs {_pct(theirs[k])}%)" for k in present if ours[k][1] > theirs[k]]
    s = f"{title}, overall success over {n} episodes: the paper's value lies " + (
        f"inside our 95% interval for {_join(inside)}" if inside else "outside our 95% interval for every method")
    if below:
        s += f"; we are below it for {_join(below)}"
    if above:
        s += f"; we are above it for {_join(above)}"
    return s + "."


def _best_sentence(title, by_kind, present, ours, theirs) -> str:
    top = max(ours[k][0] for k in present)
    best = [k for k in present if ours[k][0] == top]
    best_paper = max(present, key=lambda k: theirs[k])
    s = (f"{title}: the best overall here is {_join([PAPER_NAMES[k] for k in best])} ({_pct(top)}%"
         + (", a tie" if len(best) > 1 else "") + f"), in the paper {PAPER_NAMES[best_paper]} "
         f"({_pct(theirs[best_paper])}%)")
    tests = {k: two_proportion_test(*successes(by_kind[best[0]]), *successes(by_kind[k]))
             for k in present if k not in best}
    close = [k for k, (_, p) in tests.items() if p >= 0.05]
    apart = [k for k, (_, p) in tests.items() if p < 0.05]
    if apart:
        s += "; a two-proportion test separates it from " + _join(
            [f"{PAPER_NAMES[k]} (p = {tests[k][1]:.2g})" for k in apart])
    if close:
        s += "; it does not separate it from " + _join([f"{PAPER_NAMES[k]} (p = {tests[k][1]:.2g})" for k in close])
    return s + "."


def _weakest_stage_sentence(title, bikc: Mapping, paper_rates: Sequence[int]) -> str:
    known = {nm: v for nm, v in bikc["stage_success"].items() if v is not None}
    names = bikc["stage_names"]
    pp = dict(zip(names, paper_rates))
    low = min(pp.values())
    weakest_p = [nm for nm in names if pp[nm] == low]
    at_p = f"{_join([repr(nm) for nm in weakest_p])} ({low}%)"
    if known and min(known.values()) >= 1.0:
        return f"{title}: BiKC completes every stage it attempts here; in the paper it loses most at {at_p}."
    if not known:
        return f"{title}: no BiKC episode attempted any stage."
    weakest = min(known, key=known.get)
    s = (f"{title}: BiKC loses the largest share of its attempts at '{weakest}' here "
         f"(conditional {_pct(known[weakest])}%), in the paper at {at_p}")
    return s + (" — the same stage." if weakest in weakest_p else " — a different stage.")


def recipe_label(train_report: Mapping) -> str:
    """How a policy was trained, from its ``train.json``: preset, generator steps and ``--set`` overrides,
    e.g. 'reference preset, 40000 steps, --set consistency.denoise_weight=1'."""
    steps = (train_report.get("generator") or {}).get("steps")
    return ", ".join([f"{train_report.get('preset', '?')} preset"] + ([f"{steps} steps"] if steps else [])
                     + [f"--set {o}" for o in train_report.get("overrides") or ()])


def _keypose_sentence(title, by_kind, ours, theirs, bikc_recipe=None, cp_recipe=None) -> str:
    # differences of the rounded percentages the sentences and tables display, so that a
    # reader who subtracts the printed numbers gets the printed difference
    d_ours = float(_pct(ours["bikc"][0])) - float(_pct(ours["cp"][0]))
    d_paper = float(_pct(theirs["bikc"])) - float(_pct(theirs["cp"]))
    if round(d_ours) == 0:
        tail = " — no difference here"
    elif (d_ours > 0) == (d_paper > 0):
        tail = " — the paper's sign"
    else:
        tail = " — the opposite sign to the paper's"
    z, p = two_proportion_test(*successes(by_kind["bikc"]), *successes(by_kind["cp"]))
    if bikc_recipe is not None and cp_recipe is not None and bikc_recipe != cp_recipe:
        return (f"{title}: BiKC minus CP is {d_ours:+.0f} points overall here (z = {z:+.2f}, p = {p:.2g}), but "
                f"the two were trained differently (BiKC: {bikc_recipe}; CP: {cp_recipe}), so the difference "
                f"is not the keypose's contribution alone; the paper's is {d_paper:+.0f}.")
    return (f"{title}: the keypose's contribution (BiKC minus CP, the same generator without keyposes) "
            f"is {d_ours:+.0f} points overall here and {d_paper:+.0f} in the paper{tail}; "
            f"two-proportion test here: z = {z:+.2f}, p = {p:.2g}"
            + (" (separated at 5%)." if p < 0.05 else " (not separated at 5%)."))



# --------------------------------------------------------------------------- where episodes end

def max_reward_histogram(report: Mapping, levels: int = 5) -> np.ndarray:
    """Episodes per maximum staged reward 0..levels-1, ``(levels,)`` ints, from one evaluation report."""
    return np.bincount(np.asarray(report["max_reward_per_episode"], dtype=int), minlength=levels)[:levels]


def stuck_counts(rollouts: Sequence, success_reward: int) -> dict[int, dict[str, int]]:
    """BiKC's episodes by the target in force when they ended: ``{j: {"success": n, "fail": m}}``.

    ``j`` is the number of targets taken (``len(rollout.targets)``): an episode that ends on
    target j never reached it (or, on the last keypose, kept predicting it); j = 1 means it never
    left the first target.
    """
    out: dict[int, dict[str, int]] = {}
    for r in rollouts:
        j = len(r.targets)
        key = "success" if r.max_reward >= success_reward else "fail"
        out.setdefault(j, {"success": 0, "fail": 0})[key] += 1
    return dict(sorted(out.items()))


from .report_plots import (  # noqa: E402,F401  (the figures; re-exported)
    deviation_over_time, plot_max_rewards, plot_receding_horizon, plot_rollout_keyposes, plot_table1,
    targets_over_time,
)
