"""The paper-budget runs, resumed slice by slice on one core until each is complete.

Each run is one `jaxnaf-sweep` (its seeds one program, checkpointed every few episodes), so
it stops at a time limit and resumes bit for bit. Run directories live outside the source
checkout, in $JAXNAF_RUNS (default ~/jaxnaf-runs), so a fresh checkout loses nothing; a
ledger there (slices.jsonl) records each slice's wall time and episodes, from which the
rate and the hours left are measured. A run directory can still vanish with its machine:
what `collect` copied into experiments/results (a complete run's outputs, the ledger as
experiments/results/slices.jsonl) is what git keeps, and a run committed there counts as
complete, so it is neither started again nor left out of its group's table.

    python experiments/pending.py                          # what is done, what is left
    python experiments/pending.py run --limit 5400 --core 1   # 90 minutes of slices on core 1
    python experiments/pending.py run --only gripper-naf --limit 3600
    python experiments/pending.py run --only gripper-naf --core 0,1 --devices 2 --limit 9000
    python experiments/pending.py collect                  # completed runs into experiments/results
    python experiments/pending.py command --only fitted     # its command, to run it elsewhere
    python experiments/pending.py collect --only fitted --from RUN_DIR   # a run made elsewhere

A run made elsewhere (all its seeds in one vmapped program on a GPU, say, with the run's
own options and any of `--run-dir`, `--checkpoint-every`, `--devices`, `--threads`,
`--quiet`, `--update-gate` beside them) is collected with `--from`: its sweep.json must be
complete and its command the plan's.

`run` resumes the runs already started first, then starts the rest in the plan's order
(Table 2 on the true dynamics, Figure 2c, Table 1's gripper row), each for what is left of
--limit; a run that completes is collected at once: its tables, summaries, evaluations and
figures (not its checkpoints) are copied to experiments/results/<group>/<name>/ and the
group's table is rebuilt, ready to commit.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from typing import NamedTuple

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "experiments", "results")
# What a completed run's directory keeps in git: tables, summaries and figures.
KEPT = ("sweep.json", "members.csv", "results.md", "results.csv", "summary.csv", "evals.csv",
        "curves.png")
MARGIN_S = 300  # a slice's compile, last chunk and final checkpoint, past its time limit
RUN_OPTS = ("--checkpoint-every", "10", "--devices", "1", "--threads", "1", "--quiet")


class Run(NamedTuple):
  group: str  # experiments/results/<group>: the table it belongs to
  name: str  # its directory in the group
  argv: tuple  # jaxnaf-sweep's options, but --run-dir, --time-limit and RUN_OPTS
  episodes: int
  estimate: float  # episodes an hour on one core, measured before it started (first slice)


def _true(label, *flags):  # Table 2 on reacher3_single's true dynamics: 5 seeds, 100 episodes
  argv = ("--env", "reacher3_single", "--seeds", "5", "--episodes", "100", "--eval-every", "5",
          "--imagination-episodes", "50", *flags)
  # the true model: 2.8 env-steps/s a member, 5 members looped, T = 100: ~20 episodes an
  # hour; without one, NAF alone (~100 env-steps/s a member): ~700
  return Run("table2_true_reacher3_single", label, argv, 100, 20.0 if flags else 700.0)


def _fig2c(label, *flags):  # Figure 2c on gripper_single: 5 seeds, 300 episodes, l = 5
  argv = ("--env", "gripper_single", "--seeds", "5", "--episodes", "300", "--eval-every", "10",
          "--rollout-length", "5", "--imagination-episodes", "130", *flags)
  # 11 env-steps/s a member (fitted), 5 members looped, T = 150: ~53 episodes an hour;
  # without a model, gripper's 140 env-steps/s for 5 members: ~670
  return Run("fig2c_gripper_single", label, argv, 300, 53.0 if flags else 670.0)


def _table1(algo, lr):  # Table 1's gripper row at the paper's 2,420 episodes (table1_paper.sh)
  argv = ("--env", "gripper", "--algo", algo, "--seeds", "5", "--lr", lr, "--noise", "0.3",
          "--episodes", "2420", "--eval-every", "10", "--buffer-capacity", "100000")
  # NAF on gripper alone: 122 env-steps/s on one core (benchmarks/results/cpu_gripper_naf.json),
  # 5 members looped, T = 150: ~585 episodes an hour (~4.1 h); on two CPU devices (3 + 3
  # padded) ~975 (~2.5 h). DDPG's update is cheaper: an upper bound for it.
  return Run("table1_paper", f"gripper-{algo}", argv, 2420, 585.0)


PLAN = (
    _true("none"),
    _true("ilqg-0.5", "--model", "true", "--ilqg-mix", "0.5", "--imagine", "off"),
    _true("ilqg-1", "--model", "true", "--ilqg-mix", "1.0", "--imagine", "off"),
    _true("imr", "--model", "true"),
    _true("imr+ilqg-0.5", "--model", "true", "--ilqg-mix", "0.5"),
    _true("imr+ilqg-1", "--model", "true", "--ilqg-mix", "1.0"),
    _fig2c("none"),
    _fig2c("fitted", "--model", "fitted"),
    _fig2c("fitted-gmm", "--model", "fitted", "--prior", "gmm"),
    _fig2c("nn", "--model", "nn"),
    _table1("naf", "1e-4"),
    _table1("ddpg", "1e-3"),
)


def runs_root() -> str:
  return os.path.abspath(os.path.expanduser(os.environ.get("JAXNAF_RUNS", "~/jaxnaf-runs")))


def run_dir(run: Run) -> str:
  return os.path.join(runs_root(), run.group, run.name)


def committed_dir(run: Run) -> str:
  """Where `collect` puts the run's outputs in the source tree."""
  return os.path.join(RESULTS, run.group, run.name)


def committed(run: Run) -> bool:
  """Complete and collected: its outputs are in experiments/results (so in git)."""
  try:
    with open(os.path.join(committed_dir(run), "sweep.json")) as f:
      return json.load(f).get("status") == "complete"
  except (OSError, ValueError):
    return False


def _sweep_json(run: Run) -> dict | None:
  try:
    with open(os.path.join(run_dir(run), "sweep.json")) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def episodes_done(run: Run) -> float:
  """Episodes every seed has done: the last slice's record, or the newest checkpoint (a
  slice killed before it wrote its record)."""
  saved = _sweep_json(run)
  if (saved and saved.get("status") == "complete") or (saved is None and committed(run)):
    return float(run.episodes)
  done = max((p.get("episodes_done", 0.0) for p in (saved or {}).get("programs", [])),
             default=0.0)
  ckpts = os.path.join(run_dir(run), "program-0", "checkpoints")
  if os.path.isdir(ckpts):  # one chunk is one episode for these runs
    done = max([done, *(float(s) for s in os.listdir(ckpts) if s.isdigit())])
  return done


def state(run: Run) -> str:
  saved = _sweep_json(run)
  if saved is None:  # its directory gone with a machine, or never made
    return "complete" if committed(run) else "not started"
  return "complete" if saved.get("status") == "complete" else "partial"


def _read_ledger(path: str) -> list[dict]:
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def _slice_key(s: dict) -> tuple:
  return s["run"], s.get("start"), s["episodes_before"], s["episodes_after"]


def ledger_path() -> str:
  """The ledger's copy in git: every slice's record."""
  return os.path.join(RESULTS, "slices.jsonl")


def ledger() -> list[dict]:
  """Every slice on record: this machine's (runs root) and the committed copy, once each."""
  seen, out = set(), []
  for s in _read_ledger(os.path.join(runs_root(), "slices.jsonl")) + _read_ledger(ledger_path()):
    if _slice_key(s) not in seen:
      seen.add(_slice_key(s))
      out.append(s)
  return out


def save_ledger() -> None:
  """The merged ledger into experiments/results (atomically): the measured rates survive a
  lost runs root."""
  rows = sorted(ledger(), key=lambda s: (s.get("start") or 0.0, s["run"]))
  path = ledger_path()
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.writelines(json.dumps(s) + "\n" for s in rows)
  os.replace(tmp, path)


def rate(run: Run) -> tuple[float, str]:
  """(episodes an hour, where the figure comes from): this run's slices where it has any."""
  mine = [s for s in ledger() if s["run"] == f"{run.group}/{run.name}"]
  wall = sum(s["wall_s"] for s in mine)
  eps = sum(s["episodes_after"] - s["episodes_before"] for s in mine)
  if wall > 0 and eps > 0:
    return eps / wall * 3600, f"measured over {len(mine)} slice(s)"
  return run.estimate, "estimate"


def status(plan=PLAN) -> list[list]:
  rows = []
  for run in plan:
    done, (per_h, src) = episodes_done(run), rate(run)
    left = max(run.episodes - done, 0) / per_h
    rows.append([f"{run.group}/{run.name}", state(run), f"{done:.0f}/{run.episodes}",
                 f"{per_h:.0f} ({src})", f"{left:.1f}"])
  return rows


def print_status(plan=PLAN) -> None:
  rows = status(plan)
  head = ["run", "state", "episodes", "episodes/h (its slices, or one core)", "hours left"]
  widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
  for r in [head, ["-" * w for w in widths], *rows]:
    print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip())
  total = sum(float(r[-1]) for r in rows)
  print(f"{sum(r[1] == 'complete' for r in rows)} of {len(rows)} complete; "
        f"{total:.1f} core-hours left at these rates (runs in {runs_root()})")


def command(run: Run, limit_s: float, core: str | None, devices: int = 1) -> list[str]:
  """The slice's command: a resume where the run has started (on the devices it started
  with: the sweep keeps its command), else its start on `devices` CPU devices (one core
  each: `core` should name as many)."""
  sweep = [sys.executable, "-m", "jaxnaf.cli.sweep"]
  limit = ["--time-limit", str(int(limit_s))]
  pin = ["taskset", "-c", str(core)] if core is not None and shutil.which("taskset") else []
  if state(run) == "not started":
    opts = list(RUN_OPTS)
    opts[opts.index("--devices") + 1] = str(devices)
    if devices > 1:  # one single-threaded device per core ('1' pins the process to one)
      opts[opts.index("--threads") + 1] = "flags1"
    return [*pin, *sweep, *run.argv, *opts, *limit, "--run-dir", run_dir(run)]
  return [*pin, *sweep, "--resume", run_dir(run), *limit, "--quiet"]


def slice_run(run: Run, limit_s: float, core: str | None, devices: int = 1) -> int:
  """One slice of `run`, at most limit_s (plus MARGIN_S); the ledger gets its figures."""
  cmd = command(run, limit_s, core, devices)
  os.makedirs(os.path.join(runs_root(), "logs"), exist_ok=True)
  log = os.path.join(runs_root(), "logs", f"{run.group}-{run.name}.log")
  before, t0 = episodes_done(run), time.time()
  print(f"pending: {run.group}/{run.name} for {limit_s / 60:.0f} min: {shlex.join(cmd)}",
        flush=True)
  with open(log, "a") as f:
    f.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(cmd)}\n")
    f.flush()
    rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
  entry = {"run": f"{run.group}/{run.name}", "start": t0, "wall_s": time.time() - t0,
           "episodes_before": before, "episodes_after": episodes_done(run), "rc": rc,
           "cores": core}
  with open(os.path.join(runs_root(), "slices.jsonl"), "a") as f:
    f.write(json.dumps(entry) + "\n")
  print(f"pending: {run.group}/{run.name}: episodes {before:.0f} -> "
        f"{entry['episodes_after']:.0f} of {run.episodes} in {entry['wall_s'] / 60:.1f} min "
        f"(exit {rc}; log {log})", flush=True)
  return rc


# Options of a run's command that change where or how it runs, not what it computes (the
# update gate: bit for bit the same, tests/test_update_gate.py).
FREE_OPTS = {"--run-dir", "--checkpoint-every", "--keep-checkpoints", "--devices",
             "--threads", "--quiet", "--time-limit", "--update-gate", "--member-batch"}


def _options(argv) -> dict:
  """{flag: value or True} of a jaxnaf-sweep command line."""
  out, argv = {}, list(argv)
  for i, a in enumerate(argv):
    if a.startswith("--"):
      nxt = argv[i + 1] if i + 1 < len(argv) else None
      out[a] = nxt if nxt is not None and not nxt.startswith("--") else True
  return out


def foreign_error(run: Run, src: str) -> str | None:
  """Why the run directory `src` is not a complete run of `run`'s command, or None."""
  try:
    with open(os.path.join(src, "sweep.json")) as f:
      saved = json.load(f)
  except (OSError, ValueError) as e:
    return f"--from: {src}: no readable sweep.json ({e.__class__.__name__})"
  if saved.get("status") != "complete":
    return f"--from: {src}: the sweep is {saved.get('status', 'not complete')!r}, not complete"
  want, got = _options(run.argv), _options(saved.get("argv", ()))
  extra = {k: v for k, v in got.items() if k not in FREE_OPTS and want.get(k) != v}
  missing = {k: v for k, v in want.items() if got.get(k) != v}
  if extra or missing:
    return (f"--from: {src} is not {run.group}/{run.name}'s command: "
            f"it lacks {missing or '{}'} and adds {extra or '{}'}")
  return None


def collect(plan=PLAN, source: str | None = None) -> list[str]:
  """Copies each complete run's outputs into experiments/results and rebuilds the tables of
  the groups that changed; with `source` (plan: one run), that run directory's instead of
  the runs root's. -> the directories written."""
  written, groups = [], []
  for run in plan:
    src = run_dir(run) if source is None else source
    try:
      with open(os.path.join(src, "sweep.json")) as f:
        saved = json.load(f)
    except (OSError, ValueError):
      saved = None
    if not saved or saved.get("status") != "complete":
      continue  # not complete here (it may be committed already: nothing to copy)
    dest = committed_dir(run)
    os.makedirs(dest, exist_ok=True)
    for name in KEPT:
      src_file = os.path.join(src, name)
      if os.path.exists(src_file):
        shutil.copy2(src_file, os.path.join(dest, name))
    written.append(dest)
    groups.append(run.group) if run.group not in groups else None
  for group in groups:  # over every committed variant of the group, in the plan's order
    rebuild(group, [r for r in PLAN if r.group == group and committed(r)])
  save_ledger()
  return written


# The rows Table 1 takes from shorter budgets until their paper-budget runs exist
# (docs/reproducing.md gives the same command).
TABLE1_INCLUDES = ("table1_cpu_halfcheetah40", "table1_cpu_walker2d40", "table1_cpu")


def table1_command(out: str) -> list[str]:
  inc = [a for d in TABLE1_INCLUDES for a in ("--include", os.path.join(RESULTS, d))]
  return [sys.executable, "experiments/table1.py", "--out", out, *inc]


def rebuild(group: str, done: list[Run]) -> None:
  """The group's table over its committed runs (experiments/results/<group>/<name>/)."""
  out = os.path.join(RESULTS, group)
  if group == "table1_paper":
    subprocess.check_call(table1_command(out), cwd=REPO)
    return
  # Table 2 and Figure 2c: experiments/imagination.py's table, from the sweeps' evaluations
  sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
  import imagination

  previous = imagination.previous_rows(out)
  rows_by_variant = {run.name: imagination.load_sweep(committed_dir(run), previous.get(run.name))
                     for run in done}
  first = done[0].argv
  args = argparse.Namespace(env=first[first.index("--env") + 1], seeds="0,1,2,3,4",
                            episodes=done[0].episodes,
                            eval_every=int(first[first.index("--eval-every") + 1]))
  imagination.summarise(rows_by_variant, out, args,
                        command=f"python experiments/pending.py collect ({len(done)} of "
                                f"{sum(r.group == group for r in PLAN)} variants complete)")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("action", nargs="?", default="status",
                 choices=("status", "run", "collect", "command"))
  p.add_argument("--limit", type=float, default=3600,
                 help="run: seconds of slices in all (default: 3600)")
  p.add_argument("--core", default=None,
                 help="run: pin each slice to these cores (taskset -c: 1, or 0,1); "
                      "default: not pinned")
  p.add_argument("--devices", type=int, default=1,
                 help="run: CPU devices (one core each) for a run it starts, its members "
                      "split over them (a resume keeps the run's own); default: 1")
  p.add_argument("--from", dest="source", default="", metavar="RUN_DIR",
                 help="collect: the run directory of the one run --only names, made elsewhere")
  p.add_argument("--only", default="",
                 help="comma-separated run names (e.g. gripper-naf, table2_true_reacher3_single/imr)")
  args = p.parse_args(argv)
  plan = PLAN
  if args.only:
    want = args.only.split(",")
    plan = tuple(r for r in PLAN if r.name in want or f"{r.group}/{r.name}" in want)
    if not plan:
      p.error(f"--only: no run named {args.only!r}; runs: "
              + ", ".join(f"{r.group}/{r.name}" for r in PLAN))
  if args.limit <= MARGIN_S and args.action == "run":
    p.error(f"--limit: must exceed {MARGIN_S} s (a slice's compile and final checkpoint)")
  if args.action == "status":
    print_status(plan)
  elif args.action == "command":  # each pending run whole, in one go (a GPU vmaps its seeds)
    for run in plan:
      if state(run) != "complete":
        print(shlex.join(["python", "-m", "jaxnaf.cli.sweep", *run.argv, "--checkpoint-every",
                          "1000", "--run-dir", f"runs/{run.group}-{run.name}"]))
  elif args.action == "collect":
    if args.source:
      if len(plan) != 1:
        p.error("--from: name the one run it holds with --only")
      err = foreign_error(plan[0], args.source)
      if err:
        p.error(err)
    for d in collect(plan, args.source or None):
      print(f"pending: collected {os.path.relpath(d, REPO)}")
  else:
    end = time.time() + args.limit
    order = sorted(plan, key=lambda r: state(r) != "partial")  # started ones first
    for run in order:
      left = end - time.time() - MARGIN_S
      if left < 60:
        break
      if state(run) == "complete":
        continue
      slice_run(run, left, args.core, args.devices)
      if state(run) == "complete":
        for d in collect(tuple(r for r in PLAN if r.group == run.group)):
          print(f"pending: collected {os.path.relpath(d, REPO)}")
    print_status(plan)
  return 0


if __name__ == "__main__":
  sys.exit(main())
