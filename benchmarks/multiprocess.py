"""A 16-member sweep as two processes (jax.distributed over gloo, one CPU device each,
each pinned to a core) against the same sweep in one process with two CPU devices
(`--devices 2`): aggregate env-steps/s of training (compile excluded, from each run's
sweep.json), the two layouts alternated in one run, --repeats times each (best kept).

    python benchmarks/multiprocess.py [--episodes 6] [--repeats 2] [--label TEXT] [--out PATH]

Both layouts train the same members to the same numbers (tests/test_multiprocess.py);
what differs is how the members' host-side numbers meet: in one process they are read
from its two devices, across processes each chunk's per-member metrics and tests are
gathered over gloo (a few hundred bytes) and every decision (stop, save) is agreed.
Writes benchmarks/results/cpu_multiprocess.json. Wants both cores idle; --label says under
what conditions it ran.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEP = ["--env", "lqr", "--seeds", "4", "--lr", "1e-4,3e-4,1e-3,3e-3", "--quiet",
         "--checkpoint-every", "0", "--threads", "flags1"]


def _port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _env():
  src = os.path.join(ROOT, "src")
  return dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _cmd(*args):
  return [sys.executable, "-m", "jaxnaf.cli.sweep", *args]


def _rate(run_dir: str) -> dict:
  with open(os.path.join(run_dir, "sweep.json")) as f:
    prog = json.load(f)["programs"][0]
  return {"aggregate_env_steps_per_s": prog["aggregate_env_steps_per_s"],
          "wall_s": prog["wall_s"], "compile_s": prog["compile_s"], "members": prog["members"],
          "devices": prog["devices"]}


def one_process(args, run_dir: str) -> dict:
  cmd = _cmd(*SWEEP, "--episodes", str(args.episodes), "--devices", "2", "--run-dir", run_dir)
  subprocess.run(cmd, check=True, env=_env(), capture_output=True, text=True)
  return _rate(run_dir) | {"command": " ".join(cmd[2:])}


def two_processes(args, run_dir: str) -> dict:
  launch = ["--coordinator", f"127.0.0.1:{_port()}", "--num-processes", "2"]
  procs = []
  for i in (0, 1):
    cmd = ["taskset", "-c", str(i)] + _cmd(*SWEEP, "--episodes", str(args.episodes),
                                          "--devices", "1", "--run-dir", run_dir, *launch,
                                          "--process-id", str(i))
    procs.append((cmd, subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True)))
  for cmd, p in procs:
    out, err = p.communicate()
    if p.returncode:
      raise SystemExit(f"multiprocess: {' '.join(cmd)} failed ({p.returncode}): {err[-2000:]}")
  return _rate(run_dir) | {"command": " ".join(procs[0][0][:3] + procs[0][0][5:])
                           + " (and --process-id 1 on core 1)"}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--episodes", type=int, default=6, help="episodes per member")
  p.add_argument("--repeats", type=int, default=2, help="runs per layout, alternated")
  p.add_argument("--label", default="", help="the conditions it ran under (e.g. load)")
  p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results",
                                               "cpu_multiprocess.json"))
  args = p.parse_args(argv)
  runs = {"one_process_two_devices": [], "two_processes_one_core_each": []}
  load = [os.getloadavg()]
  with tempfile.TemporaryDirectory() as tmp:
    for r in range(args.repeats):  # alternated: a busy spell hits both layouts
      runs["one_process_two_devices"].append(one_process(args, os.path.join(tmp, f"one{r}")))
      runs["two_processes_one_core_each"].append(
          two_processes(args, os.path.join(tmp, f"two{r}")))
      load.append(os.getloadavg())
      report(args, runs, load)  # after every pair: a long run stopped early keeps its pairs
  return 0


def report(args, runs: dict, load: list) -> dict:
  """Writes args.out from the pairs measured so far; returns what it wrote."""
  best = {k: max(r["aggregate_env_steps_per_s"] for r in v) for k, v in runs.items()}
  out = {"benchmark": "multiprocess", "episodes": args.episodes, "members": 16,
         "label": args.label, "loadavg_1_5_15_before_and_after_each_pair": load,
         "best_aggregate_env_steps_per_s": best,
         "two_processes_over_one": best["two_processes_one_core_each"]
         / best["one_process_two_devices"],
         "pairs": len(runs["one_process_two_devices"]), "repeats_asked": args.repeats,
         "runs": runs, "cpus": os.cpu_count(), "time": time.strftime("%Y-%m-%d %H:%M:%S UTC",
                                                                     time.gmtime())}
  os.makedirs(os.path.dirname(args.out), exist_ok=True)
  tmp = args.out + ".tmp"
  with open(tmp, "w") as f:
    json.dump(out, f, indent=2)
  os.replace(tmp, args.out)
  print(json.dumps({k: out[k] for k in ("best_aggregate_env_steps_per_s",
                                        "two_processes_over_one", "pairs", "label")}, indent=2),
        flush=True)
  return out


if __name__ == "__main__":
  sys.exit(main())
