"""What a keypose head costs per call for one robot: the predictor of each checkpoint timed on one
observation (batch of one), interleaved so that a busy machine slows them alike.

    python bench/keypose_heads.py data/pretrained/insertion_order_both/bikc DIR_WITH_BINS_HEAD ...

For each checkpoint it prints the head, the median and 90th percentile of ``rounds`` x ``repeats``
calls of ``Policy``'s own keypose call (``predictor(obs, last, sampling, rng)``, the predictor's whole
forward pass: memory tokens, decoder, head), and the median difference to the first checkpoint,
measured round by round. Run it alone at the thread count you report (``OMP_NUM_THREADS``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    import numpy as np
    import torch

    from bikc_lite.policies import load_policy
    from bikc_lite.sim import make_task
    from bikc_lite.utils import time_call

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="BiKC checkpoint folders; the first is the reference")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--repeats", type=int, default=40)
    a = p.parse_args(argv)
    policies = [load_policy(c, device="cpu") for c in a.checkpoints]
    for c, pol in zip(a.checkpoints, policies):
        if pol.predictor is None:
            raise SystemExit(f"{c} has no keypose predictor")
    obs = make_task(policies[0].task).reset(1000)
    calls = []
    for pol in policies:
        pol.reset(1000)
        pol.observe(obs)
        cur = {k: v.unsqueeze(0) for k, v in pol._history[-1].items()}
        last = torch.as_tensor(pol.normalizer.normalize("qpos", np.asarray(obs["qpos"])), dtype=torch.float32)[None]

        def call(pol=pol, cur=cur, last=last):
            with torch.no_grad():
                pol.next_keypose(cur, last)
        calls.append(call)
    rounds = [[time_call(f, repeats=a.repeats, warmup=5)["median_ms"] for f in calls] for _ in range(a.rounds)]
    print(f"torch threads {torch.get_num_threads()}; {a.rounds} rounds x {a.repeats} calls, batch of one")
    for i, (c, pol) in enumerate(zip(a.checkpoints, policies)):
        ms = [r[i] for r in rounds]
        diff = statistics.median(r[i] - r[0] for r in rounds)
        print(f"{pol.predictor.head_kind:12s} median {statistics.median(ms):.3f} ms (rounds {min(ms):.3f}-{max(ms):.3f}); "
              f"minus the first: {diff:+.3f} ms  [{c}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
