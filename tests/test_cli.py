"""jaxnaf-train end to end: bad input is one line and exit code 2; a tiny run writes the
whole run directory; --help documents every option; every default validates."""

import csv
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from tbevents import scalars
from tiny import TINY

from jaxnaf.cli import train as cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import runlog


def _run(*args, timeout=600):
  return subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *args], capture_output=True,
                        text=True, timeout=timeout)


@pytest.mark.parametrize("args,needle", [
    (["--env", "nope"], "env: unknown environment 'nope'; valid:"),
    (["--lr", "-1"], "lr: must be > 0"),
    (["--batch-size", "128", "--buffer-capacity", "100"], "batch_size: 128 is larger than"),
    (["--exploration", "pinv", "--algo", "ddpg"], "exploration:"),
    (["--threads", "many"], "threads:"),
    (["--num-envs", "2", "--model", "fitted", "--env", "reacher_single"],
     "refit_episodes: 5 is not a multiple of num_envs 2: B fills with K episodes at a time"),
    (["--time-limit", "nan"], "time_limit: must be >= 0, got nan"),
])
def test_bad_input_is_one_line_exit_2(args, needle):
  p = _run(*args, timeout=120)
  assert p.returncode == 2, p.stderr
  lines = [ln for ln in p.stderr.splitlines() if ln.startswith("jaxnaf-train")]
  assert len(lines) == 1 and needle in lines[0], p.stderr
  assert "Traceback" not in p.stderr


def test_unknown_option_exit_2():
  p = _run("--no-such-option", timeout=120)
  assert p.returncode == 2 and "unrecognized arguments" in p.stderr


def test_defaults_validate_and_parse_roundtrip():
  _, cfg, hp = cli.parse([])
  assert cfg == TrainConfig()
  assert hp == HParams()
  cfg.validate()
  hp.validate()
  _, cfg, _ = cli.parse(["--hidden", "64,32", "--batch-norm", "--algo", "ddpg"])
  assert cfg.hidden == (64, 32) and cfg.batch_norm and cfg.algo == "ddpg"


def test_list_envs():
  p = _run("--list-envs", timeout=120)
  assert p.returncode == 0
  for name in ("ant", "inverted_pendulum", "swimmer", "gripper_mobile"):
    assert name in p.stdout
  (ant,) = [ln.split() for ln in p.stdout.splitlines() if ln.startswith("ant ")]
  assert ant[2:6] == ["27", "8", "1000", "yes"]


def test_tiny_run_writes_run_directory(tmp_path):
  run_dir = tmp_path / "run"
  p = _run(*TINY, "--episodes", "3", "--run-dir", str(run_dir))
  assert p.returncode == 0, p.stderr[-3000:]
  for f in ("config.json", "metrics.csv", "curve.png", "summary.json"):
    assert (run_dir / f).exists(), f
  cfg = json.loads((run_dir / "config.json").read_text())
  assert cfg["config"]["horizon"] == 20 and cfg["versions"]["jax"]
  assert cfg["versions"]["machine"].endswith("; 1 x cpu")  # the CPU and jax's devices
  summary = json.loads((run_dir / "summary.json").read_text())
  assert summary["env_steps"] == 60
  assert -1e3 < summary["first_test_return"] <= summary["best_test_return"] < 0  # lqr: cost
  rows = (run_dir / "metrics.csv").read_text().splitlines()
  assert len(rows) == 1 + 3
  assert "done: lqr naf" in p.stdout
  assert os.path.getsize(run_dir / "curve.png") > 1000
  assert isinstance(summary["best_at_first_test"], bool)
  # TensorBoard's event files hold what metrics.csv holds (float32), step = env steps.
  events = scalars(run_dir / runlog.TB_DIR)
  with open(run_dir / "metrics.csv", newline="") as f:
    rows = list(csv.DictReader(f))
  expect = {(runlog.tb_tag(k), int(float(r["env_steps"]))): float(v)
            for r in rows for k, v in r.items() if v not in ("", "nan")}
  assert {("test/return", 20), ("train/loss", 60)} <= set(expect)
  assert set(events) == set(expect)
  for key, v in expect.items():
    assert events[key] == pytest.approx(v, rel=1e-6, abs=1e-30), key


def test_num_envs_and_time_limit_runs_resume_bit_for_bit(tmp_path, capsys):
  """--num-envs 2: a chunk is one 20-step episode in each env (40 env steps). A run that
  --time-limit stops after its first chunk (tested there, said so), resumed without the
  limit, ends where the uninterrupted run ends, bit for bit, with the same metrics.csv.
  With --obs-norm on, so its observation moments resume exactly too."""
  from jaxnaf.training import checkpoint

  args = [*TINY, "--num-envs", "2", "--episodes", "8", "--threads", "auto", "--obs-norm"]
  ref, part = tmp_path / "ref", tmp_path / "part"
  # Brax broadcasts implicitly (conftest sets "raise"); process-wide, since an in-process
  # run traces its test episodes on a background thread.
  before = jax.config.jax_numpy_rank_promotion
  jax.config.update("jax_numpy_rank_promotion", "allow")
  try:
    assert cli.main([*args, "--run-dir", str(ref)]) == 0
    assert cli.main([*args, "--time-limit", "1e-9", "--run-dir", str(part)]) == 0
    stopped = json.loads((part / "summary.json").read_text())
    assert "time limit: 1e-09 s of training reached after chunk 1 of 4" in (
        capsys.readouterr().out)
    assert cli.main(["--resume", str(part), "--time-limit", "0", "--quiet", "--threads",
                     "auto"]) == 0
  finally:
    jax.config.update("jax_numpy_rank_promotion", before)
  capsys.readouterr()
  assert stopped["stopped_at_time_limit"] and stopped["env_steps"] == 40
  summary = json.loads((ref / "summary.json").read_text())
  assert summary["env_steps"] == 160 and not summary["stopped_at_time_limit"]
  assert not json.loads((part / "summary.json").read_text())["stopped_at_time_limit"]
  a, _ = checkpoint.read(str(ref))
  b, _ = checkpoint.read(str(part))
  assert a.keys() == b.keys() and a[".env_steps"] == 160 and a[".learner.obs.count"] == 160
  for k in a:
    assert np.array_equal(a[k], b[k], equal_nan=True), k
  wall = ("wall_s", "env_steps_per_s")
  rows = [[{k: v for k, v in r.items() if k not in wall}
           for r in csv.DictReader(open(d / "metrics.csv", newline=""))] for d in (ref, part)]
  assert len(rows[0]) == 4 and rows[0] == rows[1]
