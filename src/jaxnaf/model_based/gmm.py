"""A Gaussian mixture over pooled (x_t, u_t, x_{t+1}) samples: GPS's dynamics prior.

The fitted model's prior (dynamics.py) is a normal-inverse-Wishart at each t. With one
cluster it is the moments of every sample pooled over t, one global linear model; GPS
(Levine et al. 2016, appendix A.3) fits a GMM to the pooled samples instead and takes the
prior at t from the clusters step t's samples belong to, so a system whose dynamics
change with t (contacts, joint limits, a task's phases) shrinks each step's fit towards
the locally right linear model.

    EM (`fit`): K clusters, initialised from a random assignment of the samples (key), then
      `iterations` E and M steps under `lax.fori_loop`. As GPS does, EM stops where the
      log-likelihood decreases or changes by less than 1e-5 of itself (here: the later
      iterations leave the mixture as it is) and reboots a cluster whose mass falls under
      1e-4 / K. It works on the samples standardised per coordinate (a GMM maps exactly
      under that affine change) and floors every covariance's eigenvalues at
      max(1e-6, 1e-6 lambda_max) there: GPS adds 1e-6 I in raw units and float64; in
      float32 a cluster with fewer samples than D dimensions, or a coordinate that never
      moves (a fixed target), otherwise fails its Cholesky and turns the prior NaN.
    The prior at t (`prior_at`): cluster weights averaged over step t's samples, the
      mixture's moments under them (mu0, Phi), m = 1 and n0 = (N - 2 - D) / N for N pooled
      samples (floored at 1 / N), both times `strength`; a step without samples takes the
      mixture's own masses.

K follows GPS: max(2, min(max_clusters, floor(N / min_samples))) with N the samples it
may hold (static, so the number of clusters is part of the program's shape). Samples
carry 0/1 weights; those with weight 0 take no part. Pure functions; x64-safe.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnaf.model_based import dynamics

MIN_SAMPLES = 20  # per cluster (GPS's DYN_PRIOR_GMM)
MAX_CLUSTERS = 50
ITERATIONS = 100  # GPS's GMM.update default
TOL = 1e-5  # relative change of the log-likelihood that ends EM
REG = 1e-6  # eigenvalue floor of every cluster covariance, in standardised units


class Mixture(NamedTuple):
  """K clusters over standardised samples z = (y - shift) / scale."""

  logmass: jax.Array  # [K] log cluster weights
  mu: jax.Array  # [K, D] in z
  sigma: jax.Array  # [K, D, D] in z
  shift: jax.Array  # [D]
  scale: jax.Array  # [D]


def clusters(n_samples: int, max_clusters: int = MAX_CLUSTERS,
             min_samples: int = MIN_SAMPLES) -> int:
  """GPS's rule for K, from the (static) number of samples the data may hold."""
  return int(max(2, min(max_clusters, n_samples // min_samples)))


def standardise(g: Mixture, y: jax.Array) -> jax.Array:
  return (y - g.shift[None]) / g.scale[None]


def log_joint(g: Mixture, z: jax.Array) -> jax.Array:
  """log pi_k + log N(z_i; mu_k, Sigma_k): [N, K]. z: [N, D] standardised samples."""
  D = z.shape[-1]
  chol = jnp.linalg.cholesky(g.sigma)  # [K, D, D]
  diff = z[None] - g.mu[:, None]  # [K, N, D]
  z = jax.scipy.linalg.solve_triangular(chol, jnp.swapaxes(diff, -1, -2), lower=True)
  half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)  # [K]
  logp = -0.5 * jnp.sum(z**2, -2) - half_logdet[:, None] - 0.5 * D * jnp.log(2 * jnp.pi)
  return logp.T + g.logmass[None]  # [N, K]


def _m_step(resp: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Means and covariances from per-cluster normalised weights resp: [N, K]; each
  covariance's eigenvalues floored at max(REG, 1e-6 lambda_max) (GPS's eigreg)."""
  mu = resp.T @ z  # [K, D]
  d = z[None] - mu[:, None]  # [K, N, D]: centred first, which float32 needs
  sigma = jnp.einsum("nk,kni,knj->kij", resp, d, d)
  return mu, dynamics.floor_eigenvalues(sigma, REG)


def init(key: jax.Array, z: jax.Array, w: jax.Array, K: int):
  """Each sample to a uniformly random cluster; each cluster's mean and 1/K of its
  scatter (+ 2 REG I, floored as in EM), equal masses (GPS's initialisation).
  z: [N, D], w: [N]."""
  idx = jax.random.randint(key, (z.shape[0],), 0, K)
  member = jax.nn.one_hot(idx, K, dtype=z.dtype) * w[:, None]  # [N, K]
  count = jnp.sum(member, 0)
  mu = member.T @ z / jnp.maximum(count, 1)[:, None]
  d = z[None] - mu[:, None]  # [K, N, D]
  scatter = jnp.einsum("nk,kni,knj->kij", member, d, d)
  sigma = scatter / K + 2 * REG * jnp.eye(z.shape[-1], dtype=z.dtype)[None]
  return jnp.full((K,), -jnp.log(K), z.dtype), mu, dynamics.floor_eigenvalues(sigma, REG)


def fit(key: jax.Array, y: jax.Array, w: jax.Array, K: int,
        iterations: int = ITERATIONS) -> Mixture:
  """EM on the weighted samples y: [N, D], w: [N] in {0, 1} -> a mixture of K."""
  n = jnp.maximum(jnp.sum(w), 1)
  valid = w > 0
  shift = jnp.sum(w[:, None] * y, 0) / n
  std = jnp.sqrt(jnp.sum(w[:, None] * (y - shift[None]) ** 2, 0) / n)
  scale = jnp.maximum(std, 1e-6 * jnp.maximum(jnp.max(std), 1e-12))  # constant coordinates
  z = (y - shift[None]) / scale[None]

  def em(_, carry):
    g, prev_ll, done = carry
    logobs = log_joint(g, z)  # [N, K]
    lognorm = jax.scipy.special.logsumexp(logobs, -1, keepdims=True)
    ll = jnp.sum(jnp.where(valid, lognorm[:, 0], 0.0))
    # GPS breaks before the M-step where ll fell or barely moved.
    done = done | (ll < prev_ll) | (jnp.abs(ll - prev_ll) < TOL * jnp.abs(prev_ll))
    r = jnp.where(valid[:, None], jnp.exp(logobs - lognorm), 0.0)  # of the valid samples
    mass = jnp.sum(r, 0) / n
    resp = r / jnp.maximum(jnp.sum(r, 0), 1e-30)[None]
    # A cluster left with (almost) nothing restarts from all the data, equally weighted.
    small = mass < 1e-4 / K
    resp = jnp.where(small[None], (w / n)[:, None], resp)
    mu, sigma = _m_step(resp, z)
    new = Mixture(jnp.log(jnp.maximum(mass, 1e-30)), mu, sigma, shift, scale)
    g = jax.tree.map(lambda a, b: jnp.where(done, a, b), g, new)
    return g, jnp.where(done, prev_ll, ll), done

  g0 = Mixture(*init(key, z, w, K), shift, scale)
  start = (g0, jnp.asarray(-jnp.inf, z.dtype), jnp.zeros((), bool))
  return jax.lax.fori_loop(0, iterations, em, start)[0]


def weights(g: Mixture, y: jax.Array, w: jax.Array) -> jax.Array:
  """The clusters' weights for a set of samples: their responsibilities averaged over
  the valid ones (the mixture's masses where there are none): [K]."""
  logobs = log_joint(g, standardise(g, y))
  r = jnp.exp(logobs - jax.scipy.special.logsumexp(logobs, -1, keepdims=True))
  r = jnp.where(w[:, None] > 0, r, 0.0)
  count = jnp.sum(w)
  avg = jnp.sum(r, 0) / jnp.maximum(count, 1)
  return jnp.where(count > 0, avg, jnp.exp(g.logmass))


def prior_at(g: Mixture, y: jax.Array, w: jax.Array, n_pooled: jax.Array,
             strength: float = 1.0) -> dynamics.Prior:
  """The NIW prior for one step's samples y: [N, D], w: [N] (GPS's GMM.inference);
  n_pooled: [] the samples the mixture was fitted to."""
  wts = weights(g, y, w)
  mu0 = wts @ g.mu
  d = g.mu - mu0[None]
  phi = jnp.einsum("k,kij->ij", wts, g.sigma + jnp.einsum("ki,kj->kij", d, d))
  # Back from standardised units: y = shift + scale z.
  mu0 = g.shift + g.scale * mu0
  phi = phi * jnp.outer(g.scale, g.scale)
  D = y.shape[-1]
  n0 = jnp.maximum(n_pooled - 2 - D, 1.0) / jnp.maximum(n_pooled, 1)
  one = jnp.ones((), y.dtype)
  return dynamics.Prior(mu0, strength * phi, strength * one, strength * n0)


def priors(g: Mixture, y: jax.Array, w: jax.Array, n_pooled: jax.Array,
           strength: float = 1.0) -> dynamics.Prior:
  """prior_at for every t: y [N, T, D], w [N, T] -> a Prior with leading [T] leaves."""
  return jax.vmap(lambda yt, wt: prior_at(g, yt, wt, n_pooled, strength),
                  in_axes=(1, 1))(y, w)
