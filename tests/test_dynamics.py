"""The time-varying linear-Gaussian fit against a synthetic system with known F_t, f_t,
N_t (x64), and the prior's job: well-posed fits from 5 samples."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf.model_based import dynamics

DX, DU, T = 3, 2, 6


@pytest.fixture(autouse=True)
def _x64():
  with jax.enable_x64(True):
    yield


def true_system(key):
  """Stable random F_t, offsets f_t and noise covariances N_t: [T, ...] float64."""
  kF, kf, kN = jax.random.split(key, 3)
  F = 0.5 * jax.random.normal(kF, (T, DX, DX + DU), jnp.float64) / np.sqrt(DX + DU)
  f = jax.random.normal(kf, (T, DX), jnp.float64)
  A = 0.03 * jax.random.normal(kN, (T, DX, DX), jnp.float64)
  N = A @ jnp.swapaxes(A, 1, 2) + 1e-3 * jnp.eye(DX)[None]
  return F, f, N


def rollouts(key, system, n):
  """n episodes under random actions: x, u, x_next [n, T, .]."""
  F, f, N = system
  k0, ku, ke = jax.random.split(key, 3)
  x0 = 1.0 + 0.5 * jax.random.normal(k0, (n, DX), jnp.float64)
  u = jax.random.normal(ku, (n, T, DU), jnp.float64)
  eps = jax.random.normal(ke, (n, T, DX), jnp.float64)
  chol = jnp.linalg.cholesky(N)

  def step(x, inp):
    t, u_t, e_t = inp
    x_next = (jnp.einsum("ij,nj->ni", F[t], jnp.concatenate([x, u_t], -1)) + f[t][None]
              + e_t @ chol[t].T)
    return x_next, (x, x_next)

  _, (xs, x_next) = jax.lax.scan(step, x0, (jnp.arange(T), jnp.swapaxes(u, 0, 1),
                                            jnp.swapaxes(eps, 0, 1)))
  return jnp.swapaxes(xs, 0, 1), u, jnp.swapaxes(x_next, 0, 1)


def errors(n, seed=0):
  system = true_system(jax.random.PRNGKey(100))
  x, u, x_next = rollouts(jax.random.PRNGKey(seed), system, n)
  D = 2 * DX + DU
  m = dynamics.fit(x, u, x_next, jnp.ones((n, T)), dynamics.no_prior(D, jnp.float64))
  F, f, N = system
  return (float(jnp.max(jnp.abs(m.F - F))), float(jnp.max(jnp.abs(m.f - f))),
          float(jnp.max(jnp.abs(m.N - N)) / jnp.max(jnp.abs(N))), m)


def test_fit_recovers_known_system_and_error_falls_with_samples():
  e = {n: errors(n)[:3] for n in (20, 100, 1000)}
  for i in range(3):  # F, f and N errors each fall as N grows
    assert e[20][i] > e[100][i] > e[1000][i], e
  eF, ef, eN = e[1000]
  assert eF < 0.05 and ef < 0.1 and eN < 0.15, e[1000]
  m = errors(1000)[3]
  # Without a prior the fit is least squares with an intercept, and N_t the (biased)
  # residual covariance: compare with numpy's lstsq on the same data.
  x, u, x_next = rollouts(jax.random.PRNGKey(0), true_system(jax.random.PRNGKey(100)), 1000)
  m = dynamics.fit(x, u, x_next, jnp.ones((1000, T)), dynamics.no_prior(2 * DX + DU, jnp.float64),
                   reg=0.0)
  for t in range(T):
    Z = np.concatenate([x[:, t], u[:, t], np.ones((1000, 1))], 1)
    sol = np.linalg.lstsq(Z, np.asarray(x_next[:, t]), rcond=None)[0].T
    np.testing.assert_allclose(m.F[t], sol[:, :-1], atol=1e-9)
    np.testing.assert_allclose(m.f[t], sol[:, -1], atol=1e-9)
    resid = np.asarray(x_next[:, t]) - Z @ sol.T
    np.testing.assert_allclose(m.N[t], resid.T @ resid / 1000, atol=1e-12)
  assert m.F.dtype == jnp.float64  # x64 in, x64 out
  np.testing.assert_allclose(m.chol_N @ jnp.swapaxes(m.chol_N, 1, 2), m.N, atol=1e-12)


def test_five_samples_with_the_prior_stay_positive_definite_and_finite():
  n = 5
  system = true_system(jax.random.PRNGKey(100))
  x, u, x_next = rollouts(jax.random.PRNGKey(3), system, n)
  w = jnp.ones((n, T))
  D = 2 * DX + DU
  y = jnp.concatenate([x, u, x_next], -1).reshape(-1, D)
  prior = dynamics.pooled_prior(y, w.reshape(-1))
  m = dynamics.fit(x, u, x_next, w, prior)
  for leaf in m:
    assert bool(jnp.all(jnp.isfinite(leaf)))
  assert float(jnp.min(jnp.linalg.eigvalsh(m.N))) > 0
  # The posterior's [x; u] block is well conditioned: the gains stay bounded.
  assert float(jnp.max(jnp.abs(m.F))) < 10


def test_zero_weight_samples_are_ignored_and_empty_steps_fall_back_to_the_prior():
  n = 40
  system = true_system(jax.random.PRNGKey(100))
  x, u, x_next = rollouts(jax.random.PRNGKey(4), system, n)
  D = 2 * DX + DU
  prior = dynamics.pooled_prior(jnp.concatenate([x, u, x_next], -1).reshape(-1, D),
                                jnp.ones(n * T))
  w = jnp.ones((n, T)).at[30:].set(0.0).at[:, T - 1].set(0.0)
  masked = dynamics.fit(x, u, x_next, w, prior)
  # Garbage in the masked rows changes nothing.
  junk = x.at[30:].set(1e6)
  np.testing.assert_allclose(dynamics.fit(junk, u, x_next, w, prior).F, masked.F, atol=1e-9)
  subset = dynamics.fit(x[:30, :T - 1], u[:30, :T - 1], x_next[:30, :T - 1],
                        jnp.ones((30, T - 1)), prior)
  np.testing.assert_allclose(masked.F[:T - 1], subset.F, atol=1e-9)
  # A step with no samples is the prior's conditional: finite and positive definite.
  assert bool(jnp.all(jnp.isfinite(masked.F[T - 1])))
  assert float(jnp.min(jnp.linalg.eigvalsh(masked.N[T - 1]))) > 0


def test_sampling_matches_the_model_moments():
  m = errors(1000)[3]
  x, u, t = jnp.ones(DX), jnp.ones(DU), 2
  keys = jax.random.split(jax.random.PRNGKey(0), 20000)
  s = jax.vmap(lambda k: dynamics.sample(m, k, x, u, t))(keys)
  np.testing.assert_allclose(s.mean(0), dynamics.predict(m, x, u, t), atol=0.01)
  np.testing.assert_allclose(jnp.cov(s.T), m.N[t], atol=0.01 * float(jnp.max(m.N[t])) + 1e-4)


def test_linearise_is_exact_on_a_linear_system_and_ilqg_on_it_is_ilqg_on_F():
  """iLQG on a known model linearised at B's samples: on linear dynamics the Jacobians
  are F_t, the offsets f_t, nothing is left for N_t, and the iLQG step equals the step on
  the exact F_t, f_t."""
  from jaxnaf.model_based import ilqg

  F, f, _ = true_system(jax.random.PRNGKey(100))
  x, u, _ = rollouts(jax.random.PRNGKey(7), true_system(jax.random.PRNGKey(100)), 6)
  w = jnp.ones((6, T)).at[5, 3:].set(0.0)
  mean_fn = lambda x, u, t: F[t] @ jnp.concatenate([x, u]) + f[t]  # noqa: E731
  lin = jax.jit(lambda x, u, w: dynamics.linearise(mean_fn, x, u, w))(x, u, w)
  np.testing.assert_allclose(lin.F, F, atol=1e-12)
  np.testing.assert_allclose(lin.f, f, atol=1e-12)
  np.testing.assert_allclose(lin.N, 1e-6 * np.broadcast_to(np.eye(DX), lin.N.shape), atol=1e-12)
  exact = lin._replace(F=F, f=f)
  C = jnp.broadcast_to(jnp.eye(DX + DU), (T, DX + DU, DX + DU))
  c = 0.1 * jnp.ones((T, DX + DU))
  prev = ilqg.initial_controller(T, DX, DU, 1.0, jnp.float64)
  step = jax.jit(lambda m: ilqg.step(m, C, c, prev, jnp.asarray(1.0), 0.2))  # one compile
  a, b = step(lin), step(exact)
  jax.tree.map(lambda p, q: np.testing.assert_allclose(p, q, rtol=1e-9, atol=1e-12), a, b)


def test_linearise_matches_finite_differences_on_a_nonlinear_system():
  """A pendulum-like nonlinear step: F_t is the average of the Jacobians at step t's
  samples (central differences, x64), f_t the matching offset, N_t their scatter."""
  dt = 0.1

  def mean_fn(x, u, t, np=jnp):  # jnp for linearise, numpy for the differences
    th, om = x[0], x[1]
    return np.stack([th + dt * om, om + dt * (-9.8 * np.sin(th) + (1 + 0.1 * t) * u[0])])

  n, T_ = 5, 4
  k1, k2 = jax.random.split(jax.random.PRNGKey(8))
  x = jax.random.normal(k1, (n, T_, 2), jnp.float64)
  u = jax.random.normal(k2, (n, T_, 1), jnp.float64)
  w = jnp.ones((n, T_))
  lin = jax.jit(lambda x, u, w: dynamics.linearise(mean_fn, x, u, w))(x, u, w)
  x, u = np.asarray(x), np.asarray(u)
  eps = 1e-6
  for t in range(T_):
    J = []
    for i in range(n):
      z = np.concatenate([x[i, t], u[i, t]])
      cols = []
      for j in range(3):
        e = np.zeros(3)
        e[j] = eps
        hi, lo = (mean_fn(z[:2] + s * e[:2], z[2:] + s * e[2:], t, np) for s in (1, -1))
        cols.append((hi - lo) / (2 * eps))
      J.append(np.stack(cols, 1))
    np.testing.assert_allclose(lin.F[t], np.mean(J, 0), atol=1e-8)
    xu = np.concatenate([x[:, t], u[:, t]], -1)
    y = np.stack([mean_fn(xu[i, :2], xu[i, 2:], t, np) for i in range(n)])
    f_t = np.mean([y[i] - J[i] @ xu[i] for i in range(n)], 0)
    np.testing.assert_allclose(lin.f[t], f_t, atol=1e-8)
    resid = y - xu @ np.asarray(lin.F[t]).T - f_t
    # theta' is linear in (theta, omega): its residual is 0 and the floor (1e-6) holds it up.
    np.testing.assert_allclose(lin.N[t], dynamics.floor_eigenvalues(resid.T @ resid / n, 1e-6),
                               rtol=1e-6, atol=1e-10)


def _pendulum_samples(dtype):
  """A pendulum-like nonlinear step and 5 x 4 samples of (x, u) for it."""
  def mean_fn(x, u, t):
    th, om = x[0], x[1]
    return jnp.stack([th + 0.1 * om, om + 0.1 * (-9.8 * jnp.sin(th) + (1 + 0.1 * t) * u[0])])

  k1, k2 = jax.random.split(jax.random.PRNGKey(8))
  x = 2.0 * jax.random.normal(k1, (5, 4, 2), dtype)
  u = jax.random.normal(k2, (5, 4, 1), dtype)
  return mean_fn, x, u, jnp.ones((5, 4), dtype).at[4, 2:].set(0.0)


@pytest.mark.parametrize("dtype, atol", [(jnp.float64, 1e-9), (jnp.float32, 2e-4)])
def test_linearise_by_differences_matches_jacfwd(dtype, atol):
  """Central differences (one batched call) against forward mode: F, f and N agree to the
  differences' truncation and rounding error, ~1e-10 in float64 (step ~6e-6 relative),
  ~1e-4 in float32 (step ~5e-3), on a model with curvature (sin)."""
  mean_fn, x, u, w = _pendulum_samples(dtype)
  lin = {j: jax.jit(lambda x, u, w, j=j: dynamics.linearise(mean_fn, x, u, w, jacobian=j))(
      x, u, w) for j in ("jacfwd", "fd")}
  assert lin["fd"].F.dtype == dtype
  for name in ("F", "f", "N"):
    a, b = getattr(lin["fd"], name), getattr(lin["jacfwd"], name)
    np.testing.assert_allclose(a, b, atol=atol * max(1.0, float(jnp.abs(b).max())))
  # Not vacuous: the Jacobian varies with the state (the samples' F is no constant).
  assert float(jnp.std(lin["jacfwd"].F[:, 1, 0])) > 0.1


def test_fd_jacobian_is_exact_on_a_linear_map_and_returns_the_values():
  """On a linear map the differences are exact up to rounding; y is fn at the points."""
  A = jax.random.normal(jax.random.PRNGKey(3), (4, 3), jnp.float64)
  z = jax.random.normal(jax.random.PRNGKey(4), (7, 3), jnp.float64)
  t = jnp.arange(7)
  y, J = dynamics.fd_jacobian(lambda z, t: A @ z + t, z, t)
  np.testing.assert_allclose(J, np.broadcast_to(A, (7, 4, 3)), atol=1e-9)
  np.testing.assert_allclose(y, z @ A.T + t[:, None], atol=1e-12)


def test_linearise_rejects_an_unknown_jacobian():
  mean_fn, x, u, w = _pendulum_samples(jnp.float64)
  with pytest.raises(ValueError, match="jacobian: expected 'jacfwd' or 'fd', got 'bfgs'"):
    dynamics.linearise(mean_fn, x, u, w, jacobian="bfgs")
