"""cartpole_swingup: swing a hanging pole up and balance it over the rail's centre.

Cart on a rail of finite length (slide x limited to |x| <= RAIL = 1.8, dm_control's; the
limit is a soft constraint, so the cart stops there without a contact), gear 10 N; pole of
length L = 1 on a hinge (theta = 0 upright, pi hanging). dt = 0.02 (2 x 0.01 s), T = 250
(5 s).

x = [cart x, theta, xd, thetad] (dx 4); o = [cart x, cos theta, sin theta, xd, thetad] (5);
u in [-1, 1] (du 1).
Initial state: theta = pi + N(0, 0.1^2), cart x, xd, thetad ~ N(0, 0.01^2) (dm_control's
swing-up start with more angle noise).
Reward, with the pole tip p = (x + L sin theta, L cos theta) and the upright tip p* = (0, L):
    r = -sqrt(||p' - p*||^2 + eps) - 0.01 ||u||^2,   eps = 1e-4
(hanging at rest: about -2; upright and centred: about -0.01). Success: cos theta > 0.95
and |x| < 0.5 over the last 50 steps.
"""

import jax
import jax.numpy as jnp

from jaxnaf.envs.suite.base import TaskDef, dist

L = 1.0
RAIL = 1.8  # |cart x| limit

XML = f"""
<mujoco model="cartpole">
  <option timestep="0.01"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" axis="1 0 0" damping="5e-4" limited="true"
             range="{-RAIL} {RAIL}" solreflimit="0.08 1"/>
      <geom name="cart" type="box" size="0.2 0.15 0.1" mass="1"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="2e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.045" mass="0.1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="slide" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


def tip(x):
  """Pole tip (x, z) relative to the rail at height 1: [2]."""
  return jnp.stack([x[0] + L * jnp.sin(x[1]), L * jnp.cos(x[1])])


def init(key):
  k_q, k_qd = jax.random.split(key)
  q = jnp.array([0.0, jnp.pi]) + jnp.array([0.01, 0.1]) * jax.random.normal(k_q, (2,))
  return q, 0.01 * jax.random.normal(k_qd, (2,)), jnp.zeros((0,))


def obs(x):
  return jnp.stack([x[0], jnp.cos(x[1]), jnp.sin(x[1]), x[2], x[3]])


def reward(x, u, x_next):
  return -dist(tip(x_next) - jnp.array([0.0, L])) - 0.01 * jnp.sum(jnp.square(u))


TASK = TaskDef(xml=XML, n_frames=2, horizon=250, init=init, obs=obs, reward=reward)
