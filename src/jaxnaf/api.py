"""The Python API: `train`, `sweep`, `evaluate`, `load` and `register_env`, the commands'
machinery called from Python (brax's `train(environment, ..., progress_fn)`, SB3's model
objects):

    run = jaxnaf.train("lqr", episodes=20, seed=0, run_dir="runs/lqr")
    run.policy(obs)                  # obs [obs_size] or [B, obs_size] -> action (env units)
    run.summary["best_test_return"]; run.metrics[-1]; run.evals; run.run_dir
    jaxnaf.evaluate(run, episodes=10)            # or a run directory, or run.params
    jaxnaf.load("runs/lqr")                      # the same Run, from its directory

`train` is `jaxnaf-train`: the same options (every TrainConfig and HParams field as a
keyword, run options as keywords), the same session (restore or init, one compile, the
chunk loop `driver.run`, checkpoints, tests, the compile cache, the run directory), so
the same seed gives the same test returns. What the Run holds is what the run directory
holds: `train` returns `load(run_dir)`.

Nothing in the calling process changes behind its back: CPU affinity and XLA_FLAGS stay
as they are unless `threads=` asks (then only for the call); SIGINT / SIGTERM during a run
stop it at the next chunk boundary, checkpointed (then KeyboardInterrupt, or SystemExit
for SIGTERM; a second signal raises KeyboardInterrupt at once), and the caller's handlers
come back after. Errors raise (ValueError: bad input, one line) instead of exit codes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import os
import signal
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from jaxnaf import options
from jaxnaf.cli import train as cli
from jaxnaf.cli import eval as eval_cli
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import compile_cache as _compile_cache_module
from jaxnaf.infra import runlog, runtime
from jaxnaf.training import session, sweep_session

# jaxnaf-train's run options, as keywords of `train` (None: the command's default, or the
# resumed run's own).
RUN_KEYWORDS = options.RECORDED


class PolicyParams(NamedTuple):
  """What the deterministic policy mu(x) reads: the nets' parameters, their batch-norm
  moments ({} when off) and --obs-norm's observation moments (None when off)."""

  params: Any
  stats: Any
  obs: Any


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
  """A trained (or stopped) run, as its directory holds it.

  state: the whole TrainState of its latest checkpoint (replay buffer included).
  metrics: metrics.csv, one {column: float} per chunk (NaN: no value that chunk).
  evals: the test history, (episodes, env_steps, mean test return) per test.
  summary: summary.json (None while the run is unfinished).
  status: 'complete', 'time-limit' (stopped by its time limit: train(resume=...) goes
  on), 'stopped' (by a signal, resumable) or 'diverged' (see jaxnaf-train's exit 1)."""

  run_dir: str
  config: TrainConfig
  hparams: HParams
  state: Any = dataclasses.field(repr=False)
  metrics: list = dataclasses.field(repr=False)
  evals: list = dataclasses.field(repr=False)
  summary: dict | None = dataclasses.field(repr=False)
  status: str = ""
  checkpoint: int = 0  # chunks done at the checkpoint `state` is from

  @functools.cached_property
  def trainer(self):
    from jaxnaf.training import trainer

    return trainer.make(self.config)

  @property
  def task(self):
    return self.trainer.task

  @property
  def params(self) -> PolicyParams:
    ls = self.state.learner
    return PolicyParams(ls.params, ls.stats, ls.obs)

  @property
  def test_returns(self) -> list[float]:
    return [e[2] for e in self.evals]

  @functools.cached_property
  def policy(self) -> Callable:
    """obs [obs_size] or [B, obs_size] -> mu(obs) in the env's action units."""
    return make_policy(self.config, self.params)


def make_policy(config: TrainConfig, params: PolicyParams) -> Callable:
  """The deterministic policy of `params` under `config` (jitted): obs [obs_size] or
  [B, obs_size] -> action [du] or [B, du], in the env's units (`Task.to_env`)."""
  import jax

  from jaxnaf.training import trainer

  tr = trainer.make(config)
  # Only params, stats and obs are read: the rest of the learner state is its shapes.
  template = jax.eval_shape(tr.learner.init, jax.random.PRNGKey(0))
  ls = template._replace(params=params.params, stats=params.stats, obs=params.obs)

  @jax.jit
  def mu(ls, obs):
    batch = obs if obs.ndim == 2 else obs[None]
    u = tr.task.to_env(tr.learner.policy(ls, batch))
    return u if obs.ndim == 2 else u[0]

  return functools.partial(mu, ls)


def _text(name: str, v) -> str:
  """A keyword's value as jaxnaf-train's option text."""
  if isinstance(v, (tuple, list)):
    return ",".join(map(str, v))
  if isinstance(v, bool):
    return "on" if v else "off"
  if isinstance(v, float):
    return repr(v)
  return str(v)


def _argv(kw: dict, run: dict) -> list[str]:
  """jaxnaf-train's argv for option keywords `kw` and run keywords `run` (None: left out)."""
  argv = []
  for name, v in kw.items():
    if name not in options.OPTIONS:
      raise ValueError(f"{name}: not an option of jaxnaf-train (TrainConfig and HParams "
                       f"fields, and {', '.join(RUN_KEYWORDS)})")
    if options.kind(name) == "bool":
      on = v if isinstance(v, bool) else options.parse(name, str(v))
      argv.append(options.flag(name) if on else "--no-" + name.replace("_", "-"))
    else:
      argv += [options.flag(name), _text(name, v)]
  for name, v in run.items():
    if v is not None:
      argv += [options.flag(name), _text(name, v)]
  return argv


def train(env: str | None = None, *, run_dir: str = "", resume: str = "",
          progress_fn: Callable | None = None, quiet: bool = False, threads: str | None = None,
          compile_cache: bool = True, checkpoint_every: int | None = None,
          keep_checkpoints: int | None = None, time_limit: float | str | None = None,
          video_every: int | None = None, **options_) -> Run:
  """Trains a run as `jaxnaf-train` does and returns it (`load(run_dir)`).

  env: a task name (built-in, `register_env`ed, or 'package.module:factory'); options_:
  any TrainConfig / HParams field (episodes=20, seed=0, hidden=(64, 64), lr=1e-3, ...).
  run_dir: default runs/ENV-ALGO-TIME. resume: continue that run directory (only
  `episodes` may change; run options not given keep the run's). progress_fn(env_steps,
  metrics): after each chunk, with its metrics.csv row (test_return where it was tested).
  time_limit: seconds of training in this call (or text with a unit: '30m', '2h').
  threads: None leaves the process as it is; '1', 'N', 'flags1', 'auto' as jaxnaf-train
  --threads, for this call only.
  Raises ValueError for bad input, KeyboardInterrupt / SystemExit when a signal stopped
  the run (checkpointed: train(resume=run_dir) continues it).
  """
  if resume:
    if env is not None:
      options_["env"] = env
    argv = ["--resume", resume] + (["--run-dir", run_dir] if run_dir else [])
  else:
    if env is None:
      raise ValueError("env: name a task (see jaxnaf-train --list-envs), or resume a run")
    options_["env"] = env
    argv = ["--run-dir", run_dir] if run_dir else []
  argv += _argv(options_, dict(checkpoint_every=checkpoint_every,
                               keep_checkpoints=keep_checkpoints, time_limit=time_limit,
                               video_every=video_every))
  if quiet:
    argv.append("--quiet")
  args, cfg, hp = cli.prepare(argv)
  with runtime.threads(threads):
    _compile_cache(compile_cache)
    cfg.validate()
    hp.validate()
    args.run_dir = args.resume or args.run_dir or session.default_run_dir(cfg)
    on_chunk = None if progress_fn is None else (
        lambda m: progress_fn(int(m["env_steps"]), m))
    code = session.train(args, cfg, hp, at_once=False, on_chunk=on_chunk)
  _raise_if_stopped(code, args.run_dir)
  return load(args.run_dir)


def _compile_cache(on: bool) -> None:
  """The persistent compile cache, as the commands use it (the first call in a process
  decides: see compile_cache.enable)."""
  _compile_cache_module.enable(disable=not on)


def _raise_if_stopped(code: int, run_dir: str) -> None:
  if code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
    why = (f"{run_dir} stopped at a chunk boundary and checkpointed; "
           f"jaxnaf.train(resume={run_dir!r}) continues it")
    if code == 128 + signal.SIGTERM:
      raise SystemExit(code)
    raise KeyboardInterrupt(why)


def load(run_dir: str, checkpoint: int | None = None) -> Run:
  """The run in a jaxnaf-train run directory, its state restored from its latest
  checkpoint (or the one after `checkpoint` chunks). ValueError for a directory that is
  not a run, or holds no checkpoint."""
  import jax

  from jaxnaf.training import checkpoint as ckpt
  from jaxnaf.training import trainer

  if os.path.isfile(os.path.join(run_dir, "sweep.json")):
    raise ValueError(f"run_dir: {run_dir} is a jaxnaf-sweep run directory; its members' "
                     f"results: jaxnaf.sweep_results({run_dir!r})")
  cfg, hp, _ = session.load_run(run_dir, "run_dir")
  avail = ckpt.steps(run_dir)
  if not avail:
    raise ValueError(f"run_dir: no checkpoint in {ckpt.directory(run_dir)}")
  step = avail[-1] if checkpoint is None else checkpoint
  if step not in avail:
    raise ValueError(f"checkpoint: {run_dir} has checkpoints {', '.join(map(str, avail))}, "
                     f"not {step}")
  tr = trainer.make(cfg)
  mngr = ckpt.manager(run_dir, read_only=True)
  template = jax.eval_shape(tr.init, jax.random.PRNGKey(cfg.seed), hp)
  state, meta = ckpt.restore(mngr, step, template, ckpt._jsonable(cfg),
                             {k: float(v) for k, v in hp._asdict().items()})
  progress = meta["progress"]
  summary = None
  path = os.path.join(run_dir, "summary.json")
  if os.path.isfile(path):
    with open(path) as f:
      summary = json.load(f)
  target = cfg.episode_target()  # real episodes, where they end early (older runs: chunks)
  if summary is not None and summary.get("diverged"):
    status = "diverged"
  elif progress["chunk"] >= cfg.n_chunks(tr.task.horizon) or (
      target and progress.get("episodes", 0) >= target):
    status = "complete"
  elif summary is not None and summary.get("stopped_at_time_limit"):
    status = "time-limit"
  else:
    status = "stopped"
  return Run(run_dir=run_dir, config=cfg, hparams=hp, state=state,
             metrics=runlog.read_metrics(run_dir, progress["chunk"]),
             evals=[tuple(e) for e in progress["evals"]], summary=summary, status=status,
             checkpoint=step)


def evaluate(source, *, config: TrainConfig | None = None, episodes: int = 10,
             seed: int = 0, last_test: bool = False, video: str = "",
             video_episodes: int = 1) -> dict:
  """Test episodes of a policy, as `jaxnaf-eval` runs them (nothing is written but the
  video): source is a Run, a run directory, or PolicyParams (with `config`, the
  TrainConfig they were trained under). Keys: PRNGKey(seed), a stream no training or test
  uses; last_test (a Run or run directory) replays the run's last test before its
  checkpoint instead. Returns {returns, mean_return, std_return, episode_lengths, ...};
  with `video`, the first `video_episodes` episodes rendered into that mp4."""
  import jax

  from jaxnaf.config import seed_error
  from jaxnaf.training import trainer

  for name, v in (("episodes", episodes), ("video_episodes", video_episodes)):
    if v < 1:
      raise ValueError(f"{name}: must be >= 1, got {v}")
  if isinstance(source, (str, os.PathLike)):
    args = argparse.Namespace(run_dir=os.fspath(source), checkpoint=None, member=None,
                              program=0, episodes=episodes, seed=seed, last_test=last_test)
    tr, state, key, n, what, _ = eval_cli._run_state(args)
  else:
    if isinstance(source, Run):
      cfg, hp, state = source.config, source.hparams, source.state
      tr = trainer.make(cfg)
    elif isinstance(source, PolicyParams):
      if config is None:
        raise ValueError("config: evaluating PolicyParams needs the TrainConfig they were "
                         "trained under")
      cfg, hp = config, HParams()
      tr = trainer.make(cfg)
      state = jax.jit(tr.init)(jax.random.PRNGKey(cfg.seed), hp)
      ls = state.learner._replace(params=source.params, stats=source.stats, obs=source.obs)
      state = state._replace(learner=ls)
    else:
      raise ValueError(f"source: expected a Run, a run directory or PolicyParams, got a "
                       f"{type(source).__name__}")
    if last_test:
      if not isinstance(source, Run):
        raise ValueError("last_test: needs a Run or a run directory (its test history)")
      meta = {"progress": {"evals": [list(e) for e in source.evals]}}
      args = argparse.Namespace(last_test=True, seed=seed, episodes=episodes)
      key, n, what = eval_cli._key(args, cfg, tr, meta, source.checkpoint)
    else:
      if (why := seed_error(seed)) is not None:
        raise ValueError(f"seed: {why}")
      key, n, what = jax.random.PRNGKey(seed), episodes, f"PRNGKey({seed})"
  out = eval_cli.measure(tr, state, key, n, video, video_episodes)
  out["key"] = what
  return out


class SweepResult(NamedTuple):
  """A finished (or stopped) jaxnaf-sweep: per member its summary.csv record (program,
  member, setting, seed, the static choices and hyperparameters, best / final test
  return, episodes to within 5% of best, diverged_at_chunk), per setting its
  results.csv record (mean and 95% CI over seeds, best first), and sweep.json."""

  run_dir: str
  members: list
  results: list
  record: dict


def sweep(*, seeds: int | Sequence[int] = 3, seed: int = 0, run_dir: str = "",
          resume: str = "", quiet: bool = False, devices: str | None = None,
          threads: str | None = None, compile_cache: bool = True, random: int | None = None,
          random_seed: int = 0, save_params: bool = False, time_limit: float | None = None,
          checkpoint_every: int | None = None, keep_checkpoints: int | None = None,
          **options_) -> SweepResult:
  """A sweep as `jaxnaf-sweep` runs it: every option keyword takes one value or a list
  (static options: one compiled program per combination; hyperparameters: their grid is
  one program), times `seeds` (a count from `seed`, or a list). devices / threads: None
  leaves the process as it is (the sweep shards over the devices JAX already has);
  given, as jaxnaf-sweep's --devices / --threads, for this call only (they take effect
  only where JAX has not started yet). time_limit: seconds per program, as jaxnaf-sweep.
  Returns the members' records (`SweepResult`)."""
  if resume:
    argv = ["--resume", resume]
  else:
    argv = ["--seeds", ",".join(map(str, seeds)) if not isinstance(seeds, int)
            else str(seeds), "--seed", str(seed)]
    if run_dir:
      argv += ["--run-dir", run_dir]
    for name, v in options_.items():
      if name not in options.OPTIONS or name == "seed":
        raise ValueError(f"{name}: not an option of jaxnaf-sweep")
      values = list(v) if isinstance(v, list) else [v]
      if options.kind(name) == "widths":
        text = ":".join(_text(name, w) for w in values)
      else:
        text = ",".join(_text(name, w) for w in values)
      argv += [options.flag(name), text]
    if random is not None:
      argv += ["--random", str(random), "--random-seed", str(random_seed)]
    if save_params:
      argv.append("--save-params")
  for flag, v in (("--time-limit", time_limit), ("--checkpoint-every", checkpoint_every),
                  ("--keep-checkpoints", keep_checkpoints)):
    if v is not None:
      argv += [flag, _text("", v)]
  if quiet:
    argv.append("--quiet")
  if not compile_cache:
    argv.append("--no-compile-cache")
  args = sweep_cli.build_parser().parse_args(argv)
  for name in ("checkpoint_every", "keep_checkpoints"):
    if getattr(args, name) < 0:
      raise ValueError(f"{name}: must be >= 0, got {getattr(args, name)}")
  if args.resume:
    if (got := sweep_cli.resumed(args, argv)) is None:
      return sweep_results(args.resume)
    args, argv = got
  with runtime.threads(None):
    if devices is not None or threads is not None:
      runtime.configure_cpu(devices or "1", threads or "auto")
    _compile_cache(compile_cache)
    pl = sweep_cli.plan(args)
    args.run_dir = args.run_dir or sweep_session.default_run_dir(pl)
    code = sweep_session.run(args, pl, argv, at_once=False)
  _raise_if_stopped(code, args.run_dir)
  return sweep_results(args.run_dir)


def sweep_results(run_dir: str) -> SweepResult:
  """The records of the jaxnaf-sweep run in `run_dir` (numbers as floats)."""
  path = os.path.join(run_dir, "sweep.json")
  if not os.path.isfile(path):
    raise ValueError(f"run_dir: {run_dir} has no sweep.json (not a jaxnaf-sweep run)")
  with open(path) as f:
    record = json.load(f)
  return SweepResult(run_dir, _records(os.path.join(run_dir, "summary.csv")),
                     _records(os.path.join(run_dir, "results.csv")), record)


def _records(path: str) -> list[dict]:
  def value(v: str):
    try:
      return float(v)
    except ValueError:
      return v

  if not os.path.isfile(path):
    return []
  with open(path, newline="") as f:
    return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(f)]


def register_env(name: str, factory) -> None:
  """See jaxnaf.envs.registry.register_env."""
  from jaxnaf.envs import registry

  registry.register_env(name, factory)


register_env.__doc__ = """Makes `name` an environment every API call and command in this
process accepts. factory() -> a jaxnaf.envs.Task (jaxnaf.envs.from_brax(env, horizon=T,
model=...) builds one from a Brax env) or a Brax env (T from horizon=). See
jaxnaf.envs.registry for what it must provide; 'package.module:factory' names need no
registration."""
