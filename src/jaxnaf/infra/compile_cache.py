"""JAX's persistent compilation cache, on by default for every command.

A compiled XLA executable is stored on disk under a key of its program, compile options,
backend and JAX version, so a second run of the same configuration loads its training
step instead of compiling it again (ant's step: ~40 s cold, a few seconds from the cache;
tracing and lowering still run, they are the rest). A hit returns the very executable the
cold run compiled, so results are bit for bit those of a cold run.

Where it lives: `$JAXNAF_COMPILE_CACHE` if set (`off` turns it off), else
`$XDG_CACHE_HOME/jaxnaf/xla`, else `~/.cache/jaxnaf/xla`. It is bounded (least recently
used entries go first past `MAX_BYTES`); deleting the directory clears it. Commands take
`--no-compile-cache`.

A corrupt entry (a process killed while JAX wrote it: its writes are not atomic) makes
JAX warn and recompile, but JAX never writes over an existing entry, so every later run
would warn and recompile again: `enable` has an unreadable entry removed as it is found,
and the recompiled program takes its place.

`enable` must run before the process's first compilation: JAX decides once per process
whether the cache is in use and where it is, so the first call in a process wins (the test
suite's conftest sets one shared directory for the run; commands called in-process keep it).
"""

from __future__ import annotations

import os
import threading

ENV = "JAXNAF_COMPILE_CACHE"
OFF = ("off", "0", "false", "no", "none")
MAX_BYTES = 4 << 30  # 4 GiB; an ant training step is ~10-30 MB
# Programs that compile faster than this are not worth a file (eager ops, small jits).
MIN_COMPILE_S = 0.2

_lock = threading.Lock()
_counts = {"hits": 0, "writes": 0}
_listening = False
_UNSET = object()
_configured: object = _UNSET  # the directory the first `enable` chose (None: off)


def directory(disable: bool = False) -> str | None:
  """The cache directory in force, or None when the cache is off."""
  env = os.environ.get(ENV, "").strip()
  if disable or env.lower() in OFF:
    return None
  if env:
    return os.path.abspath(os.path.expanduser(env))
  base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "jaxnaf", "xla")


def enable(disable: bool = False, path: str | None = None) -> str | None:
  """Turns the cache on in `path` (default: `directory()`), or off; returns the directory.

  An unusable directory (not creatable, not writable) turns the cache off with a warning
  line instead of failing the run: the cache only ever saves time.
  """
  global _configured
  if _configured is not _UNSET:
    return _configured  # type: ignore[return-value]
  import jax

  path = None if disable else (path or directory())
  if path is not None:
    try:
      os.makedirs(path, exist_ok=True)
      if not os.access(path, os.W_OK | os.X_OK):
        raise PermissionError(f"not writable: {path}")
    except OSError as e:
      import sys

      print(f"jaxnaf: warning: compile cache off ({e})", file=sys.stderr, flush=True)
      path = None
  _configured = path
  if path is None:
    jax.config.update("jax_enable_compilation_cache", False)
    return None
  jax.config.update("jax_enable_compilation_cache", True)
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
  # A size bound turns on the cache's file lock: processes sharing the directory (pytest
  # workers, runs side by side) never read a half-written entry.
  jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
  _listen()
  _replace_corrupt(path)
  return path


def _replace_corrupt(path: str) -> None:
  """Wraps JAX's cache read so that an entry it cannot read is removed (its -cache and
  -atime files) before JAX warns and recompiles; the compile then writes a fresh entry.
  JAX's private module: if it moved, corrupt entries are merely kept (as before)."""
  try:
    from jax._src import compilation_cache as cc
  except ImportError:
    return
  read = getattr(cc, "get_executable_and_time", None)
  if read is None or getattr(read, "replaces_corrupt", False):
    return

  def get_executable_and_time(cache_key, *args, **kw):
    try:
      return read(cache_key, *args, **kw)
    except Exception:
      for suffix in ("-cache", "-atime"):  # jax._src.lru_cache's file names
        try:
          os.remove(os.path.join(path, f"{cache_key}{suffix}"))
        except OSError:
          pass
      raise

  get_executable_and_time.replaces_corrupt = True
  cc.get_executable_and_time = get_executable_and_time


def _listen() -> None:
  global _listening
  with _lock:
    if _listening:
      return
    _listening = True
  from jax import monitoring

  def on_event(event: str, **_):
    if event == "/jax/compilation_cache/cache_hits":
      with _lock:
        _counts["hits"] += 1
    elif event == "/jax/compilation_cache/cache_misses":  # recorded as an entry is written
      with _lock:
        _counts["writes"] += 1

  monitoring.register_event_listener(on_event)


def counts() -> dict[str, int]:
  """Programs loaded from the cache (hits) and written to it (writes) in this process so
  far; programs below MIN_COMPILE_S are neither."""
  with _lock:
    return dict(_counts)


class Watch:
  """What the cache did between `__enter__` and `__exit__`: `hits`, `writes`, `describe()`."""

  def __enter__(self):
    self._start = counts()
    self.hits = self.writes = 0
    return self

  def __exit__(self, *exc):
    now = counts()
    self.hits = now["hits"] - self._start["hits"]
    self.writes = now["writes"] - self._start["writes"]

  @property
  def all_cached(self) -> bool:
    return self.hits > 0 and not self.writes

  def describe(self) -> str:
    """How the block's programs came: '' when the cache is off or nothing was compiled."""
    if self.all_cached:
      return "from the compile cache"
    if self.writes and not self.hits:
      return "not in the compile cache yet"
    if self.writes:
      return f"{self.hits} of {self.hits + self.writes} programs from the compile cache"
    return ""

  def suffix(self) -> str:
    """`describe()` in parentheses after a space, for a "compiled in" line; '' if empty."""
    how = self.describe()
    return f" ({how})" if how else ""
