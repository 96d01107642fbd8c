"""What NAF and DDPG share: the learner state, its interface, Adam, the guard.

A learner is a `Learner` of pure functions (optax style); the trainer only calls these, so
`--algo naf|ddpg` swaps one for the other without touching the training loop.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax


class LearnerState(NamedTuple):
  params: Any
  stats: Any  # batch-norm running moments ({} when off)
  target_params: Any
  target_stats: Any
  opt_state: Any  # optax.scale_by_adam state (DDPG: a dict of two)
  updates: jax.Array  # shape=(), int32: applied updates
  nonfinite: jax.Array  # shape=(), int32: updates skipped for a non-finite loss or gradient


class Learner(NamedTuple):
  init: Callable  # key -> LearnerState
  update: Callable  # (LearnerState, Transition [B], HParams) -> (LearnerState, metrics)
  policy: Callable  # (LearnerState, x [B, dx]) -> mu [B, du]
  policy_and_l: Callable | None  # NAF: (LearnerState, x) -> (mu, L [B, du, du])
  q: Callable  # (LearnerState, x [B, dx], u [B, du]) -> Q [B]


def adam_step(grads, opt_state, params, lr):
  """One Adam step with a traced learning rate (lr may be a vmapped sweep leaf)."""
  updates, opt_state = optax.scale_by_adam().update(grads, opt_state, params)
  return optax.apply_updates(params, jax.tree.map(lambda g: -lr * g, updates)), opt_state


def soft_update(target, online, tau):
  """theta' <- tau theta + (1 - tau) theta'."""
  return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def l2_penalty(params) -> jax.Array:
  """Sum of squared weight matrices (biases and batch-norm parameters excluded)."""
  leaves = jax.tree_util.tree_leaves_with_path(params)
  return sum(jnp.sum(v**2) for path, v in leaves
             if getattr(path[-1], "key", None) == "w")


def all_finite(tree) -> jax.Array:
  leaves = jax.tree.leaves(tree)
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in leaves]))


def guarded(old: LearnerState, new: LearnerState, loss, grads, metrics):
  """Keeps `old` (and counts a skip) where the loss or any gradient is non-finite."""
  ok = jnp.isfinite(loss) & all_finite(grads)
  state = jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)
  state = state._replace(updates=old.updates + ok.astype(jnp.int32),
                         nonfinite=old.nonfinite + (~ok).astype(jnp.int32))
  return state, {**metrics, "skipped": (~ok).astype(jnp.float32)}


def copy(tree):
  """Fresh buffers (targets start equal to, but never aliased with, the online params)."""
  return jax.tree.map(jnp.copy, tree)
