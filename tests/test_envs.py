"""Every listed task resets and steps under jit and vmap with finite rewards and
observations of the advertised size; unknown names and backends get clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rollouts import KEYS, STEPS, random_rollouts

from jaxnaf import envs
from jaxnaf.envs.catalog import CATALOG


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  """Brax broadcasts implicitly; conftest's rank-promotion "raise" is for our own code."""
  with jax.numpy_rank_promotion("allow"):
    yield


@pytest.mark.parametrize("name", envs.names())
def test_task_resets_and_steps_under_jit_and_vmap(name):
  task = envs.make(name)
  assert task.backend in envs.backends(name)
  # what --list-envs prints without building the task
  assert CATALOG[name] == (task.obs_size, task.action_size, task.horizon, task.terminates)
  assert task.action_low.shape == task.action_high.shape == (task.action_size,)
  assert np.all(task.action_low < task.action_high)
  rows = random_rollouts(name)  # jit(vmap(reset, then a scan of steps))
  obs0, obs, rew, done = rows["obs0"], rows["obs"], rows["r"], rows["done"]
  assert obs0.shape == (KEYS, task.obs_size)
  assert obs.shape == (KEYS, STEPS, task.obs_size)
  assert rew.shape == done.shape == (KEYS, STEPS)
  assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
  if name in FIXED_START:
    np.testing.assert_array_equal(obs0[0], obs0[1])
  else:  # different reset keys give different initial states (the tasks randomise starts)
    assert not np.allclose(obs0[0], obs0[1])


FIXED_START = {"reacher_single", "reacher3_single", "gripper_single"}


def test_catalog_lists_every_task():
  assert sorted(CATALOG) == envs.names()


def test_unknown_env_lists_valid_names():
  with pytest.raises(ValueError, match=r"^env: unknown environment 'nope'; valid: .*ant"):
    envs.make("nope")


def test_unsupported_backend_is_named():
  with pytest.raises(ValueError, match="backend"):
    envs.make("ant", backend="warp")
  with pytest.raises(ValueError, match=r"^backend: env 'lqr' is pure JAX .*not 'positional'"):
    envs.make("lqr", backend="positional")


def test_lqr_riccati_optimum_is_the_tasks_return_and_beats_other_policies():
  """lqr's known answer: the float64 Riccati gains, run in the task itself (float32), earn
  -x0^T P_0 x0 from every start, with controls inside the force bounds from the worst
  starts (the box's corners); P_0 equals the optimum of the whole open-loop control
  sequence as one least-squares problem (x_1..T = F x0 + G u_0..T-1); zero and random
  actions, and the optimal gains scaled, earn less."""
  from jaxnaf.envs import lqr

  task = envs.make("lqr")
  gains, p0 = lqr.riccati()
  a, b, q, r = lqr.matrices()
  T = task.horizon
  f = np.concatenate([np.linalg.matrix_power(a, t + 1) for t in range(T)])  # [4T, 4]
  g = np.zeros((4 * T, 2 * T))
  for t in range(T):
    for k in range(t + 1):
      g[4 * t:4 * t + 4, 2 * k:2 * k + 2] = np.linalg.matrix_power(a, t - k) @ b
  qq, rr = np.kron(np.eye(T), q), np.kron(np.eye(T), r)
  h = g.T @ qq @ g + rr
  np.testing.assert_allclose(
      f.T @ qq @ f - f.T @ qq @ g @ np.linalg.solve(h, g.T @ qq @ f), p0, rtol=1e-9)

  def run(x0, policy):
    s = task.reset(jax.random.PRNGKey(0)).replace(obs=x0)
    s = s.replace(pipeline_state=lqr.PointMass(x0[:2], x0[2:]))
    total, u_max = 0.0, 0.0
    for t in range(task.horizon):
      u = policy(t, np.asarray(task.model.state(s), np.float64))
      u_max = max(u_max, float(np.max(np.abs(u))))
      s = task.step(s, jnp.asarray(u, jnp.float32))
      total += float(s.reward)
    return total, u_max

  optimal = lambda t, x: -gains[t] @ x  # noqa: E731
  rng = np.random.default_rng(0)
  for x0 in ([1, 1, 0, 0], [1, -1, 0, 0], [-1, 1, 0, 0], [-0.3, 0.7, 0, 0]):
    x0 = np.asarray(x0, np.float64)
    ret, u_max = run(jnp.asarray(x0, jnp.float32), optimal)
    assert u_max < 0.9  # the bounds never bind: the unconstrained optimum is the optimum
    np.testing.assert_allclose(ret, -x0 @ p0 @ x0, rtol=1e-4)
    worse = [run(jnp.asarray(x0, jnp.float32), f)[0] for f in (
        lambda t, x: np.zeros(2),
        lambda t, x: rng.uniform(-1, 1, 2),
        lambda t, x: -1.2 * gains[t] @ x,
        lambda t, x: -0.8 * gains[t] @ x)]
    assert max(worse) < ret - 1e-3, (worse, ret)
