"""Each model-based task's state vector, observation, reward and termination equal the
environment's on real transitions, and the simulator restarted from a stored state with
the same action reproduces the real next state (the 'true' model)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf import envs

STEPS = 40


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  with jax.numpy_rank_promotion("allow"):
    yield


def real_transitions(task, key):
  """STEPS random-action steps from a reset (restarting after a termination), with the
  spec's functions evaluated beside the env's own values."""
  spec = task.model

  def f(s, k):
    k_u, k_reset = jax.random.split(k)
    u = jax.random.uniform(k_u, (task.action_size,), minval=task.action_low,
                           maxval=task.action_high)
    x = spec.state(s)
    nxt = task.step(s, u)
    x_next = spec.state(nxt)
    row = dict(obs=nxt.obs, obs_fn=spec.obs(x_next), r=nxt.reward,
               r_fn=spec.reward(x, u, x_next), done=nxt.done, done_fn=spec.terminal(x_next),
               x_next=x_next, x_sim=spec.simulate(x, u))
    restart = (nxt.done > 0) if task.terminates else jnp.zeros((), bool)
    nxt = jax.lax.cond(restart, lambda: task.reset(k_reset), lambda: nxt)
    return nxt, row

  s0 = task.reset(key)
  _, rows = jax.lax.scan(f, s0, jax.random.split(key, STEPS))
  return s0, rows


# Contact-rich tasks restart the constraint solver cold (MJX's warm start is not part of
# x), so the restarted step matches to solver tolerance, not bit for bit.
SIM_ATOL = {"halfcheetah": 2e-3, "hopper": 2e-3}


@pytest.mark.parametrize("name", envs.model_names())
def test_spec_matches_the_environment(name):
  task = envs.make(name)
  spec = task.model
  s0, rows = jax.jit(lambda k: real_transitions(task, k))(jax.random.PRNGKey(1))
  rows = jax.device_get(rows)
  assert spec.state(s0).shape == (spec.state_size,)
  np.testing.assert_allclose(np.asarray(spec.obs(spec.state(s0))), np.asarray(s0.obs),
                             rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(rows["obs_fn"], rows["obs"], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(rows["r_fn"], rows["r"], rtol=1e-4, atol=1e-4)
  np.testing.assert_array_equal(rows["done_fn"], rows["done"])
  np.testing.assert_allclose(rows["x_sim"], rows["x_next"], rtol=1e-4,
                             atol=SIM_ATOL.get(name, 1e-4))
  # The transitions are not trivial: rewards and states move.
  assert np.std(rows["r"]) > 0 or name == "inverted_pendulum"
  assert np.std(rows["x_next"], axis=0).max() > 1e-3


def test_unsupported_task_has_no_model():
  assert "ant" not in envs.model_names()
  assert envs.make("ant").model is None


def test_single_target_reacher_is_deterministic():
  task = envs.make("reacher_single")
  a, b = (task.reset(jax.random.PRNGKey(k)) for k in (0, 1))
  np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
  np.testing.assert_allclose(np.asarray(a.pipeline_state.q[2:]), [0.1, 0.1])
