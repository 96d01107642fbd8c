"""One MJX `PipelineEnv` for the task suite, driven by a `TaskDef` (`base.py`).

Apart from `base.py` so that the task definitions, and with them the catalog of names
every command validates against, load without brax and MJX.
"""

from __future__ import annotations

import jax.numpy as jnp
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf

from jaxnaf.envs.models import ModelSpec
from jaxnaf.envs.suite.base import TaskDef


class SuiteEnv(PipelineEnv):
  """A `TaskDef` as a Brax env on the MJX backend."""

  def __init__(self, task: TaskDef):
    sys = mjcf.loads(task.xml)
    super().__init__(sys=sys, backend="mjx", n_frames=task.n_frames)
    self.task = task

  def state_vector(self, state: State):
    """x [dx] = [q, qd, c] of a Brax state."""
    ps = state.pipeline_state
    return jnp.concatenate([ps.q, ps.qd, state.info["c"]])

  def reset(self, rng) -> State:
    q, qd, c = self.task.init(rng)
    ps = self.pipeline_init(q, qd)
    x = jnp.concatenate([q, qd, c])
    zero = jnp.zeros(())
    return State(ps, self.task.obs(x), zero, zero, {}, {"c": c})

  def step(self, state: State, action) -> State:
    ps = self.pipeline_step(state.pipeline_state, action)
    x = self.state_vector(state)
    x_next = jnp.concatenate([ps.q, ps.qd, state.info["c"]])
    return state.replace(pipeline_state=ps, obs=self.task.obs(x_next),
                         reward=self.task.reward(x, action, x_next))


def make_suite_spec(env: SuiteEnv) -> ModelSpec:
  """The suite task's `ModelSpec`; `simulate` restarts MJX at (q, qd) and keeps c."""
  nq, nqd = env.sys.q_size(), env.sys.qd_size()

  def simulate(x, u):
    ps = env.pipeline_step(env.pipeline_init(x[:nq], x[nq:nq + nqd]), u)
    return jnp.concatenate([ps.q, ps.qd, x[nq + nqd:]])

  return ModelSpec(
      state_size=nq + nqd + env.task.nc,
      state=env.state_vector,
      obs=env.task.obs, reward=env.task.reward,
      terminal=lambda x: jnp.zeros((), x.dtype), simulate=simulate)
