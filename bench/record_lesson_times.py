"""Write the times of a measured notebook run into each notebook's metadata, where the runner reads
the order to start them in (longest first; ``bikc_lite.run_notebooks.start_order``).

    python bench/record_lesson_times.py data/build/notebooks/lesson/times.json

Only the ``bikc_lite_seconds`` entry of the run's preset changes; cells and outputs are untouched
(the notebooks stay without outputs). Refuses a times.json that misses a notebook or ran one at a time.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bikc_lite.run_notebooks import SECONDS_KEY, notebook_paths  # noqa: E402


def record(times_path: Path, folder: Path | None = None) -> dict:
    """Write the times into the notebooks of ``folder`` (default the project's ``notebooks/``); return them."""
    import nbformat

    times = json.loads(Path(times_path).read_text())
    preset, seconds = times.get("preset"), times.get("notebooks") or {}
    if not preset:
        raise ValueError(f"{times_path}: no 'preset' (expected the times.json the notebooks command writes)")
    if times.get("jobs", 1) < 2:
        raise ValueError(f"{times_path}: the notebooks ran one at a time; record a run with --jobs 2 or more, "
                         f"whose times are those the runner schedules")
    paths = notebook_paths(Path(folder) if folder else ROOT / "notebooks")
    missing = [p.name for p in paths if p.name not in seconds]
    if missing:
        raise ValueError(f"{times_path} has no time for {', '.join(missing)}: record a run of every notebook")
    for p in paths:
        nb = nbformat.read(p, as_version=4)
        nb.metadata.setdefault(SECONDS_KEY, {})[preset] = round(float(seconds[p.name]))
        nbformat.write(nb, p)
    return {p.name: round(float(seconds[p.name])) for p in paths}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("times", type=Path, help="times.json of a `python -m bikc_lite notebooks` run")
    got = record(p.parse_args(argv).times)
    print("\n".join(f"{name}: {s} s" for name, s in got.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
