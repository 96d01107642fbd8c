"""jaxnaf-sweep loses nothing (real processes): SIGTERM mid-sweep stops at a chunk
boundary and writes the results so far and a checkpoint; `--resume` in a new process then
ends with the uninterrupted sweep's members.csv, evals.csv and summary.csv byte for byte;
a diverging member is flagged by its setting and seed while the others' results stay; a
run directory holding a sweep is refused; bad input leaves no empty run directory.

Every sweep here is one program (3 members on one device), so after the first compile
the others load it from the suite's compile cache; the diverging member (lr 3e38) is in
each, so the resumed sweep's equality covers a flagged member too.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from jaxnaf.cli import sweep as sweep_cli

SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")
CHUNKS = 24
ARGS = ["--env", "lqr", "--horizon", "20", "--buffer-capacity", "300",
        "--batch-size", "16", "--hidden", "16,16", "--updates-per-step", "1",
        "--eval-episodes", "2", "--eval-every", "3", "--episodes", str(CHUNKS),
        "--seed", "5", "--seeds", "1", "--quiet", "--devices", "1"]
# lr 3e38 makes its member's state non-finite within a few chunks: the diverging member
# is part of every sweep here, resumed and compared too.
LRS = ["--lr", "1e-3,3e38,3e-3"]
RESULTS = ("members.csv", "evals.csv", "summary.csv", "results.csv")


def _start(*args):
  env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
  return subprocess.Popen([sys.executable, "-m", "jaxnaf.cli.sweep", *args],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _finish(p, rc=0, timeout=600):
  out, err = p.communicate(timeout=timeout)
  assert p.returncode == rc, (out + err)[-4000:]
  return out, err


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The uninterrupted sweep, and one SIGTERMed after its first checkpoint, in parallel:
  (directory, the stopped one's stderr, the uninterrupted one's stdout)."""
  d = tmp_path_factory.mktemp("sweeps")
  full = _start(*ARGS, *LRS, "--run-dir", str(d / "full"))
  stopped = _start(*ARGS, *LRS, "--run-dir", str(d / "stopped"), "--checkpoint-every", "1")
  first = d / "stopped" / "program-0" / "checkpoints" / "1"
  deadline = time.time() + 600
  while not first.exists() and stopped.poll() is None and time.time() < deadline:
    time.sleep(0.05)
  stopped.send_signal(signal.SIGTERM)
  _, err = _finish(stopped, rc=128 + signal.SIGTERM)
  out, _ = _finish(full)
  return d, err, out


def _rows(run_dir, name):
  with open(os.path.join(run_dir, name), newline="") as f:
    return list(csv.DictReader(f))


def test_sigterm_writes_the_results_so_far_and_a_checkpoint(runs):
  d, err, _ = runs
  line = err.strip().splitlines()[-1]
  assert line.startswith("jaxnaf-sweep: stopped by SIGTERM; wrote the results so far"), err
  assert line.endswith(f"continue with: jaxnaf-sweep --resume {d / 'stopped'}"), line
  info = json.load(open(d / "stopped" / "sweep.json"))
  assert info["status"] == "stopped"
  chunks = len(_rows(d / "stopped", "members.csv")) // 3
  assert 1 <= chunks < CHUNKS
  steps = sorted(int(s) for s in os.listdir(d / "stopped" / "program-0" / "checkpoints"))
  assert steps[-1] == chunks  # the chunk the signal let finish is checkpointed
  assert len(_rows(d / "stopped", "summary.csv")) == 3


def test_resume_in_a_new_process_equals_the_uninterrupted_sweep(runs):
  d, _, _ = runs
  out, _ = _finish(_start("--resume", str(d / "stopped")))
  assert "resumed at chunk" in out, out
  for name in RESULTS:
    a = open(d / "full" / name).read()
    b = open(d / "stopped" / name).read()
    assert a == b, name
  assert json.load(open(d / "stopped" / "sweep.json"))["status"] == "complete"


def test_a_complete_or_present_sweep_is_not_run_again(runs, capsys):
  """In-process: each of these ends before anything is built."""
  d, _, _ = runs
  assert sweep_cli.main(["--resume", str(d / "full")]) == 0
  assert "is complete" in capsys.readouterr().out
  assert sweep_cli.main([*ARGS, *LRS, "--threads", "auto", "--run-dir", str(d / "full")]) == 2
  err = capsys.readouterr().err
  assert f"run-dir: {d / 'full'} already holds a sweep; continue it with --resume" in err
  assert sweep_cli.main(["--resume", str(d / "full"), "--lr", "1e-4"]) == 2
  assert "resume: --lr: a resumed sweep keeps the command in" in capsys.readouterr().err


def test_a_diverging_member_is_flagged_and_the_others_kept(runs):
  """lr 3e38 makes one member's state non-finite: it is named by setting and seed, its
  results end there, and the healthy members' results are all written (exit 0)."""
  d, _, out = runs
  assert "warning: the member with lr=3e+38 seed 5 diverged after chunk" in out, out
  rows = {r["lr"]: r for r in _rows(d / "full", "summary.csv")}
  assert rows["3e+38"]["diverged_at_chunk"] != ""
  for lr in ("0.001", "0.003"):
    best = float(rows[lr]["best_test_return"])  # lqr: a finite, negative cost
    assert rows[lr]["diverged_at_chunk"] == "" and -1e4 < best < 0
  assert len(_rows(d / "full", "members.csv")) == 3 * CHUNKS
  results = {r["lr"]: r for r in _rows(d / "full", "results.csv")}
  assert results["3e+38"]["diverged"] == "1" and results["0.001"]["diverged"] == "0"


@pytest.mark.parametrize("args,needle", [
    (["--random", "0"], "random: needs N >= 1, got 0"),
    (["--member-batch", "x"], "member-batch: expected auto, all or a positive integer"),
    (["--checkpoint-every", "-1"], "checkpoint_every: must be >= 0"),
])
def test_bad_input_leaves_no_run_directory(tmp_path, capsys, args, needle):
  run_dir = tmp_path / "new"
  rc = sweep_cli.main(["--env", "inverted_pendulum", "--devices", "1", "--threads", "auto",
                       "--run-dir", str(run_dir), *args])
  err = capsys.readouterr().err.strip().splitlines()
  assert rc == 2 and len(err) == 1 and needle in err[0], err
  assert not run_dir.exists()
