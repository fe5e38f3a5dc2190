"""Does the generator follow the keypose it is given? A BiKC checkpoint in closed loop with its targets
replaced (docs/results.md, "Keypose interventions").

    python bench/keypose_interventions.py --task insertion --checkpoint data/pretrained/insertion/bikc \
        [--seeds 1000 5000] [--episodes 50] [--json data/runs/interventions_insertion.json]

Each condition of CONDITIONS on every block of seeds, with the checkpoint's own evaluation settings,
all episodes of a block in lockstep; prints one line per condition and writes every report.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from bikc_lite.evaluate import evaluate_policy, rollout_steps
from bikc_lite.interventions import KeyposeIntervention
from bikc_lite.policies import load_policy
from bikc_lite.report import wilson_interval

CONDITIONS = [("predicted", 0.0), ("frozen", 0.0), ("oracle", 0.0), ("oracle", 0.05), ("oracle", 0.1),
              ("oracle", 0.2), ("predicted", 0.1)]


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
    for mode, noise in CONDITIONS:
        pol.keypose_intervention = None if (mode, noise) == ("predicted", 0.0) else KeyposeIntervention(mode, noise)
        t0, wins, n, blocks = time.perf_counter(), 0, 0, []
        for seed in a.seeds:
            rep, rolls = evaluate_policy(pol, a.task, a.episodes, seed, steps=steps, progress=False, batch=a.episodes)
            ok = round(rep["overall_success"] * a.episodes)
            wins, n = wins + ok, n + a.episodes
            blocks.append({"seed": seed, "successes": ok, "stage_success": rep["stage_success"],
                           "targets_per_episode": sum(len(r.targets) for r in rolls) / len(rolls),
                           "max_reward_per_episode": rep["max_reward_per_episode"]})
        lo, hi = wilson_interval(wins, n)
        line = (f"{mode:9s} noise {noise:.2f} rad: " + " / ".join(f"{b['successes']}/{a.episodes}" for b in blocks)
                + f" -> {100 * wins / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]; stages (first block) "
                + ", ".join(f"{k} {100 * v:.0f}%" if v is not None else f"{k} -" for k, v in blocks[0]["stage_success"].items())
                + f"; targets per episode {blocks[0]['targets_per_episode']:.1f} ({time.perf_counter() - t0:.0f} s)")
        print(line, flush=True)
        out.append({"mode": mode, "noise_rad": noise, "successes": wins, "episodes": n, "blocks": blocks})
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"task": a.task, "checkpoint": a.checkpoint, "threads": 1, "conditions": out}, f, indent=1)


if __name__ == "__main__":
    main()
