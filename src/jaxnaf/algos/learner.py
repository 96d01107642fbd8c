"""What NAF and DDPG share: the learner state, its interface, minibatch updates from a
buffer, a fused guarded Adam.

A learner is a `Learner` of pure functions (optax style); the trainer only calls these, so
`--algo naf|ddpg` swaps one for the other without touching the training loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxnaf.algos import replay


class LearnerState(NamedTuple):
  params: Any
  stats: Any  # batch-norm running moments ({} when off)
  target_params: Any
  target_stats: Any
  opt_state: Any  # AdamState (DDPG: a dict of two)
  updates: jax.Array  # shape=(), int32: applied updates
  nonfinite: jax.Array  # shape=(), int32: updates skipped for a non-finite loss or gradient
  obs: Any = None  # observation moments (obs_norm.Moments) with --obs-norm, else None


class Learner(NamedTuple):
  init: Callable  # key -> LearnerState
  # (LearnerState, Transition [B], HParams, ready=None) -> (LearnerState, metrics); with
  # `ready` ([] bool, the mask gate) nothing changes and the metrics are zero where False.
  update: Callable
  policy: Callable  # (LearnerState, x [B, dx]) -> mu [B, du]
  policy_and_l: Callable | None  # NAF: (LearnerState, x) -> (mu, L [B, du, du])
  q: Callable  # (LearnerState, x [B, dx], u [B, du]) -> Q [B]
  # (LearnerState, x [K, dx] or [dx], valid [K] bool or None) -> LearnerState: what each
  # vector step's x_t (its valid rows) tells the learner before its updates (obs_norm's
  # moments); None: nothing.
  observe: Callable | None = None


def minibatch_updates(learner: Learner, state: LearnerState, buffer: replay.ReplayState,
                      key: jax.Array, hp, n: int, batch_size: int, ready=None):
  """n updates on minibatches drawn uniformly from `buffer` (R, or R_f for Algorithm 2's
  fictional updates): a scan, so the n steps compile once. -> (state, metrics averaged).
  ready: None, or [] bool (the mask gate, `--update-gate mask`): the updates are computed
  and applied only where True, with zero metrics where False."""
  def one(ls, k):
    batch = replay.sample(buffer, k, batch_size)  # a 3-argument update stays valid
    return learner.update(ls, batch, hp) if ready is None else learner.update(
        ls, batch, hp, ready)
  state, m = jax.lax.scan(one, state, jax.random.split(key, n))
  m = jax.tree.map(jnp.mean, m)
  if ready is not None:  # a not-ready minibatch may be garbage (NaN): a select, not * 0
    m = jax.tree.map(lambda a: jnp.where(ready, a, jnp.zeros_like(a)), m)
  return state, m


class AdamState(NamedTuple):
  count: jax.Array  # shape=(), int32: applied steps (bias correction)
  mu: Any  # first moments, like params
  nu: Any  # second moments, like params


def adam_init(params, dtype=None) -> AdamState:
  """Zero moments, like params or (dtype: jnp.bfloat16, --adam-moments) stored in dtype."""
  zeros = lambda p: jnp.zeros_like(p, dtype)  # noqa: E731
  return AdamState(jnp.zeros((), jnp.int32), jax.tree.map(zeros, params),
                   jax.tree.map(zeros, params))


def _hash32(x: jax.Array) -> jax.Array:
  """An integer mix of uint32 (lowbias32): counter-based dither bits, no PRNG state."""
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x7FEB352D)
  x = x ^ (x >> 15)
  x = x * jnp.uint32(0x846CA68B)
  return x ^ (x >> 16)


def to_bf16_stochastic(x: jax.Array, bits: jax.Array) -> jax.Array:
  """f32 x -> bf16, rounded up with probability (the dropped 16 bits) / 2^16: unbiased,
  E[result] = x. bits: uint32 like x, its low 16 bits uniform. Round-to-nearest would
  freeze Adam's v, whose step (1 - b2) (g^2 - v) is below half a bf16 ulp of v (2^-9)
  unless g^2 > ~3 v: v could then only ratchet up. Exact for a bf16 value (a skipped
  update keeps its moments bit for bit)."""
  u = jax.lax.bitcast_convert_type(x, jnp.uint32)
  u = (u + (bits & jnp.uint32(0xFFFF))) & jnp.uint32(0xFFFF0000)
  return jax.lax.bitcast_convert_type(u, jnp.float32).astype(jnp.bfloat16)


def guarded_adam(grads, opt: AdamState, params, target, lr, tau, ok,
                 b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8):
  """Adam (as optax.adam) on params, then theta' <- tau theta + (1 - tau) theta'.

  Nothing changes where `ok` is False (a non-finite loss or gradient). Each leaf is one
  fused elementwise pass reading (p, g, m, v, p') and writing (p, m, v, p'): at NAF's
  sizes the separate optax / soft-update / select passes cost more than the matmuls
  (measured: the guarded optax version ran 749 updates/s, this one ~1,000).
  Moments stored in bf16 (`adam_init(params, jnp.bfloat16)`) are read into f32, updated
  in f32 and written back with stochastic rounding (its dither a hash of element, leaf and
  step count); the step is computed in f32 from the moments as stored: 28 bytes a weight
  move instead of 36. Returns (params, AdamState, target).
  """
  count = opt.count + ok.astype(jnp.int32)
  c = jnp.maximum(count, 1).astype(jnp.float32)
  bc1, bc2 = 1.0 - b1**c, 1.0 - b2**c
  okf = ok.astype(jnp.float32)

  # A skip is a zero step, not a select of old vs new state: with okf = 0 every leaf keeps
  # its value bit for bit, and each state leaf is updated in place by one fused pass.
  def leaf(i, p, g, m, v, t):
    stored = m.dtype
    m, v = m.astype(jnp.float32), v.astype(jnp.float32)  # no-ops for f32 moments
    g = jnp.where(ok, g, 0.0)  # NaN * 0 would still be NaN
    m_new = m + okf * (1.0 - b1) * (g - m)
    v_new = v + okf * (1.0 - b2) * (g * g - v)
    if stored == jnp.bfloat16:
      seed = _hash32(count.astype(jnp.uint32) * jnp.uint32(0x9E3779B9) + jnp.uint32(i))
      bits = _hash32(jax.lax.iota(jnp.uint32, p.size).reshape(p.shape) ^ seed)
      m_new, v_new = to_bf16_stochastic(m_new, bits), to_bf16_stochastic(v_new, bits >> 16)
      # The step from the stored moments: the old ones are then dead once the new are
      # written, so the loop carries them in place (no copy per update).
      m_step, v_step = m_new.astype(jnp.float32), v_new.astype(jnp.float32)
    else:
      m_step, v_step = m_new, v_new
    p_new = p - okf * lr * (m_step / bc1) / (jnp.sqrt(v_step / bc2) + eps)
    t_new = t + okf * tau * (p_new - t)
    return p_new, m_new, v_new, t_new

  flat, treedef = jax.tree.flatten(params)
  out = [leaf(i, *a) for i, a in enumerate(zip(
      flat, treedef.flatten_up_to(grads), treedef.flatten_up_to(opt.mu),
      treedef.flatten_up_to(opt.nu), treedef.flatten_up_to(target)))]
  p, m, v, t = (treedef.unflatten([o[i] for o in out]) for i in range(4))
  return p, AdamState(count, m, v), t


def soft_update(target, online, tau):
  """theta' <- tau theta + (1 - tau) theta'."""
  return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def l2_penalty(params) -> jax.Array:
  """Sum of squared weight matrices (biases and batch-norm parameters excluded)."""
  leaves = jax.tree_util.tree_leaves_with_path(params)
  return sum(jnp.sum(v**2) for path, v in leaves
             if getattr(path[-1], "key", None) == "w")


def decay_grads(params, weight_decay):
  """The gradient of weight_decay * l2_penalty(params), as autodiff forms it: added to the
  loss's gradient (`--decay-in-adam`) it fuses into Adam's pass, where p is read anyway."""
  return jax.grad(lambda p: weight_decay * l2_penalty(p))(params)


def all_finite(tree) -> jax.Array:
  leaves = jax.tree.leaves(tree)
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in leaves]))


def gate(ok, ready=None):
  """Where an update applies: finite (`ok`) and, under the mask gate, R ready."""
  return ok if ready is None else ok & ready


def finish(old: LearnerState, ok, metrics, ready=None, **fields):
  """The new LearnerState: `fields` replaced, counters advanced, skips counted. A
  not-ready update (ready False, the mask gate) is neither applied nor skipped."""
  skipped = ~ok if ready is None else ready & ~ok
  state = old._replace(**fields, updates=old.updates + gate(ok, ready).astype(jnp.int32),
                       nonfinite=old.nonfinite + skipped.astype(jnp.int32))
  return state, {**metrics, "skipped": skipped.astype(jnp.float32)}


def keep_if(ok, new, old):
  """new where ok else old, leafwise (batch-norm stats)."""
  return jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)


def first_net(tree, stacked: bool):
  """The first net's leaves where `stacked` (twin_q: two nets' leaves stacked [2, ...])."""
  return jax.tree.map(lambda a: a[0], tree) if stacked else tree


def copy(tree):
  """Fresh buffers (targets start equal to, but never aliased with, the online params)."""
  return jax.tree.map(jnp.copy, tree)
