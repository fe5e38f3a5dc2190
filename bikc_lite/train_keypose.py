"""BiKC's keypose predictor trained on its own beside a trained generator: ``train --policy bikc
--predictor-only --from DIR --out DIR2 [--set policy.predictor_head=bins]``.

The paper trains the two BiKC models separately (Sec. 4.3): the generator learns from the
demonstrations' own keyposes and never sees a predicted one, so a new predictor (another head, other
demos) can be trained in a minute and put beside an existing generator. The checkpoint written is a
complete policy: the source's generator and normalizer unchanged, the new predictor, and a train.json
that keeps the source's generator record and says where the generator came from ("generator_from").
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import torch

from .config import Preset
from .datasets import KeyposeDataset, fixed_batches, load_demo_episodes, split_episodes
from .metrics import keypose_error
from .utils import check_writable, file_digests, git_commit, seed_everything, versions, write_json

PREDICTOR_ONLY_FIELDS = ("predictor_",)
"""``--set`` may change only these ``policy`` fields with ``--predictor-only`` (the generator stays as trained)."""


def fit_predictor(policy, kp_train, kp_val, *, preset: Preset, device: str, seed: int, out: Path | None,
                  progress: bool, fingerprint: dict) -> dict:
    """Prepare and train ``policy.predictor`` on T_keypose; returns the train.json entries
    ``{"predictor": summary, "predictor_head": {...}, "offline": keypose errors}``."""
    from .train import _summary, fit

    tc = preset.train
    prepared = policy.predictor.prepare(kp_train, seed)
    kp_val_b = fixed_batches(kp_val, tc.val_batches, tc.batch_size, seed)
    r = fit(policy.predictor, lambda m, b, s, n: m.loss(b, s, n), kp_train, kp_val_b, steps=tc.predictor_steps,
            preset=preset, device=device, seed=seed, name="predictor", out=out, progress=progress,
            fingerprint=fingerprint)
    head = {"kind": policy.predictor.head_kind, **prepared}
    torch_state = torch.get_rng_state()
    torch.manual_seed(seed)  # a modal head's error is of its samples: the same draws at every evaluation
    offline = keypose_error(policy.predictor, kp_val_b, policy.normalizer, device)
    if policy.predictor.head_kind != "mse":
        mode = keypose_error(policy.predictor, kp_val_b, policy.normalizer, device, sampling="mode")
        offline["keypose_l2_raw_per_stage_mode"] = mode.get("keypose_l2_raw_per_stage", {})
    torch.set_rng_state(torch_state)
    targets = heldout_first_targets(policy, kp_val)
    if targets is not None:
        offline["first_targets"] = targets
    return {"predictor": _summary(r), "predictor_head": head, "offline": offline}


def heldout_first_targets(policy, kp_val, samples: int = 10) -> dict | None:
    """:func:`bikc_lite.first_targets.first_target_report`'s summary from the initial states of the held-out
    episodes when they were demonstrated in more than one order (None otherwise): where the first target lies
    against each order's first keypose and their mean, from states the predictor did not learn from."""
    from .aloha import task_spec
    from .first_targets import first_target_report

    episodes = getattr(kp_val, "episodes", None) or []
    orders = {ep.attrs.get("order") for ep in episodes}
    if not task_spec(policy.task).orders or len(orders - {None}) < 2 or any("seed" not in ep.attrs for ep in episodes):
        return None
    seeds = [ep.attrs["seed"] for ep in episodes]
    policy.predictor.eval()
    return first_target_report(policy, policy.task, seeds, samples)["summary"]


def predictor_preset(source: Preset, assignments) -> Preset:
    """The source checkpoint's preset with ``--set`` assignments that touch only the predictor applied."""
    from .cli import override, split_assignment

    for item in assignments or ():
        section, name, _ = split_assignment(item, dotted=True)
        if section != "policy" or not name.startswith(PREDICTOR_ONLY_FIELDS):
            raise ValueError(f"--set {item!r}: with --predictor-only only the predictor's fields can change "
                             f"(policy.predictor_*); the generator is the source checkpoint's as trained")
    return override(source, assignments, ("policy",))


def train_predictor_only(source, demos, out, *, assignments=(), seed: int = 0, predictor_steps: int | None = None,
                         progress: bool = True, device: str | None = None, overwrite: bool = False):
    """Train a new keypose predictor beside the generator of the BiKC checkpoint ``source`` and save
    the whole policy to ``out``; return (policy, report)."""
    from .policies import default_device, load_policy
    from .policies.predictor import KeyposePredictor
    from .resume import read_resume
    from .train import _checked_run

    source = Path(source)
    base = load_policy(source, device="cpu")
    if base.predictor is None:
        raise ValueError(f"--from {source} is a {base.kind} policy without a keypose predictor; --predictor-only "
                         f"needs a BiKC checkpoint (bikc or kdp)")
    out = Path(out)
    if out.resolve() == source.resolve():
        raise ValueError(f"--out {out} is the --from checkpoint itself; write the new policy to another folder")
    preset = predictor_preset(base.preset, assignments)
    preset, spec, out = _checked_run(base.task, base.kind, base.obs_mode, preset, None, predictor_steps, out, overwrite)
    device = device or default_device()
    seed_everything(seed)
    tc = preset.train
    from .data import list_episodes

    files = list_episodes(Path(demos))
    train_files, val_files = split_episodes(files, tc.val_fraction, seed)
    keys = spec.keys
    kp_train = KeyposeDataset(load_demo_episodes(train_files, keys, None, base.task), keys, base.normalizer)
    kp_val = (KeyposeDataset(load_demo_episodes(val_files, keys, None, base.task), keys, base.normalizer)
              if val_files else None)
    fingerprint = {"preset": preset.to_dict(), "seed": seed, "policy": base.kind, "task": base.task,
                   "obs_mode": base.obs_mode, "demos": file_digests(train_files + val_files),
                   "from": file_digests([source / "policy.pt"])}
    torch.manual_seed(seed)
    predictor = KeyposePredictor(spec, preset.policy, preset.consistency)
    from .policies import Policy

    policy = Policy(base.kind, base.task, base.obs_mode, preset, base.generator, base.normalizer, predictor, device,
                    seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    check_writable(out / "policy.pt", overwrite=True, protect=False, what="--out")
    if overwrite:
        (out / "resume_predictor.pt").unlink(missing_ok=True)
    else:
        read_resume(out / "resume_predictor.pt", tc.predictor_steps, fingerprint, "predictor", "cpu")
    t0 = time.perf_counter()
    fitted = fit_predictor(policy, kp_train, kp_val, preset=preset, device=device, seed=seed, out=out,
                           progress=progress, fingerprint=fingerprint)
    src_train = dict(base.train_info)
    offline = {k: v for k, v in (src_train.get("offline") or {}).items() if not k.startswith("keypose_")}
    offline.update(fitted["offline"])
    # the generator's own record, as its train command wrote it (a source that was itself predictor-only
    # passes on its generator's record)
    gen_from = src_train.get("generator_from") or {
        "checkpoint": str(source), "sha256": file_digests([source / "policy.pt"]),
        "train": {k: src_train.get(k) for k in ("preset", "task", "policy", "obs", "seed", "overrides", "demos",
                                                "commit")}}
    gen_overrides = list(gen_from["train"].get("overrides") or [])
    report = {**{k: v for k, v in src_train.items() if k not in ("predictor", "offline", "predictor_head")},
              "overrides": gen_overrides + list(assignments),
              "predictor": fitted["predictor"], "predictor_head": fitted["predictor_head"], "offline": offline,
              "generator_from": gen_from,
              "predictor_only": {"from": str(source), "from_sha256": file_digests([source / "policy.pt"]),
                                 "seed": seed, "overrides": list(assignments), "steps": tc.predictor_steps,
                                 "demos": str(demos), "train_episodes": len(train_files),
                                 "val_episodes": len(val_files), "device": device, "commit": git_commit(),
                                 "wall_seconds": round(time.perf_counter() - t0, 1)},
              "versions": versions()}
    report["train_seconds"] = round(report["predictor"]["seconds"] + float(
        (src_train.get("generator") or {}).get("seconds", 0.0)), 1)
    policy.train_info = {k: v for k, v in report.items() if k != "versions"}
    policy.save(out)
    write_json(out / "train.json", report)
    (out / "resume_predictor.pt").unlink(missing_ok=True)
    return policy, report


def predictor_command(report: dict) -> list[str] | None:
    """For a ``train --predictor-only`` run: the argv that trains its predictor beside the generator that
    :func:`train_command` reproduces (``{generator}`` the generator's folder); None for any other run."""
    po = report.get("predictor_only")
    if not po:
        return None
    cmd = ["train", "--task", report["task"], "--policy", report["policy"], "--obs", report["obs"],
           "--seed", str(po["seed"]), "--predictor-only", "--from", "{generator}",
           "--predictor-steps", str(po["steps"])]
    for o in po.get("overrides") or []:
        cmd += ["--set", o]
    return cmd + ["--demos", "{demos}", "--out", "{out}", "--no-progress"]


def predictor_entry(rep: dict, demos: Path) -> dict:
    """``{"predictor_command": ...}`` for a ``train --predictor-only`` run (checked to have learned from the
    generator's demos), else {}."""
    cmd = predictor_command(rep)
    if cmd is None:
        return {}
    check_predictor_demos(rep, demos)
    return {"predictor_command": "python -m bikc_lite " + shlex.join(cmd)}


def check_predictor_demos(rep: dict, demos: Path) -> None:
    """A predictor-only run ships only when its predictor learned from the same demos as its generator (the
    manifest records one demo set, which ``reproduce`` regenerates for both commands)."""
    pd = Path(rep["predictor_only"]["demos"])
    if not pd.is_dir():
        raise FileNotFoundError(f"the predictor's demos {pd} (train.json predictor_only.demos) are not here; "
                                f"they must be the generator's demos to ship this run")
    mine, theirs = file_digests(sorted(pd.glob("*.hdf5"))), file_digests(sorted(Path(demos).glob("*.hdf5")))
    if mine != theirs:
        raise ValueError(f"the predictor was trained on {pd}, which differs from the generator's demos {demos}; "
                         f"a shipped policy's two models learn from one demo set")


def main(args) -> int:
    """``train --predictor-only --from DIR``: checks, then :func:`bikc_lite.train_keypose.train_predictor_only`."""
    from .policies.policy import read_checkpoint_meta

    if not (args.predictor_only and args.source is not None):
        raise ValueError("--predictor-only and --from go together: --predictor-only --from DIR trains a new keypose "
                         "predictor beside the generator of the BiKC checkpoint DIR")
    if args.steps is not None:
        raise ValueError("--steps sets generator steps; with --predictor-only the generator is not trained "
                         "(use --predictor-steps)")
    if args.preset is not None:
        raise ValueError("--preset does not apply with --predictor-only: the preset is the --from checkpoint's")
    meta = read_checkpoint_meta(args.source)
    for flag, want, have in (("--task", args.task, meta["task"]), ("--policy", args.policy, meta["kind"]),
                             ("--obs", args.obs, meta["obs"])):
        if want != have:
            raise ValueError(f"{flag} {want} does not match the --from checkpoint {args.source} ({have})")
    if not Path(args.demos).is_dir():
        raise FileNotFoundError(f"--demos {args.demos} is not a folder of episodes")
    _, rep = train_predictor_only(args.source, args.demos, args.out, assignments=args.set, seed=args.seed,
                                  predictor_steps=args.predictor_steps, progress=not args.no_progress,
                                  overwrite=args.overwrite)
    off = rep["offline"]
    print(f"trained a {rep['predictor_head']['kind']} keypose predictor beside {args.source}'s generator in "
          f"{rep['predictor']['seconds']:.0f} s: loss {rep['predictor']['final_loss']:.4f} "
          f"(val {rep['predictor']['final_val_loss']}); held-out keypose error per stage "
          f"{ {k: round(v, 3) for k, v in off.get('keypose_l2_raw_per_stage', {}).items()} }")
    print(f"checkpoint: {Path(args.out).resolve()} (train.json beside it)")
    return 0
