"""Algorithm 2's pieces: the episode buffers B / B_old and l-step imagination rollouts.

B holds the current batch of n episodes as [n, T] arrays of states (the model-based state
vector x of `envs/models.py`, not the observation), so the time-varying fit reads step t
of every episode at once; a 0/1 weight marks the steps an episode actually reached. With
K envs side by side, each vector step writes K steps at once, one per episode slot
(`buffer_add_batch`).

A rollout starts from m transitions drawn from B_old, acts with the current policy plus
exploration noise, steps the time index and the model l times, and returns observation
transitions for the fictional buffer R_f with rewards from the task's known reward
function. A branch stops at a termination, at the horizon T, or where the model's state
goes non-finite or (for learned models) leaves the region the data cover; later steps of
that branch are marked invalid and never stored.

The model is any `step(key, x, u, t) -> x_next` (x: [dx], u: [du] normalised, t: [] int):
the fitted time-varying linear-Gaussian model, the simulator restarted from x (the 'true'
model) or a global NN (see `model_based.py`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnaf.algos.replay import Transition


class EpisodeBuffer(NamedTuple):
  x: jax.Array  # [n, T, dx] state x_t
  u: jax.Array  # [n, T, du] action (normalised)
  x_next: jax.Array  # [n, T, dx] state x_{t+1}
  w: jax.Array  # [n, T] 1.0 where the episode reached step t


def buffer_init(n: int, T: int, dx: int, du: int) -> EpisodeBuffer:
  return EpisodeBuffer(jnp.zeros((n, T, dx)), jnp.zeros((n, T, du)), jnp.zeros((n, T, dx)),
                       jnp.zeros((n, T)))


def buffer_add(b: EpisodeBuffer, episode: jax.Array, t: jax.Array, x, u, x_next) -> EpisodeBuffer:
  """Stores step t of episode slot `episode` (both [] int32)."""
  def put(buf, v):
    return jax.lax.dynamic_update_slice(buf, v[None, None].astype(buf.dtype),
                                        (episode, t) + (0,) * v.ndim)
  return EpisodeBuffer(put(b.x, x), put(b.u, u), put(b.x_next, x_next),
                       put(b.w, jnp.ones(())))


def buffer_add_batch(b: EpisodeBuffer, episode: jax.Array, t: jax.Array, x, u,
                     x_next) -> EpisodeBuffer:
  """Stores step t[j] of episode slot episode[j] for each of K transitions (episode, t:
  [K] int32, distinct slots; x, x_next: [K, dx]; u: [K, du])."""
  def put(buf, v):
    return buf.at[episode, t].set(v.astype(buf.dtype))
  return EpisodeBuffer(put(b.x, x), put(b.u, u), put(b.x_next, x_next),
                       put(b.w, jnp.ones(episode.shape)))


def buffer_clear(b: EpisodeBuffer) -> EpisodeBuffer:
  return b._replace(w=jnp.zeros_like(b.w))


def sample_starts(b: EpisodeBuffer, key: jax.Array, m: int):
  """m (x_t, t) drawn uniformly from the steps B holds: x [m, dx], t [m] int32."""
  n, T = b.w.shape
  logits = jnp.where(b.w.reshape(-1) > 0, 0.0, -jnp.inf)
  flat = jax.random.categorical(key, logits, shape=(m,))
  return b.x.reshape(n * T, -1)[flat], (flat % T).astype(jnp.int32)


def data_box(b: EpisodeBuffer, margin: float = 0.5):
  """Per-coordinate [lo, hi] of the states B holds, widened by margin * range: [dx] each.

  A learned model is trusted only near its data: an imagined branch that leaves this box
  stops (a fitted linear model extrapolated far off its samples makes transitions that
  only teach Q the model's errors).
  """
  x = jnp.concatenate([b.x, b.x_next], 1).reshape(-1, b.x.shape[-1])
  w = jnp.concatenate([b.w, b.w], 1).reshape(-1)[:, None] > 0
  lo = jnp.min(jnp.where(w, x, jnp.inf), 0)
  hi = jnp.max(jnp.where(w, x, -jnp.inf), 0)
  # The absolute term keeps coordinates that never moved (reacher's target) from stopping
  # every branch at the model's noise floor.
  pad = margin * (hi - lo) + 1e-2 * (1.0 + 0.5 * (jnp.abs(lo) + jnp.abs(hi)))
  return lo - pad, hi + pad


def rollout(step: Callable, policy: Callable, task, x0: jax.Array, t0: jax.Array,
            key: jax.Array, *, length: int, noise_std, box=None):
  """l = `length` imagined steps from each of m starts (Algorithm 2). x0: [m, dx], t0: [m].

  step: the model M, (key, x [dx], u [du] normalised, t [] int32) -> x_{t+1} [dx].
  policy: obs [m, do] -> mu [m, du]; actions u = clip(mu + noise_std * eps, -1, 1).
  task: its ModelSpec gives obs(x), the known reward r(x, task.to_env(u), x') and the
  terminations; branches stop at its horizon T.
  box: optional (lo, hi) [dx] (`data_box`); a branch whose state leaves it stops.
  Returns (Transition with leaves [length * m, ...] in observation space, valid [length * m]).
  """
  spec, T = task.model, task.horizon
  m = x0.shape[0]

  def one(carry, k):
    x, t, alive = carry
    k_u, k_model = jax.random.split(k)
    obs = jax.vmap(spec.obs)(x)
    u = jnp.clip(policy(obs) + noise_std * jax.random.normal(k_u, (m, task.action_size)),
                 -1.0, 1.0)
    x_next = jax.vmap(step)(jax.random.split(k_model, m), x, u, jnp.minimum(t, T - 1))
    r = jax.vmap(spec.reward)(x, jax.vmap(task.to_env)(u), x_next)
    terminal = jax.vmap(spec.terminal)(x_next)
    finite = jnp.all(jnp.isfinite(x_next), -1) & jnp.isfinite(r)
    if box is not None:
      finite &= jnp.all((x_next >= box[0][None]) & (x_next <= box[1][None]), -1)
    valid = alive & (t < T) & finite
    obs_next = jax.vmap(spec.obs)(x_next)
    out = Transition(obs, u, r, obs_next, terminal, t)
    alive = valid & (terminal == 0)
    # A dead branch keeps a finite placeholder state so later steps stay NaN-free.
    x_next = jnp.where(alive[:, None], x_next, x)
    return (x_next, t + 1, alive), (out, valid)

  carry = (x0, t0, jnp.ones(m, bool))
  _, (out, valid) = jax.lax.scan(one, carry, jax.random.split(key, length))
  flat = jax.tree.map(lambda a: a.reshape((length * m,) + a.shape[2:]), out)
  return flat, valid.reshape(-1)
