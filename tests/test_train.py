"""The train command end to end in the smoke preset, for both observation modes."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from bikc_lite.__main__ import main as cli
from bikc_lite.config import get_preset
from bikc_lite.policies import load_policy
from bikc_lite.sim import make_task
from bikc_lite.sim.demos import ensure_demos
from bikc_lite.train import EMA


@pytest.fixture(scope="module")
def image_demos(tmp_path_factory):
    size = get_preset("smoke").policy.image_size
    paths = ensure_demos("transfer_cube", 2, 11, tmp_path_factory.mktemp("d") / "tc_top", camera="top",
                         image_size=size, progress=False)
    return paths[0].parent


@pytest.mark.slow
def test_image_policy_trains_saves_and_acts(image_demos, tmp_path, capsys):
    out = tmp_path / "ck"
    rc = cli(["train", "--task", "transfer_cube", "--policy", "bikc", "--obs", "image", "--demos", str(image_demos),
              "--out", str(out), "--preset", "smoke", "--no-progress"])
    assert rc == 0 and "checkpoint:" in capsys.readouterr().out
    rep = json.loads((out / "train.json").read_text())
    assert rep["obs"] == "image" and rep["generator"]["steps"] == get_preset("smoke").train.generator_steps
    assert "keypose_l2_raw_per_stage" in rep["offline"] and "action_mae_raw" in rep["offline"]
    # BiKC's train time counts both of its training loops, the predictor's and the generator's
    both = rep["predictor"]["seconds"] + rep["generator"]["seconds"]
    assert rep["predictor"]["seconds"] > 0 and rep["train_seconds"] == pytest.approx(both, abs=1e-6)
    pol = load_policy(out, obs_mode="image")
    size = pol.preset.policy.image_size
    task = make_task("transfer_cube", cameras=("top",), image_size=size)
    obs = task.reset(2000)
    a = pol.select_action(obs)
    assert a.shape == (14,) and np.all(np.isfinite(a))
    # a second run into the same folder is refused without --overwrite
    assert cli(["train", "--task", "transfer_cube", "--policy", "cp", "--obs", "image", "--demos", str(image_demos),
                "--out", str(out), "--preset", "smoke", "--no-progress"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_train_refuses_bad_names(tmp_path, capsys):
    assert cli(["train", "--task", "stack", "--policy", "bikc", "--demos", str(tmp_path), "--out", str(tmp_path / "o"),
                "--preset", "smoke"]) == 2
    assert "transfer_cube, insertion" in capsys.readouterr().err
    assert cli(["train", "--task", "insertion", "--policy", "bikc", "--demos", str(tmp_path / "none"),
                "--out", str(tmp_path / "o"), "--preset", "smoke"]) == 2
    assert "not a folder" in capsys.readouterr().err
    # a bad --set is refused by name before anything is written
    assert cli(["train", "--task", "insertion", "--policy", "cp", "--demos", str(tmp_path), "--out", str(tmp_path / "o"),
                "--preset", "smoke", "--set", "consistency.sigmamax=3"]) == 2
    assert "no field 'sigmamax'" in capsys.readouterr().err and not (tmp_path / "o").exists()


@pytest.mark.slow
def test_set_changes_the_run_and_is_stored_with_it(image_demos, tmp_path, capsys):
    out = tmp_path / "ck"
    rc = cli(["train", "--task", "transfer_cube", "--policy", "cp", "--obs", "image", "--demos", str(image_demos),
              "--out", str(out), "--preset", "smoke", "--no-progress",
              "--set", "consistency.sigma_max=7.5", "--set", "consistency.s1=20"])
    assert rc == 0
    pol = load_policy(out, obs_mode="image")
    assert pol.preset.consistency.sigma_max == 7.5 and pol.preset.consistency.s1 == 20
    assert pol.preset.consistency.s0 == get_preset("smoke").consistency.s0  # untouched fields stay
    rep = json.loads((out / "train.json").read_text())
    assert rep["overrides"] == ["consistency.sigma_max=7.5", "consistency.s1=20"]
    # a lesson that loads the folder names the overrides, as it does for a shipped policy
    from bikc_lite import runs

    _, _, msg = runs.get_policy("transfer_cube", "cp", image_demos, source=str(out), obs_mode="image", device="cpu")
    assert "smoke preset --set consistency.sigma_max=7.5 --set consistency.s1=20) from your folder" in msg
    # the manifest's train time: both training loops (summed over resumed segments), not this command's wall time
    loops = rep["generator"]["seconds"] + (rep["predictor"]["seconds"] if rep.get("predictor") else 0.0)
    assert rep["train_seconds"] == pytest.approx(loops, abs=0.11) and rep["train_seconds"] <= rep["wall_seconds"]


def test_ema_schedule_and_average():
    import torch

    m = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(0.0)
    ema = EMA(m, power=0.75, max_decay=0.9999)
    assert ema.decay(0) == 0.0 and ema.decay(10**9) == 0.9999
    assert ema.decay(1) == pytest.approx(1 - 2 ** -0.75)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema.update(m, 0)  # decay 0: copy
    assert ema.shadow.weight.item() == 1.0
    with torch.no_grad():
        m.weight.fill_(3.0)
    ema.update(m, 1)  # d = 1 - 2^-0.75: 1*d + 3*(1-d)
    d = 1 - 2 ** -0.75
    assert ema.shadow.weight.item() == pytest.approx(d + 3 * (1 - d))


def test_fit_resumes_exactly_where_an_interrupted_run_stopped(tmp_path, capsys):
    """A crash at step 12 (checkpoint at 10, 16 samples in batches of 4 = 4 batches an epoch, so
    the resume lands mid-epoch): the resumed run sees the same batches and ends with the same
    weights, bit for bit, as an uninterrupted run; a finished state is reused, not retrained."""
    import dataclasses

    import torch

    from bikc_lite.train import fit

    preset = get_preset("smoke")
    preset = preset.replace(train=dataclasses.replace(preset.train, checkpoint_every=5, batch_size=4))
    torch.manual_seed(1)
    data = [{"x": torch.randn(3), "y": torch.randn(1)} for _ in range(16)]
    seen = []

    def loss_fn(model, batch, step, steps):
        seen.append((step, batch["y"].sum().item()))
        if crash_at is not None and step == crash_at:
            raise RuntimeError("simulated crash")
        noise = 0.01 * torch.randn(1)  # global torch RNG, as CT's noise draws
        return ((model(batch["x"]) - batch["y"]) ** 2).mean() + noise.sum() * 0

    def fresh():
        torch.manual_seed(0)
        return torch.nn.Linear(3, 1)

    crash_at = None
    ref = fresh()
    whole = fit(ref, loss_fn, data, [], steps=20, preset=preset, device="cpu", seed=0, name="m", progress=False)
    assert whole["segments"] == [0] and whole["seconds"] == whole["segment_seconds"]
    ref_batches, seen[:] = list(seen), []
    crash_at = 12
    with pytest.raises(RuntimeError, match="simulated crash"):
        fit(fresh(), loss_fn, data, [], steps=20, preset=preset, device="cpu", seed=0, name="m", out=tmp_path,
            progress=False, fingerprint={"seed": 0})
    assert (tmp_path / "resume_m.pt").is_file()  # written at step 10
    before = torch.load(tmp_path / "resume_m.pt", weights_only=True)["seconds"]   # the first segment's loop time
    crash_at, seen[:] = None, []
    torch.manual_seed(999)  # whatever the caller's generator holds, the resumed run restores its own
    again = fresh()
    r = fit(again, loss_fn, data, [], steps=20, preset=preset, device="cpu", seed=0, name="m", out=tmp_path,
            progress=False, fingerprint={"seed": 0})
    assert "resuming m from step 10" in capsys.readouterr().out
    assert seen == ref_batches[10:] and len(r["losses"]) == 20
    # the reported time is the whole run's: the first segment's (up to its checkpoint) plus this one
    assert before > 0 and r["segments"] == [0, 10]
    assert r["seconds"] == pytest.approx(before + r["segment_seconds"]) and r["seconds"] > r["segment_seconds"]
    assert torch.equal(again.weight, ref.weight) and torch.equal(again.bias, ref.bias)
    # finished: the state is kept (train_policy removes it once the policy is saved) and reused as is
    seen[:] = []
    reused = fresh()
    fit(reused, loss_fn, data, [], steps=20, preset=preset, device="cpu", seed=0, name="m", out=tmp_path,
        progress=False, fingerprint={"seed": 0})
    assert seen == [] and torch.equal(reused.weight, ref.weight)
    # another run's state (other fingerprint, other steps) is never used nor removed: refused, naming why
    kept = (tmp_path / "resume_m.pt").read_bytes()
    for steps, fp, why in ((20, {"seed": 1}, "differs in seed"), (30, {"seed": 0}, "it was for 20 steps")):
        with pytest.raises(FileExistsError, match=why):
            fit(fresh(), loss_fn, data, [], steps=steps, preset=preset, device="cpu", seed=0, name="m", out=tmp_path,
                progress=False, fingerprint=fp)
        assert seen == [] and (tmp_path / "resume_m.pt").read_bytes() == kept


def test_adamw_first_step_matches_the_closed_form():
    # AdamW's first step: m_hat = g, v_hat = g^2, so p1 = p0 (1 - lr wd) - lr g / (|g| + eps)
    import torch

    from bikc_lite.utils import adamw

    p0 = torch.tensor([0.5, -1.0, 2.0, 0.0], dtype=torch.float32)
    g = torch.tensor([0.3, -2.0, 1e-3, 0.7], dtype=torch.float32)
    p = torch.nn.Parameter(p0.clone())
    opt = adamw([p], lr=0.01, weight_decay=0.1)
    p.grad = g.clone()
    opt.step()
    want = p0 * (1 - 0.01 * 0.1) - 0.01 * g / (g.abs() + 1e-8)
    assert torch.allclose(p.detach(), want, rtol=1e-5, atol=1e-7)
    # and a second step agrees with the default (unfused) implementation
    q = torch.nn.Parameter(p0.clone())
    ref = torch.optim.AdamW([q], lr=0.01, weight_decay=0.1)
    q.grad = g.clone()
    ref.step()
    p.grad, q.grad = -g.clone(), -g.clone()
    opt.step()
    ref.step()
    assert torch.allclose(p.detach(), q.detach(), rtol=1e-5, atol=1e-7)
    # where this torch has the fused CPU kernel (2.4 and later), the helper uses it
    major, minor = (int(x) for x in torch.__version__.split(".")[:2])
    if (major, minor) >= (2, 4):
        assert opt.defaults["fused"] is True


@pytest.mark.parametrize("n,batch", [(37, 8), (64, 8), (5, 8)])
def test_epochs_give_the_shuffling_dataloaders_batches(n, batch):
    """fit's batch order is a shuffling DataLoader's with the same generator, epoch after epoch
    (drop_last as fit sets it), and leaves the generator in the same state."""
    from torch.utils.data import DataLoader

    from bikc_lite.train import _Epochs

    class Numbers:
        def __len__(self):
            return n

        def __getitem__(self, i):
            return torch.tensor(i)

        def batch(self, idx):
            return torch.as_tensor(idx)

    g_ref, g = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    loader = DataLoader(Numbers(), batch_size=batch, shuffle=True, drop_last=n > batch, generator=g_ref)
    want = [b.tolist() for _ in range(4) for b in loader]
    epochs = _Epochs(Numbers(), batch, n > batch, g)
    assert [next(epochs).tolist() for _ in want] == want
    assert torch.equal(g.get_state(), g_ref.get_state())


def test_a_resume_state_from_before_a_new_setting_resumes_and_one_that_uses_another_value_does_not(tmp_path):
    # a state written by a version without consistency.denoise_decay (its preset dict lacks the key) is
    # this run's when the run leaves the new field at its default; not when it sets it
    from bikc_lite.resume import read_resume

    preset = get_preset("reference")
    now = {"preset": preset.to_dict(), "seed": 0}
    old = {"preset": preset.to_dict(), "seed": 0}
    del old["preset"]["consistency"]["denoise_decay"]
    assert old != now
    torch.save({"steps": 10, "step": 5, "fingerprint": old}, tmp_path / "resume_generator.pt")
    assert read_resume(tmp_path / "resume_generator.pt", 10, now, "generator", "cpu")["step"] == 5
    other = dataclasses.replace(preset, consistency=dataclasses.replace(
        preset.consistency, denoise_weight=1.0, denoise_decay=0.5))
    with pytest.raises(FileExistsError, match="differs in preset"):
        read_resume(tmp_path / "resume_generator.pt", 10, {"preset": other.to_dict(), "seed": 0}, "generator", "cpu")
