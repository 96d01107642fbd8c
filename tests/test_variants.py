"""One registry per variant axis (jaxnaf/variants.py): a learner or model kind registered
there is an option choice of every command, passes validation and is what the trainer,
Algorithm 2 and jaxnaf-bench build; one that is not is refused. This module is itself the
toy learner (`make`, `update_matmul_flops`)."""

import sys

import pytest

from jaxnaf import config, options, variants
from jaxnaf.algos import naf
from jaxnaf.cli import bench
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli

BUILT = []


def make(cfg, task):
  """The toy learner: NAF, noting that it was asked for."""
  BUILT.append(cfg.algo)
  return naf.make(cfg, task)


def update_matmul_flops(cfg, task) -> float:
  return 123.0


def toy_model(cfg, task):
  from jaxnaf import model_based

  BUILT.append(cfg.model)
  return model_based.true_model(cfg, task)


@pytest.fixture
def toys():
  variants.register_learner("toy", sys.modules[__name__])
  variants.register_model("toy_model", toy_model)
  BUILT.clear()
  yield
  del variants.LEARNERS["toy"], variants.MODELS["toy_model"]


def _refused(argv):
  with pytest.raises(cli.UsageError):
    cli.parse(argv)
  assert bench.main(["--env", "lqr", *argv]) == 2


def test_unregistered_names_are_refused_everywhere(capsys):
  _refused(["--algo", "toy"])
  _refused(["--model", "toy_model"])
  with pytest.raises(ValueError, match="^algo: unknown algorithm 'toy'"):
    config.TrainConfig(env="lqr", algo="toy").validate()
  with pytest.raises(ValueError, match="^model: unknown model 'toy_model'"):
    config.TrainConfig(env="lqr", model="toy_model").validate()
  with pytest.raises(ValueError, match="^algo: "):
    options.parse_list("algo", "naf,toy")


def test_a_registered_learner_and_model_are_choices_and_are_built(toys):
  assert "toy" in options.OPTIONS["algo"].choices and "toy" in config.ALGOS
  assert "toy_model" in options.OPTIONS["model"].choices and "toy_model" in config.MODELS
  _, cfg, _ = cli.parse(["--env", "lqr", "--algo", "toy", "--model", "toy_model"])
  assert (cfg.algo, cfg.model) == ("toy", "toy_model")
  args = bench.build_parser().parse_args(["--env", "lqr", "--algo", "toy", "--model",
                                          "toy_model"])
  assert bench.config(args).algo == "toy"
  assert options.parse_list("algo", "naf,toy") == ["naf", "toy"]
  sweep_args = sweep_cli.build_parser().parse_args(["--env", "lqr", "--algo", "naf,toy"])
  assert sweep_args.algo == "naf,toy"

  from jaxnaf import envs
  from jaxnaf.training import measure, trainer

  trainer.make(cfg)
  assert BUILT == ["toy", "toy_model"]  # the trainer's learner, Algorithm 2's model
  assert measure.update_matmul_flops(cfg, envs.make("lqr")) == 123.0


def test_flops_of_a_learner_without_the_hook_are_nan(toys, monkeypatch):
  from jaxnaf import envs
  from jaxnaf.training import measure

  monkeypatch.setitem(variants.LEARNERS, "toy", "jaxnaf.algos.learner")  # no such hook
  cfg = config.TrainConfig(env="lqr", algo="toy")
  assert measure.update_matmul_flops(cfg, envs.make("lqr")) != measure.update_matmul_flops(
      cfg, envs.make("lqr"))


def test_registering_a_bad_name_is_one_line():
  for bad in ("", "a,b", "none", 3):
    with pytest.raises(ValueError, match="^model: a registered name"):
      variants.register_model(bad, toy_model)
  with pytest.raises(ValueError, match="^model: the factory of 'x' must be callable"):
    variants.register_model("x", "no_colon")
  with pytest.raises(ValueError, match="^algo: the learner 'x' is a module"):
    variants.register_learner("x", make)
