"""Episode files on disk: ACT's HDF5 layout plus the project's extra arrays.

One file ``episode_<i>.hdf5`` per episode (ACT's ``record_sim_episodes.py`` layout)::

    /observations/qpos            (T, 14) float   joint positions, normalized grippers
    /observations/qvel            (T, 14) float   joint velocities, normalized grippers
    /observations/images/<camera> (T, H, W, 3) uint8   only when recorded
    /action                       (T, 14) float   joint-space action taken at step t
    attrs: sim (bool)

and, written by this project but optional when reading (ACT's released sim episodes
have none of them)::

    /observations/object_poses    (T, D) float    object xyz+quat per step (D = 7 or 14)
    /rewards                      (T,)   int      staged reward after action t
    /extra/<name>/<key>           arrays added later (e.g. keyposes) by write_extra
    attrs: seed, mujoco_version, bikc_lite_version, and any ``extra`` attributes

Every write goes to a temporary file that is renamed into place only when complete.
A missing, truncated or malformed file raises an error naming the file and what is
missing or of the wrong shape.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from .utils import atomic_path

EPISODE_RE = re.compile(r"episode_(\d+)\.hdf5")
_EXTRA_ROOT = "extra"
_NAME_RE = re.compile(r"[A-Za-z0-9_.-]+")


@dataclass
class Episode:
    """One episode read back from disk. ``T`` = number of steps."""

    qpos: np.ndarray
    """(T, 14) joint positions (normalized grippers) observed before each action."""
    qvel: np.ndarray
    """(T, 14) joint velocities (normalized gripper velocities)."""
    action: np.ndarray
    """(T, 14) joint-space actions."""
    images: dict[str, np.ndarray] = field(default_factory=dict)
    """{camera: (T, H, W, 3) uint8}; empty when none were recorded or loaded."""
    object_poses: np.ndarray | None = None
    """(T, D) object poses (xyz + quat wxyz per object) or None (ACT files)."""
    rewards: np.ndarray | None = None
    """(T,) staged reward after action t, or None (ACT files)."""
    seed: int | None = None
    """Seed of the episode's object poses, or None."""
    attrs: dict = field(default_factory=dict)
    """All root attributes of the file (sim, mujoco_version, task, success, ...)."""
    path: Path | None = None
    """The file it was read from."""
    cameras: tuple[str, ...] = ()
    """Cameras stored in the file (also those not loaded)."""

    def __len__(self) -> int:
        return len(self.qpos)

    @property
    def success(self) -> bool | None:
        """Reward 4 reached at some step (None when the file has no rewards)."""
        return None if self.rewards is None else bool(self.rewards.max() >= 4)


def _h5():
    import h5py

    return h5py


def _as_2d(name: str, value, width: int | None = None) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim != 2 or (width is not None and a.shape[1] != width):
        want = f"(T, {width})" if width is not None else "(T, D)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite numbers")
    return a.astype(np.float64)


def _attr_value(v):
    """HDF5-storable form of an attribute (dicts/lists of mixed types go in as JSON)."""
    if v is None:
        return "null"
    if isinstance(v, (bool, np.bool_, int, float, str, np.integer, np.floating)):
        return v
    if isinstance(v, (list, tuple, np.ndarray)) and np.asarray(v).dtype.kind in "biuf":
        return np.asarray(v)
    return json.dumps(v)


def write_episode(path, *, qpos, qvel, action, images: Mapping[str, np.ndarray] | None = None,
                  object_poses=None, rewards=None, seed: int | None = None, sim: bool = True,
                  extra: Mapping | None = None, overwrite: bool = False, compression: str | None = "gzip") -> Path:
    """Write one episode in ACT's layout (plus optional arrays) atomically; return the path.

    qpos, qvel, action: ``(T, 14)``; images: {camera: ``(T, H, W, 3)`` uint8};
    object_poses: ``(T, D)``; rewards: ``(T,)``; extra: more root attributes (JSON-able).
    Refuses an existing file unless ``overwrite``. The MuJoCo version is recorded.
    Images are stored one chunk per frame, gzip-compressed unless ``compression=None``.
    """
    from .gl import import_mujoco

    mujoco = import_mujoco()

    from . import __version__

    path = Path(path)
    qpos, qvel, action = _as_2d("qpos", qpos, 14), _as_2d("qvel", qvel, 14), _as_2d("action", action, 14)
    n = len(qpos)
    if n == 0 or len(qvel) != n or len(action) != n:
        raise ValueError(f"qpos, qvel and action need the same number T >= 1 of steps, "
                         f"got {len(qpos)}, {len(qvel)}, {len(action)}")
    imgs = {}
    for cam, frames in (images or {}).items():
        f = np.asarray(frames)
        if f.dtype != np.uint8 or f.ndim != 4 or f.shape[0] != n or f.shape[3] != 3:
            raise ValueError(f"images[{cam!r}] must be ({n}, H, W, 3) uint8, got {f.shape} {f.dtype}")
        if not _NAME_RE.fullmatch(str(cam)):
            raise ValueError(f"camera name {cam!r} must be letters, digits, '_', '-' or '.'")
        imgs[str(cam)] = f
    if object_poses is not None:
        object_poses = _as_2d("object_poses", object_poses)
        if len(object_poses) != n:
            raise ValueError(f"object_poses must have {n} rows like qpos, got {len(object_poses)}")
    if rewards is not None:
        rewards = np.asarray(rewards)
        if rewards.shape != (n,):
            raise ValueError(f"rewards must have shape ({n},), got {rewards.shape}")
    h5py = _h5()
    with atomic_path(path, overwrite=overwrite) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["sim"] = bool(sim)
            f.attrs["mujoco_version"] = mujoco.__version__
            f.attrs["bikc_lite_version"] = __version__
            if seed is not None:
                f.attrs["seed"] = int(seed)
            for k, v in (extra or {}).items():
                f.attrs[str(k)] = _attr_value(v)
            obs = f.create_group("observations")
            obs.create_dataset("qpos", data=qpos)
            obs.create_dataset("qvel", data=qvel)
            f.create_dataset("action", data=action)
            if imgs:
                # NOTE(bikc): images are gzip-compressed (ACT stores them raw): ~2-3 MB instead of 92 MB per 400-step 240x320 episode; h5py reads both.
                g = obs.create_group("images")
                for cam, frames in imgs.items():
                    g.create_dataset(cam, data=frames, chunks=(1, *frames.shape[1:]),
                                     compression=compression)
            if object_poses is not None:
                obs.create_dataset("object_poses", data=object_poses)
            if rewards is not None:
                f.create_dataset("rewards", data=rewards)
    return path


def _open(path):
    h5py = _h5()
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"episode file {path} does not exist")
    if path.is_dir():
        raise ValueError(f"{path} is a folder; expected an episode_<i>.hdf5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path}: not a readable HDF5 file; it may be truncated, still being "
                         f"written or not an episode ({exc})") from exc


def _read(f, path, key, shape_desc, check):
    if key not in f:
        raise ValueError(f"{path}: missing dataset '/{key}' (an ACT-layout episode needs "
                         f"/observations/qpos, /observations/qvel and /action)")
    try:
        a = f[key][()]
    except Exception as exc:  # truncated data chunks surface here
        raise ValueError(f"{path}: dataset '/{key}' cannot be read; the file may be truncated ({exc})") from exc
    if not check(a):
        raise ValueError(f"{path}: dataset '/{key}' has shape {getattr(a, 'shape', None)}, expected {shape_desc}")
    return a


def _decode_attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, str) and v[:1] in "[{n":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


def read_episode(path, *, images: bool | Iterable[str] = True) -> Episode:
    """Read an episode file written by :func:`write_episode` or by ACT.

    ``images``: True loads every camera, False none, or an iterable of camera names.
    Raises FileNotFoundError for a missing file, ValueError naming the file and the
    missing key or bad shape for anything else.
    """
    path = Path(path)
    with _open(path) as f:
        qpos = _read(f, path, "observations/qpos", "(T, 14)", lambda a: a.ndim == 2 and a.shape[1] == 14)
        n = len(qpos)
        same = lambda a: a.ndim == 2 and a.shape == (n, 14)  # noqa: E731
        qvel = _read(f, path, "observations/qvel", f"({n}, 14) like qpos", same)
        action = _read(f, path, "action", f"({n}, 14) like qpos", same)
        cams = tuple(f["observations/images"].keys()) if "observations/images" in f else ()
        wanted = cams if images is True else () if images is False else tuple(images)
        imgs = {}
        for cam in wanted:
            if cam not in cams:
                raise ValueError(f"{path}: no images for camera {cam!r}; the file has {list(cams) or 'none'}")
            imgs[cam] = _read(f, path, f"observations/images/{cam}", f"({n}, H, W, 3) uint8",
                              lambda a: a.ndim == 4 and a.shape[0] == n and a.shape[3] == 3 and a.dtype == np.uint8)
        poses = None
        if "observations/object_poses" in f:
            poses = _read(f, path, "observations/object_poses", f"({n}, D)", lambda a: a.ndim == 2 and len(a) == n)
        rewards = None
        if "rewards" in f:
            rewards = _read(f, path, "rewards", f"({n},)", lambda a: a.shape == (n,))
        attrs = {k: _decode_attr(v) for k, v in f.attrs.items()}
    seed = attrs.get("seed")
    return Episode(qpos=qpos.astype(np.float64), qvel=qvel.astype(np.float64), action=action.astype(np.float64),
                   images=imgs, object_poses=None if poses is None else poses.astype(np.float64),
                   rewards=rewards, seed=None if seed is None else int(seed), attrs=attrs, path=path,
                   cameras=cams)


def list_episodes(folder) -> list[Path]:
    """``episode_<i>.hdf5`` files in ``folder`` in numeric order of ``i``.

    FileNotFoundError when the folder does not exist or holds no episode files.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"episode folder {folder} does not exist; generate demos with "
                                f"`python -m bikc_lite demos --task ... --out {folder}`")
    found = []
    for p in folder.iterdir():
        m = EPISODE_RE.fullmatch(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    if not found:
        raise FileNotFoundError(f"no episode_<i>.hdf5 files in {folder}")
    return [p for _, p in sorted(found)]


def write_extra(path, name: str, arrays: Mapping[str, np.ndarray], *, attrs: Mapping | None = None) -> Path:
    """Add or replace the group ``/extra/<name>`` of an existing episode file, atomically.

    arrays: {key: array}; attrs: optional attributes of the group. The file is copied to
    a temporary file beside it, the group written there, and the copy renamed over the
    original, so a crash leaves the original untouched; all other arrays are unchanged.
    """
    path = Path(path)
    if not _NAME_RE.fullmatch(str(name)):
        raise ValueError(f"extra group name {name!r} must be letters, digits, '_', '-' or '.'")
    if not arrays:
        raise ValueError("write_extra needs at least one array")
    for k in arrays:
        if not _NAME_RE.fullmatch(str(k)):
            raise ValueError(f"array name {k!r} must be letters, digits, '_', '-' or '.'")
    with _open(path) as f:  # validates that the file is readable before copying it
        if "observations/qpos" not in f:
            raise ValueError(f"{path}: missing dataset '/observations/qpos'; not an episode file")
    h5py = _h5()
    with atomic_path(path, overwrite=True) as tmp:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            root = f.require_group(_EXTRA_ROOT)
            if name in root:
                del root[name]
            g = root.create_group(name)
            for k, v in arrays.items():
                g.create_dataset(str(k), data=np.asarray(v))
            for k, v in (attrs or {}).items():
                g.attrs[str(k)] = _attr_value(v)
    return path


def read_extra(path, name: str) -> dict[str, np.ndarray]:
    """Arrays of the group ``/extra/<name>`` (KeyError-like ValueError naming the file when absent)."""
    path = Path(path)
    with _open(path) as f:
        key = f"{_EXTRA_ROOT}/{name}"
        if key not in f:
            have = list(f[_EXTRA_ROOT].keys()) if _EXTRA_ROOT in f else []
            raise ValueError(f"{path}: no extra group '/{key}' (groups present: {have or 'none'})")
        return {k: f[key][k][()] for k in f[key].keys()}


def has_extra(path, name: str) -> bool:
    """Whether the episode file holds the group ``/extra/<name>``."""
    with _open(Path(path)) as f:
        return f"{_EXTRA_ROOT}/{name}" in f


def read_attrs(path) -> dict:
    """The episode file's own attributes (seed, task, belt_speed, ...), without reading its arrays."""
    with _open(Path(path)) as f:
        return {k: _decode_attr(v) for k, v in f.attrs.items()}


def read_extra_attrs(path, name: str) -> dict:
    """Attributes of the group ``/extra/<name>``."""
    path = Path(path)
    with _open(path) as f:
        key = f"{_EXTRA_ROOT}/{name}"
        if key not in f:
            raise ValueError(f"{path}: no extra group '/{key}'")
        return {k: _decode_attr(v) for k, v in f[key].attrs.items()}


# --------------------------------------------------------------------------- keyposes and tasks

KEYPOSE_GROUP = "keyposes"
"""Name of the ``/extra`` group that stores an episode's keyposes."""


def write_keyposes(path, left, right, merged, config: Mapping) -> Path:
    """Store keyposes inside the episode file (``/extra/keyposes``) without touching its arrays.

    Arrays ``left``, ``right``, ``merged`` (int steps); attribute ``config`` = the keypose
    settings that produced them (:meth:`bikc_lite.keyposes.KeyposeConfig.to_dict`).
    """
    arrays = {"left": np.asarray(left, dtype=np.int64), "right": np.asarray(right, dtype=np.int64),
              "merged": np.asarray(merged, dtype=np.int64)}
    return write_extra(path, KEYPOSE_GROUP, arrays, attrs={"config": dict(config)})


def read_keyposes(path) -> dict | None:
    """Keyposes stored by :func:`write_keyposes`: ``{"left", "right", "merged"}`` int arrays and
    ``"config"`` (the settings dict, or None when absent); None when the file holds none."""
    if not has_extra(path, KEYPOSE_GROUP):
        return None
    extra = read_extra(path, KEYPOSE_GROUP)
    if "merged" not in extra:
        return None
    out = {k: np.asarray(extra[k], dtype=np.int64) for k in ("left", "right", "merged") if k in extra}
    cfg = read_extra_attrs(path, KEYPOSE_GROUP).get("config")
    out["config"] = cfg if isinstance(cfg, dict) else None
    return out


def recorded_task(episode: Episode) -> str | None:
    """The task an episode file says it holds (its ``task`` attribute, or ACT's ``task_name`` /
    ``sim_task``), or None when it says none."""
    from .aloha import canonical_task

    for _, value in _task_attributes(episode):
        try:
            return canonical_task(value)
        except ValueError:
            pass
    return None


def _task_attributes(episode: Episode) -> list[tuple[str, str]]:
    """The (attribute, value) pairs in which an episode file names its task (``task``, or ACT's
    ``task_name`` / ``sim_task``), in that order."""
    attrs = getattr(episode, "attrs", {}) or {}
    return [(key, attrs[key].decode() if isinstance(attrs[key], bytes) else attrs[key])
            for key in ("task", "task_name", "sim_task") if key in attrs]


def episode_task(episode: Episode, folder=None) -> str:
    """The task of an episode: :func:`recorded_task`, else the first of its folder's names
    that names a task, else 'generic'."""
    from .aloha import canonical_task

    task = recorded_task(episode)
    if task is not None:
        return task
    folder = Path(folder) if folder is not None else (Path(episode.path).parent if episode.path else None)
    for part in ((folder.name, *[p.name for p in folder.parents]) if folder is not None else ()):
        try:
            return canonical_task(part)
        except ValueError:
            continue
    return "generic"


def check_task(episode: Episode, task: str) -> None:
    """ValueError naming the file and both tasks when ``episode`` records a task other than ``task``,
    or a task name that is not one of the project's."""
    from .aloha import canonical_task, task_names

    for key, value in _task_attributes(episode):
        try:
            canonical_task(value)
        except ValueError:
            raise ValueError(f"{episode.path}: this episode records {key} = {value!r}, which is not a task of "
                             f"this project ({', '.join(task_names())}); the file was edited or written by "
                             f"another tool") from None
    have = recorded_task(episode)
    if have is not None and task != "generic" and have != task:
        raise ValueError(f"{episode.path}: this episode is {have!r}, but task {task!r} was asked for; "
                         f"pass --task {have} or use a folder of {task} episodes")


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def recognise(path) -> str | None:
    """What the project makes of an existing file: 'an episode file', 'a demo summary', 'a policy
    checkpoint' (or another HDF5 file), a manifest, a training report, or None for anything else (or no file)."""
    path = Path(path)
    if not path.is_file():
        return None
    with open(path, "rb") as f:
        head = f.read(8)
    if head == _HDF5_SIGNATURE or EPISODE_RE.fullmatch(path.name):
        return "an episode file (HDF5)"
    if path.name == "policy.pt":
        return "a policy checkpoint"
    if path.suffix == ".json":
        try:
            obj = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError):
            return None
        if isinstance(obj, dict) and "success_per_episode" in obj:
            return "a demo summary (summary.json)"
        if isinstance(obj, dict) and "normalizer" in obj and "preset" in obj:
            return "a policy checkpoint (policy.json)"
        if isinstance(obj, dict) and "policies" in obj and "format" in obj:
            return "a manifest of shipped policies (MANIFEST.json)"
        if isinstance(obj, dict) and "train_episodes" in obj and "generator" in obj:
            return "a training report (train.json)"
    return None
