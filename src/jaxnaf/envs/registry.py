"""Environments from outside the package: `register_env(name, factory)`, and
`package.module:factory` names, which are imported where they are used (as gymnasium's
entry points are), so `jaxnaf-train --env my_envs:make_point` trains a user's own task.

A factory is called with no arguments (or, where it has a `backend` parameter, with the
run's --backend) and returns either

- a `jaxnaf.envs.Task` (`from_brax(env, horizon=T, ...)` builds one from a Brax env), or
- a Brax env (`brax.envs.Env`: `reset(key) -> State`, `step(State, action) -> State`,
  `action_size`), wrapped by `from_brax` with --horizon as its T (required then), no early
  termination and no model.

What Algorithm 1 needs of it (checked when the task is built, each failure one line):
`reset(key)` and `step(state, action [du])` pure and jittable, returning one State type
(the scan carries it) whose `obs` is [obs_size], `reward` and `done` scalars; actions in
[-1, 1]^du unless the Task says otherwise (`action_low`, `action_high`). Algorithm 2
(--model fitted|true|nn, iLQG) also needs `Task.model`, a `ModelSpec` (envs/models.py;
`models.pipeline_spec` builds one for an MJX/Brax pipeline env).

A name registered here lives in this process only: a run directory records the name, so a
later process (jaxnaf-eval, --resume) registers it again, or names the env as
`package.module:factory`, which resolves anywhere the module is importable.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from collections.abc import Callable

_REGISTERED: dict[str, Callable | str] = {}
_BUILT: dict[tuple, object] = {}  # (name, backend, horizon) -> Task


def register_env(name: str, factory: Callable | str) -> None:
  """Makes `name` a task every run option accepts (`env=name`, `--env name` in this
  process). factory: a callable (see the module docstring) or its 'package.module:attr'
  path. Registering a name again replaces its factory."""
  from jaxnaf import envs

  if not isinstance(name, str) or not name or ":" in name or "," in name:
    raise ValueError(f"env: a registered name is a non-empty string without ':' or ',' "
                     f"(those name factories and sweep lists), got {name!r}")
  if name in envs.names():
    raise ValueError(f"env: {name!r} is a built-in task; register under another name")
  if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
    raise ValueError(f"env: the factory of {name!r} must be callable or a "
                     f"'package.module:factory' path, got {factory!r}")
  _REGISTERED[name] = factory
  for key in [k for k in _BUILT if k[0] == name]:
    del _BUILT[key]


def registered() -> list[str]:
  return sorted(_REGISTERED)


def is_user(name: str) -> bool:
  """Whether `name` is a registered env or a 'package.module:factory' path."""
  return name in _REGISTERED or ":" in name


def resolve(name: str) -> Callable:
  """The factory `name` stands for; ValueError (one line) if it cannot be found."""
  target = _REGISTERED.get(name, name)
  if callable(target):
    return target
  module, _, attr = target.partition(":")
  if not module or not attr:
    raise ValueError(f"env: {name!r}: expected 'package.module:factory'")
  try:
    mod = importlib.import_module(module)
  except ImportError as e:
    raise ValueError(f"env: {name!r}: cannot import module {module!r} ({type(e).__name__}: "
                     f"{e}; is its directory on PYTHONPATH?)") from None
  obj = mod
  for part in attr.split("."):
    if not hasattr(obj, part):
      raise ValueError(f"env: {name!r}: module {module!r} has no attribute {attr!r}")
    obj = getattr(obj, part)
  if not callable(obj):
    raise ValueError(f"env: {name!r} is not callable ({type(obj).__name__}): a factory "
                     f"returns a jaxnaf.envs.Task or a Brax env")
  return obj


def make(name: str, backend: str, horizon: int):
  """The Task of user env `name` (built once per name, backend and horizon)."""
  key = (name, backend, horizon)
  if key not in _BUILT:
    _BUILT[key] = _build(name, backend, horizon)
  return _BUILT[key]


def _build(name: str, backend: str, horizon: int):
  from jaxnaf import envs

  factory = resolve(name)
  try:
    sig = inspect.signature(factory)
  except (TypeError, ValueError):
    sig = None
  kw = {"backend": backend} if sig is not None and "backend" in sig.parameters else {}
  if sig is not None:
    try:
      sig.bind(**kw)
    except TypeError:
      raise ValueError(f"env: the factory {name!r} must be callable with no arguments (or "
                       f"backend= only); its signature is {sig}") from None
  made = factory(**kw)
  if isinstance(made, envs.Task):
    task = made
  elif all(hasattr(made, a) for a in ("reset", "step", "action_size")):
    if not horizon:
      raise ValueError(f"env: {name!r} returns a Brax env, which has no episode length: "
                       f"give --horizon T (horizon=T), or return jaxnaf.envs.from_brax(env, "
                       f"horizon=T)")
    task = envs.from_brax(made, horizon=horizon, name=name)
  else:
    raise ValueError(f"env: {name!r} returned a {type(made).__name__}, neither a "
                     f"jaxnaf.envs.Task nor a Brax env (reset(key), step(state, action), "
                     f"action_size)")
  task = dataclasses.replace(task, name=name, horizon=horizon or task.horizon)
  check(task)
  return task


def check(task) -> None:
  """ValueError (one line, naming the task) where `task` lacks what training needs: its
  reset and step traced on shapes alone (jax.eval_shape: nothing runs)."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  def bad(why):
    raise ValueError(f"env: {task.name!r}: {why}")

  if not (isinstance(task.horizon, int) and task.horizon >= 1):
    bad(f"horizon T must be a positive integer, got {task.horizon!r}")
  du = task.action_size
  if np.shape(task.action_low) != (du,) or np.shape(task.action_high) != (du,):
    bad(f"action_low and action_high must be [{du}] (action_size)")
  try:
    s0 = jax.eval_shape(task.reset, jax.random.PRNGKey(0))
  except Exception as e:  # the user's code: any error means it cannot be traced
    bad(f"reset(key) cannot be traced ({type(e).__name__}: {_line(e)})")
  missing = [f for f in ("obs", "reward", "done") if not hasattr(s0, f)]
  if missing:
    bad(f"reset(key) returned a {type(s0).__name__} without {', '.join(missing)} (a brax "
        f"State has obs, reward, done)")
  if s0.obs.shape != (task.obs_size,):
    bad(f"obs is {list(s0.obs.shape)}, not [obs_size] = [{task.obs_size}]")
  for f in ("reward", "done"):
    if getattr(s0, f).shape != ():
      bad(f"{f} must be a scalar, got shape {list(getattr(s0, f).shape)}")
  try:
    s1 = jax.eval_shape(task.step, s0, jax.ShapeDtypeStruct((du,), jnp.float32))
  except Exception as e:
    bad(f"step(state, action [{du}]) cannot be traced ({type(e).__name__}: {_line(e)})")
  shape = lambda t: jax.tree.map(lambda a: (a.shape, a.dtype), t)  # noqa: E731
  if jax.tree.structure(s0) != jax.tree.structure(s1) or shape(s0) != shape(s1):
    bad("step(state, action) must return a state of reset's structure, shapes and dtypes "
        "(the training scan carries it)")
  spec = task.model
  if spec is None:
    return
  try:
    x = jax.eval_shape(spec.state, s0)
    o = jax.eval_shape(spec.obs, x)
    u = jax.ShapeDtypeStruct((du,), jnp.float32)
    r = jax.eval_shape(spec.reward, x, u, x)
    term = jax.eval_shape(spec.terminal, x)
    x_next = jax.eval_shape(spec.simulate, x, u)
  except Exception as e:
    bad(f"its ModelSpec cannot be traced ({type(e).__name__}: {_line(e)})")
  if x.shape != (spec.state_size,) or x_next.shape != x.shape:
    bad(f"ModelSpec.state and simulate must give x [state_size] = [{spec.state_size}], got "
        f"{list(x.shape)} and {list(x_next.shape)}")
  if o.shape != (task.obs_size,):
    bad(f"ModelSpec.obs(x) is {list(o.shape)}, not [obs_size] = [{task.obs_size}]")
  if r.shape != () or term.shape != ():
    bad("ModelSpec.reward and terminal must return scalars")


def _line(e: Exception, limit: int = 160) -> str:
  text = " ".join(str(e).split())
  return text if len(text) <= limit else text[:limit - 3] + "..."
