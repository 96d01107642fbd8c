"""NAF with and without imagination rollouts (Algorithm 2): no model, fitted time-varying
linear models, the true simulator, a global NN model; several seeds per variant. With
`--define`, variants are any TrainConfig settings, e.g. the paper's Table 2 layout of iLQG
mixing with and without imagination.

The seeds of one variant run as one compiled program (one chunk = one episode for all
seeds at once), on whatever device JAX has: `vmap`ped on a GPU, looped on a CPU
(`--member-batch`, as in `jaxnaf.training.sweep`: under vmap each `lax.cond` runs both branches,
so every step would pay for the imagination rollouts that are due every m-th step). Every
`--eval-every` episodes each seed runs test episodes with its deterministic mu(x). Writes,
into --out:
  runs/VARIANT-seedS.csv  per-run curve: episode, env steps, train return, test return
  results.csv / .md       best test return and episodes to within 5% of it (the paper's
                          Table 1 metric) per run, mean and 95% CI over seeds per variant
  curves.png              test return vs episode: mean over seeds, 95% CI band

    python experiments/imagination.py --env reacher_single --variants none,fitted,true,nn \
        --seeds 0,1,2,3,4 --episodes 100 --out experiments/results/imagination_reacher_single

A variant is a model name (none, fitted, true, nn) or a label given by `--define
LABEL=JSON` (TrainConfig fields; "model" defaults to "none"), e.g. iLQG-0.5 without
imagination: --define 'ilqg-0.5={"model": "fitted", "ilqg_mix": 0.5, "imagine": false}'.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import shlex
import sys
import time

# The paper's statements this experiment checks (section 6.3, Figure 2; see
# shared paper/ALGORITHM.md section 6): fitted models + imagination gave 2-5x data
# efficiency on single-target reacher and gripper; NN models gave no gain; with true
# dynamics, imagination cut episodes to the best by about 1.5-3x (reacher 740 -> 450).
PAPER = {
    "none": "baseline",
    "fitted": "2-5x fewer episodes than none (single-target reacher, gripper)",
    "fitted-gmm": "2-5x fewer episodes than none (single-target reacher, gripper)",
    "true": "~1.6x fewer (3-joint reacher: 740 -> 450 episodes)",
    "nn": "no gain over none",
    # Figure 2a (true dynamics) and section 6.2: iLQG-guided off-policy exploration alone
    # "does not significantly improve data-efficiency"; imagination rollouts always do;
    # iLQG rollouts + imagination slightly better than on-policy + imagination on reacher.
    "ilqg-0.5": "little gain over none (section 6.2)",
    "ilqg-1": "little gain over none (section 6.2)",
    "imr": "clear gain over none",
    "imr+ilqg-0.5": "slightly better than imr (reacher, true dynamics)",
    "imr+ilqg-1": "slightly better than imr (reacher, true dynamics)",
}


def run_variant(env, label, seeds, episodes, eval_every, extra,
                member_batch="auto") -> tuple[list, float]:
  """The seeds of one variant as one sweep (`jaxnaf.training.sweep.run`, so tested on the schedule
  and test keys jaxnaf-train and jaxnaf-sweep use). -> (rows, meta)."""
  import math

  import jax
  import numpy as np

  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import sweep, trainer

  cfg = TrainConfig(env=env, eval_every=eval_every, **extra).validate()
  tr = trainer.make(cfg)
  sw = sweep.make(tr, sweep.members([HParams()], seeds), member_batch=member_batch)
  rows = []  # (seed, episode, env_steps, train_return, test_return, imagined, fictional updates)
  t0 = [time.perf_counter()]

  def on_chunk(chunk, m, test):
    if chunk == 0:
      print(f"{label}: compiled in {time.perf_counter() - t0[0]:.0f} s", flush=True)
    test = np.full(len(seeds), np.nan) if test is None else test
    zeros = np.zeros(len(seeds))
    for i, s in enumerate(seeds):
      rows.append((s, float(m["episodes"][i]), float(m["env_steps"][i]),
                   float(m["train_return"][i]), float(test[i]),
                   float(m.get("imagined", zeros)[i]), float(m.get("fictional_updates", zeros)[i])))
    if (chunk + 1) % (5 * eval_every) == 0:
      tested = f"{np.nanmean(test):.2f}" if np.isfinite(test).any() else "- (not a test chunk)"
      print(f"{label}: episode {m['episodes'][0]:.0f}, test {tested}, "
            f"{time.perf_counter() - t0[0]:.0f} s", flush=True)

  with jax.numpy_rank_promotion("allow"):
    _, hist = sweep.run(sw, math.ceil(episodes / cfg.chunk_episodes), on_chunk=on_chunk)
  return rows, {"wall_s": hist.wall_s, "compile_s": hist.compile_s,
                "device": jax.devices()[0].device_kind}


def load_runs(out, variants) -> dict:
  """{variant: (rows, meta)} from the per-run CSVs and the meta (wall_s, device) that
  runs/ holds."""
  import glob

  result = {}
  for variant in variants:
    rows = []
    for path in sorted(glob.glob(os.path.join(out, "runs", f"{variant}-seed*.csv"))):
      seed = int(path.rsplit("seed", 1)[1][:-4])
      for r in csv.DictReader(open(path)):
        rows.append((seed, int(float(r["episode"])), float(r["env_steps"]),
                     float(r["train_return"]), float(r["test_return"]),
                     float(r.get("imagined", "nan")), float(r.get("fictional_updates", "nan"))))
    result[variant] = (rows, json.load(open(os.path.join(out, "runs", f"{variant}.json"))))
  return result


def previous_rows(out) -> dict:
  """{variant: {seed: (imagined, fictional_updates)}} from the table already in `out`
  (results.csv), for variants whose members.csv is not kept."""
  found: dict = {}
  try:
    with open(os.path.join(out, "results.csv")) as f:
      for r in csv.DictReader(f):
        found.setdefault(r["variant"], {})[int(r["seed"])] = (
            float(r["imagined"]), float(r["fictional_updates"]))
  except (OSError, KeyError, ValueError):
    pass
  return found


def load_sweep(run_dir, previous: dict | None = None) -> tuple[list, dict]:
  """(rows, meta) as run_variant gives them, from a jaxnaf-sweep of one setting's seeds (a
  variant run in resumable slices by experiments/pending.py): its members.csv, or, for a
  run collected before members.csv was kept, its evals.csv (the test returns) with the
  last counts of imagined transitions and fictional updates from `previous`
  (previous_rows of the table it was in)."""
  nan = float("nan")
  with open(os.path.join(run_dir, "sweep.json")) as f:
    saved = json.load(f)
  device = (saved.get("versions") or {}).get("machine", "?")
  rows = []
  num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else nan  # noqa: E731
  if os.path.exists(os.path.join(run_dir, "members.csv")):
    with open(os.path.join(run_dir, "members.csv")) as f:
      for r in csv.DictReader(f):
        rows.append((int(r["seed"]), num(r, "episodes"), num(r, "env_steps"),
                     num(r, "train_return"), num(r, "test_return"), num(r, "imagined"),
                     num(r, "fictional_updates")))
  else:
    with open(os.path.join(run_dir, "evals.csv")) as f:
      for r in csv.DictReader(f):
        seed = int(r["seed"])
        imagined, fictional = (previous or {}).get(seed, (nan, nan))
        rows.append((seed, num(r, "episodes"), num(r, "env_steps"), nan,
                     num(r, "test_return"), imagined, fictional))
  prog = saved["programs"][-1]
  return rows, {"wall_s": prog["wall_s"], "compile_s": prog["compile_s"], "device": device}


def summarise(rows_by_variant, out, args, command=None) -> None:
  """results.csv / .md, curves.png and runs/ in `out`; `command` is the one the table
  names (default: this script's own command line)."""
  import numpy as np

  from jaxnaf.infra.report import curve_band, markdown_table, mean_ci, paper_metric, write_csv

  os.makedirs(os.path.join(out, "runs"), exist_ok=True)
  table = []
  for variant, (rows, meta) in rows_by_variant.items():
    for seed in sorted({r[0] for r in rows}):
      mine = [r for r in rows if r[0] == seed]
      with open(os.path.join(out, "runs", f"{variant}-seed{seed}.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "env_steps", "train_return", "test_return", "imagined",
                    "fictional_updates"])
        w.writerows([r[1:] for r in mine])
      ev = [(r[1], r[4]) for r in mine if np.isfinite(r[4])]
      best, at = paper_metric([e for e, _ in ev], [v for _, v in ev])
      table.append({"variant": variant, "seed": seed, "best_test_return": best,
                    "episodes_to_within_5pct": at, "final_test_return": ev[-1][1],
                    "imagined": mine[-1][5], "fictional_updates": mine[-1][6],
                    "wall_s_all_seeds": meta["wall_s"], "device": meta.get("device", "?")})
    with open(os.path.join(out, "runs", f"{variant}.json"), "w") as f:
      json.dump(meta, f)
  if command is None:
    command = f"python experiments/imagination.py {shlex.join(sys.argv[1:])}"
  ci = mean_ci  # the one interval: 95% Student-t over seeds

  # A common bar as well: the first test at or above the no-model runs' mean best (within
  # 5%), since "within 5% of its own best" flatters a run whose best is poor.
  bar = None
  if "none" in rows_by_variant:
    bar = np.mean([r["best_test_return"] for r in table if r["variant"] == "none"])
    bar = bar - 0.05 * abs(bar)
    for r in table:
      ev = [(e[1], e[4]) for e in rows_by_variant[r["variant"]][0]
            if e[0] == r["seed"] and np.isfinite(e[4])]
      hit = [ep for ep, v in ev if v >= bar]
      r["episodes_to_bar"] = float(hit[0]) if hit else float("nan")
  write_csv(os.path.join(out, "results.csv"), table)
  head = (["variant", "best test return (mean ± 95% CI)", "episodes to within 5% of best"]
          + ([f"episodes to {bar:.2f} (runs that got there)"] if bar is not None else [])
          + ["final test return", "wall s (all seeds), device", "the paper"])
  rows = []
  for variant in rows_by_variant:
    sel = [r for r in table if r["variant"] == variant]
    b, bc = ci([r["best_test_return"] for r in sel])
    e, ec = ci([r["episodes_to_within_5pct"] for r in sel])
    fin, fc = ci([r["final_test_return"] for r in sel])
    to_bar = []
    if bar is not None:
      hits = [r["episodes_to_bar"] for r in sel if np.isfinite(r["episodes_to_bar"])]
      to_bar = [f"{np.mean(hits):.0f} ({len(hits)}/{len(sel)})" if hits
                else f"- (0/{len(sel)})"]
    rows.append([variant, f"{b:.2f} ± {bc:.2f}", f"{e:.0f} ± {ec:.0f}", *to_bar,
                 f"{fin:.2f} ± {fc:.2f}", f"{sel[0]['wall_s_all_seeds']:.0f}, "
                 f"{sel[0]['device']}", PAPER.get(variant, "")])
  lines = [f"# NAF with imagination rollouts on {args.env}", "",
           f"Seeds {args.seeds}; {args.episodes} episodes per run; tested as jaxnaf-train "
           f"tests (after episode 1, then every {args.eval_every} episodes, and the last; "
           f"mean of the test episodes, deterministic mu); intervals: 95% Student-t over "
           f"seeds. Command: `{command}`",
           "", *markdown_table(head, rows), "", "Per run:", "",
           *markdown_table(["variant", "seed", "best", "episodes to within 5%", "final"],
                           [[r["variant"], r["seed"], f"{r['best_test_return']:.2f}",
                             f"{r['episodes_to_within_5pct']:.0f}",
                             f"{r['final_test_return']:.2f}"] for r in table])]
  with open(os.path.join(out, "results.md"), "w") as f:
    f.write("\n".join(lines) + "\n")

  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(6.5, 4))
  for i, (variant, (rows, _)) in enumerate(rows_by_variant.items()):
    seeds = sorted({r[0] for r in rows})
    eps = sorted({r[1] for r in rows if np.isfinite(r[4])})
    y = np.array([[r[4] for r in rows if r[0] == s and r[1] in eps] for s in seeds])
    mean, half = curve_band(y.T)
    ax.plot(eps, mean, color=f"C{i}", label=f"{variant} ({len(seeds)} seeds)")
    ax.fill_between(eps, mean - half, mean + half, color=f"C{i}", alpha=0.2)
  ax.set_xlabel("episode")
  ax.set_ylabel("test return (deterministic policy)")
  ax.set_title(f"NAF + imagination rollouts, {args.env} (95% CI)")
  ax.grid(alpha=0.3)
  ax.legend()
  fig.tight_layout()
  fig.savefig(os.path.join(out, "curves.png"), dpi=110)
  plt.close(fig)


def main(argv=None) -> int:
  from jaxnaf.config import MODELS  # "none" and the model kinds (jaxnaf/variants.py)

  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="reacher_single")
  p.add_argument("--variants", default=",".join(MODELS))
  p.add_argument("--seeds", default="0,1,2,3,4")
  p.add_argument("--episodes", type=int, default=100)
  p.add_argument("--eval-every", type=int, default=5)
  p.add_argument("--config", default="{}",
                 help="JSON of more TrainConfig fields for every variant, e.g. "
                      "'{\"hidden\": [32, 32]}'")
  p.add_argument("--define", action="append", default=[], metavar="LABEL=JSON",
                 help="a variant LABEL with these TrainConfig fields (over --config); "
                      "repeatable")
  p.add_argument("--member-batch", default="auto",
                 help="seeds trained at once, vmapped (the rest looped): auto (all on a GPU, "
                      "1 on a CPU), all, or N")
  p.add_argument("--threads", default="auto",
                 help="CPU threading (jaxnaf.infra.runtime): 1 pins this process to the idlest "
                      "core")
  p.add_argument("--summarise-only", action="store_true",
                 help="rebuild results.* and curves.png from --out/runs (after variants ran "
                      "in separate processes into the same --out)")
  p.add_argument("--out", required=True)
  args = p.parse_args(argv)
  if args.summarise_only:
    summarise(load_runs(args.out, args.variants.split(",")), args.out, args)
    print(open(os.path.join(args.out, "results.md")).read())
    return 0
  from jaxnaf.infra import runtime

  runtime.configure_threads(args.threads)

  from jaxnaf.config import TrainConfig

  fields = {f.name for f in dataclasses.fields(TrainConfig)}

  def config(text, flag):
    try:
      extra = json.loads(text)
    except json.JSONDecodeError as e:
      raise SystemExit(f"{flag}: not JSON ({e}): {text!r}") from None
    for k, v in list(extra.items()):
      if k not in fields or k == "env":
        raise SystemExit(f"{flag}: unknown TrainConfig field {k!r}")
      if isinstance(v, list):
        extra[k] = tuple(v)
    return extra

  common = config(args.config, "--config")
  defined = {}
  for d in args.define:
    label, sep, text = d.partition("=")
    if not sep or not label:
      raise SystemExit(f"--define: expected LABEL=JSON, got {d!r}")
    defined[label] = {"model": "none", **common, **config(text, f"--define {label}")}
  seeds = [int(s) for s in args.seeds.split(",")]
  results = {}
  for variant in args.variants.split(","):
    if variant in defined:
      extra = defined[variant]
    elif variant in MODELS:
      extra = {**common, "model": variant}
    else:
      raise SystemExit(f"--variants: {variant!r} is neither a model ({', '.join(MODELS)}) "
                       f"nor a --define label ({', '.join(defined) or 'none given'})")
    mb = args.member_batch if args.member_batch in ("auto", "all") else int(args.member_batch)
    results[variant] = run_variant(args.env, variant, seeds, args.episodes, args.eval_every,
                                   extra, mb)
    summarise(results, args.out, args)  # after each variant: a partial run keeps results
  print(open(os.path.join(args.out, "results.md")).read())
  return 0


if __name__ == "__main__":
  sys.exit(main())
