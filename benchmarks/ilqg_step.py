"""Cost of one refit and one iLQG step at single-target reacher's size (T = 50, dx = 13,
du = 2, n = 5 episodes), on this CPU, pinned to one core. The data are 5 episodes of
random actions in the real environment; the times are medians of jitted calls.
Writes benchmarks/results/cpu_ilqg_reacher.json.

    python benchmarks/ilqg_step.py
"""

import json
import os
import platform
import sys
import time

from jaxnaf.infra import runtime

runtime.configure_threads("1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxnaf import envs  # noqa: E402
from jaxnaf.model_based import dynamics, ilqg  # noqa: E402


def main() -> int:
  task = envs.make("reacher_single")
  spec = task.model
  T, n, du, dx = task.horizon, 5, task.action_size, spec.state_size

  def episode(key):
    def f(s, k):
      u = jax.random.uniform(k, (du,), minval=-1.0, maxval=1.0)
      nxt = task.step(s, u)
      return nxt, (spec.state(s), u, spec.state(nxt))
    return jax.lax.scan(f, task.reset(key), jax.random.split(key, T))[1]

  with jax.numpy_rank_promotion("allow"):
    x, u, xn = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), n))
  w = jnp.ones((n, T))

  def refit(x, u, xn, w):
    y = jnp.concatenate([x, u, xn], -1).reshape(-1, 2 * dx + du)
    return dynamics.fit(x, u, xn, w, dynamics.pooled_prior(y, w.reshape(-1)))

  def plan(model, x, u, w, prev, eta):
    def cost_t(xu, t):
      return -spec.reward(xu[:dx], xu[dx:], model.F[t] @ xu + model.f[t])
    C, c = ilqg.quadratic_cost(cost_t, jnp.concatenate([x, u], -1), jnp.arange(T), w)
    return ilqg.step(model, C, c, prev, eta, 0.2)

  def timed(fn, *a, repeats=20):
    jax.block_until_ready(fn(*a))
    ts = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(*a))
      ts.append(time.perf_counter() - t0)
    return float(np.median(ts))

  refit_j = jax.jit(refit)
  model = refit_j(x, u, xn, w)
  prev = ilqg.initial_controller(T, dx, du, 0.1)
  plan_j = jax.jit(plan)
  ctrl, info = plan_j(model, x, u, w, prev, jnp.ones(()))
  out = {
      "command": "python benchmarks/ilqg_step.py",
      "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                  "jax": jax.__version__, "device": str(jax.devices()[0]),
                  "threads": "pinned to one core"},
      "sizes": {"T": T, "dx": dx, "du": du, "episodes": n},
      "refit_ms": 1e3 * timed(refit_j, x, u, xn, w),
      "ilqg_step_ms": 1e3 * timed(plan_j, model, x, u, w, prev, jnp.ones(())),
      "dual_iterations": int(info.iterations), "kl": float(info.kl), "kl_target": 0.2 * T,
      "converged": bool(info.converged), "eta": float(info.eta),
  }
  out["ilqg_ms_per_dual_iteration"] = out["ilqg_step_ms"] / max(out["dual_iterations"], 1)
  path = os.path.join(os.path.dirname(__file__), "results", "cpu_ilqg_reacher.json")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(out, f, indent=2)
  print(json.dumps(out, indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
