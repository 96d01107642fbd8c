"""`jaxnaf-train --video-every K`: one test episode of every K-th test as an mp4 in
RUN_DIR/videos/episode-NNNNNN.mp4 (NNNNNN: training episodes done at that test).

Off the training step's critical path: the recording program (`Trainer.record`, one
episode) is compiled on a background thread while training starts, like the test
episodes; at a test the main thread runs it (one episode, the cost of a test episode)
and hands the positions to a thread on the spare core (`runtime.Background`) that
renders and encodes them while the next chunks train. A video that cannot be made
(no OpenGL) is one warning line, and no more videos are tried; training goes on.
"""

from __future__ import annotations

import os
import time

from jaxnaf.infra import runtime

SUBDIR = "videos"


class Recorder:
  def __init__(self, tr, shapes, run_dir: str, every: int, say=print):
    """shapes: the TrainState's ShapeDtypeStructs (the state itself is donated)."""
    import jax

    self.task, self.every, self.say = tr.task, every, say
    self.dir = os.path.join(run_dir, SUBDIR)
    self.jobs: list[tuple[str, runtime.Background]] = []
    self.seconds: list[float] = []
    self.failed = False
    key = jax.ShapeDtypeStruct((2,), jax.numpy.uint32)
    self._compiled = runtime.Background(
        lambda: jax.jit(tr.record, static_argnums=2).lower(shapes, key, 1).compile())

  def after_test(self, tests: int, state, key, episodes: float) -> None:
    """Called after the `tests`-th test (1-based) on `state`: records one episode of
    `key` if this test is one of every K-th, then renders it in the background."""
    self._reap(wait=False)
    if self.failed or (tests - 1) % self.every:
      return
    import jax

    rec = jax.device_get(self._compiled.result()(state, key))
    length = int(rec["running"][0].sum())
    q = rec["q"][0, :length]
    goal = rec["goal"][0, :length] if self.task.target is not None else None
    path = os.path.join(self.dir, f"episode-{int(episodes):06d}.mp4")
    self.jobs.append((path, runtime.Background(lambda: self._write(path, q, goal))))

  def _write(self, path: str, q, goal) -> None:
    from jaxnaf.infra import render

    t0 = time.perf_counter()
    render.write_video(path, render.frames(self.task, q, goal), render.fps(self.task))
    self.seconds.append(time.perf_counter() - t0)

  def _reap(self, wait: bool) -> None:
    """Collects the finished videos (all, if wait); one warning line for the first that
    failed, after which no more are tried."""
    left = []
    for path, job in self.jobs:
      if not (wait or job.done()):
        left.append((path, job))
        continue
      try:
        job.result()
      except Exception as e:  # rendering only: the run's results are unaffected
        if not self.failed:
          self.say(f"warning: no video {path}: {' '.join(str(e).split())}; no more videos")
        self.failed = True
    self.jobs = left

  def finish(self) -> None:
    """Waits for the videos in flight and says what they cost."""
    self._reap(wait=True)
    if self.seconds:
      self.say(f"videos: {len(self.seconds)} in {self.dir}, "
               f"{sum(self.seconds) / len(self.seconds):.1f} s each to render and encode "
               f"(on the spare core)")
