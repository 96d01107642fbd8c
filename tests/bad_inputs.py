"""Bad input, each as a user would type it: exactly one line on stderr, a non-zero exit,
no traceback, and no run directory left where the case names a new one.

    python tests/bad_inputs.py                 # every case, a table on stdout
    python tests/bad_inputs.py --markdown      # the table docs/reliability.md holds
    python tests/bad_inputs.py --only 3,17     # some of them

Each case runs the real command in a subprocess. Paths in a case's arguments are
placeholders filled per case: {new} a directory that does not exist yet (and must not
after), {file} a plain file, {empty} an empty directory, {badjson} a directory whose
config.json is not JSON, {nockpt} a train run's config.json without checkpoints,
{badsweep} a directory whose sweep.json is not JSON, {sweepdir} a sweep.json.
TINY in the table: tests/tiny.py's run, one episode, into {new} (for jaxnaf-sweep the
like sweep, one seed on one device). tests/test_nothing_lost.py runs a few of them in
the suite.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(os.path.dirname(HERE), "src")
sys.path[:0] = [HERE, SRC]

from tiny import TINY  # noqa: E402

T = [*TINY, "--episodes", "1", "--run-dir", "{new}"]  # a wrongly accepted case ends fast
S = ["--env", "lqr", "--horizon", "20", "--hidden", "16,16", "--episodes", "1", "--seeds",
     "1", "--devices", "1", "--quiet", "--run-dir", "{new}"]
GL = {"MUJOCO_GL": "bogus"}

# (command, argv, environment, what the line must contain)
CASES = [
    ("train", [*T, "--no-such-option"], {}, "unrecognized arguments: --no-such-option"),
    ("train", [*T, "--hid", "8"], {}, "unrecognized arguments: --hid 8"),
    ("train", [*T, "--hidden", "abc"], {}, "argument --hidden: expected comma-separated"),
    ("train", [*T, "--hidden", "0"], {}, "--hidden"),
    ("train", [*T, "--batch-size", "x"], {}, "invalid int value: 'x'"),
    ("train", [*T, "--batch-size", "0"], {}, "batch_size: must be >= 1"),
    ("train", [*T, "--env", "nosuch"], {}, "env: unknown environment 'nosuch'"),
    ("train", [*T, "--backend", "nosuch"], {}, "backend"),
    ("train", [*T, "--algo", "nosuch"], {}, "algo"),
    ("train", [*T, "--precision", "fp16"], {}, "precision"),
    ("train", [*T, "--exploration", "nosuch"], {}, "exploration"),
    ("train", [*T, "--exploration", "pinv", "--algo", "ddpg"], {}, "it needs --algo naf"),
    ("train", [*T, "--alpha", "-1"], {}, "alpha: the soft-NAF temperature must be >= 0"),
    ("train", [*T, "--alpha", "1", "--algo", "ddpg"], {}, "alpha: soft values need NAF"),
    ("train", [*T, "--noise-spread", "2"], {}, "noise_spread: is a fraction"),
    ("train", [*T, "--noise-spread", "0.5"], {}, "noise_spread: spreads the noise scale"),
    ("train", [*T, "--horizon", "-1"], {}, "horizon: must be >= 0"),
    ("train", [*T, "--horizon", "99999999999"], {}, "horizon: at most 2147483647 steps"),
    ("train", [*T, "--episodes", "-1"], {}, "episodes: must be >= 0"),
    ("train", [*T, "--episodes", "100000000000000"], {}, "more than the int32 step counter"),
    ("train", [*T, "--episodes", "1e14"], {}, "invalid int value: '1e14'"),
    ("train", [*T, "--num-envs", "0"], {}, "num_envs: must be >= 1"),
    ("train", [*T, "--buffer-capacity", "0"], {}, "buffer_capacity: must be >= 1"),
    ("train", [*T, "--buffer-capacity", "3000000000"], {}, "buffer_capacity: at most"),
    ("train", [*T, "--updates-per-step", "0"], {}, "updates_per_step: must be >= 1"),
    ("train", [*T, "--eval-every", "0"], {}, "eval_every: must be >= 1"),
    ("train", [*T, "--eval-episodes", "0"], {}, "eval_episodes: must be >= 1"),
    ("train", [*T, "--seed", "-1"], {}, "seed: must be an integer in [0,"),
    ("train", [*T, "--seed", "2147483647"], {}, "seed: must be an integer in [0,"),
    ("train", [*T, "--lr", "0"], {}, "lr: must be > 0"),
    ("train", [*T, "--lr", "-1"], {}, "lr: must be > 0"),
    ("train", [*T, "--lr", "nan"], {}, "lr: must be > 0"),
    ("train", [*T, "--lr", "inf"], {}, "lr: must be > 0"),
    ("train", [*T, "--lr", "1e39"], {}, "lr: 1e+39 is beyond float32's range"),
    ("train", [*T, "--tau", "0"], {}, "tau: must be in (0, 1]"),
    ("train", [*T, "--tau", "2"], {}, "tau: must be in (0, 1]"),
    ("train", [*T, "--gamma", "1"], {}, "gamma: must be in [0, 1)"),
    ("train", [*T, "--noise-scale", "-1"], {}, "noise_scale: must be >= 0"),
    ("train", [*T, "--checkpoint-every", "-1"], {}, "checkpoint_every: must be >= 0"),
    ("train", [*T, "--keep-checkpoints", "-1"], {}, "keep_checkpoints: must be >= 0"),
    ("train", [*T, "--time-limit", "-1"], {}, "time_limit: must be >= 0"),
    ("train", [*T, "--time-limit", "nan"], {}, "time_limit: must be >= 0, got nan"),
    ("train", [*T, "--video-every", "-1"], {}, "video_every: must be >= 0"),
    ("train", [*T, "--threads", "x"], {}, "threads: expected one of"),
    ("train", [*T, "--threads", "0"], {}, "threads"),
    ("train", [*T, "--model", "nosuch"], {}, "model"),
    ("train", [*T, "--num-envs", "4", "--model", "fitted", "--env", "reacher_single"], {},
     "refit_episodes: 5 is not a multiple of num_envs 4"),
    ("train", [*T, "--video-every", "1"], GL, "cannot render (RuntimeError: invalid value "
     "for environment variable MUJOCO_GL: bogus)"),
    ("train", [*TINY, "--run-dir", "{file}"], {}, "run-dir: cannot write to"),
    ("train", [*TINY, "--run-dir", "{file}/sub"], {}, "run-dir: cannot write to"),
    ("train", ["--resume", "{new}"], {}, "resume: no run directory"),
    ("train", ["--resume", "{empty}"], {}, "has no config.json (not a jaxnaf-train run"),
    ("train", ["--resume", "{badjson}"], {}, "config.json is unreadable (JSONDecodeError"),
    ("train", ["--resume", "{nockpt}"], {}, "resume: no checkpoint in"),
    ("train", ["--resume", "{nockpt}", "--run-dir", "{new}"], {}, "run-dir: --resume "
     "continues RUN_DIR in place"),
    ("train", ["--resume", "{nockpt}", "--lr", "0.5"], {}, "resume: lr 0.5 (the run's is"),
    ("sweep", [*S, "--random", "0"], {}, "random: needs N >= 1, got 0"),
    ("sweep", [*S, "--member-batch", "x"], {}, "member-batch: expected auto, all or a "
     "positive integer"),
    ("sweep", [*S, "--checkpoint-every", "-1"], {}, "checkpoint_every: must be >= 0"),
    ("sweep", [*S, "--keep-checkpoints", "-1"], {}, "keep_checkpoints: must be >= 0"),
    ("sweep", [*S, "--seeds", "0"], {}, "seeds: needs a count >= 1, got 0"),
    ("sweep", [*S, "--seeds", "a"], {}, "seeds: expected a count or a comma list"),
    ("sweep", [*S, "--seeds", "1,1"], {}, "seeds: repeated seed"),
    ("sweep", [*S, "--seeds=-1,2"], {}, "seeds: must be an integer in [0,"),
    ("sweep", [*S, "--devices", "x"], {}, "devices: expected 'cores' or a count"),
    ("sweep", [*S, "--devices", "0"], {}, "devices: needs >= 1"),
    ("sweep", [*S, "--devices", "2", "--threads", "1"], {}, "threads: '1' pins the process"),
    ("sweep", [*S, "--lr", "1e-3,x"], {}, "lr: expected a number, got 'x'"),
    ("sweep", [*S, "--lr", "1e-3,"], {}, "lr: empty value"),
    ("sweep", [*S, "--lr", "0,1e-3"], {}, "lr: must be > 0"),
    ("sweep", [*S, "--random", "3", "--lr", "1e-3,1e-2"], {}, "lr: with --random give a "
     "range lo:hi"),
    ("sweep", [*S, "--horizon", "99999999999"], {}, "horizon: at most 2147483647 steps"),
    ("sweep", [*S, "--episodes", "100000000000000"], {}, "more than the int32 step counter"),
    ("sweep", [*S, "--hidden", "16,16:abc"], {}, "hidden"),
    ("sweep", [*S, "--env", "nosuch"], {}, "env: unknown environment 'nosuch'"),
    ("sweep", [*S, "--no-such"], {}, "unrecognized arguments: --no-such"),
    ("sweep", [*S, "--batch-norm", "maybe"], {}, "batch_norm: expected on/off"),
    ("sweep", ["--resume", "{new}"], {}, "has no sweep.json (not a jaxnaf-sweep run"),
    ("sweep", ["--resume", "{empty}"], {}, "has no sweep.json (not a jaxnaf-sweep run"),
    ("sweep", ["--resume", "{badsweep}"], {}, "sweep.json is unreadable (JSONDecodeError"),
    ("sweep", ["--resume", "{empty}", "--lr", "1e-4"], {}, "resume: --lr: a resumed sweep "
     "keeps the command"),
    ("sweep", ["--resume", "{empty}", "--checkpoint-every", "-2"], {}, "checkpoint_every: "
     "must be >= 0"),
    ("eval", ["{new}"], {}, "run_dir: no run directory"),
    ("eval", ["{empty}"], {}, "has no config.json (not a jaxnaf-train run"),
    ("eval", ["{badjson}"], {}, "config.json is unreadable"),
    ("eval", ["{nockpt}"], {}, "run_dir: no checkpoint in"),
    ("eval", ["{nockpt}", "--member", "0"], {}, "member: {nockpt} is not a jaxnaf-sweep run "
     "(it is a jaxnaf-train run"),
    ("eval", ["{sweepdir}"], {}, "is a jaxnaf-sweep run: name a --member"),
    ("eval", ["{sweepdir}", "--member", "0"], {}, "member: {sweepdir}/sweep.json does not "
     "hold program 0 member 0"),
    ("eval", ["{nockpt}", "--episodes", "0"], {}, "episodes: must be >= 1, got 0"),
    ("eval", ["{nockpt}", "--video-episodes", "0"], {}, "video-episodes: must be >= 1"),
    ("eval", ["{nockpt}", "--video", "{file}/v.mp4"], {}, "video: cannot write to"),
    ("eval", ["{nockpt}", "--video", "{empty}"], {}, "video: cannot write to"),
    ("eval", ["{nockpt}", "--video", "{new}/v.mp4"], GL, "cannot render (RuntimeError: "
     "invalid value for environment variable MUJOCO_GL: bogus)"),
    ("eval", ["{nockpt}", "--checkpoint", "x"], {}, "invalid int value: 'x'"),
    ("eval", [], {}, "the following arguments are required: RUN_DIR"),
    ("bench", ["--env", "lqr", "--repeats", "-1"], {}, "repeats: must be >= 1, got -1"),
    ("bench", ["--env", "lqr", "--repeats", "0"], {}, "repeats: must be >= 1, got 0"),
    ("bench", ["--env", "lqr", "--updates", "0"], {}, "updates: must be >= 1, got 0"),
    ("bench", ["--env", "lqr", "--num-envs", "8,0"], {}, "num_envs: must be >= 1, got 0"),
    ("bench", ["--env", "lqr", "--precision", "f32,fp16"], {}, "precision: expected f32 or "
     "bf16"),
    ("bench", ["--env", "nosuch"], {}, "env: unknown environment 'nosuch'"),
    ("bench", ["--no-such"], {}, "unrecognized arguments: --no-such"),
]
MODULE = {"train": "jaxnaf.cli.train", "sweep": "jaxnaf.cli.sweep", "eval": "jaxnaf.cli.eval",
          "bench": "jaxnaf.cli.bench"}
PROG = {"train": "jaxnaf-train", "sweep": "jaxnaf-sweep", "eval": "jaxnaf-eval",
        "bench": "jaxnaf-bench"}


def _fixtures(root: str) -> dict:
  """The placeholder paths of one case, made under `root`."""
  from jaxnaf.config import HParams, TrainConfig

  os.makedirs(root)
  p = {k: os.path.join(root, k) for k in ("new", "file", "empty", "badjson", "nockpt",
                                          "badsweep", "sweepdir")}
  open(p["file"], "w").close()
  for k in ("empty", "badjson", "nockpt", "badsweep", "sweepdir"):
    os.makedirs(p[k])
  with open(os.path.join(p["badjson"], "config.json"), "w") as f:
    f.write("{not json")
  cfg = dataclasses.asdict(TrainConfig(env="lqr", horizon=20, hidden=(16, 16)))
  with open(os.path.join(p["nockpt"], "config.json"), "w") as f:
    json.dump({"config": cfg, "hparams": {k: float(v) for k, v in HParams()._asdict().items()}},
              f)
  with open(os.path.join(p["badsweep"], "sweep.json"), "w") as f:
    f.write("[")
  with open(os.path.join(p["sweepdir"], "sweep.json"), "w") as f:
    json.dump({"argv": [], "status": "running", "programs": [], "settings": [],
               "seeds": [0]}, f)
  return p


def run_case(i: int, root: str) -> tuple[bool, str]:
  """Case i (0-based) in a subprocess: (passed, why or its line)."""
  command, argv, env_extra, needle = CASES[i]
  paths = _fixtures(os.path.join(root, f"case{i:03d}"))
  fill = lambda s: s.format(**paths)  # noqa: E731
  env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""),
             **env_extra)
  try:
    p = subprocess.run([sys.executable, "-m", MODULE[command], *map(fill, argv)],
                       capture_output=True, text=True, env=env, timeout=300)
  except subprocess.TimeoutExpired:
    return False, "ran for 300 s (accepted?)"
  lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
  if p.returncode == 0:
    return False, "exit 0"
  if len(lines) != 1:
    return False, f"{len(lines)} lines on stderr: " + " / ".join(lines[-3:])[-400:]
  line = lines[0]
  if not line.startswith(f"{PROG[command]}: error: ") or fill(needle) not in line:
    return False, f"unexpected line: {line}"
  if os.path.exists(paths["new"]):
    return False, f"left {paths['new']} behind: {line}"
  return True, f"exit {p.returncode}: {line}"


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--only", default="", help="comma list of case numbers (1-based)")
  ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
  ap.add_argument("--jobs", type=int, default=2, help="cases run side by side")
  args = ap.parse_args(argv)
  chosen = [int(k) - 1 for k in args.only.split(",")] if args.only else range(len(CASES))
  root = tempfile.mkdtemp(prefix="bad-inputs-")
  with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
    results = list(pool.map(lambda i: (i, *run_case(i, root)), chosen))
  if args.markdown:
    print("| # | command | exit: the one line on stderr |")
    print("|---|---|---|")
  for i, ok, what in results:
    command, argv_, env_extra, _ = CASES[i]
    base = next((b for b in (T, S) if argv_[:len(b)] == b), [])
    shown = " ".join(f"{k}={v}" for k, v in env_extra.items()) + " " if env_extra else ""
    shown += " ".join([PROG[command]] + (["TINY"] if base else []) + argv_[len(base):])
    what = what.replace(os.path.join(root, f"case{i:03d}") + os.sep, "")
    if args.markdown:
      code, _, line = what.replace("|", "/").partition(": ")
      print(f"| {i + 1} | `{shown}` | " + (f"{code[5:]}: `{line}` |" if ok else
                                           f"FAILED: {code}: {line} |"))
    else:
      print(f"{i + 1:3d} {'ok  ' if ok else 'FAIL'} {shown}\n      {what}")
  passed = sum(ok for _, ok, _ in results)
  print(f"\n{passed} of {len(results)} bad inputs gave one line and a non-zero exit")
  return 0 if passed == len(results) else 1


if __name__ == "__main__":
  sys.exit(main())
