"""reacher3 / reacher3_single: a 3-link planar arm brings its tip to a target.

Links 0.1 m each on hinges about z (reach 0.3 m), no gravity torque, no collisions, gear
0.1 N m per joint. dt = 0.02 (2 x 0.01 s), T = 100 (2 s).

x = [q (3), qd (3), target (2)] (dx 8);
o = [cos q (3), sin q (3), qd (3), target (2), tip - target (2)] (13); u in [-1, 1]^3.
Reward, with tip p(q) and the target g:
    r = -sqrt(||p(q') - g||^2 + eps) - 0.01 ||u||^2 + 0.1 [||p(q') - g|| < 0.02],  eps = 1e-4.
reacher3: q ~ U(-pi, pi)^3, qd ~ U(-0.1, 0.1)^3, g uniform on the annulus 0.05 <= |g| <=
0.28. reacher3_single (the model-based, single-target setting): q = qd = 0 (arm straight
along x), g = (0.1, 0.15). Success: ||p - g|| < 0.02.
"""

import jax
import jax.numpy as jnp

from jaxnaf.envs.suite.base import TaskDef, dist, in_plane, planar_chain

LENGTHS = (0.1, 0.1, 0.1)
SINGLE_TARGET = (0.1, 0.15)
RADIUS = 0.02  # success / bonus radius

_LINK = """<body pos="{pos} 0 0">
  <joint name="j{i}"/>
  <geom name="link{i}" type="capsule" fromto="0 0 0 {l} 0 0" size="{r}" {attrs}/>
  {child}
</body>"""


def chain_xml(lengths, radius=0.01, last_attrs=""):
  """Nested bodies of a planar chain, link i along its body's x axis, a site at the tip;
  `last_attrs` go on the last link's geom (e.g. to make it collide)."""
  n = len(lengths)
  child = f'<site name="tip" pos="{lengths[-1]} 0 0" size="0.005"/>'
  for i in reversed(range(n)):
    child = _LINK.format(pos=0.0 if i == 0 else lengths[i - 1], i=i, l=lengths[i], r=radius,
                         attrs=last_attrs if i == n - 1 else "", child=child)
  return child


def arm3_xml(model: str, lengths, last_attrs: str = "", world: str = "") -> str:
  """The MJCF of a 3-link planar arm (hinges about z, motors of gear 0.1 in [-1, 1]) with
  `world` (more world geoms, e.g. peg's slot) beside it."""
  return f"""
<mujoco model="{model}">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.01" armature="0.002"/>
    <geom contype="0" conaffinity="0" density="1000"/>
    <motor gear="0.1" ctrllimited="true" ctrlrange="-1 1"/>
  </default>
  <worldbody>
    {chain_xml(lengths, last_attrs=last_attrs)}
    {world}
  </worldbody>
  <actuator>
    <motor joint="j0"/>
    <motor joint="j1"/>
    <motor joint="j2"/>
  </actuator>
</mujoco>
"""


XML = arm3_xml("reacher3", LENGTHS)


def tip(x):
  return planar_chain(x[:3], LENGTHS)[-1]


def obs(x):
  q, qd, g = x[:3], x[3:6], x[6:8]
  return jnp.concatenate([jnp.cos(q), jnp.sin(q), qd, g, tip(x) - g])


def reward(x, u, x_next):
  d = tip(x_next) - x_next[6:8]
  bonus = 0.1 * (jnp.sum(jnp.square(d)) < RADIUS**2)
  return -dist(d) - 0.01 * jnp.sum(jnp.square(u)) + bonus


def init(key):
  k_q, k_qd, k_r, k_a = jax.random.split(key, 4)
  q = jax.random.uniform(k_q, (3,), minval=-jnp.pi, maxval=jnp.pi)
  qd = jax.random.uniform(k_qd, (3,), minval=-0.1, maxval=0.1)
  r = jnp.sqrt(jax.random.uniform(k_r, (), minval=0.05**2, maxval=0.28**2))
  a = jax.random.uniform(k_a, (), minval=-jnp.pi, maxval=jnp.pi)
  return q, qd, r * jnp.stack([jnp.cos(a), jnp.sin(a)])


def init_single(key):
  del key
  return jnp.zeros(3), jnp.zeros(3), jnp.asarray(SINGLE_TARGET)


TASK = TaskDef(xml=XML, n_frames=2, horizon=100, init=init, obs=obs, reward=reward, nc=2,
               target=lambda x: in_plane(x[6:8]))
TASK_SINGLE = TaskDef(xml=XML, n_frames=2, horizon=100, init=init_single, obs=obs,
                      reward=reward, nc=2, fixed_start=True,
                      target=lambda x: in_plane(x[6:8]))
