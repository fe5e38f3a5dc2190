"""Success on the conveyor against belt speed and delay, for several policies (docs/results.md,
"The conveyor frontier").

    python bench/conveyor_frontier.py --out data/runs/frontier \
        --policy bikc=data/pretrained/conveyor/bikc --policy dp=data/pretrained/conveyor/dp \
        [--speeds 0.074 0.25] [--executions paused async_paper ...] [--episodes 50] [--seed 1000] [--jobs 2] \
        [--summary docs/conveyor_frontier.json [--figure docs/conveyor_frontier.png]]

Every cell is one ``python -m bikc_lite eval`` command (printed as it starts), written to
``OUT/<policy>_<speed>_<execution>.json`` and skipped when that file exists, so an interrupted run
resumes and any cell can be rerun by hand. The executions of each policy at each belt speed:

- ``paused``: the simulation waits for every inference (the paper's simulated setting);
- ``async_paper`` / ``blocking_paper``: real time at the paper's Table 2 latency of the kind;
- ``async_measured`` / ``blocking_measured``: real time at each call's wall time on this machine;
- ``async_dN``: asynchronous with an injected delay of N control steps (latency 20 N ms);
- ``blocking_dN``: the blocking loop with N steps per inference.

``--executions`` runs only the named ones (default: all).

A policy given as ``NAME@SPEED=DIR`` is evaluated only at that belt speed (e.g. the policies
trained at 74 mm/s at 0.074 only); ``NAME=DIR`` at every ``--speeds``. ``--summary`` writes one
JSON with the success and Wilson interval of every cell in OUT (what the docs table and notebook 07 read).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASYNC_DELAYS = (4, 8, 12)
BLOCKING_DELAYS = (2, 5)


def executions() -> list[tuple[str, list[str]]]:
    """(label, eval flags) of every execution of one cell row."""
    rows = [("paused", []), ("async_paper", ["--realtime", "--latency", "paper"]),
            ("blocking_paper", ["--realtime", "--blocking", "--latency", "paper"]),
            ("async_measured", ["--realtime", "--latency", "measured"]),
            ("blocking_measured", ["--realtime", "--blocking", "--latency", "measured"])]
    rows += [(f"async_d{d}", ["--realtime", "--latency", str(20 * d)]) for d in ASYNC_DELAYS]
    rows += [(f"blocking_d{d}", ["--realtime", "--blocking", "--latency", str(20 * d)]) for d in BLOCKING_DELAYS]
    return rows


def parse_policy(text: str) -> tuple[str, float | None, str]:
    """``NAME=DIR`` or ``NAME@SPEED=DIR`` -> (name, speed or None, dir)."""
    name, sep, folder = text.partition("=")
    if not sep or not name or not folder:
        raise SystemExit(f"--policy wants NAME=DIR or NAME@SPEED=DIR, got {text!r}")
    name, _, speed = name.partition("@")
    if not Path(folder, "policy.pt").is_file():
        raise SystemExit(f"--policy {text}: {folder} holds no policy.pt (a folder written by `train`)")
    return name, (float(speed) if speed else None), folder


def cells(policies, speeds, episodes, seed, out: Path, chosen=None) -> list[tuple[Path, list[str]]]:
    """(result file, eval argv) of every cell, in the order they run (the executions in ``chosen``, default all)."""
    todo = []
    rows = [(label, flags) for label, flags in executions() if chosen is None or label in chosen]
    for name, only, folder in policies:
        for speed in ([only] if only is not None else speeds):
            for label, flags in rows:
                path = out / f"{name}_{speed:.3f}_{label}.json"
                argv = ["eval", "--task", "conveyor", "--checkpoint", folder, "--episodes", str(episodes),
                        "--seed", str(seed), "--belt-speed", str(speed), "--json", str(path), "--no-progress", *flags]
                todo.append((path, argv))
    return todo


def run_cell(path: Path, argv: list[str]) -> float:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    print("python -m bikc_lite " + " ".join(argv), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "bikc_lite", *argv], cwd=ROOT, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if proc.returncode:
        raise SystemExit(f"failed: python -m bikc_lite {' '.join(argv)}\n{proc.stdout[-2000:]}")
    return time.perf_counter() - t0


def _relative(path: str) -> str:
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return path


def summary(out: Path) -> dict:
    """{policy: {speed: {execution: {"success", "low", "high", "episodes", "stages"}}}} of every cell in ``out``."""
    from bikc_lite.report import successes, wilson_interval

    table: dict = {}
    for path in sorted(out.glob("*_*_*.json")):
        r = json.loads(path.read_text())
        name, speed, label = path.stem.split("_", 2)
        k, n = successes(r)
        lo, hi = wilson_interval(k, n)
        rt = r.get("realtime") or {}
        table.setdefault(name, {}).setdefault(speed, {})[label] = {
            "success": k / n, "low": lo, "high": hi, "episodes": n, "seed": r["seed"],
            "stages": r["stage_success"], "delay_mean": (rt.get("delay_steps") or {}).get("mean"),
            "latency_ms": {q: (r.get("latency_ms") or {}).get(q) for q in ("p50", "p95", "max")},
            "checkpoint": _relative(r["checkpoint"])}
    return table


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--policy", action="append", required=True, metavar="NAME[@SPEED]=DIR")
    p.add_argument("--speeds", type=float, nargs="+", default=[0.25])
    p.add_argument("--executions", nargs="+", default=None, choices=[label for label, _ in executions()])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--jobs", type=int, default=1, help="cells run at once, one thread each")
    p.add_argument("--summary", type=Path, default=None)
    p.add_argument("--figure", type=Path, default=None, help="also draw the summary's figure to this PNG")
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    todo = cells([parse_policy(t) for t in a.policy], a.speeds, a.episodes, a.seed, a.out, a.executions)
    left = [(path, argv) for path, argv in todo if not path.exists()]
    print(f"{len(todo)} cells, {len(todo) - len(left)} done before, {len(left)} to run", flush=True)
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        list(pool.map(lambda c: run_cell(*c), left))
    table = summary(a.out)
    for name, by_speed in table.items():
        for speed, row in by_speed.items():
            print(f"{name:6s} {speed} m/s  " + "  ".join(f"{label} {100 * v['success']:.0f}%" for label, v in row.items()))
    if a.summary is not None:
        a.summary.write_text(json.dumps({"episodes": a.episodes, "seed": a.seed, "async_delays": ASYNC_DELAYS,
                                         "blocking_delays": BLOCKING_DELAYS, "policies": table}, indent=1) + "\n")
        print(f"wrote {a.summary}")
        from bikc_lite import frontier

        print("\nthe table of docs/results.md (The conveyor frontier):\n" + frontier.markdown_table(frontier.load(a.summary)))
        if a.figure is not None:
            fig = frontier.plot_frontier(frontier.load(a.summary))
            fig.savefig(a.figure, dpi=110, bbox_inches="tight")
            print(f"wrote {a.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
