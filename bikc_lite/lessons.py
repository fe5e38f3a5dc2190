"""Helpers for the lesson notebooks 04 and 05 (keypose predictor, trajectory generator).

Notebook cells stay short: the reusable pieces live here.

- Checkpoints: :func:`run_folder`, :func:`checkpoint_preset`, :func:`load_or_train` (load
  ``data_root()/runs/<task>/<policy>`` when its preset matches, otherwise train it).
- Held-out data: :func:`heldout_sets` (the validation episodes of a checkpoint, with its
  normalizer) and :func:`paired_batches` (fixed T_traj windows with the last keypose of the
  same step attached).
  :func:`fixed_batches`, :func:`window_batch`, :func:`episode_start`.
- Summaries: :func:`count_params`, :func:`param_table`, :func:`print_param_table`,
  :func:`memory_layout`, :func:`unet_summary`, :func:`print_rows`.
- Keypose predictor (notebook 04): :func:`predictor_trace`, :func:`plot_keypose_trace`,
  :func:`stage_mean_targets`, :func:`keypose_errors_by_stage`, :func:`attention_by_type`,
  :func:`plot_attention`, :func:`input_shuffle_errors`.
- Trajectory generator (notebook 05): :func:`sample_chunks`, :func:`plot_chunks`,
  :func:`offline_errors`, :func:`time_call`, :func:`time_sampler`, :func:`latency_rows`,
  :func:`capture_film`, :func:`keypose_sensitivity`, :func:`same_normalizer`.

Batches are dicts of CPU tensors as collated from :mod:`bikc_lite.datasets` (``obs`` a dict
of ``(B, H_o, ...)`` for T_traj windows or ``(B, ...)`` for T_keypose samples; keyposes and
actions normalized); "raw" means joint units (radians, grippers 0..1).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .config import Preset, get_preset
from .train import fixed_batches  # noqa: F401  (re-exported for the notebooks)
from .utils import data_root

KEYPOSE_NAMES = {"transfer_cube": ("start", "grasp", "hand-over", "end"),
                 "insertion": ("start", "grasp", "contact", "insert")}
"""Names of the four merged keyposes of each task on the scripted demos (notebook 03)."""

JOINT_NAMES = tuple([f"L{i}" for i in range(6)] + ["L grip"] + [f"R{i}" for i in range(6)] + ["R grip"])
"""Short names of the 14 joint dimensions: left waist..wrist rotate, left gripper, then the right arm."""


def stage_label(task: str, stage: int) -> str:
    """'stage j: toward <name of k_{j+1}>' (falls back to the keypose number)."""
    names = KEYPOSE_NAMES.get(task, ())
    target = names[stage + 1] if stage + 1 < len(names) else f"k{stage + 1}"
    return f"stage {stage} -> {target}"


# --------------------------------------------------------------------------- checkpoints

def run_folder(task: str, kind: str) -> Path:
    """``data_root()/runs/<task>/<kind>``, where trained lesson policies live."""
    return data_root() / "runs" / task / kind


def checkpoint_preset(folder) -> str | None:
    """Preset name stored in ``folder/policy.json`` (None when there is no readable checkpoint)."""
    meta = Path(folder) / "policy.json"
    if not (meta.is_file() and (Path(folder) / "policy.pt").is_file()):
        return None
    try:
        return json.loads(meta.read_text())["preset"]["name"]
    except (ValueError, KeyError, TypeError):
        return None


def _matches(folder: Path, task: str, kind: str, obs: str, preset: Preset) -> bool:
    """True when ``folder`` holds a policy of this task/kind/obs trained with exactly this preset's settings."""
    if checkpoint_preset(folder) != preset.name:
        return False
    meta = json.loads((folder / "policy.json").read_text())
    same_settings = meta.get("preset") == json.loads(json.dumps(preset.to_dict()))
    return same_settings and (meta.get("task"), meta.get("kind"), meta.get("obs")) == (task, kind, obs)


def load_or_train(task: str, kind: str, demos, preset: Preset | None = None, *, obs: str = "state",
                  seed: int = 0, progress: bool = False):
    """A trained policy of ``kind`` for ``task``: loaded when a matching checkpoint exists, else trained.

    Looks in ``run_folder(task, kind)`` and then in ``<that>_<preset>`` for a checkpoint with
    the same preset (name and every setting), task, policy and observation mode. Otherwise trains one with
    :func:`bikc_lite.train.train_policy` on ``demos`` (preset-sized) and saves it in
    ``run_folder(task, kind)`` when that holds no policy yet, else in ``<that>_<preset>``
    (so a checkpoint of another preset is never overwritten). Everything runs on the CPU
    (the lessons' batches are CPU tensors).

    Returns ``(policy, report, message)``: the report is ``train.json`` (or the policy's
    stored training info) and the message says what happened.
    """
    from .policies import load_policy
    from .train import train_policy

    preset = preset or get_preset()
    main = run_folder(task, kind)
    alt = main.with_name(f"{kind}_{preset.name}")
    for folder in (main, alt):
        if _matches(folder, task, kind, obs, preset):
            policy = load_policy(folder, task=task, obs=obs, kind=kind, device="cpu")
            report_path = folder / "train.json"
            report = json.loads(report_path.read_text()) if report_path.is_file() else dict(policy.train_info)
            return policy, report, f"loaded {kind} ({preset.name} preset) from {folder}"
    # never write into a folder that holds anything (another preset's policy, or a run in progress)
    out = main if not main.exists() or not any(main.iterdir()) else alt
    print(f"no {preset.name} checkpoint of {kind} for {task} in {main}: training one "
          f"({preset.train.generator_steps} generator steps) ...", flush=True)
    t0 = time.perf_counter()
    policy, report = train_policy(task, kind, demos, out, preset=preset, obs=obs, seed=seed,
                                  progress=progress, overwrite=out == alt, device="cpu")
    return policy, report, (f"trained {kind} ({preset.name} preset) in {time.perf_counter() - t0:.1f} s; "
                            f"saved to {out}")


# --------------------------------------------------------------------------- held-out data

def heldout_sets(task: str, demos, obs_keys: Sequence[str], normalizer, preset: Preset | None = None,
                 seed: int = 0) -> dict:
    """The validation episodes of the split :func:`bikc_lite.train.train_policy` used (by episode).

    Returns ``{"files", "episodes", "keypose": KeyposeDataset, "traj": TrajectoryDataset}``,
    both datasets normalized with ``normalizer`` (the checkpoint's own).
    """
    from . import datasets as ds
    from .data import list_episodes

    preset = preset or get_preset()
    files = [Path(p) for p in list_episodes(Path(demos))]  # the order make_datasets splits
    _, val_files = ds.split_episodes(files, preset.train.val_fraction, seed)
    if not val_files:
        raise ValueError(f"{demos}: the split leaves no validation episode (need at least 2 demos)")
    eps = ds.load_demo_episodes(val_files, obs_keys, task=task)
    pc = preset.policy
    return {"files": val_files, "episodes": eps,
            "keypose": ds.KeyposeDataset(eps, obs_keys, normalizer),
            "traj": ds.TrajectoryDataset(eps, obs_keys, normalizer, pc.obs_horizon, pc.horizon)}


def paired_batches(traj_set, keypose_set, n_batches: int, batch_size: int, seed: int = 0) -> list[dict]:
    """Fixed T_traj batches (the same windows every call) with ``last_keypose (B, 14)`` attached.

    Both datasets must hold the same episodes (one sample per step each), so sample ``i``
    of one is the step of sample ``i`` of the other. Each batch is the collated T_traj
    dict (``obs`` ``(B, H_o, ...)``, ``target_keypose (B, 14)``, ``action (B, H, 14)``,
    ``stage (B,)``, ...) plus ``last_keypose`` = k_j of that step.
    """
    from torch.utils.data import default_collate

    if len(traj_set) != len(keypose_set):
        raise ValueError(f"the datasets differ in size ({len(traj_set)} vs {len(keypose_set)} samples)")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(traj_set), size=min(len(traj_set), n_batches * batch_size), replace=False)
    out = []
    for j in range(0, len(idx), batch_size):
        chunk = [int(i) for i in idx[j:j + batch_size]]
        b = default_collate([traj_set[i] for i in chunk])
        b["last_keypose"] = torch.stack([keypose_set[i]["last_keypose"] for i in chunk])
        out.append(b)
    return out


def window_batch(traj_set, keypose_set, indices: Sequence[int]) -> dict:
    """One batch of the given sample indices (same layout as :func:`paired_batches`)."""
    from torch.utils.data import default_collate

    b = default_collate([traj_set[int(i)] for i in indices])
    b["last_keypose"] = torch.stack([keypose_set[int(i)]["last_keypose"] for i in indices])
    return b


def episode_start(dataset, episode: int) -> int:
    """Index of the first sample (step 0) of ``episode`` in a per-step dataset."""
    return int(sum(ep.length for ep in dataset.episodes[:episode]))


# --------------------------------------------------------------------------- summaries

def count_params(module: torch.nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def param_table(module: torch.nn.Module, depth: int = 1) -> list[tuple[str, str, int]]:
    """Rows ``(name, class name, parameters)`` of the submodules ``depth`` levels down, plus a total."""
    rows = []

    def walk(mod, prefix, level):
        for name, child in mod.named_children():
            full = f"{prefix}.{name}" if prefix else name
            if level < depth and any(True for _ in child.children()):
                walk(child, full, level + 1)
            else:
                rows.append((full, type(child).__name__, count_params(child)))

    walk(module, "", 1)
    own = sum(p.numel() for n, p in module.named_parameters(recurse=False))
    if own:
        rows.append(("(own parameters)", "Parameter", own))
    rows.append(("total", type(module).__name__, count_params(module)))
    return rows


def print_param_table(module: torch.nn.Module, depth: int = 1) -> None:
    """Print :func:`param_table` as aligned text."""
    rows = param_table(module, depth)
    w = max(len(r[0]) for r in rows)
    c = max(len(r[1]) for r in rows)
    for name, cls, n in rows:
        print(f"{name:<{w}}  {cls:<{c}}  {n:>10,d}")


def memory_layout(predictor, obs: dict, last_keypose: torch.Tensor) -> list[tuple[str, int]]:
    """``[(token type, count), ...]`` of the predictor's memory for this input (obs at one step, batched)."""
    with torch.no_grad():
        m = predictor.memory(obs, last_keypose).shape[1]
    return [("observation", m - 2), ("joints", 1), ("last keypose", 1)]


def unet_summary(unet) -> str:
    """Text diagram of a :class:`bikc_lite.nets.ConditionalUnet1D`: levels, channels, lengths, FiLM count."""
    from .nets import FiLM

    dims = [blk[0].block1[0].out_channels for blk in unet.down]
    a_dim = unet.down[0][0].block1[0].in_channels
    films = [m for m in unet.modules() if isinstance(m, FiLM)]
    cond = films[0].proj[1].in_features
    lines = [f"input chunk (B, H, {a_dim}) -> (B, {a_dim}, H) channels-first",
             f"condition c = [noise embedding, observation features, (keypose embedding)] : {cond} numbers"]
    for i, d in enumerate(dims):
        down = "stride-2 conv: H -> H/2" if i < len(dims) - 1 else "no downsampling"
        lines.append(f"down {i}: 2 residual blocks -> {d} channels at length H/{2 ** i}, then {down}")
    lines.append(f"mid:    2 residual blocks, {dims[-1]} channels")
    for i, d in enumerate(dims[::-1][1:]):
        lines.append(f"up {i}:   concat skip, 2 residual blocks -> {d} channels, transposed conv: x2 length")
    lines.append(f"final:  concat full-resolution skip, conv block, 1x1 conv -> {a_dim} channels")
    lines.append(f"FiLM layers: {len(films)} (one per residual block), each Linear({cond} -> 2 x channels)")
    lines.append(f"parameters: {count_params(unet):,d}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- keypose predictor

@torch.no_grad()
def predictor_trace(predictor, keypose_set, episode: int = 0, normalizer=None) -> dict:
    """Run the predictor at every step of one episode of a :class:`~bikc_lite.datasets.KeyposeDataset`.

    The inputs are the true o_t and k_j (teacher forcing, as in training). Returns arrays
    ``pred``, ``target``, ``last``, ``qpos`` ``(T, 14)`` (raw joints when ``normalizer`` is
    given, else normalized), ``stage (T,)``, ``attention (T, layers, M)`` and ``keyposes``
    (the episode's keypose steps).
    """
    from torch.utils.data import default_collate

    start = episode_start(keypose_set, episode)
    ep = keypose_set.episodes[episode]
    b = default_collate([keypose_set[start + t] for t in range(ep.length)])
    was = predictor.training
    predictor.eval()
    pred, att = predictor(b["obs"], b["last_keypose"], return_attention=True)
    predictor.train(was)
    out = {"pred": pred.double().numpy(), "target": b["target_keypose"].double().numpy(),
           "last": b["last_keypose"].double().numpy(), "qpos": b["obs"]["qpos"].double().numpy()}
    if normalizer is not None:
        out = {k: normalizer.unnormalize("qpos", v) for k, v in out.items()}
    out.update(stage=b["stage"].numpy(), attention=att.double().numpy(), keyposes=np.asarray(ep.keyposes))
    return out


def plot_keypose_trace(trace: dict, joints: Sequence[int] = (0, 7, 8, 13), title: str = ""):
    """Joints over time: the observed q_t, the true next keypose (a step function) and the
    predicted one at every step, with the keypose steps marked. Returns the figure."""
    import matplotlib.pyplot as plt

    T = len(trace["qpos"])
    fig, axes = plt.subplots(len(joints), 1, figsize=(10, 1.7 * len(joints) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, j in zip(axes, joints):
        ax.plot(trace["qpos"][:, j], color="0.6", lw=1.2, label="observed joint q_t")
        ax.step(np.arange(T), trace["target"][:, j], where="post", color="tab:purple", lw=1.5,
                label="true next keypose k_{j+1}")
        ax.plot(trace["pred"][:, j], color="tab:orange", lw=1, label="predicted g_w(o_t, k_j)")
        for k in trace["keyposes"]:
            ax.axvline(k, color="tab:purple", ls="--", lw=0.7)
        ax.set_ylabel(JOINT_NAMES[j])
    axes[0].legend(fontsize=8, ncol=3, loc="upper center", bbox_to_anchor=(0.5, 1.5))
    axes[-1].set_xlabel("step t (dashed: keypose steps)")
    if title:
        fig.suptitle(title, y=1.0)
    fig.tight_layout()
    return fig


def stage_mean_targets(keypose_set, normalizer=None) -> dict[int, np.ndarray]:
    """Mean target keypose of each stage over a dataset, ``{stage: (14,)}`` (raw with a normalizer).

    A baseline that knows the stage but not the object's position.
    """
    sums: dict[int, list[np.ndarray]] = {}
    for e, ep in enumerate(keypose_set.episodes):
        start = episode_start(keypose_set, e)
        for j in range(len(ep.keyposes) - 1):
            item = keypose_set[start + int(ep.keyposes[j])]
            sums.setdefault(item["stage"], []).append(item["target_keypose"].double().numpy())
    means = {s: np.mean(v, axis=0) for s, v in sorted(sums.items())}
    return {s: normalizer.unnormalize("qpos", m) for s, m in means.items()} if normalizer is not None else means


@torch.no_grad()
def keypose_errors_by_stage(predictor, keypose_set, normalizer, baseline: dict | None = None,
                            batch_size: int = 256) -> dict[int, dict]:
    """Per stage: ``{"n", "l2", "l2_baseline", "l2_last"}`` in raw joint units (radians; grippers 0..1).

    ``l2`` = mean ||g_w(o_t, k_j) - k_{j+1}||_2 over the stage's steps; ``l2_baseline`` the same
    for the per-stage mean target (``baseline``, raw, from :func:`stage_mean_targets`);
    ``l2_last`` for "stay at the last keypose" (predict k_j).
    """
    from torch.utils.data import DataLoader

    was = predictor.training
    predictor.eval()
    acc: dict[int, dict[str, list]] = {}
    for b in DataLoader(keypose_set, batch_size=batch_size, shuffle=False):
        pred = normalizer.unnormalize("qpos", predictor(b["obs"], b["last_keypose"]).double().numpy())
        tgt = normalizer.unnormalize("qpos", b["target_keypose"].double().numpy())
        last = normalizer.unnormalize("qpos", b["last_keypose"].double().numpy())
        for i, s in enumerate(b["stage"].tolist()):
            a = acc.setdefault(int(s), {"l2": [], "l2_baseline": [], "l2_last": []})
            a["l2"].append(np.linalg.norm(pred[i] - tgt[i]))
            a["l2_last"].append(np.linalg.norm(last[i] - tgt[i]))
            if baseline is not None and int(s) in baseline:
                a["l2_baseline"].append(np.linalg.norm(baseline[int(s)] - tgt[i]))
    predictor.train(was)
    return {s: {"n": len(v["l2"]), **{k: float(np.mean(x)) if x else float("nan") for k, x in v.items()}}
            for s, v in sorted(acc.items())}


def attention_by_type(traces, n_obs_tokens: int) -> dict[int, np.ndarray]:
    """Attention mass of the query on each token type, per stage: ``{stage: (layers, 3)}``.

    traces: one :func:`predictor_trace` or a list of them. Columns: observation tokens
    (summed), joints, last keypose; averaged over heads (as returned by the predictor) and
    over the stage's steps. Each row sums to 1.
    """
    traces = [traces] if isinstance(traces, dict) else list(traces)
    att = np.concatenate([t["attention"] for t in traces])  # (T, L, M)
    stage = np.concatenate([t["stage"] for t in traces])
    mass = np.stack([att[..., :n_obs_tokens].sum(-1), att[..., n_obs_tokens], att[..., n_obs_tokens + 1]], -1)
    return {int(s): mass[stage == s].mean(0) for s in np.unique(stage)}


@torch.no_grad()
def input_shuffle_errors(predictor, keypose_set, normalizer, max_samples: int = 2000, seed: int = 0) -> dict:
    """Mean raw L2 keypose error when one input is shuffled across samples (the others kept).

    Returns ``{"none": ..., "object_poses": ..., "qpos": ..., "last_keypose": ...}``: how much
    the prediction relies on each input (a causal check, unlike attention weights).
    """
    from torch.utils.data import default_collate

    rng = np.random.default_rng(seed)
    idx = rng.choice(len(keypose_set), size=min(len(keypose_set), max_samples), replace=False)
    b = default_collate([keypose_set[int(i)] for i in idx])
    perm = torch.as_tensor(rng.permutation(len(idx)))
    tgt = normalizer.unnormalize("qpos", b["target_keypose"].double().numpy())
    was = predictor.training
    predictor.eval()
    out = {}
    for name in ("none", *b["obs"].keys(), "last_keypose"):
        obs = {k: (v[perm] if k == name else v) for k, v in b["obs"].items()}
        last = b["last_keypose"][perm] if name == "last_keypose" else b["last_keypose"]
        pred = normalizer.unnormalize("qpos", predictor(obs, last).double().numpy())
        out[name] = float(np.linalg.norm(pred - tgt, axis=1).mean())
    predictor.train(was)
    return out


def plot_attention(per_stage: dict[int, np.ndarray], task: str, n_obs_tokens: int):
    """Stacked bars: for each stage and decoder layer, the share of attention on each token type."""
    import matplotlib.pyplot as plt

    types = (f"observation ({n_obs_tokens} tokens)", "joints", "last keypose")
    colors = ("tab:blue", "tab:green", "tab:purple")
    stages = sorted(per_stage)
    layers = per_stage[stages[0]].shape[0]
    fig, axes = plt.subplots(1, layers, figsize=((1.3 * len(stages) + 1.2) * layers + 2.5, 3.2), squeeze=False,
                             sharey=True)
    for li, ax in enumerate(axes[0]):
        bottom = np.zeros(len(stages))
        for ti in range(3):
            v = np.array([per_stage[s][li, ti] for s in stages])
            ax.bar(range(len(stages)), v, bottom=bottom, color=colors[ti], label=types[ti])
            bottom += v
        ax.set_xticks(range(len(stages)), [stage_label(task, s).replace(" -> ", "\n-> ") for s in stages], fontsize=8)
        ax.set_title(f"decoder layer {li}")
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("share of the query's attention")
    axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- trajectory generator

@torch.no_grad()
def sample_chunks(generator, batch: dict, n_samples: int = 1, seed: int = 0, *, target=None,
                  steps: int | None = None) -> torch.Tensor:
    """``n_samples`` chunks per window: ``(n_samples, B, H, 14)``, normalized, in [-1, 1].

    ``target`` replaces the batch's ``target_keypose`` (normalized ``(B, 14)``), e.g. a keypose
    changed by hand; ignored by CP and DP. The same ``seed`` gives the same noise.
    """
    g = torch.Generator().manual_seed(seed)
    tk = batch.get("target_keypose") if target is None else target
    tk = tk if generator.kind == "bikc" else None
    return torch.stack([generator.sample(batch["obs"], tk, generator=g, steps=steps) for _ in range(n_samples)])


def plot_chunks(batch: dict, chunks: dict, normalizer, item: int = 0, joints: Sequence[int] = (0, 7, 8, 13),
                keyposes: dict | None = None, title: str = ""):
    """One window: the demonstrated chunk (padded steps marked) against sampled chunks.

    chunks: ``{label: (S, B, H, 14)}`` normalized samples; keyposes: ``{label: (14,)}`` raw
    keyposes drawn as stars at the chunk's end. Returns the figure.
    """
    import matplotlib.pyplot as plt

    H = batch["action"].shape[1]
    demo = normalizer.unnormalize("action", batch["action"][item].double().numpy())
    pad = batch["action_is_pad"][item].numpy().astype(bool)
    fig, axes = plt.subplots(1, len(joints), figsize=(3.3 * len(joints), 3.6), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, j in zip(axes[0], joints):
        ax.plot(np.arange(H), demo[:, j], "k-", lw=2, label="demonstrated a_t..a_{t+H-1}")
        if pad.any():
            ax.plot(np.arange(H)[pad], demo[pad, j], "kx", ms=5, label="padded (stage end)")
        for ci, (label, s) in enumerate(chunks.items()):
            raw = normalizer.unnormalize("action", s[:, item].double().numpy())
            for k in range(raw.shape[0]):
                ax.plot(np.arange(H), raw[k, :, j], color=colors[(ci + 1) % len(colors)], lw=1, alpha=0.7,
                        label=label if k == 0 else None)
        for ci, (label, kp) in enumerate((keyposes or {}).items()):
            ax.plot([H - 1], [kp[j]], "*", ms=12, color=colors[(ci + 1) % len(colors)], mec="k", label=label)
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        ax.set_xlabel("chunk step")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    rows = int(np.ceil(len(labels) / min(4, len(labels))))
    fig.tight_layout(rect=(0, 0.07 * rows + 0.02, 1, 1))
    return fig


@torch.no_grad()
def offline_errors(generator, batches: Sequence[dict], normalizer, *, keypose: str = "true", predictor=None,
                   steps: int | None = None, seed: int = 0, action_horizon: int = 8) -> dict:
    """One sampled chunk per held-out window against the demonstrated one.

    keypose: 'true' (k_{j+1} from the data) or 'predicted' (g_w(o_t, k_j) with the true
    last keypose; needs ``predictor``); ignored by CP and DP. Returns ``{"mse_norm"
    (normalized MSE), "mae_raw" (mean |error|, raw units), "mae_exec_raw" (the first
    ``action_horizon`` actions), "mae_raw_per_stage": {stage: value}}``.
    """
    g = torch.Generator().manual_seed(seed)
    mse, mae, ex, per = [], [], [], {}
    for b in batches:
        tk = None
        if generator.kind == "bikc":
            if keypose == "true":
                tk = b["target_keypose"]
            elif keypose == "predicted":
                cur = {k: v[:, -1] for k, v in b["obs"].items()}
                tk = predictor(cur, b["last_keypose"])
            else:
                raise ValueError(f"keypose must be 'true' or 'predicted', got {keypose!r}")
        pred = generator.sample(b["obs"], tk, generator=g, steps=steps)
        mse.append(((pred - b["action"]) ** 2).mean().item())
        err = np.abs(normalizer.unnormalize("action", pred.double().numpy())
                     - normalizer.unnormalize("action", b["action"].double().numpy()))
        mae.append(err.mean())
        ex.append(err[:, :action_horizon].mean())
        for s, e in zip(b["stage"].tolist(), err.mean(axis=(1, 2))):
            per.setdefault(int(s), []).append(float(e))
    return {"mse_norm": float(np.mean(mse)), "mae_raw": float(np.mean(mae)), "mae_exec_raw": float(np.mean(ex)),
            "mae_raw_per_stage": {s: float(np.mean(v)) for s, v in sorted(per.items())}}


def time_call(fn, *, repeats: int = 20, warmup: int = 2) -> dict:
    """Wall time of ``fn()`` (no arguments): ``{"median_ms", "p90_ms"}`` over ``repeats`` calls after ``warmup``."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90))}


@torch.no_grad()
def time_sampler(generator, obs: dict, target=None, *, steps: int | None = None, repeats: int = 20,
                 warmup: int = 2) -> dict:
    """Median wall time of one ``generator.sample`` call at the batch size of ``obs``.

    Returns ``{"median_ms", "p90_ms", "calls"}`` where calls = network calls per sample (counted).
    """
    tk = target if generator.kind == "bikc" else None
    c0 = generator.calls
    r = time_call(lambda: generator.sample(obs, tk, steps=steps), repeats=repeats, warmup=warmup)
    return {**r, "calls": (generator.calls - c0) // (repeats + warmup)}


def latency_rows(generators: dict, obs: dict, target, settings: Sequence[tuple[str, str, int | None]], *,
                 repeats: int = 20, batches: Sequence[dict] | None = None, normalizer=None) -> list[dict]:
    """Time (and, with ``batches``, score) each ``(label, generator name, steps)`` setting at batch 1.

    Returns rows ``{"sampler", "calls", "median_ms", "p90_ms"[, "mae_raw"]}``.
    """
    rows = []
    for label, name, steps in settings:
        gen = generators[name]
        r = time_sampler(gen, obs, target, steps=steps, repeats=repeats)
        row = {"sampler": label, "calls": r["calls"], "median_ms": r["median_ms"], "p90_ms": r["p90_ms"]}
        if batches is not None:
            row["mae_raw"] = offline_errors(gen, batches, normalizer, steps=steps)["mae_raw"]
        rows.append(row)
    return rows


def print_rows(rows: Sequence[dict], floats: str = ".3f") -> None:
    """Print a list of dicts with equal keys as an aligned table."""
    if not rows:
        return
    keys = list(rows[0])
    cells = [[format(r[k], floats) if isinstance(r[k], float) else str(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    print("  ".join(k.ljust(w) for k, w in zip(keys, widths)))
    for c in cells:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths)))


def same_normalizer(a, b) -> bool:
    """True when two normalizers hold the same keys and statistics."""
    if sorted(a.keys()) != sorted(b.keys()):
        return False
    return all(np.allclose(a.stats[k][m], b.stats[k][m]) for k in a.keys() for m in ("min", "max"))


@torch.no_grad()
def capture_film(generator, batch: dict, target=None, *, block: int = 0, seed: int = 0):
    """Scale and bias ``(B, C)`` of the first down-level residual block ``block`` (0 or 1) during a one-step sample.

    ``target``: normalized keypose ``(B, 14)`` replacing the batch's (BiKC only).
    """
    film = generator.unet.down[0][block].film
    got = {}
    handle = film.proj.register_forward_hook(lambda mod, inp, out: got.setdefault("out", out.detach()))
    try:
        sample_chunks(generator, batch, 1, seed, target=target)
    finally:
        handle.remove()
    scale, bias = got["out"].chunk(2, dim=1)
    return scale, bias


@torch.no_grad()
def keypose_sensitivity(generator, batches: Sequence[dict], normalizer, seed: int = 0) -> dict:
    """How much a BiKC chunk depends on the keypose input, against how much on the noise.

    For every held-out window: x(z, k) with the true keypose, x(z', k) with other noise,
    and x(z, k_other) with the keypose of another window of the batch (a fixed
    permutation). Returns mean |difference| in raw action units, ``"noise"`` and
    ``"keypose"``, and the mean |error| against the demonstration for the true and the
    swapped keypose, ``"mae_true"`` and ``"mae_swapped"``.
    """
    rng = np.random.default_rng(seed)
    acc = {"noise": [], "keypose": [], "mae_true": [], "mae_swapped": []}
    raw = lambda x: normalizer.unnormalize("action", x.double().numpy())  # noqa: E731
    for i, b in enumerate(batches):
        perm = torch.as_tensor(rng.permutation(b["action"].shape[0]))
        base = raw(sample_chunks(generator, b, 1, seed + i)[0])
        other_noise = raw(sample_chunks(generator, b, 1, seed + i + 10_000)[0])
        swapped = raw(sample_chunks(generator, b, 1, seed + i, target=b["target_keypose"][perm])[0])
        demo = raw(b["action"])
        acc["noise"].append(np.abs(other_noise - base).mean())
        acc["keypose"].append(np.abs(swapped - base).mean())
        acc["mae_true"].append(np.abs(base - demo).mean())
        acc["mae_swapped"].append(np.abs(swapped - demo).mean())
    return {k: float(np.mean(v)) for k, v in acc.items()}
