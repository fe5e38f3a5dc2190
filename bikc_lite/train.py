"""Training BiKC, CP and DP: ``python -m bikc_lite train --task T --policy bikc|cp|dp ...``.

Both BiKC models are trained separately (paper Sec. 4.3): the keypose predictor on
T_keypose with MSE (eq. keypose_loss) and the trajectory generator on T_traj with the
consistency-training loss (eq. traj_loss); CP is the generator without the keypose
input, DP the same network as a DDPM. AdamW, batch 64, cosine learning rate with warm-up,
a validation loss on held-out episodes, resumable checkpoints, CPU or CUDA.

The checkpoint folder holds ``policy.pt`` + ``policy.json`` (see :mod:`bikc_lite.policies`),
``train.json`` (losses, offline errors, wall time) and, while training, ``resume_<part>.pt``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from .aloha import check_choice, task_names, task_spec
from .cli import override
from .config import TRAINING_SECTIONS, Preset, get_preset, preset_name
from .datasets import fixed_batches
from .metrics import action_error, generator_report
from .policies import KINDS, OBS_MODES, Policy, build_policy, obs_spec
from .policies.registry import policy_kinds
from .resume import read_resume
from .utils import adamw, atomic_path, check_writable, cosine_lr, file_digests, git_commit, seed_everything, versions, write_json
from .utils import progress as progress_bar


def _to(batch, device):
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


class _Epochs:
    """Shuffled batches of a dataset forever, with a resumable position.

    Each epoch draws its order from the torch generator ``rng`` exactly as a shuffling
    ``DataLoader(dataset, batch_size, shuffle=True, drop_last, generator=rng)`` does (one int64
    for the workers' base seed, the permutation, and the sampler's remainder permutation), so the
    batches are a DataLoader's; each batch is gathered at once by ``dataset.batch(indices)``
    (the project's datasets) instead of item by item (any other indexable dataset). The generator's state at the start of the current epoch and the
    batches consumed since are the position, so a resumed run sees exactly the batches an
    uninterrupted one would.
    """

    def __init__(self, dataset, batch_size: int, drop_last: bool, rng: torch.Generator):
        self.dataset, self.batch_size, self.drop_last, self.rng = dataset, int(batch_size), bool(drop_last), rng
        self._order, self.epoch_state, self.consumed = None, None, 0

    def _start_epoch(self) -> None:
        self.epoch_state, self.consumed = self.rng.get_state(), 0
        n = len(self.dataset)
        torch.empty((), dtype=torch.int64).random_(generator=self.rng)  # the DataLoader iterator's base seed
        perm = torch.randperm(n, generator=self.rng)
        torch.randperm(n, generator=self.rng)  # the sampler's (empty) remainder, drawn at the epoch's end
        full = n // self.batch_size
        self._order = [perm[i * self.batch_size:(i + 1) * self.batch_size] for i in range(full)]
        if not self.drop_last and n % self.batch_size:
            self._order.append(perm[full * self.batch_size:])

    def __next__(self):
        if self._order is None or self.consumed == len(self._order):
            self._start_epoch()
        idx = self._order[self.consumed]
        gather = getattr(self.dataset, "batch", None)
        batch = gather(idx) if gather is not None else default_collate([self.dataset[int(i)] for i in idx])
        self.consumed += 1
        return batch

    def state(self) -> dict:
        return {"epoch_rng": self.epoch_state, "consumed": self.consumed}

    def restore(self, state: dict) -> None:
        """Go back to the saved position: the epoch's order again, then skip the batches already used."""
        if state.get("epoch_rng") is None:
            return
        self.rng.set_state(state["epoch_rng"])
        self._start_epoch()
        self.consumed = state["consumed"]


def fit(model: torch.nn.Module, loss_fn, train_set, val_batches, *, steps: int, preset: Preset,
        device: str, seed: int, name: str, out: Path | None = None, progress: bool = True,
        val_metric=None, fingerprint: dict | None = None) -> dict:
    """Train ``model`` for ``steps`` steps of ``loss_fn(model, batch, step, steps)``.

    Returns {"losses": per-step list (every step), "val": [(step, loss)], "val_metric":
    [(step, value)], "seconds", "segment_seconds", "steps_per_second", "segments"}: ``seconds``
    is the time spent in the training loop over the whole run: this segment's, plus each earlier
    segment's up to its last checkpoint (steps lost after it, and a resume file written before
    this was recorded, count 0); ``segment_seconds`` and ``steps_per_second`` are of the last
    segment, and ``segments`` lists the step each segment started at (``[0]`` for a run never
    interrupted). ``val_metric(model, batches)`` is an
    extra held-out measure (e.g. the action error of sampled chunks, which unlike the CT
    loss is comparable across curriculum stages).

    With ``out``, ``resume_<name>.pt`` is written every ``train.checkpoint_every`` steps
    and, when training ends, once more with the final weights. A later call with the same
    ``steps`` and ``fingerprint`` (what defines the run) continues from it exactly: the
    same batches, noise and weights as an uninterrupted run; a finished state is reused
    without training. The caller removes the file when the run's outputs are saved
    (:func:`train_policy` does).
    """
    tc = preset.train
    g = torch.Generator().manual_seed(seed)
    opt = adamw(model.parameters(), tc.lr, tc.weight_decay)
    start, losses, val, metric = 0, [], [], []
    earlier, starts = 0.0, []   # loop seconds and start steps of the segments before this one
    resume = out / f"resume_{name}.pt" if out is not None else None
    state = read_resume(resume, steps, fingerprint, name, device)
    if state is not None and state.get("done"):
        model.load_state_dict(state["model"])
        model.to(device).eval()
        torch.set_rng_state(state["rng"])  # where the finished run left the global generator
        print(f"{name}: finished in an earlier, interrupted run; reusing its weights ({resume})")
        return state["result"]
    batches = _Epochs(train_set, tc.batch_size, len(train_set) > tc.batch_size, g)
    if state is not None:
        start, losses, val, metric, earlier, starts = _restore(state, model, opt, batches, resume, name, steps)
    model.to(device).train()
    ema = _ema(model, tc, state)
    bar = progress_bar(range(start, steps), f"train {name}", progress, mininterval=1.0)
    t0 = time.perf_counter()
    for step in bar:
        for grp in opt.param_groups:
            grp["lr"] = cosine_lr(step, steps, tc.lr, min(tc.warmup_steps, max(1, steps // 10)))
        batch = _to(next(batches), device)
        loss = loss_fn(model, batch, step, steps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if ema is not None:
            ema.update(model, step)
        losses.append(loss.item())
        done = step + 1
        if val_batches and (done % tc.val_every == 0 or done == steps):
            scored = ema.shadow if ema is not None else model
            val.append((done, evaluate_loss(scored, loss_fn, val_batches, device, done, steps)))
            if val_metric is not None:
                metric.append((done, float(val_metric(scored, val_batches))))
        if progress and step % 20 == 0:
            _postfix(bar, losses, val, (step - start + 1) / max(1e-9, time.perf_counter() - t0))
        if resume is not None and done % tc.checkpoint_every == 0 and done < steps:
            with atomic_path(resume) as tmp:
                torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": done, "steps": steps,
                            **({"ema": ema.shadow.state_dict()} if ema is not None else {}),
                            "losses": losses, "val": val, "metric": metric, "rng": torch.get_rng_state(),
                            "data": batches.state(), "fingerprint": fingerprint,
                            "seconds": earlier + time.perf_counter() - t0, "starts": starts + [start]}, tmp)
    seconds = time.perf_counter() - t0
    if ema is not None:  # inference uses the averaged weights
        model.load_state_dict(ema.shadow.state_dict())
    model.eval()
    result = {"losses": losses, "val": val, "val_metric": metric, "seconds": earlier + seconds,
              "segment_seconds": seconds, "segments": starts + [start],
              "steps_per_second": (steps - start) / seconds if seconds > 0 else float("nan")}
    if resume is not None:
        with atomic_path(resume) as tmp:
            torch.save({"done": True, "model": model.state_dict(), "result": result, "steps": steps,
                        "rng": torch.get_rng_state(), "fingerprint": fingerprint}, tmp)
    return result


def _restore(state: dict, model, opt, batches: _Epochs, resume: Path, name: str, steps: int):
    """Load a resume state into the model, optimizer, global RNG and batch position; returns
    (start step, losses, val, metric, earlier seconds, segment starts)."""
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["opt"])
    for grp in opt.param_groups:  # the saved groups carry the writer's fused/foreach flags
        grp.update({k: opt.defaults[k] for k in ("fused", "foreach") if k in opt.defaults})
    start = state["step"]
    if "seconds" not in state:
        print(f"note: {resume.name} does not record how long steps 0-{start} took; the reported "
              f"training time covers steps {start}-{steps} only")
    torch.set_rng_state(state["rng"])
    batches.restore(state.get("data", {}))
    print(f"resuming {name} from step {start} ({resume})")
    return (start, state["losses"], state["val"], state.get("metric", []), float(state.get("seconds", 0.0)),
            list(state.get("starts", [0])))


def _ema(model, tc, state: dict | None) -> "EMA | None":
    """The run's weight average (None with ema_power 0), restored from a resume state."""
    # NOTE(bikc): inference uses an EMA of the weights for every model (DP's EMAModel, power 0.75); CT's target stays theta- = theta (mu = 0).
    ema = EMA(model, tc.ema_power, tc.ema_max_decay) if tc.ema_power > 0 else None
    if ema is not None and state is not None and "ema" in state:
        ema.shadow.load_state_dict(state["ema"])
    return ema


def _postfix(bar, losses: list, val: list, rate: float) -> None:
    bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", **({"val": f"{val[-1][1]:.4f}"} if val else {}),
                    it_s=f"{rate:.1f}")


class EMA:
    """Exponential moving average of a model's weights, Diffusion Policy's schedule.

    decay_k = min(max_decay, 1 - (1 + k)^-power): 0 at the first step, then rising
    (power 0.75: 0.99 by about step 460, 0.999 by about step 10^4). Buffers are copied.
    """

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        import copy

        self.power, self.max_decay = power, max_decay
        self.shadow = copy.deepcopy(model).eval()
        for p in self.shadow.parameters():
            p.requires_grad_(False)
        self._params = self._buffers = None  # parameter lists, paired on the first update (the model may move first)

    def decay(self, step: int) -> float:
        return min(self.max_decay, 1.0 - (1.0 + step) ** -self.power)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = self.decay(step)
        if self._params is None:
            self._params = (list(self.shadow.parameters()), list(model.parameters()))
            self._buffers = (list(self.shadow.buffers()), list(model.buffers()))
        shadow, params = self._params
        torch._foreach_mul_(shadow, d)  # the same two roundings per element as s.mul_(d).add_(p, alpha=1 - d)
        torch._foreach_add_(shadow, [p.detach() for p in params], alpha=1.0 - d)
        for s, b in zip(*self._buffers):
            s.copy_(b)


@torch.no_grad()
def evaluate_loss(model, loss_fn, batches, device, step, steps) -> float:
    was = model.training
    model.eval()
    torch_state = torch.get_rng_state()
    torch.manual_seed(12345)  # the same noise at every evaluation
    vals = [loss_fn(model, _to(b, device), step, steps).item() for b in batches]
    torch.set_rng_state(torch_state)
    model.train(was)
    return float(np.mean(vals))


# --------------------------------------------------------------------------- the whole job

def train_policy(task: str, kind: str, demos, out, *, preset: Preset | None = None, obs_mode: str = "state",
                 seed: int = 0, steps: int | None = None, predictor_steps: int | None = None,
                 progress: bool = True, device: str | None = None, overwrite: bool = False,
                 overrides=()) -> tuple[Policy, dict]:
    """Train a policy on the episodes in ``demos`` and save it to ``out``; return (policy, report).

    ``overrides`` lists the ``--set`` assignments already applied to ``preset``; they are only
    recorded in ``train.json`` (as "overrides"), so a reader sees what differs from the preset.
    """
    from .datasets import make_datasets
    from .policies import default_device
    from .policies.teacher import attach_teacher
    from .sim.demos import belt_speed_of

    preset, spec, out = _checked_run(task, kind, obs_mode, preset or get_preset(), steps, predictor_steps, out,
                                     overwrite)
    device = device or default_device()
    seed_everything(seed)
    pc, tc = preset.policy, preset.train
    kind_spec = KINDS[kind]
    data = make_datasets(demos, spec.keys, tc.val_fraction, seed, pc.obs_horizon, kind_spec.horizon(preset),
                         task=task, pad=kind_spec.pad)
    _warn_keypose_settings(data["keyposes"], task)
    fingerprint = {"preset": preset.to_dict(), "seed": seed, "policy": kind, "task": task, "obs_mode": obs_mode,
                   "demos": file_digests(data["train_files"] + data["val_files"]),
                   "keyposes": data["keyposes"]["configs"]}
    policy = build_policy(kind, task, obs_mode, data["normalizer"], preset, device, seed)
    norm = data["normalizer"]
    teacher = attach_teacher(policy, preset, data["normalizer"], device)
    out.mkdir(parents=True, exist_ok=True)  # only now: a run refused above leaves no folder behind
    check_writable(out / "policy.pt", overwrite=True, protect=False, what="--out")  # before training, not at save
    if overwrite:  # --overwrite discards what an earlier run left, resume states included
        for p in out.glob("resume_*.pt"):
            p.unlink()
    else:  # another run's resume state is refused now, before any training, and kept
        for name, steps in (("predictor", tc.predictor_steps), ("generator", tc.generator_steps)):
            read_resume(out / f"resume_{name}.pt", steps, fingerprint, name, "cpu")
    t_all = time.perf_counter()
    report = {"task": task, "policy": kind, "obs": obs_mode, "preset": preset.name, "overrides": list(overrides),
              "seed": seed, "device": device,
              "demos": str(demos), "train_episodes": len(data["train_files"]), "val_episodes": len(data["val_files"]),
              "keyposes": data["keyposes"], "versions": versions(), "commit": git_commit()}
    belt = belt_speed_of(data["train_files"] + data["val_files"], task)
    if belt is not None:
        report["belt_speed"] = belt  # eval runs the belt at this speed unless told otherwise
    if teacher:
        report["teacher"] = teacher
    traj_tr, traj_va = data["traj"]
    traj_val = fixed_batches(traj_va, tc.val_batches, tc.batch_size, seed)
    if policy.predictor is not None:
        from .train_keypose import fit_predictor

        kp_tr, kp_va = data["keypose"]
        fitted = fit_predictor(policy, kp_tr, kp_va, preset=preset, device=device, seed=seed, out=out,
                               progress=progress, fingerprint=fingerprint)
        report["predictor"], report["offline"] = fitted["predictor"], fitted["offline"]
        if policy.predictor.head_kind != "mse":  # the paper's head records nothing new
            report["predictor_head"] = fitted["predictor_head"]
    own = kind_spec.train_overrides(preset)  # e.g. ACT's learning rate and batch size
    gen_preset = preset.replace(train=dataclasses.replace(tc, **own)) if own else preset
    if own:
        traj_val = fixed_batches(traj_va, tc.val_batches, gen_preset.train.batch_size, seed)
    r = fit(policy.generator, lambda m, b, s, n: m.loss(b, s, n)[0], traj_tr, traj_val, steps=tc.generator_steps,
            preset=gen_preset, device=device, seed=seed, name="generator", out=out, progress=progress,
            fingerprint=fingerprint, val_metric=lambda m, batches: action_error(m, batches, norm, action_horizon=pc.action_horizon,
                                                       device=device)["action_mse_normalized"])
    report["generator"] = _summary(r)
    report.setdefault("offline", {}).update(generator_report(policy.generator, traj_val, norm,
                                                             action_horizon=pc.action_horizon, device=device))
    report["wall_seconds"] = round(time.perf_counter() - t_all, 1)
    # the training loops' time over every segment of a resumed run (wall_seconds is this command's)
    report["train_seconds"] = round(sum(report[k]["seconds"] for k in ("predictor", "generator")
                                        if isinstance(report.get(k), dict) and "seconds" in report[k]), 1)
    policy.train_info = {k: v for k, v in report.items() if k not in ("versions",)}
    policy.save(out)
    write_json(out / "train.json", report)
    for p in out.glob("resume_*.pt"):  # the run's outputs are saved: its resume states are done with
        p.unlink()
    return policy, report


def _checked_run(task, kind, obs_mode, preset: Preset, steps, predictor_steps, out, overwrite):
    """(preset with the steps actually run, observation spec, out folder) of a run, or a clear error."""
    check_choice("policy", kind, policy_kinds())
    spec = obs_spec(task, obs_mode, preset.policy)  # checks the task and the observation mode
    # the checkpoint's stored preset names the steps actually run, so a --steps run is never
    # mistaken for one trained with the preset's own budget (runs.load_or_train compares presets)
    ran = {k: v for k, v in (("generator_steps", steps), ("predictor_steps", predictor_steps)) if v is not None}
    for k, v in ran.items():
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{k.replace('_', ' ')} must be a positive integer; got {v!r}")
    if ran:
        preset = preset.replace(train=dataclasses.replace(preset.train, **ran))
    out = Path(out)
    if (out / "policy.pt").exists() and not overwrite:
        raise FileExistsError(f"{out} already holds a trained policy; pass --overwrite or another --out")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    return preset, spec, out


def _warn_keypose_settings(info: dict, task: str) -> None:
    """Say so when the keyposes were found with settings other than the task's defaults (recorded in train.json)."""
    import json

    from .keyposes import KeyposeConfig

    default = json.loads(json.dumps(KeyposeConfig.for_task(task).to_dict()))  # tuples as stored: lists
    for cfg in info["configs"]:
        if cfg is None:
            print("note: some stored keyposes record no settings (written by another tool?)")
            continue
        diff = sorted(k for k in set(cfg) | set(default) if cfg.get(k) != default.get(k))
        if diff:
            print(f"note: keyposes were found with settings that differ from {task}'s defaults in "
                  f"{', '.join(diff)} (recorded in train.json under 'keyposes')")


def _summary(r: dict) -> dict:
    losses = r["losses"]
    tail = losses[-max(1, min(100, len(losses) // 10)):]
    return {"steps": len(losses), "final_loss": float(np.mean(tail)), "val": r["val"],
            "final_val_loss": r["val"][-1][1] if r["val"] else None,
            "val_action_mse": r.get("val_metric", []), "seconds": round(r["seconds"], 1),
            "steps_per_second": round(r["steps_per_second"], 2), "segments": r.get("segments", [0]),
            "loss_curve": [float(np.mean(losses[i:i + 50])) for i in range(0, len(losses), 50)]}


def add_arguments(p) -> None:
    p.add_argument("--task", required=True, help=" | ".join(task_names()))
    p.add_argument("--policy", required=True, help=" | ".join(policy_kinds()))
    p.add_argument("--demos", required=True, help="folder of episode_<i>.hdf5 files")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--preset", default=None, help="smoke | lesson | reference | paper (default: $BIKC_LITE_PRESET or lesson)")
    p.add_argument("--obs", default="state", help=" | ".join(OBS_MODES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="generator steps (default: the preset's)")
    p.add_argument("--predictor-steps", type=int, default=None, help="BiKC predictor steps (default: the preset's)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="change one preset field for this run, e.g. consistency.sigma_max=80 (repeatable; "
                        "stored in the checkpoint)")
    p.add_argument("--overwrite", action="store_true", help="replace a policy already in --out")
    p.add_argument("--predictor-only", action="store_true",
                   help="BiKC: train only a new keypose predictor beside the generator of --from (its --set may change "
                        "policy.predictor_* only; the preset is the checkpoint's)")
    p.add_argument("--from", dest="source", default=None, metavar="DIR",
                   help="with --predictor-only: the trained BiKC checkpoint whose generator and normalizer are kept")
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    if not 0 <= args.seed <= 2**32 - 1:
        raise ValueError(f"--seed must be a whole number in 0..2**32 - 1, got {args.seed}")
    if args.predictor_only or args.source is not None:
        from .train_keypose import main as predictor_only_main

        return predictor_only_main(args)
    preset = override(get_preset(preset_name(args.preset)), args.set, TRAINING_SECTIONS)
    task_spec(args.task)  # a clear error naming the valid tasks
    if not Path(args.demos).is_dir():
        raise FileNotFoundError(f"--demos {args.demos} is not a folder of episodes")
    policy, rep = train_policy(args.task, args.policy, args.demos, args.out, preset=preset, obs_mode=args.obs,
                               seed=args.seed, steps=args.steps, predictor_steps=args.predictor_steps,
                               progress=not args.no_progress, overwrite=args.overwrite, overrides=args.set)
    parts = [f"{k} loss {rep[k]['final_loss']:.4f} (val {rep[k]['final_val_loss']})"
             for k in ("predictor", "generator") if k in rep]
    print(f"trained {args.policy} on {args.task} in {rep['wall_seconds'] / 60:.1f} min: " + "; ".join(parts))
    off = rep["offline"]
    brief = {k: off[k] for k in ("action_mae_raw", "executed_action_mae_raw", "keypose_mae_raw") if k in off}
    if "jitter" in off:
        brief["jitter_ratio"] = off["jitter"].get("ratio")
    print(f"offline (held-out windows; all measures in train.json): {brief}")
    print(f"checkpoint: {Path(args.out).resolve()} (train.json beside it)")
    return 0

