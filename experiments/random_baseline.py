"""Episode return of a uniform-random agent: the floor every learning curve should clear.

For each task, N episodes of T steps (the task's default horizon) with u ~ U(low, high)
each step, all in one compiled program (vmapped; one after another on CPU); an episode
that terminates early (`done`) stops accumulating reward there, as the trainer's
evaluation does. Prints a Markdown table (mean +- std of the return over episodes, mean
length) and writes --out.md and --out.json with the command line, rewritten after each
task so that an interrupted run keeps the tasks it finished. --merge adds tasks to existing
results instead: the other tasks' rows stay, and the command line is appended to theirs.

    python experiments/random_baseline.py --envs cartpole_swingup,reacher3 --episodes 100 \
        --out experiments/results/random_baseline
    python experiments/random_baseline.py --envs peg --merge
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time


def random_returns(task, key, episodes: int):
  """Returns ([N] returns, [N] lengths) of N uniform-random episodes of task.horizon steps."""
  import jax
  import jax.numpy as jnp

  low, high = jnp.asarray(task.action_low), jnp.asarray(task.action_high)

  def episode(key):
    k_reset, k_u = jax.random.split(key)

    def f(carry, k):
      s, alive, ret, length = carry
      s = task.step(s, jax.random.uniform(k, low.shape, minval=low, maxval=high))
      ret, length = ret + alive * s.reward, length + alive
      if task.terminates:
        alive = alive * (1.0 - s.done)
      return (s, alive, ret, length), ()

    init = (task.reset(k_reset), jnp.ones(()), jnp.zeros(()), jnp.zeros(()))
    (_, _, ret, length), _ = jax.lax.scan(f, init, jax.random.split(k_u, task.horizon))
    return ret, length

  # On CPU, MJX runs an episode several times faster unbatched than inside a vmap, so the
  # episodes go one after another there (lax.map); accelerators batch them.
  keys = jax.random.split(key, episodes)
  batched = jax.vmap(episode) if jax.default_backend() != "cpu" else (
      lambda keys: jax.lax.map(episode, keys))
  with jax.numpy_rank_promotion("allow"):
    return jax.jit(batched)(keys)


def markdown(command: str, rows) -> str:
  lines = [
      "# Uniform-random agent: episode return",
      "",
      f"`{command}`",
      "",
      "u ~ U(low, high) each step; return = sum of rewards over T steps (up to the first "
      "`done` where the task terminates). Mean +- std over the episodes.",
      "",
      "| env | backend | T | episodes | return (mean +- std) | mean length |",
      "|---|---|---:|---:|---:|---:|",
  ]
  lines += [f"| {r['env']} | {r['backend']} | {r['horizon']} | {r['episodes']} | "
            f"{r['mean']:.2f} +- {r['std']:.2f} | {r['mean_length']:.1f} |" for r in rows]
  return "\n".join(lines) + "\n"


def write(out: str, command: str, seed: int, rows) -> None:
  """out.md and out.json with the rows so far."""
  os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
  with open(out + ".md", "w") as f:
    f.write(markdown(command, rows))
  with open(out + ".json", "w") as f:
    json.dump(dict(command=command, seed=seed, results=rows), f, indent=1)


def merged(old, new):
  """old's rows with those of new's tasks replaced in place, then new's other rows."""
  by_env = {r["env"]: r for r in new}
  return [by_env.pop(r["env"], r) for r in old] + [r for r in new if r["env"] in by_env]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--envs", default="", help="comma-separated task names (default: all)")
  p.add_argument("--episodes", type=int, default=100, help="N: episodes per task")
  p.add_argument("--episodes-for", default="",
                 help="per-task N overrides, e.g. ant=10,walker2d=10")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default="experiments/results/random_baseline",
                 help="path without extension: writes .md and .json")
  p.add_argument("--merge", action="store_true",
                 help="keep the other tasks of an existing --out.json (a task run again "
                      "replaces its row); the commands are joined by &&")
  args = p.parse_args(argv)

  import jax
  import numpy as np

  from jaxnaf import envs

  names = [n for n in args.envs.split(",") if n] or envs.names()
  overrides = {k: int(v) for k, v in (kv.split("=") for kv in args.episodes_for.split(",") if kv)}
  command = "python experiments/random_baseline.py " + shlex.join(argv if argv is not None
                                                                  else sys.argv[1:])
  old = []
  if args.merge and os.path.exists(args.out + ".json"):
    prev = json.load(open(args.out + ".json"))
    if prev["seed"] != args.seed:
      p.error(f"--merge: {args.out}.json has seed {prev['seed']}, not {args.seed}")
    old, command = prev["results"], prev["command"] + " && " + command
  rows = []
  for name in names:
    task = envs.make(name)
    n = overrides.get(name, args.episodes)
    t0 = time.time()
    ret, length = jax.device_get(random_returns(task, jax.random.PRNGKey(args.seed), n))
    rows.append(dict(env=name, backend=task.backend, horizon=task.horizon, episodes=n,
                     mean=float(np.mean(ret)), std=float(np.std(ret)),
                     mean_length=float(np.mean(length)), seconds=round(time.time() - t0, 1)))
    print(f"{name}: {rows[-1]['mean']:.2f} +- {rows[-1]['std']:.2f} ({n} episodes, "
          f"{rows[-1]['seconds']} s)", file=sys.stderr, flush=True)
    write(args.out, command, args.seed, merged(old, rows))  # an interrupted run keeps them
  print(markdown(command, merged(old, rows)))
  return 0


if __name__ == "__main__":
  sys.exit(main())
