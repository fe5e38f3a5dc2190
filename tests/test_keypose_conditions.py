"""bench/keypose_conditions.py: BiKC against CP per condition, pooled from eval reports (docs/keypose_conditions.json)."""

import importlib.util
import json
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "docs" / "keypose_conditions.json"


@pytest.fixture(scope="module")
def kc():
    spec = importlib.util.spec_from_file_location("keypose_conditions", ROOT / "bench" / "keypose_conditions.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _report(path: Path, checkpoint: Path, seed: int, rewards: list[int], **settings) -> None:
    path.write_text(json.dumps({"seed": seed, "checkpoint": str(checkpoint), "stage_rewards": [2, 3, 4],
                                "stage_names": ["a", "b", "c"],
                                "max_reward_per_episode": rewards, "task": "insertion", "policy": "cp", "obs": "state",
                                "action_smoothing": 9,
                                "sampling_steps": None, "keypose_intervention": None, **settings,
                                "modes": {"reach_histogram": {"A": 1, "B": len(rewards) - 1, "mixed": 0},
                                          "histogram": {"A": 0, "B": 1, "mixed": 0, "neither": len(rewards) - 1}}}))


def _run(folder: Path, seed: int, steps: int = 40000) -> Path:
    folder.mkdir(parents=True)
    (folder / "train.json").write_text(json.dumps({"seed": seed, "generator": {"steps": steps}, "demos": "/x/insertion",
                                                   "train_seconds": 600.0, "overrides": ["a=1"]}))
    return folder


def test_an_eval_source_counts_successes_per_block_with_its_training_run(kc, tmp_path):
    ck = _run(tmp_path / "ck", seed=3)
    _report(tmp_path / "x_1000.json", ck, 1000, [4, 4, 2, 0, 4])
    _report(tmp_path / "x_5000.json", ck, 5000, [3, 4, 1, 0, 0])
    got = kc.read_source(kc._eval("x_{block}.json", "cp"), tmp_path)
    assert got["blocks"] == {"1000": [3, 5], "5000": [1, 5]}   # reward 4 (the last stage) counts, 3 does not
    assert (got["seed"], got["steps"], got["train_seconds"], got["overrides"], got["demos"]) == (3, 40000, 600.0, ["a=1"], "insertion")
    assert got["reach"]["5000"] == {"A": 1, "B": 4, "mixed": 0}
    assert kc.pool([got, got])["reach"] == {"A": 4, "B": 16, "mixed": 0}   # 1 + 4 per block, 2 blocks, 2 runs
    assert kc.pool([got])["grasp"] == {"A": 0, "B": 2, "mixed": 0, "neither": 8}
    # the first stage (reward 2 here): 4 of 5 reach it on seeds 1000, 2 of 5 on 5000 (rewards 1 and 0 do not)
    assert got["first_stage"] == {"1000": [4, 5], "5000": [2, 5]} and kc.pool([got])["first_stage"] == [6, 10]
    assert len(got["reports"]["1000"]["sha256"]) == 64
    # episodes that reached each stage (reward 2, 3, 4): 4 / 3 / 3 of 5 and 2 / 2 / 1 of 5; pooled 6 / 5 / 4 of 10,
    # 60 / 50 / 40%, and among those that reached the stage before: 60, 5 of 6 = 83, 4 of 5 = 80%
    assert got["stages"] == {"1000": [4, 3, 3], "5000": [2, 2, 1]} and kc.pool([got])["stages"] == [6, 5, 4]
    assert kc._stages(kc.pool([got])) == "60 / 50 / 40% (60 / 83 / 80%)"


def test_stage_counts_of_a_shipped_record_from_its_conditional_rates(kc):
    # a block of 50 with conditional rates 0.58 and 27/29: 29 reached the first stage, 27 the second, which
    # is the block's recorded cumulative rate 0.54 (27 of 50)
    assert kc._cumulative_counts([0.58, 27 / 29], 50) == [29, 27]
    assert kc._cumulative_counts([1.0, 0.0, None], 50) == [50, 0, 0]   # None: no episode came to the stage
    # a stage nobody came to has no conditional rate: shown as "-", not 0%
    assert kc._stages({"episodes": 4, "stages": [2, 0, 0]}) == "50 / 0 / 0% (50 / 0 / -%)"


def test_an_eval_source_refuses_a_missing_or_mislabelled_report(kc, tmp_path):
    ck = _run(tmp_path / "ck", seed=0)
    _report(tmp_path / "x_1000.json", ck, 1000, [4])
    src = kc._eval("x_{block}.json", "cp")
    with pytest.raises(FileNotFoundError, match=r"x_5000\.json is missing: run the row's eval command with --seed 5000"):
        kc.read_source(src, tmp_path)
    _report(tmp_path / "x_5000.json", ck, 1000, [4])
    with pytest.raises(ValueError, match="evaluates seeds from 1000, not 5000"):
        kc.read_source(src, tmp_path)
    _report(tmp_path / "x_5000.json", ck, 5000, [4], action_smoothing=1, policy="bikc")
    with pytest.raises(ValueError, match=r"other settings than its row names: policy 'bikc' \(expected 'cp'\); "
                                         r"action_smoothing 1 \(expected 9\)"):
        kc.read_source(src, tmp_path)
    _report(tmp_path / "x_5000.json", ck, 5000, [4], obs="image")   # an image policy in a state row
    with pytest.raises(ValueError, match=r"other settings than its row names: obs 'image' \(expected 'state'\)"):
        kc.read_source(src, tmp_path)
    _report(tmp_path / "x_5000.json", ck, 5000, [4])
    assert kc.read_source(src, tmp_path, "insertion")["blocks"] == {"1000": [1, 1], "5000": [1, 1]}
    with pytest.raises(ValueError, match=r"task 'insertion' \(expected 'transfer_cube'\)"):   # the row's task
        kc.read_source(src, tmp_path, "transfer_cube")
    _report(tmp_path / "x_5000.json", _run(tmp_path / "other", seed=0), 5000, [4])
    with pytest.raises(ValueError, match="different checkpoints"):
        kc.read_source(src, tmp_path)


def test_pooling_and_the_finding_against_a_hand_computation(kc):
    runs = [{"seed": 0, "steps": 40000, "train_seconds": 6000.0, "blocks": {"1000": [30, 50], "5000": [30, 50]}}]
    other = [{"seed": 0, "steps": 40000, "train_seconds": None, "blocks": {"1000": [20, 50]}},
             {"seed": 1, "steps": 40000, "train_seconds": 60.0, "blocks": {"1000": [20, 50]}}]
    b, c = kc.pool(runs), kc.pool(other)
    assert (b["successes"], b["episodes"], c["successes"], c["episodes"]) == (60, 100, 40, 100)
    assert c["training_seeds"] == [0, 1] and c["train_minutes"] == [None, 1]
    # Wilson at 60/100 by its closed form
    z, p = 1.959963984540054, 0.6
    centre, half = (p + z * z / 200) / (1 + z * z / 100), z * math.sqrt(p * 0.4 / 100 + z * z / 40000) / (1 + z * z / 100)
    assert b["wilson95"] == pytest.approx([centre - half, centre + half], abs=1e-9)
    # pooled z = 0.2 / sqrt(0.5 * 0.5 * 0.02) = 2.828..., two-sided p = 0.00468
    assert kc.finding(b, c) == "BiKC is ahead by 20 points (p = 0.0047)."
    assert kc.finding(c, b) == "CP is ahead by 20 points (p = 0.0047)."
    near = kc.pool([{"seed": 0, "steps": 1, "train_seconds": 1.0, "blocks": {"1000": [42, 100]}}])
    assert kc.finding(near, c).startswith("The test does not separate BiKC and CP at 5% (+2 points")
    # each training seed's own difference, when both policies have several
    two = kc.pool([{"seed": 0, "steps": 1, "train_seconds": 1.0, "blocks": {"1000": [30, 50]}},
                   {"seed": 1, "steps": 1, "train_seconds": 1.0, "blocks": {"1000": [20, 50]}}])
    assert "Per training seed: +20 (seed 0), +0 (seed 1)." in kc.finding(two, c)
    top = kc.pool([{"seed": 0, "steps": 1, "train_seconds": 1.0, "blocks": {"1000": [97, 100]}}])
    assert "at the ceiling" in kc.finding(top, top) and "ceiling" not in kc.finding(b, c)


def _runs(seeds, overrides=()):
    return [{"seed": s, "steps": 40000, "train_seconds": 1.0, "overrides": list(overrides), "blocks": {"1000": [1, 2]}}
            for s in seeds]


def test_a_row_refuses_policies_trained_differently(kc, monkeypatch):
    assert kc.training_differences(_runs([0, 1]), _runs([1, 0])) == []
    assert kc.training_differences(_runs([0, 1]), _runs([0])) == ["training seeds: BiKC [0, 1], CP [0]"]
    assert kc.training_differences(_runs([0], ["x=1"]), _runs([0])) == ["--set overrides: BiKC [('x=1',)], CP [()]"]
    rec = lambda seeds, ov=(): [{"kind": "recorded", **r} for r in _runs(seeds, ov)]  # noqa: E731
    monkeypatch.setattr(kc, "ROWS", [{"key": "r", "condition": "c", "note": "n", "bikc": rec([0], ["x=1"]), "cp": rec([0])}])
    monkeypatch.setattr(kc, "INTERVENTIONS", [])
    monkeypatch.setattr(kc, "TWO_ORDERS", [])
    with pytest.raises(ValueError, match="row 'r': BiKC and CP were not trained the same way"):
        kc.build(None)
    monkeypatch.setattr(kc, "ROWS", [{"key": "r", "condition": "c", "note": "n", "bikc": rec([0]), "cp": rec([0])}])
    assert kc.build(None)["rows"][0]["measured"]


def test_the_two_order_table_from_reports_and_its_refusals(kc, tmp_path, monkeypatch):
    both = tmp_path / "both"
    both.mkdir()
    ck = _run(both / "ck", seed=0)
    rep = json.loads((ck / "train.json").read_text())
    (ck / "train.json").write_text(json.dumps({**rep, "demos": "/x/insertion_order_both", "overrides": []}))
    _report(both / "dp_1000.json", ck, 1000, [4, 2, 0, 0], policy="dp")
    _report(both / "dp_5000.json", ck, 5000, [4, 4, 3, 0], policy="dp")
    monkeypatch.setattr(kc, "ROWS", [])
    monkeypatch.setattr(kc, "INTERVENTIONS", [])
    monkeypatch.setattr(kc, "TWO_ORDERS", [{"policy": "dp", "sources": [kc._eval("dp_{block}.json", "dp")]}])
    table = kc.build(both)
    (x,) = table["two_orders"]
    assert (x["successes"], x["episodes"], x["first_stage"]) == (3, 8, [5, 8])
    assert x["grasp"] == {"A": 0, "B": 2, "mixed": 0, "neither": 6} and x["reach"] == {"A": 2, "B": 6, "mixed": 0}
    lo, hi = kc.wilson_interval(3, 8)
    assert (f"| DP-10 | 40000 steps | 25 / 50% -> 38% [{100 * lo:.0f}, {100 * hi:.0f}] | 62% | "
            "A 0 / B 2 / mixed 0 / neither 6 | A 2 / B 6 / mixed 0 |") in kc.markdown(table)
    (ck / "train.json").write_text(json.dumps({**rep, "demos": "/x/insertion"}))   # one order's demos: refused
    with pytest.raises(ValueError, match="not the two-order demos"):
        kc.build(both)
    (ck / "train.json").write_text(json.dumps({**rep, "demos": "/x/insertion_order_both", "generator": {"steps": 5000}}))
    with pytest.raises(ValueError, match="5000] generator steps, not the reference budget's 40000"):
        kc.build(both)


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("carried", "made_by")}
    return [_strip(v) for v in x] if isinstance(x, list) else x


def test_an_earlier_table_stands_in_for_reports_that_are_gone(kc, tmp_path, monkeypatch):
    ck = _run(tmp_path / "ck", seed=0)
    for name, rewards in (("b", [4, 3, 2]), ("c", [4, 0, 0])):
        for block in (1000, 5000):
            _report(tmp_path / f"{name}_{block}.json", ck, block, rewards, policy={"b": "bikc", "c": "cp"}[name])
    monkeypatch.setattr(kc, "ROWS", [{"key": "r", "condition": "c", "note": "n", "task": "insertion",
                                      "bikc": [kc._eval("b_{block}.json", "bikc")], "cp": [kc._eval("c_{block}.json", "cp")]}])
    monkeypatch.setattr(kc, "INTERVENTIONS", [])
    monkeypatch.setattr(kc, "TWO_ORDERS", [])
    first = json.loads(json.dumps(kc.build(tmp_path)))   # as written to and read back from a file
    for f in tmp_path.glob("*_*.json"):
        f.unlink()
    with pytest.raises(FileNotFoundError, match=r"b_1000\.json is missing"):   # no reports, no earlier table
        kc.build(tmp_path)
    again = kc.build(tmp_path, keep=first)
    assert _strip(again) == _strip(first)
    assert [run.get("carried") for k in ("bikc", "cp") for run in again["rows"][0][k]["runs"]] == [True, True]
    assert again["rows"][0]["bikc"]["stages"] == [6, 4, 2]   # rewards 4, 3, 2 reach 3 / 2 / 1 stages, per block
    # the row now names other settings under the same report names: the record is not carried under them
    monkeypatch.setattr(kc, "ROWS", [{**kc.ROWS[0], "cp": [kc._eval("c_{block}.json", "cp", smoothing=1)]}])
    with pytest.raises(ValueError, match=r"c_1000\.json: the kept table's run was evaluated with .*'action_smoothing': 9"):
        kc.build(tmp_path, keep=first)
    # one block's report back: the earlier record is not mixed with it, the other block is asked for
    _report(tmp_path / "b_1000.json", ck, 1000, [4, 3, 2], policy="bikc")
    with pytest.raises(FileNotFoundError, match=r"b_5000\.json is missing"):
        kc.build(tmp_path, keep=first)


def test_the_committed_table_rebuilds_from_itself(kc):
    """Every source of the script's rows is found in docs/keypose_conditions.json (as a carried run), and
    rebuilding from it gives the same table: pooled counts, p-values, findings and stages are today's code's."""
    table = json.loads(TABLE.read_text())
    assert _strip(kc.build(None, keep=table)) == _strip(table)


def test_the_committed_table_is_what_its_runs_give(kc):
    """docs/keypose_conditions.json was written by the script: each row's pooled numbers, p and finding
    follow from its runs' block counts, and docs/results.md quotes its markdown."""
    table = json.loads(TABLE.read_text())
    measured = [r for r in table["rows"] if r["measured"]]
    assert [r["key"] for r in table["rows"]] == [r["key"] for r in kc.ROWS]
    for r, spec in zip(table["rows"], kc.ROWS):   # the file follows the script's rows, source for source
        assert r["measured"] == ("missing" not in spec), r["key"]
        for kind in ("bikc", "cp"):
            srcs = spec.get(kind) or []
            assert len(r[kind]["runs"] if kind in r else []) == len(srcs), (r["key"], kind)
            for run, src in zip(r.get(kind, {}).get("runs", []), srcs):
                if src["kind"] != "eval":   # recorded and shipped sources need no eval files: read them again
                    assert run == kc.read_source(src, None), (r["key"], kind)
    assert measured
    for r in measured:
        b, c = kc.pool(r["bikc"]["runs"]), kc.pool(r["cp"]["runs"])
        assert (r["bikc"]["successes"], r["cp"]["successes"]) == (b["successes"], c["successes"]), r["key"]
        assert r["bikc"]["wilson95"] == pytest.approx(b["wilson95"]) and r["cp"]["rate"] == pytest.approx(c["rate"])
        assert r["finding"].startswith(kc.finding(b, c)), r["key"]
        for x in (r["bikc"], r["cp"]):   # the committed stage counts are the runs' and end in the successes
            if "stages" in x:
                assert x["stages"] == kc.pool(x["runs"])["stages"] and x["stages"][-1] == x["successes"], r["key"]
        if "stage_p" in r:   # per stage: the same test on the episodes that reached it
            assert r["stage_p"] == pytest.approx([kc.two_proportion_test(kb, b["episodes"], kk, c["episodes"])[1]
                                                  for kb, kk in zip(b["stages"], c["stages"])]), r["key"]
    for r in table["rows"]:
        if not r["measured"]:
            assert r["missing"], r["key"]
            for kind in ("bikc", "cp"):
                if kind in r:   # the side that was measured
                    assert r[kind]["successes"] == kc.pool(r[kind]["runs"])["successes"], r["key"]
    for x in table["interventions"]:
        assert x["successes"] == kc.pool(x["runs"])["successes"]
    assert [x["policy"] for x in table["two_orders"]] == [t["policy"] for t in kc.TWO_ORDERS]
    for x in table["two_orders"]:   # each policy of the two-order table: its counts are its runs' counts
        again = kc.pool(x["runs"])
        assert (x["successes"], x["first_stage"], x["grasp"], x["reach"]) == \
            (again["successes"], again["first_stage"], again["grasp"], again["reach"]), x["policy"]
        assert sum(x["grasp"].values()) == sum(x["reach"].values()) == x["episodes"], x["policy"]
    results = (ROOT / "docs" / "results.md").read_text()
    for part in kc.markdown(table).split("\n\n"):   # each table quoted verbatim (they may sit in different sections)
        assert part in results, part[:80]


def test_the_stage_test_count_in_the_prose_is_the_tables():
    """docs/results.md corrects the per-stage p-values for the number of stage tests in the second table;
    each count and Bonferroni threshold it states is the committed table's (so a new row cannot leave it stale)."""
    table = json.loads(TABLE.read_text())
    n = sum(len(r.get("stage_p", [])) for r in table["rows"])
    text = (ROOT / "docs" / "results.md").read_text()
    counts = [int(m) for m in re.findall(r"(\d+)\s+(?:stage\s+tests|tests\s+in\s+the\s+second\s+table)", text)]
    thresholds = re.findall(r"0\.05\s*/\s*(\d+)\s*=\s*([0-9.]+)", text)
    assert counts and thresholds, "results.md no longer states the stage-test count"
    assert counts == [n] * len(counts)
    for k, value in thresholds:
        assert int(k) == n and float(value) == pytest.approx(0.05 / n, rel=0.05), (k, value)
