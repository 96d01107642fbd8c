"""Frames and videos of recorded episodes, rendered headlessly with MuJoCo's renderer.

The compiled rollout (`Trainer.record`) returns the physics positions q of every step;
here, on the host and after the rollout, each q is put into the task's MjModel
(`mj_kinematics`: positions only, no dynamics) and drawn. Brax's environments and the
suite's tasks both carry their MjModel (`Task.mj_model`). Locomotion tasks
(`Task.tracked`) get a camera that follows the root body; the others a fixed camera on the
model's centre. Targets that are bodies of the model (brax's reacher) are drawn with it.

OpenGL: MUJOCO_GL (set before mujoco is imported; jaxnaf sets `egl` when it is unset)
selects EGL (headless, Mesa on CPU), OSMesa or GLFW. Not jittable: host-side drawing.
"""

from __future__ import annotations

import errno
import os
import warnings

import numpy as np

from jaxnaf.infra import runtime

FPS_MAX = 60
TRACK_DISTANCE = 4.0  # metres from the tracked root body


class RenderError(runtime.CommandError):
  """No usable OpenGL context (the CLI's one-line error)."""

  exit_code = 2


def _no_gl(e: Exception) -> RenderError:
  why = " ".join(str(e).split())
  why = why if len(why) <= 160 else why[:157] + "..."
  return RenderError(
      f"cannot render ({type(e).__name__}: {why}); rendering needs OpenGL: "
      f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}, try MUJOCO_GL=egl (libEGL, e.g. "
      "Mesa) or MUJOCO_GL=osmesa (libOSMesa)")


_PROBE = "<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>"


def check_gl() -> None:
  """Raises RenderError (one line) unless MuJoCo can make an OpenGL context: a command
  that will render checks it before it creates or trains anything. `import mujoco`
  itself fails on a MUJOCO_GL it does not know, so it is inside the check too."""
  try:
    import mujoco

    mujoco.Renderer(mujoco.MjModel.from_xml_string(_PROBE), 8, 8).close()
  except Exception as e:  # no EGL / OSMesa / display, or a bad MUJOCO_GL
    raise _no_gl(e) from None


def _camera(task, mujoco):
  """Tracking camera for locomotion; else a fixed one square to the plane the hinges move
  in (top view for arms rotating about z, side view for x-z mechanisms)."""
  cam = mujoco.MjvCamera()
  model = task.mj_model
  if task.tracked:
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance, cam.elevation, cam.azimuth = TRACK_DISTANCE, -20.0, 90.0
    return cam
  hinges = model.jnt_axis[model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE]
  # No hinges: lqr's point mass, sliding in the x-y plane (top view).
  about_z = not len(hinges) or np.abs(hinges[:, 2]).mean() > np.abs(hinges[:, 1]).mean()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  cam.lookat[:] = model.stat.center
  cam.distance = 1.8 * float(model.stat.extent)
  cam.elevation, cam.azimuth = (-89.0, 90.0) if about_z else (-10.0, 90.0)
  return cam


def frames(task, q: np.ndarray, goal: np.ndarray | None = None, height: int = 240,
           width: int = 320, keep_slow: bool = False) -> np.ndarray:
  """q [T, nq] physics positions -> [T, height, width, 3] uint8 RGB frames.

  goal [T, 3]: where to draw the task's target (a red sphere), for tasks whose target is
  not a body of the model (`Task.target`); None: none. keep_slow: draw the shadows and
  reflections too (benchmarks/render.py measures what they cost)."""
  try:
    import mujoco
  except Exception as e:  # a MUJOCO_GL that mujoco does not know
    raise _no_gl(e) from None

  model = task.mj_model
  q = np.asarray(q, np.float64)
  if q.ndim != 2 or q.shape[1] != model.nq:
    raise ValueError(f"q: expected [T, {model.nq}] positions, got shape {q.shape}")
  height, width = min(height, model.vis.global_.offheight), min(width,
                                                               model.vis.global_.offwidth)
  try:
    renderer = mujoco.Renderer(model, height, width)
  except Exception as e:  # no EGL / OSMesa / display: the one thing to fix, in one line
    raise _no_gl(e) from None
  slow = () if keep_slow else (mujoco.mjtRndFlag.mjRND_SHADOW,
                                mujoco.mjtRndFlag.mjRND_REFLECTION)
  data = mujoco.MjData(model)
  cam = _camera(task, mujoco)
  # Not every MJCF lights its scene: a headlight (a rendering setting, not physics).
  model.vis.headlight.active = 1
  model.vis.headlight.ambient[:] = np.maximum(model.vis.headlight.ambient, 0.3)
  model.vis.headlight.diffuse[:] = np.maximum(model.vis.headlight.diffuse, 0.5)
  out = np.empty((len(q), height, width, 3), np.uint8)
  try:
    for t, qt in enumerate(q):
      data.qpos[:] = qt
      mujoco.mj_kinematics(model, data)
      mujoco.mj_camlight(model, data)
      renderer.update_scene(data, camera=cam)
      if goal is not None:
        _sphere(mujoco, renderer.scene, goal[t])
      for flag in slow:  # software OpenGL (Mesa on a CPU): ant 6 vs 66 ms a frame
        renderer.scene.flags[flag] = 0
      out[t] = renderer.render()
  finally:
    renderer.close()
  return out


GOAL_RADIUS = 0.02  # metres
GOAL_RGBA = (0.9, 0.15, 0.1, 0.9)


def _sphere(mujoco, scene, pos) -> None:
  """Adds a decorative (no physics) sphere at `pos` to the scene being drawn."""
  if scene.ngeom >= scene.maxgeom:
    return
  mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                      np.array([GOAL_RADIUS, 0, 0]), np.asarray(pos, np.float64),
                      np.eye(3).ravel(), np.asarray(GOAL_RGBA, np.float32))
  scene.ngeom += 1


def fps(task) -> float:
  """Real-time playback rate of one frame per env step (capped at FPS_MAX)."""
  return min(FPS_MAX, 1.0 / task.dt)


def write_video(path: str, frames_: np.ndarray, fps_: float) -> None:
  """frames [T, H, W, 3] uint8 -> an H.264 mp4 at `path` (imageio's bundled ffmpeg),
  written to a temporary name and renamed, so `path` is never a partial file."""
  import imageio.v2 as imageio

  check_path(path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = os.path.join(os.path.dirname(os.path.abspath(path)), f".{os.getpid()}-" +
                     os.path.basename(path))
  with warnings.catch_warnings():
    # ffmpeg runs as a subprocess: fork then exec, no Python in the child, so JAX's threads
    # cannot deadlock it as the warning fears.
    warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
    with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps_, codec="libx264",
                            macro_block_size=8, ffmpeg_log_level="error") as w:
      for f in frames_:
        w.append_data(f)
  os.replace(tmp, path)


def check_path(path: str, what: str = "video") -> None:
  """Raises NotADirectoryError (one line) when a directory above `path` is a file, which
  os.makedirs would report as "File exists"; and IsADirectoryError when `path` is one."""
  path = os.path.abspath(path)
  if os.path.isdir(path):
    raise IsADirectoryError(errno.EISDIR, f"{what}: cannot write to {path} (a directory)")
  parent = os.path.dirname(path)
  while parent and not os.path.exists(parent):
    parent = os.path.dirname(parent)
  if parent and not os.path.isdir(parent):
    raise NotADirectoryError(errno.ENOTDIR, f"{what}: cannot write to {path} ({parent} is "
                             f"a file, not a directory)")


def read_video(path: str) -> np.ndarray:
  """An mp4 back as [T, H, W, 3] uint8 frames (for checks)."""
  import imageio.v2 as imageio

  return np.stack(imageio.mimread(path, format="FFMPEG", memtest=False))
