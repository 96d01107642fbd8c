"""--adam-moments bf16: Adam's m and v stored in bf16 with stochastic rounding, the step
computed in f32. The default (f32) is the former update bit for bit; the rounding is
unbiased and exact on bf16 values (a skipped update keeps the moments); the state's other
leaves stay f32 and the memory planner counts the moments at 2 bytes; NAF learns as it does
with f32 moments (the probe with a known answer, and test returns from the same seeds).
--decay-in-adam (the L2 penalty's gradient added in Adam's pass) is the same update."""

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

from jaxnaf.algos import learner, naf
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import memory, sweep, trainer

DX, DU = 3, 2


def _former_guarded_adam(grads, opt, params, target, lr, tau, ok, b1=0.9, b2=0.999,
                         eps=1e-8):
  """guarded_adam as it was before stored moments had a dtype (the reference)."""
  count = opt.count + ok.astype(jnp.int32)
  c = jnp.maximum(count, 1).astype(jnp.float32)
  bc1, bc2 = 1.0 - b1**c, 1.0 - b2**c
  okf = ok.astype(jnp.float32)

  def leaf(p, g, m, v, t):
    g = jnp.where(ok, g, 0.0)
    m_new = m + okf * (1.0 - b1) * (g - m)
    v_new = v + okf * (1.0 - b2) * (g * g - v)
    p_new = p - okf * lr * (m_new / bc1) / (jnp.sqrt(v_new / bc2) + eps)
    t_new = t + okf * tau * (p_new - t)
    return p_new, m_new, v_new, t_new

  flat, treedef = jax.tree.flatten(params)
  out = [leaf(*a) for a in zip(flat, treedef.flatten_up_to(grads),
                               treedef.flatten_up_to(opt.mu), treedef.flatten_up_to(opt.nu),
                               treedef.flatten_up_to(target))]
  p, m, v, t = (treedef.unflatten([o[i] for o in out]) for i in range(4))
  return p, learner.AdamState(count, m, v), t


def _tree(key, scale=1.0):
  k = jax.random.split(key, 2)
  return {"w": scale * jax.random.normal(k[0], (3, 20, 30)),
          "b": scale * jax.random.normal(k[1], (30,))}


def _bits(tree):
  return [(np.asarray(a).dtype, np.asarray(a).tobytes()) for a in jax.tree.leaves(tree)]


def test_default_moments_are_f32_and_the_update_is_the_former_one_bit_for_bit():
  params, target = _tree(jax.random.key(0)), _tree(jax.random.key(1))
  opt = learner.adam_init(params)
  assert all(a.dtype == jnp.float32 for a in jax.tree.leaves((opt.mu, opt.nu)))
  assert TrainConfig().adam_moments == "f32" and TrainConfig().moments_dtype == jnp.float32
  new, old = jax.jit(learner.guarded_adam), jax.jit(_former_guarded_adam)
  for i in range(3):  # a few steps, so the moments are not zero
    g = _tree(jax.random.key(10 + i), 0.1)
    a = new(g, opt, params, target, 1e-3, 1e-2, jnp.bool_(True))
    b = old(g, opt, params, target, 1e-3, 1e-2, jnp.bool_(True))
    assert _bits(a) == _bits(b)
    params, opt, target = a
  bad = jax.tree.map(lambda x: x.at[0].set(jnp.nan), g)
  a = new(bad, opt, params, target, 1e-3, 1e-2, jnp.bool_(False))
  assert _bits(a) == _bits(old(bad, opt, params, target, 1e-3, 1e-2, jnp.bool_(False)))
  assert _bits(a) == _bits((params, opt, target))  # a skip changes nothing


def test_stochastic_rounding_is_unbiased_and_exact_on_bf16_values():
  # In [1, 1 + 0.3 ulp): nearest rounding always returns 1, off by -0.15 ulp on average.
  x = jax.random.uniform(jax.random.key(2), (1 << 20,), minval=1.0, maxval=1.0 + 0.3 * 2**-7)
  bits = learner._hash32(jnp.arange(x.size, dtype=jnp.uint32))
  r = learner.to_bf16_stochastic(x, bits)
  assert r.dtype == jnp.bfloat16
  r32 = np.asarray(r, np.float64)
  lo = np.asarray(x.astype(jnp.bfloat16), np.float64)  # nearest, for the ulp's scale
  ulp = 2.0**-7  # bf16's spacing in [1, 2)
  # Each result is one of the two bf16 neighbours of x, and on average x itself.
  xs = np.asarray(x, np.float64)
  assert np.all((r32 == np.floor(xs / ulp) * ulp) | (r32 == np.ceil(xs / ulp) * ulp))
  assert abs(np.mean(r32 - xs)) < 0.01 * ulp
  assert abs(np.mean(lo - xs)) > 0.1 * ulp
  vals = jnp.asarray([1.5, 0.0, -2.25, 3e-30, jnp.inf], jnp.bfloat16).astype(jnp.float32)
  for b in (0, 0xFFFF, 0xFFFFFFFF):
    out = learner.to_bf16_stochastic(vals, jnp.full(vals.shape, b, jnp.uint32))
    assert _bits(out.astype(jnp.float32)) == _bits(vals)


def test_bf16_moments_follow_f32_moments_over_many_steps():
  """Noisy gradients, 2,000 steps: round-to-nearest would freeze v (its steps are below
  half a bf16 ulp); stochastic rounding keeps v and the parameters with f32's."""
  p0 = _tree(jax.random.key(3))

  def run(dtype):
    def f(c, key):
      params, opt, target = c
      g = jax.tree.map(lambda a: 0.1 * jax.random.normal(key, a.shape) + 0.01 * a, params)
      return learner.guarded_adam(g, opt, params, target, 1e-3, 1e-3, jnp.bool_(True)), ()
    return jax.jit(lambda c: jax.lax.scan(f, c, jax.random.split(jax.random.key(4), 2000))[0])(
        (p0, learner.adam_init(p0, dtype), p0))

  (p32, o32, t32), (pb, ob, tb) = run(None), run(jnp.bfloat16)
  assert ob.mu["w"].dtype == ob.nu["w"].dtype == jnp.bfloat16 and pb["w"].dtype == jnp.float32
  moved = float(jnp.max(jnp.abs(p32["w"] - p0["w"])))
  assert float(jnp.max(jnp.abs(pb["w"] - p32["w"]))) < 0.05 * moved
  v32, vb = np.asarray(o32.nu["w"]), np.asarray(ob.nu["w"], np.float32)
  assert abs(np.mean(vb / v32) - 1.0) < 0.02, np.mean(vb / v32)
  assert np.mean(np.abs(vb - v32) / v32) < 0.1


@pytest.mark.parametrize("algo", ["naf", "ddpg"])
def test_bf16_moments_state_and_skip(algo):
  task = make_task(DX, DU, LOW, HIGH)
  cfg, lr = make_learner(task, algo=algo, batch_size=64, adam_moments="bf16")
  assert cfg.moments_dtype == jnp.bfloat16
  state = jax.jit(lr.init)(jax.random.key(0))
  batch = random_batch(jax.random.key(3), task, 64)
  s1, m1 = jax.jit(lr.update)(state, batch, hparams())
  assert float(m1["skipped"]) == 0.0 and int(s1.updates) == 1
  opts = s1.opt_state.values() if algo == "ddpg" else [s1.opt_state]
  for o in opts:
    assert all(a.dtype == jnp.bfloat16 for a in jax.tree.leaves((o.mu, o.nu)))
    assert o.count.dtype == jnp.int32
  assert all(a.dtype == jnp.float32 for a in jax.tree.leaves((s1.params, s1.target_params)))
  bad = batch._replace(r=batch.r.at[5].set(jnp.nan))
  s2, m2 = jax.jit(lr.update)(s1, bad, hparams())
  assert_skipped(s1, s2, m2)


def test_bf16_moments_naf_solves_the_probe_as_f32_does():
  """test_naf's one-step probe (mu = a, V = b, P = 2M known), the same seeds and batches
  with f32 and bf16 moments: the same tolerances, and errors within 25% of f32's."""
  probe = make_probe(seed=0)
  task = make_task(DX, DU, LOW, HIGH)
  data = probe.dataset(jax.random.key(100), 8192)
  x = probe.heldout(jax.random.key(300))
  errs = {}
  for moments in ("f32", "bf16"):
    _, lr = make_learner(task, hidden=(64, 64), batch_size=256, adam_moments=moments)
    state = jax.jit(lr.init)(jax.random.key(0))
    state, _ = train_on_dataset(lr, state, data, hparams(lr=1e-3, tau=1e-2),
                                jax.random.key(200), 3000, 256)
    assert int(state.updates) == 3000 and int(state.nonfinite) == 0
    mu, l_mat = jax.jit(lr.policy_and_l)(state, x)
    v = jax.jit(lambda s, x, lr=lr: lr.q(s, x, lr.policy(s, x)))(state, x)
    p, p_true = np.asarray(naf.precision(l_mat)), 2 * np.asarray(probe.M)
    errs[moments] = np.asarray([
        np.abs(np.asarray(mu - probe.a(x))).mean(), np.abs(np.asarray(v - probe.b(x))).mean(),
        (np.linalg.norm(p - p_true[None], axis=(1, 2)) / np.linalg.norm(p_true)).mean()])
  for e in errs.values():
    assert e[0] < 0.03 and e[1] < 0.05 and e[2] < 0.1, e
  assert np.all(np.abs(errs["bf16"] - errs["f32"]) <= 0.25 * errs["f32"] + 2e-3), errs


def test_memory_planner_counts_the_moments_at_their_dtype():
  """The sweep's state per device: bf16 moments save 2 bytes for each of m's and v's
  elements, and nothing else changes (jax.eval_shape, nothing allocated)."""
  kw = dict(env="lqr", horizon=20, buffer_capacity=300, batch_size=16, hidden=(16, 16),
            updates_per_step=1)
  m = sweep.members([HParams()], range(4))
  needs, moments = {}, {}
  for dt in ("f32", "bf16"):
    sw = sweep.make(trainer.make(TrainConfig(**kw, adam_moments=dt).validate()), m)
    shapes = sw.shapes()
    needs[dt] = sw.need(False)
    opt = shapes.learner.opt_state
    moments[dt] = sum(int(np.prod(a.shape)) for a in jax.tree.leaves((opt.mu, opt.nu)))
    assert all(a.dtype == (jnp.bfloat16 if dt == "bf16" else jnp.float32)
               for a in jax.tree.leaves((opt.mu, opt.nu)))
  assert moments["f32"] == moments["bf16"] > 0
  assert needs["f32"].state - needs["bf16"].state == 2 * moments["f32"]
  assert needs["f32"].replay == needs["bf16"].replay
  # A limit between the two: f32's moments do not fit, bf16's do.
  lim = memory.Limit((needs["f32"].state + needs["bf16"].state) // 2, "test's", False)
  assert not memory.fits(needs["f32"], 1, lim) and memory.fits(needs["bf16"], 1, lim)


def test_bf16_moments_test_returns_track_f32():
  """Training from the same seeds (lqr, 32x32 nets; benchmarks/adam_moments_parity.py at
  a shorter length): every member's test returns with bf16 moments stay within 5% of
  f32's on average, and the last tests' means within 10%. The first test precedes any
  update, so it is equal."""
  kw = dict(env="lqr", horizon=20, buffer_capacity=1000, batch_size=32, hidden=(32, 32),
            updates_per_step=2, eval_episodes=2, eval_every=2)
  m = sweep.members([HParams()], range(4))
  returns = {}
  for dt in ("f32", "bf16"):
    sw = sweep.make(trainer.make(TrainConfig(**kw, adam_moments=dt).validate()), m)
    with jax.numpy_rank_promotion("allow"):
      _, hist = sweep.run(sw, 12)
    returns[dt] = np.asarray(hist.test_returns)  # [tests, members]
  a, b = returns["f32"], returns["bf16"]
  assert a.shape == b.shape == (7, 4)
  np.testing.assert_array_equal(a[0], b[0])
  assert not np.array_equal(a, b)  # the bf16 moments are really used
  scale = np.mean(np.abs(a))
  assert np.mean(np.abs(b - a)) < 0.05 * scale, (a, b)
  assert abs(b[-3:].mean() - a[-3:].mean()) < 0.1 * abs(a[-3:].mean()), (a, b)


@pytest.mark.parametrize("algo,twin", [("naf", False), ("naf", True), ("ddpg", False)])
def test_decay_in_adam_is_the_same_update(algo, twin):
  """--decay-in-adam adds the penalty's gradient in Adam's pass: the same update (the
  objective and the gradient are the same sums), and a non-finite batch is still skipped."""
  task = make_task(DX, DU, LOW, HIGH)
  _, off = make_learner(task, algo=algo, batch_size=64, twin_q=twin)
  _, on = make_learner(task, algo=algo, batch_size=64, twin_q=twin, decay_in_adam=True)
  state = jax.jit(off.init)(jax.random.key(0))
  hp = hparams(weight_decay=1e-2)
  for i in range(3):
    batch = random_batch(jax.random.key(5 + i), task, 64)
    s_off, m_off = jax.jit(off.update)(state, batch, hp)
    s_on, m_on = jax.jit(on.update)(state, batch, hp)
    for k in m_off:
      np.testing.assert_allclose(m_on[k], m_off[k], rtol=1e-5, err_msg=k)
    for a, b in zip(jax.tree.leaves(s_on), jax.tree.leaves(s_off)):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    state = s_off
  moved = sum(float(jnp.sum(jnp.abs(a - b))) for a, b in zip(
      jax.tree.leaves(s_on.params), jax.tree.leaves(jax.jit(off.init)(jax.random.key(0)).params)))
  assert moved > 0
  bad = batch._replace(r=batch.r.at[5].set(jnp.nan))
  s2, m2 = jax.jit(on.update)(state, bad, hp)
  assert_skipped(state, s2, m2)
