"""`jaxnaf-train`: the impure driver around the compiled training step.

Python only drives: it parses options, compiles `train_step` once, calls it chunk by
chunk, runs test episodes, and writes the run directory (config.json, metrics.csv,
curve.png, summary.json, checkpoints/). It is NOT a jittable function; nothing here runs
per env step.

Checkpoints (`jaxnaf.checkpoint`) hold the whole TrainState and the driver's progress:
every --checkpoint-every chunks, at the end, and when SIGINT or SIGTERM arrives (the
current chunk finishes first; exit code 128 + signal: 130, 143). `--resume RUN_DIR`
continues from the latest one exactly as if never stopped: same state, PRNG streams,
metrics.csv rows and evaluation schedule. Exit codes: 0 done, 1 the state went non-finite
(nothing bad saved), 2 bad input, 130/143 stopped by a signal (resumable).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time

from jaxnaf import compile_cache, runtime
from jaxnaf.config import ALGOS, BACKENDS, EXPLORATIONS, MODELS, HParams, TrainConfig

# Per-task training length when --episodes is not given (episodes of T steps).
DEFAULT_EPISODES = {"inverted_pendulum": 60, "inverted_double_pendulum": 100, "reacher": 400,
                    "reacher_single": 200, "pusher": 300}
DEFAULT_EPISODES_OTHER = 200

HELP = {
    "env": "task name (see --list-envs)",
    "backend": "Brax physics backend",
    "horizon": "episode length T in env steps (0 = the task's default)",
    "episodes": "training length in episodes of T env steps (0 = a per-task default)",
    "episodes_per_chunk": "episodes per compiled train_step call (progress/logging grain)",
    "buffer_capacity": "replay buffer R capacity (transitions)",
    "batch_size": "minibatch size",
    "updates_per_step": "I: gradient updates per env step",
    "min_replay": "transitions in R before the first update (0 = batch size)",
    "hidden": "hidden layer widths of every net, e.g. 200,200",
    "batch_norm": "batch normalisation on the nets' inputs and hidden layers",
    "shared_trunk": "NAF: one trunk for V, mu and L instead of three separate nets",
    "algo": "learner",
    "exploration": "noise on mu(x): gaussian, ou (Ornstein-Uhlenbeck), pinv (OU with "
                   "N(0, c P(x)^-1) innovations, NAF only)",
    "pinv_start_step": "pinv: env steps of plain OU noise before P^-1 innovations start",
    "l_diag_bound": "NAF: bound on L's diagonal pre-activation before exp",
    "model": "model-based acceleration (Algorithm 2): imagination rollouts under the fitted "
             "time-varying linear-Gaussian model, the true simulator, or a global NN model",
    "rollout_length": "l: steps per imagination rollout (the paper: 10 on reacher, 5 on "
                      "gripper/cheetah)",
    "rollout_every": "m: every m env steps, m rollouts start from B_old (0 = batch size, "
                     "as in Algorithm 2)",
    "refit_episodes": "n: episodes per buffer B; when B is full the model is refitted on it "
                      "and B_old <- B",
    "imagination_episodes": "switch imagination (and the fictional updates) off after this "
                            "many episodes (0 = never)",
    "fictional_capacity": "fictional buffer R_f capacity (transitions)",
    "prior_strength": "fitted model: weight of the pooled normal-inverse-Wishart prior, in "
                      "samples (0 = no prior)",
    "model_hidden": "nn model: hidden layer widths",
    "model_buffer": "nn model: capacity of its buffer of real state transitions",
    "imagine": "imagination rollouts with the model (--no-imagine: the fitted model serves "
               "iLQG only)",
    "ilqg_mix": "iLQG-guided exploration (needs --model fitted): the fraction of episodes "
                "that act with the iLQG controller, 1 - p in Algorithm 2 (0 = off)",
    "kl_step": "iLQG trust region: sum_t KL(new || previous controller) = kl_step * T",
    "eval_every": "episodes between test episodes with the deterministic policy mu(x)",
    "eval_episodes": "test episodes per evaluation",
    "seed": "PRNG seed",
    "lr": "Adam learning rate (NAF's Q, DDPG's critic)",
    "actor_lr": "Adam learning rate of DDPG's actor",
    "tau": "soft target update rate",
    "gamma": "discount factor",
    "noise_scale": "exploration: u = mu(x) + noise_scale * n_t",
    "ou_theta": "OU mean reversion per env step",
    "ou_sigma": "OU diffusion (stationary variance sigma^2 / (2 theta))",
    "pinv_temperature": "pinv: c in N(0, c P^-1); 0 rescales c so tr(c P^-1)/du = 1",
    "weight_decay": "L2 penalty on the Q-network's weights",
    "mu_reg": "penalty mu_reg * mean(pre^2) on mu's pre-tanh activation: keeps the policy "
              "out of tanh saturation, where its gradient vanishes",
    "model_lr": "Adam learning rate of the nn dynamics model",
}
CHOICES = {"backend": BACKENDS, "algo": ALGOS, "exploration": EXPLORATIONS, "model": MODELS}
TUPLES = ("hidden", "model_hidden")


class UsageError(Exception):
  pass


def _flag(name: str) -> str:
  return "--" + name.replace("_", "-")


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="jaxnaf-train",
      description="Train NAF (or the DDPG baseline) on an MJX/Brax task as one compiled "
                  "JAX program. Defaults follow the paper (2x200 nets, I = 5, batch 64, "
                  "Adam) and DDPG where the paper is silent (tau 1e-3, gamma 0.99, OU noise).",
      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  cfg_group = p.add_argument_group("static configuration (fixes the compiled program)")
  for f in dataclasses.fields(TrainConfig):
    kw = {"help": HELP[f.name], "default": f.default}
    if f.type in ("bool", bool):
      kw["action"] = argparse.BooleanOptionalAction
    elif f.name in TUPLES:
      kw["type"] = lambda s: tuple(int(v) for v in s.split(",") if v)
      kw["default"] = ",".join(str(h) for h in f.default)
    else:
      kw["type"] = {"int": int, "float": float, "str": str}.get(str(f.type), str)
      if f.name in CHOICES:
        kw["choices"] = CHOICES[f.name]
    cfg_group.add_argument(_flag(f.name), dest=f.name, **kw)
  hp_group = p.add_argument_group("hyperparameters (traced: one program serves any value)")
  for name, default in HParams._field_defaults.items():
    hp_group.add_argument(_flag(name), dest=name, type=float, default=default, help=HELP[name])
  run = p.add_argument_group("run")
  run.add_argument("--run-dir", default="", help="output directory (default runs/ENV-ALGO-TIME)")
  run.add_argument("--resume", default="", metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its latest checkpoint, with the "
                        "configuration in RUN_DIR/config.json (only --episodes may differ: "
                        "a larger value extends the run)")
  run.add_argument("--checkpoint-every", type=int, default=10, metavar="K",
                   help="checkpoint every K chunks (0 = only at the end and on SIGINT/SIGTERM)")
  run.add_argument("--keep-checkpoints", type=int, default=3, metavar="N",
                   help="checkpoints kept, the latest N (0 = all)")
  run.add_argument("--threads", default="1",
                   help="XLA CPU threading: 1 = pin to one core (fastest at these sizes), "
                        "auto = XLA's default, N = pin to N cores")
  run.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                   help=compile_cache.FLAG_HELP)
  run.add_argument("--quiet", action="store_true", help="no progress bar")
  run.add_argument("--list-envs", action="store_true", help="print the tasks and exit")
  return p


def parse(argv) -> tuple[argparse.Namespace, TrainConfig, HParams]:
  p = build_parser()
  args = p.parse_args(argv)
  cfg_kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)}
  for name in TUPLES:
    if isinstance(cfg_kw[name], str):
      cfg_kw[name] = tuple(int(v) for v in cfg_kw[name].split(",") if v)
  cfg = TrainConfig(**cfg_kw)
  hp = HParams(**{k: getattr(args, k) for k in HParams._fields})
  return args, cfg, hp


def given(argv) -> set[str]:
  """The static and hyperparameter options given explicitly in argv (as field names)."""
  names = [f.name for f in dataclasses.fields(TrainConfig)] + list(HParams._fields)
  # argparse fills in a default only where the namespace lacks the attribute.
  unset = object()
  args = build_parser().parse_args(argv, argparse.Namespace(**dict.fromkeys(names, unset)))
  return {n for n in names if getattr(args, n) is not unset}


def resumed_config(args, argv, cfg: TrainConfig, hp: HParams) -> tuple[TrainConfig, HParams]:
  """The run's (config, hparams) from RUN_DIR/config.json, `episodes` as given.

  Any other option given explicitly must agree with the run: a resumed run is the same
  program with the same hyperparameters (they live in the checkpointed state). Only the
  fields in checkpoint.EXTENDABLE (episodes: the training length) may change.
  """
  run_dir = args.resume
  if args.run_dir and os.path.abspath(args.run_dir) != os.path.abspath(run_dir):
    raise UsageError("run-dir: --resume continues RUN_DIR in place; leave out --run-dir")
  if not os.path.isdir(run_dir):
    raise UsageError(f"resume: no run directory {run_dir!r}")
  path = os.path.join(run_dir, "config.json")
  if not os.path.isfile(path):
    raise UsageError(f"resume: {run_dir} has no config.json (not a jaxnaf-train run directory)")
  try:
    with open(path) as f:
      saved = json.load(f)
    kw = dict(saved["config"])
    kw["hidden"] = tuple(kw["hidden"])
    run_cfg, run_hp = TrainConfig(**kw), HParams(**saved["hparams"])
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise UsageError(f"resume: {path} is unreadable ({type(e).__name__}: {e})")
  from jaxnaf.checkpoint import EXTENDABLE

  fields = {f.name for f in dataclasses.fields(TrainConfig)}
  explicit = given(argv)
  differ = []
  for name in sorted(explicit - set(EXTENDABLE)):
    ours, run = (cfg, run_cfg) if name in fields else (hp, run_hp)
    if getattr(ours, name) != getattr(run, name):
      differ.append(f"{name} {_show(getattr(ours, name))} (the run's is "
                    f"{_show(getattr(run, name))})")
  if differ:
    raise UsageError(f"resume: {', '.join(differ)}: a resumed run keeps the configuration "
                     f"in {path}; only --episodes may change")
  extended = {k: getattr(cfg, k) for k in explicit & set(EXTENDABLE)}  # e.g. more episodes
  return dataclasses.replace(run_cfg, **extended), run_hp


def _show(v) -> str:
  return ",".join(map(str, v)) if isinstance(v, tuple) else str(v)


class StopSignals:
  """SIGINT / SIGTERM set `signum` instead of killing the process, so the driver can
  finish the chunk in flight and checkpoint; a second signal acts as usual at once."""

  SIGNALS = (signal.SIGINT, signal.SIGTERM)

  def __init__(self):
    self.signum = None
    self._previous = {}

  def __enter__(self):
    if threading.current_thread() is threading.main_thread():  # only it may set handlers
      for sig in self.SIGNALS:
        self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def _handle(self, signum, frame):
    self.signum = signum
    signal.signal(signum, self._previous[signum])

  def __exit__(self, *exc):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)


def compile_fns(tr, state):
  """(train_step donating its state, evaluate), compiled for `state`'s shapes.

  evaluate is a `runtime.Background`: the test episodes are first needed after the first
  chunk, so they are traced and compiled (or loaded from the compile cache) on the spare
  core while that chunk trains. It is lowered from the state's shapes alone, as the
  step's first call donates the state's buffers."""
  import jax

  shapes = jax.tree.map(
      lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type), state)
  step = jax.jit(tr.train_step, donate_argnums=0).lower(state).compile()
  evaluate = runtime.Background(
      lambda: jax.jit(tr.evaluate).lower(shapes, jax.random.PRNGKey(0)).compile())
  return step, evaluate


def list_envs() -> None:
  """Every task with its backends, observation and action sizes and default horizon T."""
  from jaxnaf import envs

  models = set(envs.model_names())
  print(f"{'env':26s} {'backends':34s} {'obs':>4s} {'act':>4s} {'T':>5s}  terminates  --model")
  for name in envs.names():
    backends = envs.backends(name)
    task = envs.make(name, backends[0])
    print(f"{name:26s} {','.join(backends):34s} {task.obs_size:4d} {task.action_size:4d} "
          f"{task.horizon:5d}  {'yes' if task.terminates else 'no ':10s}"
          f"  {'fitted,true,nn' if name in models else '-'}")


def run(args, cfg: TrainConfig, hp: HParams) -> int:
  """Trains (with args.resume: continues) one run; returns the exit code."""
  with StopSignals() as stop:  # from here on a signal ends the run at a chunk boundary
    return _train(args, cfg, hp, stop)


def _train(args, cfg: TrainConfig, hp: HParams, stop: StopSignals) -> int:
  import jax
  import numpy as np

  from jaxnaf import checkpoint, trainer
  from jaxnaf.runlog import RunLogger

  resume = bool(args.resume)
  run_dir = args.resume or args.run_dir or os.path.join(
      "runs", f"{cfg.env}-{cfg.algo}-{time.strftime('%Y%m%d-%H%M%S')}")
  saved_steps = checkpoint.steps(run_dir)
  if not resume and saved_steps:
    raise UsageError(f"run-dir: {run_dir} already holds a run's checkpoints; continue it "
                     f"with --resume {run_dir} or choose another --run-dir")
  if resume and not saved_steps:
    raise UsageError(f"resume: no checkpoint in {checkpoint.directory(run_dir)}")
  episodes = cfg.episodes or DEFAULT_EPISODES.get(cfg.env, DEFAULT_EPISODES_OTHER)
  n_chunks = math.ceil(episodes / cfg.episodes_per_chunk)
  key = jax.random.PRNGKey(cfg.seed)
  static, hparams = dataclasses.asdict(cfg), {k: float(v) for k, v in hp._asdict().items()}
  # The driver's progress, checkpointed with the state: metrics.csv holds `chunk` rows.
  progress = {"chunk": 0, "next_eval": 0, "evals": [], "wall_s": 0.0}
  mngr = checkpoint.LazyManager(run_dir, keep=args.keep_checkpoints)
  if resume:  # checked before building anything: a mismatch or a finished run is quick
    where = checkpoint.path(mngr, saved_steps[-1])
    meta = checkpoint.read_meta(mngr, saved_steps[-1])
    checkpoint.check_config(meta, static, hparams, where)
    if not isinstance(meta.get("progress"), dict) or set(progress) - set(meta["progress"]):
      raise checkpoint.CheckpointError(f"checkpoint {where} lacks the driver's progress "
                                       f"({', '.join(progress)})")
    if meta["progress"]["chunk"] >= n_chunks:
      print(f"jaxnaf-train: {run_dir} is complete ({meta['progress']['chunk']} chunks of "
            f"{cfg.episodes_per_chunk} episodes); a larger --episodes extends it", flush=True)
      return 0
  tr = trainer.make(cfg)
  T = tr.task.horizon
  if resume:
    template = jax.eval_shape(tr.init, key, hp)
    # A corrupt checkpoint's late library callbacks print tracebacks: see quiet_stderr.
    with runtime.quiet_stderr(stay_on=(checkpoint.CheckpointError,)):
      state, meta = checkpoint.restore(mngr, saved_steps[-1], template, static, hparams)
    progress = meta["progress"]
  chunk = progress["chunk"]
  log = RunLogger(run_dir, cfg, hp, quiet=args.quiet, total_steps=n_chunks * tr.steps_per_chunk,
                  resume_rows=chunk if resume else None,
                  completed_steps=chunk * tr.steps_per_chunk)
  log.info(f"{cfg.env} ({tr.task.backend}, T={T}, obs {tr.task.obs_size}, act "
           f"{tr.task.action_size}) {cfg.algo}: {n_chunks * cfg.episodes_per_chunk} episodes "
           f"of {T} steps -> {run_dir}" + (f" (resumed at chunk {chunk})" if resume else ""))

  t0 = time.perf_counter()
  with compile_cache.Watch() as cached:
    if not resume:
      state = jax.jit(tr.init)(key, hp)
    step, pending_evaluate = compile_fns(tr, state)
  # init and the step; the test episodes compile in the background
  log.info(f"compiled in {time.perf_counter() - t0:.1f} s{cached.suffix()}")
  evaluate = None
  eval_key = jax.random.PRNGKey(cfg.seed + 1_000_003)

  evals = [tuple(e) for e in progress["evals"]]  # (episodes, env_steps, test return)
  next_eval = progress["next_eval"]
  t_start = time.perf_counter() - progress["wall_s"]  # wall_s counts every session's training

  def save(chunks_done):
    checkpoint.save(mngr, chunks_done, state, static, hparams, {
        "chunk": chunks_done, "next_eval": next_eval, "evals": evals,
        "wall_s": time.perf_counter() - t_start})

  m = None
  while chunk < n_chunks and stop.signum is None:
    state, m = step(state)
    try:
      checkpoint.check_finite(state)
    except checkpoint.NonFiniteError as e:
      log.close()
      last = mngr.latest_step()
      raise checkpoint.NonFiniteError(
          f"{e} after chunk {chunk + 1}; not saved; last good checkpoint: "
          + (checkpoint.path(mngr, last) if last is not None else "none")) from None
    m = {k: float(v) for k, v in jax.device_get(m).items()}
    done_eps = (chunk + 1) * cfg.episodes_per_chunk
    if done_eps >= next_eval or chunk == n_chunks - 1:
      if evaluate is None:  # waiting on its compile is not training time
        wait = time.perf_counter()
        evaluate = pending_evaluate.result()
        t_start += time.perf_counter() - wait
      test = np.asarray(evaluate(state, jax.random.fold_in(eval_key, chunk)))
      m["test_return"] = float(test.mean())
      evals.append((m["episodes"], m["env_steps"], m["test_return"]))
      if done_eps >= next_eval:  # the extra test at the end leaves the schedule as it is
        next_eval = done_eps + cfg.eval_every
    if m["nonfinite"] > 0 and not all(map(math.isfinite, (m["loss"], m["q"]))):
      log.info(f"warning: non-finite loss at chunk {chunk}")
    elapsed = time.perf_counter() - t_start
    m["wall_s"] = elapsed
    m["env_steps_per_s"] = m["env_steps"] / elapsed
    log.chunk(m)
    chunk += 1
    if args.checkpoint_every and chunk % args.checkpoint_every == 0 and chunk < n_chunks:
      save(chunk)
  if chunk not in mngr.all_steps():
    save(chunk)  # the final checkpoint: the end, or the chunk a signal let finish
  if chunk < n_chunks:
    log.close()
    name = signal.Signals(stop.signum).name
    print(f"jaxnaf-train: stopped by {name} after chunk {chunk} of {n_chunks}; checkpoint "
          f"{checkpoint.path(mngr, chunk)}; continue with: jaxnaf-train --resume {run_dir}",
          file=sys.stderr, flush=True)
    return 128 + stop.signum

  eps, steps, rets = zip(*evals)
  best, at = trainer.paper_metric(eps, rets)
  summary = {
      "env": cfg.env, "algo": cfg.algo, "episodes": m["episodes"], "env_steps": m["env_steps"],
      "final_test_return": rets[-1], "best_test_return": best,
      "episodes_to_within_5pct_of_best": at, "env_steps_per_s": m["env_steps_per_s"],
      "wall_s": m["wall_s"], "skipped_updates": m["nonfinite"], "run_dir": run_dir,
      "model": cfg.model,
  }
  if cfg.model != "none":
    summary.update(imagined=m["imagined"], fictional_updates=m["fictional_updates"],
                   refits=m["refits"])
  log.finish(summary, evals)
  return 0


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args, cfg, hp = parse(argv)
    if args.list_envs:
      list_envs()
      return 0
    for name in ("checkpoint_every", "keep_checkpoints"):
      if getattr(args, name) < 0:
        raise UsageError(f"{name}: must be >= 0, got {getattr(args, name)}")
    if args.resume:
      cfg, hp = resumed_config(args, argv, cfg, hp)
    runtime.configure_threads(args.threads)
    compile_cache.enable(disable=not args.compile_cache)
    cfg.validate()
    hp.validate()
    return run(args, cfg, hp)
  except (ValueError, UsageError) as e:  # checkpoint.CheckpointError is a ValueError
    print(f"jaxnaf-train: error: {e}", file=runtime.stderr())
    return 2
  except RuntimeError as e:
    from jaxnaf.checkpoint import NonFiniteError

    if not isinstance(e, NonFiniteError):
      raise
    print(f"jaxnaf-train: error: {e}", file=runtime.stderr())
    return 1
  except KeyboardInterrupt:  # a second SIGINT: the last checkpoint stays
    print("jaxnaf-train: interrupted", file=runtime.stderr())
    return 130


def entry() -> None:
  """The console script: main(), then runtime.exit_process."""
  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
