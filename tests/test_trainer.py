"""The compiled training step on a real (small) task: compiles once, counts right, is
deterministic, stores consistent transitions, and evaluates."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_pinned, fingerprint

from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import report
from jaxnaf.training import trainer


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  """Brax broadcasts implicitly; conftest's rank-promotion "raise" is for our own code."""
  with jax.numpy_rank_promotion("allow"):
    yield


T = 40  # short episodes keep compile and run time small

CONFIGS = {
    "naf": TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=500, batch_size=16,
                       hidden=(32, 32), updates_per_step=2, eval_episodes=2),
    "ddpg": TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=500, batch_size=16,
                        hidden=(32, 32), updates_per_step=2, eval_episodes=2, algo="ddpg"),
    "naf_pinv": TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=500,
                            batch_size=16, hidden=(32, 32), updates_per_step=2,
                            eval_episodes=2, exploration="pinv", pinv_start_step=30),
    # K = 4 envs side by side (the pendulum terminates: per-env resets inside the scan).
    "naf_k4": TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=500,
                          batch_size=16, hidden=(32, 32), updates_per_step=2,
                          eval_episodes=2, num_envs=4),
    # Two Q nets (clipped double Q-learning), exploring with the first's P^-1.
    "naf_twin": TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=500,
                            batch_size=16, hidden=(32, 32), updates_per_step=2,
                            eval_episodes=2, exploration="pinv", pinv_start_step=30,
                            twin_q=True),
    # The nets' hidden-layer matmuls on bf16 inputs (--precision bf16).
    "naf_bf16": TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=500,
                            batch_size=16, hidden=(32, 32), updates_per_step=2,
                            eval_episodes=2, precision="bf16"),
}


class Compiled:
  """One trainer per config whose step may trace only once (chex.assert_max_traces)."""

  def __init__(self, cfg):
    self.tr = trainer.make(cfg)
    def step(state):
      return self.tr.train_step(state)

    # chex fails the call that traces the step a second time (a recompile). It counts per
    # definition site and name, so each instance's step gets a name of its own.
    step.__name__ = f"train_step_{id(self)}"
    self.step = jax.jit(chex.assert_max_traces(step, n=1))
    self.init = jax.jit(self.tr.init)
    self.evaluate = jax.jit(self.tr.evaluate)


@functools.cache
def compiled_for(name):
  """One Compiled per config for the whole file: the fixture's tests and the vmapped test
  run the same single-run programs, compiled once."""
  return Compiled(CONFIGS[name])


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def compiled(request):
  return request.param, compiled_for(request.param)


def _run(c, seed, chunks, hp=HParams()):
  state = c.init(jax.random.PRNGKey(seed), hp)
  out = []
  for _ in range(chunks):
    state, m = c.step(state)
    out.append(jax.device_get(m))
  return state, out


def test_compiles_once_and_counts(compiled):
  name, c = compiled
  cfg = CONFIGS[name]
  state, ms = _run(c, 0, 3)
  # Other hyperparameter values are traced leaves: still no retrace.
  _run(c, 1, 1, HParams(lr=3e-4, noise_scale=1.0, tau=0.01))
  steps, K = 3 * c.tr.steps_per_chunk, cfg.num_envs
  assert steps == 3 * T * K
  assert int(state.env_steps) == steps
  assert int(state.replay.size) == steps  # K transitions per vector step
  # Updates start once R holds a batch: I per vector step from then on.
  first = -(-cfg.batch_size // K)  # the first vector step with a batch in R
  assert int(state.learner.updates) == cfg.updates_per_step * (steps // K - first + 1)
  assert int(state.learner.nonfinite) == 0
  for m in ms:
    assert all(np.isfinite(v) for k, v in m.items() if k != "train_return"), m


def test_same_seed_same_result_other_seed_differs(compiled):
  _, c = compiled
  s1, m1 = _run(c, 7, 2)
  s2, m2 = _run(c, 7, 2)
  s3, _ = _run(c, 8, 2)
  for a, b in zip(jax.tree.leaves(s1.learner), jax.tree.leaves(s2.learner)):
    np.testing.assert_array_equal(a, b)
  assert m1[-1]["loss"] == m2[-1]["loss"]
  diff = [not np.array_equal(a, b) for a, b in
          zip(jax.tree.leaves(s1.learner.params), jax.tree.leaves(s3.learner.params))]
  assert any(diff)


# Two chunks from seed 0 and a test with PRNGKey(5), per config, from the code as it was
# before Algorithm 2 became a component of the step: the learner's parameters (sum |w|
# per leaf), its update counters and the test returns. The same seeds must keep giving
# the same results.
PINNED = {
    "ddpg": [0.0047464706, 0.0703090874, 6.683935158, 31.63851578, 2.863662833, 92.23219882,
        0.06471886486, 1.816454416, 8.711618476, 32.39194196, 4.335586669, 99.50065941, 130, 5,
        42],
    "naf": [0.04445794597, 1.482243657, 0.003532407107, 0.5678861302, 29.73734387, 99.55602993,
        11.05823608, 285.1052685, 0.06705525517, 1.855560793, 130, 7, 38],
    "naf_pinv": [0.04520554841, 1.460833549, 0.005579612218, 0.6985008838, 29.77228398,
        99.65462882, 11.06996134, 284.9759367, 0.06680378318, 1.840474038, 130, 9, 20],
    # recorded when K envs were added (num_envs = 4): 2 * (80 - 4 + 1) updates, 34 episodes
    "naf_k4": [0.04431102052, 1.336416027, 0.01150634287, 0.571938379, 29.44167984,
        99.20924690, 10.91080926, 284.2175844, 0.06750413775, 1.887846999, 154, 34, 16],
    # recorded when twin_q was added (two nets: each leaf sums over both)
    "naf_twin": [0.09450942278, 2.800454523, 0.02545460407, 0.7204093317, 49.94721745,
        194.0117290, 20.67112100, 573.5995069, 0.1382152587, 3.777366901, 130, 7, 18],
    # recorded when --precision bf16 was added (within ~1% of "naf", the same test return)
    "naf_bf16": [0.04444663972, 1.482224662, 0.003484987188, 0.5742000178, 29.74157423,
        99.54070766, 11.05577420, 285.0781775, 0.06705613434, 1.855792264, 130, 7, 38],
}


def test_results_are_pinned(compiled):
  name, c = compiled
  state, _ = _run(c, 0, 2)
  got = fingerprint(state.learner.params) + [
      float(state.learner.updates), float(state.episodes)] + fingerprint(
      c.evaluate(state, jax.random.PRNGKey(5)))
  assert_pinned(got, PINNED.get(name, []), name)


def test_transitions_are_consistent(compiled):
  """Per env: x' of step i is x of step i+1 within an episode; t counts 0..; episodes
  restart. With K envs, vector step i's transitions are R's slots iK .. iK + K - 1."""
  name, c = compiled
  K = CONFIGS[name].num_envs
  state, _ = _run(c, 3, 1)
  n = int(state.replay.size)
  d = jax.device_get(state.replay.data)
  ends = 0
  for j in range(K):
    t, x, x_next, term = (a[:n][j::K] for a in (d.t, d.x, d.x_next, d.terminal))
    assert t[0] == 0
    cont = (t[1:] == t[:-1] + 1)
    ended = (term[:-1] > 0) | (t[:-1] == T - 1)
    np.testing.assert_array_equal(cont, ~ended)  # a new episode starts exactly after an end
    np.testing.assert_allclose(x[1:][cont], x_next[:-1][cont])
    assert np.all(t < T)
    # The pendulum falls under random early policies: terminations are recorded.
    assert term.sum() >= 1
    ends += int(np.sum((term > 0) | (t == T - 1)))
  assert int(state.episodes) == ends  # every env's episodes count
  if K > 1:  # the envs start from different states and act on noise of their own
    assert not np.allclose(d.x[0], d.x[1]) and not np.allclose(d.u[K], d.u[K + 1])
  # Stored actions are normalised to [-1, 1]; to_env maps them onto the actuator range.
  assert np.all(np.abs(d.u[:n]) <= 1.0)
  np.testing.assert_allclose(c.tr.task.to_env(-np.ones(1)), c.tr.task.action_low)
  np.testing.assert_allclose(c.tr.task.to_env(np.ones(1)), c.tr.task.action_high)


def test_evaluate_deterministic_policy(compiled):
  name, c = compiled
  state, _ = _run(c, 0, 1)
  r1 = np.asarray(c.evaluate(state, jax.random.PRNGKey(5)))
  r2 = np.asarray(c.evaluate(state, jax.random.PRNGKey(5)))
  assert r1.shape == (CONFIGS[name].eval_episodes,)
  np.testing.assert_array_equal(r1, r2)
  # inverted_pendulum pays 1 per step alive: a return is a step count in [1, T].
  assert np.all((r1 >= 1) & (r1 <= T))
  # Test episodes one after another (the CPU default) or vmapped: the same returns.
  for sequential in (True, False):
    ev, _ = trainer.make_evaluate(c.tr.cfg, c.tr.task, c.tr.learner, sequential=sequential)
    np.testing.assert_allclose(np.asarray(jax.jit(ev)(state, jax.random.PRNGKey(5))), r1,
                               rtol=1e-5)


@pytest.mark.parametrize("name", ["naf", "naf_k4"])
def test_vmapped_step_matches_single(name):
  """Two sweep members under vmap equal two single runs (same seeds, hparams), one env
  per member or K."""
  c = compiled_for(name)
  hps = [HParams(lr=1e-3), HParams(lr=1e-2, noise_scale=0.1)]
  keys = [jax.random.PRNGKey(11), jax.random.PRNGKey(12)]
  batched = jax.jit(jax.vmap(c.tr.init))(jnp.stack(keys),
                                        jax.tree.map(lambda *v: jnp.asarray(v), *hps))
  batched, _ = jax.jit(jax.vmap(c.tr.train_step))(batched)
  for i in range(2):
    single, _ = c.step(c.init(keys[i], hps[i]))
    for a, b in zip(jax.tree.leaves(single.learner.params),
                    jax.tree.leaves(batched.learner.params)):
      np.testing.assert_allclose(a, b[i], rtol=2e-3, atol=5e-5)  # batched-matmul rounding


@pytest.mark.parametrize("returns,episodes,best,at", [
    ([1, 5, 9, 10, 9.8], [10, 20, 30, 40, 50], 10, 40),  # 9 < 9.5: the first >= 9.5 is 10
    ([-100, -10, -9.6, -9.5], [1, 2, 3, 4], -9.5, 3),  # negative: within 5% of |best|
    ([3, 3, 3], [5, 6, 7], 3, 5),
])
def test_paper_metric(returns, episodes, best, at):
  b, a = report.paper_metric(episodes, returns)
  assert b == pytest.approx(best)
  assert a == at


def test_noise_spread_scales_each_envs_noise():
  """--noise-spread s: env k's first action deviates from mu(x) by (1 - s k / (K - 1))
  times what it does with every env at noise_scale (the same draws): at s = 1 the last
  env acts greedily. s = 0 is the program without the option."""
  base = TrainConfig(env="lqr", horizon=10, hidden=(16, 16), buffer_capacity=200,
                     batch_size=8, num_envs=4, exploration="gaussian", eval_episodes=1)
  hp, key, K = HParams(noise_scale=0.05), jax.random.PRNGKey(4), 4
  dev = {}
  for spread in (0.0, 1.0, 0.5):
    tr = trainer.make(dataclasses.replace(base, noise_spread=spread))
    init = tr.init(key, hp)
    state, _ = jax.jit(tr.train_step)(init)
    x, u = state.replay.data.x[:K], state.replay.data.u[:K]  # the first vector step
    assert np.all(np.abs(np.asarray(u)) < 1.0)  # nothing clipped
    dev[spread] = np.asarray(u - tr.learner.policy(init.learner, x))
    assert np.all(np.isfinite(jax.device_get(state.replay.data.u)))
  assert np.all(np.abs(dev[0.0]) > 0)
  for spread in (1.0, 0.5):
    factor = 1.0 - spread * np.arange(K) / (K - 1)
    np.testing.assert_allclose(dev[spread], dev[0.0] * factor[:, None], rtol=1e-4,
                               atol=1e-6)
  np.testing.assert_array_equal(dev[1.0][-1], 0.0)


def test_boltzmann_behaviour_is_mu_plus_alpha_p_inverse_noise():
  """--exploration boltzmann --alpha a: every behaviour action is mu(x) + n with n ~
  N(0, a P(x)^-1) at scale 1 (the noise scale plays no part), drawn afresh each step: the
  whitened deviations L(x)^T (u - mu(x)) / sqrt(a) of a chunk's K x T actions, with the
  learner not yet updated (min_replay above the chunk), are N(0, I) and uncorrelated in t."""
  alpha, K, T_ = 1e-3, 32, 10
  cfg = TrainConfig(env="lqr", horizon=T_, hidden=(16, 16), buffer_capacity=1000,
                    min_replay=1000, batch_size=8, num_envs=K, exploration="boltzmann",
                    alpha=alpha, eval_episodes=1)
  tr = trainer.make(cfg)
  init = tr.init(jax.random.PRNGKey(5), HParams(noise_scale=0.9))
  state, _ = jax.jit(tr.train_step)(init)
  d = state.replay.data
  x, u = d.x[:K * T_], d.u[:K * T_]
  mu, l_mat = tr.learner.policy_and_l(init.learner, x)
  assert np.all(np.abs(np.asarray(u)) < 1.0)  # nothing clipped
  z = np.asarray(jnp.einsum("bij,bi->bj", l_mat, u - mu)) / np.sqrt(alpha)  # [K T, du]
  assert abs(z.mean()) < 0.15 and abs(z.var() - 1.0) < 0.15, (z.mean(), z.var())
  z_t = z.reshape(T_, K, -1)  # vector step t's K envs
  assert abs(np.mean(z_t[1:] * z_t[:-1])) < 0.1  # OU noise at this scale would be ~0.9
