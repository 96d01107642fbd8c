"""NAF: the quadratic advantage's invariants, the loss gradient, the guard, a probe task."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import (
  HIGH,
  LOW,
  assert_skipped,
  bn_skip_case,
  hparams,
  make_learner,
  make_probe,
  make_task,
  random_batch,
  train_on_dataset,
  tree_equal,
)

from jaxnaf.algos import naf, networks

DX, DU = 3, 2
naf_apply = networks.naf_apply
naf_value = networks.naf_value
naf_value_jit = jax.jit(naf_value)  # V(x) in eval mode (bn_train=False)


def _diag_index(du: int) -> np.ndarray:
  """Positions of L's diagonal in the flat head output (row-major tril order)."""
  return np.array([i * (i + 1) // 2 + i for i in range(du)])


def _randomize_heads(params, key, scale=0.5):
  """Replace the V, mu and L heads' tiny (3e-3) init with O(1) weights: a generic Q."""
  params = dict(params)
  for name, k in zip(("v", "mu", "l"), jax.random.split(key, 3)):
    kw, kb = jax.random.split(k)
    params[name] = {"w": scale * jax.random.normal(kw, params[name]["w"].shape),
                    "b": scale * jax.random.normal(kb, params[name]["b"].shape)}
  return params


@pytest.fixture(scope="module")
def setup():
  """One NAF learner (asymmetric bounds) and its jitted functions, shared by the module."""
  task = make_task(DX, DU, LOW, HIGH)
  cfg, learner = make_learner(task, batch_size=16)
  init = jax.jit(learner.init)
  state = init(jax.random.key(0))
  state = state._replace(params=_randomize_heads(state.params, jax.random.key(1)))
  return dict(
      task=task, cfg=cfg, learner=learner, state=state, init=init,
      bounds=(jnp.asarray(task.action_low), jnp.asarray(task.action_high)),
      update=jax.jit(learner.update), q=jax.jit(learner.q), policy=jax.jit(learner.policy),
      policy_and_l=jax.jit(learner.policy_and_l))


def _xs(seed, n=64, dx=DX):
  return jax.random.uniform(jax.random.key(seed), (n, dx), minval=-1.0, maxval=1.0)


# --- argmax_u Q = mu, Q(x, mu) = V ---------------------------------------------------


def test_mu_is_within_bounds_and_not_trivial(setup):
  mu = np.asarray(setup["policy"](setup["state"], _xs(10)))
  assert np.all(mu > LOW) and np.all(mu < HIGH)
  # The randomized head makes mu depend on x (else the argmax tests below are vacuous).
  assert np.std(mu, axis=0).min() > 0.05


@pytest.mark.parametrize("pre,expect", [(1e3, HIGH), (-1e3, LOW), (0.0, (LOW + HIGH) / 2)])
def test_mu_squashes_onto_the_action_bounds(setup, pre, expect):
  """mu = low + (high - low) (tanh(pre) + 1) / 2: saturates at the bounds, centre at 0."""
  s = setup["state"]
  params = dict(s.params)
  params["mu"] = {"w": jnp.zeros_like(params["mu"]["w"]),
                  "b": jnp.full_like(params["mu"]["b"], pre)}
  mu = np.asarray(setup["policy"](s._replace(params=params), _xs(15, n=8)))
  np.testing.assert_allclose(mu, np.broadcast_to(expect, mu.shape), rtol=1e-6, atol=1e-6)


def test_gradient_of_q_in_u_vanishes_at_mu(setup):
  s, x = setup["state"], _xs(11)
  mu = setup["policy"](s, x)
  grad_u = jax.jit(jax.grad(lambda u: jnp.sum(setup["learner"].q(s, x, u))))
  g_mu = np.asarray(grad_u(mu))
  np.testing.assert_allclose(g_mu, 0.0, atol=1e-5)
  # ... and does not vanish elsewhere (so the check above can fail).
  g_off = np.asarray(grad_u(mu + 0.1))
  assert np.min(np.linalg.norm(g_off, axis=-1)) > 1e-3


def test_q_is_maximal_at_mu(setup):
  s, x = setup["state"], _xs(12, n=256)
  mu = setup["policy"](s, x)
  q_mu = np.asarray(setup["q"](s, x, mu))
  for seed in range(4):
    u = jax.random.uniform(jax.random.key(100 + seed), mu.shape, minval=LOW[None, :],
                           maxval=HIGH[None, :])
    q_u = np.asarray(setup["q"](s, x, u))
    far = np.linalg.norm(np.asarray(u - mu), axis=-1) > 1e-2
    assert far.sum() > 200
    assert np.all(q_u[far] < q_mu[far])
    # small perturbations around mu too
    eps = 1e-2 * jax.random.normal(jax.random.key(200 + seed), mu.shape)
    assert np.all(np.asarray(setup["q"](s, x, mu + eps)) <= q_mu)


def test_q_at_mu_equals_v(setup):
  s, x = setup["state"], _xs(13)
  mu, _ = setup["policy_and_l"](s, x)
  q_mu = np.asarray(setup["q"](s, x, mu))
  (v, mu2, _), _ = naf_apply(s.params, s.stats, x, False, setup["bounds"],
                             setup["cfg"].l_diag_bound)
  np.testing.assert_array_equal(np.asarray(mu2), np.asarray(mu))
  np.testing.assert_array_equal(q_mu, np.asarray(v))
  # naf_value (the target's V, V's trunk only) is the same function as naf_apply's V.
  np.testing.assert_allclose(np.asarray(naf_value_jit(s.params, s.stats, x)), q_mu,
                             rtol=1e-5, atol=1e-6)
  assert np.std(q_mu) > 1e-2  # V is not a constant


def test_hessian_of_q_in_u_is_minus_p(setup):
  s, x = setup["state"], _xs(14, n=8)
  mu, l_mat = setup["policy_and_l"](s, x)
  p = np.asarray(naf.precision(l_mat))
  q_one = lambda xi, u: setup["learner"].q(s, xi[None, :], u[None, :])[0]
  h = jax.jit(jax.vmap(jax.hessian(q_one, argnums=1)))(x, mu + 0.3)
  np.testing.assert_allclose(np.asarray(h), -p, rtol=1e-4, atol=1e-5)


def test_advantage_formula():
  """A = -1/2 (u - mu)^T L L^T (u - mu), against an independent numpy evaluation."""
  rng = np.random.default_rng(0)
  l_mat = np.tril(rng.normal(size=(5, 3, 3))).astype(np.float32)
  mu, u = (rng.normal(size=(5, 3)).astype(np.float32) for _ in range(2))
  p = np.einsum("bij,bkj->bik", l_mat, l_mat)
  expect = -0.5 * np.einsum("bi,bij,bj->b", u - mu, p, u - mu)
  np.testing.assert_allclose(np.asarray(naf.advantage(mu, l_mat, u)), expect, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(naf.precision(l_mat)), p, rtol=1e-5, atol=1e-6)


# --- P = L L^T positive definite, also for huge pre-activations ------------------------

DU3 = 3
BOUNDS3 = (-jnp.ones(DU3), jnp.ones(DU3))


@pytest.fixture(scope="module")
def net3():
  """Bare NAF network with du = 3 (a full 3x3 L) and jitted (L, Q) and grad functions."""
  params, stats = networks.naf_init(jax.random.key(3), DX, DU3, (32, 32), False, False)
  params = _randomize_heads(params, jax.random.key(4))

  def l_and_q(params, x, u, l_diag_bound):
    (v, mu, l_mat), _ = naf_apply(params, stats, x, False, BOUNDS3, l_diag_bound)
    return l_mat, v + naf.advantage(mu, l_mat, u), v

  def grads(params, x, u, l_diag_bound):
    def total(p):
      l_mat, q, _ = l_and_q(p, x, u, l_diag_bound)
      return jnp.sum(q) + jnp.sum(l_mat)
    return jax.grad(total)(params)

  return dict(params=params, l_and_q=jax.jit(l_and_q, static_argnums=3),
              grads=jax.jit(grads, static_argnums=3))


def _check_l_is_cholesky_factor(l_mat, l_diag_bound):
  l64 = np.asarray(l_mat, np.float64)
  assert np.all(np.isfinite(l64))
  np.testing.assert_array_equal(np.triu(l64, 1), 0.0)  # lower-triangular
  diag = np.diagonal(l64, axis1=-2, axis2=-1)
  lo, hi = np.exp(-l_diag_bound), np.exp(l_diag_bound)
  assert np.all(diag > 0)
  assert np.all(diag >= lo * (1 - 1e-5)) and np.all(diag <= hi * (1 + 1e-5))
  p64 = l64 @ np.swapaxes(l64, -1, -2)
  assert np.all(np.linalg.eigvalsh(p64) > 0)
  # P's unique Cholesky factor (positive diagonal) is L itself.
  np.testing.assert_allclose(np.linalg.cholesky(p64), l64, rtol=1e-8,
                             atol=1e-10 * np.abs(l64).max())
  return diag


def test_p_positive_definite_random_inputs(net3):
  x = _xs(20, n=128)
  u = jax.random.uniform(jax.random.key(21), (128, DU3), minval=-1.0, maxval=1.0)
  l_mat, q, v = net3["l_and_q"](net3["params"], x, u, 5.0)
  _check_l_is_cholesky_factor(l_mat, 5.0)
  # The float32 P the learner uses is symmetric and matches.
  p = np.asarray(naf.precision(l_mat))
  np.testing.assert_allclose(p, np.swapaxes(p, -1, -2), rtol=0, atol=1e-6)
  assert np.all(np.asarray(q) <= np.asarray(v))
  # The randomized head has nonzero off-diagonals (else PD would be trivial).
  assert np.abs(np.asarray(l_mat)[:, 1:, 0]).max() > 0.1


@pytest.mark.parametrize("sign", [1.0, -1.0, "alternating"])
def test_p_positive_definite_huge_diagonal_preactivations(net3, sign):
  params = jax.tree.map(lambda a: a, net3["params"])
  d = _diag_index(DU3)
  signs = np.array([1.0, -1.0, 1.0]) if sign == "alternating" else np.full(DU3, sign)
  w, b = np.array(params["l"]["w"]), np.array(params["l"]["b"])
  w[:, d], b[d] = 0.0, 1e4 * signs
  params["l"] = {"w": jnp.asarray(w), "b": jnp.asarray(b)}
  x = _xs(22, n=64)
  u = jax.random.uniform(jax.random.key(23), (64, DU3), minval=-1.0, maxval=1.0)
  l_mat, q, v = net3["l_and_q"](params, x, u, 5.0)
  diag = _check_l_is_cholesky_factor(l_mat, 5.0)
  np.testing.assert_allclose(diag, np.broadcast_to(np.exp(5.0 * signs), diag.shape),
                             rtol=1e-5)
  assert np.all(np.isfinite(np.asarray(q)))
  for g in jax.tree.leaves(net3["grads"](params, x, u, 5.0)):
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("l_diag_bound", [5.0, 40.0])
def test_l_and_q_finite_for_huge_l_weights(net3, l_diag_bound):
  """All of L's head at +-1e4 (pre-activations ~1e4-1e5): still finite, still PD."""
  params = dict(net3["params"])
  k1, k2 = jax.random.split(jax.random.key(24))
  params["l"] = {
      "w": 1e4 * jnp.sign(jax.random.normal(k1, params["l"]["w"].shape)),
      "b": 1e4 * jnp.sign(jax.random.normal(k2, params["l"]["b"].shape))}
  x = _xs(25, n=64)
  u = jax.random.uniform(jax.random.key(26), (64, DU3), minval=-1.0, maxval=1.0)
  l_mat, q, _ = net3["l_and_q"](params, x, u, l_diag_bound)
  l_np = np.asarray(l_mat)
  assert np.abs(l_np[:, 1:, 0]).max() > 1e3  # the pre-activations really are huge
  assert np.all(np.isfinite(l_np)) and np.all(np.isfinite(np.asarray(q)))
  np.testing.assert_array_equal(np.triu(l_np, 1), 0.0)
  diag = np.diagonal(l_np, axis1=-2, axis2=-1)
  assert np.all(diag > 0) and np.all(diag <= np.exp(l_diag_bound) * (1 + 1e-5))
  assert np.all(np.isfinite(np.asarray(naf.precision(l_mat))))
  for g in jax.tree.leaves(net3["grads"](params, x, u, l_diag_bound)):
    assert np.all(np.isfinite(np.asarray(g)))


# --- the loss and its gradient -----------------------------------------------------------


def naf_loss(params, target_params, batch, gamma, bounds, l_diag_bound):
  """The paper's loss, from the public pieces: mean (r + gamma V'(x') - Q(x, u))^2."""
  (v, mu, l_mat), _ = naf_apply(params, {}, batch.x, False, bounds, l_diag_bound)
  q = v + naf.advantage(mu, l_mat, batch.u)
  v_next = naf_value(target_params, {}, batch.x_next)
  y = batch.r + gamma * (1.0 - batch.terminal) * v_next
  return jnp.mean((jax.lax.stop_gradient(y) - q) ** 2)


def _perturb(tree, key, scale):
  leaves, treedef = jax.tree.flatten(tree)
  keys = jax.random.split(key, len(leaves))
  return jax.tree.unflatten(treedef, [a + scale * jax.random.normal(k, a.shape, a.dtype)
                                      for a, k in zip(leaves, keys)])


def test_loss_gradient_matches_finite_differences_float64(setup):
  s = setup["state"]
  with jax.enable_x64(True):
    f64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), t)
    params = f64(s.params)
    target = _perturb(params, jax.random.key(30), 0.05)
    batch = f64(random_batch(jax.random.key(31), setup["task"], 16))
    bounds = f64(setup["bounds"])
    value_and_grad = jax.jit(jax.value_and_grad(
        lambda p: naf_loss(p, target, batch, 0.9, bounds, 5.0)))
    loss = lambda p: value_and_grad(p)[0]
    g = value_and_grad(params)[1]
    assert all(a.dtype == jnp.float64 for a in jax.tree.leaves(g))
    h = 1e-6
    for i in range(4):
      d = _perturb(jax.tree.map(jnp.zeros_like, params), jax.random.key(40 + i), 1.0)
      analytic = sum(float(jnp.vdot(a, b)) for a, b in
                     zip(jax.tree.leaves(g), jax.tree.leaves(d)))
      plus = loss(jax.tree.map(lambda p, e: p + h * e, params, d))
      minus = loss(jax.tree.map(lambda p, e: p - h * e, params, d))
      numeric = float(plus - minus) / (2 * h)
      assert abs(analytic) > 1e-3
      np.testing.assert_allclose(analytic, numeric, rtol=1e-5)


def test_update_loss_is_the_paper_loss_and_step_follows_gradient(setup):
  """metrics['loss'] is mean (y - Q)^2 with y from the *target* V; Adam's first step is
  -lr g / (|g| + eps) with g the gradient of that loss."""
  s = setup["state"]
  s = s._replace(target_params=_perturb(s.params, jax.random.key(50), 0.05))
  batch = random_batch(jax.random.key(51), setup["task"], 16)
  lr = 1e-4
  hp = hparams(lr=lr, gamma=0.9, mu_reg=0.0)  # the paper's loss alone
  value_and_grad = jax.jit(jax.value_and_grad(
      lambda p, t: naf_loss(p, t, batch, hp.gamma, setup["bounds"], 5.0)))
  loss_of = lambda p: value_and_grad(p, s.target_params)[0]
  new, metrics = setup["update"](s, batch, hp)
  loss0, g = value_and_grad(s.params, s.target_params)
  np.testing.assert_allclose(float(metrics["loss"]), float(loss0), rtol=1e-5)
  # With the online params as the target, the loss would differ (the target matters).
  online = value_and_grad(s.params, s.params)[0]
  assert abs(float(online) - float(metrics["loss"])) > 1e-3
  expect = jax.tree.map(lambda p, gi: p - lr * gi / (jnp.abs(gi) + 1e-8), s.params, g)
  for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(expect)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=lr * 1e-2)
  assert int(new.updates) == 1 and int(new.nonfinite) == 0
  # The loss moves by what the gradient predicts (first order).
  delta = jax.tree.map(lambda a, b: a - b, new.params, s.params)
  predicted = sum(float(jnp.vdot(a, b)) for a, b in
                  zip(jax.tree.leaves(g), jax.tree.leaves(delta)))
  actual = float(loss_of(new.params) - loss_of(s.params))
  assert predicted < 0
  np.testing.assert_allclose(actual, predicted, rtol=0.1)


def test_repeated_updates_on_a_fixed_batch_decrease_the_loss(setup):
  batch = random_batch(jax.random.key(60), setup["task"], 16)
  hp = hparams(lr=1e-4)
  s, losses = setup["state"], []
  for _ in range(10):
    s, m = setup["update"](s, batch, hp)
    losses.append(float(m["loss"]))
  assert np.all(np.diff(losses) < 0), losses
  assert int(s.updates) == 10


def test_soft_target_update(setup):
  s = setup["state"]
  s = s._replace(target_params=_perturb(s.params, jax.random.key(70), 0.1))
  hp = hparams(tau=0.25)
  new, _ = setup["update"](s, random_batch(jax.random.key(71), setup["task"], 16), hp)
  expect = jax.tree.map(lambda t, o: 0.25 * o + 0.75 * t, s.target_params, new.params)
  for a, b in zip(jax.tree.leaves(new.target_params), jax.tree.leaves(expect)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_init_targets_equal_but_not_aliased(setup):
  s = setup["init"](jax.random.key(5))
  assert tree_equal(s.params, s.target_params)
  for a, b in zip(jax.tree.leaves(s.params), jax.tree.leaves(s.target_params)):
    assert a is not b
  assert int(s.updates) == 0 and int(s.nonfinite) == 0


# --- the one-step probe with a known answer ---------------------------------------------


def test_probe_recovers_mu_v_and_p():
  """r = b(x) - (u - a(x))^T M (u - a(x)), terminal: NAF must learn mu = a, V = b, P = 2M."""
  probe = make_probe(seed=0)
  task = make_task(DX, DU, LOW, HIGH)
  cfg, learner = make_learner(task, hidden=(64, 64), batch_size=256)
  state = jax.jit(learner.init)(jax.random.key(0))
  data = probe.dataset(jax.random.key(100), 8192)
  hp = hparams(lr=1e-3, tau=1e-2)
  state, metrics = train_on_dataset(learner, state, data, hp, jax.random.key(200), 3000, 256)
  assert int(state.updates) == 3000 and int(state.nonfinite) == 0
  loss = np.asarray(metrics["loss"])
  assert loss[-100:].mean() < 0.01 * loss[:100].mean()

  x = probe.heldout(jax.random.key(300))
  mu, l_mat = jax.jit(learner.policy_and_l)(state, x)
  v = naf_value_jit(state.params, state.stats, x)
  mu_err = np.abs(np.asarray(mu - probe.a(x)))
  assert mu_err.mean() < 0.03, mu_err.mean()
  assert np.abs(np.asarray(v - probe.b(x))).mean() < 0.05
  p = np.asarray(naf.precision(l_mat))
  p_true = 2 * np.asarray(probe.M)
  rel = np.linalg.norm(p - p_true[None], axis=(1, 2)) / np.linalg.norm(p_true)
  assert rel.mean() < 0.1, rel.mean()
  # The learned Q predicts held-out rewards.
  u = jax.random.uniform(jax.random.key(301), mu.shape, minval=LOW[None, :],
                         maxval=HIGH[None, :])
  q = np.asarray(jax.jit(learner.q)(state, x, u))
  r = np.asarray(probe.reward(x, u))
  assert np.abs(q - r).mean() < 0.05 * np.abs(r).mean() + 0.02


# --- the non-finite guard ------------------------------------------------------------------


@pytest.mark.parametrize("field", ["r", "x", "u"])
def test_nonfinite_batch_is_skipped(setup, field):
  s = setup["state"]
  batch = random_batch(jax.random.key(80), setup["task"], 16)
  bad_value = np.nan if field == "r" else np.inf
  arr = np.array(getattr(batch, field))
  arr.reshape(arr.shape[0], -1)[3, 0] = bad_value
  bad = batch._replace(**{field: jnp.asarray(arr)})
  hp = hparams()
  s1, m1 = setup["update"](s, bad, hp)
  assert float(m1["skipped"]) == 1.0
  assert int(s1.nonfinite) == 1 and int(s1.updates) == 0
  assert tree_equal(s1.params, s.params)
  assert tree_equal(s1.target_params, s.target_params)
  assert tree_equal(s1.opt_state, s.opt_state)
  assert tree_equal(s1.stats, s.stats)
  # A normal batch afterwards updates.
  s2, m2 = setup["update"](s1, batch, hp)
  assert float(m2["skipped"]) == 0.0 and np.isfinite(float(m2["loss"]))
  assert int(s2.updates) == 1 and int(s2.nonfinite) == 1
  assert not tree_equal(s2.params, s1.params)
  assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(s2.params))


@pytest.fixture(scope="module")
def bn_trained():
  return bn_skip_case("naf")


def test_nonfinite_batch_is_skipped_with_batch_norm(bn_trained):
  """Everything, the target networks' batch-norm moments included, stays unchanged."""
  assert_skipped(*bn_trained)


# --- shared trunk and batch norm variants ---------------------------------------------------


@pytest.mark.parametrize("shared_trunk,batch_norm",
                         [(True, False), (False, True), (True, True)])
def test_variants(shared_trunk, batch_norm):
  task = make_task(DX, DU, LOW, HIGH)
  cfg, learner = make_learner(task, batch_size=32, shared_trunk=shared_trunk,
                              batch_norm=batch_norm)
  s0 = jax.jit(learner.init)(jax.random.key(0))
  n_trunks = 1 if shared_trunk else 3
  assert all(a.shape[0] == n_trunks for a in jax.tree.leaves(s0.params["trunk"]))
  assert bool(s0.stats) == batch_norm
  hp = hparams(tau=0.1)
  data = random_batch(jax.random.key(1), task, 512)
  # Shift and scale the inputs so the batch-norm running moments must move.
  data = data._replace(x=3.0 * data.x + 1.0, x_next=3.0 * data.x_next + 1.0)
  s, m = train_on_dataset(learner, s0, data, hp, jax.random.key(2), 50, 32)
  assert int(s.updates) == 50 and int(s.nonfinite) == 0
  assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(m))
  assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(s))
  assert not tree_equal(s.params, s0.params)
  if batch_norm:
    assert not tree_equal(s.stats, s0.stats)
    mean0 = np.asarray(s.stats["trunk"]["bn"][0]["mean"])  # [n_trunks, dx]: input moments
    assert np.all(mean0 > 0.2)  # moved from 0 towards the inputs' mean 1
    assert not tree_equal(s.target_stats, s0.target_stats)
  x = data.x[:64]

  @jax.jit
  def evaluate(s, x):
    mu, l_mat = learner.policy_and_l(s, x)
    (v, _, _), _ = naf_apply(s.params, s.stats, x, False, (LOW, HIGH), cfg.l_diag_bound)
    return mu, l_mat, learner.q(s, x, mu), v, naf_value(s.params, s.stats, x)

  mu, l_mat, q_mu, v, v_target = (np.asarray(a) for a in evaluate(s, x))
  assert np.all(np.isfinite(q_mu)) and np.all(np.isfinite(l_mat))
  np.testing.assert_array_equal(q_mu, v)  # Q(x, mu) = V in eval mode
  np.testing.assert_allclose(v_target, q_mu, rtol=1e-5, atol=1e-5)
  assert np.all(np.asarray(mu) >= LOW) and np.all(np.asarray(mu) <= HIGH)


# --- mu_reg: a saturated tanh policy comes back ------------------------------------------


def test_mu_reg_pulls_a_saturated_policy_out_of_tanh_saturation(setup):
  """With mu's pre-activation at +8 (tanh' ~ 5e-7) the paper loss cannot move mu; the
  mu_reg penalty brings it back (the failure seen on inverted_pendulum without it)."""
  s = setup["state"]
  params = dict(s.params)
  params["mu"] = {"w": jnp.zeros_like(params["mu"]["w"]),
                  "b": jnp.full_like(params["mu"]["b"], 8.0)}
  s = s._replace(params=params)
  data = random_batch(jax.random.key(60), setup["task"], 512, terminal=1.0)
  def pre(st):
    out, _ = naf_apply(st.params, st.stats, data.x, False, setup["bounds"], 5.0, with_pre=True)
    return float(jnp.mean(out[3]))
  moved = {}
  for reg in (0.0, 1e-3):
    s1, _ = train_on_dataset(setup["learner"], s, data, hparams(lr=1e-3, mu_reg=reg),
                             jax.random.key(61), 600, 16)
    moved[reg] = pre(s1)
  assert moved[0.0] > 7.5, moved  # stuck: no gradient through the saturated tanh
  assert moved[1e-3] < 8.0 - 1.0, moved  # the penalty's gradient moves it back


# --- twin_q: clipped double Q-learning (not in the paper) --------------------------------


@pytest.mark.parametrize("batch_norm", [False, True])
def test_twin_q_trains_each_net_on_the_smaller_target_value(batch_norm):
  """Net i's updates are the single-net updates of net i against y = r + gamma
  min(V'_1, V'_2); acting uses net 0. Target net 1's V is shifted by +-5 everywhere (its
  V-head bias), so the min is exactly one net's V'. In float64: Adam divides by sqrt(v),
  so in f32 the rounding of the vmapped and single programs flips the steps of ~0
  gradients."""
  task = make_task(DX, DU, LOW, HIGH)
  _, single = make_learner(task, batch_size=32, batch_norm=batch_norm)
  _, twin = make_learner(task, batch_size=32, batch_norm=batch_norm, twin_q=True)

  def net(tree, i):
    return jax.tree.map(lambda a: a[i], tree)

  def alone(s, i, target):
    """Net i of a twin state, as a single-net state with `target` as its target net."""
    return s._replace(params=net(s.params, i), stats=net(s.stats, i), target_params=target,
                      target_stats=net(s.target_stats, i),
                      opt_state=s.opt_state._replace(mu=net(s.opt_state.mu, i),
                                                     nu=net(s.opt_state.nu, i)))

  with jax.enable_x64(True):
    f64 = lambda t: jax.tree.map(
        lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
    s_twin = f64(jax.jit(twin.init)(jax.random.key(0)))
    assert all(a.shape[0] == 2 for a in jax.tree.leaves((s_twin.params, s_twin.stats)))
    assert not tree_equal(s_twin.params["v"]["w"][0], s_twin.params["v"]["w"][1])
    # tau = 0 (below the option's range) freezes the targets, so every step sees the same
    # min; three steps, so Adam's later steps depend on the gradients' sizes, not signs.
    hp = f64(hparams(mu_reg=1e-2)._replace(tau=jnp.zeros(())))
    batches = [f64(random_batch(jax.random.key(k), task, 32)) for k in (1, 2, 3)]
    twin_update, single_update = jax.jit(twin.update), jax.jit(single.update)
    t0 = net(s_twin.target_params, 0)
    for shift, lower in ((5.0, 0), (-5.0, 1)):
      t1 = {**t0, "v": {**t0["v"], "b": t0["v"]["b"] + shift}}
      s = s_twin._replace(target_params=jax.tree.map(lambda a, b: jnp.stack([a, b]), t0, t1))
      refs = [alone(s_twin, i, (t0, t1)[lower]) for i in (0, 1)]
      for b in batches:
        s, m = twin_update(s, b, hp)
        (refs[0], m0), (refs[1], m1) = (single_update(r, b, hp) for r in refs)
        np.testing.assert_allclose(m["loss"], (m0["loss"] + m1["loss"]) / 2, rtol=1e-12)
        np.testing.assert_allclose(m["l_diag_max"], max(m0["l_diag_max"], m1["l_diag_max"]),
                                   rtol=1e-12)
      for i in (0, 1):
        for a, b in zip(jax.tree.leaves(net((s.params, s.stats), i)),
                        jax.tree.leaves((refs[i].params, refs[i].stats))):
          np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    x = batches[0].x
    np.testing.assert_array_equal(
        np.asarray(jax.jit(twin.policy)(s_twin, x)),
        np.asarray(jax.jit(single.policy)(alone(s_twin, 0, t0), x)))


# --- soft NAF (alpha > 0): the soft value of the quadratic Q ------------------------------

@pytest.mark.parametrize("alpha", [0.05, 0.3, 2.0])
def test_soft_value_is_alpha_log_integral_of_exp_q_over_alpha(alpha):
  """soft_value = alpha log int exp(Q(x, u) / alpha) du, by quadrature on a 2-D grid wide
  enough that the integrand's tails are below float64 rounding, for a random L per x."""
  with jax.enable_x64(True):
    rng = np.random.default_rng(int(alpha * 100))
    l_mat = np.tril(rng.normal(size=(3, 2, 2)))
    idx = np.arange(2)
    l_mat[:, idx, idx] = np.exp(rng.uniform(-1, 1, size=(3, 2)))
    v, mu = rng.normal(size=3), rng.uniform(-1, 1, size=(3, 2))
    grid = np.linspace(-40, 40, 4001) * np.sqrt(alpha)
    u = np.stack(np.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    got = np.asarray(naf.soft_value(jnp.asarray(v), jnp.asarray(l_mat), alpha))
    for b in range(3):
      q = v[b] + np.asarray(naf.advantage(jnp.asarray(mu[b:b + 1]), jnp.asarray(l_mat[b:b + 1]),
                                          jnp.asarray(u)))
      m = q.max()
      want = m + alpha * np.log(np.sum(np.exp((q - m) / alpha)) * (grid[1] - grid[0]) ** 2)
      np.testing.assert_allclose(got[b], want, rtol=1e-9, atol=1e-9)
      # ... = E_pi[Q - alpha log pi] under pi = N(mu, alpha P^-1): V - alpha du / 2 + alpha H.
      cov = alpha * np.linalg.inv(l_mat[b] @ l_mat[b].T)
      entropy = 0.5 * np.log(np.linalg.det(2 * np.pi * np.e * cov))
      np.testing.assert_allclose(got[b], v[b] - alpha + alpha * entropy, rtol=1e-9, atol=1e-9)


def test_soft_value_over_the_action_box_is_an_upper_bound_exact_at_both_limits():
  """With the box's log volume, soft_value bounds alpha log int_box exp(Q / alpha) du
  (quadrature on the box) from above, never exceeds the unbounded Gaussian integral or
  V + alpha log vol, and meets the box integral as P -> inf (mu inside) and as P -> 0."""
  with jax.enable_x64(True):
    alpha, low, high = 0.2, np.array([-1.0, -2.0]), np.array([1.0, 0.5])
    log_vol = float(np.sum(np.log(high - low)))
    n = 1601
    g0, g1 = (np.linspace(lo, hi, n) for lo, hi in zip(low, high))
    u = np.stack(np.meshgrid(g0, g1, indexing="ij"), -1).reshape(-1, 2)
    w = np.outer(np.r_[0.5, np.ones(n - 2), 0.5], np.r_[0.5, np.ones(n - 2), 0.5]).ravel()
    w *= (g0[1] - g0[0]) * (g1[1] - g1[0])  # trapezoid weights
    rng = np.random.default_rng(7)
    mu = np.array([[0.2, -0.4]])
    gaps = []
    for scale in (1e-5, 1e-1, 1.0, 10.0, 1e3):
      l_mat = np.tril(rng.normal(size=(1, 2, 2))) * 0.3
      l_mat[0, [0, 1], [0, 1]] = 1.0
      l_mat = l_mat * np.sqrt(scale)
      q = 0.7 + np.asarray(naf.advantage(jnp.asarray(mu), jnp.asarray(l_mat), jnp.asarray(u)))
      box = 0.7 + alpha * np.log(np.sum(w * np.exp((q - 0.7) / alpha)))
      args = (jnp.asarray([0.7]), jnp.asarray(l_mat), alpha)
      bounded, free = float(naf.soft_value(*args, log_vol)[0]), float(naf.soft_value(*args)[0])
      assert box <= bounded + 1e-6 and bounded <= free + 1e-12
      assert bounded <= 0.7 + alpha * log_vol + 1e-12
      gaps.append(bounded - box)
    # P = 1e3 L0 L0^T: the Gaussian lies well inside the box; P = 1e-5: Q is flat on it
    np.testing.assert_allclose(gaps[-1], 0.0, atol=1e-6)
    np.testing.assert_allclose(gaps[0], 0.0, atol=2e-3 * alpha)
    assert max(gaps[1:-1]) > 1e-3, gaps  # in between the bound is not tight: not a tautology


@pytest.mark.parametrize("twin", [False, True])
def test_soft_naf_update_is_the_hard_update_with_the_soft_values_in_the_targets(twin):
  """With alpha > 0 an update equals the paper's update (alpha = 0) on rewards shifted by
  gamma (1 - terminal) (V'_soft(x') - V'(x')): the targets r + gamma V'_soft(x') and nothing
  else changed. With two nets the shift is to the smaller soft value, min_i V'_soft,i (the
  second target net's V-head bias moved so the two differ). In float64."""
  task = make_task(DX, DU, LOW, HIGH)
  alpha = 0.2
  _, hard = make_learner(task, batch_size=32, twin_q=twin)
  _, soft = make_learner(task, batch_size=32, twin_q=twin, alpha=alpha)
  with jax.enable_x64(True):
    f64 = lambda t: jax.tree.map(
        lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
    s = f64(jax.jit(soft.init)(jax.random.key(0)))
    if twin:
      tv = s.target_params["v"]
      s = s._replace(target_params={**s.target_params,
                                    "v": {**tv, "b": tv["b"] + jnp.array([[0.0], [0.3]])}})
    hp = f64(hparams())
    h = s
    for k in (1, 2, 3):
      b = f64(random_batch(jax.random.key(k), task, 32, terminal=0.0))
      b = b._replace(terminal=(jnp.arange(32) % 4 == 0).astype(jnp.float64))

      def v_and_soft(tp, ts, x_next=b.x_next):
        (v, _, l_mat), _ = naf_apply(tp, ts, x_next, False, (LOW, HIGH), 5.0)
        return v, naf.soft_value(v, l_mat, alpha, np.sum(np.log(HIGH - LOW)))
      if twin:
        vs, softs = jax.vmap(v_and_soft)(h.target_params, h.target_stats)
        v_hard, v_soft = jnp.min(vs, 0), jnp.min(softs, 0)
      else:
        v_hard, v_soft = v_and_soft(h.target_params, h.target_stats)
      shifted = b._replace(r=b.r + hp.gamma * (1.0 - b.terminal) * (v_soft - v_hard))
      s, m = jax.jit(soft.update)(s, b, hp)
      h, mh = jax.jit(hard.update)(h, shifted, hp)
      np.testing.assert_allclose(m["loss"], mh["loss"], rtol=1e-10)
      for a, c in zip(jax.tree.leaves((s.params, s.target_params)),
                      jax.tree.leaves((h.params, h.target_params))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-9, atol=1e-12)
    assert float(jnp.max(jnp.abs(v_soft - v_hard))) > 1e-2  # the shift is not nothing
