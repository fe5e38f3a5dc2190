"""Bad input and interrupted runs, as a new user meets them: nothing a user made is lost or silently wrong.

Each test reproduces a case of the adversarial review of the command line (demos, keyposes,
train) and asserts the fixed behaviour: a non-zero exit code, an error that names what was
wrong, and the bytes of what existed before unchanged. Smoke-sized demos and policies only.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from bikc_lite.__main__ import main as cli
from bikc_lite.sim.demos import ensure_demos

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def digests(folder: Path) -> dict[str, str]:
    """sha256 of every file below ``folder`` (hidden ones included), by relative path."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """Two Transfer and two Insertion demos, generated once; tests copy them."""
    root = tmp_path_factory.mktemp("pristine")
    ensure_demos("transfer_cube", 2, 0, root / "transfer_cube", progress=False)
    ensure_demos("insertion", 2, 0, root / "insertion", progress=False)
    return root


def copy_of(pristine: Path, task: str, dest: Path) -> Path:
    shutil.copytree(pristine / task, dest)
    return dest


def run(args, capsys) -> tuple[int, str, str]:
    rc = cli([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


# --------------------------------------------------------------------------- demos

@pytest.mark.parametrize("failure", [KeyboardInterrupt, "renderer"])
def test_demos_overwrite_keeps_the_old_dataset_until_the_new_one_is_complete(pristine, tmp_path, capsys,
                                                                             monkeypatch, failure):
    """D28 (Ctrl-C) and D29 (the renderer fails) after `demos --overwrite`: the old folder is untouched."""
    from bikc_lite.gl import RenderingUnavailable
    from bikc_lite.sim import scripted

    out = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    (out / "notes.txt").write_text("my notes")
    before = digests(out)
    real, calls = scripted.Demonstrator.record, []

    def flaky(self, seed, order=None):
        calls.append(seed)
        if len(calls) == 2:
            raise KeyboardInterrupt if failure is KeyboardInterrupt else RenderingUnavailable("no OpenGL here")
        return real(self, seed)

    monkeypatch.setattr(scripted.Demonstrator, "record", flaky)
    rc, _, err = run(["demos", "--task", "transfer_cube", "--episodes", 2, "--seed", 10, "--out", out,
                      "--overwrite", "--no-progress"], capsys)
    assert rc == (130 if failure is KeyboardInterrupt else 2)
    assert "interrupted" in err or "no OpenGL here" in err
    assert digests(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]  # no staging folder left behind
    # and when nothing fails the new episodes replace the old ones; other files stay
    monkeypatch.setattr(scripted.Demonstrator, "record", real)
    rc, _, _ = run(["demos", "--task", "transfer_cube", "--episodes", 2, "--seed", 10, "--out", out,
                    "--overwrite", "--no-progress"], capsys)
    assert rc == 0 and json.loads((out / "summary.json").read_text())["seed"] == 10
    assert (out / "notes.txt").read_text() == "my notes"
    assert digests(out)["episode_0.hdf5"] != before["episode_0.hdf5"]


def test_demos_refuses_huge_noise_and_unstable_physics_is_detected(tmp_path, capsys, monkeypatch):
    """D21: `--noise 5` (metres) is refused up front; exploded physics is detected, and MuJoCo's
    warnings become Python warnings instead of a MUJOCO_LOG.TXT in the working directory."""
    from bikc_lite.sim import make_task

    monkeypatch.chdir(tmp_path)
    rc, _, err = run(["demos", "--task", "transfer_cube", "--episodes", 1, "--noise", 5, "--out", tmp_path / "n"],
                     capsys)
    assert rc == 2 and "--noise must be a number of metres in [0, 0.05]" in err and not (tmp_path / "n").exists()
    sim = make_task("transfer_cube")
    sim.reset(0)
    assert sim.unstable() is None
    sim.data.qvel[:] = 1e30
    with pytest.warns(RuntimeWarning, match="MuJoCo: Nan, Inf or huge value"):
        sim.step(np.zeros(14))
    assert "MuJoCo warned" in sim.unstable()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_demos_checks_free_space_and_paths_before_recording(tmp_path, capsys, monkeypatch):
    """D33 (a full disk crashed the process mid-write) and D10 (--out under a file: a traceback)."""
    import collections

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**6, 10**6))
    rc, _, err = run(["demos", "--task", "transfer_cube", "--episodes", 5, "--out", tmp_path / "d"], capsys)
    assert rc == 2 and "MB are free" in err and not (tmp_path / "d").exists()
    monkeypatch.undo()
    (tmp_path / "afile.txt").write_text("x")
    rc, _, err = run(["demos", "--task", "transfer_cube", "--episodes", 1, "--out", tmp_path / "afile.txt" / "sub"],
                     capsys)
    assert rc == 2 and "is a file, not a folder" in err and (tmp_path / "afile.txt").read_text() == "x"


def test_an_unusable_gl_backend_gets_a_hint_not_a_traceback(tmp_path):
    """D30 / E26: MUJOCO_GL=osmesa without OSMesa died in `import mujoco` with no hint."""
    # PYOPENGL_PLATFORM is set in this process by MuJoCo's EGL backend; a new user's shell has none
    env = {**{k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}, "MUJOCO_GL": "osmesa"}
    probe = subprocess.run([sys.executable, "-c", "import mujoco"], env=env, capture_output=True, text=True)
    if probe.returncode == 0:
        pytest.skip("OSMesa is installed here; the failing backend cannot be reproduced")
    r = subprocess.run([sys.executable, "-m", "bikc_lite", "demos", "--task", "transfer_cube", "--episodes", "1",
                        "--out", str(tmp_path / "d")], env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "MUJOCO_GL=osmesa" in r.stderr and "MUJOCO_GL=egl" in r.stderr


def test_outputs_get_the_umasks_mode(tmp_path):
    """D34: files were written 0600 whatever the umask."""
    from bikc_lite.utils import write_json

    old = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644


# --------------------------------------------------------------------------- keyposes

@pytest.mark.parametrize("target, with_overwrite, needle", [
    ("prev.json", False, "exists; pass --overwrite"),
    ("summary.json", True, "is a demo summary"),
    ("episode_0.hdf5", True, "is an episode file"),
])
def test_keyposes_json_never_replaces_what_it_should_not(pristine, tmp_path, capsys, target, with_overwrite, needle):
    """K17 (any file replaced silently), K18 (the demos' summary.json), K19 (an episode file)."""
    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    (demos / "prev.json").write_text('{"precious": true}')
    before = digests(demos)
    args = ["keyposes", "--demos", demos, "--json", demos / target] + (["--overwrite"] if with_overwrite else [])
    rc, _, err = run(args, capsys)
    assert rc == 2 and needle in err
    assert digests(demos) == before  # refused before any episode was touched
    if target == "prev.json":  # with --overwrite a file of its own kind is replaced
        rc, _, _ = run(args + ["--overwrite"], capsys)
        assert rc == 0 and "count_histogram" in json.loads((demos / "prev.json").read_text())


def test_keyposes_and_train_refuse_episodes_of_another_task(pristine, tmp_path, capsys):
    """K15 (--task insertion on Transfer demos stored wrong keyposes), K14 and T23 (a mixed folder),
    T21 / T22 (train --task on the other task's demos: a matrix-shape traceback), T59 (no empty --out)."""
    demos = copy_of(pristine, "transfer_cube", tmp_path / "tc")
    before = digests(demos)
    rc, _, err = run(["keyposes", "--demos", demos, "--task", "insertion"], capsys)
    assert rc == 2 and "episode_0.hdf5" in err and "'transfer_cube'" in err and "'insertion'" in err
    assert digests(demos) == before
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(pristine / "transfer_cube" / "episode_0.hdf5", mixed / "episode_0.hdf5")
    shutil.copy(pristine / "insertion" / "episode_1.hdf5", mixed / "episode_1.hdf5")
    before_mixed = digests(mixed)
    rc, _, err = run(["keyposes", "--demos", mixed], capsys)
    assert rc == 2 and "mixes tasks" in err and "episode_0.hdf5" in err and "episode_1.hdf5" in err
    for task, folder in (("insertion", demos), ("transfer_cube", mixed)):
        out = tmp_path / f"ck_{task}"
        rc, _, err = run(["train", "--preset", "smoke", "--task", task, "--policy", "cp", "--demos", folder,
                          "--out", out, "--no-progress"], capsys)
        assert rc == 2 and f"but task {task!r} was asked for" in err and ".hdf5" in err
        assert not out.exists()
    assert digests(demos) == before and digests(mixed) == before_mixed


def test_keypose_errors_name_the_episode_file(pristine, tmp_path, capsys):
    """K6 / K7 / K9: 'qpos contains NaN' and 'qpos has 1 steps' named no file."""
    from bikc_lite.data import write_episode

    demos = copy_of(pristine, "transfer_cube", tmp_path / "nan")
    with h5py.File(demos / "episode_1.hdf5", "r+") as f:
        q = f["observations/qpos"][()]
        q[5, 3] = np.nan
        f["observations/qpos"][...] = q
    before = digests(demos)
    rc, _, err = run(["keyposes", "--demos", demos], capsys)
    assert rc == 2 and "episode_1.hdf5" in err and "NaN" in err
    assert digests(demos) == before  # episode_0 was not rewritten before the failure
    short = tmp_path / "short"
    write_episode(short / "episode_0.hdf5", qpos=np.zeros((1, 14)), qvel=np.zeros((1, 14)), action=np.zeros((1, 14)))
    rc, _, err = run(["keyposes", "--demos", short, "--task", "transfer_cube"], capsys)
    assert rc == 2 and "episode_0.hdf5" in err and "1 steps" in err


# --------------------------------------------------------------------------- train

def _train(demos, out, capsys, *extra):
    return run(["train", "--preset", "smoke", "--task", "transfer_cube", "--demos", demos, "--out", out,
                "--no-progress", "--set", "train.checkpoint_every=5", *extra], capsys)


def _weights(folder: Path) -> dict:
    return torch.load(folder / "policy.pt", weights_only=True)


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[part][k], b[part][k]) for part in ("generator", "predictor") if a[part]
               for k in a[part])


@pytest.mark.slow
def test_train_resumes_only_its_own_run(pristine, tmp_path, capsys, monkeypatch):
    """T43-T47: a resume file of another run (other seed, --set, demos, policy; even with --overwrite)
    was picked up silently; later it was discarded, losing the other run's training. Now train refuses
    before training, names the file and what differs, and keeps it byte for byte; --overwrite discards
    it and the result equals a clean run; the run that left it still resumes from it."""
    from bikc_lite import train

    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    rc, _, _ = _train(demos, tmp_path / "clean_seed1", capsys, "--policy", "bikc", "--seed", 1)
    assert rc == 0
    clean = _weights(tmp_path / "clean_seed1")
    real_update, calls = train.EMA.update, []

    def crash(self, model, step):  # Ctrl-C in the generator phase, after its checkpoint at step 5
        calls.append(step)
        if len(calls) > 20 + 7:  # the predictor's 20 steps, then 7 of the generator
            raise KeyboardInterrupt
        real_update(self, model, step)

    out = tmp_path / "ck"
    monkeypatch.setattr(train.EMA, "update", crash)
    rc, _, _ = _train(demos, out, capsys, "--policy", "bikc", "--seed", 0)
    monkeypatch.setattr(train.EMA, "update", real_update)
    assert rc == 130 and (out / "resume_generator.pt").is_file() and not (out / "policy.pt").exists()
    stale = {p.name: p.read_bytes() for p in out.glob("resume_*.pt")}
    for extra, why in ((("--policy", "bikc", "--seed", 1), "seed"),
                       (("--policy", "bikc", "--seed", 1, "--set", "train.lr=0.01"), "preset"),
                       (("--policy", "cp"), "policy")):  # another kind on a BiKC state: not a size-mismatch traceback
        rc, _, err = _train(demos, out, capsys, *extra)
        assert rc == 2 and "resume state of another run" in err and why in err and "--overwrite" in err
        assert "step 5 of" in err or "finished" in err
        assert {p.name: p.read_bytes() for p in out.glob("resume_*.pt")} == stale  # kept, byte for byte
        assert not (out / "policy.pt").exists()
    rc, _, _ = _train(demos, out, capsys, "--policy", "bikc", "--seed", 1, "--overwrite")
    assert rc == 0 and not list(out.glob("resume_*.pt"))
    assert _same(_weights(out), clean)  # exactly the clean seed-1 model
    # the run that left the state resumes from it after the refusals
    resumed = tmp_path / "ck_again"
    resumed.mkdir()
    for name, data in stale.items():
        (resumed / name).write_bytes(data)
    rc, printed, _ = _train(demos, resumed, capsys, "--policy", "bikc", "--seed", 0)
    assert rc == 0 and "resuming generator from step 5" in printed


@pytest.mark.slow
def test_an_interrupted_run_resumed_equals_an_uninterrupted_one(pristine, tmp_path, capsys, monkeypatch):
    """T42: a resumed run differed (1.4e-4) from an uninterrupted one and retrained the predictor."""
    from bikc_lite import train

    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    rc, _, _ = _train(demos, tmp_path / "ref", capsys, "--policy", "bikc")
    assert rc == 0
    real_update, calls = train.EMA.update, []

    def crash(self, model, step):
        calls.append(step)
        if len(calls) > 20 + 12:
            raise KeyboardInterrupt
        real_update(self, model, step)

    monkeypatch.setattr(train.EMA, "update", crash)
    assert _train(demos, tmp_path / "ck", capsys, "--policy", "bikc")[0] == 130
    monkeypatch.setattr(train.EMA, "update", real_update)
    rc, printed, _ = _train(demos, tmp_path / "ck", capsys, "--policy", "bikc")
    assert rc == 0 and "predictor: finished in an earlier" in printed and "resuming generator from step 10" in printed
    assert _same(_weights(tmp_path / "ck"), _weights(tmp_path / "ref"))


@pytest.mark.slow
def test_train_refuses_exploded_episodes_and_records_the_keypose_settings(pristine, tmp_path, capsys):
    """T58 (an exploded episode trained silently) and T54 (keyposes of other settings, no provenance)."""
    from bikc_lite.data import read_episode, write_episode

    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    ep = read_episode(demos / "episode_1.hdf5")
    q = ep.qpos.copy()
    q[200:, 2] = 9.1e5
    write_episode(demos / "episode_1.hdf5", qpos=q, qvel=ep.qvel, action=ep.action, object_poses=ep.object_poses,
                  rewards=ep.rewards, seed=ep.seed, extra={"task": "transfer_cube"}, overwrite=True)
    rc, _, err = run(["train", "--preset", "smoke", "--task", "transfer_cube", "--policy", "cp", "--demos", demos,
                      "--out", tmp_path / "ck", "--no-progress"], capsys)
    assert rc == 2 and "episode_1.hdf5" in err and "exploded" in err and not (tmp_path / "ck").exists()
    good = copy_of(pristine, "transfer_cube", tmp_path / "good")
    rc, printed, _ = run(["train", "--preset", "smoke", "--task", "transfer_cube", "--policy", "cp", "--demos", good,
                          "--out", tmp_path / "ck1", "--no-progress"], capsys)
    assert rc == 0 and "note: keyposes" not in printed  # found while loading, with the task's defaults
    assert json.loads((tmp_path / "ck1" / "train.json").read_text())["keyposes"]["sources"] == {"computed": 2}
    assert run(["keyposes", "--demos", good, "--set", "merge_gap=5"], capsys)[0] == 0
    rc, printed, _ = run(["train", "--preset", "smoke", "--task", "transfer_cube", "--policy", "cp", "--demos", good,
                          "--out", tmp_path / "ck2", "--no-progress"], capsys)
    assert rc == 0 and "differ from transfer_cube's defaults in merge_gap" in printed
    kp = json.loads((tmp_path / "ck2" / "train.json").read_text())["keyposes"]
    assert [c["merge_gap"] for c in kp["configs"]] == [5] and kp["sources"] == {"stored": 2}


class _Payload:
    """Unpickling this runs ``touch <path>``: what a crafted resume file could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.path}",))


def test_a_crafted_resume_state_never_runs_code(pristine, tmp_path, capsys):
    """Reliability review (bde19e7), high: a resume_*.pt in a shared or downloaded --out folder ran
    code when train loaded it (weights_only=False). Now it is read as data only, refused by name and
    kept; --overwrite discards it."""
    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    out, flag = tmp_path / "ck", tmp_path / "code_ran"
    out.mkdir()
    torch.save({"steps": 20, "fingerprint": None, "model": _Payload(flag)}, out / "resume_generator.pt")
    rc, _, err = _train(demos, out, capsys, "--policy", "cp")
    assert not flag.exists(), "unpickling the crafted resume state executed code"
    assert rc == 2 and "cannot be read" in err and "resume_generator.pt" in err and "--overwrite" in err
    assert (out / "resume_generator.pt").is_file() and not (out / "policy.pt").exists()  # refused and kept
    rc, _, _ = _train(demos, out, capsys, "--policy", "cp", "--overwrite")
    assert not flag.exists() and rc == 0 and (out / "policy.pt").is_file()


def test_train_into_an_unwritable_out_fails_before_training(pristine, tmp_path, capsys, monkeypatch):
    """Reliability review (bde19e7), medium: `train` into an unwritable --out trained fully, then failed
    on save. The folder is probed first; nothing is trained."""
    import os

    from bikc_lite import train

    if os.geteuid() == 0:  # root writes anywhere: stand in for the folder's refusal with the probe's own error
        import tempfile

        real = tempfile.NamedTemporaryFile

        def refuse(*a, dir=None, **k):
            if dir is not None and Path(dir).name == "ro":
                raise PermissionError(13, "Permission denied")
            return real(*a, dir=dir, **k)

        monkeypatch.setattr(tempfile, "NamedTemporaryFile", refuse)
    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    monkeypatch.setattr(train, "fit", lambda *a, **k: pytest.fail("training started before --out was probed"))
    try:
        rc, _, err = _train(demos, out, capsys, "--policy", "cp")
    finally:
        out.chmod(0o755)
    assert rc == 2 and "--out" in err and "cannot write" in err and not list(out.iterdir())


def test_demos_overwrite_stages_inside_the_target_folder(pristine, tmp_path, capsys, monkeypatch):
    """Reliability review (bde19e7), medium: `demos --overwrite` onto a mount point or a symlink to another
    filesystem staged beside the target and failed on the cross-device rename after the whole recording.
    Staging now happens inside the target (through the symlink), where the renames never cross a filesystem."""
    import errno
    import os

    from bikc_lite.sim import demos as demos_mod

    real_target = copy_of(pristine, "transfer_cube", tmp_path / "elsewhere")
    link = tmp_path / "link"
    link.symlink_to(real_target, target_is_directory=True)
    real_replace = os.replace

    def same_device_only(src, dst):  # a rename that leaves the target's own tree is "another filesystem"
        inside = lambda p: Path(os.path.realpath(p)).is_relative_to(real_target.resolve())  # noqa: E731
        if inside(src) != inside(dst):
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real_replace(src, dst)

    monkeypatch.setattr(demos_mod.os, "replace", same_device_only)
    rc, _, err = run(["demos", "--task", "transfer_cube", "--episodes", 2, "--seed", 10, "--out", link,
                      "--overwrite", "--no-progress"], capsys)
    assert rc == 0, err
    assert json.loads((link / "summary.json").read_text())["seed"] == 10 and link.is_symlink()
    assert not [p for p in real_target.iterdir() if p.name.startswith(".demos.")]  # staging removed


def test_an_episode_that_records_a_bogus_task_is_refused(pristine, tmp_path, capsys):
    """Reliability review (bde19e7), low: an episode file whose task attribute names no task passed silently."""
    from bikc_lite.data import read_episode, write_episode

    demos = copy_of(pristine, "transfer_cube", tmp_path / "demos")
    ep = read_episode(demos / "episode_1.hdf5")
    write_episode(demos / "episode_1.hdf5", qpos=ep.qpos, qvel=ep.qvel, action=ep.action, object_poses=ep.object_poses,
                  rewards=ep.rewards, seed=ep.seed, extra={"task": "tranfser"}, overwrite=True)
    rc, _, err = run(["train", "--preset", "smoke", "--task", "transfer_cube", "--policy", "cp", "--demos", demos,
                      "--out", tmp_path / "ck", "--no-progress"], capsys)
    assert rc == 2 and "episode_1.hdf5" in err and "'tranfser'" in err and not (tmp_path / "ck").exists()
