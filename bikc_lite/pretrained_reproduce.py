"""``pretrained reproduce``: retrain a shipped policy from its manifest entry, its demos regenerated first
(re-exported by :mod:`bikc_lite.pretrained`)."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

from .pretrained import _command_matches, entry, entry_problems, policy_dir
from .utils import file_digests


def reproduce(task: str, kind: str, out: Path, *, root: Path | None = None, demos: Path | None = None,
              order: str | None = None) -> int:
    """Run the manifest's command for one shipped policy into ``out``, generating its demos first.

    The demos are regenerated with the entry's ``demos`` command (into ``out/demos`` unless
    ``demos`` is given) and compared with the recorded sha256; the policy is trained into
    ``out/policy`` (an entry with a ``predictor_command``: its generator into ``out/generator``, then the
    predictor beside it into ``out/policy``). Returns the train command's exit status. ``order`` picks a policy trained on
    one-arm-first demos (:func:`folder_name`).
    """
    e = entry(task, kind, root, order)
    refused = entry_problems(e, root)
    if not refused:
        rep_path = policy_dir(task, kind, root, order) / "train.json"
        if rep_path.is_file():
            rep = json.loads(rep_path.read_text())
            if not _command_matches(e, rep):
                refused = [f"the manifest's command for {task}/{kind} is not the train command its train.json "
                           f"records (edited?): {e['command']!r}"]
    if refused:
        raise ValueError("; ".join(refused) + "; run `pretrained verify`")
    out = Path(out)
    if (out / "policy" / "policy.pt").exists():
        raise FileExistsError(f"{out} already holds a trained policy ({out / 'policy'}); choose another --out")
    given = demos is not None
    demos = Path(demos) if given else out / "demos"
    want = e["demos"].get("sha256")
    state = demo_folder_state(demos, e)
    if state == "partial" and given:
        raise ValueError(f"--demos {demos} holds an incomplete demo set (no summary.json, or fewer episodes than "
                         f"the manifest's {len(want or {}) or 'recorded'}): regenerate it, or leave --demos out")
    if state != "complete":
        cmd = _argv(e["demos"]["command"], demos=demos) + (["--overwrite"] if state == "partial" else [])
        if state == "partial":  # an interrupted reproduce left it: this command's own folder, regenerated
            print(f"{demos} holds an incomplete demo set (an interrupted run?); regenerating it", flush=True)
        print("$", shlex.join(cmd), flush=True)
        rc = subprocess.call([sys.executable, "-m", "bikc_lite", *cmd[3:]])
        if rc:
            return rc
    if want:
        got = file_digests(sorted(demos.glob("*.hdf5")))
        if got != want:
            diff = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
            print(f"warning: {len(diff)} demo files differ from the ones the shipped policy learned from "
                  f"(first: {diff[:3]}); the retrained weights will differ too", flush=True)
    pred = e.get("predictor_command")
    cmd = _argv(e["command"], demos=demos, out=out / ("generator" if pred else "policy"))
    print("$", shlex.join(cmd), flush=True)
    rc = subprocess.call([sys.executable, "-m", "bikc_lite", *cmd[3:]])
    if rc or not pred:
        return rc
    # a predictor trained on its own beside that generator (train --predictor-only)
    cmd = _argv(pred, demos=demos, generator=out / "generator", out=out / "policy")
    print("$", shlex.join(cmd), flush=True)
    return subprocess.call([sys.executable, "-m", "bikc_lite", *cmd[3:]])


def _argv(template: str, **paths) -> list[str]:
    """A manifest command as an argument list: split first, then each ``{name}`` filled in, so a path
    with spaces or quotes stays one argument."""
    return [tok.format(**{k: str(v) for k, v in paths.items()}) for tok in shlex.split(template)]


def demo_folder_state(folder: Path, e: dict) -> str:
    """'missing' (no episodes), 'complete' (a summary.json and as many episodes as the manifest's
    seeds say) or 'partial' (anything else: an interrupted recording)."""
    eps = list(Path(folder).glob("episode_*.hdf5"))
    if not eps:
        return "missing"
    first, last = e["demos"].get("seeds", [0, -1])
    if not (Path(folder) / "summary.json").is_file() or len(eps) != last - first + 1:
        return "partial"
    return "complete"
