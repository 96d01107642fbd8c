"""Memory planning (`jaxnaf.training.memory`): a program's bytes against the device's, before
anything is allocated. jaxnaf-sweep, the sweep benchmark and jaxnaf-train refuse what does
not fit in one line naming the size and what would fit, tested here with a forced small
limit (JAXNAF_MEMORY_LIMIT)."""

import os

import pytest

from jaxnaf.cli import bench
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli
from jaxnaf.infra.runtime import UsageError
from jaxnaf.training import memory

# lqr, 16x16 nets, R of 300: a member's state is ~34 KiB (R ~15 KiB of it) and its
# compiled step (the state included) ~75 KiB; 8 members ~270 KiB and ~600 KiB.
SWEEP = ["--env", "lqr", "--horizon", "20", "--buffer-capacity", "300", "--batch-size", "16",
         "--hidden", "16,16", "--updates-per-step", "1", "--eval-episodes", "2",
         "--episodes", "2", "--seeds", "8", "--devices", "1", "--threads", "auto", "--quiet"]


def _err_lines(text):
  return [ln for ln in text.splitlines() if ln.strip()]


@pytest.mark.parametrize("text,n", [("1048576", 2**20), ("512M", 512 * 2**20),
                                    ("1.5GiB", int(1.5 * 2**30)), ("2g", 2 * 2**30),
                                    ("64KB", 64 * 2**10)])
def test_parse_bytes(text, n):
  assert memory.parse_bytes(text) == n


def test_bad_limit_is_named():
  with pytest.raises(UsageError, match="JAXNAF_MEMORY_LIMIT: expected bytes such as 8G"):
    memory.parse_bytes("lots")


def test_limit_is_the_override_or_the_hosts_available_memory(monkeypatch):
  monkeypatch.setenv(memory.LIMIT_ENV, "3M")
  assert memory.limit() == memory.Limit(3 * 2**20, "JAXNAF_MEMORY_LIMIT's", True)
  monkeypatch.delenv(memory.LIMIT_ENV)
  lim = memory.limit()
  phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
  assert lim.shared and 0 < lim.bytes <= phys and lim.where == "this machine's available"


def test_the_largest_sweep_that_fits():
  """Memory is linear in members per device, R's bytes in its capacity."""
  nd = memory.Need(state=1000, replay=800, step=1200)  # per device
  lim = memory.Limit(600, "test's", shared=False)
  with pytest.raises(UsageError) as e:
    memory.check_sweep(nd, members=8, devices=1, capacity=1000, min_capacity=64, lim=lim)
  # 8 * 600 // 1200 = 4 members; room for R: 600 - (1200 - 800) = 200 -> 1000 * 200 / 800
  assert str(e.value) == ("memory: 8 members need 1.2 KiB (replay buffers 0.8 KiB of it), "
                          "more than test's 0.6 KiB; at most 4 members fit, or 8 with "
                          "--buffer-capacity 250")
  # Devices of one pool (a host's RAM) add up; members are whole per device.
  with pytest.raises(UsageError, match=r"16 members need 2.3 KiB in all .* at most 8 "
                                       r"members fit$"):
    memory.check_sweep(nd, members=16, devices=2, capacity=1000, min_capacity=300,
                       lim=lim._replace(bytes=1200, shared=True))
  memory.check_sweep(nd, members=8, devices=1, capacity=1000, min_capacity=64,
                     lim=lim._replace(bytes=1200))  # fits exactly


def test_sweep_state_too_large_is_refused_before_anything_is_written(tmp_path, monkeypatch,
                                                                    capsys):
  """The states alone (eval_shape, nothing compiled) exceed the limit."""
  monkeypatch.setenv(memory.LIMIT_ENV, "200K")
  run_dir = tmp_path / "sweep"
  assert sweep_cli.main(SWEEP + ["--run-dir", str(run_dir)]) == 2
  out, err = capsys.readouterr()
  (line,) = _err_lines(err)
  assert line.startswith("jaxnaf-sweep: error: memory: 8 members need ") and \
      "more than JAXNAF_MEMORY_LIMIT's 200.0 KiB; at most 5 members fit, or 8 with " \
      "--buffer-capacity " in line, line
  assert not out and not run_dir.exists()


def test_sweep_step_too_large_is_refused_before_the_state_is_allocated(tmp_path,
                                                                      monkeypatch, capsys):
  """The states fit; the compiled step's memory (compiled from the shapes) does not."""
  from jaxnaf.training import sweep

  monkeypatch.setenv(memory.LIMIT_ENV, "400K")
  allocated = []
  real_make = sweep.make

  def make(*a, **kw):  # records any init that runs
    sw = real_make(*a, **kw)
    return sw._replace(init=lambda: allocated.append(1) or sw.init())
  monkeypatch.setattr(sweep, "make", make)
  assert sweep_cli.main(SWEEP + ["--run-dir", str(tmp_path / "sweep")]) == 2
  (line,) = _err_lines(capsys.readouterr().err)
  assert line.startswith("jaxnaf-sweep: error: memory: 8 members need ") and \
      "JAXNAF_MEMORY_LIMIT's 0.4 MiB; at most " in line, line
  assert not allocated


def test_bench_sweep_sizes_too_large_are_refused_before_any_is_measured(monkeypatch, capfd):
  monkeypatch.setenv(memory.LIMIT_ENV, "200K")
  rc = bench.main(["--env", "lqr", "--horizon", "20", "--buffer", "300", "--batch-size", "16",
                   "--hidden", "16,16", "--updates-per-step", "1", "--sweep-sizes", "1,8",
                   "--layouts", "auto", "--repeats", "1"])
  out, err = capfd.readouterr()
  assert rc == 2
  (line,) = [ln for ln in err.splitlines() if ln.startswith("jaxnaf-bench")]
  assert line.startswith("jaxnaf-bench: error: sweep-sizes: 8 members need ") and \
      "at most 5 members fit, or 8 with --buffer-capacity " in line, line
  assert "N=1:" not in err  # refused before the first size was measured


def test_train_state_too_large_names_the_capacity_that_fits(tmp_path, monkeypatch, capsys):
  monkeypatch.setenv(memory.LIMIT_ENV, "4M")
  run_dir = tmp_path / "run"
  rc = cli.main(["--env", "lqr", "--buffer-capacity", "100000", "--run-dir", str(run_dir),
                 "--quiet", "--threads", "auto"])
  (line,) = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("jaxnaf-")]
  assert rc == 2 and "buffer_capacity: the training state (replay buffer included) needs " \
      in line and "more than JAXNAF_MEMORY_LIMIT's 4.0 MiB; lower --buffer-capacity (at most " \
      in line, line
  assert not run_dir.exists()
