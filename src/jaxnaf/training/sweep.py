"""Hyperparameter sweeps: `vmap(train_step)` over (setting, seed) members, as one program.

A sweep is N members, each a (hyperparameter setting, seed) pair. The members' `HParams`
are traced leaves stacked along a leading axis [N], so one compiled program trains all of
them:

    members = sweep.members(sweep.grid(lr=[1e-4, 1e-3, 1e-2], noise_scale=[0.1, 0.3, 1.0]),
                            seeds=range(5))                  # N = 45
    sw = sweep.make(trainer.make(cfg), members)              # sharded over local devices
    state = sw.init()                                        # TrainState, leaves [N, ...]
    state, metrics = sw.train_step(state)                    # metrics: leaves [N]
    returns = sw.evaluate(state, chunk)                      # [N, eval_episodes]

Member i with seed s and hyperparameters h is the same computation as the unbatched
`trainer.init(PRNGKey(s), h)` followed by `train_step` (`jaxnaf-train --seed s ...`).

Static choices that change shapes (batch norm, widths, algorithm, ...) cannot share a
program: `static_grid` expands them into several `TrainConfig`s, each its own sweep,
run one after another.

Sharding: the leading member axis is laid over a 1-D `Mesh` of the local devices (axis
name `sweep`) with `NamedSharding(mesh, P('sweep'))` on every leaf of the TrainState, so
each device trains N / D members and no data moves between devices during training. A
member count that does not split evenly is padded by repeating the last member (the
padding is marked in `Members.valid` and dropped from results) or, with `pad=False`,
refused. Several processes (hosts): `jaxnaf.training.distributed.initialize` before anything else
on every process; `jax.devices()` then lists all of them, the mesh spans every process's
devices, each process feeds its own members' shards (`jax.make_array_from_process_local_data`)
and steps, tests and guards them; `run` gathers the per-member numbers each chunk
(`distributed.host`), so every process holds the same History.

Members per device: `vmap` or a loop. `member_batch` b runs a device's members b at a
time, `jax.lax.map(..., batch_size=b)` (b members vmapped, groups looped; inside
`shard_map` when sharded, so each device loops over its own shard). On a GPU, vmap over
all of them (b = N) is what fills the device. On a CPU it is the slowest choice: vmapped
members make every matmul a batched one over N members' weights, which no longer stay in
cache (2x200 updates: ~45x the one-member time at N = 16 on one core, against 16x for a
loop), and vmap turns each `lax.cond` into a select that runs both branches (resets,
imagination). So "auto" is b = 1 on CPU devices and b = N elsewhere.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxnaf.config import HParams, TrainConfig
from jaxnaf.training import checkpoint, distributed, driver, memory
from jaxnaf.training.trainer import Trainer, TrainState

SWEEP_AXIS = "sweep"
# Sampled log-uniformly by `sample` (scale parameters); the others uniformly.
LOG_UNIFORM = ("lr", "actor_lr", "tau", "weight_decay", "pinv_temperature")


# --- what to sweep --------------------------------------------------------------------


def grid(**values: Sequence[float]) -> list[HParams]:
  """Cartesian product of HParams values (others at their defaults), first field slowest.

  grid(lr=[1e-4, 1e-3], noise_scale=[0.1, 0.3]) -> 4 settings.
  """
  _check_fields(values, HParams._fields, "HParams")
  names = list(values)
  return [HParams(**dict(zip(names, combo)))
          for combo in itertools.product(*(list(values[n]) for n in names))]


def sample(n: int, ranges: dict[str, tuple[float, float]], seed: int = 0,
           base: HParams = HParams()) -> list[HParams]:
  """n random settings: each field in `ranges` drawn from [lo, hi], log-uniformly for the
  scale parameters in LOG_UNIFORM (lr, actor_lr, tau, weight_decay), uniformly otherwise."""
  _check_fields(ranges, HParams._fields, "HParams")
  if n < 1:
    raise ValueError(f"random: needs n >= 1, got {n}")
  rng = np.random.default_rng(seed)
  cols = {}
  for name, (lo, hi) in ranges.items():
    if not lo <= hi:
      raise ValueError(f"{name}: random range needs lo <= hi, got {lo}..{hi}")
    if name in LOG_UNIFORM:
      if lo <= 0:
        raise ValueError(f"{name}: log-uniform range needs lo > 0, got {lo}")
      cols[name] = np.exp(rng.uniform(np.log(lo), np.log(hi), n))
    else:
      cols[name] = rng.uniform(lo, hi, n)
  return [base._replace(**{k: float(v[i]) for k, v in cols.items()}) for i in range(n)]


def static_grid(cfg: TrainConfig, **values: Sequence) -> list[TrainConfig]:
  """Cartesian product of static TrainConfig fields: one compiled program each."""
  _check_fields(values, [f.name for f in dataclasses.fields(TrainConfig)], "TrainConfig")
  names = list(values)
  return [dataclasses.replace(cfg, **dict(zip(names, combo)))
          for combo in itertools.product(*(list(values[n]) for n in names))]


def _check_fields(given, valid, what):
  for name in given:
    if name not in valid:
      raise ValueError(f"{name}: not a {what} field; valid: {', '.join(valid)}")


class Members(NamedTuple):
  """The N members of one sweep program, setting-major (member = setting * S + seed index)."""

  hp: HParams  # leaves [N] float32
  seeds: np.ndarray  # [N] int: PRNG seed of each member
  setting: np.ndarray  # [N] int: index into the list of settings
  valid: np.ndarray  # [N] bool: False for padding (a copy of the last member)

  @property
  def n(self) -> int:
    return len(self.seeds)

  def select(self, idx) -> Members:
    """The members at positions idx (an index array or slice)."""
    return Members(HParams(*(np.asarray(v)[idx] for v in self.hp)), self.seeds[idx],
                   self.setting[idx], self.valid[idx])


def members(settings: Sequence[HParams], seeds: Sequence[int]) -> Members:
  """Every setting times every seed: N = len(settings) * len(seeds)."""
  settings, seeds = list(settings), [int(s) for s in seeds]
  if not settings or not seeds:
    raise ValueError("sweep: needs at least one setting and one seed")
  if len(set(seeds)) != len(seeds):
    raise ValueError(f"seeds: repeated seed in {seeds}")
  for h in settings:
    HParams(*h).validate()
  rows = [(h, s, i) for i, h in enumerate(settings) for s in seeds]
  hp = HParams(*(np.asarray([float(r[0][f]) for r in rows], np.float32)
                 for f in range(len(HParams._fields))))
  return Members(hp, np.asarray([r[1] for r in rows]), np.asarray([r[2] for r in rows]),
                 np.ones(len(rows), bool))


def pad(m: Members, multiple: int) -> Members:
  """Members padded to a multiple of `multiple` by repeating the last one (valid=False)."""
  extra = -m.n % multiple
  if not extra:
    return m
  rep = lambda a: np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[-1:], extra)])
  return Members(HParams(*(rep(v) for v in m.hp)), rep(m.seeds), rep(m.setting),
                 np.concatenate([m.valid, np.zeros(extra, bool)]))


# --- the compiled sweep ---------------------------------------------------------------


def make_mesh(devices=None, n_members: int | None = None) -> Mesh:
  """1-D mesh with axis `sweep` over `devices` (default: all of them, every host's
  after jax.distributed.initialize()); with n_members below the device count, only the
  first n_members devices (more would hold only padding)."""
  devices = list(jax.devices() if devices is None else devices)
  if n_members is not None and jax.process_count() == 1:  # every process needs a device
    devices = devices[:max(1, min(len(devices), n_members))]
  return Mesh(np.asarray(devices), (SWEEP_AXIS,))


class Sweep(NamedTuple):
  trainer: Trainer
  members: Members  # padded to the mesh: members.n % devices == 0
  mesh: Mesh | None  # None: the default device, no sharding
  init: Callable  # () -> TrainState with leaves [N, ...]
  train_step: Callable  # TrainState -> (TrainState, metrics [N]); donates its input
  evaluate: Callable  # (TrainState, chunk) -> test returns [N, eval_episodes]
  compile: Callable  # TrainState (or shapes) -> the compiled train_step (once, then cached)
  member_batch: int  # members each device trains at once (vmapped); the rest looped
  shapes: Callable = None  # () -> init()'s TrainState as ShapeDtypeStructs (no allocation)
  need: Callable = None  # (compiled: bool) -> memory.Need per device (`memory_need`)

  @property
  def devices(self) -> int:
    return 1 if self.mesh is None else self.mesh.devices.size

  def place(self, state: TrainState) -> TrainState:
    """A state (e.g. restored from a checkpoint) laid out as `init()` lays it out."""
    if self.mesh is None:
      return state
    return put(state, NamedSharding(self.mesh, PartitionSpec(SWEEP_AXIS)))


def put(tree, sharding: NamedSharding):
  """Whole arrays (every process holds them) laid out over `sharding`: device_put in one
  process; across processes each feeds only the members on its own devices."""
  if jax.process_count() == 1:
    return jax.device_put(tree, sharding)

  def one(x):
    x = np.asarray(x)
    rows = sorted({i for d in sharding.addressable_devices
                   for i in range(x.shape[0])[sharding.devices_indices_map(x.shape)[d][0]]})
    return jax.make_array_from_process_local_data(sharding, x[rows], x.shape)
  return jax.tree.map(one, tree)


def default_member_batch(n_per_device: int, platform: str | None = None) -> int:
  """"auto" member batch: 1 (a loop) on CPU, all of a device's members on accelerators."""
  platform = platform or jax.devices()[0].platform
  return 1 if platform == "cpu" else n_per_device


def resolve_member_batch(member_batch: int | str, per_device: int) -> int:
  """"auto" / "all" / an int -> the members each device vmaps at once; a bad one raises."""
  if member_batch in ("auto", "all"):
    member_batch = default_member_batch(per_device) if member_batch == "auto" else per_device
  if (not isinstance(member_batch, int) or not 1 <= member_batch <= per_device
      or per_device % member_batch):
    raise ValueError(f"member_batch: expected 'auto' or an int in [1, {per_device}] that "
                     f"divides the {per_device} members per device (or 'all'), got "
                     f"{member_batch!r}")
  return member_batch


def member_map(f: Callable, shared: int = 0, *, member_batch: int, per_device: int,
               mesh: Mesh | None) -> Callable:
  """f over the leading member axis of every argument but the last `shared` (the same
  for every member, unbatched inside): vmap, or lax.map in groups of member_batch, per
  device shard (shard_map where a mesh holds the members and they are looped)."""
  b = member_batch

  def local(*a):
    per, common = a[:len(a) - shared], a[len(a) - shared:]
    g = lambda *x: f(*x, *common)  # noqa: E731
    if b == per_device:
      return jax.vmap(g)(*per)
    if b == 1:  # lax.map's batch_size=1 would still vmap (size 1): conds into selects
      return jax.lax.map(lambda xs: g(*xs), per)
    # groups of b: [n, ...] -> [n / b, b, ...] (explicit: some leaves have size 0)
    group = lambda x: x.reshape((x.shape[0] // b, b) + x.shape[1:])  # noqa: E731
    out = jax.lax.map(lambda xs: jax.vmap(g)(*xs), jax.tree.map(group, per))
    return jax.tree.map(lambda x: x.reshape((x.shape[0] * b,) + x.shape[2:]), out)
  if mesh is None or member_batch == per_device:
    return local  # vmap needs no per-device view: jit partitions it by the shardings
  spec = PartitionSpec(SWEEP_AXIS)

  def specs(*a):
    return (spec,) * (len(a) - shared) + (PartitionSpec(),) * shared
  # check_vma off: the trainer is written per member; no collectives inside it.
  return lambda *a: jax.shard_map(local, mesh=mesh, in_specs=specs(*a), out_specs=spec,
                                  check_vma=False)(*a)


def make(tr: Trainer, m: Members, mesh: Mesh | None | str = "auto", pad_members: bool = True,
         donate: bool = True, member_batch: int | str = "auto", lockstep: bool = True) -> Sweep:
  """Compiles nothing yet; returns jitted init / train_step / evaluate over the members.

  mesh: "auto" lays the members over all local devices (none when there is one device);
  None runs unsharded on the default device; or a Mesh with a `sweep` axis.
  member_batch: members each device trains at once (see the module docstring): an int in
  [1, members per device], "all" or "auto".
  lockstep: pass the members' shared episode count where the trainer takes it
  (`trainer.Lockstep`; False: each member's own counters decide its gates, as selects
  under vmap: the same numbers, for benchmarks to compare).
  """
  if isinstance(mesh, str):
    mesh = make_mesh(n_members=m.n) if len(jax.devices()) > 1 else None
  if mesh is not None:
    if SWEEP_AXIS not in mesh.axis_names:
      raise ValueError(f"mesh: needs an axis named {SWEEP_AXIS!r}, has {mesh.axis_names}")
    d = mesh.shape[SWEEP_AXIS]
    if m.n % d:
      if not pad_members:
        raise ValueError(
            f"sweep: {m.n} members do not split evenly over {d} devices; use a multiple "
            f"of {d} members, or allow padding (the last member is repeated and dropped)")
      m = pad(m, d)
    sharding = NamedSharding(mesh, PartitionSpec(SWEEP_AXIS))
    jit = lambda f, **kw: jax.jit(f, in_shardings=sharding, out_shardings=sharding, **kw)
  else:
    sharding = None
    jit = jax.jit
  per_device = m.n // (1 if mesh is None else mesh.shape[SWEEP_AXIS])
  member_batch = resolve_member_batch(member_batch, per_device)

  over_members = functools.partial(member_map, member_batch=member_batch,
                                   per_device=per_device, mesh=mesh)

  seeds = jnp.asarray(m.seeds, jnp.int32)
  hp = HParams(*(jnp.asarray(v, jnp.float32) for v in m.hp))
  if sharding is not None:
    seeds, hp = put((np.asarray(m.seeds, np.int32), HParams(*(np.asarray(v, np.float32)
                                                                for v in m.hp))), sharding)
  keys_init = jit(jax.vmap(jax.random.PRNGKey))
  init_fn = jit(jax.vmap(tr.init))
  if lockstep and getattr(tr, "lockstep", False):  # a trainer of its own may have none
    # Fixed-length episodes: every member has done the same episodes (they start and
    # step together), so member 0's count is everyone's, unbatched (trainer.Lockstep).
    def train_step(state):
      return over_members(tr.train_step, shared=1)(state, state.episodes[0])
  else:
    train_step = over_members(tr.train_step)
  step_fn = jit(train_step, donate_argnums=0 if donate else ())

  def init() -> TrainState:
    return init_fn(keys_init(seeds), hp)

  def eval_members(state, seeds, chunk):
    # Members as train_step has them (vmap or lax.map): a vmapped test episode per member
    # would undo the trainer's unbatched CPU episodes (swimmer6's ~9x slower vmapped MJX).
    def one(st, seed, c):
      return tr.evaluate(st, driver.test_key(seed, c))
    return over_members(one)(state, seeds, jnp.broadcast_to(chunk, seeds.shape))

  if sharding is not None:  # the chunk: a host scalar, the same on every process
    eval_fn = jax.jit(eval_members, in_shardings=(sharding, sharding,
                                                  NamedSharding(mesh, PartitionSpec())),
                      out_shardings=sharding)
  else:
    eval_fn = jax.jit(eval_members)

  executables = {}

  def evaluate(state: TrainState, chunk) -> jax.Array:
    return executables.get("eval", eval_fn)(state, seeds, np.int32(chunk))

  def compile_step(state: TrainState):
    """The compiled train_step; compiles the test episodes too (without running them).
    `state` may be its shapes (`shapes()`): nothing is allocated."""
    if "step" not in executables:
      executables["step"] = driver.compile(step_fn, state)
      executables["eval"] = driver.compile(eval_fn, state, seeds, np.int32(0))
    return executables["step"]

  def shapes() -> TrainState:
    return init_fn.lower(jax.eval_shape(keys_init, seeds), hp).out_info

  def need(compiled: bool) -> memory.Need:
    """The state's bytes per device; with `compiled`, also the compiled step's and test
    episodes' peak (compiling them from the shapes, for `compile` to reuse)."""
    st = shapes()
    if compiled:
      compile_step(st)
    return memory.need(st, m.n // per_device,
                       [executables[k] for k in ("step", "eval") if compiled])

  return Sweep(tr, m, mesh, init, step_fn, evaluate, compile_step, member_batch, shapes,
               need)


# --- driving it (impure: Python loop at chunk boundaries) ------------------------------


class History(NamedTuple):
  metrics: dict  # name -> [chunks, N] numpy
  eval_episodes: np.ndarray  # [K, N] each member's training episodes at each evaluation
  # (they differ per member where episodes end early; env steps too where each member
  # stops at its episode limit, and NaN marks the tests that are not a member's: after
  # the chunk in which it stopped, or between its scheduled ones)
  eval_env_steps: np.ndarray  # [K] (the first member's)
  test_returns: np.ndarray  # [K, N] mean test return per member
  wall_s: float  # training wall time, compile excluded
  compile_s: float
  diverged: dict | None = None  # member -> chunk after which its state was non-finite
  out_of_time: bool = False  # the time limit stopped it before its last chunk
  stopped: bool = False  # stop() ended it before its last chunk


@dataclasses.dataclass
class Progress(driver.Progress):
  """Where one sweep program stands between chunks (`driver.Progress`: chunks done, the
  test schedule, training time) with its history so far: what `run` needs to continue
  exactly and what a checkpoint's meta holds (`to_json` / `from_json`; NaN survives the
  round trip)."""

  metrics: dict = dataclasses.field(default_factory=dict)  # name -> per chunk [N] float32
  eval_episodes: list = dataclasses.field(default_factory=list)  # per test [N] float64
  eval_env_steps: list = dataclasses.field(default_factory=list)  # per test, a float
  test_returns: list = dataclasses.field(default_factory=list)  # per test [N] float32
  diverged: dict = dataclasses.field(default_factory=dict)  # member -> chunk

  def history(self, compile_s: float = 0.0) -> History:
    stack = lambda a: np.stack(a) if a else np.zeros((0, 0))  # noqa: E731
    return History({k: np.stack(v) for k, v in self.metrics.items()},
                   stack(self.eval_episodes), np.asarray(self.eval_env_steps),
                   stack(self.test_returns), self.wall_s, compile_s, dict(self.diverged))

  def to_json(self) -> dict:
    rows = lambda a: [np.asarray(v).tolist() for v in a]  # noqa: E731
    return {"chunk": self.chunk, "next_eval": self.next_eval,
            "metrics": {k: rows(v) for k, v in self.metrics.items()},
            "eval_episodes": rows(self.eval_episodes), "eval_env_steps": self.eval_env_steps,
            "test_returns": rows(self.test_returns), "wall_s": self.wall_s,
            "diverged": {str(k): v for k, v in self.diverged.items()}}

  @classmethod
  def from_json(cls, d: dict) -> Progress:
    f32 = lambda a: [np.asarray(v, np.float32) for v in a]  # noqa: E731
    metrics = {k: f32(v) for k, v in d["metrics"].items()}
    last = metrics.get("episodes", [])  # what driver.run's stop rule reads: the fewest
    return cls(chunk=d["chunk"], next_eval=d["next_eval"], wall_s=float(d["wall_s"]),
               episodes=float(np.min(last[-1])) if len(last) else 0.0, metrics=metrics,
               eval_episodes=[np.asarray(v, float) for v in d["eval_episodes"]],
               eval_env_steps=[float(v) for v in d["eval_env_steps"]],
               test_returns=f32(d["test_returns"]),
               diverged={int(k): int(v) for k, v in d["diverged"].items()})


def run(sw: Sweep, n_chunks: int, eval_every: int | None = None,
        on_chunk: Callable | None = None, state: TrainState | None = None,
        check_finite: bool | str = False, time_limit_s: float | None = None,
        progress: Progress | None = None, stop: Callable | None = None,
        save: Callable | None = None, checkpoint_every: int = 0):
  """Trains every member for n_chunks chunks over `driver.run`, tested as jaxnaf-train
  tests (the same schedule and keys). Returns (state, History).

  time_limit_s: stop after the first chunk that ends past this many seconds of training in
  this call (compile excluded), testing after it, so a run on a rented machine ends with
  results; History then holds the chunks done (len(History.metrics['episodes'])).

  on_chunk(chunk, metrics [N] numpy dict, test_returns [N] or None) is called per chunk.
  The History holds the N real members only (padding dropped); the state keeps them all.
  check_finite: after each chunk, True raises checkpoint.NonFiniteError naming the first
  state leaf holding NaN or inf and the members it holds them for; "flag" records each
  member whose state went non-finite (History.diverged) and trains the others on (a
  member's numbers never mix with another's).
  progress, state: continue from a checkpointed `Progress` and its state (exactly as if
  never stopped). stop() -> bool, asked before each chunk: True ends the loop there.
  Where sw.trainer has an episode_limit N, each member stops at its N-th episode, is
  tested as its own run would be (History.eval_episodes: NaN for the tests that are not
  its), and the loop ends after the chunk in which the last member reached N.
  save(state, progress, final): checkpoints, every checkpoint_every chunks and once at the
  end (`driver.run`).
  """
  cfg = sw.trainer.cfg
  limit = getattr(sw.trainer, "episode_limit", 0)  # a trainer of its own may have none
  plan = driver.Plan(n_chunks, cfg.chunk_episodes,
                     cfg.eval_every if eval_every is None else eval_every,
                     time_limit_s, checkpoint_every, episodes=limit)
  t0 = time.perf_counter()
  state = sw.init() if state is None else state
  compiled = sw.compile(state)  # the step and the test episodes; a no-op if done already
  distributed.any_process(0)  # every process has compiled: their training clocks start together
  compile_s = time.perf_counter() - t0

  def step(state):  # metrics [N] as host numpy, gathered from every process
    state, m = compiled(state)
    return state, distributed.host(m)
  pr = Progress() if progress is None else progress
  valid = np.asarray(sw.members.valid)

  def guard(state, chunk):
    _check_members(state, valid, chunk, pr, check_finite == "flag")

  def test(state, chunk):
    returns = distributed.host(sw.evaluate(state, chunk)).mean(axis=-1)[valid]
    returns[list(pr.diverged)] = np.nan  # a non-finite policy's test means nothing
    return returns

  # Members done before this chunk ([N] bool): their runs have ended, their tests too.
  done = [np.asarray(pr.metrics["episodes"][-1]) >= limit if pr.metrics.get("episodes")
          else np.zeros(int(valid.sum()), bool)]
  tested = [None]  # member_due's answer for this chunk

  def member_due(m, every):
    reached = np.asarray(m["episodes"])[valid] >= limit
    tested[0] = ~done[0] & (every | reached)  # the chunk of its N-th episode is its last
    return tested[0]

  def chunk_done(chunk, m, returns):
    m = {k: np.asarray(v)[valid] for k, v in m.items()}
    if returns is not None:
      episodes = np.asarray(m["episodes"], float)
      if limit:
        episodes[~tested[0]] = np.nan
        returns = np.where(tested[0], returns, np.nan).astype(returns.dtype)
      pr.eval_episodes.append(episodes)
      pr.eval_env_steps.append(float(m["env_steps"][0]))
      pr.test_returns.append(returns)
    for k, v in m.items():
      pr.metrics.setdefault(k, []).append(v)
    if limit:
      done[0] = m["episodes"] >= limit
    if on_chunk is not None:
      on_chunk(chunk, m, returns)

  state, outcome = driver.run(
      step, state, pr, plan, test=test, on_chunk=chunk_done,
      guard=guard if check_finite else None, stop=stop or (lambda: False),
      save=None if save is None else (lambda st, final: save(st, pr, final)),
      member_due=member_due if limit else None)
  return state, pr.history(compile_s)._replace(out_of_time=outcome.out_of_time,
                                               stopped=outcome.stopped)


def _check_members(state, valid, chunk: int, pr: Progress, flag: bool) -> None:
  """The non-finite guard over members: raise, or (flag) record the newly diverged."""
  n = int(valid.sum())
  if not flag:
    try:
      checkpoint.check_finite(state, batched=True, n_valid=n)
    except checkpoint.NonFiniteError as e:
      raise checkpoint.NonFiniteError(f"{e} after chunk {chunk + 1}") from None
    return
  for _, members in checkpoint.nonfinite(state, batched=True):
    for i in members:
      if i < n and i not in pr.diverged:
        pr.diverged[i] = chunk + 1


def member_tests(hist: History, i: int) -> tuple[np.ndarray, np.ndarray]:
  """Member i's tests: (training episodes [k], mean test return [k]), those that are its
  own (where members stop at their episode counts, not the sweep's others)."""
  own = ~np.isnan(hist.eval_episodes[:, i])
  return hist.eval_episodes[own, i], hist.test_returns[own, i]


def member_summary(hist: History) -> tuple[np.ndarray, np.ndarray]:
  """Per member: (best test return [N], first episode within 5% of it [N]), the paper's
  Table 1 metric (`report.paper_metric`)."""
  from jaxnaf.infra.report import paper_metric

  out = [paper_metric(*member_tests(hist, i)) for i in range(hist.test_returns.shape[1])]
  return np.asarray([o[0] for o in out]), np.asarray([o[1] for o in out])
