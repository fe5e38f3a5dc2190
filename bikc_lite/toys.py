"""2-D toy distributions, a small MLP denoiser, sample-quality metrics, and the ``toy`` command.

Notebook 01 and ``python -m bikc_lite toy`` train a consistency model from scratch
(consistency training, :func:`bikc_lite.consistency.ct_loss`) and a DDPM
(:class:`bikc_lite.diffusion.DDPM`) on the same denoiser architecture and compare
one-step / two-step CT with DDIM-10 and DDPM-100 by

- the sliced Wasserstein-1 distance to held-out data (:func:`sliced_wasserstein`),
- the number of modes covered (8 gaussians, :func:`modes_covered`),
- the time to draw one batch (:func:`time_sampler`).

All toy data lie inside [-1, 1]^2 with a per-coordinate spread of about 0.5 (the
sigma_data of the consistency scalings), so the DDPM clipping to [-1, 1] is harmless.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from . import consistency as cm
from .config import ConsistencyConfig, Preset, ToyConfig, get_preset, preset_name
from .diffusion import DDPM
from .nets import SinusoidalEmbedding
from .utils import adamw, check_writable, cosine_lr, time_call, versions, write_json_or_print
from .utils import progress as progress_bar

# --------------------------------------------------------------------------- data

EIGHT_GAUSSIANS_RADIUS = 0.8
EIGHT_GAUSSIANS_STD = 0.05


def eight_gaussian_centers() -> np.ndarray:
    """The 8 mode centers on a circle of radius 0.8, shape ``(8, 2)``."""
    ang = np.arange(8) * (2 * np.pi / 8)
    return EIGHT_GAUSSIANS_RADIUS * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _eight_gaussians(n: int, rng: np.random.Generator) -> np.ndarray:
    c = eight_gaussian_centers()[rng.integers(0, 8, n)]
    return c + EIGHT_GAUSSIANS_STD * rng.standard_normal((n, 2))


def _two_moons(n: int, rng: np.random.Generator) -> np.ndarray:
    upper = rng.random(n) < 0.5
    th = np.pi * rng.random(n)
    x = np.where(upper, np.cos(th), 1 - np.cos(th))
    y = np.where(upper, np.sin(th), 0.5 - np.sin(th))
    pts = np.stack([x, y], axis=1) + 0.05 * rng.standard_normal((n, 2))
    # raw extent x in [-1, 2], y in [-0.5, 1]: center and scale into [-0.9, 0.9]
    return (pts - np.array([0.5, 0.25])) * 0.6


def _checkerboard(n: int, rng: np.random.Generator) -> np.ndarray:
    # 4 x 4 board on [-1, 1]^2, samples uniform on the 8 "black" cells
    x = rng.uniform(-1, 1, n)
    col = np.floor((x + 1) * 2).astype(int)  # 0..3
    row = 2 * rng.integers(0, 2, n) + (col % 2)  # opposite parity per column
    y = -1 + 0.5 * row + 0.5 * rng.random(n)
    return np.stack([x, y], axis=1) * 0.95


TOY_DATASETS = {"eight_gaussians": _eight_gaussians, "two_moons": _two_moons,
                "checkerboard": _checkerboard}


def sample_toy(name: str, n: int, seed: int = 0) -> torch.Tensor:
    """``n`` samples of the toy ``name`` as a float32 tensor ``(n, 2)``, from ``seed`` alone."""
    if name not in TOY_DATASETS:
        raise ValueError(f"unknown toy dataset {name!r}; valid: {', '.join(TOY_DATASETS)}")
    if n < 1:
        raise ValueError(f"number of samples must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    return torch.from_numpy(TOY_DATASETS[name](n, rng).astype(np.float32))


# --------------------------------------------------------------------------- model

class ToyDenoiser(nn.Module):
    """A residual MLP ``F(x, noise, cond=None) -> (B, dim)`` with a noise-level embedding.

    x: ``(B, dim)``; noise: ``(B,)`` (250 ln sigma for CT, the timestep for DDPM). The
    embedding is added to the hidden state before every block (a FiLM-free, additive
    conditioning that is enough in 2-D).
    """

    def __init__(self, dim: int = 2, hidden: int = 256, blocks: int = 3, emb_dim: int = 64):
        super().__init__()
        self.embed = nn.Sequential(SinusoidalEmbedding(emb_dim), nn.Linear(emb_dim, hidden),
                                   nn.SiLU(), nn.Linear(hidden, hidden))
        self.inp = nn.Linear(dim, hidden)
        self.blocks = nn.ModuleList([
            nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.SiLU(),
                          nn.Linear(hidden, hidden)) for _ in range(blocks)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor, noise: torch.Tensor, cond=None) -> torch.Tensor:
        e = self.embed(noise)
        h = self.inp(x)
        for block in self.blocks:
            h = h + block(h + e)
        return self.out(h)


def make_denoiser(cfg: ToyConfig) -> ToyDenoiser:
    """The toy denoiser at the preset's size."""
    return ToyDenoiser(2, cfg.hidden, cfg.blocks, cfg.emb_dim)


# --------------------------------------------------------------------------- training

@dataclass
class TrainResult:
    """A trained toy model and its training curve."""

    net: ToyDenoiser
    method: str
    """'ct' or 'ddpm'."""
    losses: list[float] = field(default_factory=list)
    """Loss per step."""
    n_points: list[int] = field(default_factory=list)
    """N(k) per step (CT only)."""
    seconds: float = 0.0
    """Wall time of the training loop."""


METHODS = ("ct", "ddpm")


def toy_consistency(preset: Preset | None = None) -> ConsistencyConfig:
    """The consistency settings of the toy experiments, ``preset.toy.consistency``: the paper's (Appendix A).

    Curriculum s0 = 10 -> s1 = 160 and sigma_max = 80 in every preset, so notebook 01 teaches the
    paper's algorithm; the policies have their own section (``preset.consistency``).
    """
    return (preset or get_preset()).toy.consistency


def train_toy(method: str, data: torch.Tensor, preset: Preset | None = None, *, seed: int = 0,
              steps: int | None = None, progress: bool = True, device=None, pair_loss=None) -> TrainResult:
    """Train a fresh :class:`ToyDenoiser` on ``data`` ``(n, 2)`` with 'ct' or 'ddpm'.

    AdamW, batch ``toy.batch_size``, cosine learning rate with warm-up. For CT the
    curriculum's K is the actual number of steps of this run, and ``pair_loss`` replaces
    :func:`bikc_lite.consistency.ct_pair_loss` (same signature; notebook 01 passes the
    student's). ``device``: default CUDA when available, else CPU; the returned network is
    moved back to the CPU.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    preset = preset or get_preset()
    tcfg = preset.toy
    steps = steps if steps is not None else (tcfg.ct_steps if method == "ct" else tcfg.ddpm_steps)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    net = make_denoiser(tcfg).to(device)
    opt = adamw(net.parameters(), tcfg.lr, 0.0)
    ddpm = DDPM(preset.diffusion)
    result = TrainResult(net, method)
    bar = progress_bar(range(steps), f"train {method}", progress)
    t0 = time.perf_counter()
    for k in bar:
        for group in opt.param_groups:
            group["lr"] = cosine_lr(k, steps, tcfg.lr, tcfg.warmup_steps)
        idx = torch.randint(0, data.shape[0], (tcfg.batch_size,), generator=gen)
        x = data[idx].to(device)
        if method == "ct":
            loss, info = cm.ct_loss(net, x, None, k, steps, toy_consistency(preset), rng=gen, pair_loss=pair_loss)
            result.n_points.append(info.n_points)
        else:
            loss = ddpm.loss(net, x, None, rng=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        result.losses.append(loss.item())
        if progress and k % 50 == 0:
            bar.set_postfix(loss=f"{result.losses[-1]:.4f}", **({"N": result.n_points[-1]} if method == "ct" else {}))
    result.seconds = time.perf_counter() - t0
    net.cpu().eval()
    return result


def train_regression(data: torch.Tensor, preset: Preset | None = None, *, seed: int = 0,
                     steps: int | None = None) -> TrainResult:
    """The non-generative baseline: the same :class:`ToyDenoiser` trained by regression.

    Input: fresh noise ``z ~ N(0, I)`` ``(B, 2)`` with the noise level fixed at 0; target: a
    data sample drawn independently of ``z``; loss ``||F(z, 0) - x||^2`` (mean over the batch),
    AdamW at the toy's learning rate, ``steps`` (default ``toy.ct_steps // 4``). Since ``z``
    says nothing about ``x``, the MSE-optimal output is the data mean E[x] for every ``z``: a
    policy trained by regression on a multimodal target lands between the modes. Sample with
    :func:`draw_regression`.
    """
    preset = preset or get_preset()
    tcfg = preset.toy
    steps = steps if steps is not None else max(1, tcfg.ct_steps // 4)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed + 1)
    net = make_denoiser(tcfg)
    opt = adamw(net.parameters(), tcfg.lr, 0.0)
    result = TrainResult(net, "regression")
    t0 = time.perf_counter()
    for k in range(steps):
        for group in opt.param_groups:
            group["lr"] = cosine_lr(k, steps, tcfg.lr, tcfg.warmup_steps)
        x = data[torch.randint(0, data.shape[0], (tcfg.batch_size,), generator=gen)]
        z = torch.randn(x.shape, generator=gen)
        loss = (net(z, torch.zeros(len(z))) - x).pow(2).sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        result.losses.append(loss.item())
    result.seconds = time.perf_counter() - t0
    net.eval()
    return result


@torch.no_grad()
def draw_regression(net: nn.Module, n: int, *, seed: int = 0) -> torch.Tensor:
    """``n`` outputs ``(n, 2)`` of a :func:`train_regression` network on fresh noise."""
    z = torch.randn(n, 2, generator=torch.Generator().manual_seed(seed))
    return net(z, torch.zeros(n))


# --------------------------------------------------------------------------- samplers

SAMPLER_NAMES = ("ct_1", "ct_2", "ddim_10", "ddpm_100")


def draw(sampler: str, net: nn.Module, n: int, preset: Preset | None = None, *,
         seed: int = 0) -> torch.Tensor:
    """Draw ``n`` samples ``(n, 2)`` with a named sampler.

    'ct_<k>': k-step consistency sampling (k = 1: one call at sigma_max; k = 2: sigma_max
    then ``consistency.two_step_sigma``; larger k: a Karras grid of k levels).
    'ddim_<k>' / 'ddpm_<k>': DDIM / ancestral DDPM with k network calls.
    """
    preset = preset or get_preset()
    gen = torch.Generator().manual_seed(seed)
    kind, _, k = sampler.partition("_")
    if kind not in ("ct", "ddim", "ddpm") or not k.isdigit() or int(k) < 1:
        raise ValueError(f"unknown sampler {sampler!r}; valid: ct_<k>, ddim_<k>, ddpm_<k> "
                         f"with k >= 1, e.g. {', '.join(SAMPLER_NAMES)}")
    k = int(k)
    if kind == "ct":
        cfg = toy_consistency(preset)
        return cm.sample_multistep(net, (n, 2), ct_sigmas(k, cfg), None, cfg, rng=gen)
    return DDPM(preset.diffusion).sample(net, (n, 2), None, steps=k, sampler=kind, rng=gen)


def ct_sigmas(k: int, cfg: ConsistencyConfig = ConsistencyConfig()) -> list[float]:
    """Descending noise levels of k-step consistency sampling (:func:`bikc_lite.consistency.sampling_sigmas`)."""
    return cm.sampling_sigmas(k, cfg)


# --------------------------------------------------------------------------- metrics

def sliced_wasserstein(a: torch.Tensor, b: torch.Tensor, projections: int = 256,
                       seed: int = 0) -> float:
    """Sliced Wasserstein-1 distance between two point sets ``(n, d)`` and ``(m, d)``.

    SW1 = mean over random unit directions u of W1(u.a, u.b); each 1-D W1 is the mean
    absolute difference of sorted projections (exact for equal sizes; the larger set is
    subsampled to the smaller size).
    """
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    if a.dim() != 2 or b.dim() != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"expected two (n, d) point sets with the same d, got {tuple(a.shape)} and {tuple(b.shape)}")
    gen = torch.Generator().manual_seed(seed)
    n = min(a.shape[0], b.shape[0])
    if a.shape[0] > n:
        a = a[torch.randperm(a.shape[0], generator=gen)[:n]]
    if b.shape[0] > n:
        b = b[torch.randperm(b.shape[0], generator=gen)[:n]]
    u = torch.randn(a.shape[1], projections, generator=gen, dtype=torch.float64)
    u = u / u.norm(dim=0, keepdim=True)
    pa, _ = torch.sort(a @ u, dim=0)
    pb, _ = torch.sort(b @ u, dim=0)
    return float((pa - pb).abs().mean())


def modes_covered(samples: torch.Tensor, centers: np.ndarray | None = None,
                  radius: float = 3 * EIGHT_GAUSSIANS_STD, min_share: float = 0.1) -> dict:
    """Count the modes that receive samples (8 gaussians by default).

    A sample belongs to a mode when it lies within ``radius`` of its center; a mode is
    covered when it holds at least ``min_share`` of its fair share n/K of the samples.
    Returns {"modes": covered count, "on_mode": fraction of samples on some mode,
    "per_mode": counts}.
    """
    centers = eight_gaussian_centers() if centers is None else np.asarray(centers)
    x = np.asarray(torch.as_tensor(samples, dtype=torch.float64))
    d = np.linalg.norm(x[:, None, :] - centers[None, :, :], axis=2)
    nearest = d.argmin(axis=1)
    on = d[np.arange(len(x)), nearest] <= radius
    counts = np.bincount(nearest[on], minlength=len(centers))
    fair = len(x) / len(centers)
    return {"modes": int((counts >= min_share * fair).sum()), "on_mode": float(on.mean()),
            "per_mode": counts.tolist()}


def time_sampler(sampler: str, net: nn.Module, n: int, preset: Preset | None = None, *,
                 repeats: int = 20) -> float:
    """Median wall time in milliseconds to draw one batch of ``n`` samples (after one warm-up), by :func:`~bikc_lite.utils.time_call`."""
    return time_call(lambda: draw(sampler, net, n, preset, seed=0), repeats=repeats, warmup=1)["median_ms"]


def score_sampler(sampler: str, net: nn.Module, heldout: torch.Tensor, dataset: str,
             preset: Preset | None = None, *, seed: int = 0) -> dict:
    """{"swd", "modes", "on_mode", "ms_per_batch"} of one sampler against held-out data."""
    preset = preset or get_preset()
    n = heldout.shape[0]
    x = draw(sampler, net, n, preset, seed=seed)
    out = {"swd": sliced_wasserstein(x, heldout, preset.toy.swd_projections, seed=seed)}
    if dataset == "eight_gaussians":
        m = modes_covered(x)
        out.update(modes=m["modes"], on_mode=m["on_mode"])
    else:
        out.update(modes=None, on_mode=None)
    out["ms_per_batch"] = time_sampler(sampler, net, n, preset, repeats=preset.toy.timing_repeats)
    return out


def run_toy(dataset: str, preset: Preset | None = None, *, seed: int = 0,
            progress: bool = True) -> tuple[dict, dict]:
    """Train CT and DDPM on ``dataset`` and evaluate the four samplers.

    Returns (report dict in the ``toy --json`` schema, {"ct": TrainResult, "ddpm": TrainResult}).
    """
    preset = preset or get_preset()
    if dataset not in TOY_DATASETS:
        raise ValueError(f"unknown toy dataset {dataset!r}; valid: {', '.join(TOY_DATASETS)}")
    train = sample_toy(dataset, preset.toy.train_samples, seed=seed)
    heldout = sample_toy(dataset, preset.toy.eval_samples, seed=seed + 10_000)
    other = sample_toy(dataset, preset.toy.eval_samples, seed=seed + 20_000)
    results = {m: train_toy(m, train, preset, seed=seed, progress=progress) for m in METHODS}
    samplers = {}
    for name in SAMPLER_NAMES:
        net = results["ct" if name.startswith("ct") else "ddpm"].net
        samplers[name] = score_sampler(name, net, heldout, dataset, preset, seed=seed + 1)
    report = {
        "dataset": dataset,
        "preset": preset.name,
        "seed": seed,
        "train_seconds": {m: round(r.seconds, 2) for m, r in results.items()},
        "train_steps": {m: len(r.losses) for m, r in results.items()},
        "samplers": samplers,
        "reference": {"swd_heldout_vs_fresh_data": sliced_wasserstein(
            other, heldout, preset.toy.swd_projections, seed=seed + 1)},
        "batch_size": int(heldout.shape[0]),
        "torch_threads": torch.get_num_threads(),
        "versions": versions(),
    }
    return report, results


# --------------------------------------------------------------------------- command line

def add_arguments(p) -> None:
    p.add_argument("--dataset", required=True, help=f"one of: {', '.join(TOY_DATASETS)}")
    p.add_argument("--preset", default=None, help="smoke | lesson | reference | paper (default: $BIKC_LITE_PRESET or lesson)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", required=True, help="where to write the results (JSON)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args) -> int:
    preset = get_preset(preset_name(args.preset))
    if not 0 <= args.seed <= 2**32 - 1:
        raise ValueError(f"--seed must be a whole number in 0..2**32 - 1, got {args.seed}")
    if args.dataset not in TOY_DATASETS:
        raise ValueError(f"unknown toy dataset {args.dataset!r}; valid: {', '.join(TOY_DATASETS)}")
    # before the (minutes of) training: a folder, a path under a file, an unwritable folder, an existing file
    out = check_writable(args.json, overwrite=args.overwrite, what="--json", flag="--overwrite")
    if not out.parent.exists():
        print(f"creating folder {out.parent}")
    report, _ = run_toy(args.dataset, preset, seed=args.seed, progress=not args.no_progress)
    existed = out.exists()
    write_json_or_print(out, report)  # first: if it fails the report is printed; a closed stdout loses nothing
    print(format_report(report), flush=True)
    if existed:
        print(f"overwrote {out} (--overwrite)")
    print(f"wrote {out}")
    return 0


def format_report(report: dict) -> str:
    """A small text table of a ``run_toy`` report."""
    lines = [f"{report['dataset']} ({report['preset']} preset, seed {report['seed']}): "
             f"train CT {report['train_seconds']['ct']:.1f}s, DDPM {report['train_seconds']['ddpm']:.1f}s",
             f"{'sampler':<10} {'SWD':>8} {'modes':>6} {'ms/batch':>10}"]
    for name, m in report["samplers"].items():
        modes = "-" if m["modes"] is None else str(m["modes"])
        lines.append(f"{name:<10} {m['swd']:>8.4f} {modes:>6} {m['ms_per_batch']:>10.2f}")
    lines.append(f"(data vs fresh data SWD: {report['reference']['swd_heldout_vs_fresh_data']:.4f})")
    s = report["samplers"]
    if "ct_1" in s and "ddpm_100" in s:
        lines.append(f"CT-1 / DDPM-100: SWD ratio {s['ct_1']['swd'] / s['ddpm_100']['swd']:.2f}, "
                     f"speed-up {s['ddpm_100']['ms_per_batch'] / s['ct_1']['ms_per_batch']:.0f}x")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the PF-ODE in 1-D

def mixture_posterior_mean(x: np.ndarray, sigma: float, means, std: float, weights=None) -> np.ndarray:
    """E[x_0 | x_sigma = x] for 1-D data ~ sum_i w_i N(m_i, std^2), closed form; shape of ``x``.

    The ideal denoiser D(x, sigma); the probability-flow ODE is dx/dsigma = (x - D(x, sigma)) / sigma.
    """
    m = np.asarray(means, dtype=np.float64)[None, :]
    w = np.full(m.shape[1], 1.0 / m.shape[1]) if weights is None else np.asarray(weights, dtype=np.float64)
    var = std**2 + sigma**2
    xx = np.asarray(x, dtype=np.float64)[..., None]
    logp = np.log(w)[None, :] - 0.5 * (xx - m) ** 2 / var
    post = np.exp(logp - logp.max(axis=-1, keepdims=True))
    post /= post.sum(axis=-1, keepdims=True)
    comp_mean = m + std**2 / var * (xx - m)
    return (post * comp_mean).sum(axis=-1)


def pf_ode_paths_1d(x_start: np.ndarray, means, std: float, *, sigma_max: float = 80.0,
                    sigma_min: float = 0.002, steps: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Solve the PF-ODE from sigma_max down to sigma_min with Heun steps on a Karras grid.

    Returns (sigmas ``(steps,)`` descending, paths ``(steps, n)``) for starting points
    ``x_start`` ``(n,)`` drawn at sigma_max. Every point of one path maps to the same
    endpoint: that map is the consistency function f(x, sigma).
    """
    sig = cm.karras_sigmas(steps, sigma_min, sigma_max).numpy()[::-1].copy()
    x = np.asarray(x_start, dtype=np.float64).copy()
    out = [x.copy()]
    for s, s_next in zip(sig[:-1], sig[1:]):
        d = (x - mixture_posterior_mean(x, s, means, std)) / s
        x_e = x + (s_next - s) * d
        d2 = (x_e - mixture_posterior_mean(x_e, s_next, means, std)) / s_next
        x = x + (s_next - s) * 0.5 * (d + d2)
        out.append(x.copy())
    return sig, np.stack(out)
