"""Per seed, from a collected group of sweeps (experiments/results/<group>/<variant>/): the
first test at or above each return bar, and the first training chunk whose mean Q is above
a ceiling. On a task whose rewards are all <= 0 (the gripper's: minus distances and a
control cost) Q <= 0 always holds for the true Q, so a mean Q above 0 is Q diverging.

    python experiments/divergence.py experiments/results/fig2c_gripper_single \
        --variants none,fitted,fitted-gmm,nn --bars -14.97,-20 --q-ceiling 0

Prints a markdown table (episodes are the tests' and chunks' episode counts; one chunk is
one episode in these runs). A variant without members.csv gets "(not kept)".
"""

import argparse
import collections
import csv
import os
import sys


def _by_member(path: str, key: str) -> dict[int, list[tuple[float, float]]]:
  out = collections.defaultdict(list)
  with open(path, newline="") as f:
    for r in csv.DictReader(f):
      out[int(r["member"])].append((float(r["episodes"]), float(r[key])))
  return out


def first_reaching(evals: dict, bar: float) -> dict[int, float]:
  """{member: the first test episode with test return >= bar} for the members that do."""
  return {m: next(e for e, t in rows if t >= bar) for m, rows in evals.items()
          if any(t >= bar for _, t in rows)}


def first_above(chunks: dict, ceiling: float) -> dict[int, float]:
  """{member: the first chunk's episode count with mean Q > ceiling} for those that do."""
  return {m: next(e for e, q in rows if q > ceiling) for m, rows in chunks.items()
          if any(q > ceiling for _, q in rows)}


def _cell(hits: dict[int, float], seeds: dict[int, int], with_seed: bool) -> str:
  if not hits:
    return "0"
  items = sorted(hits.items(), key=lambda kv: kv[1])
  if with_seed:
    return f"{len(hits)}: " + ", ".join(f"seed {seeds[m]} ({e:.0f})" for m, e in items)
  return f"{len(hits)}: " + ", ".join(f"{e:.0f}" for _, e in items)


def table(group: str, variants: list[str], bars: list[float], q_ceiling: float) -> str:
  head = (["variant"] + [f"seeds reaching {b:g} (episode)" for b in bars]
          + [f"seeds whose mean Q went above {q_ceiling:g} (first episode)"])
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for v in variants:
    d = os.path.join(group, v)
    evals = _by_member(os.path.join(d, "evals.csv"), "test_return")
    with open(os.path.join(d, "evals.csv"), newline="") as f:
      seeds = {int(r["member"]): int(r["seed"]) for r in csv.DictReader(f)}
    cells = [_cell(first_reaching(evals, b), seeds, False) for b in bars]
    members = os.path.join(d, "members.csv")
    if os.path.exists(members):
      cells.append(_cell(first_above(_by_member(members, "q"), q_ceiling), seeds, True))
    else:
      cells.append("(not kept)")
    lines.append("| " + " | ".join([v, *cells]) + " |")
  return "\n".join(lines)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("group", help="experiments/results/<group>, one directory per variant")
  p.add_argument("--variants", required=True, help="comma list of the variants' directories")
  p.add_argument("--bars", default="", help="comma list of test-return bars")
  p.add_argument("--q-ceiling", type=float, default=0.0)
  args = p.parse_args(argv)
  variants = args.variants.split(",")
  missing = [v for v in variants if not os.path.exists(os.path.join(args.group, v, "evals.csv"))]
  if missing:
    p.error(f"{args.group}: no evals.csv for {', '.join(missing)}")
  bars = [float(b) for b in args.bars.split(",") if b]
  print(table(args.group, variants, bars, args.q_ceiling))
  return 0


if __name__ == "__main__":
  sys.exit(main())
