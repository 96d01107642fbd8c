"""jaxnaf-sweep's session: each compiled program of a sweep in turn, over the pieces every
command shares (`jaxnaf.training.session`): restore or init, one compile (`Sweep.compile`:
`.lower().compile()`), the chunk loop (`sweep.run` over `driver.run`), checkpoints and the
resume hint, with the recorders (TensorBoard, W&B, the progress bar or chunk lines)
passed in; then the results files (`jaxnaf.infra.sweep_report`). NOT a jittable function.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shlex
import signal
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from jaxnaf import options
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import compile_cache, rundir, runlog, runtime
from jaxnaf.infra.report import DIVERGED_FRACTION
from jaxnaf.infra.sweep_report import (
  PROG,
  RANKING,
  Plan,
  _fmt,
  _label_keys,
  _record,
  diverged,
  markdown,
  notes,
  tabulate,
  write,
)
from jaxnaf.training import distributed, driver, memory, session

UsageError = runtime.UsageError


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

  options.member_batch(args.member_batch)  # checked before anything is written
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
          f"non-finite state, or more than {100 * DIVERGED_FRACTION:.0f}% of the updates "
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
                    member_batch=options.member_batch(args.member_batch))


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

  from jaxnaf.training import sweep

  args, pl, members = ctx.args, ctx.pl, ctx.members
  static_label = {k: getattr(cfg, k) for k in pl.static_swept}
  tag = f"program {p_i + 1}/{len(pl.configs)}" + (
      " (" + " ".join(f"{k}={_fmt(v)}" for k, v in static_label.items()) + ")"
      if static_label else "")
  ckpt = session.Checkpoints(PROG, ctx.run_dir, _program_dir(ctx.run_dir, p_i),
                             args.keep_checkpoints, dataclasses.asdict(cfg),
                             _members_record(pl), ctx.stop)
  meta = ckpt.meta()
  if meta is not None and meta["progress"]["ended"]:  # done in an earlier session
    if args.save_params and not os.path.exists(_params_path(ctx.run_dir, p_i)):
      # killed between its final checkpoint and params-P.npz: written from the checkpoint
      sw = _make_sweep(args, _trainer(cfg), members)
      state, _ = ckpt.restore(jax.eval_shape(sw.init))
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
    check_layout(meta, sw, ckpt.path(ckpt.latest))
    state, meta = ckpt.restore(jax.eval_shape(sw.init))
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
    ckpt.save(progress.chunk, st, {"sweep": progress.to_json(),
                                   "ended": _ended(ctx, tr, progress), "record": record})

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

