"""Time-varying linear-Gaussian dynamics, fitted per time step (paper 5.3, as in GPS).

    p_t(x_{t+1} | x_t, u_t) = N(F_t [x_t; u_t] + f_t, N_t),   t = 0 .. T-1

For each t the N samples y_i = [x_t; u_t; x_{t+1}] give an empirical mean mu_hat and
(biased) covariance S; with a normal-inverse-Wishart prior (mu0, Phi, m, n0)

    Sigma = [N S + Phi + N m / (N + m) (mu_hat - mu0)(mu_hat - mu0)^T] / (N + n0),

then reg * I on the diagonal and conditioning on [x; u] give F_t, f_t, N_t. The fit is one
function of one time step, `vmap`ped over t; samples carry 0/1 weights, so episodes that
terminated early simply contribute nothing at later t (a step with no samples falls back
to the prior).

The prior: with n = 5 episodes a step has 5 samples in D = 2 dx + du (28 on reacher)
dimensions, so S has rank <= 4 and the prior is what makes Sigma full rank. GPS fits a GMM
over the (x, u, x') tuples of recent iterations and takes the cluster-weighted moments at
each t (`gmm.py`, `--prior gmm`: one prior per t). The default (`pooled_prior`) is its
one-cluster case, the moments of all samples pooled over t (the current and the previous
batch of episodes): a global linear model that the per-t fits shrink towards, with no EM
inside the compiled step and one [D, D] covariance per refit. The weights follow GPS:
m = 1 and n0 = max(N_pool - 2 - D, 1) / N_pool, both times `strength` (1 = one sample).

`linearise` gives the same model form for dynamics known as a function (the simulator,
an NN): their Jacobians at the buffer's samples (forward mode, or central differences in
one batched call), for iLQG on any model.

All functions are pure and follow their inputs' dtype (x64-safe).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Prior(NamedTuple):
  mu0: jax.Array  # [D], D = dx + du + dx
  Phi: jax.Array  # [D, D] prior scatter
  m: jax.Array  # [] weight of mu0
  n0: jax.Array  # [] weight of Phi


class LinearGaussian(NamedTuple):
  F: jax.Array  # [T, dx, dx + du]
  f: jax.Array  # [T, dx]
  N: jax.Array  # [T, dx, dx] noise covariance
  chol_N: jax.Array  # [T, dx, dx] lower Cholesky factor of N_t (for sampling)
  x0_mu: jax.Array  # [dx] initial-state mean
  x0_sigma: jax.Array  # [dx, dx] initial-state covariance (diagonal, floored)


def empty(T: int, dx: int, du: int, dtype=jnp.float32) -> LinearGaussian:
  """A placeholder of the right shapes (x_{t+1} = 0 + N(0, I)) before the first fit."""
  eye = jnp.broadcast_to(jnp.eye(dx, dtype=dtype), (T, dx, dx))
  return LinearGaussian(jnp.zeros((T, dx, dx + du), dtype), jnp.zeros((T, dx), dtype), eye, eye,
                        jnp.zeros(dx, dtype), jnp.eye(dx, dtype=dtype))


def moments(y: jax.Array, w: jax.Array):
  """Weighted count, mean and biased covariance of samples. y: [N, D], w: [N] in {0, 1}."""
  count = jnp.sum(w)
  mean = jnp.sum(w[:, None] * y, 0) / jnp.maximum(count, 1)
  d = (y - mean[None]) * w[:, None]
  cov = d.T @ d / jnp.maximum(count, 1)
  return count, mean, cov


def pooled_prior(y: jax.Array, w: jax.Array, strength: float = 1.0) -> Prior:
  """The one-cluster GMM prior from samples pooled over t. y: [M, D], w: [M]."""
  count, mu0, cov = moments(y, w)
  D = y.shape[-1]
  n0 = jnp.maximum(count - 2 - D, 1.0) / jnp.maximum(count, 1)
  m = jnp.ones((), y.dtype)
  return Prior(mu0, strength * m * cov, strength * m, strength * n0)


def no_prior(D: int, dtype=jnp.float32) -> Prior:
  """Plain maximum likelihood: Sigma = S."""
  z = jnp.zeros((), dtype)
  return Prior(jnp.zeros(D, dtype), jnp.zeros((D, D), dtype), z, z)


def _sym(a):
  return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def fit_step(y: jax.Array, w: jax.Array, prior: Prior, dx: int, du: int, reg: float = 1e-6):
  """(F_t, f_t, N_t) from one step's samples. y: [N, D] = [x; u; x'], w: [N]."""
  n, mu_hat, S = moments(y, w)
  d = mu_hat - prior.mu0
  sigma = (n * S + prior.Phi + (n * prior.m / jnp.maximum(n + prior.m, 1e-12)) * jnp.outer(d, d))
  sigma = _sym(sigma / jnp.maximum(n + prior.n0, 1e-12))
  # reg on [x; u] keeps the conditioning solvable (GPS's sig_reg); on x' it keeps N_t
  # positive definite where a state coordinate never moves (reacher's fixed target).
  sigma = sigma + reg * jnp.eye(sigma.shape[0], dtype=sigma.dtype)
  mu = jnp.where(n > 0, mu_hat, prior.mu0)
  it = dx + du
  s_in, s_cross, s_out = sigma[:it, :it], sigma[:it, it:], sigma[it:, it:]
  chol_in = jax.scipy.linalg.cho_factor(s_in, lower=True)
  F = jax.scipy.linalg.cho_solve(chol_in, s_cross).T  # [dx, dx + du]
  f = mu[it:] - F @ mu[:it]
  N = _sym(s_out - F @ s_in @ F.T)
  return F, f, N


def floor_eigenvalues(N: jax.Array, reg: float) -> jax.Array:
  """N with eigenvalues raised to at least max(reg, 1e-6 lambda_max): [..., d, d].

  The Schur complement loses definiteness to rounding in float32 (a constant state
  coordinate leaves an eigenvalue of ~reg), and a failed Cholesky would make every
  sampled state NaN.
  """
  lam, V = jnp.linalg.eigh(N)
  floor = jnp.maximum(reg, 1e-6 * lam[..., -1:])
  return _sym((V * jnp.maximum(lam, floor)[..., None, :]) @ jnp.swapaxes(V, -1, -2))


def fit(x: jax.Array, u: jax.Array, x_next: jax.Array, w: jax.Array, prior: Prior,
        reg: float = 1e-6) -> LinearGaussian:
  """Fits every t at once. x, x_next: [N, T, dx]; u: [N, T, du]; w: [N, T] in {0, 1};
  prior: one for every t (mu0 [D]) or one per t (leading [T] leaves: gmm.priors)."""
  dx, du = x.shape[-1], u.shape[-1]
  y = jnp.concatenate([x, u, x_next], -1)  # [N, T, D]
  per_t = 0 if prior.mu0.ndim == 2 else None
  F, f, N = jax.vmap(lambda yt, wt, p: fit_step(yt, wt, p, dx, du, reg),
                     in_axes=(1, 1, per_t))(y, w, prior)
  N = floor_eigenvalues(N, reg)
  return LinearGaussian(F, f, N, jnp.linalg.cholesky(N), *initial_state(x, w))


def initial_state(x: jax.Array, w: jax.Array):
  """x_0's sample mean [dx] and diagonal covariance [dx, dx], floored at 1e-6."""
  _, x0_mu, x0_cov = moments(x[:, 0], w[:, 0])
  return x0_mu, jnp.diag(jnp.maximum(jnp.diag(x0_cov), 1e-6))


def predict(model: LinearGaussian, x: jax.Array, u: jax.Array, t: jax.Array) -> jax.Array:
  """Mean of x_{t+1}: F_t [x; u] + f_t. x: [dx], u: [du], t: [] int."""
  return model.F[t] @ jnp.concatenate([x, u]) + model.f[t]


def sample(model: LinearGaussian, key: jax.Array, x: jax.Array, u: jax.Array,
           t: jax.Array) -> jax.Array:
  """x_{t+1} ~ N(F_t [x; u] + f_t, N_t). x: [dx], u: [du], t: [] int."""
  eps = jax.random.normal(key, x.shape, x.dtype)
  return predict(model, x, u, t) + model.chol_N[t] @ eps


def linearise(mean_fn: Callable, x: jax.Array, u: jax.Array, w: jax.Array,
              reg: float = 1e-6, jacobian: str = "jacfwd") -> LinearGaussian:
  """A time-varying linear-Gaussian model of a known mean dynamics x' = mean_fn(x, u, t)
  (the simulator, an NN), for iLQG on models that are not linear. At each t: the
  Jacobian J_i = d mean_fn / d[x; u] at every sample i of the buffer, averaged over the
  samples as the cost expansion averages its Hessians, F_t = mean_i J_i and
  f_t = mean_i (x'_i - J_i [x_i; u_i]) with x'_i = mean_fn(x_i, u_i, t), so the model is
  exact wherever mean_fn is linear; N_t is the scatter of the x'_i around F_t, f_t (what
  the linearisation misses), floored as the fit's is.
  jacobian: "jacfwd" (forward mode, exact) or "fd" (central differences, `fd_jacobian`:
  one vmapped call of mean_fn, a program the size of the primal's).
  x: [N, T, dx]; u: [N, T, du]; w: [N, T] in {0, 1}."""
  T, dx = x.shape[1], x.shape[-1]
  xu = jnp.concatenate([x, u], -1)  # [N, T, dx + du]
  ts = jnp.broadcast_to(jnp.arange(T)[None], w.shape)
  if jacobian == "fd":
    fn = lambda z, t: mean_fn(z[:dx], z[dx:], t)  # noqa: E731
    y, J = fd_jacobian(fn, xu.reshape(-1, xu.shape[-1]), ts.reshape(-1))
    y, J = y.reshape(xu.shape[:2] + y.shape[1:]), J.reshape(xu.shape[:2] + J.shape[1:])
  elif jacobian == "jacfwd":
    def at(xu_i, t):
      fn = lambda z: mean_fn(z[:dx], z[dx:], t)  # noqa: E731
      return fn(xu_i), jax.jacfwd(fn)(xu_i)

    y, J = jax.vmap(jax.vmap(at))(xu, ts)  # [N, T, dx], [N, T, dx, dx + du]
  else:
    raise ValueError(f"jacobian: expected 'jacfwd' or 'fd', got {jacobian!r}")
  count = jnp.maximum(jnp.sum(w, 0), 1.0)  # [T]
  F = jnp.einsum("nt,ntij->tij", w, J) / count[:, None, None]
  f = jnp.einsum("nt,nti->ti", w, y - jnp.einsum("ntij,ntj->nti", J, xu)) / count[:, None]
  resid = (y - jnp.einsum("tij,ntj->nti", F, xu) - f[None]) * w[..., None]
  N = floor_eigenvalues(jnp.einsum("nti,ntj->tij", resid, resid) / count[:, None, None], reg)
  return LinearGaussian(F, f, N, jnp.linalg.cholesky(N), *initial_state(x, w))


def fd_jacobian(fn: Callable, z: jax.Array, t: jax.Array):
  """fn and its Jacobian by central differences at M points, in one vmapped call of fn
  over the M (1 + 2 d) evaluations: (y [M, do], J [M, do, d]).

  fn: (z [d], t [] int) -> [do]; z: [M, d]; t: [M]. The step per coordinate is
  h_j = eps^(1/3) (1 + |z_j|) (eps of z's dtype: ~5e-3 relative in float32, ~6e-6 in
  float64), which balances rounding (eps / h) against truncation (h^2 times fn's third
  derivative) where fn is smooth; across a kink (a contact starting) it gives the
  secant, where jacfwd gives one side's slope.
  """
  M, d = z.shape
  h = jnp.finfo(z.dtype).eps ** (1.0 / 3.0) * (1.0 + jnp.abs(z))  # [M, d]
  steps = h[:, None, :] * jnp.eye(d, dtype=z.dtype)[None]  # [M, d, d]
  pts = jnp.concatenate([z[:, None], z[:, None] + steps, z[:, None] - steps], 1)  # [M, 1+2d, d]
  out = jax.vmap(fn)(pts.reshape(-1, d), jnp.repeat(t, 1 + 2 * d))
  out = out.reshape(M, 1 + 2 * d, -1)
  J = (out[:, 1:1 + d] - out[:, 1 + d:]) / (2.0 * h[:, :, None])  # [M, d, do]
  return out[:, 0], jnp.swapaxes(J, 1, 2)
