"""peg: a 3-link planar arm inserts the peg it ends in into a slot.

Links 0.12, 0.12 m and the peg 0.08 m (radius 0.01) on hinges about z, gear 0.1 N m; only
the peg collides. The slot opens upward (+y) at y = -0.01: two walls 0.03 m apart around
x = 0.16 and a floor, so the peg end sits at the hole bottom g = (0.16, -0.06) when fully
inserted, pointing down. dt = 0.02 (2 x 0.01 s), T = 100 (2 s).

x = [q (3), qd (3)] (dx 6); o = [cos q (3), sin q (3), qd (3), tip - g (2)] (11);
u in [-1, 1]^3.
Initial state: q = Q0 + U(-0.1, 0.1)^3, qd = 0, where Q0 holds the peg vertical with its end
at (0.16, 0.06), 7 cm above the slot. Reward (smooth in the tip distance):
    r = -sqrt(||tip(q') - g||^2 + eps) - 0.01 ||u||^2,   eps = 1e-4.
Success: ||tip - g|| < 0.01 (the end is inside the slot, below its opening).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf.envs.suite.base import TaskDef, dist, planar_chain
from jaxnaf.envs.suite.reacher3 import arm3_xml

LENGTHS = (0.12, 0.12, 0.08)
HOLE = (0.16, -0.06)  # g: the peg end's position when it rests on the slot's floor
ENTRANCE_Y = -0.01
START_TIP = (0.16, 0.06)


def ik(p, phi, lengths=LENGTHS, elbow: float = 1.0):
  """Joint angles [3] putting the tip at p [2] with the last link at world angle phi."""
  l1, l2, l3 = lengths
  w = jnp.asarray(p) - l3 * jnp.stack([jnp.cos(phi), jnp.sin(phi)])
  c2 = (jnp.sum(w**2) - l1**2 - l2**2) / (2 * l1 * l2)
  q2 = elbow * jnp.arccos(jnp.clip(c2, -1.0, 1.0))
  q1 = jnp.arctan2(w[1], w[0]) - jnp.arctan2(l2 * jnp.sin(q2), l1 + l2 * jnp.cos(q2))
  return jnp.stack([q1, q2, phi - q1 - q2])


@functools.cache
def q0() -> np.ndarray:
  """Q0 [3]: computed at the first reset's trace, not at import (every command imports the
  suite's names; the eager ops cost ~0.6 s)."""
  with jax.ensure_compile_time_eval():  # eager (op by op, as at import) inside the trace
    return np.asarray(ik(START_TIP, -np.pi / 2), np.float32)

_hx, _hy = HOLE
XML = arm3_xml("peg", LENGTHS, last_attrs='contype="1" conaffinity="1"', world=f"""
    <geom name="wall_left" type="capsule" size="0.005" contype="1" conaffinity="1"
          fromto="{_hx - 0.02} {_hy - 0.015} 0 {_hx - 0.02} {ENTRANCE_Y} 0"/>
    <geom name="wall_right" type="capsule" size="0.005" contype="1" conaffinity="1"
          fromto="{_hx + 0.02} {_hy - 0.015} 0 {_hx + 0.02} {ENTRANCE_Y} 0"/>
    <geom name="floor" type="capsule" size="0.005" contype="1" conaffinity="1"
          fromto="{_hx - 0.025} {_hy - 0.015} 0 {_hx + 0.025} {_hy - 0.015} 0"/>""")


def tip(x):
  return planar_chain(x[:3], LENGTHS)[-1]


def obs(x):
  q, qd = x[:3], x[3:6]
  return jnp.concatenate([jnp.cos(q), jnp.sin(q), qd, tip(x) - jnp.asarray(HOLE)])


def reward(x, u, x_next):
  return -dist(tip(x_next) - jnp.asarray(HOLE)) - 0.01 * jnp.sum(jnp.square(u))


def init(key):
  q = jnp.asarray(q0()) + jax.random.uniform(key, (3,), minval=-0.1, maxval=0.1)
  return q, jnp.zeros(3), jnp.zeros((0,))


TASK = TaskDef(xml=XML, n_frames=2, horizon=100, init=init, obs=obs, reward=reward)
