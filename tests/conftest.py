"""Shared helpers: a physics-free fake task, learner construction, the one-step probe.

Rank promotion is set to "raise" at import: neither the tests nor the package broadcast
implicitly (networks.py shapes its per-feature vectors explicitly). Brax does, so the
files that step its environments allow it for their module (`_allow_brax_broadcasting`).
"""

from __future__ import annotations

import functools
import os
import types

# The suite compiles far more than it runs, so it asks XLA for code that compiles fast
# and runs slower: the classic CPU fusion emitters (about twice as fast to compile as the
# default, newer ones) and LLVM at -O0 (halves what is left: humanoid's rollout 15 -> 8 s;
# test_trainer.py + test_model_based.py 301 -> 197 s, side by side on one core each).
# Set before JAX starts its CPU client, and inherited by every command a test starts.
# What a test checks does not depend on them; test_compile_cache.py's cold/cached pair
# runs without them, so the programs users run are still trained and compared end to end.
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
if TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
# The exception: a program that runs far longer than it compiles (thousands of updates in
# one scan) asks for optimised code for itself, `jax.jit(..., compiler_options=RUN_HEAVY)`
# (test_naf.py's probe alone: 60 -> 21 s).
RUN_HEAVY = {"xla_backend_optimization_level": 3, "xla_cpu_use_fusion_emitters": True}

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

from jaxnaf import config as jcfg  # noqa: E402
from jaxnaf import variants  # noqa: E402
from jaxnaf.algos.learner import Learner  # noqa: E402
from jaxnaf.algos.replay import Transition  # noqa: E402


@pytest.hookimpl(trylast=True)  # after pytest's tmp_path plugin has configured
def pytest_configure(config):
  """One persistent compilation cache for the whole run, shared by the xdist workers and by
  every command a test starts as a subprocess (through JAXNAF_COMPILE_CACHE): a program
  that several tests build (the same task, config and shapes) compiles once per run. It
  lives in this run's pytest temporary directory (the parent of a worker's basetemp), so
  every run starts with an empty cache and pytest's rotation of old runs removes it."""
  from jaxnaf.infra import compile_cache

  base = config.option.basetemp
  if os.environ.get("PYTEST_XDIST_WORKER") and base:
    root = os.path.dirname(os.path.abspath(base))  # the controller's basetemp
  else:
    root = str(config._tmp_path_factory.getbasetemp())
  path = os.path.join(root, "xla-cache")
  os.environ[compile_cache.ENV] = path
  compile_cache.enable(path=path)
  os.environ["JAXNAF_TEST_SHARED"] = os.path.join(root, "shared")  # tests/rollouts.py


# Seconds per file in a full run (cold cache, both workers busy; pytest --junitxml's
# testcase times summed per file), heaviest first. xdist's loadfile hands out whole files
# in collection order (pyproject turns off its reordering by test count), so the long
# files start first and the short ones fill in at the end: longest-first scheduling, which
# keeps one worker from starting a long file while the other runs out of work.
# test_envs.py (255 s in that run) is ranked after test_sweep.py so that it starts once
# test_suite.py is done: it checks the suite tasks' rollouts too (tests/rollouts.py),
# which test_suite.py has computed by then, instead of one worker waiting on the other's.
# A file missing here runs after these, in collection order.
FILE_SECONDS = {
    "test_suite.py": 294, "test_model_based.py": 230, "test_sweep.py": 159,
    "test_envs.py": 150, "test_sweep_resume.py": 100, "test_reliability.py": 103,
    "test_eval.py": 95, "test_compile_cache.py": 91, "test_trainer.py": 138,
    "test_checkpoint.py": 57, "test_naf.py": 56, "test_cli.py": 90, "test_dynamics.py": 20,
    "test_ddpg.py": 34, "test_ilqg.py": 9, "test_exploration.py": 6, "test_replay.py": 4,
    "test_driver.py": 7, "test_report.py": 5, "test_gmm.py": 15, "test_bench.py": 17,
    "test_frontdoor.py": 90, "test_fixtures_resume.py": 55, "test_layers.py": 1,
    "test_adam_moments.py": 90, "test_episodes.py": 80, "test_update_gate.py": 180,
}


def pytest_collection_modifyitems(items):
  """Files heaviest first (FILE_SECONDS); a stable sort keeps each file's tests together
  and in their order."""
  items.sort(key=lambda item: -FILE_SECONDS.get(item.path.name, 0))


def fingerprint(tree) -> list[float]:
  """sum |v| of each leaf of `tree`, in float64: a short signature of its values, for
  pinning a run's results (tests that guard behaviour across a refactor)."""
  return [float(np.sum(np.abs(np.asarray(leaf, np.float64)))) for leaf in jax.tree.leaves(tree)]


def assert_pinned(got: list[float], pinned: list[float], what: str,
                  loose: dict[int, float] | None = None):
  """`got` equals the pinned signature to 1e-3 (relative): another XLA build or CPU rounds
  a few ulps apart; a moved PRNG split or reordered update changes the first digits.
  `loose` {index: rtol} for values that amplify rounding (a covariance of near-equal
  moments), which differ by more between CPUs (AVX2 vs AVX-512 dot orders)."""
  assert len(got) == len(pinned), f"{what}: {len(got)} values, pinned {len(pinned)}; got {got}"
  rtol = np.full(len(got), 1e-3)
  for i, r in (loose or {}).items():
    rtol[i] = r
  bad = ~np.isclose(got, pinned, rtol=rtol, atol=1e-6)
  assert not bad.any(), (f"{what}: results moved at {np.flatnonzero(bad).tolist()}; "
                         f"got {got}")


def load_experiment(name: str, folder: str = "experiments"):
  """FOLDER/NAME.py (experiments/, benchmarks/) as a module (the scripts are not a package)."""
  import importlib.util

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  spec = importlib.util.spec_from_file_location(name, os.path.join(root, folder, f"{name}.py"))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


def make_task(obs_size: int = 3, action_size: int = 2, low=None, high=None):
  """A fake task with just what the learners' `make(cfg, task)` read."""
  low = np.full(action_size, -1.0, np.float32) if low is None else np.asarray(low, np.float32)
  high = np.full(action_size, 1.0, np.float32) if high is None else np.asarray(high, np.float32)
  assert low.shape == high.shape == (action_size,)
  return types.SimpleNamespace(obs_size=obs_size, action_size=action_size,
                               action_low=low, action_high=high)


# Asymmetric bounds, so mu's squashing to [low, high] is exercised beyond [-1, 1].
LOW = np.array([-1.0, -2.0], np.float32)
HIGH = np.array([1.0, 0.5], np.float32)


def make_config(**kw) -> jcfg.TrainConfig:
  kw.setdefault("hidden", (32, 32))
  kw.setdefault("buffer_capacity", 1024)
  return jcfg.TrainConfig(**kw).validate()


def make_learner(task, **cfg_kw) -> tuple[jcfg.TrainConfig, Learner]:
  cfg = make_config(**cfg_kw)
  return cfg, variants.learner_module(cfg.algo).make(cfg, task)


def hparams(**kw) -> jcfg.HParams:
  return jcfg.HParams(**kw).validate().as_arrays()


def random_batch(key, task, batch_size: int, terminal: float = 0.0) -> Transition:
  kx, ku, kr, kn = jax.random.split(key, 4)
  du, dx = task.action_size, task.obs_size
  return Transition(
      x=jax.random.uniform(kx, (batch_size, dx), minval=-1.0, maxval=1.0),
      u=jax.random.uniform(ku, (batch_size, du), minval=jnp.asarray(task.action_low),
                           maxval=jnp.asarray(task.action_high)),
      r=jax.random.normal(kr, (batch_size,)),
      x_next=jax.random.uniform(kn, (batch_size, dx), minval=-1.0, maxval=1.0),
      terminal=jnp.full((batch_size,), terminal, jnp.float32),
      t=jnp.zeros((batch_size,), jnp.int32),
  )


def tree_equal(a, b) -> bool:
  """Bitwise equality of two pytrees of arrays (same structure)."""
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  assert jax.tree.structure(a) == jax.tree.structure(b)
  return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
             for x, y in zip(la, lb))


# --- the one-step probe: r = b(x) - (u - a(x))^T M (u - a(x)), terminal -------------


class Probe(types.SimpleNamespace):
  """Known optimum a(x), value b(x), curvature M of a one-step (bandit) task.

  Q*(x, u) = r(x, u) exactly (terminal, so y = r), hence for NAF: mu = a, V = b, P = 2M.
  """

  def a(self, x):
    center, half = (self.high + self.low) / 2, (self.high - self.low) / 2
    return center[None, :] + half[None, :] * 0.6 * jnp.tanh(x @ self.W)

  def b(self, x):
    return jnp.sin(2.0 * x[:, 0]) + 0.5 * x[:, 1] * x[:, 2]

  def reward(self, x, u):
    d = u - self.a(x)
    return self.b(x) - jnp.einsum("bi,ij,bj->b", d, self.M, d)

  def dataset(self, key, n: int) -> Transition:
    kx, ku = jax.random.split(key)
    x = jax.random.uniform(kx, (n, self.dx), minval=-1.0, maxval=1.0)
    u = jax.random.uniform(ku, (n, self.du), minval=self.low[None, :],
                           maxval=self.high[None, :])
    return Transition(x=x, u=u, r=self.reward(x, u), x_next=x,
                      terminal=jnp.ones((n,), jnp.float32), t=jnp.zeros((n,), jnp.int32))

  def heldout(self, key, n: int = 1024):
    return jax.random.uniform(key, (n, self.dx), minval=-1.0, maxval=1.0)


def make_probe(seed: int = 0, dx: int = 3) -> Probe:
  k_w, k_m = jax.random.split(jax.random.key(seed))
  du = LOW.shape[0]
  W = jax.random.normal(k_w, (dx, du)) / np.sqrt(dx)
  A = jax.random.normal(k_m, (du, du))
  M = 0.5 * (A @ A.T) / du + 0.5 * jnp.eye(du)  # symmetric, eigenvalues >= 0.5
  return Probe(dx=dx, du=du, low=jnp.asarray(LOW), high=jnp.asarray(HIGH), W=W, M=M)


def train_on_dataset(learner, state, data: Transition, hp, key, n_updates: int,
                     batch_size: int):
  """n_updates learner.update calls on uniform minibatches of `data`, one jitted scan.

  Returns (state, metrics stacked over the updates).
  """
  n = data.r.shape[0]

  @functools.partial(jax.jit, compiler_options=RUN_HEAVY if n_updates >= 1000 else None)
  def run(state, key):
    def one(s, k):
      idx = jax.random.randint(k, (batch_size,), 0, n)
      return learner.update(s, jax.tree.map(lambda a: a[idx], data), hp)
    return jax.lax.scan(one, state, jax.random.split(key, n_updates))

  return run(state, key)


def bn_skip_case(algo: str, dx: int = 3, du: int = 2):
  """A batch-norm learner after a few updates (stats != target_stats), then a NaN batch.

  Returns (state before, state after the NaN update, its metrics).
  """
  task = make_task(dx, du, LOW, HIGH)
  _, learner = make_learner(task, algo=algo, batch_size=32, batch_norm=True)
  update = jax.jit(learner.update)
  s = jax.jit(learner.init)(jax.random.key(0))
  batch = random_batch(jax.random.key(1), task, 32)
  batch = batch._replace(x=3.0 * batch.x + 1.0)
  hp = hparams(tau=0.1)
  for _ in range(3):
    s, _ = update(s, batch, hp)
  assert not tree_equal(s.stats, s.target_stats)
  s1, m1 = update(s, batch._replace(r=batch.r.at[0].set(jnp.nan)), hp)
  return s, s1, m1


def assert_skipped(s, s1, m1):
  """The update from s to s1 was skipped: counted, and every state leaf unchanged."""
  assert float(m1["skipped"]) == 1.0
  assert int(s1.nonfinite) == int(s.nonfinite) + 1 and int(s1.updates) == int(s.updates)
  for name in ("params", "stats", "target_params", "target_stats", "opt_state"):
    assert tree_equal(getattr(s1, name), getattr(s, name)), name
