"""Running observation normalisation (not in the paper; brax SAC's `normalize_observations`).

With `--obs-norm` every net sees z = clip((x - mean) / sqrt(var + EPS), -CLIP, CLIP), the
moments those of every observation x_t the envs have acted on so far, updated inside the
compiled step (Chan et al.'s parallel merge of batch moments: exact for any split of the
stream, and stable in f32). R keeps raw observations and each update normalises its
minibatch with the moments as they stand at that update, as brax does: nothing stored
goes stale.

`wrap(learner, dx)` is a `Learner` with the same interface that carries the `Moments` in
LearnerState.obs (None when off, so the program without it is unchanged) and adds
`observe(state, x) -> state`, which the trainer calls with each vector step's x_t before
that step's updates. Imagination rollouts and tests call policy / q as before and are
normalised the same way.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnaf.algos.learner import Learner, LearnerState

EPS = 1e-8  # var + EPS: a constant coordinate maps to 0, not to inf
CLIP = 10.0  # |z| bound: one outlying observation cannot swamp the nets' inputs


class Moments(NamedTuple):
  count: jax.Array  # shape=(), float32: observations seen
  mean: jax.Array  # [dx]
  m2: jax.Array  # [dx]: sum of squared deviations from the mean


def init(dx: int) -> Moments:
  return Moments(jnp.zeros(()), jnp.zeros(dx), jnp.zeros(dx))


def update(m: Moments, x: jax.Array, valid: jax.Array | None = None) -> Moments:
  """The moments of the stream so far and x: [N, dx] or [dx] (with valid [N] bool, its
  valid rows only). A batch holding a non-finite value is left out (the moments would stay
  NaN for the rest of the run)."""
  x = x.reshape(-1, m.mean.shape[-1])
  if valid is None:
    n = x.shape[0]
    b_mean = jnp.mean(x, 0)
    b_m2 = jnp.sum((x - b_mean) ** 2, 0)
  else:
    w = valid.reshape(-1, 1).astype(x.dtype)
    n = jnp.sum(w)
    b_mean = jnp.sum(w * x, 0) / jnp.maximum(n, 1.0)
    b_m2 = jnp.sum(w * (x - b_mean[None]) ** 2, 0)
  count = m.count + n
  delta = b_mean - m.mean
  new = Moments(count, m.mean + delta * (n / count),
                m.m2 + b_m2 + delta**2 * (m.count * n / count))
  ok = jnp.all(jnp.isfinite(x))
  if valid is not None:  # no valid row: nothing to add
    ok = ok & (n > 0)
  return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, m)


def variance(m: Moments) -> jax.Array:
  """[dx] population variance; 1 before two observations (z = x - mean, unscaled)."""
  return jnp.where(m.count > 1, m.m2 / jnp.maximum(m.count, 1.0), 1.0)


def apply(m: Moments, x: jax.Array) -> jax.Array:
  """z = clip((x - mean) / sqrt(var + EPS)): x [..., dx] -> [..., dx]."""
  return jnp.clip((x - m.mean) / jnp.sqrt(variance(m) + EPS), -CLIP, CLIP)


def wrap(learner: Learner, dx: int) -> Learner:
  """`learner` on normalised observations, its LearnerState carrying the moments."""

  def z(state: LearnerState, x: jax.Array) -> jax.Array:
    return apply(state.obs, x)

  def update_(state: LearnerState, batch, hp, ready=None):
    # The target V'(x') / Q'(x', mu'(x')) sees x' under the same moments as Q(x, u) sees x.
    batch = batch._replace(x=z(state, batch.x), x_next=z(state, batch.x_next))
    return learner.update(state, batch, hp) if ready is None else learner.update(
        state, batch, hp, ready)

  return Learner(
      init=lambda key: learner.init(key)._replace(obs=init(dx)), update=update_,
      policy=lambda state, x: learner.policy(state, z(state, x)),
      policy_and_l=None if learner.policy_and_l is None else (
          lambda state, x: learner.policy_and_l(state, z(state, x))),
      q=lambda state, x, u: learner.q(state, z(state, x), u),
      observe=lambda state, x, valid=None: state._replace(obs=update(state.obs, x, valid)))
