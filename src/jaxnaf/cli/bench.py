"""Throughput benchmark (`jaxnaf-bench`): writes JSON, one machine, one run.

Measures side by side, on the current machine:
- train: env-steps/s of the full compiled training step (acting, storing, I updates);
- env: raw env steps/s of the same task in a `lax.scan` (random actions, no learning);
- update: learner updates/s alone (a scan of updates on a filled replay buffer), and where
  one update's time goes (sampling, forward, backward, optimiser: `update_profile`) with
  XLA's FLOP and byte counts of it;
- compile: seconds to lower and compile the training step.
With `--model fitted|true|nn` the training step runs Algorithm 2 (imagination rollouts);
the timed chunks come after the first refit, so every one of them imagines and does the
I * l fictional updates per step; updates/s then counts real and fictional updates.
Each figure is the median over `--repeats` timed calls after compilation.

XLA's CPU threading is set before JAX starts (see `jaxnaf.infra.runtime`); `--threads` picks it,
so thread settings can be compared in one command: `--threads 1,2`. `--precision f32,bf16`
compares the nets' matmul precision the same way (each in its own process; sweeps too).

`--sweep-sizes 1,4,16,64` measures sweeps instead (`jaxnaf.training.sweep`): for each size N, the
compile time of the sweep's training step and the aggregate and per-member env-steps/s,
for each CPU layout in `--layouts` (each in its own process): dev2 = one single-threaded
XLA device per core with the sweep sharded over them, pin1 = one device pinned to one
core, auto = one device with XLA's default threading; each device loops over its members
(the CPU default), or with a "-vmap" suffix vmaps them all. The first layout runs every
size, the others `--compare-sizes`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from jaxnaf import options
from jaxnaf.infra.machine import machine, write_report

# TrainConfig fields taken as comma lists here, each value measured in its own process.
LISTED = ("num_envs", "precision")
# name: (forced CPU devices, runtime.configure_threads setting, member batch: "auto" = a
# loop on CPU, "all" = vmap). The measurement lives in jaxnaf/training/measure.py.
LAYOUTS = {"dev2": (2, "flags1", "auto"), "pin1": (1, "1", "auto"), "auto": (1, "auto", "auto"),
           "dev2auto": (2, "auto", "auto"), "dev2-vmap": (2, "flags1", "all"),
           "pin1-vmap": (1, "1", "all")}

UsageError = options.UsageError


def num_envs(text: str) -> list[int]:
  """--num-envs: one K, or a comma list of them (each measured in its own process)."""
  ks = text.split(",")
  for k in ks:
    if not k.isdigit():
      raise UsageError(f"num-envs: expected positive integers such as 1,8,32, got {k!r}")
  return [int(k) for k in ks]


def precisions(text: str) -> list[str]:
  """--precision: one of config.PRECISIONS, or a comma list of them."""
  from jaxnaf.config import PRECISIONS

  out = text.split(",")
  for v in out:
    if v not in PRECISIONS:
      raise UsageError(f"precision: expected {' or '.join(PRECISIONS)} (a comma list "
                       f"compares them), got {v!r}")
  return out


def config(args, k: int | None = None, precision: str | None = None):
  """The measured TrainConfig with K = k envs (default: the first of --num-envs) and the
  given precision (default: the first of --precision), validated: bad input is one line
  before any worker starts."""
  from jaxnaf.config import TrainConfig

  fields = {n: getattr(args, n) for n in options.STATIC if n not in LISTED}
  return TrainConfig(**fields, num_envs=num_envs(args.num_envs)[0] if k is None else k,
                     precision=precision or precisions(args.precision)[0]).validate()


def run_worker(cmd: list[str], env: dict | None = None, capture_stderr: bool = False):
  """(exit code, figures) of a worker process, whose figures are its last "JSON ..." line
  on stdout; the code is non-zero (and the figures None) where it failed. Its stderr
  passes through, or, captured, its last 3,000 characters are shown on failure."""
  proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env,
                        stderr=subprocess.PIPE if capture_stderr else None)
  line = [ln for ln in proc.stdout.splitlines() if ln.startswith("JSON ")]
  if proc.returncode or not line:
    if capture_stderr:
      print(proc.stderr[-3000:], file=sys.stderr)
    return proc.returncode or 1, None
  return 0, json.loads(line[-1][5:])


def _sweep_main(args, argv) -> int:
  layouts = args.layouts.split(",")
  for name in layouts:
    if name not in LAYOUTS:
      print(f"jaxnaf-bench: error: layouts: unknown {name!r}; valid: {', '.join(LAYOUTS)}",
            file=sys.stderr)
      return 2
  sizes = [int(v) for v in args.sweep_sizes.split(",")]
  compare = [int(v) for v in args.compare_sizes.split(",")]
  results = []
  precs = precisions(args.precision)
  for (j, prec), (i, name) in [(p, n) for p in enumerate(precs) for n in enumerate(layouts)]:
    devices, threads, member_batch = LAYOUTS[name]
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={devices}").strip()
    use = sizes if i == 0 and j == 0 else compare
    cmd = [sys.executable, "-m", "jaxnaf.cli.bench", *argv, "--worker", "--threads", threads,
           "--sweep-sizes", ",".join(map(str, use)), "--member-batch", member_batch,
           "--precision", prec]
    print(f"layout {name} ({devices} device(s), threads {threads}), {prec}: sizes {use}",
          flush=True)
    rc, res = run_worker(cmd, env)
    if rc:
      return rc
    for r in res:
      r.update(layout=name, forced_devices=devices, threads=threads, precision=prec)
      results.append(r)
  by = {(r["layout"], r["members"], r["precision"]): r for r in results}
  base = by.get(("pin1", 1, precs[0])) or by.get((layouts[0], 1, precs[0]))
  summary = {}
  if base:
    flops = base.get("update_flops") or next(
        (r["update_flops"] for r in results if "update_flops" in r), float("nan"))
    summary = {"one_member_reference": f"{base['layout']} N=1",
               "one_member_env_steps_per_s": base["aggregate_env_steps_per_s"],
               "update_flops": flops,
               "flops_per_env_step": flops * args.updates_per_step}
    for r in by.values():
      r["ratio_to_one_member"] = r["aggregate_env_steps_per_s"] / base[
          "aggregate_env_steps_per_s"]
  report = {
      "machine": machine(load_average_at_end=os.getloadavg()),
      "command": "jaxnaf-bench " + " ".join(argv),
      "config": {"env": args.env, "algo": args.algo, "horizon": args.horizon,
                 "buffer": args.buffer_capacity, "batch_size": args.batch_size,
                 "updates_per_step": args.updates_per_step, "hidden": list(args.hidden),
                 "repeats": args.repeats},
      "summary": summary, "sweep_results": results}
  print(json.dumps(summary, indent=2))
  for r in results:
    print(f"{r['layout']:8s} {r['precision']:4s} N={r['members']:4d}: "
          f"{r['aggregate_env_steps_per_s']:7.0f} "
          f"aggregate, {r['per_member_env_steps_per_s']:6.1f} per member, compile "
          f"{r['compile_s']:.1f} s, x{r.get('ratio_to_one_member', float('nan')):.2f}")
  write_report(args.out, report)
  return 0


def _print_result(res: dict, label: str) -> None:
  """One worker's figures, two lines."""
  print(f"{label}: train {res['train_env_steps_per_s']:.0f} env-steps/s "
        f"({res['train_updates_per_s']:.0f} updates/s), env {res['env_steps_per_s']:.0f} "
        f"steps/s, update alone {res['updates_per_s']:.0f}/s, compile "
        f"{res['compile_s']:.1f} s; FLOP ceiling {res['flop_ceiling_env_steps_per_s']:.0f} "
        f"env-steps/s ({res['update_matmul_mflop']:.0f} MFLOP/update at "
        f"{res['matmul_gflop_per_s']:.0f} GFLOP/s)", flush=True)
  prof = res["update_profile"]
  print("  one update, us: " + ", ".join(
      f"{k[:-3]} {prof[k]:.0f}" for k in ("sample_us", "forward_us", "backward_us",
                                          "optimiser_us", "update_us"))
      + f"; XLA counts {prof['xla_flop_per_update'] / 1e6:.2f} MFLOP, "
        f"{prof['xla_bytes_accessed_per_update'] / 1e6:.1f} MB accessed", flush=True)


def build_parser() -> options.Parser:
  """jaxnaf-bench's options: the TrainConfig fields as jaxnaf-train declares them
  (options.py; --num-envs and --precision as comma lists), then what is measured how."""
  p = options.Parser(prog="jaxnaf-bench", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
  for title, names in options.GROUPS:
    g = p.add_argument_group(title)
    for name in names:
      if name in options.STATIC and name not in LISTED:
        options.add_single(g, name)
  p.set_defaults(horizon=200)  # a fixed T, whatever the task's default
  p.add_argument("--buffer", dest="buffer_capacity", type=int, default=argparse.SUPPRESS,
                 help=argparse.SUPPRESS)  # the old spelling, in committed reports' commands
  m = p.add_argument_group("measurement")
  m.add_argument("--num-envs", default="1",
                 help="K envs stepped side by side (vmapped) in the training step; a comma "
                      "list (1,8,32) measures each K in its own process")
  m.add_argument("--precision", default="f32",
                 help="the nets' matmul inputs, f32 or bf16 (f32 accumulation); a comma list "
                      "(f32,bf16) measures each in its own process")
  m.add_argument("--updates", type=int, default=1000, help="updates per timed update scan")
  m.add_argument("--repeats", type=int, default=3)
  options.add_run(m, "threads", "auto", "a comma list compares them, each in its own process")
  m.add_argument("--out", default="", help="JSON file to write (default: print only)")
  m.add_argument("--sweep-sizes", default="",
                 help="sweep mode: member counts to measure, e.g. 1,4,16,64")
  m.add_argument("--layouts", default="dev2,pin1,auto",
                 help="sweep mode: CPU layouts to compare (" + ", ".join(LAYOUTS) + ")")
  m.add_argument("--compare-sizes", default="1,16",
                 help="sweep mode: sizes measured for the layouts after the first")
  options.add_run(m, "compile_cache", False, "off by default here, unlike the other "
                  "commands, because compile_s is one of the figures measured")
  m.add_argument("--member-batch", default="auto", help=argparse.SUPPRESS)  # set per layout
  m.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  return p


def _worker(args) -> int:
  """One setting measured in this process, its figures printed as one "JSON ..." line."""
  from jaxnaf.infra import compile_cache, runtime

  compile_cache.enable(disable=not args.compile_cache)
  runtime.configure_threads(args.threads)
  from jaxnaf.training import measure  # jax starts here, after the thread settings

  if args.sweep_sizes:
    try:
      res = measure.measure_sweep(config(args), [int(v) for v in args.sweep_sizes.split(",")],
                                  args.member_batch, args.repeats)
    except UsageError as e:  # a size that does not fit the device
      print(f"jaxnaf-bench: error: {e}", file=sys.stderr)
      return 2
  else:
    res = measure.measure(config(args), args.repeats, args.updates)
    res["threads"] = args.threads
  print("JSON " + json.dumps(res), flush=True)
  return 0


def main(argv=None) -> int:
  try:
    args = build_parser().parse_args(argv)
    for name in ("repeats", "updates"):  # a median of no timings is NaN, not a figure
      if getattr(args, name) < 1:
        raise UsageError(f"{name}: must be >= 1, got {getattr(args, name)}")
    ks, precs = num_envs(args.num_envs), precisions(args.precision)
    for k in ks:
      for prec in precs:
        config(args, k, prec)
  except (ValueError, UsageError) as e:
    print(f"jaxnaf-bench: error: {e}", file=sys.stderr)
    return 2

  argv = list(argv if argv is not None else sys.argv[1:])
  if args.worker:
    return _worker(args)
  if args.sweep_sizes:
    return _sweep_main(args, argv)
  results = []
  for threads, k, prec in [(t, k, p) for k in ks for p in precs
                           for t in args.threads.split(",")]:
    # Later options win in argparse: the worker sees this one setting of each.
    rc, res = run_worker([sys.executable, "-m", "jaxnaf.cli.bench", "--worker", *argv,
                          "--threads", threads, "--num-envs", str(k), "--precision", prec],
                         capture_stderr=True)
    if rc:
      return rc
    results.append(res)
    _print_result(res, f"threads={threads} K={k} {prec}")

  import jax
  report = {"machine": machine(device=str(jax.devices()[0])),
            "command": "jaxnaf-bench " + " ".join(argv), "results": results}
  write_report(args.out, report)
  return 0


if __name__ == "__main__":
  sys.exit(main())
