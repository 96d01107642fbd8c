"""experiments/random_baseline.py --merge, on stub tasks: a merged run keeps the other
tasks' rows, replaces its own in place, appends new ones and joins the command lines."""

import json
import types

import numpy as np
import pytest
from conftest import load_experiment


@pytest.fixture()
def baseline(monkeypatch):
  mod = load_experiment("random_baseline")
  from jaxnaf import envs

  returns = {"a": 1.0, "b": 2.0, "c": 3.0}
  monkeypatch.setattr(envs, "make", lambda name: types.SimpleNamespace(
      name=name, backend="mjx", horizon=10))
  monkeypatch.setattr(mod, "random_returns", lambda task, key, n: (
      np.full(n, returns[task.name]), np.full(n, 10.0)))
  return mod, returns


def test_merge_keeps_replaces_and_appends(baseline, tmp_path):
  mod, returns = baseline
  out = str(tmp_path / "rb")
  mod.main(["--envs", "a,b", "--episodes", "2", "--out", out])
  returns["b"] = -2.0
  mod.main(["--envs", "c,b", "--episodes", "3", "--merge", "--out", out])
  res = json.load(open(out + ".json"))
  assert [(r["env"], r["mean"], r["episodes"]) for r in res["results"]] == [
      ("a", 1.0, 2), ("b", -2.0, 3), ("c", 3.0, 3)]
  assert res["command"].count(" && ") == 1 and res["command"].endswith("--merge --out " + out)
  md = open(out + ".md").read()
  assert "| c | mjx | 10 | 3 |" in md and " && " in md
  with pytest.raises(SystemExit):  # another seed's rows are not comparable
    mod.main(["--envs", "a", "--seed", "1", "--merge", "--out", out])
