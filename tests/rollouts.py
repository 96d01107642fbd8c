"""One compiled random-action rollout per task, shared by test_envs, test_models and
test_suite: the three files check different things about the same transitions, and the
same program (same code, same shapes) compiles once per test run, whichever worker gets
to it first: the others load it from the run's compile cache (conftest)."""

from __future__ import annotations

import functools

import jax

from jaxnaf import envs

KEYS = 2  # reset keys, vmapped
STEPS = 40  # random-action steps per key (restarting after a termination)


def random_action(task, key):
  return jax.random.uniform(key, (task.action_size,), minval=task.action_low,
                            maxval=task.action_high)


@functools.cache
def random_rollouts(name: str) -> dict:
  """KEYS resets and STEPS random-action steps from each, one jit of a vmap: the env's
  values, and where the task has a ModelSpec its functions of x beside them.

  Rows [KEYS, STEPS, ...]: obs, r, done; with a spec also obs_fn = obs(x'), r_fn =
  reward(x, u, x'), done_fn = terminal(x'), x_next = state(s'), x_sim = simulate(x, u).
  Per key: obs0, and with a spec x0 = state(s0), obs0_fn = obs(x0).
  """
  task = envs.make(name)
  spec = task.model

  def rollout(key):
    k_reset, k_u = jax.random.split(key)
    s0 = task.reset(k_reset)

    def f(s, k):
      k_a, k_restart = jax.random.split(k)
      u = random_action(task, k_a)
      nxt = task.step(s, u)
      row = dict(obs=nxt.obs, r=nxt.reward, done=nxt.done)
      if spec is not None:
        x, x_next = spec.state(s), spec.state(nxt)
        row.update(obs_fn=spec.obs(x_next), r_fn=spec.reward(x, u, x_next),
                   done_fn=spec.terminal(x_next), x_next=x_next, x_sim=spec.simulate(x, u))
      if task.terminates:
        nxt = jax.lax.cond(nxt.done > 0, lambda: task.reset(k_restart), lambda: nxt)
      return nxt, row

    _, rows = jax.lax.scan(f, s0, jax.random.split(k_u, STEPS))
    first = dict(obs0=s0.obs)
    if spec is not None:
      first.update(x0=spec.state(s0), obs0_fn=spec.obs(spec.state(s0)))
    return dict(first, **rows)

  keys = jax.random.split(jax.random.PRNGKey(0), KEYS)
  with jax.numpy_rank_promotion("allow"):  # brax broadcasts implicitly
    return jax.device_get(jax.jit(jax.vmap(rollout))(keys))
