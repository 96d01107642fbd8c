"""The paper's Table 1 analogue: NAF vs DDPG per task, from `jaxnaf-sweep` run directories.

Each task's sweeps (per algorithm, a small lr x noise grid times several seeds, one
compiled program each) run by the commands in their `sweep.json`, into --out/TASK-ALGO
(or one --out/TASK with `--algo naf,ddpg`), e.g.

    jaxnaf-sweep --env peg --algo naf --seeds 3 --lr 1e-4,1e-3 --noise 0.1,0.3 \
        --episodes 200 --eval-every 5 --run-dir experiments/results/table1/peg-naf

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


def who_wins(ddpg: float, naf: float) -> str:
  """The higher best return, or a tie where they are within 5% of each other."""
  if abs(naf - ddpg) <= 0.05 * max(abs(ddpg), abs(naf), 1e-9):
    return "tie (within 5%)"
  return "NAF" if naf > ddpg else "DDPG"


def task_dirs(out, task) -> list[str]:
  """The sweep run directories of `task` under out: TASK, or TASK-SUFFIX (one per
  algorithm when they ran as separate sweeps)."""
  if not os.path.isdir(out):
    return []
  return sorted(os.path.join(out, d) for d in os.listdir(out)
                if (d == task or d.startswith(task + "-"))
                and os.path.exists(os.path.join(out, d, "results.csv")))


def load(dirs):
  """{algo: (results row of its best setting, that sweep's eval rows, sweep.json)} over
  the task's sweeps (results.csv rows come best first)."""
  out = {}
  for d in dirs:
    meta = json.load(open(os.path.join(d, "sweep.json")))
    algo_of = {p["program"]: p["config"]["algo"] for p in meta["programs"]}
    results = list(csv.DictReader(open(os.path.join(d, "results.csv"))))
    evals = list(csv.DictReader(open(os.path.join(d, "evals.csv"))))
    for r in results:
      algo = algo_of[int(r["program"])]
      if algo not in out or (float(r["best_test_return_mean"])
                             > float(out[algo][0]["best_test_return_mean"])):
        out[algo] = (r, evals, meta)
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

  tasks = [t for t in PAPER if task_dirs(args.out, t)]
  if not tasks:
    raise SystemExit(f"table1: no task sweeps (DIR/TASK[-SUFFIX]/results.csv) under {args.out}")
  random = {}
  if os.path.exists(args.random):
    for r in json.load(open(args.random)).get("results", []):
      random[r["env"]] = r
  lines = ["# NAF vs DDPG (the paper's Table 1 layout)", "",
           "Per task and algorithm, the grid setting with the best mean best-test-return; "
           "best test return and episodes to within 5% of it, mean ± 95% CI over seeds. "
           "Ours and the paper's rewards are on different scales (other task definitions), "
           "so compare the pattern, not the numbers.", "",
           "| task | episodes | random | DDPG best | DDPG episodes "
           "| DDPG setting | NAF best | NAF episodes | NAF setting | winner | paper: random, "
           "DDPG best (eps), NAF best (eps), winner |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
  commands = []
  for t in tasks:
    best = load(task_dirs(args.out, t))
    name, p_rand, p_ddpg, p_naf = PAPER[t]

    def cell(r):
      b, bh = float(r["best_test_return_mean"]), float(r["best_test_return_ci95"] or "nan")
      e, eh = float(r["episodes_to_5pct_mean"]), float(r["episodes_to_5pct_ci95"] or "nan")
      return (f"{b:.3g} ± {bh:.2g}", f"{e:.0f} ± {eh:.0f}",
              f"lr {float(r['lr']):g}, noise {float(r['noise_scale']):g}")

    d, n = (best[a][0] if a in best else None for a in ("ddpg", "naf"))
    dc, nc = (cell(d) if d else ("-",) * 3), (cell(n) if n else ("-",) * 3)
    winner = "-"
    if d and n:
      winner = who_wins(float(d["best_test_return_mean"]), float(n["best_test_return_mean"]))
    p_win = who_wins(p_ddpg[0], p_naf[0])
    rnd = random.get(t)
    rnd = f"{rnd['mean']:.3g}" if rnd else "-"
    episodes = "/".join(sorted({str(b[2]["episodes"]) for b in best.values()}))
    lines.append(f"| {t} | {episodes} | {rnd} | {dc[0]} | {dc[1]} | {dc[2]} | {nc[0]} | "
                 f"{nc[1]} | {nc[2]} | {winner} | {name}: {p_rand}, {p_ddpg[0]} ({p_ddpg[1]}), "
                 f"{p_naf[0]} ({p_naf[1]}), {p_win} |")
    commands += [f"- {t}, {a}: `{b[2]['command']}`" for a, b in sorted(best.items())]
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
    for i, (algo, (r, evals, _)) in enumerate(sorted(load(task_dirs(args.out, t)).items())):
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
