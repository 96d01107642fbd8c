"""experiments/naf_bias.py: NAF's bootstrapped value on a continuing probe with a known
answer (V* = 1 / (1 - gamma) = 100), and the least-squares peak that predicts where it goes."""

import numpy as np
import pytest
from conftest import load_experiment


@pytest.fixture(scope="module")
def bias():
  return load_experiment("naf_bias")


def test_quadratic_peak_of_an_exact_quadratic(bias):
  rng = np.random.default_rng(0)
  u = rng.uniform(-1, 1, (4096, 3))
  a = np.array([0.2, -0.1, 0.3])
  m = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.2], [0.0, 0.2, 1.5]])
  y = 3.0 - np.einsum("ni,ij,nj->n", u - a, m, u - a)
  assert bias.quadratic_peak(y, u) == pytest.approx(3.0, abs=1e-9)


# du = 2: at sigma 0.1 no draw falls (the fit is flat, p = 1); at sigma 0.25 9% fall and
# the least-squares quadratic of s(u) peaks at p ~ 1.12 > 1 / gamma.
CASES = [("quadratic", 0.3, "truth"), ("fall", 0.1, "truth"), ("fall", 0.25, "diverges")]


@pytest.mark.parametrize("kind,sigma,expect", CASES)
def test_naf_value_on_the_continuing_probe(bias, kind, sigma, expect):
  """6,000 updates at tau 0.1: the target's lag leaves 100 e^(-6,000 tau (1 - gamma)) ~ 0.25
  of the truth, so V is at 100 where the quadratic can hold Q, and past 10x it (or
  overflowing) where the fit's peak p exceeds 1 / gamma."""
  cf = bias.closed_form(kind, sigma, du=2, n=2**18)
  out = bias.train_naf(kind, sigma, 6000, du=2, hidden=(32, 32), tau=0.1, batch_size=128,
                       n=2**14)
  if expect == "truth":
    assert cf["v_predicted"] == pytest.approx(100.0, abs=0.5)
    assert out["v_naf"] == pytest.approx(100.0, abs=2.0), out["v_curve"]
    if kind == "quadratic":  # (with no fall in the data, Q is flat in u and mu is free)
      assert out["mu_abs"] < 0.05  # the greedy action is the reward's peak, u = 0
  else:
    assert cf["falls"] > 0.05 and 1 / bias.GAMMA < cf["peak"] < 1.2
    assert cf["v_predicted"] == float("inf")
    assert out["nonfinite"] > 0 or max(out["v_curve"]) > 1000.0, out["v_curve"]
