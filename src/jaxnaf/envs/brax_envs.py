"""Adapter over Brax environments: one `Task` interface with fixed-horizon episodes.

Brax's environments run on this JAX; brax's trainers do not (they call the removed
`jax.device_put_replicated`), so only `brax.envs` is used. Patches, each tested in
`tests/test_envs.py`:
- `swimmer` has no mjx backend; its `generalized` backend calls
  `jnp.clip(a_min=...)`, a keyword this JAX removed. `brax.fluid` gets a clip that maps
  `a_min`/`a_max` to `min`/`max`, and swimmer defaults to `generalized`.

`reacher_single` is Brax's reacher with one fixed target and a fixed initial state: the
single-target setting the paper uses for its fitted time-varying linear models.
"""

from __future__ import annotations

import types

import jax.numpy as jnp


def _patch_brax_fluid():
  import brax.fluid as fluid

  if getattr(fluid.jp, "_jaxnaf_patched", False):
    return

  def clip(x, a_min=None, a_max=None, *, min=None, max=None):  # noqa: A002
    return jnp.clip(x, min=a_min if min is None else min, max=a_max if max is None else max)

  shim = types.ModuleType("jnp_with_legacy_clip")
  shim.__dict__.update({k: getattr(jnp, k) for k in dir(jnp) if not k.startswith("__")})
  shim.clip = clip
  shim._jaxnaf_patched = True
  fluid.jp = shim


# name: (brax name, backends it runs on here, default horizon T, terminates early)
BRAX_TASKS = {
    "ant": ("ant", ("mjx", "generalized", "positional", "spring"), 1000, True),
    "halfcheetah": ("halfcheetah", ("mjx", "generalized", "positional", "spring"), 1000, False),
    "hopper": ("hopper", ("mjx", "generalized", "positional", "spring"), 1000, True),
    "walker2d": ("walker2d", ("mjx", "generalized", "positional", "spring"), 1000, True),
    "humanoid": ("humanoid", ("mjx", "generalized", "positional", "spring"), 1000, True),
    "reacher": ("reacher", ("mjx", "generalized", "positional", "spring"), 50, False),
    "pusher": ("pusher", ("mjx", "generalized", "positional", "spring"), 100, False),
    "swimmer": ("swimmer", ("generalized",), 1000, False),
    "inverted_pendulum": (
        "inverted_pendulum", ("mjx", "generalized", "positional", "spring"), 1000, True),
    "inverted_double_pendulum": (
        "inverted_double_pendulum", ("mjx", "generalized", "positional", "spring"), 1000, True),
    "reacher_single": ("reacher", ("mjx", "generalized", "positional", "spring"), 50, False),
}

# Envs whose `step` maps its action from [-1, 1] onto the actuator range itself: their
# input range is [-1, 1], not the MJCF's ctrlrange (mapping twice would saturate early).
UNIT_ACTION = frozenset({"humanoid", "pusher", "inverted_pendulum"})

# reacher_single: arm straight along x at rest; target at (0.1, 0.1), 0.14 from the base
# (the arm reaches 0.21).
SINGLE_TARGET = (0.1, 0.1)


def _single_target(env):
  """Brax's reacher with a deterministic reset: q = (0, 0, target), qd = 0."""
  import jax.numpy as jp
  from brax.envs.base import State

  def reset(rng):
    q = jp.zeros(env.sys.q_size()).at[2:].set(jp.asarray(SINGLE_TARGET))
    pipeline_state = env.pipeline_init(q, jp.zeros(env.sys.qd_size()))
    zero = jp.zeros(())
    return State(pipeline_state, env._get_obs(pipeline_state), zero, zero,
                 {"reward_dist": zero, "reward_ctrl": zero})

  env.reset = reset
  return env


def make_brax(name: str, backend: str):
  """Returns (brax env, backend actually used, default T, terminates)."""
  from brax import envs as brax_envs

  brax_name, backends, horizon, terminates = BRAX_TASKS[name]
  if backend not in backends:
    if name == "swimmer":
      backend = "generalized"  # its only working backend (see module docstring)
    else:
      raise ValueError(f"backend: env {name!r} runs on {', '.join(backends)}, not {backend!r}")
  if name == "swimmer":
    _patch_brax_fluid()
  env = brax_envs.get_environment(brax_name, backend=backend)
  if name == "reacher_single":
    env = _single_target(env)
  return env, backend, horizon, terminates
