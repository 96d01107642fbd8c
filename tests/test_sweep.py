"""Sweeps: a vmapped member equals its unbatched run, seeds are deterministic and distinct,
sharding over two (forced) CPU devices changes nothing, and the grid/sample/summary helpers
know their answers. The `jaxnaf-sweep` CLI end to end is here too.

Compiles are the cost here, so one sweep program and one unbatched trainer are shared by
the module, and the two subprocesses (sharded run, CLI run) start at module entry and run
on the other core while this process compiles.
"""

import csv
import json
import os
import subprocess
import sys
import types

import jax
import numpy as np
import pytest
from tbevents import scalars

from jaxnaf.config import EVAL_KEY_OFFSET, HParams, TrainConfig
from jaxnaf.infra import report
from jaxnaf.training import sweep, trainer


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  """Brax broadcasts implicitly; conftest's rank-promotion "raise" is for our own code."""
  with jax.numpy_rank_promotion("allow"):
    yield


# --obs-norm on: the members' observation moments are sharded, saved and replayed too.
CFG_KW = dict(env="lqr", horizon=20, buffer_capacity=300, batch_size=16,
              hidden=(16, 16), updates_per_step=1, eval_episodes=2, eval_every=1,
              obs_norm=True)
CFG = TrainConfig(**CFG_KW)
SETTINGS = [HParams(lr=1e-3), HParams(lr=1e-2)]
SEEDS = [5, 6]
CHUNKS = 3  # episodes of T = 20 steps; updates start after 16 steps
# Batched and single matmuls round differently (~1e-7), and so do batches of 2 and 4
# members; Adam's normalised steps carry such differences up to ~lr where a gradient is ~0.
PARAMS_TOL = dict(rtol=1e-2, atol=2e-3)
SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")

def _env(**extra):
  env = dict(os.environ)
  env["PYTHONPATH"] = SRC + os.pathsep + env.get("PYTHONPATH", "")
  env.update(extra)
  return env


CLI_ARGS = ["--env", "lqr", "--horizon", "20", "--buffer-capacity", "300",
            "--batch-size", "16", "--hidden", "16,16", "--updates-per-step", "1",
            "--eval-episodes", "2", "--eval-every", "1", "--episodes", str(CHUNKS),
            "--lr", "1e-3,1e-2,3e-3", "--seed", "5", "--seeds", "1", "--obs-norm", "--quiet"]


@pytest.fixture(scope="module", autouse=True)
def background(tmp_path_factory):
  """Starts the CLI runs at module entry (they run beside this process's compiles).

  "cli": 3 settings x seed 5 on 2 forced CPU devices (jaxnaf-sweep's CPU default is one
  device per core; forced here so the test means the same on any machine): 3 members are
  padded to 4 and sharded 2 + 2; its first two settings are members 0 and 2 of `swept`.
  "no_pad": the same with --no-pad must refuse before compiling anything.
  "limit": the same on 1 device with --time-limit 0: it stops after its first chunk.
  """
  d = tmp_path_factory.mktemp("sweep")
  two = _env(XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
             + " --xla_force_host_platform_device_count=2")
  procs = {}
  for name, extra in (("cli", ["--run-dir", str(d / "cli"), "--devices", "2", "--save-params"]),
                      ("no_pad", ["--run-dir", str(d / "no_pad"), "--devices", "2",
                                  "--no-pad"]),
                      ("limit", ["--run-dir", str(d / "limit"), "--devices", "1",
                                 "--time-limit", "0"])):
    procs[name] = (subprocess.Popen(
        [sys.executable, "-m", "jaxnaf.cli.sweep", *CLI_ARGS, *extra], stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, env=two), str(d / name))
  yield procs
  for p, _ in procs.values():
    if p.poll() is None:
      p.kill()
      p.wait()


def _wait(procs, name, timeout=600, rc=0):
  p, where = procs[name]
  text, _ = p.communicate(timeout=timeout)
  assert p.returncode == rc, text[-4000:]
  return where, text


@pytest.fixture(scope="module")
def swept():
  """The 4-member sweep (2 settings x 2 seeds), unsharded, trained CHUNKS chunks."""
  tr = trainer.make(CFG)
  sw = sweep.make(tr, sweep.members(SETTINGS, SEEDS), mesh=None)
  state, hist = sweep.run(sw, CHUNKS)
  return sw, state, hist


@pytest.fixture(scope="module")
def single(swept):
  """Unbatched runs of the same trainer (jaxnaf-train's computation), by (seed, hp)."""
  tr = swept[0].trainer
  init, step, evaluate = jax.jit(tr.init), jax.jit(tr.train_step), jax.jit(tr.evaluate)

  def run(seed, hp):
    state = init(jax.random.PRNGKey(seed), hp)
    tests = []
    for chunk in range(CHUNKS):
      state, _ = step(state)
      key = jax.random.fold_in(jax.random.PRNGKey(seed + EVAL_KEY_OFFSET), chunk)
      tests.append(float(np.mean(evaluate(state, key))))
    return state, np.asarray(tests)
  return run


def test_member_matches_unbatched_run(swept, single):
  sw, state, hist = swept
  m = sw.members
  assert m.n == 4 and hist.test_returns.shape == (CHUNKS, 4)  # eval_every=1: every chunk
  for i in (1, 2):  # (setting 0, seed 6) and (setting 1, seed 5)
    hp = SETTINGS[m.setting[i]]
    s, tests = single(int(m.seeds[i]), hp)
    for a, b in zip(jax.tree.leaves(s.learner.params), jax.tree.leaves(state.learner.params)):
      np.testing.assert_allclose(a, b[i], **PARAMS_TOL)
    np.testing.assert_allclose(tests, hist.test_returns[:, i], rtol=1e-5)
    assert int(state.env_steps[i]) == int(s.env_steps) == CHUNKS * CFG.horizon
    assert int(state.learner.updates[i]) == int(s.learner.updates) > 0


def test_same_seed_bit_identical_other_seed_differs(swept):
  sw, state, hist = swept
  state2, hist2 = sweep.run(sw, CHUNKS)
  for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(state2)):
    np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(hist.test_returns, hist2.test_returns)
  np.testing.assert_array_equal(hist.metrics["loss"], hist2.metrics["loss"])
  # Members 0 and 1: same hyperparameters, seeds 5 and 6.
  assert sw.members.setting[0] == sw.members.setting[1]
  p = jax.tree.leaves(state.learner.params)
  assert any(not np.array_equal(a[0], a[1]) for a in p)
  assert not np.array_equal(hist.metrics["loss"][:, 0], hist.metrics["loss"][:, 1])


def test_cli_sharded_padded_run_matches_unsharded(background, swept):
  """jaxnaf-sweep on 2 devices (3 members padded to 4) writes the whole run directory,
  and its members equal the unsharded sweep's members with the same seed and lr."""
  run_dir, text = _wait(background, "cli")
  assert "3 members padded to 4 to split over 2 devices" in text, text[-3000:]
  for name in ("sweep.json", "members.csv", "evals.csv", "summary.csv", "results.csv",
               "results.md", "curves.png", "params-0.npz"):
    assert os.path.exists(os.path.join(run_dir, name)), name
  info = json.load(open(os.path.join(run_dir, "sweep.json")))
  assert info["programs"][0]["devices"] == 2 and info["programs"][0]["padded_members"] == 4

  # Sharded == unsharded: parameters and every test return of lr 1e-3 and 1e-2, seed 5.
  _, state, hist = swept
  saved = np.load(os.path.join(run_dir, "params-0.npz"))
  for j, leaf in enumerate(jax.tree.leaves(state.learner.params)):
    p = saved[f"leaf{j}"]
    assert p.shape[0] == 3  # padding dropped
    np.testing.assert_allclose(p[0], leaf[0], **PARAMS_TOL)
    np.testing.assert_allclose(p[1], leaf[2], **PARAMS_TOL)
  evals = list(csv.DictReader(open(os.path.join(run_dir, "evals.csv"))))
  for cli_member, swept_member in ((0, 0), (1, 2)):
    got = [float(e["test_return"]) for e in evals if int(e["member"]) == cli_member]
    np.testing.assert_allclose(got, hist.test_returns[:, swept_member], rtol=1e-5)

  rows = list(csv.DictReader(open(os.path.join(run_dir, "results.csv"))))
  assert len(rows) == 3 and {float(r["lr"]) for r in rows} == {1e-3, 1e-2, 3e-3}
  means = [float(r["best_test_return_mean"]) for r in rows]
  assert means == sorted(means, reverse=True), "results table is not best first"
  members = list(csv.DictReader(open(os.path.join(run_dir, "summary.csv"))))
  assert len(members) == 3 and {int(m["seed"]) for m in members} == {5}
  # lqr pays a quadratic cost: every test return is negative, and finite.
  assert all(-1e4 < float(m["best_test_return"]) < 0 for m in members)
  assert len(list(csv.DictReader(open(os.path.join(run_dir, "members.csv"))))) == 3 * CHUNKS
  assert "best first" in text and "| 0.01 |" in text, text[-2000:]
  # jaxnaf-eval --member: a member's saved policy replays the sweep's last test of it.
  from jaxnaf.cli import eval as eval_cli

  for m in (0, 1):
    assert eval_cli.main([run_dir, "--member", str(m), "--last-test", "--threads", "auto"]) == 0
    out = json.load(open(os.path.join(run_dir, f"eval-p0-m{m}.json")))
    last = [float(e["test_return"]) for e in evals if int(e["member"]) == m][-1]
    assert out["mean_return"] == pytest.approx(last, rel=1e-5) and out["episodes"] == 2
  assert eval_cli.main([run_dir, "--threads", "auto"]) == 2  # a sweep needs --member
  assert eval_cli.main([run_dir, "--member", "3", "--threads", "auto"]) == 2  # 3 members
  # TensorBoard: one run per member holding its test returns, and its hparams record.
  for m in range(3):
    board = os.path.join(run_dir, "tb", f"p0-m{m:04d}")
    events = scalars(board)
    got = {step: v for (tag, step), v in events.items() if tag == "test/return"}
    want = {int(float(e["env_steps"])): float(e["test_return"]) for e in evals
            if int(e["member"]) == m}
    assert got.keys() == want.keys() and all(
        got[k] == pytest.approx(v, rel=1e-6) for k, v in want.items()), (got, want)
    assert scalars(os.path.join(board, "hparams"))[("hparam/best_test_return", 0)] == \
        pytest.approx(float(members[m]["best_test_return"]), rel=1e-6)


def test_cli_no_pad_refuses_uneven_members(background):
  _, text = _wait(background, "no_pad", rc=2)
  lines = [ln for ln in text.splitlines() if ln.startswith("jaxnaf-sweep: error:")]
  assert len(lines) == 1 and "3 members do not split evenly over 2 devices" in lines[0], text
  assert "Traceback" not in text


@pytest.mark.parametrize("devices,threads", [("2", "flags1"), ("2", "auto")])
def test_configure_cpu_makes_the_devices_it_says(devices, threads):
  """jaxnaf-sweep's CPU setup, in a fresh process: the host device count survives the
  threading flags (a bare token in XLA_FLAGS once ended XLA's parse before it)."""
  code = (f"from jaxnaf.infra import runtime; n = runtime.configure_cpu({devices!r}, "
          f"{threads!r}); import jax; print(n, len(jax.devices()))")
  env = _env()
  env.pop("XLA_FLAGS", None)
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.split()[-2:] == [devices, devices], out.stdout


def test_time_limit_stops_after_a_tested_chunk(swept):
  """time_limit_s=0 ends the run after chunk 1, tested there: the same numbers as the
  full run's first chunk."""
  sw, _, hist = swept
  _, h1 = sweep.run(sw, CHUNKS, time_limit_s=0.0)
  assert len(h1.metrics["episodes"]) == 1 and h1.test_returns.shape == (1, 4)
  np.testing.assert_array_equal(h1.eval_episodes, hist.eval_episodes[:1])
  np.testing.assert_array_equal(h1.test_returns[0], hist.test_returns[0])


def test_cli_time_limit_writes_the_episodes_done_and_resume_trains_on(background):
  """--time-limit 0 stops after chunk 1 with its results written and the status
  "time-limit"; --resume (another limit, given again) trains on to the end, and its tests
  equal the uninterrupted "cli" sweep's (the same members, sharded there)."""
  run_dir, text = _wait(background, "limit")
  assert f"time limit: stopped after 1/{CHUNKS} chunks (1 episodes)" in text, text[-3000:]
  info = json.load(open(os.path.join(run_dir, "sweep.json")))
  assert info["status"] == "time-limit"
  assert info["programs"][0]["stopped_at_time_limit"] and info["programs"][0]["episodes_done"] == 1
  assert len(list(csv.DictReader(open(os.path.join(run_dir, "members.csv"))))) == 3
  evals = list(csv.DictReader(open(os.path.join(run_dir, "evals.csv"))))
  assert len(evals) == 3 and {float(e["episodes"]) for e in evals} == {1.0}

  out = subprocess.run([sys.executable, "-m", "jaxnaf.cli.sweep", "--resume", run_dir,
                        "--time-limit", "1e9"], capture_output=True, text=True, timeout=600,
                       env=_env(XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
                                + " --xla_force_host_platform_device_count=2"))
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  assert "resumed at chunk 1 of 3" in out.stdout, out.stdout[-2000:]
  info = json.load(open(os.path.join(run_dir, "sweep.json")))
  assert info["status"] == "complete" and not info["programs"][0]["stopped_at_time_limit"]
  full, _ = _wait(background, "cli")
  got, want = (sorted((int(e["member"]), float(e["episodes"]), float(e["test_return"]))
                      for e in csv.DictReader(open(os.path.join(d, "evals.csv"))))
               for d in (run_dir, full))
  assert [g[:2] for g in got] == [w[:2] for w in want] and len(got) == 3 * CHUNKS
  np.testing.assert_allclose([g[2] for g in got], [w[2] for w in want], rtol=1e-5)


@pytest.mark.parametrize("args,needle", [
    (["--lr", "1e-3,-1"], "lr: must be > 0, got -1.0"),
    (["--noise", "0.1,x"], "noise_scale: expected a number, got 'x'"),
    (["--hidden", "16,16:8,q"], "hidden: expected comma-separated positive layer widths"),
    (["--batch-norm", "on,maybe"], "batch_norm: expected on/off"),
    (["--env", "nope"], "env: unknown environment 'nope'"),
    (["--seeds", "0"], "seeds: needs a count >= 1"),
    (["--seeds", "1,1"], "seeds: repeated seed"),
    (["--random", "4", "--lr", "1e-3,1e-2"], "lr: with --random give a range lo:hi"),
    (["--devices", "2", "--threads", "1"], "threads: '1' pins the process to one core"),
])
def test_cli_bad_input_one_line_exit_2(args, needle, capsys):
  from jaxnaf.cli import sweep as sweep_cli

  base = [] if "--devices" in args else ["--devices", "1", "--threads", "auto"]
  assert sweep_cli.main(base + args) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("jaxnaf-sweep: error: ") and needle in err[0], err


def test_cli_plan_static_programs_and_random():
  """Static comma lists become separate programs; --random draws settings; --noise aliases."""
  from jaxnaf.cli import sweep as sweep_cli

  p = sweep_cli.build_parser()
  pl = sweep_cli.plan(p.parse_args(["--env", "inverted_pendulum", "--batch-norm", "on,off",
                                    "--hidden", "32,32:16", "--lr", "1e-4,1e-3,1e-2",
                                    "--noise", "0.1,0.3,1.0", "--seeds", "5"]))
  assert len(pl.configs) == 4 and pl.static_swept == ["hidden", "batch_norm"]
  assert {(c.batch_norm, c.hidden) for c in pl.configs} == {
      (True, (32, 32)), (True, (16,)), (False, (32, 32)), (False, (16,))}
  assert len(pl.settings) == 9 and pl.hp_swept == ["lr", "noise_scale"]
  assert pl.seeds == [0, 1, 2, 3, 4] and pl.episodes == 60  # inverted_pendulum's default
  pl = sweep_cli.plan(p.parse_args(["--random", "6", "--lr", "1e-4:1e-2", "--tau", "0.01",
                                    "--seeds", "3,9"]))
  assert len(pl.configs) == 1 and len(pl.settings) == 6 and pl.hp_swept == ["lr"]
  assert all(h.tau == 0.01 and 1e-4 <= h.lr <= 1e-2 for h in pl.settings)
  assert pl.seeds == [3, 9]


# --- helpers with known answers (no compile) -------------------------------------------


def test_grid_members_and_padding():
  g = sweep.grid(lr=[1e-4, 1e-3, 1e-2], noise_scale=[0.1, 0.3, 1.0])
  assert len(g) == 9
  assert (g[0].lr, g[0].noise_scale, g[1].noise_scale, g[3].lr) == (1e-4, 0.1, 0.3, 1e-3)
  assert g[0].tau == HParams().tau  # the others stay at their defaults
  m = sweep.members(g, seeds=[0, 1, 2, 3, 4])
  assert m.n == 45 and m.hp.lr.shape == (45,) and m.hp.lr.dtype == np.float32
  np.testing.assert_array_equal(m.setting[:6], [0, 0, 0, 0, 0, 1])
  np.testing.assert_array_equal(m.seeds[:6], [0, 1, 2, 3, 4, 0])
  p = sweep.pad(m, 4)
  assert p.n == 48 and p.valid.sum() == 45 and not p.valid[45:].any()
  assert p.seeds[-1] == m.seeds[-1] and p.hp.lr[-1] == m.hp.lr[-1]
  assert sweep.pad(m, 5) is m  # 45 splits over 5


def test_static_grid_and_sample():
  cfgs = sweep.static_grid(CFG, batch_norm=[True, False], hidden=[(200, 200), (100, 100)])
  assert [(c.batch_norm, c.hidden) for c in cfgs] == [
      (True, (200, 200)), (True, (100, 100)), (False, (200, 200)), (False, (100, 100))]
  assert all(c.env == CFG.env for c in cfgs)
  s = sweep.sample(200, {"lr": (1e-4, 1e-2), "noise_scale": (0.1, 1.0)}, seed=3)
  lr = np.array([h.lr for h in s])
  assert lr.min() >= 1e-4 and lr.max() <= 1e-2
  # log-uniform: about half the draws below the geometric midpoint 1e-3
  assert 0.35 < np.mean(lr < 1e-3) < 0.65
  assert s == sweep.sample(200, {"lr": (1e-4, 1e-2), "noise_scale": (0.1, 1.0)}, seed=3)
  assert all(h.tau == HParams().tau for h in s)


@pytest.mark.parametrize("call,needle", [
    (lambda: sweep.grid(learning_rate=[1.0]), "learning_rate: not a HParams field"),
    (lambda: sweep.static_grid(CFG, width=[1]), "width: not a TrainConfig field"),
    (lambda: sweep.members([HParams(lr=-1.0)], [0]), "lr: must be > 0"),
    (lambda: sweep.members([HParams()], [1, 1]), "seeds: repeated seed"),
    (lambda: sweep.sample(3, {"lr": (0.0, 1.0)}), "lr: log-uniform range needs lo > 0"),
])
def test_bad_sweeps_raise(call, needle):
  with pytest.raises(ValueError, match=needle):
    call()


def test_mean_ci():
  m, h = report.mean_ci([1.0, 2.0, 3.0])
  assert m == 2.0 and h == pytest.approx(4.302653 / np.sqrt(3), rel=1e-5)  # t_{.975, 2}
  assert report.mean_ci([4.0])[0] == 4.0 and np.isnan(report.mean_ci([4.0])[1])
  assert report.mean_ci([np.nan, 1.0, 3.0])[0] == 2.0


def test_vmapped_and_grouped_members_match_the_loop(swept):
  """member_batch only changes how members are batched: all 4 vmapped, or in groups of 2,
  trains what the CPU default (a loop over members) trains."""
  sw, state, hist = swept
  assert sw.member_batch == 1  # "auto" on a CPU device
  for b in (4, 2):
    other = sweep.make(sw.trainer, sw.members, mesh=None, member_batch=b)
    assert other.member_batch == b
    s2, h2 = sweep.run(other, CHUNKS)
    for a, c in zip(jax.tree.leaves(state.learner.params), jax.tree.leaves(s2.learner.params)):
      np.testing.assert_allclose(a, c, **PARAMS_TOL)
    np.testing.assert_allclose(hist.test_returns, h2.test_returns, rtol=1e-5)
    np.testing.assert_array_equal(state.env_steps, s2.env_steps)
    np.testing.assert_array_equal(state.learner.updates, s2.learner.updates)



def test_members_are_tested_as_they_are_trained(swept):
  """The test episodes loop over members where train_step does (member_batch 1, the CPU
  default: vmapped MJX steps run far slower there) and are vmapped where it vmaps: the
  eval program's outermost loop runs over the members, their groups, or (all vmapped) the
  episodes."""
  sw, state, _ = swept
  tr = trainer.make(TrainConfig(**{**CFG_KW, "eval_episodes": 3}))  # 3 episodes: 1 loop each

  def outer_loops(b):
    other = sweep.make(tr, sw.members, mesh=None, member_batch=b)
    (call,) = jax.make_jaxpr(lambda s: other.evaluate(s, 0))(state).eqns  # the jitted eval
    return [e.params["length"] for e in call.params["jaxpr"].eqns
            if e.primitive.name == "scan"]

  assert outer_loops(1) == [sw.members.n]  # the members, the episodes inside each
  assert outer_loops(4) == [3]  # the episodes, the 4 members vmapped inside
  assert outer_loops(2) == [2]  # 2 groups of 2, vmapped within

@pytest.mark.parametrize("b", [0, 3, 5, "many"])
def test_bad_member_batch_is_named(swept, b):
  with pytest.raises(ValueError, match=r"^member_batch: expected 'auto' or an int in \[1, 4\]"):
    sweep.make(swept[0].trainer, swept[0].members, mesh=None, member_batch=b)


def test_each_member_is_tested_on_its_own_episode_count():
  """Where episodes end early, members finish different numbers of them by the same env
  step: History, the best/episodes-to-5% metric and evals.csv's episodes are per member
  (once member 0's count stood for all)."""
  cfg = TrainConfig(env="inverted_pendulum", episodes_per_chunk=1, eval_every=1)
  rates = np.array([1.0, 3.0, 10.0], np.float32)  # episodes per chunk, per member
  returns = np.array([[1.0, 2.0, 5.0], [3.0, 2.0, 1.0], [0.0, 4.0, 4.0]])  # [K, N]

  def step(state):
    c = state + 1
    return c, {"episodes": rates * c, "env_steps": np.full(3, 100.0 * c, np.float32)}

  sw = types.SimpleNamespace(
      trainer=types.SimpleNamespace(cfg=cfg), init=lambda: 0, compile=lambda s: step,
      evaluate=lambda s, chunk: returns[chunk][:, None],
      members=types.SimpleNamespace(valid=np.ones(3, bool)))
  _, hist = sweep.run(sw, 3)
  np.testing.assert_array_equal(hist.eval_episodes, np.outer([1, 2, 3], rates))
  np.testing.assert_array_equal(hist.eval_env_steps, [100, 200, 300])
  best, at = sweep.member_summary(hist)
  np.testing.assert_array_equal(best, [3.0, 4.0, 5.0])
  np.testing.assert_array_equal(at, [2.0, 9.0, 10.0])  # on each member's own clock


def test_cli_plot_takes_members_with_their_own_episode_counts(tmp_path):
  """curves.png where two members tested at the same steps had done 2 and 7 episodes."""
  from jaxnaf.infra import sweep_report

  pl = types.SimpleNamespace(static_swept=[], hp_swept=["lr"], seeds=[0, 1])
  rows = [dict(program=0, setting=0, member=m, episodes=float(e), test_return=float(y))
          for m, eps in ((0, (1, 2)), (1, (1, 7))) for e, y in zip(eps, (1.0, 2.0))]
  path = tmp_path / "curves.png"
  sweep_report.plot(str(path), pl, rows, [dict(program=0, setting=0, lr=1e-3)])
  assert path.stat().st_size > 0

