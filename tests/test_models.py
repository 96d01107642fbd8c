"""Each model-based task's state vector, observation, reward and termination equal the
environment's on real transitions, and the simulator restarted from a stored state with
the same action reproduces the real next state (the 'true' model)."""

import jax
import numpy as np
import pytest
from rollouts import KEYS, random_rollouts

from jaxnaf import envs


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  with jax.numpy_rank_promotion("allow"):
    yield


# Contact-rich tasks restart the constraint solver cold (MJX's warm start is not part of
# x), so the restarted step matches to solver tolerance, not bit for bit.
SIM_ATOL = {"halfcheetah": 2e-3, "hopper": 2e-3}


# Reversed: test_envs.py walks the same tasks forward, often on the other xdist worker at
# the same time; meeting in the middle, each loads the other's programs from the cache.
@pytest.mark.parametrize("name", envs.model_names()[::-1])
def test_spec_matches_the_environment(name):
  """STEPS random-action steps from KEYS resets (restarting after a termination), the
  spec's functions evaluated beside the env's own values (tests/rollouts.py)."""
  spec = envs.make(name).model
  rows = random_rollouts(name)
  assert rows["x0"].shape == (KEYS, spec.state_size)
  np.testing.assert_allclose(rows["obs0_fn"], rows["obs0"], rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(rows["obs_fn"], rows["obs"], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(rows["r_fn"], rows["r"], rtol=1e-4, atol=1e-4)
  np.testing.assert_array_equal(rows["done_fn"], rows["done"])
  np.testing.assert_allclose(rows["x_sim"], rows["x_next"], rtol=1e-4,
                             atol=SIM_ATOL.get(name, 1e-4))
  # The transitions are not trivial: rewards and states move.
  assert np.std(rows["r"]) > 0 or name == "inverted_pendulum"
  assert np.std(rows["x_next"], axis=(0, 1)).max() > 1e-3


def test_unsupported_task_has_no_model():
  assert "ant" not in envs.model_names()
  assert envs.make("ant").model is None


def test_single_target_reacher_is_deterministic():
  task = envs.make("reacher_single")
  reset = jax.jit(task.reset)  # one compile, not MJX op by op
  a, b = (reset(jax.random.PRNGKey(k)) for k in (0, 1))
  np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
  np.testing.assert_allclose(np.asarray(a.pipeline_state.q[2:]), [0.1, 0.1])
