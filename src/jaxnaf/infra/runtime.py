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
import sys
import threading
import time

from jaxnaf.options import UsageError  # bad input: one line, exit 2 (`command`)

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


def configure_cpu(devices: str, threads: str) -> int:
  """Before JAX's CPU client starts: N host devices ('cores': one per core, or a count),
  XLA threading (`configure_threads`). Returns N."""
  if devices == "cores":
    n = len(os.sched_getaffinity(0))
  else:
    try:
      n = int(devices)
    except ValueError:
      raise UsageError(f"devices: expected 'cores' or a count, got {devices!r}")
    if n < 1:
      raise UsageError(f"devices: needs >= 1, got {n}")
  if threads == "1" and n > 1:
    raise UsageError(f"threads: '1' pins the process to one core, which {n} devices would "
                     f"share; use --threads flags1 or --devices 1")
  configure_threads(threads)
  flags = os.environ.get("XLA_FLAGS", "")
  if n > 1 and "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
  return n


# Cores the process could run on but was not pinned to: `in_background` work goes there.
SPARE_CORES: list[int] = []


class threads:
  """`configure_threads(setting)` for the length of a block, undone at its end: the calling
  thread's CPU affinity, SPARE_CORES and XLA_FLAGS are as before (the Python API's
  explicit `threads=`; a command's --threads stays for its process). None: nothing is
  touched. XLA reads XLA_FLAGS once, when its CPU client starts (the process's first
  computation), so 'flags1' only takes effect in a block that starts JAX."""

  def __init__(self, setting: str | None):
    self.setting = setting

  def __enter__(self):
    self._saved = (os.sched_getaffinity(0), list(SPARE_CORES), os.environ.get("XLA_FLAGS"))
    if self.setting is not None:
      configure_threads(self.setting)
    return self

  def __exit__(self, *exc):
    affinity, spare, flags = self._saved
    if os.sched_getaffinity(0) != affinity:
      os.sched_setaffinity(0, affinity)
    SPARE_CORES[:] = spare
    if flags is None:
      os.environ.pop("XLA_FLAGS", None)
    else:
      os.environ["XLA_FLAGS"] = flags
    return False


class Background:
  """`fn()` run on a thread of its own, on the SPARE_CORES when there are any (Linux sets
  a thread's affinity alone), so that host-side work such as tracing and compiling a
  program that is not needed yet overlaps the compiled step running on the pinned core.
  `result()` waits for it and returns its value or raises its exception."""

  def __init__(self, fn):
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

  def done(self) -> bool:
    return not self._thread.is_alive()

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

  before = busy()
  time.sleep(seconds)
  after = busy()
  return sorted(cores, key=lambda c: (after.get(c, 0) - before.get(c, 0), c))


_real_stderr = None  # the terminal's stderr while `quiet_stderr` holds


class quiet_stderr:
  """Within the block, fd 2 and sys.stderr go to /dev/null; `stderr()` still reaches the
  terminal. Both come back when the block ends, except on an exception of a `stay_on`
  type: then they stay quiet until the process ends.

  For a restore from a corrupt checkpoint (a truncated file): orbax's asyncio loop closes
  on the first failed read while other tensorstore reads are still in flight; each of
  those, completing later on a library thread, prints `RuntimeError: Event loop is closed`
  with a traceback, before or after the CLI's one-line error, through no hook that can be
  relied on. After such a failure the process only prints that line and exits.
  """

  def __init__(self, stay_on: tuple = ()):
    self.stay_on = stay_on

  def __enter__(self):
    global _real_stderr
    if _real_stderr is not None:  # nested: already quiet
      self._saved = None
      return self
    sys.stderr.flush()
    self._saved = (os.dup(2), sys.stderr)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    os.close(null)
    _real_stderr = os.fdopen(os.dup(self._saved[0]), "w", buffering=1)
    sys.stderr = open(os.devnull, "w")
    return self

  def __exit__(self, kind, *exc):
    global _real_stderr
    if self._saved is None or (kind is not None and issubclass(kind, self.stay_on)):
      return False
    fd, sys.stderr = self._saved
    os.dup2(fd, 2)
    os.close(fd)
    _real_stderr.close()
    _real_stderr = None
    return False


def stderr():
  """Where a command's own error lines go: the terminal, also under `quiet_stderr`."""
  return _real_stderr or sys.stderr


EXIT_USAGE, EXIT_OS = 2, 3  # bad input; an operating-system error (a path, a full disk)


class CommandError(RuntimeError):
  """A failure a command reports as one line with its own exit code (a diverged run: 1;
  no OpenGL context: 2)."""

  exit_code = 1


def os_error(e: OSError) -> str:
  """An OSError as one line: what failed, on which path."""
  where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
  return f"{e.strerror or e}" + (f": {where}" if where else "")


def command(prog: str, body) -> int:
  """body() -> exit code, with every command's error contract: bad input (ValueError,
  UsageError, a mismatched checkpoint) is one line 'PROG: error: ...' and exit 2; an
  OSError one line naming the path and exit 3; a CommandError its line and exit code;
  Ctrl-C 130; a closed stdout (`... | head`) ends quietly."""
  def fail(message, code):
    print(f"{prog}: error: {message}", file=stderr())
    return code

  try:
    return body()
  except ValueError as e:
    return fail(e, EXIT_USAGE)
  except BrokenPipeError:  # the reader has had enough
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
  except OSError as e:
    return fail(os_error(e), EXIT_OS)
  except CommandError as e:
    return fail(e, e.exit_code)
  except KeyboardInterrupt:  # a second SIGINT: the last checkpoint stays
    print(f"{prog}: interrupted", file=stderr())
    return 130


def exit_process(code: int) -> None:
  """Ends a command-line process with `code`.

  A failed orbax restore (a corrupt checkpoint) can leave tensorstore reads in flight whose
  callbacks later post to a closed asyncio loop and print tracebacks under the one-line
  error. Every save is synchronous, so after an error nothing is pending: flush and end
  without waiting for library threads. A clean exit (0) takes the normal path.
  """
  if code:
    sys.stdout.flush()
    stderr().flush()
    os._exit(code)
  sys.exit(code)
