"""Exploration noise: Gaussian, Ornstein-Uhlenbeck, and NAF's locally invariant rule.

The behaviour action is u = clip(mu(x) + noise_scale * n_t, low, high).

- `gaussian`: n_t ~ N(0, I), independent over t.
- `ou`: n_{t+1} = a n_t + b eps_t with a = exp(-theta), b = sigma sqrt((1 - a^2) / (2 theta)),
  the exact discretisation (dt = one env step) of dn = -theta n dt + sigma dW, so the
  stationary variance is sigma^2 / (2 theta) exactly (DDPG: theta 0.15, sigma 0.2).
- `pinv` (paper, appendix 8.2): the OU process with innovations eps_t ~ N(0, c P(x)^-1),
  since pi(u|x) = exp(Q / c) / Z = N(mu(x), c P(x)^-1). The scale of P follows the reward
  scale, so by default (pinv_temperature = 0) c is rescaled every step so that
  tr(c P^-1) / du = 1: the innovations keep the shape of P^-1 and the magnitude of the
  plain OU's. A positive pinv_temperature fixes c instead. Before `pinv_start_step` env
  steps, plain OU innovations are used (the paper switched it on after 50,000 steps).
- `boltzmann` (soft NAF, not in the paper): n_t ~ N(0, alpha P(x)^-1) independent over t,
  added to mu at scale 1, so u ~ exp(Q(x, u) / alpha) / Z before clipping: the policy whose
  value soft NAF's targets use (`naf.soft_value`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl


class NoiseState(NamedTuple):
  n: jax.Array  # [du] the OU process (unused by gaussian)


def init(action_size: int) -> NoiseState:
  return NoiseState(jnp.zeros(action_size))


def ou_coefficients(theta, sigma):
  """(a, b) of n' = a n + b eps, the exact one-step discretisation of the OU process."""
  a = jnp.exp(-theta)
  return a, sigma * jnp.sqrt((1.0 - a**2) / (2.0 * theta))


def pinv_innovation(key: jax.Array, l_mat: jax.Array, temperature) -> jax.Array:
  """eps ~ N(0, c P^-1) with P = L L^T (L: [du, du] lower-triangular) -> [du].

  L^-T z with z ~ N(0, I) has covariance (L L^T)^-1. c = temperature if > 0, else
  du / tr(P^-1) = du / ||L^-1||_F^2 (unit average variance per dimension).
  """
  du = l_mat.shape[-1]
  z = jax.random.normal(key, (du,))
  eps = jsl.solve_triangular(l_mat, z, lower=True, trans="T")
  l_inv = jsl.solve_triangular(l_mat, jnp.eye(du, dtype=l_mat.dtype), lower=True)
  c_adaptive = du / jnp.sum(l_inv**2)
  c = jnp.where(temperature > 0, temperature, c_adaptive)
  return jnp.sqrt(c) * eps


def step(kind: str, state: NoiseState, key: jax.Array, hp, l_mat=None,
         use_pinv=True, alpha: float = 0.0) -> tuple[jax.Array, NoiseState]:
  """Returns (n_t: [du], next state). `l_mat` [du, du] is needed by 'pinv' and
  'boltzmann', `alpha` (> 0) by 'boltzmann'."""
  du = state.n.shape[-1]
  if kind == "gaussian":
    return jax.random.normal(key, (du,)), state
  if kind == "boltzmann":
    return pinv_innovation(key, l_mat, alpha), state
  if kind not in ("ou", "pinv"):
    raise ValueError(f"exploration: unknown kind {kind!r}")
  k_eps, k_pinv = jax.random.split(key)
  eps = jax.random.normal(k_eps, (du,))
  if kind == "pinv":
    eps = jnp.where(use_pinv, pinv_innovation(k_pinv, l_mat, hp.pinv_temperature), eps)
  a, b = ou_coefficients(hp.ou_theta, hp.ou_sigma)
  n = a * state.n + b * eps
  return n, NoiseState(n)


def act(mu: jax.Array, n: jax.Array, noise_scale, low, high) -> jax.Array:
  """u = clip(mu + noise_scale * n, low, high)."""
  return jnp.clip(mu + noise_scale * n, low, high)
