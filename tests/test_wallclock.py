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


def test_report_reads_runs_and_tags_its_files(wallclock, tmp_path, capsys):
  """--report over two seeds' metrics.csv: minutes run, env-steps/s and the first test's
  mean ± CI, and --tag's file names beside the untagged report's."""
  for seed, ys in ((0, [900, 1600, 2100]), (1, [1000, 1400, 1900])):
    where = tmp_path / "ant" / "naf-k32" / f"seed-{seed}"
    where.mkdir(parents=True)
    rows = ["wall_s,env_steps,test_return,q,step_reward"]
    rows += [f"{60 * (k + 1)},{32000 * (k + 1)},{y},90,1.0" for k, y in enumerate(ys)]
    (where / "metrics.csv").write_text("\n".join(rows) + "\n")
  out = str(tmp_path)
  args = ["--env", "ant", "--configs", "naf-k32", "--seeds", "0,1", "--minutes", "3",
          "--out", out, "--report"]
  assert wallclock.main(args) == 0 and wallclock.main(args + ["--tag", "two"]) == 0
  for stem in ("ant_3min", "ant_3min_two"):
    assert (tmp_path / f"curves_{stem}.png").exists()
  text = (tmp_path / "results_ant_3min_two.md").read_text()
  assert "| naf-k32 | 2 | 3 ± 0 | 533 ± 0 | 950 ± 635 |" in text  # 32,000 steps a minute
  assert "--tag two" in text and "--report" not in text
  with pytest.raises(SystemExit):
    wallclock.main(args + ["--tag", "a/b"])
  assert "--tag: letters, digits" in capsys.readouterr().err
