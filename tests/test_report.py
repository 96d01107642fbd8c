"""The one report module: intervals over seeds (one formula), the curve band, the
Markdown and CSV tables every command and experiment writes."""

import csv

import numpy as np
import pytest

from jaxnaf.infra import report


def test_curve_band_is_mean_ci_per_evaluation():
  y = np.array([[1.0, 2.0, 3.0], [0.0, 4.0, 5.0]])  # [evaluations, seeds]
  mean, half = report.curve_band(y)
  for k in range(2):
    m, h = report.mean_ci(y[k])
    assert mean[k] == pytest.approx(m) and half[k] == pytest.approx(h)
  mean, half = report.curve_band(y[:, :1])  # one seed: no band
  np.testing.assert_array_equal(half, 0.0)


def test_markdown_table_lines():
  assert report.markdown_table(["a", "b"], [[1, ""], ["x", 2.5]]) == [
      "| a | b |", "|---|---|", "| 1 | |", "| x | 2.5 |"]


def test_write_csv_takes_every_rows_columns(tmp_path):
  path = tmp_path / "t.csv"
  report.write_csv(str(path), [{"a": 1, "b": 2}, {"a": 3, "c": "z"}])
  rows = list(csv.DictReader(open(path)))
  assert rows == [{"a": "1", "b": "2", "c": ""}, {"a": "3", "b": "", "c": "z"}]
  assert not [p for p in tmp_path.iterdir() if p.name != "t.csv"]  # no temporary left
