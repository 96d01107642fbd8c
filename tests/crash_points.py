"""A crash at every write point: kill a tiny jaxnaf-train or jaxnaf-sweep at each write it
makes to its run directory, recover, and compare with the uninterrupted run.

    python tests/crash_points.py --command train      # every point of the train run
    python tests/crash_points.py --command sweep --points 3,7

The command's writes pass `rundir.write_point` (the claim of the directory, each atomic
file's write and rename, each metrics.csv row, each checkpoint). A first, uninterrupted
run logs them ($JAXNAF_CRASH_LOG); then for each point k a fresh run is killed there
($JAXNAF_CRASH_AT=k: SIGKILL, no clean-up) and recovered as a user would: `--resume`,
or, where the resume says there is nothing to resume (killed before the first
checkpoint or before the run directory held a run), the original command again. The
recovered run must equal the uninterrupted one: metrics rows and summary (timings
aside), every results table byte for byte, saved parameters and the final checkpoint's
leaves; and no directory may ever say "complete" (sweep.json) over a missing file, also
right after the kill. Exit 0 when every point survived.

tests/test_crash_points.py runs a few of the points in the suite.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")
sys.path[:0] = [HERE, SRC]

from tiny import TINY  # noqa: E402

from jaxnaf.cli import sweep as sweep_cli  # noqa: E402
from jaxnaf.infra import rundir, sweep_report  # noqa: E402
from jaxnaf.training import checkpoint  # noqa: E402

# 6 chunks, a checkpoint every 2 and 2 kept: the third save prunes the first.
TRAIN = [*TINY, "--episodes", "6", "--checkpoint-every", "2", "--keep-checkpoints", "2"]
# One program of 2 settings, its parameters saved: every results file a sweep writes.
SWEEP = ["--env", "lqr", "--horizon", "20", "--buffer-capacity", "300", "--batch-size", "16",
         "--hidden", "16,16", "--updates-per-step", "1", "--eval-episodes", "2",
         "--eval-every", "2", "--episodes", "4", "--seeds", "1", "--lr", "1e-3,3e-3",
         "--checkpoint-every", "2", "--save-params", "--quiet", "--devices", "1"]
MODULE = {"train": "jaxnaf.cli.train", "sweep": "jaxnaf.cli.sweep"}
ARGV = {"train": TRAIN, "sweep": SWEEP}
# Columns that time the run: they differ between any two runs.
TIMED = {"wall_s", "env_steps_per_s", "run_dir"}
# What the resume of a directory that holds no run yet says: recover by starting again.
NOTHING_TO_RESUME = ("no checkpoint in", "has no config.json", "no run directory",
                     "has no sweep.json")


def _run(command: str, argv: list[str], env_extra: dict | None = None, timeout: int = 900):
  env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
  env.pop(rundir.CRASH_AT, None)
  env.pop(rundir.CRASH_LOG, None)
  env.update(env_extra or {})
  return subprocess.run([sys.executable, "-m", MODULE[command], *argv], capture_output=True,
                        text=True, env=env, timeout=timeout)


def points(command: str, run_dir: str) -> tuple[list[str], subprocess.CompletedProcess]:
  """The uninterrupted run into `run_dir`: (its write points in order, the process)."""
  log = f"{run_dir}.points"
  p = _run(command, [*ARGV[command], "--run-dir", run_dir], {rundir.CRASH_LOG: log})
  if p.returncode:
    raise RuntimeError(f"the uninterrupted {command} run failed:\n{p.stderr[-3000:]}")
  with open(log) as f:
    names = [line.split(" ", 1)[1].strip() for line in f]
  os.remove(log)
  return names, p


def false_completes(command: str, run_dir: str) -> list[str]:
  """The files a 'complete' claim in `run_dir` vouches for and that are missing."""
  if command != "sweep":
    return []
  try:
    with open(os.path.join(run_dir, "sweep.json")) as f:
      saved = json.load(f)
  except (OSError, ValueError):
    return []
  if saved.get("status") != "complete":
    return []
  args = sweep_cli.build_parser().parse_args(saved["argv"])
  return sweep_report.missing_outputs(run_dir, args, len(saved["programs"]))


def recover(command: str, run_dir: str) -> list[subprocess.CompletedProcess]:
  """--resume, or the original command where there is nothing to resume yet."""
  p = _run(command, ["--resume", run_dir, "--quiet"])
  if p.returncode == 2 and any(s in p.stderr for s in NOTHING_TO_RESUME):
    return [p, _run(command, [*ARGV[command], "--run-dir", run_dir])]
  return [p]


def _csv(path: str) -> list[dict]:
  with open(path, newline="") as f:
    return [{k: v for k, v in r.items() if k not in TIMED} for r in csv.DictReader(f)]


def _json(path: str, drop=TIMED) -> dict:
  with open(path) as f:
    return {k: v for k, v in json.load(f).items() if k not in drop}


def _leaves(run_dir: str) -> dict:
  return checkpoint.read(run_dir)[0]


def differences(command: str, ref: str, got: str) -> list[str]:
  """What `got` lost or changed against the uninterrupted `ref` ([] if nothing)."""
  out = []

  def same(what, a, b):
    if a != b:
      out.append(what)

  def same_leaves(what, a_dir, b_dir):
    try:
      a, b = _leaves(a_dir), _leaves(b_dir)
    except checkpoint.CheckpointError as e:
      out.append(f"{what}: {e}")
      return
    if a.keys() != b.keys() or any(not np.array_equal(a[k], b[k], equal_nan=True) for k in a):
      out.append(what)

  if command == "train":
    for name in ("metrics.csv", "summary.json", "curve.png", "config.json"):
      if not os.path.isfile(os.path.join(got, name)):
        out.append(f"{name} missing")
    if out:
      return out
    same("metrics.csv rows", _csv(os.path.join(ref, "metrics.csv")),
         _csv(os.path.join(got, "metrics.csv")))
    same("summary.json", _json(os.path.join(ref, "summary.json")),
         _json(os.path.join(got, "summary.json")))
    cfg = lambda d: {k: v for k, v in _json(os.path.join(d, "config.json")).items()  # noqa: E731
                     if k in ("config", "hparams", "run")}
    same("config.json", cfg(ref), cfg(got))
    same("checkpoint steps", checkpoint.steps(ref), checkpoint.steps(got))
    same_leaves("final checkpoint leaves", ref, got)
    return out
  names = list(sweep_report.OUTPUTS) + ["params-0.npz", "sweep.json"]
  out += [f"{n} missing" for n in names if not os.path.isfile(os.path.join(got, n))]
  if out:
    return out
  for name in ("members.csv", "evals.csv", "summary.csv", "results.csv", "results.md"):
    with open(os.path.join(ref, name), "rb") as a, open(os.path.join(got, name), "rb") as b:
      same(name, a.read(), b.read())
  a, b = np.load(os.path.join(ref, "params-0.npz")), np.load(os.path.join(got, "params-0.npz"))
  if sorted(a) != sorted(b) or any(not np.array_equal(a[k], b[k]) for k in a):
    out.append("params-0.npz")
  def rec(d):  # the command names its run directory; programs hold timings
    r = _json(os.path.join(d, "sweep.json"), drop=("programs", "versions", "command"))
    i = r["argv"].index("--run-dir")
    return dict(r, argv=r["argv"][:i] + r["argv"][i + 2:])
  same("sweep.json", rec(ref), rec(got))
  same("checkpoint steps", checkpoint.steps(os.path.join(ref, "program-0")),
       checkpoint.steps(os.path.join(got, "program-0")))
  same_leaves("final checkpoint leaves", os.path.join(ref, "program-0"),
              os.path.join(got, "program-0"))
  return out


def crash_at(command: str, k: int, ref: str, run_dir: str) -> list[str]:
  """Kills a fresh run at point k, recovers it, compares it with `ref`: the problems found
  ([] if the point survived)."""
  p = _run(command, [*ARGV[command], "--run-dir", run_dir], {rundir.CRASH_AT: str(k)})
  if p.returncode != -signal.SIGKILL:
    return [f"not killed at point {k} (exit {p.returncode}): {p.stderr[-500:]}"]
  problems = [f"'complete' over missing {', '.join(m)} after the kill"
              for m in [false_completes(command, run_dir)] if m]
  for q in recover(command, run_dir):
    if m := false_completes(command, run_dir):
      problems.append(f"'complete' over missing {', '.join(m)} after recovery")
  if q.returncode:
    return problems + [f"recovery exit {q.returncode}: {q.stderr.strip()[-500:]}"]
  return problems + differences(command, ref, run_dir)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--command", choices=sorted(MODULE), required=True)
  ap.add_argument("--points", default="", help="comma list of points (default: all)")
  ap.add_argument("--workdir", default="", help="where the runs go (default: a temp dir)")
  args = ap.parse_args(argv)
  work = args.workdir or tempfile.mkdtemp(prefix=f"crash-{args.command}-")
  ref = os.path.join(work, "ref")
  shutil.rmtree(ref, ignore_errors=True)
  os.makedirs(work, exist_ok=True)
  names, _ = points(args.command, ref)
  chosen = [int(k) for k in args.points.split(",")] if args.points else range(1, len(names) + 1)
  print(f"{args.command}: {len(names)} write points", flush=True)
  survived = 0
  for k in chosen:
    run_dir = os.path.join(work, f"k{k:03d}")
    shutil.rmtree(run_dir, ignore_errors=True)
    problems = crash_at(args.command, k, ref, run_dir)
    survived += not problems
    print(f"  {k:3d} {names[k - 1]:28s} {'survived' if not problems else '; '.join(problems)}",
          flush=True)
    if not problems:
      shutil.rmtree(run_dir, ignore_errors=True)
  print(f"{args.command}: {len(names)} write points found, {len(chosen)} crashed at, "
        f"{survived} survived, {len(chosen) - survived} lost", flush=True)
  return 0 if survived == len(chosen) else 1


if __name__ == "__main__":
  sys.exit(main())
