"""Where BiKC's first predicted target lies when the demonstrations come in two orders.

From each initial state (a seed of the task), the keypose predictor's first target is compared with
the first keyposes of the scripted demonstrations recorded from the same seed in order A and in
order B (:func:`bikc_lite.interventions.demonstrated_keyposes`) and with their mean, the target an
MSE regressor converges to when the order is not predictable from the state:

- ``nearest``: ||target - k_A|| or ||target - k_B||, whichever is smaller (12 arm joints, radians);
- ``to_mean``: ||target - (k_A + k_B) / 2|| (12 arm joints); ``closer_to_mean``: to_mean < nearest;
- ``hit``: the nearest order's keypose is within the arrival test's epsilon of the target (the
  joints and epsilon of the policy's own test, so a hit is a target the demonstrator passes through);
- ``order``: the nearer order, A or B; over ``samples`` draws from one state (a modal head draws a new
  target each time) the share of A says whether the head keeps both orders from that state.

The first draw uses the generator the policy itself seeds for that episode, so it is the target the
closed-loop episode of that seed starts with.
"""

from __future__ import annotations

import numpy as np
import torch

from .aloha import ARM_JOINTS


def order_keyposes(task: str, seed: int) -> dict[str, np.ndarray]:
    """The first demonstrated keypose ``(14,)`` of order A and of order B from ``seed``."""
    from .interventions import demonstrated_keyposes

    return {o: np.asarray(demonstrated_keyposes(task, seed, o)[0]) for o in ("A", "B")}


@torch.no_grad()
def first_target_draws(policy, task_env, seed: int, samples: int = 1) -> np.ndarray:
    """``samples`` first targets ``(samples, 14)`` (raw joints) of ``policy`` from ``task_env.reset(seed)``:
    the first is the closed-loop episode's own, the others further draws of the same generator."""
    obs = task_env.reset(seed)
    policy.reset(seed)
    policy.observe(obs)
    cur = {k: v.unsqueeze(0).to(policy.device) for k, v in policy._history[-1].items()}
    last = torch.as_tensor(policy.normalizer.normalize("qpos", np.asarray(obs["qpos"], dtype=np.float64)),
                           dtype=torch.float32).unsqueeze(0).to(policy.device)
    out = []
    for _ in range(samples):
        pred = policy.next_keypose(cur, last)
        out.append(policy.normalizer.unnormalize("qpos", pred[0].cpu().double().numpy()))
    policy.reset(seed)
    return np.asarray(out)


def first_target_report(policy, task: str, seeds, samples: int = 1) -> dict:
    """The measures of the module doc over ``seeds``: per seed and summarized (medians, rates, order shares)."""
    from .aloha import task_spec
    from .sim.tasks import make_task

    if policy.predictor is None:
        raise ValueError(f"first targets need a policy with a keypose predictor (BiKC), not {policy.kind}")
    if not task_spec(task).orders:
        raise ValueError(f"task {task} has no demonstrated orders to compare first targets with")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be a whole number >= 1, got {samples!r}")
    env = make_task(task)
    arms = list(ARM_JOINTS)
    joints = arms if policy.keypose_joints == "arms" else list(range(len(np.asarray(env.reset(0)["qpos"]))))
    eps = float(policy.first_keypose_threshold or policy.keypose_threshold)
    rows = []
    for s in seeds:
        ref = order_keyposes(task, int(s))
        mid = (ref["A"] + ref["B"]) / 2
        draws = first_target_draws(policy, env, int(s), samples)
        d = {o: np.linalg.norm(draws[:, arms] - ref[o][arms], axis=1) for o in ("A", "B")}
        full = {o: np.linalg.norm(draws[:, joints] - ref[o][joints], axis=1) for o in ("A", "B")}
        to_mean = np.linalg.norm(draws[:, arms] - mid[arms], axis=1)
        nearest = np.minimum(d["A"], d["B"])
        order = np.where(d["A"] <= d["B"], "A", "B")
        hit = np.minimum(full["A"], full["B"]) < eps
        rows.append({"seed": int(s), "nearest": float(nearest[0]), "to_mean": float(to_mean[0]),
                     "to_A": float(d["A"][0]), "to_B": float(d["B"][0]), "order": str(order[0]),
                     "closer_to_mean": bool(to_mean[0] < nearest[0]), "hit": bool(hit[0]),
                     "orders_apart": float(np.linalg.norm(ref["A"][arms] - ref["B"][arms])),
                     "share_A": float(np.mean(order == "A")), "hit_rate": float(np.mean(hit)),
                     "nearest_median": float(np.median(nearest))})
    first_orders = [r["order"] for r in rows]
    summary = {"seeds": [int(s) for s in seeds], "samples_per_seed": samples, "epsilon": eps,
               "arrival_joints": policy.keypose_joints,
               "head": getattr(policy.predictor, "head_kind", "mse"),
               "sampling": policy.keypose_sampling if policy.modal_keypose else None,
               "median_nearest_rad": float(np.median([r["nearest"] for r in rows])),
               "median_to_mean_rad": float(np.median([r["to_mean"] for r in rows])),
               "median_orders_apart_rad": float(np.median([r["orders_apart"] for r in rows])),
               "closer_to_mean": float(np.mean([r["closer_to_mean"] for r in rows])),
               "hit_rate": float(np.mean([r["hit"] for r in rows])),
               "first_order_A": first_orders.count("A"), "first_order_B": first_orders.count("B")}
    if samples > 1:
        shares = np.array([r["share_A"] for r in rows])
        summary["share_A_over_samples"] = float(shares.mean())
        summary["states_with_both_orders"] = float(np.mean((shares > 0) & (shares < 1)))
        summary["hit_rate_over_samples"] = float(np.mean([r["hit_rate"] for r in rows]))
    return {"summary": summary, "per_seed": rows}


def print_report(rep: dict) -> None:
    s = rep["summary"]
    print(f"first targets, {len(s['seeds'])} initial states ({s['head']} head"
          f"{', ' + s['sampling'] if s['sampling'] else ''}): median {s['median_nearest_rad']:.3f} rad from the "
          f"nearest order's first keypose, {s['median_to_mean_rad']:.3f} rad from the two orders' mean (the orders "
          f"are {s['median_orders_apart_rad']:.2f} rad apart); closer to the mean than to either order: "
          f"{100 * s['closer_to_mean']:.0f}%; within epsilon {s['epsilon']} of an order: {100 * s['hit_rate']:.0f}%; "
          f"nearer order A / B: {s['first_order_A']} / {s['first_order_B']}")
    if "share_A_over_samples" in s:
        print(f"  over {s['samples_per_seed']} draws per state: order A in {100 * s['share_A_over_samples']:.0f}%, "
              f"both orders drawn from {100 * s['states_with_both_orders']:.0f}% of the states, "
              f"hits {100 * s['hit_rate_over_samples']:.0f}%")
