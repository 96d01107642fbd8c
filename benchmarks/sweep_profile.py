"""Where a vmapped sweep's training step spends its time on an accelerator, per member count.

For each size N (the paper's settings: three 2x200 nets, batch 64, I = 5, one env per
member; ant by default), one process:

- the whole compiled sweep step (`jaxnaf.training.sweep`, all members vmapped): seconds per chunk
  and aggregate env-steps/s, median of --repeats chunks after a warm-up chunk;
- its parts alone, vmapped over the same N: the MJX env step (a scan of T steps of random
  actions), and the I updates of one env step on a filled buffer (replay sampling, the
  nets' forward and backward passes, Adam), each a scan as the step runs them;
- one traced chunk (`jax.profiler.trace`, Perfetto JSON): device time per kernel, grouped
  into matmuls, gathers / scatters, reductions, copies and the fused rest, with the kernel
  count per env step (many small kernels are launch-bound) and the top kernels by time;
- the compiled step's memory (XLA's memory_analysis) and FLOPs (cost_analysis).

Writes one JSON (the summary only; the trace folder is removed). On a GPU machine:

    python benchmarks/sweep_profile.py --sizes 64,256,1024 \
        --out benchmarks/results/gpu_ant_sweep_profile.json

Results (benchmarks/results/): gpu_ant_sweep_profile.json (H100, f32, with the analysis:
the per-update Adam pass runs at HBM bandwidth), gpu_ant_sweep_profile_bf16.json (H200,
bf16 matmul inputs, 1,024 members) and gpu_ant_sweep_fusions_n64.txt (the step's largest
fusions, from XLA's optimized HLO).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
import time

# Kernel name -> group: the first pattern that matches wins.
GROUPS = [
    ("matmul", r"gemm|cublas|cutlass|matmul|dot|xmma|sm90_|nvjet"),
    ("gather_scatter", r"gather|scatter|dynamic[-_]slice|dynamic[-_]update"),
    ("reduce", r"reduce|reduction"),
    ("copy_memset", r"copy|memset|memcpy|transpose"),
    ("fusion", r"fusion|loop_|input_|kernel"),
]


def group(name: str) -> str:
  low = name.lower()
  for g, pat in GROUPS:
    if re.search(pat, low):
      return g
  return "other"


def trace_summary(trace_dir: str, env_steps: int) -> dict:
  """Device kernels of a Perfetto trace: time per group, counts, top kernels."""
  paths = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
  if not paths:
    return {"error": "no perfetto_trace.json.gz written"}
  with gzip.open(paths[0], "rt") as f:
    tr = json.load(f)
  events = tr["traceEvents"] if isinstance(tr, dict) else tr
  pid_names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
  dev_pids = {p for p, n in pid_names.items() if re.search(r"/device:(GPU|TPU)", n)}
  by_name = collections.defaultdict(lambda: [0.0, 0])
  t_min, t_max = float("inf"), 0.0
  for e in events:
    if e.get("ph") != "X" or e.get("pid") not in dev_pids or "dur" not in e:
      continue
    name = e.get("name", "?")
    by_name[name][0] += e["dur"]
    by_name[name][1] += 1
    t_min, t_max = min(t_min, e["ts"]), max(t_max, e["ts"] + e["dur"])
  busy = sum(v[0] for v in by_name.values())
  groups = collections.defaultdict(lambda: [0.0, 0])
  for name, (us, n) in by_name.items():
    g = groups[group(name)]
    g[0] += us
    g[1] += n
  top = sorted(by_name.items(), key=lambda kv: -kv[1][0])[:25]
  return {
      "device_streams": sorted(pid_names[p] for p in dev_pids),
      "device_busy_ms": busy / 1e3, "device_span_ms": (t_max - t_min) / 1e3 if busy else 0.0,
      "kernels": sum(v[1] for v in by_name.values()),
      "kernels_per_env_step": sum(v[1] for v in by_name.values()) / env_steps,
      "groups": {g: {"ms": us / 1e3, "share": us / busy if busy else 0.0, "kernels": n}
                 for g, (us, n) in sorted(groups.items(), key=lambda kv: -kv[1][0])},
      "top_kernels": [{"name": n[:160], "ms": us / 1e3, "count": c, "group": group(n)}
                      for n, (us, c) in top],
  }


def measure(args, n: int) -> dict:
  import jax
  import numpy as np

  from jaxnaf.algos import replay
  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import memory, sweep, trainer

  cfg = TrainConfig(env=args.env, algo="naf", horizon=args.horizon,
                    buffer_capacity=args.buffer, batch_size=64, updates_per_step=5,
                    precision=args.precision).validate()
  tr = trainer.make(cfg)
  m = sweep.members([HParams()], range(n))
  sw = sweep.make(tr, m, member_batch="all")
  out = {"members": n, "precision": args.precision, "device": str(jax.devices()[0]),
         "device_kind": jax.devices()[0].device_kind}
  t0 = time.perf_counter()
  nd = sw.need(True)  # compiles the step from the shapes
  out["compile_s"] = time.perf_counter() - t0
  lim = memory.limit()
  out["memory"] = {"state_gib": nd.state / 2**30, "replay_gib": nd.replay / 2**30,
                   "step_peak_gib": nd.step / 2**30,
                   "device_free_gib": lim.bytes / 2**30 if lim else None}
  state = sw.init()
  step = sw.compile(state)
  cost = step.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  out["xla_gflop_per_chunk"] = float(cost.get("flops", float("nan"))) / 1e9
  state, met = step(state)  # past the warm-up
  jax.block_until_ready(met)
  times = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    state, met = step(state)
    jax.block_until_ready(met)
    times.append(time.perf_counter() - t0)
  chunk_s = float(np.median(times))
  T = tr.steps_per_chunk
  out.update(chunk_s=chunk_s, vector_step_ms=1e3 * chunk_s / T,
             aggregate_env_steps_per_s=n * T / chunk_s,
             achieved_tflop_per_s=out["xla_gflop_per_chunk"] / chunk_s / 1e3)

  tdir = tempfile.mkdtemp(prefix="sweep_trace_")
  with jax.profiler.trace(tdir, create_perfetto_trace=True):
    state, met = step(state)
    jax.block_until_ready(met)
  out["trace"] = trace_summary(tdir, T)
  shutil.rmtree(tdir, ignore_errors=True)

  # The parts alone, vmapped over the same N members.
  task = tr.task

  @jax.jit
  def env_scan(env_state, key):
    def one(s, k):
      u = jax.random.uniform(k, (task.action_size,), minval=task.action_low,
                             maxval=task.action_high)
      return task.step(s, u)

    def f(s, k):
      return jax.vmap(one)(s, jax.random.split(k, n)), ()
    return jax.lax.scan(f, env_state, jax.random.split(key, T))[0].obs

  env_state = jax.vmap(task.reset)(jax.random.split(jax.random.PRNGKey(1), n))
  jax.block_until_ready(env_scan(env_state, jax.random.PRNGKey(2)))
  t0 = time.perf_counter()
  jax.block_until_ready(env_scan(env_state, jax.random.PRNGKey(3)))
  env_s = time.perf_counter() - t0

  hp = jax.tree.map(lambda a: a, state.hp)
  I = cfg.updates_per_step

  def member_updates(ls, buf, h, key):  # one env step's I updates, as train_step has them
    def f(ls, k):
      return tr.learner.update(ls, replay.sample(buf, k, cfg.batch_size), h)[0], ()
    return jax.lax.scan(f, ls, jax.random.split(key, I))[0]

  @jax.jit
  def update_scan(ls, buf, h, key):
    def f(ls, k):
      return jax.vmap(member_updates)(ls, buf, h, jax.random.split(k, n)), ()
    return jax.lax.scan(f, ls, jax.random.split(key, T))[0].updates

  ls = state.learner
  jax.block_until_ready(update_scan(ls, state.replay, hp, jax.random.PRNGKey(4)))
  t0 = time.perf_counter()
  jax.block_until_ready(update_scan(ls, state.replay, hp, jax.random.PRNGKey(5)))
  upd_s = time.perf_counter() - t0
  out["parts"] = {"env_step_ms": 1e3 * env_s / T, "updates_ms_per_env_step": 1e3 * upd_s / T,
                  "env_alone_env_steps_per_s": n * T / env_s,
                  "updates_alone_env_steps_per_s": n * T / upd_s}
  return out


def write(args, argv, results) -> None:
  report = {"command": "python benchmarks/sweep_profile.py " + " ".join(
      argv if argv is not None else sys.argv[1:]),
            "config": {"env": args.env, "horizon": args.horizon, "buffer": args.buffer,
                       "hidden": [200, 200], "batch_size": 64, "updates_per_step": 5,
                       "num_envs_per_member": 1, "precision": args.precision},
            "results": results}
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out + ".tmp", "w") as f:
    json.dump(report, f, indent=1)
  os.replace(args.out + ".tmp", args.out)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="ant")
  p.add_argument("--sizes", default="64,256,1024")
  p.add_argument("--horizon", type=int, default=100)
  p.add_argument("--buffer", type=int, default=100_000)
  p.add_argument("--precision", default="f32")
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument("--out", default="")
  args = p.parse_args(argv)
  results = []
  for n in [int(v) for v in args.sizes.split(",")]:
    r = measure(args, n)
    results.append(r)
    print(json.dumps({k: v for k, v in r.items() if k != "trace"}), flush=True)
    t = r["trace"]
    print(f"N={n}: {r['aggregate_env_steps_per_s']:.0f} env-steps/s, vector step "
          f"{r['vector_step_ms']:.2f} ms; env alone {r['parts']['env_step_ms']:.2f} ms, "
          f"updates alone {r['parts']['updates_ms_per_env_step']:.2f} ms; "
          f"{t.get('kernels_per_env_step', 0):.0f} kernels/env step; groups "
          + ", ".join(f"{g} {v['share']:.0%}" for g, v in t.get("groups", {}).items()),
          flush=True)
    if args.out:  # after every size: a run cut short keeps the sizes done
      write(args, argv, results)
  return 0


if __name__ == "__main__":
  sys.exit(main())
