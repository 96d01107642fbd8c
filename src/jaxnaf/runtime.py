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
    os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false "
                               "intra_op_parallelism_threads=1").strip()
    return
  n = int(setting)
  allowed = sorted(os.sched_getaffinity(0))
  if n < 1:
    raise ValueError("threads: must be >= 1")
  os.sched_setaffinity(0, set(allowed[:n]))
