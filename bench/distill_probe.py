"""Probes behind docs/generator.md's consistency-distillation section (Insertion, state observations).

    python bench/distill_probe.py chain [--teacher data/pretrained/insertion/dp]
        the teacher's DDIM chain from sigma_max z through each grid, against the demonstrated chunks
        of 64 held-out windows (raw rad): what a student distilled on that grid can at best reach
    python bench/distill_probe.py grid {ddim10-ct,ddim10-cd,curriculum-cd} STEPS
        a short CP training whose pairs come from that grid, with consistency training's target
        (x + sigma_n z) or the teacher's (cd); prints the held-out one-step error every 500 steps

One math thread; the demos are data/demos/insertion (make them with `python -m bikc_lite demos
--task insertion --episodes 50 --seed 0 --out data/demos/insertion`).
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from bikc_lite import consistency as cm
from bikc_lite.cli import override
from bikc_lite.config import get_preset
from bikc_lite.datasets import fixed_batches, make_datasets
from bikc_lite.metrics import action_error
from bikc_lite.policies import build_policy, load_policy
from bikc_lite.policies.teacher import DiffusionTeacher
from bikc_lite.train import fit

DEMOS = "data/demos/insertion"


def _setup(teacher_dir: str, steps: int = 1):
    teacher = load_policy(teacher_dir)
    preset = override(get_preset("reference"), ["consistency.training=cd", f"consistency.teacher={teacher_dir}"])
    preset = preset.replace(train=dataclasses.replace(preset.train, generator_steps=steps))
    pc = preset.policy
    data = make_datasets(DEMOS, teacher.spec.keys, preset.train.val_fraction, 0, pc.obs_horizon, pc.horizon,
                         task="insertion", pad="stage")
    return teacher, preset, data


def _chain(denoise, levels_desc, z, sigma_max):
    x = sigma_max * z
    for hi, lo in zip(levels_desc[:-1], levels_desc[1:]):
        d = denoise(x, torch.full((z.shape[0],), hi, dtype=torch.float64))
        x = d + (lo / hi) * (x - d)
    return x.clamp(-1.0, 1.0)


@torch.no_grad()
def chain(teacher_dir: str) -> None:
    teacher, preset, data = _setup(teacher_dir)
    cfg, norm = preset.consistency, data["normalizer"]
    batch = fixed_batches(data["traj"][1], 2, 64, 0)[0]
    t = DiffusionTeacher(teacher.generator)
    denoise = t.denoiser(t.condition(batch["obs"]))
    x = batch["action"]
    z = torch.randn(x.shape, generator=torch.Generator().manual_seed(0))

    def rad(a):
        return float((torch.as_tensor(norm.unnormalize("action", a.double().numpy()))
                      - torch.as_tensor(norm.unnormalize("action", x.double().numpy()))).abs().mean())

    ddpm = t.ddpm
    sig = ddpm.sigmas().tolist()
    own = ddpm.sample(teacher.generator.unet, x.shape, t.condition(batch["obs"]), steps=10, sampler="ddim",
                      rng=torch.Generator().manual_seed(1))
    print(f"DP-10's own DDIM sampler: {rad(own):.4f} rad")
    rows = {"the 12 DDIM-10 levels": [cfg.sigma_min] + [sig[i] for i in ddpm.timesteps(10)][::-1] + [cfg.sigma_max]}
    for k in (1, 2, 5):
        rows[f"every {k}th teacher level"] = [cfg.sigma_min] + [s for s in sig[::k] if s < cfg.sigma_max] + [cfg.sigma_max]
    for n in (11, 41, 161):
        full = cm.karras_sigmas(n, cfg.sigma_min, cfg.sigma_max, cfg.rho).tolist()
        rows[f"CT's Karras grid, N = {n}"] = full
        rows[f"CT's Karras grid, N = {n}, without its levels below {sig[0]:.3f}"] = full[:1] + [s for s in full[1:] if s >= sig[0]]
    for name, levels in rows.items():
        print(f"{name} ({len(levels)} levels): {rad(_chain(denoise, sorted(levels, reverse=True), z, cfg.sigma_max)):.4f} rad")


def grid(mode: str, steps: int, teacher_dir: str) -> None:
    teacher, preset, data = _setup(teacher_dir, steps)
    cfg, pc, norm = preset.consistency, preset.policy, data["normalizer"]
    pol = build_policy("cp", "insertion", "state", norm, preset, "cpu", 0)
    t = DiffusionTeacher(teacher.generator)
    pol.generator.objective.teacher = t
    ddim = sorted([cfg.sigma_min] + [float(t.ddpm.sigmas()[i]) for i in t.ddpm.timesteps(10)] + [cfg.sigma_max])
    ddim = torch.tensor(ddim, dtype=torch.float64)

    def loss(m, b, k, n):
        x, cond = b["action"], m.condition(b["obs"])
        levels = ddim if mode.startswith("ddim10") else pol.generator.objective.cd_grid(k, n)
        target = (lambda xh, s: x) if mode.endswith("-ct") else t.denoiser(t.condition(b["obs"]))
        return cm.cd_loss(m.unet, x, cond, levels, target, cfg)[0]  # a point-mass "teacher" D = x is CT's target

    val = fixed_batches(data["traj"][1], preset.train.val_batches, preset.train.batch_size, 0)
    r = fit(pol.generator, loss, data["traj"][0], val, steps=steps, preset=preset, device="cpu", seed=0, name="g",
            progress=False, val_metric=lambda m, bs: action_error(m, bs, norm, action_horizon=pc.action_horizon)[
                "action_mse_normalized"])
    print(mode, "held-out one-step error (normalized):", ", ".join(f"{k}: {v:.4f}" for k, v in r["val_metric"]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("chain", "grid"))
    p.add_argument("mode", nargs="?", choices=("ddim10-ct", "ddim10-cd", "curriculum-cd"))
    p.add_argument("steps", nargs="?", type=int, default=1000)
    p.add_argument("--teacher", default="data/pretrained/insertion/dp")
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.what == "chain":
        chain(a.teacher)
    else:
        if a.mode is None:
            p.error("grid needs a mode")
        grid(a.mode, a.steps, a.teacher)


if __name__ == "__main__":
    main()
