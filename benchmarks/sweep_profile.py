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

- the compiled step's optimized HLO, counted (`hlo_summary`): the kernels it launches per
  env step (fusions by kind, custom calls by target, copies, ...; a while loop's body
  counted times its trip count) and the bytes those kernels read and write. It is the
  one count a CPU gives too: XLA:CPU fuses differently (and runs threefry as loops), but
  the program's structure, and what a change does to it, shows the same way.

`--variants` measures several settings side by side in one process, on one device, each
size with every variant before the next size: `f32` (the default program), `moments-bf16`
(--adam-moments bf16), `decay-in-adam` (--decay-in-adam), `matmul-bf16` (--precision
bf16), `gate-mask` (--update-gate mask), `per-member` (the gates decided by each member's
own counters, as selects: sweeps before they passed the shared count), or several joined
by `+`. Each
(size, variant) is checked against the device's memory first (memory.check_sweep; set
JAXNAF_MEMORY_LIMIT to force a limit) and refused in one line if it does not fit.

Writes one JSON (the summary only; the trace folder is removed), after every (size,
variant). On a GPU machine:

    python benchmarks/sweep_profile.py --sizes 64,256,1024 \
        --out benchmarks/results/gpu_ant_sweep_profile.json
    python benchmarks/sweep_profile.py --sizes 64,256 --no-parts \
        --variants f32,moments-bf16,moments-bf16+matmul-bf16 --out ...

and its smallest form, anywhere (seconds, not a measurement):

    python benchmarks/sweep_profile.py --env lqr --horizon 10 --buffer 1000 --sizes 2 \
        --repeats 1 --no-parts --no-trace --variants f32,moments-bf16

Results (benchmarks/results/): gpu_ant_sweep_profile.json (H100, f32, with the analysis:
the per-update Adam pass runs at HBM bandwidth), gpu_ant_sweep_profile_bf16.json (H200,
bf16 matmul inputs, 1,024 members), gpu_ant_sweep_fusions_n64.txt (the step's largest
fusions, from XLA's optimized HLO), cpu_lqr_sweep_hlo_variants.json (the HLO counts of
five variants on a CPU, docs/performance.md) and cpu_lqr_sweep_hlo_update_gate.json
(gate-cond vs gate-mask, the same counts).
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


# --variants: each token's TrainConfig fields; a variant joins tokens with '+'.
VARIANT_FIELDS = {"f32": {}, "moments-bf16": {"adam_moments": "bf16"},
                  "decay-in-adam": {"decay_in_adam": True}, "matmul-bf16": {"precision": "bf16"},
                  "gate-cond": {"update_gate": "cond"}, "gate-mask": {"update_gate": "mask"},
                  # each member's own counters decide its gates (selects under vmap), as
                  # before sweeps passed the shared count (sweep.make's lockstep)
                  "per-member": {"lockstep": False}}


def variant_fields(name: str) -> dict:
  """'moments-bf16+matmul-bf16' -> {'adam_moments': 'bf16', 'precision': 'bf16'}."""
  out = {}
  for tok in name.split("+"):
    if tok not in VARIANT_FIELDS:
      raise SystemExit(f"sweep_profile: --variants: unknown variant {tok!r} in {name!r}; "
                       f"valid: {', '.join(VARIANT_FIELDS)} (joined by '+')")
    out.update(VARIANT_FIELDS[tok])
  return out


# --- the optimized HLO, counted -----------------------------------------------------------

# Instructions that launch nothing: bookkeeping, and control flow (counted through).
FREE_OPS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
            "partition-id", "replica-id", "opt-barrier", "add-dependency"}
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4,
          "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}
_ARRAY = re.compile(r"\b(" + "|".join(_BYTES) + r")\[([0-9,]*)\]")


def _type_bytes(text: str) -> int:
  total = 0
  for dt, dims in _ARRAY.findall(text):
    n = 1
    for d in filter(None, dims.split(",")):
      n *= int(d)
    total += n * _BYTES[dt]
  return total


def _parse_instr(line: str):
  """'%x = TYPE opcode(operands), attrs' -> (name, type text, opcode, operand names)."""
  name, rhs = line.split(" = ", 1)
  if rhs.startswith("("):  # a tuple type
    depth = 0
    for i, c in enumerate(rhs):
      depth += (c == "(") - (c == ")")
      if depth == 0:
        typ, rest = rhs[:i + 1], rhs[i + 1:].lstrip()
        break
  else:
    typ, rest = rhs.split(" ", 1)
  op, args = rest.split("(", 1)
  depth, end = 1, 0
  for end, c in enumerate(args):
    depth += (c == "(") - (c == ")")
    if depth == 0:
      break
  operands = re.findall(r"%([\w.\-]+)", args[:end])
  return name.replace("ROOT ", "").strip().lstrip("%"), typ, op, operands


def hlo_summary(text: str, env_steps: int) -> dict:
  """What a compiled program's optimized HLO (`compiled.as_text()`) runs per env step:
  kernels (every instruction outside fusion bodies that is not bookkeeping; a while's
  body and condition times its known trip count, a conditional's largest branch) by kind,
  and the bytes they read (operands) and write (results)."""
  comps, entry, cur = {}, None, None
  for line in text.splitlines():
    if line and not line.startswith((" ", "HloModule", "}")) and line.rstrip().endswith("{"):
      words = line.split()
      name = (words[1] if words[0] == "ENTRY" else words[0]).lstrip("%")
      cur = comps.setdefault(name, [])
      entry = name if words[0] == "ENTRY" else entry
    elif line.startswith("}"):
      cur = None
    elif cur is not None and " = " in line:
      cur.append(line.strip())
  memo = {}

  def walk(name):
    if name in memo:
      return memo[name]
    kinds, nbytes = collections.Counter(), collections.Counter()
    instrs = [_parse_instr(line) + (line,) for line in comps[name]]
    types = {i[0]: i[1] for i in instrs}
    for iname, typ, op, operands, line in instrs:
      if op == "while":
        trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
        k = int(trip.group(1)) if trip else 1
        for sub in (re.search(r"body=%?([\w.\-]+)", line).group(1),
                    re.search(r"condition=%?([\w.\-]+)", line).group(1)):
          sk, sb = walk(sub)
          kinds.update({a: k * b for a, b in sk.items()})
          nbytes.update({a: k * b for a, b in sb.items()})
      elif op == "conditional":
        names = re.findall(r"(?:branch_computations=\{|true_computation=|false_computation=)"
                           r"([^}]+?)(?:\}|,\s*\w+=|$)", line)
        subs = [walk(b.strip().lstrip("%")) for s in names for b in s.split(",")]
        if subs:
          sk, sb = max(subs, key=lambda kb: sum(kb[0].values()))
          kinds.update(sk)
          nbytes.update(sb)
      elif op == "call":
        sk, sb = walk(re.search(r"to_apply=%?([\w.\-]+)", line).group(1))
        kinds.update(sk)
        nbytes.update(sb)
      elif op not in FREE_OPS:
        kind = op
        if op == "fusion":
          kind = "fusion:" + re.search(r"kind=(k\w+)", line).group(1)
        elif op == "custom-call":
          kind = "custom-call:" + re.search(r'custom_call_target="([^"]*)"', line).group(1)
        kinds[kind] += 1
        nbytes["written"] += _type_bytes(typ)
        nbytes["read"] += sum(_type_bytes(types.get(o, "")) for o in operands)
        if op == "copy":
          nbytes["copied"] += _type_bytes(typ)
    memo[name] = (kinds, nbytes)
    return memo[name]

  kinds, nbytes = walk(entry)
  per = lambda c: {k: v / env_steps for k, v in c.most_common()}  # noqa: E731
  group = collections.Counter()
  for k, v in kinds.items():
    group["fusions" if k.startswith("fusion") else "custom_calls"
          if k.startswith("custom-call") else "copies" if k == "copy" else "other"] += v
  return {"kernels_per_env_step": sum(kinds.values()) / env_steps,
          "groups_per_env_step": per(group), "kinds_per_env_step": per(kinds),
          "mb_per_env_step": {k: v / env_steps / 1e6 for k, v in nbytes.items()},
          "computations": len(comps)}


def measure(args, n: int, variant: str = "f32") -> dict:
  import jax
  import numpy as np

  from jaxnaf.algos import replay
  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import memory, sweep, trainer

  fields = {"precision": args.precision, **variant_fields(variant)}
  lockstep = fields.pop("lockstep", True)  # sweep.make's, not a TrainConfig field
  cfg = TrainConfig(env=args.env, algo="naf", horizon=args.horizon,
                    buffer_capacity=args.buffer, batch_size=64, updates_per_step=5,
                    **fields).validate()
  tr = trainer.make(cfg)
  m = sweep.members([HParams()], range(n))
  sw = sweep.make(tr, m, member_batch="all", lockstep=lockstep)
  out = {"members": n, "variant": variant, "lockstep": lockstep, "precision": cfg.precision,
         "adam_moments": cfg.adam_moments, "decay_in_adam": cfg.decay_in_adam,
         "update_gate": cfg.update_gate,
         "device": str(jax.devices()[0]),
         "device_kind": jax.devices()[0].device_kind}
  # The state's bytes first (nothing compiled or allocated), then the compiled step's
  # (the step alone: the test episodes, which never run here, are not compiled).
  shapes = sw.shapes()
  check = lambda nd: memory.check_sweep(  # noqa: E731
      nd, n, sw.devices, cfg.buffer_capacity, cfg.batch_size, what="sizes",
      capacity_flag="--buffer")
  check(memory.need(shapes))
  t0 = time.perf_counter()
  step = sw.train_step.lower(shapes).compile()
  out["compile_s"] = time.perf_counter() - t0
  nd = memory.need(shapes, 1, [step])
  check(nd)
  lim = memory.limit()
  out["memory"] = {"state_gib": nd.state / 2**30, "replay_gib": nd.replay / 2**30,
                   "step_peak_gib": nd.step / 2**30,
                   "device_free_gib": lim.bytes / 2**30 if lim else None}
  state = sw.init()
  T = tr.steps_per_chunk
  out["hlo"] = hlo_summary(step.as_text(), T)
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
  out.update(chunk_s=chunk_s, vector_step_ms=1e3 * chunk_s / T,
             aggregate_env_steps_per_s=n * T / chunk_s,
             achieved_tflop_per_s=out["xla_gflop_per_chunk"] / chunk_s / 1e3)

  if args.trace:
    tdir = tempfile.mkdtemp(prefix="sweep_trace_")
    with jax.profiler.trace(tdir, create_perfetto_trace=True):
      state, met = step(state)
      jax.block_until_ready(met)
    out["trace"] = trace_summary(tdir, T)
    shutil.rmtree(tdir, ignore_errors=True)
  if not args.parts:
    return out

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
                       "num_envs_per_member": 1, "precision": args.precision,
                       "variants": variants(args)},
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
  p.add_argument("--variants", default="",
                 help="comma list of settings measured side by side: f32, moments-bf16, "
                      "decay-in-adam, matmul-bf16, or several joined by '+' (default: "
                      "--precision alone)")
  p.add_argument("--parts", action=argparse.BooleanOptionalAction, default=True,
                 help="also time the env step and the updates alone (two more compiles)")
  p.add_argument("--trace", action=argparse.BooleanOptionalAction, default=True,
                 help="profile one chunk (device kernels by time)")
  p.add_argument("--out", default="")
  args = p.parse_args(argv)
  for v in variants(args):
    variant_fields(v)  # a bad name is refused before anything compiles
  from jaxnaf.infra.runtime import UsageError

  results = []
  for n in [int(v) for v in args.sizes.split(",")]:
    for variant in variants(args):
      try:
        r = measure(args, n, variant)
      except UsageError as e:  # does not fit: one line, and the next (size, variant)
        print(f"sweep_profile: N={n} {variant}: {e}", file=sys.stderr, flush=True)
        results.append({"members": n, "variant": variant, "refused": str(e)})
        if args.out:
          write(args, argv, results)
        continue
      results.append(r)
      print(json.dumps({k: v for k, v in r.items() if k not in ("trace", "hlo")}), flush=True)
      t, h = r.get("trace", {}), r["hlo"]
      parts = (f"; env alone {r['parts']['env_step_ms']:.2f} ms, updates alone "
               f"{r['parts']['updates_ms_per_env_step']:.2f} ms" if "parts" in r else "")
      print(f"N={n} {variant}: {r['aggregate_env_steps_per_s']:.0f} env-steps/s, vector "
            f"step {r['vector_step_ms']:.2f} ms{parts}; HLO per env step: "
            f"{h['kernels_per_env_step']:.0f} kernels ("
            + ", ".join(f"{g} {v:.0f}" for g, v in h["groups_per_env_step"].items())
            + f"), {sum(h['mb_per_env_step'].get(k, 0) for k in ('read', 'written')):.1f} "
            f"MB moved" + (f"; traced {t['kernels_per_env_step']:.0f} kernels/env step; "
                           + ", ".join(f"{g} {v['share']:.0%}"
                                       for g, v in t.get("groups", {}).items())
                           if "kernels_per_env_step" in t else ""), flush=True)
      if args.out:  # after every measurement: a run cut short keeps what it did
        write(args, argv, results)
  return 0


def variants(args) -> list[str]:
  if args.variants:
    return [v.strip() for v in args.variants.split(",") if v.strip()]
  return ["matmul-bf16" if args.precision == "bf16" else "f32"]


if __name__ == "__main__":
  sys.exit(main())
