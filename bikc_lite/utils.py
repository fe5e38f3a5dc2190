"""Small shared helpers: atomic writes, seeding, version stamps."""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, overwrite: bool = True, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success.

    A crash or an exception leaves any existing file at ``path`` untouched. The parent
    folder is created when missing. With ``overwrite=False`` an existing file is refused
    with FileExistsError before anything is written. ``suffix`` ends the temporary name
    (writers that pick the format from the extension need the real one).
    """
    path = Path(path)
    if path.exists() and path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; expected a file path")
    if not overwrite and path.exists():
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the mode open() would
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike):
    """Hold an exclusive lock on ``folder`` (blocking) for the duration of the ``with`` block.

    The lock is ``fcntl.flock`` on a hidden file ``.<name>.lock`` beside the folder (so the
    folder itself stays untouched); the operating system releases it when the holder exits,
    even after a crash. Two processes that fill the same folder (two notebooks making the
    same demos) therefore take turns. Where ``fcntl`` does not exist (Windows), or the lock
    file cannot be created (a read-only place), it does nothing.
    """
    folder = Path(folder)
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        yield
        return
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        fh = open(folder.parent / f".{folder.name}.lock", "a")
    except OSError:  # a read-only place: nobody can fill the folder there, so there is nothing to serialize
        yield
        return
    with fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_writable(path: str | os.PathLike, *, overwrite: bool = False, what: str = "output file",
                   flag: str = "--overwrite", protect: bool = True) -> Path:
    """Check before any work that ``path`` can be written as a file; return it as a Path.

    With ``protect`` (the default, for every report and ``--json`` output) a file the project
    recognises as its own data (an episode, a demo summary, a checkpoint, a manifest, a training
    report: :func:`bikc_lite.data.recognise`) is refused even with ``overwrite``.
    Raises FileExistsError when it exists and ``overwrite`` is False (naming ``flag``),
    IsADirectoryError when it is a folder, NotADirectoryError when a parent is a file,
    PermissionError when its folder cannot be written (tried with a probe file, removed at
    once). Creates no folder.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{what} {path} is a folder; expected a file path")
    if protect:
        from .data import recognise

        kind = recognise(path)
        if kind is not None:
            raise FileExistsError(f"{what} {path} is {kind}; refusing to write over it even with {flag}; "
                                  f"choose another path")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{what} {path} exists; pass {flag} to replace it, or choose another path")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise NotADirectoryError(f"{what} {path}: {parent} is a file, not a folder")
    try:  # a real probe: os.access is always True for root and ignores immutable folders
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".bikc_lite_probe."):
            pass
    except OSError as exc:
        raise PermissionError(f"{what} {path}: cannot write in the folder {parent} ({exc.strerror})") from None
    return path


def check_free_space(folder: str | os.PathLike, nbytes: int, what: str = "output") -> None:
    """Refuse, before writing, when the disk holding ``folder`` has less than ``nbytes`` (+ 10% and 16 MB) free.

    A full disk in the middle of an HDF5 write can crash the process; an up-front check
    costs nothing. Raises OSError(ENOSPC) naming ``what``, the need and what is free.
    """
    import errno
    import shutil

    need = int(nbytes * 1.1) + 16 * 2**20
    free = shutil.disk_usage(folder).free
    if free < need:
        raise OSError(errno.ENOSPC, f"{what}: about {need / 2**20:.0f} MB are needed but only "
                                    f"{free / 2**20:.0f} MB are free on the disk of {folder}")


def write_json(path: str | os.PathLike, obj, *, overwrite: bool = True) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically; return the path."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=False)
            f.write("\n")
    return Path(path)


def file_digests(paths) -> dict[str, str]:
    """{file name: sha256 hex digest of its bytes} of ``paths`` (the content that defines a run)."""
    import hashlib

    out = {}
    for p in paths:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        out[Path(p).name] = h.hexdigest()
    return out


def write_json_or_print(path: str | os.PathLike, obj, flag: str = "--json") -> Path:
    """:func:`write_json`; when the write fails (a full disk, a folder gone read-only), print ``obj``
    as JSON to stdout first, so finished work is not lost, and raise an OSError naming ``path``."""
    try:
        return write_json(path, obj)
    except OSError as exc:
        print(json.dumps(obj, indent=2))
        msg = f"could not write {flag} {path} ({exc.strerror or exc}); the report is printed above on stdout"
        raise (OSError(exc.errno, msg) if exc.errno is not None else OSError(msg)) from exc


def data_root() -> Path:
    """Where generated artifacts go: ``$BIKC_LITE_DATA``, else ``<repo>/data`` in a source checkout, else ``./data``."""
    env = os.environ.get("BIKC_LITE_DATA")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[1]
    return repo / "data" if (repo / "pyproject.toml").is_file() else Path.cwd() / "data"


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and CUDA) from one integer."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def versions() -> dict:
    """Versions of the libraries whose numbers matter for reproducing a result."""
    import importlib.metadata as md

    out = {}
    for pkg in ("bikc_lite", "torch", "numpy", "mujoco", "dm-control", "gym-aloha"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def cosine_lr(step: int, total_steps: int, peak: float, warmup_steps: int = 0) -> float:
    """Learning rate at ``step``: linear warm-up to ``peak``, then cosine annealing to 0."""
    if step < warmup_steps:
        return peak * (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    frac = min(1.0, (step - warmup_steps) / span)
    return 0.5 * peak * (1.0 + math.cos(math.pi * frac))


def adamw(params, lr: float, weight_decay: float):
    """AdamW (Loshchilov & Hutter 2019), the single-kernel ("fused") implementation where torch has it.

    The fused kernel computes the same update as the default one (up to float rounding)
    and took 6-10% off a lesson generator step on a 2-core CPU (58 vs 61-65 ms, torch 2.13).
    Falls back to the default implementation when fused is unavailable.
    """
    import torch

    params = list(params)
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def time_call(fn, *, repeats: int = 20, warmup: int = 2) -> dict:
    """Wall time of ``fn()`` (no arguments): ``{"median_ms", "p90_ms"}`` over ``repeats`` calls after ``warmup`` untimed ones."""
    import time

    import numpy as np

    if repeats < 1:
        raise ValueError(f"time_call needs repeats >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90))}


class _Quiet:
    """Stand-in for a tqdm bar when progress is off: iterates, ignores postfix updates."""

    def __init__(self, it):
        self.it = it

    def __iter__(self):
        return iter(self.it)

    def set_postfix(self, **_):
        pass


def progress(it, desc: str, enabled: bool = True, mininterval: float = 0.5):
    """A tqdm progress bar over ``it`` (notebook-aware), or a silent iterator when disabled."""
    if not enabled:
        return _Quiet(it)
    from tqdm.auto import tqdm

    return tqdm(it, desc=desc, mininterval=mininterval)


def git_commit(path: Path | None = None) -> str | None:
    """The checkout's HEAD commit, with ``-dirty`` when tracked files differ; None outside git."""
    import subprocess

    cwd = Path(path or Path(__file__).resolve().parents[1])
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def randn(shape, rng=None):
    """Standard normal noise of ``shape`` (on the CPU), from one torch generator or one per batch row.

    ``rng`` a list of generators (one per row of ``shape[0]``): row i is drawn from ``rng[i]`` as
    ``torch.randn((1, *shape[1:]), generator=rng[i])`` would draw it, so a batched rollout gives each
    episode the noise it would get alone. Otherwise ``torch.randn(shape, generator=rng)``.
    """
    if isinstance(rng, (list, tuple)):
        if len(rng) != shape[0]:
            raise ValueError(f"{len(rng)} generators for a batch of {shape[0]} rows")
        import torch

        return torch.cat([torch.randn((1, *shape[1:]), generator=g) for g in rng])
    import torch

    return torch.randn(shape, generator=rng)
