"""--obs-norm: running observation moments, exact over any split of the stream; inside the
compiled step they cover exactly the observations in R; the wrapped learner is invariant
to a per-coordinate affine change of the observations."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf.algos import obs_norm, replay
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import trainer


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  with jax.numpy_rank_promotion("allow"):
    yield


def test_moments_merge_exactly_over_any_split():
  """Batches of 1, 7, 32 and 200 (mean 100, spread 1e-2..1e2 per coordinate) merge to the
  moments of the whole stream; a batch holding a NaN is left out."""
  rng = np.random.default_rng(0)
  x = 100.0 + rng.normal(size=(240, 3)) * np.array([1e-2, 1.0, 1e2])
  m = obs_norm.init(3)
  for lo, hi in ((0, 1), (1, 8), (8, 40), (40, 240)):
    m = jax.jit(obs_norm.update)(m, jnp.asarray(x[lo:hi], jnp.float32))
  m = obs_norm.update(m, jnp.full((2, 3), jnp.nan))
  assert float(m.count) == 240
  np.testing.assert_allclose(m.mean, x.mean(0), rtol=1e-6)
  np.testing.assert_allclose(obs_norm.variance(m), x.var(0), rtol=2e-3)
  z = np.asarray(obs_norm.apply(m, jnp.asarray(x, jnp.float32)))
  np.testing.assert_allclose(z.mean(0), 0.0, atol=2e-3)
  np.testing.assert_allclose(z.std(0), 1.0, rtol=2e-3)
  # One coordinate far out is clipped; before two observations x is only centred.
  assert float(obs_norm.apply(m, jnp.asarray([[1e9, 100.0, 100.0]]))[0, 0]) == obs_norm.CLIP
  one = obs_norm.update(obs_norm.init(2), jnp.asarray([3.0, -1.0]))
  np.testing.assert_allclose(obs_norm.apply(one, jnp.asarray([4.0, 1.0])), [1.0, 2.0])


@pytest.mark.parametrize("num_envs", [1, 4])
def test_moments_cover_exactly_the_transitions_in_replay(num_envs):
  """After two chunks (resets inside, the pendulum terminates) the moments are those of
  every x in R, one per env step; the step compiles once; mu and Q are the inner
  learner's on the normalised observation."""
  cfg = TrainConfig(env="inverted_pendulum", horizon=30, buffer_capacity=500, batch_size=16,
                    hidden=(16, 16), updates_per_step=1, eval_episodes=1,
                    num_envs=num_envs, obs_norm=True)
  tr = trainer.make(cfg)
  def step(state):
    return tr.train_step(state)
  step.__name__ = f"train_step_k{num_envs}"  # chex counts traces per name
  step = jax.jit(chex.assert_max_traces(step, n=1))
  state = tr.init(jax.random.PRNGKey(0), HParams())
  for _ in range(2):
    state, metrics = step(state)
  n = int(state.replay.size)
  assert n == int(state.env_steps) == 2 * 30 * num_envs
  assert float(metrics["updates"]) > 0
  x = np.asarray(state.replay.data.x[:n], np.float64)
  m = state.learner.obs
  assert float(m.count) == n
  np.testing.assert_allclose(m.mean, x.mean(0), rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(obs_norm.variance(m), x.var(0), rtol=1e-3, atol=1e-6)
  inner = trainer.make_learner(dataclasses.replace(cfg, obs_norm=False), tr.task)
  z = obs_norm.apply(m, state.replay.data.x[:8])
  u = state.replay.data.u[:8]
  np.testing.assert_array_equal(tr.learner.policy(state.learner, state.replay.data.x[:8]),
                                inner.policy(state.learner, z))
  np.testing.assert_array_equal(tr.learner.q(state.learner, state.replay.data.x[:8], u),
                                inner.q(state.learner, z, u))
  assert np.isfinite(np.asarray(jax.jit(tr.evaluate)(state, jax.random.PRNGKey(1)))).all()


@pytest.mark.parametrize("algo", ["naf", "ddpg"])
def test_learner_is_invariant_to_affine_observations(algo):
  """Observations x and a x + b (a per coordinate, 1e-3 .. 1e3) give the same updates,
  policy and Q under --obs-norm: the normaliser reaches x in update (x and x'), policy and
  q alike. Without it the two runs differ."""
  cfg = TrainConfig(env="lqr", hidden=(16, 16), algo=algo, obs_norm=True)
  task = trainer.make(cfg).task
  dx, du, B = task.obs_size, task.action_size, 32
  rng = np.random.default_rng(1)
  a = jnp.asarray(10.0 ** rng.uniform(-3, 3, dx), jnp.float32)
  b = jnp.asarray(rng.normal(size=dx) * 50, jnp.float32)
  hp = HParams(lr=1e-3)

  def run(obs_norm_on, affine):
    learner = trainer.make_learner(dataclasses.replace(cfg, obs_norm=obs_norm_on), task)
    f = (lambda x: a * x + b) if affine else (lambda x: x)  # noqa: E731
    state = learner.init(jax.random.PRNGKey(2))
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    for k in keys:
      k1, k2, k3, k4 = jax.random.split(k, 4)
      x = jax.random.normal(k1, (B, dx))
      batch = replay.Transition(x=f(x), u=jax.random.uniform(k2, (B, du), minval=-1, maxval=1),
                                r=jax.random.normal(k3, (B,)),
                                x_next=f(x + 0.1 * jax.random.normal(k4, (B, dx))),
                                terminal=jnp.zeros(B), t=jnp.zeros(B, jnp.int32))
      if learner.observe is not None:
        state = learner.observe(state, batch.x)
      state, _ = learner.update(state, batch, hp)
    probe = f(jax.random.normal(jax.random.PRNGKey(4), (8, dx)))
    return (state.params, learner.policy(state, probe),
            learner.q(state, probe, jnp.zeros((8, du))))

  tol = dict(rtol=2e-3, atol=2e-4)
  plain, moved = run(True, False), run(True, True)
  for p, q in zip(jax.tree.leaves(plain), jax.tree.leaves(moved)):
    np.testing.assert_allclose(p, q, **tol)
  off, off_moved = run(False, False), run(False, True)
  assert not np.allclose(off[1], off_moved[1], **tol)
