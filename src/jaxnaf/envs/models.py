"""What model-based training needs of a task: a state vector x and a known reward.

The paper fits its models on a physics state (joint positions and velocities, plus what
the reward needs) and assumes the reward r(x, u, x') is given. A `ModelSpec` gives

    state(env_state) -> x [dx]        the vector the dynamics are fitted on
    obs(x) -> o [obs_size]            the policy's observation, exactly the env's
    reward(x, u, x_next) -> r         exactly the env's reward (u in env units)
    terminal(x_next) -> {0., 1.}      exactly the env's `done` (0 where it never ends)
    simulate(x, u) -> x_next          the simulator restarted from x (the 'true' model)

x = [q, qd, features]: `features` are the kinematic quantities the observation or reward
read from the simulator, taken as Brax computes them. Brax's MJX pipeline reports body
poses from the *last substep's* kinematics (before its integration), so they are not a
function of (q, qd) at the step boundary; carrying them in x keeps `obs` and `reward` exact
(GPS-style states also carry end-effector points).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True, eq=False)
class ModelSpec:
  state_size: int  # dx
  state: Callable  # brax State -> x [dx]
  obs: Callable  # x [dx] -> obs [obs_size]
  reward: Callable  # (x [dx], u [du] env units, x_next [dx]) -> r []
  terminal: Callable  # x_next [dx] -> [] 1.0 where the env's `done` fires
  simulate: Callable  # (x [dx], u [du] env units) -> x_next [dx]


def _never(x):
  return jnp.zeros((), x.dtype)


def _tip(ps, body: int, offset):
  """Position of a point fixed in `body` (Brax's Transform composition, as the env does)."""
  from brax import base

  return ps.x.take(body).do(base.Transform.create(pos=jnp.asarray(offset))).pos


def _forward_reward(env, i: int):
  """Forward velocity of state coordinate i minus the control cost (cheetah, swimmer)."""
  def reward(x, u, x_next):
    x_velocity = (x_next[i] - x[i]) / env.dt
    return (env._forward_reward_weight * x_velocity
            - env._ctrl_cost_weight * jnp.sum(jnp.square(u)))
  return reward


def _reacher(env):
  from brax import math

  nq = env.sys.q_size()  # 4: two arm joints, target x, y

  def features(ps):
    o = env._get_obs(ps)
    return o[6:11]  # tip velocity (x, y) and tip - target (x, y, z)

  def obs(x):
    q = x[:nq]
    return jnp.concatenate([jnp.cos(q[:2]), jnp.sin(q[:2]), q[2:], x[2 * nq:]])

  def reward(x, u, x_next):
    return -math.safe_norm(x_next[2 * nq + 2:2 * nq + 5]) - jnp.sum(jnp.square(u))

  return features, 5, obs, reward, _never


def _inverted_pendulum(env):
  def obs(x):
    return x

  def reward(x, u, x_next):
    return jnp.ones((), x.dtype)

  def terminal(x_next):
    return jnp.where(jnp.abs(x_next[1]) > 0.2, 1.0, 0.0).astype(x_next.dtype)

  return None, 0, obs, reward, terminal


def _inverted_double_pendulum(env):
  nq = env.sys.q_size()  # 3: cart, two hinges

  def features(ps):
    tip = _tip(ps, 2, [0.0, 0.0, 0.6])
    return jnp.stack([tip[0], tip[2]])

  def obs(x):
    q, qd = x[:nq], x[nq:2 * nq]
    return jnp.concatenate([q[:1], jnp.sin(q[1:]), jnp.cos(q[1:]), jnp.clip(qd, -10, 10)])

  def terminal(x_next):
    return jnp.where(x_next[2 * nq + 1] <= 1, 1.0, 0.0).astype(x_next.dtype)

  def reward(x, u, x_next):
    tx, ty = x_next[2 * nq], x_next[2 * nq + 1]
    v1, v2 = x_next[nq + 1], x_next[nq + 2]
    dist_penalty = 0.01 * tx**2 + (ty - 2) ** 2
    vel_penalty = 1e-3 * v1**2 + 5e-3 * v2**2
    return (1 - terminal(x_next)) * 10 - dist_penalty - vel_penalty

  return features, 2, obs, reward, terminal


def _halfcheetah(env):
  nq = env.sys.q_size()

  def features(ps):
    return ps.x.pos[0, :1]  # torso x, as the env's forward-velocity term reads it

  def obs(x):
    q, qd = x[:nq], x[nq:2 * nq]
    if env._exclude_current_positions_from_observation:
      q = q[1:]
    return jnp.concatenate([q, qd])

  return features, 1, obs, _forward_reward(env, 2 * nq), _never


def _hopper(env):
  nq = env.sys.q_size()

  def features(ps):
    return jnp.stack([ps.x.pos[0, 0], ps.x.pos[0, 2]])  # torso x and z

  def obs(x):
    q, qd = x[:nq], x[nq:2 * nq]
    q = q.at[1].set(x[2 * nq + 1])
    if env._exclude_current_positions_from_observation:
      q = q[1:]
    return jnp.concatenate([q, jnp.clip(qd, -10, 10)])

  def healthy(x):
    q, qd = x[:nq], x[nq:2 * nq]
    z, angle = x[2 * nq + 1], q[2]
    state_vec = jnp.concatenate([q[2:], qd])
    (min_state, max_state), (min_z, max_z) = env._healthy_state_range, env._healthy_z_range
    min_angle, max_angle = env._healthy_angle_range
    ok = jnp.all((min_state < state_vec) & (state_vec < max_state))
    ok &= (min_z < z) & (z < max_z)
    return ok & (min_angle < angle) & (angle < max_angle)

  def reward(x, u, x_next):
    x_velocity = (x_next[2 * nq] - x[2 * nq]) / env.dt
    healthy_reward = (env._healthy_reward if env._terminate_when_unhealthy
                      else env._healthy_reward * healthy(x_next))
    return (env._forward_reward_weight * x_velocity + healthy_reward
            - env._ctrl_cost_weight * jnp.sum(jnp.square(u)))

  def terminal(x_next):
    if not env._terminate_when_unhealthy:
      return _never(x_next)
    return 1.0 - healthy(x_next).astype(x_next.dtype)

  return features, 2, obs, reward, terminal


def _swimmer(env):
  nq = env.sys.q_size()

  def obs(x):
    q, qd = x[:nq], x[nq:2 * nq]
    if env._exclude_current_positions_from_observation:
      q = q[2:]
    return jnp.concatenate([q, qd])

  return None, 0, obs, _forward_reward(env, 0), _never


SPECS = {
    "reacher": _reacher,
    "reacher_single": _reacher,
    "inverted_pendulum": _inverted_pendulum,
    "inverted_double_pendulum": _inverted_double_pendulum,
    "halfcheetah": _halfcheetah,
    "hopper": _hopper,
    "swimmer": _swimmer,
}


def make_spec(name: str, env, template=None) -> ModelSpec | None:
  """The task's `ModelSpec`, or None where model-based training is not supported.

  template: `jax.eval_shape(env.reset, key)` if the caller has it (tracing an MJX reset
  takes seconds)."""
  if name not in SPECS:
    return None
  features, n_features, obs, reward, terminal = SPECS[name](env)
  return pipeline_spec(env, obs, reward, terminal, features, n_features, template)


def pipeline_spec(env, obs: Callable, reward: Callable, terminal: Callable | None = None,
                  features: Callable | None = None, n_features: int = 0,
                  template=None) -> ModelSpec:
  """The `ModelSpec` of a Brax pipeline env (MJX, generalized, ...: `pipeline_init(q, qd)`
  and `sys`) on x = [q, qd, features(pipeline_state)], its simulator restarted from x as
  the 'true' model. A user env's way to --model fitted|true|nn.

  obs(x) -> [obs_size] and reward(x, u (env units), x_next) -> [] must equal the env's;
  terminal(x_next) -> [] 1.0 where its `done` fires (None: never); features(ps) -> [n_features]
  what obs or reward read from the simulator beyond (q, qd) (None: nothing)."""
  nq, nqd = env.sys.q_size(), env.sys.qd_size()

  def state_of_pipeline(ps):
    parts = [ps.q, ps.qd] + ([features(ps)] if features is not None else [])
    return jnp.concatenate(parts)

  if template is None:
    template = jax.eval_shape(env.reset, jax.random.PRNGKey(0))

  def simulate(x, u):
    """Restarts the simulator at (q, qd) = x and takes one env step with u (env units)."""
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)
    ps = env.pipeline_init(x[:nq], x[nq:nq + nqd])
    restored = zeros.replace(pipeline_state=ps)
    return state_of_pipeline(env.step(restored, u).pipeline_state)

  return ModelSpec(
      state_size=nq + nqd + n_features,
      state=lambda s: state_of_pipeline(s.pipeline_state),
      obs=obs, reward=reward, terminal=_never if terminal is None else terminal,
      simulate=simulate)
