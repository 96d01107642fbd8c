"""Algorithm 2 (paper, section 5): model-based acceleration as one component of the step.

`make(cfg, task, learner)` returns a `ModelBased` of pure functions over a
`ModelBasedState` (optax style), which the trainer calls where Algorithm 2 puts its lines:

    init(key) -> mb                                B, B_old, R_f, the model M, pi_iLQG
    act(mb, use_ilqg, key, env_state, t, u) -> u   one env's behaviour: u = mu + noise, or
                                                   in an iLQG episode u ~ pi_iLQG(x_t)
    observe(mb, key, env_state, u, env_next, learner_state, hp, *, t, episodes, env_steps)
        -> mb        after each (vector) env step: (x_t, u_t, x_{t+1}) into B (nn: into
                     M's data and one step on M); every m env steps, once B_old is full,
                     m rollouts of l steps from B_old under mu + noise -> R_f
    fictional_updates(mb, key, learner_state, hp, episodes) -> (learner_state, mb)
                     I * l updates from R_f, after the I from R
    end_episode(mb, key, end, episodes, learner_state, hp) -> mb
                     every n-th episode: M <- fit(B), pi_iLQG <- iLQG_OneStep(B, M),
                     B_old <- B, B <- empty; then the next episode's behaviour is drawn
    metrics(mb) -> {name: []}

States are x = spec.state(env_state) (`envs/models.py`), actions normalised to [-1, 1]
(`Task.to_env` maps them to the actuators). What differs by model kind (the fitted
time-varying linear-Gaussian model, the true simulator, a global NN) is a `Model`, one per
kind in `MODELS`; iLQG-guided exploration (cfg.ilqg_mix > 0) is a `Guide`, beside the one
that always acts with mu + noise. With cfg.model "none", `make` gives the identity (as
`optax.identity`), whose state is None.

With cfg.num_envs = K > 1 (fixed-length tasks only: all K episodes start and end together)
the trainer passes K envs' states, actions and times t [K] to `observe`:
- B fills with K episodes at a time, env j's transition at step t into episode slot
  (episodes + j) % n (episodes counts every env's); n is a multiple of K (`validate`), so
  B is full, and the refit runs, exactly when the count reaches a multiple of n.
- Imagination: a vector step is K env steps; it runs one round of m rollouts for each
  multiple of m env steps it crosses (at K = 1, every m env steps), so imagined:real stays
  l:1 as in the paper. The I * l fictional updates, like the I from R, are per vector step.
- The nn model takes all K transitions and one training step per vector step.
- Each env draws its next episode's behaviour independently (use_ilqg [K]); pi_iLQG is
  shared. ilqg_episodes counts every env's iLQG episodes.
K = 1 is the paper's program, with unbatched state.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxnaf import variants
from jaxnaf.algos import replay
from jaxnaf.algos.learner import minibatch_updates
from jaxnaf.model_based import dynamics, gmm, ilqg, imagination, nn_dynamics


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
  use_ilqg: jax.Array  # [] or [K] bool: each env's current episode acts with pi_iLQG
  ilqg_episodes: jax.Array  # [] int32: episodes that did, over all envs
  ilqg_kl: jax.Array  # [] sum_t KL of the last iLQG step
  ilqg_iterations: jax.Array  # [] int32: dual-search iterations of the last step
  ilqg_failures: jax.Array  # [] int32: steps that came out non-finite (controller kept)


class ModelBased(NamedTuple):
  """Algorithm 2's pure functions (mb: ModelBasedState; u: [du] normalised; more in the
  module docstring)."""

  init: Callable  # key -> mb
  # (mb, use_ilqg, key, env_state, t, u) -> u: one env's (use_ilqg [], its entry of
  # mb.use_ilqg), pi_iLQG's action in an iLQG episode
  act: Callable
  # (mb, key, env_state, u, env_next, learner_state, hp, *, t, episodes, env_steps) -> mb;
  # env_state, u, env_next and t with a leading [K] axis where num_envs K > 1
  observe: Callable
  fictional_updates: Callable  # (mb, key, learner_state, hp, episodes) -> (learner_state, mb)
  end_episode: Callable  # (mb, key, end, episodes, learner_state, hp) -> mb
  metrics: Callable  # mb -> {name: []}


def make(cfg, task, learner) -> ModelBased:
  """Algorithm 2 with the model cfg.model names (the identity for "none")."""
  if cfg.model == "none":
    return identity()
  if task.model is None:
    raise ValueError(f"model: env {cfg.env!r} has no model spec for model-based training")
  if cfg.num_envs > 1 and task.terminates:  # `validate` says so first
    raise ValueError(f"num_envs: env {cfg.env!r} ends episodes early; Algorithm 2 with K "
                     "envs needs fixed-length episodes")
  model = variants.model_factory(cfg.model)(cfg, task)
  guide = (ilqg_guide if cfg.ilqg_mix > 0 else policy_guide)(cfg, task, learner)
  observe, fictional_updates = _make_imagination(cfg, task, learner, model)
  return ModelBased(init=functools.partial(_init, cfg, task, model, guide), act=guide.act,
                    observe=observe, fictional_updates=fictional_updates,
                    end_episode=_make_end_episode(cfg, model, guide),
                    metrics=functools.partial(_metrics, model, guide))


def identity() -> ModelBased:
  """Algorithm 2 off: no state (TrainState.mb is None), every hook leaves things as they are."""
  return ModelBased(init=lambda key: None, act=lambda mb, use, key, env_state, t, u: u,
                    observe=lambda mb, *_, **__: mb,
                    fictional_updates=lambda mb, key, learner_state, *_: (learner_state, mb),
                    end_episode=lambda mb, *_: mb, metrics=lambda mb: {})


def _init(cfg, task, model: Model, guide: Guide, key: jax.Array) -> ModelBasedState:
  """Empty B = B_old ([n, T] steps) and R_f, the model before any data, pi_iLQG's start."""
  dx, du = task.model.state_size, task.action_size
  b = imagination.buffer_init(cfg.refit_episodes, task.horizon, dx, du)
  zero = jnp.zeros((), jnp.int32)
  return ModelBasedState(
      B=b, B_old=b,
      fictional=replay.init(cfg.fictional_capacity, replay.zero_transition(task.obs_size, du)),
      dynamics=model.init(key), ready=jnp.zeros((), bool), refits=zero, imagined=zero,
      fictional_updates=zero, controller=guide.init(), eta=jnp.ones(()),
      use_ilqg=jnp.zeros(_lead(cfg), bool), ilqg_episodes=zero, ilqg_kl=jnp.zeros(()),
      ilqg_iterations=zero, ilqg_failures=zero)


def _lead(cfg) -> tuple[int, ...]:
  """The shape of a per-env scalar: () at K = 1, (K,) otherwise (`trainer.PerEnv.lead`)."""
  return () if cfg.num_envs == 1 else (cfg.num_envs,)


def noise_std(cfg, hp) -> jax.Array:
  """Imagined actions draw noise from the behaviour noise's stationary marginal: []."""
  if cfg.exploration == "gaussian":
    return hp.noise_scale
  return hp.noise_scale * hp.ou_sigma / jnp.sqrt(2.0 * hp.ou_theta)


def imagination_rounds(env_steps, k: int, m: int):
  """Rounds of m rollouts the vector step of k env steps from env_steps on runs: the
  multiples of m in [env_steps, env_steps + k), [] int32 (at k = 1: env_steps % m == 0).
  Over any run that is one round per m env steps, whatever k, so imagined:real is l:1."""
  return (env_steps + k - 1) // m - (env_steps - 1) // m  # floor division: (0 - 1) // m = -1


def _make_imagination(cfg, task, learner, model: Model):
  """(observe, fictional_updates): Algorithm 2's work in every env step."""
  spec, K, m, n = task.model, cfg.num_envs, cfg.rollouts, cfg.refit_episodes
  n_fictional = cfg.updates_per_step * cfg.rollout_length  # I * l
  state_of = spec.state if K == 1 else jax.vmap(spec.state)
  add = imagination.buffer_add if K == 1 else imagination.buffer_add_batch
  # Env j writes episode slot (episodes + j) % n: K distinct slots, n being a multiple of K.
  slots = (lambda e: e % n) if K == 1 else (lambda e: (e + jnp.arange(K)) % n)

  def imagining(episodes):
    """Imagination is on (the paper switches it off after some episodes): [] bool."""
    on = ((episodes < cfg.imagination_episodes) if cfg.imagination_episodes
          else jnp.ones((), bool))
    return on & cfg.imagine

  def imagine(mb: ModelBasedState, learner_state, key, hp) -> ModelBasedState:
    """m rollouts of l steps from B_old under the current policy -> R_f."""
    k_start, k_roll = jax.random.split(key)
    x0, t0 = imagination.sample_starts(mb.B_old, k_start, cfg.rollouts)
    out, valid = imagination.rollout(
        lambda k, x, u, t: model.step(mb.dynamics, k, x, u, t),
        lambda obs: learner.policy(learner_state, obs), task, x0, t0, k_roll,
        length=cfg.rollout_length, noise_std=noise_std(cfg, hp),
        box=imagination.data_box(mb.B_old) if model.bounded else None)
    return mb._replace(fictional=replay.add_batch(mb.fictional, out, valid),
                       imagined=mb.imagined + jnp.sum(valid).astype(jnp.int32))

  def observe(mb: ModelBasedState, key, env_state, u, env_next, learner_state, hp, *, t,
              episodes, env_steps) -> ModelBasedState:
    """After env step t of this episode (u: [du]; [K, du], t [K] with K envs): (x_t, u_t,
    x_{t+1}) into B and M; once a model exists, imagination every m env steps: one round
    per multiple of m in [env_steps, env_steps + K) (at K = 1, where env_steps % m == 0).
    Runs before this step's updates."""
    k_model, k_imagine = jax.random.split(key)
    x, x_next = state_of(env_state), state_of(env_next)
    B = add(mb.B, slots(episodes), t, x, u, x_next)
    mb = mb._replace(B=B, dynamics=model.observe(mb.dynamics, k_model, x, u, x_next, hp))
    rounds = imagination_rounds(env_steps, K, m)
    # "A model exists" from the count, not mb.ready (the same: the first refit ends the
    # n-th episode): a sweep's shared counters keep the cond a cond (trainer.Lockstep).
    go = (episodes >= n) & imagining(episodes) & (rounds > 0)
    if K <= m:  # at most one round per vector step
      return jax.lax.cond(go, imagine, lambda mb, *_: mb, mb, learner_state, k_imagine, hp)
    return jax.lax.fori_loop(
        0, jnp.where(go, rounds, 0),
        lambda i, mb: imagine(mb, learner_state, jax.random.fold_in(k_imagine, i), hp), mb)

  def fictional_updates(mb: ModelBasedState, key, learner_state, hp, episodes):
    """I * l updates from R_f while imagination is on and R_f holds a minibatch. Two
    conds: whether a model exists and imagination is on is decided by the episode count
    (shared by a sweep's members, so not a select: before the first refit and after
    imagination_episodes nothing runs), whether R_f holds a batch by each member's R_f."""
    def run(ls, mb, key, hp):
      ls, _ = minibatch_updates(learner, ls, mb.fictional, key, hp, n_fictional,
                                cfg.batch_size)
      return ls, mb._replace(fictional_updates=mb.fictional_updates + n_fictional)

    def when_full(ls, mb, key, hp):
      full = mb.fictional.size >= cfg.batch_size
      if cfg.update_gate == "mask":  # as the trainer's: computed, applied where full
        ls, _ = minibatch_updates(learner, ls, mb.fictional, key, hp, n_fictional,
                                  cfg.batch_size, ready=full)
        return ls, mb._replace(fictional_updates=mb.fictional_updates
                               + jnp.where(full, n_fictional, 0))
      return jax.lax.cond(full, run, lambda ls, mb, *_: (ls, mb), ls, mb, key, hp)

    # R_f stays empty until a model exists (imagination waits for it): gated on that too
    on = (episodes >= n) & imagining(episodes)
    return jax.lax.cond(on, when_full, lambda ls, mb, *_: (ls, mb), learner_state, mb, key, hp)

  return observe, fictional_updates


def _make_end_episode(cfg, model: Model, guide: Guide) -> Callable:
  """end_episode: Algorithm 2's work where an episode ends."""

  def refit(mb: ModelBasedState, learner_state, hp, key) -> ModelBasedState:
    """B holds n episodes: M <- fit(B); pi_iLQG <- iLQG_OneStep(B, M); B_old <- B;
    B <- empty."""
    b = mb.B
    dyn = model.refit(mb.dynamics, key, b, mb.B_old)
    # A thunk: only a guide that plans traces the model's linearisation (for the true
    # model, 1 + 2 (dx + du) simulator calls per sample of B).
    mb = guide.plan(mb, lambda: model.linear(dyn, b), b, learner_state, hp)
    return mb._replace(B=imagination.buffer_clear(b), B_old=b, dynamics=dyn,
                       ready=jnp.ones((), bool), refits=mb.refits + 1)

  def end_episode(mb: ModelBasedState, key, end, episodes, learner_state, hp):
    """Where an episode ends (`end`: [] bool, or [K] from the flat step with K envs, which
    all end together; `episodes` counts them): every n-th refits; then the next
    episode's behaviour is drawn from `key`."""
    full = jnp.any(end) & (episodes % cfg.refit_episodes == 0)
    # The fit's key (the GMM's initial clusters) folds off `key`, which draws as before.
    mb = jax.lax.cond(full, refit, lambda mb, *_: mb, mb, learner_state, hp,
                      jax.random.fold_in(key, 1))
    return guide.draw(mb, key, end)

  return end_episode


def _metrics(model: Model, guide: Guide, mb: ModelBasedState) -> dict:
  """Counters of Algorithm 2 and those of its model and guide: [] each."""
  return {"imagined": mb.imagined.astype(jnp.float32),
          "fictional_updates": mb.fictional_updates.astype(jnp.float32),
          "refits": mb.refits.astype(jnp.float32),
          **model.metrics(mb.dynamics), **guide.metrics(mb)}


# --- model kinds: what M is, and how it learns -----------------------------------------


class Model(NamedTuple):
  """One model kind. x: [dx] state, u: [du] normalised, t: [] int32."""

  init: Callable  # key -> M before any data (LinearGaussian, NNDynamicsState or ())
  step: Callable  # (M, key, x, u, t) -> x_{t+1} [dx]
  # (M, key, x, u, x_next, hp) -> M, after each real transition (x, u, x_next with a
  # leading [K] axis where num_envs K > 1: the vector step's K transitions)
  observe: Callable
  refit: Callable  # (M, key, B, B_old) -> M, when B holds n episodes
  linear: Callable  # (M, B) -> dynamics.LinearGaussian: what iLQG plans on after a refit
  bounded: bool  # imagined branches stop where they leave B_old's data (`data_box`)
  metrics: Callable  # M -> {name: []}


def _keep(dyn, *_):
  """The model does not learn from this event."""
  return dyn


def _no_metrics(dyn) -> dict:
  return {}


def fitted_model(cfg, task) -> Model:
  """The paper's method: time-varying linear-Gaussian p_t(x_{t+1} | x_t, u_t) =
  N(F_t [x_t; u_t] + f_t, N_t), refitted on B every n episodes (section 5.3)."""
  dx, du = task.model.state_size, task.action_size

  D = 2 * dx + du
  # GPS's rule for K, from the samples B and B_old can hold (static: part of the shape).
  n_clusters = cfg.prior_clusters or gmm.clusters(2 * cfg.refit_episodes * task.horizon)

  def refit(dyn, key, b, b_old):
    # The prior's samples: B and B_old pooled over t.
    y = jnp.concatenate([jnp.concatenate([e.x, e.u, e.x_next], -1).reshape(-1, D)
                         for e in (b, b_old)])
    w = jnp.concatenate([b.w.reshape(-1), b_old.w.reshape(-1)])
    prior = dynamics.pooled_prior(y, w, cfg.prior_strength)  # one global linear model
    if cfg.prior == "gmm":  # a mixture, weighted at each t by the clusters of B's samples
      mixture = gmm.fit(key, y, w, n_clusters)
      y_b = jnp.concatenate([b.x, b.u, b.x_next], -1)  # [n, T, D]
      per_t = gmm.priors(mixture, y_b, b.w, jnp.sum(w), cfg.prior_strength)
      # A mixture that came out non-finite falls back to the pooled prior at every t.
      ok = jax.tree.reduce(lambda a, v: a & jnp.all(jnp.isfinite(v)), per_t, jnp.ones((), bool))
      prior = jax.tree.map(lambda g, p: jnp.where(ok, g, jnp.broadcast_to(p, g.shape)),
                           per_t, prior)
    return dynamics.fit(b.x, b.u, b.x_next, b.w, prior)

  return Model(init=lambda key: dynamics.empty(task.horizon, dx, du), step=dynamics.sample,
               observe=_keep, refit=refit, linear=lambda dyn, b: dyn, bounded=True,
               metrics=_no_metrics)


def _linearised(mean_fn: Callable, jacobian: str = "jacfwd") -> Callable:
  """Model.linear for a model with a known mean step (M, x, u, t) -> x': its Jacobians at
  B's samples, averaged per t (`dynamics.linearise`, by `jacobian`)."""
  return lambda dyn, b: dynamics.linearise(lambda x, u, t: mean_fn(dyn, x, u, t), b.x, b.u,
                                           b.w, jacobian=jacobian)


def true_model(cfg, task, jacobian: str = "fd") -> Model:
  """The best case (Table 2): the simulator restarted from x. Exact, so unbounded.

  iLQG plans on its Jacobians by central differences (`dynamics.fd_jacobian`): one
  vmapped simulator call. Forward mode through MJX's step (jacobian="jacfwd", the exact
  derivative) was the step's largest compile (benchmarks/algorithm2.py compares the two).
  """
  spec = task.model
  mean = lambda dyn, x, u, t: spec.simulate(x, task.to_env(u))  # noqa: E731
  return Model(init=lambda key: (), step=lambda dyn, key, x, u, t: mean(dyn, x, u, t),
               observe=_keep, refit=_keep, linear=_linearised(mean, jacobian),
               bounded=False, metrics=_no_metrics)


def nn_model(cfg, task) -> Model:
  """A global NN x_{t+1} = x_t + g(x_t, u_t), trained on every real transition: the
  paper's negative result (section 5.3)."""
  dx, du = task.model.state_size, task.action_size

  def observe(dyn, key, x, u, x_next, hp):
    dyn = (nn_dynamics.observe if cfg.num_envs == 1 else nn_dynamics.observe_batch)(
        dyn, x, u, x_next)
    # One Adam step per (vector) env step, once its data hold a minibatch: with K envs
    # the model, like the learner's I updates, keeps its steps per vector step and sees
    # K-fold data; K steps would scale its cost with K, the work vmapping envs amortises.
    return jax.lax.cond(dyn.data.size >= cfg.batch_size,
                        lambda d: nn_dynamics.train_step(d, key, cfg.batch_size, hp.model_lr),
                        lambda d: d, dyn)

  return Model(init=lambda key: nn_dynamics.init(key, dx, du, cfg.model_hidden,
                                                 cfg.model_buffer),
               step=lambda dyn, key, x, u, t: nn_dynamics.predict(dyn, x, u),
               observe=observe, refit=_keep,
               linear=_linearised(lambda dyn, x, u, t: nn_dynamics.predict(dyn, x, u)),
               bounded=True,
               metrics=lambda dyn: {"model_loss": dyn.loss})


MODELS = variants.MODELS  # cfg.model -> its Model factory (the registry: jaxnaf/variants.py)


# --- guides: which controller an episode acts with ----------------------------------------


class Guide(NamedTuple):
  """The behaviour of Algorithm 2's episodes: mu + noise with probability p, else pi_iLQG."""

  init: Callable  # () -> pi_iLQG before any plan (ilqg.Controller, or ())
  act: Callable  # (mb, use_ilqg [], key, env_state, t, u [du]) -> u [du], for one env
  # (mb, () -> LinearGaussian, B, learner_state, hp) -> mb, after M <- fit(B)
  plan: Callable
  draw: Callable  # (mb, key, end) -> mb: where an episode ends, the next one's behaviour
  metrics: Callable  # mb -> {name: []}


def policy_guide(cfg, task, learner) -> Guide:
  """Every episode acts with mu + noise (p = 1)."""
  return Guide(init=lambda: (), act=lambda mb, use, key, env_state, t, u: u,
               plan=lambda mb, *_: mb, draw=lambda mb, *_: mb, metrics=lambda mb: {})


def ilqg_guide(cfg, task, learner) -> Guide:
  """iLQG-guided exploration (paper 5.2): after each refit one KL-constrained iLQG step on
  the model's time-varying linear form (`ilqg.py`): the fitted F_t, f_t themselves, or
  the simulator's / NN's Jacobians at B's samples (`Model.linear`); an episode acts with
  it with probability ilqg_mix (= 1 - p)."""
  spec, T, du = task.model, task.horizon, task.action_size
  dx = spec.state_size
  low, high = -jnp.ones(du), jnp.ones(du)

  def act(mb: ModelBasedState, use_ilqg, key, env_state, t, u):
    u_ilqg = ilqg.act(mb.controller, jax.random.fold_in(key, 3), spec.state(env_state), t)
    return jnp.where(use_ilqg, jnp.clip(u_ilqg, low, high), u)

  def plan(mb: ModelBasedState, linear, b, learner_state, hp) -> ModelBasedState:
    """One iLQG step on M's linear form (`linear()`): cost = -reward through the mean
    dynamics, in a trust region around the last controller (the first time: mu
    linearised on B)."""
    dyn = linear()
    def cost_t(xu, t):
      x_next = dyn.F[t] @ xu + dyn.f[t]
      return -spec.reward(xu[:dx], task.to_env(xu[dx:]), x_next)

    C, c = ilqg.quadratic_cost(cost_t, jnp.concatenate([b.x, b.u], -1), jnp.arange(T), b.w)
    first = linearised_policy(learner, spec, learner_state, b,
                              jnp.maximum(noise_std(cfg, hp) ** 2, 1e-4))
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

  def draw(mb: ModelBasedState, key, end) -> ModelBasedState:
    """Where an env's episode ends, its next one uses pi_iLQG with probability ilqg_mix
    (once a controller exists), each env drawing independently (end: [] or [K])."""
    lead = mb.use_ilqg.shape
    end = jnp.broadcast_to(end, lead)
    use = jax.random.uniform(jax.random.fold_in(key, 5), lead) < cfg.ilqg_mix
    return mb._replace(
        ilqg_episodes=mb.ilqg_episodes + jnp.sum(end & mb.use_ilqg).astype(jnp.int32),
        use_ilqg=jnp.where(end, use & (mb.refits > 0), mb.use_ilqg))

  def metrics(mb: ModelBasedState) -> dict:
    return dict(ilqg_episodes=mb.ilqg_episodes.astype(jnp.float32), ilqg_kl=mb.ilqg_kl,
                ilqg_eta=mb.eta, ilqg_iterations=mb.ilqg_iterations.astype(jnp.float32),
                ilqg_failures=mb.ilqg_failures.astype(jnp.float32))

  return Guide(init=lambda: ilqg.initial_controller(T, dx, du, 1.0), act=act, plan=plan,
               draw=draw, metrics=metrics)


def linearised_policy(learner, spec, learner_state, b: imagination.EpisodeBuffer,
                      variance) -> ilqg.Controller:
  """The first iLQG step's 'previous' controller: mu(obs(x)) linearised at each step's mean
  state of B, u = K_t x + k_t + N(0, variance I); K: [T, du, dx]. The trust region then
  starts the controller near the policy, not at an arbitrary zero-gain one."""
  T, du = b.w.shape[1], b.u.shape[-1]
  xbar = jnp.sum(b.x * b.w[..., None], 0) / jnp.maximum(jnp.sum(b.w, 0), 1.0)[:, None]
  mu = lambda x: learner.policy(learner_state, spec.obs(x)[None])[0]  # noqa: E731
  K = jax.vmap(jax.jacfwd(mu))(xbar)  # [T, du, dx]
  k = jax.vmap(mu)(xbar) - jnp.einsum("tij,tj->ti", K, xbar)
  return ilqg.controller_from(K, k, variance * jnp.broadcast_to(jnp.eye(du), (T, du, du)))
