"""The compiled training step: acting, storing and I updates per env step, in one scan.

`make(cfg)` returns a `Trainer` of pure functions closed over the static config:

    init(key, hp) -> TrainState
    train_step(TrainState) -> (TrainState, metrics)   # episodes_per_chunk * T env steps
    evaluate(TrainState, key) -> returns [eval_episodes]  # deterministic mu(x)

Everything that changes lives in `TrainState` (HParams included), so
`jax.jit(jax.vmap(train_step))` runs a sweep. Episodes last T steps or end earlier where
the task terminates; the env resets inside the scan (no host round trip), and a chunk is a
fixed number of env steps, so the program's shape never depends on episode lengths.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf import ddpg, envs, exploration, naf, replay
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.learner import Learner, LearnerState
from jaxnaf.replay import Transition


class TrainState(NamedTuple):
  learner: LearnerState
  replay: replay.ReplayState  # R (actions normalised to [-1, 1])
  env_state: Any  # brax State of the episode in progress
  noise: exploration.NoiseState
  t: jax.Array  # shape=(), int32: step within the current episode
  episode_return: jax.Array  # shape=(): return so far of the current episode
  env_steps: jax.Array  # shape=(), int32
  episodes: jax.Array  # shape=(), int32: completed training episodes
  key: jax.Array
  hp: HParams  # traced hyperparameters (leaves [] or [S] under a sweep)


class Trainer(NamedTuple):
  cfg: TrainConfig
  task: envs.Task
  learner: Learner
  init: Callable
  train_step: Callable
  evaluate: Callable
  steps_per_chunk: int


def make_learner(cfg: TrainConfig, task: envs.Task) -> Learner:
  """The learner works in normalised actions u in [-1, 1]^du (see `to_env`)."""
  unit = dataclasses.replace(task, action_low=-np.ones(task.action_size, np.float32),
                             action_high=np.ones(task.action_size, np.float32))
  return {"naf": naf.make, "ddpg": ddpg.make}[cfg.algo](cfg, unit)


def to_env(task: envs.Task, u: jax.Array) -> jax.Array:
  """Normalised u in [-1, 1] -> the task's actuator range [low, high].

  Policy, noise, replay and P(x) all live in normalised units, so the noise scale and the
  curvature of A mean the same on every task (inverted_pendulum's range is [-3, 3]).
  """
  low, high = jnp.asarray(task.action_low), jnp.asarray(task.action_high)
  return low + (u + 1.0) * (high - low) / 2.0


def make(cfg: TrainConfig) -> Trainer:
  cfg.validate()
  task = envs.make(cfg.env, cfg.backend, cfg.horizon)
  learner = make_learner(cfg, task)
  T = task.horizon
  steps_per_chunk = cfg.episodes_per_chunk * T
  low, high = -jnp.ones(task.action_size), jnp.ones(task.action_size)
  du = task.action_size

  def init(key: jax.Array, hp: HParams) -> TrainState:
    k_learner, k_env, key = jax.random.split(key, 3)
    example = Transition(
        x=jnp.zeros(task.obs_size), u=jnp.zeros(du), r=jnp.zeros(()),
        x_next=jnp.zeros(task.obs_size), terminal=jnp.zeros(()), t=jnp.zeros((), jnp.int32))
    return TrainState(
        learner=learner.init(k_learner),
        replay=replay.init(cfg.buffer_capacity, example),
        env_state=task.reset(k_env),
        noise=exploration.init(du),
        t=jnp.zeros((), jnp.int32),
        episode_return=jnp.zeros(()),
        env_steps=jnp.zeros((), jnp.int32),
        episodes=jnp.zeros((), jnp.int32),
        key=key,
        hp=jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), hp),
    )

  def behaviour(state: TrainState, key):
    """u_t = mu(x_t) + noise (the exploration rule), clipped to the action bounds."""
    x = state.env_state.obs[None]
    if cfg.exploration == "pinv":
      mu, l_mat = learner.policy_and_l(state.learner, x)
      use_pinv = state.env_steps >= cfg.pinv_start_step
      n, noise = exploration.step("pinv", state.noise, key, state.hp, l_mat[0], use_pinv)
    else:
      mu = learner.policy(state.learner, x)
      n, noise = exploration.step(cfg.exploration, state.noise, key, state.hp)
    return exploration.act(mu[0], n, state.hp.noise_scale, low, high), noise

  def updates(learner_state, buffer, key, hp):
    """I minibatch updates from R (a scan, so the I steps compile once)."""
    def one(ls, k):
      return learner.update(ls, replay.sample(buffer, k, cfg.batch_size), hp)
    learner_state, m = jax.lax.scan(one, learner_state, jax.random.split(key, cfg.updates_per_step))
    return learner_state, jax.tree.map(jnp.mean, m)

  def no_updates(learner_state, buffer, key, hp):
    """Before R holds `warmup` transitions: no update, zero metrics of the same shape."""
    shapes = jax.eval_shape(updates, learner_state, buffer, key, hp)[1]
    return learner_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

  def env_step(state: TrainState, _):
    key, k_noise, k_update, k_reset = jax.random.split(state.key, 4)
    x = state.env_state.obs
    u, noise = behaviour(state, k_noise)
    nxt = task.step(state.env_state, to_env(task, u))
    terminal = nxt.done if task.terminates else jnp.zeros(())
    t_next = state.t + 1
    end = (terminal > 0) | (t_next >= T)
    buffer = replay.add(state.replay, Transition(x, u, nxt.reward, nxt.obs, terminal, state.t))
    ready = buffer.size >= cfg.warmup
    learner_state, m = jax.lax.cond(ready, updates, no_updates, state.learner, buffer,
                                    k_update, state.hp)
    ret = state.episode_return + nxt.reward
    env_state = jax.lax.cond(end, lambda: task.reset(k_reset), lambda: nxt)
    state = state._replace(
        learner=learner_state, replay=buffer, env_state=env_state,
        noise=jax.tree.map(lambda a: jnp.where(end, jnp.zeros_like(a), a), noise),
        t=jnp.where(end, 0, t_next), episode_return=jnp.where(end, 0.0, ret),
        env_steps=state.env_steps + 1, episodes=state.episodes + end.astype(jnp.int32),
        key=key)
    return state, ({**m, "updated": ready.astype(jnp.float32)}, end, ret, nxt.reward)

  def train_step(state: TrainState):
    """Runs steps_per_chunk env steps; returns the new state and chunk metrics."""
    state, (m, end, ret, r) = jax.lax.scan(env_step, state, None, length=steps_per_chunk)
    n_upd = jnp.maximum(jnp.sum(m["updated"]), 1.0)
    n_end = jnp.sum(end)
    metrics = {k: jnp.sum(v * m["updated"]) / n_upd for k, v in m.items() if k != "updated"}
    metrics.update(
        episodes_completed=n_end,
        train_return=jnp.where(n_end > 0, jnp.sum(ret * end) / jnp.maximum(n_end, 1), jnp.nan),
        step_reward=jnp.mean(r),
        updates=state.learner.updates.astype(jnp.float32),
        nonfinite=state.learner.nonfinite.astype(jnp.float32),
        env_steps=state.env_steps.astype(jnp.float32),
        episodes=state.episodes.astype(jnp.float32))
    return state, metrics

  def evaluate(state: TrainState, key: jax.Array) -> jax.Array:
    """Returns of cfg.eval_episodes test episodes under the deterministic mu(x): [E]."""
    def episode(k):
      def step(carry, _):
        env_state, alive, total = carry
        u = learner.policy(state.learner, env_state.obs[None])[0]
        nxt = task.step(env_state, to_env(task, u))
        total = total + alive * nxt.reward
        done = nxt.done if task.terminates else jnp.zeros(())
        return (nxt, alive * (1.0 - done), total), None
      (_, _, total), _ = jax.lax.scan(step, (task.reset(k), jnp.ones(()), jnp.zeros(())),
                                      None, length=T)
      return total
    return jax.vmap(episode)(jax.random.split(key, cfg.eval_episodes))

  return Trainer(cfg, task, learner, init, train_step, evaluate, steps_per_chunk)


def paper_metric(episodes, test_returns, tolerance: float = 0.05):
  """(best test return, first episode within `tolerance` of it) - the paper's Table 1.

  "Within 5%" means a return >= best - 0.05 |best| (sign-safe for negative rewards).
  episodes, test_returns: [K] sequences in evaluation order.
  """
  import numpy as np

  ep = np.asarray(episodes, float)
  ret = np.asarray(test_returns, float)
  ok = np.isfinite(ret)
  if not ok.any():
    return float("nan"), float("nan")
  best = float(np.max(ret[ok]))
  within = ok & (ret >= best - tolerance * abs(best))
  return best, float(ep[np.argmax(within)])
