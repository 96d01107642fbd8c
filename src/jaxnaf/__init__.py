"""jaxnaf: continuous deep Q-learning with Normalized Advantage Functions (Gu et al. 2016)
and its model-based acceleration, as one compiled JAX program over MJX/Brax environments.

The Python API (`jaxnaf.api`; docs/api.md):

    train(env, **options) -> Run      the run jaxnaf-train makes (params, policy, metrics,
                                      summary, run directory)
    sweep(**options) -> SweepResult   the sweep jaxnaf-sweep makes (members' records)
    evaluate(run | run_dir | params)  test episodes, optionally a video
    load(run_dir) -> Run              a run directory's run
    register_env(name, factory)       a user's own environment

Attributes are imported on first use, so `import jaxnaf` (and every command's --help)
stays free of JAX.
"""

import sys
import types

_API = ("train", "evaluate", "load", "register_env", "make_policy", "sweep_results", "Run",
        "PolicyParams", "SweepResult")

__all__ = sorted((*_API, "sweep"))


def __getattr__(name: str):
  if name in _API:
    from jaxnaf import api

    return getattr(api, name)
  raise AttributeError(f"module 'jaxnaf' has no attribute {name!r}")


def __dir__():
  return sorted(set(globals()) | set(__all__))


class _SweepModule(types.ModuleType):
  """jaxnaf/sweep.py (the vmapped sweep program), callable as the API's `sweep`."""

  def __call__(self, *args, **kw):
    from jaxnaf import api

    return api.sweep(*args, **kw)


class _Package(types.ModuleType):
  """`jaxnaf.sweep` names both the module jaxnaf/sweep.py, which the package imports as
  `from jaxnaf import sweep`, and the API call `jaxnaf.sweep(...)`: whichever comes first,
  it is the module, made callable (`jaxnaf.api.sweep`)."""

  @property
  def sweep(self):
    if "_sweep" not in self.__dict__:  # also while jaxnaf/sweep.py is being imported
      import importlib

      self.sweep = importlib.import_module("jaxnaf.sweep")
    return self.__dict__["_sweep"]

  @sweep.setter
  def sweep(self, module):
    if isinstance(module, types.ModuleType) and type(module) is types.ModuleType:
      module.__class__ = _SweepModule
    self.__dict__["_sweep"] = module


sys.modules[__name__].__class__ = _Package
