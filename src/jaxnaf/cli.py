"""`jaxnaf-train`: the impure driver around the compiled training step.

Python only drives: it parses options, compiles `train_step` once, calls it chunk by
chunk, runs test episodes, and writes the run directory (config.json, metrics.csv,
curve.png, summary.json). It is NOT a jittable function; nothing here runs per env step.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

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
  run.add_argument("--threads", default="1",
                   help="XLA CPU threading: 1 = pin to one core (fastest at these sizes), "
                        "auto = XLA's default, N = pin to N cores")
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


def list_envs() -> None:
  from jaxnaf import envs
  from jaxnaf.envs.brax_envs import BRAX_TASKS

  models = set(envs.model_names())
  print(f"{'env':26s} {'backends':34s} {'T':>5s}  terminates  --model")
  for name in envs.names():
    _, backends, horizon, term = BRAX_TASKS[name]
    print(f"{name:26s} {','.join(backends):34s} {horizon:5d}  {'yes' if term else 'no ':10s}"
          f"  {'fitted,true,nn' if name in models else '-'}")


def run(args, cfg: TrainConfig, hp: HParams) -> dict:
  import jax
  import numpy as np

  from jaxnaf import trainer
  from jaxnaf.runlog import RunLogger

  tr = trainer.make(cfg)
  T = tr.task.horizon
  episodes = cfg.episodes or DEFAULT_EPISODES.get(cfg.env, DEFAULT_EPISODES_OTHER)
  n_chunks = math.ceil(episodes / cfg.episodes_per_chunk)
  run_dir = args.run_dir or os.path.join(
      "runs", f"{cfg.env}-{cfg.algo}-{time.strftime('%Y%m%d-%H%M%S')}")
  log = RunLogger(run_dir, cfg, hp, quiet=args.quiet, total_steps=n_chunks * tr.steps_per_chunk)
  log.info(f"{cfg.env} ({tr.task.backend}, T={T}, obs {tr.task.obs_size}, act "
           f"{tr.task.action_size}) {cfg.algo}: {n_chunks * cfg.episodes_per_chunk} episodes "
           f"of {T} steps -> {run_dir}")

  t0 = time.perf_counter()
  state = jax.jit(tr.init)(jax.random.PRNGKey(cfg.seed), hp)
  step = jax.jit(tr.train_step, donate_argnums=0).lower(state).compile()
  evaluate = jax.jit(tr.evaluate).lower(state, jax.random.PRNGKey(0)).compile()
  log.info(f"compiled in {time.perf_counter() - t0:.1f} s")
  eval_key = jax.random.PRNGKey(cfg.seed + 1_000_003)

  evals = []  # (episodes, env_steps, test return)
  next_eval = 0
  t_start = time.perf_counter()
  for chunk in range(n_chunks):
    state, m = step(state)
    m = {k: float(v) for k, v in jax.device_get(m).items()}
    done_eps = (chunk + 1) * cfg.episodes_per_chunk
    if done_eps >= next_eval or chunk == n_chunks - 1:
      test = np.asarray(evaluate(state, jax.random.fold_in(eval_key, chunk)))
      m["test_return"] = float(test.mean())
      evals.append((m["episodes"], m["env_steps"], m["test_return"]))
      next_eval = done_eps + cfg.eval_every
    if m["nonfinite"] > 0 and not all(map(math.isfinite, (m["loss"], m["q"]))):
      log.info(f"warning: non-finite loss at chunk {chunk}")
    elapsed = time.perf_counter() - t_start
    m["wall_s"] = elapsed
    m["env_steps_per_s"] = m["env_steps"] / elapsed
    log.chunk(m)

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
  return summary


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args, cfg, hp = parse(argv)
    if args.list_envs:
      list_envs()
      return 0
    from jaxnaf import runtime
    runtime.configure_threads(args.threads)
    cfg.validate()
    hp.validate()
    run(args, cfg, hp)
  except (ValueError, UsageError) as e:
    print(f"jaxnaf-train: error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print("jaxnaf-train: interrupted", file=sys.stderr)
    return 130
  return 0


if __name__ == "__main__":
  sys.exit(main())
