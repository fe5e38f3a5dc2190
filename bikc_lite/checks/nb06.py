"""Checkers for notebook 06 (closed-loop evaluation).

- :func:`check_stage_rates`: per-stage success from the episodes' max rewards, conditional
  as the paper computes it (with the zero-attempts case), cumulative, and overall
  (reference: :func:`bikc_lite.evaluate.stage_rates`).
- :func:`check_switch_steps`: BiKC's online keypose rule replayed on a recorded joint
  trajectory (reference: :func:`reference_switch_steps`, the rule of
  :meth:`bikc_lite.policies.Policy.predict_action_chunk`).
- :func:`check_ensemble_step`: ACT's temporal ensembling of the chunks that cover one step
  (reference: :func:`reference_ensemble_step`, the rule of :meth:`bikc_lite.policies.Policy.select_action`).
- :func:`check_online_step`: one control step of online BiKC written from its parts, run in closed
  loop beside the library's :class:`~bikc_lite.policies.Policy` on the same seeds: every action must
  agree (the fallback is :func:`reference_online_step`).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from .core import graded_check, run_check

__all__ = ["check_ensemble_step", "check_online_step", "check_stage_rates", "check_switch_steps", "new_memory",
           "reference_ensemble_step", "reference_online_step", "reference_switch_steps", "run_online"]


def check_stage_rates(fn: Callable, **kw) -> Callable:
    """Exercise: ``stage_rates(max_rewards, stage_rewards, stage_names) -> (cond, cum, overall)``.

    ``cond`` and ``cum`` are ``{stage name: fraction}``; a conditional rate is None when no
    episode reached the stage before (zero attempts).
    """
    from ..evaluate import stage_rates

    tr, ins = ("To grasp", "Lifting", "Transferring"), ("To grasp", "To contact", "To insert")
    rng = np.random.default_rng(6)
    cases = [
        (([0, 1, 2, 2, 4], (1, 2, 4), tr), {}),             # every stage attempted
        (([4, 4, 4, 3], (1, 2, 4), tr), {}),                 # reward 3 counts as 'Lifting' reached
        (([0, 0, 1], (1, 2, 4), tr), {}),                    # nobody lifted: 'Transferring' has no attempts
        (([0, 1, 1, 0], (2, 3, 4), ins), {}),                # insertion: no grasp at all
        (([int(v) for v in rng.integers(0, 5, 50)], (2, 3, 4), ins), {}),
    ]
    return run_check("stage_rates", fn, stage_rates, cases, atol=1e-12, rtol=1e-9, **kw)


def reference_switch_steps(qpos: np.ndarray, targets: np.ndarray, epsilon: float,
                           action_horizon: int) -> list[int]:
    """Steps at which online BiKC takes each row of ``targets (K, 14)``, replayed from ``qpos (T, 14)``.

    The first target is taken at step 0. A new chunk starts every ``action_horizon`` steps;
    at each one (step s > 0), when ``||qpos[s] - current target||_2 < epsilon`` the next
    target of the list is taken at s. The replay stops when the list is used up.
    Returns ``[0, s_1, s_2, ...]``, one step per target taken.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    steps, j = [0], 0
    for s in range(action_horizon, len(qpos), action_horizon):
        if j + 1 >= len(targets):
            break
        if np.linalg.norm(qpos[s] - np.asarray(targets[j], dtype=np.float64)) < epsilon:
            j += 1
            steps.append(s)
    return steps


def _path(points: Sequence[np.ndarray], lengths: Sequence[int]) -> np.ndarray:
    """Piecewise-linear joint trajectory through ``points`` with ``lengths[i]`` steps per segment."""
    out = [np.linspace(a, b, n, endpoint=False) for a, b, n in zip(points[:-1], points[1:], lengths)]
    return np.concatenate(out + [np.asarray(points[-1])[None]])


def check_switch_steps(fn: Callable, **kw) -> Callable:
    """Exercise: ``switch_steps(qpos (T, 14), targets (K, 14), epsilon, action_horizon) -> [steps]``."""
    rng = np.random.default_rng(60)
    k = rng.normal(0, 0.6, (4, 14))
    # a path that reaches k1, k2, k3 in turn (each held a while), targets predicted exactly
    held = _path([k[0], k[1], k[1], k[2], k[2], k[3], k[3]], [37, 12, 45, 9, 50, 20])
    # a path that passes close to its target only between two chunk boundaries
    e0 = np.eye(14)[0]
    brush = np.stack([k[1] + (0.5 - 0.45 * np.exp(-((t - 20) / 2.0) ** 2)) * e0 for t in range(64)])
    # the deviation is exactly epsilon at a boundary: '<', not '<='
    exact = np.stack([k[1] + (0.25 if t < 24 else 0.1) * e0 for t in range(48)])
    cases = [
        ((held, k[1:], 0.3, 8), {}),
        ((held, k[1:], 1.0, 8), {}),                       # a loose epsilon switches earlier
        ((held, k[1:3], 0.3, 8), {}),                      # the list runs out after one switch
        ((held + 0.01 * rng.normal(size=held.shape), k[1:], 0.3, 4), {}),
        ((brush, k[1:3], 0.2, 8), {}),
        ((exact, k[1:3], 0.25, 8), {}),
    ]
    return run_check("switch_steps", fn, reference_switch_steps, cases, **kw)


def reference_ensemble_step(chunks: Sequence[tuple[int, np.ndarray]], t: int, m: float) -> np.ndarray:
    """ACT's action at step ``t`` from ``chunks`` = [(start step s, chunk (k, D)), ...], oldest first.

    Every chunk with s <= t < s + k predicts ``chunk[t - s]`` for step t; those predictions,
    oldest first, are averaged with weights w_i = exp(-m i) (i = 0 the oldest), normalized.
    """
    from ..policies.act import ensemble_actions

    preds = [np.asarray(c)[t - s] for s, c in chunks if s <= t < s + len(c)]
    if not preds:
        raise ValueError(f"no chunk covers step {t}")
    return ensemble_actions(np.stack(preds), m)


def check_ensemble_step(fn: Callable, **kw) -> Callable:
    """Exercise: ``ensemble_step(chunks, t, m) -> (D,)`` (see :func:`reference_ensemble_step`)."""
    rng = np.random.default_rng(14)
    k = 5
    every = [(s, rng.normal(size=(k, 3))) for s in range(8)]       # a chunk every step, as ACT queries
    sparse = [(0, rng.normal(size=(k, 2))), (3, rng.normal(size=(k, 2))), (6, rng.normal(size=(k, 2)))]
    cases = [
        ((every[:1], 0, 0.01), {}),            # one chunk: its own prediction
        ((every[:4], 3, 0.01), {}),            # four chunks cover step 3
        ((every, 7, 0.01), {}),                # only the last k chunks still cover step 7
        ((every, 7, 0.0), {}),                 # m = 0: the plain mean
        ((every, 7, 2.0), {}),                 # large m: the oldest dominates
        ((sparse, 4, 0.01), {}),               # chunk 0 covers steps 0..4 and chunk 3 steps 3..7
        ((sparse, 6, 0.5), {}),                # chunk 0 has ended: chunks 3 and 6
    ]
    return run_check("ensemble_step", fn, reference_ensemble_step, cases, atol=1e-9, rtol=1e-7, **kw)


def new_memory(policy, seed: int) -> dict:
    """What online BiKC keeps between the steps of one episode, at its start: the observation history,
    the queued actions, the target and last keypose (raw, None until the first prediction), the
    episode's noise generator (seeded as :meth:`bikc_lite.policies.Policy.reset` seeds it), the step
    count and the steps at which a new target was predicted."""
    import torch

    return {"history": [], "queue": [], "target": None, "last": None, "step": 0, "switches": [],
            "rng": torch.Generator().manual_seed(int(seed))}


def reference_online_step(policy, memory: dict, obs: dict) -> np.ndarray:
    """One control step of online BiKC (paper Sec. 4, Fig. 1) from its parts; the raw action ``(14,)``.

    Every observation enters the history. When the queue is empty a new chunk is made: the arrival
    test ||q - target||_2 < epsilon (or no target yet: the last keypose is q) asks the predictor for
    the next target from the current observation and the last keypose; the generator's one-step
    sample f(sigma_max z, sigma_max) = c_skip x + c_out F(c_in x, c_noise, cond) with the episode's
    z, clipped to [-1, 1], unnormalized and smoothed, fills the queue with its first H_a actions.
    """
    import torch

    from .. import consistency as cm

    pc, cfg = policy.preset.policy, policy.preset.consistency
    memory["history"] = (memory["history"] + [policy.obs_tensors(obs)])[-pc.obs_horizon:]
    if not memory["queue"]:
        q = np.asarray(obs["qpos"], dtype=np.float64)
        if memory["target"] is None or np.linalg.norm(q - memory["target"]) < policy.keypose_threshold:
            memory["last"] = q.copy() if memory["target"] is None else memory["target"]
            now = {k: v.unsqueeze(0) for k, v in memory["history"][-1].items()}
            last = torch.as_tensor(policy.normalizer.normalize("qpos", memory["last"]), dtype=torch.float32)[None]
            nxt = policy.predictor(now, last)[0].double().numpy()
            memory["target"] = policy.normalizer.unnormalize("qpos", nxt)
            memory["switches"].append(memory["step"])
        target = torch.as_tensor(policy.normalizer.normalize("qpos", memory["target"]), dtype=torch.float32)[None]
        cond = policy.generator.condition(policy.history_batch(memory["history"]), target)
        x = cfg.sigma_max * torch.randn((1, policy.generator.horizon, 14), generator=memory["rng"])
        sigma = torch.full((1,), cfg.sigma_max)
        c_skip, c_out, c_in = cm.scalings(sigma, cfg.sigma_data, cfg.sigma_min)
        out = policy.generator.unet(c_in * x, cfg.noise_input_scale * torch.log(sigma), cond)
        chunk = (c_skip * x + c_out * out).clamp(-1.0, 1.0)
        memory["queue"] = list(policy.finish_chunk(chunk[0])[: pc.action_horizon])
    memory["step"] += 1
    return memory["queue"].pop(0)


def run_online(step_fn, policy, task, seed: int, steps: int) -> dict:
    """``step_fn(policy, memory, obs)`` in closed loop on ``task`` (a simulator) from ``reset(seed)``;
    ``step_fn`` None runs the library's own policy (``reset``, ``select_action``) in the same loop.

    Returns {'qpos': the joints before each action (steps, 14), 'actions' (steps, 14), 'switches':
    the steps at which a target was predicted, 'max_reward'}.
    """
    import torch

    images = getattr(policy, "obs_mode", "state") == "image"
    memory, obs, qpos, actions, best = new_memory(policy, seed), task.reset(seed), [], [], 0
    policy.reset(seed)
    with torch.no_grad():
        for _ in range(steps):
            qpos.append(np.asarray(obs["qpos"], dtype=np.float64).copy())
            a = policy.select_action(obs) if step_fn is None else step_fn(policy, memory, obs)
            actions.append(np.asarray(a, dtype=np.float64))
            obs, r = task.step(actions[-1], images=images)
            best = max(best, int(r))
    switches = [e.step for e in policy.keypose_events] if step_fn is None else list(memory["switches"])
    return {"qpos": np.stack(qpos), "actions": np.stack(actions), "switches": switches, "max_reward": best}


def _untrained_bikc():
    """A freshly initialized smoke-sized Transfer BiKC (its networks deterministic, its actions not useful),
    for checking the exercise where no trained policy is given."""
    from ..aloha import QPOS_DIM
    from ..config import get_preset
    from ..normalizer import Normalizer
    from ..policies import build_policy

    rng = np.random.default_rng(0)
    q = rng.uniform(-1.0, 1.0, (64, QPOS_DIM))
    norm = Normalizer.fit({"qpos": q, "action": q, "object_poses": rng.uniform(-0.5, 0.5, (64, 7))})
    return build_policy("bikc", "transfer_cube", "state", norm, get_preset("smoke"), device="cpu", seed=0)


def check_online_step(fn: Callable, policy=None, *, seeds: Sequence[int] = (1000, 1001), steps: int = 40,
                      **kw) -> Callable:
    """Exercise: ``online_step(policy, memory, obs) -> action (14,)``, one step of online BiKC.

    Runs ``fn`` in closed loop for ``steps`` steps on Transfer from each of ``seeds`` and compares
    its actions and target switches with the library's policy on the same seeds (the same
    simulator, noise and networks, so they must agree to float rounding). ``policy``: a state BiKC
    policy of Transfer (default: an untrained one, checked at its epsilon and at a loose one
    that switches at every chunk).
    """
    from ..sim import make_task

    pols = [policy] if policy is not None else [_untrained_bikc()]
    if policy is None:
        loose = _untrained_bikc()
        loose.keypose_threshold = 100.0  # every arrival test passes: a new target at every chunk
        pols.append(loose)
    if pols[0].predictor is None:
        raise ValueError("check_online_step needs a BiKC policy (one with a keypose predictor)")
    spec = pols[0].spec
    task = make_task("transfer_cube", **({"cameras": (spec.camera,), "image_size": tuple(spec.image_size)}
                                         if pols[0].obs_mode == "image" else {}))
    cases = {f"seed {sd}, epsilon {p.keypose_threshold:g}": (p, sd) for p in pols for sd in seeds}
    library = object()  # the expected values are the library policy's own actions, not the fallback's

    def run(f):
        def go(label):
            p, sd = cases[label]
            out = run_online(None if f is library else f, p, task, sd, steps)
            return {"actions": out["actions"], "switch steps": np.asarray(out["switches"], dtype=float)}
        return go

    hints = [(lambda a, k, e, got: isinstance(got, dict) and len(got["switch steps"]) != len(e["switch steps"]),
              "the switches differ: test arrival at every new chunk (when the queue is empty), with "
              "||q - target|| < epsilon on the current qpos, and predict from the current observation")]
    return graded_check("online_step", fn, reference_online_step, run, list(cases), atol=1e-5, rtol=1e-5,
                        expected=library, hints=hints, **kw)
