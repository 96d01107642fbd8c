"""A run directory's ownership and its atomic files.

One process at a time writes a run directory: `claim` takes an exclusive `fcntl.flock`
on RUN_DIR/.lock while the run is in progress (the kernel drops it when the process ends,
however it ends, so a killed run never leaves a stale lock) and writes its pid there for
the refusal message. Two `jaxnaf-train --resume DIR` started together, or two fresh
runs into one directory, would otherwise both train, interleave metrics.csv and prune
each other's checkpoints.

Files the driver rewrites (config.json, summary.json) go through `write_json`: a
temporary file in the same directory, fsynced, then `os.replace`d over the old one, so a
crash leaves the old file or the new one, never half of either.

Crash points (`write_point`): every write a command makes to its run directory passes
one, so that tests/crash_points.py can kill the process (SIGKILL, no clean-up) before
each of them in turn and check that a resume loses nothing. Off unless
$JAXNAF_CRASH_AT (kill at the k-th point, from 1) or $JAXNAF_CRASH_LOG (append each
point's number and name to that file) is set.

Not jittable: host-side I/O.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import signal

LOCK = ".lock"
_held: dict[str, int] = {}  # abspath -> fd of the locks this process holds


CRASH_AT, CRASH_LOG = "JAXNAF_CRASH_AT", "JAXNAF_CRASH_LOG"
_crash = {"points": 0}


def write_point(what: str) -> None:
  """A point just before a write to the run directory (`what` names it). With
  $JAXNAF_CRASH_LOG set, logs it; with $JAXNAF_CRASH_AT=k, the k-th point kills the
  process as a power cut or `kill -9` would: no handler, no flush, no clean-up."""
  at, log = os.environ.get(CRASH_AT), os.environ.get(CRASH_LOG)
  if not (at or log):
    return
  _crash["points"] += 1
  k = _crash["points"]
  if log:
    with open(log, "a") as f:
      f.write(f"{k} {what}\n")
  if at and k == int(at):
    os.kill(os.getpid(), signal.SIGKILL)


class InUse(ValueError):
  """Another live process holds the run directory (the CLI's exit-2 path)."""


class Claim:
  """The lock on one run directory; a context manager that releases it on exit (or the
  process's end does). A nested claim of a directory this process holds is a no-op.

  created: whether `claim` made the directory. A run that fails on bad input before it
  trains calls `release_if_empty()` so that no empty directory is left behind.
  """

  # What a run writes before its first chunk: the lock, its configuration (a sweep's
  # plan), and the (empty) TensorBoard directory.
  BEFORE_TRAINING = {LOCK, "config.json", "sweep.json", "tb"}

  def __init__(self, run_dir: str, created: bool, owner: bool = True):
    self.run_dir, self.created, self.owner = run_dir, created, owner

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.release()

  def release(self) -> None:
    fd = _held.pop(os.path.abspath(self.run_dir), None) if self.owner else None
    if fd is not None:
      os.close(fd)

  def release_if_empty(self) -> None:
    """Removes the directory if `claim` made it and it holds nothing a trained chunk
    wrote (this process made every file in it, holding the lock)."""
    path = os.path.abspath(self.run_dir)
    if (self.owner and path in _held and self.created and os.path.isdir(path)
        and set(os.listdir(path)) <= self.BEFORE_TRAINING):
      self.release()
      shutil.rmtree(path, ignore_errors=True)


def _in_use(run_dir: str, fd: int) -> InUse:
  pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
  return InUse(f"run-dir: {run_dir} is in use by pid {pid} (another jaxnaf-train or "
               f"jaxnaf-sweep); wait for it to end or choose another directory")


def check_free(run_dir: str) -> None:
  """Raises InUse if another process holds `run_dir`; creates nothing. For checks that
  read the directory before `claim` (a resume reads config.json first): the holder may
  not have written it yet, and "in use" is then the true reason."""
  path = os.path.join(os.path.abspath(run_dir), LOCK)
  if os.path.abspath(run_dir) in _held or not os.path.isfile(path):
    return
  try:
    fd = os.open(path, os.O_RDONLY)
  except OSError:
    return
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    fcntl.flock(fd, fcntl.LOCK_UN)
  except BlockingIOError:
    raise _in_use(run_dir, fd) from None
  finally:
    os.close(fd)


def claim(run_dir: str) -> Claim:
  """Locks `run_dir` (made if missing) for this process; raises InUse naming the pid of
  the process that holds it, OSError if the directory cannot be made or written."""
  path = os.path.abspath(run_dir)
  if path in _held:
    return Claim(run_dir, created=False, owner=False)
  write_point(f"claim {os.path.basename(path)}")
  created = not os.path.exists(path)
  try:
    if not created and not os.path.isdir(path):
      raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR))
    os.makedirs(path, exist_ok=True)
    fd = os.open(os.path.join(path, LOCK), os.O_RDWR | os.O_CREAT, 0o644)
  except OSError as e:  # one line naming the option and the path
    raise type(e)(e.errno, f"run-dir: cannot write to {run_dir} ({e.strerror})") from None
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    error = _in_use(run_dir, fd)
    os.close(fd)
    raise error from None
  except BaseException:
    os.close(fd)
    raise
  os.ftruncate(fd, 0)
  os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
  _held[path] = fd
  for name in os.listdir(path):  # a killed writer's unfinished `write_atomically`
    if re.search(r"\.tmp-\d+$", name) and os.path.isfile(os.path.join(path, name)):
      os.remove(os.path.join(path, name))
  return Claim(run_dir, created)


def write_atomically(path: str, write) -> None:
  """write(tmp) fills a temporary file beside `path`, which is then fsynced and renamed
  over `path`: a crash leaves the old file or the new one, never half of either."""
  tmp = f"{path}.tmp-{os.getpid()}"
  name = os.path.basename(path)
  try:
    write_point(f"write {name}")
    write(tmp)
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    write_point(f"rename {name}")
    os.replace(tmp, path)
  except BaseException as e:
    if os.path.exists(tmp):
      os.remove(tmp)
    if isinstance(e, OSError) and e.errno is not None:  # name the file, not its temporary
      raise type(e)(e.errno, e.strerror, path) from None
    raise


def write_json(path: str, obj) -> None:
  """`obj` as indented JSON at `path`, atomically."""
  def write(tmp):
    with open(tmp, "w") as f:
      json.dump(obj, f, indent=2)
  write_atomically(path, write)


def write_text(path: str, text: str) -> None:
  """`text` at `path`, atomically."""
  def write(tmp):
    with open(tmp, "w", newline="") as f:
      f.write(text)
  write_atomically(path, write)


# Written into every finalized checkpoint step; a step without it is one a prune (orbax
# deleting the oldest, file by file) was killed in the middle of.
STEP_METADATA = "_CHECKPOINT_METADATA"


def remove_stale_tmp(checkpoint_dir: str) -> list[str]:
  """Removes the temporary directories that saves killed mid-write left in
  `checkpoint_dir` (never finalized, never listed as checkpoints), and the older steps a
  prune killed mid-way left half-deleted (orbax would warn at each and list them as
  checkpoints); returns their names. The newest step is never removed here: if it is
  damaged, restoring it says so and names the earlier ones. Only safe while this process
  holds the run directory's lock: no save or prune is in flight."""
  if not os.path.isdir(checkpoint_dir):
    return []
  stale = sorted(d for d in os.listdir(checkpoint_dir) if ".orbax-checkpoint-tmp" in d)
  numbered = sorted((int(d) for d in os.listdir(checkpoint_dir) if d.isdigit()
                     and os.path.isdir(os.path.join(checkpoint_dir, d))))
  stale += [str(s) for s in numbered[:-1]
            if not os.path.isfile(os.path.join(checkpoint_dir, str(s), STEP_METADATA))]
  for d in stale:
    shutil.rmtree(os.path.join(checkpoint_dir, d), ignore_errors=True)
  return stale
