"""Does the generator follow the keypose it is given? A BiKC checkpoint in closed loop with its targets
replaced (docs/results.md, "Keypose interventions").

    python bench/keypose_interventions.py --task insertion --checkpoint data/pretrained/insertion/bikc \
        [--seeds 1000 5000] [--episodes 50] [--json data/runs/interventions_insertion.json]

Each condition of CONDITIONS on every block of seeds, with the checkpoint's own evaluation settings,
all episodes of a block in lockstep; prints one line per condition (success, stages, targets per
episode and, for noisy oracle targets, how far the arms follow the noise: :func:`following`) and
writes every report.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from bikc_lite.aloha import ARM_JOINTS
from bikc_lite.evaluate import evaluate_policy, rollout_steps
from bikc_lite.interventions import KeyposeIntervention, demonstrated_keyposes
from bikc_lite.policies import load_policy
from bikc_lite.report import wilson_interval

CONDITIONS = [("predicted", 0.0, "target"), ("frozen", 0.0, "target"), ("oracle", 0.0, "target"),
              ("oracle", 0.05, "target"), ("oracle", 0.05, "clean"), ("oracle", 0.1, "clean"),
              ("oracle", 0.2, "clean"), ("predicted", 0.1, "clean")]
"""(mode, noise in rad, what the arrival test compares the joints with) of each condition."""


def following(task: str, rolls) -> float | None:
    """How far the arms follow the noise of oracle targets: for each demonstrated keypose k_j given as
    k_j + n_j, the joints q at the end of its period (the next switch, or the episode's end) projected
    on the noise, <q - k_j, n_j> / ||n_j||^2 over the 12 arm joints: 0 when the arms go to k_j whatever
    the noise, 1 when they go to the noisy target. The mean over every such period of ``rolls``."""
    arms = list(ARM_JOINTS)
    coef = []
    for r in rolls:
        ks = demonstrated_keyposes(task, r.seed)
        for j, (step, given, _) in enumerate(r.targets[:len(ks)]):
            end = r.targets[j + 1][0] if j + 1 < len(r.targets) else len(r.qpos) - 1
            n = (np.asarray(given) - ks[j])[arms]
            if float(n @ n) > 0:
                coef.append(float((np.asarray(r.qpos[end]) - ks[j])[arms] @ n / (n @ n)))
    return float(np.mean(coef)) if coef else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 5000])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    pol = load_policy(a.checkpoint, task=a.task)
    steps = rollout_steps(a.task, pol.preset.eval, None)
    out = []
    for mode, noise, arrival in CONDITIONS:
        plain = (mode, noise) == ("predicted", 0.0)
        pol.keypose_intervention = None if plain else KeyposeIntervention(mode, noise, arrival)
        t0, wins, n, blocks = time.perf_counter(), 0, 0, []
        for seed in a.seeds:
            rep, rolls = evaluate_policy(pol, a.task, a.episodes, seed, steps=steps, progress=False, batch=a.episodes)
            ok = round(rep["overall_success"] * a.episodes)
            wins, n = wins + ok, n + a.episodes
            blocks.append({"seed": seed, "successes": ok, "stage_success": rep["stage_success"],
                           "targets_per_episode": sum(len(r.targets) for r in rolls) / len(rolls),
                           "max_reward_per_episode": rep["max_reward_per_episode"],
                           "following": following(a.task, rolls) if mode == "oracle" and noise > 0 else None})
        lo, hi = wilson_interval(wins, n)
        fol = [b["following"] for b in blocks if b["following"] is not None]
        line = (f"{mode:9s} noise {noise:.2f} rad, arrival on the {arrival:6s}: "
                + " / ".join(f"{b['successes']}/{a.episodes}" for b in blocks)
                + f" -> {100 * wins / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]; stages (first block) "
                + ", ".join(f"{k} {100 * v:.0f}%" if v is not None else f"{k} -" for k, v in blocks[0]["stage_success"].items())
                + f"; targets per episode {blocks[0]['targets_per_episode']:.1f}"
                + (f"; following {np.mean(fol):.2f}" if fol else "") + f" ({time.perf_counter() - t0:.0f} s)")
        print(line, flush=True)
        out.append({"mode": mode, "noise_rad": noise, "arrival": arrival, "successes": wins, "episodes": n,
                    "blocks": blocks})
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"task": a.task, "checkpoint": a.checkpoint, "threads": 1, "conditions": out}, f, indent=1)


if __name__ == "__main__":
    main()
