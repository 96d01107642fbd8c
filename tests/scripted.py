"""The suite's scripted controllers (energy swing-up + LQR; damped least-squares reaching;
IK insertion; a travelling-wave gait; circling behind the puck and pushing it; grasp, lift
and servo), each task's success distance and threshold. `rollouts.compute` runs them in
the task's one shared rollout program beside the random-action rows; test_suite checks
them."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf.envs.suite import canada2d, cartpole, gripper, gripper_mobile, peg, reacher3, swimmer6
from jaxnaf.envs.suite.base import planar_chain


def reach_policy(tip_fn, target_fn, n: int = 3, nq: int = 3):
  """Damped least squares on the tip: qd* = J^T (J J^T + lam I)^-1 k e, u = Kv (qd* - qd);
  the arm's joints are the first n of the nq in x = [q (nq), qd (nq), ...]."""
  def policy(x, t):
    q, qd = x[:n], x[nq:nq + n]
    e = target_fn(x, t) - tip_fn(x)
    J = jax.jacfwd(lambda q: tip_fn(x.at[:n].set(q)))(q)
    qd_star = J.T @ jnp.linalg.solve(J @ J.T + 1e-3 * jnp.eye(2), 8.0 * e)
    return jnp.clip(1.0 * (jnp.clip(qd_star, -8, 8) - qd), -1, 1)
  return policy


def canada_policy(x, t):
  """Push with the stick's point c nearest the puck: circle c around the puck (at 7 cm, so
  the stick stays clear) to behind it on the target line, then drive c into the puck along
  that line, more gently as the puck nears the target; Jacobian of the material point c."""
  p, g = x[2:4], x[8:10]
  l0, l1 = canada2d.LINKS
  joints = planar_chain(x[:2], (l0, l1 + canada2d.STICK))
  along = (joints[2] - joints[1]) / (l1 + canada2d.STICK)
  s = jax.lax.stop_gradient(jnp.clip(jnp.dot(p - joints[1], along) - l1, 0.0, canada2d.STICK))
  c = planar_chain(x[:2], (l0, l1 + s))[-1]
  e = (g - p) / jnp.sqrt(jnp.sum(jnp.square(g - p)) + 1e-6)
  alpha = jnp.arctan2(c[1] - p[1], c[0] - p[0])
  dang = jnp.arctan2(-e[1], -e[0]) - alpha
  dang = jnp.arctan2(jnp.sin(dang), jnp.cos(dang))
  a = alpha + jnp.clip(dang, -0.5, 0.5)
  around = p + 0.07 * jnp.stack([jnp.cos(a), jnp.sin(a)])
  depth = 0.4 * jnp.minimum(jnp.linalg.norm(g - p), 0.05)
  push = p - (canada2d.PUCK_R + canada2d.STICK_R - depth) * e
  target = jnp.where(jnp.abs(dang) > 0.3, around, push)
  return reach_policy(lambda x: planar_chain(x[:2], (l0, l1 + s))[-1],
                      lambda x, t: target, n=2, nq=4)(x, t)


def peg_policy(x, t):
  """Peg held vertical: over the slot (t < 30), then down it; IK + joint PD."""
  hx, hy = peg.HOLE
  y = jnp.where(t < 30, 0.03, jnp.maximum(hy - 0.005, 0.03 - (t - 30) * 0.004))
  q_star = peg.ik(jnp.stack([hx, y]), -jnp.pi / 2)
  return jnp.clip(10.0 * (q_star - x[:3]) - 1.0 * x[3:6], -1, 1)


def gripper_policy(x, t):
  """Hand over the block (t < 25), down around it (t < 60), fingers shut from t = 45; then
  servo the block itself to the target (which absorbs the grip's slip), with the block's
  weight fed forward. P control on the hand, whose joints are heavily damped."""
  q, b = x[:7], x[4:6]
  low = jnp.stack([b[0], gripper.HALF + gripper.GRASP])
  hand_star = jnp.where(t < 25, low + jnp.array([0.0, 0.05]),
                        jnp.where(t < 60, low, q[:2] + jnp.asarray(gripper.TARGET) - b))
  lift = jnp.where(t < 60, 0.0, 0.05 * 9.81 / gripper.GEAR_HAND)
  u_hand = 20.0 * (hand_star - q[:2]) + jnp.stack([0.0, lift])
  grip = jnp.where(t < 45, -1.0, 1.0)
  return jnp.clip(jnp.concatenate([u_hand, jnp.stack([grip, grip])]), -1, 1)


def gripper_mobile_policy(x, t):
  """gripper_policy's grasp, the base following the hand's set point (t < 60); then the
  base parks at the target's x while the hand servos the block to the target, damped on
  the block's velocity. (With the base servoing the block's error too, the two servos
  oscillate against each other, growing.)"""
  q, b, b_vel = x[:8], x[5:7], x[13:15]
  low = jnp.stack([b[0], gripper.HALF + gripper.GRASP])
  hand_star = jnp.where(t < 25, low + jnp.array([0.0, 0.05]), low)
  target = jnp.asarray(gripper_mobile.TARGET)
  lift = jnp.stack([0.0, 0.05 * 9.81 / gripper.GEAR_HAND])
  carry = t >= 60
  u_hand = jnp.where(carry, 20.0 * (target - b) - 2.0 * b_vel + lift,
                     20.0 * (hand_star - gripper_mobile.hand(x)))
  u_base = 20.0 * (jnp.where(carry, target[0], hand_star[0]) - q[0])
  grip = jnp.where(t < 45, -1.0, 1.0)
  return jnp.clip(jnp.concatenate([u_base[None], u_hand, jnp.stack([grip, grip])]), -1, 1)


def cartpole_policy():
  """Energy pumping (Astrom-Furuta) until the pole is near upright, then LQR. The pump
  saturates, so the cart meets the rail's ends on the way; the centring terms bring it back."""
  M, m, lc, I_p, g, F, dt = 1.0, 0.1, 0.5, 0.1 / 3, 9.81, 10.0, 0.02
  H = np.array([[M + m, m * lc], [m * lc, I_p]])
  Hi = np.linalg.inv(H)
  Ac = np.zeros((4, 4))
  Ac[:2, 2:] = np.eye(2)
  Ac[2:, 1] = Hi @ np.array([0.0, m * g * lc])
  Bc = np.zeros((4, 1))
  Bc[2:, 0] = Hi @ np.array([F, 0.0])
  A, B = np.eye(4) + dt * Ac, dt * Bc
  Q, R = np.diag([1.0, 10.0, 0.1, 0.1]), np.array([[0.1]])
  P = Q
  for _ in range(2000):  # discrete Riccati iteration
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    P = Q + A.T @ P @ (A - B @ K)
  K = jnp.asarray(K[0], jnp.float32)

  def policy(x, t):
    th = jnp.arctan2(jnp.sin(x[1]), jnp.cos(x[1]))
    xs = jnp.stack([x[0], th, x[2], x[3]])
    E = 0.5 * I_p * x[3] ** 2 + m * g * lc * (jnp.cos(th) - 1.0)
    pump = 20.0 * E * x[3] * jnp.cos(th) - 1.5 * x[0] - 2.0 * x[2]
    u = jnp.where(jnp.cos(th) > 0.85, -K @ xs, pump)
    return jnp.clip(u, -1, 1)[None]
  return policy


def swimmer_policy(x, t):
  """A travelling wave of joint angles (head to tail; amplitude ramped in over 1 s, which
  keeps the start-up turn small) until the nose is near the target."""
  q, qd = x[3:swimmer6.NQ], x[swimmer6.NQ + 3:]
  phase = 2 * jnp.pi * 1.0 * t * 0.02 - 0.7 * jnp.arange(swimmer6.N_JOINTS)
  near = jnp.sum(jnp.square(x[:2] - jnp.asarray(swimmer6.TARGET))) < 0.06**2
  q_star = jnp.where(near, 0.0, 0.8 * jnp.minimum(1.0, t / 50) * jnp.sin(phase))
  return jnp.clip(5.0 * (q_star - q) - 0.5 * qd, -1, 1)


def distance(name):
  """x -> the distance the task's reward penalises (tip, peg end or nose to its goal)."""
  def reacher(x):
    return jnp.linalg.norm(reacher3.tip(x) - x[6:8])

  return {
      "canada2d": lambda x: jnp.linalg.norm(x[2:4] - x[8:10]),
      "gripper": lambda x: jnp.linalg.norm(x[4:6] - jnp.asarray(gripper.TARGET)),
      "gripper_single": lambda x: jnp.linalg.norm(x[4:6] - jnp.asarray(gripper.TARGET)),
      "gripper_mobile": lambda x: jnp.linalg.norm(x[5:7] - jnp.asarray(gripper_mobile.TARGET)),
      "cartpole_swingup": lambda x: jnp.linalg.norm(cartpole.tip(x) - jnp.array([0.0, 1.0])),
      "reacher3": reacher,
      "reacher3_single": reacher,
      "peg": lambda x: jnp.linalg.norm(peg.tip(x) - jnp.asarray(peg.HOLE)),
      "swimmer6": lambda x: jnp.linalg.norm(x[:2] - jnp.asarray(swimmer6.TARGET)),
  }[name]


POLICIES = {
    "canada2d": (lambda: canada_policy, 150, canada2d.SUCCESS),  # puck to target at T
    "gripper": (lambda: gripper_policy, 150, gripper.SUCCESS),  # block to target at T
    "gripper_single": (lambda: gripper_policy, 150, gripper.SUCCESS),
    "gripper_mobile": (lambda: gripper_mobile_policy, 200, gripper_mobile.SUCCESS),
    "cartpole_swingup": (cartpole_policy, 250, 0.1),  # tip within 10 cm, last 50 steps
    "reacher3": (lambda: reach_policy(reacher3.tip, lambda x, t: x[6:8]), 100, reacher3.RADIUS),
    "reacher3_single": (lambda: reach_policy(reacher3.tip, lambda x, t: x[6:8]), 100,
                        reacher3.RADIUS),
    "peg": (lambda: peg_policy, 100, 0.01),
    "swimmer6": (lambda: swimmer_policy, 250, 0.1),
}
HOLD = {"cartpole_swingup": 50}  # steps at the end that must all be within the threshold
REACH = {"swimmer6"}  # success: the distance falls below the threshold at some step
# Random actions never touch canada2d's puck nor lift the grippers' block: their specs are
# also checked through the scripted pushes and grasps, as the largest |x_sim - x_next| over q
# and over qd. Restarting MJX from (q, qd) drops the solver's warm start; under the grippers'
# stiff squeeze that moves qd by up to ~2.5e-2 (float32), q stays within ~3e-4.
CONTACT_SPEC = {"canada2d": (1e-3, 2e-3), "gripper": (1e-3, 5e-2),
                "gripper_single": (1e-3, 5e-2), "gripper_mobile": (1e-3, 5e-2)}
