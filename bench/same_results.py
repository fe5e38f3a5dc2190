"""The shipped policies give the same episodes with this checkout as with a baseline commit.

    python bench/same_results.py                          # every shipped policy, seeds 1000-1009, vs bde19e7
    python bench/same_results.py --policies insertion/bikc conveyor/act --episodes 10 --baseline bde19e7

Each policy in ``data/pretrained`` is evaluated on the same seeds, one episode at a time, with the
baseline's code (a temporary ``git worktree``) and with this checkout's; the script prints the
maximum reward of every episode under both and says where they differ. A refactoring that keeps
the behaviour gives identical lists.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _baseline import ROOT, baseline_worktree, run  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", default="bde19e7")
    p.add_argument("--policies", nargs="+", default=None, help="FOLDER/KIND under data/pretrained (default: all)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    shipped = ROOT / "data" / "pretrained"
    names = args.policies or sorted(str(d.parent.name + "/" + d.name) for d in shipped.glob("*/*") if (d / "policy.pt").is_file())
    differ = 0
    with baseline_worktree(args.baseline) as (base, work):
        for name in names:
            folder, kind = name.split("/")
            task = json.loads((shipped / folder / kind / "policy.json").read_text())["task"]
            got = {}
            for label, cwd in (("baseline", base), ("this", ROOT)):
                out = work / f"{folder}_{kind}_{label}.json"
                # one episode at a time on both sides: the baseline has no lockstep batching, and a
                # batched call may round differently in the last bits (docs/speed.md)
                one_at_a_time = ["--batch", "1"] if label == "this" else []
                run(["eval", "--task", task, "--checkpoint", str(shipped / folder / kind), "--episodes",
                     str(args.episodes), "--seed", str(args.seed), "--json", str(out), "--no-progress",
                     *one_at_a_time], cwd, args.threads)
                got[label] = json.loads(out.read_text())["max_reward_per_episode"]
            same = got["baseline"] == got["this"]
            differ += not same
            print(f"{name:32s} {'same' if same else 'DIFFERENT'}  baseline {got['baseline']}  this {got['this']}", flush=True)
    print(f"{len(names) - differ} of {len(names)} policies give the same max reward in every episode "
          f"(seeds {args.seed}-{args.seed + args.episodes - 1}, baseline {args.baseline})")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
