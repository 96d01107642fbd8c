"""jaxnaf-eval and rendering: a tiny run's last test is replayed exactly from its
checkpoint and rendered headlessly to an mp4 that decodes back to one frame per step; a
suite task renders too; bad input is one line."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from tiny import TINY

from jaxnaf.cli import eval as eval_cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import render
from jaxnaf.training import trainer


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  before = jax.config.jax_numpy_rank_promotion
  jax.config.update("jax_numpy_rank_promotion", "allow")
  yield
  jax.config.update("jax_numpy_rank_promotion", before)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
  """3 episodes, a checkpoint after each; tests after chunks 1 and 3."""
  d = tmp_path_factory.mktemp("eval") / "run"
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *TINY, "--episodes", "3",
                      "--checkpoint-every", "1", "--run-dir", str(d)], capture_output=True,
                     text=True, timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  return d


def _frames_differ(frames):
  return float(np.abs(frames.astype(float) - frames[:1].astype(float)).max()) > 0


def test_eval_replays_the_last_test_and_renders_it(run_dir, tmp_path):
  video = tmp_path / "v.mp4"
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.eval", str(run_dir), "--last-test",
                      "--video", str(video)], capture_output=True, text=True, timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  assert not p.stderr.strip(), p.stderr  # no library warnings either
  summary = json.loads((run_dir / "summary.json").read_text())
  out = json.loads((run_dir / "eval.json").read_text())
  assert out["checkpoint"] == 3 and out["episodes"] == 2
  assert out["mean_return"] == pytest.approx(summary["final_test_return"], abs=1e-5)
  length = out["episode_lengths"][0]
  assert 1 <= length <= 20 and out["video_frames"] == length
  frames = render.read_video(str(video))
  assert frames.shape == (length, 240, 320, 3) and _frames_differ(frames)
  assert "test return" in p.stdout and f"{length} frames of 1 episode" in p.stdout


def test_eval_with_a_fresh_key(run_dir, capsys):
  rc = eval_cli.main([str(run_dir), "--checkpoint", "2", "--episodes", "3", "--seed", "7",
                      "--threads", "auto"])
  assert rc == 0
  out = json.loads((run_dir / "eval.json").read_text())
  assert out["checkpoint"] == 2 and len(out["returns"]) == 3 and out["key"] == "PRNGKey(7)"
  assert "from PRNGKey(7)" in capsys.readouterr().out


@pytest.mark.parametrize("args,needle", [
    (["NOPE"], "run_dir: no run directory"),
    (["RUN", "--checkpoint", "9"], "checkpoint: RUN has checkpoints 1, 2, 3, not 9"),
    (["RUN", "--checkpoint", "2", "--last-test"], "last-test: checkpoint 2 was not written "
                                                 "right after a test"),
    (["RUN", "--episodes", "0"], "episodes: must be >= 1, got 0"),
    (["RUN", "--seed", "-3"], "seed: must be an integer in"),
])
def test_bad_input_is_one_line_exit_2(run_dir, tmp_path, capsys, args, needle):
  args = [str(run_dir) if a == "RUN" else str(tmp_path / a) if a == "NOPE" else a
          for a in args]
  needle = needle.replace("RUN", str(run_dir))
  assert eval_cli.main([*args, "--threads", "auto"]) == 2
  lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("jaxnaf-eval")]
  assert len(lines) == 1 and needle in lines[0], lines


@pytest.fixture(scope="module")
def reacher3():
  """A suite task's trainer, an untrained state and 2 recorded test episodes of key 4."""
  cfg = TrainConfig(env="reacher3", horizon=12, hidden=(16, 16), buffer_capacity=100,
                    batch_size=8, eval_episodes=2)
  tr = trainer.make(cfg)
  state = jax.jit(tr.init)(jax.random.PRNGKey(0), HParams())
  key = jax.random.PRNGKey(4)
  return tr, state, key, jax.device_get(jax.jit(tr.record, static_argnums=2)(state, key, 2))


def test_record_equals_evaluate_for_the_same_key(reacher3):
  tr, state, key, rec = reacher3
  np.testing.assert_allclose(rec["returns"], jax.jit(tr.evaluate)(state, key), rtol=1e-6)
  assert tr.task.success is None and not rec["success"].any()  # reacher3 has no test


def test_a_suite_task_renders_one_frame_per_step(reacher3, tmp_path):
  tr, _, _, rec = reacher3
  q, running, goal = rec["q"], rec["running"], rec["goal"]
  assert q.shape == (2, 12, tr.task.mj_model.nq) and running.all()  # never terminates
  frames = render.frames(tr.task, q[0], goal[0])
  assert frames.shape == (12, 240, 320, 3) and frames.dtype == np.uint8
  assert _frames_differ(frames) and frames.std() > 1  # the arm moves; not a blank image
  # The episode's target (x's last two entries, fixed per episode) is drawn in red.
  assert np.all(goal[0] == goal[0, :1]) and np.abs(goal[0, 0, :2]).max() > 0
  red = (frames[..., 0] > 150) & (frames[..., 1] < 80) & (frames[..., 2] < 80)
  assert red.sum(axis=(1, 2)).min() > 10
  plain = render.frames(tr.task, q[0])
  red_plain = (plain[..., 0] > 150) & (plain[..., 1] < 80) & (plain[..., 2] < 80)
  assert red_plain.sum() == 0
  path = str(tmp_path / "r.mp4")
  render.write_video(path, frames, render.fps(tr.task))
  assert render.read_video(path).shape == frames.shape
  assert os.listdir(tmp_path) == ["r.mp4"]  # no temporary file left


def test_bad_positions_are_refused(reacher3):
  with pytest.raises(ValueError, match=r"^q: expected \[T, 3\] positions, got shape \(4, 2\)"):
    render.frames(reacher3[0].task, np.zeros((4, 2)))


def test_train_video_every_writes_every_kth_test(tmp_path):
  """Tests after chunks 1, 4, 7; --video-every 2: the first and the third."""
  run_dir = tmp_path / "run"
  p = subprocess.run([sys.executable, "-m", "jaxnaf.cli.train", *TINY, "--episodes", "7",
                      "--video-every", "2", "--run-dir", str(run_dir)], capture_output=True,
                     text=True, timeout=600)
  assert p.returncode == 0, p.stderr[-3000:]
  names = sorted(os.listdir(run_dir / "videos"))
  assert len(names) == 2 and all(n.startswith("episode-") and n.endswith(".mp4") for n in names)
  for n in names:
    frames = render.read_video(str(run_dir / "videos" / n))
    assert 1 <= len(frames) <= 20 and frames.shape[1:] == (240, 320, 3)
  assert "videos: 2 in" in p.stdout
  assert json.loads((run_dir / "config.json").read_text())["run"]["video_every"] == 2


def test_success_tests_of_the_suite_tasks():
  """canada2d's puck, the grippers' block: within SUCCESS of the target at T (their module
  docstrings), on hand-made final states x."""
  import jax.numpy as jnp

  from jaxnaf.envs.suite import canada2d, gripper, gripper_mobile

  x = jnp.zeros(10).at[2:4].set(jnp.array([0.3, 0.1])).at[8:10].set(jnp.array([0.3, 0.14]))
  assert bool(canada2d.TASK.success(x)) and not bool(canada2d.TASK.success(x.at[3].set(0.0)))
  g = jnp.asarray(gripper.TARGET)
  x = jnp.zeros(14).at[4:6].set(g + 0.005)
  assert bool(gripper.TASK.success(x)) and not bool(gripper.TASK.success(x.at[5].add(0.02)))
  g = jnp.asarray(gripper_mobile.TARGET)
  x = jnp.zeros(16).at[5:7].set(g - 0.005)
  assert bool(gripper_mobile.TASK.success(x))
  assert not bool(gripper_mobile.TASK.success(x.at[5].add(0.05)))
