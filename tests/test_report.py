"""report.py: Wilson interval by hand, Table 1 rows, generated sentences, keypose traces, plots."""

import math

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

import matplotlib.container  # noqa: E402

from bikc_lite import report  # noqa: E402
from bikc_lite.evaluate import stage_rates  # noqa: E402
from bikc_lite.aloha import task_spec  # noqa: E402


def test_wilson_hand_computed():
    # 5 of 10, z = 1.96: centre 0.5, half-width 1.96 * sqrt(0.025 + 3.8416 / 400) / 1.38416 = 0.26341
    lo, hi = report.wilson_interval(5, 10, z=1.96)
    assert lo == pytest.approx(0.5 - 0.263411, abs=1e-5) and hi == pytest.approx(0.5 + 0.263411, abs=1e-5)
    # 0 of 50: lower 0, upper z^2 / (n + z^2) = 3.8416 / 53.8416
    lo, hi = report.wilson_interval(0, 50, z=1.96)
    assert lo == 0.0 and hi == pytest.approx(3.8416 / 53.8416, rel=1e-9)
    lo, hi = report.wilson_interval(50, 50, z=1.96)
    assert hi == 1.0 and lo == pytest.approx(50 / 53.8416, rel=1e-9)
    # docs/facts.md Sec. 4: about +-13.4 points at p = 0.5, n = 50
    lo, hi = report.wilson_interval(25, 50)
    assert 0.13 < (hi - lo) / 2 < 0.14


def test_wilson_edge_cases():
    assert report.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        report.wilson_interval(3, 2)
    with pytest.raises(ValueError):
        report.wilson_interval(-1, 2)


def _report(task, max_rewards, latency=1.0):
    names, levels = task_spec(task).stage_names, task_spec(task).stage_rewards
    cond, cum, overall = stage_rates(max_rewards, levels, names)
    return {"task": task, "episodes": len(max_rewards), "stage_names": list(names), "stage_rewards": list(levels),
            "stage_success": cond, "stage_success_cumulative": cum, "overall_success": overall,
            "max_reward_per_episode": list(max_rewards), "latency_ms": {"mean": latency, "p50": latency, "p95": latency}}


def _paper_like(task, method, n=100):
    """Max rewards whose cumulative counts follow the paper's conditional rates."""
    rates = report.PAPER_TABLE1[task][method]
    levels = task_spec(task).stage_rewards
    counts, prev = [], n
    for r in rates:
        prev = round(prev * r / 100)
        counts.append(prev)
    rewards = [0] * (n - counts[0])
    for i, lvl in enumerate(levels):
        nxt = counts[i + 1] if i + 1 < len(counts) else 0
        rewards += [lvl] * (counts[i] - nxt)
    return rewards


def test_reached_and_overall():
    assert report.reached_counts([0, 1, 2, 2, 4], (1, 2, 4)) == [4, 3, 1]
    rate, lo, hi = report.overall_with_interval(_report("transfer_cube", [0, 1, 2, 2, 4]))
    assert rate == pytest.approx(0.2) and (lo, hi) == pytest.approx(report.wilson_interval(1, 5))


def test_paper_overall_is_the_product():
    assert report.paper_overall("insertion", "BiKC") == pytest.approx(0.98 * 0.96 * 0.43)
    assert report.paper_overall("transfer_cube", "DP") == pytest.approx(0.96 ** 3)


def test_table1_rows_and_markdown():
    reps = {"insertion": {"bikc": _report("insertion", [0, 2, 3, 4], 2.0), "cp": _report("insertion", [0, 0, 1, 1], 2.5),
                          "dp": _report("insertion", [4, 4, 4, 4], 20.0)}}
    rows = report.table1_rows(reps)
    assert [r["row"] for r in rows] == ["To grasp", "To contact", "To insert", "overall", "latency"]
    assert rows[0]["ours"]["bikc"] == pytest.approx((0.75, 0.75))
    assert rows[1]["ours"]["cp"] == (None, 0.0)                  # nobody grasped: no attempts at contact
    assert rows[0]["paper"] == pytest.approx({"ACT": 0.93, "DP": 0.83, "CP": 0.83, "BiKC": 0.98})
    assert rows[3]["ours"]["dp"][0] == 1.0 and rows[4]["ours"]["dp"] == 20.0
    md = report.table1_markdown(reps)
    lines = md.splitlines()
    assert lines[0].startswith("| Task | Sub-stage | ACT (paper) | DP (paper) | DP (ours) | CP (paper) | CP (ours)")
    assert len(lines) == 2 + 5
    assert "| Insertion | To grasp | 93 | 83 | 100 (100) | 83 | 0 (0) | 98 | 75 (75) |" in md
    assert "– (0)" in md and "20.00" in md


def test_sentences_follow_the_numbers():
    n = 100
    same = {t: {k: _report(t, _paper_like(t, report.PAPER_NAMES[k], n), lat) for k, lat in
                (("bikc", 2.0), ("cp", 2.0), ("dp", 20.0))} for t in ("transfer_cube", "insertion")}
    text = "\n".join(report.comparison_sentences(same))
    assert "inside our 95% interval for DP, CP and BiKC" in text
    assert "10.0x BiKC's" in text and "above the 4.4x of the paper's real-robot computer" in text
    assert "'To insert'" in text and "the same stage" in text
    worse = {t: dict(v) for t, v in same.items()}
    worse["insertion"]["bikc"] = _report("insertion", [0] * n, 5.0)
    text = "\n".join(report.comparison_sentences(worse, dp_label="DP-10"))
    assert "below it for BiKC (0% vs 40%)" in text
    assert "DP-10's mean latency per chunk is 4.0x BiKC's" in text and "below the 4.4x" in text
    assert "'To grasp' here (conditional 0%)" in text and "opposite sign" in text
    # the keypose's contribution is the difference of the displayed percentages: the paper's
    # Insertion overall is 40.5% (BiKC) and 16.7% (CP), shown as 40 and 17, so +23, not +24
    assert round(100 * report.paper_overall("insertion", "BiKC")) == 40
    assert round(100 * report.paper_overall("insertion", "CP")) == 17
    assert "+23 in the paper" in text and "+24" not in text
    # a tie at the top is called a tie
    tie = {"transfer_cube": {k: _report("transfer_cube", [4, 0]) for k in ("dp", "cp", "bikc")}}
    assert "a tie" in report.comparison_sentences(tie)[1]
    # separation by a two-proportion test: 0 of 100 against the others' paper-like rates
    assert "separates it from BiKC (p = " in text and "two-proportion test here: z = " in text


def test_two_proportion_test_against_the_chi_square_test():
    """The pooled z-test's two-sided p is the uncorrected chi-square test's of the 2x2 table (z^2 = chi^2)."""
    from scipy.stats import chi2_contingency

    for k1, n1, k2, n2 in ((35, 50, 22, 50), (44, 100, 41, 100), (3, 20, 15, 40), (0, 30, 5, 30)):
        z, p = report.two_proportion_test(k1, n1, k2, n2)
        chi2, p_ref, _, _ = chi2_contingency([[k1, n1 - k1], [k2, n2 - k2]], correction=False)
        assert z * z == pytest.approx(chi2, rel=1e-9) and p == pytest.approx(p_ref, rel=1e-9)
        assert (z > 0) == (k1 / n1 > k2 / n2)
    assert report.two_proportion_test(5, 5, 7, 7) == (0.0, 1.0)
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        report.two_proportion_test(6, 5, 1, 5)


def test_latency_ratio_missing():
    assert report.latency_ratio({"dp": {"latency_ms": {"mean": 10.0}}, "bikc": {"latency_ms": {"mean": 2.0}}}) == 5.0
    assert report.latency_ratio({"dp": {"latency_ms": {"mean": 10.0}}}) is None
    assert report.latency_ratio({"dp": {"latency_ms": {"mean": None}}, "bikc": {"latency_ms": {"mean": 2.0}}}) is None


def test_targets_over_time_by_hand():
    a, b = np.ones(3), 2 * np.ones(3)
    tg = report.targets_over_time([(2, a, math.inf), (5, b, 0.1)], 7, dim=3)
    assert np.isnan(tg[:2]).all() and (tg[2:5] == 1).all() and (tg[5:] == 2).all()
    q = np.zeros((7, 3))
    dev = report.deviation_over_time(q, tg)
    assert np.isnan(dev[:2]).all() and dev[2:5] == pytest.approx(np.sqrt(3)) and dev[5:] == pytest.approx(np.sqrt(12))


def test_plots_run():
    class R:
        qpos = np.linspace(0, 1, 40)[:, None] * np.ones((1, 14))
        targets = [(0, np.full(14, 0.5), math.inf), (24, np.ones(14), 0.2)]
    fig = report.plot_rollout_keyposes(R(), joints=(0, 13), epsilon=0.3, action_horizon=8, title="t")
    assert len(fig.axes) == 3
    tg = np.r_[np.full(24, 0.5), np.ones(16)]           # the target in force, by hand
    dev = np.abs(R.qpos[:, 0] - tg) * np.sqrt(14)        # all 14 joints move together
    for ax, j in zip(fig.axes[:2], (0, 13)):
        np.testing.assert_allclose(ax.lines[0].get_ydata(), R.qpos[:, j])
        np.testing.assert_allclose(ax.lines[1].get_ydata(), tg)
        assert ax.lines[1].get_drawstyle() == "steps-post"
        assert ax.get_ylabel() == f"joint {j}"
    last = fig.axes[2]
    np.testing.assert_allclose(last.lines[0].get_ydata(), dev)
    np.testing.assert_array_equal(last.lines[1].get_xdata(), [0, 8, 16, 24, 32])   # a new chunk every 8 steps
    np.testing.assert_allclose(last.lines[1].get_ydata(), dev[[0, 8, 16, 24, 32]])
    assert list(last.lines[2].get_ydata()) == [0.3, 0.3]                           # epsilon
    for ax in fig.axes:                                  # one dashed switch line, at step 24
        assert [list(ln.get_xdata()) for ln in ax.lines if ln.get_linestyle() == "--"] == [[24, 24]]
    assert last.get_ylabel() == "deviation" and fig._suptitle.get_text() == "t"
    assert [t.get_text() for t in last.get_legend().get_texts()] == [
        "||q_t - target||", "checked at a new chunk", "threshold δ = 0.3"]
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == [
        "actual joint q_t", "target keypose in force"]


def test_receding_horizon_timeline_by_hand():
    import matplotlib.pyplot as plt

    class R:
        qpos = np.linspace(0, 1, 40)[:, None] * np.ones((1, 14))
        targets = [(0, np.full(14, 0.5), math.inf), (24, np.ones(14), 0.2)]
    fig = report.plot_receding_horizon(R(), action_horizon=8, horizon=16, delta=0.3)
    chunks, tests, index = fig.axes
    bars = chunks.patches
    assert len(bars) == 2 * 5                                            # chunks at 0, 8, 16, 24, 32: horizon + executed
    assert sorted({round(b.get_x()) for b in bars}) == [0, 8, 16, 24, 32]
    assert sorted({round(b.get_width()) for b in bars}) == [8, 16]
    # tests at the chunk starts 8, 16, 24, 32; the rollout switched at 24, so that test passed
    assert list(tests.lines[0].get_xdata()) == [24]
    assert sorted(tests.lines[1].get_xdata()) == [8, 16, 32]
    np.testing.assert_array_equal(index.lines[0].get_ydata(), np.r_[np.ones(24), 2 * np.ones(16)])
    plt.close(fig)

    reps = {"transfer_cube": {k: _report("transfer_cube", [0, 1, 4]) for k in ("dp", "cp", "bikc")}}
    fig = report.plot_table1(reps)
    assert len(fig.axes) == 1
    ax = fig.axes[0]
    # max rewards 0, 1, 4: grasp 2/3, lift 1/2, transfer 1/1, overall 1/3
    bars = [c for c in ax.containers if isinstance(c, matplotlib.container.BarContainer)]
    assert [b.get_label() for b in bars] == ["DP (ours)", "CP (ours)", "BiKC (ours)"]
    for b in bars:
        assert [p.get_height() for p in b] == pytest.approx([200 / 3, 50, 100, 100 / 3])
    lo, hi = report.wilson_interval(1, 3)
    errs = [c for c in ax.containers if isinstance(c, matplotlib.container.ErrorbarContainer)]
    assert len(errs) == 3
    for e in errs:
        assert sorted(float(ln.get_ydata()[0]) for ln in e.lines[1]) == pytest.approx([100 * lo, 100 * hi])
    diamonds = [ln for ln in ax.lines if ln.get_marker() == "D" and ln.get_markerfacecolor() != "white"]
    want = [list(report.PAPER_TABLE1["transfer_cube"][m]) + [100 * report.paper_overall("transfer_cube", m)]
            for m in ("DP", "CP", "BiKC")]
    assert [list(ln.get_ydata()) for ln in diamonds] == [pytest.approx(w) for w in want]
    hollow = [ln for ln in ax.lines if ln.get_marker() == "D" and ln.get_markerfacecolor() == "white"]
    assert [float(ln.get_ydata()[0]) for ln in hollow] == [report.PAPER_TABLE1["transfer_cube"][m][-1]
                                                            for m in ("DP", "CP", "BiKC")]
    dots = [ln for ln in ax.lines if ln.get_marker() == "o"]   # cumulative: 2/3, 1/3, 1/3 of the episodes
    assert all(list(ln.get_ydata()) == pytest.approx([200 / 3, 100 / 3, 100 / 3]) for ln in dots) and len(dots) == 3
    assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == sorted(
        ["paper (overall: product)", "paper overall: last stage", "cumulative (ours)", "DP (ours)", "CP (ours)",
         "BiKC (ours)"])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["To grasp", "Lifting", "Transferring", "overall"]
    assert ax.get_title().startswith("Transfer: ") and ax.get_ylabel() == "success (%)"
    import matplotlib.pyplot as plt
    plt.close("all")


def test_table1_figure_draws_act_and_leaves_out_a_task_where_every_episode_succeeded():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = {k: _report("transfer_cube", [4, 4, 4]) for k in ("act", "dp", "cp", "bikc")}
    mixed = {k: _report("insertion", [0, 4, 2]) for k in ("act", "dp", "cp", "bikc")}
    for draw in (report.plot_table1, report.plot_max_rewards):
        fig = draw({"transfer_cube": done, "insertion": mixed})
        assert len(fig.axes) == 1 and fig.axes[0].get_title().startswith("Insertion")
        assert any("Transfer" in t.get_text() and "every policy" in t.get_text() for t in fig.texts)
        bars = [c for c in fig.axes[0].containers if isinstance(c, matplotlib.container.BarContainer)]
        assert [b.get_label().split(" ")[0] for b in bars] == ["ACT", "DP", "CP", "BiKC"]
        assert len({tuple(b.patches[0].get_facecolor()) for b in bars}) == 4   # four colours
        plt.close(fig)
    fig = report.plot_table1({"transfer_cube": done})   # all at the ceiling: drawn anyway, nothing named
    assert len(fig.axes) == 1 and not fig.texts
    plt.close("all")


def test_wilson_exact_ends_and_plot_with_a_zero_rate_policy():
    import matplotlib

    matplotlib.use("Agg")
    from bikc_lite import report as rp

    assert rp.wilson_interval(0, 50)[0] == 0.0 and rp.wilson_interval(50, 50)[1] == 1.0
    zero = {"stage_names": ["a", "b", "c"], "stage_success": {"a": 0.0, "b": None, "c": None},
            "stage_success_cumulative": {"a": 0.0, "b": 0.0, "c": 0.0}, "overall_success": 0.0,
            "episodes": 50, "max_reward_per_episode": [0] * 50, "stage_rewards": [1, 2, 4]}
    fig = rp.plot_table1({"transfer_cube": {"dp": zero, "cp": zero, "bikc": zero}})
    ax = fig.axes[0]
    bars = [c for c in ax.containers if isinstance(c, matplotlib.container.BarContainer)]
    assert len(bars) == 3
    for b in bars:   # a stage nobody attempted is a missing (NaN) bar, not a 0% one
        h = [p.get_height() for p in b]
        assert h[0] == 0.0 and np.isnan(h[1]) and np.isnan(h[2]) and h[3] == 0.0
    upper = 100 * rp.wilson_interval(0, 50)[1]
    errs = [c for c in ax.containers if isinstance(c, matplotlib.container.ErrorbarContainer)]
    for e in errs:   # the interval of 0/50 runs from 0 to the Wilson upper bound
        assert sorted(float(ln.get_ydata()[0]) for ln in e.lines[1]) == pytest.approx([0.0, upper])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["a", "b", "c", "overall"]
    import matplotlib.pyplot as plt
    plt.close("all")


def test_table1_with_act_measured_has_one_act_paper_column():
    from bikc_lite import report
    from bikc_lite.aloha import task_spec

    spec = task_spec("transfer_cube")
    r = {"stage_names": list(spec.stage_names), "stage_rewards": list(spec.stage_rewards), "episodes": 4,
         "max_reward_per_episode": [4, 4, 0, 2], "latency_ms": {"mean": 1.0},
         "stage_success": {n: 0.5 for n in spec.stage_names}, "stage_success_cumulative": {n: 0.5 for n in spec.stage_names},
         "overall_success": 0.5}
    md = report.table1_markdown({"transfer_cube": {"act": r, "bikc": r}}, kinds=("act", "bikc"))
    head = md.splitlines()[0]
    assert head.count("ACT (paper)") == 1 and "ACT (ours)" in head
    overall = next(line for line in md.splitlines() if "overall" in line)
    assert "| 75 (86) |" in overall  # the paper's ACT: 0.97 * 0.90 * 0.86 = 75%, or 86% read as cumulative
    assert report.table1_markdown({"transfer_cube": {"bikc": r}}, kinds=("bikc",)).splitlines()[0].count("ACT") == 1


def test_where_episodes_end_by_hand():
    from types import SimpleNamespace

    from bikc_lite import report

    assert report.max_reward_histogram({"max_reward_per_episode": [0, 4, 4, 2, 0, 0]}).tolist() == [3, 0, 1, 0, 2]
    rolls = [SimpleNamespace(targets=[1], max_reward=2), SimpleNamespace(targets=[1], max_reward=0),
             SimpleNamespace(targets=[1, 2, 3], max_reward=4), SimpleNamespace(targets=[1, 2], max_reward=4)]
    assert report.stuck_counts(rolls, 4) == {1: {"success": 0, "fail": 2}, 2: {"success": 1, "fail": 0},
                                             3: {"success": 1, "fail": 0}}


def test_the_keypose_sentence_names_different_recipes_instead_of_a_contribution():
    n = 100
    reps = {"insertion": {k: _report("insertion", _paper_like("insertion", report.PAPER_NAMES[k], n), 2.0)
                          for k in ("bikc", "cp")}}
    term = report.recipe_label({"preset": "reference", "generator": {"steps": 40000},
                                "overrides": ["consistency.denoise_weight=1"]})
    plain = report.recipe_label({"preset": "reference", "generator": {"steps": 40000}, "overrides": []})
    assert term == "reference preset, 40000 steps, --set consistency.denoise_weight=1"
    assert plain == "reference preset, 40000 steps"
    mixed = "\n".join(report.comparison_sentences(reps, recipes={"insertion": {"bikc": term, "cp": plain}}))
    assert "trained differently (BiKC: " + term + "; CP: " + plain + ")" in mixed
    assert "keypose's contribution (" not in mixed
    same = "\n".join(report.comparison_sentences(reps, recipes={"insertion": {"bikc": term, "cp": term}}))
    assert "the keypose's contribution (BiKC minus CP" in same and "trained differently" not in same
