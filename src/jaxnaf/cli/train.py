"""`jaxnaf-train`: parse the options, train one run (`jaxnaf.session.train`: restore or
init, one compile, the chunk loop, checkpoints), exit with its code.

The run directory holds config.json, metrics.csv, curve.png, summary.json and
checkpoints/: every --checkpoint-every chunks, at the end, and when SIGINT or SIGTERM
arrives (the current chunk finishes first; a second signal ends the process at once).
`--resume RUN_DIR` continues from the latest one exactly as if never stopped, with the
run's own run options unless given again.

Exit codes: 0 done; 1 diverged (the state went non-finite: nothing bad saved; or more
than DIVERGED_FRACTION of the updates were skipped); 2 bad input (options, a run
directory in use, a mismatched checkpoint); 3 an operating-system error (a path not
writable, a full disk: the previous checkpoint stays); 130 / 143 stopped by SIGINT /
SIGTERM (resumable).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from jaxnaf import options
from jaxnaf.config import MODELS, HParams, TrainConfig
from jaxnaf.infra import compile_cache, rundir, runtime
from jaxnaf.training import session

UsageError = runtime.UsageError
Parser = options.Parser

# Run options (not part of the program), recorded in config.json and kept by --resume.
RUN_OPTIONS = options.RECORDED


TRAIN_EXAMPLES = """examples:
  jaxnaf-train --env lqr                      # a linear-quadratic task: learns in ~2 min on CPU
  jaxnaf-train --env ant                      # the main run (~20 min on a 2-core CPU)
  jaxnaf-train --env reacher --model fitted --ilqg-mix 0.5   # Algorithm 2 with iLQG
  jaxnaf-train --env halfcheetah --env-steps 200000 --num-envs 8
  nohup jaxnaf-train --env ant > ant.log &    # one plain line per chunk in the log
  jaxnaf-train --env ant --time-limit 2h      # stops, tested and checkpointed, after 2 h
  jaxnaf-train --resume runs/ant-naf-20260101-120000 --episodes 400
  tensorboard --logdir runs                   # every run's curves (pip install jaxnaf[viewers])

exit codes: 0 done; 1 diverged; 2 bad input; 3 an operating-system error; 130/143 stopped
by SIGINT/SIGTERM (resumable with --resume)."""


def build_parser() -> argparse.ArgumentParser:
  p = Parser(
      prog="jaxnaf-train", usage="%(prog)s [--env ENV] [OPTION ...]",
      description="Train NAF (or the DDPG baseline) on an MJX/Brax task as one compiled JAX\n"
                  "program. Defaults follow the paper (2x200 nets, I = 5, batch 64, Adam) and\n"
                  "DDPG where the paper is silent (tau 1e-3, gamma 0.99, OU noise).",
      epilog=TRAIN_EXAMPLES)
  for title, names in options.GROUPS:
    g = p.add_argument_group(title)
    for name in names:
      options.add_single(g, name)
  run = p.add_argument_group("run and logging")
  run.add_argument("--run-dir", default="", help="output directory (default: runs/ENV-ALGO-TIME)")
  run.add_argument("--resume", default="", metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its latest checkpoint, with the "
                        "configuration in RUN_DIR/config.json (only --episodes may differ: "
                        "a larger value extends the run)")
  keeps = "--resume keeps the run's unless given"
  options.add_run(run, "checkpoint_every", 10, keeps)
  options.add_run(run, "keep_checkpoints", 3, keeps)
  options.add_run(run, "time_limit", 0.0, "0 = no limit; " + keeps)
  for name, default in (("video_every", 0), ("threads", "1"), ("compile_cache", True),
                        ("log_format", "auto"), ("wandb", False), ("quiet", False)):
    options.add_run(run, name, default)
  run.add_argument("--list-envs", action="store_true", help="print the tasks and exit")
  return p


def parse(argv) -> tuple[argparse.Namespace, TrainConfig, HParams]:
  args = build_parser().parse_args(argv)
  options.check_env(args.env)  # before jax starts: a mistyped name is answered at once
  cfg_kw = {name: getattr(args, name) for name in options.STATIC}
  for name in options.STATIC:
    if options.kind(name) == "widths" and isinstance(cfg_kw[name], str):  # the default
      cfg_kw[name] = options.widths(cfg_kw[name])
  return args, TrainConfig(**cfg_kw), HParams(**{k: getattr(args, k) for k in options.TRACED})


def given(argv) -> set[str]:
  """The static, hyperparameter and run options given explicitly in argv (dest names)."""
  names = list(options.STATIC) + list(options.TRACED) + list(RUN_OPTIONS)
  # argparse fills in a default only where the namespace lacks the attribute.
  unset = object()
  args = build_parser().parse_args(argv, argparse.Namespace(**dict.fromkeys(names, unset)))
  return {n for n in names if getattr(args, n) is not unset}


def resumed_config(args, argv, cfg: TrainConfig, hp: HParams) -> tuple[TrainConfig, HParams]:
  """The run's (config, hparams) from RUN_DIR/config.json, `episodes` as given.

  Any other option given explicitly must agree with the run: a resumed run is the same
  program with the same hyperparameters (they live in the checkpointed state). Only the
  fields in checkpoint.EXTENDABLE (episodes: the training length) may change. The run
  options (RUN_OPTIONS) not given again are set on `args` from the run's record (a time
  limit recorded in minutes, as jaxnaf-train once took it, in seconds).
  """
  run_dir = args.resume
  if args.run_dir and os.path.abspath(args.run_dir) != os.path.abspath(run_dir):
    raise UsageError("run-dir: --resume continues RUN_DIR in place; leave out --run-dir")
  run_cfg, run_hp, saved = session.load_run(run_dir, "resume")
  path = os.path.join(run_dir, "config.json")
  from jaxnaf.training.checkpoint import EXTENDABLE

  explicit = given(argv)
  differ = []
  for name in sorted(explicit - set(EXTENDABLE) - set(RUN_OPTIONS)):
    ours, run = (cfg, run_cfg) if name in options.STATIC else (hp, run_hp)
    if getattr(ours, name) != getattr(run, name):
      differ.append(f"{name} {options.show(getattr(ours, name))} (the run's is "
                    f"{options.show(getattr(run, name))})")
  if differ:
    raise UsageError(f"resume: {', '.join(differ)}: a resumed run keeps the configuration "
                     f"in {path}; only --episodes may change")
  extended = {k: getattr(cfg, k) for k in explicit & set(EXTENDABLE)}  # e.g. more episodes
  if len(extended) == 1:  # a length in the other unit replaces the run's
    extended[({"episodes", "env_steps"} - set(extended)).pop()] = 0
  for name, v in options.from_run_record(saved.get("run", {})).items():
    if name not in explicit:  # the run's own, unless given again
      setattr(args, name, v)
  return dataclasses.replace(run_cfg, **extended), run_hp


def list_envs() -> None:
  """Every task with its backends, observation and action sizes and default horizon T."""
  from jaxnaf import envs
  from jaxnaf.envs.catalog import CATALOG

  models, kinds = set(envs.model_names()), ",".join(m for m in MODELS if m != "none")
  print(f"{'env':26s} {'backends':34s} {'obs':>4s} {'act':>4s} {'T':>5s}  terminates  --model")
  for name in envs.names():
    obs, act, horizon, terminates = CATALOG[name]
    print(f"{name:26s} {','.join(envs.backends(name)):34s} {obs:4d} {act:4d} {horizon:5d}  "
          f"{'yes' if terminates else 'no ':10s}  {kinds if name in models else '-'}")


def prepare(argv) -> tuple[argparse.Namespace, TrainConfig, HParams]:
  """(run options, config, hparams) of a jaxnaf-train argv, checked, with --resume the
  run's own (ValueError for bad input). Changes nothing in the process."""
  args, cfg, hp = parse(argv)
  options.check_run(args, RUN_OPTIONS)
  if args.resume:
    rundir.check_free(args.resume)  # before reading what its owner may still be writing
    cfg, hp = resumed_config(args, argv, cfg, hp)
  return args, cfg, hp


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  return runtime.command("jaxnaf-train", lambda: _main(argv))


def _main(argv) -> int:
  if build_parser().parse_args(argv).list_envs:
    list_envs()
    return 0
  args, cfg, hp = prepare(argv)
  runtime.configure_threads(args.threads)
  compile_cache.enable(disable=not args.compile_cache)
  cfg.validate()
  hp.validate()
  if args.video_every:  # no OpenGL: one line, before the run directory is made
    from jaxnaf.infra import render

    render.check_gl()
  return session.train(args, cfg, hp)


def entry() -> None:
  """The console script: main(), then runtime.exit_process."""
  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
