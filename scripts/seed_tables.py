#!/usr/bin/env python3
"""The three-seed tables of docs/results.md from what scripts/results.sh and
scripts/seeds.sh wrote: one row per task and seed, then the mean (min-max)
over the seeds, then tune's closed-loop row for the settings it wrote against
what `kubm eval` measured with them.

    scripts/seed_tables.py RESULTS SEEDS [SEED...]   (default SEEDS: 1 2)
    TASKS=relocate,reorient scripts/seed_tables.py ...  (some tasks only)

Seed 0 is RESULTS (scripts/results.sh); seed s is SEEDS/s<s>
(scripts/seeds.sh RESULTS SEEDS s). Standard library only.
"""

import csv
import json
import sys
import os
import tomllib
from pathlib import Path

TASKS = os.environ.get("TASKS", "relocate,reorient,open").split(",")


def fail(msg):
    sys.exit(f"seed_tables: {msg}")


def read_json(path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        fail(f"{path}: {e}")


def read_scores(path):
    try:
        with path.open() as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        fail(f"{path}: {e}")
    return {(r["task"], r["scenario"], r["policy"]): r for r in rows}


def number(row, field):
    v = row[field]
    return None if v in ("", "-") else float(v)


def rule_kept(cfg):
    """The settings of a monitor.toml, in the words of the tables."""
    rule = cfg.get("rule", {})
    parts = [f"{rule.get('threshold', float('nan')):.1f} px", f"debounce {rule.get('debounce', 1)}"]
    if cfg.get("threshold_shape"):
        parts.append("shaped")
    if not cfg.get("replan", True):
        parts.append("monitor only")
        return ", ".join(parts)
    if cfg.get("replan_from_start", False):
        parts.append("regrasp")
    every = cfg.get("replan_every_steps", 0)
    if every:
        parts.append(f"every {every} steps")
    splice = cfg.get("splice", {})
    blend = splice.get("blend_steps")
    if blend is not None:
        shape = splice.get("blend", "")
        parts.append(f"blend {blend}" + (" min-jerk" if shape == "min-jerk" else ""))
    return ", ".join(parts)


def tune_row(path, cfg):
    """The row of tune's closed_loop.csv for the settings it wrote to monitor.toml."""
    try:
        with path.open() as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        fail(f"{path}: {e}")
    rule, splice = cfg.get("rule", {}), cfg.get("splice", {})
    replan = bool(cfg.get("replan", True))
    for r in rows:
        if (abs(float(r["threshold"]) - rule.get("threshold", float("nan"))) < 1e-9
                and int(r["debounce"]) == rule.get("debounce", 1)
                and bool(int(r["shaped"])) == bool(cfg.get("threshold_shape"))
                and bool(int(r["replan"])) == replan
                and int(r["replan_every_steps"]) == cfg.get("replan_every_steps", 0)
                and bool(int(r["replan_from_start"])) == bool(cfg.get("replan_from_start", False))
                and (not replan or r["blend_steps"] == str(splice.get("blend_steps", "")))):
            return r
    fail(f"{path}: no row for the settings in monitor.toml")


def seed_rows(seed, results, seeds_dir):
    if seed == 0:
        base, models = results, results / "models"
        tune = results / "tune"
        ol = lambda task: results / "open_loop" / task / "kubm"
        ol_kodex = lambda task: results / "open_loop" / task / "kodex"
    else:
        base = seeds_dir / f"s{seed}"
        models = base / "models"
        tune = base / "tune"
        ol = lambda task: base / "open_loop" / task
        ol_kodex = lambda task: base / "open_loop_kodex" / task
    scores = read_scores(base / "eval" / "scores.csv")
    rows = []
    for task in TASKS:
        meta = read_json(models / task / "kubm" / "model.json")
        sel = meta.get("koopman_selection")
        kept = "trained"
        if sel and sel.get("kept_ridge") is not None:
            kept = f"LS {sel['kept_ridge']:g}"
        rep = read_json(ol(task) / "report.json")
        kodex = read_json(ol_kodex(task) / "report.json")

        def score(scenario, policy, field="success_rate"):
            row = scores.get((task, scenario, policy))
            if row is None:
                fail(f"{base / 'eval' / 'scores.csv'}: no row {task}, {scenario}, {policy}")
            return number(row, field)

        def best_reactive(scenario):
            cands = [(float(r["success_rate"]), p) for (t, s, p), r in scores.items()
                     if t == task and s == scenario and p.startswith("reactive")]
            return max(cands)[0] if cands else None

        try:
            cfg = tomllib.loads((models / task / "monitor.toml").read_text())
        except (OSError, ValueError) as e:
            fail(f"{models / task / 'monitor.toml'}: {e}")
        tuned = tune_row(tune / task / "closed_loop.csv", cfg)
        rows.append({
            "task": task,
            "seed": seed,
            "kept": kept,
            "ae_px": rep["mean_point_rmse_px"][0],
            "action_rmse": rep["mean_action_rmse"],
            "px50": rep["mean_point_rmse_px"][5],
            "px100": rep["mean_point_rmse_px"][-1],
            "radius": rep["spectral_radius"],
            "kodex_action_rmse": kodex["mean_action_rmse"],
            "kodex_px100": kodex["mean_point_rmse_px"][-1],
            "nom_open": score("nominal", "kubm open loop"),
            "nom_replan": score("nominal", "kubm + replan"),
            "pert_open": score("perturb", "kubm open loop"),
            "pert_replan": score("perturb", "kubm + replan"),
            "rule": rule_kept(cfg),
            "trigger_ratio": score("perturb", "kubm + replan", "trigger_ratio"),
            "false": score("nominal", "kubm + replan", "false_triggers_per_episode"),
            "jerk_nom": score("nominal", "kubm + replan", "jerk_arm"),
            "jerk_pert": score("perturb", "kubm + replan", "jerk_arm"),
            "jerk_open_nom": score("nominal", "kubm open loop", "jerk_arm"),
            "jerk_open_pert": score("perturb", "kubm open loop", "jerk_arm"),
            "kodex_nom": score("nominal", "kodex open loop"),
            "kodex_pert": score("perturb", "kodex open loop"),
            "react_nom": best_reactive("nominal"),
            "react_pert": best_reactive("perturb"),
            "tune_ratio": float(tuned["trigger_ratio"]),
            "tune_false": float(tuned["false_triggers_per_episode"]),
            "tune_nom": float(tuned["nominal_success"]),
            "tune_pert": float(tuned["perturbed_success"]),
        })
    return rows


def pct(x):
    return f"{100 * x:.0f} %"


def mean_range(values, fmt, scale=1.0):
    vs = [v * scale for v in values]
    return f"{fmt.format(sum(vs) / len(vs))} ({fmt.format(min(vs))}-{fmt.format(max(vs))})"


def main():
    if len(sys.argv) < 3:
        fail("usage: scripts/seed_tables.py RESULTS SEEDS [SEED...]")
    results, seeds_dir = Path(sys.argv[1]), Path(sys.argv[2])
    seeds = [0] + [int(s) for s in (sys.argv[3:] or ["1", "2"])]
    rows = [r for s in seeds for r in seed_rows(s, results, seeds_dir)]
    print("| task | seed | K kept | AE px (test frame 0) | action RMSE | point RMSE 50 / 100 % (px) "
          "| spectral radius | KODex action RMSE, point RMSE 100 % (px) | nominal open loop / + replan "
          "| perturbed open loop / + replan | rule kept | trigger ratio, false triggers / nominal ep "
          "| arm jerk nominal / perturbed + replan (open loop) | best reactive nominal / perturbed |")
    print("|" + "---|" * 14)
    for r in sorted(rows, key=lambda r: (r["seed"], TASKS.index(r["task"]))):
        print(f"| {r['task']} | {r['seed']} | {r['kept']} | {r['ae_px']:.2f} | {r['action_rmse']:.3f} "
              f"| {r['px50']:.1f} / {r['px100']:.1f} | {r['radius']:.4f} "
              f"| {r['kodex_action_rmse']:.3g}, {r['kodex_px100']:.3g} "
              f"| {pct(r['nom_open'])} / {pct(r['nom_replan'])} | {pct(r['pert_open'])} / {pct(r['pert_replan'])} "
              f"| {r['rule']} | {pct(r['trigger_ratio'])}, {r['false']:.2f} "
              f"| {r['jerk_nom']:.1f} / {r['jerk_pert']:.1f} ({r['jerk_open_nom']:.1f}) "
              f"| {pct(r['react_nom'])} / {pct(r['react_pert'])} |")
    print()
    print("| task | seeds | point RMSE at 100 % (px) | action RMSE | nominal success open loop / + replan "
          "| perturbed success open loop / + replan | trigger ratio | false triggers / nominal ep "
          "| arm jerk + replan / open loop, nominal / after a move | KODex nominal / perturbed "
          "| best reactive nominal / perturbed |")
    print("|" + "---|" * 11)
    for task in TASKS:
        t = [r for r in rows if r["task"] == task]
        col = lambda k: [r[k] for r in t]
        ratio = lambda a, b: [r[a] / r[b] if r[b] else float("nan") for r in t]
        print(f"| {task} | {len(t)} | {mean_range(col('px100'), '{:.1f}')} "
              f"| {mean_range(col('action_rmse'), '{:.3f}')} "
              f"| {mean_range(col('nom_open'), '{:.0f}', 100)} / {mean_range(col('nom_replan'), '{:.0f}', 100)} % "
              f"| {mean_range(col('pert_open'), '{:.0f}', 100)} / {mean_range(col('pert_replan'), '{:.0f}', 100)} % "
              f"| {mean_range(col('trigger_ratio'), '{:.0f}', 100)} % | {mean_range(col('false'), '{:.2f}')} "
              f"| {mean_range(ratio('jerk_nom', 'jerk_open_nom'), '{:.1f}')} / "
              f"{mean_range(ratio('jerk_pert', 'jerk_open_pert'), '{:.1f}')}x "
              f"| {mean_range(col('kodex_nom'), '{:.0f}', 100)} / {mean_range(col('kodex_pert'), '{:.0f}', 100)} % "
              f"| {mean_range(col('react_nom'), '{:.0f}', 100)} / {mean_range(col('react_pert'), '{:.0f}', 100)} % |")

    print()
    print("| task | seed | rule kept | tune: trigger ratio / false triggers / success nominal, perturbed "
          "| eval | false triggers, difference | trigger ratio, difference (points) |")
    print("|" + "---|" * 7)
    for r in sorted(rows, key=lambda r: (TASKS.index(r["task"]), r["seed"])):
        print(f"| {r['task']} | {r['seed']} | {r['rule']} "
              f"| {pct(r['tune_ratio'])} / {r['tune_false']:.2f} / {pct(r['tune_nom'])}, {pct(r['tune_pert'])} "
              f"| {pct(r['trigger_ratio'])} / {r['false']:.2f} / {pct(r['nom_replan'])}, {pct(r['pert_replan'])} "
              f"| {r['false'] - r['tune_false']:+.2f} | {100 * (r['trigger_ratio'] - r['tune_ratio']):+.0f} |")


if __name__ == "__main__":
    main()
