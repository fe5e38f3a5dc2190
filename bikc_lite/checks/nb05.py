"""Checkers for notebook 05 (the keypose-conditioned trajectory generator, paper Sec. 4.2-4.3).

Exercises: FiLM (a feature-wise scale and bias from the condition vector) and the
keypose-conditioned consistency-training loss of a T_traj batch. The checkers build small
seeded modules of their own (smoke sizes) and hand back the learner's function on a pass,
the reference otherwise, with the exercise's signature.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from .core import adapted_check, graded_check, raised

__all__ = ["check_film", "check_keypose_ct_loss", "check_traj_window", "reference_film", "reference_keypose_ct_loss",
           "reference_traj_window"]


def reference_film(x: torch.Tensor, cond: torch.Tensor, proj) -> torch.Tensor:
    """FiLM: ``proj(cond) (B, 2C)`` splits into scale and bias ``(B, C)``; y = scale * x + bias over ``(B, C, H)``."""
    scale, bias = proj(cond).unsqueeze(-1).chunk(2, dim=1)
    return scale * x + bias


def reference_keypose_ct_loss(generator, batch: dict, step: int, total_steps: int, rng: torch.Generator):
    """Eq. traj_loss for one T_traj batch: ``(loss, CTLossInfo)`` from :func:`bikc_lite.consistency.ct_loss`.

    The condition is [observation features, keypose embedding] ``(B, C)``; the UNet adds
    the noise-level embedding itself. The data are the normalized action chunks ``(B, H, 14)``.
    """
    from ..consistency import ct_loss

    cond = torch.cat([generator.encoder(batch["obs"]), generator.keypose_mlp(batch["target_keypose"])], dim=1)
    return ct_loss(generator.unet, batch["action"], cond, step, total_steps, generator.objective.cfg, rng=rng)


def check_film(fn: Callable, **kw) -> Callable:
    """Exercise: ``film(x (B, C, H), cond (B, D), proj) -> (B, C, H)``."""
    from ..nets import FiLM

    g = torch.Generator().manual_seed(3)
    cases = {}
    with torch.random.fork_rng():
        torch.manual_seed(30)
        for b, c, h, d in ((2, 4, 8, 6), (1, 16, 16, 10), (3, 3, 5, 2)):
            f = FiLM(d, c)
            with torch.no_grad():  # a bias far from zero, so scale and bias cannot be confused
                f.proj[1].bias[c:].add_(1.5)
            cases[f"x {(b, c, h)}, cond {(b, d)}"] = (
                (torch.randn(b, c, h, generator=g), torch.randn(b, d, generator=g), f.proj), {})
    return adapted_check("film", fn, reference_film, cases, **kw)


def check_keypose_ct_loss(fn: Callable, **kw) -> Callable:
    """Exercise: ``keypose_ct_loss(generator, batch, step, total_steps, rng) -> (loss, info)``.

    Each case calls the function with a fresh ``torch.Generator`` seeded the same for the
    learner and the reference; the loss and ``info.n_points`` (N(k)) are compared.
    """
    from ..aloha import task_spec
    from ..config import get_preset
    from ..policies import ConsistencyObjective, build_generator, obs_spec

    preset = get_preset("smoke")
    pc = preset.policy
    with torch.random.fork_rng():
        torch.manual_seed(50)
        gen = build_generator(obs_spec("transfer_cube", "state", pc), pc, ConsistencyObjective(preset.consistency),
                              with_keypose=True)
    g = torch.Generator().manual_seed(4)
    inputs = {}
    for b, step, total in ((4, 0, 50), (2, 25, 50), (3, 49, 50), (4, 7, 8)):
        batch = {"obs": {"qpos": torch.randn(b, pc.obs_horizon, 14, generator=g),
                         "object_poses": torch.randn(b, pc.obs_horizon, task_spec("transfer_cube").object_dim,
                                                     generator=g)},
                 "target_keypose": torch.rand(b, 14, generator=g) * 2 - 1,
                 "action": torch.rand(b, pc.horizon, 14, generator=g) * 2 - 1}
        inputs[f"batch {b}, step {step} of {total}"] = (gen, batch, step, total)

    def call(f):
        def run(label):
            gen_, batch, step, total = inputs[label]
            out = f(gen_, batch, step, total, torch.Generator().manual_seed(1000 + step))
            if isinstance(out, tuple) and len(out) == 2:
                return out[0], getattr(out[1], "n_points", out[1])
            return out
        return run

    cases = {label: ((label,), {}) for label in inputs}
    hints = [(raised("cannot be multiplied", "size mismatch", "Expected"),
              "the UNet expects a condition of C_obs + C_k numbers: the observation features and the keypose "
              "embedding, torch.cat([generator.encoder(batch['obs']), generator.keypose_mlp(batch['target_keypose'])], dim=1)"),
             (lambda a, k, e, got: not isinstance(got, BaseException) and isinstance(got, tuple) and len(got) == 2
              and got[1] == e[1],
              "N(k) matches but the loss does not: did you pass rng=rng to cm.ct_loss? The checker draws the pairs and "
              "the noise from the same seeded generator for you and for the reference")]
    res = adapted_check("keypose_ct_loss", call(fn), call(reference_keypose_ct_loss), cases,
                        atol=1e-6, rtol=1e-4, hints=hints, **kw)
    chosen = fn if res.check.passed else reference_keypose_ct_loss

    def wrapper(*a, **k):
        return chosen(*a, **k)

    wrapper.__name__ = getattr(chosen, "__name__", "keypose_ct_loss")
    wrapper.__doc__ = chosen.__doc__
    wrapper.check = res.check
    return wrapper


def reference_traj_window(keyposes, length: int, t: int, obs_horizon: int, horizon: int) -> dict:
    """One T_traj sample's indices (:func:`bikc_lite.datasets.trajectory_indices` at step ``t``):
    ``obs`` (H_o,), ``action`` (H,), ``is_pad`` (H,) as int arrays, ``target`` the step of k_{j+1}."""
    from ..datasets import trajectory_indices

    idx = trajectory_indices(np.asarray(keyposes), int(length), obs_horizon, horizon)
    return {"obs": idx["obs"][t].astype(np.int64), "action": idx["action"][t].astype(np.int64),
            "is_pad": idx["is_pad"][t].astype(np.int64), "target": int(idx["target"][t])}


def check_traj_window(fn: Callable, **kw) -> Callable:
    """Exercise: ``traj_window(keyposes, length, t, obs_horizon, horizon) -> dict`` (the T_traj padding rule)."""
    k = np.array([0, 167, 306, 399])
    cases = {
        "t = 0: the history before the start repeats o_0": (k, 400, 0, 2, 16),
        "t = 100, inside stage 0": (k, 400, 100, 2, 16),
        "t = 160, the window crosses the end of stage 0 (167)": (k, 400, 160, 2, 16),
        "t = 166, the last step of stage 0": (k, 400, 166, 2, 16),
        "t = 167, the first step of stage 1": (k, 400, 167, 2, 16),
        "t = 390, the last stage runs to the end of the episode": (k, 400, 390, 2, 16),
        "t = 399, the last step": (k, 400, 399, 2, 16),
        "H_o = 3, H = 8 on other keyposes": (np.array([0, 50, 120, 199]), 200, 45, 3, 8),
    }

    def call(f):
        def run(label):
            out = f(*cases[label])
            if not isinstance(out, dict):
                return out
            return {key: (np.asarray(v).astype(np.int64) if key != "target" else int(v)) for key, v in out.items()}
        return run

    return graded_check("traj_window", fn, reference_traj_window, call, list(cases), atol=0, rtol=0, **kw)
