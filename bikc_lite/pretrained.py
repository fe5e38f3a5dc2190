"""Policies this project trained itself and ships in ``data/pretrained``, with their manifest.

Layout: ``data/pretrained/<task>/<policy>/`` (``<task>_order_<order>/<policy>/`` for a policy
trained on one-arm-first Insertion demos, ``demos --order``) holds ``policy.pt`` (the weights as trained, float32;
``add --half`` stores float16), ``policy.json`` (how to rebuild the policy), ``train.json`` (the training report)
and ``eval.json`` (the closed-loop evaluation of exactly these files on seeds 1000-1049).
``data/pretrained/MANIFEST.json`` lists, for each policy, the command that trained it, the
commit, the demos it learned from, steps, train time and machine, the sha256 of every file
and the headline results.

The command line is :mod:`bikc_lite.pretrained_cli` (``list``, ``verify``, ``reproduce``, ``add``).
``add`` replaces a shipped policy in place (its folder is rewritten, never copied aside) and
evaluates the shipped copy itself, so the results in the manifest are those of
the files a user loads.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import shutil
from pathlib import Path

from .aloha import check_choice, task_spec
from .demo_identity import shipped_demos
from .utils import file_digests, write_json
from .weights import STORAGE, half_precision_copy, int8_copy  # noqa: F401  (re-exported)

ROOT = Path(__file__).resolve().parents[1] / "data" / "pretrained"
"""Where the shipped policies live: the repository's ``data/pretrained`` (not ``$BIKC_LITE_DATA``)."""
MANIFEST_NAME = "MANIFEST.json"
FILES = ("policy.pt", "policy.json", "train.json", "eval.json")
"""The files of one shipped policy, all hashed in the manifest."""
FORMAT = 1
MAX_TOTAL_BYTES = 40_000_000
"""The shipped weights and reports together stay under 40 MB."""


def manifest_path(root: Path | None = None) -> Path:
    return Path(root or ROOT) / MANIFEST_NAME


def read_manifest(root: Path | None = None) -> dict:
    """The manifest as a dict ``{"format": 1, "policies": [entry, ...]}``; an empty one when there is none."""
    path = manifest_path(root)
    if not path.is_file():
        return {"format": FORMAT, "policies": []}
    try:
        m = json.loads(path.read_text())
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT or not isinstance(m.get("policies"), list):
        found = f"format {m.get('format')!r} and keys {sorted(m)}" if isinstance(m, dict) else type(m).__name__
        raise ValueError(f"{path}: expected {{'format': {FORMAT}, 'policies': [...]}}, found {found}")
    need = ("task", "policy", "obs", "seed", "preset", "command", "demos", "steps", "train_seconds", "weights",
            "results", "sha256")
    for i, e in enumerate(m["policies"]):
        missing = [k for k in need if not isinstance(e, dict) or k not in e]
        if missing:
            raise ValueError(f"{path}: entry {i} ({e.get('task') if isinstance(e, dict) else repr(e)}/"
                             f"{e.get('policy') if isinstance(e, dict) else ''}) has no {', '.join(missing)}; "
                             f"the manifest was edited by hand: restore it with git")
    return m


SHIPPED_ORDERS = (None, "A", "B", "both")
"""The demo orders a shipped policy's folder may name (``demos --order``; None: the task's own schedule)."""


def folder_name(task: str, order: str | None = None) -> str:
    """``<task>``, or ``<task>_order_<order>`` for a policy trained on one-arm-first demos
    (``demos --order``, :mod:`bikc_lite.sim.demos`). Any other order is refused: the name becomes a path."""
    if order not in SHIPPED_ORDERS:
        raise ValueError(f"demo order {order!r} (a demos summary.json's 'order') is not one of A, B, both (or none); "
                         f"a shipped policy's folder is named after it, so nothing else is accepted")
    return task if order is None else f"{task}_order_{order}"


def policy_dir(task: str, kind: str, root: Path | None = None, order: str | None = None) -> Path:
    """``data/pretrained/<task>/<kind>`` (``<task>_order_<order>`` with ``order``)."""
    return Path(root or ROOT) / folder_name(task, order) / kind


def _key(e: dict) -> tuple:
    return e.get("task"), e.get("policy"), e.get("order")


def _name(key: tuple) -> str:
    return f"{folder_name(key[0], key[2])}/{key[1]}"


def entry(task: str, kind: str, root: Path | None = None, order: str | None = None) -> dict:
    """The manifest entry of one shipped policy; a ValueError lists what is shipped when it is not."""
    m = read_manifest(root)
    for e in m["policies"]:
        if _key(e) == (task, kind, order):
            return e
    have = ", ".join(_name(_key(e)) for e in m["policies"]) or "none"
    what = f" trained on demos in order {order!r}" if order else ""
    raise ValueError(f"no shipped policy for task {task!r} and policy {kind!r}{what} in {manifest_path(root)}; "
                     f"shipped: {have}")


def available(root: Path | None = None, order: str | None = None) -> list[tuple[str, str]]:
    """``[(task, policy), ...]`` of the manifest's entries trained on demos of ``order`` (None: ACT's script)."""
    return [(e["task"], e["policy"]) for e in read_manifest(root)["policies"] if e.get("order") == order]


def shipped_belt_speed(task: str, root: Path | None = None) -> float | None:
    """The belt speed (m/s) the shipped policies of ``task`` were trained at: the entries' ``belt_speed``
    (the task's default for entries that record none). None for a task without a belt or with nothing
    shipped; a ValueError when the shipped policies of the task disagree."""
    default = task_spec(task).belt_speed
    if not default:
        return None
    speeds = {float(e.get("belt_speed", default)) for e in read_manifest(root)["policies"]
              if e["task"] == task and not e.get("order")}
    if len(speeds) > 1:
        raise ValueError(f"the shipped {task} policies were trained at different belt speeds {sorted(speeds)}")
    return speeds.pop() if speeds else None


def load(task: str, kind: str, *, root: Path | None = None, device: str | None = None, check: bool = True,
         order: str | None = None):
    """Load a shipped policy (its hashes checked first when ``check``); returns ``(policy, entry)``."""
    from .policies import load_policy

    e = entry(task, kind, root, order)
    folder = policy_dir(task, kind, root, order)
    if check:
        bad = _hash_problems(e, folder)
        if bad:
            raise ValueError(f"shipped policy {_name(_key(e))} does not match its manifest: {'; '.join(bad)}")
    return load_policy(folder, task=task, kind=kind, obs_mode=e["obs"], device=device), e


# --------------------------------------------------------------------------- verify

def _hash_problems(e: dict, folder: Path) -> list[str]:
    out = []
    for name in FILES:
        p = folder / name
        if not p.is_file():
            out.append(f"{p} is missing")
        elif name not in e.get("sha256", {}):
            out.append(f"{p.name} has no sha256 in the manifest")
        elif file_digests([p])[name] != e["sha256"][name]:
            out.append(f"{p} has changed (sha256 differs from the manifest)")
    return out


def verify(root: Path | None = None) -> list[str]:
    """Every problem found, as sentences; an empty list means the shipped policies match the manifest.

    Checks, for each entry: the four files exist and their sha256 match; ``policy.json`` and
    ``train.json`` name the entry's task, policy, observation mode, seed and steps; ``eval.json``
    holds the results the manifest quotes. And for the whole tree: no policy folder outside the
    manifest, no entry twice, at most :data:`MAX_TOTAL_BYTES`.
    """
    root = Path(root or ROOT)
    m = read_manifest(root)
    problems, seen = [], set()
    for e in m["policies"]:
        bad = entry_problems(e, root)
        if bad:  # a path outside data/pretrained or an edited command: nothing of it is followed
            problems += bad
            continue
        key = _key(e)
        name = _name(key)
        if key in seen:
            problems.append(f"{name} is listed twice")
        seen.add(key)
        folder = policy_dir(key[0], key[1], root, key[2])
        problems += _hash_problems(e, folder)
        if any(not (folder / f).is_file() for f in FILES):
            continue
        meta = json.loads((folder / "policy.json").read_text())
        rep = json.loads((folder / "train.json").read_text())
        if not _command_matches(e, rep):
            problems.append(f"{name}: the manifest's command is not the train command its train.json records "
                            f"(edited?): {e['command']!r}")
        ev = json.loads((folder / "eval.json").read_text())
        for what, got, want in (("policy.json task", meta.get("task"), e["task"]),
                                ("policy.json policy", meta.get("kind"), e["policy"]),
                                ("policy.json obs", meta.get("obs"), e["obs"]),
                                ("train.json seed", rep.get("seed"), e["seed"]),
                                ("train.json generator steps", rep.get("generator", {}).get("steps"), e["steps"]["generator"]),
                                ("eval.json policy", ev.get("policy"), e["policy"]),
                                ("eval.json task", ev.get("task"), e["task"]),
                                ("eval.json overall success", ev.get("overall_success"), e["results"]["overall_success"]),
                                ("eval.json stage success", ev.get("stage_success"), e["results"]["stage_success"]),
                                ("eval.json first seed", ev.get("seed"), e["results"]["seed"]),
                                ("eval.json episodes", ev.get("episodes"), e["results"]["episodes"])):
            if got != want:
                problems.append(f"{name}: {what} is {got!r}, the manifest says {want!r}")
    if root.is_dir():
        listed = {_name(k) for k in seen}
        for pt in sorted(root.glob("*/*/policy.pt")):
            if f"{pt.parent.parent.name}/{pt.parent.name}" not in listed:
                problems.append(f"{pt.parent} holds a policy that the manifest does not list")
        total = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
        if total > MAX_TOTAL_BYTES:
            problems.append(f"{root} holds {total / 1e6:.1f} MB, more than {MAX_TOTAL_BYTES / 1e6:.0f} MB")
    return problems


def entry_problems(e: dict, root: Path | None = None) -> list[str]:
    """What makes a manifest entry unsafe to follow: a task, policy or order that is not one of the
    project's (so its folder could lie outside ``root``), or a demos command that is not the project's
    own ``demos`` invocation."""
    from .aloha import task_names
    from .policies.registry import policy_kinds

    root = Path(root or ROOT)
    what = f"manifest entry {e.get('task')!r}/{e.get('policy')!r}"
    out = []
    if e.get("task") not in task_names() or e.get("policy") not in policy_kinds() or e.get("order") not in (None, "A", "B", "both"):
        return [f"{what}: task, policy or order is not one of the project's ({', '.join(task_names())}; "
                f"{', '.join(policy_kinds())}; order A, B or both); not followed"]
    folder = policy_dir(e["task"], e["policy"], root, e.get("order")).resolve()
    if root.resolve() not in folder.parents:
        out.append(f"{what}: its folder {folder} lies outside {root}; not followed")
    try:
        demos = shlex.split(e["demos"]["command"])
    except (KeyError, TypeError, ValueError):
        return out + [f"{what}: no readable demos command"]
    if demos[:4] != ["python", "-m", "bikc_lite", "demos"] or "{demos}" not in demos \
            or any(t.startswith("--") and t not in ("--task", "--episodes", "--seed", "--order", "--belt-speed", "--out",
                                                    "--no-progress")
                   for t in demos):
        out.append(f"{what}: its demos command is not this project's demos command (edited?): {e['demos']['command']!r}")
    command = e.get("command", "")
    if not (isinstance(command, str) and command.startswith("python -m bikc_lite train ")):
        out.append(f"{what}: its command is not a train command: {command!r}")
    pred = e.get("predictor_command")
    if pred is not None and not (isinstance(pred, str) and pred.startswith("python -m bikc_lite train ")
                                 and "--predictor-only" in shlex.split(pred)):
        out.append(f"{what}: its predictor command is not a train --predictor-only command: {pred!r}")
    return out


# --------------------------------------------------------------------------- add

def train_command(report: dict, steps_flag: bool) -> list[str]:
    """The ``train`` argv that reproduces a run from its ``train.json`` (demos and out as placeholders); for a
    run whose predictor was trained on its own (``train --predictor-only``), the command of its generator."""
    gen = (report.get("generator_from") or {}).get("train") or report
    cmd = ["train", "--preset", gen["preset"], "--task", gen["task"], "--policy", gen["policy"],
           "--obs", gen["obs"], "--seed", str(gen["seed"])]
    if steps_flag:
        cmd += ["--steps", str(report["generator"]["steps"])]
    for o in gen.get("overrides") or []:
        cmd += ["--set", o]
    return cmd + ["--demos", "{demos}", "--out", "{out}", "--no-progress"]


def _command_matches(e: dict, report: dict) -> bool:
    """Whether the entry's command is the train command its ``train.json`` records (with or without --steps),
    and its predictor command (if any) the one of a predictor-only run."""
    from .train_keypose import predictor_command

    pred = predictor_command(report)
    if (e.get("predictor_command") or None) != ("python -m bikc_lite " + shlex.join(pred) if pred else None):
        return False
    return e["command"] in {"python -m bikc_lite " + shlex.join(train_command(report, flag)) for flag in (False, True)}


def add(run: Path, *, machine: str, commit: str | None = None, note: str | None = None, root: Path | None = None,
        episodes: int = 50, seed: int = 1000, second_seed: int | None = 5000, half: bool = False,
        storage: str | None = None, demos: Path | None = None, progress: bool = False) -> dict:
    """Ship the trained run in ``run`` as ``data/pretrained/<task>/<policy>`` (replacing what was there).

    Copies ``policy.json`` and ``train.json`` and the weights (in half precision with ``half``:
    half the size, but a closed loop is chaotic enough that the rounding flips some episodes;
    measured on the lesson's Transfer BiKC, 42 instead of 45 successes of 50), evaluates
    the shipped copy on ``episodes`` seeds from ``seed`` (and from ``second_seed``) with its
    preset's evaluation settings, and writes the entry into the manifest. Returns the entry.
    ``storage`` ('float32', 'float16', 'int8'; default float16 with ``half``, else float32)
    chooses how the weights are stored (:data:`STORAGE`); the evaluation is always of the stored copy.
    ``demos``: the demo folder to record instead of the run's (:func:`bikc_lite.demo_identity.shipped_demos`).
    """
    from .config import get_preset, preset_from_dict
    from .evaluate import evaluate_policy, json_report, rollout_steps
    from .policies import load_policy, read_checkpoint_meta
    from .train_keypose import predictor_entry

    run, root = Path(run), Path(root or ROOT)
    check_choice("storage", storage := storage or ("float16" if half else "float32"), tuple(STORAGE))
    meta = read_checkpoint_meta(run)
    if not (run / "train.json").is_file():
        raise FileNotFoundError(f"{run} has no train.json; ship only runs made by the train command")
    rep = json.loads((run / "train.json").read_text())
    task, kind = meta["task"], meta["kind"]
    spec, base = task_spec(task), get_preset(rep["preset"])
    steps_flag = preset_from_dict(meta["preset"]).train.generator_steps != base.train.generator_steps
    demos = shipped_demos(Path(rep["demos"]), None if demos is None else Path(demos))
    predictor_part = predictor_entry(rep, demos)  # a predictor trained on its own: its command too
    summary = json.loads((demos / "summary.json").read_text()) if (demos / "summary.json").is_file() else {}
    n_demos = int(summary.get("episodes", rep["train_episodes"] + rep["val_episodes"]))
    demo_seed = int(summary.get("seed", 0))
    order = summary.get("order")  # folder_name refuses anything but A, B, both or None before any file is touched
    belt = rep.get("belt_speed") if spec.belt_speed else None  # evaluated where it was trained
    final = policy_dir(task, kind, root, order)
    if final.is_dir():
        for p in final.iterdir():  # the folder holds exactly the new files afterwards
            if p.name not in FILES:
                raise FileExistsError(f"{p} is not a file of a shipped policy; move it away before replacing {final}")
    # The new copy is staged beside the shipped one, loaded and evaluated there, and swapped in with
    # the manifest only when everything succeeded: Ctrl-C or a broken run leaves the shipped policy as it was.
    folder = final.parent / f".{final.name}.staging"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    try:
        eval_settings = _stage(run, folder, storage, meta, base)
        policy = load_policy(folder, task=task, kind=kind, device="cpu")
        steps = rollout_steps(task, policy.preset.eval)
        results = {}
        for s in [seed] + ([second_seed] if second_seed is not None else []):
            r, _ = evaluate_policy(policy, task, episodes, s, steps=steps, progress=progress, belt_speed=belt)
            results[s] = json_report(r, policy, f"data/pretrained/{folder_name(task, order)}/{kind}")
        write_json(folder / "eval.json", results[seed])
        e = {
            "task": task, "policy": kind, **({"order": order} if order else {}),
            "obs": meta["obs"], "seed": rep["seed"], "preset": rep["preset"],
            "command": "python -m bikc_lite " + shlex.join(train_command(rep, steps_flag)),
            **predictor_part,
            "demos": _demos_entry(task, demos, n_demos, demo_seed, order, belt),
            **({"belt_speed": belt} if belt is not None else {}),
            "commit": commit or rep.get("commit"),
            **({"note": note} if note else {}),
            "steps": {"generator": rep["generator"]["steps"],
                      "predictor": rep.get("predictor", {}).get("steps") if rep.get("predictor") else None},
            "train_seconds": rep.get("train_seconds", rep["wall_seconds"]), "machine": machine, "versions": rep.get("versions"),
            "weights": STORAGE[storage],
            "eval_settings": {k: eval_settings[k] for k in ("keypose_threshold", "action_smoothing")},
            "results": _results_entry(results, seed, second_seed, episodes, spec),
            "sha256": file_digests([folder / f for f in FILES]),
        }
        m = read_manifest(root)
        m["policies"] = [x for x in m["policies"] if _key(x) != (task, kind, order)] + [e]
        m["policies"].sort(key=lambda x: (x["task"], x.get("order") or "", _kind_rank(x["policy"])))
        _swap_in(folder, final, m, root)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)  # the shipped policy and the manifest are as they were
        raise
    return e


def _demos_entry(task: str, demos: Path, n: int, seed: int, order: str | None, belt_speed: float | None = None) -> dict:
    """The manifest's ``demos``: the command that regenerates them, their seeds and every file's sha256
    (``--belt-speed`` in the command when the belt ran at other than the task's default speed)."""
    from .sim.demos import belt_suffix

    belt = f"--belt-speed {belt_speed:g} " if belt_suffix(task, belt_speed) else ""
    return {"command": f"python -m bikc_lite demos --task {task} --episodes {n} --seed {seed} "
                       + (f"--order {order} " if order else "") + belt + "--out {demos} --no-progress",
            "seeds": [seed, seed + n - 1],
            "sha256": file_digests(sorted(demos.glob("*.hdf5"))) if demos.is_dir() else None}


def _kind_rank(kind: str) -> int:
    """Manifest order of the policy kinds: the registry's (bikc, cp, dp, then the rest)."""
    from .policies.registry import policy_kinds

    kinds = policy_kinds()
    return kinds.index(kind) if kind in kinds else len(kinds)


def _stage(run: Path, folder: Path, storage: str, meta: dict, base) -> dict:
    """Write the shipped files into ``folder``: the weights in ``storage``, ``policy.json`` with the
    evaluation settings of its preset as this version defines them (switching threshold, chunk
    smoothing: a run trained before a setting was added would otherwise fall back to the field's
    default; training is unaffected) and ``train.json``. Returns those evaluation settings."""
    if storage == "float16":
        half_precision_copy(run / "policy.pt", folder / "policy.pt")
    elif storage == "int8":
        int8_copy(run / "policy.pt", folder / "policy.pt")
    else:
        shutil.copyfile(run / "policy.pt", folder / "policy.pt")
    eval_settings = dataclasses.asdict(base.eval)
    if meta["preset"].get("eval") != eval_settings:
        meta = {**meta, "preset": {**meta["preset"], "eval": eval_settings}}
    write_json(folder / "policy.json", meta)
    shutil.copyfile(run / "train.json", folder / "train.json")
    return eval_settings


def _results_entry(results: dict, seed: int, second_seed: int | None, episodes: int, spec) -> dict:
    """The manifest's ``results``: the first block in full, the second's overall and per-stage rates."""
    first = results[seed]
    out = {"seed": seed, "episodes": episodes, "overall_success": first["overall_success"],
           "stage_names": list(spec.stage_names), "stage_success": first["stage_success"],
           "stage_success_cumulative": first["stage_success_cumulative"],
           "latency_ms_per_chunk": first.get("latency_ms"),
           **({"modes": first["modes"]["histogram"]} if "modes" in first else {})}
    if second_seed is not None:
        second = results[second_seed]
        out["second_block"] = {"seed": second_seed, "overall_success": second["overall_success"],
                               "stage_success": second["stage_success"],
                               **({"modes": second["modes"]["histogram"]} if "modes" in second else {})}
    return out


def _swap_in(staged: Path, final: Path, manifest: dict, root: Path) -> None:
    """Replace ``final`` by ``staged`` and write ``manifest``: the manifest is written to a temporary
    file first, so the two renames and its replace follow each other with nothing in between that can fail."""
    mpath = manifest_path(root)
    tmp = mpath.with_name(f".{mpath.name}.new")
    write_json(tmp, manifest)
    old = final.parent / f".{final.name}.old"
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        final.rename(old)
    staged.rename(final)
    tmp.replace(mpath)
    if old.exists():
        shutil.rmtree(old)


def remove(task: str, kind: str, *, root: Path | None = None, order: str | None = None) -> dict:
    """Stop shipping one policy: its manifest entry goes first (written atomically), then its folder
    (holding only the shipped files; anything else is refused). Returns the removed entry."""
    root = Path(root or ROOT)
    e = entry(task, kind, root, order)
    folder = policy_dir(task, kind, root, order)
    stray = [p.name for p in folder.iterdir() if p.name not in FILES] if folder.is_dir() else []
    if stray:
        raise FileExistsError(f"{folder} holds files that are not a shipped policy's ({', '.join(stray)}); move them away first")
    m = read_manifest(root)
    m["policies"] = [x for x in m["policies"] if _key(x) != _key(e)]
    write_json(manifest_path(root), m)
    if folder.is_dir():
        shutil.rmtree(folder)
    return e


# --------------------------------------------------------------------------- reproduce


# reproduce lives in its own module; imported last, as it reads this module's names
from .pretrained_reproduce import demo_folder_state, reproduce  # noqa: E402,F401
