"""Tasks: one interface over the environments the trainer runs on.

A `Task` gives pure `reset(key) -> State` and `step(State, u) -> State` (brax's `State`:
`obs`, `reward`, `done`, physics in `pipeline_state`), the observation and action sizes,
the action bounds with `to_env` (normalised actions -> the actuator range), and the
horizon T of one episode. Tasks that support model-based training also carry a
`ModelSpec` (`envs/models.py`): the state vector x, the observation and the reward as
functions of it, and the simulator restarted from x.

Two families: Brax's environments (`brax_envs.py`) and the paper's task suite written for
MJX (`suite/`: cart-pole swing-up, 3-link reachers, peg insertion, swimmer, puck hitting,
a planar gripper, fixed or on a mobile base); and `lqr` (`lqr.py`), a linear-quadratic
point mass in pure JAX whose optimum is known. A user's own environments come in through
`registry.py`: `register_env(name, factory)`, or a `package.module:factory` name;
`from_brax` makes a Task of a Brax env.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _default_gl() -> None:
  """mujoco picks its OpenGL backend at import: unless MUJOCO_GL says otherwise, headless
  EGL, or OSMesa where only it is installed, so that rendering (jaxnaf.infra.render) needs no
  display; with neither, rendering fails with one line naming both. Set before anything
  imports mujoco (lqr's render model, MJX, brax)."""
  import os

  if "MUJOCO_GL" not in os.environ:  # EGL, else OSMesa (both headless)
    import ctypes.util

    have = lambda lib: ctypes.util.find_library(lib) is not None  # noqa: E731
    os.environ["MUJOCO_GL"] = "osmesa" if not have("EGL") and have("OSMesa") else "egl"


@functools.cache
def _import_mjx_quietly() -> None:
  """Imports mujoco.mjx (which brax imports) without its 'Failed to import warp' lines:
  it prints them to stdout whenever the optional GPU package `warp` is absent, as on
  every CPU install, into every command's output. Any other line it prints goes through.
  Called before a physics task is built, not at import: lqr (pure JAX) starts without
  MJX and brax (~2 s of every `jaxnaf-train --env lqr`)."""
  import contextlib
  import io

  buf = io.StringIO()
  with contextlib.redirect_stdout(buf):
    import mujoco.mjx  # noqa: F401
  for line in buf.getvalue().splitlines():
    if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
      print(line)
  # Brax warns at every model load that it is "not actively being maintained": a note for
  # its own users, not a problem of any run here.
  warnings.filterwarnings("ignore", message="Brax System, piplines and environments",
                          category=UserWarning)


_default_gl()

from jaxnaf.envs import lqr, registry  # noqa: E402
from jaxnaf.envs.brax_envs import BRAX_TASKS, UNIT_ACTION, make_brax  # noqa: E402
from jaxnaf.envs.models import ModelSpec, make_spec  # noqa: E402

# Tasks whose body travels: rendered with a camera that follows the root body.
TRACKED = frozenset({"ant", "halfcheetah", "hopper", "walker2d", "humanoid", "swimmer",
                     "swimmer6"})


def names() -> list[str]:
  from jaxnaf.envs.suite import TASKS

  return sorted([*BRAX_TASKS, *TASKS, lqr.NAME])


def backends(name: str) -> tuple[str, ...]:
  """The physics backends task `name` runs on (the suite's tasks: MJX only; lqr: none,
  pure JAX, listed as "jax")."""
  from jaxnaf.envs.suite import TASKS

  if name == lqr.NAME:
    return (lqr.BACKEND,)
  return ("mjx",) if name in TASKS else BRAX_TASKS[name][1]


def terminates(name: str, backend: str = "mjx", horizon: int = 0) -> bool:
  """Whether task `name` can end an episode before T (`Task.terminates`, without building
  a built-in task; the suite's tasks never do)."""
  if registry.is_user(name):
    return make(name, backend, horizon).terminates
  return name in BRAX_TASKS and BRAX_TASKS[name][3]


def check(name: str, backend: str = "mjx", horizon: int = 0) -> None:
  """ValueError (one line) unless `name` is a task: a built-in one, or a user env whose
  factory resolves and builds a Task that provides what training needs (registry.py)."""
  if registry.is_user(name):
    make(name, backend, horizon)
  elif name not in names():
    extra = (f"; registered in this process: {', '.join(registry.registered())}"
             if registry.registered() else "")
    raise ValueError(f"env: unknown environment {name!r}; valid: {', '.join(names())}"
                     f"{extra}; or a factory as package.module:factory (an env registered "
                     f"with jaxnaf.register_env is registered again in each process)")


def has_model(name: str, backend: str = "mjx", horizon: int = 0) -> bool:
  """Whether task `name` supports model-based training (a `ModelSpec`)."""
  if registry.is_user(name):
    return make(name, backend, horizon).model is not None
  return name in model_names()


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
  name: str
  backend: str
  horizon: int  # T: steps per episode (an episode also ends early where `terminates`)
  obs_size: int
  action_size: int
  action_low: np.ndarray  # [du]
  action_high: np.ndarray  # [du]
  terminates: bool  # whether `done` can end an episode before T
  dt: float
  reset: Callable[[Any], Any]
  step: Callable[[Any, Any], Any]
  model: ModelSpec | None = None  # None: no model-based training on this task
  mj_model: Any = None  # the MuJoCo model (mujoco.MjModel): rendering (jaxnaf.infra.render)
  tracked: bool = False  # locomotion: a camera follows the root body
  target: Callable | None = None  # State -> [3]: the goal rendering draws (suite tasks)
  success: Callable | None = None  # final State -> bool: the task's success test, if any

  def to_env(self, u: jax.Array) -> jax.Array:
    """Normalised u in [-1, 1] -> the actuator range [low, high]: [..., du].

    Policy, noise, replay and P(x) all live in normalised units, so the noise scale and the
    curvature of A mean the same on every task (inverted_pendulum's range is [-3, 3]).
    """
    low, high = jnp.asarray(self.action_low), jnp.asarray(self.action_high)
    return low + (u + 1.0) * (high - low) / 2.0


def model_names() -> list[str]:
  """Tasks with a known reward function and state vector (model-based training)."""
  from jaxnaf.envs.models import SPECS
  from jaxnaf.envs.suite import TASKS

  return sorted([*SPECS, *TASKS, lqr.NAME])


def make(name: str, backend: str = "mjx", horizon: int = 0) -> Task:
  """Builds the task `name` (built-in, registered, or package.module:factory); `horizon` 0
  keeps its default T."""
  if registry.is_user(name):
    return registry.make(name, backend, horizon)
  return _make_builtin(name, backend, horizon)


@functools.cache
def _make_builtin(name: str, backend: str, horizon: int) -> Task:
  from jaxnaf.envs import suite

  if name == lqr.NAME:  # no physics engine: the default backend name means "as it is"
    if backend not in ("mjx", lqr.BACKEND):
      raise ValueError(f"backend: env {name!r} is pure JAX (no physics backend), not "
                       f"{backend!r}")
    return lqr.make(horizon)
  if name not in BRAX_TASKS and name not in suite.TASKS:
    raise ValueError(f"env: unknown environment {name!r}; valid: {', '.join(names())}")
  _import_mjx_quietly()
  # Brax's `observation_size` runs reset op by op (hundreds of small compiles, ~30 s for
  # the MJX pendulum); the shapes alone come from tracing it, once (seconds for MJX).
  if name in suite.TASKS:
    if backend != "mjx":
      raise ValueError(f"backend: env {name!r} runs on mjx, not {backend!r}")
    env = suite.make_suite(name)
    reset, step = _jitted(env)
    template = jax.eval_shape(reset, jax.random.PRNGKey(0))
    default_t, terminates, spec = env.task.horizon, False, suite.make_suite_spec(env)
  else:
    env, backend, default_t, terminates = make_brax(name, backend)
    reset, step = _jitted(env)
    template = jax.eval_shape(reset, jax.random.PRNGKey(0))
    spec = make_spec(name, env, template)
  ctrl = np.asarray(env.sys.mj_model.actuator_ctrlrange, np.float32)
  limited = np.asarray(env.sys.mj_model.actuator_ctrllimited, bool)
  # Unlimited actuators, and envs that rescale their input themselves, get [-1, 1].
  low = np.where(limited & (name not in UNIT_ACTION), ctrl[:, 0], -1.0).astype(np.float32)
  high = np.where(limited & (name not in UNIT_ACTION), ctrl[:, 1], 1.0).astype(np.float32)
  obs = template.obs
  return Task(
      name=name,
      backend=backend,
      horizon=horizon or default_t,
      obs_size=int(obs.shape[-1]),
      action_size=int(env.action_size),
      action_low=low,
      action_high=high,
      terminates=terminates,
      dt=float(env.dt),
      reset=reset,
      step=step,
      model=spec,
      mj_model=env.sys.mj_model,
      tracked=name in TRACKED,
      target=_of_state(env, "target"),
      success=_of_state(env, "success"),
  )


def from_brax(env, *, horizon: int, terminates: bool = False, model: ModelSpec | None = None,
              name: str = "custom", action_low=None, action_high=None,
              tracked: bool = False) -> Task:
  """A `Task` of a Brax env (`brax.envs.Env`: reset, step, action_size; a PipelineEnv's
  MuJoCo model, `sys.mj_model`, is kept for rendering).

  horizon: T, the steps of one episode. terminates: whether `done` ends an episode early
  (False: every episode lasts T steps and `done` is ignored). model: its `ModelSpec`, for
  Algorithm 2 (--model; `models.pipeline_spec` builds one). action_low, action_high [du]:
  the range the env's step takes (default [-1, 1], what Brax's own trainers pass)."""
  reset, step = _jitted(env)
  template = jax.eval_shape(reset, jax.random.PRNGKey(0))
  du = int(env.action_size)
  ones = np.ones(du, np.float32)
  sys_ = getattr(env, "sys", None)
  return Task(
      name=name, backend=str(getattr(env, "backend", "jax")), horizon=int(horizon),
      obs_size=int(template.obs.shape[-1]) if template.obs.ndim else 0, action_size=du,
      action_low=-ones if action_low is None else np.asarray(action_low, np.float32),
      action_high=ones if action_high is None else np.asarray(action_high, np.float32),
      terminates=bool(terminates), dt=float(getattr(env, "dt", 0.0)), reset=reset,
      step=step, model=model, mj_model=getattr(sys_, "mj_model", None), tracked=tracked)


def _jitted(env):
  """The env's reset and step, each under its own `jax.jit`, and so are its physics
  (`pipeline_init`: a forward pass from (q, qd); `pipeline_step`): JAX traces a jitted
  function once per argument shape and reuses the trace wherever it is called (the shape
  template here, the first reset, the restart after a termination, the true model's
  restart from x, under vmap, scan and cond alike), so each MJX pass is traced once per
  process instead of at every call site. XLA inlines the calls: the same program. (An env
  without a physics pipeline, a pure-JAX one, has only its reset and step jitted.)"""
  if hasattr(env, "pipeline_init"):
    env.pipeline_init = jax.jit(env.pipeline_init)
    env.pipeline_step = jax.jit(env.pipeline_step)
  reset = jax.jit(lambda key: _canonical(env.reset(key)))
  step = jax.jit(lambda state, u: _canonical(env.step(state, u)))
  return reset, step


def _of_state(env, field: str):
  """A suite TaskDef's function of x as a function of the env State (None elsewhere)."""
  fn = getattr(getattr(env, "task", None), field, None)
  return None if fn is None else (lambda state: fn(env.state_vector(state)))


def _canonical(state):
  """Every leaf a strongly typed array, so reset and step states are one carry type."""
  import jax
  import jax.numpy as jnp

  def strong(a):
    a = jnp.asarray(a)
    return jnp.asarray(a, dtype=a.dtype)

  return jax.tree.map(strong, state)
