"""A task whose episodes end early, in pure JAX (no physics engine): a point balanced on
an unstable line (x = [p, v], v' = v + dt (3 p + u), p' = p + dt v', u in [-1, 1]), +1 per
step alive, ended where |p| > 1. From a random start an episode lasts from a few steps to
the whole T = 20, so members of different seeds stop at their episode counts in different
chunks (tests/test_episodes.py). tests/user_env.py's line, with another reset and step."""

import jax
import jax.numpy as jnp
from user_env import DT, Line, State

from jaxnaf import envs


class Falling(Line):

  def reset(self, key) -> State:
    x = jax.random.uniform(key, (2,), jnp.float32, -0.3, 0.3)
    return State(None, x, jnp.zeros(()), jnp.zeros(()))

  def step(self, state: State, action) -> State:
    u = jnp.clip(action[0], -1.0, 1.0)
    v = state.obs[1] + DT * (3.0 * state.obs[0] + u)
    x = jnp.stack([state.obs[0] + DT * v, v])
    done = (jnp.abs(x[0]) > 1.0).astype(jnp.float32)
    return state.replace(obs=x, reward=1.0 - 0.1 * u ** 2, done=done)


def make():
  return envs.from_brax(Falling(), horizon=20, terminates=True)
