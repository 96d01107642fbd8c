"""DDPG (Lillicrap et al. 2016), the baseline the paper compares NAF with.

Critic: y = r + gamma Q'(x', mu'(x')), loss mean (y - Q(x, u))^2 (+ weight decay).
Actor: deterministic policy gradient, loss -mean Q(x, mu(x)). Both with Adam (learning
rates `lr` and `actor_lr`), soft target updates, the same widths and the same number of
updates per env step I as NAF, behind the same `Learner` interface.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxnaf import networks
from jaxnaf.learner import (
  Learner,
  LearnerState,
  adam_init,
  all_finite,
  copy,
  finish,
  guarded_adam,
  keep_if,
  l2_penalty,
  soft_update,
)


def make(cfg, task) -> Learner:
  bounds = (jnp.asarray(task.action_low), jnp.asarray(task.action_high))
  bn = cfg.batch_norm

  def init(key) -> LearnerState:
    params, stats = networks.ddpg_init(key, task.obs_size, task.action_size, cfg.hidden, bn)
    opt_state = {"actor": adam_init(params["actor"]), "critic": adam_init(params["critic"])}
    return LearnerState(params, stats, copy(params), copy(stats), opt_state,
                        jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

  def critic_loss(critic, params, stats, target_params, target_stats, batch, hp):
    mu_next, _ = networks.ddpg_actor(target_params, target_stats, batch.x_next, False, bounds)
    q_next, _ = networks.ddpg_critic(target_params, target_stats, batch.x_next, mu_next, False)
    y = batch.r + hp.gamma * (1.0 - batch.terminal) * q_next
    q, c_stats = networks.ddpg_critic({**params, "critic": critic}, stats, batch.x, batch.u, bn)
    loss = jnp.mean((jax.lax.stop_gradient(y) - q) ** 2) + hp.weight_decay * l2_penalty(critic)
    return loss, (c_stats, q)

  def actor_loss(actor, params, stats, x, hp):
    (mu, pre), a_stats = networks.ddpg_actor({**params, "actor": actor}, stats, x, bn, bounds,
                                             with_pre=True)
    q, _ = networks.ddpg_critic(params, stats, x, mu, False)
    return -jnp.mean(q) + hp.mu_reg * jnp.mean(pre**2), a_stats

  def update(state: LearnerState, batch, hp) -> tuple[LearnerState, dict]:
    p, s = state.params, state.stats
    (c_loss, (c_stats, q)), g_c = jax.value_and_grad(critic_loss, has_aux=True)(
        p["critic"], p, s, state.target_params, state.target_stats, batch, hp)
    (a_loss, a_stats), g_a = jax.value_and_grad(actor_loss, has_aux=True)(
        p["actor"], p, s, batch.x, hp)
    ok = jnp.isfinite(c_loss + a_loss) & all_finite((g_c, g_a))
    tp = state.target_params
    critic, opt_c, t_critic = guarded_adam(g_c, state.opt_state["critic"], p["critic"],
                                           tp["critic"], hp.lr, hp.tau, ok)
    actor, opt_a, t_actor = guarded_adam(g_a, state.opt_state["actor"], p["actor"],
                                         tp["actor"], hp.actor_lr, hp.tau, ok)
    stats = keep_if(ok, {"actor": a_stats, "critic": c_stats} if bn else {}, s)
    metrics = {"loss": c_loss, "actor_loss": a_loss, "q": jnp.mean(q)}
    return finish(state, ok, metrics, params={"actor": actor, "critic": critic}, stats=stats,
                  opt_state={"actor": opt_a, "critic": opt_c},
                  target_params={"actor": t_actor, "critic": t_critic},
                  target_stats=keep_if(ok, soft_update(state.target_stats, stats, hp.tau),
                                       state.target_stats))

  def policy(state: LearnerState, x: jax.Array) -> jax.Array:
    return networks.ddpg_actor(state.params, state.stats, x, False, bounds)[0]

  def q(state: LearnerState, x, u):
    return networks.ddpg_critic(state.params, state.stats, x, u, False)[0]

  return Learner(init=init, update=update, policy=policy, policy_and_l=None, q=q)
