"""What a suite task is (`TaskDef`) and the geometry its rewards share; `env.py` runs it.

A task is an MJCF plus pure functions of the state vector x = [q, qd, c], where c holds
the episode's constants (a random target; empty where the task has none). The env computes
its observation and reward from x with the very functions the `ModelSpec` carries, so the
model-based learner's o(x) and r(x, u, x') are the env's by construction; `c` lives in
`State.info["c"]` and never changes within an episode. No suite task terminates early.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True, eq=False)
class TaskDef:
  xml: str  # MJCF; actuators ctrlrange -1..1, scale in gear
  n_frames: int  # physics steps per env step (dt = n_frames * timestep)
  horizon: int  # T
  init: Callable  # key -> (q [nq], qd [nqd], c [nc]): the initial-state distribution
  obs: Callable  # x [dx] -> o [do]
  reward: Callable  # (x [dx], u [du], x_next [dx]) -> r []
  nc: int = 0  # size of the episode constants c
  fixed_start: bool = False  # init ignores its key
  target: Callable | None = None  # x [dx] -> [3] world position of the goal (rendering)
  success: Callable | None = None  # x_T [dx] -> bool: the task's own success test at T


def in_plane(xy, plane: str = "xy"):
  """A planar task's 2-D point as a 3-D world position (plane: the one it moves in)."""
  a, b = xy[0], xy[1]
  zero = jnp.zeros((), jnp.result_type(a))
  return jnp.stack([a, b, zero] if plane == "xy" else [a, zero, b])


def dist(d, eps: float = 1e-4):
  """sqrt(||d||^2 + eps): the distance, smoothed at 0 (eps = (1 cm)^2 by default)."""
  return jnp.sqrt(jnp.sum(jnp.square(d)) + eps)


def planar_chain(q, lengths):
  """Joint positions of a planar chain from the origin: [n+1, 2] (last row: the tip).

  q [n] relative hinge angles about z; link i lies along its body's x axis.
  """
  phi = jnp.cumsum(q)
  steps = jnp.asarray(lengths)[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
  return jnp.concatenate([jnp.zeros((1, 2), q.dtype), jnp.cumsum(steps, 0)], 0)


def uniform(key, shape, scale):
  """U(-scale, scale)."""
  return jax.random.uniform(key, shape, minval=-scale, maxval=scale)
