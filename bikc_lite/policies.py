"""BiKC and its baselines behind one policy interface (paper Sec. 4, Sec. 5, Appendix B).

- :class:`KeyposePredictor`, g_w(o, k): memory tokens from the observation (state tokens,
  or image feature-map cells with a 2-D sine position embedding), the current joint
  positions and the last keypose, each with a type embedding; one learned query attends
  to them through a pre-norm transformer decoder; output the next keypose (14-D,
  normalized). Trained with MSE (eq. keypose_loss).
- :class:`TrajectoryGenerator`, pi_theta(a | o, k): the FiLM 1-D UNet of
  :mod:`bikc_lite.nets` over an H-step action chunk, conditioned on the noise level, the
  observation history features and (BiKC only) an embedding of the target keypose.
  ``kind='bikc'`` and ``'cp'`` are consistency models trained with
  :func:`bikc_lite.consistency.ct_loss` (eq. traj_loss) and sampled in one step;
  ``'dp'`` is the same network as an epsilon-prediction DDPM sampled with DDIM.
- :class:`Policy`: ``reset()``, ``select_action(obs)``, ``predict_action_chunk(obs)``,
  ``loss(batch)``, :meth:`Policy.save` / :func:`load_policy` of one checkpoint folder,
  and BiKC's online keypose update (Sec. 4, Fig. 1): the target becomes the last keypose,
  and the predictor gives the next, when ||q - target|| < epsilon at a new chunk.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import __version__
from . import consistency as cm
from .config import Preset, get_preset, preset_from_dict
from .diffusion import DDPM
from .nets import ConditionalUnet1D, ImageEncoder, ResNetGN, StateEncoder, sine_position_2d
from .utils import atomic_path, versions, write_json

POLICY_KINDS = ("bikc", "cp", "dp")
OBS_MODES = ("state", "image")
CHECKPOINT_FORMAT = 1
QPOS_DIM = 14
OBJECT_DIMS = {"transfer_cube": 7, "insertion": 14}


def check_choice(name: str, value: str, valid) -> str:
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(valid)}")
    return value


def obs_keys_for(obs_mode: str, camera: str = "top") -> tuple[str, ...]:
    """Dataset observation keys of a mode: state = joints + object poses; image = joints + one camera."""
    check_choice("observation mode", obs_mode, OBS_MODES)
    return ("qpos", "object_poses") if obs_mode == "state" else ("qpos", f"images/{camera}")


def state_dim_for(task: str) -> int:
    """Size of the state observation: 14 joints + the object poses (7 per object)."""
    check_choice("task", task, tuple(OBJECT_DIMS))
    return QPOS_DIM + OBJECT_DIMS[task]


def _resize(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(..., 3, H, W)`` -> ``(..., 3, *size)`` by area/bilinear interpolation (no-op when equal)."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    out = F.interpolate(flat, size=size, mode="bilinear", align_corners=False, antialias=True)
    return out.reshape(*lead, *out.shape[-3:])


class ObservationEncoder(nn.Module):
    """Observation history dict -> features ``(B, out_dim)``.

    state: ``obs['qpos'] (B, H_o, 14)`` and ``obs['object_poses'] (B, H_o, D_obj)`` (normalized)
    through :class:`~bikc_lite.nets.StateEncoder`; image: ``obs['images/<camera>']
    (B, H_o, 3, H, W)`` in [0, 1] resized to ``cfg.image_size`` and ``obs['qpos']`` through
    :class:`~bikc_lite.nets.ImageEncoder`.
    """

    def __init__(self, obs_mode: str, task: str, cfg, history: int):
        super().__init__()
        self.obs_mode, self.cfg, self.history = obs_mode, cfg, history
        self.image_key = f"images/{cfg.camera}"
        if obs_mode == "state":
            # NOTE(bikc): the paper observes a top-camera image plus joints; the lesson default is the simulator state (joints + object poses).
            self.net = StateEncoder(state_dim_for(task), history, cfg.state_feat_dim)
        else:
            # NOTE(bikc): images are resized to policy.image_size with no random crop (the paper crops 240x320 to 220x300).
            self.net = ImageEncoder(history, cfg.image_feat_dim, QPOS_DIM, cfg.resnet_widths)
        self.out_dim = self.net.out_dim

    def forward(self, obs: dict) -> torch.Tensor:
        if self.obs_mode == "state":
            return self.net(torch.cat([obs["qpos"], obs["object_poses"]], dim=-1))
        return self.net(_resize(obs[self.image_key], self.cfg.image_size), obs["qpos"])


class TrajectoryGenerator(nn.Module):
    """pi_theta(a_t | o_t, k_{j+1}) (eq. traj_dataset / traj_loss) for BiKC, CP or DP.

    Actions are normalized chunks ``(B, H, 14)``; :meth:`sample` returns them clamped to [-1, 1].
    """

    def __init__(self, kind: str, task: str, obs_mode: str, preset: Preset):
        super().__init__()
        self.kind = check_choice("policy", kind, POLICY_KINDS)
        self.preset = preset
        cfg = preset.policy
        self.encoder = ObservationEncoder(obs_mode, task, cfg, cfg.obs_horizon)
        cond = self.encoder.out_dim
        if kind == "bikc":
            self.keypose_mlp = nn.Sequential(nn.Linear(QPOS_DIM, cfg.keypose_hidden), nn.Mish(),
                                             nn.Linear(cfg.keypose_hidden, cfg.keypose_emb_dim))
            cond += cfg.keypose_emb_dim
        self.unet = ConditionalUnet1D(QPOS_DIM, cond, cfg.down_dims, cfg.noise_emb_dim,
                                      cfg.kernel_size, cfg.n_groups)
        self.ddpm = DDPM(preset.diffusion) if kind == "dp" else None
        self.calls = 0
        """Network calls made by :meth:`sample` (counted, for the latency comparison)."""

    def condition(self, obs: dict, target_keypose: torch.Tensor | None = None) -> torch.Tensor:
        """The global condition ``(B, C)``: observation features [, keypose embedding for BiKC]."""
        c = self.encoder(obs)
        if self.kind == "bikc":
            if target_keypose is None:
                raise ValueError("the BiKC generator needs a target keypose (B, 14)")
            c = torch.cat([c, self.keypose_mlp(target_keypose)], dim=1)
        return c

    def _net(self, x, noise, cond):
        self.calls += 1
        return self.unet(x, noise, cond)

    def loss(self, batch: dict, step: int, total_steps: int, generator: torch.Generator | None = None):
        """Consistency-training loss (bikc, cp) or DDPM loss (dp) of a T_traj batch; (loss, info)."""
        cond = self.condition(batch["obs"], batch.get("target_keypose"))
        a = batch["action"]
        if self.kind == "dp":
            return self.ddpm.loss(self.unet, a, cond, generator=generator), {}
        loss, info = cm.ct_loss(self.unet, a, cond, step, total_steps, self.preset.consistency,
                                generator=generator)
        return loss, {"n_points": info.n_points}

    @torch.no_grad()
    def sample(self, obs: dict, target_keypose: torch.Tensor | None = None, *,
               generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """One chunk per batch element, ``(B, H, 14)`` normalized, in [-1, 1].

        CT (bikc, cp): one call, x = f(sigma_max z, sigma_max) (or ``steps`` Karras levels);
        DP: ``steps`` (default ``policy.ddim_steps``) DDIM calls.
        """
        cond = self.condition(obs, target_keypose)
        shape = (cond.shape[0], self.preset.policy.horizon, QPOS_DIM)
        if self.kind == "dp":
            return self.ddpm.sample(self._net, shape, cond, steps=steps or self.preset.policy.ddim_steps,
                                    sampler="ddim", generator=generator, device=cond.device)
        cc = self.preset.consistency
        if steps is None or steps == 1:
            sigmas = [cc.sigma_max]
        else:
            sigmas = cm.karras_sigmas(steps + 1, cc.sigma_min, cc.sigma_max, cc.rho).flip(0)[:steps].tolist()
        return cm.sample_multistep(self._net, shape, sigmas, cond, cc, generator=generator,
                                   device=cond.device, clip=True)


class _DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer that keeps its cross-attention weights."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.n1, self.n2, self.n3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, mem: torch.Tensor):
        h = self.n1(q)
        q = q + self.drop(self.self_attn(h, h, h, need_weights=False)[0])
        out, w = self.cross_attn(self.n2(q), mem, mem, need_weights=True)
        q = q + self.drop(out)
        q = q + self.drop(self.ffn(self.n3(q)))
        return q, w


class KeyposePredictor(nn.Module):
    """g_w(o_t, k_j) -> k_{j+1} (paper Sec. 4.1, eq. keypose_loss), normalized 14-D keyposes.

    Memory: observation tokens (state: Linear(D, n*d) split into n tokens; image: ResNet
    feature-map cells projected to d plus a 2-D sine position embedding), one token of the
    current joints, one of the last keypose; type embeddings 0/1/2. One learned query,
    ``layers`` pre-norm decoder layers, LayerNorm -> Linear(d, 14).
    """

    TYPES = ("observation", "joints", "last keypose")

    def __init__(self, task: str, obs_mode: str, preset: Preset):
        super().__init__()
        cfg = preset.policy
        d = cfg.predictor_dim
        self.obs_mode, self.cfg = obs_mode, cfg
        self.image_key = f"images/{cfg.camera}"
        if obs_mode == "state":
            self.state_dim = state_dim_for(task)
            self.obs_tokens = nn.Linear(self.state_dim, cfg.state_tokens * d)
        else:
            self.trunk = ResNetGN(cfg.resnet_widths, n_groups=cfg.n_groups)
            self.obs_tokens = nn.Conv2d(self.trunk.out_channels, d, 1)
        self.qpos_token = nn.Linear(QPOS_DIM, d)
        self.keypose_token = nn.Linear(QPOS_DIM, d)
        self.type_emb = nn.Embedding(3, d)
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.layers = nn.ModuleList([_DecoderLayer(d, cfg.predictor_heads, cfg.predictor_ffn, cfg.predictor_dropout)
                                     for _ in range(cfg.predictor_layers)])
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, QPOS_DIM))

    def memory(self, obs: dict, last_keypose: torch.Tensor) -> torch.Tensor:
        """Memory tokens ``(B, M, d)``: observation tokens, then joints, then last keypose."""
        d = self.cfg.predictor_dim
        if self.obs_mode == "state":
            state = torch.cat([obs["qpos"], obs["object_poses"]], dim=-1)
            tok = self.obs_tokens(state).view(state.shape[0], -1, d)
        else:
            fmap = self.obs_tokens(self.trunk(_resize(obs[self.image_key], self.cfg.image_size)))
            b, _, h, w = fmap.shape
            tok = fmap.flatten(2).transpose(1, 2) + sine_position_2d(h, w, d).to(fmap.device)
        tok = tok + self.type_emb.weight[0]
        q = (self.qpos_token(obs["qpos"]) + self.type_emb.weight[1]).unsqueeze(1)
        k = (self.keypose_token(last_keypose) + self.type_emb.weight[2]).unsqueeze(1)
        return torch.cat([tok, q, k], dim=1)

    def forward(self, obs: dict, last_keypose: torch.Tensor, *, return_attention: bool = False):
        """obs: current-step dict (``qpos (B, 14)``, ``object_poses`` or images ``(B, 3, H, W)``)."""
        mem = self.memory(obs, last_keypose)
        q = self.query.expand(mem.shape[0], -1, -1)
        weights = []
        for layer in self.layers:
            q, w = layer(q, mem)
            weights.append(w[:, 0])
        out = self.head(q[:, 0])
        return (out, torch.stack(weights, dim=1)) if return_attention else out

    def loss(self, batch: dict) -> torch.Tensor:
        """Mean squared error to the normalized next keypose (eq. keypose_loss, mean over elements)."""
        return F.mse_loss(self(batch["obs"], batch["last_keypose"]), batch["target_keypose"])


# --------------------------------------------------------------------------- the policy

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
    generator: TrajectoryGenerator
    normalizer: object
    predictor: KeyposePredictor | None = None
    device: str = "cpu"
    train_info: dict = field(default_factory=dict)
    seed: int = 0

    def __post_init__(self):
        check_choice("policy", self.kind, POLICY_KINDS)
        if self.kind == "bikc" and self.predictor is None:
            raise ValueError("a BiKC policy needs a keypose predictor")
        self.generator.to(self.device).eval()
        if self.predictor is not None:
            self.predictor.to(self.device).eval()
        self.reset()

    # -- state ------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Forget the observation history, the queued actions and the keypose targets."""
        self._history: list[dict] = []
        self._last_obs: dict | None = None
        self._queue: list[np.ndarray] = []
        self._step = 0
        self.last_keypose: np.ndarray | None = None
        self.target_keypose: np.ndarray | None = None
        self.keypose_events: list[KeyposeEvent] = []
        self.latencies_ms: list[float] = []
        self._gen = torch.Generator().manual_seed(self.seed if seed is None else seed)

    def _tensor_obs(self, raw: dict) -> dict:
        """One raw observation -> normalized tensors without a batch axis."""
        cfg = self.preset.policy
        out = {"qpos": torch.as_tensor(self.normalizer.normalize("qpos", np.asarray(raw["qpos"])), dtype=torch.float32)}
        if self.obs_mode == "state":
            out["object_poses"] = torch.as_tensor(
                self.normalizer.normalize("object_poses", np.asarray(raw["object_poses"]).reshape(-1)), dtype=torch.float32)
        else:
            images = raw.get("images") or {}
            if cfg.camera not in images:
                raise ValueError(f"image policy needs obs['images'][{cfg.camera!r}]; got cameras {sorted(images)}")
            img = torch.from_numpy(np.ascontiguousarray(images[cfg.camera])).float().div(255).permute(2, 0, 1)
            out[f"images/{cfg.camera}"] = _resize(img, cfg.image_size)
        return out

    def _batch(self, items: list[dict]) -> dict:
        return {k: torch.stack([it[k] for it in items]).unsqueeze(0).to(self.device) for k in items[0]}

    # -- acting -----------------------------------------------------------------------
    def observe(self, obs: dict) -> None:
        """Push one raw observation into the H_o-step history (called at every control step)."""
        self._history.append(self._tensor_obs(obs))
        self._history = self._history[-self.preset.policy.obs_horizon:]
        self._last_obs = obs

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict | None = None) -> np.ndarray:
        """A new raw action chunk ``(H, 14)`` from the history (``obs``, if given, is pushed first).

        BiKC first updates its target keypose: at the first call the last keypose is the
        current joint state and the predictor gives the first target; later, when
        ||q - target||_2 < ``policy.keypose_threshold`` (raw joints), the target becomes the
        last keypose and the predictor gives the next one.
        """
        t0 = time.perf_counter()
        if obs is not None:
            self.observe(obs)
        if not self._history:
            raise ValueError("predict_action_chunk needs an observation first")
        obs, cur = self._last_obs, self._history[-1]
        h = self.preset.policy.obs_horizon
        hist = [self._history[0]] * (h - len(self._history)) + self._history
        target = None
        if self.kind == "bikc":
            q = np.asarray(obs["qpos"], dtype=np.float64)
            if self.target_keypose is None:
                self.last_keypose = q.copy()
                self._predict_target(cur, np.inf)
            else:
                # NOTE(bikc): epsilon 0.15 instead of the official 0.25..0.35: at 0.3 lesson policies switch before the grasp closes (sweep in README).
                dev = float(np.linalg.norm(q - self.target_keypose))
                if dev < self.preset.policy.keypose_threshold:
                    self.last_keypose = self.target_keypose
                    self._predict_target(cur, dev)
            target = torch.as_tensor(self.normalizer.normalize("qpos", self.target_keypose),
                                     dtype=torch.float32).unsqueeze(0).to(self.device)
        chunk = self.generator.sample(self._batch(hist), target, generator=self._gen)[0]
        actions = self.normalizer.unnormalize("action", chunk.cpu().double().numpy())
        self.latencies_ms.append((time.perf_counter() - t0) * 1000)
        return actions

    def _predict_target(self, cur: dict, deviation: float) -> None:
        obs = {k: v.unsqueeze(0).to(self.device) for k, v in cur.items()}
        last = torch.as_tensor(self.normalizer.normalize("qpos", self.last_keypose),
                               dtype=torch.float32).unsqueeze(0).to(self.device)
        pred = self.predictor(obs, last)[0].cpu().double().numpy()
        self.target_keypose = self.normalizer.unnormalize("qpos", pred)
        self.keypose_events.append(KeyposeEvent(self._step, self.target_keypose.copy(), deviation))

    def select_action(self, obs: dict) -> np.ndarray:
        """The next raw action ``(14,)``; generates a new chunk every ``action_horizon`` steps.

        Every observation enters the history, so the generator sees o_{t-1}, o_t as in training.
        """
        self.observe(obs)
        if not self._queue:
            chunk = self.predict_action_chunk()
            self._queue = list(chunk[: self.preset.policy.action_horizon])
        self._step += 1
        return self._queue.pop(0)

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


def build_policy(kind: str, task: str, obs_mode: str, normalizer, preset: Preset | None = None,
                 device: str | None = None, seed: int = 0) -> Policy:
    """A freshly initialized policy of ``kind`` for ``task`` and ``obs_mode``."""
    preset = preset or get_preset()
    check_choice("policy", kind, POLICY_KINDS)
    check_choice("task", task, tuple(OBJECT_DIMS))
    check_choice("observation mode", obs_mode, OBS_MODES)
    torch.manual_seed(seed)
    gen = TrajectoryGenerator(kind, task, obs_mode, preset)
    pred = KeyposePredictor(task, obs_mode, preset) if kind == "bikc" else None
    return Policy(kind, task, obs_mode, preset, gen, normalizer, pred, device or default_device(), seed=seed)


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def load_policy(folder, *, task: str | None = None, obs: str | None = None, kind: str | None = None,
                device: str | None = None) -> Policy:
    """Load a checkpoint folder written by :meth:`Policy.save`.

    ``task`` / ``obs`` / ``kind``, when given, must match the checkpoint's; a checkpoint of
    another format version is refused. Errors name the folder and what differs.
    """
    from .datasets import Normalizer

    folder = Path(folder)
    meta_path, weights = folder / "policy.json", folder / "policy.pt"
    for p in (meta_path, weights):
        if not p.is_file():
            raise FileNotFoundError(f"{folder} is not a policy checkpoint: {p.name} is missing")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{folder}: checkpoint format {meta.get('format')!r} (bikc_lite {meta.get('library_version')}) "
                         f"is not the format {CHECKPOINT_FORMAT} this bikc_lite {__version__} reads; retrain it")
    for name, want in (("task", task), ("obs", obs), ("kind", kind)):
        if want is not None and meta[name] != want:
            raise ValueError(f"{folder}: checkpoint is for {name} {meta[name]!r}, but {want!r} was asked for")
    preset = preset_from_dict(meta["preset"])
    policy = build_policy(meta["kind"], meta["task"], meta["obs"], Normalizer.from_state_dict(meta["normalizer"]),
                          preset, device or default_device())
    state = torch.load(weights, map_location=policy.device, weights_only=True)
    policy.generator.load_state_dict(state["generator"])
    if policy.predictor is not None:
        policy.predictor.load_state_dict(state["predictor"])
    policy.train_info = meta.get("train", {})
    policy.generator.eval()
    if policy.predictor is not None:
        policy.predictor.eval()
    return policy
