"""Learning with Adam's moments in bf16 (--adam-moments bf16) against f32, side by side.

One sweep per moments dtype over the same seeds (and the same settings otherwise), trained
for --chunks chunks with a test after every --eval-every episodes: each member's test
returns of the two runs side by side, how far apart they are, and the paper's metric (best
test return) per seed. Same seeds, same first test (no update before the buffer holds a
batch), so any difference is the moments' rounding.

    python benchmarks/adam_moments_parity.py \
        --out benchmarks/results/cpu_lqr_adam_moments_parity.json

Result: benchmarks/results/cpu_lqr_adam_moments_parity.json (tests/test_adam_moments.py
checks a shorter run of the same task).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time


def run(args, moments: str) -> dict:
  import jax
  import numpy as np

  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import sweep, trainer

  cfg = TrainConfig(env=args.env, horizon=args.horizon, buffer_capacity=args.buffer,
                    batch_size=args.batch_size, hidden=tuple(args.hidden),
                    updates_per_step=args.updates_per_step, eval_every=args.eval_every,
                    eval_episodes=args.eval_episodes, adam_moments=moments).validate()
  sw = sweep.make(trainer.make(cfg), sweep.members([HParams()], range(args.seeds)))
  t0 = time.perf_counter()
  with jax.numpy_rank_promotion("allow"):  # brax broadcasts implicitly
    _, hist = sweep.run(sw, args.chunks)
  best, _ = sweep.member_summary(hist)
  return {"adam_moments": moments, "seconds": time.perf_counter() - t0,
          "eval_episodes": np.asarray(hist.eval_episodes[:, 0]).tolist(),
          "test_returns": np.asarray(hist.test_returns).T.tolist(),  # [seed][test]
          "best_test_return": np.asarray(best).tolist()}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="lqr")
  p.add_argument("--horizon", type=int, default=20)
  p.add_argument("--hidden", type=lambda s: [int(v) for v in s.split(",")], default=[32, 32])
  p.add_argument("--buffer", type=int, default=1000)
  p.add_argument("--batch-size", type=int, default=32)
  p.add_argument("--updates-per-step", type=int, default=2)
  p.add_argument("--seeds", type=int, default=6, help="seeds 0..n-1")
  p.add_argument("--chunks", type=int, default=20, help="chunks of one episode each")
  p.add_argument("--eval-every", type=int, default=2)
  p.add_argument("--eval-episodes", type=int, default=2)
  p.add_argument("--out", default="")
  args = p.parse_args(argv)
  import jax
  import numpy as np

  runs = {m: run(args, m) for m in ("f32", "bf16")}
  a, b = (np.asarray(runs[m]["test_returns"]) for m in ("f32", "bf16"))
  last = max(1, a.shape[1] // 4)  # the last quarter of the tests
  summary = {
      "mean_abs_difference_over_mean_abs_f32": float(np.mean(np.abs(b - a))
                                                     / np.mean(np.abs(a))),
      "max_abs_difference_over_mean_abs_f32": float(np.max(np.abs(b - a))
                                                    / np.mean(np.abs(a))),
      "last_quarter_mean": {"f32": float(a[:, -last:].mean()), "bf16": float(b[:, -last:].mean())},
      "best_test_return_mean": {m: float(np.mean(runs[m]["best_test_return"])) for m in runs},
      "per_seed_best_test_return": [[float(x), float(y)] for x, y in zip(
          runs["f32"]["best_test_return"], runs["bf16"]["best_test_return"])],
  }
  report = {
      "command": "python benchmarks/adam_moments_parity.py " + " ".join(
          argv if argv is not None else sys.argv[1:]),
      "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                  "jax": jax.__version__, "device": str(jax.devices()[0])},
      "config": {k: v for k, v in vars(args).items() if k != "out"},
      "summary": summary, "runs": runs}
  print(json.dumps(summary, indent=1))
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
      json.dump(report, f, indent=1)
      f.write("\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
