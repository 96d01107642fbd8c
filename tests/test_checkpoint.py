"""Checkpoints and resume: a run split by a save and a restore in a fresh process (or by
SIGTERM) ends bit for bit where the uninterrupted run ends; half-written checkpoints are
never picked; bad or mismatched checkpoints are one line and exit code 2; a non-finite
state stops the run naming its leaf (and, in a sweep, the member).

The subprocess runs share one persistent XLA compilation cache (a module temp dir), so
only the first of them compiles the tiny config's train_step.
"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tiny

from jaxnaf.cli import train as cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import checkpoint


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  """Brax broadcasts implicitly; conftest's rank-promotion "raise" is for our own code."""
  with jax.numpy_rank_promotion("allow"):
    yield


N = 200  # chunks of one 20-step episode: long enough for a SIGTERM to land mid-run
TINY = [*tiny.TINY, "--checkpoint-every", "50"]
WALL = ("wall_s", "env_steps_per_s")  # the only metrics that depend on the clock


@pytest.fixture(scope="module")
def env():
  """The subprocesses' environment: the run's shared compile cache (conftest) included."""
  return dict(os.environ)


def _cli(env, *args, timeout=600):
  return subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *args], capture_output=True,
                        text=True, env=env, timeout=timeout)


def _lines(text):
  return [ln for ln in text.splitlines() if ln.startswith("jaxnaf-train")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, env):
  """An uninterrupted N-chunk run (checkpoints at 100, 150 and the end, 200)."""
  run_dir = tmp_path_factory.mktemp("reference") / "run"
  p = _cli(env, *TINY, "--episodes", str(N), "--run-dir", str(run_dir))
  assert p.returncode == 0, p.stderr[-3000:]
  assert checkpoint.steps(str(run_dir)) == [100, 150, N]
  return run_dir


def _same(a: dict, b: dict) -> bool:
  """Two checkpoints' states ({path: array}) equal bit for bit."""
  return a.keys() == b.keys() and all(
      a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def _rows(run_dir, strip=WALL):
  with open(run_dir / "metrics.csv", newline="") as f:
    return [{k: v for k, v in r.items() if k not in strip} for r in csv.DictReader(f)]


# --- a run split by SIGTERM, resumed in a fresh process, ends where the reference ends ----


def test_sigterm_then_resume_in_fresh_process_is_bit_identical(reference, env, tmp_path):
  """A run of M < N episodes is stopped by SIGTERM after some chunks c; it checkpoints,
  and `--resume --episodes N` in a new process (a longer run is allowed) ends with the
  reference's whole state, bit for bit, and the same metrics.csv and test schedule."""
  M = 150
  run_dir = tmp_path / "term"
  proc = subprocess.Popen(
      [sys.executable, "-m", "jaxnaf.cli.train", *TINY, "--episodes", str(M), "--run-dir",
       str(run_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
  metrics = run_dir / "metrics.csv"
  deadline = time.monotonic() + 500
  while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    assert time.monotonic() < deadline, "no training chunk logged"
    time.sleep(0.02)
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=300)
  assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
  assert "Traceback" not in err
  (line,) = _lines(err)
  assert "stopped by SIGTERM" in line and f"jaxnaf-train --resume {run_dir}" in line
  c = checkpoint.steps(str(run_dir))[-1]
  assert 2 <= c < M, c
  assert not [d for d in (run_dir / "checkpoints").iterdir() if "tmp" in d.name]
  assert len(_rows(run_dir)) == c  # the chunk in flight finished, was logged and saved
  saved, meta = checkpoint.read(str(run_dir))
  assert meta["step"] == meta["progress"]["chunk"] == c
  final, _ = checkpoint.read(str(reference))
  assert not _same(saved, final)  # the resumed process has work left: the test can fail

  # The resume restores into a template; one that differs from the saved state (zeros)
  # must come back as the saved state, with the real TrainState's structure and types.
  from jaxnaf.training import trainer

  cfg = json.loads((run_dir / "config.json").read_text())["config"]
  tr = trainer.make(TrainConfig(**dict(cfg, hidden=tuple(cfg["hidden"]))))
  shapes = jax.eval_shape(tr.init, jax.random.PRNGKey(0), HParams())
  template = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
  as_dict = lambda tree: {jax.tree_util.keystr(p): np.asarray(x)
                          for p, x in jax.tree_util.tree_leaves_with_path(tree) if x.size}
  assert not _same(as_dict(template), saved)
  state, _ = checkpoint.restore(checkpoint.manager(str(run_dir), read_only=True), c, template,
                                cfg)
  assert type(state) is type(shapes) and _same(as_dict(state), saved)

  head = metrics.read_text()
  p = _cli(env, "--resume", str(run_dir), "--episodes", str(N), "--quiet")
  assert p.returncode == 0, p.stderr[-3000:]
  assert f"resumed at chunk {c}" in p.stdout
  resumed, meta = checkpoint.read(str(run_dir))
  assert meta["step"] == N and _same(resumed, final)
  assert metrics.read_text().startswith(head)  # appended, not rewritten
  assert _rows(run_dir) == _rows(reference)
  config = json.loads((run_dir / "config.json").read_text())
  assert config["config"]["episodes"] == N and config["resumed"][0]["at_chunk"] == c


# --- what is never picked, and what is refused ----------------------------------------------


def test_half_written_checkpoint_is_never_latest(reference, env, tmp_path):
  run_dir = tmp_path / "planted"
  shutil.copytree(reference, run_dir)
  ck = run_dir / "checkpoints"
  # What a crash mid-save leaves: orbax's temporary directory, never renamed into place.
  shutil.copytree(ck / str(N), ck / f"{N + 50}.orbax-checkpoint-tmp-1700000000")
  assert checkpoint.steps(str(run_dir))[-1] == N
  assert checkpoint.manager(str(run_dir), read_only=True).latest_step() == N
  p = _cli(env, "--resume", str(run_dir), "--quiet")
  assert p.returncode == 0, p.stderr[-3000:]
  assert f"is complete ({N} chunks" in p.stdout


def test_truncated_checkpoint_is_one_line_exit_2(reference, env, tmp_path):
  run_dir = tmp_path / "truncated"
  shutil.copytree(reference, run_dir)
  state_dir = run_dir / "checkpoints" / str(N) / "state"
  data = max((f for f in state_dir.rglob("*") if f.is_file() and f.parent.name == "d"),
             key=lambda f: f.stat().st_size)
  with open(data, "r+b") as f:
    f.truncate(data.stat().st_size // 2)
  p = _cli(env, "--resume", str(run_dir), "--episodes", str(N + 5), "--quiet")
  assert p.returncode == 2, p.stderr[-3000:]
  assert "Traceback" not in p.stderr
  (line,) = _lines(p.stderr)
  assert line.startswith(f"jaxnaf-train: error: checkpoint {state_dir.parent} is unreadable")
  assert "earlier checkpoints: 100, 150" in line


def test_error_exit_does_not_wait_for_library_threads(env):
  """runtime.exit_process(2), the console scripts' exit: what a library thread would print
  after the one-line error (tensorstore callbacks of a failed restore did) never appears."""
  code = ("import sys, threading, time; from jaxnaf.infra import runtime; "
          "threading.Thread(target=lambda: (time.sleep(1), print('late', file=sys.stderr))"
          ").start(); print('jaxnaf-train: error: x', file=sys.stderr); "
          "runtime.exit_process(2)")
  p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                     timeout=60)
  assert (p.returncode, p.stderr) == (2, "jaxnaf-train: error: x\n")


def test_quiet_stderr_after_a_failed_restore_lets_only_the_error_line_through(env):
  """runtime.quiet_stderr, as around a restore: after a failure of the kind it stays quiet
  on, writes to fd 2 (C) and to sys.stderr (Python, hooks) from any thread are dropped and
  only runtime.stderr() reaches the terminal; any other exception gives stderr back."""
  code = """if True:
    import os, sys, threading
    from jaxnaf.infra import runtime
    try:
      with runtime.quiet_stderr(stay_on=(KeyError,)):
        raise TypeError("a bug")
    except TypeError:
      print("kept: a bug's traceback", file=sys.stderr, flush=True)
    try:
      with runtime.quiet_stderr(stay_on=(KeyError,)):
        os.write(2, b"inside\\n")
        raise KeyError("corrupt")
    except KeyError:
      pass
    t = threading.Thread(target=lambda: (os.write(2, b"late C\\n"),
                                         print("late Python", file=sys.stderr)))
    t.start(); t.join()
    print("jaxnaf-train: error: x", file=runtime.stderr())
    runtime.exit_process(2)
  """
  p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                     timeout=60)
  assert (p.returncode, p.stderr) == (2, "kept: a bug's traceback\njaxnaf-train: error: x\n")


def _main(capsys, *argv):
  """cli.main in this process (--threads auto: no pinning of the test process)."""
  rc = cli.main([*argv, "--threads", "auto"])
  out, err = capsys.readouterr()
  return rc, out, _lines(err)


def _edit_config(run_dir, **config):
  path = run_dir / "config.json"
  record = json.loads(path.read_text())
  record["config"].update(config)
  path.write_text(json.dumps(record))


@pytest.mark.parametrize("case,needle", [
    ("missing", "resume: no run directory"),
    ("empty", "has no config.json (not a jaxnaf-train run directory)"),
    ("no_checkpoint", "resume: no checkpoint in"),
    ("garbled_config", "config.json is unreadable (JSONDecodeError"),
    ("other_env", "was written for another configuration: env='lqr' "
                  "(run: 'hopper')"),
    ("other_algo", "was written for another configuration: algo='naf' (run: 'ddpg')"),
    ("static_option", "resume: batch_size 16 (the run's is 8): a resumed run keeps"),
    ("hparam_option", "resume: lr 0.01 (the run's is 0.001), tau 0.5 (the run's is 0.001)"),
    ("other_run_dir", "run-dir: --resume continues RUN_DIR in place"),
])
def test_bad_resume_is_one_line_exit_2(reference, tmp_path, capsys, case, needle):
  run_dir = tmp_path / "run"
  extra = []
  if case == "missing":
    run_dir = tmp_path / "nope"
  elif case == "empty":
    run_dir.mkdir()
  else:
    shutil.copytree(reference, run_dir)
  if case == "no_checkpoint":
    shutil.rmtree(run_dir / "checkpoints")
  elif case == "garbled_config":
    (run_dir / "config.json").write_text('{"config": {')
  elif case == "other_env":
    _edit_config(run_dir, env="hopper")
  elif case == "other_algo":
    _edit_config(run_dir, algo="ddpg")
  elif case == "static_option":
    extra = ["--batch-size", "16", "--buffer-capacity", "1000"]  # the second one agrees
  elif case == "hparam_option":
    extra = ["--lr", "0.01", "--tau", "0.5"]
  elif case == "other_run_dir":
    extra = ["--run-dir", str(tmp_path / "elsewhere")]
  rc, _, lines = _main(capsys, "--resume", str(run_dir), *extra)
  assert rc == 2 and len(lines) == 1 and needle in lines[0], lines


def test_resume_accepts_agreeing_options(reference, capsys):
  rc, out, lines = _main(capsys, "--resume", str(reference), "--batch-size", "8", "--lr",
                         "0.001", "--hidden", "16,16", "--quiet")
  assert rc == 0 and not lines and f"is complete ({N} chunks" in out


def test_fresh_run_refuses_a_run_directory_with_checkpoints(reference, capsys):
  rc, _, lines = _main(capsys, *TINY, "--run-dir", str(reference))
  assert rc == 2 and len(lines) == 1
  assert f"already holds a run's checkpoints; continue it with --resume {reference}" in lines[0]


@pytest.mark.parametrize("args,needle", [
    (["--checkpoint-every", "-1"], "checkpoint_every: must be >= 0, got -1"),
    (["--keep-checkpoints", "-2"], "keep_checkpoints: must be >= 0, got -2"),
])
def test_run_options_validate(capsys, args, needle):
  rc, _, lines = _main(capsys, *args)
  assert rc == 2 and len(lines) == 1 and needle in lines[0], lines


def test_run_option_defaults():
  args, _, _ = cli.parse([])
  assert (args.resume, args.checkpoint_every, args.keep_checkpoints) == ("", 10, 3)
  assert cli.given([]) == set()
  assert cli.given(["--lr", "1e-3", "--batch-norm", "--quiet"]) == {"lr", "batch_norm"}


# --- the non-finite guard ---------------------------------------------------------------

class Toy(NamedTuple):
  params: dict
  env_steps: jax.Array
  episodes: jax.Array
  lr: jax.Array


def _toy_trainer(cfg):
  """A physics-free Trainer whose params turn NaN in chunk 4 where lr > 2e-3 (diverging)."""
  from jaxnaf.training import trainer

  T = cfg.horizon

  def init(key, hp):
    return Toy({"q": {"w": jnp.ones(3)}}, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
               jnp.asarray(hp.lr, jnp.float32))

  def train_step(s):
    bad = (s.episodes >= 3) & (s.lr > 2e-3)
    s = Toy({"q": {"w": jnp.where(bad, jnp.nan, s.params["q"]["w"] + 1.0)}},
            s.env_steps + T, s.episodes + 1, s.lr)
    one = jnp.ones(())
    return s, dict(loss=one, q=one, nonfinite=0 * one, train_return=one,
                   episodes=s.episodes.astype(jnp.float32),
                   env_steps=s.env_steps.astype(jnp.float32))

  task = types.SimpleNamespace(horizon=T, backend="toy", obs_size=1, action_size=1,
                               terminates=False)
  return trainer.Trainer(cfg, task, None, init, train_step,
                         lambda s, key: jnp.ones(cfg.eval_episodes), T)


def test_nonfinite_state_stops_naming_the_leaf(tmp_path, capsys, monkeypatch):
  from jaxnaf.training import trainer

  monkeypatch.setattr(trainer, "make", _toy_trainer)
  run_dir = tmp_path / "nan"
  rc, _, lines = _main(capsys, *TINY, "--episodes", "10", "--checkpoint-every", "1",
                       "--lr", "0.01", "--run-dir", str(run_dir))
  assert rc == 1 and len(lines) == 1, lines
  assert lines[0] == ("jaxnaf-train: error: non-finite values in state.params['q']['w'] "
                      "after chunk 4; not saved; last good checkpoint: "
                      + os.path.join(str(run_dir), "checkpoints", "3"))
  assert checkpoint.steps(str(run_dir)) == [1, 2, 3]  # the bad state was not saved
  assert len(_rows(run_dir)) == 3
  assert not (run_dir / "summary.json").exists()


def test_nonfinite_sweep_member_is_named():
  from jaxnaf.training import sweep

  cfg = TrainConfig(env="inverted_pendulum", horizon=20)
  members = sweep.members(sweep.grid(lr=[1e-3, 1e-2, 1e-4]), seeds=[0])
  sw = sweep.make(_toy_trainer(cfg), members, mesh=None)
  sweep.run(sw, 5)  # unchecked, the sweep runs on
  with pytest.raises(checkpoint.NonFiniteError,
                     match=r"^non-finite values in state\.params\['q'\]\['w'\] of member 1 "
                           r"after chunk 4$"):
    sweep.run(sw, 5, check_finite=True)


class Fake(NamedTuple):
  params: dict
  empty: jax.Array  # zero-size, as MJX keeps for absent model parts
  count: jax.Array
  flag: jax.Array
  key: jax.Array


def _fake(seed: int) -> Fake:
  k = jax.random.PRNGKey(seed)
  return Fake({"w": jax.random.normal(k, (3, 4)), "b": jnp.full((4,), float(seed))},
              jnp.zeros((0, 3)), jnp.asarray(seed, jnp.int32), jnp.asarray(seed % 2 == 0), k)


def _tree_same(a, b) -> bool:
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  return jax.tree.structure(a) == jax.tree.structure(b) and all(
      x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y) for x, y in zip(la, lb))


def test_restore_into_a_differing_template(tmp_path):
  saved, template = _fake(1), _fake(2)
  assert not _tree_same(saved, template)
  checkpoint.save(checkpoint.manager(str(tmp_path)), 5, saved, {"env": "x"}, {"lr": 1.0},
                  {"chunk": 5})
  mngr = checkpoint.manager(str(tmp_path), read_only=True)
  for tmpl in (template, jax.eval_shape(lambda: template)):
    state, meta = checkpoint.restore(mngr, 5, tmpl, {"env": "x"}, {"lr": 1.0})
    assert type(state) is Fake and _tree_same(state, saved)
    assert meta["progress"] == {"chunk": 5}


def test_keep_last_k_and_planted_tmp_dir(tmp_path):
  mngr = checkpoint.manager(str(tmp_path / "a"), keep=2)
  for s in range(1, 5):
    checkpoint.save(mngr, s, _fake(s), {}, {}, {})
  assert checkpoint.steps(str(tmp_path / "a")) == [3, 4]
  ck = tmp_path / "a" / "checkpoints"
  shutil.copytree(ck / "4", ck / "9.orbax-checkpoint-tmp-123")
  assert checkpoint.steps(str(tmp_path / "a")) == [3, 4]
  assert checkpoint.manager(str(tmp_path / "a"), read_only=True).latest_step() == 4
  mngr = checkpoint.manager(str(tmp_path / "b"), keep=0)
  for s in range(1, 5):
    checkpoint.save(mngr, s, _fake(s), {}, {}, {})
  assert checkpoint.steps(str(tmp_path / "b")) == [1, 2, 3, 4]


class Grown(NamedTuple):  # Fake with one more field, as TrainState may grow
  params: dict
  empty: jax.Array
  count: jax.Array
  flag: jax.Array
  key: jax.Array
  model: jax.Array


def test_mismatches_are_named(tmp_path):
  checkpoint.save(checkpoint.manager(str(tmp_path)), 1, _fake(1),
                  {"env": "ant", "algo": "naf", "episodes": 3}, {"lr": 1e-3}, {})
  mngr = checkpoint.manager(str(tmp_path), read_only=True)
  with pytest.raises(checkpoint.CheckpointError, match=r"\.model missing from the checkpoint"):
    checkpoint.restore(mngr, 1, Grown(*_fake(1), jnp.zeros(2)))
  wide = _fake(1)._replace(params={"w": jnp.zeros((3, 5)), "b": jnp.zeros(4)})
  with pytest.raises(checkpoint.CheckpointError,
                     match=r"\.params\['w'\] is \(3, 4\) float32 there, \(3, 5\) float32 here"):
    checkpoint.restore(mngr, 1, wide)
  with pytest.raises(checkpoint.CheckpointError) as info:
    checkpoint.restore(mngr, 1, _fake(1), {"env": "hopper", "algo": "naf", "episodes": 9},
                       {"lr": 1e-2})
  msg = str(info.value)
  assert "env='ant' (run: 'hopper')" in msg and "lr=0.001 (run: 0.01)" in msg
  assert "episodes" not in msg and "algo" not in msg  # episodes may grow on resume


def test_a_field_added_since_the_checkpoint_must_hold_its_default():
  run = checkpoint._jsonable(TrainConfig())
  older = {"config": {k: v for k, v in run.items() if k not in ("prior", "prior_clusters")}}
  checkpoint.check_config(older, run)  # written before the field existed: its default holds
  with pytest.raises(checkpoint.CheckpointError,
                     match=r"another configuration: prior=None \(run: 'gmm'\)$"):
    checkpoint.check_config(older, dict(run, prior="gmm"))


def test_corrupt_meta_is_a_checkpoint_error(tmp_path):
  checkpoint.save(checkpoint.manager(str(tmp_path)), 1, _fake(1), {}, {}, {})
  for f in (tmp_path / "checkpoints" / "1" / "meta").iterdir():
    f.write_text("{")
  with pytest.raises(checkpoint.CheckpointError, match="is unreadable"):
    checkpoint.read(str(tmp_path))


def test_nonfinite_names_leaves_and_members():
  good = _fake(1)
  assert checkpoint.nonfinite(good) == []
  bad = good._replace(params=dict(good.params, w=good.params["w"].at[1, 2].set(jnp.inf)))
  assert checkpoint.nonfinite(bad) == [(".params['w']", [])]
  with pytest.raises(checkpoint.NonFiniteError,
                     match=r"^non-finite values in state\.params\['w'\]$"):
    checkpoint.check_finite(bad)
  # A sweep: leaves [members, ...]; members 1 and 3 hold NaN, 3 is padding (n_valid=3).
  stacked = jax.tree.map(lambda *x: jnp.stack(x), good, bad, good, bad)
  stacked = stacked._replace(params=dict(stacked.params,
                                         b=stacked.params["b"].at[2, 0].set(jnp.nan)))
  assert checkpoint.nonfinite(stacked, batched=True) == [(".params['b']", [2]),
                                                         (".params['w']", [1, 3])]
  with pytest.raises(checkpoint.NonFiniteError, match=r"params\['b'\] of member 2 \(and 1 "):
    checkpoint.check_finite(stacked, batched=True, n_valid=3)
  only_w = stacked._replace(params=dict(stacked.params, b=jnp.zeros((4, 4))))
  with pytest.raises(checkpoint.NonFiniteError, match=r"params\['w'\] of member 1$"):
    checkpoint.check_finite(only_w, batched=True, n_valid=3)
