"""canada2d: a 2-link planar arm holding a stick hits a puck to a random target.

The arm (links 0.2 m on hinges about z, gear {gear} N m) lies above the table; only the
stick it holds, a capsule (radius 0.01) continuing its second link for another 0.1 m,
reaches down to the puck, a disc of radius 0.03 (a sphere in the arm's plane) on two
damped slide joints (mass 0.05 kg, damping 0.15 N s/m: it glides ~0.3 s after a hit).
dt = 0.02 (2 x 0.01 s), T = 150 (3 s).

x = [q (4): arm (2), puck (2); qd (4); target (2)] (dx 10);
o = [cos q_arm (2), sin q_arm (2), qd_arm (2), puck (2), puck velocity (2), target (2),
     puck - stick tip (2), target - puck (2)] (16); u in [-1, 1]^2.
Initial state: puck P0 = (0.27, 0) + U(-0.05, 0.05)^2 at rest; target g = P0 + r (cos a,
sin a), r ~ U(0.1, 0.15), a ~ U(-pi, pi); arm nearly straight, reaching out on the puck's
side, q_arm ~ (U(-pi/2, pi/2), U(-0.3, 0.3)), at rest (its stick then lies farther from
the base than any point of the puck: no contact at the start). Reward (smooth in the
puck's distance to the target):
    r = -sqrt(||puck' - g||^2 + eps) - 0.01 ||u||^2,   eps = 1e-4.
Success: the puck ends within SUCCESS = 0.05 m of g (it starts 0.1 m or more away).
"""

import jax
import jax.numpy as jnp

from jaxnaf.envs.suite.base import TaskDef, dist, in_plane, planar_chain

LINKS = (0.2, 0.2)  # the arm's links
STICK = 0.1  # the stick's length beyond the second link
PUCK_R, STICK_R = 0.03, 0.01
GEAR = 0.1
SUCCESS = 0.05  # puck-target distance at T
__doc__ = __doc__.replace("{gear}", str(GEAR))

XML = f"""
<mujoco model="canada2d">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.01" armature="0.002"/>
    <geom contype="0" conaffinity="0" density="1000"/>
    <motor gear="{GEAR}" ctrllimited="true" ctrlrange="-1 1"/>
  </default>
  <worldbody>
    <body name="link0">
      <joint name="j0"/>
      <geom type="capsule" fromto="0 0 0 {LINKS[0]} 0 0" size="0.01"/>
      <body name="link1" pos="{LINKS[0]} 0 0">
        <joint name="j1"/>
        <geom type="capsule" fromto="0 0 0 {LINKS[1]} 0 0" size="0.01"/>
        <geom name="stick" type="capsule" fromto="{LINKS[1]} 0 0 {LINKS[1] + STICK} 0 0"
              size="{STICK_R}" contype="1" conaffinity="1" friction="0.1"/>
        <site name="tip" pos="{LINKS[1] + STICK} 0 0" size="0.005"/>
      </body>
    </body>
    <body name="puck">
      <joint name="puck_x" type="slide" axis="1 0 0" damping="0.15" armature="0"/>
      <joint name="puck_y" type="slide" axis="0 1 0" damping="0.15" armature="0"/>
      <geom name="puck" type="sphere" size="{PUCK_R}" mass="0.05" contype="1" conaffinity="1"
            friction="0.1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j0"/>
    <motor joint="j1"/>
  </actuator>
</mujoco>
"""


def tip(x):
  """The stick's end: [2]."""
  return planar_chain(x[:2], (LINKS[0], LINKS[1] + STICK))[-1]


def obs(x):
  q, qd, g = x[:4], x[4:8], x[8:10]
  puck = q[2:]
  return jnp.concatenate([jnp.cos(q[:2]), jnp.sin(q[:2]), qd[:2], puck, qd[2:], g,
                          puck - tip(x), g - puck])


def reward(x, u, x_next):
  return -dist(x_next[2:4] - x_next[8:10]) - 0.01 * jnp.sum(jnp.square(u))


def init(key):
  k_p, k_r, k_a, k_q0, k_q1 = jax.random.split(key, 5)
  puck = jnp.array([0.27, 0.0]) + jax.random.uniform(k_p, (2,), minval=-0.05, maxval=0.05)
  r = jax.random.uniform(k_r, (), minval=0.1, maxval=0.15)
  a = jax.random.uniform(k_a, (), minval=-jnp.pi, maxval=jnp.pi)
  arm = jnp.stack([jax.random.uniform(k_q0, (), minval=-jnp.pi / 2, maxval=jnp.pi / 2),
                   jax.random.uniform(k_q1, (), minval=-0.3, maxval=0.3)])
  return (jnp.concatenate([arm, puck]), jnp.zeros(4),
          puck + r * jnp.stack([jnp.cos(a), jnp.sin(a)]))


TASK = TaskDef(xml=XML, n_frames=2, horizon=150, init=init, obs=obs, reward=reward, nc=2,
               target=lambda x: in_plane(x[8:10]),
               success=lambda x: jnp.linalg.norm(x[2:4] - x[8:10]) < SUCCESS)
