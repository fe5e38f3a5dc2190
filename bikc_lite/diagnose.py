"""Where closed-loop episodes fail: ``python -m bikc_lite diagnose --task T --checkpoint DIR ...``.

Each rollout is classified from the simulation state it went through (rewards, object
poses, BiKC's keypose switches), not from a video:

- Insertion: ``no grasp`` (max reward < 2: not both objects lifted), ``dropped`` (both
  lifted, later not, never touching; with which object fell first, or ``flung`` when the
  physics threw one above 0.5 m), ``no contact`` (both lifted to the end, peg never
  touches the socket; with the closest peg-socket offset in x/y/z), ``contact, not
  inserted`` (max reward 3), ``success``;
- Transfer: ``no touch`` (0), ``no lift`` (1), ``no hand-over touch`` (2), ``touch, no
  transfer`` (3), ``success``; ``dropped`` when the cube was lifted and ends on the table.

For a policy with a keypose predictor it also counts the target switches and the
closest approach to the target that was never reached (in the raw 14-D joint norm the
switching rule uses, checked at chunk boundaries), so "stuck on keypose k_j" is a count.
Unlike ``eval``, any seeds may be used, demonstration seeds included (the in-distribution check).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from .aloha import task_names, task_spec
from .eval_cli import add_settings_arguments


def classify(rollout, task: str) -> dict:
    """The outcome of one :class:`~bikc_lite.evaluate.Rollout`: ``{"seed", "max_reward", "category",
    "switches", "stuck_on", "closest_to_target"}`` and what the task's ``outcome`` adds (Insertion:
    "peg_socket", "dropped")."""
    r = np.asarray(rollout.rewards)
    best = int(r.max()) if r.size else 0
    poses = rollout.object_poses
    out = {"seed": int(rollout.seed), "max_reward": best}
    out.update(task_spec(task).outcome(r, poses))
    events = list(rollout.targets)
    if events:  # (step, target (14,), deviation) per target; the first is set at reset
        out["switches"] = len(events) - 1
        out["stuck_on"] = len(events)  # the keypose index k_j the last target stands for
        target = np.asarray(events[-1][1])
        t0 = int(events[-1][0])
        q = np.asarray(rollout.qpos)[t0:]
        out["closest_to_target"] = float(np.linalg.norm(q - target, axis=1).min()) if len(q) else None
    return out


def taxonomy(outcomes: list[dict]) -> dict:
    """Counts: ``{"category": {name: n}, "switches_by_max_reward": {switches: {max reward: n}}}``."""
    table: dict[int, Counter] = {}
    for o in outcomes:
        if "switches" in o:
            table.setdefault(o["switches"], Counter())[o["max_reward"]] += 1
    return {"category": dict(Counter(o["category"] + (f" ({o['dropped']})" if "dropped" in o else "")
                                     for o in outcomes).most_common()),
            "switches_by_max_reward": {str(k): dict(sorted(v.items())) for k, v in sorted(table.items())}}


def offline_report(policy, demos, *, batches: int | None = None) -> dict:
    """:func:`bikc_lite.metrics.generator_report` of ``policy``'s generator on the held-out windows of the
    split its training used (``demos`` must be the demos it was trained on), printed and returned."""
    from .datasets import fixed_batches
    from .metrics import generator_report
    from .runs import heldout_sets

    from .policies.registry import KINDS

    if not KINDS[policy.kind].samples_chunks:
        sampled = ", ".join(k for k, v in KINDS.items() if v.samples_chunks)
        raise ValueError(f"--offline measures the sampled chunk generators ({sampled}); {KINDS[policy.kind].title} "
                         f"predicts its chunks otherwise, from other windows")
    pre = policy.preset
    held = heldout_sets(policy.task, demos, policy.generator.spec.keys, policy.normalizer, pre, policy.seed)
    val = fixed_batches(held["traj"], batches or pre.train.val_batches, pre.train.batch_size, policy.seed)
    rep = generator_report(policy.generator, val, policy.normalizer, action_horizon=pre.policy.action_horizon)
    jit = rep.get("jitter", {})
    print(f"offline, {len(held['files'])} held-out episodes: action error {rep['action_mae_raw']:.4f} rad, "
          f"chunk jitter {jit.get('sampled_rad_per_step', float('nan')):.4f} rad/step against the demos' "
          f"{jit.get('demo_rad_per_step', float('nan')):.4f} ({jit.get('ratio', float('nan')):.2f}x)")
    for k, v in rep.get("by_steps", {}).items():
        print(f"  {k}-step sampling: error {v['action_mae_raw']:.4f} rad, jitter {v['jitter_ratio']:.2f}x")
    if "noise_dependence" in rep:
        nd = rep["noise_dependence"]
        print(f"  one-step chunk from z against -z: {nd['antithetic_mae_raw']:.4f} rad apart "
              f"(error against the demo {nd['mae_raw']:.4f})")
        print("  denoising error |f(x + sigma z, sigma) - x| (rad; * = a training level): " + ", ".join(
            f"{r['sigma']:.3g}{'*' if r['on_grid'] else ''} {r['mae_raw']:.4f}" for r in rep["denoising_error"]))
    return rep


def add_arguments(p) -> None:
    p.add_argument("--task", required=True, help=" | ".join(task_names()))
    p.add_argument("--checkpoint", required=True, help="folder written by `train`")
    p.add_argument("--seeds", default=None, help="first:count, e.g. 1000:50 (demonstration seeds allowed)")
    p.add_argument("--offline", default=None, metavar="DEMOS",
                   help="also (or, without --seeds, only) measure the generator on the held-out windows of the "
                        "demos it was trained on: action error and chunk jitter by sampling steps, and for "
                        "consistency generators the noise dependence and the denoising error across sigma")
    p.add_argument("--first-targets", default=None, metavar="FIRST:COUNT",
                   help="BiKC on a task with demonstrated orders (Insertion): where the first predicted target lies "
                        "from these initial states, against each order's first demonstrated keypose and their mean")
    p.add_argument("--target-samples", type=int, default=1, metavar="N",
                   help="with --first-targets: draws per initial state (a modal keypose head draws anew each time)")
    add_settings_arguments(p)  # the evaluation settings, as eval's
    p.add_argument("--json", default=None, help="also write the outcomes and counts here")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    p.add_argument("--no-progress", action="store_true")


def _seed_range(text: str, flag: str) -> tuple[int, int]:
    first, _, count = str(text).partition(":")
    if not (first.isdigit() and count.isdigit() and int(count) >= 1):
        raise ValueError(f"{flag} must look like FIRST:COUNT with COUNT >= 1, e.g. 1000:50; got {text!r}")
    return int(first), int(count)


def main(args) -> int:
    from .eval_cli import apply_settings, check_settings, settings_of
    from .evaluate import evaluate_policy
    from .policies import load_policy
    from .utils import check_writable, write_json_or_print

    spec = task_spec(args.task)
    if args.seeds is None and args.offline is None and args.first_targets is None:
        raise ValueError("diagnose needs --seeds FIRST:COUNT (closed-loop rollouts), --offline DEMOS, "
                         "--first-targets FIRST:COUNT, or several")
    first, count = _seed_range(args.seeds, "--seeds") if args.seeds is not None else (None, None)
    targets = _seed_range(args.first_targets, "--first-targets") if args.first_targets is not None else None
    if args.offline is not None and not Path(args.offline).is_dir():
        raise FileNotFoundError(f"--offline {args.offline} is not a folder of episodes")
    out = check_writable(args.json, overwrite=args.overwrite, what="--json") if args.json else None
    check_settings(**settings_of(args), task=args.task)
    policy = load_policy(args.checkpoint, task=args.task)
    offline = offline_report(policy, args.offline) if args.offline is not None else None
    first_targets = None
    if targets is not None:
        from .first_targets import first_target_report, print_report

        apply_settings(policy, **settings_of(args))
        first_targets = first_target_report(policy, args.task, range(targets[0], targets[0] + targets[1]),
                                            args.target_samples)
        print_report(first_targets)
    extra = {k: v for k, v in (("offline", offline), ("first_targets", first_targets)) if v is not None}
    if args.seeds is None:
        if out is not None:
            write_json_or_print(out, {"task": args.task, "checkpoint": str(Path(args.checkpoint).resolve()),
                                      **extra})
            print(f"wrote {out}")
        return 0
    apply_settings(policy, **settings_of(args))
    report, rollouts = evaluate_policy(policy, args.task, int(count), int(first), progress=not args.no_progress)
    outcomes = [classify(r, args.task) for r in rollouts]
    tax = taxonomy(outcomes)
    print(f"{policy.kind} on {args.task}, seeds {first}..{int(first) + int(count) - 1}: overall "
          f"{100 * report['overall_success']:.0f}%; " + ", ".join(
              f"{n} {100 * v:.0f}%" if v is not None else f"{n} -" for n, v in report["stage_success"].items()))
    print("outcomes:", ", ".join(f"{k} {v}" for k, v in tax["category"].items()))
    if tax["switches_by_max_reward"]:
        print("keypose switches -> {max reward: episodes}:", tax["switches_by_max_reward"])
    if out is not None:
        write_json_or_print(out, {"task": args.task, "checkpoint": str(Path(args.checkpoint).resolve()),
                                  "seeds": [int(first), int(count)], "keypose_threshold": policy.keypose_threshold,
                                  "action_smoothing": policy.action_smoothing,
                                  "keypose_joints": policy.keypose_joints,
                                  "stage_names": list(spec.stage_names), "stage_success": report["stage_success"],
                                  "overall_success": report["overall_success"], "taxonomy": tax,
                                  "outcomes": outcomes, **extra})
        print(f"wrote {out}")
    return 0
