"""The GMM dynamics prior (GPS's) against a synthetic system with a known mixture: two
linear regimes in time, each in its own region of state space (x64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf.model_based import dynamics, gmm

DX, DU, T, SWITCH = 2, 1, 30, 15  # regime 1 for t < SWITCH, regime 2 after
D = 2 * DX + DU
# Regime 1 keeps x near 0; regime 2 drives it to the fixed point (I - A2)^-1 f2 = (8, -6)
# within a few steps, so the regimes' samples lie in different regions.
F1 = np.array([[0.9, 0.1, 0.5], [-0.1, 0.9, 0.3]])
f1 = np.zeros(DX)
F2 = np.array([[0.5, 0.0, -0.4], [0.2, 0.3, 0.6]])
f2 = np.array([4.0, -5.8])
NOISE = 0.05
# Jitted once each: op by op, EM's loop and the vmapped fits are hundreds of small compiles.
fit_mixture = jax.jit(gmm.fit, static_argnames=("K", "iterations"))
weights = jax.jit(gmm.weights)
prior_at = jax.jit(gmm.prior_at, static_argnames="strength")
priors = jax.jit(gmm.priors)
pooled_prior = jax.jit(dynamics.pooled_prior, static_argnames="strength")
fit_dynamics = jax.jit(dynamics.fit)


@pytest.fixture(autouse=True)
def _x64():
  with jax.enable_x64(True):
    yield


def true_F(t):
  return F1 if t < SWITCH else F2


def rollouts(key, n):
  """n episodes under random actions: y = [x, u, x'] [n, T, D], the true F_t [T, dx, dx+du]."""
  k0, ku, ke = jax.random.split(key, 3)
  x = 0.3 * np.asarray(jax.random.normal(k0, (n, DX), jnp.float64))
  u = np.asarray(jax.random.normal(ku, (n, T, DU), jnp.float64))
  eps = NOISE * np.asarray(jax.random.normal(ke, (n, T, DX), jnp.float64))
  ys = []
  for t in range(T):
    F, f = (F1, f1) if t < SWITCH else (F2, f2)
    x_next = np.concatenate([x, u[:, t]], -1) @ F.T + f + eps[:, t]
    ys.append(np.concatenate([x, u[:, t], x_next], -1))
    x = x_next
  return jnp.asarray(np.stack(ys, 1)), np.stack([true_F(t) for t in range(T)])


def conditional_F(sigma):
  """The linear map of a joint Gaussian over [x; u; x']: Sigma_out,in Sigma_in^-1."""
  it = DX + DU
  return np.linalg.solve(sigma[:it, :it], sigma[:it, it:]).T


def test_em_recovers_the_two_regimes():
  y, _ = rollouts(jax.random.PRNGKey(0), 40)
  flat, w = y.reshape(-1, D), jnp.ones(40 * T)
  g = fit_mixture(jax.random.PRNGKey(1), flat, w, K=2)
  # Which cluster holds regime 1: the one step 2's samples belong to.
  a = int(jnp.argmax(weights(g, y[:, 2], jnp.ones(40))))
  for t in range(T):
    if SWITCH <= t < SWITCH + 3:  # the transient from one region to the other
      continue
    wts = np.asarray(weights(g, y[:, t], jnp.ones(40)))
    assert wts[a if t < SWITCH else 1 - a] > 0.99, (t, wts)
  # Each cluster's conditional is its regime's linear map; the masses are the regimes'.
  scale = np.asarray(g.scale)  # the mixture lives in standardised units
  for k, F in ((a, F1), (1 - a, F2)):
    sigma = np.asarray(g.sigma[k]) * np.outer(scale, scale)
    np.testing.assert_allclose(conditional_F(sigma), F, atol=0.05)
  mass = np.exp(np.asarray(g.logmass))
  np.testing.assert_allclose(mass[a], SWITCH / T, atol=0.1)


def test_one_cluster_is_the_pooled_prior():
  y, _ = rollouts(jax.random.PRNGKey(2), 6)
  flat, w = y.reshape(-1, D), jnp.ones(6 * T)
  g = fit_mixture(jax.random.PRNGKey(3), flat, w, K=1)
  pooled = pooled_prior(flat, w, strength=2.0)
  p = prior_at(g, y[:, 7], jnp.ones(6), jnp.sum(w), strength=2.0)
  np.testing.assert_allclose(p.mu0, pooled.mu0, rtol=1e-10, atol=1e-10)
  np.testing.assert_allclose(p.Phi, pooled.Phi, rtol=1e-8, atol=1e-10)
  np.testing.assert_allclose([p.m, p.n0], [pooled.m, pooled.n0], rtol=1e-12)


def test_gmm_prior_fits_a_time_varying_system_better_than_the_pooled_one():
  """5 episodes (5 samples per t, D = 5): the per-t fits shrink towards the right regime's
  linear model instead of one pooled over both."""
  errs = {"gmm": [], "pooled": []}
  for seed in range(4):
    y, F_true = rollouts(jax.random.PRNGKey(10 + seed), 5)
    x, u, x_next = y[..., :DX], y[..., DX:DX + DU], y[..., DX + DU:]
    w = jnp.ones((5, T))
    flat = y.reshape(-1, D)
    g = fit_mixture(jax.random.PRNGKey(seed), flat, w.reshape(-1), gmm.clusters(5 * T, 50, 20))
    prior = {"gmm": priors(g, y, w, jnp.sum(w)),
             "pooled": pooled_prior(flat, w.reshape(-1))}
    for name, p in prior.items():
      m = fit_dynamics(x, u, x_next, w, p)
      steady = [t for t in range(T) if not SWITCH <= t < SWITCH + 3]
      errs[name].append(float(np.mean(np.abs(np.asarray(m.F) - F_true)[steady])))
  gm, po = np.mean(errs["gmm"]), np.mean(errs["pooled"])
  print(f"mean |F_t - F_true|: gmm prior {gm:.4f}, pooled prior {po:.4f}")
  assert gm < 0.6 * po, errs


def test_deterministic_per_key_and_blind_to_zero_weight_samples():
  y, _ = rollouts(jax.random.PRNGKey(4), 8)
  flat = np.array(y.reshape(-1, D))
  w = np.ones(len(flat))
  w[::7] = 0.0
  junk_a, junk_b = flat.copy(), flat.copy()
  junk_a[::7] = 1e3
  junk_b[::7] = -7.0
  fit = jax.jit(lambda k, y, w: gmm.fit(k, y, w, K=3))
  key = jax.random.PRNGKey(5)
  ga, gb = fit(key, jnp.asarray(junk_a), jnp.asarray(w)), fit(key, jnp.asarray(junk_b),
                                                              jnp.asarray(w))
  jax.tree.map(np.testing.assert_array_equal, ga, fit(key, jnp.asarray(junk_a), jnp.asarray(w)))
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9), ga, gb)
  assert np.all(np.isfinite(np.asarray(ga.sigma)))


def test_a_step_without_samples_takes_the_mixture_masses():
  y, _ = rollouts(jax.random.PRNGKey(6), 4)
  g = fit_mixture(jax.random.PRNGKey(0), y.reshape(-1, D), jnp.ones(4 * T), K=2)
  np.testing.assert_allclose(weights(g, y[:, 0], jnp.zeros(4)), np.exp(g.logmass))


def test_clusters_follow_gps():
  assert gmm.clusters(500, 50, 20) == 25
  assert gmm.clusters(10, 50, 20) == 2
  assert gmm.clusters(10_000, 50, 20) == 50


@pytest.mark.parametrize("clusters", [0, 2])
def test_the_fitted_model_refits_with_either_prior(clusters):
  """model_based's fitted model: `--prior gmm` pools B and B_old into the mixture (K from
  GPS's rule, or --prior-clusters) and fits B's steps better on this system than
  `--prior pooled`, one compiled refit each."""
  import types

  from jaxnaf import model_based
  from jaxnaf.config import TrainConfig
  from jaxnaf.model_based.imagination import EpisodeBuffer

  task = types.SimpleNamespace(model=types.SimpleNamespace(state_size=DX), action_size=DU,
                               horizon=T)

  def buffer(seed):
    y, F_true = rollouts(jax.random.PRNGKey(seed), 5)
    x, u, x_next = y[..., :DX], y[..., DX:DX + DU], y[..., DX + DU:]
    return EpisodeBuffer(x, u, x_next, jnp.ones((5, T))), F_true

  (b, F_true), (b_old, _) = buffer(20), buffer(21)
  steady = [t for t in range(T) if not SWITCH <= t < SWITCH + 3]
  err = {}
  for prior in ("pooled", "gmm"):
    cfg = TrainConfig(env="reacher_single", model="fitted", refit_episodes=5, prior=prior,
                      prior_clusters=clusters)
    model = model_based.fitted_model(cfg, task)
    refit = jax.jit(model.refit)
    m = refit(dynamics.empty(T, DX, DU, jnp.float64), jax.random.PRNGKey(0), b, b_old)
    err[prior] = float(np.mean(np.abs(np.asarray(m.F) - F_true)[steady]))
  assert err["gmm"] < 0.6 * err["pooled"], err
