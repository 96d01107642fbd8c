"""Normalized Advantage Functions (paper, Algorithm 1): Q-function, loss and update.

Q(x, u) = V(x) + A(x, u),   A(x, u) = -1/2 ||L(x)^T (u - mu(x))||^2   (eq. 4-5)
so argmax_u Q = mu(x) and Q(x, mu(x)) = V(x). Targets y = r + gamma V'(x') use a target
network with soft updates theta' <- tau theta + (1 - tau) theta'; the loss is the mean
squared error (y - Q)^2; the optimiser is Adam with the learning rate a traced leaf.
`twin_q` (not in the paper) trains two such nets on y = r + gamma min(V'_1, V'_2).
`alpha` > 0 (soft NAF, not in the paper) replaces V' by the soft value of the quadratic Q at
temperature alpha over the action box (`soft_value`, bounded by the box's volume):
maximum-entropy Q-learning, whose policy exp(Q / alpha) / Z = N(mu, alpha P^-1) is NAF's
own (exploration 'boltzmann', clipped to the box).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxnaf.algos import networks
from jaxnaf.algos.learner import (
  Learner,
  LearnerState,
  adam_init,
  all_finite,
  copy,
  decay_grads,
  finish,
  first_net,
  gate,
  guarded_adam,
  keep_if,
  l2_penalty,
  soft_update,
)


def advantage(mu: jax.Array, l_mat: jax.Array, u: jax.Array) -> jax.Array:
  """A = -1/2 ||L^T (u - mu)||^2. mu, u: [B, du]; L: [B, du, du] -> [B]."""
  z = jnp.einsum("bij,bi->bj", l_mat, u - mu)  # L^T (u - mu)
  return -0.5 * jnp.sum(z**2, -1)


def soft_value(v: jax.Array, l_mat: jax.Array, alpha: float,
               log_volume: float | None = None) -> jax.Array:
  """alpha log int exp(Q(x, u) / alpha) du for Q = V + A: [B] (v: [B], L: [B, du, du]).

  Over all of R^du it is a Gaussian integral, V + alpha/2 (du log(2 pi alpha) - log det P)
  with log det P = 2 sum_i log L_ii; it equals E_pi[Q - alpha log pi] under the Boltzmann
  policy pi = N(mu, alpha P^-1). That integral grows without bound as P -> 0, where the
  policy is wider than the action box its actions are clipped to. With `log_volume` =
  sum_i log(high_i - low_i) the integral is over the box instead, bounded above by
  min(the Gaussian one, vol exp(V / alpha)) (Q <= V on the box): the bound used, exact
  for P -> inf with mu inside the box and for P -> 0, and never above alpha log vol plus V.
  """
  du = l_mat.shape[-1]
  log_det_p = 2.0 * jnp.sum(jnp.log(jnp.diagonal(l_mat, axis1=-2, axis2=-1)), -1)
  log_z = 0.5 * (du * jnp.log(2.0 * jnp.pi * alpha) - log_det_p)  # log int exp(A / alpha)
  if log_volume is not None:
    log_z = jnp.minimum(log_z, log_volume)
  return v + alpha * log_z


def precision(l_mat: jax.Array) -> jax.Array:
  """P = L L^T: [..., du, du]."""
  return l_mat @ jnp.swapaxes(l_mat, -1, -2)


def make(cfg, task) -> Learner:
  bounds = (jnp.asarray(task.action_low), jnp.asarray(task.action_high))
  log_volume = jnp.sum(jnp.log(bounds[1] - bounds[0]))  # of the action box (soft values)
  bn = cfg.batch_norm
  # --precision: the trunks' matmul inputs (bf16) or f32 throughout (dot_dtype None).
  apply = functools.partial(networks.naf_apply, dot_dtype=cfg.dot_dtype)
  value = functools.partial(networks.naf_value, dot_dtype=cfg.dot_dtype)

  def heads(params, stats, x, train):
    # The acting net: the first of a twin pair.
    return apply(first_net(params, cfg.twin_q), first_net(stats, cfg.twin_q), x, train,
                 bounds, cfg.l_diag_bound)

  def init(key) -> LearnerState:
    def one(k):
      return networks.naf_init(k, task.obs_size, task.action_size, cfg.hidden, bn,
                               cfg.shared_trunk)
    params, stats = jax.vmap(one)(jax.random.split(key)) if cfg.twin_q else one(key)
    return LearnerState(params, stats, copy(params), copy(stats),
                        adam_init(params, cfg.moments_dtype),
                        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

  def q_fn(params, stats, x, u, train=False):
    """Q(x, u): [B] of the acting net, with (V, mu, L) and the new batch-norm stats."""
    (v, mu, l_mat), stats = heads(params, stats, x, train)
    return v + advantage(mu, l_mat, u), (v, mu, l_mat), stats

  def net_loss(params, stats, batch, y, hp):
    """One Q net's objective against the targets y: [B]."""
    (v, mu, l_mat, pre), stats = apply(params, stats, batch.x, bn, bounds, cfg.l_diag_bound,
                                       with_pre=True)
    q = v + advantage(mu, l_mat, batch.u)
    loss = jnp.mean((y - q) ** 2)  # the paper's loss, reported as 'loss'
    # mu_reg keeps tanh(pre) out of saturation, where dmu/dpre ~ 0 and mu cannot return.
    reg = hp.mu_reg * jnp.mean(pre**2)
    objective = (loss + reg if cfg.decay_in_adam  # the penalty: added by `update`
                 else loss + hp.weight_decay * l2_penalty(params) + reg)
    diag = jnp.diagonal(l_mat, axis1=-2, axis2=-1)
    return objective, (stats, {"loss": loss, "q": jnp.mean(q), "v": jnp.mean(v),
                               "l_diag_max": jnp.max(diag)})

  def target_value(params, stats, x):
    """V'(x) of one target net: [B]; the soft value at temperature alpha if alpha > 0."""
    if cfg.alpha == 0:
      return value(params, stats, x)
    (v, _, l_mat), _ = apply(params, stats, x, False, bounds, cfg.l_diag_bound)
    return soft_value(v, l_mat, cfg.alpha, log_volume)

  def loss_fn(params, stats, target_params, target_stats, batch, hp):
    # y_t = r_t + gamma V'(x_{t+1}); no bootstrap through a termination. With twin_q the
    # smaller of the two target nets' V' (clipped double Q-learning): V' = max_u Q' is
    # biased up by the fit's noise, and the min of two independent fits cancels part of it.
    if cfg.twin_q:
      v_next = jnp.min(jax.vmap(target_value, in_axes=(0, 0, None))(
          target_params, target_stats, batch.x_next), 0)
    else:
      v_next = target_value(target_params, target_stats, batch.x_next)
    y = jax.lax.stop_gradient(batch.r + hp.gamma * (1.0 - batch.terminal) * v_next)
    if not cfg.twin_q:
      return net_loss(params, stats, batch, y, hp)
    # Each net's gradient is its own single-net objective's: the objectives add.
    objective, (stats, m) = jax.vmap(net_loss, in_axes=(0, 0, None, None, None))(
        params, stats, batch, y, hp)
    return jnp.sum(objective), (stats, {"loss": jnp.mean(m["loss"]), "q": jnp.mean(m["q"]),
                                        "v": jnp.mean(m["v"]),
                                        "l_diag_max": jnp.max(m["l_diag_max"])})

  def update(state: LearnerState, batch, hp, ready=None) -> tuple[LearnerState, dict]:
    (objective, (stats, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, state.stats, state.target_params, state.target_stats, batch, hp)
    if cfg.decay_in_adam:
      # The guard checks the objective with the penalty and the loss's gradient; the
      # penalty's gradient fuses into Adam's pass (the sum is never written out).
      objective = objective + hp.weight_decay * l2_penalty(state.params)
      ok = jnp.isfinite(objective) & all_finite(grads)
      grads = jax.tree.map(jnp.add, grads, decay_grads(state.params, hp.weight_decay))
    else:
      ok = jnp.isfinite(objective) & all_finite(grads)
    go = gate(ok, ready)
    params, opt_state, target = guarded_adam(grads, state.opt_state, state.params,
                                             state.target_params, hp.lr, hp.tau, go)
    return finish(state, ok, metrics, ready, params=params,
                  stats=keep_if(go, stats, state.stats), opt_state=opt_state,
                  target_params=target, target_stats=keep_if(go, soft_update(state.target_stats, stats, hp.tau),
                                       state.target_stats))

  def policy(state: LearnerState, x: jax.Array) -> jax.Array:
    """mu(x): [B, du], deterministic (batch norm with running moments)."""
    (_, mu, _), _ = heads(state.params, state.stats, x, False)
    return mu

  def policy_and_l(state: LearnerState, x: jax.Array):
    """(mu: [B, du], L: [B, du, du]) for the locally invariant noise."""
    (_, mu, l_mat), _ = heads(state.params, state.stats, x, False)
    return mu, l_mat

  return Learner(init=init, update=update, policy=policy, policy_and_l=policy_and_l,
                 q=lambda state, x, u: q_fn(state.params, state.stats, x, u)[0])



# --- jaxnaf-bench's figures (the learner's hooks in jaxnaf/variants.py) -------------------


def update_matmul_flops(cfg, task) -> float:
  """Matmul FLOPs of one update on a batch (2 per multiply-add): forward and backward of
  the V, mu and L nets (or the shared trunk), and the target's forward, V'(x') alone."""
  sizes, du = (task.obs_size,) + tuple(cfg.hidden), task.action_size
  n_l = du * (du + 1) // 2
  outs = (1 + du + n_l,) if cfg.shared_trunk else (1, du, n_l)
  macs = sum(sum(networks.mlp_macs(sizes, o)) for o in outs) + networks.mlp_macs(sizes, 1)[0]
  return 2.0 * macs * cfg.batch_size


def target_value(learner: Learner, ls: LearnerState, x_next: jax.Array, cfg) -> jax.Array:
  """The forward part of the target: V'(x'), [B]."""
  return networks.naf_value(ls.target_params, ls.target_stats, x_next, dot_dtype=cfg.dot_dtype)
