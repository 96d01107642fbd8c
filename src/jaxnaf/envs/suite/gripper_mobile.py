"""gripper_mobile: the planar gripper on a mobile base carries a block to a target out of
the hand's own reach.

`gripper`'s hand, fingers and block (`gripper.py`), the hand's slides mounted on a base
that slides along x on the floor instead of on the world (|x| <= 1, gear {gear_base} N,
damping {damping_base} N s/m: at most ~{v_base} m/s; it collides with nothing). Relative to
the base the hand reaches only |x_rel| <= {reach} (z as in gripper: 0.03 <= z <= 0.4), and
the target g = {target} for the block's centre lies ~{carry} m along the floor from the
block's start: the base has to carry the hand, and the block with it.
dt = 0.02 (2 x 0.01 s), T = 200 (4 s).

x = [q (8): base x, hand x (relative to the base), hand z, left finger, right finger,
     block x, block z, block angle; qd (8)] (dx 16);
o = [base x, hand x, hand z, fingers (2), block x, z, cos angle, sin angle, qd (8),
     block - grasp point (2), target - block (2)] (21), the grasp point 5.5 cm below the
     hand, between the fingertips; u = [base x, hand x, hand z, left finger, right finger]
     in [-1, 1]^5.
Initial state: block at rest on the floor at x ~ U(-0.05, 0.05); base at x ~ U(-0.1, 0.1),
hand at (U(-0.1, 0.1), 0.15) relative to it, fingers open, all at rest. Reward (gripper's):
    r = -sqrt(||b' - g||^2 + eps) - 0.1 sqrt(||grasp' - b'||^2 + eps) - 0.01 ||u||^2,
with eps = 1e-4. Success: the block's centre ends within SUCCESS = 0.01 m of g.
"""

import jax
import jax.numpy as jnp

from jaxnaf.envs.suite.base import TaskDef, in_plane
from jaxnaf.envs.suite.gripper import GRASP, HALF, HAND_Z0, carry_obs, carry_reward, gripper_xml

TARGET = (0.5, 0.1)  # 8 cm above the block's rest height, ~0.5 m along the floor
REACH = 0.15  # |hand x - base x|
GEAR_BASE, DAMPING_BASE = 5.0, 10.0
SUCCESS = 0.01
__doc__ = (__doc__.replace("{gear_base}", str(GEAR_BASE))
           .replace("{damping_base}", str(DAMPING_BASE))
           .replace("{v_base}", str(GEAR_BASE / DAMPING_BASE))
           .replace("{reach}", str(REACH)).replace("{target}", str(TARGET))
           .replace("{carry}", str(TARGET[0])))

# The base's geom only gives it mass (it collides with nothing); it sits beside the plane.
XML = gripper_xml("gripper_mobile", REACH, base=f"""<body name="base" pos="0 0 0">
      <joint name="base_x" type="slide" axis="1 0 0" damping="{DAMPING_BASE}" limited="true"
             range="-1 1"/>
      <geom name="base" type="box" pos="0 0.1 0.02" size="0.08 0.04 0.02" mass="0.5"/>""",
                  base_motor=f"""
    <motor joint="base_x" gear="{GEAR_BASE}" ctrllimited="true" ctrlrange="-1 1"/>""")


def hand(x):
  """The hand in the world: [2] (x, z)."""
  return jnp.stack([x[0] + x[1], x[2]])


def grasp(x):
  """The point between the fingertips: [2] (x, z)."""
  return hand(x) - jnp.array([0.0, GRASP])


def obs(x):
  return carry_obs(x[:8], x[8:16], grasp(x), TARGET)


def reward(x, u, x_next):
  return carry_reward(x_next[5:7], grasp(x_next), u, TARGET)


def init(key):
  k_b, k_base, k_h = jax.random.split(key, 3)
  bx = jax.random.uniform(k_b, (), minval=-0.05, maxval=0.05)
  base = jax.random.uniform(k_base, (), minval=-0.1, maxval=0.1)
  hx = jax.random.uniform(k_h, (), minval=-0.1, maxval=0.1)
  q = jnp.stack([base, hx, HAND_Z0, 0.0, 0.0, bx, HALF, 0.0])
  return q, jnp.zeros(8), jnp.zeros((0,))


TASK = TaskDef(xml=XML, n_frames=2, horizon=200, init=init, obs=obs, reward=reward,
               target=lambda x: in_plane(jnp.asarray(TARGET, x.dtype), "xz"),
               success=lambda x: jnp.linalg.norm(x[5:7] - jnp.asarray(TARGET)) < SUCCESS)
