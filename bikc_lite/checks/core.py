"""Exercise checkers for the notebooks.

Usage in a notebook (ARENA style)::

    def scalings(sigma, sigma_data=0.5, sigma_min=0.002):
        raise NotImplementedError   # the learner fills this in

    scalings = checks.check_scalings(scalings)

A checker calls the learner's function and the reference on fixed cases and

- prints ``PASS`` when every case matches;
- prints a readable difference (the case, expected, got, the largest deviation) when one
  does not, and hands back the reference so the rest of the notebook stays correct;
- prints a banner and hands back the reference when the stub still raises
  ``NotImplementedError``, so an unsolved notebook runs top to bottom.

The function handed back carries ``.check`` (a :class:`CheckResult`). Set
``BIKC_LITE_STRICT_CHECKS=1`` (or pass ``strict=True``) to raise instead of falling back,
e.g. when grading.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch


@dataclass
class CheckResult:
    """Outcome of one checker call."""

    name: str
    """The exercise name."""
    status: str
    """'pass', 'fail' or 'unsolved'."""
    message: str
    """What was printed."""

    @property
    def passed(self) -> bool:
        return self.status == "pass"


class CheckFailed(AssertionError):
    """Raised instead of falling back in strict mode."""


def _banner(lines: Sequence[str]) -> str:
    width = max(len(s) for s in lines) + 2
    bar = "=" * width
    return "\n".join([bar, *[f" {s}" for s in lines], bar])


def _to_numpy(v):
    if isinstance(v, torch.Tensor):
        return v.detach().cpu().double().numpy()
    if isinstance(v, np.ndarray):
        return v.astype(np.float64) if v.dtype != object else v
    return v


def compare(expected, got, atol: float, rtol: float, path: str = "output") -> str | None:
    """Return None when ``got`` matches ``expected`` (recursively), else a readable reason."""
    if isinstance(expected, (tuple, list)):
        if not isinstance(got, (tuple, list)) or len(got) != len(expected):
            return f"{path}: expected a sequence of {len(expected)} items, got {type(got).__name__}" + (
                f" of {len(got)}" if isinstance(got, (tuple, list)) else "")
        for i, (e, g) in enumerate(zip(expected, got)):
            why = compare(e, g, atol, rtol, f"{path}[{i}]")
            if why:
                return why
        return None
    if isinstance(expected, dict):
        if not isinstance(got, dict) or set(got) != set(expected):
            return f"{path}: expected a dict with keys {sorted(expected)}, got {got!r:.200}"
        for key in expected:
            why = compare(expected[key], got[key], atol, rtol, f"{path}[{key!r}]")
            if why:
                return why
        return None
    e, g = _to_numpy(expected), _to_numpy(got)
    if isinstance(e, np.ndarray) or isinstance(g, np.ndarray):
        if g is None or not hasattr(g, "shape") and not isinstance(g, (int, float)):
            return f"{path}: expected an array of shape {np.shape(e)}, got {type(got).__name__}"
        e, g = np.asarray(e, dtype=np.float64), np.asarray(g, dtype=np.float64)
        if e.shape != g.shape:
            return f"{path}: expected shape {e.shape}, got shape {g.shape}"
        if not np.allclose(g, e, atol=atol, rtol=rtol, equal_nan=True):
            dev = np.abs(g - e)
            i = np.unravel_index(np.nanargmax(dev), dev.shape) if dev.size else ()
            return (f"{path}: values differ; largest deviation {dev[i]:.3g} at index {tuple(int(j) for j in i)} "
                    f"(expected {e[i]:.6g}, got {g[i]:.6g})\n   expected: {np.array2string(e, precision=5, threshold=12)}"
                    f"\n   got:      {np.array2string(g, precision=5, threshold=12)}")
        return None
    if isinstance(e, bool) or isinstance(g, bool):
        return None if e == g else f"{path}: expected {e!r}, got {g!r}"
    if isinstance(e, (int, float)):
        if not isinstance(g, (int, float, np.floating, np.integer)):
            return f"{path}: expected a number, got {type(got).__name__}"
        if isinstance(e, int) and isinstance(g, (int, np.integer)) and not isinstance(e, bool):
            return None if int(g) == e else f"{path}: expected {e}, got {int(g)}"
        return None if math.isclose(float(g), float(e), rel_tol=rtol, abs_tol=atol) else \
            f"{path}: expected {float(e):.6g}, got {float(g):.6g}"
    return None if e == g else f"{path}: expected {e!r}, got {g!r}"


def _describe(args, kwargs, limit: int = 110) -> str:
    """A short description of a case's inputs: small tensors to 4 significant digits, others by shape."""
    def short(v):
        if isinstance(v, torch.Tensor):
            return f"tensor{tuple(v.shape)}" if v.numel() > 6 else f"tensor({[float(f'{x:.4g}') for x in v.flatten().tolist()]})"
        if isinstance(v, np.ndarray):
            return f"array{v.shape}"
        if isinstance(v, float):
            return f"{v:.4g}"
        text = repr(v)
        return text if len(text) <= 40 else type(v).__name__
    parts = [short(a) for a in args] + [f"{k}={short(v)}" for k, v in kwargs.items()]
    out = ", ".join(parts)
    return out if len(out) <= limit else out[: limit - 3] + "..."


Hint = tuple[Callable[..., bool], object]
"""A targeted hint: ``(applies(args, kwargs, expected, got_or_exception) -> bool, message)``; the
message is a string or a function of the same four arguments returning one."""


def _hints(hints: Sequence[Hint], args, kwargs, expected, got) -> list[str]:
    out = []
    for applies, text in hints or ():
        try:
            if applies(args, kwargs, expected, got):
                import textwrap

                msg = text(args, kwargs, expected, got) if callable(text) else text
                out += textwrap.wrap(f"Hint: {msg}", 110, subsequent_indent="      ")
        except Exception:  # a hint must never hide the real message
            pass
    return out


def raised(*fragments: str) -> Callable[..., bool]:
    """A hint test: the learner's function raised an exception whose text contains one of ``fragments``."""
    return lambda a, k, e, got: isinstance(got, BaseException) and any(f in str(got) for f in fragments)


def returned() -> Callable[..., bool]:
    """A hint test: the learner's function returned (a wrong value) rather than raising."""
    return lambda a, k, e, got: not isinstance(got, BaseException)


def run_check(name: str, user_fn: Callable, reference: Callable, cases: Sequence[tuple[tuple, dict]],
              *, atol: float = 1e-6, rtol: float = 1e-5, strict: bool | None = None,
              hints: Sequence[Hint] = ()) -> Callable:
    """Compare ``user_fn`` with ``reference`` on ``cases`` = [(args, kwargs), ...].

    Returns the function to use from here on (the learner's on a pass, the reference
    otherwise), with ``.check`` set to the :class:`CheckResult`. On a failure, every
    :data:`Hint` whose test holds for the failing case (with the learner's output, or the
    exception it raised) adds its message to the banner.
    """
    if strict is None:
        strict = os.environ.get("BIKC_LITE_STRICT_CHECKS", "") not in ("", "0")
    status, message = "pass", ""
    for args, kwargs in cases:
        try:
            got = user_fn(*args, **kwargs)
        except NotImplementedError:
            status = "unsolved"
            message = _banner([f"{name}: not solved yet (the stub raises NotImplementedError).",
                               "Using the REFERENCE solution so the notebook keeps running."])
            break
        except Exception as exc:  # the learner's code crashed: say how, fall back
            status = "fail"
            message = _banner([f"{name}: FAILED, your function raised {type(exc).__name__}: {str(exc)[:160]}",
                               f"  on input ({_describe(args, kwargs)})",
                               *_hints(hints, args, kwargs, None, exc),
                               "Using the REFERENCE solution from here on."])
            break
        expected = reference(*args, **kwargs)
        why = compare(expected, got, atol, rtol)
        if why:
            status = "fail"
            message = _banner([f"{name}: FAILED on input ({_describe(args, kwargs)})",
                               *[line if len(line) <= 160 else line[:157] + "..." for line in why.splitlines()],
                               *_hints(hints, args, kwargs, expected, got),
                               "Using the REFERENCE solution from here on."])
            break
    if status == "pass":
        message = f"PASS {name}: {len(cases)} cases match the reference."
    print(message)
    RESULTS[name] = CheckResult(name, status, message)
    if strict and status != "pass":
        raise CheckFailed(message)
    chosen = user_fn if status == "pass" else reference

    @functools.wraps(chosen)
    def wrapper(*a, **k):
        return chosen(*a, **k)

    wrapper.check = CheckResult(name, status, message)
    return wrapper


RESULTS: dict[str, CheckResult] = {}
"""The latest result of every exercise checked in this Python session, by name (see :func:`summary`)."""


def summary(names: Sequence[str] | None = None) -> dict[str, str]:
    """Print and return ``{exercise: 'pass' | 'fail' | 'unsolved' | 'not run'}`` for ``names``
    (default: every exercise checked so far in this session), latest attempt of each."""
    names = list(RESULTS) if names is None else list(names)
    got = {n: RESULTS[n].status if n in RESULTS else "not run" for n in names}
    mark = {"pass": "PASS", "fail": "FAILED (the reference is used)", "unsolved": "not solved yet (the reference is used)",
            "not run": "not run"}
    done = sum(v == "pass" for v in got.values())
    lines = [f"exercises: {done}/{len(got)} passed"] + [f"  {n:24s} {mark[v]}" for n, v in got.items()]
    print("\n".join(lines))
    return got


def adapted_check(name: str, fn: Callable, reference: Callable, inputs: dict, *, atol: float = 1e-6,
                  rtol: float = 1e-5, output=None, **kw) -> Callable:
    """Run :func:`~bikc_lite.checks.core.run_check` on named cases, keep the exercise's signature.

    ``inputs``: {case label: (args, kwargs)} passed to ``fn`` and ``reference``; the label
    is what a failure message shows (not the model's long repr). ``output`` maps a result
    to what is compared (default: as is). The cases run under ``torch.no_grad()``; the
    function handed back is the one given, untouched.
    """
    conv = output or (lambda r: r)

    def adapt(f):
        def run(label):
            with torch.no_grad():
                return conv(f(*inputs[label][0], **inputs[label][1]))
        return run

    return graded_check(name, fn, reference, adapt, list(inputs), atol=atol, rtol=rtol, **kw)


def graded_check(name: str, fn: Callable, reference: Callable, run: Callable, labels: Sequence[str], *,
                 atol: float = 1e-6, rtol: float = 1e-5, expected=None, **kw) -> Callable:
    """:func:`run_check` on labelled cases where ``run(f)(label)`` gives what is compared; hands back
    ``fn`` itself on a pass (else ``reference``), untouched, with ``.check`` set. ``expected``: what
    ``run`` is given for the expected values instead of ``reference`` (e.g. a marker for the library's
    own object, when the fallback is a separate implementation)."""
    res = run_check(name, run(fn), run(reference if expected is None else expected),
                    [((label,), {}) for label in labels], atol=atol, rtol=rtol, **kw)
    chosen = fn if res.check.passed else reference

    @functools.wraps(chosen)
    def wrapper(*a, **k):
        return chosen(*a, **k)

    wrapper.check = res.check
    return wrapper
