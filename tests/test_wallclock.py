"""experiments/wallclock.py's peer (brax's SAC): its configs are arguments brax's trainer
takes, and it is tested as ours are, every EVAL_EVERY_STEPS env steps and at most once per
vector episode."""

import inspect

import pytest
from conftest import load_experiment


@pytest.fixture(scope="module")
def wallclock():
  return load_experiment("wallclock")


def test_peer_configs_are_brax_sac_arguments(wallclock):
  from brax.training.agents.sac import train as sac

  takes = set(inspect.signature(sac.train).parameters)
  peers = {n: kw for n, (learner, kw) in wallclock.CONFIGS.items() if learner == "sac"}
  assert {"sac-k8", "sac-k1024"} <= set(peers)
  for kw in peers.values():
    assert set(kw) <= takes


@pytest.mark.parametrize("k,minutes,every", [(8, 30, 16_000), (32, 60, 32_000),
                                             (1024, 15, 1_024_000)])
def test_peer_schedule_tests_as_ours_do(wallclock, k, minutes, every):
  total, num_evals = wallclock.peer_schedule(k, minutes)
  assert total // num_evals == every or (num_evals == 2 and total // 2 >= every)
  assert total >= 100 * k * 60 * minutes  # a bound the time limit reaches first
  if k == 8:  # the committed sac-k8 runs' schedule
    assert (total, num_evals) == (2000 * 60 * minutes, 2000 * 60 * minutes // 16_000)
