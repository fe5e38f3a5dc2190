"""Which demo files a shipped policy's manifest entry records: recordings compared without what was added later.

The manifest (:mod:`bikc_lite.pretrained`) records each demo file's sha256 as the ``demos`` command
writes it. Files annotated afterwards (``/extra``, e.g. keyposes stored by ``keyposes``) hold the same
recording in other bytes; :func:`shipped_demos` refuses them and checks a regenerated folder against
them with :func:`recorded_differences`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .data import _EXTRA_ROOT, _decode_attr, _open


def has_added(path) -> bool:
    """Whether the episode file holds an ``/extra`` group (data added after recording, even if emptied)."""
    with _open(Path(path)) as f:
        return _EXTRA_ROOT in f


def recorded_differences(a, b) -> list[str]:
    """How two episode files differ in what was recorded: every dataset and attribute outside
    ``/extra`` (where later additions such as stored keyposes live), compared exactly, one
    dataset at a time (NaN equals NaN). Empty when the recordings are the same, whatever each
    file stores under ``/extra``."""
    def names(f):
        found = {}

        def visit(name, obj):
            if name != _EXTRA_ROOT and not name.startswith(_EXTRA_ROOT + "/"):
                found[name] = hasattr(obj, "shape")
        f.visititems(visit)
        return found

    def attrs(obj):
        return {k: _decode_attr(v) for k, v in obj.attrs.items()}

    out = []
    with _open(Path(a)) as fa, _open(Path(b)) as fb:
        na, nb = names(fa), names(fb)
        out += [f"'/{k}' is only in {a if k in na else b}" for k in sorted(set(na) ^ set(nb))]
        if attrs(fa) != attrs(fb):
            out.append("the attributes of '/' differ")
        for k in sorted(set(na) & set(nb)):
            if na[k] != nb[k]:
                out.append(f"'/{k}' is a dataset in one file and a group in the other")
                continue
            if na[k]:
                x, y = fa[k][()], fb[k][()]
                nan = np.issubdtype(x.dtype, np.floating) and np.issubdtype(y.dtype, np.floating)
                if x.shape != y.shape or x.dtype != y.dtype or not np.array_equal(x, y, equal_nan=nan):
                    out.append(f"dataset '/{k}' differs")
            if attrs(fa[k]) != attrs(fb[k]):
                out.append(f"the attributes of '/{k}' differ")
    return out


def shipped_demos(trained: Path, given: Path | None = None) -> Path:
    """The demo folder whose sha256 a manifest entry records for a run trained on ``trained``.

    The manifest records the files as the entry's ``demos`` command writes them, so a folder
    whose files hold anything added later (``/extra``, e.g. keyposes stored by ``keyposes``) is
    refused: its bytes are not what that command regenerates. ``given``, the folder as the demos
    command regenerates it, is used instead after checking that it holds the same episode files,
    the same ``summary.json`` (task, order, seeds) and, file by file, the same recorded arrays
    and attributes as the one trained on (:func:`recorded_differences`).
    """
    use = given if given is not None else trained
    if not use.is_dir():
        if given is not None:
            raise FileNotFoundError(f"--demos {given} is not a folder of episode files")
        return use  # the run's demos are gone: the entry records no sha256 (as before)
    files = sorted(use.glob("*.hdf5"))
    added = [p.name for p in files if has_added(p)]
    if added:
        raise ValueError(
            f"{use} holds data added after recording in {len(added)} of its {len(files)} episode files "
            f"(/{_EXTRA_ROOT}, e.g. keyposes stored by `keyposes`; first {added[0]}), so their sha256 is not what "
            f"the demos command regenerates; regenerate the folder with the demos command and pass it as --demos")
    if given is not None and given.resolve() != trained.resolve():
        if not trained.is_dir():
            raise FileNotFoundError(f"the run trained on {trained}, which is gone, so --demos {given} cannot be "
                                    f"checked against it")
        names = sorted(p.name for p in trained.glob("*.hdf5"))
        only = sorted(set(names) ^ {p.name for p in files})
        if only:
            where = trained if only[0] in names else given
            raise ValueError(f"--demos {given} holds other episode files than the {trained} the run trained on "
                             f"({len(files)} against {len(names)}; {only[0]} is only in {where})")
        summaries = [{k: v for k, v in json.loads((d / "summary.json").read_text()).items() if k != "seconds"}
                     if (d / "summary.json").is_file() else None for d in (trained, given)]   # all but the wall time
        if summaries[0] != summaries[1]:
            keys = sorted(k for k in set(summaries[0] or {}) | set(summaries[1] or {})
                          if (summaries[0] or {}).get(k) != (summaries[1] or {}).get(k))
            raise ValueError(f"--demos {given}: its summary.json is not the one of {trained} the run trained on "
                             f"(it names the task, order and seeds the entry records; differs in "
                             f"{', '.join(keys) if summaries[0] and summaries[1] else 'being missing from one'})")
        for name in names:
            diff = recorded_differences(trained / name, given / name)
            if diff:
                raise ValueError(f"--demos {given}: {name} is not the recording the run trained on "
                                 f"({trained / name}): {'; '.join(diff[:3])}")
    return use
