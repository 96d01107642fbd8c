"""A sweep over several processes (and hosts): JAX's multi-controller runtime.

Every process runs the same command. `initialize` joins them into one JAX runtime
(`jax.distributed.initialize`): under SLURM (`srun jaxnaf-sweep ...`) with no extra
flags, as JAX reads SLURM's variables itself, or explicitly with `--coordinator
HOST:PORT --num-processes N --process-id I`. `jax.devices()` then lists every process's
devices; the sweep's Mesh lays its members over all of them (`sweep.make_mesh`), each
process holding, stepping, testing and checkpointing the members on its own devices.
Host-side, a chunk's per-member numbers ([N] scalars) are gathered to every process
(`host`), so every process keeps the same Progress and process 0 alone writes the
tables, figures and sweep.json; each process writes its own members' TensorBoard runs
and its shards of each checkpoint (orbax's multi-process save).

Faults. A process that dies leaves its peers waiting on a collective (gloo's TCP pairs
fail fast when the peer's sockets close, a coordinator's heartbeat only after
`heartbeat_timeout`, and then with a page of C++ log). `Watchdog` bounds it with one line:
every process beats a counter in the coordinator's key-value store each second; a peer
whose counter has not moved for `peer_timeout` seconds, or a coordinator that no longer
answers, ends the process at once (`os._exit`, skipping JAX's shutdown barrier, which
would wait for the dead peer) with exit code `EXIT_PEER`.

Not jittable: process start-up and host-side coordination.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
import time

from jaxnaf.infra import rundir, runtime

EXIT_PEER = 4  # a peer process died or the coordinator stopped answering
DEFAULT_PEER_TIMEOUT = 60.0
JOIN_TIMEOUT_S = 300  # every process must have started by then (a batch system's skew)
_KEY = "jaxnaf/beat"


class PeerLost(runtime.CommandError):
  """A collective failed because another process of the run is gone."""

  exit_code = EXIT_PEER


@dataclasses.dataclass(frozen=True)
class Setup:
  coordinator: str | None  # HOST:PORT; None: detected (SLURM, Open MPI)
  num_processes: int | None
  process_id: int | None
  peer_timeout: float = DEFAULT_PEER_TIMEOUT


def add_options(parser) -> None:
  """The launch options (argparse), in a group of their own."""
  g = parser.add_argument_group(
      "several processes (one sweep over every process's devices; see docs/multihost.md)")
  g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                 help="process 0's address, the same on every process (with "
                      "--num-processes and --process-id); under SLURM leave all three out")
  g.add_argument("--num-processes", type=int, default=None, metavar="N")
  g.add_argument("--process-id", type=int, default=None, metavar="I")
  g.add_argument("--peer-timeout", type=float, default=DEFAULT_PEER_TIMEOUT, metavar="S",
                 help="a process that has not been heard from for S seconds ends the run "
                      "on every other process (one line, exit 4)")


def setup(args: argparse.Namespace) -> Setup | None:
  """The launch the options (or SLURM's variables) ask for; None for one process.
  Raises UsageError on a partial or inconsistent set."""
  given = {n: getattr(args, n, None) for n in ("coordinator", "num_processes", "process_id")}
  peer = float(getattr(args, "peer_timeout", DEFAULT_PEER_TIMEOUT))
  if not peer > 0:
    raise runtime.UsageError(f"peer-timeout: must be > 0, got {peer}")
  if all(v is None for v in given.values()):
    if int(os.environ.get("SLURM_NTASKS", "1")) > 1 and "SLURM_STEP_ID" in os.environ:
      return Setup(None, None, None, peer)  # srun: JAX reads SLURM's variables
    return None
  missing = [n.replace("_", "-") for n, v in given.items() if v is None]
  if missing:
    raise runtime.UsageError(f"{', '.join('--' + m for m in missing)}: needed with "
                             f"--coordinator, --num-processes and --process-id")
  host, _, port = args.coordinator.rpartition(":")
  if not host or not port.isdigit():
    raise runtime.UsageError(f"coordinator: expected HOST:PORT, got {args.coordinator!r}")
  n, i = args.num_processes, args.process_id
  if n < 1:
    raise runtime.UsageError(f"num-processes: needs >= 1, got {n}")
  if not 0 <= i < n:
    raise runtime.UsageError(f"process-id: needs 0 <= I < {n}, got {i}")
  return Setup(args.coordinator, n, i, peer)


def refuse(args) -> None:
  """What a sweep over several processes refuses (the resumed command's options too)."""
  if args.time_limit is not None:  # each process's clock would stop it at another chunk
    raise runtime.UsageError("time-limit: not available over several processes (each would "
                             "stop at its own chunk); use --episodes, or stop them with a "
                             "signal")


def lock_per_process(launch: Setup) -> None:
  """Each process holds its own lock on the run directory while it runs: RUN_DIR/.lock
  (process 0) or .lock-I."""
  rank = launch.process_id if launch.process_id is not None else int(
      os.environ.get("SLURM_PROCID", "0"))
  if rank:
    rundir.LOCK = f"{rundir.LOCK}-{rank}"


def initialize(s: Setup, prog: str) -> None:
  """Joins this process to the run, before JAX's first computation. CPU collectives go
  over gloo; JAX's own heartbeat is set past the Watchdog's, so the one-line exit fires
  first."""
  import jax
  from jax._src import distributed as jd

  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  beat = int(max(2 * s.peer_timeout, 10))
  # The client's error callback: without one, a coordinator that goes away (process 0
  # died) terminates this process from a C++ thread with a page of log.
  make_client = jd._jax.get_distributed_runtime_client

  def client_with_callback(*a, **kw):
    lost = lambda *status: _end_once(prog, "the coordinator (process 0) is gone")  # noqa: E731
    return make_client(*a, missed_heartbeat_callback=lost, **kw)
  jd._jax.get_distributed_runtime_client = client_with_callback
  try:
    jax.distributed.initialize(s.coordinator, s.num_processes, s.process_id,
                               initialization_timeout=JOIN_TIMEOUT_S,
                               heartbeat_timeout_seconds=beat,
                               shutdown_timeout_seconds=max(beat, 60))
  except (RuntimeError, ValueError) as e:  # JaxRuntimeError: no coordinator, a bad id
    where = s.coordinator or "the coordinator SLURM names"
    raise PeerLost(f"could not join the run at {where} within {JOIN_TIMEOUT_S} s "
                   f"({' '.join(str(e).split())[:160]})") from None
  finally:
    jd._jax.get_distributed_runtime_client = make_client
  Watchdog(s.peer_timeout, prog).start()


_ENDING = threading.Lock()  # held by whichever path reports a lost peer: one line only


def _end_once(prog: str, why: str) -> None:
  """Reports a lost peer (one line) and ends the process, unless another thread is
  reporting it already (then waits for that thread to end the process)."""
  if not _ENDING.acquire(blocking=False):
    threading.Event().wait()
  print(f"{prog}: error: process {index()}: {why}; stopping (the last checkpoint is "
        f"intact: --resume on every process continues)", file=runtime.stderr(), flush=True)
  sys.stdout.flush()
  os._exit(EXIT_PEER)


def count() -> int:
  import jax

  return jax.process_count()


def index() -> int:
  import jax

  return jax.process_index()


def primary() -> bool:
  """Whether this process writes the run's shared files (process 0)."""
  return index() == 0


def host(tree):
  """The tree's arrays as numpy on this process: whole arrays, gathered from every
  process when they are sharded over several (a collective: every process calls it)."""
  import jax

  def one(x):
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
      return jax.device_get(x)
    from jax.experimental import multihost_utils

    return _collective(lambda: multihost_utils.process_allgather(x, tiled=True))
  return jax.tree.map(one, tree)


def any_process(flag: int) -> int:
  """The largest of every process's `flag` (a collective): decisions all take together."""
  import numpy as np

  if count() == 1:
    return flag
  from jax.experimental import multihost_utils

  got = _collective(lambda: multihost_utils.process_allgather(np.asarray([flag], np.int32)))
  return int(np.max(got))


def _collective(fn):
  """fn(), a collective; a peer's loss (gloo's closed pair) becomes PeerLost."""
  try:
    return fn()
  except Exception as e:  # XlaRuntimeError / ValueError from gloo
    if (lost := peer_lost(e)) is not None:
      raise lost from None
    raise


def peer_lost(e: Exception) -> PeerLost | None:
  """The PeerLost an exception from a collective (or a save's barrier) stands for, or None
  when it is another error. Only one thread reports a loss: a second one waits here for
  the first to end the process."""
  text = str(e)
  if count() == 1 or not ("Gloo" in text or "Connection closed" in text
                          or "UNAVAILABLE" in text):
    return None
  if not _ENDING.acquire(blocking=False):  # another thread is reporting it
    threading.Event().wait()
  return PeerLost(f"process {index()}: another process of the run is gone (a collective "
                  f"failed: {' '.join(text.split())[:160]}); the last checkpoint is "
                  f"intact: --resume on every process continues")


class AgreedStop:
  """A `driver.StopSignals` whose answer every process shares: a signal to any one
  process stops all of them at the same chunk boundary (one collective per question)."""

  def __init__(self, stop):
    object.__setattr__(self, "_stop", stop)
    object.__setattr__(self, "signum", None)

  def __call__(self) -> bool:
    got = any_process(self._stop.signum or 0)
    if got:
      object.__setattr__(self, "signum", got)
    return bool(got)

  def __getattr__(self, name):
    return getattr(self._stop, name)

  def __setattr__(self, name, value):  # `hint` reaches the second-signal handler
    setattr(self._stop, name, value)


class Watchdog:
  """Ends this process with one line when a peer stops beating for `timeout` seconds or
  the coordinator stops answering (see the module docstring). `finish()` marks this
  process done, so its peers do not count its silence after it ends."""

  current: Watchdog | None = None

  def __init__(self, timeout: float, prog: str, period: float = 1.0):
    self.timeout, self.prog, self.period = timeout, prog, period
    self._done = threading.Event()

  def start(self) -> Watchdog:
    Watchdog.current = self
    threading.Thread(target=self._run, daemon=True, name="jaxnaf-watchdog").start()
    return self

  def finish(self) -> None:
    from jax._src import distributed as jd

    self._done.set()
    try:
      jd.global_state.client.key_value_set(f"{_KEY}/{index()}", "done", allow_overwrite=True)
    except Exception:  # the coordinator may be gone already; nothing waits on this
      pass

  def _run(self) -> None:
    from jax._src import distributed as jd

    client, me, n = jd.global_state.client, jd.global_state.process_id, jd.global_state.num_processes
    last: dict[int, tuple[str | None, float]] = {}  # peer -> (its beat, when it changed)
    done: set[int] = set()
    beat = 0
    while not self._done.is_set():
      beat += 1
      now = time.monotonic()
      try:
        client.key_value_set(f"{_KEY}/{me}", str(beat), allow_overwrite=True)
        for j in set(range(n)) - {me} - done:
          try:
            v = client.key_value_try_get(f"{_KEY}/{j}")
          except Exception:  # not written yet (still starting)
            v = None
          if v == "done":
            done.add(j)
          elif j not in last or last[j][0] != v:
            last[j] = (v, now)
          elif now - last[j][1] > self.timeout:
            self._end(f"process {j} of {n} has not been heard from for "
                      f"{self.timeout:g} s (it died or hangs)")
      except Exception as e:  # the coordinator (process 0) is gone
        if self._done.is_set():
          return
        self._end(f"the coordinator stopped answering ({type(e).__name__}: "
                  f"{' '.join(str(e).split())[:120]})")
      self._done.wait(self.period)

  def _end(self, why: str) -> None:
    _end_once(self.prog, why)


def finish() -> None:
  """At a clean end: tell the peers this process is done (before it waits in JAX's
  shutdown barrier for the slowest)."""
  if Watchdog.current is not None:
    Watchdog.current.finish()


LAUNCH_FLAGS = ("--coordinator", "--num-processes", "--process-id", "--peer-timeout")


def strip(argv: list[str]) -> list[str]:
  """argv without the launch options: a run's recorded command says what it trains, not
  how many processes ran it (a resume may use another launch)."""
  out, skip = [], False
  for a in argv:
    if skip:
      skip = False
    elif a in LAUNCH_FLAGS:
      skip = True
    elif not a.startswith(tuple(f + "=" for f in LAUNCH_FLAGS)):
      out.append(a)
  return out
