"""A vmapped sweep of Algorithm 2 with and without its members' shared episode count
(`sweep.make(..., lockstep=...)`, trainer.Lockstep), side by side in one process on one
device: the chunk's time in each phase of a run, for the same members and state.

Without the shared count each gate is decided per member, so under vmap it is a select
that runs both branches: the I updates before R holds a batch, the m imagined rollouts
every env step (not every m-th), the I * l fictional updates after imagination_episodes,
the refit (and iLQG step) every episode (not every n-th). With it they stay conds. The
two programs train the same numbers (tests/test_lockstep.py); this measures their cost.

Phases, each timed over --repeats chunks of one episode (median) from the same saved state
(the state is not donated, so each variant and repeat starts from it; the programs are
compiled first; --looped adds the members one at a time, lax.map with the shared count,
as a sweep runs on a CPU by default; --warm runs an untimed chunk before, since a program's first call from a
state pays one-off costs): `before-ready` (R not
yet holding a batch: the first chunk), `imagining` (after the first refit, imagination
on), `after-imagination` (past imagination_episodes). Writes JSON to --out.

    taskset -c 0 python benchmarks/lockstep.py --env gripper_single --members 5 --warm \
        --out benchmarks/results/cpu_gripper_single_lockstep.json
"""

import argparse
import os
import sys
import time


def measure(args) -> dict:
  import jax
  import numpy as np

  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import sweep, trainer

  cfg = TrainConfig(env=args.env, model=args.model, rollout_length=args.rollout_length,
                    refit_episodes=args.refit_episodes, imagination_episodes=2 * args.refit_episodes,
                    ilqg_mix=args.ilqg_mix).validate()
  tr = trainer.make(cfg)
  m = sweep.members([HParams()], range(args.members))
  sws = {name: sweep.make(tr, m, mesh=None, member_batch="all", donate=False, lockstep=lock)
         for name, lock in (("per-member", False), ("lockstep", True))}
  if args.looped:  # the CPU default: members one at a time (lax.map), each gate a cond
    sws["looped"] = sweep.make(tr, m, mesh=None, member_batch=1, donate=False, lockstep=True)
  first = sws["lockstep"]
  state = first.init()
  steps, out = {}, {"config": {"env": cfg.env, "model": cfg.model, "members": args.members,
                               "T": tr.task.horizon, "refit_episodes": cfg.refit_episodes,
                               "imagination_episodes": cfg.imagination_episodes,
                               "rollout_length": cfg.rollout_length, "ilqg_mix": cfg.ilqg_mix,
                               "member_batch": "all (vmap)"}}
  for name, sw in sws.items():
    t0 = time.perf_counter()
    steps[name] = sw.train_step.lower(state).compile()
    out.setdefault("compile_s", {})[name] = time.perf_counter() - t0
  # The phases' start states: chunk 0; after the first refit; past imagination_episodes.
  starts = {"before-ready": state}
  run = steps["lockstep"]
  for chunk in range(cfg.imagination_episodes + 1):
    if chunk == cfg.refit_episodes:
      starts["imagining"] = state
    state, _ = run(state)
  starts["after-imagination"] = state
  phases = {}
  for phase, st in starts.items():
    row = {}
    for name, step in steps.items():
      if args.warm:  # the first call of a program from a state pays one-off costs
        jax.block_until_ready(step(st))
      times = []
      for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(step(st))
        times.append(time.perf_counter() - t0)
      row[name] = {"chunk_s": float(np.median(times)),
                   "env_steps_per_s": args.members * tr.steps_per_chunk / float(np.median(times))}
    row["speedup"] = row["per-member"]["chunk_s"] / row["lockstep"]["chunk_s"]
    looped = ""
    if "looped" in row:  # > 1: the loop is faster than the vmapped lockstep
      row["looped_vs_lockstep"] = row["lockstep"]["chunk_s"] / row["looped"]["chunk_s"]
      looped = (f", looped {row['looped']['chunk_s'] * 1e3:.0f} ms "
                f"({row['looped_vs_lockstep']:.2f}x lockstep's)")
    phases[phase] = row
    print(f"{phase}: per-member {row['per-member']['chunk_s'] * 1e3:.0f} ms, lockstep "
          f"{row['lockstep']['chunk_s'] * 1e3:.0f} ms a chunk ({row['speedup']:.2f}x){looped}",
          flush=True)
  out["phases"] = phases
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="gripper_single")
  p.add_argument("--model", default="fitted")
  p.add_argument("--members", type=int, default=5)
  p.add_argument("--rollout-length", type=int, default=5)
  p.add_argument("--refit-episodes", type=int, default=2)
  p.add_argument("--ilqg-mix", type=float, default=0.0)
  p.add_argument("--repeats", type=int, default=1)
  p.add_argument("--warm", action="store_true",
                 help="an untimed chunk per variant and phase before the timed ones")
  p.add_argument("--looped", action="store_true",
                 help="also the members one at a time (member batch 1, CPU's default)")
  p.add_argument("--out", default="")
  args = p.parse_args(argv)
  sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
  import jax

  from jaxnaf.infra.machine import machine, write_report

  res = measure(args)
  write_report(args.out, {
      "command": "python benchmarks/lockstep.py " + " ".join(sys.argv[1:] if argv is None
                                                             else argv),
      "machine": machine(device=str(jax.devices()[0]), affinity=sorted(os.sched_getaffinity(0))),
      **res})
  return 0


if __name__ == "__main__":
  sys.exit(main())
