"""The package's shape: modules and functions stay small enough to read, and no module outside the
task modules branches on a task's name."""

import ast
from pathlib import Path

import pytest

from bikc_lite.aloha import task_names

PACKAGE = Path(__file__).resolve().parents[1] / "bikc_lite"
MODULES = sorted(PACKAGE.rglob("*.py"))
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 450, 80


def test_no_module_or_function_is_too_long():
    long_modules = [f"{p.relative_to(PACKAGE)} ({n} lines)" for p in MODULES
                    if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    long_functions = []
    for p in MODULES:
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_functions.append(f"{p.relative_to(PACKAGE)}:{node.name} ({n} lines)")
    assert not long_modules and not long_functions, (long_modules, long_functions)


def _task_name_comparisons(tree: ast.AST) -> list[int]:
    """Lines of ``x == 'insertion'``, ``x != 'conveyor'``, ``x in ('transfer_cube', ...)`` and the like."""
    names = set(task_names())
    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            consts = [c for c in [node.left, *node.comparators] if isinstance(c, ast.Constant)]
            consts += [e for c in node.comparators if isinstance(c, (ast.Tuple, ast.List, ast.Set)) for e in c.elts
                       if isinstance(e, ast.Constant)]
            if any(c.value in names for c in consts):
                hits.append(node.lineno)
    return hits


def test_only_the_task_modules_test_a_task_name():
    outside = {str(p.relative_to(PACKAGE)): lines for p in MODULES
               if "tasks" not in p.relative_to(PACKAGE).parts[:1]
               and (lines := _task_name_comparisons(ast.parse(p.read_text())))}
    assert not outside, outside


def test_the_comparison_finder_finds_what_it_looks_for():
    """The check above can fail: it sees each form of a task-name branch."""
    for src in ('if task == "insertion": pass', 'x = name != "conveyor"', 'ok = t in ("transfer_cube", "x")'):
        assert _task_name_comparisons(ast.parse(src)) == [1], src
    assert _task_name_comparisons(ast.parse('task = "insertion"')) == []


@pytest.mark.parametrize("name", task_names())
def test_each_task_lives_in_its_own_module(name):
    from bikc_lite.aloha import task_spec

    assert type(task_spec(name)).__module__ == f"bikc_lite.tasks.{name}"
