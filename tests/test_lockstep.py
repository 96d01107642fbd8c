"""A sweep's members step together on fixed-length tasks, so sweep.make passes their shared
episode count unbatched (trainer.Lockstep) and the conds it decides stay conds under vmap:
the updates before R holds a batch, Algorithm 2's imagination and fictional updates (off
after imagination_episodes) and its refit every n-th episode. The sweep trains bit for
bit as the plain vmap of train_step, in which each of those is a select running both
branches for every member, across every transition: R turning ready, the first refit,
imagination switching off.

Compiled as users' programs are (conftest.RUN_HEAVY): at the tests' -O0 two programs'
different code around the same arithmetic may round a few elements 1 ulp apart."""

import jax
import numpy as np
import pytest

from conftest import RUN_HEAVY
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import sweep, trainer

# T = 10 steps; warmup = batch_size = 24: chunks 0 and 1 wait, chunk 2 turns ready on its
# 4th step. Fitted model: a refit every 2 episodes (the first ends chunk 1), imagination
# every 5 steps, off after 4 episodes; iLQG episodes drawn per member.
KW = dict(env="lqr", horizon=10, buffer_capacity=200, batch_size=24, hidden=(16, 16),
          updates_per_step=2, eval_episodes=1, eval_every=1)
MB = dict(model="fitted", refit_episodes=2, rollout_length=3, rollout_every=5,
          imagination_episodes=4, fictional_capacity=200, ilqg_mix=0.5)
CHUNKS = 6


def _runs(cfg, member_batch="all"):
  """(states after each chunk) of sweep.make's step and of train_step over the members as
  it maps them (vmap, or lax.map for member_batch 1), from the same initial members."""
  m = sweep.members([HParams(lr=1e-3), HParams(lr=1e-2, noise_scale=0.5)], (3, 4))
  tr = trainer.make(cfg)
  sw = sweep.make(tr, m, mesh=None, member_batch=member_batch, donate=False)
  with jax.numpy_rank_promotion("allow"):
    start = sw.init()
    per = (jax.vmap(tr.train_step) if member_batch == "all"
           else lambda s: jax.lax.map(tr.train_step, s))
    steps = {"lockstep": sw.train_step.lower(start).compile(RUN_HEAVY),
             "per member": jax.jit(per).lower(start).compile(RUN_HEAVY)}
    out = {}
    for name, step in steps.items():
      state, states = start, []
      for _ in range(CHUNKS):
        state, metrics = step(state)
        states.append((jax.device_get(state), jax.device_get(metrics)))
      out[name] = states
  return tr, sw, start, out


@pytest.mark.parametrize("kw", [dict(algo="naf"), dict(algo="naf", **MB)],
                         ids=["naf", "naf-fitted-ilqg"])
def test_lockstep_sweep_is_the_per_member_vmap_bit_for_bit(kw):
  tr, _, _, out = _runs(TrainConfig(**KW, **kw).validate())
  assert tr.lockstep
  for (a, ma), (b, mb) in zip(out["lockstep"], out["per member"]):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
      np.testing.assert_array_equal(x, y)
    assert ma.keys() == mb.keys()
    for name in ma:
      np.testing.assert_array_equal(ma[name], mb[name], err_msg=name)
  states = [s for s, _ in out["lockstep"]]
  updates = [np.asarray(s.learner.updates) for s in states]
  assert np.all(updates[1] == 0) and np.all(updates[2] > 0)  # R's transition is covered
  if "model" in kw:  # the first refit, imagination on, then off, iLQG episodes drawn
    assert [int(s.mb.refits[0]) for s in states] == [0, 1, 1, 2, 2, 3]
    fict = [np.asarray(s.mb.fictional_updates) for s in states]
    assert np.all(fict[2] > 0) and np.all(fict[3] == fict[-1]) and np.all(fict[3] > fict[2])
    assert np.asarray(states[-1].mb.ilqg_episodes).sum() > 0


def test_lockstep_conds_stay_conds():
  """The structural point of it: in the vmapped sweep's compiled step the gates are
  conditionals (not selects over the learner and Algorithm 2's state)."""
  cfg = TrainConfig(**KW, **MB).validate()
  m = sweep.members([HParams(), HParams(lr=1e-2)], (0, 1))
  tr = trainer.make(cfg)
  sw = sweep.make(tr, m, mesh=None, member_batch="all", donate=False)
  start = jax.eval_shape(sw.init)
  lock = sw.train_step.lower(start).as_text()
  plain = jax.jit(jax.vmap(tr.train_step)).lower(start).as_text()
  # updates before R fills, the refit, imagination, fictional updates (and iLQG's own)
  assert lock.count("stablehlo.case") >= plain.count("stablehlo.case") + 4


def test_lockstep_with_lax_map_members_is_the_loop():
  """member_batch 1 (CPU's default loop) takes the shared count too: the same run as the
  loop over members without it (NAF alone: the threading is what is tested here)."""
  cfg = TrainConfig(**KW).validate()
  _, _, _, out = _runs(cfg, member_batch=1)
  for (a, _), (b, _) in zip(out["lockstep"], out["per member"]):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
      np.testing.assert_array_equal(x, y)
