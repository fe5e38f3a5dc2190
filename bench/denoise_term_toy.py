"""What the denoising term of consistency training (``consistency.denoise_weight``) does to modes:
one-step and two-step samples of the 2-D eight-gaussians toy (docs/generator.md, "A denoising term").

    python bench/denoise_term_toy.py [--preset lesson] [--weights 0 0.1 1] [--caps 0.5 0.2] [--decays 0.5 1]

Each row trains the toy CT network of notebook 01 (its preset's steps, seed 0) with one weight and,
for ``--caps``, weight 1 capped at that level (``consistency.denoise_max_sigma``), for ``--decays``,
weight 1 faded linearly to 0 at that fraction of the run (``consistency.denoise_decay``), under two noise
settings: the toys' own (the paper's sigma_max 80 and 10 -> 160 curriculum) and the policies'
reference one (sigma_max 10, a fixed 11-level grid). It prints the sliced Wasserstein distance to
2000 held-out points, the modes covered (of 8) and the share of samples on a mode. A target that
is the clean sample itself pulls the one-step map toward the mean of the modes (the origin here).
One math thread: set OMP_NUM_THREADS=1 for the numbers in the docs.
"""

from __future__ import annotations

import argparse
import dataclasses

from bikc_lite import toys
from bikc_lite.config import get_preset

NOISE = {"toy (sigma_max 80, N 11 -> 161)": {}, "policy (sigma_max 10, N = 11)": dict(sigma_max=10.0, s0=10, s1=10)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="lesson")
    p.add_argument("--weights", type=float, nargs="*", default=[0.0, 0.1, 1.0])
    p.add_argument("--caps", type=float, nargs="*", default=[0.5, 0.2])
    p.add_argument("--decays", type=float, nargs="*", default=[])
    p.add_argument("--noise", choices=["both", "toy", "policy"], default="both", help="which noise settings to run")
    args = p.parse_args()
    pre = get_preset(args.preset)
    data = toys.sample_toy("eight_gaussians", 4000, seed=0)
    held = toys.sample_toy("eight_gaussians", 2000, seed=1)
    rows = [(w, None, None) for w in args.weights] + [(1.0, c, None) for c in args.caps] + \
        [(1.0, None, f) for f in args.decays]
    print("| noise | weight | cap | fade | 1 step: SWD / modes / on mode | 2 steps: SWD / modes / on mode |")
    print("|---|---|---|---|---|---|")
    for label, noise in NOISE.items():
        if args.noise != "both" and not label.startswith(args.noise):
            continue
        for weight, cap, fade in rows:
            cc = dataclasses.replace(pre.toy.consistency, denoise_weight=weight, denoise_max_sigma=cap,
                                     denoise_decay=fade, **noise)
            preset = dataclasses.replace(pre, toy=dataclasses.replace(pre.toy, consistency=cc))
            net = toys.train_toy("ct", data, preset, seed=0, progress=False).net
            cells = []
            for sampler in ("ct_1", "ct_2"):
                s = toys.score_sampler(sampler, net, held, "eight_gaussians", preset)
                cells.append(f"{s['swd']:.4f} / {s['modes']} / {100 * s['on_mode']:.0f}%")
            print(f"| {label} | {weight:g} | {'-' if cap is None else f'{cap:g}'} | {'-' if fade is None else f'{fade:g}'} "
                  f"| {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
