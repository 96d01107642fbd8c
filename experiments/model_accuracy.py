"""How well the fitted time-varying linear-Gaussian model predicts a task's real dynamics.

Fits on n episodes (actions: OU noise at the training noise scale around u = 0, as the
policy explores early on) and scores on n fresh ones from the same start distribution:
the one-step error of the mean prediction against "x' = x" (no change), and the error of
l-step open-loop predictions from real states with the real actions, each as RMSE over
the state coordinates normalised by their spread in the data. The fit is the training
step's own refit (`model_based.fitted_model`, B = the n episodes, B_old = `--old-episodes`
more: 0 as at the first refit, n as at every later one), with `--prior pooled` or
`--prior gmm`. Writes --out (JSON).

    python experiments/model_accuracy.py --env reacher_single \
        --out experiments/results/model_accuracy_reacher_single.json
    python experiments/model_accuracy.py --env reacher_single --prior gmm \
        --out experiments/results/model_accuracy_reacher_single_gmm.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="reacher_single")
  p.add_argument("--episodes", type=int, default=5, help="n: episodes to fit on")
  p.add_argument("--rollout-length", type=int, default=10)
  p.add_argument("--noise-scale", type=float, default=0.3)
  p.add_argument("--old-episodes", type=int, default=0,
                 help="episodes in B_old (0 = empty, or n); the prior pools B and B_old")
  p.add_argument("--prior", default="pooled", choices=("pooled", "gmm"))
  p.add_argument("--prior-clusters", type=int, default=0, help="--prior gmm: K (0 = GPS's rule)")
  p.add_argument("--out", required=True)
  args = p.parse_args(argv)

  import jax
  import jax.numpy as jnp
  import numpy as np

  from jaxnaf import envs, model_based
  from jaxnaf.algos import exploration
  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.model_based import dynamics, imagination

  task = envs.make(args.env)
  spec = task.model
  T, du = task.horizon, task.action_size
  hp = HParams()

  def episode(key):
    def f(carry, k):
      s, n = carry
      k_n, _ = jax.random.split(k)
      n, _ = exploration.step("ou", exploration.NoiseState(n), k_n, hp)
      u = jnp.clip(args.noise_scale * n, -1.0, 1.0)
      nxt = task.step(s, task.to_env(u))
      return (nxt, n), (spec.state(s), u, spec.state(nxt))
    k0, k1 = jax.random.split(key)
    return jax.lax.scan(f, (task.reset(k0), jnp.zeros(du)), jax.random.split(k1, T))[1]

  with jax.numpy_rank_promotion("allow"):
    collect = jax.jit(jax.vmap(episode))
    x, u, xn = collect(jax.random.split(jax.random.PRNGKey(0), args.episodes))
    xt, ut, xnt = collect(jax.random.split(jax.random.PRNGKey(1), args.episodes))
  n = args.episodes
  cfg = TrainConfig(env=args.env, model="fitted", refit_episodes=n, prior=args.prior,
                    prior_clusters=args.prior_clusters).validate()
  refit = jax.jit(model_based.fitted_model(cfg, task).refit)
  b = imagination.EpisodeBuffer(x, u, xn, jnp.ones((n, T)))
  if args.old_episodes not in (0, n):
    raise SystemExit(f"--old-episodes: 0 or --episodes ({n}), got {args.old_episodes}")
  b_old = imagination.buffer_init(n, T, spec.state_size, du)
  if args.old_episodes:
    with jax.numpy_rank_promotion("allow"):
      b_old = imagination.EpisodeBuffer(*collect(jax.random.split(jax.random.PRNGKey(3), n)),
                                        jnp.ones((n, T)))
  model = refit(dynamics.empty(T, spec.state_size, du), jax.random.PRNGKey(2), b, b_old)
  scale = np.maximum(np.asarray(jnp.concatenate([xt, xnt], 1)).reshape(-1, spec.state_size)
                     .std(0), 1e-6)
  moving = scale > 1e-4  # coordinates that never move (a fixed target) are left out

  def rmse(a, b):
    e = (np.asarray(a) - np.asarray(b)) / scale
    return float(np.sqrt(np.mean(e[..., moving] ** 2)))

  ts = jnp.arange(T)
  pred = jax.vmap(jax.vmap(lambda a, b, t: dynamics.predict(model, a, b, t),
                           in_axes=(0, 0, 0)), in_axes=(0, 0, None))(xt, ut, ts)
  out = {"env": args.env, "fit_episodes": n, "state_size": spec.state_size,
         "prior": args.prior, "old_episodes": args.old_episodes,
         "one_step_rmse": rmse(pred, xnt), "no_change_rmse": rmse(xt, xnt)}
  L = args.rollout_length

  def open_loop(x0, us, t0):
    def f(xc, k):
      return dynamics.predict(model, xc, us[k], t0 + k), None
    return jax.lax.fori_loop(0, L, lambda k, xc: f(xc, k)[0], x0)

  starts = range(0, T - L, 5)
  ol = [jax.vmap(open_loop, in_axes=(0, 0, None))(xt[:, t0], ut[:, t0:t0 + L], t0)
        for t0 in starts]
  truth = [xnt[:, t0 + L - 1] for t0 in starts]
  out[f"open_loop_{L}_step_rmse"] = rmse(jnp.stack(ol), jnp.stack(truth))
  out[f"no_change_{L}_step_rmse"] = rmse(jnp.stack([xt[:, t0] for t0 in starts]),
                                         jnp.stack(truth))
  out["max_abs_F"] = float(jnp.max(jnp.abs(model.F)))
  out["command"] = "python experiments/model_accuracy.py " + " ".join(sys.argv[1:])
  os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(out, f, indent=2)
  print(json.dumps(out, indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
