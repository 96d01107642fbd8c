"""jaxnaf-bench's worker on a tiny lqr learner: the JSON it prints holds every figure,
and the update profile's parts and XLA's FLOP count are consistent with the update."""

import json

from jaxnaf import envs
from jaxnaf.cli import bench
from jaxnaf.config import TrainConfig

ARGS = ["--worker", "--env", "lqr", "--horizon", "10", "--hidden", "16,16", "--buffer",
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


def _gpu_flags():
  from conftest import load_experiment

  mod = load_experiment("gpu_flags", "benchmarks")
  return mod, mod.__file__


def test_gpu_flags_summary_and_its_committed_report():
  """benchmarks/gpu_flags.py: each variant's sweep parses as the paper-budget sweep, ratios
  are to the default's throughput, and the committed report is its own summary."""
  import os

  from jaxnaf.cli import sweep as sweep_cli

  gf, path = _gpu_flags()
  args = sweep_cli.build_parser().parse_args(gf.sweep_argv("gripper_mobile", 30, "/tmp/x"))
  assert (args.env, args.algo, args.seeds, args.lr, args.episodes) == (
      "gripper_mobile", "naf", "5", "1e-3", "30") and not args.compile_cache

  def sweep(rate):
    return {"command": "c", "versions": {"machine": "m"},
            "programs": [{"episodes_done": 30.0, "compile_s": 60.0, "wall_s": 40.0,
                          "aggregate_env_steps_per_s": rate}]}

  r = gf.summarise({"default": sweep(600.0), "none": sweep(150.0)})
  assert r["machine"] == "m" and r["variants"]["none"]["vs_default"] == 0.25
  assert r["variants"]["default"]["vs_default"] == 1.0

  saved = json.load(open(os.path.join(os.path.dirname(path), "results",
                                      "gpu_gripper_mobile_flags.json")))
  assert "H200" in saved["machine"] and set(saved["variants"]) == set(gf.VARIANTS)
  for name, row in saved["variants"].items():
    assert row["xla_flags"] == gf.VARIANTS[name]
    base = saved["variants"]["default"]["aggregate_env_steps_per_s"]
    assert row["vs_default"] == round(row["aggregate_env_steps_per_s"] / base, 3)


def test_gpu_flags_refuses_an_unknown_variant(capsys):
  gf, _ = _gpu_flags()
  assert gf.main(["--variants", "default,graphs"]) == 2
  err = capsys.readouterr().err.strip()
  assert err.count("\n") == 0 and "unknown variant(s) graphs" in err
