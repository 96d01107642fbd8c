"""The Python API (jaxnaf.api, docs/api.md): the docs' notebook session runs as written and
trains what jaxnaf-train trains, leaving the caller's process as it was; a user env
defined outside the package (tests/user_env.py) trains through train() and through
`jaxnaf-train --env user_env:make`; a factory that cannot be used is one line."""

import json
import os
import re
import subprocess
import sys

import jax
import pytest
from tiny import TINY

import user_env

import jaxnaf
from jaxnaf import envs
from jaxnaf.config import TrainConfig

HERE = os.path.dirname(os.path.abspath(__file__))
DOC = os.path.join(HERE, "..", "docs", "api.md")
# The docs' TINY, as jaxnaf-train options (tests/tiny.py's configuration: one program).
SAME = dict(horizon=20, hidden=(16, 16), buffer_capacity=1000, batch_size=8,
            updates_per_step=1, eval_every=3, eval_episodes=2)


@pytest.fixture(autouse=True)
def _allow_broadcasting():
  """The docs' env and brax-style code broadcast as users write it (conftest raises)."""
  before = jax.config.jax_numpy_rank_promotion
  jax.config.update("jax_numpy_rank_promotion", "allow")
  yield
  jax.config.update("jax_numpy_rank_promotion", before)


def _train_cmd(*args, env=None, timeout=600):
  return subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *args], capture_output=True,
                        text=True, timeout=timeout, env=env)


def _blocks(path: str) -> list[str]:
  with open(path) as f:
    return re.findall(r"```python\n(.*?)```", f.read(), flags=re.S)


def test_tiny_matches_the_docs_configuration():
  """The docs' TINY is tests/tiny.py's: the comparison below runs the suite's program."""
  argv = [a for a in TINY if a != "--quiet"]
  flags = dict(zip(argv[::2], argv[1::2]))
  assert flags.pop("--env") == "lqr"
  assert {k[2:].replace("-", "_"): v for k, v in flags.items()} == {
      k: ",".join(map(str, v)) if isinstance(v, tuple) else str(v) for k, v in SAME.items()}


def test_docs_session_runs_and_trains_what_jaxnaf_train_trains(tmp_path, monkeypatch):
  """Every python block of docs/api.md, in order, in one namespace (a notebook); its run
  has jaxnaf-train's test returns for the same seed, bit for bit; the caller's CPU
  affinity, XLA_FLAGS and matplotlib backend are as before (jaxnaf-train pins itself to
  one core)."""
  monkeypatch.chdir(tmp_path)
  import matplotlib

  backend = lambda: dict.__getitem__(matplotlib.rcParams, "backend")  # noqa: E731 unresolved
  affinity, flags, plots = os.sched_getaffinity(0), os.environ.get("XLA_FLAGS"), backend()
  ns: dict = {}
  blocks = _blocks(DOC)
  assert len(blocks) >= 4
  for code in blocks:
    exec(compile(code, DOC, "exec"), ns)
  assert os.sched_getaffinity(0) == affinity
  assert os.environ.get("XLA_FLAGS") == flags
  assert backend() == plots  # curve.png is drawn without choosing a matplotlib backend
  run = ns["run"]
  assert ns["line"].status == "complete" and ns["line"].config.env == "line"

  p = _train_cmd(*TINY, "--episodes", "6", "--seed", "0", "--run-dir", str(tmp_path / "cli"))
  assert p.returncode == 0, p.stderr[-3000:]
  summary = json.loads((tmp_path / "cli" / "summary.json").read_text())
  cli_run = jaxnaf.load(str(tmp_path / "cli"))
  assert run.evals == cli_run.evals and len(run.evals) == 3
  assert run.summary["best_test_return"] == summary["best_test_return"]
  def rows(r):  # metrics.csv without the timings; NaN (no value) as None
    return [{k: None if v != v else v for k, v in m.items()
             if k not in ("wall_s", "env_steps_per_s")} for m in r.metrics]

  assert rows(run) == rows(cli_run)
  # The policy the Run gives is the one the tests ran: its returns are jaxnaf-eval's.
  ours = jaxnaf.evaluate(run, episodes=3, seed=5)
  from jaxnaf.cli import eval as eval_cli

  assert eval_cli.main([str(tmp_path / "cli"), "--episodes", "3", "--seed", "5",
                        "--threads", "auto"]) == 0
  theirs = json.loads((tmp_path / "cli" / "eval.json").read_text())
  assert ours["returns"] == theirs["returns"]
  assert jaxnaf.evaluate(run, last_test=True)["mean_return"] == pytest.approx(
      run.evals[-1][2], rel=1e-6)


def test_user_env_trains_through_train_and_the_command_line(tmp_path):
  """tests/user_env.py, outside the package: `train("user_env:make")` in process and
  `jaxnaf-train --env user_env:make` in a fresh one train the same run."""
  opts = dict(SAME, horizon=0)  # the factory's T (20)
  run = jaxnaf.train("user_env:make", episodes=3, seed=1, run_dir=str(tmp_path / "api"),
                     quiet=True, **opts)
  assert run.status == "complete" and run.task.horizon == 20 and run.task.obs_size == 2
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(
      [HERE] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
  argv = [a for a in TINY if a not in ("lqr", "--env")]
  argv[argv.index("--horizon") + 1] = "0"
  p = _train_cmd("--env", "user_env:make", *argv, "--episodes", "3", "--seed", "1",
                 "--run-dir", str(tmp_path / "cli"), env=env)
  assert p.returncode == 0, p.stderr[-3000:]
  assert "user_env:make (jax, T=20, obs 2, act 1) naf" in p.stdout
  assert jaxnaf.load(str(tmp_path / "cli")).evals == run.evals


def test_progress_fn_sees_every_chunk_row(tmp_path):
  seen = []
  run = jaxnaf.train("lqr", episodes=4, seed=2, run_dir=str(tmp_path / "r"), quiet=True,
                     progress_fn=lambda steps, m: seen.append((steps, m)), **SAME)
  assert [s for s, _ in seen] == [20, 40, 60, 80]
  assert [m["env_steps"] for _, m in seen] == [r["env_steps"] for r in run.metrics]
  tested = [(m["episodes"], m["env_steps"], m["test_return"]) for _, m in seen
            if "test_return" in m]
  assert tested == run.evals

  # Ctrl-C (SIGINT) in a notebook: the run stops at the chunk's end, checkpointed, and
  # KeyboardInterrupt says how to go on; the caller's handler is back; resumed, the run
  # ends as the uninterrupted one did.
  import signal

  handler = signal.getsignal(signal.SIGINT)
  part = str(tmp_path / "part")

  def interrupt(steps, m):
    if steps == 40:
      os.kill(os.getpid(), signal.SIGINT)

  with pytest.raises(KeyboardInterrupt, match="continues it"):
    jaxnaf.train("lqr", episodes=4, seed=2, run_dir=part, quiet=True, progress_fn=interrupt,
                 **SAME)
  assert signal.getsignal(signal.SIGINT) is handler
  stopped = jaxnaf.load(part)
  assert stopped.status == "stopped" and stopped.checkpoint == 2
  done = jaxnaf.train(resume=part, quiet=True)
  assert done.status == "complete" and done.evals == run.evals
  assert [m["loss"] for m in done.metrics] == [m["loss"] for m in run.metrics]


@pytest.mark.parametrize("env,needle", [
    ("no_such_module_xyz:make", "env: 'no_such_module_xyz:make': cannot import module "
     "'no_such_module_xyz' (ModuleNotFoundError"),
    ("user_env:nope", "env: 'user_env:nope': module 'user_env' has no attribute 'nope'"),
    ("user_env:NOT_CALLABLE", "env: 'user_env:NOT_CALLABLE' is not callable (int)"),
    ("user_env:needs_argument", "env: the factory 'user_env:needs_argument' must be "
     "callable with no arguments"),
    ("user_env:make_bare", "env: 'user_env:make_bare' returns a Brax env, which has no "
     "episode length: give --horizon T"),
    ("user_env:returns_number", "env: 'user_env:returns_number' returned a int, neither a "
     "jaxnaf.envs.Task nor a Brax env"),
])
def test_a_factory_that_cannot_be_used_is_one_line(env, needle):
  with pytest.raises(ValueError) as e:
    TrainConfig(env=env).validate()
  assert str(e.value).startswith(needle) and "\n" not in str(e.value)


def test_the_command_line_says_it_in_one_line():
  p = _train_cmd("--env", "user_env_nowhere:make", "--quiet", timeout=300)
  assert p.returncode == 2, p.stderr
  lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
  assert len(lines) == 1 and lines[0].startswith(
      "jaxnaf-train: error: env: 'user_env_nowhere:make': cannot import module"), p.stderr


def test_what_a_task_must_provide_is_checked():
  """Algorithm 1's contract (obs [obs_size], scalar reward and done, one State type) and
  Algorithm 2's (a ModelSpec) are checked on shapes, each failure one line naming it."""
  import jax.numpy as jnp

  base = user_env.make()
  cases = {
      "obs": (lambda: envs.from_brax(_Wide(), horizon=5), "obs is [2, 1], not [obs_size]"),
      "step": (lambda: envs.from_brax(_Drifts(), horizon=5),
               "step(state, action) must return a state of reset's structure"),
      "model": (lambda: __import__("dataclasses").replace(base, model=base.model.__class__(
          state_size=3, state=base.model.state, obs=base.model.obs, reward=base.model.reward,
          terminal=base.model.terminal, simulate=base.model.simulate)),
          "ModelSpec.state and simulate must give x [state_size] = [3]"),
  }
  for name, (factory, needle) in cases.items():
    jaxnaf.register_env(f"bad_{name}", factory)
    with pytest.raises(ValueError, match=re.escape(f"env: 'bad_{name}': {needle}")):
      TrainConfig(env=f"bad_{name}").validate()
  # Model-based training asks for a ModelSpec: the bare env has none.
  with pytest.raises(ValueError, match=r"^model: env 'user_env:make_bare' has no known reward"):
    TrainConfig(env="user_env:make_bare", horizon=20, model="true").validate()
  TrainConfig(env="user_env:make", model="true").validate()
  assert jnp.shape(envs.make("user_env:make").model.simulate(jnp.zeros(2), jnp.zeros(1))) == (2,)


class _Wide(user_env.Line):
  def reset(self, key):
    s = super().reset(key)
    return s.replace(obs=s.obs[:, None])

  def step(self, state, action):
    return state


class _Drifts(user_env.Line):
  def step(self, state, action):
    return state.replace(obs=state.obs.astype("float16"))


def test_register_env_refuses_names_it_cannot_own():
  for name, needle in (("lqr", "is a built-in task"), ("a:b", "without ':'"),
                       ("", "non-empty")):
    with pytest.raises(ValueError, match=needle):
      jaxnaf.register_env(name, lambda: None)
  with pytest.raises(ValueError, match="must be callable"):
    jaxnaf.register_env("x_env", 3)
  with pytest.raises(ValueError, match=r"^env: unknown environment 'x_env_unregistered'.*"
                     r"registered again in each process"):
    TrainConfig(env="x_env_unregistered").validate()


def test_bad_input_raises_the_commands_line(tmp_path):
  with pytest.raises(ValueError, match=r"^lr: must be > 0"):
    jaxnaf.train("lqr", lr=-1.0, run_dir=str(tmp_path / "r"))
  with pytest.raises(ValueError, match=r"^no_such: not an option of jaxnaf-train"):
    jaxnaf.train("lqr", no_such=1)
  with pytest.raises(ValueError, match=r"^run_dir: no run directory"):
    jaxnaf.load(str(tmp_path / "nothing"))
  with pytest.raises(ValueError, match=r"^config: evaluating PolicyParams needs"):
    jaxnaf.evaluate(jaxnaf.PolicyParams({}, {}, None))
  assert not (tmp_path / "r").exists()


def test_import_is_cheap():
  """`import jaxnaf` imports no JAX: the API loads on first use."""
  p = subprocess.run([sys.executable, "-c", "import sys, jaxnaf; "
                      "print('jax' in sys.modules, sorted(jaxnaf.__all__)[:2])"],
                     capture_output=True, text=True, timeout=120)
  assert p.returncode == 0 and p.stdout.split()[0] == "False", p.stderr


def test_sweep_is_the_call():
  """`jaxnaf.sweep` is the API call; the vmapped program is jaxnaf.training.sweep."""
  from jaxnaf import api
  from jaxnaf.training import sweep

  assert jaxnaf.sweep is api.sweep and jaxnaf.sweep is not sweep and sweep.grid is not None
  with pytest.raises(ValueError, match=r"^no_such: not an option of jaxnaf-sweep"):
    jaxnaf.sweep(no_such=1)
  assert api.sweep.__doc__ and "jaxnaf-sweep" in api.sweep.__doc__
