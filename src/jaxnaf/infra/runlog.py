"""The run directory: config.json, metrics.csv, curve.png, summary.json, and progress."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import sys
import time

from jaxnaf.infra import rundir
from jaxnaf.infra.machine import versions


TB_DIR = "tb"  # TensorBoard event files, in the run directory: tensorboard --logdir runs

# --log-format: a progress bar on a terminal and one plain line per chunk elsewhere (auto),
# or either forced, or one JSON object per line (jsonl) for machines (options.RUN's help).
LOG_FORMATS = ("auto", "bar", "plain", "jsonl")


def log_mode(log_format: str = "auto", quiet: bool = False) -> str:
  """'bar', 'plain', 'jsonl' or 'none' (--quiet): how a command reports its chunks."""
  if quiet:
    return "none"
  if log_format == "auto":
    return "bar" if sys.stdout.isatty() else "plain"
  return log_format


def _now() -> str:
  return time.strftime("%Y-%m-%dT%H:%M:%S")


def _num(v):
  """A JSON number, or null for NaN and inf (JSON has neither)."""
  v = float(v)
  return v if math.isfinite(v) else None


def jsonable(v):
  """`v` with every NaN or inf (at any depth) as None and numpy scalars as Python's."""
  if isinstance(v, dict):
    return {k: jsonable(x) for k, x in v.items()}
  if isinstance(v, list | tuple):
    return [jsonable(x) for x in v]
  if isinstance(v, bool) or v is None or isinstance(v, str | int):
    return v
  try:
    return _num(v)
  except (TypeError, ValueError):
    return str(v)


def event(mode: str, kind: str, **fields) -> str:
  """One jsonl line: {"time", "event": kind, **fields} (NaN and inf as null)."""
  return json.dumps({"time": _now(), "event": kind, **jsonable(fields)}, allow_nan=False)


def chunk_line(chunk: int, n_chunks: int, m: dict, test: float | None, prefix: str = "") -> str:
  """The plain line of one chunk: time, chunk, episodes, env steps, env-steps/s, training
  return and the test return (when the chunk was tested); one line, never wrapped."""
  fmt = lambda v: "-" if v is None or v != v else f"{v:.2f}"  # noqa: E731
  return (f"{_now()} {prefix}chunk {chunk + 1}/{n_chunks}  episodes {m['episodes']:.0f}  "
          f"env steps {m['env_steps']:.0f}  {m['env_steps_per_s']:.0f} env-steps/s  "
          f"train return {fmt(m.get('train_return'))}  test return {fmt(test)}")


def tb_tag(metric: str) -> str:
  """metrics.csv column -> TensorBoard tag: test/return, train/return, train/loss, ..."""
  return {"test_return": "test/return", "train_return": "train/return"}.get(
      metric, f"train/{metric}")


class Tracker:
  """A Weights & Biases run beside the TensorBoard events: `log` the same {tag: value} at
  the same step (env steps), `finish` with the summary's numbers. One wandb run per run
  directory (its id derived from the path), so a resumed run continues it."""

  def __init__(self, run_dir: str, name: str, config: dict):
    try:
      import wandb
    except ImportError:
      raise ValueError("wandb: the wandb package is not installed; pip install "
                       "'jaxnaf[wandb]'") from None
    run_id = hashlib.sha1(os.path.abspath(run_dir).encode()).hexdigest()[:16]
    self.run = wandb.init(project=os.environ.get("WANDB_PROJECT", "jaxnaf"), dir=run_dir,
                          name=name, id=run_id, resume="allow", config=config)

  def log(self, scalars: dict, step: int) -> None:
    self.run.log({k: float(v) for k, v in scalars.items()}, step=step)

  def finish(self, summary: dict | None = None) -> None:
    if summary:
      self.run.summary.update({k: v for k, v in summary.items()
                               if isinstance(v, int | float) and math.isfinite(v)})
    self.run.finish()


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
               run_options: dict | None = None, log_format: str = "auto",
               n_chunks: int = 0, tracker=None):
    os.makedirs(run_dir, exist_ok=True)
    self.run_dir = run_dir
    self.quiet = quiet
    self.mode = log_mode(log_format, quiet)
    self.n_chunks, self._chunk = n_chunks, resume_rows or 0
    self.tracker = tracker  # wandb (`Tracker`) or None: the TensorBoard scalars, mirrored
    config_path = os.path.join(run_dir, "config.json")
    if resume_rows is None:
      record = {"config": dataclasses.asdict(cfg),
                "hparams": {k: float(v) for k, v in hp._asdict().items()},
                "versions": versions()}
    else:
      with open(config_path) as f:
        record = json.load(f)
      record["config"].update(episodes=cfg.episodes, env_steps=cfg.env_steps)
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
    if self.mode == "bar":
      from rich.console import Console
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
          TimeRemainingColumn(), transient=False, console=Console(soft_wrap=True))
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
    interrupted run: no summary) and the wandb run."""
    if self.tracker is not None:
      self.tracker.finish()
      self.tracker = None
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
      self._progress.console.print(msg, markup=False, highlight=False)
    elif self.mode == "jsonl":
      print(event(self.mode, "info", message=msg), flush=True)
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
    # NaN: no value this chunk (no test, no update yet); inf: a diverged loss, which is
    # in metrics.csv, and which TensorBoard can't plot (tensorboardX warns at each)
    scalars = {tb_tag(k): v for k, v in m.items() if math.isfinite(v)}
    for tag, v in scalars.items():
      self._tb.add_scalar(tag, v, step)
    if self.tracker is not None:
      self.tracker.log(scalars, step)
    if "test_return" in m:
      self._last_test = f"{m['test_return']:.1f}"
    self._chunk += 1
    if self.mode == "plain":
      print(chunk_line(self._chunk - 1, self.n_chunks, m, m.get("test_return")), flush=True)
    elif self.mode == "jsonl":
      print(event(self.mode, "chunk", chunk=self._chunk, chunks=self.n_chunks,
                  **{k: float(v) for k, v in m.items()}), flush=True)
    if self._progress is not None:
      ret = m.get("train_return", float("nan"))
      self._progress.update(self._task, completed=m["env_steps"], rate=m["env_steps_per_s"],
                            ret="-" if ret != ret else f"{ret:.1f}", test=self._last_test)

  def finish(self, summary: dict, evals) -> None:
    if self.tracker is not None:
      self.tracker.finish(summary)
      self.tracker = None
    self.close()
    finish(self.run_dir, summary, evals, mode=self.mode)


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

  def scalars(self, m: dict, test) -> dict:
    """One chunk's finite scalars of every member, {'p{P}-m{IIII}/tag': value}: what
    `chunk` writes, as one record (wandb's)."""
    out = {}
    for i, w in enumerate(self.writers):
      name = os.path.basename(w.logdir)
      out.update({f"{name}/{tb_tag(k)}": float(v[i]) for k, v in m.items()
                  if math.isfinite(v[i])})
      if test is not None and math.isfinite(test[i]):
        out[f"{name}/test/return"] = float(test[i])
    return out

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


def finish(run_dir: str, summary: dict, evals, rebuilt: bool = False,
           mode: str = "plain") -> None:
  """Writes summary.json (atomically) and curve.png, and prints the run's `done:` line
  (mode jsonl: a done event holding the summary)."""
  rundir.write_json(os.path.join(run_dir, "summary.json"), summary)
  plot(run_dir, evals, title=f"{summary['env']} {summary['algo']}"
       + (f" seed {summary['seed']}" if "seed" in summary else ""))
  if mode == "jsonl":
    print(event(mode, "done", rebuilt=rebuilt, **{
        k: float(v) if isinstance(v, int | float) and not isinstance(v, bool) else v
        for k, v in summary.items()}), flush=True)
    return
  skipped = summary["skipped_updates"]
  first = (f"; training never beat the first test, at episode "
           f"{summary['first_test_episode']:.0f}" if summary["best_at_first_test"] else "")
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


def plot(run_dir: str, evals, title: str = "") -> None:
  """RUN_DIR/curve.png: training returns (metrics.csv) and test returns against episodes,
  under `title` (env, algorithm, seed)."""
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
  if title:
    ax.set_title(title)
  ax.legend()
  ax.grid(alpha=0.3)
  fig.tight_layout()
  rundir.write_atomically(os.path.join(run_dir, "curve.png"),
                          lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
