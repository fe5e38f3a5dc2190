"""The trajectory generator pi_theta(a | o, k) (paper Sec. 4.2 eq. traj_dataset, Sec. 4.3 eq. traj_loss).

A FiLM-conditioned 1-D UNet (:class:`bikc_lite.nets.ConditionalUnet1D`) over an H-step
action chunk, conditioned on the noise level and a global condition c = [observation
features, keypose embedding]; how it is trained and sampled is its objective
(:mod:`bikc_lite.policies.objectives`).

- BiKC: a keypose MLP embeds the target keypose k_{j+1} (14 -> hidden -> emb) and the
  objective is consistency training, sampled in one step.
- CP: the same without the keypose MLP.
- DP: CP's network with the diffusion objective, sampled with DDIM.
"""

from __future__ import annotations

import torch
from torch import nn

from ..aloha import QPOS_DIM
from ..nets import ConditionalUnet1D
from .encoders import ObservationEncoder, ObsSpec


def keypose_mlp(cfg) -> nn.Module:
    """The target-keypose embedding 14 -> keypose_hidden -> keypose_emb_dim (Mish between)."""
    return nn.Sequential(nn.Linear(QPOS_DIM, cfg.keypose_hidden), nn.Mish(),
                         nn.Linear(cfg.keypose_hidden, cfg.keypose_emb_dim))


class TrajectoryGenerator(nn.Module):
    """pi_theta(a_t | o_t[, k_{j+1}]) over normalized chunks ``(B, H, 14)``.

    ``encoder``: observation history -> ``(B, C_obs)``; ``keypose_mlp``: ``(B, 14)`` ->
    ``(B, C_k)`` or None (no keypose input); ``unet``: the denoiser over ``(B, H, 14)`` with a
    condition of C_obs + C_k numbers; ``objective``: its loss and sampler.
    :meth:`sample` returns chunks clamped to [-1, 1].
    """

    def __init__(self, encoder: nn.Module, unet: nn.Module, objective, horizon: int,
                 keypose_mlp: nn.Module | None = None):
        super().__init__()
        self.encoder = encoder
        self.keypose_mlp = keypose_mlp
        self.unet = unet
        self.objective = objective
        self.horizon = int(horizon)
        self.calls = 0
        """Network calls made by :meth:`sample` (counted, for the latency comparison)."""
        self.open_loop_steps = None
        """Actions executed from each chunk when not ensembling: None, the policy's H_a (ACT's model sets its own)."""

    @property
    def spec(self):
        """The observation spec the encoder was built for."""
        return self.encoder.spec

    @property
    def uses_keypose(self) -> bool:
        """Whether the chunk is conditioned on a target keypose (BiKC) or not (CP, DP)."""
        return self.keypose_mlp is not None

    def condition(self, obs: dict, target_keypose: torch.Tensor | None = None) -> torch.Tensor:
        """The global condition ``(B, C)``: observation features [, keypose embedding]."""
        c = self.encoder(obs)
        if self.keypose_mlp is not None:
            if target_keypose is None:
                raise ValueError("this generator is conditioned on a target keypose: pass target_keypose (B, 14)")
            c = torch.cat([c, self.keypose_mlp(target_keypose)], dim=1)
        return c

    def _net(self, x, noise, cond):
        self.calls += 1
        return self.unet(x, noise, cond)

    def loss(self, batch: dict, step: int, total_steps: int, rng: torch.Generator | None = None):
        """The objective's loss on a T_traj batch (``obs``, ``action``, ``target_keypose``); (loss, info dict)."""
        cond = self.condition(batch["obs"], batch.get("target_keypose"))
        teacher = getattr(self.objective, "teacher", None)
        if teacher is None:
            return self.objective.loss(self.unet, batch["action"], cond, step, total_steps, rng=rng)
        teacher_cond = teacher.condition(batch["obs"], batch.get("target_keypose"))
        return self.objective.loss(self.unet, batch["action"], cond, step, total_steps, rng=rng,
                                   teacher_cond=teacher_cond)

    @torch.no_grad()
    def sample(self, obs: dict, target_keypose: torch.Tensor | None = None, *,
               rng: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """One chunk per batch element, ``(B, H, 14)`` normalized, in [-1, 1], with ``steps`` network calls.

        ``target_keypose`` is ignored by a generator without a keypose input.
        """
        cond = self.condition(obs, target_keypose if self.uses_keypose else None)
        shape = (cond.shape[0], self.horizon, QPOS_DIM)
        return self.objective.sample(self._net, shape, cond, steps=steps, rng=rng, device=cond.device)


def build_generator(spec: ObsSpec, cfg, objective, *, with_keypose: bool) -> TrajectoryGenerator:
    """A freshly initialized generator for observation ``spec`` with the sizes of ``cfg`` (a PolicyConfig).

    Modules are created in a fixed order (encoder, keypose MLP, UNet) so a seed gives the same weights.
    """
    encoder = ObservationEncoder(spec, cfg, cfg.obs_horizon)
    kp = keypose_mlp(cfg) if with_keypose else None
    cond = encoder.out_dim + (cfg.keypose_emb_dim if with_keypose else 0)
    unet = ConditionalUnet1D(QPOS_DIM, cond, cfg.down_dims, cfg.noise_emb_dim, cfg.kernel_size, cfg.n_groups)
    return TrajectoryGenerator(encoder, unet, objective, cfg.horizon, kp)
