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
import math
import os
import shlex
import signal
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from jaxnaf import options
from jaxnaf.cli import train as cli
from jaxnaf.config import HParams, TrainConfig, seed_error
from jaxnaf.infra import compile_cache, report, rundir, runlog, runtime
from jaxnaf.training import distributed, driver, memory

PROG = "jaxnaf-sweep"
# CPU layout by default: see README "Sweeps" (measured by `jaxnaf-bench --sweep-sizes`).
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
  p = cli.Parser(prog=PROG, usage="%(prog)s --env ENV [OPTION ...]", description=__doc__,
                 epilog=SWEEP_EXAMPLES)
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
  r.add_argument("--checkpoint-every", type=int, default=10, metavar="K",
                 help="checkpoint each program every K chunks (0 = only at its end and on "
                      "SIGINT/SIGTERM)")
  r.add_argument("--keep-checkpoints", type=int, default=3, metavar="N",
                 help="checkpoints kept per program, the latest N (0 = all)")
  r.add_argument("--devices", default=DEFAULT_CPU_DEVICES,
                 help="CPU only: host devices to shard the sweep over: 'cores' (one per "
                      "core), '1', or N (sets --xla_force_host_platform_device_count)")
  r.add_argument("--threads", default=DEFAULT_THREADS,
                 help="XLA CPU threading (jaxnaf.infra.runtime): flags1 = single-threaded eigen "
                      "(one thread per device), 1 = pin the process to one core, auto")
  r.add_argument("--member-batch", default="auto",
                 help="members each device trains at once, vmapped (the rest looped): "
                      "'auto' (1 on CPU: a loop, which keeps each member's weights in cache; "
                      "all on GPU), 'all', or N")
  r.add_argument("--time-limit", type=float, default=None, metavar="S",
                 help="stop each program after the first chunk that ends past S seconds of "
                      "training in this process (compile excluded), tested, and write "
                      "results for the episodes done; sweep.json says so (status "
                      "time-limit), and --resume trains on for another S")
  r.add_argument("--save-params", action="store_true",
                 help="write each program's final parameters, leaves [members, ...], to "
                      "params-P.npz (leaf order: jax.tree.leaves)")
  r.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                 help=compile_cache.FLAG_HELP)
  r.add_argument("--log-format", default="auto", choices=runlog.LOG_FORMATS,
                 help=runlog.LOG_FORMAT_HELP)
  r.add_argument("--wandb", action="store_true",
                 help=runlog.WANDB_HELP.replace("the TensorBoard scalars", "every member's "
                                                "TensorBoard scalars (MEMBER/tag)"))
  r.add_argument("--quiet", action="store_true", help="no progress bar or chunk lines")
  distributed.add_options(p)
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
    from jaxnaf.training import sweep

    settings = sweep.sample(args.random, ranges, seed=args.random_seed,
                            base=HParams(**fixed_hp))
    hp_swept = list(ranges)
  else:
    values = {n: options.parse_list(n, text) for n, text in hp_text.items()}
    from jaxnaf.training import sweep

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
  from jaxnaf.training import sweep

  return sweep.static_grid(cfg, **varied) if varied else [cfg]


def configure_cpu(devices: str, threads: str) -> int:
  """Before JAX's CPU client starts: N host devices, XLA threading. Returns N."""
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


class Context(NamedTuple):
  """What every program of one sweep shares."""

  args: argparse.Namespace
  pl: Plan
  run_dir: str
  members: Any  # sweep.Members (unpadded)
  n_chunks: int
  say: Callable
  bar: Any  # (rich Progress, its task) or None
  stop: driver.StopSignals
  mode: str = "bar"  # runlog.log_mode: bar, plain, jsonl or none
  tracker: Any = None  # runlog.Tracker (--wandb) or None


def default_run_dir(pl: Plan) -> str:
  """runs/sweep-ENV-ALGO-TIME (a package.module:factory env: its factory's name)."""
  cfg0 = pl.configs[0]
  env = cfg0.env.rsplit(":", 1)[-1]
  return os.path.join("runs", f"sweep-{env}-{cfg0.algo}-{time.strftime('%Y%m%d-%H%M%S')}")


def run(args, pl: Plan, argv: list[str], at_once: bool = True) -> int:
  """Runs (or with args.resume continues) the sweep; returns the exit code. at_once: see
  driver.StopSignals."""
  run_dir = args.run_dir or default_run_dir(pl)
  return driver.in_run_dir(PROG, run_dir, lambda stop: _sweep(args, pl, argv, run_dir, stop),
                           at_once=at_once)


def _sweep(args, pl: Plan, argv, run_dir: str, stop) -> int:
  import jax

  from jaxnaf.infra.machine import versions
  from jaxnaf.training import sweep

  _member_batch(args.member_batch)  # checked before anything is written
  held = not args.resume and (os.path.exists(os.path.join(run_dir, "sweep.json"))
                              or os.path.isdir(_program_dir(run_dir, 0)))
  if distributed.any_process(int(held)):  # every process looks before process 0 writes
    raise UsageError(f"run-dir: {run_dir} already holds a sweep; continue it with --resume "
                     f"{run_dir} or choose another --run-dir")
  members = sweep.members(pl.settings, pl.seeds)
  # A fresh sweep's states are sized before anything is written (a resumed one's before
  # each program restores): one that cannot fit is bad input, not an allocator failure.
  trainers = {} if args.resume else {
      p_i: _fits(_make_sweep(args, _trainer(cfg), members), cfg, compiled=False)
      for p_i, cfg in enumerate(pl.configs)}
  if not args.resume and distributed.primary():
    rundir.write_json(os.path.join(run_dir, "sweep.json"), _record(argv, pl, [], "running"))
  cfg0 = pl.configs[0]
  # At most this many chunks: each member stops at its N-th episode (trainer.make's
  # episode_limit, where episodes end early), and the program after its last member's.
  n_chunks = (cfg0.n_chunks(cfg0.horizon_t()) if cfg0.env_steps
              else math.ceil(pl.episodes / cfg0.chunk_episodes))
  devs = jax.devices()
  procs = f" of {jax.process_count()} processes" if jax.process_count() > 1 else ""
  mode = runlog.log_mode(args.log_format, args.quiet)
  say = (lambda msg: print(runlog.event(mode, "info", message=msg), flush=True)) \
      if mode == "jsonl" else (lambda msg: print(msg, flush=True))
  say(f"{PROG}: {len(pl.settings)} settings x {len(pl.seeds)} seeds = {members.n} members "
      f"per program, " + (f"{cfg0.env_steps} env steps" if cfg0.env_steps else
                           f"{n_chunks * cfg0.chunk_episodes} episodes")
      + f" each, on {len(devs)} {devs[0].platform} device(s){procs}")
  if jax.process_count() > 1:
    stop = distributed.AgreedStop(stop)
  if len(pl.configs) > 1:
    say(f"{PROG}: {len(pl.configs)} compiled programs, run one after another (static "
        f"choices that change shapes: {', '.join(pl.static_swept)})")
  tracker = runlog.Tracker(run_dir, os.path.basename(os.path.abspath(run_dir)),
                           {"command": f"{PROG} " + " ".join(map(shlex.quote, argv))}) \
      if args.wandb else None
  ctx = Context(args, pl, run_dir, members, n_chunks, say, None, stop, mode, tracker)
  if mode == "bar":
    ctx = _with_bar(ctx)
  rows = {"members": [], "evals": [], "summary": [], "programs": []}
  stopped = False
  try:
    for p_i, cfg in enumerate(pl.configs):
      stopped = stop() or not _program(ctx, p_i, cfg, rows, trainers.pop(p_i, None))
      if stopped:  # the programs not begun start on --resume
        break
  finally:
    if ctx.bar is not None:
      ctx.bar[0].stop()
    if tracker is not None:
      tracker.finish()
  results = tabulate(pl, rows["summary"])
  limited = any(r["stopped_at_time_limit"] for r in rows["programs"])
  if distributed.primary():  # the others hold the same rows
    write(run_dir, argv, pl, rows, results, versions(),
          "stopped" if stopped else "time-limit" if limited else "complete")
  distributed.finish()
  if stopped:
    print(f"{PROG}: stopped by {signal.Signals(stop.signum).name}; wrote the results so far "
          f"to {run_dir}{stop.hint}", file=sys.stderr, flush=True)
    return 128 + stop.signum
  if mode == "jsonl":
    print(runlog.event(mode, "done", run_dir=run_dir, ranking=RANKING, results=results,
                       notes=notes(pl, results)[1:]), flush=True)
  else:
    print(f"{PROG}: results (best first; mean ± 95% CI over {len(pl.seeds)} seeds):")
    print(markdown(pl, results))
    print(f"{PROG}: wrote {run_dir}", flush=True)
  if not [r for r in rows["summary"] if not diverged(r)]:  # nothing was trained
    print(f"{PROG}: error: diverged: all {len(rows['summary'])} members diverged (a "
          f"non-finite state, or more than {100 * cli.DIVERGED_FRACTION:.0f}% of the updates "
          f"skipped for a non-finite loss or gradient): {run_dir} holds no trained policy",
          file=runtime.stderr(), flush=True)
    return 1
  return 0


def _with_bar(ctx: Context) -> Context:
  from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

  progress = Progress(TextColumn("[bold]{task.fields[prog]}"), BarColumn(),
                      MofNCompleteColumn(),
                      TextColumn("{task.fields[rate]:>7.0f} env-steps/s  best test "
                                 "{task.fields[best]}"))
  task = progress.add_task("sweep", total=len(ctx.pl.configs) * ctx.n_chunks, prog="compile",
                           rate=0.0, best="-")
  progress.start()
  return ctx._replace(say=progress.console.print, bar=(progress, task))


def _program_dir(run_dir: str, p_i: int) -> str:
  """Program p_i's checkpoints live in RUN_DIR/program-P/checkpoints."""
  return os.path.join(run_dir, f"program-{p_i}")


def _make_sweep(args, tr, members):
  from jaxnaf.training import sweep

  return sweep.make(tr, members, pad_members=args.pad,
                    member_batch=_member_batch(args.member_batch))


def _fits(sw, cfg: TrainConfig, compiled: bool):
  """sw's trainer, once its memory (the state; `compiled`: the compiled step's too, which
  compiles it for sw.compile) fits the devices (`memory.check_sweep`, UsageError if not)."""
  memory.check_sweep(sw.need(compiled), sw.members.n, sw.devices, cfg.buffer_capacity,
                     max(cfg.batch_size, cfg.min_replay))
  return sw.trainer


def _program(ctx: Context, p_i: int, cfg: TrainConfig, rows: dict, tr=None) -> bool:
  """Trains (or continues, or with a finished checkpoint reads back) program p_i and adds
  its rows; False when a signal stopped it (its checkpoint and rows so far are kept). One
  the time limit stopped is saved unfinished too, for --resume to train on. `tr`: its
  trainer, when made already."""
  import jax

  from jaxnaf.training import checkpoint, sweep

  args, pl, members = ctx.args, ctx.pl, ctx.members
  static_label = {k: getattr(cfg, k) for k in pl.static_swept}
  tag = f"program {p_i + 1}/{len(pl.configs)}" + (
      " (" + " ".join(f"{k}={_fmt(v)}" for k, v in static_label.items()) + ")"
      if static_label else "")
  rundir.remove_stale_tmp(checkpoint.directory(_program_dir(ctx.run_dir, p_i)))
  mngr = checkpoint.LazyManager(_program_dir(ctx.run_dir, p_i), keep=args.keep_checkpoints)
  static, hparams = dataclasses.asdict(cfg), _members_record(pl)
  saved = checkpoint.steps(_program_dir(ctx.run_dir, p_i))
  meta = None
  if saved:
    meta = checkpoint.read_meta(mngr, saved[-1])
    checkpoint.check_config(meta, static, hparams, checkpoint.path(mngr, saved[-1]))
  if meta is not None and meta["progress"]["ended"]:  # done in an earlier session
    if args.save_params and not os.path.exists(_params_path(ctx.run_dir, p_i)):
      # killed between its final checkpoint and params-P.npz: written from the checkpoint
      sw = sweep.make(_trainer(cfg), members, pad_members=args.pad,
                      member_batch=_member_batch(args.member_batch))
      state, _ = checkpoint.restore(mngr, saved[-1], jax.eval_shape(sw.init), static, hparams)
      _save_params(ctx.run_dir, p_i, state, members.n)
    pr = sweep.Progress.from_json(meta["progress"]["sweep"])
    _add_rows(ctx, p_i, static_label, pr.history(), meta["progress"]["record"], rows)
    if ctx.bar is not None:
      ctx.bar[0].update(ctx.bar[1], advance=ctx.n_chunks)
    return True
  sw = _make_sweep(args, tr or _trainer(cfg), members)
  tr = sw.trainer
  if sw.members.n != members.n:
    ctx.say(f"{PROG}: {members.n} members padded to {sw.members.n} to split over "
            f"{sw.devices} devices (padding dropped from results)")
  ctx.say(f"{tag}: {cfg.env} {cfg.algo}, T={tr.task.horizon}, {members.n} members on "
          f"{sw.devices} device(s), " + ("all vmapped" if sw.member_batch ==
                                          sw.members.n // sw.devices
                                          else f"looped {sw.member_batch} at a time"))
  pr, state = sweep.Progress(), None
  t_prog = time.perf_counter()
  with compile_cache.Watch() as cached:  # compiled from the shapes, before allocating
    _fits(sw, cfg, compiled=True)
  compile_s = time.perf_counter() - t_prog
  if meta is not None:  # a stopped program: its state and progress, exactly
    check_layout(meta, sw, checkpoint.path(mngr, saved[-1]))
    state, meta = checkpoint.restore(mngr, saved[-1], jax.eval_shape(sw.init), static,
                                     hparams)
    state = sw.place(state)
    pr = sweep.Progress.from_json(meta["progress"]["sweep"])
    ctx.say(f"{tag}: resumed at chunk {pr.chunk} of {ctx.n_chunks}")
  if state is None:
    t_init = time.perf_counter()
    state = sw.init()
    compile_s += time.perf_counter() - t_init
  record = {"compile_s": compile_s, "compile_from_cache": cached.all_cached}
  board = _board(ctx.run_dir, p_i, members.n,
                 purge_step=pr.chunk * tr.steps_per_chunk if pr.chunk else None)
  on_chunk = _progress_bar(ctx, tag, board)

  def save(st, progress, final):
    """Every K chunks, and when the loop ends: ended when the program has trained all its
    chunks (a signal or the time limit leaves it to --resume)."""
    if progress.chunk in mngr.all_steps():  # stopped before a chunk ran: saved already
      return
    with runtime.quiet_stderr(stay_on=(OSError,)):
      checkpoint.save(mngr, progress.chunk, st, static, hparams,
                      {"sweep": progress.to_json(), "ended": _ended(ctx, tr, progress),
                       "record": record})
    ctx.stop.hint = (f"; checkpoint {checkpoint.path(mngr, progress.chunk)}; continue with: "
                     f"{PROG} --resume {shlex.quote(ctx.run_dir)}")

  state, hist = sweep.run(sw, ctx.n_chunks, on_chunk=on_chunk, state=state,
                          check_finite="flag", time_limit_s=args.time_limit, progress=pr,
                          stop=ctx.stop, save=save, checkpoint_every=args.checkpoint_every)
  chunks_done = len(hist.metrics.get("env_steps", ()))
  stopped = hist.stopped
  if not chunks_done:  # stopped before its first chunk: nothing to report yet
    return False
  if args.save_params and not stopped:  # mu(x)'s parameters and batch-norm moments
    _save_params(ctx.run_dir, p_i, state, members.n)
  _add_rows(ctx, p_i, static_label, hist, record, rows, sw=sw)
  prog = rows["programs"][-1]
  if hist.out_of_time:
    ctx.say(f"{tag}: time limit: stopped after {chunks_done}/{ctx.n_chunks} chunks "
            f"({prog['episodes_done']:.0f} episodes); --resume {shlex.quote(ctx.run_dir)} "
            f"trains it on")
  ctx.say(f"{tag}: compiled in {compile_s:.1f} s{cached.suffix()}, trained in "
          f"{hist.wall_s:.1f} s ({prog['aggregate_env_steps_per_s']:.0f} env-steps/s "
          f"aggregate)")
  board.finish(rows["idents"][-members.n:], rows["summary"][-members.n:])
  return not stopped


def _trainer(cfg: TrainConfig):
  """A program's trainer: each member stops at its --episodes N-th episode where episodes
  end early (elsewhere, and with --env-steps, the program as it always was)."""
  from jaxnaf.training import trainer

  limit = trainer.episode_limit(cfg)
  return trainer.make(cfg, episode_limit=limit) if limit else trainer.make(cfg)


def _ended(ctx: Context, tr, pr) -> bool:
  """The program has trained its length (pr: its sweep.Progress): every chunk, or where
  members stop at their episode counts, every member's episodes."""
  return pr.chunk >= ctx.n_chunks or bool(tr.episode_limit
                                           and pr.episodes >= tr.episode_limit)


def _members_record(pl: Plan) -> dict:
  """The 'hparams' a sweep program's checkpoint is written under: every member's."""
  return {"settings": [h._asdict() for h in pl.settings], "seeds": pl.seeds}


def _progress_bar(ctx: Context, tag: str, board):
  import numpy as np

  best_seen, t_run = [-math.inf], [time.perf_counter()]
  if ctx.bar is not None:
    ctx.bar[0].update(ctx.bar[1], prog=f"{tag}: compiling")

  def on_chunk(chunk, m, test):
    board.chunk(m, test)
    if ctx.tracker is not None:
      ctx.tracker.log(board.scalars(m, test), int(m["env_steps"][0]))
    if test is not None and np.isfinite(test).any():
      best_seen[0] = max(best_seen[0], float(np.nanmax(test)))
    steps = float(np.sum(m["env_steps"], dtype=np.float64))  # members stop on their own
    rate = steps / max(time.perf_counter() - t_run[0], 1e-9)
    if ctx.bar is not None:
      ctx.bar[0].update(ctx.bar[1], advance=1, prog=tag, best=f"{best_seen[0]:.1f}",
                        rate=rate)
    elif ctx.mode in ("plain", "jsonl"):
      line = _chunk_summary(m, test, rate)
      if ctx.mode == "plain":
        t = line.pop("test_return")
        ctx.say(runlog.chunk_line(chunk, ctx.n_chunks, line, t, prefix=f"{tag}: ")
                + f" (mean over members; best test {best_seen[0]:.2f})")
      else:
        print(runlog.event(ctx.mode, "chunk", program=tag, chunk=chunk + 1,
                           chunks=ctx.n_chunks, best_test_return=best_seen[0], **line),
              flush=True)
  return on_chunk


def _chunk_summary(m: dict, test, rate: float) -> dict:
  """A sweep chunk's line (members' means; env steps per member, env-steps/s over all)."""
  import numpy as np

  mean = lambda v: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")  # noqa: E731
  return {"episodes": mean(m["episodes"]), "env_steps": float(m["env_steps"][0]),
          "env_steps_per_s": rate, "train_return": mean(m["train_return"]),
          "test_return": None if test is None else mean(np.asarray(test, float))}


def _save_params(run_dir: str, p_i: int, state, n: int) -> None:
  """params-P.npz: mu(x)'s parameters, batch-norm moments and --obs-norm's observation
  moments, leaves [members, ...] (leaf order: jax.tree.leaves), for jaxnaf-eval --member."""
  import jax
  import numpy as np

  ls = state.learner
  params, stats, obs = distributed.host((jax.tree.leaves(ls.params), jax.tree.leaves(ls.stats),
                                         jax.tree.leaves(ls.obs)))
  if not distributed.primary():
    return
  arrays = {**{f"leaf{j}": np.asarray(v)[:n] for j, v in enumerate(params)},
            **{f"stats{j}": np.asarray(v)[:n] for j, v in enumerate(stats)},
            **{f"obs{j}": np.asarray(v)[:n] for j, v in enumerate(obs)}}

  def write(tmp):
    with open(tmp, "wb") as f:  # a file object: savez would append .npz to a name
      np.savez(f, **arrays)
  rundir.write_atomically(_params_path(run_dir, p_i), write)


def _params_path(run_dir: str, p_i: int) -> str:
  return os.path.join(run_dir, f"params-{p_i}.npz")


def _add_rows(ctx: Context, p_i: int, static_label: dict, hist, record: dict, rows: dict,
              sw=None) -> None:
  """Program p_i's rows: per member and chunk (members), per test (evals), per member
  (summary), and its record in sweep.json (programs). Where each member stopped at its
  episode count, its rows end with the chunk in which it did, as its own run's would."""
  import numpy as np

  from jaxnaf.training import sweep, trainer

  pl, members, n = ctx.pl, ctx.members, ctx.members.n
  cfg = pl.configs[p_i]
  limit = sw.trainer.episode_limit if sw else trainer.episode_limit(cfg)
  best, at = sweep.member_summary(hist)
  env_steps = float(hist.metrics["env_steps"][-1][0])
  all_steps = float(np.sum(hist.metrics["env_steps"][-1])) if limit else env_steps * n
  chunks_done = len(hist.metrics["env_steps"])
  ended = chunks_done >= ctx.n_chunks or bool(
      limit and np.min(hist.metrics["episodes"][-1]) >= limit)
  wall = max(hist.wall_s, 1e-9)
  rows["programs"].append(dict(
      record, program=p_i, config=dataclasses.asdict(cfg),
      episodes_done=float(hist.metrics["episodes"][-1][0]),
      stopped_at_time_limit=not ended, wall_s=hist.wall_s, members=n,
      padded_members=sw.members.n if sw else n, devices=sw.devices if sw else None,
      aggregate_env_steps_per_s=all_steps / wall,
      per_member_env_steps_per_s=all_steps / n / wall if limit else env_steps / wall,
      diverged=len(hist.diverged or {})))
  nonfinite = hist.diverged or {}
  done, skipped = hist.metrics["updates"][-1], hist.metrics["nonfinite"][-1]
  for i in range(n):
    ident = {"program": p_i, "member": i, "setting": int(members.setting[i]),
             "seed": int(members.seeds[i]), **{k: _fmt(v) for k, v in static_label.items()},
             **{name: float(pl.settings[members.setting[i]][j])
                for j, name in enumerate(HParams._fields)}}
    rows.setdefault("idents", []).append(ident)
    own = [k for k in range(len(hist.eval_episodes)) if not np.isnan(hist.eval_episodes[k, i])]
    # A test's chunk: its env steps (the same in every member), or where members stop at
    # their own counts, the member's episodes (they grow with every chunk it trains).
    at_test = ({float(hist.eval_episodes[k, i]): k for k in own} if limit else
               {float(hist.eval_env_steps[k]): k for k in own})
    steps_at = {}  # test -> the member's env steps there
    for c in range(chunks_done):
      row = dict(ident, chunk=c, **{k: float(v[c][i]) for k, v in hist.metrics.items()})
      k = at_test.get(row["episodes" if limit else "env_steps"])
      if k is not None and k not in steps_at:
        row["test_return"] = float(hist.test_returns[k, i])
        steps_at[k] = row["env_steps"]
      rows["members"].append(row)
      if limit and row["episodes"] >= limit:  # its run ends with this chunk
        break
    for k in own:
      rows["evals"].append(dict(ident, episodes=float(hist.eval_episodes[k, i]),
                                env_steps=steps_at.get(k, float(hist.eval_env_steps[k])),
                                test_return=float(hist.test_returns[k, i])))
    total = float(done[i] + skipped[i])
    rets = hist.test_returns[own, i]
    rows["summary"].append(dict(ident, best_test_return=float(best[i]),
                                episodes_to_within_5pct_of_best=float(at[i]),
                                final_test_return=float(rets[-1]),
                                first_test_return=float(rets[0]),
                                # as jaxnaf-train's: training never beat its first test
                                best_at_first_test=bool(len(rets) > 1
                                                        and rets[0] >= np.nanmax(rets[1:])),
                                diverged_at_chunk=nonfinite.get(i, ""),
                                skipped_fraction=float(skipped[i]) / total if total else 0.0))
    setting = " ".join(f"{k}={_fmt(ident[k])}" for k in _label_keys(pl))
    if i in nonfinite:
      ctx.say(f"{PROG}: warning: the member with {setting} seed {ident['seed']} diverged "
              f"after chunk {nonfinite[i]} (its state went non-finite; its results end "
              f"there, the other members trained on)")
    elif diverged(rows["summary"][-1]):
      ctx.say(f"{PROG}: warning: the member with {setting} seed {ident['seed']} diverged: "
              f"{float(skipped[i]):.0f} of {total:.0f} updates "
              f"({100 * rows['summary'][-1]['skipped_fraction']:.1f}%) were skipped for a "
              f"non-finite loss or gradient; it holds no trained policy")


def diverged(summary_row: dict) -> bool:
  """A member diverged: its state went non-finite, or (as jaxnaf-train judges a run) more
  than cli.DIVERGED_FRACTION of its updates were skipped for a non-finite loss."""
  return (summary_row.get("diverged_at_chunk", "") != ""
          or summary_row.get("skipped_fraction", 0.0) > cli.DIVERGED_FRACTION)


def _label_keys(pl: Plan) -> list[str]:
  return pl.static_swept + (pl.hp_swept or ["lr", "noise_scale"])


# How results.md, results.csv and the printed table order the settings.
RANKING = ("ranked by the mean over seeds of each member's best test return (the paper's "
           "metric), beside the mean of its final test return; ± is the 95% Student-t "
           "interval over seeds")
FEW_SEEDS = 3  # below this many seeds a setting's interval and rank get a warning


def tabulate(pl: Plan, summary_rows: list[dict]) -> list[dict]:
  """Per (program, setting): mean and 95% CI over seeds of the best and the final test
  return, the members whose best was their first test, the diverged members' seeds;
  ranked by the best test return's mean (RANKING)."""

  groups: dict = {}
  for r in summary_rows:
    groups.setdefault((r["program"], r["setting"]), []).append(r)
  out = []
  for (p_i, s_i), rows in groups.items():
    b, bh = report.mean_ci([r["best_test_return"] for r in rows])
    f, fh = report.mean_ci([r["final_test_return"] for r in rows])
    e, eh = report.mean_ci([r["episodes_to_within_5pct_of_best"] for r in rows])
    bad = [r for r in rows if diverged(r)]
    res = {k: rows[0][k] for k in _label_keys(pl)}
    res.update(program=p_i, setting=s_i, seeds=len(rows), diverged=len(bad),
               diverged_seeds=" ".join(str(r["seed"]) for r in bad),
               best_at_first_test=sum(bool(r.get("best_at_first_test")) for r in rows),
               best_test_return_mean=b, best_test_return_ci95=bh,
               final_test_return_mean=f, final_test_return_ci95=fh,
               episodes_to_5pct_mean=e, episodes_to_5pct_ci95=eh)
    out.append(res)
  out.sort(key=lambda r: (-r["best_test_return_mean"] if r["best_test_return_mean"] ==
                          r["best_test_return_mean"] else math.inf, r["episodes_to_5pct_mean"]))
  return out


def _pm(m, h) -> str:
  return f"{m:.1f}" if h != h else f"{m:.1f} ± {h:.1f}"


def markdown(pl: Plan, results: list[dict]) -> str:
  """The results table, then its notes (`notes`): the ranking and every warning."""
  keys = _label_keys(pl)
  head = ["rank"] + keys + ["seeds", "best test return", "final test return",
                            "episodes to 5%", "best at first test", "diverged"]
  table = report.markdown_table(head, [
      [str(i + 1)] + [_fmt(r[k]) for k in keys] + [
          str(r["seeds"]),
          _pm(r["best_test_return_mean"], r["best_test_return_ci95"]),
          _pm(r["final_test_return_mean"], r["final_test_return_ci95"]),
          _pm(r["episodes_to_5pct_mean"], r["episodes_to_5pct_ci95"]),
          f"{r['best_at_first_test']} of {r['seeds']}" if r["best_at_first_test"] else "-",
          f"seed {r['diverged_seeds'].replace(' ', ', ')}" if r["diverged"] else "-"]
      for i, r in enumerate(results)])
  return "\n".join(table + [""] + notes(pl, results))


def notes(pl: Plan, results: list[dict]) -> list[str]:
  """The table's notes: the ranking statistic, and a line for each thing that makes a
  row mean less than it seems (few seeds, a best at the first test, diverged members)."""
  keys = _label_keys(pl)
  name = lambda r: " ".join(f"{k}={_fmt(r[k])}" for k in keys)  # noqa: E731
  out = [f"Settings are {RANKING}. \"best at first test\": members whose best test was "
         f"their first, after the first chunk (training never beat a barely trained policy)."]
  few = [r for r in results if r["seeds"] < FEW_SEEDS]
  if few:
    out.append(f"Warning: {len(few)} of {len(results)} settings have fewer than "
               f"{FEW_SEEDS} seeds ({', '.join(sorted({str(r['seeds']) for r in few}))}): "
               f"their intervals rest on so few values that the ranks are not reliable.")
  first = [r for r in results if r["best_at_first_test"]]
  if first:
    out.append("Warning: training never beat the first test in " + "; ".join(
        f"{name(r)} ({r['best_at_first_test']} of {r['seeds']} seeds)" for r in first) + ".")
  bad = [r for r in results if r["diverged"]]
  if bad:
    out.append("Warning: diverged members (their results end where their state went "
               "non-finite): " + "; ".join(f"{name(r)} seed {r['diverged_seeds']}"
                                           for r in bad) + ".")
  return out


def _record(argv, pl: Plan, programs: list, status: str, vers=None) -> dict:
  """sweep.json: the command (its argv re-plans the sweep on --resume), the plan, each
  program's record, and whether the sweep is running, stopped (by a signal), time-limit
  (a program stopped at --time-limit: --resume trains on) or complete."""
  return {"command": f"{PROG} " + " ".join(map(shlex.quote, argv)), "argv": list(argv),
          "status": status, "settings": [h._asdict() for h in pl.settings], "seeds": pl.seeds,
          "static_swept": pl.static_swept, "hparams_swept": pl.hp_swept,
          "episodes": pl.episodes, "programs": programs, "versions": vers}


# What a complete sweep's directory holds beside sweep.json (and params-P.npz for each
# program with --save-params); a resume of a complete sweep rebuilds whichever is missing.
OUTPUTS = ("members.csv", "evals.csv", "summary.csv", "results.csv", "results.md",
           "curves.png")


def write(run_dir, argv, pl, rows, results, vers, status: str = "complete"):
  """Every results file, each written atomically: members.csv, evals.csv, summary.csv,
  results.csv / results.md, curves.png, and LAST sweep.json with its status, so that
  "complete" is never on disk before the files it vouches for."""
  for name in ("members", "evals", "summary"):
    report.write_csv(os.path.join(run_dir, f"{name}.csv"), rows[name])
  report.write_csv(os.path.join(run_dir, "results.csv"), results)
  rundir.write_text(os.path.join(run_dir, "results.md"),
                    f"Mean ± 95% CI over {len(pl.seeds)} seeds, best first.\n\n"
                    + markdown(pl, results) + "\n")
  if rows["evals"]:
    plot(os.path.join(run_dir, "curves.png"), pl, rows["evals"], results)
  rundir.write_json(os.path.join(run_dir, "sweep.json"),
                    json.loads(json.dumps(_record(argv, pl, rows["programs"], status, vers),
                                          default=float)))


def missing_outputs(run_dir: str, saved_args, n_programs: int) -> list[str]:
  """The results files a complete sweep in `run_dir` should hold and does not."""
  names = list(OUTPUTS) + ([f"params-{p}.npz" for p in range(n_programs)]
                           if saved_args.save_params else [])
  return [n for n in names if not os.path.isfile(os.path.join(run_dir, n))]


def plot(path, pl, eval_rows, results, top: int = 10):
  """Mean test return per setting over seeds (band: min-max), the `top` best settings."""
  # A Figure without pyplot: no backend is chosen or changed (a notebook's stays).
  from matplotlib.figure import Figure

  from jaxnaf.infra.report import aligned_curve

  keys = _label_keys(pl)
  fig = Figure(figsize=(7, 4.5))
  ax = fig.subplots()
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
  rundir.write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))


# What a --resume may give beside it: how to run, never what to train.
RESUME_OPTIONS = ("quiet", "checkpoint_every", "keep_checkpoints", "compile_cache", "time_limit",
                  "coordinator", "num_processes", "process_id", "peer_timeout")


def _flag(name: str) -> str:
  """The option a user types for `name` (the cache option is only ever turned off)."""
  return "--no-compile-cache" if name == "compile_cache" else options.flag(name)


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
  for name in ("checkpoint_every", "keep_checkpoints"):
    if getattr(args, name) < 0:
      raise UsageError(f"{name}: must be >= 0, got {getattr(args, name)}")
  launch = distributed.setup(args)
  if launch is not None:
    lock_per_process(launch)  # before a resume looks at the run directory's lock
  if args.resume:
    if (got := resumed(args, argv)) is None:
      return 0
    args, argv = got
  if launch is not None:
    multiprocess_args(args)
  configure_cpu(args.devices, args.threads)  # before JAX starts its CPU client
  if launch is not None:
    distributed.initialize(launch, PROG)
  compile_cache.enable(disable=not args.compile_cache)
  return run(args, plan(args), distributed.strip(argv))


# --- several processes (jaxnaf.training.distributed) ---------------------------------------


def multiprocess_args(args) -> None:
  """What a sweep over several processes refuses (the resumed command's options too)."""
  if args.time_limit is not None:  # each process's clock would stop it at another chunk
    raise UsageError("time-limit: not available over several processes (each would stop "
                     "at its own chunk); use --episodes, or stop them with a signal")


def lock_per_process(launch: distributed.Setup) -> None:
  """Each process holds its own lock on the run directory while it runs: RUN_DIR/.lock
  (process 0) or .lock-I."""
  rank = launch.process_id if launch.process_id is not None else int(
      os.environ.get("SLURM_PROCID", "0"))
  if rank:
    rundir.LOCK = f"{rundir.LOCK}-{rank}"


def check_layout(meta: dict, sw, where: str) -> None:
  """Refuses (one line) a checkpoint whose padded member count differs from this launch's:
  members are re-sharded over another device or process count only when they pad alike."""
  saved = meta["leaves"][0][1][0] if meta.get("leaves") and meta["leaves"][0][1] else None
  if saved is not None and saved != sw.members.n:
    raise UsageError(f"resume: checkpoint {where} holds {saved} members (padded) and "
                     f"{sw.devices} devices pad them to {sw.members.n}; resume on a device "
                     f"count that {saved} members split over evenly")


def _board(run_dir: str, p_i: int, n: int, purge_step):
  """The TensorBoard runs: written by process 0 (every process holds every member's
  numbers), none elsewhere."""
  if distributed.primary():
    return runlog.SweepBoard(run_dir, p_i, n, purge_step=purge_step)
  return _NoBoard()


class _NoBoard:
  def chunk(self, m, test) -> None:
    pass

  def finish(self, members, summaries) -> None:
    pass


def entry() -> None:
  """The console script: main(), then runtime.exit_process."""
  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
