"""Demo folders on disk and ``python -m bikc_lite demos``.

A demo folder holds ``episode_<i>.hdf5`` files (episode i made with seed ``seed + i`` by
:class:`bikc_lite.sim.scripted.Demonstrator`) and a ``summary.json`` with the settings and
per-episode results. :func:`ensure_demos` reuses or extends a folder of the same settings
and never overwrites anything else; ``demos --overwrite`` records a new set beside the
folder and swaps it in only when complete.

Command line: ``python -m bikc_lite demos --task transfer_cube --episodes 50 --seed 0
--out data/demos/transfer_cube [--camera top --image-size 240x320] [--noise 0.01]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

import numpy as np

from . import tasks as T
from ..utils import check_free_space, data_root
from ..aloha import task_names, task_spec
from .scripted import MAX_NOISE, Demonstrator, RecordedEpisode, check_order

DEMO_ORDERS = ("A", "B", "both")
"""Values of ``demos --order`` for a task whose demonstrator knows orders A and B (Insertion): every
episode in order A, every one in B, or both (A, B, A, B, ...)."""


def check_demo_order(task: str, order: str | None) -> str | None:
    """``order`` when it is None or one of :data:`DEMO_ORDERS` and ``task`` has orders; ValueError otherwise."""
    if order is None:
        return None
    if order not in DEMO_ORDERS:
        raise ValueError(f"unknown --order {order!r}; expected one of {', '.join(DEMO_ORDERS)}")
    orders = task_spec(task).orders
    check_order(task, order if order != "both" or not orders else orders[0])
    return order


def episode_order(order: str | None, index: int) -> str | None:
    """The order of episode ``index`` in a folder made with ``order``: 'both' alternates A (even
    indices) and B (odd), so the first 2n episodes hold n of each; otherwise ``order`` itself."""
    if order == "both":
        return DEMO_ORDERS[index % 2]
    return order


def belt_suffix(task: str, belt_speed: float | None) -> str:
    """``_belt<mm/s>`` for a belt at other than the task's default speed (folder names), else ''."""
    if belt_speed is None or abs(T.check_belt_speed(task, belt_speed) - task_spec(task).belt_speed) < 1e-12:
        return ""
    return f"_belt{round(1000 * float(belt_speed))}"


def default_demo_dir(task: str, camera: str | None = None, image_size: tuple[int, int] | None = None,
                     order: str | None = None, belt_speed: float | None = None) -> Path:
    """``data/demos/<task>`` for state-only demos, ``data/demos/<task>_<camera>_<H>x<W>`` with images;
    ``_order_<order>`` is appended for one-arm-first Insertion demos (``order`` A, B or both), and
    ``_belt<mm/s>`` for a belt at other than the task's default speed."""
    T._check_task(task)
    suffix = (f"_order_{check_demo_order(task, order)}" if order else "") + belt_suffix(task, belt_speed)
    if camera is None:
        return data_root() / "demos" / f"{task}{suffix}"
    h, w = image_size or (240, 320)
    return data_root() / "demos" / f"{task}_{camera}_{h}x{w}{suffix}"


def parse_image_size(text: str) -> tuple[int, int]:
    """``'240x320'`` -> ``(240, 320)`` (height x width); ValueError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", str(text))
    if not m:
        raise ValueError(f"image size must look like HEIGHTxWIDTH, e.g. 240x320; got {text!r}")
    return T._check_size((int(m.group(1)), int(m.group(2))))


def _episode_attrs(ep: RecordedEpisode) -> dict:
    return {"task": ep.task, "success": bool(ep.success), "max_reward": ep.max_reward,
            "ee_success": bool(ep.ee_success), "ee_max_reward": int(ep.ee_rewards.max()),
            "noise": ep.noise, "episode_len": len(ep.action), **({"order": ep.order} if ep.order else {}),
            **({"belt_speed": ep.belt_speed} if ep.belt_speed is not None else {})}


def _write(ep: RecordedEpisode, path: Path, overwrite: bool) -> None:
    from ..data import write_episode

    write_episode(path, qpos=ep.qpos, qvel=ep.qvel, action=ep.action, images=ep.images or None,
                  object_poses=ep.object_poses, rewards=ep.rewards, seed=ep.seed, sim=True,
                  extra=_episode_attrs(ep), overwrite=overwrite)


def _settings(task, seed, camera, image_size, noise, order=None, belt_speed=None) -> dict:
    belt = {"belt_speed": T.check_belt_speed(task, belt_speed)} if task_spec(task).belt_speed else {}
    return {"task": task, "seed": int(seed), "camera": camera,
            "image_size": list(image_size) if camera else None, "noise": float(noise), "order": order, **belt}


def generate_demos(task: str, episodes: int, seed: int, out_dir, *, camera: str | None = None,
                   image_size: tuple[int, int] = (240, 320), noise: float = 0.0, overwrite: bool = False,
                   progress: bool = True, start: int = 0, previous: dict | None = None,
                   order: str | None = None, belt_speed: float | None = None) -> dict:
    """Record episodes ``start..episodes-1`` (episode i uses seed ``seed + i``) into ``out_dir``.

    Writes ``episode_<i>.hdf5`` files and then ``summary.json``; returns the summary dict.
    ``previous`` is an earlier summary of the same settings whose per-episode lists cover
    episodes ``0..start-1`` (used when extending a folder). ``order`` (Insertion only): A,
    B or both (:func:`episode_order`); each episode file then names its order. ``belt_speed`` (m/s,
    tasks with a belt; None: the task's default) is recorded in every episode file and the summary.
    """
    from ..gl import import_mujoco

    mujoco = import_mujoco()

    from ..utils import write_json
    from .. import __version__

    T._check_task(task)
    check_demo_order(task, order)
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    succ = list(previous["success_per_episode"]) if previous else []
    maxr = list(previous["max_reward_per_episode"]) if previous else []
    ee_succ = list(previous.get("ee_success_per_episode", [])) if previous else []
    t0 = time.perf_counter()
    demo = Demonstrator(task, camera=camera, image_size=image_size, noise=noise, belt_speed=belt_speed)
    try:
        from tqdm.auto import tqdm

        bar = tqdm(range(start, episodes), desc=f"demos {task}", unit="ep", disable=not progress)
        for i in bar:
            ep = demo.record(seed + i, episode_order(order, i))
            _write(ep, out / f"episode_{i}.hdf5", overwrite)
            succ.append(bool(ep.success))
            maxr.append(ep.max_reward)
            ee_succ.append(bool(ep.ee_success))
            bar.set_postfix(success=f"{sum(succ)}/{len(succ)}")
    finally:
        demo.close()
    seconds = time.perf_counter() - t0 + (float(previous["seconds"]) if previous else 0.0)
    summary = {
        "task": task, "episodes": int(episodes), "seed": int(seed), "successes": int(sum(succ)),
        "success_per_episode": succ, "max_reward_per_episode": maxr,
        "mujoco_version": mujoco.__version__, "seconds": round(seconds, 3),
        "camera": camera, "image_size": list(image_size) if camera else None, "noise": float(noise),
        "ee_successes": int(sum(ee_succ)), "ee_success_per_episode": ee_succ,
        "stage_success_counts": {s: int(sum(r >= thr for r in maxr))
                                 for s, thr in zip(task_spec(task).stage_names, task_spec(task).stage_rewards)},
        "bikc_lite_version": __version__, "order": order,
    }
    if task_spec(task).belt_speed:
        summary["belt_speed"] = demo.joint.belt_speed
    if order is not None:
        summary["order_per_episode"] = [episode_order(order, i) for i in range(episodes)]
    write_json(out / "summary.json", summary)
    return summary


def belt_speed_of(paths, task: str) -> float | None:
    """The belt speed (m/s) the episodes of a task with a belt were recorded at (files from before it was
    recorded count as the task's default), None for a task without one; a ValueError when they differ."""
    from ..data import read_attrs

    default = task_spec(task).belt_speed
    if not default:
        return None
    speeds = sorted({round(float(read_attrs(p).get("belt_speed", default)), 9) for p in paths})
    if len(speeds) > 1:
        raise ValueError(f"the demos mix belt speeds {speeds} m/s; train on demos recorded at one speed")
    return speeds[0]


def read_summary(out_dir) -> dict | None:
    """The folder's ``summary.json`` as a dict, or None when there is none."""
    p = Path(out_dir) / "summary.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p} is not valid JSON ({exc}); delete it or regenerate the folder") from exc


def ensure_demos(task: str, episodes: int, seed: int, out_dir, *, camera: str | None = None,
                 image_size: tuple[int, int] | None = None, noise: float = 0.0,
                 progress: bool = True, order: str | None = None, belt_speed: float | None = None) -> list[Path]:
    """Paths of ``episodes`` scripted demos in ``out_dir``, generating them only when needed.

    A folder whose ``summary.json`` has the same task, seed, camera, image size and noise is
    reused: its first ``episodes`` files are returned when it holds at least that many,
    otherwise the missing ones (seeds ``seed + i``) are added. A missing or empty folder
    is filled. Any other content (different settings, no summary) is never overwritten:
    FileExistsError says what is there. ``order``, ``belt_speed``: see :func:`generate_demos` (a
    summary from before belt speeds were recorded counts as the task's default speed).
    """
    from ..utils import folder_lock

    image_size = tuple(image_size) if image_size is not None else (240, 320)
    out = Path(out_dir)
    want = _settings(task, seed, camera, image_size, noise, check_demo_order(task, order), belt_speed)
    with folder_lock(out):  # another process filling the same folder finishes first; then its demos are reused
        return _ensure_locked(task, episodes, seed, out, want, camera=camera, image_size=image_size, noise=noise,
                              progress=progress, order=order, belt_speed=want.get("belt_speed"))


def _ensure_locked(task: str, episodes: int, seed: int, out: Path, want: dict, *, camera, image_size, noise,
                   progress, order, belt_speed) -> list[Path]:
    """The body of :func:`ensure_demos`, run while holding the folder's lock."""
    have = read_summary(out)
    if have is None:
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} is not empty but has no summary.json (an interrupted run?); "
                                  f"delete it or rerun `python -m bikc_lite demos ... --out {out} --overwrite`")
        generate_demos(task, episodes, seed, out, camera=camera, image_size=image_size, noise=noise,
                       progress=progress, order=order, belt_speed=belt_speed)
    else:
        got = {k: have.get(k) for k in want}
        if "belt_speed" in want and got["belt_speed"] is None:  # recorded before the speed was a setting
            got["belt_speed"] = task_spec(task).belt_speed
        if got.get("image_size") is not None:
            got["image_size"] = list(got["image_size"])
        if got != want:
            raise FileExistsError(f"{out} holds demos made with {got}, but {want} were asked for; "
                                  f"use another folder or regenerate it with --overwrite")
        n_have = int(have["episodes"])
        missing = [i for i in range(min(n_have, episodes)) if not (out / f"episode_{i}.hdf5").is_file()]
        if missing:
            raise FileNotFoundError(f"{out}/summary.json lists {n_have} episodes but episode files "
                                    f"{missing[:5]} are missing; regenerate the folder with --overwrite")
        if n_have < episodes:
            generate_demos(task, episodes, seed, out, camera=camera, image_size=image_size, noise=noise,
                           progress=progress, start=n_have, previous=have, order=order, belt_speed=belt_speed)
    return [out / f"episode_{i}.hdf5" for i in range(episodes)]



# ----------------------------------------------------------------------------- replacing a folder
_OURS = re.compile(r"(episode_\d+\.hdf5|summary\.json|\.(episode_\d+\.hdf5|summary\.json)\..*\.tmp)")
"""Files of a demo folder that ``demos --overwrite`` replaces (episodes, the summary, their stale temporaries)."""


def _regenerate(task: str, episodes: int, seed: int, out: Path, **kw) -> dict:
    """``demos --overwrite``: record into a new folder inside ``out``, then swap it in.

    The old episodes and summary stay untouched until every new episode is recorded and
    written; a failure or Ctrl-C before that leaves ``out`` exactly as it was (and removes
    the staging folder). Files in ``out`` that are not demo files are kept.
    """
    import shutil
    import tempfile

    # staged inside ``out`` itself: the renames below never cross a filesystem, even when ``out`` is a
    # mount point or a symlink to another disk (staging beside it failed there after the whole recording)
    stage = Path(tempfile.mkdtemp(prefix=".demos.new-", dir=out))
    try:
        summary = generate_demos(task, episodes, seed, stage, **kw)
        backup = Path(tempfile.mkdtemp(prefix=".demos.old-", dir=out))
        old = [p for p in out.iterdir() if _OURS.fullmatch(p.name)]
        for p in old:
            os.replace(p, backup / p.name)
        try:
            for p in stage.iterdir():
                os.replace(p, out / p.name)
        except BaseException:  # put the old dataset back before reporting the failure
            for p in out.iterdir():
                if _OURS.fullmatch(p.name):
                    p.unlink()
            for p in backup.iterdir():
                os.replace(p, out / p.name)
            raise
        shutil.rmtree(backup, ignore_errors=True)
        return summary
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _episode_bytes(task: str, camera: str | None, size: tuple[int, int]) -> int:
    """A generous estimate of one episode file's size: 4 float64 arrays of 400 x 14, and gzip'd images."""
    n = task_spec(task).episode_len
    low = n * 8 * (14 * 3 + 14 + 1)
    return low + (n * size[0] * size[1] * 3 // 8 if camera else 0)  # images compress about 30x; 8x is safe


# ----------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m bikc_lite demos``."""
    parser.add_argument("--task", required=True, choices=task_names(), help="which ALOHA task")
    parser.add_argument("--episodes", type=int, default=None,
                        help="number of episodes (default: the preset's demos.episodes, 50 in lesson and paper)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of episode 0; episode i uses seed+i (default: the preset's demos.seed, 0)")
    parser.add_argument("--out", default=None,
                        help="output folder (default data/demos/<task>, or <task>_<camera>_<H>x<W> with images)")
    parser.add_argument("--camera", default=None, choices=T.CAMERAS,
                        help="also store images from this camera (default: state only)")
    parser.add_argument("--image-size", default=None,
                        help="HEIGHTxWIDTH of stored images (default: the preset's demos.image_size, 240x320 in lesson)")
    parser.add_argument("--noise", type=float, default=0.0,
                        help=f"uniform +-M metres of noise on the scripted EE positions, at most {MAX_NOISE} (default 0: off)")
    parser.add_argument("--order", default=None, choices=DEMO_ORDERS,
                        help="insertion only: one arm takes its object first; A = left (socket) first, "
                             "B = right (peg) first, both = alternating A and B (default: both arms together, ACT's script)")
    parser.add_argument("--belt-speed", type=float, default=None, metavar="M/S",
                        help="tasks with a belt (conveyor): its speed, recorded in every episode (default: the "
                             "task's, 0.074 m/s; up to 0.5; the scripted demonstrator succeeds up to 0.30)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace episode files and summary.json already in --out")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(args: argparse.Namespace) -> int:
    """Run ``demos``: record, write, print ``successes/episodes``; 0 on success.

    Unset options take the ``demos`` section of the preset named by ``$BIKC_LITE_PRESET``
    (:class:`bikc_lite.config.DemoConfig`).
    """
    from ..config import get_preset

    dc = get_preset().demos
    args.episodes = dc.episodes if args.episodes is None else args.episodes
    args.seed = dc.seed if args.seed is None else args.seed
    size = tuple(dc.image_size) if args.image_size is None else parse_image_size(args.image_size)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    if args.seed < 0:
        raise ValueError(f"--seed must be non-negative, got {args.seed}")
    if not np.isfinite(args.noise) or not 0 <= args.noise <= MAX_NOISE:
        raise ValueError(f"--noise must be a number of metres in [0, {MAX_NOISE}], got {args.noise}")
    order = check_demo_order(args.task, getattr(args, "order", None))
    belt = getattr(args, "belt_speed", None)
    if belt is not None:
        T.check_belt_speed(args.task, belt)
    out = Path(args.out) if args.out else default_demo_dir(args.task, args.camera, size, order, belt)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    parent = next(p for p in (out, *out.parents) if p.exists())
    if not parent.is_dir():
        raise NotADirectoryError(f"--out {out}: {parent} is a file, not a folder")
    if args.seed + args.episodes - 1 > 2**32 - 1:
        raise ValueError(f"--seed {args.seed} + {args.episodes} episodes passes the largest seed 2**32 - 1")
    check_free_space(parent, _episode_bytes(args.task, args.camera, size) * args.episodes, f"--out {out}")
    kw = dict(camera=args.camera, image_size=size, noise=args.noise, progress=not args.no_progress, order=order,
              belt_speed=belt)
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise FileExistsError(f"{out} is not empty; pass --overwrite to replace its episodes "
                                  f"and summary.json, or choose another --out")
        s = _regenerate(args.task, args.episodes, args.seed, out, **kw)
    else:
        s = generate_demos(args.task, args.episodes, args.seed, out, **kw)
    stages = ", ".join(f"{k} {v}/{s['episodes']}" for k, v in s["stage_success_counts"].items())
    print(f"{args.task}: {s['successes']}/{s['episodes']} successful replays "
          f"(EE rollouts {s['ee_successes']}/{s['episodes']}; stages: {stages}) "
          f"{'' if s.get('belt_speed') is None else 'with the belt at %.3f m/s ' % s['belt_speed']}"
          f"in {s['seconds']:.1f} s, mujoco {s['mujoco_version']} -> {out}")
    print(f"{s['successes']}/{s['episodes']}")
    return 0
