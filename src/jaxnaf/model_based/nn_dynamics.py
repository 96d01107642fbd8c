"""A global neural-network dynamics model, the paper's negative result (section 5.3).

x_{t+1} = x_t + sd_d * g([x_t; u_t] normalised) + mean_d: a ReLU MLP on standardised
inputs predicting the standardised state change, trained by Adam on squared error from
every real state transition (one minibatch per (vector) env step, inside the compiled
step).
Standardisation uses running moments (Welford) of the inputs and of the changes, so the
velocities and positions of x weigh alike. Deterministic predictions: the paper's NN model
gives means only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnaf.algos import networks, replay
from jaxnaf.algos.learner import AdamState, adam_init, all_finite, guarded_adam


class Moments(NamedTuple):
  count: jax.Array  # []
  mean: jax.Array  # [k]
  m2: jax.Array  # [k] sum of squared deviations (Welford)

  def std(self):
    return jnp.sqrt(self.m2 / jnp.maximum(self.count, 1.0)) + 1e-6


class NNDynamicsState(NamedTuple):
  params: list  # [{w, b}] dense layers
  opt: AdamState
  data: replay.ReplayState  # (x, u, x_next) real state transitions
  inputs: Moments  # of [x; u]
  deltas: Moments  # of x_next - x
  steps: jax.Array  # [] int32: applied training steps
  loss: jax.Array  # [] last training loss (standardised units)


def _moments_init(k: int) -> Moments:
  return Moments(jnp.zeros(()), jnp.zeros(k), jnp.zeros(k))


def _moments_add(m: Moments, v: jax.Array) -> Moments:
  count = m.count + 1.0
  delta = v - m.mean
  mean = m.mean + delta / count
  return Moments(count, mean, m.m2 + delta * (v - mean))


def init(key: jax.Array, dx: int, du: int, hidden: tuple[int, ...], capacity: int):
  sizes = (dx + du,) + tuple(hidden) + (dx,)
  keys = jax.random.split(key, len(sizes) - 1)
  params = [networks.dense_init(k, a, b) for k, a, b in zip(keys, sizes[:-1], sizes[1:])]
  example = (jnp.zeros(dx), jnp.zeros(du), jnp.zeros(dx))
  return NNDynamicsState(params, adam_init(params), replay.init(capacity, example),
                         _moments_init(dx + du), _moments_init(dx), jnp.zeros((), jnp.int32),
                         jnp.zeros(()))


def _net(params, z):
  for layer in params[:-1]:
    z = jax.nn.relu(networks.dense(layer, z))
  return networks.dense(params[-1], z)


def observe(state: NNDynamicsState, x, u, x_next) -> NNDynamicsState:
  """Adds one real transition (x, x_next: [dx], u: [du])."""
  return state._replace(data=replay.add(state.data, (x, u, x_next)),
                        inputs=_moments_add(state.inputs, jnp.concatenate([x, u])),
                        deltas=_moments_add(state.deltas, x_next - x))


def observe_batch(state: NNDynamicsState, x, u, x_next) -> NNDynamicsState:
  """Adds K real transitions (x, x_next: [K, dx], u: [K, du]) in order: the state K
  `observe` calls would give."""
  def add(m, v):
    return _moments_add(m, v), None
  inputs, _ = jax.lax.scan(add, state.inputs, jnp.concatenate([x, u], -1))
  deltas, _ = jax.lax.scan(add, state.deltas, x_next - x)
  return state._replace(data=replay.add_batch(state.data, (x, u, x_next)), inputs=inputs,
                        deltas=deltas)


def predict(state: NNDynamicsState, x: jax.Array, u: jax.Array) -> jax.Array:
  """Mean of x_{t+1}. x: [dx], u: [du] -> [dx] (vmap for batches)."""
  z = (jnp.concatenate([x, u], -1) - state.inputs.mean) / state.inputs.std()
  return x + _net(state.params, z) * state.deltas.std() + state.deltas.mean


def train_step(state: NNDynamicsState, key: jax.Array, batch_size: int, lr) -> NNDynamicsState:
  """One Adam step on the mean squared error of standardised changes."""
  x, u, x_next = replay.sample(state.data, key, batch_size)
  z = (jnp.concatenate([x, u], -1) - state.inputs.mean[None]) / state.inputs.std()[None]
  target = (x_next - x - state.deltas.mean[None]) / state.deltas.std()[None]

  def loss_fn(params):
    return jnp.mean(jnp.sum((_net(params, z) - target) ** 2, -1))

  loss, grads = jax.value_and_grad(loss_fn)(state.params)
  ok = jnp.isfinite(loss) & all_finite(grads)
  params, opt, _ = guarded_adam(grads, state.opt, state.params, state.params, lr, 0.0, ok)
  return state._replace(params=params, opt=opt, steps=state.steps + ok.astype(jnp.int32),
                        loss=jnp.where(ok, loss, state.loss))
