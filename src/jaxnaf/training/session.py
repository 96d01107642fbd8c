"""One session under every command: the impure life of a run in one process.

    restore or init -> compile (`.lower().compile()`) -> `driver.run` -> checkpoint and
    the resume hint

with the recorders (run log, TensorBoard, video, progress bar) passed in. `Checkpoints`
is the part every command shares (a single run's RUN_DIR, a sweep program's
RUN_DIR/program-P): the latest checkpoint's meta checked against the configuration, a
quiet restore, a save that skips a step already written and says how to resume.
`driver.compile` / `driver.compile_later` are the one compile path. `train` is
jaxnaf-train's and the Python API's run: a `TrainSession` over them; jaxnaf-sweep's
programs run over the same pieces (`jaxnaf.training.sweep_session`).

Checkpoints hold the whole TrainState and the driver's progress: every
--checkpoint-every chunks, at the end, and when SIGINT or SIGTERM arrives (the current
chunk finishes first; a second signal ends the process at once). A resumed run continues
from the latest one exactly as if never stopped: same state, PRNG streams, metrics.csv
rows and evaluation schedule, same run options. One process at a time owns a run
directory (`jaxnaf.infra.rundir`). NOT a jittable function: nothing here runs per env step.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shlex
import signal
import sys
import time

from jaxnaf import options
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import compile_cache, report, rundir, runlog, runtime, videos
from jaxnaf.training import driver, memory

UsageError = runtime.UsageError
DIVERGED_FRACTION = report.DIVERGED_FRACTION


# --- compiling a run's programs -----------------------------------------------------------


def compile_fns(tr, state):
  """(train_step donating its state, evaluate), compiled for `state`'s shapes; evaluate is
  a `runtime.Background` lowered from the shapes alone, as the step's first call donates
  the state's buffers."""
  import jax

  return (driver.compile(tr.train_step, state, donate=True),
          driver.compile_later(tr.evaluate, driver.shapes(state), jax.random.PRNGKey(0)))


# --- checkpoints and the resume hint --------------------------------------------------------


def resume_hint(prog: str, mngr, step: int, run_dir: str) -> str:
  """What a stopped run's last line adds: its checkpoint and the command that continues."""
  from jaxnaf.training import checkpoint

  return (f"; checkpoint {checkpoint.path(mngr, step)}; continue with: {prog} "
          f"--resume {shlex.quote(run_dir)}")


class Checkpoints:
  """The checkpoints of one session's state in `where` (RUN_DIR or a sweep's program
  directory), written under `static` / `hparams` (what a restore checks); `stop.hint`
  says after each save how to resume `run_dir` with `prog`. Saves a killed process left
  half-written are removed first."""

  def __init__(self, prog: str, run_dir: str, where: str, keep: int, static: dict,
               hparams: dict, stop: driver.StopSignals):
    from jaxnaf.training import checkpoint

    self.prog, self.run_dir, self.static, self.hparams, self.stop = (
        prog, run_dir, static, hparams, stop)
    rundir.remove_stale_tmp(checkpoint.directory(where))
    self.steps = checkpoint.steps(where)
    self.mngr = checkpoint.LazyManager(where, keep=keep)

  @property
  def latest(self) -> int | None:
    return self.steps[-1] if self.steps else None

  def meta(self) -> dict | None:
    """The latest checkpoint's meta, checked against the configuration (CheckpointError
    otherwise); None when there is none."""
    from jaxnaf.training import checkpoint

    if self.latest is None:
      return None
    meta = checkpoint.read_meta(self.mngr, self.latest)
    checkpoint.check_config(meta, self.static, self.hparams, self.path(self.latest))
    return meta

  def path(self, step: int) -> str:
    from jaxnaf.training import checkpoint

    return checkpoint.path(self.mngr, step)

  def restore(self, template) -> tuple:
    """(state, meta) of the latest checkpoint, `template` its shapes; sets the hint."""
    from jaxnaf.training import checkpoint

    # A corrupt checkpoint's late library callbacks print tracebacks: see quiet_stderr.
    with runtime.quiet_stderr(stay_on=(checkpoint.CheckpointError,)):
      state, meta = checkpoint.restore(self.mngr, self.latest, template, self.static,
                                       self.hparams)
    self.stop.hint = resume_hint(self.prog, self.mngr, self.latest, self.run_dir)
    return state, meta

  def save(self, step: int, state, progress: dict) -> None:
    """Checkpoint `step` (chunks done) with the driver's `progress` record; nothing when a
    signal stopped the loop before a chunk ran (saved already)."""
    from jaxnaf.training import checkpoint

    if step in self.mngr.all_steps():
      return
    # A failed write (a full disk) prints asyncio tracebacks from tensorstore's threads
    # before and after it raises: the one error line is all that reaches the terminal.
    with runtime.quiet_stderr(stay_on=(OSError,)):
      checkpoint.save(self.mngr, step, state, self.static, self.hparams, progress)
    self.stop.hint = resume_hint(self.prog, self.mngr, step, self.run_dir)

  def guard(self, state, chunk: int, before_raise=lambda: None) -> None:
    """The non-finite guard: a state holding NaN or inf is never saved; the error names
    the last good checkpoint (`before_raise()` first: close the log)."""
    from jaxnaf.training import checkpoint

    try:
      checkpoint.check_finite(state)
    except checkpoint.NonFiniteError as e:
      before_raise()
      last = self.mngr.latest_step()
      raise checkpoint.NonFiniteError(
          f"{e} after chunk {chunk + 1}; not saved; last good checkpoint: "
          + (checkpoint.path(self.mngr, last) if last is not None else "none")) from None


# --- a single run (jaxnaf-train, jaxnaf.train) ----------------------------------------------

PROG = "jaxnaf-train"


def load_run(run_dir: str, what: str) -> tuple[TrainConfig, HParams, dict]:
  """(config, hparams, the whole record) of RUN_DIR/config.json; UsageError naming `what`
  (the option that named the directory) when it is missing or unreadable."""
  if not os.path.isdir(run_dir):
    raise UsageError(f"{what}: no run directory {run_dir!r}")
  path = os.path.join(run_dir, "config.json")
  if not os.path.isfile(path):
    raise UsageError(f"{what}: {run_dir} has no config.json (not a jaxnaf-train run directory)")
  try:
    with open(path) as f:
      saved = json.load(f)
    return (TrainConfig(**options.from_saved(saved["config"])), HParams(**saved["hparams"]),
            saved)
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise UsageError(f"{what}: {path} is unreadable ({type(e).__name__}: {e})")


def default_run_dir(cfg: TrainConfig) -> str:
  """runs/ENV-ALGO-TIME (a package.module:factory env: its factory's name)."""
  env = cfg.env.rsplit(":", 1)[-1]
  return os.path.join("runs", f"{env}-{cfg.algo}-{time.strftime('%Y%m%d-%H%M%S')}")


def train(args, cfg: TrainConfig, hp: HParams, at_once: bool = True, on_chunk=None) -> int:
  """Trains (with args.resume: continues) one run; returns the exit code. args: the run
  options (`options.RUN`) with run_dir and resume; at_once: see driver.StopSignals;
  on_chunk(metrics): after each chunk's row is written."""
  run_dir = args.resume or args.run_dir or default_run_dir(cfg)
  return driver.in_run_dir(PROG, run_dir,
                           lambda stop: _train(args, cfg, hp, stop, run_dir, on_chunk),
                           at_once=at_once)


def _train(args, cfg: TrainConfig, hp: HParams, stop: driver.StopSignals,
           run_dir: str, on_chunk=None) -> int:
  """Checks the run directory (and with --resume the checkpoint, before building
  anything: a mismatch or a finished run is quick), then trains the run's chunks."""
  from jaxnaf.training import checkpoint

  resume = bool(args.resume)
  session = TrainSession(args, cfg, hp, stop, run_dir, on_chunk)
  saved_steps = session.ckpt.steps
  if not resume and saved_steps:
    raise UsageError(f"run-dir: {run_dir} already holds a run's checkpoints; continue it "
                     f"with --resume {shlex.quote(run_dir)} or choose another --run-dir")
  if resume and not saved_steps:
    raise UsageError(f"resume: no checkpoint in {checkpoint.directory(run_dir)}")
  if resume:
    meta = session.resume_meta()
    done, target, n_chunks = meta["progress"]["chunk"], cfg.episode_target(), session.n_chunks
    # Real episodes done (older checkpoints lack them: T-step blocks).
    episodes_done = meta["progress"].get("episodes", done * cfg.chunk_episodes)
    if done > n_chunks or (target and episodes_done > target):
      if cfg.env_steps:
        raise UsageError(f"env_steps: {run_dir} has trained "
                         f"{done * cfg.chunk_episodes * cfg.horizon_t()} env steps; "
                         f"--env-steps {cfg.env_steps} is fewer (a resumed run can only be "
                         f"extended)")
      raise UsageError(f"episodes: {run_dir} has trained {episodes_done:.0f} episodes; "
                       f"--episodes {target} is fewer (a resumed run can only be extended)")
    if done == n_chunks or (target and episodes_done >= target):
      return _complete(cfg, run_dir, meta["progress"])
  return session.run(restore=resume)


class TrainSession:
  """One process's share of a run: build, restore or init, compile, then chunk by chunk
  train, guard, test, log and checkpoint until the run ends or a signal stops it.

  `progress` is the driver's record checkpointed with the state (metrics.csv holds
  `chunk` rows; `evals` the test history; `wall_s` every session's training time)."""

  def __init__(self, args, cfg: TrainConfig, hp: HParams, stop: driver.StopSignals,
               run_dir: str, on_chunk=None):
    self.args, self.cfg, self.hp, self.stop, self.run_dir = args, cfg, hp, stop, run_dir
    self.on_chunk = on_chunk
    self.static = dataclasses.asdict(cfg)
    self.hparams = {k: float(v) for k, v in hp._asdict().items()}
    # "episodes" (real episodes done) is absent from older checkpoints: not required.
    self.progress = {"chunk": 0, "next_eval": 0, "evals": [], "wall_s": 0.0, "episodes": 0.0}
    self.ckpt = Checkpoints(PROG, run_dir, run_dir, args.keep_checkpoints, self.static,
                            self.hparams, stop)
    self.tr = self.log = self.step = self.pending_evaluate = self.recorder = None
    self.evaluate = self.clock = self.m = None  # m: the last chunk's metrics
    self.evals: list = []  # (episodes, env_steps, mean test return) per test

  @functools.cached_property
  def n_chunks(self) -> int:
    return self.cfg.n_chunks(self.cfg.horizon_t())

  def resume_meta(self) -> dict:
    """The latest checkpoint's meta, checked against the run's configuration and for the
    driver's progress record (CheckpointError otherwise)."""
    from jaxnaf.training import checkpoint

    meta = self.ckpt.meta()
    if not isinstance(meta.get("progress"), dict) or (
        set(self.progress) - set(meta["progress"]) - {"episodes"}):
      raise checkpoint.CheckpointError(f"checkpoint {self.ckpt.path(self.ckpt.latest)} lacks "
                                       f"the driver's progress ({', '.join(self.progress)})")
    return meta

  def run(self, restore: bool) -> int:
    import jax

    from jaxnaf.training import trainer

    cfg, args = self.cfg, self.args
    key = jax.random.PRNGKey(cfg.seed)
    # --episodes N where episodes end early: the step stops at the N-th episode's end
    # (elsewhere the program as it always was).
    limit = trainer.episode_limit(cfg)
    self.tr = tr = trainer.make(cfg, episode_limit=limit) if limit else trainer.make(cfg)
    state = None
    if restore:
      template = jax.eval_shape(tr.init, key, self.hp)
      memory.check_train(template, cfg.buffer_capacity)
      state, meta = self.ckpt.restore(template)
      self.progress = meta["progress"]
    chunk, T = self.progress["chunk"], tr.task.horizon
    self.log = runlog.RunLogger(
        self.run_dir, cfg, self.hp, quiet=args.quiet,
        total_steps=self.n_chunks * tr.steps_per_chunk,
        resume_rows=chunk if state is not None else None,
        completed_steps=chunk * tr.steps_per_chunk,
        run_options=options.run_record(args), log_format=args.log_format,
        n_chunks=self.n_chunks,
        tracker=runlog.Tracker(self.run_dir, os.path.basename(os.path.abspath(self.run_dir)),
                               {**self.static, **self.hparams}) if args.wandb else None)
    self.log.info(f"{cfg.env} ({tr.task.backend}, T={T}, obs {tr.task.obs_size}, act "
                  f"{tr.task.action_size}) {cfg.algo}: {self._length(tr)} -> {self.run_dir}"
                  + (f" (resumed at chunk {chunk})" if state is not None else ""))
    state = self._compile(key, state)
    return self._chunks(state)

  def _length(self, tr) -> str:
    """The run's length as the start line gives it."""
    steps = self.n_chunks * tr.steps_per_chunk
    if self.cfg.env_steps:
      return f"{steps} env steps ({self.n_chunks} chunks of {tr.steps_per_chunk})"
    n, T = self.cfg.episode_target(), tr.task.horizon
    if tr.task.terminates:
      return (f"{n} episodes of up to {T} steps (chunks of at most {tr.steps_per_chunk} env "
              f"steps; training stops where the {n}th ends)")
    return f"{n} episodes of {T} steps"

  def _compile(self, key, state):
    """init (a fresh run) and the step; the test episodes compile in the background."""
    import jax

    t0 = time.perf_counter()
    with compile_cache.Watch() as cached:
      if state is None:
        lowered = jax.jit(self.tr.init).lower(key, self.hp)
        memory.check_train(lowered.out_info, self.cfg.buffer_capacity)
        state = lowered.compile()(key, self.hp)
      self.step, self.pending_evaluate = compile_fns(self.tr, state)
      self.recorder = videos.Recorder(self.tr, driver.shapes(state), self.run_dir,
                                      self.args.video_every, self.log.info) \
          if self.args.video_every else None
    self.log.info(f"compiled in {time.perf_counter() - t0:.1f} s{cached.suffix()}")
    return state

  def _chunks(self, state) -> int:
    """The chunk loop (`driver.run`), the final checkpoint, and the run's end (or stop)."""
    self.evals = [tuple(e) for e in self.progress["evals"]]
    pr = driver.Progress(self.progress["chunk"], self.progress["next_eval"],
                         self.progress["wall_s"], self.progress.get("episodes", 0.0))
    self.clock = driver.Clock(pr.wall_s)  # this session's training, and every session's
    plan = driver.Plan(self.n_chunks, self.cfg.chunk_episodes, self.cfg.eval_every,
                       self.args.time_limit or None, self.args.checkpoint_every,
                       episodes=self.cfg.episode_target())
    state, out = driver.run(
        self.step, state, pr, plan, test=self._test, on_chunk=self._log_chunk,
        guard=lambda st, c: self.ckpt.guard(st, c, self.log.close), stop=self.stop,
        save=lambda st, final: self.ckpt.save(pr.chunk, st, {
            "chunk": pr.chunk, "next_eval": pr.next_eval, "evals": self.evals,
            "wall_s": pr.wall_s, "episodes": pr.episodes}),
        clock=self.clock)
    if self.recorder is not None:
      self.recorder.finish()
    if out.stopped:
      self.log.close()
      print(f"{PROG}: stopped by {signal.Signals(self.stop.signum).name} after chunk "
            f"{pr.chunk} of {self.n_chunks}{self.stop.hint}", file=sys.stderr, flush=True)
      return 128 + self.stop.signum
    summary = summarize(self.cfg, self.m, self.evals, self.run_dir,
                        stopped_at_time_limit=out.out_of_time)
    if out.out_of_time:
      self.log.info(f"time limit: {options.show_duration(self.args.time_limit)} of training "
                    f"reached after chunk {pr.chunk} of {self.n_chunks}; continue with: "
                    f"{PROG} --resume {shlex.quote(self.run_dir)} --time-limit DURATION")
    self.log.finish(summary, self.evals)
    return verdict(summary)

  def _log_chunk(self, chunk: int, m: dict, test) -> None:
    """The chunk's row (metrics.csv, TensorBoard, the progress bar), its test included."""
    m = {k: float(v) for k, v in m.items()}
    if test is not None:
      m["test_return"] = float(test.mean())
      self.evals.append((m["episodes"], m["env_steps"], m["test_return"]))
    if m["nonfinite"] > 0 and not all(map(math.isfinite, (m["loss"], m["q"]))):
      self.log.info(f"warning: non-finite loss at chunk {chunk}")
    m["wall_s"] = elapsed = self.clock.total()
    m["env_steps_per_s"] = m["env_steps"] / elapsed
    self.log.chunk(m)
    self.m = m
    if self.on_chunk is not None:
      self.on_chunk(dict(m))

  def _test(self, state, chunk: int):
    """The test episodes after `chunk` (`driver.test_key`): their returns [E]."""
    import numpy as np

    if self.evaluate is None:  # waiting on its compile is not training time
      with self.clock.excluded():
        self.evaluate = self.pending_evaluate.result()
    key = driver.test_key(self.cfg.seed, chunk)
    returns = np.asarray(self.evaluate(state, key))
    if self.recorder is not None:  # the test this makes is evals' next
      self.recorder.after_test(len(self.evals) + 1, state, key, int(state.episodes))
    return returns


def summarize(cfg: TrainConfig, m: dict, evals, run_dir: str,
              stopped_at_time_limit: bool = False) -> dict:
  """summary.json's record from the last chunk's metrics `m` and the test history; a run
  that --time-limit stopped before its last chunk says so."""
  eps, steps, rets = zip(*evals)
  best, at = report.paper_metric(eps, rets)
  total = m["updates"] + m["nonfinite"]
  summary = {
      "env": cfg.env, "algo": cfg.algo, "episodes": m["episodes"], "env_steps": m["env_steps"],
      "first_test_return": rets[0], "first_test_episode": eps[0],
      "final_test_return": rets[-1], "best_test_return": best,
      # Training never beat the first test (after one episode: a barely trained policy).
      "best_at_first_test": len(rets) > 1 and rets[0] >= max(rets[1:]),
      "episodes_to_within_5pct_of_best": at, "env_steps_per_s": m["env_steps_per_s"],
      "wall_s": m["wall_s"], "updates": m["updates"], "skipped_updates": m["nonfinite"],
      "skipped_fraction": m["nonfinite"] / total if total else 0.0,
      "diverged": bool(total and m["nonfinite"] > DIVERGED_FRACTION * total),
      "run_dir": run_dir, "model": cfg.model, "stopped_at_time_limit": stopped_at_time_limit,
      "seed": cfg.seed,
  }
  if cfg.model != "none":
    summary.update(imagined=m["imagined"], fictional_updates=m["fictional_updates"],
                   refits=m["refits"])
  return summary


def verdict(summary: dict) -> int:
  """0, or 1 with one line when the run diverged (see DIVERGED_FRACTION)."""
  if not summary["diverged"]:
    return 0
  print(f"{PROG}: error: diverged: {summary['skipped_updates']:.0f} of "
        f"{summary['updates'] + summary['skipped_updates']:.0f} updates "
        f"({100 * summary['skipped_fraction']:.1f}%) were skipped for a non-finite loss or "
        f"gradient (more than {100 * DIVERGED_FRACTION:.0f}%): {summary['run_dir']} holds no "
        f"trained policy", file=runtime.stderr(), flush=True)
  return 1


def _complete(cfg: TrainConfig, run_dir: str, progress: dict) -> int:
  """A finished run resumed: says so; rebuilds summary.json and curve.png from metrics.csv
  and the checkpointed test history if a process killed after its final checkpoint left
  them unwritten; the exit code is the run's verdict."""
  print(f"{PROG}: {run_dir} is complete ({progress['chunk']} chunks of "
        f"{cfg.chunk_episodes} episodes); a larger --episodes extends it", flush=True)
  path = os.path.join(run_dir, "summary.json")
  if os.path.exists(path) and os.path.exists(os.path.join(run_dir, "curve.png")):
    try:
      with open(path) as f:
        return verdict(dict({"diverged": False}, **json.load(f)))
    except (OSError, ValueError):
      pass  # unreadable: rebuilt below
  rows = runlog.read_metrics(run_dir, progress["chunk"])
  if len(rows) < progress["chunk"]:
    raise UsageError(f"resume: {run_dir}/metrics.csv holds {len(rows)} of the run's "
                     f"{progress['chunk']} chunks; summary.json cannot be rebuilt")
  summary = summarize(cfg, rows[-1], [tuple(e) for e in progress["evals"]], run_dir)
  runlog.finish(run_dir, summary, progress["evals"], rebuilt=True)
  return verdict(summary)
