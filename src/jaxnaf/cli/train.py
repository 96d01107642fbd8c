"""`jaxnaf-train`: the impure driver around the compiled training step.

Python only drives: it parses options, compiles `train_step` once, calls it chunk by
chunk, runs test episodes, and writes the run directory (config.json, metrics.csv,
curve.png, summary.json, checkpoints/). It is NOT a jittable function; nothing here runs
per env step.

Checkpoints (`jaxnaf.training.checkpoint`) hold the whole TrainState and the driver's progress:
every --checkpoint-every chunks, at the end, and when SIGINT or SIGTERM arrives (the
current chunk finishes first; a second signal ends the process at once). `--resume
RUN_DIR` continues from the latest one exactly as if never stopped: same state, PRNG
streams, metrics.csv rows and evaluation schedule, same run options. One process at a
time owns a run directory (`jaxnaf.infra.rundir`).

Exit codes: 0 done; 1 diverged (the state went non-finite: nothing bad saved; or more
than DIVERGED_FRACTION of the updates were skipped); 2 bad input (options, a run
directory in use, a mismatched checkpoint); 3 an operating-system error (a path not
writable, a full disk: the previous checkpoint stays); 130 / 143 stopped by SIGINT /
SIGTERM (resumable).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shlex
import signal
import sys
import time

from jaxnaf import options
from jaxnaf.config import MODELS, HParams, TrainConfig
from jaxnaf.infra import compile_cache, report, rundir, runlog, runtime, videos
from jaxnaf.training import driver, memory

UsageError = runtime.UsageError


class Parser(argparse.ArgumentParser):
  """argparse for every command: an error is one line (UsageError, exit 2, not 30 lines of
  usage first), naming the closest option or choice to a mistyped one, and options are
  never abbreviated (`--hid` is no `--hidden`). Nothing here imports jax: --help and a
  usage error return before it starts."""

  def __init__(self, **kw):
    kw.setdefault("formatter_class", options.HelpFormatter)
    super().__init__(allow_abbrev=False, **kw)

  def error(self, message):
    hint = ""
    if message.startswith("unrecognized arguments:"):
      flags = [o for a in self._actions for o in a.option_strings]
      words = [w.split("=")[0] for w in message.split(":", 1)[1].split() if w.startswith("-")]
      hint = next((h for w in words if (h := options.suggest(w, flags))), "")
    elif m := re.match(r"argument (\S+): invalid choice: '([^']*)' \(choose from (.*)\)$",
                       message):
      hint = options.suggest(m[2], re.findall(r"'([^']*)'", m[3]))
    raise UsageError(f"{message}{hint} (see {self.prog} --help)")


# Run options (not part of the program), recorded in config.json and kept by --resume.
RUN_OPTIONS = ("checkpoint_every", "keep_checkpoints", "video_every", "time_limit")


TRAIN_EXAMPLES = """examples:
  jaxnaf-train --env lqr                      # a linear-quadratic task: learns in ~2 min on CPU
  jaxnaf-train --env ant                      # the main run (~20 min on a 2-core CPU)
  jaxnaf-train --env reacher --model fitted --ilqg-mix 0.5   # Algorithm 2 with iLQG
  jaxnaf-train --env halfcheetah --env-steps 200000 --num-envs 8
  nohup jaxnaf-train --env ant > ant.log &    # one plain line per chunk in the log
  jaxnaf-train --resume runs/ant-naf-20260101-120000 --episodes 400
  tensorboard --logdir runs                   # every run's curves (pip install jaxnaf[viewers])

exit codes: 0 done; 1 diverged; 2 bad input; 3 an operating-system error; 130/143 stopped
by SIGINT/SIGTERM (resumable with --resume)."""


def build_parser() -> argparse.ArgumentParser:
  p = Parser(
      prog="jaxnaf-train", usage="%(prog)s [--env ENV] [OPTION ...]",
      description="Train NAF (or the DDPG baseline) on an MJX/Brax task as one compiled JAX\n"
                  "program. Defaults follow the paper (2x200 nets, I = 5, batch 64, Adam) and\n"
                  "DDPG where the paper is silent (tau 1e-3, gamma 0.99, OU noise).",
      epilog=TRAIN_EXAMPLES)
  for title, names in options.GROUPS:
    g = p.add_argument_group(title)
    for name in names:
      options.add_single(g, name)
  run = p.add_argument_group("run and logging")
  run.add_argument("--run-dir", default="", help="output directory (default: runs/ENV-ALGO-TIME)")
  run.add_argument("--resume", default="", metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its latest checkpoint, with the "
                        "configuration in RUN_DIR/config.json (only --episodes may differ: "
                        "a larger value extends the run)")
  run.add_argument("--checkpoint-every", type=int, default=10, metavar="K",
                   help="checkpoint every K chunks (0 = only at the end and on SIGINT/SIGTERM; "
                        "--resume keeps the run's unless given)")
  run.add_argument("--keep-checkpoints", type=int, default=3, metavar="N",
                   help="checkpoints kept, the latest N (0 = all; --resume keeps the run's "
                        "unless given)")
  run.add_argument("--time-limit", type=float, default=0.0, metavar="MIN",
                   help="stop after the first chunk that ends past MIN minutes of training "
                        "in this process (compiles excluded); that chunk is tested, "
                        "summary.json says so, and --resume continues for another MIN "
                        "(0 = no limit)")
  run.add_argument("--video-every", type=int, default=0, metavar="K",
                   help="every K-th test also writes one test episode as an mp4 into "
                        "RUN_DIR/videos/ (rendered on the spare core; 0 = no videos)")
  run.add_argument("--threads", default="1",
                   help="XLA CPU threading: 1 = pin to one core (fastest at these sizes), "
                        "auto = XLA's default, N = pin to N cores")
  run.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                   help=compile_cache.FLAG_HELP)
  run.add_argument("--log-format", default="auto", choices=runlog.LOG_FORMATS,
                   help=runlog.LOG_FORMAT_HELP)
  run.add_argument("--wandb", action="store_true", help=runlog.WANDB_HELP)
  run.add_argument("--quiet", action="store_true", help="no progress bar or chunk lines")
  run.add_argument("--list-envs", action="store_true", help="print the tasks and exit")
  return p


def parse(argv) -> tuple[argparse.Namespace, TrainConfig, HParams]:
  args = build_parser().parse_args(argv)
  options.check_env(args.env)  # before jax starts: a mistyped name is answered at once
  cfg_kw = {name: getattr(args, name) for name in options.STATIC}
  for name in options.STATIC:
    if options.kind(name) == "widths" and isinstance(cfg_kw[name], str):  # the default
      cfg_kw[name] = options.widths(cfg_kw[name])
  return args, TrainConfig(**cfg_kw), HParams(**{k: getattr(args, k) for k in options.TRACED})


def given(argv) -> set[str]:
  """The static, hyperparameter and run options given explicitly in argv (dest names)."""
  names = list(options.STATIC) + list(options.TRACED) + list(RUN_OPTIONS)
  # argparse fills in a default only where the namespace lacks the attribute.
  unset = object()
  args = build_parser().parse_args(argv, argparse.Namespace(**dict.fromkeys(names, unset)))
  return {n for n in names if getattr(args, n) is not unset}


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


def resumed_config(args, argv, cfg: TrainConfig, hp: HParams) -> tuple[TrainConfig, HParams]:
  """The run's (config, hparams) from RUN_DIR/config.json, `episodes` as given.

  Any other option given explicitly must agree with the run: a resumed run is the same
  program with the same hyperparameters (they live in the checkpointed state). Only the
  fields in checkpoint.EXTENDABLE (episodes: the training length) may change. The run
  options (RUN_OPTIONS) not given again are set on `args` from the run's record.
  """
  run_dir = args.resume
  if args.run_dir and os.path.abspath(args.run_dir) != os.path.abspath(run_dir):
    raise UsageError("run-dir: --resume continues RUN_DIR in place; leave out --run-dir")
  run_cfg, run_hp, saved = load_run(run_dir, "resume")
  path = os.path.join(run_dir, "config.json")
  run_options = dict(saved.get("run", {}))
  from jaxnaf.training.checkpoint import EXTENDABLE

  explicit = given(argv)
  differ = []
  for name in sorted(explicit - set(EXTENDABLE) - set(RUN_OPTIONS)):
    ours, run = (cfg, run_cfg) if name in options.STATIC else (hp, run_hp)
    if getattr(ours, name) != getattr(run, name):
      differ.append(f"{name} {options.show(getattr(ours, name))} (the run's is "
                    f"{options.show(getattr(run, name))})")
  if differ:
    raise UsageError(f"resume: {', '.join(differ)}: a resumed run keeps the configuration "
                     f"in {path}; only --episodes may change")
  extended = {k: getattr(cfg, k) for k in explicit & set(EXTENDABLE)}  # e.g. more episodes
  if len(extended) == 1:  # a length in the other unit replaces the run's
    extended[({"episodes", "env_steps"} - set(extended)).pop()] = 0
  for name in set(RUN_OPTIONS) - explicit:  # the run's own, unless given again
    if isinstance(run_options.get(name), (int, float)):
      setattr(args, name, run_options[name])
  return dataclasses.replace(run_cfg, **extended), run_hp


def _shapes(state):
  import jax

  return jax.tree.map(
      lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type), state)


def compile_fns(tr, state):
  """(train_step donating its state, evaluate), compiled for `state`'s shapes.

  evaluate is a `runtime.Background`: the test episodes are first needed after the first
  chunk, so they are traced and compiled (or loaded from the compile cache) on the spare
  core while that chunk trains. It is lowered from the state's shapes alone, as the
  step's first call donates the state's buffers."""
  import jax

  shapes = _shapes(state)
  step = jax.jit(tr.train_step, donate_argnums=0).lower(state).compile()
  evaluate = runtime.Background(
      lambda: jax.jit(tr.evaluate).lower(shapes, jax.random.PRNGKey(0)).compile())
  return step, evaluate


def list_envs() -> None:
  """Every task with its backends, observation and action sizes and default horizon T."""
  from jaxnaf import envs
  from jaxnaf.envs.catalog import CATALOG

  models, kinds = set(envs.model_names()), ",".join(m for m in MODELS if m != "none")
  print(f"{'env':26s} {'backends':34s} {'obs':>4s} {'act':>4s} {'T':>5s}  terminates  --model")
  for name in envs.names():
    obs, act, horizon, terminates = CATALOG[name]
    print(f"{name:26s} {','.join(envs.backends(name)):34s} {obs:4d} {act:4d} {horizon:5d}  "
          f"{'yes' if terminates else 'no ':10s}  {kinds if name in models else '-'}")


def default_run_dir(cfg: TrainConfig) -> str:
  """runs/ENV-ALGO-TIME (a package.module:factory env: its factory's name)."""
  env = cfg.env.rsplit(":", 1)[-1]
  return os.path.join("runs", f"{env}-{cfg.algo}-{time.strftime('%Y%m%d-%H%M%S')}")


def run(args, cfg: TrainConfig, hp: HParams, at_once: bool = True, on_chunk=None) -> int:
  """Trains (with args.resume: continues) one run; returns the exit code. at_once: see
  driver.StopSignals; on_chunk(metrics): after each chunk's row is written."""
  run_dir = args.resume or args.run_dir or default_run_dir(cfg)
  return driver.in_run_dir("jaxnaf-train", run_dir,
                           lambda stop: _train(args, cfg, hp, stop, run_dir, on_chunk),
                           at_once=at_once)


# A run that skipped more than this fraction of its updates (non-finite loss or gradient)
# has diverged: its done line says so and it exits 1, though every saved state is finite.
DIVERGED_FRACTION = 0.1


def _train(args, cfg: TrainConfig, hp: HParams, stop: driver.StopSignals,
           run_dir: str, on_chunk=None) -> int:
  """Checks the run directory (and with --resume the checkpoint, before building
  anything: a mismatch or a finished run is quick), then trains the run's chunks."""
  from jaxnaf.training import checkpoint

  resume = bool(args.resume)
  rundir.remove_stale_tmp(checkpoint.directory(run_dir))  # saves a killed process left
  saved_steps = checkpoint.steps(run_dir)
  if not resume and saved_steps:
    raise UsageError(f"run-dir: {run_dir} already holds a run's checkpoints; continue it "
                     f"with --resume {shlex.quote(run_dir)} or choose another --run-dir")
  if resume and not saved_steps:
    raise UsageError(f"resume: no checkpoint in {checkpoint.directory(run_dir)}")
  T = cfg.horizon_t()
  n_chunks = cfg.n_chunks(T)
  session = _Session(args, cfg, hp, stop, run_dir, n_chunks, on_chunk)
  if resume:
    meta = _resume_meta(session.mngr, saved_steps[-1], session.static, session.hparams,
                        session.progress)
    done, target = meta["progress"]["chunk"], cfg.episode_target()
    # Real episodes done (older checkpoints lack them: T-step blocks).
    episodes_done = meta["progress"].get("episodes", done * cfg.chunk_episodes)
    if done > n_chunks or (target and episodes_done > target):
      if cfg.env_steps:
        raise UsageError(f"env_steps: {run_dir} has trained {done * cfg.chunk_episodes * T} "
                         f"env steps; --env-steps {cfg.env_steps} is fewer (a resumed run "
                         f"can only be extended)")
      raise UsageError(f"episodes: {run_dir} has trained {episodes_done:.0f} episodes; "
                       f"--episodes {target} is fewer (a resumed run can only be extended)")
    if done == n_chunks or (target and episodes_done >= target):
      return _complete(cfg, run_dir, meta["progress"])
  return session.run(saved_steps[-1] if resume else None)


class _Session:
  """One process's share of a run: build, restore or init, compile, then chunk by chunk
  train, guard, test, log and checkpoint until the run ends or a signal stops it.

  `progress` is the driver's record checkpointed with the state (metrics.csv holds
  `chunk` rows; `evals` the test history; `wall_s` every session's training time)."""

  def __init__(self, args, cfg: TrainConfig, hp: HParams, stop: driver.StopSignals,
               run_dir: str, n_chunks: int, on_chunk=None):
    from jaxnaf.training import checkpoint

    self.args, self.cfg, self.hp, self.stop, self.run_dir = args, cfg, hp, stop, run_dir
    self.on_chunk = on_chunk
    self.n_chunks = n_chunks
    self.static = dataclasses.asdict(cfg)
    self.hparams = {k: float(v) for k, v in hp._asdict().items()}
    # "episodes" (real episodes done) is absent from older checkpoints: not required.
    self.progress = {"chunk": 0, "next_eval": 0, "evals": [], "wall_s": 0.0, "episodes": 0.0}
    self.mngr = checkpoint.LazyManager(run_dir, keep=args.keep_checkpoints)
    self.m = None  # the last chunk's metrics

  def run(self, restore_step: int | None) -> int:
    import jax

    from jaxnaf.infra.runlog import RunLogger
    from jaxnaf.training import checkpoint, trainer

    cfg, args = self.cfg, self.args
    key = jax.random.PRNGKey(cfg.seed)
    # --episodes N where episodes end early: the step stops at the N-th episode's end
    # (elsewhere the program as it always was).
    limit = trainer.episode_limit(cfg)
    self.tr = tr = trainer.make(cfg, episode_limit=limit) if limit else trainer.make(cfg)
    state = None
    if restore_step is not None:
      template = jax.eval_shape(tr.init, key, self.hp)
      _check_memory(template, cfg.buffer_capacity)
      # A corrupt checkpoint's late library callbacks print tracebacks: see quiet_stderr.
      with runtime.quiet_stderr(stay_on=(checkpoint.CheckpointError,)):
        state, meta = checkpoint.restore(self.mngr, restore_step, template, self.static,
                                         self.hparams)
      self.progress = meta["progress"]
      self.stop.hint = _resume_hint(self.mngr, self.progress["chunk"], self.run_dir)
    chunk, T = self.progress["chunk"], tr.task.horizon
    self.log = RunLogger(self.run_dir, cfg, self.hp, quiet=args.quiet,
                         total_steps=self.n_chunks * tr.steps_per_chunk,
                         resume_rows=chunk if state is not None else None,
                         completed_steps=chunk * tr.steps_per_chunk,
                         run_options={k: getattr(args, k) for k in RUN_OPTIONS},
                         log_format=args.log_format, n_chunks=self.n_chunks,
                         tracker=runlog.Tracker(self.run_dir, os.path.basename(
                             os.path.abspath(self.run_dir)), {**self.static, **self.hparams})
                         if args.wandb else None)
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
        _check_memory(lowered.out_info, self.cfg.buffer_capacity)
        state = lowered.compile()(key, self.hp)
      self.step, self.pending_evaluate = compile_fns(self.tr, state)
      self.recorder = videos.Recorder(self.tr, _shapes(state), self.run_dir,
                                      self.args.video_every, self.log.info) \
          if self.args.video_every else None
    self.log.info(f"compiled in {time.perf_counter() - t0:.1f} s{cached.suffix()}")
    return state

  def _chunks(self, state) -> int:
    """The chunk loop (`driver.run`), the final checkpoint, and the run's end (or stop)."""
    self.evaluate = None
    self.evals = [tuple(e) for e in self.progress["evals"]]  # (episodes, env_steps, return)
    pr = driver.Progress(self.progress["chunk"], self.progress["next_eval"],
                         self.progress["wall_s"], self.progress.get("episodes", 0.0))
    self.clock = driver.Clock(pr.wall_s)  # this session's training, and every session's
    plan = driver.Plan(self.n_chunks, self.cfg.chunk_episodes, self.cfg.eval_every,
                       60 * self.args.time_limit or None, self.args.checkpoint_every,
                       episodes=self.cfg.episode_target())
    state, out = driver.run(self.step, state, pr, plan, test=self._test,
                            on_chunk=self._log_chunk, guard=self._guard, stop=self.stop,
                            save=lambda st, final: self._save(st, pr), clock=self.clock)
    if self.recorder is not None:
      self.recorder.finish()
    if out.stopped:
      self.log.close()
      print(f"jaxnaf-train: stopped by {signal.Signals(self.stop.signum).name} after chunk "
            f"{pr.chunk} of {self.n_chunks}{self.stop.hint}", file=sys.stderr, flush=True)
      return 128 + self.stop.signum
    summary = summarize(self.cfg, self.m, self.evals, self.run_dir,
                        stopped_at_time_limit=out.out_of_time)
    if out.out_of_time:
      self.log.info(f"time limit: {self.args.time_limit:g} min of training reached after "
                    f"chunk {pr.chunk} of {self.n_chunks}; continue with: jaxnaf-train "
                    f"--resume {shlex.quote(self.run_dir)} --time-limit MIN")
    self.log.finish(summary, self.evals)
    return _verdict(summary)

  def _guard(self, state, chunk: int) -> None:
    """The non-finite guard: a state holding NaN or inf is never saved."""
    from jaxnaf.training import checkpoint

    try:
      checkpoint.check_finite(state)
    except checkpoint.NonFiniteError as e:
      self.log.close()
      last = self.mngr.latest_step()
      raise checkpoint.NonFiniteError(
          f"{e} after chunk {chunk + 1}; not saved; last good checkpoint: "
          + (checkpoint.path(self.mngr, last) if last is not None else "none")) from None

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

  def _save(self, state, pr: driver.Progress) -> None:
    from jaxnaf.training import checkpoint

    if pr.chunk in self.mngr.all_steps():  # stopped before a chunk ran: saved already
      return
    # A failed write (a full disk) prints asyncio tracebacks from tensorstore's threads
    # before and after it raises: the one error line is all that reaches the terminal.
    with runtime.quiet_stderr(stay_on=(OSError,)):
      checkpoint.save(self.mngr, pr.chunk, state, self.static, self.hparams, {
          "chunk": pr.chunk, "next_eval": pr.next_eval, "evals": self.evals,
          "wall_s": pr.wall_s, "episodes": pr.episodes})
    self.stop.hint = _resume_hint(self.mngr, pr.chunk, self.run_dir)


def _resume_hint(mngr, step: int, run_dir: str) -> str:
  from jaxnaf.training import checkpoint

  return (f"; checkpoint {checkpoint.path(mngr, step)}; continue with: jaxnaf-train "
          f"--resume {shlex.quote(run_dir)}")


def _resume_meta(mngr, step: int, static: dict, hparams: dict, progress: dict) -> dict:
  """Checkpoint `step`'s meta, checked against the run's configuration and for the
  driver's progress record (CheckpointError otherwise)."""
  from jaxnaf.training import checkpoint

  where = checkpoint.path(mngr, step)
  meta = checkpoint.read_meta(mngr, step)
  checkpoint.check_config(meta, static, hparams, where)
  if not isinstance(meta.get("progress"), dict) or (
      set(progress) - set(meta["progress"]) - {"episodes"}):
    raise checkpoint.CheckpointError(f"checkpoint {where} lacks the driver's progress "
                                     f"({', '.join(progress)})")
  return meta


def _check_memory(shapes, capacity: int) -> None:
  """Refuses a state (replay buffer included) larger than the device's memory, before
  anything is allocated: one line naming the buffer instead of an allocator failure."""
  memory.check_train(shapes, capacity)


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


def _verdict(summary: dict) -> int:
  """0, or 1 with one line when the run diverged (see DIVERGED_FRACTION)."""
  if not summary["diverged"]:
    return 0
  print(f"jaxnaf-train: error: diverged: {summary['skipped_updates']:.0f} of "
        f"{summary['updates'] + summary['skipped_updates']:.0f} updates "
        f"({100 * summary['skipped_fraction']:.1f}%) were skipped for a non-finite loss or "
        f"gradient (more than {100 * DIVERGED_FRACTION:.0f}%): {summary['run_dir']} holds no "
        f"trained policy", file=runtime.stderr(), flush=True)
  return 1


def _complete(cfg: TrainConfig, run_dir: str, progress: dict) -> int:
  """A finished run resumed: says so; rebuilds summary.json and curve.png from metrics.csv
  and the checkpointed test history if a process killed after its final checkpoint left
  them unwritten; the exit code is the run's verdict."""
  print(f"jaxnaf-train: {run_dir} is complete ({progress['chunk']} chunks of "
        f"{cfg.chunk_episodes} episodes); a larger --episodes extends it", flush=True)
  path = os.path.join(run_dir, "summary.json")
  if os.path.exists(path) and os.path.exists(os.path.join(run_dir, "curve.png")):
    try:
      with open(path) as f:
        return _verdict(dict({"diverged": False}, **json.load(f)))
    except (OSError, ValueError):
      pass  # unreadable: rebuilt below
  rows = runlog.read_metrics(run_dir, progress["chunk"])
  if len(rows) < progress["chunk"]:
    raise UsageError(f"resume: {run_dir}/metrics.csv holds {len(rows)} of the run's "
                     f"{progress['chunk']} chunks; summary.json cannot be rebuilt")
  summary = summarize(cfg, rows[-1], [tuple(e) for e in progress["evals"]], run_dir)
  runlog.finish(run_dir, summary, progress["evals"], rebuilt=True)
  return _verdict(summary)


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  return runtime.command("jaxnaf-train", lambda: _main(argv))


def _main(argv) -> int:
  args, cfg, hp = parse(argv)
  if args.list_envs:
    list_envs()
    return 0
  for name in RUN_OPTIONS:
    if not getattr(args, name) >= 0:  # NaN too
      raise UsageError(f"{name}: must be >= 0, got {getattr(args, name)}")
  if args.resume:
    from jaxnaf.infra import rundir

    rundir.check_free(args.resume)  # before reading what its owner may still be writing
    cfg, hp = resumed_config(args, argv, cfg, hp)
  runtime.configure_threads(args.threads)
  compile_cache.enable(disable=not args.compile_cache)
  cfg.validate()
  hp.validate()
  if args.video_every:  # no OpenGL: one line, before the run directory is made
    from jaxnaf.infra import render

    render.check_gl()
  return run(args, cfg, hp)


def entry() -> None:
  """The console script: main(), then runtime.exit_process."""
  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
