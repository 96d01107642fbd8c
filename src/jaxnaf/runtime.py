"""Process-level runtime settings that must be made before JAX starts.

XLA's CPU backend sizes its thread pools from the CPUs the process may run on. At NAF's
sizes (2x200 MLPs, batch 64) the per-op work is too small for threads to pay, and one
core runs the training step faster than two (measured: `jaxnaf-bench --threads auto,1`).
`configure_threads("1")` pins the process to one core before JAX creates its CPU client (the first
computation), so XLA runs
single-threaded; sweeps use one process-wide device per core instead (see README).
"""

from __future__ import annotations

import os

THREAD_CHOICES = ("auto", "1", "2", "flags1")


def configure_threads(setting: str) -> None:
  """'auto': XLA's default; 'N': pin to N cores; 'flags1': one XLA thread, no pinning."""
  if setting not in THREAD_CHOICES and not setting.isdigit():
    raise ValueError(f"threads: expected one of {', '.join(THREAD_CHOICES)}, got {setting!r}")
  if setting == "auto":
    return
  if setting == "flags1":
    flags = os.environ.get("XLA_FLAGS", "")
    # Only real flags: a bare token (the often-quoted "intra_op_parallelism_threads=1")
    # ends XLA's parse, so any flag after it, such as the host device count, is lost.
    os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
    return
  n = int(setting)
  if n < 1:
    raise ValueError("threads: must be >= 1")
  allowed = sorted(os.sched_getaffinity(0))
  chosen = idlest_cores(allowed)[:n]
  SPARE_CORES[:] = [c for c in allowed if c not in chosen]
  os.sched_setaffinity(0, set(chosen))


# Cores the process could run on but was not pinned to: `in_background` work goes there.
SPARE_CORES: list[int] = []


class Background:
  """`fn()` run on a thread of its own, on the SPARE_CORES when there are any (Linux sets
  a thread's affinity alone), so that host-side work such as tracing and compiling a
  program that is not needed yet overlaps the compiled step running on the pinned core.
  `result()` waits for it and returns its value or raises its exception."""

  def __init__(self, fn):
    import threading

    self._value = self._error = None
    self._thread = threading.Thread(target=self._run, args=(fn,), daemon=True)
    self._thread.start()

  def _run(self, fn):
    try:
      if SPARE_CORES:
        os.sched_setaffinity(0, set(SPARE_CORES))
      self._value = fn()
    except BaseException as e:  # handed to the caller by result()
      self._error = e

  def result(self):
    self._thread.join()
    if self._error is not None:
      raise self._error
    return self._value


def idlest_cores(cores: list[int], seconds: float = 0.1) -> list[int]:
  """`cores` sorted by busy time over a short sample of /proc/stat (idlest first), so two
  single-core runs started side by side land on different cores."""
  def busy():
    out = {}
    try:
      with open("/proc/stat") as f:
        for line in f:
          parts = line.split()
          if parts[0].startswith("cpu") and parts[0] != "cpu":
            vals = list(map(int, parts[1:]))
            out[int(parts[0][3:])] = sum(vals) - vals[3] - (vals[4] if len(vals) > 4 else 0)
    except OSError:
      pass
    return out

  import time

  before = busy()
  time.sleep(seconds)
  after = busy()
  return sorted(cores, key=lambda c: (after.get(c, 0) - before.get(c, 0), c))


def exit_process(code: int) -> None:
  """Ends a command-line process with `code`.

  A failed orbax restore (a corrupt checkpoint) can leave tensorstore reads in flight whose
  callbacks later post to a closed asyncio loop and print tracebacks under the one-line
  error. Every save is synchronous, so after an error nothing is pending: flush and end
  without waiting for library threads. A clean exit (0) takes the normal path.
  """
  import sys

  if code:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
  sys.exit(code)
