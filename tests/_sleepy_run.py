"""Run two sleeping notebooks two at a time (the Ctrl-C test of run_notebooks drives this in a subprocess)."""
import sys
from pathlib import Path

import nbformat

from bikc_lite import run_notebooks

if __name__ == "__main__":  # the spawned workers import this file again
    folder = Path(sys.argv[1])
    paths = []
    for i in (1, 2):
        nb = nbformat.v4.new_notebook()
        nb.cells = [nbformat.v4.new_code_cell("print('started', flush=True)\nimport time\ntime.sleep(300)")]
        p = folder / f"0{i}_sleepy.ipynb"
        nbformat.write(nb, p)
        paths.append(p)
    run_notebooks.notebook_paths = lambda folder=None: paths
    try:
        run_notebooks.run_all("smoke", out_dir=folder / "out", html=False, jobs=2)
    except KeyboardInterrupt:
        sys.exit(130)
