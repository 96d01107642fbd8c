"""The peak of a quadratic: where NAF's V = max_u Q sits when Q is not quadratic in u.

A continuing probe whose answer is known. The observation x ~ U[-1, 1]^dx says nothing (x'
is drawn afresh each step) and the reward depends on the action alone, at most 1, at u = 0,
so V*(x) = 1 / (1 - gamma) = 100 at gamma = 0.99 for every x. The behaviour is fixed,
u = clip(sigma n, -1, 1), n ~ N(0, I_du), du = 8 (ant's), and NAF learns from a replay of
its transitions with its own update (`jaxnaf.algos.naf`; targets r + gamma (1 - terminal) V'(x')).
Three rewards:

- `quadratic`: r = 1 - mean_i u_i^2, never terminal. NAF's Q can be exact.
- `cliff`: r = 1 where max_i |u_i| <= 0.5, else 0, never terminal: flat near the peak, then
  a drop (a cost that small deviations do not pay and large ones do).
- `fall`: r = 1, and the transition is terminal where max_i |u_i| > 0.5: small deviations
  are free, large ones end the episode (ant's structure: upright pays +1 per step, a fall
  ends the episode).

With x uninformative the fit of Q is the least-squares quadratic in u of its targets, and
its peak is V. For `quadratic` and `cliff` the targets are r(u) + gamma V', so the fixed
point is V = p / (1 - gamma), p the peak of the least-squares quadratic of r(u) under the
behaviour: NAF's V overestimates by (p - 1) / (1 - gamma), a misfit multiplied by 100. For
`fall` the targets are s(u) (1 + gamma V'), s = 1 where safe, so V = p / (1 - gamma p), p
the peak of the quadratic fit of s(u) (p = 1 where no data fall). A quadratic cannot follow
a cliff: where data fall, p > 1, and beyond p = 1 / gamma (a 1% overshoot at gamma = 0.99)
there is no fixed point and V grows without bound. So NAF either explores narrowly enough
never to fall (V stays at the standing value) or its V leaves the truth. The closed-form p
is computed here by least squares on 2^20 draws; NAF's V is its mean over held-out x after
training.

    python experiments/naf_bias.py --out experiments/results/naf_bias

writes naf_bias.json and naf_bias.md into --out.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import types

import numpy as np

GAMMA = 0.99
DX, DU = 4, 8
FALL_AT = 0.5  # max_i |u_i| beyond this ends the episode (`fall`)
REWARDS = ("quadratic", "cliff", "fall")
SIGMAS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5)


def reward(kind: str, u):
  """(r, terminal) of actions u [N, du]."""
  if kind == "quadratic":
    return 1.0 - np.mean(u**2, axis=-1), np.zeros(u.shape[:-1])
  fell = np.max(np.abs(u), axis=-1) > FALL_AT
  if kind == "cliff":
    return np.where(fell, 0.0, 1.0), np.zeros(u.shape[:-1])
  return np.where(fell, 0.0, 1.0), fell.astype(np.float32)


def quadratic_peak(y: np.ndarray, u: np.ndarray) -> float:
  """The maximum over u of the least-squares quadratic fit of y(u); where the fit is not
  concave (too few falls to curve it), its value at u = 0, where the symmetric truth peaks.

  y [N], u [N, du]; features 1, u_i, u_i u_j (i <= j)."""
  n, du = u.shape
  iu = np.triu_indices(du)
  feats = np.concatenate([np.ones((n, 1)), u, (u[:, :, None] * u[:, None, :])[:, iu[0], iu[1]]],
                         axis=1)
  w, *_ = np.linalg.lstsq(feats, y, rcond=None)
  c, b = w[0], w[1:1 + du]
  h = np.zeros((du, du))
  h[iu] = w[1 + du:]
  h = h + h.T  # y = c + b.u + 1/2 u^T H u with H = h + h^T (the diagonal counted twice)
  if np.linalg.eigvalsh(h).max() >= 0:
    return float(c)
  u_star = -np.linalg.solve(h, b)
  return float(c + b @ u_star + 0.5 * u_star @ h @ u_star)


def behaviour(rng, sigma, n, du=DU):
  """u = clip(sigma n, -1, 1) [n, du]."""
  return np.clip(sigma * rng.standard_normal((n, du)), -1.0, 1.0).astype(np.float32)


def closed_form(kind: str, sigma: float, du: int = DU, n: int = 2**20, seed: int = 0) -> dict:
  """The fixed point the least-squares quadratic predicts for V, and the data's fall rate."""
  u = behaviour(np.random.default_rng(seed), sigma, n, du).astype(np.float64)
  r, term = reward(kind, u)
  if kind in ("quadratic", "cliff"):  # targets r + gamma V': the peak shifts by gamma V'
    p = quadratic_peak(r, u)
    v = p / (1 - GAMMA)
  else:  # targets s (1 + gamma V')
    p = quadratic_peak(1.0 - term, u)
    v = p / (1 - GAMMA * p) if GAMMA * p < 1 else float("inf")
  beyond = np.max(np.abs(u), axis=-1) > FALL_AT  # past the cliff (`cliff`, `fall`)
  return {"falls": 0.0 if kind == "quadratic" else float(beyond.mean()), "peak": p,
          "v_predicted": v}


def train_naf(kind: str, sigma: float, updates: int, du: int = DU, hidden=(64, 64),
              tau: float = 0.02, batch_size: int = 256, n: int = 2**16, seed: int = 0) -> dict:
  """NAF's V (mean over held-out x) after `updates` updates (a multiple of 20) on a replay
  of n transitions of the behaviour; V at every twentieth of them in "v_curve"."""
  import jax
  import jax.numpy as jnp

  from jaxnaf import config as jcfg
  from jaxnaf.algos import naf
  from jaxnaf.algos.learner import minibatch_updates
  from jaxnaf.algos.replay import ReplayState, Transition

  task = types.SimpleNamespace(obs_size=DX, action_size=du,
                               action_low=-np.ones(du, np.float32),
                               action_high=np.ones(du, np.float32))
  cfg = jcfg.TrainConfig(hidden=tuple(hidden), batch_size=batch_size,
                         buffer_capacity=1024).validate()
  learner = naf.make(cfg, task)
  hp = jcfg.HParams(lr=1e-3, tau=tau, gamma=GAMMA).validate().as_arrays()
  rng = np.random.default_rng(seed)
  u = behaviour(rng, sigma, n, du)
  r, term = reward(kind, u)
  data = Transition(x=rng.uniform(-1, 1, (n, DX)).astype(np.float32), u=u,
                    r=np.asarray(r, np.float32),
                    x_next=rng.uniform(-1, 1, (n, DX)).astype(np.float32),
                    terminal=np.asarray(term, np.float32), t=np.zeros(n, np.int32))
  replay = ReplayState(jax.tree.map(jnp.asarray, data), jnp.zeros((), jnp.int32),
                       jnp.asarray(n, jnp.int32))  # full: minibatches uniform over all n
  x_test = jnp.asarray(rng.uniform(-1, 1, (1024, DX)), jnp.float32)
  zero_u = jnp.zeros((1024, du))

  @jax.jit
  def run(state, key):
    def block(s, k):  # V after every block of updates
      s, _ = minibatch_updates(learner, s, replay, k, hp, updates // 20, cfg.batch_size)
      mu = learner.policy(s, x_test)
      return s, (jnp.mean(learner.q(s, x_test, mu)), jnp.mean(jnp.abs(mu)),
                 jnp.mean(learner.q(s, x_test, zero_u)))
    return jax.lax.scan(block, state, jax.random.split(key, 20))

  state = learner.init(jax.random.key(seed))
  state, (v, mu_abs, q0) = run(state, jax.random.key(seed + 1))
  v = np.asarray(v)
  return {"v_naf": float(v[-1]), "v_naf_at_half": float(v[9]), "mu_abs": float(mu_abs[-1]),
          "q_at_zero": float(np.asarray(q0)[-1]), "nonfinite": int(state.nonfinite),
          "v_curve": [float(a) for a in v]}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--updates", type=int, default=20_000, help="NAF updates per cell")
  p.add_argument("--out", default="experiments/results/naf_bias")
  args = p.parse_args(argv)
  if args.updates < 20 or args.updates % 20:
    p.error(f"--updates: {args.updates} must be a positive multiple of 20")
  from jaxnaf.infra import report as rep
  from jaxnaf.infra import rundir

  os.makedirs(args.out, exist_ok=True)
  cells, t0 = [], time.perf_counter()
  for kind in REWARDS:
    for sigma in SIGMAS:
      cell = {"reward": kind, "sigma": sigma, **closed_form(kind, sigma),
              **train_naf(kind, sigma, args.updates)}
      cells.append(cell)
      print(f"{kind:9s} sigma {sigma:4.2f}: falls {cell['falls']:.3f} peak {cell['peak']:.4f} "
            f"V predicted {cell['v_predicted']:9.1f}, NAF {cell['v_naf']:9.1f} "
            f"(half-way {cell['v_naf_at_half']:.1f})", flush=True)
  meta = {"command": "python experiments/naf_bias.py " + " ".join(
              argv if argv is not None else sys.argv[1:]),
          "gamma": GAMMA, "dx": DX, "du": DU, "fall_at": FALL_AT, "updates": args.updates,
          "v_true": 1 / (1 - GAMMA), "seconds": time.perf_counter() - t0, "cells": cells}
  rundir.write_json(os.path.join(args.out, "naf_bias.json"), meta)
  fmt = lambda v: "diverges" if not np.isfinite(v) else f"{v:,.1f}"  # noqa: E731
  head = ["reward", "sigma", "data past the cliff", "quadratic fit's peak p", "V predicted",
          f"NAF's V after {args.updates // 2:,} / {args.updates:,} updates", "true V"]
  rows = [[c["reward"], f"{c['sigma']:g}", f"{c['falls']:.1%}", f"{c['peak']:.4f}",
           fmt(c["v_predicted"]), f"{fmt(c['v_naf_at_half'])} / {fmt(c['v_naf'])}", "100"]
          for c in cells]
  text = "\n".join([f"`{meta['command']}`", ""] + rep.markdown_table(head, rows)) + "\n"
  rundir.write_text(os.path.join(args.out, "naf_bias.md"), text)
  print(text)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
