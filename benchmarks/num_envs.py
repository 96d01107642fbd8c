"""Parallel actors on one core: the full NAF training step on ant (paper settings: I = 5
updates of batch 64 per vector step) with K = 1, 8, 32 and 128 envs vmapped inside it,
each K in its own pinned process, one after the other in one run. Writes
benchmarks/results/cpu_ant_num_envs.json.

    python benchmarks/num_envs.py      # = jaxnaf-bench --env ant --num-envs 1,8,32,128 ...
"""

import os
import sys

from jaxnaf.cli import bench

if __name__ == "__main__":
  out = os.path.join(os.path.dirname(__file__), "results", "cpu_ant_num_envs.json")
  os.makedirs(os.path.dirname(out), exist_ok=True)
  sys.exit(bench.main(["--env", "ant", "--algo", "naf", "--threads", "1", "--num-envs",
                       "1,8,32,128", "--updates", "200", "--repeats", "3", "--out", out]
                      + sys.argv[1:]))
