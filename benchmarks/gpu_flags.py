"""Where a GPU sweep's step time goes: the same short sweep (gripper_mobile, NAF, the
paper's settings, 5 seeds vmapped) under XLA_FLAGS variants, one after another, each in
its own process with the compilation cache off, so each compiles its own program.

- **default**: XLA's own command buffers (CUDA graphs over fusions, cuBLAS calls, ...);
- **while**: command buffers for while loops and conditionals too (`+WHILE,+CONDITIONAL`),
  so the training step's scans and MJX's solver loops would run inside one graph;
- **none**: command buffers off, every kernel launched by itself.

One env step of a sweep is one MJX step and I = 5 updates per member, each a sequence of
small kernels: how far apart default and none are says how much of the step is launch
overhead. Writes benchmarks/results/gpu_gripper_mobile_flags.json (aggregate env-steps/s,
compile and training seconds per variant, ratios to default).

    python benchmarks/gpu_flags.py [--episodes 30] [--env gripper_mobile] [--out PATH]

On a CPU the GPU flags do nothing (and jaxlib may refuse them): run it on a GPU machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

VARIANTS = {
    "default": "",
    "while": "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL",
    "none": "--xla_gpu_enable_command_buffer=",
}


def sweep_argv(env: str, episodes: int, run_dir: str) -> list[str]:
  """One variant's sweep: the paper-budget sweep's settings (table1_paper.sh), shortened."""
  return ["--env", env, "--algo", "naf", "--seeds", "5", "--lr", "1e-3", "--noise", "0.3",
          "--episodes", str(episodes), "--eval-every", "10", "--buffer-capacity", "100000",
          "--checkpoint-every", "0", "--quiet", "--no-compile-cache", "--run-dir", run_dir]


def summarise(runs: dict[str, dict]) -> dict:
  """{variant: sweep.json} -> each variant's throughput and its ratio to "default"'s.

  The sweeps' aggregate env-steps/s count training chunks only (compile excluded).
  """
  rows = {}
  for name, sweep in runs.items():
    p = sweep["programs"][0]
    rows[name] = {"xla_flags": VARIANTS.get(name, ""), "command": sweep["command"],
                  "episodes": p["episodes_done"], "compile_s": round(p["compile_s"], 1),
                  "wall_s": round(p["wall_s"], 1),
                  "aggregate_env_steps_per_s": round(p["aggregate_env_steps_per_s"], 1)}
  base = rows.get("default", {}).get("aggregate_env_steps_per_s")
  for row in rows.values():
    if base:
      row["vs_default"] = round(row["aggregate_env_steps_per_s"] / base, 3)
  first = next(iter(runs.values()))
  return {"machine": first["versions"].get("machine", "unknown"),
          "versions": first["versions"], "variants": rows}


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--env", default="gripper_mobile")
  ap.add_argument("--episodes", type=int, default=30)
  ap.add_argument("--variants", default=",".join(VARIANTS),
                  help=f"comma-separated, of {', '.join(VARIANTS)}")
  ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                "gpu_gripper_mobile_flags.json"))
  args = ap.parse_args(argv)
  names = args.variants.split(",")
  unknown = [n for n in names if n not in VARIANTS]
  if unknown:
    print(f"gpu_flags.py: unknown variant(s) {', '.join(unknown)} "
          f"(known: {', '.join(VARIANTS)})", file=sys.stderr)
    return 2
  runs = {}
  with tempfile.TemporaryDirectory() as tmp:
    for name in names:
      run_dir = os.path.join(tmp, name)
      env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " +
                                        VARIANTS[name]).strip())
      subprocess.run([sys.executable, "-m", "jaxnaf.cli.sweep",
                      *sweep_argv(args.env, args.episodes, run_dir)], env=env, check=True)
      with open(os.path.join(run_dir, "sweep.json")) as f:
        runs[name] = json.load(f)
      print(f"{name}: {runs[name]['programs'][0]['aggregate_env_steps_per_s']:.0f} "
            "env-steps/s aggregate", flush=True)
  report = summarise(runs)
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(report, f, indent=1)
  print(f"gpu_flags.py: wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
