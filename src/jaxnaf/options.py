"""Every option, declared once: its help, how its text parses, how it sweeps.

Each `TrainConfig` and `HParams` field has one `Option` in OPTIONS. `jaxnaf-train` and
`jaxnaf-bench` take one value per option (`add_single`); `jaxnaf-sweep` takes comma lists
(`add_list`, `parse_list`: a static option's values are separate compiled programs, a
hyperparameter's a grid, `parse_range` a `--random` range). Layer widths are themselves
comma lists, so their alternatives are separated by ':' (`--hidden 200,200:100,100`).
Adding a field means adding its Option here; tests/test_options.py fails for a field
without one.

How a command runs, not what it trains (checkpoints, the time limit, threads, the compile
cache, the log), is a run option: one `RunOption` in RUN, added to each command's parser
by `add_run` with that command's default. Every on/off switch is spelled alike on every
command: `--X` / `--no-X`, and `--X on|off` (in a sweep `--X on,off`). Durations
(`--time-limit`) are seconds, or a number with a unit: 90s, 30m, 2h.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import importlib.util
import os
import re
import sys
import textwrap
from collections.abc import Callable
from typing import Any, NamedTuple

from jaxnaf.config import (
  ADAM_MOMENTS,
  ALGOS,
  BACKENDS,
  EXPLORATIONS,
  MODELS,
  PRECISIONS,
  PRIORS,
  UPDATE_GATES,
  HParams,
  TrainConfig,
)


class UsageError(ValueError):
  """Bad input to a command: one line, exit 2 (`runtime.command`)."""


class Option(NamedTuple):
  help: str
  choices: tuple[str, ...] = ()
  aliases: tuple[str, ...] = ()  # further flags, e.g. --noise for --noise-scale
  search: tuple[float, float] | None = None  # --random's range where none is given


OPTIONS: dict[str, Option] = {
    "env": Option("task name (see --list-envs), or package.module:factory for a task of "
                  "your own (docs/api.md)"),
    "backend": Option("Brax physics backend", BACKENDS),
    "horizon": Option("episode length T in env steps (0 = the task's default)"),
    "episodes": Option("training length in episodes (0 = a per-task default); where "
                       "episodes end early (--list-envs: terminates) real episodes: training "
                       "stops at the N-th episode's end (in a sweep, each member's)"),
    "env_steps": Option("training length in env steps, over all K envs (instead of "
                        "--episodes; rounded up to whole chunks of episodes-per-chunk x K x T "
                        "steps)"),
    "episodes_per_chunk": Option("episodes per env per compiled train_step call "
                                 "(progress/logging grain)"),
    "num_envs": Option("K: environments stepped in parallel (vmapped) inside the compiled "
                       "step; each vector step stores K transitions and runs I updates "
                       "(1 = the paper)"),
    "buffer_capacity": Option("replay buffer R capacity (transitions)"),
    "batch_size": Option("minibatch size"),
    "updates_per_step": Option("I: gradient updates per (vector) env step"),
    "min_replay": Option("transitions in R before the first update (0 = batch size)"),
    "hidden": Option("hidden layer widths of every net, e.g. 200,200"),
    "batch_norm": Option("batch normalisation on the nets' inputs and hidden layers"),
    "shared_trunk": Option("NAF: one trunk for V, mu and L instead of three separate nets"),
    "obs_norm": Option("normalise every net's input observation by the running mean and "
                       "variance of all observations so far, updated inside the compiled "
                       "step, clipped to +-10 (as brax's SAC; not in the paper)"),
    "twin_q": Option("two Q-functions trained on one target, the smaller of their target "
                     "nets' values (clipped double Q-learning, as in TD3; not in the paper): "
                     "NAF r + gamma min(V'_1(x'), V'_2(x')), acting and exploring with the "
                     "first's mu and L; DDPG r + gamma min(Q'_1, Q'_2)(x', mu'(x')), the "
                     "actor ascending the first critic"),
    "algo": Option("learner", ALGOS),
    "exploration": Option("noise on mu(x): gaussian, ou (Ornstein-Uhlenbeck), pinv (OU with "
                          "N(0, c P(x)^-1) innovations, NAF only), boltzmann (u ~ N(mu(x), "
                          "alpha P(x)^-1), soft NAF's policy exp(Q / alpha) / Z: needs "
                          "--alpha; ignores the noise scale)", EXPLORATIONS),
    "noise_spread": Option("K envs: env k explores with noise_scale * (1 - spread * k / "
                           "(K - 1)), spanning [(1 - spread) noise_scale, noise_scale] "
                           "(PQL's mixed exploration; 0 = all alike)"),
    "pinv_start_step": Option("pinv: env steps of plain OU noise before P^-1 innovations "
                              "start"),
    "alpha": Option("soft (maximum-entropy) NAF, not in the paper: temperature alpha of the "
                    "targets r + gamma V_soft(x'), V_soft = alpha log int exp(Q(x', u) / "
                    "alpha) du = V + alpha/2 (du log(2 pi alpha) - log det P) (0 = the "
                    "paper's NAF)"),
    "precision": Option("matmul inputs of the nets' hidden layers: f32, or bf16 with f32 "
                        "accumulation (parameters, Adam, targets, the V / mu / L heads and "
                        "the loss stay f32; dynamics models and iLQG are f32 either way)",
                        PRECISIONS),
    "adam_moments": Option("storage of the nets' Adam moments m, v: f32, or bf16 written "
                           "with stochastic rounding (the step itself is computed in f32; "
                           "Adam's pass over the weights, a GPU sweep's largest kernel, "
                           "then moves 28 bytes per weight instead of 36)", ADAM_MOMENTS),
    "decay_in_adam": Option("add the L2 penalty's gradient 2 weight_decay theta to the "
                            "loss's gradient inside Adam's pass over the weights rather than "
                            "by autodiff, which writes the whole gradient once more per "
                            "update; the non-finite guard then checks the loss's gradient and "
                            "the objective (penalty included), not their sum"),
    "update_gate": Option("how each step's updates wait for the replay buffer to hold a "
                          "batch: cond skips them; mask computes them and applies none "
                          "inside Adam's pass (same results; under a sweep's vmap the cond "
                          "becomes a select over the whole learner state every step)",
                          UPDATE_GATES),
    "l_diag_bound": Option("NAF: bound on L's diagonal pre-activation before exp"),
    "model": Option("model-based acceleration (Algorithm 2): imagination rollouts under the "
                    "fitted time-varying linear-Gaussian model, the true simulator, or a "
                    "global NN model", MODELS),
    "rollout_length": Option("l: steps per imagination rollout (the paper: 10 on reacher, 5 "
                             "on gripper/cheetah)"),
    "rollout_every": Option("m: every m env steps (K per vector step), m rollouts start from "
                            "B_old (0 = batch size, as in Algorithm 2)"),
    "refit_episodes": Option("n: episodes per buffer B; when B is full the model is refitted "
                             "on it and B_old <- B (with K envs a multiple of K: B fills "
                             "with K episodes at a time)"),
    "imagination_episodes": Option("switch imagination (and the fictional updates) off after "
                                   "this many episodes (0 = never)"),
    "fictional_capacity": Option("fictional buffer R_f capacity (transitions)"),
    "prior_strength": Option("fitted model: weight of the normal-inverse-Wishart prior, in "
                             "samples (0 = no prior)"),
    "prior": Option("fitted model: the prior each step's fit shrinks to: the moments of B and "
                    "B_old pooled over t (one global linear model), or GPS's Gaussian mixture "
                    "over them, weighted per t by the clusters step t's samples belong to",
                    PRIORS),
    "prior_clusters": Option("fitted model, --prior gmm: clusters (0 = GPS's rule: "
                             "max(2, min(50, samples / 20)))"),
    "model_hidden": Option("nn model: hidden layer widths"),
    "model_buffer": Option("nn model: capacity of its buffer of real state transitions"),
    "imagine": Option("imagination rollouts with the model (--no-imagine: the fitted model "
                      "serves iLQG only)"),
    "ilqg_mix": Option("iLQG-guided exploration (needs a --model; iLQG plans on the fitted "
                       "F_t, f_t, or on the true / nn model linearised at B's samples): the "
                       "fraction of "
                       "episodes that act with the iLQG controller, 1 - p in Algorithm 2 "
                       "(0 = off)"),
    "kl_step": Option("iLQG trust region: sum_t KL(new || previous controller) = kl_step * T"),
    "eval_every": Option("episodes between test episodes with the deterministic policy mu(x)"),
    "eval_episodes": Option("test episodes per evaluation"),
    "seed": Option("PRNG seed"),
    # HParams: traced, so a sweep's grid of them is one program.
    "lr": Option("Adam learning rate (NAF's Q, DDPG's critic)", search=(1e-4, 1e-2)),
    "actor_lr": Option("Adam learning rate of DDPG's actor"),
    "tau": Option("soft target update rate"),
    "gamma": Option("discount factor"),
    "noise_scale": Option("exploration: u = mu(x) + noise_scale * n_t", aliases=("--noise",),
                          search=(0.1, 1.0)),
    "ou_theta": Option("OU mean reversion per env step"),
    "ou_sigma": Option("OU diffusion (stationary variance sigma^2 / (2 theta))"),
    "pinv_temperature": Option("pinv: c in N(0, c P^-1); 0 rescales c so tr(c P^-1)/du = 1"),
    "weight_decay": Option("L2 penalty on the Q-network's weights"),
    "mu_reg": Option("penalty mu_reg * mean(pre^2) on mu's pre-tanh activation: keeps the "
                     "policy out of tanh saturation, where its gradient vanishes"),
    "model_lr": Option("Adam learning rate of the nn dynamics model"),
}

STATIC = tuple(f.name for f in dataclasses.fields(TrainConfig))
TRACED = HParams._fields
_TYPES = {f.name: str(f.type) for f in dataclasses.fields(TrainConfig)}
TRUE, FALSE = ("on", "true", "yes", "1"), ("off", "false", "no", "0")


def kind(name: str) -> str:
  """'int', 'float', 'str', 'bool' or 'widths' (a tuple of layer widths)."""
  if name in TRACED:
    return "float"
  t = _TYPES[name]
  return "widths" if t.startswith("tuple") else t


def default(name: str):
  return HParams._field_defaults[name] if name in TRACED else TrainConfig.__dataclass_fields__[
      name].default


def flag(name: str) -> str:
  return "--" + name.replace("_", "-")


def no_flag(name: str) -> str:
  return "--no-" + name.replace("_", "-")


def switch(text: str) -> bool:
  """An on/off switch's value (an argparse type: its error is the message)."""
  if text.strip().lower() not in TRUE + FALSE:
    raise argparse.ArgumentTypeError(f"expected on/off, got {text!r}")
  return text.strip().lower() in TRUE


class Switch(argparse.Action):
  """An on/off switch: --X alone sets `const`; --X on|off sets the value given. plain:
  --help lists it as a bare flag."""

  def __init__(self, option_strings, dest, plain: bool = False, **kw):
    self.plain = plain
    super().__init__(option_strings, dest, nargs="?", type=switch, **kw)

  def __call__(self, parser, namespace, values, option_string=None):
    setattr(namespace, self.dest, self.const if values is None else values)


def add_switch(group, name: str, default_value: bool, helptext: str,
               shown: str = "") -> None:
  """An on/off switch as every command spells it: --X (on), --X on|off, --no-X (off).
  shown: 'on' or 'off' lists only --X or only --no-X in --help, as a bare flag (the one
  that changes the default: `helptext` says what it does); '' lists --X [on|off] with
  its default and hides --no-X."""
  group.add_argument(flag(name), dest=name, action=Switch, const=True,
                     default=default_value, metavar="on|off", plain=shown == "on",
                     help=argparse.SUPPRESS if shown == "off" else helptext)
  group.add_argument(no_flag(name), dest=name, action="store_false",
                     help=helptext if shown == "off" else argparse.SUPPRESS)


def show(v) -> str:
  """A value as its option text: (200, 200) -> '200,200', True -> 'on'."""
  if isinstance(v, bool):
    return "on" if v else "off"
  if isinstance(v, (tuple, list)):
    return ",".join(map(str, v))
  return str(v)


def widths(text: str) -> tuple[int, ...]:
  """'200,200' -> (200, 200): layer widths (an argparse type: its error is the message)."""
  try:
    out = tuple(int(v) for v in text.split(",") if v.strip())
  except ValueError:
    out = ()
  if not out or min(out) < 1:
    raise argparse.ArgumentTypeError(
        f"expected comma-separated positive layer widths such as 200,200, got {text!r}")
  return out


def parse(name: str, text: str):
  """One value of option `name` from its text; ValueError 'name: ...' if it is not one."""
  k, v = kind(name), text.strip()
  try:
    if k == "widths":
      return widths(v)
    if k == "bool":
      if v.lower() not in TRUE + FALSE:
        raise ValueError("expected on/off")
      return v.lower() in TRUE
    if k == "int":
      return int(v)
    if k == "float":
      return float(v)
  except (ValueError, argparse.ArgumentTypeError) as e:
    why = {"int": "expected an integer", "float": "expected a number",
           "bool": "expected on/off"}.get(k)
    raise ValueError(f"{name}: {why}, got {v!r}" if why else f"{name}: {e}") from None
  if OPTIONS[name].choices and v not in OPTIONS[name].choices:
    raise ValueError(f"{name}: expected one of {', '.join(OPTIONS[name].choices)}, got {v!r}"
                     + suggest(v, OPTIONS[name].choices))
  return v


def split(name: str, text: str, sep: str = ",") -> list[str]:
  vals = [v.strip() for v in text.split(sep)]
  if any(v == "" for v in vals):
    raise ValueError(f"{name}: empty value in {text!r}")
  return vals


def parse_list(name: str, text: str) -> list:
  """A sweep's values of `name`: a comma list, or for layer widths ':'-separated
  alternatives ('64,64:32' -> [(64, 64), (32,)]). Repeated values are refused."""
  sep = ":" if kind(name) == "widths" else ","
  out = [parse(name, v) for v in split(name, text, sep)]
  if len(set(out)) != len(out):
    raise ValueError(f"{name}: repeated value in {text!r}")
  return out


def parse_range(name: str, text: str) -> tuple[float, float]:
  """'lo:hi' -> (lo, hi): a --random range of a hyperparameter."""
  lo, hi = (parse(name, v) for v in split(name, text, ":"))
  return lo, hi


def add_single(group, name: str) -> None:
  """`name` as a jaxnaf-train option: one value, its default shown by --help."""
  o, k = OPTIONS[name], kind(name)
  kw = {"help": o.help, "default": default(name)}
  if k == "bool":
    add_switch(group, name, default(name), o.help)
    return
  if k == "widths":
    kw.update(type=widths, default=show(default(name)))  # shown as 200,200; parsed by type
  else:
    kw["type"] = {"int": int, "float": float, "str": str}[k]
    if o.choices:
      kw["choices"] = o.choices
  group.add_argument(flag(name), *o.aliases, dest=name, **kw)


def add_list(group, name: str) -> None:
  """`name` as a jaxnaf-sweep option: text kept for `parse_list`; None when not given."""
  o, k = OPTIONS[name], kind(name)
  helptext = f"{'* ' if name in TRACED else ''}{o.help} (default: {show(default(name))})"
  if k == "bool":
    group.add_argument(flag(name), dest=name, nargs="?", const="on", default=None,
                       metavar="on,off", help=helptext)
    group.add_argument(no_flag(name), dest=name, action="store_const",
                       const="off", help=argparse.SUPPRESS)
  else:
    metavar = "W,W:W,W" if k == "widths" else None
    group.add_argument(flag(name), *o.aliases, dest=name, default=None, metavar=metavar,
                       help=helptext)


def from_saved(config: dict) -> dict:
  """config.json's "config" record -> TrainConfig keywords (JSON lists back to tuples)."""
  return {k: tuple(v) if kind(k) == "widths" and isinstance(v, list) else v
          for k, v in config.items()}


# --help's groups: every option in OPTIONS is in exactly one (tests/test_options.py).
GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("task and budget", ("env", "backend", "horizon", "episodes", "env_steps",
                         "episodes_per_chunk", "num_envs", "eval_every", "eval_episodes",
                         "seed")),
    ("algorithm", ("algo", "hidden", "batch_norm", "shared_trunk", "obs_norm", "twin_q",
                   "alpha", "precision", "adam_moments", "decay_in_adam", "update_gate",
                   "l_diag_bound", "buffer_capacity", "batch_size", "updates_per_step",
                   "min_replay", "lr", "actor_lr", "tau", "gamma", "weight_decay",
                   "mu_reg")),
    ("exploration", ("exploration", "noise_scale", "noise_spread", "ou_theta", "ou_sigma",
                     "pinv_start_step", "pinv_temperature")),
    ("model-based acceleration (Algorithm 2)", (
        "model", "rollout_length", "rollout_every", "refit_episodes", "imagination_episodes",
        "fictional_capacity", "prior_strength", "prior", "prior_clusters", "model_hidden",
        "model_buffer", "model_lr", "imagine", "ilqg_mix", "kl_step")),
)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
  """--help with a default beside an option only where it says something: none for a
  plain flag (--quiet), for an empty default or None; booleans as on/off, widths as
  200,200. Descriptions and epilogs keep their line breaks (the examples)."""

  def __init__(self, prog):
    super().__init__(prog, max_help_position=30)

  def _format_action_invocation(self, action):
    if getattr(action, "plain", False):  # a switch shown as a bare flag
      return ", ".join(action.option_strings)
    return super()._format_action_invocation(action)

  def _split_lines(self, text, width):
    # A flag such as --no-imagine is never split at its hyphens.
    return textwrap.wrap(self._whitespace_matcher.sub(" ", text).strip(), width,
                         break_on_hyphens=False)

  def _get_help_string(self, action):
    text = action.help or ""
    d = action.default
    if "%(default)" in text or d in (None, "", argparse.SUPPRESS) or action.nargs == 0 or (
        getattr(action, "plain", False)):
      return text
    return f"{text} (default: {show(d)})".replace("%", "%%")


def suggest(word: str, candidates) -> str:
  """'; did you mean X?' for the closest of `candidates` to a mistyped `word`, or ''."""
  candidates = list(candidates)
  close = [c for c in candidates if len(word) > 3 and c.startswith(word)][:1] or \
      difflib.get_close_matches(word, candidates, n=1, cutoff=0.7)
  return f"; did you mean {close[0]}?" if close else ""


def env_names() -> tuple[str, ...]:
  """The task names (envs/catalog.py), read without importing jaxnaf.envs: its package
  imports jax (seconds), and a mistyped --env is answered before jax starts."""
  mod = sys.modules.get("jaxnaf.envs.catalog")
  if mod is None:
    path = os.path.join(os.path.dirname(__file__), "envs", "catalog.py")
    spec = importlib.util.spec_from_file_location("_jaxnaf_env_catalog", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
  return tuple(sorted(mod.CATALOG))


def check_env(name: str) -> None:
  """ValueError 'env: unknown ... did you mean ...' for a name that is no task (a
  'module:factory' name, or one registered in this process, is left to the task builder)."""
  reg = sys.modules.get("jaxnaf.envs.registry")  # loaded wherever a name was registered
  if ":" in name or name in env_names() or (reg is not None and reg.is_user(name)):
    return
  hint = suggest(name, env_names())
  raise ValueError(f"env: unknown environment {name!r}{hint}{' ' if hint else '; '}valid: "
                   f"{', '.join(env_names())}")


# --- run options ---------------------------------------------------------------------------

_UNITS = {"": 1.0, "s": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}


def duration(text: str) -> float:
  """'90', '90s', '30m', '2h', '1.5h' -> seconds (an argparse type). A negative or NaN
  value parses: the command refuses it by name ('time_limit: must be >= 0')."""
  m = re.fullmatch(r"\s*([-+]?(?:[0-9.]+(?:e[-+]?[0-9]+)?|nan|inf))\s*([a-z]*)\s*",
                   text.lower())
  if m is None or m[2] not in _UNITS:
    raise argparse.ArgumentTypeError(
        f"expected seconds, or a number with a unit (90s, 30m, 2h), got {text!r}")
  try:
    return float(m[1]) * _UNITS[m[2]]
  except ValueError:
    raise argparse.ArgumentTypeError(
        f"expected seconds, or a number with a unit (90s, 30m, 2h), got {text!r}") from None


def show_duration(seconds: float) -> str:
  """A duration as a line gives it: '1e-09 s', '90 s', '30 min', '2 h'."""
  for unit, size in (("h", 3600.0), ("min", 60.0)):
    if seconds >= size and (seconds / size).is_integer():
      return f"{seconds / size:g} {unit}"
  return f"{seconds:g} s"


def member_batch(text: str):
  """--member-batch: 'auto', 'all' (every member of a device at once) or a positive int."""
  if text in ("auto", "all"):
    return text
  if not text.isdigit() or int(text) < 1:
    raise UsageError(f"member-batch: expected auto, all or a positive integer, got {text!r}")
  return int(text)


class RunOption(NamedTuple):
  help: str
  type: Callable | None = str  # None: an on/off switch
  metavar: str | None = None
  choices: tuple[str, ...] = ()


LOG_FORMATS = ("auto", "bar", "plain", "jsonl")  # runlog.log_mode's

RUN: dict[str, RunOption] = {
    "checkpoint_every": RunOption(
        "checkpoint every K chunks (0 = only at the end and on SIGINT/SIGTERM)", int, "K"),
    "keep_checkpoints": RunOption("checkpoints kept, the latest N (0 = all)", int, "N"),
    "time_limit": RunOption(
        "stop after the first chunk that ends past DURATION of training in this process "
        "(compiles excluded), tested; the results say so and --resume trains on for "
        "another DURATION. DURATION: seconds, or a number with a unit (90s, 30m, 2h)",
        duration, "DURATION"),
    "video_every": RunOption("every K-th test also writes one test episode as an mp4 into "
                             "RUN_DIR/videos/ (rendered on the spare core; 0 = no videos)",
                             int, "K"),
    "threads": RunOption("XLA CPU threading: 1 = pin the process to one core (fastest at "
                         "these sizes), N = pin to N cores, flags1 = single-threaded eigen "
                         "(one thread per device, unpinned), auto = XLA's default"),
    "devices": RunOption("CPU only: host devices to shard the sweep over: 'cores' (one per "
                         "core), '1', or N (sets --xla_force_host_platform_device_count)"),
    "member_batch": RunOption("members each device trains at once, vmapped (the rest "
                              "looped): 'auto' (1 on CPU: a loop, which keeps each member's "
                              "weights in cache; all on GPU), 'all', or N"),
    "compile_cache": RunOption(
        "the persistent XLA compilation cache (in $JAXNAF_COMPILE_CACHE or "
        "$XDG_CACHE_HOME/jaxnaf/xla or ~/.cache/jaxnaf/xla; 'off' there turns it off)", None),
    "log_format": RunOption("progress on stdout: auto (a progress bar on a terminal; one "
                            "plain line per chunk when stdout is a file or pipe: nohup, "
                            "batch schedulers), bar, plain, or jsonl (one JSON object per "
                            "line: chunk, info and done events)", str, None, LOG_FORMATS),
    "wandb": RunOption("also track the run in Weights & Biases (pip install 'jaxnaf[wandb]'): "
                       "its configuration and the TensorBoard scalars under the same tags, "
                       "step = env steps; project "
                       "$WANDB_PROJECT (default jaxnaf); WANDB_MODE=offline keeps it in "
                       "RUN_DIR/wandb for `wandb sync`", None),
    "quiet": RunOption("no progress bar or chunk lines", None),
}

# What --help says of a switch whose flag turns it off (the cache: on by default).
_OFF_HELP = {"compile_cache": "do not use the persistent XLA compilation cache (default: on, "
                              "in $JAXNAF_COMPILE_CACHE or $XDG_CACHE_HOME/jaxnaf/xla or "
                              "~/.cache/jaxnaf/xla; 'off' there turns it off)"}


def add_run(group, name: str, default_value: Any, extra: str = "") -> None:
  """Run option `name` in a command's parser, with that command's default; extra: a
  sentence the command adds to the help."""
  o = RUN[name]
  helptext = o.help + (f"; {extra}" if extra else "")
  if o.type is None:
    if default_value:  # on by default: --help shows the flag that turns it off
      add_switch(group, name, True, _OFF_HELP.get(name, helptext), shown="off")
    else:
      add_switch(group, name, False, helptext, shown="on")
    return
  kw = {"type": o.type} if o.type is not str else {}
  if o.choices:
    kw["choices"] = o.choices
  group.add_argument(flag(name), dest=name, default=default_value, metavar=o.metavar,
                     help=helptext, **kw)


def check_run(args, names) -> None:
  """ValueError 'name: must be >= 0, got v' for a negative (or NaN) count or duration."""
  for name in names:
    v = getattr(args, name, None)
    if v is not None and not v >= 0:
      raise ValueError(f"{name}: must be >= 0, got {v}")


# A run's options as config.json keeps them ("run"); the time limit in seconds under its
# own key: records written before it was seconds hold "time_limit" in minutes.
RECORDED = ("checkpoint_every", "keep_checkpoints", "video_every", "time_limit")


def run_record(args) -> dict:
  out = {k: getattr(args, k) for k in RECORDED if k != "time_limit"}
  out["time_limit_s"] = args.time_limit
  return out


def from_run_record(record: dict) -> dict:
  """config.json's "run" record -> run options (time_limit in seconds, whichever unit the
  record was written in); a value that is not a number is left out."""
  out = {k: record[k] for k in RECORDED if k != "time_limit" and k in record}
  if "time_limit_s" in record:
    out["time_limit"] = record["time_limit_s"]
  elif isinstance(record.get("time_limit"), (int, float)):
    out["time_limit"] = 60.0 * record["time_limit"]  # minutes, as jaxnaf-train took it
  return {k: v for k, v in out.items() if isinstance(v, (int, float))}


class Parser(argparse.ArgumentParser):
  """argparse for every command: an error is one line (UsageError, exit 2, not 30 lines of
  usage first), naming the closest option or choice to a mistyped one, and options are
  never abbreviated (`--hid` is no `--hidden`). Nothing here imports jax: --help and a
  usage error return before it starts."""

  def __init__(self, **kw):
    kw.setdefault("formatter_class", HelpFormatter)
    super().__init__(allow_abbrev=False, **kw)

  def error(self, message):
    hint = ""
    if message.startswith("unrecognized arguments:"):
      flags = [o for a in self._actions for o in a.option_strings]
      words = [w.split("=")[0] for w in message.split(":", 1)[1].split() if w.startswith("-")]
      hint = next((h for w in words if (h := suggest(w, flags))), "")
    elif m := re.match(r"argument (\S+): invalid choice: '([^']*)' \(choose from (.*)\)$",
                       message):
      hint = suggest(m[2], re.findall(r"'([^']*)'", m[3]))
    raise UsageError(f"{message}{hint} (see {self.prog} --help)")
