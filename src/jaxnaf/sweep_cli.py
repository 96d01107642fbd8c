"""`jaxnaf-sweep`: a hyperparameter grid (or random sample) times S seeds, as one compiled
program per static configuration, sharded over the local devices.

    jaxnaf-sweep --env reacher --seeds 5 --lr 1e-4,1e-3,1e-2 --noise 0.1,0.3,1.0

Every hyperparameter option takes a comma list; the grid is their Cartesian product.
Static options take comma lists too (`--batch-norm on,off`, `--hidden 200,200:100,100`,
`--algo naf,ddpg`); each combination changes the program's shape, so it is its own
compiled program, and the programs run one after another. The run directory holds
sweep.json (plan, configs, timings, versions), members.csv (per member and chunk),
evals.csv (test returns), summary.csv (per member: best test return, episodes to within
5%), results.csv / results.md (per setting: mean and 95% CI over seeds, best first) and
curves.png (test-return curves per setting). NOT a jittable function: Python drives.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time

from jaxnaf import cli, compile_cache, options
from jaxnaf.config import HParams, TrainConfig, seed_error

PROG = "jaxnaf-sweep"
# CPU layout by default: see README "Sweeps" (measured by `jaxnaf-bench --sweep-sizes`).
DEFAULT_CPU_DEVICES = "cores"
DEFAULT_THREADS = "flags1"


class UsageError(ValueError):
  pass


def build_parser() -> argparse.ArgumentParser:
  p = cli.Parser(
      prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  g = p.add_argument_group(
      "static configuration (comma lists: one compiled program per combination; "
      "--hidden alternatives are separated by ':')")
  for name in options.STATIC:
    if name != "seed":
      options.add_list(g, name)
  h = p.add_argument_group("hyperparameters (comma lists: their grid is one program)")
  for name in options.TRACED:
    options.add_list(h, name)
  s = p.add_argument_group("sweep")
  s.add_argument("--seeds", default="3",
                 help="a count S (seeds seed..seed+S-1) or a comma list of seeds")
  s.add_argument("--seed", type=int, default=0, help="first seed when --seeds is a count")
  s.add_argument("--random", type=int, default=0, metavar="N",
                 help="N random settings instead of a grid: options given as lo:hi are drawn "
                      "(log-uniform for lr, actor_lr, tau, weight_decay), single values are "
                      "fixed; with no range given, lr 1e-4:1e-2 and noise 0.1:1.0")
  s.add_argument("--random-seed", type=int, default=0, help="seed of the --random draw")
  s.add_argument("--no-pad", dest="pad", action="store_false",
                 help="refuse member counts that do not split evenly over the devices "
                      "(default: pad by repeating the last member, dropped from results)")
  r = p.add_argument_group("run")
  r.add_argument("--run-dir", default="", help="output directory (default runs/sweep-ENV-TIME)")
  r.add_argument("--devices", default=DEFAULT_CPU_DEVICES,
                 help="CPU only: host devices to shard the sweep over: 'cores' (one per "
                      "core), '1', or N (sets --xla_force_host_platform_device_count)")
  r.add_argument("--threads", default=DEFAULT_THREADS,
                 help="XLA CPU threading (jaxnaf.runtime): flags1 = single-threaded eigen "
                      "(one thread per device), 1 = pin the process to one core, auto")
  r.add_argument("--member-batch", default="auto",
                 help="members each device trains at once, vmapped (the rest looped): "
                      "'auto' (1 on CPU: a loop, which keeps each member's weights in cache; "
                      "all on GPU), 'all', or N")
  r.add_argument("--time-limit", type=float, default=None, metavar="S",
                 help="stop each program after the first chunk that ends past S seconds of "
                      "training (compile excluded) and write results for the episodes done; "
                      "sweep.json records how many")
  r.add_argument("--save-params", action="store_true",
                 help="write each program's final parameters, leaves [members, ...], to "
                      "params-P.npz (leaf order: jax.tree.leaves)")
  r.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                 help=compile_cache.FLAG_HELP)
  r.add_argument("--quiet", action="store_true", help="no progress bar")
  return p


def _member_batch(text: str):
  """--member-batch: 'auto', 'all' (every member of a device at once) or a positive int."""
  if text in ("auto", "all"):
    return text
  if not text.isdigit() or int(text) < 1:
    raise UsageError(f"member-batch: expected auto, all or a positive integer, got {text!r}")
  return int(text)


@dataclasses.dataclass
class Plan:
  configs: list[TrainConfig]  # one compiled program each
  static_swept: list[str]  # static fields with several values
  settings: list[HParams]
  hp_swept: list[str]  # hyperparameters that vary across settings
  seeds: list[int]
  episodes: int


def plan(args) -> Plan:
  base = TrainConfig(seed=args.seed)
  static = {name: options.parse_list(name, getattr(args, name)) for name in options.STATIC
            if name != "seed" and getattr(args, name) is not None}
  fixed = {k: v[0] for k, v in static.items() if len(v) == 1}
  varied = {k: v for k, v in static.items() if len(v) > 1}
  configs = [c.validate() for c in _static(dataclasses.replace(base, **fixed), varied)]

  hp_text = {n: getattr(args, n) for n in HParams._fields if getattr(args, n) is not None}
  if args.random:
    if args.random < 1:
      raise UsageError(f"random: needs N >= 1, got {args.random}")
    ranges, fixed_hp = {}, {}
    for n, text in hp_text.items():
      if ":" in text:
        ranges[n] = options.parse_range(n, text)
      elif "," in text:
        raise UsageError(f"{n}: with --random give a range lo:hi or one value, got {text!r}")
      else:
        fixed_hp[n] = options.parse(n, text)
    if not ranges:  # the paper's grid span of the searched options
      ranges = {k: o.search for k, o in options.OPTIONS.items()
                if o.search is not None and k not in fixed_hp}
    from jaxnaf import sweep

    settings = sweep.sample(args.random, ranges, seed=args.random_seed,
                            base=HParams(**fixed_hp))
    hp_swept = list(ranges)
  else:
    values = {n: options.parse_list(n, text) for n, text in hp_text.items()}
    from jaxnaf import sweep

    settings = sweep.grid(**values)
    hp_swept = [n for n, v in values.items() if len(v) > 1]
  for h in settings:
    h.validate()

  if "," in args.seeds:
    try:
      seeds = [int(v) for v in options.split("seeds", args.seeds)]
    except ValueError:
      raise UsageError(f"seeds: expected a count or a comma list of integers, got {args.seeds!r}")
    if len(set(seeds)) != len(seeds):
      raise UsageError(f"seeds: repeated seed in {args.seeds!r}")
  else:
    try:
      count = int(args.seeds)
    except ValueError:
      raise UsageError(f"seeds: expected a count or a comma list of integers, got {args.seeds!r}")
    if count < 1:
      raise UsageError(f"seeds: needs a count >= 1, got {count}")
    seeds = list(range(args.seed, args.seed + count))
  for s in seeds:
    if (why := seed_error(s)) is not None:
      raise UsageError(f"seeds: {why}")
  from jaxnaf.envs import catalog

  ep = configs[0].episodes or catalog.default_episodes(configs[0].env)
  return Plan(configs, list(varied), settings, hp_swept, seeds, ep)


def _static(cfg, varied):
  from jaxnaf import sweep

  return sweep.static_grid(cfg, **varied) if varied else [cfg]


def configure_cpu(devices: str, threads: str) -> int:
  """Before JAX's CPU client starts: N host devices, XLA threading. Returns N."""
  from jaxnaf import runtime

  if devices == "cores":
    n = len(os.sched_getaffinity(0))
  else:
    try:
      n = int(devices)
    except ValueError:
      raise UsageError(f"devices: expected 'cores' or a count, got {devices!r}")
    if n < 1:
      raise UsageError(f"devices: needs >= 1, got {n}")
  if threads == "1" and n > 1:
    raise UsageError(f"threads: '1' pins the process to one core, which {n} devices would "
                     f"share; use --threads flags1 or --devices 1")
  runtime.configure_threads(threads)
  flags = os.environ.get("XLA_FLAGS", "")
  if n > 1 and "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
  return n


def _fmt(v) -> str:
  if isinstance(v, bool):
    return "on" if v else "off"
  if isinstance(v, tuple):
    return ",".join(map(str, v))
  if isinstance(v, float):
    return f"{v:.3g}"
  return str(v)


def run(args, pl: Plan) -> list[dict]:
  import jax
  import numpy as np

  from jaxnaf import checkpoint, rundir, runlog, sweep
  from jaxnaf.runlog import versions

  cfg0 = pl.configs[0]
  run_dir = args.run_dir or os.path.join(
      "runs", f"sweep-{cfg0.env}-{cfg0.algo}-{time.strftime('%Y%m%d-%H%M%S')}")
  rundir.claim(run_dir)  # one writer per run directory, until this process ends
  n_chunks = math.ceil(pl.episodes / cfg0.episodes_per_chunk)
  members = sweep.members(pl.settings, pl.seeds)
  K = len(pl.configs)
  devs = jax.devices()
  say = print
  say(f"{PROG}: {len(pl.settings)} settings x {len(pl.seeds)} seeds = {members.n} members "
      f"per program, {n_chunks * cfg0.episodes_per_chunk} episodes each, on {len(devs)} "
      f"{devs[0].platform} device(s)", flush=True)
  if K > 1:
    say(f"{PROG}: {K} compiled programs, run one after another (static choices that "
        f"change shapes: {', '.join(pl.static_swept)})", flush=True)

  progress = None
  if not args.quiet:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    progress = Progress(TextColumn("[bold]{task.fields[prog]}"), BarColumn(),
                        MofNCompleteColumn(),
                        TextColumn("{task.fields[rate]:>7.0f} env-steps/s  best test "
                                   "{task.fields[best]}"))
    bar = progress.add_task("sweep", total=K * n_chunks, prog="compile", rate=0.0, best="-")
    progress.start()
    say = progress.console.print

  member_rows, eval_rows, summary_rows, programs = [], [], [], []
  for p_i, cfg in enumerate(pl.configs):
    from jaxnaf import trainer

    static_label = {k: getattr(cfg, k) for k in pl.static_swept}
    tag = f"program {p_i + 1}/{K}" + (
        " (" + " ".join(f"{k}={_fmt(v)}" for k, v in static_label.items()) + ")"
        if static_label else "")
    tr = trainer.make(cfg)
    sw = sweep.make(tr, members, pad_members=args.pad,
                    member_batch=_member_batch(args.member_batch))
    if sw.members.n != members.n:
      say(f"{PROG}: {members.n} members padded to {sw.members.n} to split over "
          f"{sw.devices} devices (padding dropped from results)")
    t_prog = time.perf_counter()
    best_seen = [-math.inf]

    board = runlog.SweepBoard(run_dir, p_i, members.n)

    def on_chunk(chunk, m, test, _tag=tag):
      board.chunk(m, test)
      if test is not None:
        best_seen[0] = max(best_seen[0], float(np.nanmax(test)))
      if progress is not None:
        steps = float(m["env_steps"][0]) * members.n
        progress.update(bar, advance=1, prog=_tag, best=f"{best_seen[0]:.1f}",
                        rate=steps / max(time.perf_counter() - t_run[0], 1e-9))

    t_run = [time.perf_counter()]
    if progress is not None:
      progress.update(bar, prog=f"{tag}: compiling")
    say(f"{tag}: {cfg.env} {cfg.algo}, T={tr.task.horizon}, "
        f"{members.n} members on {sw.devices} device(s), "
        + ("all vmapped" if sw.member_batch == sw.members.n // sw.devices
           else f"looped {sw.member_batch} at a time"))
    state = sw.init()
    exe_t0 = time.perf_counter()
    with compile_cache.Watch() as cached:
      sw.compile(state)
    compile_s = time.perf_counter() - exe_t0
    t_run[0] = time.perf_counter()
    try:
      state, hist = sweep.run(sw, n_chunks, on_chunk=on_chunk, state=state, check_finite=True,
                              time_limit_s=args.time_limit)
    except checkpoint.NonFiniteError as e:
      if progress is not None:
        progress.stop()
      raise checkpoint.NonFiniteError(f"{tag}: {e}") from None
    best, at = sweep.member_summary(hist)
    if args.save_params:  # mu(x)'s parameters and batch-norm moments: jaxnaf-eval --member
      params, stats = jax.device_get((jax.tree.leaves(state.learner.params),
                                      jax.tree.leaves(state.learner.stats)))
      np.savez(os.path.join(run_dir, f"params-{p_i}.npz"),
               **{f"leaf{j}": np.asarray(v)[:members.n] for j, v in enumerate(params)},
               **{f"stats{j}": np.asarray(v)[:members.n] for j, v in enumerate(stats)})
    env_steps = float(hist.metrics["env_steps"][-1][0])
    chunks_done = len(hist.metrics["env_steps"])
    programs.append({"episodes_done": float(hist.metrics["episodes"][-1][0]),
                     "stopped_at_time_limit": chunks_done < n_chunks, "program": p_i, "config": dataclasses.asdict(cfg), "compile_s": compile_s,
                     "compile_from_cache": cached.all_cached,
                     "wall_s": hist.wall_s, "members": members.n,
                     "padded_members": sw.members.n, "devices": sw.devices,
                     "aggregate_env_steps_per_s": env_steps * members.n / hist.wall_s,
                     "per_member_env_steps_per_s": env_steps / hist.wall_s,
                     "total_s": time.perf_counter() - t_prog})
    if chunks_done < n_chunks:
      say(f"{tag}: time limit: stopped after {chunks_done}/{n_chunks} chunks "
          f"({programs[-1]['episodes_done']:.0f} episodes)")
    say(f"{tag}: compiled in {compile_s:.1f} s{cached.suffix()}, trained in {hist.wall_s:.1f} s "
        f"({programs[-1]['aggregate_env_steps_per_s']:.0f} env-steps/s aggregate)")
    hp_names = HParams._fields
    idents = []
    for i in range(members.n):
      ident = {"program": p_i, "member": i, "setting": int(members.setting[i]),
               "seed": int(members.seeds[i]), **{k: _fmt(v) for k, v in static_label.items()},
               **{n: float(pl.settings[members.setting[i]][j]) for j, n in enumerate(hp_names)}}
      idents.append(ident)
      k_eval = 0
      for c in range(chunks_done):
        row = dict(ident, chunk=c, **{k: float(v[c][i]) for k, v in hist.metrics.items()})
        if (k_eval < len(hist.eval_env_steps)
            and hist.eval_env_steps[k_eval] == row["env_steps"]):
          row["test_return"] = float(hist.test_returns[k_eval, i])
          k_eval += 1
        member_rows.append(row)
      for k in range(len(hist.eval_episodes)):
        eval_rows.append(dict(ident, episodes=float(hist.eval_episodes[k, i]),
                              env_steps=float(hist.eval_env_steps[k]),
                              test_return=float(hist.test_returns[k, i])))
      summary_rows.append(dict(ident, best_test_return=float(best[i]),
                               episodes_to_within_5pct_of_best=float(at[i]),
                               final_test_return=float(hist.test_returns[-1, i])))
    board.finish(idents, summary_rows[-members.n:])
  if progress is not None:
    progress.stop()

  results = tabulate(pl, summary_rows)
  write(run_dir, args, pl, programs, member_rows, eval_rows, summary_rows, results, versions())
  print(f"{PROG}: results (best first; mean ± 95% CI over {len(pl.seeds)} seeds):")
  print(markdown(pl, results))
  print(f"{PROG}: wrote {run_dir}", flush=True)
  return results


def _label_keys(pl: Plan) -> list[str]:
  return pl.static_swept + (pl.hp_swept or ["lr", "noise_scale"])


def tabulate(pl: Plan, summary_rows: list[dict]) -> list[dict]:
  """Per (program, setting): mean and 95% CI over seeds, best mean test return first."""
  from jaxnaf import sweep

  groups: dict = {}
  for r in summary_rows:
    groups.setdefault((r["program"], r["setting"]), []).append(r)
  out = []
  for (p_i, s_i), rows in groups.items():
    b, bh = sweep.mean_ci([r["best_test_return"] for r in rows])
    e, eh = sweep.mean_ci([r["episodes_to_within_5pct_of_best"] for r in rows])
    res = {k: rows[0][k] for k in _label_keys(pl)}
    res.update(program=p_i, setting=s_i, seeds=len(rows), best_test_return_mean=b,
               best_test_return_ci95=bh, episodes_to_5pct_mean=e, episodes_to_5pct_ci95=eh)
    out.append(res)
  out.sort(key=lambda r: (-r["best_test_return_mean"] if r["best_test_return_mean"] ==
                          r["best_test_return_mean"] else math.inf, r["episodes_to_5pct_mean"]))
  return out


def _pm(m, h) -> str:
  return f"{m:.1f}" if h != h else f"{m:.1f} ± {h:.1f}"


def markdown(pl: Plan, results: list[dict]) -> str:
  keys = _label_keys(pl)
  head = ["rank"] + keys + ["seeds", "best test return", "episodes to 5%"]
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for i, r in enumerate(results):
    cells = [str(i + 1)] + [_fmt(r[k]) for k in keys] + [
        str(r["seeds"]), _pm(r["best_test_return_mean"], r["best_test_return_ci95"]),
        _pm(r["episodes_to_5pct_mean"], r["episodes_to_5pct_ci95"])]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _csv(path, rows):
  fields = []
  for r in rows:
    fields += [k for k in r if k not in fields]
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=fields)
    w.writeheader()
    for r in rows:
      w.writerow({k: r.get(k, "") for k in fields})


def write(run_dir, args, pl, programs, member_rows, eval_rows, summary_rows, results, vers):
  with open(os.path.join(run_dir, "sweep.json"), "w") as f:
    json.dump({"command": f"{PROG} " + " ".join(sys.argv[1:]),
               "settings": [h._asdict() for h in pl.settings], "seeds": pl.seeds,
               "static_swept": pl.static_swept, "hparams_swept": pl.hp_swept,
               "episodes": pl.episodes, "programs": programs, "versions": vers}, f, indent=2,
              default=float)
  _csv(os.path.join(run_dir, "members.csv"), member_rows)
  _csv(os.path.join(run_dir, "evals.csv"), eval_rows)
  _csv(os.path.join(run_dir, "summary.csv"), summary_rows)
  _csv(os.path.join(run_dir, "results.csv"), results)
  with open(os.path.join(run_dir, "results.md"), "w") as f:
    f.write(f"Mean ± 95% CI over {len(pl.seeds)} seeds, best first.\n\n")
    f.write(markdown(pl, results) + "\n")
  plot(os.path.join(run_dir, "curves.png"), pl, eval_rows, results)


def plot(path, pl, eval_rows, results, top: int = 10):
  """Mean test return per setting over seeds (band: min-max), the `top` best settings."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from jaxnaf.sweep import aligned_curve

  keys = _label_keys(pl)
  fig, ax = plt.subplots(figsize=(7, 4.5))
  for i, r in enumerate(results[:top]):
    runs: dict = {}  # member -> its evaluations in order
    for e in eval_rows:
      if (e["program"], e["setting"]) == (r["program"], r["setting"]):
        runs.setdefault(e["member"], []).append((e["episodes"], e["test_return"]))
    eps, ret = aligned_curve(list(runs.values()))  # [K], [K, seeds]
    label = " ".join(f"{k}={_fmt(r[k])}" for k in keys)
    ax.plot(eps, ret.mean(1), "o-", ms=2, lw=1.2, color=f"C{i % 10}", label=label)
    ax.fill_between(eps, ret.min(1), ret.max(1), color=f"C{i % 10}", alpha=0.12)
  ax.set_xlabel("episodes (mean over seeds)")
  ax.set_ylabel(f"test return (mean over {len(pl.seeds)} seeds; band min-max)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args = build_parser().parse_args(argv)
    configure_cpu(args.devices, args.threads)  # before JAX starts its CPU client
    compile_cache.enable(disable=not args.compile_cache)
    pl = plan(args)
    run(args, pl)
  except (ValueError, UsageError, cli.UsageError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2
  except OSError as e:
    print(f"{PROG}: error: {cli._os_error(e)}", file=sys.stderr)
    return cli.EXIT_OS
  except RuntimeError as e:
    from jaxnaf.checkpoint import NonFiniteError

    if not isinstance(e, NonFiniteError):
      raise
    print(f"{PROG}: error: {e}", file=sys.stderr)  # a diverged member: exit 1, as jaxnaf-train
    return 1
  except KeyboardInterrupt:
    print(f"{PROG}: interrupted", file=sys.stderr)
    return 130
  return 0


def entry() -> None:
  """The console script: main(), then runtime.exit_process."""
  from jaxnaf import runtime

  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
