"""Throughput with imagination rollouts off and on (fitted / true / nn models) on
single-target reacher at the paper's settings (2x200 nets, batch 64, I = 5, l = 10,
n = 5), pinned to one core, all in one run. Writes benchmarks/results/cpu_reacher_model_based.json.

    python benchmarks/model_based.py
"""

import json
import os
import subprocess
import sys

MODELS = ("none", "fitted", "true", "nn")

if __name__ == "__main__":
  out = os.path.join(os.path.dirname(__file__), "results", "cpu_reacher_model_based.json")
  os.makedirs(os.path.dirname(out), exist_ok=True)
  report = {"command": "python benchmarks/model_based.py", "results": {}}
  for model in MODELS:
    part = out + f".{model}.tmp"
    cmd = [sys.executable, "-m", "jaxnaf.cli.bench", "--env", "reacher_single", "--horizon", "50",
           "--threads", "1", "--repeats", "3", "--model", model, "--out", part] + sys.argv[1:]
    subprocess.run(cmd, check=True)
    with open(part) as f:
      res = json.load(f)
    os.remove(part)
    report["machine"] = res["machine"]
    report["results"][model] = res["results"][0]
  base = report["results"]["none"]["train_env_steps_per_s"]
  for model, r in report["results"].items():
    r["env_steps_per_s_vs_none"] = r["train_env_steps_per_s"] / base
    print(f"{model:7s} {r['train_env_steps_per_s']:7.1f} env-steps/s  "
          f"{r['train_updates_per_s']:7.0f} updates/s  ({r['env_steps_per_s_vs_none']:.3f}x)")
  with open(out, "w") as f:
    json.dump(report, f, indent=2)
  print(f"wrote {out}")
