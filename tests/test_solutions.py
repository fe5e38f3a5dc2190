"""Every solution shown in a notebook's collapsible <details> block passes that exercise's checker."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bikc_lite import checks
from bikc_lite import consistency as cm

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def _solutions_and_checkers():
    out = []
    for path in NOTEBOOKS:
        cells = json.loads(path.read_text())["cells"]
        code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
        # `name = checks.check_x(name...)`: which checker each exercise function goes through
        checker_of = {m.group(1): m.group(2) for m in re.finditer(r"^(\w+) = checks\.(check_\w+)\(\1\b", code, re.M)}
        earlier = []  # a later solution may call an earlier one (04: predictor_forward uses memory_tokens)
        for c in cells:
            if c["cell_type"] != "markdown":
                continue
            for m in re.finditer(r"<details>.*?```python\n(.*?)```.*?</details>", "".join(c["source"]), re.S):
                name = re.search(r"^def (\w+)", m.group(1), re.M).group(1)
                out.append(pytest.param("\n\n".join(earlier + [m.group(1)]), name, checker_of.get(name),
                                        id=f"{path.name[:2]}-{name}"))
                earlier.append(m.group(1))
    return out


CASES = _solutions_and_checkers()


def test_every_exercise_has_a_solution():
    # one <details> solution per checked exercise, 16 in all at the time of writing
    assert len(CASES) >= 16 and all(p.values[2] for p in CASES), [p.id for p in CASES if not p.values[2]]


@pytest.mark.parametrize("source,name,checker", CASES)
def test_solution_passes_its_checker(source, name, checker, capsys):
    ns = {"np": np, "torch": torch, "F": F, "math": math, "cm": cm, **vars(cm)}
    exec(compile(source, f"<solution {name}>", "exec"), ns)
    result = getattr(checks, checker)(ns[name], strict=True)  # raises CheckFailed unless every case passes
    assert result.check.status == "pass"
    assert "PASS" in capsys.readouterr().out
