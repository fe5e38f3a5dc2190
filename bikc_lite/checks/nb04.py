"""Checkers for notebook 04 (the keypose predictor g_w(o, k_j) -> k_{j+1}, paper Sec. 4.1).

The exercises take a :class:`~bikc_lite.policies.KeyposePredictor` as their first argument.
The checkers build small seeded predictors of their own (smoke sizes, state observations),
so they do not depend on the notebook's model, and hand back the learner's function (on a
pass) or the reference (otherwise) with the exercise's own signature.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch
import torch.nn.functional as F

from .core import adapted_check

__all__ = ["check_memory_tokens", "check_predictor_forward", "check_keypose_loss", "check_bins_keypose",
           "reference_memory_tokens", "reference_predictor_forward", "reference_keypose_loss", "reference_bins_keypose"]


# --------------------------------------------------------------------------- references

def reference_memory_tokens(model, obs: dict, last_keypose: torch.Tensor) -> torch.Tensor:
    """Memory ``(B, n + 2, d)`` of a state-observation predictor: [obs tokens, joints, last keypose].

    obs: ``qpos (B, 14)``, ``object_poses (B, D_obj)``; state = [qpos, object_poses] ->
    Linear(D, n*d) -> n tokens of size d; each token type adds its type embedding (0, 1, 2).
    """
    return model.memory(obs, last_keypose)


def reference_predictor_forward(model, obs: dict, last_keypose: torch.Tensor):
    """``(k_hat (B, 14), attention (B, layers, M))``: one learned query through the decoder layers."""
    return model(obs, last_keypose, return_attention=True)


def reference_keypose_loss(model, batch: dict) -> torch.Tensor:
    """Eq. keypose_loss on normalized keyposes, averaged over the batch and the 14 dimensions."""
    return F.mse_loss(model(batch["obs"], batch["last_keypose"]), batch["target_keypose"])


def reference_bins_keypose(logits: torch.Tensor, offsets: torch.Tensor, centers: torch.Tensor, u=None) -> torch.Tensor:
    """The bins head's keypose ``(B, 14)``: bin k drawn by inverting softmax(logits)'s cumulative sum at
    ``u`` (the first k whose cumulative probability exceeds u; ``u`` None: the most probable bin), then
    ``centers[k] + offsets[b, k]``."""
    from ..policies.predictor import bins_keypose

    return bins_keypose(logits, offsets, centers, u)


# --------------------------------------------------------------------------- cases

def _predictors():
    """Two small seeded state predictors (Transfer: 1 layer, 2 obs tokens; Insertion: 2 layers, 3 tokens)."""
    from ..config import get_preset
    from ..policies import KeyposePredictor, obs_spec

    smoke = get_preset("smoke")
    two = smoke.replace(policy=dataclasses.replace(smoke.policy, predictor_layers=2, state_tokens=3))
    out = {}
    with torch.random.fork_rng():
        for seed, (task, preset) in enumerate((("transfer_cube", smoke), ("insertion", two))):
            torch.manual_seed(100 + seed)
            m = KeyposePredictor(obs_spec(task, "state", preset.policy), preset.policy).eval()
            with torch.no_grad():  # visible type embeddings, so forgetting one shows
                m.type_emb.weight.mul_(10)
            out[task] = m
    return out


def _inputs(models, batch_sizes=(3, 1)):
    from ..aloha import task_spec

    g = torch.Generator().manual_seed(5)
    cases = {}
    for task, m in models.items():
        for b in batch_sizes:
            obs = {"qpos": torch.randn(b, 14, generator=g),
                   "object_poses": torch.randn(b, task_spec(task).object_dim, generator=g)}
            cases[f"{task} predictor ({len(m.layers)} layer(s)), batch {b}"] = (
                (m, obs, torch.randn(b, 14, generator=g)), {})
    return cases


def check_memory_tokens(fn: Callable, **kw) -> Callable:
    """Exercise: ``memory_tokens(model, obs, last_keypose) -> (B, n + 2, d)`` (state observations)."""
    def same_shape(a, k, expected, got):
        return not isinstance(got, BaseException) and tuple(torch.as_tensor(got).shape) == tuple(expected.shape)

    def which_token(a, k, expected, got):
        got = torch.as_tensor(got)
        bad = [i for i in range(expected.shape[1]) if not torch.allclose(got[:, i].float(), expected[:, i].float(), atol=1e-5)]
        n = expected.shape[1] - 2
        names = [f"observation token {i}" for i in range(n)] + ["the joints token", "the last-keypose token"]
        return (f"{', '.join(names[i] for i in bad[:4])} differ{'s' if len(bad) == 1 else ''} (tokens 0..{n - 1} are the "
                f"observation, {n} the joints, {n + 1} the last keypose; each type adds its own type embedding)")

    return adapted_check("memory_tokens", fn, reference_memory_tokens, _inputs(_predictors()),
                         hints=[(same_shape, which_token)], **kw)


def check_predictor_forward(fn: Callable, **kw) -> Callable:
    """Exercise: ``predictor_forward(model, obs, last_keypose) -> (k_hat (B, 14), attention (B, L, M))``."""
    return adapted_check("predictor_forward", fn, reference_predictor_forward, _inputs(_predictors()), **kw)


def check_keypose_loss(fn: Callable, **kw) -> Callable:
    """Exercise: ``keypose_loss(model, batch) -> scalar`` (MSE on normalized keyposes)."""
    g = torch.Generator().manual_seed(9)
    cases = {}
    for label, ((m, obs, last), _) in _inputs(_predictors(), batch_sizes=(4,)).items():
        batch = {"obs": obs, "last_keypose": last, "target_keypose": torch.rand(4, 14, generator=g) * 2 - 1}
        cases[label] = ((m, batch), {})
    return adapted_check("keypose_loss", fn, reference_keypose_loss, cases, **kw)


def check_bins_keypose(fn: Callable, **kw) -> Callable:
    """Exercise: ``bins_keypose(logits (B, K), offsets (B, K, 14), centers (K, 14), u (B,) or None) -> (B, 14)``."""
    g = torch.Generator().manual_seed(13)
    cases = {}
    for k, b in ((3, 6), (8, 5)):
        logits = torch.randn(b, k, generator=g) * 2
        offsets = torch.randn(b, k, 14, generator=g) * 0.1
        centers = torch.randn(k, 14, generator=g)
        u = torch.rand(b, generator=g)
        cases[f"{k} bins, batch {b}, drawn at u = {[round(x, 2) for x in u.tolist()]}"] = ((logits, offsets, centers, u), {})
        cases[f"{k} bins, batch {b}, the most probable bin (u None)"] = ((logits, offsets, centers, None), {})
    # a draw on the edge: u exactly at a cumulative probability belongs to the next bin
    edge = torch.log(torch.tensor([[0.25, 0.25, 0.5]]))
    cases["3 bins, u = 0.25 (exactly the first bin's cumulative probability)"] = (
        (edge, torch.zeros(1, 3, 14), torch.arange(3.0)[:, None].repeat(1, 14), torch.tensor([0.25])), {})
    return adapted_check("bins_keypose", fn, reference_bins_keypose, cases, **kw)
