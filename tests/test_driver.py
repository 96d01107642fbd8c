"""The one chunk loop (`jaxnaf.training.driver`): its test schedule, time limit, stop rule and
checkpoint cadence, on a stand-in step (nothing compiles), and the shared test keys."""

import time

import jax
import numpy as np

from jaxnaf.config import EVAL_KEY_OFFSET
from jaxnaf.training import driver


def step(state):
  """A stand-in chunk: the state counts chunks."""
  return state + 1, {"chunk": np.float32(state)}


def drive(pr, plan, stop=lambda: False, clock=None):
  """driver.run over `step`: (state, outcome, tested chunks, logged chunks, saves)."""
  tested, logged, saves = [], [], []

  def on_chunk(chunk, m, test):
    assert m["chunk"] == chunk and (test is not None) == (chunk in tested)
    logged.append(chunk)

  state, out = driver.run(step, pr.chunk, pr, plan, on_chunk=on_chunk, stop=stop,
                          test=lambda st, c: tested.append(c) or np.ones(2),
                          save=lambda st, final: saves.append((st, final)), clock=clock)
  return state, out, tested, logged, saves


def test_schedule_tests_every_eval_every_episodes_and_the_last_chunk():
  """Chunks of 2 episodes, a test every 5: after episodes 2 (the first chunk), 8, 14, and
  the last chunk (16); the final save once, at the end."""
  pr = driver.Progress()
  state, out, tested, logged, saves = drive(pr, driver.Plan(8, 2, 5))
  assert tested == [0, 3, 6, 7] and logged == list(range(8))
  assert state == 8 and pr.chunk == 8 and out.complete and out.metrics["chunk"] == 7
  assert saves == [(8, True)]


def test_a_resumed_loop_tests_and_saves_where_the_whole_one_does():
  """Stopped after chunk 3 (stop() is asked before every chunk) and continued from its
  Progress, the loop tests the same chunks as uninterrupted; checkpoints every 2 chunks
  and one at each session's end, never twice at the same chunk."""
  plan = driver.Plan(9, 1, 3, checkpoint_every=2)
  whole = drive(driver.Progress(), plan)
  pr = driver.Progress()
  first = drive(pr, plan, stop=lambda: pr.chunk >= 4)
  assert first[1].stopped and not first[1].complete and pr.chunk == 4
  assert first[4] == [(2, False), (4, False)]  # the stop's final save coincides with 4
  second = drive(pr, plan)
  assert first[2] + second[2] == whole[2] == [0, 3, 6, 8]
  assert first[3] + second[3] == whole[3]
  assert second[4] == [(6, False), (8, False), (9, True)]
  assert whole[4] == [(2, False), (4, False), (6, False), (8, False), (9, True)]


def test_time_limit_stops_after_a_tested_chunk_without_moving_the_schedule():
  """A limit already passed ends the session after its first chunk, tested there; the
  extra test leaves next_eval as it was, so the resumed session tests on schedule."""
  pr = driver.Progress(chunk=1, next_eval=4)
  _, out, tested, logged, saves = drive(pr, driver.Plan(10, 1, 3, time_limit_s=1e-12))
  assert out.out_of_time and not out.stopped and tested == [1] and logged == [1]
  assert pr.next_eval == 4 and saves == [(2, True)]
  _, out, tested, _, _ = drive(pr, driver.Plan(10, 1, 3))
  assert out.complete and tested == [3, 6, 9]


def test_stopped_before_any_chunk_still_saves_once():
  pr = driver.Progress()
  state, out, tested, logged, saves = drive(pr, driver.Plan(3, 1, 1), stop=lambda: True)
  assert out.stopped and out.metrics is None and tested == logged == []
  assert saves == [(0, True)]


def test_clock_counts_sessions_and_leaves_out_what_is_excluded():
  clock = driver.Clock(before=100.0)
  with clock.excluded():
    time.sleep(0.05)
  assert clock.session() < 0.04 and 100.0 <= clock.total() < 100.04


def test_test_key_is_the_offset_stream_folded_with_the_chunk():
  want = jax.random.fold_in(jax.random.PRNGKey(7 + EVAL_KEY_OFFSET), 3)
  np.testing.assert_array_equal(driver.test_key(7, 3), want)
