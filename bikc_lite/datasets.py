"""The two training sets of BiKC (paper Sec. 4.1 eq. keypose_dataset, Sec. 4.2 eq. traj_dataset).

Given demonstrations tau^i = {(o_t, a_t)}_{t=0}^{T_i-1} and their merged keypose steps
t_0 = 0 < t_1 < ... < t_M (stored by ``python -m bikc_lite keyposes``), with keyposes
k_j = q_{t_j}:

- :class:`KeyposeDataset`, T_keypose = U_i U_j U_{t=t_j}^{t_{j+1}-1} {(o_t, k_j, k_{j+1})}:
  every timestep, not only the keypose steps, paired with the keypose before it (the
  last keypose, an input of the predictor) and after it (the target).
- :class:`TrajectoryDataset`, T_traj = U_i U_j U_{t=t_j}^{t_{j+1}-1} {(o_{t-H_o+1..t}, k_{j+1}, a_{t..t+H-1})}:
  an observation history of H_o steps (padded at the episode start by repeating o_0),
  the target keypose and H actions, where actions past the stage's end are padded with
  a_{t_{j+1}-1} "to keep the system staying at the keypose" (paper Sec. 4.2).

Stage bookkeeping (:func:`stage_table`): the stored keyposes end with T-1 (the last
recorded step); the paper writes t_M = T. The last stage therefore runs to T-1
inclusive, targets k_M = q_{T-1} and pads with a_{T-1}.

Also here: :func:`fit_normalizer` (the :class:`~bikc_lite.normalizer.Normalizer` of the
training episodes), :func:`split_episodes` (train/validation split by episode, never by
step) and :func:`fixed_batches` (the same held-out windows at every evaluation).

The episode-file I/O lives in :mod:`bikc_lite.data`; this module holds the learning datasets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from .keyposes import KeyposeConfig
from .normalizer import Normalizer
from .staged import StagedEpisode, check_keyposes  # noqa: F401  (re-exported)

NORMALIZED_KEYS = ("qpos", "qvel", "action", "object_poses")
"""Low-dimensional arrays the :class:`Normalizer` fits; keyposes use the 'qpos' statistics."""


# --------------------------------------------------------------------------- indexing


def stage_table(keyposes: np.ndarray, length: int) -> dict[str, np.ndarray]:
    """Per-step stage bookkeeping of one episode, each array ``(T,)`` of ints.

    For step t in stage j (t_j <= t < t_{j+1}; the last stage also holds T-1):
    ``stage`` = j, ``last`` = t_j (step of k_j), ``target`` = t_{j+1} (step of k_{j+1}),
    ``end`` = the exclusive end of the stage: t_{j+1}, or T for the last stage.
    """
    k = check_keyposes(keyposes, length)
    t = np.arange(length)
    stage = np.clip(np.searchsorted(k, t, side="right") - 1, 0, len(k) - 2)
    end = k[stage + 1].copy()
    # NOTE(bikc): the last stored keypose is step T-1 (there is no q_T); the last stage keeps step T-1 and ends at the paper's t_M = T.
    end[stage == len(k) - 2] = length
    return {"stage": stage, "last": k[stage], "target": k[stage + 1], "end": end}


PADDINGS = ("stage", "episode")
"""Where a window's actions stop: at the end of the keypose stage (BiKC's T_traj) or of the episode (ACT)."""


def trajectory_indices(keyposes: np.ndarray, length: int, obs_horizon: int = 2,
                       horizon: int = 16, pad: str = "stage") -> dict[str, np.ndarray]:
    """Index arrays of every T_traj sample of one episode (sample t = step t).

    Returns ``obs`` ``(T, H_o)``: max(t - H_o + 1 + i, 0), the history padded with o_0;
    ``action`` ``(T, H)``: min(t + i, e - 1), actions past the end e padded with a_{e - 1};
    ``is_pad`` ``(T, H)``: t + i >= e; ``target`` ``(T,)``: the step of k_{j+1}. The end e is
    the stage end e_j (a_{e_j - 1} = a_{t_{j+1}-1}, ``pad='stage'``) or the episode's length
    T (``pad='episode'``, ACT's windows, whose padded steps its loss masks out).
    """
    if obs_horizon < 1 or horizon < 1:
        raise ValueError(f"obs_horizon and horizon must be >= 1, got {obs_horizon}, {horizon}")
    if pad not in PADDINGS:
        raise ValueError(f"pad must be one of {', '.join(PADDINGS)}; got {pad!r}")
    st = stage_table(keyposes, length)
    t = np.arange(length)[:, None]
    obs = np.maximum(t - obs_horizon + 1 + np.arange(obs_horizon)[None], 0)
    raw = t + np.arange(horizon)[None]
    end = st["end"][:, None] if pad == "stage" else np.full((length, 1), length)
    # NOTE(bikc): padding with a_{t_{j+1}-1} as the paper states; the official code pads with the keypose frame.
    return {"obs": obs, "action": np.minimum(raw, end - 1), "is_pad": raw >= end, "target": st["target"]}


def fit_normalizer(episodes: Sequence[StagedEpisode], obs_keys: Sequence[str] = ("qpos",)) -> Normalizer:
    """Min/max of qpos, action and every low-dimensional observation key over ``episodes``."""
    if not episodes:
        raise ValueError("fit_normalizer: no episodes to fit on")
    keys = ["qpos", "action", *[k for k in obs_keys if k != "qpos" and not k.startswith("images/")]]
    return Normalizer.fit({k: [ep.action if k == "action" else ep.observation(k) for ep in episodes] for k in keys})


# --------------------------------------------------------------------------- split


def split_episodes(items: Sequence, val_fraction: float = 0.1, seed: int = 0) -> tuple[list, list]:
    """Split episodes (paths or objects) into (train, validation) lists, by episode.

    A seeded permutation picks round(n * val_fraction) validation episodes (at least one
    when n >= 2 and val_fraction > 0, never all of them); both lists keep the input order.
    """
    items = list(items)
    n = len(items)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if n == 0:
        raise ValueError("split_episodes: no episodes")
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0
    val_idx = set(np.random.default_rng(seed).permutation(n)[:n_val].tolist())
    return [x for i, x in enumerate(items) if i not in val_idx], [x for i, x in enumerate(items) if i in val_idx]


# --------------------------------------------------------------------------- datasets


def _obs_tensor(key: str, x: np.ndarray, normalizer: Normalizer | None) -> torch.Tensor:
    if key.startswith("images/"):
        # (..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]
        t = torch.from_numpy(np.ascontiguousarray(x)).float() / 255.0
        return t.movedim(-1, -3)
    if normalizer is not None:
        x = normalizer.normalize(key, x)
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


class _StepDataset(Dataset):
    def __init__(self, episodes: Sequence[StagedEpisode], obs_keys: Sequence[str], normalizer: Normalizer | None,
                 min_length: int):
        self.episodes = list(episodes)
        if not self.episodes:
            raise ValueError(f"{type(self).__name__}: no episodes")
        self.obs_keys = tuple(obs_keys)
        self.normalizer = normalizer
        for ep in self.episodes:
            if ep.length < min_length:
                raise ValueError(f"episode {ep.name!r} has {ep.length} steps; {type(self).__name__} needs at least "
                                 f"{min_length} (one full window)")
            for key in self.obs_keys:
                ep.observation(key)  # raises a clear KeyError when missing
        lengths = np.array([ep.length for ep in self.episodes])
        self._offsets = np.concatenate([[0], np.cumsum(lengths)])
        self._packed = None

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def episode_start(self, episode: int) -> int:
        """Index of the first sample (step 0) of ``episode``; the inverse of :meth:`locate` at t = 0."""
        if not 0 <= episode < len(self.episodes):
            raise IndexError(f"episode {episode} out of range for {len(self.episodes)} episodes")
        return int(self._offsets[episode])

    def locate(self, index: int) -> tuple[int, int]:
        """(episode number, step t) of sample ``index``."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        e = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return e, int(index - self._offsets[e])

    def _qpos(self, x: np.ndarray) -> torch.Tensor:
        if self.normalizer is not None:
            x = self.normalizer.normalize("qpos", x)
        return torch.as_tensor(np.asarray(x, dtype=np.float32))

    def batch(self, indices: Sequence[int]) -> dict:
        """The collated batch of samples ``indices``: ``default_collate([self[i] for i in indices])``,
        gathered at once from arrays loaded on first use (observations with images take the per-item path)."""
        if any(k.startswith("images/") for k in self.obs_keys):
            return default_collate([self[int(i)] for i in indices])
        idx = torch.as_tensor(np.asarray(indices, dtype=np.int64))
        if len(idx) and (int(idx.min()) < 0 or int(idx.max()) >= len(self)):
            raise IndexError(f"indices must lie in [0, {len(self)}), got {int(idx.min())}..{int(idx.max())}")
        if self._packed is None:
            self._packed = self._pack()
        return self._gather(self._packed, idx)

    def _steps(self) -> dict:
        """Every episode's normalized per-step arrays, concatenated in sample order (float32 tensors):
        the observations by key, 'qpos' and 'action'."""
        cat = lambda arrays: np.concatenate([np.asarray(a) for a in arrays])  # noqa: E731
        out = {"obs": {k: _obs_tensor(k, cat(ep.observation(k) for ep in self.episodes), self.normalizer)
                       for k in self.obs_keys},
               "qpos": self._qpos(cat(ep.qpos for ep in self.episodes))}
        act = cat(ep.action for ep in self.episodes)
        if self.normalizer is not None:
            act = self.normalizer.normalize("action", act)
        out["action"] = torch.as_tensor(np.asarray(act, dtype=np.float32))
        return out


class KeyposeDataset(_StepDataset):
    """T_keypose (eq. keypose_dataset): one sample per timestep t of every episode.

    Sample: ``{"obs": {key: (...)}, "last_keypose": (14,), "target_keypose": (14,),
    "episode", "t", "stage"}`` with last_keypose = k_j = q_{t_j} and target_keypose =
    k_{j+1} = q_{t_{j+1}} for t_j <= t < t_{j+1}. qpos-like values (observation 'qpos' and
    both keyposes) use the normalizer's 'qpos' statistics when a normalizer is given.
    """

    def __init__(self, episodes: Sequence[StagedEpisode], obs_keys: Sequence[str] = ("qpos",),
                 normalizer: Normalizer | None = None):
        super().__init__(episodes, obs_keys, normalizer, min_length=2)
        self._tables = [stage_table(ep.keyposes, ep.length) for ep in self.episodes]

    def __getitem__(self, index: int) -> dict:
        e, t = self.locate(index)
        ep, st = self.episodes[e], self._tables[e]
        return {"obs": {k: _obs_tensor(k, ep.observation(k)[t], self.normalizer) for k in self.obs_keys},
                "last_keypose": self._qpos(ep.qpos[st["last"][t]]),
                "target_keypose": self._qpos(ep.qpos[st["target"][t]]),
                "episode": e, "t": t, "stage": int(st["stage"][t])}

    def _pack(self) -> dict:
        p = self._steps()
        off = self._offsets[:-1]
        rows = lambda key: torch.as_tensor(np.concatenate([o + st[key] for o, st in zip(off, self._tables)]))  # noqa: E731
        p.update(last=rows("last"), target=rows("target"), t=torch.as_tensor(np.concatenate(
            [np.arange(ep.length) for ep in self.episodes])), stage=torch.as_tensor(np.concatenate(
                [np.asarray(st["stage"], dtype=np.int64) for st in self._tables])),
            episode=torch.as_tensor(np.repeat(np.arange(len(self.episodes)), np.diff(self._offsets))))
        return p

    def _gather(self, p: dict, idx: torch.Tensor) -> dict:
        return {"obs": {k: v[idx] for k, v in p["obs"].items()}, "last_keypose": p["qpos"][p["last"][idx]],
                "target_keypose": p["qpos"][p["target"][idx]], "episode": p["episode"][idx], "t": p["t"][idx],
                "stage": p["stage"][idx]}


class TrajectoryDataset(_StepDataset):
    """T_traj (eq. traj_dataset): one window per timestep t of every episode.

    Sample: ``{"obs": {key: (H_o, ...)}, "target_keypose": (14,), "action": (H, 14),
    "action_is_pad": (H,) bool, "episode", "t", "stage"}``: observations o_{t-H_o+1..t}
    (o_0 repeated before the start), k_{j+1} and a_{t..t+H-1} with the steps past the
    stage end (or, with ``pad='episode'``, the episode end) replaced by the last action before
    it (see :func:`trajectory_indices`). An episode needs
    at least H steps.
    """

    def __init__(self, episodes: Sequence[StagedEpisode], obs_keys: Sequence[str] = ("qpos",),
                 normalizer: Normalizer | None = None, obs_horizon: int = 2, horizon: int = 16, pad: str = "stage"):
        super().__init__(episodes, obs_keys, normalizer, min_length=max(horizon, obs_horizon, 2))
        self.obs_horizon, self.horizon, self.pad = int(obs_horizon), int(horizon), pad
        self._index = [trajectory_indices(ep.keyposes, ep.length, obs_horizon, horizon, pad) for ep in self.episodes]
        self._stage = [stage_table(ep.keyposes, ep.length)["stage"] for ep in self.episodes]

    def __getitem__(self, index: int) -> dict:
        e, t = self.locate(index)
        ep, ix = self.episodes[e], self._index[e]
        act = ep.action[ix["action"][t]]
        if self.normalizer is not None:
            act = self.normalizer.normalize("action", act)
        return {"obs": {k: _obs_tensor(k, ep.observation(k)[ix["obs"][t]], self.normalizer) for k in self.obs_keys},
                "target_keypose": self._qpos(ep.qpos[ix["target"][t]]),
                "action": torch.as_tensor(np.asarray(act, dtype=np.float32)),
                "action_is_pad": torch.as_tensor(ix["is_pad"][t]),
                "episode": e, "t": t, "stage": int(self._stage[e][t])}

    @property
    def windows(self) -> list[dict]:
        """Per episode, a copy of the step indices of its windows (:func:`trajectory_indices`): ``{"obs": (T, H_o),
        "action": (T, H), "is_pad": (T, H), "target": (T,)}``."""
        return [{k: np.array(v, copy=True) for k, v in ix.items()} for ix in self._index]

    def with_windows(self, windows: Sequence[dict]) -> "TrajectoryDataset":
        """A copy over the same episodes and normalizer whose samples gather ``windows`` (one dict per
        episode, shaped as :attr:`windows`, copied) instead of this dataset's; a ValueError names a window
        of the wrong shape or with a step outside its episode. Each sample's ``stage`` stays the stage of
        its step under the episode's keyposes."""
        import copy

        if len(windows) != len(self.episodes):
            raise ValueError(f"got windows for {len(windows)} episodes; the dataset has {len(self.episodes)}")
        out = []
        for ep, w in zip(self.episodes, windows):
            ix = {"obs": np.array(w["obs"], dtype=np.int64), "action": np.array(w["action"], dtype=np.int64),
                  "is_pad": np.array(w["is_pad"], dtype=bool), "target": np.array(w["target"], dtype=np.int64)}
            want = {"obs": (ep.length, self.obs_horizon), "action": (ep.length, self.horizon),
                    "is_pad": (ep.length, self.horizon), "target": (ep.length,)}
            bad = [f"{k} {ix[k].shape}" for k in want if ix[k].shape != want[k]]
            if bad:
                raise ValueError(f"episode {ep.name!r}: windows of shape {', '.join(bad)}; expected "
                                 + ", ".join(f"{k} {v}" for k, v in want.items()))
            for key in ("obs", "action", "target"):
                bad = np.nonzero((ix[key] < 0) | (ix[key] >= ep.length))
                if bad[0].size:
                    raise ValueError(f"episode {ep.name!r}: the {key} indices of the window at step {int(bad[0][0])} "
                                     f"take step {int(ix[key][tuple(b[0] for b in bad)])}, outside it (0..{ep.length - 1})")
            out.append(ix)
        new = copy.copy(self)
        new._index, new._packed = out, None
        return new

    def _pack(self) -> dict:
        p = self._steps()
        off = self._offsets[:-1]
        rows = lambda key: torch.as_tensor(np.concatenate([o + ix[key] for o, ix in zip(off, self._index)]))  # noqa: E731
        p.update(obs_rows=rows("obs"), action_rows=rows("action"), target=rows("target"),
                 is_pad=torch.as_tensor(np.concatenate([ix["is_pad"] for ix in self._index])),
                 t=torch.as_tensor(np.concatenate([np.arange(ep.length) for ep in self.episodes])),
                 stage=torch.as_tensor(np.concatenate([np.asarray(st, dtype=np.int64) for st in self._stage])),
                 episode=torch.as_tensor(np.repeat(np.arange(len(self.episodes)), np.diff(self._offsets))))
        return p

    def _gather(self, p: dict, idx: torch.Tensor) -> dict:
        obs_rows = p["obs_rows"][idx]
        return {"obs": {k: v[obs_rows] for k, v in p["obs"].items()}, "target_keypose": p["qpos"][p["target"][idx]],
                "action": p["action"][p["action_rows"][idx]], "action_is_pad": p["is_pad"][idx],
                "episode": p["episode"][idx], "t": p["t"][idx], "stage": p["stage"][idx]}


# --------------------------------------------------------------------------- from files


def load_demo_episodes(paths: Sequence, obs_keys: Sequence[str] = ("qpos",), cfg: KeyposeConfig | None = None,
                       task: str | None = None) -> list[StagedEpisode]:
    """Read episode files into :class:`StagedEpisode` s with their merged keyposes.

    Keyposes come from the file (stored by ``python -m bikc_lite keyposes``) or, when
    missing, are computed with ``cfg`` (default :meth:`KeyposeConfig.for_task` of ``task``,
    else of the task named by the file's attributes or folder) without writing anything.
    ``obs_keys``: 'qpos', 'qvel', 'object_poses', 'images/<camera>'.
    """
    from .data import check_task, episode_task, read_episode, read_keyposes
    from .keyposes_cli import episode_keyposes

    cams = [k.split("/", 1)[1] for k in obs_keys if k.startswith("images/")]
    out = []
    for path in paths:
        ep = read_episode(path, images=cams)
        if task is not None:
            check_task(ep, task)
        stored = read_keyposes(path)
        if stored is not None:
            kp, kp_cfg, source = stored["merged"], stored["config"], "stored"
        else:
            use = cfg or KeyposeConfig.for_task(task or episode_task(ep, Path(path).parent))
            try:
                kp, kp_cfg, source = episode_keyposes(ep, use).merged, use.to_dict(), "computed"
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from None
        obs = {}
        for key in obs_keys:
            if key == "qpos":
                continue
            if key.startswith("images/"):
                cam = key.split("/", 1)[1]
                images = getattr(ep, "images", None) or {}
                if cam not in images:
                    raise ValueError(f"{path}: no images from camera {cam!r}; it has {sorted(images) or 'no images'}")
                obs[key] = np.asarray(images[cam])
            else:
                arr = getattr(ep, key, None)
                if arr is None:
                    raise ValueError(f"{path}: no {key!r} array (observation {key!r} requested)")
                obs[key] = np.asarray(arr, dtype=np.float64).reshape(len(arr), -1)
        attrs = {k: (int(v) if k == "seed" else str(v)) for k, v in (getattr(ep, "attrs", None) or {}).items()
                 if k in ("seed", "order")}
        out.append(StagedEpisode(ep.qpos, ep.action, kp, obs, name=str(path), keypose_config=kp_cfg,
                                 keypose_source=source, attrs=attrs))
    return out


def keypose_summary(episodes: Sequence[StagedEpisode]) -> dict:
    """What found the keyposes of ``episodes``: ``{"configs": the distinct settings, "sources":
    {source: episodes}, "count_histogram": {keyposes per episode: episodes}}`` (recorded by ``train``)."""
    import json

    configs = []
    for ep in episodes:
        cfg = json.loads(json.dumps(ep.keypose_config))  # stored (lists) and computed (tuples) compare alike
        if cfg not in configs:
            configs.append(cfg)
    sources: dict[str, int] = {}
    counts: dict[int, int] = {}
    for ep in episodes:
        sources[ep.keypose_source] = sources.get(ep.keypose_source, 0) + 1
        counts[len(ep.keyposes)] = counts.get(len(ep.keyposes), 0) + 1
    return {"configs": configs, "sources": sources, "count_histogram": {str(k): counts[k] for k in sorted(counts)}}


def make_datasets(demos: str | Path, obs_keys: Sequence[str] = ("qpos",), val_fraction: float = 0.1,
                  seed: int = 0, obs_horizon: int = 2, horizon: int = 16, task: str | None = None,
                  cfg: KeyposeConfig | None = None, pad: str = "stage") -> dict:
    """Both datasets for the episodes of a folder, split by episode, normalized by training stats.

    Returns ``{"normalizer", "train_files", "val_files", "keypose": (train, val),
    "traj": (train, val), "keyposes": keypose_summary(...)}`` (a validation dataset is None
    when the split leaves no episode). With ``task``, an episode that records another task
    is refused (the error names the file and both tasks).
    """
    from .data import list_episodes

    files = list_episodes(Path(demos))  # FileNotFoundError naming the folder when missing or empty
    train_files, val_files = split_episodes(files, val_fraction, seed)
    train = load_demo_episodes(train_files, obs_keys, cfg, task)
    val = load_demo_episodes(val_files, obs_keys, cfg, task) if val_files else []
    norm = fit_normalizer(train, obs_keys)

    def both(eps):
        if not eps:
            return None, None
        return (KeyposeDataset(eps, obs_keys, norm),
                TrajectoryDataset(eps, obs_keys, norm, obs_horizon, horizon, pad))

    (ktr, ttr), (kva, tva) = both(train), both(val)
    return {"normalizer": norm, "train_files": train_files, "val_files": val_files,
            "keypose": (ktr, kva), "traj": (ttr, tva), "keyposes": keypose_summary(train + val)}


# --------------------------------------------------------------------------- fixed batches


def fixed_batches(dataset, n_batches: int, batch_size: int, seed: int = 0, *, keypose_set=None) -> list[dict]:
    """A fixed list of collated batches of distinct random samples (the same windows at every evaluation).

    ``n_batches * batch_size`` sample indices (at most all) drawn without replacement by a
    NumPy generator seeded with ``seed``, in batches of ``batch_size``. With ``keypose_set``
    (a :class:`KeyposeDataset` of the same episodes, one sample per step like ``dataset``),
    each batch also gets ``last_keypose (B, 14)`` = k_j of the same steps. Empty when
    ``dataset`` is None or empty.
    """
    if dataset is None or len(dataset) == 0:
        return []
    if keypose_set is not None and len(keypose_set) != len(dataset):
        raise ValueError(f"the datasets differ in size ({len(dataset)} vs {len(keypose_set)} samples); "
                         f"pairing needs the same episodes in both")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(dataset), size=min(len(dataset), n_batches * batch_size), replace=False)
    return [window_batch(dataset, idx[j:j + batch_size], keypose_set) for j in range(0, len(idx), batch_size)]


def window_batch(dataset, indices: Sequence[int], keypose_set=None) -> dict:
    """One collated batch of the given sample indices (with ``last_keypose`` from ``keypose_set``, if given)."""
    b = dataset.batch(indices)
    if keypose_set is not None:
        b["last_keypose"] = keypose_set.batch(indices)["last_keypose"]
    return b
