"""The commands as a new user meets them: --help and usage errors answered before jax
starts, grouped help with honest defaults and examples, "did you mean" for mistyped flags,
choices and tasks; one plain line (or one JSON object) per chunk when stdout is a file;
--env-steps and --episodes as lengths that mean what they say; a sweep table that shows
the final return, the first-test flag, the diverged members and its ranking; TensorBoard
and wandb (offline) reading what a run wrote."""

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from tiny import TINY

from jaxnaf import options
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli
from jaxnaf.config import TrainConfig
from jaxnaf.infra import runlog, sweep_report
from jaxnaf.training import driver

QUIET_TINY = [a for a in TINY if a != "--quiet"]


def _py(code: str) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        timeout=120)


@pytest.mark.parametrize("module", ["train", "sweep", "eval"])
def test_help_and_usage_errors_never_import_jax(module):
  """jax took 3-7 s to import before argparse ran: --help and a usage error now return
  without it (the figure: benchmarks/startup.py --help-only)."""
  code = (f"import sys\nfrom jaxnaf.cli import {module}\n"
          "for argv in (['--help'], ['--no-such-flag'], ['--env', 'antt']):\n"
          f"  try:\n    {module}.main(argv)\n  except SystemExit:\n    pass\n"
          "print('jax' in sys.modules, 'numpy' in sys.modules)")
  p = _py(code)
  assert p.stdout.splitlines()[-1] == "False False", p.stdout + p.stderr


@pytest.mark.parametrize("build", [cli.build_parser, sweep_cli.build_parser])
def test_help_is_grouped_with_honest_defaults_and_examples(build):
  text = build().format_help()
  for title, _ in options.GROUPS:
    assert f"\n{title}:" in text, title
  assert "\nexamples:\n" in text
  for bad in ("(default: )", "(default: True)", "(default: False)", "(default: None)"):
    assert bad not in text, bad
  flat = " ".join(text.split())
  assert "(default: on)" in flat and "(default: 200,200)" in flat
  if build is cli.build_parser:
    assert "--no-compile-cache do not use" in flat and "--quiet no progress bar" in flat
    assert text.startswith("usage: jaxnaf-train [--env ENV] [OPTION ...]\n")


def test_every_option_is_in_one_help_group():
  grouped = [n for _, names in options.GROUPS for n in names]
  assert sorted(grouped) == sorted(options.OPTIONS) and len(set(grouped)) == len(grouped)


@pytest.mark.parametrize("main,prog", [(cli.main, "jaxnaf-train"),
                                       (sweep_cli.main, "jaxnaf-sweep")])
@pytest.mark.parametrize("argv,needle", [
    (["--hiden", "8"], "unrecognized arguments: --hiden 8; did you mean --hidden?"),
    (["--expl", "ou"], "did you mean --exploration?"),
    (["--env", "halfcheeta"], "env: unknown environment 'halfcheeta'; did you mean "
                              "halfcheetah?"),
])
def test_did_you_mean(capsys, main, prog, argv, needle):
  assert main(argv) == 2
  err = capsys.readouterr().err
  assert len(err.splitlines()) == 1 and needle in err and err.startswith(prog), err


def test_did_you_mean_a_choice(capsys):
  assert cli.main(["--algo", "nf"]) == 2
  assert "invalid choice: 'nf' (choose from 'naf', 'ddpg'); did you mean naf?" in \
      capsys.readouterr().err
  with pytest.raises(ValueError, match="got 'dpg'; did you mean ddpg"):
    options.parse("algo", "dpg")


# --- budgets ----------------------------------------------------------------------------


def test_env_steps_is_a_length_in_whole_chunks():
  cfg = TrainConfig(env="lqr", env_steps=120)
  assert cfg.n_chunks(50) == 3 and cfg.episode_target() == 0  # 150 env steps: 3 chunks
  assert TrainConfig(env="lqr", env_steps=120, num_envs=2).n_chunks(50) == 2
  assert TrainConfig(env="lqr", episodes=7, episodes_per_chunk=2).n_chunks(50) == 4
  with pytest.raises(ValueError, match="env_steps: .* give one of them"):
    TrainConfig(env="lqr", env_steps=100, episodes=3).validate()


def _fake_step(per_chunk: float):
  """A compiled chunk's stand-in: `per_chunk` more real episodes each call."""
  def step(state):
    state = state + per_chunk
    return state, {"episodes": np.float32(state), "env_steps": np.float32(0)}
  return step


def test_real_episodes_end_the_run():
  """Where episodes end early a chunk holds many: --episodes 15 on a task whose chunks end
  7 episodes each is 3 chunks (21 episodes), not 15 chunks; the last is tested."""
  pr, tested, logged = driver.Progress(), [], []
  plan = driver.Plan(15, 1, 100, episodes=15)
  _, out = driver.run(_fake_step(7.0), 0.0, pr, plan,
                      test=lambda s, c: tested.append(c) or np.zeros(1),
                      on_chunk=lambda c, m, t: logged.append(c))
  assert logged == [0, 1, 2] and tested == [0, 2] and out.complete and pr.episodes == 21
  # A sweep's members: the run ends once every member has its episodes.
  pr = driver.Progress()
  step = lambda s: (s + 1, {"episodes": np.array([3.0, 1.0]) * (s + 1)})  # noqa: E731
  _, out = driver.run(step, 0, pr, driver.Plan(10, 1, 100, episodes=4), test=None,
                      on_chunk=lambda *a: None)
  assert pr.chunk == 4 and out.complete


def test_a_fixed_length_task_keeps_its_chunks():
  pr = driver.Progress()
  _, out = driver.run(_fake_step(2.0), 0.0, pr, driver.Plan(5, 2, 100, episodes=10),
                      test=None, on_chunk=lambda *a: None)
  assert pr.chunk == 5 and out.complete


# --- logs without a terminal ------------------------------------------------------------


def test_chunk_lines_in_a_file_and_jsonl(tmp_path, monkeypatch):
  """stdout a file (nohup): one unwrapped line per chunk, then the done line; with
  --log-format jsonl every line is a JSON object; --wandb (offline) logs the same
  scalars as TensorBoard into RUN_DIR/wandb."""
  wandb = pytest.importorskip("wandb", reason="the wandb extra (pip install jaxnaf[wandb])")
  env = dict(os.environ, WANDB_MODE="offline", WANDB_SILENT="true")
  log = tmp_path / "log"
  run = tmp_path / "run"
  with open(log, "w") as f:
    p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *QUIET_TINY, "--episodes", "4",
                        "--run-dir", str(run), "--wandb"], stdout=f,
                       stderr=subprocess.PIPE, text=True, timeout=600, env=env)
  assert p.returncode == 0, p.stderr
  lines = log.read_text().splitlines()
  chunks = [ln for ln in lines if " chunk " in ln]
  assert len(chunks) == 4, lines
  for i, ln in enumerate(chunks):
    assert f" chunk {i + 1}/4  episodes {i + 1}  env steps {20 * (i + 1)}  " in ln, ln
    assert " env-steps/s  train return " in ln and "  test return " in ln and len(ln) > 80
  assert chunks[0].split("test return ")[1] != "-" and chunks[1].endswith("test return -")
  assert lines[-1].startswith("done: lqr naf: best test return ")
  assert not any("\x1b" in ln for ln in lines)  # no terminal control codes
  offline = [d for d in os.listdir(run / "wandb") if d.startswith("offline-run-")]
  assert len(offline) == 1 and any(f.endswith(".wandb") for f in
                                   os.listdir(run / "wandb" / offline[0]))
  del wandb

  run2 = tmp_path / "run2"
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *QUIET_TINY, "--episodes", "4",
                      "--run-dir", str(run2), "--log-format", "jsonl"], capture_output=True,
                     text=True, timeout=600)
  assert p.returncode == 0, p.stderr
  events = [json.loads(ln) for ln in p.stdout.splitlines()]
  kinds = [e["event"] for e in events]
  assert kinds.count("chunk") == 4 and kinds[-1] == "done" and set(kinds) <= {
      "info", "chunk", "done"}
  chunk = [e for e in events if e["event"] == "chunk"]
  assert [e["env_steps"] for e in chunk] == [20, 40, 60, 80]
  assert chunk[0]["test_return"] is not None and "test_return" not in chunk[1]
  assert events[-1]["best_test_return"] == json.load(open(run2 / "summary.json"))[
      "best_test_return"]


def test_tensorboard_serves_a_runs_scalars(tmp_path):
  """`tensorboard --logdir RUN` (the viewers extra) starts and serves the scalars a run's
  RunLogger wrote."""
  pytest.importorskip("tensorboard", reason="the viewers extra (pip install jaxnaf[viewers])")
  from tensorboardX import SummaryWriter

  w = SummaryWriter(str(tmp_path / "run" / runlog.TB_DIR))
  for step in range(3):
    for k in ("test_return", "train_return", "loss"):
      w.add_scalar(runlog.tb_tag(k), float(step), step)
  w.close()
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  exe = os.path.join(os.path.dirname(sys.executable), "tensorboard")
  proc = subprocess.Popen([exe, "--logdir", str(tmp_path / "run"), "--port", str(port),
                           "--host", "127.0.0.1", "--load_fast", "false"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
  try:
    tags, deadline = None, time.time() + 90
    while time.time() < deadline and proc.poll() is None:
      try:
        url = f"http://127.0.0.1:{port}/data/plugin/scalars/tags"
        tags = json.load(urllib.request.urlopen(url, timeout=5))
        if tags.get("tb", {}):
          break
      except OSError:
        pass
      time.sleep(0.5)
    assert tags and {"test/return", "train/return", "train/loss"} <= set(tags["tb"]), tags
  finally:
    proc.terminate()
    proc.wait(timeout=30)


# --- the sweep table --------------------------------------------------------------------


def _plan():
  return sweep_report.Plan([TrainConfig(env="lqr")], [], [], ["lr"], [0, 1], 10)


def _member(setting, seed, lr, best, final, first_best=False, diverged=""):
  return {"program": 0, "setting": setting, "seed": seed, "lr": lr, "best_test_return": best,
          "final_test_return": final, "episodes_to_within_5pct_of_best": 1.0,
          "best_at_first_test": first_best, "diverged_at_chunk": diverged}


def test_the_sweep_table_cannot_mislead():
  """The issue's sweep: a setting that never beat its untrained policy (finals -4,590 and
  -66) ranked first on its best test alone, 95% intervals over 2 seeds without a word."""
  pl = _plan()
  rows = [_member(0, 0, 1e-3, -10.0, -4590.0, True), _member(0, 1, 1e-3, -12.0, -66.0, True),
          _member(1, 0, 1e-2, -20.0, -25.0), _member(1, 1, 1e-2, -30.0, -35.0, diverged=3)]
  res = sweep_report.tabulate(pl, rows)
  assert [r["lr"] for r in res] == [1e-3, 1e-2]  # ranked by the mean best test return
  assert res[0]["final_test_return_mean"] == -2328.0 and res[0]["best_at_first_test"] == 2
  assert res[1]["diverged"] == 1 and res[1]["diverged_seeds"] == "1"
  text = sweep_report.markdown(pl, res)
  head = text.splitlines()[0]
  assert "final test return" in head and "best at first test" in head and "diverged" in head
  row1, row2 = text.splitlines()[2:4]
  assert "-2328.0 ±" in row1 and "| 2 of 2 |" in row1 and row1.endswith("| - |")
  assert row2.endswith("| seed 1 |")
  assert sweep_report.RANKING in text
  assert "Warning: 2 of 2 settings have fewer than 3 seeds" in text
  assert "training never beat the first test in lr=0.001 (2 of 2 seeds)" in text
  assert "diverged members" in text and "lr=0.01 seed 1" in text
  three = sweep_report.markdown(pl, sweep_report.tabulate(pl, rows[2:3] + [
      _member(1, s, 1e-2, -20.0, -25.0) for s in (1, 2)]))
  assert "fewer than 3 seeds" not in three and "Warning" not in three


def test_a_resume_may_change_the_length_unit(tmp_path):
  """--resume RUN --env-steps N replaces the run's --episodes (and the other way round):
  one length, in the unit given last."""
  import dataclasses

  d = tmp_path / "run"
  d.mkdir()
  _, cfg, hp = cli.parse(TINY + ["--episodes", "6"])
  json.dump({"config": dataclasses.asdict(cfg), "hparams": hp._asdict()},
            open(d / "config.json", "w"))
  argv = ["--resume", str(d), "--env-steps", "200"]
  args, new, new_hp = cli.parse(argv)
  got, _ = cli.resumed_config(args, argv, new, new_hp)
  assert (got.episodes, got.env_steps) == (0, 200) and got.hidden == (16, 16)
  got.validate()
  argv = ["--resume", str(d), "--episodes", "9"]
  args, new, new_hp = cli.parse(argv)
  got, _ = cli.resumed_config(args, argv, new, new_hp)
  assert (got.episodes, got.env_steps) == (9, 0)


def test_a_sweeps_wandb_run_holds_every_members_scalars(tmp_path, monkeypatch):
  """jaxnaf-sweep --wandb: one wandb run, each member's TensorBoard scalars under its
  TensorBoard run's name (p0-m0001/test/return), offline into RUN_DIR/wandb."""
  pytest.importorskip("wandb", reason="the wandb extra (pip install jaxnaf[wandb])")
  monkeypatch.setenv("WANDB_MODE", "offline")
  monkeypatch.setenv("WANDB_SILENT", "true")
  board = runlog.SweepBoard(str(tmp_path), 0, 2)
  m = {"env_steps": np.array([50.0, 50.0]), "loss": np.array([1.0, np.nan])}
  got = board.scalars(m, np.array([-3.0, -4.0]))
  assert got == {"p0-m0000/train/env_steps": 50.0, "p0-m0000/train/loss": 1.0,
                 "p0-m0000/test/return": -3.0, "p0-m0001/train/env_steps": 50.0,
                 "p0-m0001/test/return": -4.0}
  board.finish([{"seed": 0}, {"seed": 1}], [{"best_test_return": 1.0,
                                             "final_test_return": 1.0}] * 2)
  tracker = runlog.Tracker(str(tmp_path), "sweep", {"command": "jaxnaf-sweep"})
  tracker.log(got, 50)
  tracker.finish()
  assert [d for d in os.listdir(tmp_path / "wandb") if d.startswith("offline-run-")]
