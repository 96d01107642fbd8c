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
curves.png (test-return curves per setting). Over several processes and hosts (`srun
jaxnaf-sweep ...`, or --coordinator/--num-processes/--process-id): jaxnaf.training.distributed and
docs/multihost.md. NOT a jittable function: Python drives.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from jaxnaf import options
from jaxnaf.config import HParams, TrainConfig, seed_error
from jaxnaf.infra import compile_cache, rundir, runtime
from jaxnaf.infra.sweep_report import PROG, Plan, missing_outputs
from jaxnaf.training import distributed, sweep_session

# CPU layout by default: see docs/sweeps.md (measured by `jaxnaf-bench --sweep-sizes`).
DEFAULT_CPU_DEVICES = "cores"
DEFAULT_THREADS = "flags1"

UsageError = runtime.UsageError


SWEEP_EXAMPLES = """examples:
  jaxnaf-sweep --env lqr --lr 1e-3,3e-3 --seeds 3       # 2 settings x 3 seeds, one program
  jaxnaf-sweep --env reacher --random 16 --lr 1e-4:1e-2 --seeds 2
  jaxnaf-sweep --env lqr --hidden 64,64:200,200 --seeds 3   # two programs, one after another
  nohup jaxnaf-sweep --env lqr --lr 1e-3,3e-3 > sweep.log &  # one plain line per chunk
  jaxnaf-sweep --resume runs/sweep-lqr-20260101-120000

results: RUN_DIR/results.md and results.csv rank the settings by the mean over seeds of
each member's best test return, beside its final return; see the table's notes."""


def build_parser() -> argparse.ArgumentParser:
  p = options.Parser(prog=PROG, usage="%(prog)s --env ENV [OPTION ...]",
                     description=__doc__, epilog=SWEEP_EXAMPLES)
  for title, names in options.GROUPS:
    g = p.add_argument_group(
        title, "comma lists: a hyperparameter's (*) values are a grid within one compiled\n"
        "program; any other option's values are one program each" if title == "task and "
        "budget" else None)
    for name in names:
      if name != "seed":
        options.add_list(g, name)
  s = p.add_argument_group("sweep")
  s.add_argument("--seeds", default="3",
                 help="a count S (seeds seed..seed+S-1) or a comma list of seeds")
  s.add_argument("--seed", type=int, default=0, help="first seed when --seeds is a count")
  s.add_argument("--random", type=int, default=None, metavar="N",
                 help="N random settings instead of a grid: options given as lo:hi are drawn "
                      "(log-uniform for lr, actor_lr, tau, weight_decay), single values are "
                      "fixed; with no range given, lr 1e-4:1e-2 and noise 0.1:1.0")
  s.add_argument("--random-seed", type=int, default=0, help="seed of the --random draw")
  s.add_argument("--no-pad", dest="pad", action="store_false",
                 help="refuse member counts that do not split evenly over the devices "
                      "(default: pad by repeating the last member, dropped from results)")
  r = p.add_argument_group("run")
  r.add_argument("--run-dir", default="", help="output directory (default runs/sweep-ENV-TIME)")
  r.add_argument("--resume", default="", metavar="RUN_DIR",
                 help="continue the sweep in RUN_DIR from its checkpoints, with the command "
                      "in RUN_DIR/sweep.json (only " + ", ".join(map(_flag, RESUME_OPTIONS))
                      + " may be given beside it)")
  options.add_run(r, "checkpoint_every", 10, "each program checkpoints on its own")
  options.add_run(r, "keep_checkpoints", 3, "kept per program")
  options.add_run(r, "devices", DEFAULT_CPU_DEVICES)
  options.add_run(r, "threads", DEFAULT_THREADS)
  options.add_run(r, "member_batch", "auto")
  options.add_run(r, "time_limit", None, "each program stops on its own, and sweep.json "
                  "says status time-limit; 0: after the first chunk")
  r.add_argument("--save-params", action="store_true",
                 help="write each program's final parameters, leaves [members, ...], to "
                      "params-P.npz (leaf order: jax.tree.leaves)")
  for name, default in (("compile_cache", True), ("log_format", "auto"), ("wandb", False),
                        ("quiet", False)):
    options.add_run(r, name, default, "every member's scalars, as MEMBER/tag" if name ==
                    "wandb" else "")
  distributed.add_options(p)
  return p


def plan(args) -> Plan:
  """The sweep's programs, settings and seeds from its options (UsageError if bad)."""
  from jaxnaf.envs import catalog
  from jaxnaf.training import sweep  # jax: not before a usage error is answered

  base = TrainConfig(seed=args.seed)
  static = {name: options.parse_list(name, getattr(args, name)) for name in options.STATIC
            if name != "seed" and getattr(args, name) is not None}
  fixed = {k: v[0] for k, v in static.items() if len(v) == 1}
  varied = {k: v for k, v in static.items() if len(v) > 1}
  cfg = dataclasses.replace(base, **fixed)
  configs = [c.validate() for c in (sweep.static_grid(cfg, **varied) if varied else [cfg])]

  hp_text = {n: getattr(args, n) for n in HParams._fields if getattr(args, n) is not None}
  if args.random is not None:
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
    settings = sweep.sample(args.random, ranges, seed=args.random_seed,
                            base=HParams(**fixed_hp))
    hp_swept = list(ranges)
  else:
    values = {n: options.parse_list(n, text) for n, text in hp_text.items()}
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
  ep = configs[0].episodes or catalog.default_episodes(configs[0].env)
  return Plan(configs, list(varied), settings, hp_swept, seeds, ep)


# What a --resume may give beside it: how to run, never what to train.
RESUME_OPTIONS = ("quiet", "checkpoint_every", "keep_checkpoints", "compile_cache", "time_limit",
                  "coordinator", "num_processes", "process_id", "peer_timeout")


def _flag(name: str) -> str:
  """The option a user types for `name` (the cache option is only ever turned off)."""
  return options.no_flag(name) if name == "compile_cache" else options.flag(name)


def resumed(args, argv) -> tuple[argparse.Namespace, list[str]] | None:
  """The sweep in args.resume: its saved command's (args, argv), with RESUME_OPTIONS as
  given now; None when it is complete already (said on stdout)."""
  run_dir = args.resume
  p = build_parser()
  unset = object()
  names = [a.dest for a in p._actions if a.dest not in ("help", "resume")]
  now = p.parse_args(argv, argparse.Namespace(**dict.fromkeys(names, unset)))
  extra = [_flag(n) for n in names if getattr(now, n) is not unset
           and n not in RESUME_OPTIONS]
  if extra:
    raise UsageError(f"resume: {', '.join(extra)}: a resumed sweep keeps the command in "
                     f"{run_dir}/sweep.json; only {', '.join(map(_flag, RESUME_OPTIONS))} "
                     f"may be given")
  rundir.check_free(run_dir)  # before reading what its owner may still be writing
  path = os.path.join(run_dir, "sweep.json")
  try:
    with open(path) as f:
      saved = json.load(f)
    saved_argv = [str(a) for a in saved["argv"]]
  except FileNotFoundError:
    raise UsageError(f"resume: {run_dir} has no sweep.json (not a {PROG} run directory)")
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise UsageError(f"resume: {path} is unreadable ({type(e).__name__}: {e})")
  out = p.parse_args(saved_argv)
  if saved.get("status") == "complete":
    gone = missing_outputs(run_dir, out, len(saved.get("programs") or [None]))
    if not gone:
      print(f"{PROG}: {run_dir} is complete; its results are in {run_dir}/results.md")
      return None
    print(f"{PROG}: {run_dir} is complete but lacks {', '.join(gone)}: rebuilding them "
          f"from its checkpoints", flush=True)
  for n in RESUME_OPTIONS:
    if getattr(now, n) is not unset:
      setattr(out, n, getattr(now, n))
  out.resume, out.run_dir = run_dir, run_dir
  return out, saved_argv


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  return runtime.command(PROG, lambda: _main(argv))


def _main(argv) -> int:
  args = build_parser().parse_args(argv)
  for env in options.split("env", args.env) if args.env is not None else ():
    options.check_env(env)  # before jax starts: a mistyped name is answered at once
  options.check_run(args, ("checkpoint_every", "keep_checkpoints", "time_limit"))
  launch = distributed.setup(args)
  if launch is not None:
    distributed.lock_per_process(launch)  # before a resume looks at the run directory's lock
  if args.resume:
    if (got := resumed(args, argv)) is None:
      return 0
    args, argv = got
  if launch is not None:
    distributed.refuse(args)
  runtime.configure_cpu(args.devices, args.threads)  # before JAX starts its CPU client
  if launch is not None:
    distributed.initialize(launch, PROG)
  compile_cache.enable(disable=not args.compile_cache)
  return sweep_session.run(args, plan(args), distributed.strip(argv))


def entry() -> None:
  """The console script: main(), then runtime.exit_process."""
  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
