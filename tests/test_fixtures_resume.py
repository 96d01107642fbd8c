"""Run directories written by an earlier version resume and finish as the uninterrupted run
did: tests/fixtures holds a jaxnaf-train run and a jaxnaf-sweep run (lqr, tests/
crash_points.py's tiny TRAIN and SWEEP configurations), each killed part way, and a copy of
each is resumed here.

How the fixtures were made (with the code of Dec 2026, before the package was laid out by
layer): `JAXNAF_CRASH_AT=10 jaxnaf-train <crash_points.TRAIN> --run-dir D` (killed at the
metrics row after checkpoint 4 of 6; checkpoint 2 then deleted, as resume reads only the
last) and `JAXNAF_CRASH_AT=5 jaxnaf-sweep <crash_points.SWEEP> --run-dir D` (killed just
before checkpoint 4 of 4, so checkpoint 2 is the one resumed); .lock removed from both.
The expected numbers are those of the uninterrupted runs of the same commands with that
same code (summary.json and summary.csv of `crash_points.points("train"|"sweep", D)`, run
outside pytest), on an AVX2 CPU (Zen 3). The resumes run with XLA's default flags, as a
user's would: the suite's fast-compile flags (conftest.TEST_XLA_FLAGS) round differently.
Counts must match exactly and returns to conftest.assert_pinned's 1e-3 (relative): on
another CPU (AVX-512's dot orders) the same resume rounds a few ulps apart, where a resume
that lost or repeated anything (replay, PRNG, optimiser state) moves the first digits.
"""

from __future__ import annotations

import csv
import json
import os
import shutil

import crash_points
from conftest import TEST_XLA_FLAGS, assert_pinned

FIXTURES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures")

# summary.json of the uninterrupted train run: 6 episodes of 20 steps.
TRAIN = {"episodes": 6.0, "env_steps": 120.0, "updates": 113.0, "skipped_updates": 0.0,
         "first_test_return": -27.988412857055664, "final_test_return": -89.16607666015625,
         "best_test_return": -27.988412857055664, "diverged": False}
# summary.csv of the uninterrupted sweep: member -> (lr, best, final test return).
SWEEP = {"0": ("0.001", "-26.640628814697266", "-199.99742126464844"),
         "1": ("0.003", "-27.50780487060547", "-172.91513061523438")}


def _resume(command: str, name: str, tmp_path) -> str:
  run_dir = str(tmp_path / name)
  shutil.copytree(os.path.join(FIXTURES, name), run_dir)
  flags = os.environ.get("XLA_FLAGS", "").replace(TEST_XLA_FLAGS, "").strip()
  p = crash_points._run(command, ["--resume", run_dir, "--quiet"], {"XLA_FLAGS": flags})
  assert p.returncode == 0, p.stderr[-2000:]
  return run_dir


def test_train_run_resumes_to_the_uninterrupted_numbers(tmp_path):
  run_dir = _resume("train", "train-lqr-stopped", tmp_path)
  with open(os.path.join(run_dir, "summary.json")) as f:
    summary = json.load(f)
  exact = [k for k, v in TRAIN.items() if not k.endswith("_return")]
  assert {k: summary[k] for k in exact} == {k: TRAIN[k] for k in exact}
  returns = [k for k in TRAIN if k.endswith("_return")]
  assert_pinned([summary[k] for k in returns], [TRAIN[k] for k in returns], "train resume")
  with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
    assert len(list(csv.DictReader(f))) == 6


def test_sweep_resumes_to_the_uninterrupted_numbers(tmp_path):
  run_dir = _resume("sweep", "sweep-lqr-stopped", tmp_path)
  with open(os.path.join(run_dir, "sweep.json")) as f:
    assert json.load(f)["status"] == "complete"
  with open(os.path.join(run_dir, "summary.csv"), newline="") as f:
    got = {r["member"]: (r["lr"], r["best_test_return"], r["final_test_return"])
           for r in csv.DictReader(f)}
  assert {m: v[0] for m, v in got.items()} == {m: v[0] for m, v in SWEEP.items()}
  assert_pinned([float(x) for m in sorted(got) for x in got[m][1:]],
                [float(x) for m in sorted(SWEEP) for x in SWEEP[m][1:]], "sweep resume")
