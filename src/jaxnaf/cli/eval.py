"""`jaxnaf-eval RUN_DIR`: test a trained run's policy again, and watch it.

Restores the latest checkpoint of a `jaxnaf-train` run (or `--checkpoint N`), runs
`--episodes E` test episodes of the deterministic policy mu(x) in one compiled program
(`Trainer.record`: the same episodes `jaxnaf-train`'s tests run), prints the mean ± std
of their returns and writes RUN_DIR/eval.json; `--video PATH` renders the first
`--video-episodes` of them headlessly (`jaxnaf.infra.render`) into an mp4.

Keys: `--seed S` draws the episodes from PRNGKey(S) (default 0), a stream no training
or test of any run uses; `--last-test` instead replays the run's own last test before
the checkpoint (its key and its episode count), which reproduces that test's return.

A `jaxnaf-sweep` run directory takes `--member I` (and `--program P`, default 0): the
member's final policy, from the parameters `jaxnaf-sweep --save-params` kept; its
`--last-test` is the sweep's last test of that member.

Exit codes as `jaxnaf-train`: 0, 2 bad input (no such run or checkpoint), 3 an
operating-system error (the video or eval.json cannot be written).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time

from jaxnaf import options
from jaxnaf.infra import compile_cache, rundir, runtime
from jaxnaf.training import driver, session

UsageError = runtime.UsageError

PROG = "jaxnaf-eval"


def build_parser() -> argparse.ArgumentParser:
  p = options.Parser(prog=PROG, description=__doc__)
  p.add_argument("run_dir", metavar="RUN_DIR", help="a jaxnaf-train run directory")
  p.add_argument("--checkpoint", type=int, default=None, metavar="N",
                 help="the checkpoint after N chunks (default: the latest)")
  p.add_argument("--member", type=int, default=None, metavar="I",
                 help="a jaxnaf-sweep run directory: member I's final policy (the sweep "
                      "must have run with --save-params)")
  p.add_argument("--program", type=int, default=0, metavar="P",
                 help="with --member: the sweep's program P (its static combination)")
  p.add_argument("--episodes", type=int, default=10, metavar="E", help="test episodes")
  p.add_argument("--seed", type=int, default=0, help="the episodes' key: PRNGKey(seed)")
  p.add_argument("--last-test", action="store_true",
                 help="replay the run's last test before the checkpoint instead (its key "
                      "and episode count): reproduces its return")
  p.add_argument("--video", default="", metavar="PATH", help="render episodes into this mp4")
  p.add_argument("--video-episodes", type=int, default=1, metavar="K",
                 help="episodes in the video, one after the other")
  options.add_run(p, "threads", "1")
  options.add_run(p, "compile_cache", True)
  return p


def _key(args, cfg, tr, meta, step: int):
  """(key, episodes, what) of the evaluation."""
  import jax

  from jaxnaf.config import seed_error

  if not args.last_test:
    if (why := seed_error(args.seed)) is not None:
      raise UsageError(f"seed: {why}")
    return jax.random.PRNGKey(args.seed), args.episodes, f"PRNGKey({args.seed})"
  evals = meta["progress"]["evals"]
  # A test runs after chunk index c with key fold_in(eval key, c): the last test before
  # the checkpoint is on its state only if it ran after the checkpoint's last chunk.
  if not evals or evals[-1][1] != step * tr.steps_per_chunk:
    raise UsageError(f"last-test: checkpoint {step} was not written right after a test "
                     f"(its last test ran at env step "
                     f"{evals[-1][1] if evals else 'none'}); use --seed")
  key = driver.test_key(cfg.seed, step - 1)
  return key, cfg.eval_episodes, f"the run's test after chunk {step} (return {evals[-1][2]:.6g})"


def _run_state(args):
  """(trainer, state, key, episodes, what, checkpoint step) of a jaxnaf-train run."""
  import jax

  from jaxnaf.training import checkpoint, trainer

  cfg, hp, _ = session.load_run(args.run_dir, "run_dir")
  avail = checkpoint.steps(args.run_dir)
  if not avail:
    raise UsageError(f"run_dir: no checkpoint in {checkpoint.directory(args.run_dir)}")
  step = avail[-1] if args.checkpoint is None else args.checkpoint
  if step not in avail:
    raise UsageError(f"checkpoint: {args.run_dir} has checkpoints "
                     f"{', '.join(map(str, avail))}, not {step}")
  tr = trainer.make(cfg)
  mngr = checkpoint.manager(args.run_dir, read_only=True)
  template = jax.eval_shape(tr.init, jax.random.PRNGKey(cfg.seed), hp)
  with runtime.quiet_stderr(stay_on=(checkpoint.CheckpointError,)):
    state, meta = checkpoint.restore(mngr, step, template, checkpoint._jsonable(cfg),
                                     {k: float(v) for k, v in hp._asdict().items()})
  key, n, what = _key(args, cfg, tr, meta, step)
  return tr, state, key, n, what, step


def _member_state(args):
  """(trainer, state, key, episodes, what, None) of sweep member --member: a fresh state
  of the member's config, seed and hyperparameters, with its saved mu(x) parameters."""
  import jax
  import numpy as np

  from jaxnaf.config import HParams, TrainConfig
  from jaxnaf.training import driver, trainer

  path = os.path.join(args.run_dir, "sweep.json")
  try:
    with open(path) as f:
      info = json.load(f)
    cfg = TrainConfig(**options.from_saved(info["programs"][args.program]["config"]))
    n_seeds = len(info["seeds"])
    setting, seed = divmod(args.member, n_seeds)
    if not 0 <= args.member < n_seeds * len(info["settings"]):
      raise IndexError(f"member {args.member} of {n_seeds * len(info['settings'])}")
    hp, seed = HParams(**info["settings"][setting]), int(info["seeds"][seed])
  except (OSError, ValueError, KeyError, IndexError, TypeError) as e:
    raise UsageError(f"member: {path} does not hold program {args.program} member "
                     f"{args.member} ({type(e).__name__}: {e})")
  saved = os.path.join(args.run_dir, f"params-{args.program}.npz")
  if not os.path.isfile(saved):
    raise UsageError(f"member: {saved} is missing: run the sweep with --save-params")
  tr = trainer.make(cfg)
  state = jax.jit(tr.init)(jax.random.PRNGKey(seed), hp)
  with np.load(saved) as z:
    def load(tree, prefix):
      leaves, treedef = jax.tree.flatten(tree)
      return treedef.unflatten([jax.numpy.asarray(z[f"{prefix}{j}"][args.member])
                                for j in range(len(leaves))])
    learner = state.learner._replace(params=load(state.learner.params, "leaf"),
                                     stats=load(state.learner.stats, "stats"),
                                     obs=load(state.learner.obs, "obs"))
  state = state._replace(learner=learner)
  if not args.last_test:
    return tr, state, jax.random.PRNGKey(args.seed), args.episodes, f"PRNGKey({args.seed})", None
  with open(os.path.join(args.run_dir, "evals.csv"), newline="") as f:
    last = [r for r in csv.DictReader(f) if int(r["program"]) == args.program
            and int(r["member"]) == args.member][-1]
  chunk = round(float(last["env_steps"]) / tr.steps_per_chunk) - 1
  key = driver.test_key(seed, chunk)
  return (tr, state, key, cfg.eval_episodes,
          f"the sweep's last test of member {args.member} (return "
          f"{float(last['test_return']):.6g})", None)


def measure(tr, state, key, n: int, video: str = "", video_episodes: int = 1) -> dict:
  """n test episodes of `state`'s deterministic mu(x) from `key` (`Trainer.record`): their
  returns, mean, std and lengths (and successes, where the task has a test); with `video`,
  the first `video_episodes` rendered into that mp4. Prints and writes nothing else."""
  import jax
  import numpy as np

  if video and tr.task.mj_model is None:
    raise UsageError(f"video: env {tr.cfg.env!r} has no MuJoCo model to render "
                     f"(Task.mj_model)")
  t0 = time.perf_counter()
  rec = jax.device_get(jax.jit(tr.record, static_argnums=2)(state, key, n))
  returns, q, running = rec["returns"], rec["q"], rec["running"]
  goal = rec["goal"] if tr.task.target is not None else None
  lengths = running.sum(axis=1).astype(int)
  out = {
      "env": tr.cfg.env, "algo": tr.cfg.algo, "episodes": n,
      "returns": [float(r) for r in returns], "mean_return": float(np.mean(returns)),
      "std_return": float(np.std(returns)), "min_return": float(np.min(returns)),
      "max_return": float(np.max(returns)), "episode_lengths": lengths.tolist(),
      "eval_s": time.perf_counter() - t0,
  }
  if tr.task.success is not None:  # the task's own test at T (see its module)
    out.update(successes=int(rec["success"].sum()), success=rec["success"].tolist())
  if video:
    from jaxnaf.infra import render

    k = min(video_episodes, n)
    t0 = time.perf_counter()
    frames = np.concatenate([
        render.frames(tr.task, q[i, :lengths[i]], None if goal is None else goal[i, :lengths[i]])
        for i in range(k)])
    render.write_video(video, frames, render.fps(tr.task))
    out.update(video=video, video_frames=len(frames), video_episodes=k,
               video_s=time.perf_counter() - t0)
  return out


def run(args) -> dict:
  for name in ("episodes", "video_episodes"):
    if getattr(args, name) < 1:
      raise UsageError(f"{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
  if args.member is None and os.path.isfile(os.path.join(args.run_dir, "sweep.json")):
    raise UsageError(f"member: {args.run_dir} is a jaxnaf-sweep run: name a --member")
  if not os.path.isdir(args.run_dir):
    raise UsageError(f"run_dir: no run directory {args.run_dir!r}")
  if args.member is not None and not os.path.isfile(os.path.join(args.run_dir, "sweep.json")):
    raise UsageError(
        f"member: {args.run_dir} is not a jaxnaf-sweep run" + (
            " (it is a jaxnaf-train run: leave out --member and --program)"
            if os.path.isfile(os.path.join(args.run_dir, "config.json")) else
            " (no sweep.json)"))
  if args.video:  # before restoring and testing anything: the two things a video needs
    from jaxnaf.infra import render

    render.check_path(args.video)
    render.check_gl()
  tr, state, key, n, what, step = (_member_state if args.member is not None
                                   else _run_state)(args)
  cfg = tr.cfg
  m = measure(tr, state, key, n, args.video, args.video_episodes)
  out = {
      "run_dir": args.run_dir, "checkpoint": step, "member": args.member,
      "program": args.program if args.member is not None else None, "env": cfg.env,
      "algo": cfg.algo, "key": what, "episodes": n, "returns": m["returns"],
      "mean_return": m["mean_return"], "std_return": m["std_return"],
      "episode_lengths": m["episode_lengths"], "eval_s": m["eval_s"],
  }
  if "successes" in m:
    out.update(successes=m["successes"], success=m["success"])
  which = f"checkpoint {step}" if step is not None else f"member {args.member}"
  print(f"{PROG}: {cfg.env} {cfg.algo}, {which} of {args.run_dir}, {n} episodes "
        f"from {what}: test return {out['mean_return']:.2f} ± {out['std_return']:.2f} "
        f"(min {m['min_return']:.2f}, max {m['max_return']:.2f})"
        + (f", success {out['successes']}/{n}" if "successes" in out else ""), flush=True)
  if args.video:
    out.update(video=args.video, video_frames=m["video_frames"], video_s=m["video_s"])
    k = m["video_episodes"]
    print(f"{PROG}: {m['video_frames']} frames of {k} episode{'s' if k > 1 else ''} -> "
          f"{args.video} ({out['video_s']:.1f} s)", flush=True)
  name = "eval.json" if args.member is None else f"eval-p{args.program}-m{args.member}.json"
  rundir.write_json(os.path.join(args.run_dir, name), out)
  return out


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  return runtime.command(PROG, lambda: _main(argv))


def _main(argv) -> int:
  args = build_parser().parse_args(argv)
  runtime.configure_threads(args.threads)
  compile_cache.enable(disable=not args.compile_cache)
  run(args)
  return 0


def entry() -> None:
  runtime.exit_process(main())


if __name__ == "__main__":
  entry()
