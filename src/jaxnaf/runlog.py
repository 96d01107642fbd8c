"""The run directory: config.json, metrics.csv, curve.png, summary.json, and progress."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
from importlib import metadata

from jaxnaf import rundir


def versions() -> dict:
  """What a result came from: the packages' versions and the machine (the CPU, and the
  devices jax trains on), so that a throughput figure names its hardware."""
  import jax

  from jaxnaf.bench import cpu_description

  out = {"python": platform.python_version()}
  for pkg in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "jaxnaf"):
    try:
      out[pkg] = metadata.version(pkg)
    except metadata.PackageNotFoundError:
      out[pkg] = None
  devices = jax.devices()
  out["machine"] = f"{cpu_description()}; {len(devices)} x {devices[0].device_kind}"
  return out


TB_DIR = "tb"  # TensorBoard event files, in the run directory: tensorboard --logdir runs


def tb_tag(metric: str) -> str:
  """metrics.csv column -> TensorBoard tag: test/return, train/return, train/loss, ..."""
  return {"test_return": "test/return", "train_return": "train/return"}.get(
      metric, f"train/{metric}")


class RunLogger:
  """Writes one run directory; shows a progress bar unless quiet.

  resume_rows: continue a run whose checkpoint holds this many chunks: metrics.csv keeps
  its header and first resume_rows rows (later ones were written after that checkpoint)
  and is appended to; config.json keeps its contents, takes the config's `episodes` (a
  run may be extended) and records the resume under "resumed". run_options: the driver's
  options that are not part of the program (checkpointing), kept under "run" so that a
  resume goes on with them.
  """

  def __init__(self, run_dir: str, cfg, hp, quiet: bool = False, total_steps: int = 0,
               resume_rows: int | None = None, completed_steps: int = 0,
               run_options: dict | None = None):
    os.makedirs(run_dir, exist_ok=True)
    self.run_dir = run_dir
    self.quiet = quiet
    config_path = os.path.join(run_dir, "config.json")
    if resume_rows is None:
      record = {"config": dataclasses.asdict(cfg),
                "hparams": {k: float(v) for k, v in hp._asdict().items()},
                "versions": versions()}
    else:
      with open(config_path) as f:
        record = json.load(f)
      record["config"]["episodes"] = cfg.episodes
      record.setdefault("resumed", []).append({"at_chunk": resume_rows, "versions": versions()})
    if run_options is not None:
      record["run"] = dict(run_options)
    rundir.write_json(config_path, record)  # a crash mid-write must not lose the run's config
    self._csv_path = os.path.join(run_dir, "metrics.csv")
    self._csv = None
    self._writer = None
    self._progress = None
    if resume_rows is not None and os.path.exists(self._csv_path):
      self._reopen(resume_rows)
    from tensorboardX import SummaryWriter

    # A resumed run's events from after its checkpoint were also cut from metrics.csv:
    # purge_step tells TensorBoard to drop them.
    self._tb = SummaryWriter(os.path.join(run_dir, TB_DIR), flush_secs=10,
                             purge_step=completed_steps if resume_rows is not None else None)
    if not quiet:
      from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
      )
      self._progress = Progress(
          TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
          TextColumn("{task.fields[rate]:>6.0f} env-steps/s  return {task.fields[ret]}  "
                     "test {task.fields[test]}"),
          TimeRemainingColumn(), transient=False)
      self._task = self._progress.add_task("train", total=total_steps, rate=0.0, ret="-",
                                           test="-", completed=completed_steps)
      self._progress.start()
    self._last_test = "-"

  def _reopen(self, rows: int) -> None:
    """metrics.csv cut to its header and first `rows` rows, opened for appending."""
    with open(self._csv_path, newline="") as f:
      lines = f.readlines()
    if not lines:
      return
    if len(lines) > rows + 1:  # atomically: a crash here must not lose the rows kept
      rundir.write_text(self._csv_path, "".join(lines[:rows + 1]))
    self._fields = next(csv.reader(lines[:1]))
    self._csv = open(self._csv_path, "a", newline="")
    self._writer = csv.DictWriter(self._csv, fieldnames=self._fields, extrasaction="ignore")

  def close(self) -> None:
    """Stops the progress bar and closes metrics.csv and the TensorBoard events (an
    interrupted run: no summary)."""
    if self._tb is not None:
      self._tb.close()
      self._tb = None
    if self._progress is not None:
      self._progress.stop()
      self._progress = None
    if self._csv is not None:
      self._csv.close()
      self._csv = None

  def info(self, msg: str) -> None:
    if self._progress is not None:
      self._progress.console.print(msg)
    elif not self.quiet:
      print(msg, flush=True)
    else:
      print(msg, flush=True)

  def chunk(self, m: dict) -> None:
    try:
      rundir.write_point("metrics.csv row")
      if self._writer is None:
        self._fields = sorted(set(m) | {"test_return"})
        self._csv = open(self._csv_path, "w", newline="")
        self._writer = csv.DictWriter(self._csv, fieldnames=self._fields,
                                      extrasaction="ignore")
        self._writer.writeheader()
      self._writer.writerow({k: m.get(k, "") for k in self._fields})
      self._csv.flush()
    except OSError as e:  # a full disk: the error names the file (a write's does not)
      raise type(e)(e.errno, e.strerror, self._csv_path) from None
    step = int(m["env_steps"])
    for k, v in m.items():
      # NaN: no value this chunk (no test, no update yet); inf: a diverged loss, which is
      # in metrics.csv, and which TensorBoard can't plot (tensorboardX warns at each)
      if math.isfinite(v):
        self._tb.add_scalar(tb_tag(k), v, step)
    if "test_return" in m:
      self._last_test = f"{m['test_return']:.1f}"
    if self._progress is not None:
      ret = m.get("train_return", float("nan"))
      self._progress.update(self._task, completed=m["env_steps"], rate=m["env_steps_per_s"],
                            ret="-" if ret != ret else f"{ret:.1f}", test=self._last_test)

  def finish(self, summary: dict, evals) -> None:
    self.close()
    finish(self.run_dir, summary, evals)


class SweepBoard:
  """A sweep's TensorBoard event files: one run per member, RUN_DIR/tb/p{P}-m{IIII},
  written live every chunk (step: env steps), and at the end the hparams plugin's record
  of each member (its hyperparameters, static choices and seed beside its best and final
  test return), so TensorBoard's HPARAMS tab compares the members. purge_step: a resumed
  program's env steps at its checkpoint; events written after it are dropped."""

  def __init__(self, run_dir: str, program: int, n: int, purge_step: int | None = None):
    from tensorboardX import SummaryWriter

    self.writers = [SummaryWriter(os.path.join(run_dir, TB_DIR, f"p{program}-m{i:04d}"),
                                  flush_secs=30, purge_step=purge_step) for i in range(n)]

  def chunk(self, m: dict, test) -> None:
    """m: {metric: [N]} of one chunk; test: [N] test returns or None."""
    for i, w in enumerate(self.writers):
      step = int(m["env_steps"][i])
      # A diverged member's non-finite values are in summary.csv; TensorBoard can't plot
      # them (tensorboardX warns at each).
      for k, v in m.items():
        if math.isfinite(v[i]):
          w.add_scalar(tb_tag(k), float(v[i]), step)
      if test is not None and math.isfinite(test[i]):
        w.add_scalar("test/return", float(test[i]), step)

  def finish(self, members: list[dict], summaries: list[dict]) -> None:
    """members[i]: member i's identity (setting, seed, hyperparameters, static choices);
    summaries[i]: its best_test_return, final_test_return."""
    for w, ident, summ in zip(self.writers, members, summaries):
      hp = {k: v for k, v in ident.items() if isinstance(v, int | float | str | bool)}
      w.add_hparams(hp, {f"hparam/{k}": float(summ[k]) for k in
                         ("best_test_return", "final_test_return")
                         if math.isfinite(float(summ[k]))}, name="hparams")
      w.close()


def read_metrics(run_dir: str, rows: int) -> list[dict]:
  """The first `rows` rows of RUN_DIR/metrics.csv as {column: float} (blank: NaN)."""
  path = os.path.join(run_dir, "metrics.csv")
  if not os.path.exists(path):
    return []
  with open(path, newline="") as f:
    out = [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()}
           for _, r in zip(range(rows), csv.DictReader(f))]
  return out


def finish(run_dir: str, summary: dict, evals, rebuilt: bool = False) -> None:
  """Writes summary.json (atomically) and curve.png, and prints the run's `done:` line."""
  rundir.write_json(os.path.join(run_dir, "summary.json"), summary)
  plot(run_dir, evals)
  skipped = summary["skipped_updates"]
  first = (f"; the first test's (episode {summary['first_test_episode']:.0f}): training "
           f"never beat it" if summary["best_at_first_test"] else "")
  # A run --time-limit stopped is not done: --resume trains it on.
  done = "stopped at the time limit" if summary.get("stopped_at_time_limit") else "done"
  print(f"{done}: {summary['env']} {summary['algo']}: best test return "
        f"{summary['best_test_return']:.2f} (within 5% at episode "
        f"{summary['episodes_to_within_5pct_of_best']:.0f}{first}), first "
        f"{summary['first_test_return']:.2f}, final "
        f"{summary['final_test_return']:.2f}, {summary['env_steps']:.0f} env steps at "
        f"{summary['env_steps_per_s']:.0f}/s, {skipped:.0f} of "
        f"{summary['updates'] + skipped:.0f} updates skipped "
        f"({100 * summary['skipped_fraction']:.1f}%"
        f"{', DIVERGED' if summary['diverged'] else ''}) -> {run_dir}"
        + (" (summary rebuilt)" if rebuilt else ""), flush=True)


def plot(run_dir: str, evals) -> None:
  """RUN_DIR/curve.png: training returns (metrics.csv) and test returns against episodes."""
  # A Figure without pyplot: no backend is chosen or changed (a notebook's stays).
  from matplotlib.figure import Figure

  path = os.path.join(run_dir, "metrics.csv")
  rows = list(csv.DictReader(open(path))) if os.path.exists(path) else []
  fig = Figure(figsize=(6, 4))
  ax = fig.subplots()
  tr = [(float(r["episodes"]), float(r["train_return"])) for r in rows
        if r.get("train_return") not in ("", "nan")]
  if tr:
    ax.plot(*zip(*tr), color="0.6", lw=1, label="train (with noise)")
  if evals:
    ax.plot([e[0] for e in evals], [e[2] for e in evals], "o-", color="C0", ms=3,
            label="test mu(x)")
  ax.set_xlabel("episodes")
  ax.set_ylabel("return")
  ax.legend()
  ax.grid(alpha=0.3)
  fig.tight_layout()
  rundir.write_atomically(os.path.join(run_dir, "curve.png"),
                          lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
