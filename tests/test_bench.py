"""jaxnaf-bench's worker on a tiny lqr learner: the JSON it prints holds every figure,
and the update profile's parts and XLA's FLOP count are consistent with the update."""

import json
import os

from jaxnaf import envs
from jaxnaf.cli import bench
from jaxnaf.config import TrainConfig
from jaxnaf.training import measure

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
  matmul = measure.update_matmul_flops(cfg, envs.make("lqr"))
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


def test_sweep_bound_recovers_a_known_step_cost(tmp_path):
  """benchmarks/sweep_bound.py: vector-step times made from T(N) = L + c N are fitted back
  to L and c, and the caps follow (L alone: N / L; c alone: 1 / c); the committed bound
  JSON is what the script writes from the committed profile."""
  from conftest import load_experiment

  sb = load_experiment("sweep_bound", "benchmarks")
  L, c = 2.5, 0.02  # ms, ms a member
  res = [{"members": n, "variant": "v", "vector_step_ms": L + c * n} for n in (64, 256, 1024)]
  (row,) = sb.bound(res, target=100_000, members=256)
  assert abs(row["fixed_ms_per_vector_step"] - L) < 1e-9
  assert abs(row["us_per_member_env_step"] - c * 1e3) < 1e-9
  at = row["at_256"]
  assert abs(at["fixed_alone_caps_env_steps_per_s"] - 256 / L * 1e3) < 1e-6
  assert abs(at["per_member_alone_caps_env_steps_per_s"] - 1 / c * 1e3) < 1e-6
  assert abs(at["needs_us_per_member_at_this_fixed"] - (2.56 - L) / 256 * 1e3) < 1e-9
  assert sb.bound(res[:1], 100_000, 256) == []  # one member count: nothing to fit

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  out = tmp_path / "bound.json"
  src = "benchmarks/results/gpu_ant_sweep_update_gate.json"
  cwd = os.getcwd()
  try:
    os.chdir(root)
    assert sb.main([src, "--target", "100000", "--members", "256", "--out", str(out)]) == 0
  finally:
    os.chdir(cwd)
  with open(os.path.join(root, "benchmarks/results/gpu_ant_sweep_bound.json")) as f:
    committed = json.load(f)
  assert json.loads(out.read_text())["variants"] == committed["variants"]
