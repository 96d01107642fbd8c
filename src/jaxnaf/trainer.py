"""The compiled training step: acting, storing and I updates per env step, in one scan.

`make(cfg)` returns a `Trainer` of pure functions closed over the static config:

    init(key, hp) -> TrainState
    train_step(TrainState) -> (TrainState, metrics)   # episodes_per_chunk * T env steps
    evaluate(TrainState, key) -> returns [eval_episodes]  # deterministic mu(x)

Everything that changes lives in `TrainState` (HParams included), so
`jax.jit(jax.vmap(train_step))` runs a sweep. Episodes last T steps or end earlier where
the task terminates; the env resets inside the scan (no host round trip), and a chunk is a
fixed number of env steps, so the program's shape never depends on episode lengths.

With `cfg.model != "none"` the same scan runs Algorithm 2: every env step also stores the
state transition in B; every m steps, once a model exists, m imagination rollouts of l
steps from B_old go to R_f; I * l updates from R_f follow the I from R; when B holds n
episodes the fitted model is refitted on it and B_old <- B. With `cfg.ilqg_mix > 0` each
refit is followed by one KL-constrained iLQG step on the new model (`ilqg.py`), and each
episode acts with that controller with probability ilqg_mix, else with mu + noise.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf import (
  ddpg,
  dynamics,
  envs,
  exploration,
  ilqg,
  imagination,
  naf,
  nn_dynamics,
  replay,
)
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.learner import Learner, LearnerState
from jaxnaf.replay import Transition


class ModelBasedState(NamedTuple):
  """Algorithm 2's state (None in TrainState when cfg.model == "none")."""

  B: imagination.EpisodeBuffer  # the current n episodes (states)
  B_old: imagination.EpisodeBuffer  # the previous n: where rollouts start
  fictional: replay.ReplayState  # R_f
  dynamics: Any  # LinearGaussian (fitted), NNDynamicsState (nn), () (true)
  ready: jax.Array  # [] bool: B_old holds a full batch, so rollouts can start
  refits: jax.Array  # [] int32
  imagined: jax.Array  # [] int32: fictional transitions stored
  fictional_updates: jax.Array  # [] int32
  controller: Any  # ilqg.Controller (with ilqg_mix > 0), else ()
  eta: jax.Array  # [] iLQG's dual variable, carried from refit to refit
  use_ilqg: jax.Array  # [] bool: the current episode acts with the iLQG controller
  ilqg_episodes: jax.Array  # [] int32: episodes that did
  ilqg_kl: jax.Array  # [] sum_t KL of the last iLQG step
  ilqg_iterations: jax.Array  # [] int32: dual-search iterations of the last step
  ilqg_failures: jax.Array  # [] int32: steps that came out non-finite (controller kept)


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
  mb: ModelBasedState | None = None  # model-based acceleration, when on


class Trainer(NamedTuple):
  cfg: TrainConfig
  task: envs.Task
  learner: Learner
  init: Callable
  train_step: Callable
  evaluate: Callable
  steps_per_chunk: int
  # (state, key, n) -> {returns [n], q [n, T, nq], running [n, T], goal [n, T, 3],
  # success [n]}: n test episodes as `evaluate` runs them (the same returns for the same
  # key when n = cfg.eval_episodes), with the physics positions after every step and the
  # task's goal (zeros where it has none), for rendering, and its success test at the end
  # (False where it has none). n is static.
  record: Callable | None = None


def make_learner(cfg: TrainConfig, task: envs.Task) -> Learner:
  """The learner works in normalised actions u in [-1, 1]^du (see `Task.to_env`)."""
  unit = dataclasses.replace(task, action_low=-np.ones(task.action_size, np.float32),
                             action_high=np.ones(task.action_size, np.float32))
  return {"naf": naf.make, "ddpg": ddpg.make}[cfg.algo](cfg, unit)


def make(cfg: TrainConfig, episode_scan: bool | None = None) -> Trainer:
  """episode_scan: scan whole episodes, their end-of-episode work outside the step (the
  default, None, wherever episodes have a fixed length), or every step flat (False; the
  same computation, kept for tasks that terminate early and for tests)."""
  cfg.validate()
  task = envs.make(cfg.env, cfg.backend, cfg.horizon)
  learner = make_learner(cfg, task)
  T = task.horizon
  steps_per_chunk = cfg.episodes_per_chunk * T
  low, high = -jnp.ones(task.action_size), jnp.ones(task.action_size)
  du = task.action_size
  spec = task.model
  model_based = cfg.model != "none"
  if model_based and spec is None:
    raise ValueError(f"model: env {cfg.env!r} has no model spec for model-based training")
  dx = spec.state_size if model_based else 0
  n_ep = cfg.refit_episodes
  use_ilqg = cfg.ilqg_mix > 0
  by_episode = not task.terminates if episode_scan is None else episode_scan
  if by_episode and task.terminates:
    raise ValueError(f"episode_scan: env {cfg.env!r} ends episodes early; scan by step")

  def mb_init(key) -> ModelBasedState:
    b = imagination.buffer_init(n_ep, T, dx, du)
    example = Transition(
        x=jnp.zeros(task.obs_size), u=jnp.zeros(du), r=jnp.zeros(()),
        x_next=jnp.zeros(task.obs_size), terminal=jnp.zeros(()), t=jnp.zeros((), jnp.int32))
    dyn = {"fitted": lambda: dynamics.empty(T, dx, du),
           "true": lambda: (),
           "nn": lambda: nn_dynamics.init(key, dx, du, cfg.model_hidden, cfg.model_buffer)}
    zero = jnp.zeros((), jnp.int32)
    ctrl = ilqg.initial_controller(T, dx, du, 1.0) if use_ilqg else ()
    return ModelBasedState(b, b, replay.init(cfg.fictional_capacity, example),
                           dyn[cfg.model](), jnp.zeros((), bool), zero, zero, zero,
                           ctrl, jnp.ones(()), jnp.zeros((), bool), zero, jnp.zeros(()), zero,
                           zero)

  def init(key: jax.Array, hp: HParams) -> TrainState:
    k_learner, k_env, key = jax.random.split(key, 3)
    # The model gets a key of its own, so turning it on leaves the other draws unchanged.
    k_model = jax.random.fold_in(key, 7)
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
        mb=mb_init(k_model) if model_based else None,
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
    u = exploration.act(mu[0], n, state.hp.noise_scale, low, high)
    if use_ilqg:  # this episode's behaviour: mu + noise, or the iLQG controller
      u_ilqg = ilqg.act(state.mb.controller, jax.random.fold_in(key, 3),
                        spec.state(state.env_state), state.t)
      u = jnp.where(state.mb.use_ilqg, jnp.clip(u_ilqg, low, high), u)
    return u, noise

  def updates(learner_state, buffer, key, hp, n=cfg.updates_per_step):
    """n minibatch updates from `buffer` (a scan, so the n steps compile once)."""
    def one(ls, k):
      return learner.update(ls, replay.sample(buffer, k, cfg.batch_size), hp)
    learner_state, m = jax.lax.scan(one, learner_state, jax.random.split(key, n))
    return learner_state, jax.tree.map(jnp.mean, m)

  def no_updates(learner_state, buffer, key, hp):
    """Before R holds `warmup` transitions: no update, zero metrics of the same shape."""
    shapes = jax.eval_shape(updates, learner_state, buffer, key, hp)[1]
    return learner_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

  # --- Algorithm 2 ------------------------------------------------------------------

  def model_step(mb: ModelBasedState, key, x, u, t):
    """x_{t+1} under the configured model. x: [dx], u: [du] normalised, t: [] int32."""
    if cfg.model == "fitted":
      return dynamics.sample(mb.dynamics, key, x, u, t)
    if cfg.model == "true":
      return spec.simulate(x, task.to_env(u))
    return nn_dynamics.predict(mb.dynamics, x, u)

  def noise_std(hp):
    """Imagined actions draw noise from the behaviour noise's stationary marginal."""
    if cfg.exploration == "gaussian":
      return hp.noise_scale
    return hp.noise_scale * hp.ou_sigma / jnp.sqrt(2.0 * hp.ou_theta)

  def imagine(mb: ModelBasedState, learner_state, key, hp) -> ModelBasedState:
    """m rollouts of l steps from B_old under the current policy -> R_f."""
    k_start, k_roll = jax.random.split(key)
    x0, t0 = imagination.sample_starts(mb.B_old, k_start, cfg.rollouts)
    box = None if cfg.model == "true" else imagination.data_box(mb.B_old)
    out, valid = imagination.rollout(
        lambda k, x, u, t: model_step(mb, k, x, u, t),
        lambda obs: learner.policy(learner_state, obs), task, x0, t0, k_roll,
        length=cfg.rollout_length, noise_std=noise_std(hp), box=box)
    return mb._replace(fictional=replay.add_batch(mb.fictional, out, valid),
                       imagined=mb.imagined + jnp.sum(valid).astype(jnp.int32))

  def linearised_policy(learner_state, b: imagination.EpisodeBuffer, variance):
    """The first iLQG step's 'previous' controller: mu(obs(x)) linearised at each step's
    mean state of B, u = K_t x + k_t + N(0, variance I). The trust region then starts the
    controller near the policy, not at an arbitrary zero-gain one."""
    xbar = jnp.sum(b.x * b.w[..., None], 0) / jnp.maximum(jnp.sum(b.w, 0), 1.0)[:, None]
    mu = lambda x: learner.policy(learner_state, spec.obs(x)[None])[0]  # noqa: E731
    K = jax.vmap(jax.jacfwd(mu))(xbar)  # [T, du, dx]
    k = jax.vmap(mu)(xbar) - jnp.einsum("tij,tj->ti", K, xbar)
    return ilqg.controller_from(K, k, variance * jnp.broadcast_to(jnp.eye(du), (T, du, du)))

  def plan(mb: ModelBasedState, dyn, b, learner_state, hp) -> ModelBasedState:
    """One iLQG step on the new model: cost = -reward through the mean dynamics."""
    def cost_t(xu, t):
      x_next = dyn.F[t] @ xu + dyn.f[t]
      return -spec.reward(xu[:dx], task.to_env(xu[dx:]), x_next)

    C, c = ilqg.quadratic_cost(cost_t, jnp.concatenate([b.x, b.u], -1), jnp.arange(T), b.w)
    first = linearised_policy(learner_state, b, jnp.maximum(noise_std(hp) ** 2, 1e-4))
    prev = jax.tree.map(lambda a, f: jnp.where(mb.refits == 0, f, a), mb.controller, first)
    ctrl, info = ilqg.step(dyn, C, c, prev, mb.eta, cfg.kl_step)
    ok = jax.tree.reduce(lambda a, v: a & jnp.all(jnp.isfinite(v)), ctrl,
                         jnp.isfinite(info.kl) & jnp.isfinite(info.eta))
    # A failed step (non-finite) keeps the previous controller rather than act on NaN.
    ctrl = jax.tree.map(lambda new, old: jnp.where(ok, new, old), ctrl, prev)
    return mb._replace(controller=ctrl, eta=jnp.where(ok, info.eta, mb.eta),
                       ilqg_kl=jnp.where(ok, info.kl, mb.ilqg_kl),
                       ilqg_iterations=info.iterations,
                       ilqg_failures=mb.ilqg_failures + (~ok).astype(jnp.int32))

  def refit(mb: ModelBasedState, learner_state, hp) -> ModelBasedState:
    """B is full: M <- fit(B) (prior pooled over B and B_old); B_old <- B; B <- empty;
    then, with iLQG, one iLQG step on M."""
    b, dyn = mb.B, mb.dynamics
    if cfg.model == "fitted":
      y = jnp.concatenate([jnp.concatenate([e.x, e.u, e.x_next], -1).reshape(-1, 2 * dx + du)
                           for e in (b, mb.B_old)])
      w = jnp.concatenate([b.w.reshape(-1), mb.B_old.w.reshape(-1)])
      prior = dynamics.pooled_prior(y, w, cfg.prior_strength)
      dyn = dynamics.fit(b.x, b.u, b.x_next, b.w, prior)
    if use_ilqg:
      mb = plan(mb, dyn, b, learner_state, hp)
    return mb._replace(B=imagination.buffer_clear(b), B_old=b, dynamics=dyn,
                       ready=jnp.ones((), bool), refits=mb.refits + 1)

  def model_based_step(state: TrainState, mb: ModelBasedState, x_s, u, x_s_next, key):
    """Store in B, train the nn model, imagine -> (mb, imagination on?)."""
    k_nn, k_imag = jax.random.split(key)
    slot = state.episodes % n_ep
    mb = mb._replace(B=imagination.buffer_add(mb.B, slot, state.t, x_s, u, x_s_next))
    if cfg.model == "nn":
      dyn = nn_dynamics.observe(mb.dynamics, x_s, u, x_s_next)
      dyn = jax.lax.cond(dyn.data.size >= cfg.batch_size,
                         lambda d: nn_dynamics.train_step(d, k_nn, cfg.batch_size,
                                                          state.hp.model_lr),
                         lambda d: d, dyn)
      mb = mb._replace(dynamics=dyn)
    on = ((state.episodes < cfg.imagination_episodes) if cfg.imagination_episodes
          else jnp.ones((), bool)) & cfg.imagine
    go = mb.ready & on & (state.env_steps % cfg.rollouts == 0)
    mb = jax.lax.cond(go, imagine, lambda mb, *_: mb, mb, state.learner, k_imag, state.hp)
    return mb, on

  def fictional_updates(learner_state, mb, key, hp):
    """I * l updates from R_f."""
    n = cfg.updates_per_step * cfg.rollout_length
    learner_state, _ = updates(learner_state, mb.fictional, key, hp, n)
    return learner_state, mb._replace(fictional_updates=mb.fictional_updates + n)

  def env_step(state: TrainState, _, deferred: bool = False):
    """One env step. deferred: leave the episode-end work (refit, iLQG draw, reset) to
    `episode_end`, and return this step's reset key with the outputs."""
    key, k_noise, k_update, k_reset = jax.random.split(state.key, 4)
    x = state.env_state.obs
    u, noise = behaviour(state, k_noise)
    nxt = task.step(state.env_state, task.to_env(u))
    terminal = nxt.done if task.terminates else jnp.zeros(())
    t_next = state.t + 1
    end = (terminal > 0) | (t_next >= T)
    buffer = replay.add(state.replay, Transition(x, u, nxt.reward, nxt.obs, terminal, state.t))
    mb = state.mb
    if model_based:  # Algorithm 2: B, the nn model, imagination (before this step's updates)
      k_mb, k_fict = jax.random.split(jax.random.fold_in(k_update, 1))
      mb, imagination_on = model_based_step(state, mb, spec.state(state.env_state), u,
                                            spec.state(nxt), k_mb)
    ready = buffer.size >= cfg.warmup
    learner_state, m = jax.lax.cond(ready, updates, no_updates, state.learner, buffer,
                                    k_update, state.hp)
    if model_based:
      go = imagination_on & (mb.fictional.size >= cfg.batch_size)
      learner_state, mb = jax.lax.cond(go, fictional_updates, lambda ls, mb, *_: (ls, mb),
                                       learner_state, mb, k_fict, state.hp)
      if not deferred:
        mb = end_of_episode(mb, end, state.episodes + 1, learner_state, state.hp, k_reset)
    ret = state.episode_return + nxt.reward
    env_state = nxt if deferred else jax.lax.cond(end, lambda: task.reset(k_reset),
                                                  lambda: nxt)
    state = state._replace(
        learner=learner_state, replay=buffer, env_state=env_state,
        noise=jax.tree.map(lambda a: jnp.where(end, jnp.zeros_like(a), a), noise),
        t=jnp.where(end, 0, t_next), episode_return=jnp.where(end, 0.0, ret),
        env_steps=state.env_steps + 1, episodes=state.episodes + end.astype(jnp.int32),
        key=key, mb=mb)
    out = ({**m, "updated": ready.astype(jnp.float32)}, end, ret, nxt.reward)
    return state, (out + (k_reset,) if deferred else out)

  def end_of_episode(mb: ModelBasedState, end, episodes, learner_state, hp, k_reset):
    """Where an episode ends (`end`; `episodes` counts it): every n-th one refits, and
    with iLQG the next episode's behaviour is drawn."""
    mb = jax.lax.cond(end & (episodes % n_ep == 0), refit, lambda mb, *_: mb,
                      mb, learner_state, hp)
    if use_ilqg:
      draw = jax.random.uniform(jax.random.fold_in(k_reset, 5)) < cfg.ilqg_mix
      mb = mb._replace(
          ilqg_episodes=mb.ilqg_episodes + (end & mb.use_ilqg).astype(jnp.int32),
          use_ilqg=jnp.where(end, draw & (mb.refits > 0), mb.use_ilqg))
    return mb

  def episode(state: TrainState, _):
    """T steps of a fixed-length episode, then its end: the same computation as T
    `env_step`s, but the refit (with the iLQG step) and the reset run once per episode,
    not inside every step. Under vmap a `lax.cond` becomes a select running both
    branches, so in the step they would run on every step for every member."""
    state, (m, end, ret, r, k_reset) = jax.lax.scan(
        functools.partial(env_step, deferred=True), state, None, length=T)
    mb = state.mb
    if model_based:
      mb = end_of_episode(mb, jnp.ones((), bool), state.episodes, state.learner, state.hp,
                          k_reset[-1])
    return state._replace(env_state=task.reset(k_reset[-1]), mb=mb), (m, end, ret, r)

  def train_step(state: TrainState):
    """Runs steps_per_chunk env steps; returns the new state and chunk metrics."""
    if not by_episode:  # episodes end anywhere: the end-of-episode work is in the step
      state, (m, end, ret, r) = jax.lax.scan(env_step, state, None, length=steps_per_chunk)
    else:  # every episode is T steps and a chunk is whole episodes
      state, out = jax.lax.scan(episode, state, None, length=cfg.episodes_per_chunk)
      m, end, ret, r = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)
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
    if model_based:
      metrics.update(
          imagined=state.mb.imagined.astype(jnp.float32),
          fictional_updates=state.mb.fictional_updates.astype(jnp.float32),
          refits=state.mb.refits.astype(jnp.float32))
      if cfg.model == "nn":
        metrics["model_loss"] = state.mb.dynamics.loss
      if use_ilqg:
        metrics.update(ilqg_episodes=state.mb.ilqg_episodes.astype(jnp.float32),
                       ilqg_kl=state.mb.ilqg_kl, ilqg_eta=state.mb.eta,
                       ilqg_iterations=state.mb.ilqg_iterations.astype(jnp.float32),
                       ilqg_failures=state.mb.ilqg_failures.astype(jnp.float32))
    return state, metrics

  def test_episode(state: TrainState, k: jax.Array, record: bool):
    """One episode under the deterministic mu(x): (return, per step (q, running) or None)."""
    def step(carry, _):
      env_state, alive, total = carry
      u = learner.policy(state.learner, env_state.obs[None])[0]
      nxt = task.step(env_state, task.to_env(u))
      total = total + alive * nxt.reward
      done = nxt.done if task.terminates else jnp.zeros(())
      if not record:
        return (nxt, alive * (1.0 - done), total), None
      goal = task.target(nxt) if task.target is not None else jnp.zeros(3)
      return (nxt, alive * (1.0 - done), total), (nxt.pipeline_state.q, alive, goal)
    (last, _, total), rows = jax.lax.scan(step, (task.reset(k), jnp.ones(()), jnp.zeros(())),
                                          None, length=T)
    if record:
      rows += (task.success(last) if task.success is not None else jnp.zeros((), bool),)
    return total, rows

  def evaluate(state: TrainState, key: jax.Array) -> jax.Array:
    """Returns of cfg.eval_episodes test episodes under the deterministic mu(x): [E]."""
    return jax.vmap(lambda k: test_episode(state, k, False)[0])(
        jax.random.split(key, cfg.eval_episodes))

  def record(state: TrainState, key: jax.Array, n: int):
    total, (q, running, goal, success) = jax.vmap(lambda k: test_episode(state, k, True))(
        jax.random.split(key, n))
    return dict(returns=total, q=q, running=running, goal=goal, success=success)

  return Trainer(cfg, task, learner, init, train_step, evaluate, steps_per_chunk, record)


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
