"""iLQG against answers known in closed form (x64): LQR from an independent Riccati
recursion, the trust region's limits, the KL dual search, the Q_uu fix-up, the exact
expansion of a quadratic cost."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf.model_based import dynamics, ilqg

DX, DU, T = 3, 2, 12


@pytest.fixture(autouse=True)
def _x64():
  with jax.enable_x64(True):
    yield


def random_problem(seed, T=T):
  """Linear-Gaussian dynamics and a convex quadratic cost, float64."""
  r = np.random.default_rng(seed)
  A = np.eye(DX) + 0.1 * r.standard_normal((T, DX, DX))
  B = 0.5 * r.standard_normal((T, DX, DU))
  F = np.concatenate([A, B], -1)
  f = 0.1 * r.standard_normal((T, DX))
  G = r.standard_normal((T, DX + DU, DX + DU))
  C = G @ np.swapaxes(G, 1, 2) / (DX + DU) + 0.1 * np.eye(DX + DU)
  c = r.standard_normal((T, DX + DU))
  W = 0.05 * r.standard_normal((T, DX, DX))
  N = W @ np.swapaxes(W, 1, 2) + 1e-3 * np.eye(DX)
  model = dynamics.LinearGaussian(F, f, N, np.linalg.cholesky(N), r.standard_normal(DX),
                                  0.1 * np.eye(DX))
  return jax.tree.map(jnp.asarray, model), jnp.asarray(C), jnp.asarray(c)


def riccati(A, B, f, Qx, Qxu, R, qx, ru):
  """Finite-horizon LQR for x' = A x + B u + f and stage cost
  1/2 x'Qx x + x'Qxu u + 1/2 u'R u + qx'x + ru'u, written with (A, B) apart.
  Returns gains L_t, offsets l_t (u = L x + l) and the value's quadratic and linear terms."""
  P, p = np.zeros((DX, DX)), np.zeros(DX)  # value at t + 1
  out = []
  for t in reversed(range(len(A))):
    H = R[t] + B[t].T @ P @ B[t]
    G = Qxu[t].T + B[t].T @ P @ A[t]
    h = ru[t] + B[t].T @ (p + P @ f[t])
    L, l = -np.linalg.solve(H, G), -np.linalg.solve(H, h)
    P, p = (Qx[t] + A[t].T @ P @ A[t] - G.T @ np.linalg.solve(H, G),
            qx[t] + A[t].T @ (p + P @ f[t]) + G.T @ l)
    out.append((L, l, P, p))
  return [np.array([o[i] for o in out[::-1]]) for i in range(4)]


def test_backward_pass_without_kl_is_lqr():
  model, C, c = random_problem(0)
  F, f = np.asarray(model.F), np.asarray(model.f)
  A, B = F[:, :, :DX], F[:, :, DX:]
  C, c = np.asarray(C), np.asarray(c)
  L, l, P, p = riccati(A, B, f, C[:, :DX, :DX], C[:, :DX, DX:], C[:, DX:, DX:], c[:, :DX],
                       c[:, DX:])
  out = jax.jit(ilqg.backward, static_argnums=4)(model.F, model.f, jnp.asarray(C),
                                                 jnp.asarray(c), DX)
  assert bool(out.ok)
  np.testing.assert_allclose(out.controller.K, L, atol=1e-8, rtol=0)
  np.testing.assert_allclose(out.controller.k, l, atol=1e-8, rtol=0)
  np.testing.assert_allclose(out.V_xx, P, atol=1e-8, rtol=0)
  np.testing.assert_allclose(out.V_x, p, atol=1e-8, rtol=0)
  # S = Q_uu^-1 and its Cholesky factor are consistent.
  S = out.controller.S
  np.testing.assert_allclose(out.controller.chol_S @ jnp.swapaxes(out.controller.chol_S, 1, 2),
                             S, atol=1e-10)
  np.testing.assert_allclose(S @ out.controller.inv_S, np.broadcast_to(np.eye(DU), S.shape),
                             atol=1e-8)


def test_backward_pass_is_one_scan():
  """No Python loop over t: the program's size does not depend on T."""
  sizes = []
  for horizon in (4, 40):
    model, C, c = random_problem(1, horizon)
    jaxpr = jax.make_jaxpr(lambda F, f, C, c: ilqg.backward(F, f, C, c, DX))(
        model.F, model.f, C, c)
    assert any(e.primitive.name == "scan" for e in jaxpr.jaxpr.eqns)
    sizes.append(len(jaxpr.jaxpr.eqns))
  assert sizes[0] == sizes[1]


def previous_controller(seed):
  """A non-trivial linear-Gaussian controller to be near."""
  r = np.random.default_rng(seed)
  K = 0.3 * r.standard_normal((T, DU, DX))
  k = 0.3 * r.standard_normal((T, DU))
  W = r.standard_normal((T, DU, DU))
  S = W @ np.swapaxes(W, 1, 2) / DU + 0.2 * np.eye(DU)
  return ilqg.controller_from(jnp.asarray(K), jnp.asarray(k), jnp.asarray(S))


def test_huge_eta_returns_the_previous_controller():
  model, C, c = random_problem(2)
  prev = previous_controller(3)
  Ca, ca = ilqg.augmented_cost(C, c, prev, jnp.asarray(1e14))
  out = ilqg.backward(model.F, model.f, Ca, ca, DX)
  np.testing.assert_allclose(out.controller.K, prev.K, atol=1e-8)
  np.testing.assert_allclose(out.controller.k, prev.k, atol=1e-8)
  np.testing.assert_allclose(out.controller.S, prev.S, atol=1e-8)


def test_dual_search_hits_the_kl_step():
  model, C, c = random_problem(4)
  prev = ilqg.initial_controller(T, DX, DU, 1.0, jnp.float64)
  for kl_step in (0.05, 0.2, 1.0):
    ctrl, info = jax.jit(ilqg.step, static_argnums=6)(model, C, c, prev, 1.0, kl_step, 50)
    eps = kl_step * T
    assert bool(info.converged), info
    assert abs(float(info.kl) - eps) < 0.1 * eps
    mu, sigma = ilqg.forward(model.F, model.f, model.N, model.x0_mu, model.x0_sigma, ctrl)
    np.testing.assert_allclose(jnp.sum(ilqg.kl_divergence(ctrl, prev, mu, sigma)), info.kl,
                               rtol=1e-8)


def test_kl_matches_monte_carlo():
  """The closed-form expected KL against sampling x ~ N(mu, Sigma) at one t."""
  model, C, c = random_problem(5)
  prev, new = previous_controller(6), previous_controller(7)
  mu, sigma = ilqg.forward(model.F, model.f, model.N, model.x0_mu, model.x0_sigma, new)
  kl = ilqg.kl_divergence(new, prev, mu, sigma)
  t = 3
  xs = np.random.default_rng(0).multivariate_normal(mu[t], sigma[t], 200_000)

  def kl_gauss(m1, S1, m0, S0):  # KL(N(m1, S1) || N(m0, S0))
    iS0 = np.linalg.inv(S0)
    d = m0 - m1
    return 0.5 * (np.trace(iS0 @ S1) + np.einsum("ni,ij,nj->n", d, iS0, d) - DU
                  + np.log(np.linalg.det(S0) / np.linalg.det(S1)))

  m_new = xs @ np.asarray(new.K[t]).T + np.asarray(new.k[t])
  m_prev = xs @ np.asarray(prev.K[t]).T + np.asarray(prev.k[t])
  mc = kl_gauss(m_new, np.asarray(new.S[t]), m_prev, np.asarray(prev.S[t])).mean()
  np.testing.assert_allclose(float(kl[t]), mc, rtol=0.02)


def test_non_positive_definite_q_uu_is_repaired():
  model, C, c = random_problem(8)
  # A cost that rewards large actions: concave in u, so Q_uu < 0 at small eta.
  C = C.at[:, DX:, DX:].add(-5.0 * jnp.eye(DU))
  prev = ilqg.initial_controller(T, DX, DU, 1.0, jnp.float64)
  bare = ilqg.backward(model.F, model.f, C, c, DX)
  assert not bool(bare.ok)
  eta, res = ilqg.solve_eta(model.F, model.f, C, c, prev, jnp.asarray(1e-3), DX)
  assert bool(res.ok) and float(eta) > 1e-3
  for leaf in res.controller:
    assert bool(jnp.all(jnp.isfinite(leaf)))
  ctrl, info = ilqg.step(model, C, c, prev, 1e-3, 0.2)
  for leaf in ctrl:
    assert bool(jnp.all(jnp.isfinite(leaf)))
  assert np.isfinite(float(info.kl))


def test_quadratic_expansion_of_a_quadratic_cost_is_exact():
  r = np.random.default_rng(9)
  H = jnp.asarray(r.standard_normal((T, DX + DU, DX + DU)))
  H = H + jnp.swapaxes(H, 1, 2)
  g = jnp.asarray(r.standard_normal((T, DX + DU)))

  def cost_t(xu, t):
    return 0.5 * xu @ H[t] @ xu + g[t] @ xu + 3.0

  xu = jnp.asarray(r.standard_normal((7, T, DX + DU)))
  C, c = ilqg.quadratic_cost(cost_t, xu, jnp.arange(T))
  np.testing.assert_allclose(C, H, atol=1e-10)
  np.testing.assert_allclose(c, g, atol=1e-10)
