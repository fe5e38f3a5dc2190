"""Where the keypose helps: BiKC against CP, condition by condition, from evaluation reports
(docs/results.md, "Where the keypose helps, condition by condition"; notebook 06, section 9b, draws the
file this writes).

    python bench/keypose_conditions.py --evals DIR [--keep docs/keypose_conditions.json]
        [--out docs/keypose_conditions.json] [--markdown]

Each row of ROWS is one condition (task, demos, recipe, execution) with its BiKC and CP sources:
``eval`` reports written by ``eval --json`` into ``--evals`` (named in the row with the settings they
must have; their checkpoints' ``train.json`` give the training seed, steps, time and ``--set``
overrides), a shipped policy (the manifest's results on both seed blocks), or counts ``recorded`` in
an earlier measurement of this project (the document named with them), for runs whose reports no
longer exist. With ``--keep`` an earlier table of this script stands in for the reports it was made from:
a run none of whose reports is in ``--evals`` is carried over from it as it was recorded (marked
``carried``; refused if the settings it was evaluated with are not its source's now; a run with one of
its reports present is read from the reports or refused), so that a new row can be added when the
older reports are gone. A row whose BiKC and CP were trained differently (seeds, steps, overrides,
demos) is refused. For each policy the episodes of every source and block are pooled; the row gets Wilson
intervals, BiKC minus CP in points with the two-proportion test's p-value and each training seed's
own difference, a finding sentence made from those numbers, and the row's description. Conditions
not measured yet (for one policy or both) are listed with what they need, so the table shows its
own gaps. INTERVENTIONS are the two-order BiKC with its targets replaced, with their reach orders.
TWO_ORDERS are the four policies trained on the two-order demos at the reference budget (seed 0,
executed with the preset's W = 9 smoothing): success per block, the first stage, and the grasp and
reach orders they execute; the table refuses runs trained on other demos or for another number of steps.

The commands that made the reports are in each row (``commands``); the evaluations are 50 episodes on
seeds 1000-1049 and 5000-5049, one thread, the block in lockstep.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bikc_lite.pretrained import entry  # noqa: E402
from bikc_lite.report import successes, two_proportion_test, wilson_interval  # noqa: E402

BLOCKS = (1000, 5000)
TRAIN = ("python -m bikc_lite train --preset reference --task {task} --policy {policy} --seed {seed} "
         "--demos {demos}{extra} --out DIR")
EVAL = "python -m bikc_lite eval --task {task} --checkpoint DIR --episodes 50 --seed 1000|5000{extra} --json FILE"
TERM = " --set consistency.denoise_weight=1"
# NOTE(bikc): the image conditions see one 48x64 camera image through a ResNet of widths 8-16-32-64 for 10 000 steps (paper: 240x320 crops, ResNet-18, 500 epochs), what one CPU thread trains in 40-75 min.
IMAGE_TRAIN = ("python -m bikc_lite train --preset lesson --obs image --task {task} --policy {policy} --seed {seed} "
               "--demos data/demos/{task}_{camera}_48x64 --steps 10000 --set policy.image_size=48x64 "
               "--set policy.resnet_widths=8,16,32,64{camera_set}" + TERM + " --out DIR")


def _image_train(task: str, camera: str, seed: str) -> str:
    """The image condition's training command for ``task`` seen from ``camera`` (the policy default is top)."""
    return IMAGE_TRAIN.format(task=task, policy="bikc|cp", seed=seed, camera=camera,
                              camera_set="" if camera == "top" else f" --set policy.camera={camera}")


def _eval(pattern: str, policy: str, smoothing: int = 9, sampling_steps: int | None = None,
          keypose: dict | None = None, obs: str = "state") -> dict:
    """A pair of ``eval --json`` reports (``pattern`` with ``{block}``) of a ``policy`` checkpoint that observes
    ``obs``, evaluated with these settings (checked against each report, with the row's task)."""
    return {"kind": "eval", "pattern": pattern, "policy": policy, "obs": obs, "action_smoothing": smoothing,
            "sampling_steps": sampling_steps, "keypose_intervention": keypose}


ROWS = [
    {"key": "transfer_paper_loss", "condition": "Transfer, the paper's loss", "task": "transfer_cube",
     "demos": "50 demos (45 train)", "execution": "one step, W = 9",
     "bikc": [{"kind": "shipped", "task": "transfer_cube", "policy": "bikc"}],
     "cp": [{"kind": "shipped", "task": "transfer_cube", "policy": "cp"}],
     "note": "The reference recipe with the paper's loss; the shipped Transfer policies.",
     "commands": [TRAIN.format(task="transfer_cube", policy="bikc|cp", seed=0, demos="data/demos/transfer_cube",
                               extra=""), "pretrained add (evaluates the shipped copy on both blocks)"]},
    {"key": "insertion_paper_loss", "condition": "Insertion, the paper's loss", "task": "insertion",
     "demos": "50 demos (45 train)", "execution": "one step, W = 9",
     "bikc": [{"kind": "recorded", "seed": 0, "steps": 40000, "train_seconds": 4912.3, "overrides": [], "blocks": {"1000": [22, 50], "5000": [23, 50]}},
              {"kind": "recorded", "seed": 1, "steps": 40000, "train_seconds": None, "overrides": [], "blocks": {"1000": [22, 50], "5000": [22, 50]}}],
     "cp": [{"kind": "recorded", "seed": 0, "steps": 40000, "train_seconds": 6041.3, "overrides": [], "blocks": {"1000": [23, 50], "5000": [21, 50]}},
            {"kind": "recorded", "seed": 1, "steps": 40000, "train_seconds": None, "overrides": [], "blocks": {"1000": [20, 50], "5000": [18, 50]}}],
     "recorded_in": ("docs/results.md, Table 1 at the reference recipe (float32 weights; reports not kept); the "
                     "seed-0 train times from the manifest that shipped them (the seed-1 times were not recorded)"),
     "note": "The reference recipe with the paper's loss.",
     "commands": [TRAIN.format(task="insertion", policy="bikc|cp", seed="0|1", demos="data/demos/insertion", extra=""),
                  EVAL.format(task="insertion", extra="")]},
    {"key": "insertion_term", "condition": "Insertion, with the denoising term", "task": "insertion",
     "demos": "50 demos (45 train)", "execution": "one step, W = 9",
     "bikc": [_eval("bikc_dw1_s0_w9_{block}.json", "bikc"), _eval("bikc_dw1_s1_w9_{block}.json", "bikc")],
     "cp": [_eval("cp_dw1_s0_w9_{block}.json", "cp"), _eval("cp_dw1_s1_w9_{block}.json", "cp")],
     "note": "The reference recipe plus the denoising term (docs/generator.md), executed as shipped.",
     "commands": [TRAIN.format(task="insertion", policy="bikc|cp", seed="0|1", demos="data/demos/insertion", extra=TERM),
                  EVAL.format(task="insertion", extra="")]},
    {"key": "insertion_term_w1", "condition": "Insertion, with the denoising term", "task": "insertion",
     "demos": "50 demos (45 train)", "execution": "one step, W = 1 (the paper's execution)",
     "bikc": [_eval("bikc_dw1_s0_w1_{block}.json", "bikc", 1), _eval("bikc_dw1_s1_w1_{block}.json", "bikc", 1)],
     "cp": [_eval("cp_dw1_s0_w1_{block}.json", "cp", 1), _eval("cp_dw1_s1_w1_{block}.json", "cp", 1)],
     "note": "The same checkpoints, each chunk executed as sampled.",
     "commands": [EVAL.format(task="insertion", extra=" --action-smoothing 1")]},
    {"key": "insertion_term_2s", "condition": "Insertion, with the denoising term", "task": "insertion",
     "demos": "50 demos (45 train)", "execution": "two steps, W = 9",
     "bikc": [_eval("bikc_dw1_s0_2s_{block}.json", "bikc", sampling_steps=2), _eval("bikc_dw1_s1_2s_{block}.json", "bikc", sampling_steps=2)],
     "cp": [_eval("cp_dw1_s0_2s_{block}.json", "cp", sampling_steps=2), _eval("cp_dw1_s1_2s_{block}.json", "cp", sampling_steps=2)],
     "note": "The same checkpoints sampled with two network calls per chunk.",
     "commands": [EVAL.format(task="insertion", extra=" --sampling-steps 2")]},
    {"key": "two_orders_term", "condition": "Insertion in two orders, with the denoising term", "task": "insertion",
     "demos": "50 demos in two orders (25 + 25; 45 train)", "execution": "one step, W = 9",
     "bikc": [_eval("bikc_dw1_both_s0_w9_{block}.json", "bikc")],
     "cp": [_eval("cp_dw1_both_s0_w9_{block}.json", "cp")],
     "note": "Half the demos left arm first, half right arm first (demos --order both).",
     "commands": [TRAIN.format(task="insertion", policy="bikc|cp", seed=0, demos="data/demos/insertion_order_both",
                               extra=TERM), EVAL.format(task="insertion", extra="")]},
    {"key": "two_orders_term_2s", "condition": "Insertion in two orders, with the denoising term", "task": "insertion",
     "demos": "50 demos in two orders (25 + 25; 45 train)", "execution": "two steps, W = 9",
     "bikc": [_eval("bikc_dw1_both_s0_2s_{block}.json", "bikc", sampling_steps=2)],
     "cp": [_eval("cp_dw1_both_s0_2s_{block}.json", "cp", sampling_steps=2)],
     "note": "The same checkpoints sampled with two network calls per chunk.",
     "commands": [EVAL.format(task="insertion", extra=" --sampling-steps 2")]},
    {"key": "few_demos_10", "condition": "Insertion, 10 demonstrations, with the denoising term", "task": "insertion",
     "demos": "10 demos (9 train)", "execution": "one step, W = 9",
     "bikc": [_eval("bikc_dw1_d10_s0_w9_{block}.json", "bikc"), _eval("bikc_dw1_d10_s1_w9_{block}.json", "bikc")],
     "cp": [_eval("cp_dw1_d10_s0_w9_{block}.json", "cp"), _eval("cp_dw1_d10_s1_w9_{block}.json", "cp")],
     "note": "The first 10 of the standard demos (seeds 0-9), the same recipe and 40 000 steps.",
     "commands": ["python -m bikc_lite demos --task insertion --episodes 10 --out data/demos/insertion_10",
                  TRAIN.format(task="insertion", policy="bikc|cp", seed="0|1", demos="data/demos/insertion_10", extra=TERM),
                  EVAL.format(task="insertion", extra="")]},
    {"key": "few_demos_10_2s", "condition": "Insertion, 10 demonstrations, with the denoising term", "task": "insertion",
     "demos": "10 demos (9 train)", "execution": "two steps, W = 9",
     "bikc": [_eval("bikc_dw1_d10_s0_2s_{block}.json", "bikc", sampling_steps=2),
              _eval("bikc_dw1_d10_s1_2s_{block}.json", "bikc", sampling_steps=2)],
     "cp": [_eval("cp_dw1_d10_s0_2s_{block}.json", "cp", sampling_steps=2),
            _eval("cp_dw1_d10_s1_2s_{block}.json", "cp", sampling_steps=2)],
     "note": "The same checkpoints sampled with two network calls per chunk.",
     "commands": [EVAL.format(task="insertion", extra=" --sampling-steps 2")]},
    {"key": "few_demos_25", "condition": "Insertion, 25 demonstrations, with the denoising term", "task": "insertion",
     "demos": "25 demos (23 train)", "execution": "one step, W = 9",
     "bikc": [_eval("bikc_dw1_d25_s0_w9_{block}.json", "bikc")],
     "cp": [_eval("cp_dw1_d25_s0_w9_{block}.json", "cp")],
     "note": "The first 25 of the standard demos (seeds 0-24), the same recipe and 40 000 steps.",
     "commands": ["python -m bikc_lite demos --task insertion --episodes 25 --out data/demos/insertion_25",
                  TRAIN.format(task="insertion", policy="bikc|cp", seed=0, demos="data/demos/insertion_25", extra=TERM),
                  EVAL.format(task="insertion", extra="")]},
    {"key": "few_demos_25_2s", "condition": "Insertion, 25 demonstrations, with the denoising term", "task": "insertion",
     "demos": "25 demos (23 train)", "execution": "two steps, W = 9",
     "bikc": [_eval("bikc_dw1_d25_s0_2s_{block}.json", "bikc", sampling_steps=2)],
     "cp": [_eval("cp_dw1_d25_s0_2s_{block}.json", "cp", sampling_steps=2)],
     "note": "The same checkpoints sampled with two network calls per chunk.",
     "commands": [EVAL.format(task="insertion", extra=" --sampling-steps 2")]},
    {"key": "images_transfer", "condition": "Transfer from a 48x64 top-camera image, with the denoising term",
     "task": "transfer_cube", "demos": "50 image demos (45 train)", "execution": "one step, W = 9",
     "bikc": [_eval("bikc_img48_s0_w9_{block}.json", "bikc", obs="image"),
              _eval("bikc_img48_s1_w9_{block}.json", "bikc", obs="image")],
     "cp": [_eval("cp_img48_s0_w9_{block}.json", "cp", obs="image"),
            _eval("cp_img48_s1_w9_{block}.json", "cp", obs="image")],
     "note": ("Joints plus one 48x64 top-camera image (no object poses): from above, a cube on the table and a "
              "lifted cube look nearly alike. The lesson networks with a small ResNet (widths 8-16-32-64), 10 000 "
              "steps."),
     "commands": ["python -m bikc_lite demos --task transfer_cube --camera top --image-size 48x64",
                  _image_train("transfer_cube", "top", "0|1"), EVAL.format(task="transfer_cube", extra="")]},
    # NOTE(bikc): Insertion's image condition looks through the angled camera (the paper's policies: the top camera), from which the peg's and socket's heights can be seen.
    {"key": "images_insertion", "condition": "Insertion from a 48x64 angled-camera image, with the denoising term",
     "task": "insertion", "demos": "50 image demos (45 train)", "execution": "one step, W = 9",
     "bikc": [_eval("bikc_img48ang_ins_s0_w9_{block}.json", "bikc", obs="image"),
              _eval("bikc_img48ang_ins_s1_w9_{block}.json", "bikc", obs="image")],
     "cp": [_eval("cp_img48ang_ins_s0_w9_{block}.json", "cp", obs="image"),
            _eval("cp_img48ang_ins_s1_w9_{block}.json", "cp", obs="image")],
     "note": ("Joints plus one 48x64 image from the angled camera (no object poses), in which the peg and the "
              "socket are a few pixels each. The Transfer image recipe: the lesson networks with a small ResNet "
              "(widths 8-16-32-64), 10 000 steps."),
     "commands": ["python -m bikc_lite demos --task insertion --camera angle --image-size 48x64",
                  _image_train("insertion", "angle", "0|1"), EVAL.format(task="insertion", extra="")]},
]
"""The conditions, in the table's order."""

ORACLE = {"mode": "oracle", "noise_rad": 0.0, "arrival": "target"}
INTERVENTIONS = [
    {"key": "orders_predicted", "targets": "its own predictor",
     "sources": [_eval("bikc_dw1_both_s0_w9_{block}.json", "bikc")]},
    {"key": "orders_oracle_A", "targets": "order A's demonstrated keyposes",
     "sources": [_eval("bikc_dw1_both_s0_orA_{block}.json", "bikc", keypose={**ORACLE, "order": "A"})]},
    {"key": "orders_oracle_B", "targets": "order B's demonstrated keyposes",
     "sources": [_eval("bikc_dw1_both_s0_orB_{block}.json", "bikc", keypose={**ORACLE, "order": "B"})]},
    {"key": "orders_oracle_A_2s", "targets": "order A's keyposes, two steps",
     "sources": [_eval("bikc_dw1_both_s0_orA2s_{block}.json", "bikc", sampling_steps=2, keypose={**ORACLE, "order": "A"})]},
    {"key": "orders_oracle_B_2s", "targets": "order B's keyposes, two steps",
     "sources": [_eval("bikc_dw1_both_s0_orB2s_{block}.json", "bikc", sampling_steps=2, keypose={**ORACLE, "order": "B"})]},
]
TWO_ORDERS = [
    {"policy": "bikc", "sources": [_eval("bikc_dw1_both_s0_w9_{block}.json", "bikc")]},
    {"policy": "cp", "sources": [_eval("cp_dw1_both_s0_w9_{block}.json", "cp")]},
    {"policy": "dp", "sources": [_eval("dp_both_s0_w9_{block}.json", "dp")]},
    {"policy": "act", "sources": [_eval("act_both_s0_w9_{block}.json", "act")]},
]
"""The four policies on the two-order demos (``demos --order both``), reference budget (40 000 steps), seed 0."""
TWO_ORDERS_COMMANDS = [TRAIN.format(task="insertion", policy="bikc|cp", seed=0, demos="data/demos/insertion_order_both",
                                    extra=TERM),
                       TRAIN.format(task="insertion", policy="dp|act", seed=0, demos="data/demos/insertion_order_both",
                                    extra=""), EVAL.format(task="insertion", extra="")]

INTERVENTION_COMMANDS = [EVAL.format(task="insertion", extra=" [--sampling-steps 2] [--keypose oracle --keypose-order A|B]")]
"""The two-order BiKC of ROWS with its targets replaced (``eval --keypose oracle --keypose-order A|B``)."""


def _train_info(checkpoint: str, report_path: Path) -> dict:
    path = Path(checkpoint) / "train.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} (the checkpoint of {report_path}) is missing: the table needs its training "
                                f"seed, steps, time and --set overrides")
    rep = json.loads(path.read_text())
    return {"seed": int(rep["seed"]), "steps": int(rep["generator"]["steps"]),
            "train_seconds": rep.get("train_seconds", rep.get("wall_seconds")),
            "overrides": sorted(rep.get("overrides") or []), "demos": Path(rep["demos"]).name}


SETTINGS = ("task", "policy", "obs", "action_smoothing", "sampling_steps", "keypose_intervention")
"""The evaluation settings an ``eval`` source names (the task is its row's) and every one of its reports must have."""


def read_source(src: dict, evals: Path | None, task: str | None = None, kept: dict | None = None) -> dict:
    """One training run's counts: ``{"seed", "steps", "train_seconds", "overrides", "blocks": {block: [k, n]}, ...}``.

    ``task``: the task of the source's row, which each of its eval reports must have (None: not checked).
    ``kept``: runs of an earlier table by their report file names (``kept_runs``); an eval source none of whose
    reports is in ``evals`` is that run, marked ``"carried": true``, when the table has it and it was evaluated
    with the source's settings (a run recorded before the table stored settings takes its source's: that
    table was checked against the same rows when it was made)."""
    if task is not None and src["kind"] == "eval":
        src = {**src, "task": task}
    if src["kind"] == "recorded":
        return {k: src[k] for k in ("seed", "steps", "train_seconds", "overrides", "blocks")}
    if src["kind"] == "shipped":
        from bikc_lite.pretrained import policy_dir

        e = entry(src["task"], src["policy"], order=src.get("order"))
        res = e["results"]
        blocks, stages, n = {}, {}, int(res["episodes"])
        for r in (res, res["second_block"]):
            blocks[str(r["seed"])] = [round(float(r["overall_success"]) * n), n]
            stages[str(r["seed"])] = _cumulative_counts([r["stage_success"][k] for k in res["stage_names"]], n)
        steps = e["steps"]["generator"] if isinstance(e["steps"], dict) else e["steps"]
        rep = json.loads((policy_dir(src["task"], src["policy"], order=src.get("order")) / "train.json").read_text())
        return {"seed": int(e["seed"]), "steps": int(steps), "train_seconds": e["train_seconds"],
                "overrides": sorted(rep.get("overrides") or []), "blocks": blocks, "stages": stages,
                "stage_names": list(res["stage_names"])}
    if src["kind"] != "eval":
        raise ValueError(f"unknown source kind {src['kind']!r} (expected eval, shipped or recorded)")
    names = tuple(src["pattern"].format(block=block) for block in BLOCKS)
    settings = {k: src[k] for k in SETTINGS if k in src}
    if kept and names in kept and (evals is None or not any((evals / n).exists() for n in names)):
        run = kept[names]   # its reports are gone; the earlier table recorded what they held
        if run.get("settings", settings) != settings:
            raise ValueError(f"{names[0]}: the kept table's run was evaluated with {run['settings']}, but its row "
                             f"now names {settings}; evaluate again or give the row other report names")
        return {**run, "settings": settings, "carried": True}
    if evals is None:
        raise ValueError("eval sources need --evals DIR (the folder of eval --json reports)")
    out, info, first = {"blocks": {}, "reach": {}, "grasp": {}, "first_stage": {}, "stages": {}, "reports": {}}, None, None
    for block in BLOCKS:
        path = evals / src["pattern"].format(block=block)
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: run the row's eval command with --seed {block} --json {path}")
        raw = path.read_bytes()
        rep = json.loads(raw)
        if int(rep["seed"]) != block:
            raise ValueError(f"{path} evaluates seeds from {rep['seed']}, not {block}")
        wrong = [f"{k} {rep.get(k)!r} (expected {src[k]!r})" for k in SETTINGS if k in src and rep.get(k) != src[k]]
        if wrong:
            raise ValueError(f"{path} was evaluated with other settings than its row names: {'; '.join(wrong)}")
        out["blocks"][str(block)] = list(successes(rep))
        out["reports"][str(block)] = {"file": path.name, "sha256": hashlib.sha256(raw).hexdigest()}
        for key, field in (("reach", "reach_histogram"), ("grasp", "histogram")):
            hist = (rep.get("modes") or {}).get(field)
            if hist:
                out[key][str(block)] = hist
        # episodes that reached each stage (max reward at least the stage's); the first is to grasp (both held)
        out["stages"][str(block)] = [sum(m >= r for m in rep["max_reward_per_episode"]) for r in rep["stage_rewards"]]
        if out.setdefault("stage_names", list(rep["stage_names"])) != list(rep["stage_names"]):
            raise ValueError(f"{path}: stages {rep['stage_names']}, not the other block's {out['stage_names']}")
        out["first_stage"][str(block)] = [out["stages"][str(block)][0], len(rep["max_reward_per_episode"])]
        run = _train_info(rep["checkpoint"], path)
        if info is not None and rep["checkpoint"] != first:
            raise ValueError(f"{src['pattern']}: the block reports come from different checkpoints "
                             f"({first} and {rep['checkpoint']})")
        info, first = run, rep["checkpoint"]
    for key in ("reach", "grasp"):
        if not out[key]:
            del out[key]
    return {**info, **out, "settings": settings}


def kept_runs(table: dict) -> dict:
    """Every eval-made run of a table this script wrote, by its reports' file names (block by block)."""
    groups = [r.get(k) for r in table["rows"] for k in ("bikc", "cp")] + table["interventions"] + table["two_orders"]
    return {tuple(run["reports"][str(b)]["file"] for b in BLOCKS): run
            for g in groups if g for run in g["runs"] if "reports" in run}


def _cumulative_counts(conditional: list[float], n: int) -> list[int]:
    """Episodes (of ``n``) that reached each stage, from the conditional stage rates (their running product;
    None, a stage no episode came to, counts as 0)."""
    out, rate = [], 1.0
    for c in conditional:
        rate *= 0.0 if c is None else float(c)
        out.append(round(rate * n))
    return out


def pool(runs: list[dict]) -> dict:
    """Every block of every run pooled: counts, rate and its Wilson interval, the runs' seeds, steps and times,
    and the reach-order histogram when every block recorded one."""
    k = sum(b[0] for r in runs for b in r["blocks"].values())
    n = sum(b[1] for r in runs for b in r["blocks"].values())
    lo, hi = wilson_interval(k, n)
    times = [r["train_seconds"] for r in runs]
    out = {"successes": k, "episodes": n, "rate": k / n, "wilson95": [lo, hi],
           "training_seeds": [r["seed"] for r in runs], "steps": sorted({r["steps"] for r in runs}),
           "train_minutes": [None if t is None else round(t / 60) for t in times], "runs": runs}
    for key in ("reach", "grasp"):
        if runs and all(len(r.get(key, {})) == len(r["blocks"]) for r in runs):
            modes = sorted({m for r in runs for h in r[key].values() for m in h})
            out[key] = {m: sum(h.get(m, 0) for r in runs for h in r[key].values()) for m in modes}
    if runs and all(r.get("stages") for r in runs) and len({tuple(r["stage_names"]) for r in runs}) == 1:
        out["stage_names"] = runs[0]["stage_names"]   # episodes that reached each stage (cumulative), pooled
        out["stages"] = [sum(b[i] for r in runs for b in r["stages"].values()) for i in range(len(out["stage_names"]))]
    if runs and all("first_stage" in r for r in runs):
        out["first_stage"] = [sum(b[i] for r in runs for b in r["first_stage"].values()) for i in (0, 1)]
    return out


def training_differences(b_runs: list[dict], c_runs: list[dict]) -> list[str]:
    """What differs between how BiKC's and CP's runs of a row were trained (empty: trained the same way)."""
    out = []
    for what, get in (("training seeds", lambda rs: sorted(r["seed"] for r in rs)),
                      ("steps", lambda rs: sorted({r["steps"] for r in rs})),
                      ("--set overrides", lambda rs: sorted({tuple(r["overrides"]) for r in rs})),
                      ("demos", lambda rs: sorted({r.get("demos") for r in rs} - {None}))):
        if get(b_runs) != get(c_runs) and (what != "demos" or (get(b_runs) and get(c_runs))):
            out.append(f"{what}: BiKC {get(b_runs)}, CP {get(c_runs)}")
    return out


def _rate(run: dict) -> float:
    return sum(b[0] for b in run["blocks"].values()) / sum(b[1] for b in run["blocks"].values())


def finding(b: dict, c: dict) -> str:
    """The sentence a row's numbers say: BiKC minus CP, whether the test separates them at 5%, each
    training seed's difference when both policies have several, and a ceiling when both are at it."""
    d = 100 * (b["rate"] - c["rate"])
    _, p = two_proportion_test(b["successes"], b["episodes"], c["successes"], c["episodes"])
    if p < 0.05:
        text = f"{'BiKC' if d > 0 else 'CP'} is ahead by {abs(d):.0f} points (p = {p:.2g})."
    else:
        text = f"The test does not separate BiKC and CP at 5% ({d:+.0f} points, p = {p:.2g})."
    by_seed = {r["seed"]: r for r in c["runs"]}
    pairs = [(r["seed"], 100 * (_rate(r) - _rate(by_seed[r["seed"]]))) for r in b["runs"] if r["seed"] in by_seed]
    if len(pairs) > 1:
        text += " Per training seed: " + ", ".join(f"{dd:+.0f} (seed {sd})" for sd, dd in pairs) + "."
    if min(b["rate"], c["rate"]) >= 0.95:
        text += " Both are at the ceiling (95% or more), where a difference cannot show."
    return text


def build(evals: Path | None, keep: dict | None = None) -> dict:
    """The table from the eval reports in ``evals``; with ``keep`` (an earlier table), runs whose reports are not
    in ``evals`` are carried over from it (``read_source``)."""
    kept, rows = kept_runs(keep) if keep else None, []
    for spec in ROWS:
        row = {k: v for k, v in spec.items() if k not in ("bikc", "cp")}
        if "missing" in spec:   # not measured, or measured for one policy only: that one is shown
            row["measured"] = False
            for kind in ("bikc", "cp"):
                if spec.get(kind):
                    row[kind] = pool([read_source(s, evals, spec.get("task"), kept) for s in spec[kind]])
            rows.append(row)
            continue
        b = pool([read_source(s, evals, spec.get("task"), kept) for s in spec["bikc"]])
        c = pool([read_source(s, evals, spec.get("task"), kept) for s in spec["cp"]])
        differ = training_differences(b["runs"], c["runs"])
        if differ:
            raise ValueError(f"row {spec['key']!r}: BiKC and CP were not trained the same way ({'; '.join(differ)})")
        z, p = two_proportion_test(b["successes"], b["episodes"], c["successes"], c["episodes"])
        row.update(measured=True, bikc=b, cp=c, difference_points=100 * (b["rate"] - c["rate"]), z=z, p=p,
                   finding=finding(b, c) + " " + spec["note"])   # the numbers' sentence, then the condition
        if "stages" in b and "stages" in c:   # the same test on the episodes that reached each stage
            if b["stage_names"] != c["stage_names"]:
                raise ValueError(f"row {spec['key']!r}: BiKC's stages {b['stage_names']}, CP's {c['stage_names']}")
            row["stage_p"] = [two_proportion_test(kb, b["episodes"], kc, c["episodes"])[1]
                              for kb, kc in zip(b["stages"], c["stages"])]
        rows.append(row)
    iv = []
    for spec in INTERVENTIONS:
        got = pool([read_source(s, evals, "insertion", kept) for s in spec["sources"]])
        iv.append({**{k: v for k, v in spec.items() if k != "sources"}, **got})
    two = []
    for spec in TWO_ORDERS:
        runs = [read_source(s, evals, "insertion", kept) for s in spec["sources"]]
        if any(r.get("demos") not in (None, "insertion_order_both") for r in runs):
            raise ValueError(f"two orders, {spec['policy']}: trained on {[r.get('demos') for r in runs]}, "
                             f"not the two-order demos")
        if any(r["steps"] != 40000 for r in runs):
            raise ValueError(f"two orders, {spec['policy']}: {[r['steps'] for r in runs]} generator steps, not the "
                             f"reference budget's 40000")
        two.append({"policy": spec["policy"], **pool(runs)})
    return {"format": 1, "made_by": ("python bench/keypose_conditions.py --evals DIR [--keep "
                                      "docs/keypose_conditions.json] --out docs/keypose_conditions.json"),
            "carried": ("a run marked carried: its eval reports were not in DIR, and it is the earlier table's "
                        "record of them (the reports' names and sha256 are in it)"),
            "blocks": list(BLOCKS), "intervention_commands": INTERVENTION_COMMANDS,
            "p_values": ("two-proportion z-tests of the pooled episodes, which treats them as independent draws "
                         "of these checkpoints: the spread between training seeds is not in p (the per-seed "
                         "differences show it); one test per row, uncorrected for the number of rows"),
            "rows": rows, "interventions": iv, "two_orders": two, "two_orders_commands": TWO_ORDERS_COMMANDS}


def _cell(x: dict) -> str:
    lo, hi = x["wilson95"]
    seeds = ", ".join(str(s) for s in x["training_seeds"])
    mins = ", ".join("-" if m is None else str(m) for m in x["train_minutes"])
    return (f"{100 * x['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] ({x['successes']}/{x['episodes']}; "
            f"seed {seeds}; {'/'.join(str(s) for s in x['steps'])} steps; {mins} min)")


def _reach(x: dict, key: str = "reach", modes=("A", "B", "mixed")) -> str:
    return " / ".join(f"{m} {x[key][m]}" for m in modes if m in x.get(key, {})) or "-"


def _stages(x: dict) -> str:
    """Percent of episodes that reached each stage, and in brackets each stage's rate among those that reached
    the one before (the paper's conditional reading)."""
    n, got = x["episodes"], x["stages"]
    cond = ["-" if not prev else f"{100 * k / prev:.0f}" for k, prev in zip(got, [n, *got[:-1]])]   # -: none came to it
    return " / ".join(f"{100 * k / n:.0f}" for k in got) + "% (" + " / ".join(cond) + "%)"


NAMES = {"bikc": "BiKC", "cp": "CP", "dp": "DP-10", "act": "ACT"}


def _recipe(x: dict) -> str:
    sets = sorted({o for r in x["runs"] for o in r["overrides"]})
    return "/".join(str(s) for s in x["steps"]) + " steps" + "".join(f", `{o}`" for o in sets)


def markdown(table: dict) -> str:
    lines = ["| condition | execution | BiKC | CP | BiKC - CP, p | finding |", "|---|---|---|---|---|---|"]
    for r in table["rows"]:
        if not r["measured"]:
            got = {k: _cell(r[k]) if k in r else "not measured" for k in ("bikc", "cp")}
            lines.append(f"| {r['condition']} | {r.get('execution', '-')} | {got['bikc']} | {got['cp']} | - | "
                         f"needs {r['missing']} |")
            continue
        lines.append(f"| {r['condition']} | {r['execution']} | {_cell(r['bikc'])} | {_cell(r['cp'])} | "
                     f"{r['difference_points']:+.0f}, p = {r['p']:.2g} | {r['finding']} |")
    staged = [r for r in table["rows"] if r["measured"] and "stage_p" in r]
    if staged:
        lines += ["", "| condition | execution | stages | BiKC, reached (conditional) | CP, reached (conditional) | "
                      "p per stage |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['condition']} | {r['execution']} | {' / '.join(r['bikc']['stage_names'])} | "
                  f"{_stages(r['bikc'])} | {_stages(r['cp'])} | {' / '.join(f'{p:.2g}' for p in r['stage_p'])} |"
                  for r in staged]
    lines += ["", "| two-order BiKC, targets | overall (pooled) | reach order (which gripper opened first) |",
              "|---|---|---|"]
    lines += [f"| {x['targets']} | {_cell(x)} | {_reach(x)} |" for x in table["interventions"]]
    if table.get("two_orders"):
        lines += ["", "| policy on two orders | recipe | overall, 1000 / 5000 -> pooled | to grasp (both held) | "
                      "grasp order A / B / mixed / neither | reach order A / B / mixed / neither |", "|---|---|---|---|---|---|"]
        for x in table["two_orders"]:
            per_block = " / ".join(f"{100 * k / n:.0f}" for r in x["runs"] for k, n in r["blocks"].values())
            lo, hi = x["wilson95"]
            k1, n1 = x.get("first_stage") or (None, None)
            lines.append(f"| {NAMES.get(x['policy'], x['policy'])} | {_recipe(x)} | {per_block}% -> "
                         f"{100 * x['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] | "
                         f"{'-' if k1 is None else f'{100 * k1 / n1:.0f}%'} | "
                         f"{_reach(x, 'grasp', ('A', 'B', 'mixed', 'neither'))} | "
                         f"{_reach(x, 'reach', ('A', 'B', 'mixed', 'neither'))} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evals", type=Path, default=None, help="the folder of the rows' eval --json reports")
    ap.add_argument("--out", type=Path, default=None, help="write the table here (JSON)")
    ap.add_argument("--markdown", action="store_true", help="print the table as markdown")
    ap.add_argument("--keep", type=Path, default=None,
                    help="an earlier table (JSON) whose runs stand in for reports that are not in --evals")
    args = ap.parse_args(argv)
    if args.evals is not None and not args.evals.is_dir():
        ap.error(f"--evals {args.evals}: no such folder (expected the folder of the rows' eval --json reports)")
    keep = None
    if args.keep:
        if not args.keep.is_file():
            ap.error(f"--keep {args.keep}: no such file (expected a table this script wrote)")
        keep = json.loads(args.keep.read_text())
    table = build(args.evals, keep)
    carried = sorted({run["reports"]["1000"]["file"] for run in kept_runs(table).values() if run.get("carried")})
    if carried:
        where = f"not in {args.evals}" if args.evals else "no --evals given"
        print(f"{len(carried)} runs carried over from {args.keep} ({where}): "
              + ", ".join(carried), file=sys.stderr)
    if args.out:
        args.out.write_text(json.dumps(table, indent=1) + "\n")
        print(f"wrote {args.out}")
    print(markdown(table) if args.markdown else "\n".join(
        f"{r['condition']} / {r.get('execution', '-')}: {r.get('finding', 'not measured')}" for r in table["rows"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
