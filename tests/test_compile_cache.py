"""The persistent compilation cache: where it lives, how it is turned off, and that a second
identical `jaxnaf-train` loads its programs from it and gives the cold run's results bit for
bit (each run a subprocess with a cache directory of this test's own)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxnaf.cli import train as cli
from jaxnaf.infra import compile_cache
from jaxnaf.training import checkpoint

RUN = ["--env", "lqr", "--horizon", "20", "--hidden", "16,16",
       "--buffer-capacity", "1000", "--batch-size", "8", "--updates-per-step", "1",
       "--eval-every", "2", "--eval-episodes", "2", "--episodes", "6", "--seed", "3",
       "--quiet"]
WALL = ("wall_s", "env_steps_per_s")


def test_directory_follows_the_environment(monkeypatch, tmp_path):
  monkeypatch.delenv(compile_cache.ENV, raising=False)
  monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
  assert compile_cache.directory() == str(tmp_path / "xdg" / "jaxnaf" / "xla")
  monkeypatch.delenv("XDG_CACHE_HOME")
  monkeypatch.setenv("HOME", str(tmp_path / "home"))
  assert compile_cache.directory() == str(tmp_path / "home" / ".cache" / "jaxnaf" / "xla")
  monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
  assert compile_cache.directory() == str(tmp_path / "mine")
  assert compile_cache.directory(disable=True) is None
  for off in ("off", "0", "OFF", "none"):
    monkeypatch.setenv(compile_cache.ENV, off)
    assert compile_cache.directory() is None


def test_flag_parses_and_every_command_documents_it(capsys):
  assert cli.parse(["--no-compile-cache"])[0].compile_cache is False
  assert cli.parse([])[0].compile_cache is True
  from jaxnaf.cli import bench
  from jaxnaf.cli import eval as eval_cli
  from jaxnaf.cli import sweep as sweep_cli

  assert sweep_cli.build_parser().parse_args(["--no-compile-cache"]).compile_cache is False
  for main in (cli.main, sweep_cli.main, bench.main, eval_cli.main):
    with pytest.raises(SystemExit):
      main(["--help"])
    assert "compile-cache" in capsys.readouterr().out


def _train(tmp_path, name, cache, *extra, default_emitters=False):
  """jaxnaf-train in a subprocess with its own cache; returns its "compiled in" line.

  default_emitters: without the suite's TEST_XLA_FLAGS (conftest), i.e. the programs a
  user's run compiles."""
  from conftest import TEST_XLA_FLAGS

  env = dict(os.environ)
  env[compile_cache.ENV] = str(cache)
  if default_emitters:
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "").replace(TEST_XLA_FLAGS, "").strip()
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *RUN, *extra, "--run-dir",
                      str(tmp_path / name)], capture_output=True, text=True, env=env,
                     timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  (line,) = [ln for ln in p.stdout.splitlines() if "compiled in" in ln]
  return line


def _rows(run_dir):
  with open(run_dir / "metrics.csv", newline="") as f:
    return [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(f)]


def test_second_run_loads_from_the_cache_and_matches_the_cold_run_bit_for_bit(tmp_path):
  cache = tmp_path / "xla"
  cold = _train(tmp_path, "cold", cache, default_emitters=True)
  assert "(not in the compile cache yet)" in cold, cold
  entries = [f for f in os.listdir(cache) if f.endswith("-cache")]
  assert entries, os.listdir(cache)
  warm = _train(tmp_path, "warm", cache, default_emitters=True)
  assert "(from the compile cache)" in warm, warm
  # The warm run rewrote none of the cold run's programs (same keys). A helper whose compile
  # time sits near MIN_COMPILE_S may cross it on a loaded machine and add its own entry.
  after = {f for f in os.listdir(cache) if f.endswith("-cache")}
  assert set(entries) <= after, (entries, after)
  programs = {f.rsplit("-", 2)[0] for f in entries}
  assert not {f for f in after - set(entries) if f.rsplit("-", 2)[0] in programs}, after

  assert _rows(tmp_path / "cold") == _rows(tmp_path / "warm")
  a, _ = checkpoint.read(str(tmp_path / "cold"))
  b, _ = checkpoint.read(str(tmp_path / "warm"))
  assert a.keys() == b.keys() and len(a) > 50
  for k in a:
    assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True), k


def _compile_in_fresh_process(env, enable_args=""):
  code = (f"from jaxnaf.infra import compile_cache; import jax; "
          f"print(compile_cache.enable({enable_args})); print(jax.jit(lambda x: x + 1)(1))")
  p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                     timeout=300)
  assert p.returncode == 0, p.stderr[-3000:]
  return p


def test_off_writes_nothing(tmp_path):
  """What --no-compile-cache does (enable(disable=True)) in a fresh process: no directory,
  no entry; beside it the same process with the cache on (its threshold at 0, so that
  this small program counts) creates both."""
  env = dict(os.environ)
  env[compile_cache.ENV] = str(tmp_path / "xla")
  p = _compile_in_fresh_process(env, "disable=True")
  assert p.stdout.split() == ["None", "2"]
  assert not (tmp_path / "xla").exists()
  code = ("from jaxnaf.infra import compile_cache; compile_cache.MIN_COMPILE_S = 0.0; import jax; "
          "print(compile_cache.enable()); print(jax.jit(lambda x: x + 1)(1))")
  p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                     timeout=300)
  assert p.returncode == 0 and p.stdout.split() == [str(tmp_path / "xla"), "2"], p.stderr
  assert [f for f in os.listdir(tmp_path / "xla") if f.endswith("-cache")]  # on: written


def test_watch_describes_what_the_cache_did(monkeypatch):
  counts = {"hits": 0, "writes": 0}
  monkeypatch.setattr(compile_cache, "counts", lambda: dict(counts))
  cases = [((0, 0), ""), ((3, 0), "from the compile cache"),
           ((0, 3), "not in the compile cache yet"),
           ((2, 1), "2 of 3 programs from the compile cache")]
  for (hits, writes), text in cases:
    with compile_cache.Watch() as w:
      counts["hits"] += hits
      counts["writes"] += writes
    assert w.describe() == text and w.all_cached == (text == "from the compile cache")


def test_unusable_cache_directory_is_one_warning_and_the_cache_off(tmp_path):
  blocker = tmp_path / "a-file"
  blocker.write_text("")
  env = dict(os.environ)
  env[compile_cache.ENV] = str(blocker / "xla")  # under a file: cannot be created
  p = _compile_in_fresh_process(env)
  assert p.stdout.split() == ["None", "2"]
  (warning,) = [ln for ln in p.stderr.splitlines() if "compile cache" in ln]
  assert warning.startswith("jaxnaf: warning: compile cache off (") and str(blocker) in warning
