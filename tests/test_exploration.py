"""Exploration noise: OU moments, Gaussian, the locally invariant P^-1 innovations, act()."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf.algos import exploration
from jaxnaf.config import HParams

N_CHAINS = 4096


def _hp(**kw):
  return HParams(**kw).validate().as_arrays()


def _run_chains(kind, hp, du, steps, l_mat=None, use_pinv=True, seed=0, chains=N_CHAINS,
                alpha=0.0):
  """`chains` independent noise processes for `steps` steps: [steps, chains, du]."""

  @jax.jit
  def run(key):
    states = jax.vmap(lambda _: exploration.init(du))(jnp.arange(chains))

    def one(states, k):
      keys = jax.random.split(k, chains)
      n, states = jax.vmap(lambda s, kk: exploration.step(kind, s, kk, hp, l_mat, use_pinv,
                                                          alpha))(states, keys)
      return states, n
    return jax.lax.scan(one, states, jax.random.split(key, steps))[1]

  return np.asarray(run(jax.random.key(seed)), np.float64)


@pytest.mark.parametrize("theta,sigma", [(0.15, 0.2), (0.5, 0.3)])
def test_ou_stationary_variance_and_autocorrelation(theta, sigma):
  du, steps = 4, 300
  n = _run_chains("ou", _hp(ou_theta=theta, ou_sigma=sigma), du, steps)
  assert n.shape == (steps, N_CHAINS, du)
  # exp(-theta * 250) ~ 0: the last 50 steps are stationary.
  tail = n[-50:]
  var = np.mean(tail ** 2)  # mean is 0
  expect = sigma ** 2 / (2 * theta)
  assert abs(var / expect - 1) < 0.03, (var, expect)
  assert abs(np.mean(tail)) < 0.05 * np.sqrt(expect)
  # Lag-1 autocorrelation exp(-theta) (dt = one step).
  x0, x1 = n[-2].ravel(), n[-1].ravel()
  rho = np.corrcoef(x0, x1)[0, 1]
  assert abs(rho - np.exp(-theta)) < 0.01, (rho, np.exp(-theta))
  # And lag 5: exp(-5 theta), the Markov property of the exact discretisation (pooled
  # over the stationary tail).
  rho5 = np.mean(tail[:-5] * tail[5:]) / var
  assert abs(rho5 - np.exp(-5 * theta)) < 0.015, (rho5, np.exp(-5 * theta))


def test_ou_coefficients_exact_discretisation():
  a, b = exploration.ou_coefficients(jnp.float32(0.15), jnp.float32(0.2))
  np.testing.assert_allclose(float(a), np.exp(-0.15), rtol=1e-6)
  # Stationary variance of n' = a n + b eps is b^2 / (1 - a^2) = sigma^2 / (2 theta).
  np.testing.assert_allclose(float(b) ** 2 / (1 - float(a) ** 2), 0.2 ** 2 / 0.3, rtol=1e-5)


def test_ou_starts_from_state():
  """n_1 = a n_0 + b eps: with sigma = 0 the process decays deterministically."""
  st = exploration.NoiseState(jnp.asarray([1.0, -2.0]))
  n, st2 = exploration.step("ou", st, jax.random.key(0), _hp(ou_theta=0.5, ou_sigma=0.0))
  np.testing.assert_allclose(np.asarray(n), np.exp(-0.5) * np.array([1.0, -2.0]), rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(st2.n), np.asarray(n))


def test_gaussian_unit_variance_and_independent():
  du = 4
  n = _run_chains("gaussian", _hp(), du, 20)
  var = np.mean(n ** 2)
  assert abs(var - 1) < 0.03
  assert abs(np.mean(n)) < 0.01
  rho = np.corrcoef(n[-2].ravel(), n[-1].ravel())[0, 1]
  assert abs(rho) < 0.02
  # The state is not used (and stays zero).
  out, st = exploration.step("gaussian", exploration.init(du), jax.random.key(1), _hp())
  assert out.shape == (du,)
  np.testing.assert_array_equal(np.asarray(st.n), np.zeros(du))


def test_unknown_kind_raises():
  with pytest.raises(ValueError, match="^exploration"):
    exploration.step("nope", exploration.init(2), jax.random.key(0), _hp())


# --- pinv: innovations ~ N(0, c P^-1) ---------------------------------------------------

L_FIXED = np.array([[1.5, 0.0, 0.0],
                    [0.3, 0.5, 0.0],
                    [-0.7, 0.2, 2.0]], np.float32)
P_INV = np.linalg.inv(L_FIXED.astype(np.float64) @ L_FIXED.T.astype(np.float64))
N_PINV = 200_000


@pytest.fixture(scope="module")
def pinv_samples():
  draw = jax.jit(jax.vmap(exploration.pinv_innovation, in_axes=(0, None, None)))
  keys = jax.random.split(jax.random.key(0), N_PINV)
  return lambda c: np.asarray(draw(keys, jnp.asarray(L_FIXED), jnp.float32(c)), np.float64)


def _rel_err(a, b):
  return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.mark.parametrize("c", [0.7, 3.0])
def test_pinv_innovations_covariance_fixed_temperature(pinv_samples, c):
  eps = pinv_samples(c)
  cov = eps.T @ eps / N_PINV
  assert _rel_err(cov, c * P_INV) < 0.02, (cov, c * P_INV)
  assert np.abs(eps.mean(0)).max() < 0.02 * np.sqrt(c * np.diag(P_INV)).max()


def test_pinv_adaptive_temperature_unit_trace(pinv_samples):
  eps = pinv_samples(0.0)
  cov = eps.T @ eps / N_PINV
  du = L_FIXED.shape[0]
  assert abs(np.trace(cov) / du - 1) < 0.02
  # ... with the shape of P^-1.
  assert _rel_err(cov, P_INV * du / np.trace(P_INV)) < 0.02


def test_pinv_step_uses_p_inverse_innovations():
  """From n_0 = 0, one step gives n_1 = b eps: cov b^2 c P^-1 (pinv) or b^2 I (before start)."""
  du, c, theta, sigma = 3, 0.7, 0.15, 0.2
  hp = _hp(ou_theta=theta, ou_sigma=sigma, pinv_temperature=c)
  _, b = exploration.ou_coefficients(theta, sigma)
  b2 = float(b) ** 2
  l_mat = jnp.asarray(L_FIXED)
  chains = 8 * N_CHAINS
  n1 = _run_chains("pinv", hp, du, 1, l_mat=l_mat, use_pinv=True, chains=chains)[0]
  cov = n1.T @ n1 / chains
  assert _rel_err(cov, b2 * c * P_INV) < 0.04
  n1 = _run_chains("pinv", hp, du, 1, l_mat=l_mat, use_pinv=jnp.asarray(False),
                   chains=chains)[0]
  cov = n1.T @ n1 / chains
  assert _rel_err(cov, b2 * np.eye(du)) < 0.04


def test_pinv_stationary_covariance():
  """The pinv OU process is stationary at sigma^2 / (2 theta) c P^-1."""
  du, c, theta, sigma = 3, 0.7, 0.5, 0.3
  hp = _hp(ou_theta=theta, ou_sigma=sigma, pinv_temperature=c)
  n = _run_chains("pinv", hp, du, 60, l_mat=jnp.asarray(L_FIXED))
  tail = n[-10:].reshape(-1, du)
  cov = tail.T @ tail / tail.shape[0]
  assert _rel_err(cov, sigma ** 2 / (2 * theta) * c * P_INV) < 0.05


# --- act ------------------------------------------------------------------------------


def test_act_clips_to_bounds():
  low, high = jnp.asarray([-1.0, -2.0, 0.0]), jnp.asarray([1.0, 0.5, 3.0])
  mu = jnp.asarray([0.9, -1.9, 1.0])
  n = jnp.asarray([1.0, -1.0, 0.5])
  u = np.asarray(exploration.act(mu, n, 0.3, low, high))
  np.testing.assert_allclose(u, [1.0, -2.0, 1.15], rtol=1e-6)
  rng = np.random.default_rng(0)
  for _ in range(20):
    n = jnp.asarray(rng.normal(size=3) * 10, jnp.float32)
    u = np.asarray(exploration.act(mu, n, 1.0, low, high))
    assert np.all(u >= np.asarray(low)) and np.all(u <= np.asarray(high))
  # Inside the bounds it is mu + noise_scale * n, unclipped.
  np.testing.assert_allclose(np.asarray(exploration.act(mu, jnp.zeros(3), 0.3, low, high)),
                             np.asarray(mu))


def test_boltzmann_draws_are_alpha_p_inverse_and_independent_over_t():
  """'boltzmann': n_t ~ N(0, alpha P^-1) afresh every step (no OU memory), the soft
  policy's deviation from mu."""
  alpha, du, steps = 0.3, L_FIXED.shape[0], 2
  n = _run_chains("boltzmann", _hp(), du, steps, l_mat=jnp.asarray(L_FIXED), alpha=alpha,
                  chains=50_000)
  for t in range(steps):
    cov = n[t].T @ n[t] / n.shape[1]
    assert _rel_err(cov, alpha * P_INV) < 0.03, (cov, alpha * P_INV)
  lag1 = n[0].T @ n[1] / n.shape[1]
  assert np.abs(lag1).max() < 0.03 * alpha * np.abs(P_INV).max()
