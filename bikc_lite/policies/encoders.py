"""What a policy observes, and how observations become network inputs.

- :class:`ObsSpec`: the observation of one task in one mode, made once by :func:`obs_spec`
  (the single place that maps a task and an observation mode to dimensions): 'state' =
  the 14 joints plus the object poses (``state_dim`` numbers per step), 'image' = the 14
  joints plus one camera image.
- :class:`ObservationEncoder`: the trajectory generator's encoder of an H_o-step
  observation history into one feature vector (Diffusion Policy's global condition).
- :func:`observation_token_layers` / :func:`observation_tokens`: the keypose predictor's
  observation memory tokens.

Every ``if`` on the observation mode lives in this module; the networks take dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..aloha import QPOS_DIM, check_choice, task_spec
from ..nets import ImageEncoder, ResNetGN, StateEncoder, sine_position_2d

OBS_MODES = ("state", "image")
"""Observation modes: the simulator state, or one camera image (the paper's input)."""


@dataclass(frozen=True)
class ObsSpec:
    """The observation a policy is built for."""

    mode: str
    """'state' or 'image'."""
    state_dim: int
    """Numbers per step of the state observation (14 joints + 7 per object); unused by 'image'."""
    camera: str = "top"
    """Camera of the image mode."""
    image_size: tuple[int, int] = (240, 320)
    """(height, width) images are resized to before the image encoder."""

    @property
    def image_key(self) -> str:
        """Dataset / batch key of the camera images, ``'images/<camera>'``."""
        return f"images/{self.camera}"

    @property
    def keys(self) -> tuple[str, ...]:
        """Dataset observation keys: state = joints + object poses; image = joints + one camera."""
        return ("qpos", "object_poses") if self.mode == "state" else ("qpos", self.image_key)


def obs_spec(task: str, obs_mode: str, policy_cfg) -> ObsSpec:
    """The :class:`ObsSpec` of ``task`` in ``obs_mode`` with the camera and image size of ``policy_cfg``.

    Raises a ValueError naming the valid tasks or modes.
    """
    check_choice("observation mode", obs_mode, OBS_MODES)
    return ObsSpec(obs_mode, task_spec(task).state_dim, policy_cfg.camera, tuple(policy_cfg.image_size))


def obs_keys_for(obs_mode: str, camera: str = "top") -> tuple[str, ...]:
    """Dataset observation keys of a mode (see :attr:`ObsSpec.keys`)."""
    check_choice("observation mode", obs_mode, OBS_MODES)
    return ObsSpec(obs_mode, 0, camera).keys


def resize_images(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(..., 3, H, W)`` -> ``(..., 3, *size)`` by antialiased bilinear interpolation (no-op when equal)."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    out = F.interpolate(flat, size=size, mode="bilinear", align_corners=False, antialias=True)
    return out.reshape(*lead, *out.shape[-3:])


def state_vector(obs: dict) -> torch.Tensor:
    """The state observation ``[qpos, object_poses]`` along the last axis."""
    return torch.cat([obs["qpos"], obs["object_poses"]], dim=-1)


class ObservationEncoder(nn.Module):
    """Observation history dict -> features ``(B, out_dim)``.

    state: ``obs['qpos'] (B, H_o, 14)`` and ``obs['object_poses'] (B, H_o, D_obj)`` (normalized)
    through :class:`~bikc_lite.nets.StateEncoder`; image: ``obs['images/<camera>']
    (B, H_o, 3, H, W)`` in [0, 1] resized to ``spec.image_size`` and ``obs['qpos']`` through
    :class:`~bikc_lite.nets.ImageEncoder`.
    """

    def __init__(self, spec: ObsSpec, cfg, history: int):
        super().__init__()
        self.spec, self.history = spec, history
        if spec.mode == "state":
            # NOTE(bikc): the paper observes a top-camera image plus joints; the lesson default is the simulator state (joints + object poses).
            self.net = StateEncoder(spec.state_dim, history, cfg.state_feat_dim)
        else:
            # NOTE(bikc): images are resized to policy.image_size with no random crop (the paper crops 240x320 to 220x300).
            self.net = ImageEncoder(history, cfg.image_feat_dim, QPOS_DIM, cfg.resnet_widths, cfg.n_groups)
        self.out_dim = self.net.out_dim

    def forward(self, obs: dict) -> torch.Tensor:
        if self.spec.mode == "state":
            return self.net(state_vector(obs))
        return self.net(resize_images(obs[self.spec.image_key], self.spec.image_size), obs["qpos"])


def observation_token_layers(spec: ObsSpec, cfg, d: int) -> tuple[nn.Module | None, nn.Module]:
    """``(trunk, projection)`` of the predictor's observation tokens at width ``d``.

    state: no trunk; Linear(state_dim, state_tokens * d), split into ``state_tokens`` tokens.
    image: a :class:`~bikc_lite.nets.ResNetGN` trunk and a 1x1 convolution to ``d`` channels.
    """
    if spec.mode == "state":
        return None, nn.Linear(spec.state_dim, cfg.state_tokens * d)
    trunk = ResNetGN(cfg.resnet_widths, n_groups=cfg.n_groups)
    return trunk, nn.Conv2d(trunk.out_channels, d, 1)


def observation_tokens(spec: ObsSpec, trunk, proj, obs: dict, d: int) -> torch.Tensor:
    """Observation memory tokens ``(B, n, d)`` of a current-step observation dict.

    state: the projected state split into n = state_tokens tokens; image: the feature-map
    cells of the resized image (n = h * w) plus a 2-D sine position embedding.
    """
    if spec.mode == "state":
        state = state_vector(obs)
        return proj(state).view(state.shape[0], -1, d)
    fmap = proj(trunk(resize_images(obs[spec.image_key], spec.image_size)))
    _, _, h, w = fmap.shape
    return fmap.flatten(2).transpose(1, 2) + sine_position_2d(h, w, d).to(fmap.device)
