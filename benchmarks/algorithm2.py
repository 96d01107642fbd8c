"""Algorithm 2's step before and after its speed-ups, side by side in one run, pinned to
one core: the true model on reacher3_single with iLQG (Table 2's imr+ilqg-1) and the
fitted model on gripper_single (Figure 2c, l = 5). For each, `jaxnaf.training.measure.model_based_parts`
(every part jitted alone at the run's shapes) and the full training step: its first
compile and env-steps/s over whole chunks after the first refit (the median of five).

"before" is the step as it was: the true model's Jacobians by jax.jacfwd through MJX;
"after" is the default now (central differences, one batched simulator call). The two
differ in the refit's linearisation alone, so their per-step figures match and "after"
shows in the compile. Each variant runs in its own process, one after the other.

Wall and process CPU time are both recorded, for the parts and for the step: on a shared
core the wall time grows with the load and the CPU time barely does, so compare the
step's cpu_ms_per_env_step with the parts' sum_per_env_step_cpu_ms (what the step costs
beyond its parts), and report env-steps/s only from a run whose chunk_s is close to its
chunk_cpu_s (an idle core). The JSON records the taskset, nice and load it ran under.
Writes benchmarks/results/cpu_algorithm2.json.

    taskset -c 0 python benchmarks/algorithm2.py [--parts-only] [--cases true,fitted]
"""

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time

CASES = {  # name: (env, TrainConfig fields)
    "true": ("reacher3_single", {"model": "true", "ilqg_mix": 1.0}),
    "fitted": ("gripper_single", {"model": "fitted", "rollout_length": 5}),
}
VARIANTS = ("before", "after")


def build(case: str, variant: str):
  """(cfg, {variant: (Model, task)}) with `variant`'s code paths installed."""
  from jaxnaf import envs, model_based, variants
  from jaxnaf.config import TrainConfig

  env, fields = CASES[case]
  cfg = TrainConfig(env=env, **fields).validate()
  if variant == "before":
    # The old paths, for every Trainer this process builds.
    variants.register_model("true", lambda cfg, task: model_based.true_model(cfg, task, "jacfwd"))
  task = envs.make(cfg.env, cfg.backend, cfg.horizon)
  return cfg, {variant: (variants.model_factory(cfg.model)(cfg, task), task)}


def full_step(cfg, chunks: int = 5) -> dict:
  """The training step's first compile and env-steps/s over `chunks` chunks timed after the
  first refit (so each imagines and, with iLQG, acts on a plan): by the median chunk's
  wall time, and by its process CPU time, which a loaded core inflates far less (XLA runs
  single-threaded here; wall / cpu near 1 means the core was the process's own)."""
  import jax

  from jaxnaf.config import HParams
  from jaxnaf.training import trainer

  tr = trainer.make(cfg)
  state = jax.jit(tr.init)(jax.random.PRNGKey(0), HParams())
  t0 = time.perf_counter()
  step = jax.jit(tr.train_step, donate_argnums=0).lower(state).compile()
  compile_s = time.perf_counter() - t0
  warm = -(-cfg.refit_episodes * tr.task.horizon // tr.steps_per_chunk) + 1
  t0 = time.perf_counter()
  for _ in range(warm):
    state, _ = step(state)
  jax.block_until_ready(state)
  warm_s = time.perf_counter() - t0
  laps, cpu = [], []
  for _ in range(chunks):
    t0, c0 = time.perf_counter(), time.process_time()
    state, m = step(state)
    jax.block_until_ready(m)
    laps.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  lap, lap_cpu = statistics.median(laps), statistics.median(cpu)
  n = tr.steps_per_chunk
  return {"compile_s": compile_s, "warm_chunks": warm, "warm_s": warm_s, "chunk_s": laps,
          "chunk_cpu_s": cpu, "env_steps_per_s": n / lap, "best_env_steps_per_s": n / min(laps),
          "env_steps_per_cpu_s": n / lap_cpu, "ms_per_env_step": 1e3 * lap / n,
          "cpu_ms_per_env_step": 1e3 * lap_cpu / n, "refits": int(state.mb.refits),
          "imagined": int(state.mb.imagined)}


def worker(case: str, variant: str, parts_only: bool) -> dict:
  from jaxnaf.infra import runtime

  runtime.configure_threads("1")
  import jax

  from jaxnaf.training import measure

  cfg, variants = build(case, variant)
  # The core XLA runs on: configure_threads pins to the idlest of those allowed.
  out = {"affinity": sorted(os.sched_getaffinity(0)), "nice": os.nice(0)}
  with jax.numpy_rank_promotion("allow"):
    out["parts"] = measure.model_based_parts(cfg, variants)[variant]
    if not parts_only:
      out["full_step"] = full_step(cfg)
  out["load_avg_after"] = os.getloadavg()  # the machine's 1/5/15-min load as it ended
  return out


def command() -> str:
  """This run's command line as it was started: the taskset and nice it ran under, read
  back from the process (each worker records the core it was pinned to)."""
  cores = sorted(os.sched_getaffinity(0))
  prefix = "" if len(cores) == os.cpu_count() else f"taskset -c {','.join(map(str, cores))} "
  niceness = os.nice(0)
  prefix += f"nice -n {niceness} " if niceness else ""
  return prefix + "python benchmarks/algorithm2.py " + shlex.join(sys.argv[1:])


def main() -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--cases", default="true,fitted")
  p.add_argument("--parts-only", action="store_true")
  p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                               "cpu_algorithm2.json"))
  p.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.worker:
    print("JSON " + json.dumps(worker(*args.worker, args.parts_only)), flush=True)
    return 0
  from jaxnaf.infra.machine import machine, write_report

  cases = args.cases.split(",")
  for c in cases:
    if c not in CASES:
      print(f"algorithm2: error: --cases: unknown case {c!r} (expected {', '.join(CASES)})",
            file=sys.stderr)
      return 2
  report = {"command": command(), "machine": machine(threads="1, pinned"),
            "affinity": sorted(os.sched_getaffinity(0)), "load_avg": os.getloadavg(),
            "results": {}}
  for case in cases:
    env, fields = CASES[case]
    report["results"][case] = {"env": env, "config": fields}
    for variant in VARIANTS:
      t0 = time.perf_counter()
      # The worker's progress goes to stderr, which passes through.
      proc = subprocess.run([sys.executable, __file__, "--worker", case, variant]
                            + (["--parts-only"] if args.parts_only else []),
                            stdout=subprocess.PIPE, text=True)
      line = [ln for ln in proc.stdout.splitlines() if ln.startswith("JSON ")]
      if proc.returncode or not line:
        return proc.returncode or 1
      res = json.loads(line[-1][5:])
      res["wall_s"] = time.perf_counter() - t0
      report["results"][case][variant] = res
      fs = res.get("full_step", {})
      print(f"{case} {variant}: parts sum {res['parts']['sum_per_env_step_ms']:.1f} ms/env step "
            f"({res['parts']['sum_per_env_step_cpu_ms']:.1f} cpu), parts compile "
            f"{res['parts']['compile_sum_s']:.0f} s"
            + (f"; full step compile {fs['compile_s']:.0f} s, {fs['ms_per_env_step']:.1f} ms/env "
               f"step ({fs['cpu_ms_per_env_step']:.1f} cpu), {fs['env_steps_per_s']:.2f} "
               "env-steps/s" if fs else ""), flush=True)
    r = report["results"][case]
    if "full_step" in r["after"]:
      a, b = r["after"]["full_step"], r["before"]["full_step"]
      r["speedup"] = a["env_steps_per_s"] / b["env_steps_per_s"]
      r["speedup_cpu"] = a["env_steps_per_cpu_s"] / b["env_steps_per_cpu_s"]
    write_report(args.out, report)
  return 0


if __name__ == "__main__":
  sys.exit(main())
