"""The registries of the variant axes: learners (--algo) and model kinds (--model).

Each is one table, name -> where its code lives, from which everything else derives:
`TrainConfig.validate` and the commands' option choices read the names (here, before jax
starts: a mistyped --algo is answered at once), the trainer and `model_based.make` import
the factory, jaxnaf-bench asks the learner for its FLOP count. The third axis,
environments, has its own registry below the config (`envs/catalog.py` for the tasks of
the package, `envs/registry.register_env` for a user's own).

- A learner is a module that defines `make(cfg, task) -> algos.learner.Learner` and, for
  jaxnaf-bench's FLOP figures and update profile, may define
  `update_matmul_flops(cfg, task) -> float` (matmul FLOPs of one update) and
  `target_value(learner, ls, x_next, cfg) -> [B]` (the forward part of its target).
- A model kind is a 'package.module:factory' path (or the callable itself) of
  `factory(cfg, task) -> model_based.Model`. "none", Algorithm 2 off, is no kind.

Adding one is one entry here (`register_learner` / `register_model` from outside the
package, in this process) beside the module that implements it.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from types import ModuleType

LEARNERS: dict[str, str | ModuleType] = {"naf": "jaxnaf.algos.naf", "ddpg": "jaxnaf.algos.ddpg"}
MODELS: dict[str, str | Callable] = {"fitted": "jaxnaf.model_based:fitted_model",
                                     "true": "jaxnaf.model_based:true_model",
                                     "nn": "jaxnaf.model_based:nn_model"}
NO_MODEL = "none"


class Names:
  """A registry's names as a live, ordered view (`lead` first): what validation and the
  option choices hold, so a name registered after import is one of them too."""

  def __init__(self, table: dict, lead: tuple[str, ...] = ()):
    self._table, self._lead = table, lead

  def __iter__(self):
    return iter(self._lead + tuple(self._table))

  def __contains__(self, name) -> bool:
    return name in self._lead or name in self._table

  def __len__(self) -> int:
    return len(self._lead) + len(self._table)

  def __repr__(self) -> str:
    return repr(tuple(self))


ALGO_NAMES = Names(LEARNERS)
MODEL_NAMES = Names(MODELS, (NO_MODEL,))


def _check_name(axis: str, name) -> None:
  if not isinstance(name, str) or not name or "," in name or name == NO_MODEL:
    raise ValueError(f"{axis}: a registered name is a non-empty string without ',' (other "
                     f"than {NO_MODEL!r}), got {name!r}")


def register_learner(name: str, module: str | ModuleType) -> None:
  """Makes `name` an --algo choice (in this process): `module` (or its dotted path)
  defines make(cfg, task) -> Learner (see the module docstring)."""
  _check_name("algo", name)
  if not isinstance(module, (str, ModuleType)):
    raise ValueError(f"algo: the learner {name!r} is a module or its dotted path, got "
                     f"{module!r}")
  LEARNERS[name] = module


def register_model(name: str, factory: str | Callable) -> None:
  """Makes `name` a --model choice (in this process): factory(cfg, task) -> Model, or its
  'package.module:factory' path."""
  _check_name("model", name)
  if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
    raise ValueError(f"model: the factory of {name!r} must be callable or a "
                     f"'package.module:factory' path, got {factory!r}")
  MODELS[name] = factory


def learner_module(name: str) -> ModuleType:
  """The module of learner `name` (KeyError for an unknown one: `validate` says so first)."""
  entry = LEARNERS[name]
  return entry if isinstance(entry, ModuleType) else importlib.import_module(entry)


def learner_hook(name: str, hook: str) -> Callable | None:
  """Learner `name`'s optional function `hook` (e.g. update_matmul_flops), or None."""
  return getattr(learner_module(name), hook, None)


def model_factory(name: str) -> Callable:
  """factory(cfg, task) -> Model of model kind `name`."""
  entry = MODELS[name]
  if callable(entry):
    return entry
  path, _, attr = entry.partition(":")
  mod = sys.modules.get(path) or importlib.import_module(path)
  return getattr(mod, attr)
