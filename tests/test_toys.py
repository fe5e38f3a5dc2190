"""Toy data, metrics against closed forms, and the ``toy`` command line."""

import json
import math

import numpy as np
import pytest
import torch

from bikc_lite import toys
from bikc_lite.__main__ import main as cli


@pytest.mark.parametrize("name", list(toys.TOY_DATASETS))
def test_toy_data_in_unit_box_and_seeded(name):
    a = toys.sample_toy(name, 3000, seed=4)
    assert a.shape == (3000, 2) and a.dtype == torch.float32
    assert a.abs().max() <= 1.0
    assert 0.25 < a.std(0).min() and a.std(0).max() < 0.8  # near sigma_data = 0.5
    assert torch.equal(a, toys.sample_toy(name, 3000, seed=4))
    assert not torch.equal(a, toys.sample_toy(name, 3000, seed=5))


def test_unknown_dataset_lists_valid_ones():
    with pytest.raises(ValueError, match="eight_gaussians, two_moons, checkerboard"):
        toys.sample_toy("spirals", 10)


def test_sliced_wasserstein_closed_forms():
    a = torch.randn(2000, 1, dtype=torch.float64)
    # in 1-D every projection is +-1, so SW1 = W1 = |shift| exactly for a shifted copy
    assert toys.sliced_wasserstein(a, a + 0.7) == pytest.approx(0.7, rel=1e-9)
    assert toys.sliced_wasserstein(a, a) == 0.0
    # in 2-D, SW1 of a shift s is |s| E|cos(theta)| = |s| * 2/pi over uniform directions
    b = torch.randn(500, 2, dtype=torch.float64)
    s = torch.tensor([0.3, -0.4], dtype=torch.float64)
    got = toys.sliced_wasserstein(b, b + s, projections=4000)
    assert got == pytest.approx(0.5 * 2 / math.pi, rel=0.03)  # Monte Carlo over directions: ~1% s.e.
    with pytest.raises(ValueError, match="same d"):
        toys.sliced_wasserstein(a, b)


def test_modes_covered_counts_populated_modes():
    c = toys.eight_gaussian_centers()
    rng = np.random.default_rng(0)
    pts = np.concatenate([c[i] + 0.02 * rng.standard_normal((100, 2)) for i in range(5)])
    m = toys.modes_covered(torch.from_numpy(pts))
    assert m["modes"] == 5 and m["on_mode"] == 1.0
    far = np.zeros((50, 2))  # the origin is 0.8 from every center: on no mode
    m2 = toys.modes_covered(torch.from_numpy(np.concatenate([pts, far])))
    assert m2["modes"] == 5 and m2["on_mode"] == pytest.approx(500 / 550)
    assert toys.modes_covered(toys.sample_toy("eight_gaussians", 4000))["modes"] == 8


def test_sampler_names():
    net = toys.make_denoiser(toys.get_preset("smoke").toy)
    assert toys.draw("ct_3", net, 5).shape == (5, 2)
    assert toys.draw("ddim_4", net, 5).abs().max() <= 1.0
    with pytest.raises(ValueError, match="ct_1, ct_2, ddim_10, ddpm_100"):
        toys.draw("euler_5", net, 5)
    two = toys.ct_sigmas(2)  # re-noised to the level of the 161-point training grid nearest 0.821
    grid = toys.cm.karras_sigmas(161, 0.002, 80.0, 7.0)
    assert two[0] == 80.0 and abs(two[1] / 0.821 - 1) < 0.05 and bool((abs(grid / two[1] - 1) < 1e-9).any())
    s = toys.ct_sigmas(4)
    assert s[0] == 80.0 and all(a > b for a, b in zip(s, s[1:]))


def test_toy_command_writes_the_schema(tmp_path, capsys):
    out = tmp_path / "new_folder" / "toy.json"
    rc = cli(["toy", "--dataset", "eight_gaussians", "--preset", "smoke", "--json", str(out), "--no-progress"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["dataset"] == "eight_gaussians" and r["preset"] == "smoke"
    assert set(r["train_seconds"]) == {"ct", "ddpm"}
    assert set(r["samplers"]) == {"ct_1", "ct_2", "ddim_10", "ddpm_100"}
    n_modes = 8  # eight_gaussians
    for m in r["samplers"].values():
        assert {"swd", "modes", "ms_per_batch"} <= set(m) and math.isfinite(m["swd"]) and m["ms_per_batch"] > 0
        assert 0 <= m["modes"] <= n_modes
    # the timing counts network calls: one-step CT is faster than 100 DDPM steps
    assert r["samplers"]["ct_1"]["ms_per_batch"] < r["samplers"]["ddpm_100"]["ms_per_batch"]
    # an existing file is not overwritten without --overwrite
    before = out.read_text()
    assert cli(["toy", "--dataset", "eight_gaussians", "--preset", "smoke", "--json", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_text() == before


@pytest.mark.parametrize("argv,needle", [
    (["--dataset", "spirals"], "valid: eight_gaussians"),
    (["--dataset", "two_moons", "--preset", "huge"], "valid presets: smoke, lesson, reference, paper"),
])
def test_toy_command_bad_names(tmp_path, capsys, argv, needle):
    assert cli(["toy", *argv, "--json", str(tmp_path / "x.json")]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_toys_keep_the_papers_curriculum_whatever_the_policies_use():
    # the lesson policies hold N = 11 fixed up to sigma_max 10; the toys must still walk 11 -> 161 to 80
    from bikc_lite.config import get_preset

    lesson = get_preset("lesson")
    assert (lesson.consistency.s0, lesson.consistency.s1, lesson.consistency.sigma_max) == (10, 10, 10.0)
    cfg = toys.toy_consistency(lesson)
    assert (cfg.s0, cfg.s1, cfg.sigma_max) == (10, 160, 80.0)  # Appendix A
    small = lesson.replace(toy=toys.ToyConfig(hidden=16, blocks=1, emb_dim=8, batch_size=32, warmup_steps=1))
    r = toys.train_toy("ct", toys.sample_toy("two_moons", 200, seed=0), small, steps=10, progress=False)
    # K = 10 over log2(16) + 1 = 5 stages: K' = 2, so N doubles every two steps and ends at s1 + 1
    assert r.n_points == [11, 11, 21, 21, 41, 41, 81, 81, 161, 161]
    # and one-step toy sampling starts at the paper's sigma_max = 80, not the lesson policies' 10
    seen = []

    def spy(x_in, noise, cond):
        seen.append(float(noise[0]))
        return r.net(x_in, noise, cond)

    toys.draw("ct_1", spy, 5, lesson)
    assert seen == [pytest.approx(lesson.consistency.noise_input_scale * math.log(80.0))]


def test_regression_baseline_collapses_to_the_data_mean():
    from bikc_lite import toys
    from bikc_lite.config import get_preset

    preset = get_preset("smoke")                          # a small MLP: the collapse needs no capacity
    data = toys.sample_toy("eight_gaussians", 4000, seed=0)
    res = toys.train_regression(data, preset, seed=0, steps=300)
    x = toys.draw_regression(res.net, 2000, seed=1)
    mean = data.mean(0)
    spread = (data - mean).norm(dim=1).mean()            # the modes' distance from the centre, ~ the circle's radius
    assert (x.mean(0) - mean).norm() < 0.15 * spread      # it outputs the mean ...
    assert (x - x.mean(0)).norm(dim=1).mean() < 0.15 * spread   # ... for every input
    assert toys.modes_covered(x)["on_mode"] < 0.05        # and almost nothing lands on a mode
