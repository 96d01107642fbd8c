"""Rendering benchmark: what one video of `jaxnaf-train --video-every` / `jaxnaf-eval
--video` costs on this machine (software OpenGL: EGL through Mesa on a CPU).

For each task: T frames of an episode of random actions (the positions a recorded test
episode gives), drawn at 320x240 (`render.frames`), then H.264-encoded (`render.
write_video`), each timed on its own; once with the default scene (no shadows or
reflections) and once with them, the flags `render.SLOW_FLAGS` turns off.

    python benchmarks/render.py --out benchmarks/results/cpu_render.json   # ~3 min

Pinned to one core, as the video thread of a training run is (the spare core).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--envs", default="ant,inverted_pendulum,reacher3")
  p.add_argument("--steps", type=int, default=1000, help="frames per episode")
  p.add_argument("--out", default="")
  args = p.parse_args(argv)
  os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})

  import jax

  from jaxnaf import envs
  from jaxnaf.infra.machine import machine, write_report
  from jaxnaf.infra import render

  rows = []
  for name in args.envs.split(","):
    task = envs.make(name)
    key = jax.random.PRNGKey(0)

    @jax.jit
    def episode(key, task=task):
      def f(s, k):
        u = jax.random.uniform(k, (task.action_size,), minval=task.action_low,
                               maxval=task.action_high)
        s = task.step(s, u)
        return s, s.pipeline_state.q
      with jax.numpy_rank_promotion("allow"):
        return jax.lax.scan(f, task.reset(key), jax.random.split(key, args.steps))[1]

    with jax.numpy_rank_promotion("allow"):
      q = np.asarray(episode(key))
    row = {"env": name, "frames": args.steps, "size": [320, 240]}
    for label, slow in (("default", False), ("with_shadows_and_reflections", True)):
      t0 = time.perf_counter()
      frames = render.frames(task, q, keep_slow=slow)
      row[f"render_s_{label}"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
      t0 = time.perf_counter()
      render.write_video(os.path.join(d, "v.mp4"), frames, render.fps(task))
      row["encode_s"] = time.perf_counter() - t0
    row["ms_per_frame"] = 1e3 * row["render_s_default"] / args.steps
    row["video_s"] = row["render_s_default"] + row["encode_s"]
    rows.append(row)
    print(f"{name}: {args.steps} frames: render {row['render_s_default']:.1f} s "
          f"({row['ms_per_frame']:.0f} ms a frame; with shadows and reflections "
          f"{row['render_s_with_shadows_and_reflections']:.1f} s), encode "
          f"{row['encode_s']:.1f} s", flush=True)
  write_report(args.out, {"machine": machine(), "command": "python benchmarks/render.py "
                          + " ".join(argv if argv is not None else sys.argv[1:]),
                          "results": rows})
  return 0


if __name__ == "__main__":
  sys.exit(main())
