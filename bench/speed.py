"""Evaluation and training speed of this checkout against a baseline commit, side by side in one run.

    python bench/speed.py                      # DP-10 and BiKC, 50 Insertion episodes, 1 thread, vs bde19e7
    python bench/speed.py --kinds dp --episodes 20 --train-steps 300 --baseline bde19e7
    python bench/speed.py --task conveyor --kinds dp bikc --realtime paper --baseline ed11384   # real time, fixed latency

For each policy kind it evaluates the shipped policy of ``--task`` (``data/pretrained/<task>/<kind>``)
on the same seeds twice: with the baseline's code (a temporary ``git worktree``, one episode at a
time, as the baseline could only do) and with this checkout's ``eval --batch N``. ``--realtime
paper`` (or ``blocking``) evaluates both in real time at the paper's latency of the kind,
asynchronously (or in the blocking loop); before 1d614eb real time ran one episode at a time. With
``--train-steps K`` it also trains K reference generator steps of each kind with both codes and
compares their ``steps_per_second``. It prints wall times, ratios and the success counts of both
(batched and unbatched rollouts see the same noise, but the closed loop is chaotic, so the counts
may differ by a few episodes). Every command runs with ``--threads`` math threads (default 1), one
at a time: do not run it beside other jobs if the ratios are to mean anything.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _baseline import ROOT, baseline_worktree, run as _run  # noqa: E402


def _successes(path: Path) -> int:
    report = json.loads(path.read_text())
    return round(report["overall_success"] * report["episodes"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", default="bde19e7", help="commit to compare with (default bde19e7)")
    p.add_argument("--task", default="insertion", help="the task whose shipped policies are evaluated")
    p.add_argument("--kinds", nargs="+", default=["dp", "bikc"], help="shipped policies of --task to evaluate")
    p.add_argument("--realtime", choices=["paper", "blocking"], default=None,
                   help="evaluate in real time at the paper's latency (asynchronous, or the blocking loop)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--batch", type=int, default=None, help="episodes per batch in this checkout (default: all)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--train-steps", type=int, default=0, help="also time K reference training steps per kind")
    p.add_argument("--demos", default=str(ROOT / "data" / "demos" / "insertion"),
                   help="Insertion demos for --train-steps (made with `demos --task insertion` if missing)")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.threads < 1 or args.train_steps < 0:
        p.error("--episodes and --threads must be >= 1, --train-steps >= 0")
    batch = args.batch or args.episodes
    with baseline_worktree(args.baseline) as (base, work):
        rows = []
        for kind in args.kinds:
            ckpt = ROOT / "data" / "pretrained" / args.task / kind
            if not (ckpt / "policy.pt").is_file():
                raise SystemExit(f"no shipped {args.task} {kind} policy at {ckpt}")
            common = ["eval", "--task", args.task, "--checkpoint", str(ckpt), "--episodes", str(args.episodes),
                      "--seed", str(args.seed), "--no-progress"]
            if args.realtime:
                common += ["--realtime", "--latency", "paper"] + (["--blocking"] if args.realtime == "blocking" else [])
            t_base = _run(common + ["--json", str(work / f"{kind}_base.json")], base, args.threads)
            t_new = _run(common + ["--json", str(work / f"{kind}_new.json"), "--batch", str(batch)], ROOT, args.threads)
            rows.append((f"eval {kind} ({args.episodes} episodes)", t_base, t_new,
                         f"{_successes(work / f'{kind}_base.json')} / {_successes(work / f'{kind}_new.json')}"))
        if args.train_steps:
            demos = Path(args.demos)
            if not demos.is_dir():
                _run(["demos", "--task", "insertion", "--episodes", "50", "--seed", "0", "--out", str(demos),
                      "--no-progress"], ROOT, args.threads)
            for kind in args.kinds:
                rates = []
                for name, cwd in (("base", base), ("new", ROOT)):
                    out = work / f"train_{kind}_{name}"
                    _run(["train", "--preset", "reference", "--task", "insertion", "--policy", kind, "--demos",
                          str(demos), "--out", str(out), "--steps", str(args.train_steps), "--predictor-steps", "10",
                          "--no-progress"], cwd, args.threads)
                    rates.append(json.loads((out / "train.json").read_text())["generator"]["steps_per_second"])
                rows.append((f"train {kind} (steps/s, {args.train_steps} steps)", rates[0], rates[1], ""))
    print(f"baseline {args.baseline} vs this checkout, {args.task}, {args.threads} thread(s), seeds {args.seed}-"
          f"{args.seed + args.episodes - 1}, batch {batch}" + (f", real time ({args.realtime})" if args.realtime else ""))
    print(f"{'what':40s} {'baseline':>10s} {'this':>10s} {'ratio':>7s}  successes (baseline / this)")
    for what, a, b, succ in rows:
        ratio = a / b if what.startswith("eval") else b / a  # speed-up either way
        print(f"{what:40s} {a:10.1f} {b:10.1f} {ratio:6.2f}x  {succ}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
