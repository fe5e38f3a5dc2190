"""Every lesson notebook is stored without outputs and runs top to bottom in the smoke preset."""

import json
import os

import pytest

from bikc_lite.run_notebooks import STRICT_ENV, STUB_MARK, NotebookFailed, execute_notebook, notebook_paths, with_solutions

NOTEBOOKS = notebook_paths()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_stored_without_outputs(path):
    nb = json.loads(path.read_text())
    for i, cell in enumerate(nb["cells"]):
        if cell["cell_type"] == "code":
            assert not cell.get("outputs"), f"{path.name} cell {i} has outputs"
            assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_runs_in_smoke_preset(path, tmp_path):
    nb = execute_notebook(path, "smoke", out_dir=tmp_path, html=False, timeout=600)
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert (tmp_path / path.name).exists()
    assert json.loads(path.read_text())["cells"][0]["cell_type"] == "markdown"  # source untouched


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_runs_with_every_solution_filled_in_and_strict_checks(path, tmp_path):
    # as a student who solved every exercise: each checker must pass on its own (strict: a failed
    # check raises instead of handing back the library's reference), and what follows runs on the
    # student's functions (06's capstone drives the robot and is compared action by action)
    nb = execute_notebook(path, "smoke", out_dir=tmp_path, html=False, timeout=600, solutions=True)
    code = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
    assert STUB_MARK not in code
    import nbformat

    exercises = with_solutions(nbformat.read(path, as_version=4))
    outputs = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    passed = [name for name in exercises if f"PASS {name}" in outputs or f"PASS check_{name}" in outputs]
    assert "REFERENCE" not in outputs and len(passed) == len(exercises), (exercises, passed)
    assert os.environ.get(STRICT_ENV) is None  # the runner's own environment is restored


def test_with_solutions_fills_each_exercise_and_refuses_strays():
    import nbformat
    from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

    stub = "import math\n\ndef area(r):\n    # YOUR CODE HERE\n    raise NotImplementedError\n\narea = check(area)\nprint(area(1))"
    sol = "<details><summary>Solution</summary>\n\n```python\ndef area(r):\n    return math.pi * r ** 2\n```\n</details>"
    nb = new_notebook(cells=[new_markdown_cell(sol), new_code_cell(stub), new_code_cell("def other():\n    pass")])
    assert with_solutions(nb) == ["area"]
    assert nb.cells[1].source == ("import math\n\ndef area(r):\n    return math.pi * r ** 2\n\n"
                                  "area = check(area)\nprint(area(1))")
    assert nb.cells[2].source == "def other():\n    pass"  # not an exercise: untouched
    # a solution whose exercise is missing, and an exercise left without its solution
    with pytest.raises(ValueError, match="'area' has no exercise cell"):
        with_solutions(new_notebook(cells=[new_markdown_cell(sol)]))
    with pytest.raises(ValueError, match="exercises without a solution block"):
        with_solutions(new_notebook(cells=[new_code_cell(stub)]))
    # the lessons: every exercise has its solution (22 at the time of writing)
    filled = [name for p in NOTEBOOKS for name in with_solutions(nbformat.read(p, as_version=4))]
    assert len(filled) >= 22 and len(set(filled)) == len(filled)


def test_a_failing_cell_is_named(tmp_path):
    import nbformat
    from nbformat.v4 import new_code_cell, new_notebook

    nb = new_notebook(cells=[new_code_cell("x = 1"), new_code_cell("raise RuntimeError('boom here')")])
    p = tmp_path / "99_broken.ipynb"
    nbformat.write(nb, p)
    with pytest.raises(NotebookFailed, match=r"(?s)99_broken.ipynb: cell 1 failed.*boom here"):
        execute_notebook(p, "smoke", timeout=60)


def test_kernels_import_this_checkout_not_another_package(tmp_path, monkeypatch):
    """An unrelated `bikc_lite` on PYTHONPATH (another clone, say) would shadow the editable
    install; the runner puts its own checkout first, so the kernel imports this one."""
    import nbformat
    from nbformat.v4 import new_code_cell, new_notebook

    from bikc_lite import run_notebooks

    fake = tmp_path / "elsewhere" / "bikc_lite"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("IMPOSTOR = True\n")
    monkeypatch.setenv("PYTHONPATH", str(fake.parent))
    repo = run_notebooks.REPO
    nb = new_notebook(cells=[new_code_cell(
        "import pathlib, bikc_lite\n"
        "assert not hasattr(bikc_lite, 'IMPOSTOR'), bikc_lite.__file__\n"
        f"assert pathlib.Path(bikc_lite.__file__).resolve().parents[1] == pathlib.Path({str(repo)!r}), bikc_lite.__file__")])
    p = tmp_path / "98_which.ipynb"
    nbformat.write(nb, p)
    execute_notebook(p, "smoke", timeout=60)
    assert os.environ["PYTHONPATH"] == str(fake.parent)   # the runner's own environment is restored


def test_interactive_plot_draws_once_when_unattended(monkeypatch):
    import ipywidgets as widgets

    from bikc_lite import viz

    calls = []
    monkeypatch.setenv(viz.HEADLESS_ENV, "1")
    out = viz.interactive_plot(lambda a, b: calls.append((a, b)),
                               {"a": widgets.IntSlider(value=3), "b": widgets.FloatSlider(value=0.5)})
    assert out is None and calls == [(3, 0.5)]


def _tiny(folder, name, *sources):
    import nbformat
    from nbformat.v4 import new_code_cell, new_notebook

    nbformat.write(new_notebook(cells=[new_code_cell(s) for s in sources]), folder / name)


def _wait_for(marker):
    """Cell source: create <this>.started, then wait (up to 60 s) until `marker` exists."""
    return (f"import pathlib, time\nme = pathlib.Path({str(marker)!r}).parent\n"
            f"deadline = time.time() + 60\n"
            f"while not pathlib.Path({str(marker)!r}).exists():\n"
            f"    assert time.time() < deadline, 'the other notebook never started'\n"
            f"    time.sleep(0.1)\n")


@pytest.mark.slow
def test_two_jobs_run_two_notebooks_at_once(tmp_path, monkeypatch):
    """With --jobs 2 the two notebooks run at the same time: each waits for the other's marker,
    which run one after the other could never satisfy (the first would time out). Each kernel
    gets cpu_count // 2 math threads."""
    import os

    from bikc_lite import run_notebooks as R

    nbs, marks = tmp_path / "notebooks", tmp_path / "marks"
    nbs.mkdir()
    marks.mkdir()
    for me, other in (("01", "02"), ("02", "01")):
        _tiny(nbs, f"{me}_x.ipynb", f"open({str(marks / me)!r}, 'w').close()", _wait_for(marks / other),
              f"import os\nopen({str(marks / (me + '.threads'))!r}, 'w').write(os.environ.get('OMP_NUM_THREADS', ''))")
    monkeypatch.setattr(R, "REPO", tmp_path)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    runs = R.run_all("smoke", out_dir=tmp_path / "out", html=False, timeout=120, jobs=2)
    assert [r.path.name for r in runs] == ["01_x.ipynb", "02_x.ipynb"]
    times = json.loads((tmp_path / "out" / "times.json").read_text())
    assert times["jobs"] == 2 and set(times["notebooks"]) == {"01_x.ipynb", "02_x.ipynb"}
    want = str(max(1, (os.cpu_count() or 1) // 2))
    assert [(marks / f"{n}.threads").read_text() for n in ("01", "02")] == [want, want]


def test_start_order_is_longest_first_by_recorded_time_then_lesson_order(tmp_path):
    import nbformat
    from nbformat.v4 import new_notebook

    from bikc_lite.run_notebooks import SECONDS_KEY, start_order

    times = {"01_a": {"lesson": 50}, "02_b": {}, "03_c": {"lesson": 300, "smoke": 1}, "04_d": {"lesson": 120},
             "05_e": {"smoke": 9}, "06_f": {"lesson": "fast"}}   # a time that is not a number counts as unknown
    for name, t in times.items():
        nbformat.write(new_notebook(metadata={SECONDS_KEY: t}), tmp_path / f"{name}.ipynb")
    paths = sorted(tmp_path.glob("*.ipynb"))
    assert [p.stem for p in start_order(paths, "lesson")] == ["03_c", "04_d", "01_a", "02_b", "05_e", "06_f"]
    assert [p.stem for p in start_order(paths, "smoke")] == ["05_e", "03_c", "01_a", "02_b", "04_d", "06_f"]
    assert start_order(paths, "paper") == paths   # no times for a preset: lesson order


def test_each_lesson_records_its_lesson_time():
    # the runner starts the longest lessons first from these; a notebook without one would start last
    import nbformat

    from bikc_lite.run_notebooks import SECONDS_KEY

    for p in NOTEBOOKS:
        t = nbformat.read(p, as_version=4).metadata.get(SECONDS_KEY, {}).get("lesson")
        assert isinstance(t, (int, float)) and t > 0, p.name


@pytest.mark.slow
def test_a_notebook_starts_after_the_one_whose_file_it_reads(tmp_path, monkeypatch):
    """02 is the longest and reads what 01 writes: with two workers it still starts after 01 has
    finished (03 runs meanwhile), not first, as its time alone would have it."""
    import nbformat

    from bikc_lite import run_notebooks as R

    nbs = tmp_path / "notebooks"
    nbs.mkdir()
    made = tmp_path / "made.txt"
    _tiny(nbs, "01_a.ipynb", f"import time\ntime.sleep(3)\nopen({str(made)!r}, 'w').write('from 01')")
    _tiny(nbs, "02_b.ipynb", f"assert open({str(made)!r}).read() == 'from 01', 'started before 01 finished'")
    _tiny(nbs, "03_c.ipynb", "x = 1")
    for name, seconds, after in (("01_a", 10, []), ("02_b", 99, ["01_a.ipynb"]), ("03_c", 5, [])):
        nb = nbformat.read(nbs / f"{name}.ipynb", as_version=4)
        nb.metadata.update({R.SECONDS_KEY: {"smoke": seconds}, R.AFTER_KEY: after})
        nbformat.write(nb, nbs / f"{name}.ipynb")
    assert [p.name for p in R.start_order(R.notebook_paths(nbs), "smoke")] == ["02_b.ipynb", "01_a.ipynb", "03_c.ipynb"]
    monkeypatch.setattr(R, "REPO", tmp_path)
    runs = R.run_all("smoke", out_dir=tmp_path / "out", html=False, timeout=120, jobs=2)
    assert [r.path.name for r in runs] == ["01_a.ipynb", "02_b.ipynb", "03_c.ipynb"]
    # a prerequisite that is not an earlier notebook is refused before anything runs
    nb = nbformat.read(nbs / "01_a.ipynb", as_version=4)
    nb.metadata[R.AFTER_KEY] = ["02_b.ipynb"]
    nbformat.write(nb, nbs / "01_a.ipynb")
    with pytest.raises(ValueError, match="01_a.ipynb: metadata bikc_lite_after names"):
        R.run_all("smoke", out_dir=tmp_path / "out2", html=False, timeout=120, jobs=2)


@pytest.mark.slow
def test_a_failure_with_two_jobs_stops_the_queue(tmp_path, monkeypatch):
    """The first notebook fails at once; the one already running finishes; the third never starts."""
    from bikc_lite import run_notebooks as R

    nbs = tmp_path / "notebooks"
    nbs.mkdir()
    failed = tmp_path / "bad_failed"
    # the slow one outlasts the failure by construction (not by a guess at kernel start-up times on
    # a loaded machine): it waits until the bad one has raised, then long enough for the parent to see it
    _tiny(nbs, "01_bad.ipynb", f"open({str(failed)!r}, 'w').close()\nraise ValueError('broken on purpose')")
    _tiny(nbs, "02_slow.ipynb", _wait_for(failed), "import time\ntime.sleep(8)")
    _tiny(nbs, "03_late.ipynb", f"open({str(tmp_path / 'late_ran')!r}, 'w').close()")
    monkeypatch.setattr(R, "REPO", tmp_path)
    with pytest.raises(NotebookFailed, match=r"(?s)01_bad.ipynb: cell 0 failed.*broken on purpose"):
        R.run_all("smoke", out_dir=tmp_path / "out", html=False, timeout=120, jobs=2)
    assert not (tmp_path / "late_ran").exists()
    assert (tmp_path / "out" / "02_slow.ipynb").exists()  # the running one was let finish
    assert not (tmp_path / "out" / "times.json").exists()


def test_jobs_below_one_is_an_error(tmp_path):
    from bikc_lite import run_notebooks as R

    with pytest.raises(ValueError, match="--jobs must be at least 1, got 0"):
        R.run_all("smoke", out_dir=tmp_path / "out", jobs=0)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["04_keypose_predictor.ipynb", "06_evaluation.ipynb"])
def test_runs_with_image_observations(name, tmp_path, monkeypatch):
    """BIKC_LITE_OBS=image (the paper's setting) is selectable from the notebooks: they make camera
    demos, train image policies (nothing shipped sees images) and run through."""
    monkeypatch.setenv("BIKC_LITE_OBS", "image")
    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path / "data"))
    path = next(p for p in NOTEBOOKS if p.name == name)
    nb = execute_notebook(path, "smoke", out_dir=tmp_path, html=False, timeout=600)
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "image observations" in text
    assert any(d.name.endswith("_top_120x160") for d in (tmp_path / "data" / "demos").iterdir())


@pytest.mark.slow
def test_ctrl_c_with_two_jobs_ends_the_workers_and_their_kernels(tmp_path):
    """Reliability review (bde19e7), medium: Ctrl-C in `notebooks` with two jobs hung and left orphan
    workers. Now the workers are ended at once (their kernels follow them) and the run exits 130."""
    import signal
    import subprocess
    import sys
    import time

    def kernels():
        out = subprocess.run(["pgrep", "-f", f"ipykernel.*{tmp_path.name}|ipykernel_launcher"], capture_output=True,
                             text=True).stdout.split()
        return set(out)

    before = kernels()
    from pathlib import Path

    script = Path(__file__).with_name("_sleepy_run.py")
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(kernels() - before) < 2:  # both kernels running their sleep
        time.sleep(0.5)
    assert len(kernels() - before) >= 2, "the two notebooks never started"
    time.sleep(2)
    proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("notebooks did not stop within 30 s of Ctrl-C")
    assert rc == 130, proc.stdout.read()
    deadline = time.time() + 20
    while time.time() < deadline and kernels() - before:
        time.sleep(0.5)
    assert not (kernels() - before), "kernels outlived the interrupted run"


def _stubs(path):
    """The exercise stubs of a notebook: each top-level function of a code cell whose body raises NotImplementedError."""
    import ast

    names = []
    for cell in json.loads(path.read_text())["cells"]:
        src = "".join(cell["source"])
        if cell["cell_type"] != "code" or STUB_MARK not in src:
            continue
        tree = ast.parse("\n".join(line for line in src.split("\n") if not line.lstrip().startswith(("%", "!"))))
        names += [f.name for f in tree.body if isinstance(f, ast.FunctionDef)
                  and any(isinstance(n, ast.Raise) and "NotImplementedError" in ast.unparse(n) for n in ast.walk(f))]
    return names


def test_readme_counts_each_notebooks_exercises_and_the_load_bearing_ones():
    import re

    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    words = {w: i for i, w in enumerate("zero one two three four five six seven eight nine ten eleven twelve "
                                        "thirteen fourteen fifteen sixteen".split())}
    total, bearing = 0, 0
    for path in NOTEBOOKS:
        row = next(line for line in readme.splitlines() if line.startswith(f"| `{path.stem}`"))
        m = re.search(r"(\d+) (?:optional )?(?:exercises?|warm-ups?)(?:, (all |\d+ )?load-bearing)?", row)
        assert m, f"the README's row for {path.stem} does not say how many exercises it has"
        n = len(_stubs(path))
        assert int(m.group(1)) == n, f"README: {path.stem} has {m.group(1)} exercises; the notebook has {n} stubs"
        lb = 0 if "load-bearing" not in m.group(0) else (n if (m.group(2) or "").strip() in ("", "all") else int(m.group(2)))
        assert lb == row.count("**") // 2, f"README: {path.stem}'s load-bearing count and its bold exercises differ"
        total, bearing = total + n, bearing + lb
    m = re.search(r"(\w+) of the (\d+) exercises are \*\*load-bearing\*\*", readme)
    assert m and int(m.group(2)) == total and words[m.group(1).lower()] == bearing, (m and m.group(0), bearing, total)
    assert bearing >= 10


def test_recorded_lesson_times_go_into_the_metadata_and_nothing_else(tmp_path):
    import importlib.util
    import shutil

    import nbformat

    from bikc_lite.run_notebooks import REPO, SECONDS_KEY, start_order

    spec = importlib.util.spec_from_file_location("record_lesson_times", REPO / "bench" / "record_lesson_times.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    for p in NOTEBOOKS[:3]:
        shutil.copy(p, tmp_path / p.name)
    names = [p.name for p in NOTEBOOKS[:3]]
    times = tmp_path / "times.json"
    times.write_text(json.dumps({"preset": "smoke", "jobs": 2, "notebooks": dict(zip(names, (5.4, 30.2, 12.0)))}))
    assert tool.record(times, tmp_path) == dict(zip(names, (5, 30, 12)))
    for p in NOTEBOOKS[:3]:   # the whole file is as it was, but for the new entry
        before, after = json.loads(p.read_text()), json.loads((tmp_path / p.name).read_text())
        assert after["metadata"][SECONDS_KEY].pop("smoke") in (5, 30, 12)
        assert after == before
    assert [p.name for p in start_order(sorted(tmp_path.glob("*.ipynb")), "smoke")] == [names[1], names[2], names[0]]
    times.write_text(json.dumps({"preset": "smoke", "jobs": 1, "notebooks": dict(zip(names, (1, 2, 3)))}))
    with pytest.raises(ValueError, match="one at a time"):
        tool.record(times, tmp_path)
    times.write_text(json.dumps({"preset": "smoke", "jobs": 2, "notebooks": {names[0]: 1}}))
    with pytest.raises(ValueError, match=f"no time for {names[1]}"):
        tool.record(times, tmp_path)
