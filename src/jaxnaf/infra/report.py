"""How results are summarised, in one place: the paper's metric, the confidence interval
over seeds, seeds' test curves on common evaluations (and their band), and the CSV and
Markdown tables, for jaxnaf-train's summary.json, jaxnaf-sweep's results and every
experiment's tables.

The interval is the 95% Student-t interval of the mean over seeds (n - 1 degrees of
freedom): with 3 to 5 seeds the normal 1.96 would be 54% to 29% narrower.
"""

from __future__ import annotations

import csv
import io
import math
from typing import TYPE_CHECKING

from jaxnaf.infra import rundir

if TYPE_CHECKING:  # numpy is imported where used: the commands' --help starts fast
  import numpy as np

# A run (or sweep member) that skipped more than this fraction of its updates (non-finite
# loss or gradient) has diverged: its done line says so and jaxnaf-train exits 1, though
# every saved state is finite.
DIVERGED_FRACTION = 0.1


def paper_metric(episodes, test_returns, tolerance: float = 0.05):
  """(best test return, first episode within `tolerance` of it) - the paper's Table 1.

  "Within 5%" means a return >= best - 0.05 |best| (sign-safe for negative rewards).
  episodes, test_returns: [K] sequences in evaluation order.
  """
  import numpy as np

  ep = np.asarray(episodes, float)
  ret = np.asarray(test_returns, float)
  ok = np.isfinite(ret)
  if not ok.any():
    return float("nan"), float("nan")
  best = float(np.max(ret[ok]))
  within = ok & (ret >= best - tolerance * abs(best))
  return best, float(ep[np.argmax(within)])


def mean_ci(x, confidence: float = 0.95) -> tuple[float, float]:
  """(mean, half-width of its Student-t confidence interval over the finite values of x):
  the interval every table reports (nan half-width for one value)."""
  import numpy as np

  x = np.asarray(x, float)
  x = x[np.isfinite(x)]
  if x.size == 0:
    return float("nan"), float("nan")
  if x.size == 1:
    return float(x[0]), float("nan")
  from scipy import stats

  half = stats.t.ppf(0.5 + confidence / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
  return float(x.mean()), float(half)


def curve_band(y, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
  """y: test returns [K evaluations, seeds] -> (mean [K], half-width [K]) of the same
  Student-t interval as `mean_ci`, per evaluation (zeros for one seed: no band)."""
  import numpy as np

  y = np.asarray(y, float)
  mean = y.mean(1)
  if y.shape[1] < 2:
    return mean, np.zeros_like(mean)
  from scipy import stats

  t = stats.t.ppf(0.5 + confidence / 2, y.shape[1] - 1)
  return mean, t * y.std(1, ddof=1) / math.sqrt(y.shape[1])


def aligned_curve(runs) -> tuple[np.ndarray, np.ndarray]:
  """runs: per seed, its [(episodes, test return)] in evaluation order -> (episodes [K], the
  seeds' mean; test returns [K, seeds]) over the K evaluations every seed has. Seeds are
  tested at the same env steps, but where episodes end early their episode counts differ."""
  import numpy as np

  k = min(len(v) for v in runs)
  a = np.array([[v[j] for v in runs] for j in range(k)], float)  # [K, seeds, 2]
  return a[..., 0].mean(1), a[..., 1]


def markdown_table(head, rows) -> list[str]:
  """A Markdown table's lines: the header, its rule, one line per row (cells as str)."""
  line = lambda cells: "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"  # noqa: E731
  return [line(head), "|" + "---|" * len(head)] + [line(r) for r in rows]


def write_csv(path: str, rows: list[dict]) -> None:
  """rows as CSV at `path`, written atomically; the columns are every row's keys in the
  order first seen (a row lacking one leaves it empty)."""
  fields = []
  for r in rows:
    fields += [k for k in r if k not in fields]
  out = io.StringIO(newline="")
  w = csv.DictWriter(out, fieldnames=fields)
  w.writeheader()
  for r in rows:
    w.writerow({k: r.get(k, "") for k in fields})
  rundir.write_text(path, out.getvalue())

