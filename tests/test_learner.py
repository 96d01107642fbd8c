"""The fused, guarded Adam step equals optax.adam followed by a soft target update, and a
skipped step leaves every leaf bit-for-bit unchanged."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxnaf.algos import learner


def _tree(key):
  k1, k2 = jax.random.split(key)
  return {"w": jax.random.normal(k1, (5, 3)), "b": jax.random.normal(k2, (3,))}


def test_guarded_adam_matches_optax_and_soft_update():
  params = _tree(jax.random.PRNGKey(0))
  target = _tree(jax.random.PRNGKey(1))
  lr, tau = 3e-2, 0.1
  opt = optax.adam(lr)
  o_state = opt.init(params)
  p_ref, t_ref = params, target
  p, a_state, t = params, learner.adam_init(params), target
  for i in range(5):
    g = _tree(jax.random.PRNGKey(10 + i))
    upd, o_state = opt.update(g, o_state, p_ref)
    p_ref = optax.apply_updates(p_ref, upd)
    t_ref = jax.tree.map(lambda a, b: tau * b + (1 - tau) * a, t_ref, p_ref)
    p, a_state, t = learner.guarded_adam(g, a_state, p, t, lr, tau, jnp.array(True))
  for a, b in zip(jax.tree.leaves((p, t)), jax.tree.leaves((p_ref, t_ref))):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  assert int(a_state.count) == 5


def test_skipped_step_changes_nothing():
  params = _tree(jax.random.PRNGKey(0))
  target = _tree(jax.random.PRNGKey(1))
  state = learner.adam_init(params)
  g = _tree(jax.random.PRNGKey(2))
  p, state, t = learner.guarded_adam(g, state, params, target, 1e-2, 0.1, jnp.array(True))
  bad = jax.tree.map(lambda a: a.at[0].set(jnp.nan), g)
  p2, state2, t2 = jax.jit(learner.guarded_adam)(bad, state, p, t, 1e-2, 0.1,
                                                 learner.all_finite(bad))
  for a, b in zip(jax.tree.leaves((p2, state2, t2)), jax.tree.leaves((p, state, t))):
    np.testing.assert_array_equal(a, b)
  assert not bool(learner.all_finite(bad)) and bool(learner.all_finite(g))
