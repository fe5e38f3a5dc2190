"""Shared by the bench scripts: a temporary git worktree of a baseline commit, and running
``python -m bikc_lite ...`` with the code of a given checkout at a given thread count."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def baseline_worktree(commit: str):
    """Yield ``(baseline checkout, scratch folder)``; both are removed afterwards."""
    work = Path(tempfile.mkdtemp(prefix="bikc_bench_"))
    base = work / "baseline"
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), commit],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        yield base, work
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        shutil.rmtree(work, ignore_errors=True)


def run(cmd: list[str], cwd: Path, threads: int) -> float:
    """Run ``python -m bikc_lite ...`` in ``cwd`` (whose bikc_lite it imports); return the wall seconds."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
               MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(cwd))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "bikc_lite", *cmd], cwd=cwd, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"failed in {cwd}: python -m bikc_lite {' '.join(cmd)}\n{proc.stdout[-3000:]}")
    return seconds
