"""jaxnaf-bench's worker on a tiny lqr learner: the JSON it prints holds every figure,
and the update profile's parts and XLA's FLOP count are consistent with the update."""

import json

from jaxnaf import bench, envs
from jaxnaf.config import TrainConfig

ARGS = ["--worker", "--env", "lqr", "--horizon", "10", "--hidden", "16", "16", "--buffer",
        "500", "--batch-size", "8", "--updates-per-step", "1", "--updates", "20",
        "--repeats", "1"]


def test_worker_reports_the_update_profile(capsys):
  assert bench.main(ARGS) == 0
  (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("JSON ")]
  res = json.loads(line[5:])
  for k in ("train_env_steps_per_s", "env_steps_per_s", "updates_per_s", "compile_s"):
    assert res[k] > 0, k
  prof = res["update_profile"]
  for k in ("sample_us", "forward_us", "optimiser_us", "update_us"):
    assert 0 < prof[k] < 1e6, (k, prof)
  assert prof["backward_us"] == prof["update_us"] - prof["sample_us"] - prof["forward_us"] - (
      prof["optimiser_us"])
  # XLA counts every op of one update: at least the matmuls counted by hand (forward,
  # backward, target V), and the elementwise work of these small nets stays below it.
  cfg = TrainConfig(env="lqr", horizon=10, hidden=(16, 16), batch_size=8)
  matmul = bench.update_matmul_flops(cfg, envs.make("lqr"))
  assert res["update_matmul_mflop"] * 1e6 == matmul
  assert matmul <= prof["xla_flop_per_update"] <= 3 * matmul, (matmul, prof)
  assert prof["xla_bytes_accessed_per_update"] > 0


def test_worker_measures_the_precision_it_is_given(capsys):
  assert bench.main(ARGS + ["--precision", "bf16"]) == 0
  (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("JSON ")]
  res = json.loads(line[5:])
  assert res["config"]["precision"] == "bf16" and res["train_env_steps_per_s"] > 0
