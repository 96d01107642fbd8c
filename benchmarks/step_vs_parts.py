"""What the training step costs beyond its updates, on a shared core: the full compiled
`train_step` and, in the same process on its own state, the I updates from R, the I * l
from R_f and a scan of env steps, each jitted alone, interleaved round by round and timed
in process CPU time (XLA single-threaded), which a loaded core inflates far less than the
wall time. A step near the sum of its parts has nothing between them to remove; wall /
cpu says how loaded the core was.

Cases: true (reacher3_single, true model, iLQG: Table 2's imr+ilqg-1), fitted
(gripper_single, l = 5: Figure 2c), naf (ant, no model). Timed after the first refit, so
every chunk imagines. Writes JSON to --out when given.

    taskset -c 0 nice -n 10 python benchmarks/step_vs_parts.py --case true [--rounds 3]
"""

import argparse
import json
import os
import sys
import time

CASES = {  # name: (env, TrainConfig fields)
    "true": ("reacher3_single", {"model": "true", "ilqg_mix": 1.0}),
    "fitted": ("gripper_single", {"model": "fitted", "rollout_length": 5}),
    "naf": ("ant", {}),
}


def clock(fn):
  """(fn's result, wall seconds, process CPU seconds), its result ready."""
  import jax

  w, c = time.perf_counter(), time.process_time()
  out = jax.block_until_ready(fn())
  return out, time.perf_counter() - w, time.process_time() - c


def measure(case: str, rounds: int) -> dict:
  import jax
  import jax.numpy as jnp

  from jaxnaf.algos.learner import minibatch_updates
  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import trainer

  env, fields = CASES[case]
  cfg = TrainConfig(env=env, **fields).validate()
  tr = trainer.make(cfg)
  state = jax.jit(tr.init)(jax.random.PRNGKey(0), HParams())
  step, compile_s, compile_cpu_s = clock(
      lambda: jax.jit(tr.train_step, donate_argnums=0).lower(state).compile())
  warm = 1 + (-(-cfg.refit_episodes * tr.task.horizon // tr.steps_per_chunk)
              if cfg.model != "none" else 0)
  for _ in range(warm):
    state, _ = step(state)
  learner, task, N = tr.learner, tr.task, tr.steps_per_chunk
  I, bs = cfg.updates_per_step, cfg.batch_size
  upd = jax.jit(lambda ls, buf, k, hp, n: minibatch_updates(learner, ls, buf, k, hp, n, bs)[0],
                static_argnums=4)
  zero = jnp.zeros(task.action_size)
  envs = jax.jit(lambda s: jax.lax.scan(lambda s, _: (task.step(s, task.to_env(zero)), None),
                                        s, None, length=task.horizon)[0])
  # Each part reads the step's current state (R with its fill, R_f), per env step.
  parts = {"updates_I": (lambda: upd(state.learner, state.replay, jax.random.PRNGKey(1),
                                     state.hp, I), 1),
           "env_step": (lambda: envs(state.env_state), task.horizon)}
  if cfg.model != "none":
    parts["updates_Il"] = (lambda: upd(state.learner, state.mb.fictional,
                                       jax.random.PRNGKey(2), state.hp,
                                       I * cfg.rollout_length), 1)
  for f, _ in parts.values():
    clock(f)
  out = {"case": case, "env": env, "config": fields, "compile_s": compile_s,
         "compile_cpu_s": compile_cpu_s, "rounds": []}
  for r in range(rounds):
    (state, _), w, c = clock(lambda: step(state))
    row = {"step_ms": 1e3 * w / N, "step_cpu_ms": 1e3 * c / N}
    for name, (f, per) in parts.items():  # the best of 5 calls, per env step
      row[name + "_cpu_ms"] = 1e3 * min(clock(f)[2] for _ in range(5)) / per
    row["parts_cpu_ms"] = sum(row[p + "_cpu_ms"] for p in parts)
    out["rounds"].append(row)
    print(f"{case} round {r}: step {row['step_ms']:.1f} ms/env step wall, "
          f"{row['step_cpu_ms']:.1f} cpu; parts cpu " + ", ".join(
              f"{p} {row[p + '_cpu_ms']:.2f}" for p in parts)
          + f"; sum {row['parts_cpu_ms']:.1f}", flush=True)
  return out


def main() -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--case", default="true", choices=sorted(CASES))
  p.add_argument("--rounds", type=int, default=3)
  p.add_argument("--out", default="")
  args = p.parse_args()
  if args.rounds < 1:
    print("step_vs_parts: error: --rounds: must be >= 1", file=sys.stderr)
    return 2
  from jaxnaf.infra import machine, runtime

  cores = sorted(os.sched_getaffinity(0))
  runtime.configure_threads("1")
  import jax

  with jax.numpy_rank_promotion("allow"):
    res = measure(args.case, args.rounds)
  res.update(machine=machine.machine(threads="1, pinned"), affinity=cores,
             pinned=sorted(os.sched_getaffinity(0)), nice=os.nice(0),
             load_avg=os.getloadavg())
  machine.write_report(args.out, res)
  return 0


if __name__ == "__main__":
  sys.exit(main())
