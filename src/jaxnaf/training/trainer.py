"""The compiled training step: acting, storing and I updates per env step, in one scan.

`make(cfg)` returns a `Trainer` of pure functions closed over the static config:

    init(key, hp) -> TrainState
    train_step(TrainState) -> (TrainState, metrics)   # episodes_per_chunk * T vector steps
    evaluate(TrainState, key) -> returns [eval_episodes]  # deterministic mu(x)

Everything that changes lives in `TrainState` (HParams included), so
`jax.jit(jax.vmap(train_step))` runs a sweep. Episodes last T steps or end earlier where
the task terminates; the env resets inside the scan (no host round trip), and a chunk is a
fixed number of env steps, so the program's shape never depends on episode lengths.
Where they end early, `make(cfg, episode_limit=N)` counts real episodes exactly: once a
run (in a sweep: each member) has completed N, its remaining steps of the chunk leave its
state as it is (a static choice: without it, or on a task of fixed-length episodes, the
program is the one it always was).

With cfg.num_envs = K > 1, K environments step side by side (vmapped; their states,
noise, step and return counters carry a leading [K] axis): each vector step stores K
transitions in R and runs I updates, and every env's episodes count. K = 1 is the paper's
program, one env, with unbatched state. With a model (fixed-length tasks only) the K
episodes run side by side into K slots of B, and a refit follows every n / K of these
vector episodes (see `model_based.py`).

The step is Algorithm 1 (NAF, or DDPG) with calls into Algorithm 2 (`model_based.py`)
where the paper puts them: the behaviour of an iLQG episode, after each env step the
transition into B and imagination into R_f, I * l updates from R_f after the I from R,
and at an episode's end the refit and iLQG step. With cfg.model "none" those calls are
identities and TrainState.mb is None.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf import envs, model_based, variants
from jaxnaf.algos import exploration, obs_norm, replay
from jaxnaf.algos.learner import Learner, LearnerState, minibatch_updates
from jaxnaf.algos.replay import Transition
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.model_based import ModelBased, ModelBasedState


class TrainState(NamedTuple):
  learner: LearnerState
  replay: replay.ReplayState  # R (actions normalised to [-1, 1])
  # Per env (a leading [K] axis on each leaf when num_envs K > 1):
  env_state: Any  # brax State of the episode in progress
  noise: exploration.NoiseState
  t: jax.Array  # shape=() or [K], int32: step within the current episode
  episode_return: jax.Array  # shape=() or [K]: return so far of the current episode
  # Totals over the envs:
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
  episode_limit: int = 0  # train_step stops each run at this many episodes (0: never)
  # train_step(state, episodes) also takes the episodes done, as an unbatched [] int32,
  # where every episode lasts T steps: the members of a sweep then step together (see
  # `Lockstep`), and sweep.make passes it
  lockstep: bool = False


class Lockstep(NamedTuple):
  """An env step's counters where every episode lasts T steps: the same for every member
  of a sweep, which all start together and step together, so the sweep passes them
  unbatched. Under vmap a cond decided by a batched predicate becomes a select that runs
  both branches for every member (each step's updates before R fills, Algorithm 2's
  imagination, fictional updates and refit at every step or episode); decided by these,
  it stays a cond. The values equal the state's own counters: the run is the same."""

  t: jax.Array  # [] int32: the step's index in its episode
  episodes: jax.Array  # [] int32: episodes completed before this step (per env: + K each)
  env_steps: jax.Array  # [] int32: env steps before this step


class StepOut(NamedTuple):
  """What one env step reports; the scans stack it."""

  metrics: dict  # the I updates' mean metrics, and 'updated': 1.0 where they ran
  end: jax.Array  # [] or [K] bool: the episode ended at this step
  ret: jax.Array  # [] or [K]: the episode's return so far
  r: jax.Array  # [] or [K]: r_t
  k_reset: jax.Array  # the key `episode_end` resets the env(s) with
  # [] bool: the step ran (False: the run had reached its episode_limit); None without one
  live: jax.Array | None = None


class PerEnv(NamedTuple):
  """How a function of one env's state serves num_envs K of them: `map(f, *in_axes)` is f
  itself at K = 1 (the paper's program, unchanged) and its vmap otherwise; `keys(key)`
  is one key per env; `lead` the shape of a per-env scalar."""

  k: int

  @property
  def lead(self) -> tuple[int, ...]:
    return () if self.k == 1 else (self.k,)

  def map(self, f: Callable, in_axes=0) -> Callable:
    return f if self.k == 1 else jax.vmap(f, in_axes=in_axes)

  def keys(self, key: jax.Array) -> jax.Array:
    return key if self.k == 1 else jax.random.split(key, self.k)


def make_learner(cfg: TrainConfig, task: envs.Task) -> Learner:
  """The learner works in normalised actions u in [-1, 1]^du (see `Task.to_env`)."""
  unit = dataclasses.replace(task, action_low=-np.ones(task.action_size, np.float32),
                             action_high=np.ones(task.action_size, np.float32))
  learner = variants.learner_module(cfg.algo).make(cfg, unit)
  return obs_norm.wrap(learner, task.obs_size) if cfg.obs_norm else learner


def make(cfg: TrainConfig, episode_scan: bool | None = None,
         episode_limit: int = 0) -> Trainer:
  """The Trainer for `cfg`: Algorithm 1, with Algorithm 2 where cfg.model names a model.

  episode_scan: scan whole episodes, their end-of-episode work outside the step (the
  default, None, wherever episodes have a fixed length), or every step flat (False; the
  same computation, kept for tasks that terminate early and for tests).
  episode_limit: N > 0 on a task that terminates: train_step stops a run once it has
  completed N episodes (the length --episodes N asks for); ignored where every episode
  lasts T steps, since whole chunks then hold exactly the episodes asked for."""
  cfg.validate()
  task = envs.make(cfg.env, cfg.backend, cfg.horizon)
  learner = make_learner(cfg, task)
  alg2 = model_based.make(cfg, task, learner)
  by_episode = not task.terminates if episode_scan is None else episode_scan
  if by_episode and task.terminates:
    raise ValueError(f"episode_scan: env {cfg.env!r} ends episodes early; scan by step")
  limit = episode_limit if task.terminates else 0
  env_step, episode_end = make_env_step(cfg, task, learner, alg2, limit)
  evaluate, record = make_evaluate(cfg, task, learner)
  return Trainer(
      cfg=cfg, task=task, learner=learner, init=make_init(cfg, task, learner, alg2),
      train_step=make_train_step(cfg, task, env_step, episode_end, alg2, by_episode, limit),
      evaluate=evaluate, steps_per_chunk=cfg.chunk_episodes * task.horizon,
      record=record, episode_limit=limit, lockstep=by_episode)


def episode_limit(cfg: TrainConfig) -> int:
  """The count the commands' runs of cfg stop at inside the step (`make`'s episode_limit):
  --episodes N (or the task's default) where the task's episodes end early; 0 where every
  episode lasts T steps or the length is --env-steps."""
  return cfg.episode_target() if envs.terminates(cfg.env, cfg.backend, cfg.horizon) else 0


def make_init(cfg: TrainConfig, task: envs.Task, learner: Learner, alg2: ModelBased):
  """init(key, hp) -> TrainState."""

  envs_ = PerEnv(cfg.num_envs)

  def init(key: jax.Array, hp: HParams) -> TrainState:
    """Fresh learner, empty R, the first episode(s) reset; Algorithm 2's state (or None)."""
    k_learner, k_env, key = jax.random.split(key, 3)
    # The model gets a key of its own, so turning it on leaves the other draws unchanged.
    k_model = jax.random.fold_in(key, 7)
    return TrainState(
        learner=learner.init(k_learner),
        replay=replay.init(cfg.buffer_capacity,
                           replay.zero_transition(task.obs_size, task.action_size)),
        env_state=envs_.map(task.reset)(envs_.keys(k_env)),
        noise=jax.tree.map(lambda a: jnp.broadcast_to(a, envs_.lead + a.shape),
                           exploration.init(task.action_size)),
        t=jnp.zeros(envs_.lead, jnp.int32),
        episode_return=jnp.zeros(envs_.lead),
        env_steps=jnp.zeros((), jnp.int32),
        episodes=jnp.zeros((), jnp.int32),
        key=key,
        hp=jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), hp),
        mb=alg2.init(k_model),
    )

  return init


def make_behaviour(cfg: TrainConfig, task: envs.Task, learner: Learner, alg2: ModelBased):
  """behaviour(state, env_state, noise, t, use_ilqg, key, scale=None) -> (u_t [du]
  normalised, noise state), for one env (`env_state`, `noise`, `t`, `use_ilqg`, `scale`
  that env's)."""
  low, high = -jnp.ones(task.action_size), jnp.ones(task.action_size)

  def behaviour(state: TrainState, env_state, noise: exploration.NoiseState, t, use_ilqg,
                key, scale=None):
    """u_t = mu(x_t) + scale * n_t (the exploration rule; scale: this env's noise scale,
    None = hp.noise_scale), clipped to the action bounds; in an iLQG episode of
    Algorithm 2, the controller's action instead. -> (u [du], noise)."""
    x = env_state.obs[None]
    if cfg.exploration == "pinv":
      mu, l_mat = learner.policy_and_l(state.learner, x)
      use_pinv = state.env_steps >= cfg.pinv_start_step
      n, noise = exploration.step("pinv", noise, key, state.hp, l_mat[0], use_pinv)
    elif cfg.exploration == "boltzmann":  # n ~ N(0, alpha P^-1) is the whole deviation
      mu, l_mat = learner.policy_and_l(state.learner, x)
      n, noise = exploration.step("boltzmann", noise, key, state.hp, l_mat[0],
                                  alpha=cfg.alpha)
      scale = 1.0
    else:
      mu = learner.policy(state.learner, x)
      n, noise = exploration.step(cfg.exploration, noise, key, state.hp)
    u = exploration.act(mu[0], n, state.hp.noise_scale if scale is None else scale, low,
                        high)
    return alg2.act(state.mb, use_ilqg, key, env_state, t, u), noise

  return behaviour


def noise_scales(cfg: TrainConfig, noise_scale) -> jax.Array | None:
  """[K] per-env noise scales, evenly from noise_scale (env 0) down to (1 - noise_spread)
  noise_scale (env K - 1): PQL's mixed exploration, a few envs near-greedy and a few wide.
  None where every env explores at noise_scale (noise_spread 0: the program as before)."""
  if cfg.noise_spread == 0:
    return None
  k = jnp.arange(cfg.num_envs, dtype=jnp.float32) / (cfg.num_envs - 1)
  return noise_scale * (1.0 - cfg.noise_spread * k)


def make_env_step(cfg: TrainConfig, task: envs.Task, learner: Learner, alg2: ModelBased,
                  episode_limit: int = 0):
  """(env_step, episode_end): one env step, and the work where an episode ends. With K > 1
  envs and an episode_limit N, the vector step in which the N-th episode ends drops the
  envs whose episodes end past it (in env order): their step is not stored, observed or
  counted, and their state stays, so the run stops at exactly N."""
  T = task.horizon
  envs_ = PerEnv(cfg.num_envs)
  drop = bool(episode_limit) and envs_.k > 1
  behaviour = make_behaviour(cfg, task, learner, alg2)

  def act(state: TrainState, env_state, noise, t, use_ilqg, key, scale):
    """One env's action and step: (u [du], noise, next env state)."""
    u, noise = behaviour(state, env_state, noise, t, use_ilqg, key, scale)
    return u, noise, task.step(env_state, task.to_env(u))

  act_all = envs_.map(act, in_axes=(None, 0, 0, 0, 0, 0, 0))
  store = replay.add if envs_.k == 1 else replay.add_batch
  # Where an episode ends its env's noise restarts from zero.
  restart = envs_.map(lambda end, noise: jax.tree.map(
      lambda a: jnp.where(end, jnp.zeros_like(a), a), noise))
  updates = functools.partial(minibatch_updates, learner, n=cfg.updates_per_step,
                              batch_size=cfg.batch_size)

  def no_updates(learner_state, buffer, key, hp):
    """Before R holds `warmup` transitions: no update, zero metrics of the same shape."""
    shapes = jax.eval_shape(updates, learner_state, buffer, key, hp)[1]
    return learner_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

  def env_step(state: TrainState, lock: Lockstep | None) -> tuple[TrainState, StepOut]:
    """Act, step the env(s), store in R, I updates from R. No env is reset here: that, and
    the end-of-episode work, is `episode_end`'s, with this step's k_reset. `lock`: the
    counters shared by a sweep's members (fixed-length episodes), or None."""
    key, k_noise, k_update, k_reset = jax.random.split(state.key, 4)
    x = state.env_state.obs
    if lock is None:
      t, episodes, env_steps = state.t, state.episodes, state.env_steps
    else:
      t, episodes, env_steps = jnp.broadcast_to(lock.t, envs_.lead), lock.episodes, lock.env_steps
    # Each env's episode kind (Algorithm 2's iLQG episodes; None without a model).
    use_ilqg = None if state.mb is None else state.mb.use_ilqg
    u, noise, nxt = act_all(state, state.env_state, state.noise, t, use_ilqg,
                            envs_.keys(k_noise), noise_scales(cfg, state.hp.noise_scale))
    terminal = nxt.done if task.terminates else jnp.zeros(envs_.lead)
    t_next = state.t + 1
    end = (terminal > 0) | (t_next >= T)
    item = Transition(x, u, nxt.reward, nxt.obs, terminal, state.t)
    keep = None  # [K] bool: the envs whose step counts (dropped: ends past the N-th)
    if drop:
      keep = ~end | (state.episodes + jnp.cumsum(end.astype(jnp.int32)) <= episode_limit)
      end = end & keep
    buffer = store(state.replay, item) if keep is None else store(state.replay, item, keep)
    # Algorithm 2 draws from a key of its own, so turning it on leaves these draws as they
    # are. Its per-step work (B, the model, imagination) precedes this step's updates.
    k_mb, k_fictional = jax.random.split(jax.random.fold_in(k_update, 1))
    mb = alg2.observe(state.mb, k_mb, state.env_state, u, nxt, state.learner, state.hp,
                      t=t, episodes=episodes, env_steps=env_steps)
    if lock is None:
      ready = buffer.size >= cfg.warmup
    else:  # R's size, from the shared count: every step stores K (none dropped here)
      ready = jnp.minimum(env_steps + envs_.k, cfg.buffer_capacity) >= cfg.warmup
    learner_state = state.learner
    if learner.observe is not None:  # a dropped env's x_t is not observed
      learner_state = (learner.observe(learner_state, x) if keep is None
                       else learner.observe(learner_state, x, keep))
    if cfg.update_gate == "mask":  # no select over the learner state under vmap
      learner_state, m = updates(learner_state, buffer, k_update, state.hp, ready=ready)
    else:
      learner_state, m = jax.lax.cond(ready, updates, no_updates, learner_state, buffer,
                                      k_update, state.hp)
    learner_state, mb = alg2.fictional_updates(mb, k_fictional, learner_state, state.hp,
                                               episodes)
    ret = state.episode_return + nxt.reward
    before, state = state, state._replace(
        learner=learner_state, replay=buffer, env_state=nxt,
        noise=restart(end, noise),
        t=jnp.where(end, 0, t_next), episode_return=jnp.where(end, 0.0, ret),
        env_steps=state.env_steps + envs_.k,
        episodes=state.episodes + jnp.sum(end.astype(jnp.int32)),
        key=key, mb=mb)
    if keep is not None:  # a dropped env's step did not happen
      stays = lambda new, old: jax.tree.map(  # noqa: E731
          lambda a, b: jnp.where(keep.reshape(keep.shape + (1,) * (a.ndim - 1)), a, b),
          new, old)
      state = state._replace(
          env_state=stays(state.env_state, before.env_state),
          noise=stays(state.noise, before.noise), t=stays(state.t, before.t),
          episode_return=stays(state.episode_return, before.episode_return),
          env_steps=before.env_steps + jnp.sum(keep.astype(jnp.int32)))
    out = StepOut(metrics={**m, "updated": ready.astype(jnp.float32)}, end=end, ret=ret,
                  r=nxt.reward, k_reset=k_reset)
    return state, out

  def episode_end(state: TrainState, k_reset, end=None, episodes=None) -> TrainState:
    """Where an episode ends: Algorithm 2's end-of-episode work (every n-th episode the
    refit and iLQG step, the next episode's behaviour), and the env resets. end: [] (or
    [K]) bool, or None at the last step of fixed-length episodes, which all end there;
    episodes: the count after it, shared by a sweep's members (`Lockstep`), or None."""
    ended = jnp.ones((), bool) if end is None else end
    episodes = state.episodes if episodes is None else episodes
    mb = alg2.end_episode(state.mb, k_reset, ended, episodes, state.learner, state.hp)
    keys = envs_.keys(k_reset)
    if end is None:
      env_state = envs_.map(task.reset)(keys)
    else:  # under vmap (K > 1) the cond is a select: every env's reset is computed
      env_state = envs_.map(lambda e, k, s: jax.lax.cond(e, lambda: task.reset(k), lambda: s))(
          end, keys, state.env_state)
    return state._replace(env_state=env_state, mb=mb)

  return env_step, episode_end


def make_train_step(cfg: TrainConfig, task: envs.Task, env_step: Callable,
                    episode_end: Callable, alg2: ModelBased, by_episode: bool,
                    episode_limit: int = 0):
  """train_step(state) -> (state, metrics): a chunk of episodes_per_chunk * T vector steps
  (times num_envs env steps), scanned by episode (by_episode) or by step; with
  episode_limit N, the steps after the N-th episode's end leave the state as it is."""
  T = task.horizon

  def flat_step(state: TrainState, _):
    """One env step, and the episode's end where it ends (anywhere, on a task that
    terminates)."""
    state, out = env_step(state, None)
    return episode_end(state, out.k_reset, out.end), out

  def limited_step(state: TrainState, _):
    """flat_step while fewer than episode_limit episodes are done; after that nothing: no
    env step, update, store or count (the key too stays, so a longer limit later goes on
    as if none had been). Each member of a sweep stops on its own (under vmap the cond is
    a select); with K envs the vector step in which the N-th episode ends is the last
    (`make_env_step` drops the envs whose episodes end past it)."""
    def run(state):
      state, out = flat_step(state, None)
      return state, out._replace(live=jnp.ones((), bool))

    def idle(state):
      shapes = jax.eval_shape(run, state)[1]
      return state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return jax.lax.cond(state.episodes < episode_limit, run, idle, state)

  K = cfg.num_envs

  def episode(state: TrainState, done):
    """T steps of a fixed-length episode, then its end: the same computation as T
    `flat_step`s, but the refit (with the iLQG step) and the reset run once per episode,
    not inside every step. Under vmap a `lax.cond` becomes a select running both
    branches, so in the step they would run on every step for every member. done: the
    episodes completed before this one, shared by a sweep's members, or None."""
    if done is None:
      state, out = jax.lax.scan(env_step, state, None, length=T)
      return episode_end(state, out.k_reset[-1]), out
    t = jnp.arange(T, dtype=jnp.int32)
    lock = Lockstep(t=t, episodes=jnp.broadcast_to(done, (T,)), env_steps=done * T + t * K)
    state, out = jax.lax.scan(env_step, state, lock)
    return episode_end(state, out.k_reset[-1], episodes=done + K), out

  def train_step(state: TrainState, episodes=None):
    """Runs steps_per_chunk env steps (episodes_per_chunk * T vector steps); returns the new
    state and chunk metrics. episodes: [] int32, the episodes every member has done, where
    they step together (`Trainer.lockstep`); the result is the same without it."""
    if by_episode:  # every episode is T steps and a chunk is whole episodes
      done = None if episodes is None else (
          episodes + K * jnp.arange(cfg.episodes_per_chunk, dtype=jnp.int32))
      state, out = jax.lax.scan(episode, state, done, length=cfg.episodes_per_chunk)
      out = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)
    else:
      state, out = jax.lax.scan(limited_step if episode_limit else flat_step, state, None,
                                length=cfg.episodes_per_chunk * T)
    return state, {**chunk_metrics(state, out), **alg2.metrics(state.mb)}

  return train_step


def chunk_metrics(state: TrainState, out: StepOut) -> dict:
  """Means over a chunk's steps ([N] each in `out`, [N, K] with K envs): update metrics
  over the steps that updated, the return of the episodes that ended, the step reward over
  the steps that ran (out.live, where a run stops at its episode limit), the counters at
  its end."""
  m, end = out.metrics, out.end
  n_upd = jnp.maximum(jnp.sum(m["updated"]), 1.0)
  n_end = jnp.sum(end)
  metrics = {k: jnp.sum(v * m["updated"]) / n_upd for k, v in m.items() if k != "updated"}
  metrics.update(
      episodes_completed=n_end,
      train_return=jnp.where(n_end > 0, jnp.sum(out.ret * end) / jnp.maximum(n_end, 1),
                             jnp.nan),
      step_reward=jnp.mean(out.r) if out.live is None else _mean_where(out.r, out.live),
      updates=state.learner.updates.astype(jnp.float32),
      nonfinite=state.learner.nonfinite.astype(jnp.float32),
      env_steps=state.env_steps.astype(jnp.float32),
      episodes=state.episodes.astype(jnp.float32))
  return metrics


def _mean_where(x: jax.Array, live: jax.Array) -> jax.Array:
  """The mean of x [N] or [N, K] over the steps where live [N] holds (0 where none)."""
  w = jnp.broadcast_to(live.reshape(live.shape + (1,) * (x.ndim - 1)), x.shape)
  return jnp.sum(jnp.where(w, x, 0.0)) / jnp.maximum(jnp.sum(w), 1)


def make_evaluate(cfg: TrainConfig, task: envs.Task, learner: Learner,
                  sequential: bool | None = None):
  """(evaluate, record): test episodes under the deterministic mu(x); sequential: run
  evaluate's episodes one after another rather than vmapped (default: on CPU devices)."""
  T = task.horizon
  if sequential is None:
    sequential = jax.devices()[0].platform == "cpu"

  def over_episodes(f, keys):  # f per key [n, 2] -> its outputs stacked [n, ...]
    return jax.lax.map(f, keys) if sequential else jax.vmap(f)(keys)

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
      q = getattr(nxt.pipeline_state, "q", jnp.zeros((0,)))  # none in a pure-JAX user env
      return (nxt, alive * (1.0 - done), total), (q, alive, goal)
    (last, _, total), rows = jax.lax.scan(step, (task.reset(k), jnp.ones(()), jnp.zeros(())),
                                          None, length=T)
    if record:
      rows += (task.success(last) if task.success is not None else jnp.zeros((), bool),)
    return total, rows

  def evaluate(state: TrainState, key: jax.Array) -> jax.Array:
    """Returns of cfg.eval_episodes test episodes under the deterministic mu(x): [E].

    On a CPU the episodes run one after another (`lax.map`): vmapped MJX steps can be far
    slower there than unbatched ones (swimmer6's fluid model ~9x, which made its tests
    most of a run's time), while a few test episodes give a CPU no width to fill.
    Elsewhere they are vmapped. The same keys give the same returns either way."""
    return over_episodes(lambda k: test_episode(state, k, False)[0],
                         jax.random.split(key, cfg.eval_episodes))

  def record(state: TrainState, key: jax.Array, n: int):
    total, (q, running, goal, success) = over_episodes(
        lambda k: test_episode(state, k, True), jax.random.split(key, n))
    return dict(returns=total, q=q, running=running, goal=goal, success=success)

  return evaluate, record
