"""The conveyor's belt speed is a setting from the demos through training to evaluation."""

from __future__ import annotations

import json

import pytest

from bikc_lite.__main__ import main as cli
from bikc_lite.data import read_attrs
from bikc_lite.sim.demos import belt_speed_of


@pytest.fixture(scope="module")
def fast(tmp_path_factory):
    """Two conveyor demos at 0.15 m/s and a smoke CP trained on them."""
    from bikc_lite.config import get_preset
    from bikc_lite.sim.demos import ensure_demos
    from bikc_lite.train import train_policy

    root = tmp_path_factory.mktemp("belt")
    files = ensure_demos("conveyor", 2, 0, root / "demos", progress=False, belt_speed=0.15)
    train_policy("conveyor", "cp", root / "demos", root / "cp", preset=get_preset("smoke"), progress=False)
    return root, files


def test_demos_record_the_speed_in_every_episode_and_the_summary(fast):
    root, files = fast
    assert [read_attrs(f)["belt_speed"] for f in files] == [0.15, 0.15]
    assert json.loads((root / "demos" / "summary.json").read_text())["belt_speed"] == 0.15
    assert belt_speed_of(files, "conveyor") == 0.15
    assert belt_speed_of(files, "transfer_cube") is None  # no belt: nothing to record


def test_a_folder_of_another_speed_is_never_reused_or_overwritten(fast):
    from bikc_lite.sim.demos import ensure_demos

    root, files = fast
    before = [f.read_bytes() for f in files]
    with pytest.raises(FileExistsError, match="'belt_speed': 0.15.*'belt_speed': 0.074"):
        ensure_demos("conveyor", 2, 0, root / "demos", progress=False)
    assert [f.read_bytes() for f in files] == before


def test_a_summary_from_before_the_setting_counts_as_the_default_speed(tmp_path):
    from bikc_lite.sim.demos import ensure_demos

    files = ensure_demos("conveyor", 1, 0, tmp_path, progress=False)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["belt_speed"] == 0.074
    del s["belt_speed"]
    (tmp_path / "summary.json").write_text(json.dumps(s))
    assert ensure_demos("conveyor", 1, 0, tmp_path, progress=False) == files  # reused, not regenerated
    with pytest.raises(FileExistsError):
        ensure_demos("conveyor", 1, 0, tmp_path, progress=False, belt_speed=0.2)


def test_default_folder_names_the_speed_only_when_it_is_not_the_tasks():
    from bikc_lite.sim.demos import default_demo_dir

    assert default_demo_dir("conveyor").name == "conveyor"
    assert default_demo_dir("conveyor", belt_speed=0.074).name == "conveyor"
    assert default_demo_dir("conveyor", belt_speed=0.15).name == "conveyor_belt150"


def test_training_records_the_speed_and_refuses_mixed_speeds(fast, tmp_path):
    from bikc_lite.sim.demos import ensure_demos

    root, files = fast
    assert json.loads((root / "cp" / "train.json").read_text())["belt_speed"] == 0.15
    slow = ensure_demos("conveyor", 1, 5, tmp_path / "slow", progress=False)
    with pytest.raises(ValueError, match=r"the demos mix belt speeds \[0.074, 0.15\] m/s"):
        belt_speed_of(files + slow, "conveyor")


def test_eval_runs_the_belt_at_the_trained_speed_unless_told_and_says_when_they_differ(fast, tmp_path, capsys):
    root, _ = fast

    def run(*extra):
        out = tmp_path / f"e{len(list(tmp_path.iterdir()))}.json"
        rc = cli(["eval", "--task", "conveyor", "--checkpoint", str(root / "cp"), "--episodes", "1", "--steps", "8",
                  "--json", str(out), "--no-progress", *extra])
        got = capsys.readouterr()
        assert rc == 0, got.err
        return json.loads(out.read_text())["belt_speed"], got.out + got.err

    speed, text = run()
    assert speed == 0.15 and "belt at 0.150 m/s" in text and "note:" not in text
    speed, text = run("--belt-speed", "0.074")
    assert speed == 0.074 and "trained on demos with the belt at 0.150 m/s; evaluating it at 0.074 m/s" in text


@pytest.mark.parametrize("argv, needle", [
    (["demos", "--task", "insertion", "--episodes", "1", "--belt-speed", "0.1"], "task 'insertion' has no conveyor belt"),
    (["demos", "--task", "conveyor", "--episodes", "1", "--belt-speed", "0.9"], "belt_speed must be between 0 and 0.5"),
    (["eval", "--task", "insertion", "--checkpoint", "nowhere", "--belt-speed", "0.1"], "task 'insertion' has no conveyor belt"),
])
def test_a_speed_where_it_does_not_apply_is_refused(argv, needle, tmp_path, capsys):
    out = ["--out", str(tmp_path / "d")] if argv[0] == "demos" else ["--json", str(tmp_path / "e.json")]
    assert cli(argv + out) == 2
    assert needle in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_lessons_keep_a_policy_per_belt_speed_and_ship_none_at_another(fast, tmp_path, monkeypatch):
    from bikc_lite import runs
    from bikc_lite.config import get_preset

    root, _ = fast
    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    assert runs.run_folder("conveyor", "cp").parent.name == "conveyor"
    assert runs.run_folder("conveyor", "cp", belt_speed=0.074).parent.name == "conveyor"
    assert runs.run_folder("conveyor", "cp", belt_speed=0.15).parent.name == "conveyor_belt150"
    assert runs.demos_belt_speed("conveyor", root / "demos") == 0.15
    pol, report, message = runs.load_or_train("conveyor", "cp", root / "demos", get_preset("smoke"))
    assert "conveyor_belt150" in message and report["belt_speed"] == 0.15
    with pytest.raises(ValueError, match=r"trained with the belt at 0\.\d{3} m/s, these demos at 0\.150 m/s"):
        runs.get_policy("conveyor", "bikc", root / "demos", get_preset("lesson"), source="pretrained")


def test_a_policy_shipped_from_a_faster_belt_records_its_speed_and_is_evaluated_there(fast, tmp_path, monkeypatch):
    """`pretrained add` of a run trained at 0.15 m/s: the manifest's demos command regenerates them at that
    speed, the entry names it, the shipped copy was evaluated with the belt at it, and the lessons load
    it only for demos of that speed."""
    import shlex

    from bikc_lite import pretrained, runs
    from bikc_lite.config import get_preset

    root, _ = fast
    shipped = tmp_path / "shipped"
    e = pretrained.add(root / "cp", machine="test", root=shipped, episodes=1, second_seed=None)
    assert e["belt_speed"] == 0.15
    argv = shlex.split(e["demos"]["command"])
    assert argv[argv.index("--belt-speed") + 1] == "0.15"
    assert json.loads((shipped / "conveyor" / "cp" / "eval.json").read_text())["belt_speed"] == 0.15
    default = tmp_path / "default"
    from bikc_lite.sim.demos import ensure_demos

    ensure_demos("conveyor", 1, 0, default, progress=False)
    with pytest.raises(ValueError, match=r"trained with the belt at 0\.150 m/s, these demos at 0\.074 m/s.*--belt-speed 0\.15"):
        monkeypatch.setattr(pretrained, "ROOT", shipped)
        runs.get_policy("conveyor", "cp", default, get_preset("lesson"), source="pretrained")
