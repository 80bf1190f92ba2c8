"""The score table of trained agents: evaluate run folders of `micropump train` (SB3 or RLlib)
on the same seeded episodes, group the seeds of one setting, and print a markdown table (mean
and spread over seeds of the return and of its ratio to the paper's drive and to a CMA-ES
drive), with the training steps and wall time; the per-run evaluations and the table go to a
JSON file.

    python examples/rl_score_table.py RUN [RUN ...] --out results/studies/rl_scores.json \
        [--drive CASE=BEST.json ...] [--drive ENV_ID=BEST.json] [--episodes 3] [--seed 123]

An evaluation already in RUN_evaluation.json (beside the folder; written by this script or by
`micropump evaluate RUN --json > RUN_evaluation.json`) with the same episodes, and newer than
the run's model, is reused.
"""

import argparse
import json
import os

import numpy as np

from agents.rl import evaluate
from agents.rllib import evaluate_rllib, is_rllib_folder, read_meta
from solvers.io import write_json_atomic


def _meta(run: str) -> dict:
    if is_rllib_folder(run):
        return read_meta(run)
    with open(os.path.join(run, "meta.json")) as f:
        return json.load(f)


def setting(meta: dict) -> tuple[str, str, str]:
    """(env id, case, agent label) of a run."""
    kw = meta.get("env_kwargs", {})
    case = str(kw.get("case", "II")) if meta["env_id"].startswith("Peristaltic") else "-"
    label = meta["algo"].upper()
    hp = meta.get("hyperparams") or {}
    sde = bool((hp.get("algo_kwargs") or {}).get("use_sde"))
    if meta.get("backend") == "rllib":
        label += " (RLlib)"
    elif hp and hp.get("normalize") is None:
        label += " (no VecNormalize)"
    if meta["algo"] == "sac" and not sde:  # the project's SAC file explores with gSDE
        label += " (no gSDE)"
    elif meta["algo"] == "ppo" and sde:  # the RLlib mapping refuses use_sde
        std0 = (hp.get("policy_kwargs") or {}).get("log_std_init")
        label += " (gSDE)" if std0 is None else f" (gSDE, log_std_init {std0:g})"
    if meta.get("residual"):
        label += " residual on the CMA-ES drive"
    if kw.get("randomize"):
        label += ", randomized"
    return meta["env_id"], case, label


def evaluation(run: str, episodes: int, seed: int, drive: str | None) -> dict:
    path = run.rstrip("/") + "_evaluation.json"
    model = os.path.join(run, "checkpoint" if is_rllib_folder(run) else "model.zip")
    if os.path.isfile(path) and os.path.getmtime(path) >= os.path.getmtime(model):
        with open(path) as f:
            res = json.load(f)
        if res.get("episodes") == episodes and res.get("seeds", [None])[0] == seed and (
                drive is None or res.get("cmaes_drive") == drive):
            return res
    fn = evaluate_rllib if is_rllib_folder(run) else evaluate
    res = fn(run, episodes, seed=seed, drive=drive)
    write_json_atomic(path, res)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True, help="JSON file of the evaluations and the table")
    ap.add_argument("--drive", action="append", default=[], metavar="CASE=BEST.json",
                    help="the CMA-ES drive to compare with on a peristaltic case, or "
                    "ENV_ID=BEST.json on an env (repeatable)")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()
    drives = dict(d.split("=", 1) for d in args.drive)
    groups: dict = {}
    for run in args.runs:
        meta = _meta(run)
        done = int(meta.get("steps_done") or 0)
        # one row per budget: a finished run's target (RLlib may overshoot it by part of an
        # iteration), else the steps it got to
        key = (*setting(meta), int(meta["steps"]) if done >= int(meta["steps"]) else done)
        # a peristaltic case's drive, else the env's (the gear has no cases)
        res = evaluation(run, args.episodes, args.seed, drives.get(key[1], drives.get(key[0])))
        groups.setdefault(key, []).append({"run": run, "seed": meta["seed"],
                                           "steps": key[3], "steps_done": done,
                                           "wall_s": meta.get("wall_s"), **res})
    rows = []
    print("| env, case | agent | seeds | training steps | wall time (min) | return | "
          "over the paper's drive | over the CMA-ES drive |")
    print("|---|---|---|---|---|---|---|---|")
    shown = set()
    for (env_id, case, label, _), runs in sorted(groups.items()):
        if (env_id, case) not in shown:  # the open-loop references on these episodes
            shown.add((env_id, case))
            first = runs[0]
            print(f"| {env_id}, {case} | the paper's drive | - | - | - | "
                  f"{first['baseline_return']:.3f} | 1 | - |")
            if first.get("cmaes_return"):
                c = first["cmaes_return"]
                with open(first["cmaes_drive"]) as f:
                    n_eval = json.load(f).get("evaluations", "?")
                print(f"| {env_id}, {case} | CMA-ES drive, open loop ({first['cmaes_drive']}) "
                      f"| - | {n_eval} evaluations | - | {c:.3f} | "
                      f"**{c / first['baseline_return']:.2f}** | 1 |")
        ret = np.array([r["mean_return"] for r in runs])
        ob = np.array([r["over_baseline"] for r in runs])
        oc = np.array([r.get("over_cmaes") or np.nan for r in runs])
        wall = np.array([r["wall_s"] or np.nan for r in runs]) / 60
        row = {"env_id": env_id, "case": case, "agent": label,
               "seeds": [r["seed"] for r in runs], "steps": runs[0]["steps"],
               "wall_min_mean": float(np.nanmean(wall)),
               "return_mean": float(ret.mean()), "return_std_over_seeds": float(ret.std()),
               "over_baseline_mean": float(ob.mean()), "over_baseline_std": float(ob.std()),
               "over_cmaes_mean": float(np.nanmean(oc)) if np.isfinite(oc).any() else None,
               "baseline_return": runs[0]["baseline_return"],
               "cmaes_return": runs[0].get("cmaes_return")}
        rows.append(row)
        oc_txt = (f"{row['over_cmaes_mean']:.2f}" if row["over_cmaes_mean"] is not None
                  else "-")
        print(f"| {env_id}, {case} | {label} | {len(runs)} | {row['steps']} | "
              f"{row['wall_min_mean']:.1f} | {ret.mean():.3f} +- {ret.std():.3f} | "
              f"**{ob.mean():.2f}** +- {ob.std():.2f} | {oc_txt} |")
    write_json_atomic(args.out, {"episodes": args.episodes, "seed": args.seed,
                                 "command": "python examples/rl_score_table.py " + " ".join(
                                     args.runs + [f"--drive {d}" for d in args.drive]
                                     + ["--out", args.out]),
                                 "rows": rows,
                                 "runs": [r for g in groups.values() for r in g]})


if __name__ == "__main__":
    main()
