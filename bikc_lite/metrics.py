"""Offline measurements of the policies' networks, used by ``train`` and the notebooks alike.

Batches are dicts of tensors as collated from :mod:`bikc_lite.datasets` (``obs`` a dict of
``(B, H_o, ...)`` for T_traj windows or ``(B, ...)`` for T_keypose samples; keyposes and
actions normalized); "raw" means joint units (radians, grippers 0..1).

- Trajectory generator: :func:`action_error` (one sampled chunk per held-out window
  against the demonstrated one), :func:`sample_chunks`, :func:`keypose_sensitivity`,
  :func:`capture_film`; timing: :func:`time_sampler`, :func:`latency_rows`.
- Keypose predictor: :func:`keypose_error`, :func:`keypose_error_by_stage`,
  :func:`stage_mean_targets`, :func:`predictor_trace`, :func:`attention_by_type`,
  :func:`input_shuffle_errors`.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import torch
from torch.utils.data import default_collate

from .utils import time_call


def _to(batch, device):
    if device is None:
        return batch
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


# --------------------------------------------------------------------------- trajectory generator

@torch.no_grad()
def action_error(generator, batches: Iterable[dict], normalizer, *, keypose: str = "true", predictor=None,
                 steps: int | None = None, seed: int = 0, action_horizon: int = 8, device=None) -> dict:
    """One sampled chunk per held-out window against the demonstrated one.

    keypose: 'true' (k_{j+1} from the data) or 'predicted' (g_w(o_t, k_j) with the true
    last keypose; needs ``predictor`` and batches with ``last_keypose``); ignored by a
    generator without keypose input. The noise comes from one torch generator seeded
    with ``seed``. Returns ``{"action_mse_normalized": mean (x - a)^2 in the normalized
    space, "action_mae_raw": mean |x - a| in raw units, "executed_action_mae_raw": the same
    over the first ``action_horizon`` actions, "action_mae_raw_per_stage": {stage: value}}``;
    ``{}`` when there are no batches.
    """
    if keypose not in ("true", "predicted"):
        raise ValueError(f"keypose must be 'true' or 'predicted', got {keypose!r}")
    rng = torch.Generator().manual_seed(seed)
    mse, mae, ex, per = [], [], [], {}
    for b in batches:
        b = _to(b, device)
        tk = None
        if generator.uses_keypose:
            if keypose == "true":
                tk = b["target_keypose"]
            else:
                if predictor is None:
                    raise ValueError("keypose='predicted' needs the keypose predictor")
                tk = predictor({k: v[:, -1] for k, v in b["obs"].items()}, b["last_keypose"])
        pred = generator.sample(b["obs"], tk, rng=rng, steps=steps)
        mse.append(((pred - b["action"]) ** 2).mean().item())
        err = np.abs(normalizer.unnormalize("action", _numpy(pred)) - normalizer.unnormalize("action", _numpy(b["action"])))
        mae.append(err.mean())
        ex.append(err[:, :action_horizon].mean())
        for s, e in zip(b["stage"].tolist(), err.mean(axis=(1, 2))):
            per.setdefault(int(s), []).append(float(e))
    if not mse:
        return {}
    return {"action_mse_normalized": float(np.mean(mse)), "action_mae_raw": float(np.mean(mae)),
            "executed_action_mae_raw": float(np.mean(ex)),
            "action_mae_raw_per_stage": {s: float(np.mean(v)) for s, v in sorted(per.items())}}


@torch.no_grad()
def sample_chunks(generator, batch: dict, n_samples: int = 1, seed: int = 0, *, target=None,
                  steps: int | None = None) -> torch.Tensor:
    """``n_samples`` chunks per window: ``(n_samples, B, H, 14)``, normalized, in [-1, 1].

    ``target`` replaces the batch's ``target_keypose`` (normalized ``(B, 14)``), e.g. a keypose
    changed by hand; ignored by CP and DP. The same ``seed`` gives the same noise (drawn on the
    CPU, whatever the generator's device). The batch is moved to the generator's device and the
    chunks come back on the CPU.
    """
    dev = next(generator.parameters()).device
    rng = torch.Generator().manual_seed(seed)
    tk = batch.get("target_keypose") if target is None else target
    tk = tk.to(dev) if generator.uses_keypose else None
    obs = {k: v.to(dev) for k, v in batch["obs"].items()}
    return torch.stack([generator.sample(obs, tk, rng=rng, steps=steps).cpu() for _ in range(n_samples)])


def _arm_steps(raw: np.ndarray) -> np.ndarray:
    """Mean |a_{t+1} - a_t| over the 12 arm joints of raw chunks ``(B, H, 14)``, per chunk ``(B,)``."""
    from .aloha import ARM_JOINTS

    arms = raw[..., list(ARM_JOINTS)]
    return np.abs(np.diff(arms, axis=1)).mean(axis=(1, 2))


@torch.no_grad()
def chunk_jitter(generator, batches: Iterable[dict], normalizer, *, steps: int | None = None,
                 seed: int = 0, device=None) -> dict:
    """How much sampled chunks move from step to step, against the demonstrated chunks of the same windows.

    The step of a chunk is mean |a_{t+1} - a_t| over its 12 arm joints (raw radians, grippers
    left out). Returns ``{"sampled_rad_per_step", "demo_rad_per_step", "ratio"}`` (ratio =
    sampled / demo: 1 is as smooth as the demonstrations); ``{}`` without batches.
    """
    rng = torch.Generator().manual_seed(seed)
    got, ref = [], []
    for b in batches:
        b = _to(b, device)
        tk = b.get("target_keypose") if generator.uses_keypose else None
        pred = generator.sample(b["obs"], tk, rng=rng, steps=steps)
        got.append(_arm_steps(normalizer.unnormalize("action", _numpy(pred))))
        ref.append(_arm_steps(normalizer.unnormalize("action", _numpy(b["action"]))))
    if not got:
        return {}
    s, d = float(np.concatenate(got).mean()), float(np.concatenate(ref).mean())
    return {"sampled_rad_per_step": s, "demo_rad_per_step": d, "ratio": s / d if d > 0 else float("nan")}


def _consistency_parts(generator):
    objective = getattr(generator, "objective", None)
    if getattr(objective, "name", None) != "consistency":
        raise ValueError(f"this measure needs a consistency generator (BiKC or CP); got "
                         f"{type(generator).__name__} with objective {getattr(objective, 'name', objective)!r}")
    return objective.cfg


@torch.no_grad()
def noise_dependence(generator, batches: Iterable[dict], normalizer, *, seed: int = 0, device=None) -> dict:
    """How much a one-step chunk depends on its initial noise: f(sigma_max z) against f(-sigma_max z).

    For a deterministic demonstrator the ideal one-step map ignores z. Returns
    ``{"antithetic_mae_raw": mean |f(z) - f(-z)|, "mae_raw": mean |f(z) - demo|}`` (raw units,
    all 14 joints), so the first can be read against the second.
    """
    from . import consistency as cm

    cfg = _consistency_parts(generator)
    rng = torch.Generator().manual_seed(seed)
    anti, err = [], []
    for b in batches:
        b = _to(b, device)
        tk = b.get("target_keypose") if generator.uses_keypose else None
        cond = generator.condition(b["obs"], tk)
        z = torch.randn(b["action"].shape, generator=rng).to(cond.device)
        sig = torch.full((z.shape[0],), cfg.sigma_max, device=cond.device)
        f_pos = cm.denoise(generator.unet, cfg.sigma_max * z, sig, cond, cfg).clamp(-1, 1)
        f_neg = cm.denoise(generator.unet, -cfg.sigma_max * z, sig, cond, cfg).clamp(-1, 1)
        raw = lambda x: normalizer.unnormalize("action", _numpy(x))  # noqa: E731
        anti.append(np.abs(raw(f_pos) - raw(f_neg)).mean())
        err.append(np.abs(raw(f_pos) - raw(b["action"])).mean())
    if not anti:
        return {}
    return {"antithetic_mae_raw": float(np.mean(anti)), "mae_raw": float(np.mean(err))}


@torch.no_grad()
def denoising_error(generator, batches: Sequence[dict], normalizer, sigmas: Sequence[float] | None = None, *,
                    seed: int = 0, device=None) -> list[dict]:
    """The consistency function's error |f(x + sigma z, sigma) - x| at each noise level, on held-out windows.

    ``sigmas`` default: 13 levels log-spaced over (sigma_min, sigma_max], which lie mostly off a
    coarse training grid. Returns rows ``{"sigma", "mae_raw", "on_grid"}``, ``on_grid`` True where
    sigma is (to 1e-6 relative) a level of the final 'ct' training grid (None under 'ect').
    """
    from . import consistency as cm

    cfg = _consistency_parts(generator)
    if sigmas is None:
        sigmas = np.geomspace(cfg.sigma_min * 5, cfg.sigma_max, 13).tolist()
    grid = cm.training_levels(cfg)
    rows = []
    for s in sigmas:
        s = float(s)
        if not cfg.sigma_min < s <= cfg.sigma_max * (1 + 1e-9):
            raise ValueError(f"sigma {s} lies outside ({cfg.sigma_min}, {cfg.sigma_max}]")
        rng = torch.Generator().manual_seed(seed)
        errs = []
        for b in batches:
            b = _to(b, device)
            tk = b.get("target_keypose") if generator.uses_keypose else None
            cond = generator.condition(b["obs"], tk)
            x = b["action"]
            z = torch.randn(x.shape, generator=rng).to(x.device)
            out = cm.denoise(generator.unet, x + s * z, torch.full((x.shape[0],), s, device=x.device), cond, cfg)
            errs.append(np.abs(normalizer.unnormalize("action", _numpy(out.clamp(-1, 1)))
                               - normalizer.unnormalize("action", _numpy(x))).mean())
        on = None if grid is None else bool((torch.abs(grid / s - 1) < 1e-6).any())
        rows.append({"sigma": s, "mae_raw": float(np.mean(errs)), "on_grid": on})
    return rows


def generator_report(generator, batches: Sequence[dict], normalizer, *, action_horizon: int = 8,
                     device=None, steps_list: Sequence[int] = (1, 2)) -> dict:
    """The offline measures of a trajectory generator in one dict (what ``train.json`` stores as "offline").

    ``action_error`` and ``chunk_jitter`` at each number of sampling steps in ``steps_list``
    (consistency) or at the objective's default (diffusion, ACT), and, for consistency
    generators, ``noise_dependence`` and ``denoising_error``.
    """
    out = dict(action_error(generator, batches, normalizer, action_horizon=action_horizon, device=device))
    if not out:
        return out
    out["jitter"] = chunk_jitter(generator, batches, normalizer, device=device)
    objective = getattr(generator, "objective", None)
    if getattr(objective, "name", None) == "consistency":
        def at(k):  # the default number of steps was measured above
            if k == objective.default_steps:
                return {"action_mae_raw": out["action_mae_raw"], "jitter_ratio": out["jitter"]["ratio"]}
            return {"action_mae_raw": action_error(generator, batches, normalizer, steps=k,
                                                   device=device)["action_mae_raw"],
                    "jitter_ratio": chunk_jitter(generator, batches, normalizer, steps=k, device=device)["ratio"]}

        out["by_steps"] = {str(k): at(k) for k in steps_list}
        out["noise_dependence"] = noise_dependence(generator, batches, normalizer, device=device)
        out["denoising_error"] = denoising_error(generator, batches, normalizer, device=device)
    return out


@torch.no_grad()
def keypose_sensitivity(generator, batches: Sequence[dict], normalizer, seed: int = 0) -> dict:
    """How much a BiKC chunk depends on the keypose input, against how much on the noise.

    For every held-out window: x(z, k) with the true keypose, x(z', k) with other noise,
    and x(z, k_other) with the keypose of another window of the batch (a fixed
    permutation). Returns mean |difference| in raw action units, ``"noise"`` and
    ``"keypose"``, and the mean |error| against the demonstration for the true and the
    swapped keypose, ``"mae_true"`` and ``"mae_swapped"``.
    """
    rng = np.random.default_rng(seed)
    acc = {"noise": [], "keypose": [], "mae_true": [], "mae_swapped": []}
    raw = lambda x: normalizer.unnormalize("action", x.double().numpy())  # noqa: E731
    for i, b in enumerate(batches):
        perm = torch.as_tensor(rng.permutation(b["action"].shape[0]))
        base = raw(sample_chunks(generator, b, 1, seed + i)[0])
        other_noise = raw(sample_chunks(generator, b, 1, seed + i + 10_000)[0])
        swapped = raw(sample_chunks(generator, b, 1, seed + i, target=b["target_keypose"][perm])[0])
        demo = raw(b["action"])
        acc["noise"].append(np.abs(other_noise - base).mean())
        acc["keypose"].append(np.abs(swapped - base).mean())
        acc["mae_true"].append(np.abs(base - demo).mean())
        acc["mae_swapped"].append(np.abs(swapped - demo).mean())
    return {k: float(np.mean(v)) for k, v in acc.items()}


@torch.no_grad()
def capture_film(generator, batch: dict, target=None, *, block: int = 0, seed: int = 0):
    """Scale and bias ``(B, C)`` of the first down-level residual block ``block`` (0 or 1) during a one-step sample.

    ``target``: normalized keypose ``(B, 14)`` replacing the batch's (BiKC only).
    """
    film = generator.unet.down[0][block].film
    got = {}
    handle = film.proj.register_forward_hook(lambda mod, inp, out: got.setdefault("out", out.detach()))
    try:
        sample_chunks(generator, batch, 1, seed, target=target)
    finally:
        handle.remove()
    scale, bias = got["out"].chunk(2, dim=1)
    return scale, bias


@torch.no_grad()
def time_sampler(generator, obs: dict, target=None, *, steps: int | None = None, repeats: int = 20,
                 warmup: int = 2) -> dict:
    """Median wall time of one ``generator.sample`` call at the batch size of ``obs``.

    Returns ``{"median_ms", "p90_ms", "calls"}`` where calls = network calls per sample (counted),
    timed by :func:`bikc_lite.utils.time_call`.
    """
    tk = target if generator.uses_keypose else None
    c0 = generator.calls
    r = time_call(lambda: generator.sample(obs, tk, steps=steps), repeats=repeats, warmup=warmup)
    return {**r, "calls": (generator.calls - c0) // (repeats + warmup)}


def latency_rows(generators: dict, obs: dict, target, settings: Sequence[tuple[str, str, int | None]], *,
                 repeats: int = 20, batches: Sequence[dict] | None = None, normalizer=None) -> list[dict]:
    """Time (and, with ``batches``, score) each ``(label, generator name, steps)`` setting at batch 1.

    Returns rows ``{"sampler", "calls", "median_ms", "p90_ms"[, "mae_raw"]}``.
    """
    rows = []
    for label, name, steps in settings:
        gen = generators[name]
        r = time_sampler(gen, obs, target, steps=steps, repeats=repeats)
        row = {"sampler": label, "calls": r["calls"], "median_ms": r["median_ms"], "p90_ms": r["p90_ms"]}
        if batches is not None:
            row["mae_raw"] = action_error(gen, batches, normalizer, steps=steps)["action_mae_raw"]
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- keypose predictor

@torch.no_grad()
def _keypose_pass(predictor, batches: Iterable[dict], normalizer, device=None, sampling: str | None = None):
    """Per held-out sample: stage, raw prediction, raw target, raw last keypose; and the normalized MSE per batch.
    ``sampling`` ('sample' or 'mode') is passed to a modal head (None: the head's default, a draw)."""
    was = predictor.training
    predictor.eval()
    stages, pred, tgt, last, mse = [], [], [], [], []
    for b in batches:
        b = _to(b, device)
        p = predictor(b["obs"], b["last_keypose"], **({"sampling": sampling} if sampling else {}))
        mse.append(((p - b["target_keypose"]) ** 2).mean().item())
        stages += [int(s) for s in b["stage"].tolist()]
        pred.append(normalizer.unnormalize("qpos", _numpy(p)))
        tgt.append(normalizer.unnormalize("qpos", _numpy(b["target_keypose"])))
        last.append(normalizer.unnormalize("qpos", _numpy(b["last_keypose"])))
    predictor.train(was)
    if not mse:
        return None
    return np.asarray(stages), np.concatenate(pred), np.concatenate(tgt), np.concatenate(last), mse


def keypose_error(predictor, batches: Iterable[dict], normalizer, device=None, sampling: str | None = None) -> dict:
    """Predicted vs true next keypose on held-out T_keypose batches (teacher forcing); a modal head's
    prediction is one draw per sample (``sampling`` 'sample', the default) or its most probable answer ('mode').

    Returns ``{"keypose_mse_normalized": mean squared error in the normalized space,
    "keypose_l2_raw_per_stage": {"j": mean ||g_w(o_t, k_j) - k_{j+1}||_2 in raw units}}``;
    ``{}`` without batches.
    """
    out = _keypose_pass(predictor, batches, normalizer, device, sampling)
    if out is None:
        return {}
    stages, pred, tgt, _, mse = out
    l2 = np.linalg.norm(pred - tgt, axis=1)
    return {"keypose_mse_normalized": float(np.mean(mse)),
            "keypose_l2_raw_per_stage": {str(s): float(np.mean(l2[stages == s])) for s in np.unique(stages)}}


def keypose_error_by_stage(predictor, batches: Iterable[dict], normalizer, baseline: dict | None = None,
                           device=None) -> dict[int, dict]:
    """Per stage: ``{"n", "l2", "l2_baseline", "l2_last"}`` in raw joint units (radians; grippers 0..1).

    ``l2`` = mean ||g_w(o_t, k_j) - k_{j+1}||_2 over the stage's samples; ``l2_baseline`` the
    same for the per-stage mean target (``baseline``, raw, from :func:`stage_mean_targets`;
    NaN without it); ``l2_last`` for "stay at the last keypose" (predict k_j).
    ``batches``: any iterable of T_keypose batches, e.g. a DataLoader over a whole dataset.
    """
    out = _keypose_pass(predictor, batches, normalizer, device)
    if out is None:
        return {}
    stages, pred, tgt, last, _ = out
    res = {}
    for s in np.unique(stages):
        m = stages == s
        base = (float(np.linalg.norm(baseline[int(s)] - tgt[m], axis=1).mean())
                if baseline is not None and int(s) in baseline else float("nan"))
        res[int(s)] = {"n": int(m.sum()), "l2": float(np.linalg.norm(pred[m] - tgt[m], axis=1).mean()),
                       "l2_baseline": base, "l2_last": float(np.linalg.norm(last[m] - tgt[m], axis=1).mean())}
    return res


def stage_mean_targets(keypose_set, normalizer=None) -> dict[int, np.ndarray]:
    """Mean target keypose of each stage over a dataset, ``{stage: (14,)}`` (raw with a normalizer).

    A baseline that knows the stage but not the object's position.
    """
    sums: dict[int, list[np.ndarray]] = {}
    for e, ep in enumerate(keypose_set.episodes):
        start = keypose_set.episode_start(e)
        for j in range(len(ep.keyposes) - 1):
            item = keypose_set[start + int(ep.keyposes[j])]
            sums.setdefault(item["stage"], []).append(item["target_keypose"].double().numpy())
    means = {s: np.mean(v, axis=0) for s, v in sorted(sums.items())}
    return {s: normalizer.unnormalize("qpos", m) for s, m in means.items()} if normalizer is not None else means


@torch.no_grad()
def predictor_trace(predictor, keypose_set, episode: int = 0, normalizer=None) -> dict:
    """Run the predictor at every step of one episode of a :class:`~bikc_lite.datasets.KeyposeDataset`.

    The inputs are the true o_t and k_j (teacher forcing, as in training). Returns arrays
    ``pred``, ``target``, ``last``, ``qpos`` ``(T, 14)`` (raw joints when ``normalizer`` is
    given, else normalized), ``stage (T,)``, ``attention (T, layers, M)`` and ``keyposes``
    (the episode's keypose steps).
    """
    start = keypose_set.episode_start(episode)
    ep = keypose_set.episodes[episode]
    b = default_collate([keypose_set[start + t] for t in range(ep.length)])
    was = predictor.training
    predictor.eval()
    pred, att = predictor(b["obs"], b["last_keypose"], return_attention=True)
    predictor.train(was)
    out = {"pred": pred.double().numpy(), "target": b["target_keypose"].double().numpy(),
           "last": b["last_keypose"].double().numpy(), "qpos": b["obs"]["qpos"].double().numpy()}
    if normalizer is not None:
        out = {k: normalizer.unnormalize("qpos", v) for k, v in out.items()}
    out.update(stage=b["stage"].numpy(), attention=att.double().numpy(), keyposes=np.asarray(ep.keyposes))
    return out


def attention_by_type(traces, n_obs_tokens: int) -> dict[int, np.ndarray]:
    """Attention mass of the query on each token type, per stage: ``{stage: (layers, 3)}``.

    traces: one :func:`predictor_trace` or a list of them. Columns: observation tokens
    (summed), joints, last keypose; averaged over heads (as returned by the predictor) and
    over the stage's steps. Each row sums to 1.
    """
    traces = [traces] if isinstance(traces, dict) else list(traces)
    att = np.concatenate([t["attention"] for t in traces])  # (T, L, M)
    stage = np.concatenate([t["stage"] for t in traces])
    mass = np.stack([att[..., :n_obs_tokens].sum(-1), att[..., n_obs_tokens], att[..., n_obs_tokens + 1]], -1)
    return {int(s): mass[stage == s].mean(0) for s in np.unique(stage)}


@torch.no_grad()
def input_shuffle_errors(predictor, keypose_set, normalizer, max_samples: int = 2000, seed: int = 0) -> dict:
    """Mean raw L2 keypose error when one input is shuffled across samples (the others kept).

    Returns ``{"none": ..., "object_poses": ..., "qpos": ..., "last_keypose": ...}``: how much
    the prediction relies on each input (a causal check, unlike attention weights).
    """
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(keypose_set), size=min(len(keypose_set), max_samples), replace=False)
    b = default_collate([keypose_set[int(i)] for i in idx])
    perm = torch.as_tensor(rng.permutation(len(idx)))
    tgt = normalizer.unnormalize("qpos", b["target_keypose"].double().numpy())
    was = predictor.training
    predictor.eval()
    out = {}
    for name in ("none", *b["obs"].keys(), "last_keypose"):
        obs = {k: (v[perm] if k == name else v) for k, v in b["obs"].items()}
        last = b["last_keypose"][perm] if name == "last_keypose" else b["last_keypose"]
        pred = normalizer.unnormalize("qpos", predictor(obs, last).double().numpy())
        out[name] = float(np.linalg.norm(pred - tgt, axis=1).mean())
    predictor.train(was)
    return out
