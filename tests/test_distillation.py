"""Consistency distillation from a diffusion teacher (consistency.training='cd').

References: DDPM's own DDIM sampler (the teacher's steps must be exactly its DDIM steps), a
point-mass data set (where the probability-flow ODE is a straight line, so distillation's target
point is consistency training's), and Gaussian data (whose ideal denoiser and consistency
function are closed forms)."""

from __future__ import annotations

import math

import pytest
import torch

from bikc_lite import consistency as cm
from bikc_lite.config import ConsistencyConfig, DiffusionConfig, get_preset
from bikc_lite.diffusion import DDPM
from bikc_lite.utils import randn

SHAPE = (5, 4, 3)


def _eps_net(x, t, cond):
    """A fixed, nonlinear stand-in for a trained epsilon network."""
    return torch.tanh(0.7 * x + 0.01 * t.reshape(-1, 1, 1)) - 0.2 * x


def test_timesteps_of_the_levels_are_the_integers():
    ddpm = DDPM(DiffusionConfig())
    sig = ddpm.sigmas()
    assert torch.all(sig[1:] > sig[:-1])
    assert torch.allclose(ddpm.timestep_of(sig), torch.arange(len(sig), dtype=torch.float64), atol=1e-9)
    mid = (sig[10] * sig[11]).sqrt()  # halfway in ln sigma
    assert float(ddpm.timestep_of(mid)) == pytest.approx(10.5)


@pytest.mark.parametrize("clip", [True, False])
def test_denoiser_steps_are_the_ddim_sampler_in_variance_exploding_form(clip):
    """x' = D + (sigma'/sigma)(x - D) from the teacher's denoiser reproduces DDPM.sample(ddim) step by step."""
    ddpm = DDPM(DiffusionConfig(clip_sample=clip))
    want, path = ddpm.sample(_eps_net, SHAPE, steps=10, sampler="ddim", rng=torch.Generator().manual_seed(3),
                             return_path=True)
    ts = ddpm.timesteps(10)
    ab = ddpm.alphas_cumprod
    sig = ddpm.sigmas()
    d_fn = ddpm.denoiser(_eps_net)
    x = randn(SHAPE, torch.Generator().manual_seed(3)) / math.sqrt(float(ab[ts[0]]))  # x_sigma = x_t / sqrt(ab_t)
    for i, t in enumerate(ts):
        d = d_fn(x, torch.full((SHAPE[0],), float(sig[t]), dtype=torch.float64))
        if i + 1 == len(ts):
            x = d
        else:
            x = d + float(sig[ts[i + 1]] / sig[t]) * (x - d)
            assert torch.allclose(x * math.sqrt(float(ab[ts[i + 1]])), path[i + 1], atol=1e-5)
    assert torch.allclose(x, want, atol=1e-5)


def test_distillation_uses_consistency_trainings_grid_above_the_teachers_lowest_level():
    """Only the target point differs from 'ct': the pairs are those of the N(k) Karras grid at each step,
    without the levels below the teacher's lowest (where it was never trained), sigma_min kept."""
    from bikc_lite.policies.objectives import ConsistencyObjective, DiffusionObjective
    from bikc_lite.policies.teacher import DiffusionTeacher

    class Gen(torch.nn.Module):  # just enough of a diffusion generator to be a teacher
        objective = DiffusionObjective(DiffusionConfig())

    cfg = ConsistencyConfig(sigma_max=10.0, training="cd", teacher="x")
    obj = ConsistencyObjective(cfg)
    with pytest.raises(ValueError, match="needs the teacher"):
        obj.cd_grid(0, 5000)
    obj.teacher = DiffusionTeacher(Gen())
    lowest = float(DDPM(DiffusionConfig()).sigmas()[0])
    assert 0.02 < lowest < 0.03
    for k in (0, 999, 1000, 4999):
        full = cm.karras_sigmas(cm.curriculum_n(k, 5000, cfg.s0, cfg.s1), cfg.sigma_min, 10.0, cfg.rho).tolist()
        want = full[:1] + [v for v in full[1:] if v >= lowest]
        assert obj.cd_grid(k, 5000).tolist() == want
    assert len(obj.cd_grid(4999, 5000)) == 1 + sum(v >= lowest for v in cm.karras_sigmas(161, 0.002, 10.0).tolist())
    assert cm.two_step_level(cfg) == cm.two_step_level(ConsistencyConfig(sigma_max=10.0))  # trained on CT's levels


def test_distillation_from_a_point_mass_teacher_is_consistency_training():
    """For data at one point x the ODE paths are x + sigma z, straight lines: the exact teacher D = x makes
    the distillation target x + sigma_n z, consistency training's, so the two losses agree sample by sample."""
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 3)

    def f(x_in, noise, cond):
        return net(x_in) * (1 + 0.001 * noise.reshape(-1, 1, 1))

    cfg = ConsistencyConfig(sigma_max=10.0)
    x = torch.rand(SHAPE) * 2 - 1
    levels = cm.karras_sigmas(21, cfg.sigma_min, cfg.sigma_max, cfg.rho)
    loss, info = cm.cd_loss(f, x, None, levels, lambda xs, s: x, cfg, rng=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)  # the same draws, in cd_loss's order
    idx = torch.multinomial(cm.index_probabilities(levels, cfg), SHAPE[0], replacement=True, generator=g)
    z = torch.randn(SHAPE, generator=g)
    want = cm.ct_pair_loss(f, x, z, idx, levels, cfg)
    assert info["n_points"] == len(levels)
    assert float(loss.detach()) == pytest.approx(float(want.mean()), rel=1e-5)


def test_distilled_from_the_gaussian_denoiser_the_model_learns_the_closed_form_consistency_function():
    """Data N(0, s^2): the ideal denoiser is s^2 x / (s^2 + sigma^2) and the ODE's consistency function
    f*(x, sigma) = s x / sqrt(s^2 + sigma^2). A small network distilled from the first approaches the
    second, one-step samples f(sigma_max z) get the data's spread, and an untrained one does not."""
    s, cfg = 0.5, ConsistencyConfig(sigma_max=10.0)
    # a fine grid: each pair is one Euler (DDIM) step of the teacher, whose discretization error on the
    # curved paths of Gaussian data is what a coarse grid distills (21 levels: std 0.43 instead of 0.5)
    levels = cm.karras_sigmas(61, cfg.sigma_min, cfg.sigma_max, cfg.rho)
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(2, 64), torch.nn.SiLU(), torch.nn.Linear(64, 64), torch.nn.SiLU(),
                              torch.nn.Linear(64, 1))

    def net(x_in, noise, cond):
        return mlp(torch.cat([x_in, (noise / 250.0).reshape(-1, 1)], dim=1))

    def err():
        sig = torch.tensor([0.05, 0.3, 1.0, 3.0, 10.0]).repeat_interleave(200)
        x = torch.randn(len(sig), 1) * torch.sqrt(s ** 2 + sig ** 2).reshape(-1, 1)
        with torch.no_grad():
            got = cm.denoise(net, x, sig, None, cfg)
        return float((got - s * x / torch.sqrt(s ** 2 + sig.reshape(-1, 1) ** 2)).abs().mean())

    before = err()
    opt = torch.optim.Adam(mlp.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(1500):
        x = torch.randn(256, 1, generator=g) * s
        loss, _ = cm.cd_loss(net, x, None, levels, lambda xs, sg: s ** 2 * xs / (s ** 2 + _col(sg) ** 2), cfg, rng=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = err()
    with torch.no_grad():
        one_step = cm.sample_onestep(net, (4000, 1), None, cfg, rng=torch.Generator().manual_seed(2))
    assert before > 0.2 and after < 0.05, (before, after)
    assert float(one_step.std()) == pytest.approx(s, rel=0.1)


def _col(sigma):
    return torch.as_tensor(sigma, dtype=torch.float32).reshape(-1, 1)


@pytest.fixture(scope="module")
def teachers(tmp_path_factory):
    """Two demos, and a smoke-sized dp and kdp teacher trained on them."""
    from bikc_lite.sim.demos import ensure_demos
    from bikc_lite.train import train_policy

    root = tmp_path_factory.mktemp("cd")
    demos = ensure_demos("transfer_cube", 2, 0, root / "demos", progress=False)[0].parent
    for kind in ("dp", "kdp"):
        train_policy("transfer_cube", kind, demos, root / kind, preset=get_preset("smoke"), progress=False)
    return root, demos


def _cd(teacher):
    from bikc_lite.cli import override

    return override(get_preset("smoke"), ["consistency.training=cd", f"consistency.teacher={teacher}"])


@pytest.mark.slow
@pytest.mark.parametrize("student, teacher", [("cp", "dp"), ("bikc", "kdp")])
def test_a_student_trains_from_its_teacher_and_records_it(teachers, student, teacher):
    from bikc_lite.policies.policy import load_policy
    from bikc_lite.train import train_policy
    from bikc_lite.utils import file_digests

    root, demos = teachers
    _, report = train_policy("transfer_cube", student, demos, root / f"{student}_cd", preset=_cd(root / teacher),
                             progress=False)
    assert report["teacher"] == {"folder": str(root / teacher), "policy": teacher,
                                 **file_digests([root / teacher / "policy.pt"])}
    loaded = load_policy(root / f"{student}_cd")  # the student alone: no teacher needed to act
    assert loaded.generator.objective.teacher is None
    assert loaded.preset.consistency.training == "cd"
    assert not any(k.startswith("teacher") for k in torch.load(root / f"{student}_cd" / "policy.pt")["generator"])


def test_a_teacher_that_does_not_fit_the_student_is_refused_before_training(teachers):
    from bikc_lite.train import train_policy

    root, demos = teachers
    with pytest.raises(ValueError, match=r"cannot teach this bikc policy: its generator is not keypose-conditioned "
                                         r"and the student's is \(use a kdp teacher\)"):
        train_policy("transfer_cube", "bikc", demos, root / "wrong", preset=_cd(root / "dp"), progress=False)
    with pytest.raises(FileNotFoundError, match=r"holds no trained policy \(policy.pt\); train one with `train --policy dp`"):
        train_policy("transfer_cube", "cp", demos, root / "wrong2", preset=_cd(root / "nothing"), progress=False)
    with pytest.raises(ValueError, match="must be a diffusion generator"):
        from bikc_lite.policies.teacher import DiffusionTeacher
        from bikc_lite.policies.policy import load_policy

        train_policy("transfer_cube", "cp", demos, root / "ct_cp", preset=get_preset("smoke"), progress=False)
        DiffusionTeacher(load_policy(root / "ct_cp").generator)
    assert not (root / "wrong").exists() and not (root / "wrong2").exists()  # refused runs leave no folder
