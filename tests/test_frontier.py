"""The conveyor frontier's table, figure and findings, on a hand-made summary."""

import json

import pytest

from bikc_lite import frontier


def _cell(k, n=50):
    from bikc_lite.report import wilson_interval

    lo, hi = wilson_interval(k, n)
    return {"success": k / n, "low": lo, "high": hi, "episodes": n}


def _summary():
    rows = {"dp": {"0.074": {"paused": 45, "async_paper": 44, "blocking_paper": 40},
                   "0.250": {"paused": 40, "async_paper": 20, "blocking_paper": 5, "async_d4": 30, "async_d8": 10,
                             "blocking_d2": 12}},
            "bikc": {"0.074": {"paused": 48, "async_paper": 48, "blocking_paper": 47},
                     "0.250": {"paused": 46, "async_paper": 45, "blocking_paper": 41, "async_d4": 44, "async_d8": 30,
                               "blocking_d2": 35}}}
    return {"episodes": 50, "seed": 1000,
            "policies": {k: {s: {lab: _cell(v) for lab, v in row.items()} for s, row in by.items()} for k, by in rows.items()}}


def test_table_has_a_row_per_policy_and_speed_and_a_column_per_execution_in_order():
    lines = frontier.markdown_table(_summary()).splitlines()
    assert lines[0] == ("| policy | belt (m/s) | paused | async, paper | blocking, paper | async d=4 | async d=8 | "
                        "blocking d=2 |")
    assert [ln.split("|")[1:3] for ln in lines[2:]] == [[" DP ", " 0.074 "], [" DP ", " 0.250 "],
                                                         [" BiKC ", " 0.074 "], [" BiKC ", " 0.250 "]]
    assert lines[3].split("|")[4].strip().startswith("40 [") and lines[2].split("|")[6].strip() == ""


def test_findings_name_the_first_speed_where_the_slow_policy_falls_below_half():
    text = " ".join(frontier.findings(_summary()))
    assert "falls below 50% asynchronously at 250 mm/s (40% [" in text and "BiKC there: 90% [" in text
    s = _summary()
    s["policies"]["dp"]["0.250"]["async_paper"] = _cell(30)
    assert "No measured belt speed" in " ".join(frontier.findings(s)) and "250 mm/s" in " ".join(frontier.findings(s))


def test_figure_draws_speed_and_delay_curves_with_the_paused_run_at_zero_delay():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = frontier.plot_frontier(_summary())
    async_ax, blocking_ax, delay_ax = fig.axes[:3]
    labels = [c.get_label() for c in delay_ax.containers]
    assert labels == ["DP, async", "DP, blocking", "BiKC, async", "BiKC, blocking"]
    dp_async = delay_ax.containers[0].lines[0]
    assert list(dp_async.get_xdata()) == pytest.approx([-0.075, 3.925, 7.925])   # DP's points shifted left of BiKC's
    assert list(dp_async.get_ydata()) == pytest.approx([80, 60, 20])              # paused, then d = 4 and 8
    assert list(async_ax.containers[0].lines[0].get_xdata()) == pytest.approx([72.5, 248.5])
    assert list(async_ax.containers[0].lines[0].get_ydata()) == pytest.approx([88, 40])   # DP async at the paper's latency
    assert list(blocking_ax.containers[0].lines[0].get_ydata()) == pytest.approx([80, 10])
    assert [t.get_text() for t in async_ax.get_legend().get_texts()] == ["DP", "BiKC"]
    plt.close(fig)


def test_a_file_that_is_not_a_summary_is_named(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"policies": {}}))
    with pytest.raises(ValueError, match="not a conveyor frontier summary"):
        frontier.load(p)


def test_the_results_doc_holds_the_shipped_frontier_table():
    """docs/results.md quotes the table of docs/conveyor_frontier.json; rerun bench/conveyor_frontier.py
    --summary and paste its table when the measurements change."""
    from pathlib import Path

    table = frontier.markdown_table(frontier.load(frontier.SUMMARY))
    doc = (Path(__file__).resolve().parents[1] / "docs" / "results.md").read_text()
    assert table in doc, "docs/results.md's conveyor frontier table differs from docs/conveyor_frontier.json"
