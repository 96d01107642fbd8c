"""What a vmapped sweep's step can reach, from the vector-step times `sweep_profile.py`
measured at two or more member counts on one device, in one run.

A vector step (every member one env step) of N members costs, to a good approximation,

    T(N) = L + c * N

L: what does not grow with N (launching the step's ~1,700 kernels, the host's share);
c: each member's own work (the MJX step and I updates over its own weights, at the card's
memory bandwidth once the weights leave L2). Fitted by least squares per variant, that
gives the aggregate rate N / T(N), its limit 1 / c as N grows (what no member count
exceeds while c stands), and what a target rate at a member count would need: with L as
it is, the c it needs; with c as it is, the L. Nothing is measured here; the figures are
the JSON's.

    python benchmarks/sweep_bound.py benchmarks/results/gpu_ant_sweep_update_gate.json \
        --target 100000 --members 256 --out benchmarks/results/gpu_ant_sweep_bound.json
"""

import argparse
import json
import os
import sys


def fit(points: list[tuple[int, float]]) -> tuple[float, float]:
  """[(N, T ms)] (two or more N) -> (L ms, c ms a member) by least squares."""
  n = len(points)
  mx = sum(p[0] for p in points) / n
  my = sum(p[1] for p in points) / n
  sxx = sum((p[0] - mx) ** 2 for p in points)
  if sxx == 0:
    raise ValueError("a fit needs two or more member counts")
  c = sum((p[0] - mx) * (p[1] - my) for p in points) / sxx
  return my - c * mx, c


def bound(results: list[dict], target: float, members: int) -> list[dict]:
  by_variant: dict[str, list[tuple[int, float]]] = {}
  kinds: dict[str, str] = {}
  for r in results:
    name = r.get("variant") or r.get("precision", "f32")
    by_variant.setdefault(name, []).append((int(r["members"]), float(r["vector_step_ms"])))
    kinds[name] = r.get("device_kind") or r.get("device")
  out = []
  for name, pts in by_variant.items():
    if len({n for n, _ in pts}) < 2:
      continue
    L, c = fit(sorted(pts))
    t_target = members / target * 1e3  # ms a vector step the target needs at `members`
    measured = {n: n / t * 1e3 for n, t in pts}
    out.append({
        "variant": name,
        "device_kind": kinds.get(name),
        "points": [{"members": n, "vector_step_ms": t, "env_steps_per_s": n / t * 1e3}
                   for n, t in sorted(pts)],
        "fixed_ms_per_vector_step": L,
        "us_per_member_env_step": c * 1e3,
        f"at_{members}": {
            "measured_env_steps_per_s": measured.get(members),
            "share_of_limit": (measured[members] * c / 1e3) if members in measured else None,
            "fixed_share_of_step": L / (L + c * members),
            # each term alone, the other at zero: the most either allows at `members`
            "fixed_alone_caps_env_steps_per_s": members / L * 1e3 if L > 0 else None,
            "per_member_alone_caps_env_steps_per_s": 1e3 / c if c > 0 else None,
            "target_env_steps_per_s": target,
            "target_vector_step_ms": t_target,
            # with L as it is: the per-member cost the target needs (None: L alone exceeds it)
            "needs_us_per_member_at_this_fixed": ((t_target - L) / members * 1e3
                                                   if t_target > L else None),
            # with c as it is: the fixed cost the target allows (None: c alone exceeds it)
            "allows_fixed_ms_at_this_c": (t_target - c * members
                                          if t_target > c * members else None),
        },
    })
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("profile", help="a sweep_profile.py JSON with two or more --sizes")
  p.add_argument("--target", type=float, default=100_000, help="aggregate env-steps/s")
  p.add_argument("--members", type=int, default=256)
  p.add_argument("--out", default="")
  args = p.parse_args(argv)
  with open(args.profile) as f:
    prof = json.load(f)
  rows = bound(prof["results"], args.target, args.members)
  if not rows:
    p.error(f"{args.profile}: no variant measured at two or more member counts")
  n = args.members
  at = f"at_{n}"
  print(f"T(N) = L + c N per vector step; at N = {n}: the measured rate, and what L alone "
        f"(c = 0) and c alone (L = 0) would allow; the target {args.target:,.0f}/s needs "
        f"T({n}) <= {n / args.target * 1e3:.2f} ms")
  print(f"{'variant':<50} {'device':<22} {'L ms':>5} {'c us':>6} {'at ' + str(n):>7} "
        f"{'L alone':>8} {'c alone':>8}")
  for r in rows:
    a = r[at]
    meas = a["measured_env_steps_per_s"]
    print(f"{r['variant']:<50} {str(r['device_kind'])[:22]:<22} "
          f"{r['fixed_ms_per_vector_step']:5.2f} {r['us_per_member_env_step']:6.2f} "
          f"{meas or float('nan'):7.0f} {a['fixed_alone_caps_env_steps_per_s']:8.0f} "
          f"{a['per_member_alone_caps_env_steps_per_s']:8.0f}")
  sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
  from jaxnaf.infra.machine import write_report

  write_report(args.out, {
      "command": "python benchmarks/sweep_bound.py " + " ".join(argv or sys.argv[1:]),
      "source": {"file": args.profile, "command": prof.get("command")},
      "model": "T(N) = L + c N, least squares per variant", "variants": rows})
  return 0


if __name__ == "__main__":
  sys.exit(main())
