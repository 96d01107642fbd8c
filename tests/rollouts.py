"""One compiled random-action rollout per task, shared by test_envs, test_models and
test_suite: the three files check different things about the same transitions, so each
task's rollout runs once per test run, in whichever xdist worker asks first; the other
waits on a file lock and reads its result (the values are a deterministic function of
the task and PRNGKey(0)), the way pytest-xdist's docs share a session fixture between
workers. Without the shared directory (a plain `pytest` run) it simply runs here."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf import envs

SHARED_ENV = "JAXNAF_TEST_SHARED"  # conftest: a directory of this run's, for every worker

KEYS = 2  # reset keys, vmapped
STEPS = 40  # random-action steps per key (restarting after a termination)


def random_action(task, key):
  return jax.random.uniform(key, (task.action_size,), minval=task.action_low,
                            maxval=task.action_high)


@functools.cache
def random_rollouts(name: str) -> dict:
  """`compute(name)`, once per test run across the workers (see the module docstring)."""
  shared = os.environ.get(SHARED_ENV)
  if not shared:
    return compute(name)
  import filelock

  os.makedirs(shared, exist_ok=True)
  path = os.path.join(shared, f"rollouts-{name}.npz")
  with filelock.FileLock(path + ".lock"):
    if not os.path.exists(path):
      rows = compute(name)
      np.savez(path + ".tmp.npz", **rows)
      os.replace(path + ".tmp.npz", path)
  with np.load(path) as f:
    return {k: f[k] for k in f.files}


def compute(name: str) -> dict:
  """KEYS resets and STEPS random-action steps from each, one jit of a vmap: the env's
  values, and where the task has a ModelSpec its functions of x beside them.

  Rows [KEYS, STEPS, ...]: obs, r, done; with a spec also obs_fn = obs(x'), r_fn =
  reward(x, u, x'), done_fn = terminal(x'), x_next = state(s'), x_sim = simulate(x, u).
  Per key: obs0, and with a spec x0 = state(s0), obs0_fn = obs(x0).

  A suite task's scripted-controller check (`scripted.POLICIES`: T steps) rides in the same
  vmapped program as 6 more rows, 3 reset keys under the controller and the same 3 under
  random actions: one MJX step compiled per task, not one per check. Its rows
  [6, T]: scripted_d (the task's goal distance after each step) and scripted_err [6, T, 2]
  (max |simulate(x, u) - x'| over q and over qd).
  """
  import scripted

  task = envs.make(name)
  spec = task.model
  plan = scripted.POLICIES.get(name)
  policy, T = (plan[0](), plan[1]) if plan else (None, STEPS)
  n = max(STEPS, T)
  nq = task.mj_model.nq

  def rollout(key, use_policy):
    k_reset, k_u = jax.random.split(key)
    s0 = task.reset(k_reset)

    def f(s, inp):
      t, k = inp
      k_a, k_restart = jax.random.split(k)
      u = random_action(task, k_a)
      if plan:
        u = jnp.where(use_policy, policy(spec.state(s), t), u)
      nxt = task.step(s, u)
      row = dict(obs=nxt.obs, r=nxt.reward, done=nxt.done)
      if spec is not None:
        x, x_next = spec.state(s), spec.state(nxt)
        row.update(obs_fn=spec.obs(x_next), r_fn=spec.reward(x, u, x_next),
                   done_fn=spec.terminal(x_next), x_next=x_next, x_sim=spec.simulate(x, u))
      if plan:
        err = jnp.abs(row["x_sim"] - x_next)
        row.update(scripted_d=scripted.distance(name)(x_next),
                   scripted_err=jnp.stack([err[:nq].max(), err[nq:].max()]))
      if task.terminates:
        nxt = jax.lax.cond(nxt.done > 0, lambda: task.reset(k_restart), lambda: nxt)
      return nxt, row

    _, rows = jax.lax.scan(f, s0, (jnp.arange(n), jax.random.split(k_u, n)))
    first = dict(obs0=s0.obs)
    if spec is not None:
      first.update(x0=spec.state(s0), obs0_fn=spec.obs(spec.state(s0)))
    return dict(first, **rows)

  keys = jax.random.split(jax.random.PRNGKey(0), KEYS)
  use_policy = jnp.zeros(KEYS, bool)
  if plan:
    keys = jnp.concatenate([keys, jnp.tile(jax.random.split(jax.random.PRNGKey(3), 3), (2, 1))])
    use_policy = jnp.concatenate([use_policy, jnp.repeat(jnp.array([True, False]), 3)])
  with jax.numpy_rank_promotion("allow"):  # brax broadcasts implicitly
    out = jax.device_get(jax.jit(jax.vmap(rollout))(keys, use_policy))
  rows = {k: v[:KEYS] if k in ("obs0", "x0", "obs0_fn") else v[:KEYS, :STEPS]
          for k, v in out.items() if not k.startswith("scripted_")}
  if plan:
    rows.update({k: out[k][KEYS:, :T] for k in ("scripted_d", "scripted_err")})
  return rows
