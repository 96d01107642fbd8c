"""Start-up benchmark: cold vs cached compilation, and the time to the first training chunk.

For each configuration, in a fresh temporary compile cache (JAXNAF_COMPILE_CACHE):
1. **compile breakdown**, cache off, one process: seconds to build the task, then to trace,
   lower and compile `init`, `train_step` and `evaluate` (what `jaxnaf-train` compiles);
2. **a cold `jaxnaf-train`** (empty cache) and **a second, identical one** (the cache the first
   filled), each a subprocess: seconds from launch to the start of the first training
   chunk (the "compiled in" line, printed just before it) and to its end (metrics.csv's
   first row);
3. **the two runs compared**: metrics.csv (wall-clock columns aside) and the final
   checkpoint's every state leaf, bit for bit.

    python benchmarks/startup.py                       # ant (the main command) and the full
                                                       # Algorithm-2 step, ~5 min on 2 cores
    python benchmarks/startup.py --out benchmarks/results/cpu_startup.json
    python benchmarks/startup.py --help-only           # seconds to --help and to a usage
                                                       # error, per command (a few seconds)

`--help-only` times each command's `--help`, a mistyped flag and a mistyped task (exit
2) as subprocesses, `--repeats` times each (median, min, max): the commands parse before
jax is imported, so none of these waits for it.

Timings are this machine's, with nothing else running; the JSON records the machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

# name: jaxnaf-train options (short runs: start-up is what is measured)
CONFIGS = {
    "ant": ["--env", "ant", "--episodes", "1", "--eval-episodes", "1"],
    "reacher_single_fitted_ilqg": ["--env", "reacher_single", "--model", "fitted",
                                   "--ilqg-mix", "0.5", "--episodes", "1",
                                   "--eval-episodes", "1"],
}
WALL = ("wall_s", "env_steps_per_s")
# name: (module, argv, expected exit code) of the --help-only timings
HELP_CASES = {
    "python -c pass": (None, ["-c", "pass"], 0),  # the interpreter's own start: the floor
    "jaxnaf-train --help": ("jaxnaf.cli.train", ["--help"], 0),
    "jaxnaf-train --hiden 8": ("jaxnaf.cli.train", ["--hiden", "8"], 2),
    "jaxnaf-train --env antt": ("jaxnaf.cli.train", ["--env", "antt"], 2),
    "jaxnaf-sweep --help": ("jaxnaf.cli.sweep", ["--help"], 0),
    "jaxnaf-sweep --lr": ("jaxnaf.cli.sweep", ["--lr"], 2),
    "jaxnaf-eval --help": ("jaxnaf.cli.eval", ["--help"], 0),
}


def help_times(repeats: int) -> dict:
  """Seconds from launch to exit of each HELP_CASES command (a fresh interpreter each)."""
  import statistics

  out = {}
  for name, (module, argv, code) in HELP_CASES.items():
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      cmd = [sys.executable, *(["-m", module] if module else []), *argv]
      p = subprocess.run(cmd, capture_output=True, text=True)
      times.append(time.perf_counter() - t0)
      if p.returncode != code:
        raise SystemExit(f"startup: {name} exited {p.returncode}, expected {code}:\n"
                         f"{p.stderr[-2000:]}")
    out[name] = {"median_s": statistics.median(times), "min_s": min(times),
                 "max_s": max(times), "repeats": repeats}
    print(f"{name}: {out[name]['median_s']:.2f} s (median of {repeats}; "
          f"{min(times):.2f}-{max(times):.2f})", flush=True)
  return out


def breakdown(argv: list[str]) -> dict:
  """Compile seconds of each program jaxnaf-train builds (in this process, cache off)."""
  from jaxnaf.cli import train as cli
  from jaxnaf.infra import compile_cache, runtime

  args, cfg, hp = cli.parse(argv)
  runtime.configure_threads(args.threads)
  compile_cache.enable(disable=True)
  import jax

  from jaxnaf.training import trainer

  out = {}
  t = time.perf_counter()
  tr = trainer.make(cfg.validate())
  out["make_s"] = time.perf_counter() - t
  key = jax.random.PRNGKey(cfg.seed)
  programs = {"init": (jax.jit(tr.init), (key, hp)),
              "train_step": (jax.jit(tr.train_step, donate_argnums=0), None),
              "evaluate": (jax.jit(tr.evaluate), None)}
  shapes = jax.eval_shape(tr.init, key, hp)
  for name, (fn, a) in programs.items():
    a = a or ((shapes,) if name == "train_step" else (shapes, key))
    t0 = time.perf_counter()
    traced = fn.trace(*a)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    out[name] = {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2,
                 "total_s": t3 - t0}
  out["all_programs_s"] = sum(out[n]["total_s"] for n in programs)
  return out


def timed_run(argv: list[str], run_dir: str, cache: str) -> dict:
  """One jaxnaf-train subprocess: seconds from launch to the start of its first training
  chunk (its "compiled in" line, printed right before the first call of the compiled
  step) and to the first metrics.csv row (that chunk done)."""
  env = dict(os.environ, JAXNAF_COMPILE_CACHE=cache, PYTHONUNBUFFERED="1")
  cmd = [sys.executable, "-m", "jaxnaf.cli.train", *argv, "--run-dir", run_dir, "--quiet"]
  metrics = os.path.join(run_dir, "metrics.csv")
  t0 = time.perf_counter()
  proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=env)
  lines, start = [], [None]

  def read():
    for ln in proc.stdout:
      if start[0] is None and "compiled in" in ln:
        start[0] = time.perf_counter() - t0
      lines.append(ln)

  reader = threading.Thread(target=read)
  reader.start()
  first = None
  while proc.poll() is None:
    if first is None and os.path.exists(metrics):
      with open(metrics) as f:
        if len(f.read().splitlines()) >= 2:
          first = time.perf_counter() - t0
    time.sleep(0.01)
  total = time.perf_counter() - t0
  reader.join()
  text = "".join(lines)
  if proc.returncode:
    raise SystemExit(f"startup: {' '.join(cmd)} exited {proc.returncode}:\n{text[-3000:]}")
  compiled = [ln.strip() for ln in lines if "compiled in" in ln]
  return {"first_chunk_start_s": start[0], "first_chunk_done_s": first or total,
          "total_s": total, "compiled_line": compiled[-1] if compiled else ""}


def same_results(a: str, b: str) -> dict:
  """metrics.csv (wall-clock columns aside) and the final state, compared bit for bit."""
  import numpy as np

  from jaxnaf.training import checkpoint

  def rows(d):
    with open(os.path.join(d, "metrics.csv"), newline="") as f:
      return [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(f)]

  sa, _ = checkpoint.read(a)
  sb, _ = checkpoint.read(b)
  leaves = sa.keys() == sb.keys() and all(
      np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
  return {"metrics_equal": rows(a) == rows(b), "state_equal": bool(leaves),
          "state_leaves": len(sa)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--configs", default=",".join(CONFIGS), help="of: " + ", ".join(CONFIGS))
  p.add_argument("--out", default="", help="JSON file to write")
  p.add_argument("--help-only", action="store_true",
                 help="time --help and usage errors only (HELP_CASES)")
  p.add_argument("--repeats", type=int, default=5, help="--help-only: runs per command")
  p.add_argument("--worker", default="", help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.help_only:
    from jaxnaf.infra.machine import machine, write_report

    write_report(args.out, {"machine": machine(), "loadavg_1_5_15": os.getloadavg(),
                            "command": "python benchmarks/startup.py " + " ".join(
                                argv or sys.argv[1:]),
                            "help": help_times(args.repeats)})
    return 0
  if args.worker:  # the breakdown, in a process of its own
    print("JSON " + json.dumps(breakdown(CONFIGS[args.worker])), flush=True)
    return 0
  results = {}
  for name in args.configs.split(","):
    if name not in CONFIGS:
      print(f"startup: error: configs: unknown {name!r}; valid: {', '.join(CONFIGS)}",
            file=sys.stderr)
      return 2
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", name],
                          capture_output=True, text=True)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("JSON ")]
    if proc.returncode or not line:
      print(proc.stderr[-3000:], file=sys.stderr)
      return proc.returncode or 1
    res = {"command": "jaxnaf-train " + " ".join(CONFIGS[name]),
           "compile_breakdown": json.loads(line[0][5:])}
    with tempfile.TemporaryDirectory() as tmp:
      cache = os.path.join(tmp, "xla")
      res["cold"] = timed_run(CONFIGS[name], os.path.join(tmp, "cold"), cache)
      res["cached"] = timed_run(CONFIGS[name], os.path.join(tmp, "cached"), cache)
      res["compare"] = same_results(os.path.join(tmp, "cold"), os.path.join(tmp, "cached"))
      res["cache_mb"] = sum(os.path.getsize(os.path.join(r, f))
                            for r, _, fs in os.walk(cache) for f in fs) / 1e6
    b = res["compile_breakdown"]
    print(f"{name}: programs compile in {b['all_programs_s']:.1f} s cold (train_step "
          f"{b['train_step']['total_s']:.1f}, init {b['init']['total_s']:.1f}, evaluate "
          f"{b['evaluate']['total_s']:.1f}); first chunk starts "
          f"{res['cold']['first_chunk_start_s']:.1f} s after launch cold, "
          f"{res['cached']['first_chunk_start_s']:.1f} s cached; identical: "
          f"{res['compare']['metrics_equal'] and res['compare']['state_equal']}", flush=True)
    results[name] = res
  from jaxnaf.infra.machine import machine, write_report

  write_report(args.out, {
      "machine": machine(),
      "command": "python benchmarks/startup.py " + " ".join(argv or sys.argv[1:]),
      "results": results})
  return 0


if __name__ == "__main__":
  sys.exit(main())
