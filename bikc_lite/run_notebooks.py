"""Execute every notebook in order: ``python -m bikc_lite notebooks [--preset P]``.

The main job of the project. Each notebook under ``notebooks/`` runs top to bottom in
a fresh kernel with ``BIKC_LITE_PRESET`` set, from the ``notebooks/`` folder (as
Jupyter would run it); the executed copy (and an HTML page) is written under
``data/build/notebooks/<preset>/``; the source notebooks are never modified. A failing
cell stops the run with a message naming the notebook, the cell and the error. The kernels
import the package of the checkout the runner belongs to (its root goes first on
``PYTHONPATH``), so a clone never runs another clone's installed code.

With ``--jobs N`` (default: 2 on a machine with at least 2 cores) N notebooks run at once,
each in its own process and kernel with ``cpu_count // N`` math threads, the longest first
(each notebook's metadata records how long an earlier run of the preset took; the others
follow in lesson order): a worker that finishes takes the next notebook. Every notebook makes
(or reuses) the demos it needs itself, and :func:`bikc_lite.sim.demos.ensure_demos` holds a lock on the folder while it
fills it, so two notebooks that need the same demos never write them at once (the second one
waits, then reuses them).
"""

from __future__ import annotations

import os
import re
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from .config import PRESET_ENV, preset_name
from .utils import atomic_path, check_writable, data_root, versions, write_json
from .viz import HEADLESS_ENV

REPO = Path(__file__).resolve().parents[1]
STRICT_ENV = "BIKC_LITE_STRICT_CHECKS"


def notebook_paths(folder: Path | None = None) -> list[Path]:
    """The lesson notebooks in order (``NN_name.ipynb``, ``NNb_name.ipynb`` after NN)."""
    folder = folder or REPO / "notebooks"
    paths = sorted(p for p in folder.glob("[0-9][0-9]*_*.ipynb"))
    if not paths:
        raise FileNotFoundError(f"no notebooks named NN_*.ipynb in {folder}")
    return paths


SOLUTION = re.compile(r"<details>.*?```python\n(.*?)```.*?</details>", re.S)
STUB_MARK = "raise NotImplementedError"


def _function_block(lines: list[str], name: str) -> tuple[int, int] | None:
    """Line range ``[start, end)`` of the top-level ``def name(`` block in ``lines``, or None."""
    start = next((i for i, line in enumerate(lines) if line.startswith(f"def {name}(")), None)
    if start is None:
        return None
    end = start + 1
    while end < len(lines) and (not lines[end].strip() or lines[end][:1] in (" ", "\t")):
        end += 1
    while end > start + 1 and not lines[end - 1].strip():  # keep the blank lines that follow the block
        end -= 1
    return start, end


def with_solutions(nb) -> list[str]:
    """Fill every exercise of ``nb`` (an nbformat notebook, changed in place) with its solution.

    A solution is the ``python`` block of a collapsible ``<details>`` cell; the exercise is the
    top-level ``def`` of the same name in a code cell that still raises ``NotImplementedError``,
    and the whole ``def`` block is replaced by the solution (as a student who solved it would
    write). Returns the names filled in; raises ``ValueError`` for a solution without its
    exercise, or an exercise left without a solution.
    """
    filled = []
    for cell in nb.cells:
        if cell.cell_type != "markdown":
            continue
        for match in SOLUTION.finditer(cell.source):
            solution = match.group(1).rstrip("\n")
            name = re.search(r"^def (\w+)", solution, re.M)
            if name is None:
                raise ValueError(f"a solution block defines no function: {solution[:80]!r}")
            name = name.group(1)
            for code in nb.cells:
                lines = code.source.split("\n") if code.cell_type == "code" and STUB_MARK in code.source else []
                block = _function_block(lines, name)
                if block is not None:
                    code.source = "\n".join(lines[:block[0]] + solution.split("\n") + lines[block[1]:])
                    filled.append(name)
                    break
            else:
                raise ValueError(f"the solution of {name!r} has no exercise cell (a code cell with 'def {name}(' "
                                 f"that raises NotImplementedError)")
    left = [c.source.split("\n")[0] for c in nb.cells if c.cell_type == "code" and STUB_MARK in c.source]
    if left:
        raise ValueError(f"exercises without a solution block: {left}")
    return filled


class NotebookFailed(RuntimeError):
    """A cell raised: carries the notebook, the cell index and the error text."""


@dataclass
class NotebookRun:
    """Timing and output location of one executed notebook."""

    path: Path
    seconds: float
    executed: Path | None


def execute_notebook(path: Path, preset: str, *, out_dir: Path | None = None,
                     timeout: int = 1800, html: bool = True, solutions: bool = False):
    """Run ``path`` in a fresh kernel with ``$BIKC_LITE_PRESET=preset``; return the executed notebook.

    Raises :class:`NotebookFailed` naming the cell that failed. With ``out_dir``, the
    executed copy (and HTML) are written there atomically. With ``solutions``, every exercise
    is first filled in with its solution (:func:`with_solutions`) and the checkers run strict
    (``BIKC_LITE_STRICT_CHECKS=1``): a check that fails raises instead of handing back the
    library's reference, so the run proves the solutions drive everything that follows.
    """
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    if out_dir is not None:
        check_out_dir(out_dir, [path])
    nb = nbformat.read(path, as_version=4)
    if solutions:
        with_solutions(nb)
    old = {k: os.environ.get(k) for k in (PRESET_ENV, "MUJOCO_GL", "PYDEVD_DISABLE_FILE_VALIDATION", HEADLESS_ENV,
                                          "PYTHONPATH", STRICT_ENV)}
    os.environ[PRESET_ENV] = preset
    if solutions:
        os.environ[STRICT_ENV] = "1"
    # the kernel imports this checkout's package, whatever else is installed (e.g. another clone, editable)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([old["PYTHONPATH"]] if old["PYTHONPATH"] else []))
    os.environ[HEADLESS_ENV] = "1"  # widgets draw once, without live output areas (see viz.interactive_plot)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["PYDEVD_DISABLE_FILE_VALIDATION"] = "1"
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    try:
        client.execute()
    except (CellExecutionError, CellTimeoutError) as exc:
        idx, src = _failed_cell(nb)
        first = src.strip().splitlines()[0] if src.strip() else "(empty)"
        raise NotebookFailed(f"{path.name}: cell {idx} failed (first line: {first!r})\n{_short(str(exc))}") from None
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(out_dir / path.name) as tmp:
            nbformat.write(nb, tmp)
        if html:
            from nbconvert import HTMLExporter

            body, _ = HTMLExporter().from_notebook_node(nb)
            with atomic_path(out_dir / (path.stem + ".html")) as tmp:
                tmp.write_text(body)
    return nb


def check_out_dir(out_dir: Path, sources: list[Path], flag: str = "--out") -> None:
    """Refuse, before any notebook runs, an output folder that would overwrite a source notebook.

    ``out_dir`` is compared with the folders of ``sources`` after resolving both (``..``,
    symlinks), and any file already in it is compared with the sources themselves (a bind mount
    or a hard link): the executed copies must never replace the committed notebooks. Also
    refuses an ``out_dir`` that is a file, lies under a file, or cannot be written.
    """
    out_dir = Path(out_dir)
    homes = {p.resolve().parent for p in sources}
    target = out_dir.resolve()
    same = [p for p in sources if (out_dir / p.name).exists() and os.path.samefile(out_dir / p.name, p)]
    if target in homes or same:
        src = target if target in homes else same[0].parent
        raise ValueError(f"{flag} {out_dir} holds the source notebooks ({src}); the executed copies "
                         f"would overwrite them. Choose another folder, e.g. the default "
                         f"{data_root() / 'build' / 'notebooks' / '<preset>'}")
    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"{flag} {out_dir} is a file, not a folder")
    check_writable(out_dir / "times.json", overwrite=True, what=flag)


def _failed_cell(nb) -> tuple[int, str]:
    """Index (0-based, code and markdown cells counted) and source of the cell with an error output."""
    for i, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                return i, cell.source
    return -1, ""


def _short(text: str, limit: int = 3000) -> str:
    return text if len(text) <= limit else text[:limit] + "\n..."


THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Environment variables that set a kernel's math threads (torch reads them when it starts)."""


def default_jobs() -> int:
    """Notebooks run at once by default: 2 where the machine has at least 2 cores, else 1."""
    return 2 if (os.cpu_count() or 1) >= 2 else 1


def _run_one(path: Path, preset: str, out_dir: Path, html: bool, timeout: int, threads: int | None,
             solutions: bool = False) -> float:
    """Execute one notebook for :func:`run_all` (in this process or a worker); return its seconds.

    ``threads``: math threads of this notebook's kernel (set in this process's environment,
    which the kernel inherits), unless the user has set ``OMP_NUM_THREADS`` themselves.
    """
    if threads is not None and not os.environ.get("OMP_NUM_THREADS"):
        for k in THREAD_VARS:
            os.environ[k] = str(threads)
    t0 = time.perf_counter()
    execute_notebook(path, preset, out_dir=out_dir, html=html, timeout=timeout, solutions=solutions)
    return time.perf_counter() - t0


def run_all(preset: str, *, only: list[str] | None = None, out_dir: Path | None = None,
            html: bool = True, timeout: int = 1800, jobs: int | None = None,
            solutions: bool = False) -> list[NotebookRun]:
    """Execute the notebooks (those whose name starts with an entry of ``only``), ``jobs`` at a time.

    ``jobs`` (default :func:`default_jobs`): how many notebooks run at once, each in its own
    process with ``cpu_count // jobs`` math threads; they start longest first (:func:`start_order`,
    from the times recorded in each notebook), and a worker that finishes takes the next. With one job
    (or one notebook) they run in this process, one after another. A failure stops the run:
    notebooks not yet started are skipped, those running are let finish, and the first
    failure is raised. With ``solutions``, every exercise is filled in with its solution and
    checked strictly (:func:`execute_notebook`); the copies go to ``<preset>-solutions``.
    """
    paths = notebook_paths()
    if only is not None:
        if not only:
            raise ValueError("--only needs at least one name prefix, e.g. --only 01 02; leave --only out to run "
                             f"every notebook ({', '.join(p.name for p in paths)})")
        chosen = [p for p in paths if any(p.name.startswith(o) for o in only)]
        if not chosen:
            raise ValueError(f"--only {only} matches no notebook; have: {', '.join(p.name for p in paths)}")
        paths = chosen
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    out_dir = Path(out_dir) if out_dir else data_root() / "build" / "notebooks" / (
        preset + ("-solutions" if solutions else ""))
    check_out_dir(out_dir, notebook_paths())  # every source notebook, not only the chosen ones
    workers = min(jobs, len(paths))
    n = len(paths)
    runs: dict[Path, NotebookRun] = {}
    total0 = time.perf_counter()
    if workers == 1:
        for i, path in enumerate(paths, 1):
            print(f"[{i}/{n}] {path.name} ({preset}) ...", flush=True)
            runs[path] = NotebookRun(path, _run_one(path, preset, out_dir, html, timeout, None, solutions),
                                     out_dir / path.name)
            print(f"[{i}/{n}] {path.name} done in {runs[path].seconds:.1f} s", flush=True)
    else:
        _run_in_workers(paths, preset, out_dir, html, timeout, workers, solutions, runs)
    total = time.perf_counter() - total0
    ordered = [runs[p] for p in paths]
    write_json(out_dir / "times.json", {"preset": preset, "total_seconds": round(total, 1), "jobs": workers,
                                        "notebooks": {r.path.name: round(r.seconds, 1) for r in ordered},
                                        "versions": versions()})
    print(f"all {n} notebooks ran in {total / 60:.1f} min ({workers} at a time); executed copies in {out_dir}")
    return ordered


def _run_in_workers(paths: list[Path], preset: str, out_dir: Path, html: bool, timeout: int, workers: int,
                    solutions: bool, runs: dict) -> None:
    """:func:`run_all` with several workers: the notebooks of ``paths`` longest first (:func:`start_order`), each
    after its prerequisites (:func:`prerequisites`), into ``runs``; the first failure is raised."""
    import multiprocessing

    n = len(paths)
    starts = start_order(paths, preset)
    threads = max(1, (os.cpu_count() or 1) // workers)
    print(f"running {n} notebooks, {workers} at a time ({threads} math thread(s) each)", flush=True)
    number = {p: i for i, p in enumerate(paths, 1)}
    queue = [(number[p], p) for p in starts]   # the longest first; [i/n] keeps the lesson number
    needs = prerequisites(paths)
    failure_box: list[BaseException | None] = [None]
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        running = {}

        def start_next() -> bool:
            """Start the first queued notebook whose prerequisites have finished; False when none can start."""
            ready = [k for k, (_, path) in enumerate(queue) if needs[path] <= set(runs)]
            if not ready:
                return False
            i, path = queue.pop(ready[0])
            print(f"[{i}/{n}] {path.name} ({preset}) ...", flush=True)
            running[pool.submit(_run_one, path, preset, out_dir, html, timeout, threads, solutions)] = (i, path)
            return True

        while queue and len(running) < workers and start_next():
            pass
        try:
            _drain(running, queue, workers, start_next, runs, out_dir, n, failure_box)
        except KeyboardInterrupt:
            # Ctrl-C: end the workers now (their kernels exit with them: ipykernel watches its parent)
            # instead of waiting for the running notebooks, then report 130 like every command
            print("interrupted: stopping the running notebooks", file=sys.stderr, flush=True)
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    failure = failure_box[0]
    if failure is not None:
        skipped = [p.name for _, p in queue]
        if skipped:
            print(f"not run after the failure: {', '.join(skipped)}", flush=True)
        raise failure


AFTER_KEY = "bikc_lite_after"
"""Notebook metadata: names of earlier notebooks whose files it reads (08 reads 01's toy_modes.json);
with several workers it starts only after those of this run have finished."""


def prerequisites(paths: list[Path]) -> dict[Path, set[Path]]:
    """For each of ``paths``, the notebooks among ``paths`` it must start after (its ``AFTER_KEY``).

    Raises ValueError for a name that is not an earlier lesson notebook (lesson order then always
    satisfies them, so one job at a time needs no scheduling). A prerequisite left out of this run
    (``--only``) is not waited for: the notebook reads whatever an earlier run left.
    """
    import nbformat

    every = [p.name for p in notebook_paths(paths[0].parent)] if paths else []
    by_name = {p.name: p for p in paths}
    out = {}
    for p in paths:
        names = nbformat.read(p, as_version=4).metadata.get(AFTER_KEY, [])
        bad = [x for x in names if x not in every or every.index(x) >= every.index(p.name)]
        if bad:
            raise ValueError(f"{p.name}: metadata {AFTER_KEY} names {bad}, which are not earlier lesson notebooks "
                             f"(have: {', '.join(every)})")
        out[p] = {by_name[x] for x in names if x in by_name}
    return out


SECONDS_KEY = "bikc_lite_seconds"
"""Notebook metadata: ``{preset: seconds}`` one run of that preset took (two at a time, one thread each)."""


def start_order(paths: list[Path], preset: str) -> list[Path]:
    """The order in which :func:`run_all` starts ``paths`` with several workers: longest first.

    A notebook's expected time is ``metadata[SECONDS_KEY][preset]`` of its source (seconds measured
    in an earlier run of that preset); starting the long ones first keeps a long notebook from
    running alone at the end. Notebooks without a time for ``preset`` follow, in lesson order.
    """
    import nbformat

    def expected(p: Path) -> float:
        value = nbformat.read(p, as_version=4).metadata.get(SECONDS_KEY, {}).get(preset)
        return float(value) if isinstance(value, (int, float)) and value > 0 else 0.0

    costs = {p: expected(p) for p in paths}
    return sorted(paths, key=lambda p: -costs[p])   # stable: ties and unknown times keep the lesson order


def _drain(running, queue, workers, start_next, runs, out_dir, n, failure_box) -> None:
    """Wait for the running notebooks, starting queued ones as workers free up; the first failure
    goes into ``failure_box[0]`` and stops new starts."""
    while running:
        done, _ = wait(running, return_when=FIRST_COMPLETED)
        for fut in done:
            i, path = running.pop(fut)
            try:
                sec = fut.result()
            except BaseException as exc:  # the first failure is reported; the others are printed
                print(f"[{i}/{n}] {path.name} failed", flush=True)
                if failure_box[0] is None:
                    failure_box[0] = exc
                continue
            runs[path] = NotebookRun(path, sec, out_dir / path.name)
            print(f"[{i}/{n}] {path.name} done in {sec:.1f} s", flush=True)
        while failure_box[0] is None and queue and len(running) < workers and start_next():
            pass


def add_arguments(p) -> None:
    p.add_argument("--preset", default=None, help="smoke | lesson | reference | paper (default: $BIKC_LITE_PRESET or lesson)")
    p.add_argument("--only", nargs="*", default=None, help="run only notebooks whose names start with these, e.g. 01 02")
    p.add_argument("--out", default=None, help="folder for executed copies (default data/build/notebooks/<preset>)")
    p.add_argument("--no-html", action="store_true", help="skip the HTML export")
    p.add_argument("--timeout", type=int, default=1800, help="seconds allowed per cell")
    p.add_argument("--solutions", action="store_true",
                   help="fill every exercise in with its solution and run the checkers strictly (a teacher's "
                        "answer key; copies under data/build/notebooks/<preset>-solutions)")
    p.add_argument("--jobs", type=int, default=None,
                   help="notebooks run at once, each with cpu_count/jobs math threads (default: 2 on 2+ cores, else 1)")


def main(args) -> int:
    preset = preset_name(args.preset)
    try:
        run_all(preset, only=args.only, out_dir=Path(args.out) if args.out else None,
                html=not args.no_html, timeout=args.timeout, jobs=args.jobs, solutions=args.solutions)
    except NotebookFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0
