"""--update-gate: the mask gate (updates computed, applied inside Adam's pass only where R
is ready) trains a vmapped sweep bit for bit as the cond gate does, across the ready
transition: the first chunks before R holds a batch, then after. Algorithm 2's fictional
updates (gated on R_f the same way) too.

Compiled as users' programs are (conftest.RUN_HEAVY): at the tests' -O0 the two programs'
different code around the same update rounds a few elements 1 ulp apart."""

import jax
import numpy as np
import pytest

from conftest import RUN_HEAVY
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import sweep, trainer

# warmup = batch_size = 24 transitions: chunk 0 (10 steps) and 1 (20) wait, chunk 2 turns
# ready on its 4th step, chunk 3 updates throughout.
KW = dict(env="lqr", horizon=10, buffer_capacity=200, batch_size=24, hidden=(16, 16),
          updates_per_step=2, eval_episodes=1, eval_every=1)
CHUNKS = 4


def _run(gate, **kw):
  cfg = TrainConfig(**{**KW, **kw}, update_gate=gate).validate()
  m = sweep.members([HParams(lr=1e-3), HParams(lr=1e-2)], (3, 4))
  sw = sweep.make(trainer.make(cfg), m, mesh=None, member_batch="all")  # vmap: a select
  with jax.numpy_rank_promotion("allow"):
    states, ms = [], []
    state = sw.init()
    step = sw.train_step.lower(state).compile(RUN_HEAVY)
    for _ in range(CHUNKS):
      state, metrics = step(state)
      states.append(jax.device_get(state))
      ms.append(jax.device_get(metrics))
  return states, ms


@pytest.mark.parametrize("kw", [dict(algo="naf"), dict(algo="ddpg"),
                                dict(algo="naf", model="fitted", refit_episodes=1,
                                     rollout_length=3, rollout_every=5)],
                         ids=["naf", "ddpg", "naf-fitted"])
def test_mask_gate_is_the_cond_gate_bit_for_bit(kw):
  cond, mask = _run("cond", **kw), _run("mask", **kw)
  # Updates from R (learner.updates counts the fictional ones too).
  updates = [np.asarray(s.learner.updates) - (0 if s.mb is None else np.asarray(
      s.mb.fictional_updates)) for s in cond[0]]
  assert np.all(updates[1] == 0) and np.all(updates[2] > 0)  # the transition is covered
  assert np.all(updates[3] > updates[2])
  for c, k in zip(cond[0], mask[0]):
    leaves_c, leaves_k = jax.tree.leaves(c), jax.tree.leaves(k)
    assert len(leaves_c) == len(leaves_k)
    for a, b in zip(leaves_c, leaves_k):
      np.testing.assert_array_equal(a, b)
  for c, k in zip(cond[1], mask[1]):
    assert c.keys() == k.keys()
    for name in c:
      np.testing.assert_array_equal(c[name], k[name], err_msg=name)
  assert np.all(np.asarray(mask[0][-1].learner.nonfinite) == 0)
  if "model" in kw:  # R_f's gate turns too
    fict = [np.asarray(s.mb.fictional_updates) for s in mask[0]]
    assert np.all(fict[0] == 0) and np.all(fict[-1] > 0)


def test_unknown_gate_is_one_clear_line():
  with pytest.raises(ValueError, match="update_gate: unknown gate 'select'"):
    TrainConfig(**KW, update_gate="select").validate()
