"""gripper / gripper_single: a planar two-finger gripper picks a block off the floor and holds
it at a target.

In the x-z plane under gravity: a hand on two slide joints (x, z; gear {gear_hand} N, damped,
gravity-compensated, |x| <= 0.3, 0.03 <= z <= 0.4) carries two capsule fingers (radius
0.01, 6 cm long, tips 7 cm below the hand) on slide joints that close inward from 4.5 cm
either side of the hand's axis (0 <= q <= 0.04, gear {gear_finger} N each). The block, a
4 cm cube of 0.05 kg with friction 1, moves in the plane (slide x, slide z, hinge about y)
and rests on the floor; only block-floor and block-finger (and finger-finger) contacts
exist. dt = 0.02 (2 x 0.01 s), T = 150 (3 s).

x = [q (7): hand x, hand z, left finger, right finger, block x, block z, block angle;
     qd (7)] (dx 14);
o = [hand x, z, fingers (2), block x, z, cos angle, sin angle, qd (7), block - grasp
     point (2), target - block (2)] (19), the grasp point 5.5 cm below the hand, between
     the fingertips; u = [hand x, hand z, left finger, right finger] in [-1, 1]^4.
Initial state: block at rest on the floor at x ~ U(-0.05, 0.05); hand at (U(-0.1, 0.1),
0.15), fingers open, all at rest. Fixed target g = {target} for the block's centre (8 cm
above its rest height). Reward:
    r = -sqrt(||b' - g||^2 + eps) - 0.1 sqrt(||grasp' - b'||^2 + eps) - 0.01 ||u||^2,
with eps = 1e-4. Success: the block's centre ends within SUCCESS = 0.01 m of g.
gripper_single (the model-based, single-target setting of the paper's Figure 2c): the same
task from one fixed initial state, block at x = 0 and hand above it (x = 0, 15 cm up).
"""

import jax
import jax.numpy as jnp

from jaxnaf.envs.suite.base import TaskDef, dist, in_plane

HALF = 0.02  # the block's half size
TARGET = (0.15, 0.1)
GRASP = 0.055  # grasp point below the hand
GEAR_HAND, GEAR_FINGER = 5.0, 1.0
SUCCESS = 0.01
HAND_Z0 = 0.15
__doc__ = (__doc__.replace("{gear_hand}", str(GEAR_HAND))
           .replace("{gear_finger}", str(GEAR_FINGER)).replace("{target}", str(TARGET)))


def gripper_xml(model: str, x_range: float, base: str = "", base_motor: str = "") -> str:
  """The gripper's MJCF, the hand's x slide within |x| <= x_range. `base` (a body's
  opening tag with its joint and geoms) carries the hand where given; `base_motor` drives
  it, as the first actuator."""
  hand = f"""<body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" damping="5" limited="true"
             range="{-x_range} {x_range}"/>
      <joint name="hand_z" type="slide" axis="0 0 1" damping="5" limited="true"
             range="0.03 0.4"/>
      <geom name="palm" type="box" size="0.06 0.01 0.005" mass="0.1"/>
      <body name="left" pos="-0.045 0 0" gravcomp="1">
        <joint name="left" type="slide" axis="1 0 0" damping="0.5" limited="true"
               range="0 0.04"/>
        <geom name="left" type="capsule" fromto="0 0 -0.01 0 0 -0.07" size="0.01" mass="0.02"
              contype="2" conaffinity="2"/>
      </body>
      <body name="right" pos="0.045 0 0" gravcomp="1">
        <joint name="right" type="slide" axis="-1 0 0" damping="0.5" limited="true"
               range="0 0.04"/>
        <geom name="right" type="capsule" fromto="0 0 -0.01 0 0 -0.07" size="0.01" mass="0.02"
              contype="2" conaffinity="2"/>
      </body>
    </body>"""
  if base:
    hand = f"{base}\n      " + hand.replace("\n", "\n  ") + "\n    </body>"
  return f"""
<mujoco model="{model}">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" contype="1" conaffinity="1"/>
    {hand}
    <body name="block">
      <joint name="block_x" type="slide" axis="1 0 0"/>
      <joint name="block_z" type="slide" axis="0 0 1"/>
      <joint name="block_angle" type="hinge" axis="0 1 0"/>
      <geom name="block" type="box" size="{HALF} {HALF} {HALF}" mass="0.05" contype="3"
            conaffinity="3"/>
    </body>
  </worldbody>
  <actuator>{base_motor}
    <motor joint="hand_x" gear="{GEAR_HAND}" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="hand_z" gear="{GEAR_HAND}" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="left" gear="{GEAR_FINGER}" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="right" gear="{GEAR_FINGER}" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


XML = gripper_xml("gripper", 0.3)


def grasp(x):
  """The point between the fingertips: [2] (x, z)."""
  return jnp.stack([x[0], x[1] - GRASP])


def carry_obs(q, qd, grasp_point, target):
  """[q but the block angle, cos/sin angle, qd, block - grasp point, target - block]; the
  block (x, z, angle) is q's last three entries."""
  b = q[-3:-1]
  return jnp.concatenate([q[:-1], jnp.stack([jnp.cos(q[-1]), jnp.sin(q[-1])]), qd,
                          b - grasp_point, jnp.asarray(target) - b])


def carry_reward(b, grasp_point, u, target):
  """The grippers' reward from the block b' and grasp point after the step."""
  return (-dist(b - jnp.asarray(target)) - 0.1 * dist(grasp_point - b)
          - 0.01 * jnp.sum(jnp.square(u)))


def obs(x):
  return carry_obs(x[:7], x[7:14], grasp(x), TARGET)


def reward(x, u, x_next):
  return carry_reward(x_next[4:6], grasp(x_next), u, TARGET)


def init(key):
  k_b, k_h = jax.random.split(key)
  bx = jax.random.uniform(k_b, (), minval=-0.05, maxval=0.05)
  hx = jax.random.uniform(k_h, (), minval=-0.1, maxval=0.1)
  q = jnp.stack([hx, HAND_Z0, 0.0, 0.0, bx, HALF, 0.0])
  return q, jnp.zeros(7), jnp.zeros((0,))


def init_single(key):
  del key
  return jnp.asarray([0.0, HAND_Z0, 0.0, 0.0, 0.0, HALF, 0.0]), jnp.zeros(7), jnp.zeros((0,))


_COMMON = dict(xml=XML, n_frames=2, horizon=150, obs=obs, reward=reward,
               target=lambda x: in_plane(jnp.asarray(TARGET, x.dtype), "xz"),
               success=lambda x: jnp.linalg.norm(x[4:6] - jnp.asarray(TARGET)) < SUCCESS)
TASK = TaskDef(init=init, **_COMMON)
TASK_SINGLE = TaskDef(init=init_single, fixed_start=True, **_COMMON)
