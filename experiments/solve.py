"""Train several (algo, seed) runs of one task with `jaxnaf-train` and tabulate them.

Runs go in parallel, one process per core (each pins itself to the idlest core), and
every run keeps its own run directory under --out. Writes, into --out:
  results.md    best test return, episodes to within 5% of it, final test return,
                wall time and env-steps/s per run, with mean over seeds per algo
  results.csv   the same rows
  curves.png    test return vs episode, mean over seeds with min-max band, per algo

    python experiments/solve.py --env inverted_pendulum --algos naf,ddpg --seeds 0,1,2 \
        --episodes 40 --out experiments/results/inverted_pendulum
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True)
  p.add_argument("--algos", default="naf,ddpg")
  p.add_argument("--seeds", default="0,1,2")
  p.add_argument("--episodes", type=int, default=40,
                 help="each run's length in blocks of T env steps (passed to jaxnaf-train as "
                      "--env-steps: where episodes end early, --episodes counts episodes)")
  p.add_argument("--parallel", type=int, default=os.cpu_count() or 1)
  p.add_argument("--out", required=True)
  p.add_argument("extra", nargs="*", help="more jaxnaf-train options, after --")
  args = p.parse_args(argv)
  from jaxnaf.infra.report import write_csv

  from jaxnaf.envs.catalog import CATALOG

  horizon = int(args.extra[args.extra.index("--horizon") + 1]) if "--horizon" in args.extra \
      else CATALOG[args.env][2]
  os.makedirs(args.out, exist_ok=True)
  jobs = [(a, int(s)) for a in args.algos.split(",") for s in args.seeds.split(",")]
  running, done = [], []
  while jobs or running:
    while jobs and len(running) < args.parallel:
      algo, seed = jobs.pop(0)
      run_dir = os.path.join(args.out, f"{algo}-seed{seed}")
      cmd = [sys.executable, "-m", "jaxnaf.cli.train", "--env", args.env, "--algo", algo,
             "--seed", str(seed), "--env-steps", str(args.episodes * horizon),
             "--run-dir", run_dir,
             "--quiet"] + args.extra
      log = open(os.path.join(args.out, f"{algo}-seed{seed}.log"), "w")
      running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT),
                      algo, seed, run_dir))
      time.sleep(1.0)  # let it pin itself before the next picks the idlest core
    for item in list(running):
      if item[0].poll() is not None:
        running.remove(item)
        if item[0].returncode:
          print(f"{item[1]} seed {item[2]} failed: see {item[3]}.log", file=sys.stderr)
          return 1
        done.append(item[1:])
        print(f"finished {item[1]} seed {item[2]}", flush=True)
    time.sleep(2.0)

  rows = []
  for algo, seed, run_dir in sorted(done):
    s = json.load(open(os.path.join(run_dir, "summary.json")))
    rows.append({"algo": algo, "seed": seed, "best_test_return": s["best_test_return"],
                 "episodes_to_within_5pct": s["episodes_to_within_5pct_of_best"],
                 "final_test_return": s["final_test_return"], "episodes": s["episodes"],
                 "env_steps": s["env_steps"], "wall_s": s["wall_s"],
                 "env_steps_per_s": s["env_steps_per_s"]})
  write_csv(os.path.join(args.out, "results.csv"), rows)
  write_markdown(args, rows)
  plot(args, sorted(done))
  print(open(os.path.join(args.out, "results.md")).read())
  return 0


def write_markdown(args, rows) -> None:
  import numpy as np

  from jaxnaf.infra.report import markdown_table

  table = [[r["algo"], r["seed"], f"{r['best_test_return']:.1f}",
            f"{r['episodes_to_within_5pct']:.0f}", f"{r['final_test_return']:.1f}",
            f"{r['env_steps']:.0f}", f"{r['wall_s']:.0f}", f"{r['env_steps_per_s']:.0f}"]
           for r in rows]
  for algo in args.algos.split(","):
    sel = [r for r in rows if r["algo"] == algo]
    mean = lambda k, fmt, sel=sel: format(np.mean([r[k] for r in sel]), fmt)  # noqa: E731
    table.append([f"**{algo} mean**", "", mean("best_test_return", ".1f"),
                  mean("episodes_to_within_5pct", ".0f"), mean("final_test_return", ".1f"),
                  "", mean("wall_s", ".0f"), mean("env_steps_per_s", ".0f")])
  lines = [f"# {args.env}: {', '.join(args.algos.split(','))}, seeds {args.seeds}, "
           f"{args.episodes} x T env steps each", "",
           *markdown_table(["algo", "seed", "best test return", "episodes to within 5%",
                            "final test return", "env steps", "wall s", "env-steps/s"], table)]
  with open(os.path.join(args.out, "results.md"), "w") as f:
    f.write("\n".join(lines) + "\n")


def plot(args, done) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  fig, ax = plt.subplots(figsize=(6, 4))
  for i, algo in enumerate(args.algos.split(",")):
    curves = []
    for a, _, run_dir in done:
      if a != algo:
        continue
      rows = [r for r in csv.DictReader(open(os.path.join(run_dir, "metrics.csv")))
              if r["test_return"] not in ("", "nan")]
      curves.append([(float(r["env_steps"]), float(r["test_return"])) for r in rows])
    n = min(len(c) for c in curves)
    x = np.array([c[0] for c in curves[0][:n]])
    y = np.array([[v for _, v in c[:n]] for c in curves])
    ax.plot(x, y.mean(0), color=f"C{i}", label=f"{algo} (mean of {len(curves)})")
    ax.fill_between(x, y.min(0), y.max(0), color=f"C{i}", alpha=0.2)
  ax.set_xlabel("env steps")
  ax.set_ylabel("test return (deterministic policy)")
  ax.set_title(args.env)
  ax.grid(alpha=0.3)
  ax.legend()
  fig.tight_layout()
  fig.savefig(os.path.join(args.out, "curves.png"), dpi=110)
  plt.close(fig)


if __name__ == "__main__":
  sys.exit(main())
