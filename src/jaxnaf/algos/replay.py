"""Fixed-capacity ring buffer as a pytree: init / add / sample, all jittable.

A transition is any pytree of arrays without a batch axis (the trainer stores
`Transition(x, u, r, x_next, terminal, t)`); the buffer stores each leaf as
`[capacity, ...]`. `add` overwrites the oldest slot once full; `sample` draws uniformly
from the slots written so far.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Transition(NamedTuple):
  x: jax.Array  # [dx] observation
  u: jax.Array  # [du] action taken
  r: jax.Array  # [] reward
  x_next: jax.Array  # [dx] next observation
  terminal: jax.Array  # [] 1.0 where the episode ended by termination (no bootstrap)
  t: jax.Array  # [] int32 time index within the episode


def zero_transition(obs_size: int, du: int) -> Transition:
  """The shapes and dtypes R and R_f store: x, x_next [obs_size], u [du], r, terminal, t []."""
  return Transition(x=jnp.zeros(obs_size), u=jnp.zeros(du), r=jnp.zeros(()),
                    x_next=jnp.zeros(obs_size), terminal=jnp.zeros(()),
                    t=jnp.zeros((), jnp.int32))


class ReplayState(NamedTuple):
  data: Any  # pytree of [capacity, ...]
  position: jax.Array  # shape=(), int32: next slot to write
  size: jax.Array  # shape=(), int32: slots written, <= capacity


def init(capacity: int, example: Any) -> ReplayState:
  """An empty buffer shaped like `example` (one transition, no batch axis)."""
  data = jax.tree.map(lambda a: jnp.zeros((capacity,) + jnp.shape(a), jnp.asarray(a).dtype),
                      example)
  return ReplayState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def capacity(state: ReplayState) -> int:
  return jax.tree.leaves(state.data)[0].shape[0]


def add(state: ReplayState, item: Any, valid: jax.Array | bool = True) -> ReplayState:
  """Writes one transition at `position` (if `valid`), wrapping around when full."""
  cap = capacity(state)
  valid = jnp.asarray(valid)
  data = jax.tree.map(
      lambda buf, a: jax.lax.dynamic_update_index_in_dim(
          buf, jnp.where(valid, a, buf[state.position]).astype(buf.dtype),
          state.position, 0),
      state.data, item)
  step = valid.astype(jnp.int32)
  return ReplayState(data, (state.position + step) % cap, jnp.minimum(state.size + step, cap))


def add_batch(state: ReplayState, items: Any, valid: jax.Array | None = None) -> ReplayState:
  """Writes n transitions (leaves [n, ...]) in order; n must not exceed capacity.

  With `valid` ([n] bool) only the valid items are written, packed in order: the buffer
  then holds no placeholders (imagined rollouts stop early at terminations).
  """
  cap = capacity(state)
  n = jax.tree.leaves(items)[0].shape[0]
  if n > cap:
    raise ValueError(f"add_batch: {n} items exceed capacity {cap}")
  if valid is None:
    idx, count = (state.position + jnp.arange(n)) % cap, n
  else:
    valid = jnp.asarray(valid, bool)
    slot = (state.position + jnp.cumsum(valid) - 1) % cap
    idx = jnp.where(valid, slot, cap)  # out of range: dropped by the scatter
    count = jnp.sum(valid).astype(jnp.int32)
  data = jax.tree.map(lambda buf, a: buf.at[idx].set(a.astype(buf.dtype), mode="drop"),
                      state.data, items)
  return ReplayState(data, (state.position + count) % cap, jnp.minimum(state.size + count, cap))


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Any:
  """Uniform over written slots: leaves [batch_size, ...]. Needs size >= 1."""
  idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
  return jax.tree.map(lambda buf: buf[idx], state.data)
