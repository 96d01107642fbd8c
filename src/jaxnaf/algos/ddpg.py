"""DDPG (Lillicrap et al. 2016), the baseline the paper compares NAF with.

Critic: y = r + gamma Q'(x', mu'(x')), loss mean (y - Q(x, u))^2 (+ weight decay).
Actor: deterministic policy gradient, loss -mean Q(x, mu(x)). Both with Adam (learning
rates `lr` and `actor_lr`), soft target updates, the same widths and the same number of
updates per env step I as NAF, behind the same `Learner` interface. `twin_q` (not in the
paper; TD3's clipped double Q-learning) trains two critics on y = r + gamma
min(Q'_1, Q'_2)(x', mu'(x')), and the actor ascends the first.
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


def make(cfg, task) -> Learner:
  bounds = (jnp.asarray(task.action_low), jnp.asarray(task.action_high))
  bn = cfg.batch_norm
  # --precision: the trunks' matmul inputs (bf16) or f32 throughout (dot_dtype None).
  actor_apply = functools.partial(networks.ddpg_actor, dot_dtype=cfg.dot_dtype)
  critic_apply = functools.partial(networks.ddpg_critic, dot_dtype=cfg.dot_dtype)

  def acting(params, stats):
    """(params, stats) with the critic the actor ascends: the first of a twin pair."""
    return ({**params, "critic": first_net(params["critic"], cfg.twin_q)},
            {**stats, "critic": first_net(stats["critic"], cfg.twin_q)} if stats else stats)

  def init(key) -> LearnerState:
    def one(k):
      return networks.ddpg_init(k, task.obs_size, task.action_size, cfg.hidden, bn)
    if cfg.twin_q:  # two inits: the first's actor, both critics stacked
      params, stats = jax.vmap(one)(jnp.stack([key, jax.random.fold_in(key, 1)]))
      params = {"actor": first_net(params["actor"], True), "critic": params["critic"]}
      stats = {"actor": first_net(stats["actor"], True), "critic": stats["critic"]} if bn else {}
    else:
      params, stats = one(key)
    opt_state = {n: adam_init(params[n], cfg.moments_dtype) for n in ("actor", "critic")}
    return LearnerState(params, stats, copy(params), copy(stats), opt_state,
                        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

  def one_critic(critic, c_stats, x, u, train):
    """Q(x, u): [B] under one critic's params and stats, with its new stats."""
    return critic_apply({"critic": critic}, {"critic": c_stats} if bn else {}, x, u, train)

  def critic_loss(critic, params, stats, target_params, target_stats, batch, hp):
    mu_next, _ = actor_apply(target_params, target_stats, batch.x_next, False, bounds)
    t_stats = target_stats.get("critic", {})
    c_stats = stats.get("critic", {})
    if cfg.twin_q:
      # Clipped double Q-learning (TD3): the smaller of the two target critics.
      q_next, _ = jax.vmap(one_critic, in_axes=(0, 0, None, None, None))(
          target_params["critic"], t_stats, batch.x_next, mu_next, False)
      q_next = jnp.min(q_next, 0)
    else:
      q_next, _ = one_critic(target_params["critic"], t_stats, batch.x_next, mu_next, False)
    y = jax.lax.stop_gradient(batch.r + hp.gamma * (1.0 - batch.terminal) * q_next)

    def loss_of(c, s):
      q, new = one_critic(c, s, batch.x, batch.u, bn)
      mse = jnp.mean((y - q) ** 2)
      # --decay-in-adam: the penalty is added by `update`, its gradient in Adam's pass.
      return (mse if cfg.decay_in_adam else mse + hp.weight_decay * l2_penalty(c)), (new, q)

    if not cfg.twin_q:
      return loss_of(critic, c_stats)
    # Each critic's gradient is its own single-critic loss's: the losses add.
    loss, (new, q) = jax.vmap(loss_of)(critic, c_stats)
    return jnp.sum(loss), (new, q[0])

  def actor_loss(actor, params, stats, x, hp):
    params, stats = acting(params, stats)
    (mu, pre), a_stats = actor_apply({**params, "actor": actor}, stats, x, bn, bounds,
                                     with_pre=True)
    q, _ = critic_apply(params, stats, x, mu, False)
    return -jnp.mean(q) + hp.mu_reg * jnp.mean(pre**2), a_stats

  def update(state: LearnerState, batch, hp, ready=None) -> tuple[LearnerState, dict]:
    p, s = state.params, state.stats
    (c_loss, (c_stats, q)), g_c = jax.value_and_grad(critic_loss, has_aux=True)(
        p["critic"], p, s, state.target_params, state.target_stats, batch, hp)
    (a_loss, a_stats), g_a = jax.value_and_grad(actor_loss, has_aux=True)(
        p["actor"], p, s, batch.x, hp)
    if cfg.decay_in_adam:
      c_loss = c_loss + hp.weight_decay * l2_penalty(p["critic"])
    ok = jnp.isfinite(c_loss + a_loss) & all_finite((g_c, g_a))
    if cfg.decay_in_adam:
      g_c = jax.tree.map(jnp.add, g_c, decay_grads(p["critic"], hp.weight_decay))
    tp, go = state.target_params, gate(ok, ready)
    critic, opt_c, t_critic = guarded_adam(g_c, state.opt_state["critic"], p["critic"],
                                           tp["critic"], hp.lr, hp.tau, go)
    actor, opt_a, t_actor = guarded_adam(g_a, state.opt_state["actor"], p["actor"],
                                         tp["actor"], hp.actor_lr, hp.tau, go)
    stats = keep_if(go, {"actor": a_stats, "critic": c_stats} if bn else {}, s)
    # 'loss': per critic (a twin pair's objective is the sum of two).
    metrics = {"loss": c_loss / 2 if cfg.twin_q else c_loss, "actor_loss": a_loss,
               "q": jnp.mean(q)}
    return finish(state, ok, metrics, ready, params={"actor": actor, "critic": critic},
                  stats=stats, opt_state={"actor": opt_a, "critic": opt_c},
                  target_params={"actor": t_actor, "critic": t_critic},
                  target_stats=keep_if(go, soft_update(state.target_stats, stats, hp.tau),
                                       state.target_stats))

  def policy(state: LearnerState, x: jax.Array) -> jax.Array:
    return actor_apply(state.params, state.stats, x, False, bounds)[0]

  def q(state: LearnerState, x, u):
    return critic_apply(*acting(state.params, state.stats), x, u, False)[0]

  return Learner(init=init, update=update, policy=policy, policy_and_l=None, q=q)


# --- jaxnaf-bench's figures (the learner's hooks in jaxnaf/variants.py) -------------------


def update_matmul_flops(cfg, task) -> float:
  """Matmul FLOPs of one update on a batch (2 per multiply-add): the critic's forward and
  backward; the actor's through the critic (the critic's forward and input backward); the
  targets' forward, mu'(x') and Q'(x', mu'(x'))."""
  sizes, du = (task.obs_size,) + tuple(cfg.hidden), task.action_size
  a_f, a_b = networks.mlp_macs(sizes, du)
  c_f, c_b = networks.mlp_macs(sizes, 1, extra_in=du)
  macs = (c_f + c_b) + (a_f + a_b) + (c_f + c_b) + (a_f + c_f)
  return 2.0 * macs * cfg.batch_size


def target_value(learner: Learner, ls: LearnerState, x_next: jax.Array, cfg) -> jax.Array:
  """The forward part of the target: Q'(x', mu'(x')), [B]."""
  t = ls._replace(params=ls.target_params, stats=ls.target_stats)
  return learner.q(t, x_next, learner.policy(t, x_next))
