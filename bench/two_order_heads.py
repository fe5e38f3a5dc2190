"""The keypose predictor's head on two-order Insertion, from evaluation and first-target reports
(docs/results.md, "Two demonstrated orders: the keypose predictor's head").

    python bench/two_order_heads.py --evals DIR [--keep docs/two_order_heads.json]
        [--out docs/two_order_heads.json] [--markdown]

Each row of ROWS is one BiKC execution on Insertion demonstrated in two orders (``demos --task
insertion --order both``): a generator (the shipped two-order BiKC's, training seed 0, or the same
recipe's seed 1), a predictor beside it (``train --predictor-only``, the head's ``--set`` named in the
row) and the calls per chunk, with its two ``eval --json`` reports (seeds 1000-1049 and 5000-5049) in
``--evals``. FIRST_TARGETS are ``diagnose --first-targets 2000:50 --target-samples 20 --json`` reports
of each predictor (initial states never demonstrated nor evaluated). For each row the episodes of both
blocks are pooled (Wilson 95% interval), with the share of episodes that held both objects and the
reach and grasp orders they executed. With ``--keep`` an earlier output of this script stands in for a
row whose reports are gone (marked ``carried``). Rows whose reports are missing are listed as not measured.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bikc_lite.report import wilson_interval  # noqa: E402

GEN = {0: "data/pretrained/insertion_order_both/bikc (shipped generator, seed 0; CP: data/pretrained/insertion_order_both/cp)",
       1: "train --preset reference --task insertion --policy bikc|cp --seed 1 --set consistency.denoise_weight=1 "
          "--demos data/demos/insertion_order_both"}
BINS = "--set policy.predictor_head=bins --set policy.predictor_bins=8 --set policy.predictor_offset_weight={w}"
HEADS = {
    "mse": ("the paper's MSE regressor", ""),
    "bins8_w10": ("bins, K = 8, offset weight 10, 3 000 steps", BINS.format(w=10)),
    "bins8_w100": ("bins, K = 8, offset weight 100, 3 000 steps", BINS.format(w=100)),
    "bins8_w100_10k": ("bins, K = 8, offset weight 100, 10 000 steps", BINS.format(w=100) + " --predictor-steps 10000"),
    "bins8_w100_20k": ("bins, K = 8, offset weight 100, 20 000 steps", BINS.format(w=100) + " --predictor-steps 20000"),
    "bins8_w100_40k": ("bins, K = 8, offset weight 100, 40 000 steps", BINS.format(w=100) + " --predictor-steps 40000"),
    "consistency": ("consistency model over the keypose, 3 000 steps", "--set policy.predictor_head=consistency"),
    "shipped": ("the shipped two-order BiKC (bins, 10 000 steps, float16)", BINS.format(w=100) + " --predictor-steps 10000"),
    "cp": ("CP: the generator without a keypose (its own training)", "train --policy cp, the same recipe"),
}
ROWS = [  # (head, generator seed, calls per chunk, keypose sampling, reports: eval report name without _s<block>.json)
    ("mse", 0, 1, None, "recorded:two_orders:bikc"),  # the float32 run of docs/keypose_conditions.json
    ("consistency", 0, 1, "sample", "cons_k1"),
    ("consistency", 0, 2, "sample", "cons_k2"),
    ("bins8_w10", 0, 1, "sample", "bins8_k1"),
    ("bins8_w10", 0, 2, "sample", "bins8_k2"),
    ("bins8_w100", 0, 1, "sample", "b8w100_k1"),
    ("bins8_w100", 0, 2, "mode", "b8w100m_k2"),
    ("bins8_w100_10k", 0, 1, "sample", "st10k_k1"),
    ("bins8_w100_10k", 0, 2, "sample", "st10k_k2"),
    ("bins8_w100_10k", 0, 2, "mode", "st10km_k2"),
    ("bins8_w100_20k", 0, 1, "sample", "st20k_k1"),
    ("bins8_w100_20k", 0, 2, "sample", "st20k_k2"),
    ("bins8_w100_40k", 0, 2, "sample", "st40k_k2"),
    ("mse", 1, 1, None, "s1mse_k1"),
    ("bins8_w100_10k", 1, 1, "sample", "s1_k1"),
    ("bins8_w100_10k", 1, 2, "sample", "s1_k2"),
    ("bins8_w100_20k", 1, 1, "sample", "s1st20k_k1"),
    ("bins8_w100_20k", 1, 2, "sample", "s1st20k_k2"),
    ("shipped", 0, 1, "sample", "shipped:insertion_order_both/bikc"),
    ("shipped", 0, 2, "sample", "ship_k2"),
    ("cp", 0, 1, None, "recorded:two_orders:cp"),
    ("cp", 0, 2, None, "cp0_k2"),
    ("cp", 1, 1, None, "cp1_k1"),
    ("cp", 1, 2, None, "cp1_k2"),
]
POOLED = [  # (label, rows pooled): the adopted recipe over both generator seeds
    ("bins, K = 8, offset weight 100, 10 000 steps, seeds 0 + 1", 1, ("st10k_k1", "s1_k1")),
    ("bins, K = 8, offset weight 100, 10 000 steps, seeds 0 + 1", 2, ("st10k_k2", "s1_k2")),
    ("bins, K = 8, offset weight 100, 20 000 steps, seeds 0 + 1", 1, ("st20k_k1", "s1st20k_k1")),
    ("bins, K = 8, offset weight 100, 20 000 steps, seeds 0 + 1", 2, ("st20k_k2", "s1st20k_k2")),
    ("the paper's MSE regressor, seeds 0 + 1", 1, ("recorded:two_orders:bikc", "s1mse_k1")),
    ("CP, seeds 0 + 1", 1, ("recorded:two_orders:cp", "cp1_k1")),
    ("CP, seeds 0 + 1", 2, ("cp0_k2", "cp1_k2")),
]
FIRST_TARGETS = {"mse": "ft_mse", "consistency": "ft_consistency", "bins8_w10": "ft_bins8_w10",
                 "bins8_w100_10k": "ft_st10k", "bins8_w100_20k": "ft_st20k", "bins8_w100_40k": "ft_st40k",
                 "bins8_w100_10k, seed 1": "ft_s1", "bins8_w100_20k, seed 1": "ft_s1st20k"}
BLOCKS = (1000, 5000)


def _recorded(name: str) -> dict:
    """A two-order run recorded in docs/keypose_conditions.json (``recorded:two_orders:<policy>``), as one report of
    both blocks pooled."""
    kind = name.split(":")[2]
    x = next(r for r in json.loads((ROOT / "docs" / "keypose_conditions.json").read_text())["two_orders"]
             if r["policy"] == kind)
    run = x["runs"][0]
    return {"per_block": [100 * run["blocks"][str(b)][0] / run["blocks"][str(b)][1] for b in BLOCKS],
            "successes": x["successes"],
            "episodes": x["episodes"], "both_held": 100 * x["first_stage"][0] / x["first_stage"][1],
            "grasp_order": x["grasp"], "reach_order": x["reach"]}


def _read(evals: Path, name: str, block: int) -> dict | None:
    if name.startswith("shipped:"):  # the shipped policy's own evaluation (first block) and the manifest's second
        from bikc_lite.pretrained import ROOT as SHIPPED, read_manifest

        folder = SHIPPED / name.split(":", 1)[1]
        if block == BLOCKS[0]:
            return json.loads((folder / "eval.json").read_text())
        e = next(x for x in read_manifest()["policies"] if x["task"] == "insertion" and x["policy"] == "bikc"
                 and x.get("order") == "both")
        return None if e["results"].get("second_block", {}).get("seed") != block else {
            "episodes": 50, "overall_success": e["results"]["second_block"]["overall_success"],
            "stage_success": e["results"]["second_block"]["stage_success"],
            "modes": {"histogram": e["results"]["second_block"]["modes"]}}
    p = evals / f"{name}_s{block}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def row_numbers(evals: Path, head: str, seed: int, calls: int, sampling, name: str) -> dict | None:
    if name.startswith("recorded:"):
        r = _recorded(name)
        lo, hi = wilson_interval(r["successes"], r["episodes"])
        return {"head": head, "generator_seed": seed, "calls": calls, "sampling": sampling, "reports": name,
                "overall": 100 * r["successes"] / r["episodes"], "ci95": [100 * lo, 100 * hi], **r}
    reps = [_read(evals, name, b) for b in BLOCKS]
    if any(r is None for r in reps):
        return None
    for r in reps:  # the report must have run as the row says
        if "sampling_steps" in r and (r["sampling_steps"] or 1) != calls:
            raise SystemExit(f"{name}: evaluated with {r['sampling_steps']} calls per chunk, the row says {calls}")
        if sampling is not None and r.get("keypose_sampling") not in (None, sampling):
            raise SystemExit(f"{name}: evaluated with keypose sampling {r.get('keypose_sampling')}, the row says {sampling}")
    k = [round(r["overall_success"] * r["episodes"]) for r in reps]
    n = sum(r["episodes"] for r in reps)
    lo, hi = wilson_interval(sum(k), n)
    grasp = sum(r["stage_success"]["To grasp"] * r["episodes"] for r in reps) / n
    out = {"head": head, "generator_seed": seed, "calls": calls, "sampling": sampling, "reports": name,
           "per_block": [100 * x / r["episodes"] for x, r in zip(k, reps)], "successes": sum(k), "episodes": n,
           "overall": 100 * sum(k) / n, "ci95": [100 * lo, 100 * hi], "both_held": 100 * grasp}
    for key, field in (("grasp_order", "histogram"), ("reach_order", "reach_histogram")):
        if all(field in r.get("modes", {}) for r in reps):
            out[key] = {m: sum(r["modes"][field].get(m, 0) for r in reps) for m in ("A", "B", "mixed", "neither")}
    return out


def first_target_numbers(evals: Path) -> dict:
    out = {}
    for head, name in FIRST_TARGETS.items():
        p = evals / f"{name}.json"
        if p.is_file():
            s = json.loads(p.read_text())["first_targets"]["summary"]
            out[head] = {k: s[k] for k in ("median_nearest_rad", "median_to_mean_rad", "median_orders_apart_rad",
                                           "closer_to_mean", "hit_rate", "first_order_A", "first_order_B",
                                           "share_A_over_samples", "states_with_both_orders", "epsilon") if k in s}
    return out


def markdown(table: dict) -> str:
    lines = ["| targets (generator training seed) | calls per chunk | overall, 1000 / 5000 -> pooled | both held | reach order A / B / mixed | grasp order A / B / mixed / neither |",
             "|---|---|---|---|---|---|"]
    for r in table["rows"]:
        if r.get("missing"):
            lines.append(f"| {HEADS[r['head']][0]} (seed {r['generator_seed']}) | {r['calls']} | not measured | | | |")
            continue
        reach = r.get("reach_order", {})
        grasp = r.get("grasp_order", {})
        samp = f", {r['sampling']}" if r["sampling"] else ""
        lines.append(f"| {HEADS[r['head']][0]}{samp} (seed {r['generator_seed']}) | "
                     f"{r['calls']} | {' / '.join(f'{x:.0f}' for x in r['per_block'])}% -> **{r['overall']:.0f}% "
                     f"[{r['ci95'][0]:.0f}, {r['ci95'][1]:.0f}]** | {r['both_held']:.0f}% | "
                     + (" / ".join(str(reach.get(m, 0)) for m in ("A", "B", "mixed")) if reach else "-") + " | "
                     + (" / ".join(str(grasp.get(m, 0)) for m in ("A", "B", "mixed", "neither")) if grasp else "-") + " |")
    lines += ["", "| pooled over the generator's two training seeds | calls per chunk | overall | both held | reach order A / B / mixed | grasp order A / B / mixed / neither |",
              "|---|---|---|---|---|---|"]
    for r in table.get("pooled", []):
        if r.get("missing"):
            lines.append(f"| {r['label']} | {r['calls']} | not measured | | | |")
            continue
        reach, grasp = r.get("reach_order", {}), r.get("grasp_order", {})
        lines.append(f"| {r['label']} | {r['calls']} | **{r['overall']:.0f}% [{r['ci95'][0]:.0f}, {r['ci95'][1]:.0f}]** "
                     f"({r['successes']}/{r['episodes']}) | {r['both_held']:.0f}% | "
                     + " / ".join(str(reach.get(m, 0)) for m in ("A", "B", "mixed")) + " | "
                     + " / ".join(str(grasp.get(m, 0)) for m in ("A", "B", "mixed", "neither")) + " |")
    lines += ["", "| first targets from seeds 2000-2049 | median to the nearer order's first keypose | to the orders' mean | closer to the mean | within epsilon | nearer order A / B | A over 20 draws per state |",
              "|---|---|---|---|---|---|---|"]
    for head, s in table["first_targets"].items():
        base, _, seed = head.partition(", ")
        name = HEADS[base][0] + (f" ({seed} generator)" if seed else " (seed-0 generator)")
        lines.append(f"| {name} | {s['median_nearest_rad']:.3f} rad | {s['median_to_mean_rad']:.3f} rad | "
                     f"{100 * s['closer_to_mean']:.0f}% | {100 * s['hit_rate']:.0f}% | {s['first_order_A']} / {s['first_order_B']} | "
                     + (f"{100 * s['share_A_over_samples']:.0f}%" if "share_A_over_samples" in s else "-") + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--evals", type=Path, required=True, help="folder of the eval and first-target reports")
    p.add_argument("--keep", type=Path, default=None, help="an earlier output whose rows stand in for missing reports")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--markdown", action="store_true")
    a = p.parse_args(argv)
    kept = {r["reports"]: r for r in json.loads(a.keep.read_text())["rows"]} if a.keep and a.keep.is_file() else {}
    rows = []
    for head, seed, calls, sampling, name in ROWS:
        r = row_numbers(a.evals, head, seed, calls, sampling, name)
        if r is None and name in kept and not kept[name].get("missing"):
            r = {**kept[name], "carried": True}
        rows.append(r or {"head": head, "generator_seed": seed, "calls": calls, "sampling": sampling, "reports": name,
                          "missing": True})
    by_name = {r["reports"]: r for r in rows}
    pooled = []
    for label, calls, names in POOLED:
        parts = [by_name.get(n) for n in names]
        if any(p is None or p.get("missing") for p in parts):
            pooled.append({"label": label, "calls": calls, "rows": list(names), "missing": True})
            continue
        k, n = sum(p["successes"] for p in parts), sum(p["episodes"] for p in parts)
        lo, hi = wilson_interval(k, n)
        entry = {"label": label, "calls": calls, "rows": list(names), "successes": k, "episodes": n,
                 "overall": 100 * k / n, "ci95": [100 * lo, 100 * hi],
                 "both_held": sum(p["both_held"] * p["episodes"] for p in parts) / n}
        for key in ("reach_order", "grasp_order"):
            if all(key in p for p in parts):
                entry[key] = {m: sum(p[key].get(m, 0) for p in parts) for m in ("A", "B", "mixed", "neither")}
        pooled.append(entry)
    ft = first_target_numbers(a.evals)
    if a.keep and a.keep.is_file():
        ft = {**json.loads(a.keep.read_text()).get("first_targets", {}), **ft}
    table = {"rows": rows, "pooled": pooled, "first_targets": ft, "heads": {k: {"label": v[0], "train": v[1]} for k, v in HEADS.items()},
             "generators": GEN,
             "commands": {"predictor": "python -m bikc_lite train --task insertion --policy bikc --predictor-only --from GEN "
                                       "--demos data/demos/insertion_order_both --out DIR [HEAD's --set]",
                          "eval": "python -m bikc_lite eval --task insertion --checkpoint DIR --episodes 50 --seed 1000|5000 "
                                  "[--sampling-steps 2] [--keypose-sampling mode] --json FILE",
                          "first_targets": "python -m bikc_lite diagnose --task insertion --checkpoint DIR "
                                           "--first-targets 2000:50 --target-samples 20 --json FILE"}}
    if a.out:
        a.out.write_text(json.dumps(table, indent=1) + "\n")
    if a.markdown:
        print(markdown(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
