"""Bad input to `eval`, `toy` and `notebooks` (review reliability-a644c5a: E11-E17, E23, E28, N5, N6, N10).

Each case goes through the command line (`bikc_lite.__main__.main`) and checks the exit code, that
the error names what was wrong, and that every file that existed before is byte-identical after.
Output problems must be found before any rollout / training / notebook runs: where a case is about
"up front", the expensive step is replaced by a stub that fails the test when it is reached.
"""

import hashlib
import json
from pathlib import Path

import pytest

from bikc_lite import evaluate, run_notebooks, toys, utils
from bikc_lite.__main__ import main as cli
from bikc_lite.config import get_preset
from bikc_lite.sim.demos import ensure_demos

EVAL_SEED = get_preset("smoke").eval.seed  # 1000: far from the demo seeds 0 and 1



def disk_full(*args, **kwargs):
    """A writer standing in for a full disk."""
    raise OSError(28, "No space left on device")

def snapshot(folder: Path) -> dict:
    """sha256 of every file under ``folder`` (by relative path)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from bikc_lite.train import train_policy

    demos = ensure_demos("transfer_cube", 2, 0, tmp_path_factory.mktemp("demos") / "transfer_cube", progress=False)
    out = tmp_path_factory.mktemp("ck") / "bikc"
    train_policy("transfer_cube", "bikc", demos[0].parent, out, preset=get_preset("smoke"), progress=False,
                 device="cpu")
    return out


def eval_argv(checkpoint, json_path, *extra, episodes="1", steps="10"):
    """A short eval (1 rollout of 10 steps); ``episodes`` / ``steps`` None leaves the option out."""
    short = [*(["--episodes", episodes] if episodes else []), *(["--steps", steps] if steps else [])]
    return ["eval", "--task", "transfer_cube", "--checkpoint", str(checkpoint), *short,
            "--json", str(json_path), "--no-progress", *extra]


@pytest.fixture
def no_rollouts(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("rollouts started before the outputs and arguments were checked")

    monkeypatch.setattr(evaluate, "evaluate_policy", refuse)


def unwritable(monkeypatch, folder: Path):
    """Make ``folder`` behave as unwritable for check_writable's probe file (chmod does not stop root)."""
    import tempfile

    real = tempfile.NamedTemporaryFile

    def probe(*args, dir=None, **kwargs):
        if dir is not None and Path(dir).resolve() == folder.resolve():
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "NamedTemporaryFile", probe)


# ----------------------------------------------------------------------------------------- eval

def test_eval_overwrite_replaces_the_old_videos(checkpoint, tmp_path, capsys):
    """E23: a rerun with --overwrite --videos used to run every rollout, then refuse its own old mp4."""
    out = tmp_path / "e.json"
    old_video = tmp_path / "e_videos" / f"rollout_seed{EVAL_SEED}.mp4"
    old_video.parent.mkdir()
    out.write_text('{"old": true}\n')
    old_video.write_bytes(b"an old video")
    before = sha(old_video)
    assert cli(eval_argv(checkpoint, out, "--videos", "1", "--overwrite")) == 0, capsys.readouterr().err
    report = json.loads(out.read_text())
    assert report["videos"] == [str(old_video)] and report["episodes"] == 1
    assert sha(old_video) != before and old_video.read_bytes()[4:8] == b"ftyp"  # a new mp4


def test_eval_existing_video_refused_before_any_rollout(checkpoint, tmp_path, capsys, no_rollouts):
    """E23 without --overwrite: the clash is found up front, naming the file and the flag."""
    out = tmp_path / "e.json"
    old_video = tmp_path / "e_videos" / f"rollout_seed{EVAL_SEED}.mp4"
    old_video.parent.mkdir()
    old_video.write_bytes(b"an old video")
    before = snapshot(tmp_path)
    assert cli(eval_argv(checkpoint, out, "--videos", "1")) == 2
    err = capsys.readouterr().err
    assert f"rollout_seed{EVAL_SEED}.mp4" in err and "--overwrite" in err
    assert snapshot(tmp_path) == before and not out.exists()


@pytest.mark.parametrize("case", ["under_a_file", "a_folder_with_overwrite", "unwritable_folder"])
def test_eval_bad_json_refused_before_any_rollout(checkpoint, tmp_path, capsys, monkeypatch, no_rollouts, case):
    """E11 (unwritable folder), E12 (--json is a folder, even with --overwrite), E13 (--json under a file)."""
    afile = tmp_path / "afile.txt"
    afile.write_text("precious\n")
    (tmp_path / "jsondir").mkdir()
    (tmp_path / "jsondir" / "keep.txt").write_text("keep\n")
    (tmp_path / "ro").mkdir()
    extra, target, needle = {
        "under_a_file": ((), afile / "eval.json", "is a file, not a folder"),
        "a_folder_with_overwrite": (("--overwrite",), tmp_path / "jsondir", "is a folder"),
        "unwritable_folder": ((), tmp_path / "ro" / "eval.json", "cannot write in the folder"),
    }[case]
    if case == "unwritable_folder":
        unwritable(monkeypatch, tmp_path / "ro")
    before = snapshot(tmp_path)
    assert cli(eval_argv(checkpoint, target, *extra)) == 2
    err = capsys.readouterr().err
    assert "--json" in err and needle in err and str(target) in err
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("sub", ["", "videos"])
def test_eval_bad_video_dir_refused_before_any_rollout(checkpoint, tmp_path, capsys, no_rollouts, sub):
    """E28: --video-dir is a file (or lies under one)."""
    afile = tmp_path / "afile.txt"
    afile.write_text("precious\n")
    vdir = afile / sub if sub else afile
    before = snapshot(tmp_path)
    assert cli(eval_argv(checkpoint, tmp_path / "e.json", "--videos", "1", "--video-dir", str(vdir))) == 2
    err = capsys.readouterr().err
    assert "--video-dir" in err and "is a file, not a folder" in err
    assert snapshot(tmp_path) == before and not (tmp_path / "e.json").exists()


@pytest.mark.parametrize("extra,needle", [
    (["--steps", "0"], "--steps"),                                  # E15: used to run 400 steps
    (["--steps", "-5"], "--steps"),                                 # E16: used to write a 0-step result
    (["--episodes", "0"], "--episodes"),
    (["--episodes", "-2"], "--episodes"),
    (["--epsilon", "nan"], "--epsilon"),                            # E17
    (["--epsilon", "inf"], "--epsilon"),
    (["--epsilon-first", "0"], "--epsilon-first"),
    (["--epsilon-first", "nan"], "--epsilon-first"),
    (["--seed", str(2**32 - 1), "--episodes", "2"], "2**32 - 1"),   # the 2nd seed would not exist
], ids=["steps0", "steps-5", "episodes0", "episodes-2", "eps_nan", "eps_inf", "eps_first0", "eps_first_nan",
        "seed_past_2^32"])
def test_eval_bad_numbers_refused_before_any_rollout(checkpoint, tmp_path, capsys, no_rollouts, extra, needle):
    out = tmp_path / "e.json"
    assert cli(eval_argv(checkpoint, out, *extra, episodes=None, steps=None)) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists() and not any(tmp_path.iterdir())


def test_eval_one_chunk_rollout_still_prints_its_summary(checkpoint, tmp_path, capsys):
    """E16's TypeError: with one chunk in all, no latency is left after the warm-up one."""
    out = tmp_path / "e.json"
    assert cli(eval_argv(checkpoint, out, steps="2")) == 0
    assert "latency per chunk: -" in capsys.readouterr().out
    assert json.loads(out.read_text())["latency_ms"]["mean"] is None


def test_eval_full_disk_prints_the_results_and_writes_no_video(checkpoint, tmp_path, capsys, monkeypatch):
    """E14: the JSON write fails after the rollouts; the numbers must reach stdout. The JSON goes first."""
    monkeypatch.setattr(utils, "write_json", disk_full)
    out = tmp_path / "e.json"
    assert cli(eval_argv(checkpoint, out, "--videos", "1")) == 2
    cap = capsys.readouterr()
    assert "No space left on device" in cap.err and str(out) in cap.err
    assert "overall 0% of 1" in cap.out and '"max_reward_per_episode": [' in cap.out
    assert not out.exists() and not (tmp_path / "e_videos").exists()


def test_eval_failing_video_keeps_the_json(checkpoint, tmp_path, capsys, monkeypatch):
    """The results are written before the videos: a video that cannot be written loses no result."""
    from bikc_lite import viz

    monkeypatch.setattr(viz, "save_video", disk_full)
    out = tmp_path / "e.json"
    assert cli(eval_argv(checkpoint, out, "--videos", "1")) == 2
    assert "No space left on device" in capsys.readouterr().err
    report = json.loads(out.read_text())
    assert report["episodes"] == 1 and report["videos"] == []  # only the videos that exist are listed


# ----------------------------------------------------------------------------------------- toy

@pytest.mark.parametrize("case", ["under_a_file", "unwritable_folder"])
def test_toy_bad_json_refused_before_training(tmp_path, capsys, monkeypatch, case):
    """N10: an unwritable --json folder used to be found after the training."""
    def refuse(*args, **kwargs):
        raise AssertionError("training started before --json was checked")

    monkeypatch.setattr(toys, "run_toy", refuse)
    afile = tmp_path / "afile.txt"
    afile.write_text("precious\n")
    (tmp_path / "ro").mkdir()
    if case == "unwritable_folder":
        unwritable(monkeypatch, tmp_path / "ro")
    target, needle = {"under_a_file": (afile / "toy.json", "is a file, not a folder"),
                      "unwritable_folder": (tmp_path / "ro" / "toy.json", "cannot write in the folder")}[case]
    before = snapshot(tmp_path)
    assert cli(["toy", "--dataset", "two_moons", "--preset", "smoke", "--json", str(target), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--json" in err and needle in err
    assert snapshot(tmp_path) == before


def test_toy_full_disk_prints_the_results(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(utils, "write_json", disk_full)
    out = tmp_path / "toy.json"
    assert cli(["toy", "--dataset", "two_moons", "--preset", "smoke", "--json", str(out), "--no-progress"]) == 2
    cap = capsys.readouterr()
    assert "No space left on device" in cap.err and str(out) in cap.err
    assert "ddpm_100" in cap.out and '"samplers": {' in cap.out and not out.exists()


# ----------------------------------------------------------------------------------------- notebooks

@pytest.fixture
def no_notebook_runs(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a notebook ran before the arguments were checked")

    monkeypatch.setattr(run_notebooks, "execute_notebook", refuse)


@pytest.fixture
def fake_repo(tmp_path, monkeypatch):
    """A repo whose notebooks/ holds one tiny notebook; 'executing' it only adds an output (no kernel)."""
    import nbclient
    import nbformat
    from nbformat.v4 import new_code_cell, new_notebook, new_output

    nbs = tmp_path / "repo" / "notebooks"
    nbs.mkdir(parents=True)
    nbformat.write(new_notebook(cells=[new_code_cell("x = 1")]), nbs / "03_tiny.ipynb")

    def fake_execute(self, **kwargs):
        self.nb.cells[0].outputs = [new_output("stream", name="stdout", text="ran\n")]
        self.nb.cells[0].execution_count = 1
        return self.nb

    monkeypatch.setattr(run_notebooks, "REPO", tmp_path / "repo")
    monkeypatch.setattr(nbclient.NotebookClient, "execute", fake_execute)
    return nbs


@pytest.mark.parametrize("how", ["relative", "absolute", "dotdot", "symlink"])
def test_notebooks_out_onto_the_sources_is_refused(fake_repo, tmp_path, capsys, monkeypatch, how):
    """N6: --out notebooks (however it is spelled) used to replace the source notebooks with executed copies."""
    (tmp_path / "link").symlink_to(fake_repo, target_is_directory=True)
    monkeypatch.chdir(fake_repo.parent)
    out = {"relative": "notebooks", "absolute": str(fake_repo), "dotdot": str(fake_repo / ".." / "notebooks"),
           "symlink": str(tmp_path / "link")}[how]
    before = snapshot(fake_repo)
    assert cli(["notebooks", "--only", "03", "--preset", "smoke", "--out", out, "--no-html"]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "source notebooks" in err
    assert snapshot(fake_repo) == before  # no executed copy, no times.json


def test_notebooks_out_onto_the_real_sources_is_refused(capsys, no_notebook_runs):
    src = run_notebooks.REPO / "notebooks"
    before = snapshot(src)
    assert cli(["notebooks", "--only", "03", "--preset", "smoke", "--out", str(src), "--no-html"]) == 2
    assert "source notebooks" in capsys.readouterr().err
    assert snapshot(src) == before


def test_notebooks_only_without_names_is_an_error(tmp_path, capsys, no_notebook_runs):
    """N5: an empty --only used to run every notebook."""
    assert cli(["notebooks", "--only", "--preset", "smoke", "--out", str(tmp_path / "nb")]) == 2
    assert "--only needs at least one" in capsys.readouterr().err
    assert not (tmp_path / "nb").exists()


@pytest.mark.parametrize("command", ["eval", "toy", "diagnose"])
@pytest.mark.parametrize("victim", ["policy.json", "policy.pt", "train.json", "episode"])
def test_json_outputs_never_replace_the_projects_own_files(checkpoint, tmp_path, capsys, monkeypatch, command, victim):
    """Reliability review (bde19e7), medium: `eval`, `toy` and `diagnose` `--json X --overwrite` destroyed a
    checkpoint's policy.json or an episode file (keyposes already refused). One guard now refuses them all,
    with or without --overwrite, before any work; the file is byte-identical."""
    import shutil

    monkeypatch.setattr(evaluate, "evaluate_policy", lambda *a, **k: pytest.fail("work started before the check"))
    monkeypatch.setattr(toys, "run_toy", lambda *a, **k: pytest.fail("work started before the check"), raising=False)
    ck = tmp_path / "ck"
    shutil.copytree(checkpoint, ck)
    demos = Path(json.loads((ck / "policy.json").read_text())["train"]["demos"])
    target = ck / victim
    if victim == "episode":  # a copy: the fixture's demos stay as they are for the other tests
        target = tmp_path / "episode_0.hdf5"
        shutil.copy(next(demos.glob("episode_*.hdf5")), target)
    if not target.exists():
        pytest.skip(f"the smoke checkpoint has no {victim}")
    before = sha(target)
    argv = {"eval": eval_argv(ck, target, "--overwrite"),
            "toy": ["toy", "--dataset", "eight_gaussians", "--preset", "smoke", "--json", str(target), "--overwrite"],
            "diagnose": ["diagnose", "--task", "transfer_cube", "--checkpoint", str(ck), "--seeds", "1000:1",
                         "--json", str(target), "--overwrite", "--no-progress"]}[command]
    assert cli(argv) == 2
    err = capsys.readouterr().err
    assert "refusing to write over it even with --overwrite" in err and str(target) in err
    assert sha(target) == before


@pytest.mark.parametrize("damage", ["truncated", "foreign", "edited_preset"])
def test_a_damaged_checkpoint_is_named_in_one_line(checkpoint, tmp_path, capsys, damage):
    """Reliability review (bde19e7), low: corrupt or edited checkpoints gave tracebacks without the file's name."""
    import shutil

    import torch

    ck = tmp_path / "ck"
    shutil.copytree(checkpoint, ck)
    if damage == "truncated":
        data = (ck / "policy.pt").read_bytes()
        (ck / "policy.pt").write_bytes(data[: len(data) // 2])
        culprit = "policy.pt"
    elif damage == "foreign":
        torch.save({"generator": {"w": torch.zeros(3)}, "predictor": None}, ck / "policy.pt")
        culprit = "policy.pt"
    else:
        meta = json.loads((ck / "policy.json").read_text())
        meta["preset"]["train"]["no_such_field"] = 1
        (ck / "policy.json").write_text(json.dumps(meta))
        culprit = "policy.json"
    assert cli(eval_argv(ck, tmp_path / "out.json")) == 2
    err = capsys.readouterr().err.strip()
    assert str(ck / culprit) in err and "Traceback" not in err and len(err.splitlines()) == 1, err


def test_seeds_out_of_range_and_a_manifest_entry_without_results(tmp_path, capsys):
    """Reliability review (bde19e7), low: `train --seed -1` / `toy --seed -1` gave numpy or torch messages,
    and a manifest entry without `results` (or of another format) a KeyError traceback."""
    from bikc_lite import pretrained

    assert cli(["toy", "--dataset", "eight_gaussians", "--preset", "smoke", "--seed", "-1",
                "--json", str(tmp_path / "t.json")]) == 2
    assert "--seed must be a whole number in 0..2**32 - 1, got -1" in capsys.readouterr().err
    assert cli(["train", "--preset", "smoke", "--task", "transfer_cube", "--policy", "cp", "--seed", str(2**70),
                "--demos", str(tmp_path), "--out", str(tmp_path / "ck")]) == 2
    assert "--seed must be a whole number" in capsys.readouterr().err and not (tmp_path / "ck").exists()
    root = tmp_path / "pretrained"
    root.mkdir()
    pretrained.manifest_path(root).write_text(json.dumps({"format": 1, "policies": [{"task": "insertion", "policy": "cp"}]}))
    with pytest.raises(ValueError, match="entry 0 .insertion/cp. has no .*results"):
        pretrained.verify(root)
    pretrained.manifest_path(root).write_text(json.dumps({"format": 2, "policies": []}))
    with pytest.raises(ValueError, match="found format 2"):
        pretrained.read_manifest(root)
