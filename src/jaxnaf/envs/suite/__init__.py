"""The paper's task suite as MJX environments (see `base.py` for the shared env).

Each module documents its task: MJCF, state vector x, observation, reward, initial-state
distribution and horizon T.
"""

from __future__ import annotations

from jaxnaf.envs.suite import canada2d, cartpole, gripper, gripper_mobile, peg, reacher3, swimmer6
from jaxnaf.envs.suite.base import TaskDef

TASKS: dict[str, TaskDef] = {
    "canada2d": canada2d.TASK,
    "cartpole_swingup": cartpole.TASK,
    "reacher3": reacher3.TASK,
    "reacher3_single": reacher3.TASK_SINGLE,
    "gripper": gripper.TASK,
    "gripper_single": gripper.TASK_SINGLE,
    "gripper_mobile": gripper_mobile.TASK,
    "peg": peg.TASK,
    "swimmer6": swimmer6.TASK,
}


def make_suite(name: str):
  """The task as a `SuiteEnv` (imports brax and MJX: `jaxnaf.envs.make` has them quiet)."""
  from jaxnaf.envs import _import_mjx_quietly

  _import_mjx_quietly()
  from jaxnaf.envs.suite.env import SuiteEnv

  return SuiteEnv(TASKS[name])


def make_suite_spec(env):
  from jaxnaf.envs.suite.env import make_suite_spec

  return make_suite_spec(env)


__all__ = ["TASKS", "TaskDef", "make_suite", "make_suite_spec"]
