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

_API = ("train", "sweep", "evaluate", "load", "register_env", "make_policy", "sweep_results",
        "Run", "PolicyParams", "SweepResult")

__all__ = sorted(_API)


def __getattr__(name: str):
  if name in _API:
    from jaxnaf import api

    return getattr(api, name)
  raise AttributeError(f"module 'jaxnaf' has no attribute {name!r}")


def __dir__():
  return sorted(set(globals()) | set(__all__))
