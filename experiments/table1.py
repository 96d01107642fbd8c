"""The paper's Table 1 analogue: NAF vs DDPG per task, from `jaxnaf-sweep` run directories.

Each task's sweeps (per algorithm, a small lr x noise grid times several seeds, one
compiled program each) run by the commands in their `sweep.json`, into --out/TASK-ALGO
(or one --out/TASK with `--algo naf,ddpg`), e.g.

    jaxnaf-sweep --env peg --algo naf --seeds 3 --lr 1e-4,1e-3 --noise 0.1,0.3 \
        --episodes 200 --eval-every 5 --run-dir experiments/results/table1/peg-naf

Per task and algorithm this takes the setting with the best mean (over seeds) best test
return, as the paper picks the best of its grid per domain, and reports that setting's
best test return and episodes to within 5% of it (mean ± 95% CI over seeds), beside the
random agent (`experiments/random_baseline.py`) and the paper's numbers. All of a task's
sweeps are judged on the same env steps: the fewest any of their runs made (sweeps on a
rented GPU stop at `--time-limit`), so on tasks whose episodes end early a run that stays
up longer is not cut at fewer steps for finishing fewer episodes; or on the first
--budget episodes of every run. Writes
results.md and curves.png (test return of each algorithm's chosen setting: mean over
seeds, 95% CI band) into --out.

    python experiments/table1.py --out experiments/results/table1

`--include DIR` fills the tasks --out lacks from other directories (a shorter budget's
sweeps, say), each such row named in the notes with where it came from.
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


def load(dirs, budget: float | None = None):
  """Per algorithm, its best grid setting over the task's sweeps, judged on the env steps
  every run of these sweeps made (the fewest any made, so sweeps cut short by --time-limit
  compare on equal terms), or with `budget` on each run's first `budget` episodes.

  Returns ({algo: best}, span); best holds lr, noise_scale, seeds, best_mean/_ci95
  (best test return), eps_mean/_ci95 (episodes to within 5% of it; each seed's own count),
  curve (episodes [K], the seeds' mean, test returns [K, seeds]) and the sweep's command;
  span: (fewest, most) episodes a run had within the cut, and the cut's env steps (None
  with `budget`).
  """
  import numpy as np

  from jaxnaf.infra.report import aligned_curve, mean_ci, paper_metric

  sweeps = []
  for d in dirs:
    meta = json.load(open(os.path.join(d, "sweep.json")))
    evals = list(csv.DictReader(open(os.path.join(d, "evals.csv"))))
    sweeps.append((meta, evals))
  by = "episodes" if budget is not None else "env_steps"
  runs_of: dict = {}  # (sweep, program, member) -> its [(by, episodes)]
  for i, (_, ev) in enumerate(sweeps):
    for e in ev:
      runs_of.setdefault((i, e["program"], e["member"]), []).append(
          (float(e[by]), float(e["episodes"])))
  cut = min(max(v) for v in runs_of.values())[0]
  cut = cut if budget is None else min(budget, cut)
  eps_in = [max(ep for x, ep in v if x <= cut) for v in runs_of.values()]
  span = (min(eps_in), max(eps_in), None if budget is not None else cut)
  out = {}
  for meta, evals in sweeps:
    algo_of = {p["program"]: p["config"]["algo"] for p in meta["programs"]}
    groups: dict = {}
    for e in evals:
      if float(e[by]) <= cut:
        groups.setdefault((int(e["program"]), int(e["setting"])), []).append(e)
    for (prog, setting), rows in groups.items():
      runs: dict = {}  # seed -> its [(episodes, test return)], in evaluation order
      for r in rows:
        runs.setdefault(int(r["seed"]), []).append((float(r["episodes"]),
                                                    float(r["test_return"])))
      seeds = sorted(runs)
      per_seed = [paper_metric(*zip(*runs[s])) for s in seeds]
      eps, y = aligned_curve([runs[s] for s in seeds])  # [K], [K, seeds]
      b, bh = mean_ci([m[0] for m in per_seed])
      at, ath = mean_ci([m[1] for m in per_seed])
      final = [runs[s][-1][1] for s in seeds]  # each seed's last test within the cut
      algo = algo_of[prog]
      if algo not in out or b > out[algo]["best_mean"]:
        out[algo] = dict(lr=float(rows[0]["lr"]), noise_scale=float(rows[0]["noise_scale"]),
                         seeds=len(seeds), best_mean=b, best_ci95=bh, eps_mean=at,
                         eps_ci95=ath, curve=(np.asarray(eps), y), command=meta["command"],
                         planned=meta["episodes"], per_seed_best=[m[0] for m in per_seed],
                         per_seed_eps=[m[1] for m in per_seed], per_seed_final=final,
                         final_mean=mean_ci(final), throughput=throughput(meta, prog))
  return out, span


def throughput(meta, program) -> dict | None:
  """What the sweep's program achieved, from its sweep.json: aggregate env-steps/s over
  its members, wall seconds of training, members, devices, named by kind where sweep.json
  records the machine ("1 x NVIDIA H200"; None where not recorded)."""
  machine = meta.get("versions", {}).get("machine") or ""
  for p in meta.get("programs", []):
    if p.get("program") == program and "aggregate_env_steps_per_s" in p:
      kind = machine.rpartition("; ")[2] if "; " in machine else f"{p.get('devices')} device(s)"
      return dict(env_steps_per_s=p["aggregate_env_steps_per_s"], wall_s=p.get("wall_s"),
                  members=p.get("members"), devices=p.get("devices"), on=kind,
                  time_limited=bool(p.get("stopped_at_time_limit")))
  return None


def verdict(d, n) -> str:
  """Who has the higher mean best test return, and whether that is resolved: a winner is
  named only where the 95% intervals do not overlap (nan intervals, one seed, never
  overlap-test and are said to be single-seed)."""
  winner = who_wins(d["best_mean"], n["best_mean"])
  if winner.startswith("tie"):
    return winner
  seeds = min(d["seeds"], n["seeds"])
  if seeds < 2:
    return f"{winner} (1 seed: no interval)"
  if abs(d["best_mean"] - n["best_mean"]) < d["best_ci95"] + n["best_ci95"]:
    return f"not resolved at {seeds} seeds ({winner} ahead, CIs overlap)"
  return winner


def per_seed_section(tasks, loaded) -> list[str]:
  """Per task and algorithm (its chosen setting): best and final test return per seed, the
  mean final return (how far runs drift from their bests), episodes to within 5%, and the
  throughput its sweep achieved."""
  from jaxnaf.infra.report import markdown_table

  def nums(xs):
    return ", ".join(f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}" for x in xs)

  lines = ["## Per seed", ""]
  head = ["task, algorithm", "best test return per seed", "final test return per seed",
          "final mean ± 95% CI", "episodes to within 5% per seed", "sweep throughput"]
  rows = []
  for t in tasks:
    for algo, r in sorted(loaded[t][0].items()):
      fm, fh = r["final_mean"]
      tp = r["throughput"]
      speed = "-" if tp is None else (
          f"{tp['env_steps_per_s']:.0f} env-steps/s, {tp['members']} runs on {tp['on']}, "
          f"{tp['wall_s'] / 60:.0f} min"
          + (" (stopped at its time limit)" if tp["time_limited"] else ""))
      rows.append([f"{t}, {algo.upper()}", nums(r["per_seed_best"]),
                   nums(r["per_seed_final"]), f"{fm:.3g} ± {fh:.2g}",
                   ", ".join(f"{e:.0f}" for e in r["per_seed_eps"]), speed])
  return lines + markdown_table(head, rows)


def plot_curves(path, tasks, loaded) -> None:
  """Test return of each algorithm's chosen setting per task: mean over seeds with its 95%
  band, one panel per task."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from jaxnaf.infra.report import curve_band

  cols = min(3, len(tasks))
  rows = -(-len(tasks) // cols)
  fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
  for ax, t in zip(axes.flat, tasks):
    for i, (algo, r) in enumerate(sorted(loaded[t][0].items())):
      eps, y = r["curve"]
      mean, half = curve_band(y)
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
  fig.savefig(path, dpi=100)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", default="experiments/results/table1",
                 help="directory holding one sweep run directory per task")
  p.add_argument("--random", default="experiments/results/random_baseline.json")
  p.add_argument("--budget", type=float, default=None, metavar="EPISODES",
                 help="judge every run on its first EPISODES episodes (default: on the "
                      "fewest env steps any run of a task's sweeps made)")
  p.add_argument("--include", action="append", default=[], metavar="DIR",
                 help="a task with no sweeps under --out is read from the first such DIR "
                      "that has it (repeatable), e.g. a shorter budget's runs; the table "
                      "says which rows came from where")
  args = p.parse_args(argv)
  for d in args.include:
    if not os.path.isdir(d):
      p.error(f"--include: no such directory: {d}")
  from jaxnaf.infra.report import markdown_table

  sources = [args.out, *args.include]
  # task -> the directory its sweeps are read from: the first of sources that has them
  where = {t: next((d for d in sources if task_dirs(d, t)), None) for t in PAPER}
  tasks = [t for t in PAPER if where[t]]
  if not tasks:
    raise SystemExit(f"table1: no task sweeps (DIR/TASK[-SUFFIX]/results.csv) under "
                     f"{', '.join(sources)}")
  random = {}
  if os.path.exists(args.random):
    for r in json.load(open(args.random)).get("results", []):
      random[r["env"]] = r
  lines = ["# NAF vs DDPG (the paper's Table 1 layout)", "",
           "Per task and algorithm, the grid setting with the best mean best-test-return; "
           "best test return and episodes to within 5% of it, mean ± 95% CI over seeds, "
           "every run judged on the same env steps (episodes: the range the runs finished "
           "in them, where episodes end early). "
           "Ours and the paper's rewards are on different scales (other task definitions), "
           "so compare the pattern, not the numbers.", ""]
  head = ["task", "episodes", "random", "DDPG best", "DDPG episodes", "DDPG setting",
          "NAF best", "NAF episodes", "NAF setting", "winner",
          "paper: random, DDPG best (eps), NAF best (eps), winner"]
  commands, loaded, rows = [], {}, []
  for t in tasks:
    best, (lo, hi, _) = loaded[t] = load(task_dirs(where[t], t), args.budget)
    budget = f"{lo:.0f}" if lo == hi else f"{lo:.0f}-{hi:.0f}"  # runs end episodes early
    name, p_rand, p_ddpg, p_naf = PAPER[t]

    def num(x, sig):  # sig significant digits, never in e-notation
      return f"{x:.{sig}g}" if x != x or abs(x) < 10 ** sig else f"{x:.0f}"

    def cell(r):
      return (f"{num(r['best_mean'], 3)} ± {num(r['best_ci95'], 2)}",
              f"{r['eps_mean']:.0f} ± {r['eps_ci95']:.0f}",
              f"lr {r['lr']:g}, noise {r['noise_scale']:g}")

    d, n = best.get("ddpg"), best.get("naf")
    dc, nc = (cell(d) if d else ("-",) * 3), (cell(n) if n else ("-",) * 3)
    winner = verdict(d, n) if d and n else "-"
    paper_budget = max(p_ddpg[1], p_naf[1])  # the slower algorithm's episodes to 5%
    if lo < paper_budget:  # some run had fewer episodes than the paper needed
      budget += f" (paper: {paper_budget})"
    p_win = who_wins(p_ddpg[0], p_naf[0])
    rnd = random.get(t)
    rnd = f"{rnd['mean']:.3g}" if rnd else "-"
    rows.append([t, budget, rnd, *dc, *nc, winner, f"{name}: {p_rand}, {p_ddpg[0]} "
                 f"({p_ddpg[1]}), {p_naf[0]} ({p_naf[1]}), {p_win}"])
    commands += [f"- {t}, {a}: `{b['command']}`" for a, b in sorted(best.items())]
  lines += markdown_table(head, rows)
  lines += ["", "Winner: named only where the two 95% intervals do not overlap; otherwise "
            "the claim is not resolved at that many seeds. Episodes: what the runs ran, and "
            "the paper's episodes to within 5% for the slower algorithm where some run "
            "had fewer."]
  elsewhere = [f"{t} from `{where[t]}`" for t in tasks if where[t] != args.out]
  if elsewhere:
    lines += ["", f"Rows not run into `{args.out}`: {', '.join(elsewhere)}."]
  lines += [""]
  lines += per_seed_section(tasks, loaded)
  lines += ["", "Seeds per setting and the grid are in each task's `sweep.json`; per-member "
            "curves in `evals.csv`, per-setting tables in `results.md`; each task's curves "
            "in `curves_TASK.png`, all of them in `curves.png`.", "",
            "Commands (one per row):", "", *commands,
            "", f"Table: `python experiments/table1.py --out {' --include '.join(sources)}`"]
  with open(os.path.join(args.out, "results.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
  print("\n".join(lines))

  plot_curves(os.path.join(args.out, "curves.png"), tasks, loaded)
  for t in tasks:
    plot_curves(os.path.join(args.out, f"curves_{t}.png"), [t], loaded)
  print(f"wrote {os.path.join(args.out, 'results.md')}, curves.png and curves_TASK.png")
  return 0


if __name__ == "__main__":
  sys.exit(main())
