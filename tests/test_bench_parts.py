"""`measure.model_based_parts`: Algorithm 2's parts timed alone, each weighed by how often a run
pays it (a tiny lqr run with the true model and iLQG)."""

import pytest

from jaxnaf import envs, model_based
from jaxnaf.config import TrainConfig
from jaxnaf.training import measure


def test_parts_are_weighed_by_how_often_a_run_pays_them():
  cfg = TrainConfig(env="lqr", horizon=10, hidden=(8, 8), batch_size=8, model="true",
                    ilqg_mix=1.0, refit_episodes=2, rollout_length=2, rollout_every=4,
                    fictional_capacity=100, buffer_capacity=100).validate()
  task = envs.make(cfg.env, cfg.backend, cfg.horizon)
  out = measure.model_based_parts(cfg, {"fd": (model_based.true_model(cfg, task), task)},
                                  repeats=1)["fd"]
  parts = out["parts"]
  assert set(parts) == {"env_step", "imagine", "refit", "linear", "ilqg", "updates_I",
                        "updates_Il"}
  # T = 10 (env_step times a scan of T steps), m = 4, n T = 2 x 10
  every = {"env_step": 1 / 10, "imagine": 1 / 4, "refit": 1 / 20, "linear": 1 / 20,
           "ilqg": 1 / 20, "updates_I": 1, "updates_Il": 1}
  for name, p in parts.items():
    assert p["call_ms"] > 0 and p["compile_s"] >= 0
    assert p["per_env_step_ms"] == pytest.approx(p["call_ms"] * every[name])
    assert p["call_cpu_ms"] > 0
    assert p["per_env_step_cpu_ms"] == pytest.approx(p["call_cpu_ms"] * every[name])
  assert out["sum_per_env_step_ms"] == pytest.approx(
      sum(p["per_env_step_ms"] for p in parts.values()))
  assert out["sum_per_env_step_cpu_ms"] == pytest.approx(
      sum(p["per_env_step_cpu_ms"] for p in parts.values()))
  assert out["parts_bound_env_steps_per_s"] == pytest.approx(1e3 / out["sum_per_env_step_ms"])
