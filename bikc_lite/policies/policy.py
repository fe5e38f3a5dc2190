"""The policy interface for closed-loop control, checkpoints, and BiKC's online keypose update.

:class:`Policy` (LeRobot's shape): ``reset()``, ``select_action(obs)``,
``predict_action_chunk(obs)``, ``loss(batch)``, :meth:`Policy.save` / :func:`load_policy` of
one checkpoint folder. With a keypose predictor (BiKC) it runs the paper's online loop
(Sec. 4, Fig. 1): at every new chunk, when ||q - target|| < epsilon, the target becomes
the last keypose and the predictor gives the next one.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..aloha import ARM_JOINTS
from ..config import Preset, preset_from_dict
from ..utils import atomic_path, versions, write_json
from .act import TemporalEnsemble
from .encoders import ObsSpec, resize_images
from .predictor import check_keypose_sampling  # noqa: F401  (re-exported)

CHECKPOINT_FORMAT = 1


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


@dataclass
class KeyposeEvent:
    """One target change of online BiKC."""

    step: int
    """Environment step at which the new target was predicted."""
    target: np.ndarray
    """The new target keypose, raw joint positions (14,)."""
    deviation: float
    """||q - old target|| when it was reached (inf at reset)."""


@dataclass
class Policy:
    """A trained policy for closed-loop control.

    Observations are the simulator's raw dicts (``qpos (14,)``, ``object_poses``, and
    ``images[camera] (H, W, 3) uint8`` in the image mode); actions are raw 14-D joint
    targets. Every ``action_horizon`` steps a new chunk of ``horizon`` actions is generated
    and its first ``action_horizon`` are executed.
    """

    kind: str
    task: str
    obs_mode: str
    preset: Preset
    generator: torch.nn.Module
    normalizer: object
    predictor: torch.nn.Module | None = None
    device: str = "cpu"
    train_info: dict = field(default_factory=dict)
    seed: int = 0
    keypose_threshold: float | None = None
    """epsilon of the online keypose update (raw joints); None: the preset's ``eval.keypose_threshold``."""
    first_keypose_threshold: float | None = None
    """epsilon for arriving at the first target only; None: the preset's ``eval.first_keypose_threshold`` (itself None: ``keypose_threshold``)."""
    action_smoothing: int | None = None
    """Moving-average window applied to each chunk before execution (1 = off); None: ``eval.action_smoothing``."""
    keypose_joints: str | None = None
    """Joints of the arrival test, 'all' or 'arms' (no grippers); None: ``eval.keypose_joints``."""
    temporal_ensemble: bool | None = None
    """For a generator with ``open_loop_steps`` (ACT): query every step and ensemble (True) or run each chunk open-loop; None: ``eval.temporal_ensemble``."""
    sampling_steps: int | None = None
    """Network calls per chunk (consistency: k-step sampling; DP: DDIM steps); None: the objective's default (1 for BiKC and CP)."""
    keypose_sampling: str | None = None
    """A modal keypose head's choice of each new target: 'sample' or 'mode'; None: the preset's ``eval.keypose_sampling``."""
    keypose_intervention: object | None = None
    """A :class:`bikc_lite.interventions.KeyposeIntervention` replacing or perturbing the predicted targets (None: the predictor's)."""

    def __post_init__(self):
        if self.keypose_threshold is None:
            self.keypose_threshold = self.preset.eval.keypose_threshold
        if not self.keypose_threshold > 0:
            raise ValueError(f"keypose_threshold must be > 0, got {self.keypose_threshold}")
        if self.first_keypose_threshold is None:
            self.first_keypose_threshold = self.preset.eval.first_keypose_threshold
        if self.first_keypose_threshold is not None and not self.first_keypose_threshold > 0:
            raise ValueError(f"first_keypose_threshold must be > 0 or None, got {self.first_keypose_threshold}")
        if self.action_smoothing is None:
            self.action_smoothing = self.preset.eval.action_smoothing
        check_smoothing(self.action_smoothing)
        if self.keypose_joints is None:
            self.keypose_joints = self.preset.eval.keypose_joints
        check_keypose_joints(self.keypose_joints)
        if self.temporal_ensemble is None:
            self.temporal_ensemble = self.preset.eval.temporal_ensemble
        if self.sampling_steps is not None:
            check_sampling_steps(self.sampling_steps)
        if self.keypose_sampling is None:
            self.keypose_sampling = self.preset.eval.keypose_sampling
        check_keypose_sampling(self.keypose_sampling)
        self.generator.to(self.device).eval()
        if self.predictor is not None:
            self.predictor.to(self.device).eval()
        self.reset()

    def __getstate__(self):
        """Pickled (for evaluation workers) without the episode state; the torch generator cannot be pickled."""
        state = dict(self.__dict__)
        state.pop("_rng", None)
        state.pop("_keypose_rng", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.reset()

    def to(self, device: str) -> "Policy":
        """Move the networks to ``device`` ('cpu', 'cuda', ...); observations follow them in :meth:`act`. Returns self."""
        self.device = str(device)
        self.generator.to(self.device)
        if self.predictor is not None:
            self.predictor.to(self.device)
        return self

    @property
    def modal_keypose(self) -> bool:
        """Whether the keypose predictor has a modal head, which draws its targets (``keypose_sampling`` applies)."""
        return self.predictor is not None and getattr(self.predictor, "head_kind", "mse") != "mse"

    @property
    def spec(self) -> ObsSpec:
        """The observation the networks were built for."""
        return self.generator.spec

    # -- state ------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Forget the observation history, the queued actions and the keypose targets."""
        self._history: list[dict] = []
        self._last_obs: dict | None = None
        self._queue: list[np.ndarray] = []
        self._ensemble = TemporalEnsemble(self.preset.eval.ensemble_m)
        self._step = 0
        self.last_keypose: np.ndarray | None = None
        self.target_keypose: np.ndarray | None = None
        self.keypose_events: list[KeyposeEvent] = []
        self.latencies_ms: list[float] = []
        self.keypose_calls: list[bool] = []
        """Per entry of ``latencies_ms``: whether that call also ran the keypose predictor."""
        self._rng = torch.Generator().manual_seed(self.seed if seed is None else seed)
        # a stream of its own for a modal keypose head's draws, so the generator's noise is the same whatever the head
        self._keypose_rng = torch.Generator().manual_seed(KEYPOSE_RNG_OFFSET + (self.seed if seed is None else seed))
        iv = self.keypose_intervention
        self._intervention = iv.start(self.task, self.seed if seed is None else seed) if iv is not None else None

    def obs_tensors(self, raw: dict) -> dict:
        """One raw observation -> normalized tensors without a batch axis (what the history holds)."""
        spec = self.spec
        out = {"qpos": torch.as_tensor(self.normalizer.normalize("qpos", np.asarray(raw["qpos"])), dtype=torch.float32)}
        if spec.mode == "state":
            out["object_poses"] = torch.as_tensor(
                self.normalizer.normalize("object_poses", np.asarray(raw["object_poses"]).reshape(-1)), dtype=torch.float32)
        else:
            images = raw.get("images") or {}
            if spec.camera not in images:
                raise ValueError(f"image policy needs obs['images'][{spec.camera!r}]; got cameras {sorted(images)}")
            img = torch.from_numpy(np.ascontiguousarray(images[spec.camera])).float().div(255).permute(2, 0, 1)
            out[spec.image_key] = resize_images(img, spec.image_size)
        return out

    def history_batch(self, history: list[dict]) -> dict:
        """The generator's observation input, a batch of one: the last ``obs_horizon`` entries of
        ``history`` (from :meth:`obs_tensors`), the oldest repeated while there are fewer."""
        if not history:
            raise ValueError("history_batch needs at least one observation")
        h = self.preset.policy.obs_horizon
        items = [history[0]] * (h - len(history)) + list(history[-h:])
        return {k: torch.stack([it[k] for it in items]).unsqueeze(0).to(self.device) for k in items[0]}

    # -- acting -----------------------------------------------------------------------
    def observe(self, obs: dict) -> None:
        """Push one raw observation into the H_o-step history (called at every control step)."""
        self._history.append(self.obs_tensors(obs))
        self._history = self._history[-self.preset.policy.obs_horizon:]
        self._last_obs = obs

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict | None = None) -> np.ndarray:
        """A new raw action chunk ``(H, 14)`` from the history (``obs``, if given, is pushed first).

        With a predictor (BiKC) the target keypose is updated first: at the first call the
        last keypose is the current joint state and the predictor gives the first target;
        later, when ||q - target||_2 < ``keypose_threshold`` (raw joints), the target
        becomes the last keypose and the predictor gives the next one.
        """
        t0 = time.perf_counter()
        n_events = len(self.keypose_events)
        hist, target = self.chunk_inputs(obs)
        chunk = self.generator.sample(hist, target, rng=self._rng, steps=self.sampling_steps)[0]
        actions = self.finish_chunk(chunk)
        self.latencies_ms.append((time.perf_counter() - t0) * 1000)
        self.keypose_calls.append(len(self.keypose_events) > n_events)
        return actions

    def finish_chunk(self, chunk: torch.Tensor) -> np.ndarray:
        """A sampled normalized chunk ``(H, 14)`` -> the raw actions to execute, smoothed over ``action_smoothing``."""
        return smooth_chunk(self.normalizer.unnormalize("action", chunk.cpu().double().numpy()),
                            self.action_smoothing)

    @torch.no_grad()
    def chunk_inputs(self, obs: dict | None = None) -> tuple[dict, torch.Tensor | None]:
        """What the generator is called with for the next chunk: the observation history as a batch
        of one and, for BiKC, the normalized target keypose ``(1, 14)`` (else None), after the
        arrival test of :meth:`predict_action_chunk` has updated the target."""
        if obs is not None:
            self.observe(obs)
        if not self._history:
            raise ValueError("predict_action_chunk needs an observation first")
        obs, cur = self._last_obs, self._history[-1]
        target = None
        if self.predictor is not None:
            q = np.asarray(obs["qpos"], dtype=np.float64)
            if self.target_keypose is None:
                self.last_keypose = q.copy()
                self._predict_target(cur, np.inf)
            else:
                # NOTE(bikc): epsilon 0.15 instead of the official 0.25..0.35: at 0.3 lesson policies switch before the grasp closes (sweep in docs/results.md).
                diff = q - self._arrival_keypose  # the target itself, unless an intervention tests another
                if self.keypose_joints == "arms":
                    # NOTE(bikc): eval.keypose_joints = 'arms' tests arrival on the 12 arm joints only (the paper: all 14, grippers included).
                    diff = diff[list(ARM_JOINTS)]
                dev = float(np.linalg.norm(diff))
                frozen = self.keypose_intervention is not None and self.keypose_intervention.frozen
                if dev < self.threshold_now() and not frozen:
                    self.last_keypose = self._arrival_keypose
                    self._predict_target(cur, dev)
            target = torch.as_tensor(self.normalizer.normalize("qpos", self.target_keypose),
                                     dtype=torch.float32).unsqueeze(0).to(self.device)
        return self.history_batch(self._history), target

    def threshold_now(self) -> float:
        """The epsilon the arrival test uses for the target in force: ``first_keypose_threshold``
        while the first predicted target is in force (when set), else ``keypose_threshold``."""
        # NOTE(bikc): eval.first_keypose_threshold (when set) relaxes epsilon for the first target only; the paper uses one epsilon for every target.
        if self.first_keypose_threshold is not None and len(self.keypose_events) == 1:
            return float(self.first_keypose_threshold)
        return float(self.keypose_threshold)

    def next_keypose(self, obs: dict, last: torch.Tensor) -> torch.Tensor:
        """The predictor's next keypose ``(B, 14)`` (normalized) from a batch of current observations and
        normalized last keyposes; a modal head draws it with ``keypose_sampling`` from the policy's own
        keypose generator (any other predictor module is called as ``predictor(obs, last)``)."""
        if self.modal_keypose:
            return self.predictor(obs, last, sampling=self.keypose_sampling, rng=self._keypose_rng)
        return self.predictor(obs, last)

    def _predict_target(self, cur: dict, deviation: float) -> None:
        obs = {k: v.unsqueeze(0).to(self.device) for k, v in cur.items()}
        last = torch.as_tensor(self.normalizer.normalize("qpos", self.last_keypose),
                               dtype=torch.float32).unsqueeze(0).to(self.device)
        pred = self.next_keypose(obs, last)[0].cpu().double().numpy()
        self.target_keypose = self.normalizer.unnormalize("qpos", pred)
        self._arrival_keypose = self.target_keypose
        if self.keypose_intervention is not None:
            self.target_keypose, self._arrival_keypose = self.keypose_intervention.target(
                self._intervention, len(self.keypose_events), self.target_keypose)
        self.keypose_events.append(KeyposeEvent(self._step, self.target_keypose.copy(), deviation))

    def select_action(self, obs: dict) -> np.ndarray:
        """The next raw action ``(14,)``; generates a new chunk every ``action_horizon`` steps.

        Every observation enters the history, so the generator sees o_{t-1}, o_t as in training.
        """
        self.observe(obs)
        return self.next_action()

    def begin_step(self, obs: dict) -> bool:
        """The first half of :meth:`select_action` (the lockstep interface the real-time wrappers
        share): the observation enters the history; returns whether this step needs a chunk."""
        self.observe(obs)
        return self.needs_chunk

    def end_step(self, obs: dict, chunk: np.ndarray | None = None) -> np.ndarray:
        """The second half: the step's action, from ``chunk`` (raw) when this step needs one and it is given."""
        return self.next_action(chunk)

    @property
    def needs_chunk(self) -> bool:
        """Whether the next :meth:`next_action` generates a chunk (every step with ensembling)."""
        return self.ensembling or not self._queue

    def next_action(self, chunk: np.ndarray | None = None) -> np.ndarray:
        """The next raw action once the observation is in the history; ``chunk`` (raw, from
        :meth:`finish_chunk`) is used instead of generating one when :attr:`needs_chunk` (batched rollouts)."""
        if self.ensembling:
            # ACT: a new chunk at every step; the action is the weighted mean of what every chunk
            # still covering this step predicts for it, oldest first
            self._ensemble.add(self._step, chunk if chunk is not None else self.predict_action_chunk())
            self._step += 1
            return self._ensemble.action(self._step - 1)
        if not self._queue:
            chunk = chunk if chunk is not None else self.predict_action_chunk()
            self._queue = list(chunk[: self.steps_per_chunk])
        self._step += 1
        return self._queue.pop(0)

    @property
    def ensembling(self) -> bool:
        """Whether actions come from temporal ensembling (ACT with ``temporal_ensemble``)."""
        return bool(self.temporal_ensemble) and self._open_loop_steps is not None

    @property
    def steps_per_chunk(self) -> int:
        """Actions executed from each chunk without ensembling: H_a, or ACT's whole chunk."""
        return self._open_loop_steps or self.preset.policy.action_horizon

    @property
    def _open_loop_steps(self) -> int | None:
        """The generator's own chunk execution length (ACT's model declares k; the chunk generators None)."""
        return getattr(self.generator, "open_loop_steps", None)

    def loss(self, batch: dict, step: int = 0, total_steps: int = 1) -> torch.Tensor:
        """The generator's training loss on a T_traj batch (see :meth:`TrajectoryGenerator.loss`)."""
        return self.generator.loss(batch, step, total_steps)[0]

    # -- checkpoints ------------------------------------------------------------------
    def save(self, folder) -> Path:
        """Write ``policy.pt`` (weights) and ``policy.json`` (everything needed to rebuild it)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(folder / "policy.pt") as tmp:
            torch.save({"generator": self.generator.state_dict(),
                        "predictor": self.predictor.state_dict() if self.predictor is not None else None}, tmp)
        write_json(folder / "policy.json", {
            "format": CHECKPOINT_FORMAT, "library_version": __version__, "kind": self.kind, "task": self.task,
            "obs": self.obs_mode, "preset": self.preset.to_dict(), "normalizer": self.normalizer.state_dict(),
            "train": self.train_info, "versions": versions()})
        return folder


KEYPOSE_RNG_OFFSET = 7_777_777
"""Added to an episode's seed to seed the keypose head's own generator (:meth:`Policy.reset`)."""


KEYPOSE_JOINTS = ("all", "arms")
"""Joint sets of BiKC's arrival test (:attr:`Policy.keypose_joints`)."""


def check_keypose_joints(value) -> str:
    """A valid arrival-test joint set: 'all' (the paper) or 'arms' (grippers left out)."""
    if value not in KEYPOSE_JOINTS:
        raise ValueError(f"keypose joints must be one of {', '.join(KEYPOSE_JOINTS)}; got {value!r}")
    return value


def check_sampling_steps(k, name: str = "sampling_steps") -> int:
    """A valid number of network calls per chunk: a whole number >= 1."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"{name} must be a whole number of network calls >= 1, got {k!r}")
    return k


def check_smoothing(window) -> int:
    """A valid moving-average window: an odd integer >= 1 (1 = no smoothing)."""
    if isinstance(window, bool) or not isinstance(window, int) or window < 1 or window % 2 == 0:
        raise ValueError(f"action smoothing must be an odd number of steps >= 1 (1 = off), got {window!r}")
    return window


def smooth_chunk(actions: np.ndarray, window: int) -> np.ndarray:
    """Centered moving average of a chunk ``(H, D)`` along time over ``window`` steps, edges repeated.

    y_t = mean(a_{t-w//2}, ..., a_{t+w//2}) with a_s = a_0 for s < 0 and a_{H-1} for s > H-1;
    ``window`` 1 returns the chunk unchanged.
    """
    check_smoothing(window)
    if window == 1:
        return actions
    # NOTE(bikc): each generated chunk may be smoothed along time before execution (eval.action_smoothing; the paper executes it as sampled): the CPU-sized generators' chunks jitter 2-3x the demos' from step to step (docs/diagnosis.md).
    half = window // 2
    padded = np.concatenate([np.repeat(actions[:1], half, 0), actions, np.repeat(actions[-1:], half, 0)])
    csum = np.concatenate([np.zeros((1, actions.shape[1])), np.cumsum(padded, axis=0)])
    return (csum[window:] - csum[:-window]) / window


def read_checkpoint_meta(folder) -> dict:
    """``policy.json`` of a checkpoint folder, checked: both files present, the format this version reads."""
    folder = Path(folder)
    meta_path, weights = folder / "policy.json", folder / "policy.pt"
    for p in (meta_path, weights):
        if not p.is_file():
            raise FileNotFoundError(f"{folder} is not a policy checkpoint: {p.name} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as exc:
        raise ValueError(f"{meta_path} is not valid JSON ({exc}); the checkpoint is damaged, retrain it") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{folder}: checkpoint format {meta.get('format')!r} (bikc_lite {meta.get('library_version')}) "
                         f"is not the format {CHECKPOINT_FORMAT} this bikc_lite {__version__} reads; retrain it")
    return meta


def load_policy(folder, *, task: str | None = None, obs_mode: str | None = None, kind: str | None = None,
                device: str | None = None) -> Policy:
    """Load a checkpoint folder written by :meth:`Policy.save`.

    ``task`` / ``obs_mode`` / ``kind``, when given, must match the checkpoint's; a checkpoint of
    another format version is refused. Errors name the folder and what differs.
    """
    from ..normalizer import Normalizer
    from .registry import build_policy

    folder = Path(folder)
    meta = read_checkpoint_meta(folder)
    for name, key, want in (("task", "task", task), ("observation mode", "obs", obs_mode), ("policy", "kind", kind)):
        if want is not None and meta[key] != want:
            raise ValueError(f"{folder}: checkpoint is for {name} {meta[key]!r}, but {want!r} was asked for")
    meta_path, weights = folder / "policy.json", folder / "policy.pt"
    try:
        preset = preset_from_dict(meta["preset"])
        normalizer = Normalizer.from_state_dict(meta["normalizer"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{meta_path} does not describe a policy this version can build ({type(exc).__name__}: "
                         f"{exc}); the checkpoint was edited or damaged, retrain it") from None
    policy = build_policy(meta["kind"], meta["task"], meta["obs"], normalizer, preset, device or default_device())
    try:
        state = dequantize_state(torch.load(weights, map_location=policy.device, weights_only=True))
        policy.generator.load_state_dict(state["generator"])
        if policy.predictor is not None:
            policy.predictor.load_state_dict(state["predictor"])
    except Exception as exc:  # truncated, foreign or mismatched weights: one line naming the file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{weights} cannot be loaded as the weights of the {meta['kind']} policy that "
                         f"{meta_path.name} describes ({first[:200]}); the checkpoint is damaged, retrain it") from None
    policy.train_info = meta.get("train", {})
    policy.generator.eval()
    if policy.predictor is not None:
        policy.predictor.eval()
    return policy


from ..weights import INT8_KEEP, INT8_SCALES, dequantize_state, quantize_state, quantize_tensor  # noqa: E402,F401  (re-exported)
