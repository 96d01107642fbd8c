"""Every listed task resets and steps under jit and vmap with finite rewards and
observations of the advertised size; unknown names and backends get clear errors."""

import jax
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
