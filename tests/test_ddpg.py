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

from jaxnaf import networks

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
