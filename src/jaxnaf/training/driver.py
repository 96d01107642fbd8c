"""The one chunk loop: jaxnaf-train, jaxnaf-sweep, jaxnaf-bench and the experiments drive
their compiled train_step through `run`, so they share one test schedule and key stream,
one non-finite guard hook, one time limit, one stop rule and one checkpoint cadence; and
they compile it one way (`compile`: `.lower().compile()`, `compile_later` on the spare core).

    state, outcome = run(step, state, progress, plan, test=..., on_chunk=..., ...)

Python only: nothing here is traced. A chunk is cfg.chunk_episodes episodes of T steps
(in every env); after chunk c (from 0) a run has trained (c + 1) * chunk_episodes of them
where every episode lasts T steps. Where episodes end early a chunk holds more (the
chunk's steps are fixed), so a run asked for `Plan.episodes` real episodes stops at the
N-th episode's end inside its chunk (`trainer.make(..., episode_limit=N)`) and the loop
ends after the chunk in which its count (the metrics' `episodes`; in a sweep every
member's) reaches it.

- **Tests** (`due`): after the chunk whose episodes reach `next_eval` (which then moves
  eval_every past them), after the run's last chunk, and after a chunk that ends past the
  time limit; the last two leave the schedule as it is, so a resumed run tests where an
  uninterrupted one does. Chunk c's test episodes draw from `test_key(seed, c)`, a stream
  training never touches (config.EVAL_KEY_OFFSET). Where each member of a sweep stops at
  its own episode count, `member_due` says whose tests count: each member is tested as
  its own run would be, at the scheduled tests while it trains and after the chunk in
  which it reaches its count, never later.
- **Time limit**: per process (`Plan.time_limit_s` of this session's training, waits the
  caller excludes not counted): the run stops after the first chunk that ends past it,
  tested; a resume trains for another limit.
- **Stop**: `stop()` is asked before every chunk (SIGINT / SIGTERM via `StopSignals`),
  so the chunk in flight finishes and is saved.
- **Checkpoints**: `save(state, final)` every `checkpoint_every` chunks and once when the
  loop ends, however it ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from jaxnaf.config import EVAL_KEY_OFFSET
from jaxnaf.infra import rundir, runtime


def test_key(seed, chunk):
  """The key of the test episodes after chunk `chunk` (from 0) of the run with `seed`."""
  import jax

  return jax.random.fold_in(jax.random.PRNGKey(seed + EVAL_KEY_OFFSET), chunk)


def shapes(tree):
  """The ShapeDtypeStructs of `tree`'s leaves (what a program is lowered from)."""
  import jax

  return jax.tree.map(
      lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type), tree)


def compile(fn, *args, donate: bool = False):
  """`fn` jitted (unless it is already: a sweep's, with its shardings), lowered for `args`
  (arrays or their shapes) and compiled; donate: the first argument's buffers (a step's
  state)."""
  import jax

  if not hasattr(fn, "lower"):
    fn = jax.jit(fn, donate_argnums=0 if donate else ())
  return fn.lower(*args).compile()


def compile_later(fn, *args) -> runtime.Background:
  """`compile(fn, *args)` on the spare core (`runtime.Background`): a program first needed
  after the first chunk (the test episodes) compiles while that chunk trains."""
  return runtime.Background(lambda: compile(fn, *args))


@dataclasses.dataclass
class Progress:
  """Where a run stands between chunks; checkpointed with its state. Drivers that record
  more (a test history, per-member metrics) extend it."""

  chunk: int = 0  # chunks done
  next_eval: int = 0  # the episode count whose chunk is tested next
  wall_s: float = 0.0  # training time of every session so far (compiles excluded)
  episodes: float = 0.0  # real episodes done (in a sweep: the fewest of any member)


class Plan(NamedTuple):
  """What a run's loop is asked to do (static for a session)."""

  n_chunks: int
  chunk_episodes: int
  eval_every: int  # episodes between scheduled tests
  time_limit_s: float | None = None  # this session's training (None: no limit)
  checkpoint_every: int = 0  # chunks between checkpoints (0: only when the loop ends)
  episodes: int = 0  # real episodes: the run ends once this many have (0: n_chunks alone)

  def reached(self, pr: Progress) -> bool:
    """The run has trained its length: n_chunks, or `episodes` real episodes."""
    return pr.chunk >= self.n_chunks or bool(self.episodes and pr.episodes >= self.episodes)


class Outcome(NamedTuple):
  metrics: Any  # the last chunk's metrics (host numpy), None when no chunk ran
  out_of_time: bool  # the time limit ended the loop before the run's last chunk
  stopped: bool  # stop() ended the loop before the run's last chunk

  @property
  def complete(self) -> bool:
    return not (self.out_of_time or self.stopped)


class Clock:
  """Training time: this session's and the run's total (`before`: earlier sessions'), with
  the spans a caller marks `excluded()` (waiting on a background compile) left out."""

  def __init__(self, before: float = 0.0):
    self.before, self.t0 = before, time.perf_counter()

  def session(self) -> float:
    return time.perf_counter() - self.t0

  def total(self) -> float:
    return self.before + self.session()

  @contextlib.contextmanager
  def excluded(self):
    t = time.perf_counter()
    try:
      yield
    finally:
      self.t0 += time.perf_counter() - t


def due(plan: Plan, pr: Progress, chunk: int, out_of_time: bool,
        last: bool | None = None) -> tuple[bool, bool]:
  """(test after chunk `chunk`?, is it the scheduled one, which moves next_eval?).
  last: the chunk ends the run (default: it is chunk n_chunks - 1)."""
  scheduled = (chunk + 1) * plan.chunk_episodes >= pr.next_eval
  last = chunk == plan.n_chunks - 1 if last is None else last
  return scheduled or last or out_of_time, scheduled


def run(step: Callable, state, pr: Progress, plan: Plan, *, test: Callable | None,
        on_chunk: Callable, guard: Callable | None = None,
        stop: Callable[[], bool] = lambda: False, save: Callable | None = None,
        clock: Clock | None = None, member_due: Callable | None = None):
  """Trains chunk by chunk from `pr` (mutated: chunk, next_eval, wall_s) until the run's
  last chunk, the time limit or stop(). Returns (state, Outcome).

  step(state) -> (state, metrics): one compiled chunk (it may donate its input).
  guard(state, chunk): after the chunk, before anything reads it: raise (the state is
  not saved) or record what went non-finite.
  test(state, chunk) -> test returns, when due (None: no tests).
  on_chunk(chunk, metrics, test_or_None): the chunk's metrics (host numpy) and test, after
  `pr` counts the chunk.
  save(state, final): checkpoints (every plan.checkpoint_every chunks; final once at the
  end, also when no chunk ran).
  clock: the session's training clock (a caller excludes its waits from it).
  member_due(metrics, every) -> [N] bool: where members stop at their own episode counts,
  the members whose test counts after this chunk (every: the chunk is due for all that
  still train); the chunk is tested where any is.
  """
  import jax
  import numpy as np

  clock = Clock(pr.wall_s) if clock is None else clock
  limit = plan.time_limit_s
  m, out_of_time, saved_at = None, False, None
  while not plan.reached(pr) and not out_of_time and not stop():
    chunk = pr.chunk
    state, m = step(state)
    if guard is not None:
      guard(state, chunk)
    m = jax.device_get(m)
    out_of_time = limit is not None and clock.session() >= limit
    tested = None
    episodes = float(np.min(m["episodes"])) if "episodes" in m else pr.episodes
    last = plan.reached(Progress(chunk + 1, episodes=episodes))
    go, scheduled = due(plan, pr, chunk, out_of_time, last)
    if member_due is not None:
      go = bool(np.any(member_due(m, go)))
    if go and test is not None:
      tested = test(state, chunk)
    if scheduled:
      pr.next_eval = (chunk + 1) * plan.chunk_episodes + plan.eval_every
    pr.chunk, pr.wall_s, pr.episodes = chunk + 1, clock.total(), episodes
    on_chunk(chunk, m, tested)
    every = plan.checkpoint_every
    if save is not None and every and pr.chunk % every == 0 and not last:
      save(state, False)
      saved_at = pr.chunk
  if save is not None and saved_at != pr.chunk:
    save(state, True)
  left = not plan.reached(pr)
  return state, Outcome(m, out_of_time and left, left and not out_of_time)


class StopSignals:
  """SIGINT / SIGTERM set `signum` instead of killing the process, so the driver can
  finish the chunk in flight and checkpoint; a second signal ends the process at once
  with 128 + signal, the last checkpoint staying as it is.

  "At once" holds during a compiled chunk or a compile too, when the main thread is
  inside XLA and Python-level handlers cannot run until it returns: the C-level handler
  writes each signal's number to a wakeup pipe, and a watcher thread reads it.

  at_once=False (the Python API: the process is the caller's, never ended here): the
  second signal raises KeyboardInterrupt in the main thread once it is back in Python.
  """

  SIGNALS = (signal.SIGINT, signal.SIGTERM)

  def __init__(self, prog: str = "jaxnaf-train", at_once: bool = True):
    self.prog, self.signum, self.at_once = prog, None, at_once
    self.hint = ""  # appended to the second signal's line (how to resume)
    self._previous, self._wakeup = {}, None

  def __call__(self) -> bool:
    """A signal has arrived (the driver's stop())."""
    return self.signum is not None

  def __enter__(self):
    if threading.current_thread() is not threading.main_thread():  # only it sets handlers
      return self
    if not self.at_once:
      for sig in self.SIGNALS:
        self._previous[sig] = signal.signal(sig, self._handle)
      return self
    r, w = os.pipe()
    os.set_blocking(w, False)
    for sig in self.SIGNALS:
      self._previous[sig] = signal.signal(sig, self._handle)
    self._wakeup = (signal.set_wakeup_fd(w, warn_on_full_buffer=False), w)
    threading.Thread(target=self._watch, args=(r,), daemon=True).start()
    return self

  def _handle(self, signum, frame):  # runs in the main thread, once it is back in Python
    if self.signum is not None and not self.at_once:
      raise KeyboardInterrupt(f"a second {signal.Signals(signum).name}{self.hint}")
    self.signum = self.signum or signum

  def _watch(self, r):
    seen = 0
    with os.fdopen(r, "rb", buffering=0) as pipe:
      while byte := pipe.read(1):
        if byte[0] not in self.SIGNALS:
          continue
        seen += 1
        self.signum = self.signum or byte[0]
        if seen == 2:
          print(f"{self.prog}: stopped at once by a second {signal.Signals(byte[0]).name}"
                f"{self.hint}", file=runtime.stderr(), flush=True)
          os._exit(128 + byte[0])

  def __exit__(self, *exc):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)
    if self._wakeup is not None:
      old, w = self._wakeup
      signal.set_wakeup_fd(old)
      os.close(w)  # the watcher reads EOF and ends


def in_run_dir(prog: str, run_dir: str, body, at_once: bool = True) -> int:
  """body(stop) -> exit code, owning `run_dir` (`rundir.claim`) with SIGINT / SIGTERM
  deferred to the next chunk boundary (`StopSignals`, `at_once` as there); bad input (a
  ValueError) leaves no empty run directory behind."""
  with StopSignals(prog, at_once) as stop, rundir.claim(run_dir) as claim:
    stop.hint = "; no checkpoint was written"
    try:
      return body(stop)
    except ValueError:
      claim.release_if_empty()
      raise
