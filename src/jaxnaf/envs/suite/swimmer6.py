"""swimmer6: a 7-link, 6-joint planar swimmer in a viscous fluid swims its nose to a target.

Links 0.1 m long, flat plates (0.1 x 0.01 x 0.04 m) whose lateral drag exceeds their axial
drag tenfold, in MuJoCo's inertia-box fluid model (density 1000, viscosity 0.1; MJX
implements it). The head carries the nose at its body origin (planar root: slide x, slide
y, hinge theta); the other links trail behind. dt = 0.02 (4 x 0.005 s), T = 500 (10 s).

x = [q (9): nose x, y, theta, 6 joints; qd (9)] (dx 18);
o = [cos theta, sin theta, joints (6), qd (9), R(theta)^T (g - nose) (2)] (19);
u in [-1, 1]^6 (gear {gear} N m).
Initial state: nose at the origin, theta ~ U(-0.1, 0.1), joints ~ U(-0.1, 0.1), qd = 0;
fixed target g = (0.6, 0). Reward:
    r = -sqrt(||nose' - g||^2 + eps) - 0.01 ||u||^2,   eps = 1e-4.
Success: the nose comes within 0.1 m of g.
"""

import jax
import jax.numpy as jnp

from jaxnaf.envs.suite.base import TaskDef, dist, in_plane

N_JOINTS = 6
TARGET = (0.6, 0.0)
GEAR = 0.05
__doc__ = __doc__.replace("{gear}", str(GEAR))

_LINK = """<body pos="-0.1 0 0">
  <joint name="j{i}" type="hinge" axis="0 0 1" damping="1e-4" armature="1e-4"/>
  <geom type="box" pos="-0.05 0 0" size="0.05 0.005 0.02"/>
  {child}
</body>"""


def _xml():
  body = ""
  for i in reversed(range(N_JOINTS)):
    body = _LINK.format(i=i, child=body)
  motors = "\n".join(f'<motor joint="j{i}"/>' for i in range(N_JOINTS))
  return f"""
<mujoco model="swimmer6">
  <option timestep="0.005" gravity="0 0 0" density="1000" viscosity="0.1"/>
  <default>
    <geom contype="0" conaffinity="0" density="1000"/>
    <motor gear="{GEAR}" ctrllimited="true" ctrlrange="-1 1"/>
  </default>
  <worldbody>
    <body name="head">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="theta" type="hinge" axis="0 0 1"/>
      <geom type="box" pos="-0.05 0 0" size="0.05 0.005 0.02"/>
      <site name="nose" pos="0 0 0" size="0.01"/>
      {body}
    </body>
  </worldbody>
  <actuator>
    {motors}
  </actuator>
</mujoco>
"""


XML = _xml()
NQ = 3 + N_JOINTS


def obs(x):
  q, qd = x[:NQ], x[NQ:2 * NQ]
  c, s = jnp.cos(q[2]), jnp.sin(q[2])
  e = jnp.asarray(TARGET) - q[:2]
  e_body = jnp.stack([c * e[0] + s * e[1], -s * e[0] + c * e[1]])
  return jnp.concatenate([jnp.stack([c, s]), q[3:], qd, e_body])


def reward(x, u, x_next):
  return -dist(x_next[:2] - jnp.asarray(TARGET)) - 0.01 * jnp.sum(jnp.square(u))


def init(key):
  q = jnp.zeros(NQ).at[2:].set(jax.random.uniform(key, (NQ - 2,), minval=-0.1, maxval=0.1))
  return q, jnp.zeros(NQ), jnp.zeros((0,))


TASK = TaskDef(xml=XML, n_frames=4, horizon=500, init=init, obs=obs, reward=reward,
               target=lambda x: in_plane(jnp.asarray(TARGET, x.dtype)))
