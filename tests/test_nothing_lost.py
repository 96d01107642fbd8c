"""Nothing lost at any instant: a kill at a write point recovers to the uninterrupted run
(a few of tests/crash_points.py's points, the results-writing ones); sweep.json says
"complete" only over every file it vouches for, and a resume rebuilds what is missing; a
full disk during metrics and results writes is one line, exit 3, and resumable; a sweep
of several programs stopped and resumed equals the uninterrupted one; a sweep whose
members skipped their updates is a divergence; no OpenGL, a corrupt compile-cache entry,
out-of-range sizes and misleading messages each have their one line.

Subprocess runs use tests/crash_points.py's tiny lqr train and sweep configurations (one
program each, held by the suite's compile cache after its first compile).
"""

from __future__ import annotations

import csv
import ctypes.util
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings

import bad_inputs
import crash_points
import jax
import numpy as np
import pytest
from tiny import TINY

from jaxnaf.cli import bench
from jaxnaf.cli import eval as eval_cli
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import report, rundir, runlog, sweep_report

SRC = crash_points.SRC


def _env(**extra):
  env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
  env.update(extra)
  return env


def _lines(text):
  return [ln for ln in text.splitlines() if ln.strip()]


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  """In-process runs trace lqr through the task layer, which broadcasts as brax does."""
  before = jax.config.jax_numpy_rank_promotion
  jax.config.update("jax_numpy_rank_promotion", "allow")
  yield
  jax.config.update("jax_numpy_rank_promotion", before)


# --- 1. a kill at a write point --------------------------------------------------------


@pytest.fixture(scope="module")
def references(tmp_path_factory):
  """The uninterrupted tiny train and sweep runs, and their write points."""
  d = tmp_path_factory.mktemp("crash")
  out = {}
  for command in ("train", "sweep"):
    names, _ = crash_points.points(command, str(d / f"ref-{command}"))
    out[command] = (str(d / f"ref-{command}"), names, d)
  return out


def _crash(references, command, name):
  ref, names, d = references[command]
  assert name in names, names
  k = names.index(name) + 1
  return crash_points.crash_at(command, k, ref, str(d / f"{command}-k{k}"))


def test_train_write_points_are_found(references):
  _, names, _ = references["train"]
  for what in ("claim", "write config.json", "metrics.csv row", "checkpoint 2",
               "write summary.json", "rename curve.png"):
    assert any(n.startswith(what) for n in names), names


@pytest.mark.parametrize("name", ["write summary.json"])
def test_train_killed_between_its_final_checkpoint_and_summary_recovers(references, name):
  assert _crash(references, "train", name) == []


@pytest.mark.parametrize("name", ["write params-0.npz", "rename members.csv"])
def test_sweep_killed_while_writing_its_results_recovers(references, name):
  """On the old order sweep.json said "complete" before members.csv existed, and a
  resume trusted it: at these points 'complete' over missing files, and nothing rebuilt."""
  assert _crash(references, "sweep", name) == []


# --- defect 1: sweep.json last; a complete sweep rebuilds what is missing ----------------


def _tiny_plan_rows():
  pl = sweep_report.Plan([TrainConfig(env="lqr")], [], [HParams()], [], [0], 1)
  ident = {"program": 0, "member": 0, "setting": 0, "seed": 0, "lr": 1e-3,
           "noise_scale": 0.3}
  summary = dict(ident, best_test_return=-1.0, episodes_to_within_5pct_of_best=1.0,
                 final_test_return=-1.0, diverged_at_chunk="", skipped_fraction=0.0)
  rows = {"members": [dict(ident, chunk=0, env_steps=20.0)],
          "evals": [dict(ident, episodes=1.0, env_steps=20.0, test_return=-1.0)],
          "summary": [summary], "programs": []}
  return pl, rows, sweep_report.tabulate(pl, rows["summary"])


def test_sweep_json_is_written_after_every_results_file(tmp_path, monkeypatch):
  pl, rows, results = _tiny_plan_rows()

  def fail(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
  monkeypatch.setattr(sweep_report, "plot", fail)  # the last results file before sweep.json
  with pytest.raises(OSError):
    sweep_report.write(str(tmp_path), [], pl, rows, results, {}, "complete")
  assert not (tmp_path / "sweep.json").exists()
  monkeypatch.undo()
  sweep_report.write(str(tmp_path), [], pl, rows, results, {}, "complete")
  assert json.loads((tmp_path / "sweep.json").read_text())["status"] == "complete"
  assert sorted(os.listdir(tmp_path)) == sorted([*sweep_report.OUTPUTS, "sweep.json"])


def test_a_complete_sweep_rebuilds_its_missing_outputs(references, tmp_path, capsys,
                                                      monkeypatch):
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # the resume's threads
  ref = references["sweep"][0]
  run_dir = tmp_path / "sweep"
  shutil.copytree(ref, run_dir)
  for name in ("summary.csv", "results.md", "curves.png", "params-0.npz"):
    os.remove(run_dir / name)
  assert sweep_cli.main(["--resume", str(run_dir)]) == 0
  out = capsys.readouterr().out
  assert (f"is complete but lacks summary.csv, results.md, curves.png, params-0.npz: "
          f"rebuilding them") in out, out
  assert crash_points.differences("sweep", ref, str(run_dir)) == []
  assert sweep_cli.main(["--resume", str(run_dir)]) == 0  # now whole: nothing to do
  assert "is complete; its results are in" in capsys.readouterr().out


# --- 3. a full disk during metrics and results writes -----------------------------------


def _fill_at(monkeypatch, what: str, nth: int = 1):
  """The nth write point named `what` raises ENOSPC, as a full disk would there."""
  seen = [0]
  point = rundir.write_point

  def full(name):
    point(name)
    if name.startswith(what):
      seen[0] += 1
      if seen[0] == nth:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
  monkeypatch.setattr(rundir, "write_point", full)


def test_full_disk_at_a_metrics_row_is_one_line_and_resumes(references, tmp_path,
                                                            monkeypatch, capsys):
  run_dir = tmp_path / "train"
  _fill_at(monkeypatch, "metrics.csv row", nth=4)
  rc = cli.main([*crash_points.TRAIN, "--threads", "auto", "--run-dir", str(run_dir)])
  err = _lines(capsys.readouterr().err)
  assert rc == 3 and err == [f"jaxnaf-train: error: No space left on device: "
                             f"{run_dir / 'metrics.csv'}"], err
  monkeypatch.undo()
  assert cli.main(["--resume", str(run_dir), "--quiet", "--threads", "auto"]) == 0
  assert crash_points.differences("train", references["train"][0], str(run_dir)) == []


def test_full_disk_during_a_sweeps_results_is_one_line_and_resumes(references, tmp_path,
                                                                   monkeypatch, capsys):
  run_dir = tmp_path / "sweep"
  _fill_at(monkeypatch, "write summary.csv")
  # The reference's command exactly (sweep.json's argv is compared); its --threads flags1
  # only sets XLA_FLAGS, restored after the test.
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
  rc = sweep_cli.main([*crash_points.SWEEP, "--run-dir", str(run_dir)])
  err = _lines(capsys.readouterr().err)
  assert rc == 3 and err == [f"jaxnaf-sweep: error: No space left on device: "
                             f"{run_dir / 'summary.csv'}"], err
  assert json.loads((run_dir / "sweep.json").read_text())["status"] == "running"
  monkeypatch.undo()
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # the resume's threads
  assert sweep_cli.main(["--resume", str(run_dir)]) == 0
  assert crash_points.differences("sweep", references["sweep"][0], str(run_dir)) == []


# --- 3. several static programs, stopped and resumed -------------------------------------


def test_a_sweep_of_two_programs_stopped_in_the_second_resumes_exactly(tmp_path):
  """--hidden 16,16:8,8: two compiled programs. SIGTERM once the second has its first
  checkpoint; the resume reads the first back and trains the second on."""
  argv = [a for a in crash_points.SWEEP if a not in ("--save-params",)]
  argv[argv.index("--hidden") + 1] = "16,16:8,8"

  def start(name, *extra):
    return subprocess.Popen([sys.executable, "-m", "jaxnaf.cli.sweep", *argv, *extra,
                             "--run-dir", str(tmp_path / name)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())
  full = start("full")
  stopped = start("stopped", "--checkpoint-every", "1")
  first = tmp_path / "stopped" / "program-1" / "checkpoints" / "1"
  deadline = time.time() + 600
  while not first.exists() and stopped.poll() is None and time.time() < deadline:
    time.sleep(0.05)
  stopped.send_signal(signal.SIGTERM)
  _, err = stopped.communicate(timeout=600)
  assert stopped.returncode == 128 + signal.SIGTERM, err[-3000:]
  assert json.loads((tmp_path / "stopped" / "sweep.json").read_text())["status"] == "stopped"
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.sweep", "--resume",
                      str(tmp_path / "stopped")], capture_output=True, text=True, env=_env(),
                     timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  assert "program 2/2 (hidden=8,8): resumed at chunk" in p.stdout, p.stdout
  _, err = full.communicate(timeout=600)
  assert full.returncode == 0, err[-3000:]
  for name in ("members.csv", "evals.csv", "summary.csv", "results.csv", "results.md"):
    assert (tmp_path / "full" / name).read_bytes() == \
        (tmp_path / "stopped" / name).read_bytes(), name


# --- defect 2: every update skipped is a divergence -------------------------------------


def test_a_sweep_whose_members_skip_their_updates_diverged(tmp_path, capsys):
  argv = [a for a in crash_points.SWEEP if a != "--save-params"]
  argv[argv.index("--lr") + 1] = "1e6"
  run_dir = tmp_path / "sweep"
  rc = sweep_cli.main([*argv, "--threads", "auto", "--run-dir", str(run_dir)])
  out, err = capsys.readouterr()
  assert rc == 1, out + err
  assert ("jaxnaf-sweep: warning: the member with lr=1e+06 noise_scale=0.3 seed 0 "
          "diverged: ") in out and "updates (" in out, out
  (line,) = _lines(err)
  assert line.startswith("jaxnaf-sweep: error: diverged: all 1 members diverged"), line
  with open(run_dir / "summary.csv", newline="") as f:
    (row,) = csv.DictReader(f)
  assert float(row["skipped_fraction"]) > 0.9 and row["diverged_at_chunk"] == ""
  with open(run_dir / "results.csv", newline="") as f:
    assert next(csv.DictReader(f))["diverged"] == "1"


# --- defect 3: no OpenGL -----------------------------------------------------------------

NO_OSMESA = ctypes.util.find_library("OSMesa") is None


@pytest.mark.parametrize("gl", [
    "bogus",
    pytest.param("osmesa", marks=pytest.mark.skipif(
        not NO_OSMESA, reason="libOSMesa is installed: not a machine without that GL")),
])
def test_no_opengl_is_one_line_before_anything_is_made(tmp_path, gl):
  """MUJOCO_GL=bogus: mujoco refuses to import; osmesa without libOSMesa: no GL library
  at all. jaxnaf-train --video-every and jaxnaf-eval --video: one line, exit 2, and no
  run directory (train) or eval.json (eval)."""
  run_dir = tmp_path / "run"
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *TINY, "--episodes", "1",
                      "--video-every", "1", "--run-dir", str(run_dir)], capture_output=True,
                     text=True, env=_env(MUJOCO_GL=gl), timeout=300)
  (line,) = _lines(p.stderr)
  assert p.returncode == 2 and line.startswith("jaxnaf-train: error: cannot render ("), line
  assert f"MUJOCO_GL='{gl}'" in line and not run_dir.exists()
  run_dir.mkdir()
  (run_dir / "config.json").write_text("{}")
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.eval", str(run_dir), "--video",
                      str(tmp_path / "v.mp4")], capture_output=True, text=True,
                     env=_env(MUJOCO_GL=gl), timeout=300)
  (line,) = _lines(p.stderr)
  assert p.returncode == 2 and line.startswith("jaxnaf-eval: error: cannot render ("), line
  assert os.listdir(run_dir) == ["config.json"]


# --- defect 4: a corrupt compile-cache entry is replaced ---------------------------------

_COMPILE = ("import sys, warnings; from jaxnaf.infra import compile_cache; "
            "compile_cache.MIN_COMPILE_S = 0.0; compile_cache.enable(path=sys.argv[1]); "
            "import jax, jax.numpy as jnp; warnings.simplefilter('always'); "
            "print(float(jax.jit(lambda x: jnp.sin(x) * 3 + 1)(1.0))); "
            "print(compile_cache.counts())")


def test_a_corrupt_compile_cache_entry_is_replaced(tmp_path):
  cache = tmp_path / "xla"

  def run():
    p = subprocess.run([sys.executable, "-c", _COMPILE, str(cache)], capture_output=True,
                       text=True, env=_env(), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return p
  first = run()
  entries = [f for f in os.listdir(cache) if f.endswith("-cache")]
  assert entries
  for f in entries:
    (cache / f).write_bytes(b"a half-written entry")
  again = run()  # warns, recompiles and writes the entry anew
  assert "Error reading persistent compilation cache entry" in again.stderr
  assert again.stdout.split("\n")[0] == first.stdout.split("\n")[0]
  third = run()  # loads it: no warning, a hit
  assert "Error reading" not in third.stderr, third.stderr[-2000:]
  assert "'hits': 1" in third.stdout and "'writes': 0" in third.stdout, third.stdout


# --- defects 5, 6, 7: bounds and messages ------------------------------------------------


@pytest.mark.parametrize("main,args,needle", [
    (cli.main, ["--horizon", "99999999999"], "horizon: at most 2147483647 steps"),
    (cli.main, ["--episodes", "100000000000000"], "episodes: 100000000000000 episodes of T=20"),
    (sweep_cli.main, ["--horizon", "99999999999", "--devices", "1"], "horizon: at most"),
    (sweep_cli.main, ["--episodes", "100000000000000", "--devices", "1"],
     "more than the int32 step counter holds"),
])
def test_horizon_and_episodes_have_upper_bounds(tmp_path, capsys, main, args, needle):
  run_dir = tmp_path / "run"
  base = ["--env", "lqr", "--horizon", "20", "--threads", "auto"]
  assert main([*base, *args, "--run-dir", str(run_dir)]) == 2
  (line,) = _lines(capsys.readouterr().err)
  assert needle in line, line
  assert not run_dir.exists()


@pytest.mark.parametrize("repeats", ["-1", "0"])
def test_bench_repeats_below_one_are_refused(capsys, repeats):
  assert bench.main(["--env", "lqr", "--repeats", repeats]) == 2
  (line,) = _lines(capsys.readouterr().err)
  assert line == f"jaxnaf-bench: error: repeats: must be >= 1, got {repeats}"


def test_a_video_under_a_file_names_the_file(tmp_path, capsys):
  run_dir = tmp_path / "run"
  run_dir.mkdir()
  (run_dir / "config.json").write_text("{}")
  video = run_dir / "config.json" / "v.mp4"
  assert eval_cli.main([str(run_dir), "--video", str(video), "--threads", "auto"]) == 3
  (line,) = _lines(capsys.readouterr().err)
  assert line == (f"jaxnaf-eval: error: video: cannot write to {video} "
                  f"({run_dir / 'config.json'} is a file, not a directory)")


def test_member_on_a_train_run_says_so(tmp_path, capsys):
  (tmp_path / "config.json").write_text("{}")
  assert eval_cli.main([str(tmp_path), "--member", "0", "--threads", "auto"]) == 2
  (line,) = _lines(capsys.readouterr().err)
  assert line == (f"jaxnaf-eval: error: member: {tmp_path} is not a jaxnaf-sweep run (it "
                  "is a jaxnaf-train run: leave out --member and --program)")


def test_a_learning_rate_beyond_float32_is_one_line_and_no_warning(tmp_path, capsys):
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # numpy's overflow warning would raise here
    rc = cli.main([*TINY, "--lr", "1e39", "--threads", "auto", "--run-dir",
                   str(tmp_path / "run")])
  out, err = capsys.readouterr()
  assert rc == 2 and _lines(err) == ["jaxnaf-train: error: lr: 1e+39 is beyond float32's "
                                     "range (at most 3.403e+38), the precision "
                                     "hyperparameters train in"], err


def test_sweep_resume_help_names_the_flag_that_exists():
  # argparse may wrap a flag at its hyphens: the words are joined again before looking
  text = " ".join(sweep_cli.build_parser().format_help().split()).replace("- ", "-")
  resume = text[text.index("--resume RUN_DIR continue"):text.index("--checkpoint-every K checkpoint")]
  assert "--no-compile-cache," in resume, resume
  assert "--compile-cache," not in resume.replace("--no-compile-cache,", "")


def test_a_time_limit_stop_is_not_called_done(tmp_path, capsys):
  summary = {"env": "lqr", "algo": "naf", "best_test_return": -1.0,
             "episodes_to_within_5pct_of_best": 1, "best_at_first_test": False,
             "first_test_return": -1.0, "final_test_return": -1.0, "env_steps": 20,
             "env_steps_per_s": 1.0, "skipped_updates": 0, "updates": 1,
             "skipped_fraction": 0.0, "diverged": False, "stopped_at_time_limit": True}
  runlog.finish(str(tmp_path), summary, [(1.0, 20.0, -1.0)])
  out = capsys.readouterr().out
  assert out.startswith("stopped at the time limit: lqr naf: best test return") and \
      "done:" not in out, out


def test_no_tensorboard_warning_for_an_infinite_loss(tmp_path, capsys):
  log = runlog.RunLogger(str(tmp_path), TrainConfig(env="lqr"), HParams(), quiet=True)
  log.chunk({"env_steps": 20.0, "episodes": 1.0, "loss": float("inf"),
             "q": float("nan"), "train_return": -3.0})
  log.close()
  out, err = capsys.readouterr()
  assert "NaN or Inf" not in out + err, out + err
  with open(tmp_path / "metrics.csv", newline="") as f:
    assert next(csv.DictReader(f))["loss"] == "inf"  # kept where it belongs


def test_write_csv_failure_names_the_file(tmp_path, monkeypatch):
  def full(tmp):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), tmp)
  with pytest.raises(OSError) as e:
    rundir.write_atomically(str(tmp_path / "summary.csv"), full)
  assert e.value.filename == str(tmp_path / "summary.csv") and not os.listdir(tmp_path)
  report.write_csv(str(tmp_path / "ok.csv"), [{"a": 1}])
  assert np.loadtxt(tmp_path / "ok.csv", skiprows=1) == 1


def test_a_step_half_deleted_by_a_killed_prune_is_removed(tmp_path):
  """orbax prunes the oldest step file by file; killed in the middle, the step lost its
  _CHECKPOINT_METADATA and orbax warned (absl) at every later start. The newest step is
  never removed: restoring a damaged one says so."""
  ckpt = tmp_path / "checkpoints"
  for step in (2, 4, 6, 8):
    (ckpt / str(step) / "state").mkdir(parents=True)
    if step in (4, 6):
      (ckpt / str(step) / rundir.STEP_METADATA).write_text("{}")
  (ckpt / "10.orbax-checkpoint-tmp-3").mkdir()
  assert rundir.remove_stale_tmp(str(ckpt)) == ["10.orbax-checkpoint-tmp-3", "2"]
  assert sorted(os.listdir(ckpt)) == ["4", "6", "8"]


# --- bad inputs: a few of tests/bad_inputs.py's cases ------------------------------------


def _case(needle: str) -> int:
  """The first case whose line must contain `needle`."""
  return next(i for i, c in enumerate(bad_inputs.CASES) if c[3] == needle)


@pytest.mark.parametrize("needle", [
    "horizon: at most 2147483647 steps",  # train; no run directory left
    "lr: 1e+39 is beyond float32's range",
    "resume: no checkpoint in",
    "has no sweep.json (not a jaxnaf-sweep run",
    "video: cannot write to",
    "repeats: must be >= 1, got -1",
])
def test_bad_inputs_subset(tmp_path, needle):
  ok, what = bad_inputs.run_case(_case(needle), str(tmp_path))
  assert ok, what
