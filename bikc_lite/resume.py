"""Resume states of training runs: whether a ``resume_<name>.pt`` left in an output folder is this
run's (then :func:`bikc_lite.train.fit` continues from it exactly) or another run's (then it is refused
and kept, never deleted: hours of someone's training may be in it)."""

from __future__ import annotations

import copy
from pathlib import Path

import torch

from .config import preset_from_dict


def _with_new_defaults(fingerprint: dict) -> dict:
    """A stored fingerprint with its preset rebuilt by this version (:func:`preset_from_dict`): fields added
    since it was written take their defaults, so a run resumes after an upgrade that added a setting it
    does not use; a preset this version cannot read is compared as stored."""
    if not isinstance(fingerprint.get("preset"), dict):
        return fingerprint
    try:
        rebuilt = preset_from_dict(copy.deepcopy(fingerprint["preset"])).to_dict()
    except (TypeError, ValueError, KeyError):
        return fingerprint
    return {**fingerprint, "preset": rebuilt}


def read_resume(path: Path | None, steps: int, fingerprint: dict | None, name: str, device) -> dict | None:
    """A resume state written by :func:`fit` for this very run, or None when there is none.

    A state that cannot be read, or that another run left (other steps, or another fingerprint:
    preset, seed, policy, task, observation mode, demos, keypose settings), is never used and
    never removed: hours of someone's training may be in it. It raises FileExistsError naming
    the file, the step it reached and what differs; ``train --overwrite`` discards it.
    """
    if path is None or not path.is_file():
        return None
    way_out = ("rerun with that run's settings to resume it, pass --overwrite to discard it, "
               "or choose another output folder")
    try:
        state = torch.load(path, map_location=device, weights_only=True)  # plain types and tensors only: a crafted file cannot run code
    except Exception as exc:  # a truncated or foreign file: never trust it
        raise FileExistsError(f"{path} cannot be read as the {name}'s resume state ({exc}); it is kept: "
                              f"{way_out}") from None
    why = []
    if state.get("steps") != steps:
        why.append(f"it was for {state.get('steps')} steps, this run has {steps}")
    theirs = _with_new_defaults(state.get("fingerprint") or {})
    if fingerprint is not None and theirs != fingerprint:
        keys = sorted(k for k in set(fingerprint) | set(theirs) if theirs.get(k) != fingerprint.get(k))
        why.append(f"it differs in {', '.join(keys)}")
    if why:
        reached = "finished" if state.get("done") else f"at step {state.get('step')} of {state.get('steps')}"
        raise FileExistsError(f"{path} is the {name}'s resume state of another run ({reached}; {'; '.join(why)}); "
                              f"it is kept: {way_out}")
    return state
