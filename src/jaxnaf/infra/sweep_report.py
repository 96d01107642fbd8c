"""A sweep's results: its plan, the per-member rows ranked per setting (`tabulate`), the
results table and its notes (`markdown`), the curves (`plot`), and the files a sweep's
run directory holds (`write`, `OUTPUTS`). Plain Python and numpy: nothing here trains.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shlex

from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import report, rundir
from jaxnaf.infra.report import DIVERGED_FRACTION

PROG = "jaxnaf-sweep"


@dataclasses.dataclass
class Plan:
  configs: list[TrainConfig]  # one compiled program each
  static_swept: list[str]  # static fields with several values
  settings: list[HParams]
  hp_swept: list[str]  # hyperparameters that vary across settings
  seeds: list[int]
  episodes: int


def _fmt(v) -> str:
  if isinstance(v, bool):
    return "on" if v else "off"
  if isinstance(v, tuple):
    return ",".join(map(str, v))
  if isinstance(v, float):
    return f"{v:.3g}"
  return str(v)


def diverged(summary_row: dict) -> bool:
  """A member diverged: its state went non-finite, or (as jaxnaf-train judges a run) more
  than DIVERGED_FRACTION of its updates were skipped for a non-finite loss."""
  return (summary_row.get("diverged_at_chunk", "") != ""
          or summary_row.get("skipped_fraction", 0.0) > DIVERGED_FRACTION)


def _label_keys(pl: Plan) -> list[str]:
  return pl.static_swept + (pl.hp_swept or ["lr", "noise_scale"])


# How results.md, results.csv and the printed table order the settings.
RANKING = ("ranked by the mean over seeds of each member's best test return (the paper's "
           "metric), beside the mean of its final test return; ± is the 95% Student-t "
           "interval over seeds")
FEW_SEEDS = 3  # below this many seeds a setting's interval and rank get a warning


def tabulate(pl: Plan, summary_rows: list[dict]) -> list[dict]:
  """Per (program, setting): mean and 95% CI over seeds of the best and the final test
  return, the members whose best was their first test, the diverged members' seeds;
  ranked by the best test return's mean (RANKING)."""

  groups: dict = {}
  for r in summary_rows:
    groups.setdefault((r["program"], r["setting"]), []).append(r)
  out = []
  for (p_i, s_i), rows in groups.items():
    b, bh = report.mean_ci([r["best_test_return"] for r in rows])
    f, fh = report.mean_ci([r["final_test_return"] for r in rows])
    e, eh = report.mean_ci([r["episodes_to_within_5pct_of_best"] for r in rows])
    bad = [r for r in rows if diverged(r)]
    res = {k: rows[0][k] for k in _label_keys(pl)}
    res.update(program=p_i, setting=s_i, seeds=len(rows), diverged=len(bad),
               diverged_seeds=" ".join(str(r["seed"]) for r in bad),
               best_at_first_test=sum(bool(r.get("best_at_first_test")) for r in rows),
               best_test_return_mean=b, best_test_return_ci95=bh,
               final_test_return_mean=f, final_test_return_ci95=fh,
               episodes_to_5pct_mean=e, episodes_to_5pct_ci95=eh)
    out.append(res)
  out.sort(key=lambda r: (-r["best_test_return_mean"] if r["best_test_return_mean"] ==
                          r["best_test_return_mean"] else math.inf, r["episodes_to_5pct_mean"]))
  return out


def _pm(m, h) -> str:
  return f"{m:.1f}" if h != h else f"{m:.1f} ± {h:.1f}"


def markdown(pl: Plan, results: list[dict]) -> str:
  """The results table, then its notes (`notes`): the ranking and every warning."""
  keys = _label_keys(pl)
  head = ["rank"] + keys + ["seeds", "best test return", "final test return",
                            "episodes to 5%", "best at first test", "diverged"]
  table = report.markdown_table(head, [
      [str(i + 1)] + [_fmt(r[k]) for k in keys] + [
          str(r["seeds"]),
          _pm(r["best_test_return_mean"], r["best_test_return_ci95"]),
          _pm(r["final_test_return_mean"], r["final_test_return_ci95"]),
          _pm(r["episodes_to_5pct_mean"], r["episodes_to_5pct_ci95"]),
          f"{r['best_at_first_test']} of {r['seeds']}" if r["best_at_first_test"] else "-",
          f"seed {r['diverged_seeds'].replace(' ', ', ')}" if r["diverged"] else "-"]
      for i, r in enumerate(results)])
  return "\n".join(table + [""] + notes(pl, results))


def notes(pl: Plan, results: list[dict]) -> list[str]:
  """The table's notes: the ranking statistic, and a line for each thing that makes a
  row mean less than it seems (few seeds, a best at the first test, diverged members)."""
  keys = _label_keys(pl)
  name = lambda r: " ".join(f"{k}={_fmt(r[k])}" for k in keys)  # noqa: E731
  out = [f"Settings are {RANKING}. \"best at first test\": members whose best test was "
         f"their first, after the first chunk (training never beat a barely trained policy)."]
  few = [r for r in results if r["seeds"] < FEW_SEEDS]
  if few:
    out.append(f"Warning: {len(few)} of {len(results)} settings have fewer than "
               f"{FEW_SEEDS} seeds ({', '.join(sorted({str(r['seeds']) for r in few}))}): "
               f"their intervals rest on so few values that the ranks are not reliable.")
  first = [r for r in results if r["best_at_first_test"]]
  if first:
    out.append("Warning: training never beat the first test in " + "; ".join(
        f"{name(r)} ({r['best_at_first_test']} of {r['seeds']} seeds)" for r in first) + ".")
  bad = [r for r in results if r["diverged"]]
  if bad:
    out.append("Warning: diverged members (their results end where their state went "
               "non-finite): " + "; ".join(f"{name(r)} seed {r['diverged_seeds']}"
                                           for r in bad) + ".")
  return out


def _record(argv, pl: Plan, programs: list, status: str, vers=None) -> dict:
  """sweep.json: the command (its argv re-plans the sweep on --resume), the plan, each
  program's record, and whether the sweep is running, stopped (by a signal), time-limit
  (a program stopped at --time-limit: --resume trains on) or complete."""
  return {"command": f"{PROG} " + " ".join(map(shlex.quote, argv)), "argv": list(argv),
          "status": status, "settings": [h._asdict() for h in pl.settings], "seeds": pl.seeds,
          "static_swept": pl.static_swept, "hparams_swept": pl.hp_swept,
          "episodes": pl.episodes, "programs": programs, "versions": vers}


# What a complete sweep's directory holds beside sweep.json (and params-P.npz for each
# program with --save-params); a resume of a complete sweep rebuilds whichever is missing.
OUTPUTS = ("members.csv", "evals.csv", "summary.csv", "results.csv", "results.md",
           "curves.png")


def write(run_dir, argv, pl, rows, results, vers, status: str = "complete"):
  """Every results file, each written atomically: members.csv, evals.csv, summary.csv,
  results.csv / results.md, curves.png, and LAST sweep.json with its status, so that
  "complete" is never on disk before the files it vouches for."""
  for name in ("members", "evals", "summary"):
    report.write_csv(os.path.join(run_dir, f"{name}.csv"), rows[name])
  report.write_csv(os.path.join(run_dir, "results.csv"), results)
  rundir.write_text(os.path.join(run_dir, "results.md"),
                    f"Mean ± 95% CI over {len(pl.seeds)} seeds, best first.\n\n"
                    + markdown(pl, results) + "\n")
  if rows["evals"]:
    plot(os.path.join(run_dir, "curves.png"), pl, rows["evals"], results)
  rundir.write_json(os.path.join(run_dir, "sweep.json"),
                    json.loads(json.dumps(_record(argv, pl, rows["programs"], status, vers),
                                          default=float)))


def missing_outputs(run_dir: str, saved_args, n_programs: int) -> list[str]:
  """The results files a complete sweep in `run_dir` should hold and does not."""
  names = list(OUTPUTS) + ([f"params-{p}.npz" for p in range(n_programs)]
                           if saved_args.save_params else [])
  return [n for n in names if not os.path.isfile(os.path.join(run_dir, n))]


def plot(path, pl, eval_rows, results, top: int = 10):
  """Mean test return per setting over seeds (band: min-max), the `top` best settings."""
  # A Figure without pyplot: no backend is chosen or changed (a notebook's stays).
  from matplotlib.figure import Figure

  from jaxnaf.infra.report import aligned_curve

  keys = _label_keys(pl)
  fig = Figure(figsize=(7, 4.5))
  ax = fig.subplots()
  for i, r in enumerate(results[:top]):
    runs: dict = {}  # member -> its evaluations in order
    for e in eval_rows:
      if (e["program"], e["setting"]) == (r["program"], r["setting"]):
        runs.setdefault(e["member"], []).append((e["episodes"], e["test_return"]))
    eps, ret = aligned_curve(list(runs.values()))  # [K], [K, seeds]
    label = " ".join(f"{k}={_fmt(r[k])}" for k in keys)
    ax.plot(eps, ret.mean(1), "o-", ms=2, lw=1.2, color=f"C{i % 10}", label=label)
    ax.fill_between(eps, ret.min(1), ret.max(1), color=f"C{i % 10}", alpha=0.12)
  ax.set_xlabel("episodes (mean over seeds)")
  ax.set_ylabel(f"test return (mean over {len(pl.seeds)} seeds; band min-max)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  fig.tight_layout()
  rundir.write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))

