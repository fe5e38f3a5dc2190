"""Every lesson notebook is stored without outputs and runs top to bottom in the smoke preset."""

import json

import pytest

from bikc_lite.run_notebooks import NotebookFailed, execute_notebook, notebook_paths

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


def test_a_failing_cell_is_named(tmp_path):
    import nbformat
    from nbformat.v4 import new_code_cell, new_notebook

    nb = new_notebook(cells=[new_code_cell("x = 1"), new_code_cell("raise RuntimeError('boom here')")])
    p = tmp_path / "99_broken.ipynb"
    nbformat.write(nb, p)
    with pytest.raises(NotebookFailed, match=r"(?s)99_broken.ipynb: cell 1 failed.*boom here"):
        execute_notebook(p, "smoke", timeout=60)


def test_interactive_plot_draws_once_when_unattended(monkeypatch):
    import ipywidgets as widgets

    from bikc_lite import viz

    calls = []
    monkeypatch.setenv(viz.HEADLESS_ENV, "1")
    out = viz.interactive_plot(lambda a, b: calls.append((a, b)),
                               {"a": widgets.IntSlider(value=3), "b": widgets.FloatSlider(value=0.5)})
    assert out is None and calls == [(3, 0.5)]
