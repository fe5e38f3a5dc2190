"""Keyposes of recorded episodes and folders, and ``python -m bikc_lite keyposes``.

:mod:`bikc_lite.keyposes` is the method on arrays; this module feeds it episodes: it
computes the end-effector positions by MuJoCo forward kinematics when a rule needs them
(:func:`episode_keyposes`), runs a whole demo folder and stores the result inside each
episode file (:func:`keyposes_for_folder`, via :func:`bikc_lite.data.write_keyposes`), and
is the command line.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import numpy as np

from .aloha import canonical_task
from .cli import override_fields
from .data import KEYPOSE_GROUP, check_task, episode_task, list_episodes, read_episode, recorded_task, write_keyposes
from .keyposes import KeyposeConfig, KeyposeResult, count_histogram, find_keyposes
from .utils import check_writable, versions, write_json


def episode_keyposes(episode, cfg: KeyposeConfig | None = None, ee: np.ndarray | None = None) -> KeyposeResult:
    """:func:`~bikc_lite.keyposes.find_keyposes` on an episode object (``.qpos``, ``.action``; see :mod:`bikc_lite.data`).

    When ``cfg`` needs end-effector positions and ``ee`` is None they are computed from the
    recorded joints by forward kinematics (:func:`bikc_lite.sim.ee_positions`) in the scene
    of ``cfg.task`` (Transfer's for 'generic'; the arms are the same in both scenes).
    """
    cfg = cfg or KeyposeConfig()
    qpos = getattr(episode, "qpos", None)
    if qpos is None:
        raise ValueError(f"episode {getattr(episode, 'path', '')} has no qpos array")
    if cfg.needs_ee and ee is None:
        from .sim import ee_positions

        ee = ee_positions(np.asarray(qpos, dtype=np.float64), task=cfg.task if cfg.task != "generic" else "transfer_cube")
    return find_keyposes(qpos, getattr(episode, "action", None), ee, cfg)


def folder_task(folder) -> str:
    """The task of a demo folder: the one its episodes record (all must agree; a ValueError
    names two files that differ), else the folder's name, else 'generic'."""
    files = list_episodes(folder)
    seen: dict[str, Path] = {}
    for path in files:
        t = recorded_task(read_episode(path, images=False))
        if t is not None:
            seen.setdefault(t, path)
    if len(seen) > 1:
        (a, pa), (b, pb) = list(seen.items())[:2]
        raise ValueError(f"{folder} mixes tasks: {pa.name} is {a!r} but {pb.name} is {b!r}; "
                         f"keep one task per folder")
    if seen:
        return next(iter(seen))
    return episode_task(read_episode(files[0], images=False), Path(folder))


def keyposes_for_folder(demos: str | Path, task: str | None = None, cfg: KeyposeConfig | None = None,
                        store: bool = True, verbose: bool = False) -> dict:
    """Keyposes of every episode in ``demos``; optionally stored inside each episode file.

    Every episode must be of ``task`` (default: the folder's, :func:`folder_task`) when it
    records its task; a ValueError names the file and both tasks otherwise, and errors in
    one episode name its file. All episodes are computed before any file is written, so a
    bad episode leaves every file as it was. Returns ``{"task", "config", "episodes":
    [{"file", "left", "right", "merged", "events", "length"}], "count_histogram": {count: episodes}}``.
    """
    folder = Path(demos)
    files = list_episodes(folder)
    task = folder_task(folder) if task is None else canonical_task(task)
    cfg = cfg or KeyposeConfig.for_task(task)
    if cfg.task not in ("generic", task):
        raise ValueError(f"keypose settings for task {cfg.task!r} asked for {task!r} episodes in {folder}")
    results = []
    for path in files:
        ep = read_episode(path, images=False)
        check_task(ep, task)
        try:
            results.append((path, episode_keyposes(ep, cfg)))
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
    episodes = []
    for path, res in results:
        if store:
            write_keyposes(path, res.left, res.right, res.merged, cfg.to_dict())
        episodes.append({"file": Path(path).name, **res.to_dict()})
        if verbose:
            print(f"  {Path(path).name}: {len(res.merged)} keyposes at {res.merged.tolist()}")
    return {"task": cfg.task, "config": cfg.to_dict(), "episodes": episodes,
            "count_histogram": count_histogram(len(e["merged"]) for e in episodes)}


def check_json_target(path, overwrite: bool) -> Path:
    """Check ``--json`` before any work: refuse an existing file without ``overwrite``, and always
    refuse a file the project recognises as its own data (an episode, a demo summary, a checkpoint)."""
    return check_writable(path, overwrite=overwrite, what="--json")  # refuses the project's own data files


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m bikc_lite keyposes``."""
    parser.add_argument("--demos", required=True, help="folder of episode_*.hdf5 files")
    parser.add_argument("--task", default=None,
                        help="transfer_cube | insertion | generic (default: from the episode attributes or the folder name)")
    parser.add_argument("--json", default=None, help="write the keyposes of every episode to this JSON file")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --json file (never an episode, a demo summary or a checkpoint)")
    parser.add_argument("--no-store", action="store_true",
                        help="do not store the keyposes inside the episode files")
    parser.add_argument("--official", action="store_true",
                        help="start from the official code's settings (docs/facts.md Sec. 2) instead of this project's per-task defaults")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a KeyposeConfig field, e.g. --set merge_gap=10 --set stall=false")
    parser.add_argument("--verbose", action="store_true", help="print each episode's keyposes")


def main(args: argparse.Namespace) -> int:
    """Run the keyposes command; print the per-episode counts and the count histogram."""
    folder = Path(args.demos)
    task = canonical_task(args.task) if args.task else None
    if args.json:
        check_json_target(args.json, getattr(args, "overwrite", False))
    cfg = None
    if task is not None or args.set or args.official:
        if task is None:
            task = folder_task(folder)
        cfg = (KeyposeConfig.official if args.official else KeyposeConfig.for_task)(task)
        cfg = override_fields(cfg, args.set)
    t0 = time.perf_counter()
    summary = keyposes_for_folder(folder, task, cfg, store=not args.no_store, verbose=args.verbose)
    elapsed = time.perf_counter() - t0
    n = len(summary["episodes"])
    print(f"task {summary['task']}: {n} episodes in {folder} ({elapsed:.1f} s)")
    counts = [len(e["merged"]) for e in summary["episodes"]]
    print("merged keyposes per episode: " + " ".join(str(c) for c in counts))
    print("count histogram (keyposes: episodes): "
          + ", ".join(f"{k}: {v}" for k, v in summary["count_histogram"].items()))
    mode = Counter(counts).most_common(1)[0][0]
    typical = [e["merged"] for e in summary["episodes"] if len(e["merged"]) == mode]
    steps = np.asarray(typical)
    print(f"steps of the {mode} keyposes (min/median/max over {len(typical)} episodes):")
    for j in range(mode):
        print(f"  k_{j}: {steps[:, j].min()} / {int(np.median(steps[:, j]))} / {steps[:, j].max()}")
    if not args.no_store:
        print(f"stored in each episode file under '{KEYPOSE_GROUP}'")
    if args.json:
        write_json(check_json_target(args.json, getattr(args, "overwrite", False)),
                   {**{k: summary[k] for k in ("task", "config", "episodes", "count_histogram")}, "versions": versions()})
        print(f"wrote {args.json}")
    return 0
