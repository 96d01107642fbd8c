"""Nothing lost, nothing silent: a run directory has one writer at a time; every command
takes one seed range; a resume keeps the run's options and finishes what a kill after
the final checkpoint left undone; operating-system errors are one line with their own
exit code; a diverged run says so and exits 1; a second signal acts at once; errors from
the option parser are one line.

Process-level cases run the real command in subprocesses (two processes, signals, a
full or read-only tmpfs where this machine can mount one). They use the tiny
lqr configuration of tests/tiny.py, whose program the run's shared
compile cache holds after its first compile.
"""

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
import types

import jax
import numpy as np
import pytest
from tiny import TINY

from jaxnaf.cli import bench
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli
from jaxnaf.config import SEED_MAX
from jaxnaf.infra import rundir, runtime
from jaxnaf.training import checkpoint, session


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  """Brax broadcasts implicitly; conftest's rank-promotion "raise" is for our own code.
  Process-wide, not the thread-local context: an in-process run traces its test episodes
  on a background thread."""
  before = jax.config.jax_numpy_rank_promotion
  jax.config.update("jax_numpy_rank_promotion", "allow")
  yield
  jax.config.update("jax_numpy_rank_promotion", before)


def _cli(*args, env=None, timeout=600):
  return subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *args], capture_output=True,
                        text=True, env=env, timeout=timeout)


def _popen(*args, env=None):
  return subprocess.Popen([sys.executable, "-m", "jaxnaf.cli.train", *args],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _lines(text):
  return [ln for ln in text.splitlines() if ln.startswith("jaxnaf-")]


def _main(capsys, *argv):
  """cli.main in this process (--threads auto: no pinning of the test process)."""
  rc = cli.main([*argv, "--threads", "auto"])
  out, err = capsys.readouterr()
  return rc, out, _lines(err)


def _wait_for(predicate, proc, what, timeout=300):
  deadline = time.monotonic() + timeout
  while not predicate():
    assert proc.poll() is None, f"ended before {what}: " + proc.communicate()[1][-3000:]
    assert time.monotonic() < deadline, f"no {what}"
    time.sleep(0.02)


# --- 1. one writer per run directory ---------------------------------------------------


def test_a_run_directory_in_use_is_refused_to_a_second_process(tmp_path):
  """While a run holds its directory (from before it compiles to its end), a `--resume`
  of it and a fresh run into it are both refused, naming the owner's pid; the owner
  killed with SIGKILL leaves no stale lock behind."""
  run_dir = tmp_path / "run"
  owner = _popen(*TINY, "--episodes", "100000", "--checkpoint-every", "0",
                 "--run-dir", str(run_dir))
  lock = run_dir / rundir.LOCK
  try:
    _wait_for(lambda: lock.exists() and lock.read_text().strip() == str(owner.pid), owner,
              "lock taken")
    for args in (["--resume", str(run_dir)], [*TINY, "--run-dir", str(run_dir)]):
      p = _cli(*args, "--quiet", timeout=120)
      assert p.returncode == 2, p.stderr[-2000:]
      (line,) = _lines(p.stderr)
      assert f"run-dir: {run_dir} is in use by pid {owner.pid}" in line
    assert owner.poll() is None  # the owner was running all along
  finally:
    owner.kill()
    owner.communicate(timeout=60)
  probe = subprocess.run([sys.executable, "-c", "import sys; from jaxnaf.infra import rundir; "
                          "rundir.claim(sys.argv[1]); print('free')", str(run_dir)],
                         capture_output=True, text=True, timeout=60)
  assert probe.stdout.strip() == "free", probe.stderr


def test_claim_names_the_holder_and_a_nested_claim_is_a_no_op(tmp_path):
  d = str(tmp_path / "d")
  with rundir.claim(d) as c:
    assert c.created and open(os.path.join(d, rundir.LOCK)).read().strip() == str(os.getpid())
    with rundir.claim(d) as inner:  # this process already holds it
      assert not inner.owner
    code = ("import sys; from jaxnaf.infra import rundir\n"
            "try:\n  rundir.claim(sys.argv[1])\nexcept rundir.InUse as e:\n  print(e)")
    p = subprocess.run([sys.executable, "-c", code, d], capture_output=True, text=True,
                       timeout=60)
    assert f"is in use by pid {os.getpid()}" in p.stdout, p.stderr
  c.release_if_empty()  # released already: another process may own it now, leave it be
  assert os.path.isdir(d)


# --- 2. one seed range for every command ----------------------------------------------


@pytest.mark.parametrize("seed", [2**40, 2**63, -1, SEED_MAX + 1])
def test_seeds_out_of_range_are_refused(capsys, seed):
  """2^40 would alias seed 0 (PRNGKey keeps 32 bits with x64 off); 2^63 overflowed."""
  rc, _, lines = _main(capsys, "--seed", str(seed))
  assert rc == 2 and len(lines) == 1 and f"seed: must be an integer in [0, {SEED_MAX}]" \
      in lines[0], lines
  args = sweep_cli.build_parser().parse_args(["--env", "inverted_pendulum",
                                              f"--seeds={seed},0"])
  with pytest.raises(sweep_cli.UsageError,
                     match=rf"^seeds: must be an integer in \[0, {SEED_MAX}\]"):
    sweep_cli.plan(args)


def test_largest_seed_is_accepted():
  cli.parse(["--seed", str(SEED_MAX)])[1].validate()


# --- 3, 4, 7. resume keeps the run's options; a complete run gets its summary -------------


@pytest.fixture(scope="module")
def extended(tmp_path_factory):
  """A 4-episode run with a checkpoint after every chunk, all kept, then extended to 8 by
  a plain `--resume --episodes 8` after a killed save's temporary directory was planted."""
  run_dir = tmp_path_factory.mktemp("extended") / "run"
  p = _cli(*TINY, "--episodes", "4", "--checkpoint-every", "1", "--keep-checkpoints", "0",
           "--run-dir", str(run_dir))
  assert p.returncode == 0, p.stderr[-3000:]
  stale = run_dir / "checkpoints" / "5.orbax-checkpoint-tmp-1700000000"
  (stale / "state").mkdir(parents=True)
  p = _cli("--resume", str(run_dir), "--episodes", "8", "--quiet")
  assert p.returncode == 0, p.stderr[-3000:]
  return run_dir


def test_resume_keeps_checkpoint_every_and_keep_checkpoints(extended):
  assert checkpoint.steps(str(extended)) == list(range(1, 9))
  assert not [d for d in (extended / "checkpoints").iterdir() if "tmp" in d.name]
  record = json.loads((extended / "config.json").read_text())
  assert record["run"] == {"checkpoint_every": 1, "keep_checkpoints": 0, "video_every": 0,
                           "time_limit_s": 0.0}


def test_resume_may_change_the_run_options(extended, tmp_path, capsys):
  import shutil

  run_dir = tmp_path / "run"
  shutil.copytree(extended, run_dir)
  os.remove(run_dir / rundir.LOCK)
  rc, _, lines = _main(capsys, "--resume", str(run_dir), "--episodes", "10",
                       "--keep-checkpoints", "2", "--quiet")
  assert rc == 0, lines
  assert checkpoint.steps(str(run_dir)) == [9, 10]
  assert json.loads((run_dir / "config.json").read_text())["run"]["keep_checkpoints"] == 2


def test_a_complete_run_rebuilds_a_missing_summary_and_plot(extended, capsys):
  """What a kill after the final checkpoint leaves: no summary.json, no curve.png."""
  summary = json.loads((extended / "summary.json").read_text())
  os.remove(extended / "summary.json")
  os.remove(extended / "curve.png")
  rc, out, lines = _main(capsys, "--resume", str(extended), "--quiet")
  assert rc == 0 and not lines, lines
  assert "is complete (8 chunks" in out and "(summary rebuilt)" in out
  assert json.loads((extended / "summary.json").read_text()) == summary
  assert os.path.getsize(extended / "curve.png") > 1000
  rc, out, _ = _main(capsys, "--resume", str(extended), "--quiet")  # nothing to rebuild
  assert rc == 0 and "summary rebuilt" not in out


def test_resume_with_fewer_episodes_than_done_is_refused(extended, capsys):
  rc, _, lines = _main(capsys, "--resume", str(extended), "--episodes", "5")
  assert rc == 2 and len(lines) == 1, lines
  assert "has trained 8 episodes; --episodes 5 is fewer" in lines[0]


def test_summary_is_written_atomically(tmp_path):
  path = str(tmp_path / "summary.json")
  rundir.write_json(path, {"best": 1.0})
  with pytest.raises(TypeError):
    rundir.write_json(path, {"best": 2.0, "bad": object()})  # fails mid-write
  assert json.loads(open(path).read()) == {"best": 1.0}
  assert os.listdir(tmp_path) == ["summary.json"]


# --- 5. operating-system errors: one line, exit 3; size bounds are bad input ------------


def test_run_dir_naming_a_file_is_an_os_error(tmp_path, capsys):
  f = tmp_path / "file"
  f.write_text("")
  for run_dir in (f, f / "sub"):
    rc, _, lines = _main(capsys, *TINY, "--run-dir", str(run_dir))
    assert rc == runtime.EXIT_OS == 3 and len(lines) == 1, lines
    assert f"run-dir: cannot write to {run_dir} (Not a directory)" in lines[0]


@pytest.fixture
def mounted(tmp_path):
  """mount(options) -> a fresh tmpfs directory with those mount options, or None where
  this machine does not allow mounting (not root, no CAP_SYS_ADMIN)."""
  points = []

  def mount(options):
    point = tmp_path / f"mnt{len(points)}"
    point.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)],
                       capture_output=True)
    if p.returncode:
      return None
    points.append(point)
    return point

  yield mount
  for point in points:
    subprocess.run(["umount", "-l", str(point)], capture_output=True)


def test_unwritable_run_dir_parent_is_an_os_error(mounted, capsys, monkeypatch, tmp_path):
  parent = mounted("ro,size=64k")
  if parent is None:  # simulated: what makedirs raises on a read-only parent
    parent = tmp_path / "ro"

    def refuse(*a, **k):
      raise OSError(errno.EROFS, os.strerror(errno.EROFS))
    monkeypatch.setattr(rundir.os, "makedirs", refuse)
  rc, _, lines = _main(capsys, *TINY, "--run-dir", str(parent / "run"))
  assert rc == 3 and len(lines) == 1, lines
  assert f"run-dir: cannot write to {parent / 'run'} (Read-only file system)" in lines[0]


def test_full_disk_mid_save_is_one_line_exit_3_and_keeps_the_last_checkpoint(mounted):
  """A tmpfs sized to 1.5x what a run with one checkpoint uses, all checkpoints kept: the
  disk fills at some checkpoint k >= 2. (tensorstore writes a checkpoint in a number of files
  that varies with timing, and tmpfs counts whole pages, so which k fails varies too: CI saw
  both 2 and 3. The invariants do not vary: one line, exit 3, k-1 named and intact.)"""
  probe = mounted("size=8m")
  if probe is None:
    pytest.skip("this machine cannot mount a tmpfs: "
                "test_checkpoint_write_errors_are_os_errors simulates ENOSPC instead")
  p = _cli(*TINY, "--episodes", "1", "--run-dir", str(probe / "run"))
  assert p.returncode == 0, p.stderr[-3000:]
  st = os.statvfs(probe)
  used = (st.f_blocks - st.f_bfree) * st.f_frsize
  disk = mounted(f"size={int(1.5 * used) // 1024}k")
  run_dir = disk / "run"
  p = _cli(*TINY, "--episodes", "8", "--checkpoint-every", "1", "--keep-checkpoints", "0",
           "--run-dir", str(run_dir))
  assert p.returncode == 3, p.stderr[-3000:]
  assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
  (line,) = _lines(p.stderr)
  m = re.search(r"checkpoints/(\d+) could not be written \(No space left on device\); the "
                r"latest checkpoint is \S+/checkpoints/(\d+), intact$", line)
  assert m, line
  k, last = int(m[1]), int(m[2])
  assert k >= 2 and last == k - 1, line
  assert checkpoint.steps(str(run_dir)) == list(range(1, k))
  # the half-written one is removed
  assert sorted(os.listdir(run_dir / "checkpoints")) == sorted(map(str, range(1, k)))
  _, meta = checkpoint.read(str(run_dir))
  assert meta["progress"]["chunk"] == k - 1


def test_checkpoint_write_errors_are_os_errors(tmp_path):
  """tensorstore reports a full disk as ValueError carrying the OS code: it becomes a
  WriteError (an OSError, exit 3) naming the cause and the checkpoint left intact."""
  half = tmp_path / "3.orbax-checkpoint-tmp-5"
  half.mkdir()

  def save(*a, **k):
    raise ValueError("RESOURCE_EXHAUSTED: Failed writing ... [os_error_code='28']")
  mngr = types.SimpleNamespace(directory=tmp_path, save=save, all_steps=lambda: [2],
                               wait_until_finished=lambda: None)
  with pytest.raises(checkpoint.WriteError) as e:
    checkpoint.save(mngr, 3, {"x": np.ones(2, np.float32)}, {}, {}, {})
  assert isinstance(e.value, OSError) and e.value.errno == errno.ENOSPC
  assert str(e.value.strerror) == (f"checkpoint {tmp_path}/3 could not be written (No space "
                                   f"left on device); the latest checkpoint is {tmp_path}/2, "
                                   "intact")
  assert not half.exists()


MEMORY = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


@pytest.mark.parametrize("capacity,needle", [
    ("100000000000", "buffer_capacity: at most 2147483647 (positions are int32)"),
    pytest.param("2000000000", "needs 89.4 GiB, more than this machine's", marks=pytest.mark.skipif(
        MEMORY > 89.4 * 2**30, reason="this machine could hold the 89.4 GiB state")),
])
def test_oversized_buffer_is_bad_input_and_leaves_nothing(tmp_path, capsys, capacity, needle):
  run_dir = tmp_path / "run"
  rc, _, lines = _main(capsys, "--env", "inverted_pendulum", "--buffer-capacity", capacity,
                       "--run-dir", str(run_dir), "--quiet")
  assert rc == 2 and len(lines) == 1 and needle in lines[0], lines
  assert not run_dir.exists()


@pytest.mark.parametrize("args,needle", [
    (["--env", "nope"], "env: unknown environment 'nope'"),
    (["--num-envs", "1,x"], "num-envs: expected positive integers such as 1,8,32, got 'x'"),
    (["--num-envs", "8,0"], "num_envs: must be >= 1, got 0"),
    (["--num-envs", "4", "--model", "fitted", "--env", "reacher_single"],
     "refit_episodes: 5 is not a multiple of num_envs 4"),
    (["--num-envs", "4", "--model", "fitted", "--env", "hopper", "--refit-episodes", "8"],
     "num_envs: Algorithm 2 with 4 envs needs fixed-length episodes"),
    (["--precision", "f32,fp16"], "precision: expected f32 or bf16 (a comma list compares "
     "them), got 'fp16'"),
])
def test_bench_bad_input_is_one_line_exit_2(capsys, args, needle):
  assert bench.main(args) == 2
  (line,) = _lines(capsys.readouterr().err)
  assert line.startswith(f"jaxnaf-bench: error: {needle}"), line


# --- 6. a diverged run says so -----------------------------------------------------------


def test_a_run_that_skips_most_updates_is_a_divergence(tmp_path):
  """At lr 1e6 the first update blows the Q-network up so far that every later loss is
  inf: the learner skips them all, and every saved state stays finite."""
  run_dir = tmp_path / "run"
  p = _cli(*TINY, "--episodes", "5", "--lr", "1e6", "--run-dir", str(run_dir))
  assert p.returncode == 1, p.stderr[-3000:]
  (line,) = _lines(p.stderr)
  assert line.startswith("jaxnaf-train: error: diverged: ") and "holds no trained policy" in line
  summary = json.loads((run_dir / "summary.json").read_text())
  assert summary["diverged"] and summary["skipped_fraction"] > 0.9
  assert summary["skipped_updates"] + summary["updates"] > 50
  (done,) = [ln for ln in p.stdout.splitlines() if ln.startswith("done:")]
  assert "updates skipped" in done and "DIVERGED" in done


def test_a_healthy_run_reports_its_skipped_updates(extended):
  summary = json.loads((extended / "summary.json").read_text())
  assert summary["skipped_updates"] == 0 and not summary["diverged"]
  assert summary["updates"] > 0 and summary["skipped_fraction"] == 0.0


# --- 8. a second signal acts at once, also mid-compile ----------------------------------


def test_second_signal_during_compile_ends_the_process_at_once(tmp_path):
  """With the cache off the compile takes seconds; two SIGTERMs 50 ms apart inside it end
  the process then, without waiting for the compile and a first chunk and a save."""
  run_dir = tmp_path / "run"
  env = dict(os.environ, JAXNAF_COMPILE_CACHE="off")
  proc = _popen(*TINY, "--episodes", "3", "--run-dir", str(run_dir), env=env)
  first = proc.stdout.readline()  # printed just before compiling
  assert "3 episodes of 20 steps" in first, first + proc.communicate()[1][-3000:]
  proc.send_signal(signal.SIGTERM)
  time.sleep(0.05)
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=60)
  assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
  (line,) = _lines(err)
  assert line == "jaxnaf-train: stopped at once by a second SIGTERM; no checkpoint was written"
  assert checkpoint.steps(str(run_dir)) == []


# --- 9. what every user sees -------------------------------------------------------------


@pytest.mark.parametrize("args,needle", [
    (["--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["--hid", "8"], "unrecognized arguments: --hid 8"),  # no abbreviations
    (["--hidden", "abc"], "argument --hidden: expected comma-separated positive layer widths "
                          "such as 200,200, got 'abc'"),
    (["--batch-size", "x"], "argument --batch-size: invalid int value: 'x'"),
])
def test_parser_errors_are_one_line(capsys, args, needle):
  rc = cli.main(args)
  out, err = capsys.readouterr()
  assert rc == 2 and not out and len(err.splitlines()) == 1, err
  assert needle in err and err.rstrip().endswith("(see jaxnaf-train --help)"), err


def test_resume_hint_is_quoted_for_the_shell(tmp_path):
  mngr = types.SimpleNamespace(directory=str(tmp_path / "my run" / "checkpoints"))
  hint = session.resume_hint("jaxnaf-train", mngr, 3, str(tmp_path / "my run"))
  assert hint.endswith(f"--resume '{tmp_path / 'my run'}'")


def test_sweep_help_gives_the_boolean_defaults():
  text = " ".join(sweep_cli.build_parser().format_help().split())
  assert "rollouts with the model (--no-imagine: the fitted model serves iLQG only) " \
         "(default: on)" in text
  assert "batch normalisation on the nets' inputs and hidden layers (default: off)" in text


def test_no_warp_line_on_stdout():
  p = subprocess.run([sys.executable, "-c", "from jaxnaf import envs; print('ok')"],
                     capture_output=True, text=True, timeout=120)
  assert p.stdout == "ok\n", p.stdout


# --- an untrained policy's score is never presented as the run's result ------------------


def _summary(tmp_path, capsys, rets, skipped=0):
  m = {"episodes": 3.0 * len(rets), "env_steps": 60.0 * len(rets), "env_steps_per_s": 100.0,
       "wall_s": 1.0, "updates": 100.0 - skipped, "nonfinite": float(skipped)}
  evals = [(1 + 3 * i, 20 + 60 * i, r) for i, r in enumerate(rets)]
  cfg = cli.parse(["--env", "ant"])[1]
  summary = session.summarize(cfg, m, evals, str(tmp_path))
  from jaxnaf.infra import runlog

  runlog.finish(str(tmp_path), summary, evals)
  (done,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("done:")]
  return summary, done


def test_a_best_at_the_first_test_is_flagged(tmp_path, capsys):
  """The ant of the issue: 975.5 standing still at the first test, 40-180 later, 381.9 at
  the end."""
  summary, done = _summary(tmp_path, capsys, [975.5, 40.0, 180.0, 381.9])
  assert summary["best_at_first_test"] and summary["first_test_return"] == 975.5
  assert "best test return 975.50 (within 5% at episode 1; training never beat the first " \
         "test, at episode 1), first 975.50, final 381.90" in done
  summary, done = _summary(tmp_path, capsys, [10.0, 40.0, 980.0, 381.9], skipped=20)
  assert not summary["best_at_first_test"] and "never beat" not in done
  assert "20 of 100 updates skipped (20.0%, DIVERGED)" in done and summary["diverged"]
  assert session.verdict(summary) == 1
