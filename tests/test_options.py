"""One option surface (jaxnaf.options): every config and hyperparameter field is declared
once and reaches every command's parser; values parse the same in jaxnaf-train and in
jaxnaf-sweep's lists (layer widths included); a resumed run's widths compare as widths."""

import dataclasses
import json

import pytest

from jaxnaf import options
from jaxnaf.cli import bench
from jaxnaf.cli import eval as eval_cli
from jaxnaf.cli import sweep as sweep_cli
from jaxnaf.cli import train as cli
from jaxnaf.config import HParams, TrainConfig
from jaxnaf.infra import runlog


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


@pytest.mark.parametrize("text,seconds", [("90", 90.0), ("90s", 90.0), ("30m", 1800.0),
                                          ("1.5h", 5400.0), ("2 h", 7200.0), ("1e-9", 1e-9),
                                          ("0", 0.0)])
def test_a_duration_is_seconds_or_a_number_with_a_unit(text, seconds):
  assert options.duration(text) == seconds


@pytest.mark.parametrize("text", ["fast", "30x", "m", ""])
def test_a_bad_duration_is_named(capsys, text):
  assert cli.main(["--time-limit", text]) == 2
  err = capsys.readouterr().err
  assert "argument --time-limit: expected seconds, or a number with a unit (90s, 30m, 2h)" \
      in err and len(err.splitlines()) == 1, err


def test_time_limits_are_seconds_on_every_command():
  assert cli.parse(["--time-limit", "90"])[0].time_limit == 90.0
  assert cli.parse(["--time-limit", "30m"])[0].time_limit == 1800.0
  assert sweep_cli.build_parser().parse_args(["--time-limit", "600"]).time_limit == 600.0
  assert sweep_cli.build_parser().parse_args(["--time-limit", "10m"]).time_limit == 600.0


def test_a_run_recorded_in_minutes_resumes_with_the_same_limit(tmp_path):
  """config.json written when jaxnaf-train's --time-limit was minutes ("time_limit"): the
  resumed run's limit is the same span, in seconds; today's records say "time_limit_s"."""
  cfg = TrainConfig(env="lqr")
  record = {"config": dataclasses.asdict(cfg), "hparams": HParams()._asdict(),
            "run": {"checkpoint_every": 5, "keep_checkpoints": 2, "video_every": 0,
                    "time_limit": 7.5}}
  (tmp_path / "config.json").write_text(json.dumps(record))
  argv = ["--resume", str(tmp_path)]
  args, given_cfg, hp = cli.parse(argv)
  cli.resumed_config(args, argv, given_cfg, hp)
  assert (args.time_limit, args.checkpoint_every, args.keep_checkpoints) == (450.0, 5, 2)
  assert options.run_record(args) == {"checkpoint_every": 5, "keep_checkpoints": 2,
                                      "video_every": 0, "time_limit_s": 450.0}
  record["run"] = options.run_record(args)
  (tmp_path / "config.json").write_text(json.dumps(record))
  args, given_cfg, hp = cli.parse(argv)
  cli.resumed_config(args, argv, given_cfg, hp)
  assert args.time_limit == 450.0
  argv = ["--resume", str(tmp_path), "--time-limit", "1h"]  # given again: it wins
  args, given_cfg, hp = cli.parse(argv)
  cli.resumed_config(args, argv, given_cfg, hp)
  assert args.time_limit == 3600.0


@pytest.mark.parametrize("argv,value", [([], False), (["--batch-norm"], True),
                                        (["--batch-norm", "on"], True),
                                        (["--batch-norm", "off"], False),
                                        (["--no-batch-norm"], False)])
def test_a_switch_is_spelled_alike_in_train_and_sweep(argv, value):
  assert cli.parse(argv)[1].batch_norm is value
  pl = sweep_cli.plan(sweep_cli.build_parser().parse_args(["--env", "lqr", *argv]))
  assert [c.batch_norm for c in pl.configs] == [value]


@pytest.mark.parametrize("argv,on", [([], True), (["--no-compile-cache"], False),
                                     (["--compile-cache"], True),
                                     (["--compile-cache", "off"], False)])
def test_the_compile_cache_switch_is_spelled_alike_on_every_command(argv, on):
  assert cli.parse(argv)[0].compile_cache is on
  assert sweep_cli.build_parser().parse_args(argv).compile_cache is on
  assert eval_cli.build_parser().parse_args(["RUN", *argv]).compile_cache is on


def test_run_options_and_log_formats_are_declared_once():
  assert options.LOG_FORMATS == runlog.LOG_FORMATS
  for build in (cli.build_parser, sweep_cli.build_parser):
    flags = {o for a in build()._actions for o in a.option_strings}
    for name in ("checkpoint_every", "keep_checkpoints", "time_limit", "threads",
                 "compile_cache", "log_format", "wandb", "quiet"):
      assert options.flag(name) in flags, (build, name)


def test_bench_spells_the_configuration_as_jaxnaf_train():
  p = bench.build_parser()
  args = p.parse_args(["--hidden", "16,16", "--buffer-capacity", "300", "--shared-trunk",
                       "--compile-cache"])
  assert (args.hidden, args.buffer_capacity, args.shared_trunk, args.compile_cache) == (
      (16, 16), 300, True, True)
  assert p.parse_args(["--buffer", "300"]).buffer_capacity == 300  # saved commands' spelling
  assert p.parse_args([]).compile_cache is False and p.parse_args([]).horizon == 200
