"""jaxnaf-sweep over several processes (jax.distributed on localhost, gloo): two processes
give the one-process sweep's members.csv and evals.csv byte for byte; one of them killed
mid-sweep ends the other within a bounded time with one line, and --resume (on both, or
on one process: the members re-sharded) reproduces the uninterrupted sweep.

One 4-member lqr program at the tiny sizes; the two-process runs share one compiled
program through the suite's compile cache, the one-process runs another.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import types

import pytest

from jaxnaf.infra import runtime
from jaxnaf.training import distributed, sweep_session

SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")
ARGS = ["--env", "lqr", "--horizon", "20", "--buffer-capacity", "300", "--batch-size", "16",
        "--hidden", "16,16", "--updates-per-step", "1", "--eval-episodes", "2",
        "--eval-every", "3", "--episodes", "6", "--seed", "5", "--seeds", "2",
        "--lr", "1e-3,3e-3", "--quiet", "--devices", "1", "--checkpoint-every", "2"]
COMPARED = ("members.csv", "evals.csv", "summary.csv")
PEER_TIMEOUT = 30  # seconds: the watchdog's; a closed peer is seen sooner (its sockets)
BOUND_S = PEER_TIMEOUT + 30  # the margin allows for a loaded machine


def _port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _start(*args):
  env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
  return subprocess.Popen([sys.executable, "-m", "jaxnaf.cli.sweep", *args],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _pair(*args):
  """Two processes of one sweep: [process 0, process 1]."""
  launch = ["--coordinator", f"127.0.0.1:{_port()}", "--num-processes", "2",
            "--peer-timeout", str(PEER_TIMEOUT)]
  return [_start(*args, *launch, "--process-id", str(i)) for i in (0, 1)]


def _finish(p, rc=0, timeout=900):
  out, err = p.communicate(timeout=timeout)
  assert p.returncode == rc, (out + err)[-4000:]
  return out, err


def _read(d, name):
  with open(os.path.join(d, name)) as f:
    return f.read()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The sweep in one process and in two, side by side; then one of two killed after its
  first checkpoint. Returns (directory, the survivor's stderr, seconds it took to end)."""
  d = tmp_path_factory.mktemp("multiprocess")
  one = _start(*ARGS, "--run-dir", str(d / "one"))
  two = _pair(*ARGS, "--run-dir", str(d / "two"))
  for p in (one, *two):
    _finish(p)
  killed = _pair(*ARGS, "--run-dir", str(d / "killed"))
  first = d / "killed" / "program-0" / "checkpoints" / "2"
  deadline = time.time() + 900
  while not first.exists() and killed[0].poll() is None and time.time() < deadline:
    time.sleep(0.05)
  assert first.exists(), "no checkpoint was written"
  killed[1].send_signal(signal.SIGKILL)
  t0 = time.time()
  _, err = _finish(killed[0], rc=distributed.EXIT_PEER, timeout=BOUND_S + 30)
  took = time.time() - t0
  killed[1].wait()
  shutil.copytree(d / "killed", d / "killed-one")  # resumed in one process below
  return d, err, took


def test_two_processes_write_the_one_process_results(runs):
  d = runs[0]
  for name in COMPARED:
    assert _read(d / "two", name) == _read(d / "one", name), name
  # process 0 alone writes the shared files; each process holds its own lock
  assert sorted(os.listdir(d / "two" / "tb")) == sorted(os.listdir(d / "one" / "tb"))
  assert {".lock", ".lock-1"} <= set(os.listdir(d / "two"))


def test_a_killed_process_ends_the_other_with_one_line(runs):
  _, err, took = runs
  lines = [ln for ln in err.splitlines() if ln.strip()]
  assert len(lines) == 1, err[-3000:]
  assert lines[0].startswith("jaxnaf-sweep: error: process 0:"), lines
  assert "--resume" in lines[0]
  assert took < BOUND_S, took


def test_resume_on_both_processes_reproduces_the_sweep(runs):
  d = runs[0]
  for p in _pair("--resume", str(d / "killed")):
    _finish(p)
  for name in COMPARED:
    assert _read(d / "killed", name) == _read(d / "one", name), name


def test_resume_in_one_process_reshards_the_members(runs):
  d = runs[0]
  out, _ = _finish(_start("--resume", str(d / "killed-one")))
  assert "resumed at chunk" in out
  for name in COMPARED:
    assert _read(d / "killed-one", name) == _read(d / "one", name), name


# --- launch options and refusals (no processes started) -----------------------------------


def _args(**kw):
  base = dict(coordinator=None, num_processes=None, process_id=None, peer_timeout=60.0)
  return types.SimpleNamespace(**{**base, **kw})


def test_setup_reads_the_explicit_launch_and_refuses_a_partial_one(monkeypatch):
  monkeypatch.delenv("SLURM_NTASKS", raising=False)
  assert distributed.setup(_args()) is None
  s = distributed.setup(_args(coordinator="10.0.0.1:1234", num_processes=4, process_id=3))
  assert (s.coordinator, s.num_processes, s.process_id) == ("10.0.0.1:1234", 4, 3)
  for kw, what in ((dict(coordinator="h:1"), "--num-processes, --process-id: needed"),
                   (dict(coordinator="h", num_processes=2, process_id=0), "HOST:PORT"),
                   (dict(coordinator="h:1", num_processes=2, process_id=2), "0 <= I < 2"),
                   (dict(peer_timeout=0.0), "peer-timeout")):
    with pytest.raises(runtime.UsageError, match=what):
      distributed.setup(_args(**kw))


def test_setup_leaves_an_srun_launch_to_jax(monkeypatch):
  monkeypatch.setenv("SLURM_NTASKS", "4")
  monkeypatch.setenv("SLURM_STEP_ID", "0")
  s = distributed.setup(_args())
  assert s is not None and s.coordinator is None  # jax.distributed reads SLURM's variables
  monkeypatch.delenv("SLURM_STEP_ID")  # an sbatch script itself, outside srun: one process
  assert distributed.setup(_args()) is None


def test_the_recorded_command_leaves_the_launch_out():
  argv = ["--env", "lqr", "--coordinator", "h:1", "--num-processes=2", "--process-id", "1",
          "--peer-timeout", "5", "--seeds", "2"]
  assert distributed.strip(argv) == ["--env", "lqr", "--seeds", "2"]


def test_a_resume_that_pads_the_members_otherwise_is_refused():
  meta = {"leaves": [["[0]", [4, 3], "float32"]]}
  sw = types.SimpleNamespace(members=types.SimpleNamespace(n=3), devices=1)
  with pytest.raises(runtime.UsageError, match="holds 4 members"):
    sweep_session.check_layout(meta, sw, "ckpt")
  sweep_session.check_layout(meta, types.SimpleNamespace(members=types.SimpleNamespace(n=4),
                                                      devices=2), "ckpt")


def test_time_limit_is_refused_over_several_processes():
  args = types.SimpleNamespace(time_limit=60.0)
  with pytest.raises(runtime.UsageError, match="time-limit"):
    distributed.refuse(args)
