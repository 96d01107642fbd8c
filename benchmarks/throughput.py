"""The README's performance table: full NAF training step on ant (paper settings, one
seed) against raw env stepping and updates alone, pinned to one core and on XLA's default
threading, side by side in one run. Writes benchmarks/results/cpu_ant_naf.json.

    python benchmarks/throughput.py            # or: jaxnaf-bench --threads 1,auto --out ...
"""

import os
import sys

from jaxnaf.cli import bench

if __name__ == "__main__":
  out = os.path.join(os.path.dirname(__file__), "results", "cpu_ant_naf.json")
  os.makedirs(os.path.dirname(out), exist_ok=True)
  sys.exit(bench.main(["--env", "ant", "--algo", "naf", "--threads", "1,auto",
                       "--repeats", "5", "--out", out] + sys.argv[1:]))
