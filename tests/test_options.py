"""One option surface (jaxnaf.options): every config and hyperparameter field is declared
once and reaches every command's parser; values parse the same in jaxnaf-train and in
jaxnaf-sweep's lists (layer widths included); a resumed run's widths compare as widths."""

import dataclasses
import json

import pytest

from jaxnaf import options
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli
from jaxnaf.config import HParams, TrainConfig


def test_every_field_has_one_option():
  fields = [f.name for f in dataclasses.fields(TrainConfig)] + list(HParams._fields)
  assert sorted(options.OPTIONS) == sorted(fields)
  assert options.STATIC + options.TRACED == tuple(fields)
  for name in fields:
    assert options.kind(name) in ("int", "float", "str", "bool", "widths"), name


@pytest.mark.parametrize("build", [cli.build_parser, sweep_cli.build_parser])
def test_every_command_documents_every_option(build):
  text = build().format_help()
  for name, o in options.OPTIONS.items():
    if (build, name) == (sweep_cli.build_parser, "seed"):
      continue  # a sweep's seeds are --seeds / --seed, its own options
    assert options.flag(name) in text, name
    for alias in o.aliases:
      assert alias in text, alias


@pytest.mark.parametrize("name,text,value", [
    ("hidden", "64,32", (64, 32)), ("batch_norm", "off", False), ("batch_size", "8", 8),
    ("lr", "3e-4", 3e-4), ("algo", "ddpg", "ddpg"), ("model_hidden", " 16,16 ", (16, 16)),
])
def test_parse_one_value(name, text, value):
  assert options.parse(name, text) == value


@pytest.mark.parametrize("name,text,message", [
    ("hidden", "64,x", "hidden: expected comma-separated positive layer widths such as "
                       "200,200, got '64,x'"),
    ("batch_norm", "maybe", "batch_norm: expected on/off, got 'maybe'"),
    ("batch_size", "1.5", "batch_size: expected an integer, got '1.5'"),
    ("lr", "fast", "lr: expected a number, got 'fast'"),
    ("algo", "sac", "algo: expected one of naf, ddpg, got 'sac'"),
])
def test_parse_errors_name_the_option(name, text, message):
  with pytest.raises(ValueError) as e:
    options.parse(name, text)
  assert str(e.value) == message


def test_sweep_lists_of_layer_widths():
  """Widths are comma lists themselves: a sweep separates its alternatives with ':'.
  `--model-hidden 64,64` once failed as a 'repeated value' and `64,32` planned the
  strings '64' and '32' as two programs."""
  assert options.parse_list("model_hidden", "64,64") == [(64, 64)]
  assert options.parse_list("model_hidden", "64,32:16") == [(64, 32), (16,)]
  assert options.parse_list("lr", "1e-3,1e-2") == [1e-3, 1e-2]
  with pytest.raises(ValueError, match=r"^hidden: repeated value in '8,8:8,8'"):
    options.parse_list("hidden", "8,8:8,8")
  with pytest.raises(ValueError, match=r"^lr: empty value in '1e-3,'"):
    options.parse_list("lr", "1e-3,")
  p = sweep_cli.build_parser()
  pl = sweep_cli.plan(p.parse_args(["--env", "reacher", "--model", "nn",
                                    "--model-hidden", "64,64"]))
  assert [c.model_hidden for c in pl.configs] == [(64, 64)] and pl.static_swept == []
  pl = sweep_cli.plan(p.parse_args(["--env", "reacher", "--model", "nn",
                                    "--model-hidden", "64,32:16"]))
  assert [c.model_hidden for c in pl.configs] == [(64, 32), (16,)]
  assert pl.static_swept == ["model_hidden"]


def test_resume_compares_widths_as_widths(tmp_path):
  """config.json stores widths as JSON lists; an explicit --model-hidden equal to the
  run's is no mismatch, a different one is named."""
  cfg = TrainConfig(env="reacher", model="nn", model_hidden=(64, 64))
  (tmp_path / "config.json").write_text(json.dumps(
      {"config": dataclasses.asdict(cfg), "hparams": HParams()._asdict()}))
  argv = ["--resume", str(tmp_path), "--model-hidden", "64,64"]
  args, given_cfg, hp = cli.parse(argv)
  got, _ = cli.resumed_config(args, argv, given_cfg, hp)
  assert got == cfg
  argv = ["--resume", str(tmp_path), "--model-hidden", "64,32"]
  args, given_cfg, hp = cli.parse(argv)
  with pytest.raises(cli.UsageError, match=r"model_hidden 64,32 \(the run's is 64,64\)"):
    cli.resumed_config(args, argv, given_cfg, hp)
