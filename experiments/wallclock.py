"""Test return against wall-clock minutes and env steps: K parallel envs per learner
(`--num-envs`) against the paper's one, beside brax's SAC on the same task and machine.

Each run is a process of its own, pinned to one core (jaxnaf-train's default; the peer
likewise), trained for --minutes of wall-clock (`jaxnaf-train --time-limit`; the peer
stops at its first evaluation past the limit). Every run directory holds its own record
(jaxnaf-train's metrics.csv, the peer's evals.csv: wall_s, env_steps, test_return), so
a run that is already complete is read, not run again; a jaxnaf run that is interrupted,
or has trained fewer than --minutes (an earlier, shorter invocation), resumes for the
minutes it lacks. The peer cannot resume: its runs are taken as they are.

    python experiments/wallclock.py --env ant --configs naf-k1,naf-k8,sac-k8 --seeds 0 \\
        --minutes 30 --parallel 2 --out experiments/results/wallclock_ant

writes results_ENV_MINmin.md (per config: test return at fixed minutes, minutes to reach
fixed returns, env-steps/s; mean over seeds, 95% CI where there are several) and
curves_ENV_MINmin.png (test return against minutes and against env steps) into --out;
`--tag T` names them results_ENV_MINmin_T.md and curves_ENV_MINmin_T.png, so that reports
of other configs or seeds over the same runs sit side by side. `--report` only reads.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time

from jaxnaf.infra import machine

K32 = ["--num-envs", "32", "--updates-per-step", "8", "--batch-size", "128"]  # I = 8, batch 128
# K = 128 at K32's replay ratio, as K1024's: I x batch / K = 32 samples drawn per env step
K128 = ["--num-envs", "128", "--updates-per-step", "8", "--batch-size", "512"]
K1024 = ["--num-envs", "1024", "--updates-per-step", "8", "--batch-size", "4096"]
SAC_RECIPE = ["--num-envs", "8", "--updates-per-step", "5", "--batch-size", "256",
              "--min-replay", "8192", "--hidden", "256,256", "--twin-q", "--obs-norm",
              "--lr", "3e-4", "--tau", "5e-3"]


def recipe_but(flags: list[str], changes: dict) -> list[str]:
  """flags with each option in `changes` given a new value (None: the option dropped)."""
  out, i = [], 0
  while i < len(flags):
    name = flags[i]
    takes = i + 1 < len(flags) and not flags[i + 1].startswith("--")
    if name in changes:
      if changes[name] is not None:
        out += [name, changes[name]]
    else:
      out += flags[i:i + 1 + takes]
    i += 1 + takes
  return out


# name -> (learner, flags). The jaxnaf ones are jaxnaf-train options; "sac" is the peer.
CONFIGS = {
    "naf-k1": ("naf", ["--num-envs", "1", "--updates-per-step", "5", "--batch-size", "64"]),
    "naf-k8": ("naf", ["--num-envs", "8", "--updates-per-step", "5", "--batch-size", "64"]),
    "naf-k32": ("naf", K32),
    "naf-twin-k32": ("naf", K32 + ["--twin-q"]),
    # the paper's widest searched noise (scale 1.0: OU action std ~0.37 instead of ~0.11)
    "naf-wide-k32": ("naf", K32 + ["--noise", "1.0"]),
    # PQL/FastTD3's mixed exploration: env k's noise scale falls evenly from 1.0 to 0 over
    # the 32 envs (action std ~0.37 .. 0, as FastTD3's 0.4 .. 0.001)
    "naf-spread-k32": ("naf", K32 + ["--noise", "1.0", "--noise-spread", "1"]),
    # one update per env step (SAC-k8 runs 0.625), at 4x the updates per vector step
    "naf-i32-k32": ("naf", ["--num-envs", "32", "--updates-per-step", "32", "--batch-size",
                            "128"]),
    # the paper's other searched option: batch norm on the nets' inputs and hidden layers
    "naf-bn-k32": ("naf", K32 + ["--batch-norm"]),
    # running observation normalisation, as the peer's normalize_observations
    "naf-on-k32": ("naf", K32 + ["--obs-norm"]),
    # the paper's "locally invariant" exploration: OU with N(0, c P(x)^-1) innovations, the
    # Boltzmann policy exp Q / Z of NAF's quadratic Q (c rescaled to the noise scale)
    "naf-pinv-k32": ("naf", K32 + ["--obs-norm", "--exploration", "pinv"]),
    # soft (maximum-entropy) NAF: targets with the soft value at temperature alpha, acting
    # with its Boltzmann policy N(mu, alpha P^-1) (not in the paper; SAC's entropy, NAF's Q)
    "naf-soft-k32": ("naf", K32 + ["--obs-norm", "--alpha", "0.1", "--exploration",
                                   "boltzmann"]),
    "naf-soft03-k32": ("naf", K32 + ["--obs-norm", "--alpha", "0.03", "--exploration",
                                     "boltzmann"]),
    # ... with the peer's Adam rate and target rate too (3e-4, 5e-3 for 1e-3, 1e-3)
    "naf-on-sac-k32": ("naf", K32 + ["--obs-norm", "--lr", "3e-4", "--tau", "5e-3"]),
    # the peer's whole recipe but its policy: K = 8, 5 updates of batch 256 per vector step
    # after 8,192 transitions, 256x256 nets, two critics, observation normalisation, Adam
    # 3e-4, tau 5e-3 (sac-k8 below); NAF's quadratic Q and DDPG's actor with OU noise
    "naf-sac-k8": ("naf", SAC_RECIPE),
    "ddpg-sac-k8": ("ddpg", SAC_RECIPE + ["--actor-lr", "3e-4"]),
    # naf-sac-k8 with one part of the recipe undone or changed (which part breaks NAF?)
    "naf-sac-k8-1q": ("naf", recipe_but(SAC_RECIPE, {"--twin-q": None})),
    "naf-sac-k8-raw": ("naf", recipe_but(SAC_RECIPE, {"--obs-norm": None})),
    "naf-sac-k8-paper-lr": ("naf", recipe_but(SAC_RECIPE, {"--lr": "1e-3", "--tau": "1e-3"})),
    "naf-sac-k8-200": ("naf", recipe_but(SAC_RECIPE, {"--hidden": "200,200"})),
    "naf-sac-k8-b64": ("naf", recipe_but(SAC_RECIPE, {"--batch-size": "64"})),
    "naf-sac-k8-k32": ("naf", recipe_but(SAC_RECIPE, {"--num-envs": "32",
                                                      "--updates-per-step": "8"})),
    # the update-to-data ratio alone: 2 updates per vector step of 8 (0.25, as K32's 8 / 32)
    "naf-sac-k8-i2": ("naf", recipe_but(SAC_RECIPE, {"--updates-per-step": "2"})),
    # P = L L^T held to exp(2)^2 on the diagonal (default bound 5: exp(5)^2)
    "naf-sac-k8-p2": ("naf", SAC_RECIPE + ["--l-diag-bound", "2"]),
    "ddpg-k8": ("ddpg", ["--num-envs", "8", "--updates-per-step", "5", "--batch-size", "64"]),
    "ddpg-k32": ("ddpg", K32),
    "ddpg-twin-k32": ("ddpg", K32 + ["--twin-q"]),
    "naf-k128": ("naf", K128),
    "ddpg-k128": ("ddpg", K128),
    # a GPU's width (FastTD3's scale): 1,024 envs, 8 updates of batch 4,096 per vector step
    "naf-k1024": ("naf", K1024),
    "ddpg-k1024": ("ddpg", K1024),
    # brax.training.agents.sac: K envs, batch 256, `grad_updates_per_step` per vector step
    "sac-k8": ("sac", dict(num_envs=8, grad_updates_per_step=5, batch_size=256)),
    "sac-k32": ("sac", dict(num_envs=32, grad_updates_per_step=8, batch_size=256)),
    # a GPU's width, as naf-k1024: 8 updates of batch 4,096 per vector step of 1,024 envs
    "sac-k1024": ("sac", dict(num_envs=1024, grad_updates_per_step=8, batch_size=4096)),
}
EVAL_EPISODES = 5
EVAL_EVERY_STEPS = 16_000  # env steps between tests, for every config alike


def peer_schedule(num_envs: int, minutes: float) -> tuple[int, int]:
  """The peer's (num_timesteps, num_evals): brax's SAC tests once per epoch of about
  num_timesteps / num_evals env steps, so an epoch is what ours test at, EVAL_EVERY_STEPS
  and at most once per vector episode (K x 1,000 env steps); num_timesteps only bounds the
  run (the time limit ends it first): 100 env-steps/s per env (at least 20 envs' worth),
  past anything measured (the peer at K = 8 on a CPU core: ~140 in all; ours at
  K = 1,024 on an H200: ~80 per env)."""
  every = max(EVAL_EVERY_STEPS, num_envs * 1000)
  total = max(int(100 * max(num_envs, 20) * 60 * minutes), 2 * every)
  return total, max(2, total // every)


AT_MINUTES = (5, 10, 15, 20, 30, 60)  # those up to --minutes are reported
REACH = {"ant": (1500, 2000, 3000), "halfcheetah": (1000, 2000, 4000),
         "walker2d": (500, 1000, 2000)}


def run_dir(out, env, name, seed) -> str:
  return os.path.join(out, env, name, f"seed-{seed}")


def trained_minutes(where) -> float:
  """Minutes a jaxnaf run has trained (0 before its first checkpointed summary)."""
  path = os.path.join(where, "summary.json")
  if not os.path.exists(path):
    return 0.0
  with open(path) as f:
    return json.load(f)["wall_s"] / 60


def ours_command(env, name, seed, minutes, where) -> list[str]:
  """jaxnaf-train for `minutes`, tested every EVAL_EVERY_STEPS env steps; a run that has
  trained less resumes for the rest."""
  algo, flags = CONFIGS[name]
  k = int(flags[flags.index("--num-envs") + 1])
  every = max(1, EVAL_EVERY_STEPS // 1000)  # episodes of T = 1000 steps (all three tasks)
  if os.path.exists(os.path.join(where, "checkpoints")):
    rest = max(minutes - trained_minutes(where), 0.01)
    return [sys.executable, "-m", "jaxnaf.cli.train", "--resume", where, "--quiet",
            "--time-limit", f"{rest:.3f}m"]
  return [sys.executable, "-m", "jaxnaf.cli.train", "--env", env, "--algo", algo, *flags,
          "--seed", str(seed), "--episodes", str(100_000 * k), "--time-limit", f"{minutes}m",
          "--eval-every", str(every), "--eval-episodes", str(EVAL_EPISODES), "--quiet",
          "--checkpoint-every", "20", "--run-dir", where]


def peer_command(env, name, seed, minutes, where) -> list[str]:
  return [sys.executable, os.path.abspath(__file__), "--peer-worker", "--env", env,
          "--configs", name, "--seeds", str(seed), "--minutes", str(minutes), "--out", where]


def done(where, name, minutes) -> bool:
  if not os.path.exists(os.path.join(where, "summary.json")):
    return False
  return CONFIGS[name][0] == "sac" or trained_minutes(where) >= 0.98 * minutes


def run_machine(where) -> str:
  """The machine a run's log names last ("machine: ..." at each launch), if any."""
  try:
    with open(where + ".log") as f:
      named = [line[len("machine: "):].strip() for line in f if line.startswith("machine: ")]
  except OSError:
    return "not recorded"
  return named[-1] if named else "not recorded"


def launch(env, name, seed, minutes, out):
  where = run_dir(out, env, name, seed)
  os.makedirs(os.path.dirname(where), exist_ok=True)
  make = peer_command if CONFIGS[name][0] == "sac" else ours_command
  log = open(where + ".log", "a")
  log.write(f"machine: {machine.cpu_description()}\n")
  log.flush()
  return subprocess.Popen(make(env, name, seed, minutes, where), stdout=log,
                          stderr=subprocess.STDOUT)


def run_all(args, names, seeds):
  """Every (config, seed) not yet done, --parallel at a time (each pins itself to the
  idlest core)."""
  todo = [(n, s) for n in names for s in seeds
          if not done(run_dir(args.out, args.env, n, s), n, args.minutes)]
  running = []
  while todo or running:
    while todo and len(running) < args.parallel:
      n, s = todo.pop(0)
      print(f"wallclock: {args.env} {n} seed {s} for {args.minutes:g} min", flush=True)
      running.append(((n, s), launch(args.env, n, s, args.minutes, args.out)))
      time.sleep(5)  # the next one sees this one's pinned core as busy
    for item in list(running):
      if item[1].poll() is not None:
        running.remove(item)
        if item[1].returncode:
          print(f"wallclock: {item[0]} exited {item[1].returncode}; see its .log",
                file=sys.stderr)
    time.sleep(2)


# --- the peer: brax's SAC ------------------------------------------------------------------


class _TimeUp(Exception):
  pass


def peer_worker(args) -> int:
  """brax SAC for --minutes on one pinned core; evals.csv gets (wall_s, env_steps,
  test_return) at every evaluation, summary.json at the end."""
  from jaxnaf.infra import runtime

  runtime.configure_threads("1")
  import jax
  import numpy as np

  if not hasattr(jax, "device_put_replicated"):  # removed in JAX 0.10; brax 0.14.2 calls it
    def device_put_replicated(x, devices):
      """x stacked len(devices) times, one slice per device."""
      sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("d",)),
                                            jax.sharding.PartitionSpec("d"))
      return jax.device_put(jax.tree.map(lambda a: np.stack([a] * len(devices)), x),
                            sharding)
    jax.device_put_replicated = device_put_replicated
  from brax import envs
  from brax.training.agents.sac import train as sac

  (name,), (seed,) = args.configs.split(","), [int(s) for s in args.seeds.split(",")]
  kw = CONFIGS[name][1]
  where = args.out
  os.makedirs(where, exist_ok=True)
  rows, t0 = [], [None]
  total, num_evals = peer_schedule(kw["num_envs"], args.minutes)

  def progress(step, metrics):
    now = time.perf_counter()
    if t0[0] is None:
      t0[0] = now  # the first call: after compiling and the initial evaluation
    rows.append({"wall_s": now - t0[0], "env_steps": int(step),
                 "test_return": float(metrics["eval/episode_reward"])})
    with open(os.path.join(where, "evals.csv"), "w", newline="") as f:
      w = csv.DictWriter(f, fieldnames=list(rows[0]))
      w.writeheader()
      w.writerows(rows)
    if now - t0[0] >= 60 * args.minutes:
      raise _TimeUp

  env = envs.get_environment(args.env, backend="mjx")
  try:
    sac.train(environment=env, num_timesteps=total, episode_length=1000,
              num_evals=num_evals, num_eval_envs=EVAL_EPISODES,
              learning_rate=3e-4, discounting=0.99, tau=0.005, reward_scaling=1.0,
              normalize_observations=True, min_replay_size=8192, max_replay_size=1_000_000,
              seed=seed, deterministic_eval=True, progress_fn=progress, **kw)
  except _TimeUp:
    pass
  last = rows[-1]
  with open(os.path.join(where, "summary.json"), "w") as f:
    json.dump({"config": name, "seed": seed, "wall_s": last["wall_s"],
               "env_steps": last["env_steps"],
               "env_steps_per_s": last["env_steps"] / max(last["wall_s"], 1e-9),
               "best_test_return": max(r["test_return"] for r in rows),
               "final_test_return": last["test_return"]}, f, indent=2)
  return 0


# --- the report ------------------------------------------------------------------------------


def curve(where) -> tuple[list[float], ...] | None:
  """(minutes, env steps, test return, mean Q, reward per step) of one run at its tests,
  or None if it has no test yet; the critic's columns (jaxnaf-train's) NaN for the peer."""
  path = os.path.join(where, "evals.csv")
  if not os.path.exists(path):  # jaxnaf-train: the test rows of metrics.csv
    path = os.path.join(where, "metrics.csv")
  if not os.path.exists(path):
    return None
  with open(path, newline="") as f:
    rows = [r for r in csv.DictReader(f) if r.get("test_return") not in ("", None, "nan")]
  if not rows:
    return None
  col = lambda k: [float(r.get(k) or "nan") for r in rows]
  return ([float(r["wall_s"]) / 60 for r in rows], col("env_steps"), col("test_return"),
          col("q"), col("step_reward"))


def until(c, minutes):
  """The curve up to its first test at or past `minutes` (where a --time-limit of that
  many minutes stopped it): a report at a shorter duration than the runs were later
  resumed to reads what that duration's runs had."""
  mins = c[0]
  n = next((i + 1 for i, m in enumerate(mins) if m >= minutes), len(mins))
  return tuple(v[:n] for v in c)


def at_minute(c, minute) -> float:
  """The last test return at or before `minute` (NaN where the run had not got there)."""
  mins, _, rets = c[:3]
  if mins[-1] < minute * 0.98:
    return float("nan")
  return [r for m, r in zip(mins, rets) if m <= minute * 1.02][-1]


def reach_minute(c, level) -> float:
  mins, _, rets = c[:3]
  return next((m for m, r in zip(mins, rets) if r >= level), float("nan"))


def report(args, names, seeds) -> str:
  import numpy as np

  from jaxnaf.infra import report as rep

  curves = {n: [until(c, args.minutes) for s in seeds
                if (c := curve(run_dir(args.out, args.env, n, s)))] for n in names}
  reach = REACH.get(args.env, ())

  def cell(values, fmt=".0f"):
    v = np.asarray([x for x in values if np.isfinite(x)])
    if not len(v):
      return "-"
    if len(v) == 1:
      return f"{v[0]:{fmt}}" if len(values) == 1 else f"{v[0]:{fmt}} (1 of {len(values)})"
    m, h = rep.mean_ci(v)
    return f"{m:{fmt}} ± {h:{fmt}}" + ("" if len(v) == len(values) else f" ({len(v)} of "
                                                                    f"{len(values)})")

  at = [m for m in AT_MINUTES if m <= args.minutes]
  head = (["config", "seeds", "minutes run", "env-steps/s", "first test"]
          + [f"return at {m} min" for m in at] + [f"min to {r}" for r in reach]
          + ["best return", "final return", "mean Q at the end", "reward per step at the end"])
  rows = []
  for n in names:
    cs = curves[n]
    if not cs:
      continue
    speed = [c[1][-1] / max(c[0][-1] * 60, 1e-9) for c in cs]
    rows.append(
        [n, str(len(cs)), cell([c[0][-1] for c in cs]), cell(speed), cell([c[2][0] for c in cs])]
        + [cell([at_minute(c, m) for c in cs]) for m in at]
        + [cell([reach_minute(c, r) for c in cs]) for r in reach]
        + [cell([max(c[2]) for c in cs]), cell([c[2][-1] for c in cs]),
           cell([c[3][-1] for c in cs]), cell([c[4][-1] for c in cs], ".2f")])
  _plot(args, curves)
  # env-steps/s compare only on one machine: name each run's (a resumed run, its last)
  machines = {}
  for n in names:
    for s in seeds:
      if os.path.exists((where := run_dir(args.out, args.env, n, s)) + ".log"):
        machines.setdefault(run_machine(where), []).append(f"{n} seed {s}")
  where_ran = ["", "Machines:"] + [f"- {m}: {', '.join(runs)}" for m, runs in machines.items()]
  return "\n".join(rep.markdown_table(head, rows) + where_ran)


def report_name(args) -> str:
  """ENV_MINmin[_TAG]: the stem of a report's results_*.md and curves_*.png."""
  return f"{args.env}_{args.minutes:g}min" + (f"_{args.tag}" if args.tag else "")


def _plot(args, curves):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from jaxnaf.infra import rundir

  fig, axes = plt.subplots(1, 2, figsize=(11, 4))
  for i, (n, cs) in enumerate(curves.items()):
    for j, c in enumerate(cs):
      kw = dict(color=f"C{i}", alpha=0.8, label=n if j == 0 else None)
      axes[0].plot(c[0], c[2], **kw)
      axes[1].plot(c[1], c[2], **kw)
  axes[0].set_xlabel("wall-clock minutes (one core each)")
  axes[1].set_xlabel("env steps")
  for ax in axes:
    ax.set_ylabel("test return")
    ax.grid(alpha=0.3)
  axes[0].legend()
  fig.suptitle(f"{args.env}: test return, each seed a line")
  fig.tight_layout()
  rundir.write_atomically(os.path.join(args.out, f"curves_{report_name(args)}.png"),
                          lambda path: fig.savefig(path, dpi=100, format="png"))
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="ant", choices=sorted(REACH))
  p.add_argument("--configs", default="naf-k1,naf-k8,sac-k8",
                 help="comma-separated: " + ", ".join(CONFIGS))
  p.add_argument("--seeds", default="0")
  p.add_argument("--minutes", type=float, default=30.0)
  p.add_argument("--parallel", type=int, default=2, help="runs at a time (one core each)")
  p.add_argument("--out", default="experiments/results/wallclock")
  p.add_argument("--report", action="store_true", help="only read the runs and report")
  p.add_argument("--tag", default="", help="suffix of the report's file names (default none)")
  p.add_argument("--peer-worker", action="store_true", help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  names = args.configs.split(",")
  for n in names:
    if n not in CONFIGS:
      p.error(f"configs: unknown {n!r}; valid: {', '.join(CONFIGS)}")
  if args.tag and not all(c.isalnum() or c in "-_" for c in args.tag):
    p.error(f"--tag: letters, digits, '-' and '_' only, not {args.tag!r}")
  seeds = [int(s) for s in args.seeds.split(",")]
  if args.peer_worker:
    return peer_worker(args)
  if not args.report:
    run_all(args, names, seeds)
  table = report(args, names, seeds)
  command = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--report"]
  text = (f"# {args.env}: test return against wall-clock\n\n"
          f"`python experiments/wallclock.py {' '.join(command)}`\n\n"
          f"Each run a process of its own (on a CPU, pinned to a core of its own), "
          f"{args.parallel} at a time; minutes of training (compiles excluded), tests of "
          f"{EVAL_EPISODES} episodes every ~{EVAL_EVERY_STEPS} env steps (with K envs at "
          f"most once per vector episode, K x 1,000 env steps). 'first test': the barely "
          f"trained policy"
          + (" (brax's ant pays ~1,000 for standing still)" if args.env == "ant" else "")
          + f".\n\n{table}\n")
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, f"results_{report_name(args)}.md"), "w") as f:
    f.write(text)
  print(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
