"""--precision bf16: the nets' hidden-layer matmuls take bf16 inputs and accumulate in f32;
everything else stays f32. Outputs and one update are within bf16's rounding of f32 (and
not equal to it: the bf16 path is really taken), the state stays f32, the non-finite guard
holds, and NAF still solves the probe with a known answer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import (
  HIGH,
  LOW,
  assert_skipped,
  hparams,
  make_learner,
  make_probe,
  make_task,
  random_batch,
  train_on_dataset,
)

from jaxnaf.algos import naf, networks

DX, DU = 3, 2


def _xs(seed, n=256):
  return jax.random.uniform(jax.random.key(seed), (n, DX), minval=-1.0, maxval=1.0)


def _us(seed, n=256):
  return jax.random.uniform(jax.random.key(seed), (n, DU), minval=jnp.asarray(LOW),
                            maxval=jnp.asarray(HIGH))


def _perturb(tree, key):
  """tree + N(0, 1) noise on every leaf."""
  leaves = jax.tree.leaves(tree)
  keys = jax.random.split(key, len(leaves))
  return jax.tree.unflatten(jax.tree.structure(tree),
                            [a + jax.random.normal(k, a.shape) for a, k in zip(leaves, keys)])


def _pair(algo, **kw):
  """(f32 learner, bf16 learner, one initial state both read)."""
  task = make_task(DX, DU, LOW, HIGH)
  _, f32 = make_learner(task, algo=algo, batch_size=64, **kw)
  cfg, bf16 = make_learner(task, algo=algo, batch_size=64, precision="bf16", **kw)
  assert cfg.dot_dtype == jnp.bfloat16
  state = jax.jit(f32.init)(jax.random.key(0))
  # O(1) output layers: a generic Q and policy rather than the init's near-zero ones.
  params = dict(state.params)
  if algo == "naf":
    for i, name in enumerate(("v", "mu", "l")):
      params[name] = _perturb(params[name], jax.random.key(10 + i))
  else:
    params = {n: {**params[n], "out": _perturb(params[n]["out"], jax.random.key(10 + i))}
              for i, n in enumerate(("actor", "critic"))}
  return f32, bf16, state._replace(params=params)


def _rel(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-12)


def test_dense_rounds_its_inputs_to_bf16_and_accumulates_in_f32():
  k1, k2 = jax.random.split(jax.random.key(1))
  p = networks.dense_init(k1, 300, 50)
  x = jax.random.normal(k2, (8, 300))
  got = networks.dense(p, x, jnp.bfloat16)
  assert got.dtype == jnp.float32
  xb = np.asarray(x.astype(jnp.bfloat16), np.float64)
  wb = np.asarray(p["w"].astype(jnp.bfloat16), np.float64)
  want = xb @ wb + np.asarray(p["b"], np.float64)  # exact products of the rounded inputs
  np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=1e-5, atol=1e-5)
  f32 = networks.dense(p, x)
  assert 0 < _rel(got, f32) < 2e-2  # bf16's 8-bit mantissa: ~0.4% per input


@pytest.mark.parametrize("algo", ["naf", "ddpg"])
def test_bf16_outputs_are_f32_and_within_bf16_rounding(algo):
  f32, bf16, state = _pair(algo)
  x, u = _xs(1), _us(2)
  q32, qb = jax.jit(f32.q)(state, x, u), jax.jit(bf16.q)(state, x, u)
  mu32, mub = jax.jit(f32.policy)(state, x), jax.jit(bf16.policy)(state, x)
  assert qb.dtype == jnp.float32 and mub.dtype == jnp.float32
  assert 0 < _rel(qb, q32) < 3e-2, _rel(qb, q32)
  assert 0 < _rel(mub, mu32) < 3e-2, _rel(mub, mu32)
  if algo == "naf":  # L (and P) come from the f32 head on the bf16 trunk's features
    _, l32 = jax.jit(f32.policy_and_l)(state, x)
    _, lb = jax.jit(bf16.policy_and_l)(state, x)
    assert lb.dtype == jnp.float32 and _rel(lb, l32) < 3e-2
    eig = np.linalg.eigvalsh(np.asarray(naf.precision(lb), np.float64))
    assert np.all(eig > 0)


@pytest.mark.parametrize("algo", ["naf", "ddpg"])
def test_bf16_update_follows_the_f32_update_and_keeps_the_state_f32(algo):
  f32, bf16, state = _pair(algo)
  batch = random_batch(jax.random.key(3), make_task(DX, DU, LOW, HIGH), 64)
  hp = hparams()
  s32, m32 = jax.jit(f32.update)(state, batch, hp)
  sb, mb = jax.jit(bf16.update)(state, batch, hp)
  assert float(mb["skipped"]) == 0.0 and int(sb.updates) == 1
  assert abs(float(mb["loss"]) - float(m32["loss"])) < 3e-2 * abs(float(m32["loss"]))
  for name in ("params", "target_params", "opt_state", "stats", "target_stats"):
    for a, b in zip(jax.tree.leaves(getattr(sb, name)), jax.tree.leaves(getattr(s32, name))):
      assert a.dtype == b.dtype, (name, a.dtype, b.dtype)  # f32 masters, moments, targets
  # Adam's first step moves each weight by ~lr * sign(g): the bf16 step points the same way.
  d32 = np.concatenate([np.ravel(a - b) for a, b in zip(jax.tree.leaves(s32.params),
                                                         jax.tree.leaves(state.params))])
  db = np.concatenate([np.ravel(a - b) for a, b in zip(jax.tree.leaves(sb.params),
                                                        jax.tree.leaves(state.params))])
  cos = float(d32 @ db / (np.linalg.norm(d32) * np.linalg.norm(db)))
  assert cos > 0.95, cos


@pytest.mark.parametrize("algo", ["naf", "ddpg"])
def test_bf16_nonfinite_batch_is_skipped(algo):
  _, bf16, state = _pair(algo)
  batch = random_batch(jax.random.key(4), make_task(DX, DU, LOW, HIGH), 64)
  bad = batch._replace(r=batch.r.at[5].set(jnp.nan))
  s1, m1 = jax.jit(bf16.update)(state, bad, hparams())
  assert_skipped(state, s1, m1)
  huge = batch._replace(x=batch.x.at[2, 0].set(jnp.inf))
  s2, m2 = jax.jit(bf16.update)(state, huge, hparams())
  assert_skipped(state, s2, m2)


def test_bf16_naf_solves_the_probe():
  """The one-step probe of test_naf (r = b(x) - (u - a)^T M (u - a)) at bf16: mu = a,
  V = b, P = 2M to the same tolerances as f32."""
  probe = make_probe(seed=0)
  task = make_task(DX, DU, LOW, HIGH)
  _, learner = make_learner(task, hidden=(64, 64), batch_size=256, precision="bf16")
  state = jax.jit(learner.init)(jax.random.key(0))
  data = probe.dataset(jax.random.key(100), 8192)
  state, _ = train_on_dataset(learner, state, data, hparams(lr=1e-3, tau=1e-2),
                              jax.random.key(200), 3000, 256)
  assert int(state.updates) == 3000 and int(state.nonfinite) == 0
  x = probe.heldout(jax.random.key(300))
  mu, l_mat = jax.jit(learner.policy_and_l)(state, x)
  v = jax.jit(lambda s, x: learner.q(s, x, learner.policy(s, x)))(state, x)  # Q(x, mu) = V
  assert np.abs(np.asarray(mu - probe.a(x))).mean() < 0.03
  assert np.abs(np.asarray(v - probe.b(x))).mean() < 0.05
  p, p_true = np.asarray(naf.precision(l_mat)), 2 * np.asarray(probe.M)
  rel = np.linalg.norm(p - p_true[None], axis=(1, 2)) / np.linalg.norm(p_true)
  assert rel.mean() < 0.1, rel.mean()
