"""`lqr`: a linear-quadratic task in pure JAX, whose optimal policy and return are known.

A unit point mass in the plane, pushed by a bounded force (a double integrator, exact
zero-order-hold discretisation at dt): x = [p (2), v (2)], u in [-1, 1]^2,

    x' = A x + B u,    A = [[I, dt I], [0, I]],    B = GAIN * [[dt^2 / 2 I], [dt I]],
    r(x, u, x') = -(x'^T Q x' + u^T R u),    Q = diag(1, 1, 0.1, 0.1),    R = I,

from p0 ~ U[-1, 1]^2 at rest, T = 50 steps (2.5 s), never ending early. The finite-horizon
Riccati recursion (`riccati`) gives the optimal time-varying gains u_t = -K_t x_t and the
optimal return -x0^T P_0 x0; at these constants the optimal controls stay inside the force
bounds from every start (|u| <= 0.88 at the corners), so the bounds never bind and that is
the task's exact optimum (tests/test_envs.py). It is the setting NAF's quadratic advantage
and the time-varying linear models describe exactly: a known answer for a learner, and a
task that compiles in seconds (no physics engine). It renders as a sphere on two slide
joints (`MJCF`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

NAME = "lqr"
DT = 0.05
GAIN = 10.0  # m/s^2 at |u| = 1
HORIZON = 50
Q_DIAG = (1.0, 1.0, 0.1, 0.1)
R_DIAG = (1.0, 1.0)
BACKEND = "jax"



@struct.dataclass
class State:
  """brax's env `State`, field for field (what the trainer reads: obs, reward, done, info),
  defined here so that a pure-JAX task starts without importing brax and MJX (~2 s)."""
  pipeline_state: Any
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict = struct.field(default_factory=dict)
  info: dict = struct.field(default_factory=dict)


MJCF = """
<mujoco model="lqr">
  <option timestep="0.05"/>
  <statistic center="0 0 0" extent="0.8"/>
  <worldbody>
    <light pos="0 0 3"/>
    <geom type="plane" size="1.2 1.2 0.1" rgba=".8 .85 .9 1"/>
    <body name="mass" pos="0 0 0.05">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom type="sphere" size="0.06" rgba=".2 .4 .8 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def matrices() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """(A [4, 4], B [4, 2], Q [4, 4], R [2, 2]) in float64."""
  eye, zero = np.eye(2), np.zeros((2, 2))
  a = np.block([[eye, DT * eye], [zero, eye]])
  b = GAIN * np.vstack([0.5 * DT * DT * eye, DT * eye])
  return a, b, np.diag(Q_DIAG), np.diag(R_DIAG)


def riccati(horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
  """The finite-horizon optimum in float64: gains K [T, 2, 4] (u_t = -K_t x_t) and P_0
  [4, 4] (optimal return from x0: -x0^T P_0 x0). The cost is paid on x' and u, so with
  V_{t+1}(x) = -x^T P_{t+1} x and S = Q + P_{t+1}: K_t = (R + B^T S B)^-1 B^T S A and
  P_t = A^T S (A - B K_t), from P_T = 0."""
  a, b, q, r = matrices()
  p, gains = np.zeros((4, 4)), []
  for _ in range(horizon):
    s = q + p
    k = np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a)
    p = a.T @ s @ (a - b @ k)
    gains.append(k)
  return np.stack(gains[::-1]), p


@struct.dataclass
class PointMass:
  """The physics state: q = p [2] (the slide joints: what rendering replays), qd = v [2]."""
  q: jax.Array
  qd: jax.Array


def simulate(x, u):
  """x [4], u [2] (clipped to the force bounds, as an actuator is) -> x' [4]."""
  a, b, _, _ = (jnp.asarray(m, jnp.result_type(x)) for m in matrices())
  return a @ x + b @ jnp.clip(u, -1.0, 1.0)


def reward(x, u, x_next):
  del x
  q, r = jnp.asarray(Q_DIAG, x_next.dtype), jnp.asarray(R_DIAG, x_next.dtype)
  u = jnp.clip(u, -1.0, 1.0)
  return -(jnp.sum(q * x_next * x_next) + jnp.sum(r * u * u))


def state(s: State):
  """x [4] = [p, v] of a State."""
  return jnp.concatenate([s.pipeline_state.q, s.pipeline_state.qd])


def _state_of(x, rew, info) -> State:
  zero = jnp.zeros((), x.dtype)
  return State(PointMass(x[:2], x[2:]), x, rew, zero, {}, info)


def reset(key) -> State:
  p0 = jax.random.uniform(key, (2,), jnp.float32, -1.0, 1.0)
  x0 = jnp.concatenate([p0, jnp.zeros((2,), jnp.float32)])
  return _state_of(x0, jnp.zeros((), jnp.float32), {})


def step(s: State, u) -> State:
  x = state(s)
  x_next = simulate(x, u)
  return _state_of(x_next, reward(x, u, x_next), s.info)


def make(horizon: int = 0):
  """The `Task` (envs.make("lqr") builds it; `horizon` 0 keeps T = 50)."""
  import mujoco

  from jaxnaf.envs import Task
  from jaxnaf.envs.models import ModelSpec

  spec = ModelSpec(state_size=4, state=state, obs=lambda x: x, reward=reward,
                   terminal=lambda x: jnp.zeros((), x.dtype), simulate=simulate)
  ones = np.ones(2, np.float32)
  return Task(name=NAME, backend=BACKEND, horizon=horizon or HORIZON, obs_size=4,
              action_size=2, action_low=-ones, action_high=ones, terminates=False, dt=DT,
              reset=jax.jit(reset), step=jax.jit(step), model=spec,
              mj_model=mujoco.MjModel.from_xml_string(MJCF),
              target=lambda s: jnp.zeros((3,), jnp.float32))
