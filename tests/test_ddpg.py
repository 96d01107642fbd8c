"""DDPG baseline: the one-step probe, the critic loss, the guard, batch norm."""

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
  make_config,
  make_learner,
  make_probe,
  make_task,
  random_batch,
  train_on_dataset,
  tree_equal,
)

from jaxnaf.algos import networks

DX, DU = 3, 2
ddpg_actor = networks.ddpg_actor
ddpg_critic = networks.ddpg_critic


@pytest.fixture(scope="module")
def setup():
  task = make_task(DX, DU, LOW, HIGH)
  cfg, learner = make_learner(task, algo="ddpg", batch_size=16)
  init = jax.jit(learner.init)
  return dict(task=task, cfg=cfg, learner=learner, init=init, state=init(jax.random.key(0)),
              update=jax.jit(learner.update), bounds=(jnp.asarray(LOW), jnp.asarray(HIGH)))


def test_config_rules_for_ddpg():
  with pytest.raises(ValueError, match="^hidden"):
    make_config(algo="ddpg", hidden=(32,))
  make_config(algo="ddpg", exploration="gaussian")


def test_init_shapes_and_interface(setup):
  s, learner = setup["state"], setup["learner"]
  assert learner.policy_and_l is None
  assert set(s.params) == {"actor", "critic"}
  # u enters the critic at its second layer.
  assert s.params["critic"]["trunk"]["layers"][1]["w"].shape == (32 + DU, 32)
  assert s.params["actor"]["out"]["w"].shape == (32, DU)
  assert set(s.opt_state) == {"actor", "critic"}
  assert tree_equal(s.params, s.target_params)
  x = jax.random.uniform(jax.random.key(1), (8, DX), minval=-1.0, maxval=1.0)
  mu = np.asarray(jax.jit(learner.policy)(s, x))
  assert mu.shape == (8, DU) and np.all(mu >= LOW) and np.all(mu <= HIGH)
  assert jax.jit(learner.q)(s, x, jnp.asarray(mu)).shape == (8,)


def test_critic_loss_is_the_td_error_with_target_networks(setup):
  """metrics['loss'] = mean (r + gamma Q'(x', mu'(x')) - Q(x, u))^2, with the targets."""
  s = setup["state"]
  leaves, treedef = jax.tree.flatten(s.params)
  keys = jax.random.split(jax.random.key(2), len(leaves))
  target = jax.tree.unflatten(treedef, [a + 0.1 * jax.random.normal(k, a.shape)
                                        for a, k in zip(leaves, keys)])
  s = s._replace(target_params=target)
  batch = random_batch(jax.random.key(3), setup["task"], 16)
  hp = hparams(gamma=0.9)
  _, m = setup["update"](s, batch, hp)

  @jax.jit
  def expected(params, target):
    mu_next, _ = ddpg_actor(target, {}, batch.x_next, False, setup["bounds"])
    q_next, _ = ddpg_critic(target, {}, batch.x_next, mu_next, False)
    y = batch.r + 0.9 * (1.0 - batch.terminal) * q_next
    q, _ = ddpg_critic(params, {}, batch.x, batch.u, False)
    mu, _ = ddpg_actor(params, {}, batch.x, False, setup["bounds"])
    q_mu, _ = ddpg_critic(params, {}, batch.x, mu, False)
    return jnp.mean((y - q) ** 2), -jnp.mean(q_mu)

  c_loss, a_loss = expected(s.params, target)
  np.testing.assert_allclose(float(m["loss"]), float(c_loss), rtol=1e-5)
  np.testing.assert_allclose(float(m["actor_loss"]), float(a_loss), rtol=1e-5, atol=1e-7)
  wrong, _ = expected(s.params, s.params)  # online nets as the target: differs
  assert abs(float(wrong) - float(c_loss)) > 1e-4


def test_actor_step_ascends_q(setup):
  """One update with only the actor moving (lr = tiny) raises mean Q(x, mu(x))."""
  s = setup["state"]
  batch = random_batch(jax.random.key(4), setup["task"], 16)
  hp = hparams(lr=1e-12, actor_lr=1e-3)
  new, m = setup["update"](s, batch, hp)
  q_mu = jax.jit(lambda st: jnp.mean(setup["learner"].q(st, batch.x,
                                                         setup["learner"].policy(st, batch.x))))
  # Evaluate with the old critic, so only the actor's change counts.
  moved = new._replace(params={"actor": new.params["actor"], "critic": s.params["critic"]})
  assert float(q_mu(moved)) > float(q_mu(s))
  assert not tree_equal(new.params["actor"], s.params["actor"])


def test_probe_actor_learns_argmax():
  probe = make_probe(seed=0)
  task = make_task(DX, DU, LOW, HIGH)
  cfg, learner = make_learner(task, algo="ddpg", hidden=(64, 64), batch_size=256)
  state = jax.jit(learner.init)(jax.random.key(0))
  x = probe.heldout(jax.random.key(300))
  policy = jax.jit(learner.policy)
  err0 = float(jnp.abs(policy(state, x) - probe.a(x)).mean())
  data = probe.dataset(jax.random.key(100), 8192)
  hp = hparams(lr=1e-3, actor_lr=1e-3, tau=1e-2)
  state, metrics = train_on_dataset(learner, state, data, hp, jax.random.key(200), 3000, 256)
  assert int(state.updates) == 3000 and int(state.nonfinite) == 0
  loss = np.asarray(metrics["loss"])
  assert loss[-100:].mean() < 0.02 * loss[:100].mean()
  err = float(jnp.abs(policy(state, x) - probe.a(x)).mean())
  assert err < 0.12 and err < 0.5 * err0, (err, err0)
  # The critic's value of the optimal action is the known b(x).
  q_a = jax.jit(learner.q)(state, x, probe.a(x))
  assert float(jnp.abs(q_a - probe.b(x)).mean()) < 0.15


@pytest.mark.parametrize("field", ["r", "x_next"])
def test_nonfinite_batch_is_skipped(setup, field):
  s = setup["state"]
  batch = random_batch(jax.random.key(5), setup["task"], 16)
  arr = np.array(getattr(batch, field))
  arr.reshape(arr.shape[0], -1)[2, 0] = np.nan
  bad = batch._replace(**{field: jnp.asarray(arr)})
  hp = hparams()
  s1, m1 = setup["update"](s, bad, hp)
  assert float(m1["skipped"]) == 1.0
  assert int(s1.nonfinite) == 1 and int(s1.updates) == 0
  for name in ("params", "target_params", "opt_state", "stats", "target_stats"):
    assert tree_equal(getattr(s1, name), getattr(s, name)), name
  s2, m2 = setup["update"](s1, batch, hp)
  assert float(m2["skipped"]) == 0.0
  assert int(s2.updates) == 1 and int(s2.nonfinite) == 1
  assert not tree_equal(s2.params["actor"], s1.params["actor"])
  assert not tree_equal(s2.params["critic"], s1.params["critic"])


@pytest.fixture(scope="module")
def bn_trained():
  return bn_skip_case("ddpg")


def test_nonfinite_batch_is_skipped_with_batch_norm(bn_trained):
  """Everything, the target networks' batch-norm moments included, stays unchanged."""
  assert_skipped(*bn_trained)


def test_weight_decay_enters_the_critic_loss(setup):
  s = setup["state"]
  batch = random_batch(jax.random.key(6), setup["task"], 16)
  _, m0 = setup["update"](s, batch, hparams(weight_decay=0.0))
  _, m1 = setup["update"](s, batch, hparams(weight_decay=1e-2))
  w2 = sum(float(jnp.sum(p["w"] ** 2)) for p in
           s.params["critic"]["trunk"]["layers"] + [s.params["critic"]["out"]])
  np.testing.assert_allclose(float(m1["loss"]) - float(m0["loss"]), 1e-2 * w2, rtol=1e-4)


def test_batch_norm_variant():
  task = make_task(DX, DU, LOW, HIGH)
  cfg, learner = make_learner(task, algo="ddpg", batch_size=32, batch_norm=True)
  s0 = jax.jit(learner.init)(jax.random.key(0))
  assert set(s0.stats) == {"actor", "critic"}
  data = random_batch(jax.random.key(1), task, 512)
  data = data._replace(x=3.0 * data.x + 1.0, x_next=3.0 * data.x_next + 1.0)
  s, m = train_on_dataset(learner, s0, data, hparams(tau=0.1), jax.random.key(2), 50, 32)
  assert int(s.updates) == 50 and int(s.nonfinite) == 0
  assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(m))
  assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(s))
  for part in ("actor", "critic"):
    mean0 = np.asarray(s.stats[part]["bn"][0]["mean"])  # input moments moved towards 1
    assert np.all(mean0 > 0.2), part
  assert not tree_equal(s.target_stats, s0.target_stats)
  x = data.x[:64]
  mu = jax.jit(learner.policy)(s, x)
  q = np.asarray(jax.jit(learner.q)(s, x, mu))
  assert np.all(np.isfinite(q)) and np.all(np.asarray(mu) >= LOW)
  assert np.all(np.asarray(mu) <= HIGH)


# --- twin_q: clipped double Q-learning (TD3's; not in the paper) --------------------------


@pytest.mark.parametrize("batch_norm", [False, True])
def test_twin_q_trains_each_critic_on_the_smaller_target_q(batch_norm):
  """Critic i's updates are the single-critic updates of critic i against y = r + gamma
  min(Q'_1, Q'_2)(x', mu'(x')); the actor ascends critic 0. Target critic 1 is target
  critic 0 with its output shifted by +-5, so the min is exactly one target's Q'. In
  float64, as the NAF twin test (Adam's steps of ~0 gradients flip with f32 rounding)."""
  task = make_task(DX, DU, LOW, HIGH)
  _, single = make_learner(task, algo="ddpg", batch_size=32, batch_norm=batch_norm)
  _, twin = make_learner(task, algo="ddpg", batch_size=32, batch_norm=batch_norm,
                         twin_q=True)

  def net(tree, i):
    return jax.tree.map(lambda a: a[i], tree)

  def alone(s, i, target_critic):
    """Critic i of a twin state (the actor as it is), as a single-critic state."""
    crit = lambda t: {**t, "critic": net(t["critic"], i)} if t else t
    return s._replace(params=crit(s.params), stats=crit(s.stats),
                      target_params={**s.target_params, "critic": target_critic},
                      target_stats=crit(s.target_stats),
                      opt_state={"actor": s.opt_state["actor"], "critic": s.opt_state[
                          "critic"]._replace(mu=net(s.opt_state["critic"].mu, i),
                                             nu=net(s.opt_state["critic"].nu, i))})

  with jax.enable_x64(True):
    f64 = lambda t: jax.tree.map(
        lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
    s_twin = f64(jax.jit(twin.init)(jax.random.key(0)))
    assert all(a.shape[0] == 2 for a in jax.tree.leaves(s_twin.params["critic"]))
    assert not tree_equal(s_twin.params["critic"]["out"]["w"][0],
                          s_twin.params["critic"]["out"]["w"][1])
    hp = f64(hparams(mu_reg=1e-2)._replace(tau=jnp.zeros(())))  # frozen targets
    batches = [f64(random_batch(jax.random.key(k), task, 32)) for k in (1, 2, 3)]
    twin_update, single_update = jax.jit(twin.update), jax.jit(single.update)
    c0 = net(s_twin.target_params["critic"], 0)
    for shift, lower in ((5.0, 0), (-5.0, 1)):
      c1 = {**c0, "out": {**c0["out"], "b": c0["out"]["b"] + shift}}
      s = s_twin._replace(target_params={**s_twin.target_params, "critic": jax.tree.map(
          lambda a, b: jnp.stack([a, b]), c0, c1)})
      refs = [alone(s_twin, i, (c0, c1)[lower]) for i in (0, 1)]
      for b in batches:
        s, m = twin_update(s, b, hp)
        (refs[0], m0), (refs[1], m1) = (single_update(r, b, hp) for r in refs)
        np.testing.assert_allclose(m["loss"], (m0["loss"] + m1["loss"]) / 2, rtol=1e-12)
        np.testing.assert_allclose(m["actor_loss"], m0["actor_loss"], rtol=1e-12)
      for i in (0, 1):
        got = (net(s.params["critic"], i), net(s.stats.get("critic", {}), i))
        want = (refs[i].params["critic"], refs[i].stats.get("critic", {}))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
          np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
      for a, b in zip(jax.tree.leaves(s.params["actor"]), jax.tree.leaves(refs[0].params["actor"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    x, u = batches[0].x, batches[0].u
    np.testing.assert_array_equal(np.asarray(jax.jit(twin.q)(s_twin, x, u)),
                                  np.asarray(jax.jit(single.q)(alone(s_twin, 0, c0), x, u)))


def test_twin_q_trains_in_the_compiled_step():
  """The twin pair through the whole training step (acting, storing, updates, tests) on
  lqr, the pure-JAX task: counts, finite metrics, both critics moved and still distinct."""
  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import trainer

  cfg = TrainConfig(env="lqr", horizon=20, hidden=(16, 16), buffer_capacity=1000,
                    batch_size=8, updates_per_step=2, eval_episodes=2, algo="ddpg",
                    twin_q=True)
  tr = trainer.make(cfg)
  s0 = jax.jit(tr.init)(jax.random.PRNGKey(0), HParams())
  step = jax.jit(tr.train_step)
  s, m = step(s0)
  s, m = step(s)
  assert int(s.env_steps) == 40 and int(s.learner.updates) == 2 * (40 - 8 + 1)
  assert int(s.learner.nonfinite) == 0
  assert all(np.isfinite(v) for k, v in jax.device_get(m).items() if k != "train_return")
  w0, w = (x.learner.params["critic"]["out"]["w"] for x in (s0, s))
  assert w.shape[0] == 2 and not np.allclose(w[0], w[1])
  assert not np.allclose(w0[0], w[0]) and not np.allclose(w0[1], w[1])
  returns = np.asarray(jax.jit(tr.evaluate)(s, jax.random.PRNGKey(5)))
  assert returns.shape == (2,) and np.all(np.isfinite(returns))
