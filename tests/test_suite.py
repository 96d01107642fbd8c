"""The MJX task suite: every task steps under jit and vmap; its ModelSpec reproduces the
env's observation, reward and next state; the geometry the rewards read (tips, nose)
equals MuJoCo's own kinematics; and a scripted controller (`scripted.py`) reaches each
task's documented success condition where a uniform-random agent does not."""


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from rollouts import KEYS, STEPS, random_rollouts
from scripted import CONTACT_SPEC, HOLD, POLICIES, REACH, distance, gripper_mobile_policy

from jaxnaf import envs
from jaxnaf.envs import suite
from jaxnaf.envs.suite import canada2d, cartpole, gripper_mobile, peg, reacher3

NAMES = sorted(suite.TASKS)


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  with jax.numpy_rank_promotion("allow"):
    yield


@pytest.mark.parametrize("name", NAMES)
def test_resets_and_steps_under_jit_and_vmap(name):
  task = envs.make(name)
  rows = random_rollouts(name)
  assert name in envs.names() and name in envs.model_names()
  assert task.backend == "mjx" and not task.terminates
  assert np.all(task.action_low == -1) and np.all(task.action_high == 1)
  assert rows["obs0"].shape == (KEYS, task.obs_size)
  assert rows["obs"].shape == (KEYS, STEPS, task.obs_size)
  assert rows["r"].shape == (KEYS, STEPS)
  assert np.all(np.isfinite(rows["obs"])) and np.all(np.isfinite(rows["r"]))
  assert np.all(rows["done"] == 0)
  if suite.TASKS[name].fixed_start:
    np.testing.assert_array_equal(rows["x0"][0], rows["x0"][1])
  else:
    assert not np.allclose(rows["x0"][0], rows["x0"][1])


@pytest.mark.parametrize("name", NAMES)
def test_spec_matches_the_environment(name):
  spec = envs.make(name).model
  rows = random_rollouts(name)
  assert rows["x0"].shape == (KEYS, spec.state_size)
  np.testing.assert_allclose(rows["obs0_fn"], rows["obs0"], rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(rows["obs_fn"], rows["obs"], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(rows["r_fn"], rows["r"], rtol=1e-5, atol=1e-5)
  # peg's contacts restart the constraint solver cold, hence the looser tolerance there.
  np.testing.assert_allclose(rows["x_sim"], rows["x_next"], rtol=1e-4,
                             atol=2e-3 if name == "peg" else 1e-4)
  assert np.std(rows["r"]) > 0 and np.std(rows["x_next"], axis=(0, 1)).max() > 1e-3


def _mj(name, q):
  model = suite.make_suite(name).sys.mj_model
  data = mujoco.MjData(model)
  data.qpos[:] = q
  mujoco.mj_kinematics(model, data)
  return model, data


@pytest.mark.parametrize("name,tip", [("reacher3", reacher3.tip), ("peg", peg.tip),
                                      ("canada2d", canada2d.tip)])
def test_tip_is_mujocos_tip_site(name, tip):
  rng = np.random.default_rng(0)
  for _ in range(5):
    model, data = _mj(name, rng.uniform(-np.pi, np.pi, suite.make_suite(name).sys.nq))
    site = data.site_xpos[model.site("tip").id][:2]
    x = np.r_[data.qpos, np.zeros(model.nv + suite.TASKS[name].nc)]
    np.testing.assert_allclose(np.asarray(tip(jnp.asarray(x))), site, atol=1e-6)


def test_cartpole_tip_and_swimmer_nose_are_mujocos():
  q = np.array([0.3, 2.0])
  model, data = _mj("cartpole_swingup", q)
  b = model.body("pole").id
  p = data.xpos[b] + data.xmat[b].reshape(3, 3) @ np.array([0, 0, cartpole.L])
  np.testing.assert_allclose(np.asarray(cartpole.tip(jnp.asarray(np.r_[q, 0, 0]))),
                             [p[0], p[2] - 1.0], atol=1e-6)
  q = np.r_[0.2, -0.1, 0.7, np.linspace(-0.5, 0.5, 6)]
  model, data = _mj("swimmer6", q)
  np.testing.assert_allclose(data.site_xpos[model.site("nose").id][:2], q[:2], atol=1e-7)


def test_gripper_mobile_hand_is_mujocos():
  q = np.array([0.3, -0.1, 0.2, 0.01, 0.02, 0.0, 0.02, 0.0])
  model, data = _mj("gripper_mobile", q)
  p = data.xpos[model.body("hand").id]
  np.testing.assert_allclose(np.asarray(gripper_mobile.hand(jnp.asarray(np.r_[q, np.zeros(8)]))),
                             [p[0], p[2]], atol=1e-6)

# --- scripted controllers ---------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_scripted_controller_succeeds_where_random_does_not(name):
  """From 3 reset keys, the scripted controller and uniform-random actions (rows of the
  task's shared rollout program, vmapped beside its random-action rows)."""
  _, T, threshold = POLICIES[name]
  rows = random_rollouts(name)
  if name in CONTACT_SPEC:
    err = rows["scripted_err"].max((0, 1))  # [q, qd]
    assert np.all(err < np.asarray(CONTACT_SPEC[name])), (err, CONTACT_SPEC[name])
  dists = rows["scripted_d"].reshape(2, 3, T)  # [scripted/random, keys, T]
  hold = HOLD.get(name, 1)
  if name in REACH:
    scripted, rand = dists[0].min(-1), dists[1].min(-1)
  else:
    scripted, rand = dists[0, :, -hold:].max(-1), dists[1, :, -hold:].max(-1)
  print(name, "scripted", scripted, "random", rand)
  assert np.all(scripted < threshold), (scripted, threshold)
  assert np.all(rand > threshold), (rand, threshold)


def test_gripper_mobile_needs_its_base():
  """The scripted carry with the base left unactuated leaves the block far from the target
  (0.43 m): the hand reaches only 0.15 m from the base."""
  task = envs.make("gripper_mobile")
  spec = task.model

  def f(s, t):
    return task.step(s, gripper_mobile_policy(spec.state(s), t).at[0].set(0.0)), None

  run = jax.jit(lambda key: spec.state(jax.lax.scan(f, task.reset(key), jnp.arange(200))[0]))
  d = float(distance("gripper_mobile")(run(jax.random.PRNGKey(3))))
  assert d > 0.2, d
