"""A user's own environment, defined outside the package: what `jaxnaf.register_env` and
`jaxnaf-train --env user_env:make` train (tests/test_api.py).

A point mass on a line pulled to 0 (x = [p, v], u in [-1, 1]), written as a Brax env is,
in pure JAX: reset(key) and step(state, action) return a State with obs, reward and done.
`make` returns the Task with its ModelSpec, so --model true|fitted work on it; `make_bare`
returns the env alone (its T from --horizon).
"""

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxnaf import envs
from jaxnaf.envs.models import ModelSpec

DT = 0.1


@struct.dataclass
class State:
  pipeline_state: Any
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict = struct.field(default_factory=dict)
  info: dict = struct.field(default_factory=dict)


def simulate(x, u):
  """x [2], u [1] -> x' [2]: v' = v + dt u, p' = p + dt v'."""
  v = x[1] + DT * jnp.clip(u[0], -1.0, 1.0)
  return jnp.stack([x[0] + DT * v, v])


def reward(x, u, x_next):
  return -(x_next[0] ** 2 + 0.1 * jnp.sum(jnp.clip(u, -1.0, 1.0) ** 2))


class Line:
  """The env: brax's interface (reset, step, action_size, observation_size)."""

  action_size = 1
  observation_size = 2
  backend = "jax"
  dt = DT

  def reset(self, key) -> State:
    x = jnp.stack([jax.random.uniform(key, (), jnp.float32, -1.0, 1.0), jnp.zeros(())])
    return State(None, x, jnp.zeros(()), jnp.zeros(()))

  def step(self, state: State, action) -> State:
    x_next = simulate(state.obs, action)
    return state.replace(obs=x_next, reward=reward(state.obs, action, x_next))


def make():
  spec = ModelSpec(state_size=2, state=lambda s: s.obs, obs=lambda x: x, reward=reward,
                   terminal=lambda x: jnp.zeros((), x.dtype), simulate=simulate)
  return envs.from_brax(Line(), horizon=20, model=spec)


def make_bare():
  return Line()


def needs_argument(n):  # not a factory: it cannot be called with no arguments
  return Line()


def returns_number():  # a factory of something that is no env
  return 3


NOT_CALLABLE = 3
