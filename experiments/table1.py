"""The paper's Table 1 analogue: NAF vs DDPG per task, from `jaxnaf-sweep` run directories.

Each task's sweep (`--algo naf,ddpg`, a small lr x noise grid, several seeds; one
compiled program per algorithm) is run by the command in its `sweep.json`, e.g.

    jaxnaf-sweep --env peg --algo naf,ddpg --seeds 3 --lr 1e-4,1e-3 --noise 0.1,0.3 \
        --episodes 300 --eval-every 5 --run-dir experiments/results/table1/peg

Per task and algorithm this takes the setting with the best mean (over seeds) best test
return, as the paper picks the best of its grid per domain, and reports that setting's
best test return and episodes to within 5% of it (mean ± 95% CI over seeds), beside the
random agent (`experiments/random_baseline.py`) and the paper's numbers. Writes
results.md and curves.png (test return of each algorithm's chosen setting: mean over
seeds, 95% CI band) into --out.

    python experiments/table1.py --out experiments/results/table1
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys

# Table 1 of the paper: random agent, DDPG (best, episodes to within 5%), NAF (same).
PAPER = {
    "cartpole_swingup": ("Cartpole", -2.1, (-0.601, 420), (-0.604, 190)),
    "reacher3": ("Reacher", -2.3, (-0.509, 1370), (-0.331, 1260)),
    "peg": ("Peg", -11, (-0.950, 690), (-0.438, 130)),
    "gripper": ("Gripper", -29, (1.03, 2420), (1.81, 1920)),
    "gripper_mobile": ("GripperM", -90, (-20.2, 1350), (-12.4, 730)),
    "canada2d": ("Canada2d", -12, (-4.64, 1040), (-4.21, 900)),
    "halfcheetah": ("Cheetah", -0.3, (8.23, 1590), (7.91, 2390)),
    "swimmer6": ("Swimmer6", -325, (-174, 220), (-172, 190)),
    "ant": ("Ant", -4.8, (-2.54, 2450), (-2.58, 1350)),
    "walker2d": ("Walker2d", 0.3, (2.96, 850), (1.85, 1530)),
}


def load(task_dir):
  """(sweep.json, results rows, eval rows) of one task's sweep run directory."""
  meta = json.load(open(os.path.join(task_dir, "sweep.json")))
  results = list(csv.DictReader(open(os.path.join(task_dir, "results.csv"))))
  evals = list(csv.DictReader(open(os.path.join(task_dir, "evals.csv"))))
  return meta, results, evals


def best_per_algo(meta, results) -> dict:
  """{algo: results row of its best setting} (rows come best first)."""
  algo_of = {p["program"]: p["config"]["algo"] for p in meta["programs"]}
  out = {}
  for r in results:
    out.setdefault(algo_of[int(r["program"])], r)
  return out


def curve(evals, row):
  """(episodes [K], test returns [K, seeds]) of one (program, setting)."""
  import numpy as np

  sel = [e for e in evals if (e["program"], e["setting"]) == (row["program"], row["setting"])]
  eps = sorted({float(e["episodes"]) for e in sel})
  y = np.array([[float(e["test_return"]) for e in sel if float(e["episodes"]) == x]
                for x in eps])
  return np.asarray(eps), y


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", default="experiments/results/table1",
                 help="directory holding one sweep run directory per task")
  p.add_argument("--random", default="experiments/results/random_baseline.json")
  args = p.parse_args(argv)

  tasks = [t for t in PAPER if os.path.exists(os.path.join(args.out, t, "results.csv"))]
  if not tasks:
    raise SystemExit(f"table1: no task sweeps (DIR/TASK/results.csv) under {args.out}")
  random = {}
  if os.path.exists(args.random):
    for r in json.load(open(args.random)).get("results", []):
      random[r["env"]] = r
  lines = ["# NAF vs DDPG (the paper's Table 1 layout)", "",
           "Per task and algorithm, the grid setting with the best mean best-test-return; "
           "best test return and episodes to within 5% of it, mean ± 95% CI over seeds. "
           "Ours and the paper's rewards are on different scales (other task definitions), "
           "so compare the pattern, not the numbers.", "",
           "| task | episodes (ours; paper's budget) | random (ours) | DDPG best | DDPG episodes "
           "| DDPG setting | NAF best | NAF episodes | NAF setting | winner | paper: random, "
           "DDPG best (eps), NAF best (eps), winner |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
  commands = []
  for t in tasks:
    meta, results, evals = load(os.path.join(args.out, t))
    best = best_per_algo(meta, results)
    name, p_rand, p_ddpg, p_naf = PAPER[t]

    def cell(r):
      b, bh = float(r["best_test_return_mean"]), float(r["best_test_return_ci95"] or "nan")
      e, eh = float(r["episodes_to_5pct_mean"]), float(r["episodes_to_5pct_ci95"] or "nan")
      return (f"{b:.3g} ± {bh:.2g}", f"{e:.0f} ± {eh:.0f}",
              f"lr {float(r['lr']):g}, noise {float(r['noise_scale']):g}")

    d, n = best.get("ddpg"), best.get("naf")
    dc, nc = (cell(d) if d else ("-",) * 3), (cell(n) if n else ("-",) * 3)
    winner = "-"
    if d and n:
      gap = float(n["best_test_return_mean"]) - float(d["best_test_return_mean"])
      tie = abs(gap) <= 0.05 * max(abs(float(d["best_test_return_mean"])), 1e-9)
      winner = "tie (within 5%)" if tie else ("NAF" if gap > 0 else "DDPG")
    p_win = "NAF" if p_naf[0] > p_ddpg[0] else "DDPG"
    rnd = random.get(t)
    rnd = f"{rnd['mean']:.3g}" if rnd else "-"
    lines.append(f"| {t} | {meta['episodes']} | {rnd} | {dc[0]} | {dc[1]} | {dc[2]} | {nc[0]} | "
                 f"{nc[1]} | {nc[2]} | {winner} | {name}: {p_rand}, {p_ddpg[0]} ({p_ddpg[1]}), "
                 f"{p_naf[0]} ({p_naf[1]}), {p_win} |")
    commands.append(f"- {t}: `{meta['command']}`")
  lines += ["", "Seeds per setting and the grid are in each task's `sweep.json`; per-member "
            "curves in `evals.csv`, per-setting tables in `results.md`.", "",
            "Commands (one per row):", "", *commands,
            "", f"Table: `python experiments/table1.py --out {args.out}`"]
  with open(os.path.join(args.out, "results.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
  print("\n".join(lines))

  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  cols = min(3, len(tasks))
  rows = -(-len(tasks) // cols)
  fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
  for ax, t in zip(axes.flat, tasks):
    meta, results, evals = load(os.path.join(args.out, t))
    for i, (algo, r) in enumerate(sorted(best_per_algo(meta, results).items())):
      eps, y = curve(evals, r)
      mean = y.mean(1)
      half = (1.96 * y.std(1, ddof=1) / np.sqrt(y.shape[1]) if y.shape[1] > 1
              else np.zeros_like(mean))
      ax.plot(eps, mean, color=f"C{i}", label=f"{algo.upper()} ({y.shape[1]} seeds)")
      ax.fill_between(eps, mean - half, mean + half, color=f"C{i}", alpha=0.2)
    ax.set_title(t)
    ax.set_xlabel("episode")
    ax.set_ylabel("test return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
  for ax in list(axes.flat)[len(tasks):]:
    ax.axis("off")
  fig.tight_layout()
  fig.savefig(os.path.join(args.out, "curves.png"), dpi=100)
  print(f"wrote {os.path.join(args.out, 'results.md')} and curves.png")
  return 0


if __name__ == "__main__":
  sys.exit(main())
