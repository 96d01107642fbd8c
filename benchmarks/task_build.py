"""How long a task's test rollout takes to build, with and without one trace per MJX pass.

`envs.make` puts a task's reset and step, and the env's `pipeline_init` / `pipeline_step`,
each under its own `jax.jit`, so JAX traces each once per process (`envs._jitted`). This
times the suite's shared rollout program (`tests/rollouts.py`: vmap of reset and a 40-step
scan with the spec's functions and the restart after a termination), end to end: building
the task, then tracing, compiling and running the program, under the suite's XLA flags.
Each (task, mode) runs in a fresh process with no compile cache, the modes alternated:
  jit    as `envs.make` builds tasks
  plain  `envs._jitted` replaced by the same functions without `jax.jit` (as before)

    python benchmarks/task_build.py --envs hopper,ant --out benchmarks/results/cpu_task_build.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r"""
import json, os, sys, time
sys.path.insert(0, os.path.join(sys.argv[3], "tests"))
from conftest import TEST_XLA_FLAGS  # noqa: F401  (sets XLA_FLAGS before JAX starts)
import jax
jax.config.update("jax_numpy_rank_promotion", "allow")  # conftest's "raise"; brax broadcasts
from jaxnaf import envs
if sys.argv[2] == "plain":
  def _plain(env):
    return (lambda key: envs._canonical(env.reset(key)),
            lambda state, u: envs._canonical(env.step(state, u)))
  envs._jitted = _plain
import rollouts
t = time.perf_counter(); envs.make(sys.argv[1]); make_s = time.perf_counter() - t
t = time.perf_counter(); rollouts.compute(sys.argv[1]); rollout_s = time.perf_counter() - t
print(json.dumps(dict(make_s=make_s, rollout_s=rollout_s, total_s=make_s + rollout_s)))
"""


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--envs", default="hopper,ant")
  p.add_argument("--out", default=None)
  args = p.parse_args(argv)
  env = dict(os.environ, JAXNAF_COMPILE_CACHE="off")
  env.pop("JAXNAF_TEST_SHARED", None)
  results = {}
  for name in args.envs.split(","):
    results[name] = {}
    for mode in ("plain", "jit"):
      out = subprocess.run([sys.executable, "-c", CHILD, name, mode, ROOT], env=env,
                           capture_output=True, text=True, check=True).stdout
      results[name][mode] = {k: round(v, 1) for k, v in json.loads(out.splitlines()[-1]).items()}
      print(name, mode, results[name][mode], flush=True)
    results[name]["plain_over_jit"] = round(
        results[name]["plain"]["total_s"] / results[name]["jit"]["total_s"], 2)
  record = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                        "python": platform.python_version()},
            "command": "python benchmarks/task_build.py " + " ".join(argv or sys.argv[1:]),
            "results": results}
  if args.out:
    with open(args.out, "w") as f:
      json.dump(record, f, indent=2)
  print(json.dumps(results, indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
