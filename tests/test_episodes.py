"""--episodes N counts real episodes where they end early: a run stops at its N-th
episode's end inside the compiled step, in jaxnaf-train and in every member of a sweep on
its own, and its rows, tests, summary and closing line say N; resumed part way it ends as
the uninterrupted run does; where episodes last T steps the program is the one it was.

On tests/falling.py, a pure-JAX task whose episodes last from a few steps to T = 20."""

import csv
import json
import os
import signal

import jax
import numpy as np
import pytest

import jaxnaf
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import sweep, sweep_session, trainer

ENV = "falling:make"
N = 12  # episodes: 8 to 10 chunks of 20 env steps, in which the seeds below end apart
SEEDS = [0, 1, 2]
SMALL = dict(hidden=(16, 16), buffer_capacity=1000, batch_size=8, updates_per_step=1,
             eval_every=3, eval_episodes=2)
TIMES = ("wall_s", "env_steps_per_s")  # what differs between two runs of the same numbers


def _rows(path):
  with open(path, newline="") as f:
    return list(csv.DictReader(f))


def _no_times(rows):
  return [{k: v for k, v in r.items() if k not in TIMES} for r in rows]


@pytest.fixture(scope="module")
def train_run(tmp_path_factory):
  d = tmp_path_factory.mktemp("train")
  return jaxnaf.train(ENV, episodes=N, seed=0, run_dir=str(d / "run"), quiet=True, **SMALL)


def test_train_stops_at_exactly_n_episodes(tmp_path, capsys):
  run = jaxnaf.train(ENV, episodes=5, seed=0, run_dir=str(tmp_path / "run"), **SMALL)
  out = capsys.readouterr().out
  assert run.status == "complete"
  assert run.summary["episodes"] == 5 and run.metrics[-1]["episodes"] == 5
  assert sum(m["episodes_completed"] for m in run.metrics) == 5
  assert run.evals[-1][0] == 5  # the last test is after the 5th episode, not past it
  assert all(e[0] <= 5 for e in run.evals) and run.summary["first_test_episode"] <= 5
  # The last chunk stopped part way: fewer env steps than its 20.
  steps = [m["env_steps"] for m in run.metrics]
  assert steps[-1] - (steps[-2] if len(steps) > 1 else 0) < 20
  assert int(run.state.episodes) == 5 and int(run.state.env_steps) == steps[-1]
  line = [s for s in out.splitlines() if s.startswith("done:")]
  assert len(line) == 1 and f"{steps[-1]:.0f} env steps" in line[0], out
  assert "training stops where the 5th ends" in out


def test_train_resumed_part_way_equals_the_uninterrupted_run(train_run, tmp_path):
  """SIGINT after the third chunk (the chunk finishes and is checkpointed), then resume."""
  d = str(tmp_path / "run")

  def interrupt(env_steps, m):
    if env_steps == 60:
      os.kill(os.getpid(), signal.SIGINT)
  with pytest.raises(KeyboardInterrupt):
    jaxnaf.train(ENV, episodes=N, seed=0, run_dir=d, quiet=True, progress_fn=interrupt,
                 **SMALL)
  assert jaxnaf.load(d).status == "stopped" and jaxnaf.load(d).checkpoint == 3
  run = jaxnaf.train(resume=d, quiet=True)
  assert run.status == "complete" and run.summary["episodes"] == N
  assert _no_times(_rows(os.path.join(d, "metrics.csv"))) == _no_times(
      _rows(os.path.join(train_run.run_dir, "metrics.csv")))
  assert run.evals == train_run.evals
  want = {k: v for k, v in train_run.summary.items() if k not in TIMES + ("run_dir",)}
  assert {k: run.summary[k] for k in want} == want


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
  d = tmp_path_factory.mktemp("sweep")
  sweep_cli.main(["--env", ENV, "--episodes", str(N), "--seeds", ",".join(map(str, SEEDS)),
                  *_flags(SMALL), "--quiet", "--devices", "1", "--threads", "auto",
                  "--run-dir", str(d / "full")])
  return d


def _flags(kw):
  out = []
  for k, v in kw.items():
    out += ["--" + k.replace("_", "-"), ",".join(map(str, v)) if isinstance(v, tuple) else str(v)]
  return out


def _by_member(rows):
  out = {}
  for r in rows:
    out.setdefault(int(r["member"]), []).append(r)
  return out


def test_every_sweep_member_stops_at_exactly_n_episodes(swept):
  d = swept / "full"
  assert json.load(open(d / "sweep.json"))["status"] == "complete"
  members = _by_member(_rows(d / "members.csv"))
  assert sorted(members) == [0, 1, 2]
  for rows in members.values():
    assert float(rows[-1]["episodes"]) == N
    assert sum(float(r["episodes_completed"]) for r in rows) == N
    assert all(float(r["episodes"]) < N for r in rows[:-1])  # no row after its N-th
  # The seeds' episodes end apart: they reached N in different chunks.
  assert len({len(rows) for rows in members.values()}) > 1
  for rows in _by_member(_rows(d / "evals.csv")).values():
    assert float(rows[-1]["episodes"]) == N and all(float(r["episodes"]) <= N for r in rows)
  assert {float(r["episodes_done"]) for r in json.load(open(d / "sweep.json"))["programs"]} \
      == {float(N)}


def test_a_sweep_member_is_its_own_jaxnaf_train_run(swept, train_run):
  """Seed 0's member: the rows and tests of `jaxnaf-train --seed 0`, to float rounding
  (a loop of members compiles otherwise than one run)."""
  rows = _by_member(_rows(swept / "full" / "members.csv"))[0]
  want = train_run.metrics
  assert len(rows) == len(want)
  for r, w in zip(rows, want):
    for k in ("episodes", "env_steps", "episodes_completed", "updates"):
      assert float(r[k]) == w[k], k
    assert (r["test_return"] == "") == np.isnan(w["test_return"])
    if r["test_return"]:
      np.testing.assert_allclose(float(r["test_return"]), w["test_return"], rtol=1e-4)
  evals = _by_member(_rows(swept / "full" / "evals.csv"))[0]
  assert [(float(e["episodes"]), float(e["env_steps"])) for e in evals] == [
      (e[0], e[1]) for e in train_run.evals]


def test_a_sweep_resumed_part_way_equals_the_uninterrupted_one(swept, monkeypatch, capsys):
  """SIGINT after chunk 8, by when one member has stopped and the others train on; then
  --resume in this process: the same members.csv, evals.csv, summary.csv, results.csv."""
  full = _by_member(_rows(swept / "full" / "members.csv"))
  assert min(len(r) for r in full.values()) <= 8 < max(len(r) for r in full.values())
  bar = sweep_session._progress_bar

  def interrupting(ctx, tag, board):
    on_chunk = bar(ctx, tag, board)

    def then_stop(chunk, m, test):
      on_chunk(chunk, m, test)
      if chunk == 7:
        os.kill(os.getpid(), signal.SIGINT)
    return then_stop
  monkeypatch.setattr(sweep_session, "_progress_bar", interrupting)
  d = str(swept / "stopped")
  rc = sweep_cli.main(["--env", ENV, "--episodes", str(N), "--seeds", ",".join(map(str, SEEDS)),
                       *_flags(SMALL), "--quiet", "--devices", "1", "--threads", "auto",
                       "--run-dir", d])
  assert rc == 128 + signal.SIGINT
  assert json.load(open(os.path.join(d, "sweep.json")))["status"] == "stopped"
  monkeypatch.setattr(sweep_session, "_progress_bar", bar)
  assert sweep_cli.main(["--resume", d, "--quiet"]) == 0
  assert "resumed at chunk 8" in capsys.readouterr().out
  for name in ("members.csv", "evals.csv", "summary.csv", "results.csv"):
    assert open(os.path.join(d, name)).read() == open(swept / "full" / name).read(), name
  assert json.load(open(os.path.join(d, "sweep.json")))["status"] == "complete"


def test_vmapped_members_stop_as_the_loop_does():
  """Under vmap the freeze is a select: the same counts, members stopped apart."""
  cfg = TrainConfig(env=ENV, episodes=N, **SMALL)
  tr = trainer.make(cfg, episode_limit=N)
  m = sweep.members([HParams()], SEEDS)
  hists = [sweep.run(sweep.make(tr, m, mesh=None, member_batch=b), n_chunks=N)[1]
           for b in (1, "all")]
  for k in ("episodes", "env_steps", "episodes_completed", "updates"):
    np.testing.assert_array_equal(hists[0].metrics[k], hists[1].metrics[k])
  np.testing.assert_array_equal(hists[0].eval_episodes, hists[1].eval_episodes)
  assert (hists[0].metrics["episodes"][-1] == N).all()
  assert len(set(np.argmax(hists[0].metrics["episodes"] >= N, axis=0))) > 1


def _program(cfg, **kw):
  tr = trainer.make(cfg, **kw)
  state = jax.eval_shape(tr.init, jax.random.PRNGKey(0), HParams())
  return jax.jit(tr.train_step).lower(state).as_text()


def test_the_program_is_unchanged_without_an_early_end_or_a_limit():
  """A limit on a task of fixed-length episodes, or no limit (--env-steps) on one that
  terminates: the very program as before. A limit where episodes end early changes it."""
  lqr = TrainConfig(env="lqr", horizon=20, episodes=5, **SMALL)
  assert trainer.make(lqr, episode_limit=5).episode_limit == 0
  assert _program(lqr, episode_limit=5) == _program(lqr)
  falling = TrainConfig(env=ENV, episodes=5, **SMALL)
  assert _program(falling, episode_limit=0) == _program(falling)
  assert _program(falling, episode_limit=5) != _program(falling)


@pytest.mark.parametrize("obs_norm", [False, True])
def test_k_envs_stop_at_exactly_n_episodes(obs_norm):
  """K = 4 envs: the vector step in which the N-th episode ends is the last, and the envs
  whose episodes end past it there (in env order) are dropped: the count is N, R holds
  the env steps counted, the observation moments saw them only, and a chunk after that
  leaves the state as it is."""
  n = 6  # seed 0: the 6th and 7th episodes end at the same vector step
  cfg = TrainConfig(env=ENV, episodes=n, num_envs=4, obs_norm=obs_norm, **SMALL)
  tr = trainer.make(cfg, episode_limit=n)
  state = jax.jit(tr.init)(jax.random.PRNGKey(0), HParams())
  with jax.numpy_rank_promotion("allow"):  # obs_norm.apply's moments broadcast over x
    step = jax.jit(tr.train_step).lower(state).compile()
  ends = []
  for _ in range(4):
    state, m = step(state)
    ends.append(int(m["episodes_completed"]))
  assert int(state.episodes) == n == sum(ends)
  assert int(state.env_steps) % 4  # an env's step was dropped at the last vector step
  assert int(state.replay.size) == int(state.env_steps) < 4 * tr.steps_per_chunk
  if obs_norm:
    assert float(state.learner.obs.count) == int(state.env_steps)
  after, m = step(state)
  for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(after)):
    np.testing.assert_array_equal(a, b)
  assert m["episodes_completed"] == 0 and m["updates"] == int(state.learner.updates)
