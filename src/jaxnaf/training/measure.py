"""What jaxnaf-bench measures, in this process (the command, jaxnaf/cli/bench.py, parses,
runs each setting in a worker process and writes the JSON):

- train: env-steps/s of the full compiled training step (acting, storing, I updates);
- env: raw env steps/s of the same task in a `lax.scan` (random actions, no learning);
- update: learner updates/s alone (a scan of updates on a filled replay buffer), and where
  one update's time goes (sampling, forward, backward, optimiser: `update_profile`) with
  XLA's FLOP and byte counts of it;
- compile: seconds to lower and compile the training step;
- sweeps (`measure_sweep`): per size, the sweep step's compile time and env-steps/s;
- Algorithm 2's parts timed alone (`model_based_parts`, benchmarks/algorithm2.py).
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf import model_based, options, variants
from jaxnaf.algos import learner as learner_lib
from jaxnaf.algos import replay
from jaxnaf.algos.learner import minibatch_updates
from jaxnaf.config import HParams
from jaxnaf.infra import compile_cache
from jaxnaf.model_based import imagination
from jaxnaf.training import driver, memory, sweep, trainer


def train_laps(step, state, cfg, n: int):
  """n chunks of training through the loop jaxnaf-train runs (`driver.run`, tests off):
  (state, each chunk's seconds, its metrics fetched)."""
  laps, t = [], [time.perf_counter()]

  def lap(chunk, m, test):
    now = time.perf_counter()
    laps.append(now - t[0])
    t[0] = now

  state, _ = driver.run(step, state, driver.Progress(),
                        driver.Plan(n, cfg.chunk_episodes, eval_every=n * cfg.chunk_episodes),
                        test=None, on_chunk=lap)
  return state, laps


def measure(cfg, repeats: int, updates: int) -> dict:
  """jaxnaf-bench's figures for one TrainConfig (validated) in this process: train, env,
  update and FLOP figures (module docstring), each the median of `repeats` timed calls;
  `updates` updates per timed update scan."""
  tr = trainer.make(cfg)
  task = tr.task
  hp = HParams()
  out = {"config": {k: getattr(cfg, k) for k in ("env", "backend", "algo", "horizon",
                                                  "num_envs", "batch_size",
                                                  "updates_per_step",
                                                  "shared_trunk", "hidden", "model",
                                                  "rollout_length", "refit_episodes",
                                                  "precision")},
         "steps_per_chunk": tr.steps_per_chunk}
  # The optimiser options where set (a record without them: f32 moments, decay by autodiff).
  out["config"].update({k: getattr(cfg, k) for k in ("adam_moments", "decay_in_adam")
                        if getattr(cfg, k) != options.default(k)})

  def timed(fn, *a):
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(*a))
      times.append(time.perf_counter() - t0)
    return float(np.median(times))

  state = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
  t0 = time.perf_counter()
  with compile_cache.Watch() as cached:
    step = driver.compile(tr.train_step, state, donate=True)  # as jaxnaf-train compiles it
  out["compile_s"] = time.perf_counter() - t0
  out["compile_from_cache"] = cached.all_cached

  # Fill past the warm-up once so every timed chunk runs I updates per step; with a model,
  # also past the first refit (n episodes), so every timed chunk imagines.
  warm = 1 if cfg.model == "none" else -(-cfg.refit_episodes * task.horizon
                                         // tr.steps_per_chunk) + 1
  for _ in range(warm):
    state, _ = step(state)
  u0 = int(state.learner.updates)
  state, laps = train_laps(step, state, cfg, repeats)
  out["train_chunk_s"] = float(np.median(laps))
  per_chunk = (int(state.learner.updates) - u0) / repeats
  out["train_env_steps_per_s"] = tr.steps_per_chunk / out["train_chunk_s"]
  out["train_updates_per_s"] = per_chunk / out["train_chunk_s"]
  if cfg.model != "none":
    out["updates_per_env_step"] = per_chunk / tr.steps_per_chunk
    out["imagined_per_env_step"] = float(state.mb.imagined) / float(state.env_steps)

  n_env, envs_ = tr.steps_per_chunk, trainer.PerEnv(cfg.num_envs)

  @jax.jit
  def env_scan(env_state, key):  # the K envs side by side, as train_step steps them
    def one(s, k):
      u = jax.random.uniform(k, (task.action_size,), minval=task.action_low,
                             maxval=task.action_high)
      return task.step(s, u)

    def f(s, k):
      return envs_.map(one)(s, envs_.keys(k)), ()
    return jax.lax.scan(f, env_state, jax.random.split(key, n_env // envs_.k))[0].obs
  env_state = envs_.map(task.reset)(envs_.keys(jax.random.PRNGKey(1)))
  jax.block_until_ready(env_scan(env_state, jax.random.PRNGKey(2)))
  out["env_steps_per_s"] = n_env / timed(env_scan, env_state, jax.random.PRNGKey(2))

  n_upd = updates
  buffer = state.replay

  @jax.jit
  def update_scan(ls, key):
    def f(ls, k):
      return tr.learner.update(ls, replay.sample(buffer, k, cfg.batch_size), hp)[0], ()
    return jax.lax.scan(f, ls, jax.random.split(key, n_upd))[0].updates
  ls = state.learner
  jax.block_until_ready(update_scan(ls, jax.random.PRNGKey(3)))
  out["updates_per_s"] = n_upd / timed(update_scan, ls, jax.random.PRNGKey(3))
  out["update_bound_env_steps_per_s"] = out["updates_per_s"] / cfg.updates_per_step

  out["update_profile"] = update_profile(tr, state, cfg, hp, timed, n_upd)

  # The FLOP ceiling: matmul FLOPs of one update (forward, backward, target V) against
  # this process's measured matmul rate at the same sizes (and the nets' precision).
  flops = update_matmul_flops(cfg, task)
  out["update_matmul_mflop"] = flops / 1e6
  out["matmul_gflop_per_s"] = matmul_gflop_per_s(cfg, timed)
  out["flop_ceiling_env_steps_per_s"] = (out["matmul_gflop_per_s"] * 1e9 / flops
                                         / cfg.updates_per_step)
  return out


def matmul_gflop_per_s(cfg, timed) -> float:
  """This process's matmul rate at the nets' sizes and precision: a chain of 2,000
  [batch, H] x [H, H] products (inputs at the nets' dot dtype, accumulated in f32)."""
  h = cfg.hidden[-1]
  a = jnp.ones((cfg.batch_size, h))
  w = jnp.ones((h, h)) / h
  dt = cfg.dot_dtype or jnp.float32

  @jax.jit
  def mm_chain(a):
    def f(c, _):
      return jnp.matmul(c.astype(dt), w.astype(dt), preferred_element_type=jnp.float32), ()
    return jax.lax.scan(f, a, None, length=2000)[0]
  jax.block_until_ready(mm_chain(a))
  return 2 * cfg.batch_size * h * h * 2000 / timed(mm_chain, a) / 1e9


def update_profile(tr, state, cfg, hp, timed, n: int) -> dict:
  """Where one update's time goes, by ablation: scans of n steps of each part alone, on the
  training state's replay buffer and learner (us per update, medians like the rest).

  sample_us: drawing the minibatch from R; forward_us: Q(x, u) of the online nets on it
  (V, mu and L for NAF; the critic for DDPG) and the target's value of x' (the learner's
  `target_value`, jaxnaf/variants.py: NAF V'; DDPG Q'(x', mu'(x'))); optimiser_us: the fused guarded Adam and soft target update over every
  parameter (gradients = params); update_us: the whole update (sample included);
  backward_us: what is left: the gradients, the loss and the finiteness guard
  (update - sample - forward - optimiser). xla_flop_per_update, xla_bytes_accessed_per_update:
  XLA's cost analysis of one compiled update (all ops, not only matmuls).
  """
  buffer, ls, lr = state.replay, state.learner, tr.learner
  target_value = variants.learner_hook(cfg.algo, "target_value")

  def scan(part):
    @jax.jit
    def run(ls, key):
      def f(acc, k):
        return acc + part(ls, k), ()
      return jax.lax.scan(f, jnp.zeros(()), jax.random.split(key, n))[0]
    return run

  def sample(ls, k):
    return jnp.sum(replay.sample(buffer, k, cfg.batch_size).r)

  def forward(ls, k):
    b = replay.sample(buffer, k, cfg.batch_size)
    target = target_value(lr, ls, b.x_next, cfg) if target_value else 0.0
    return jnp.sum(lr.q(ls, b.x, b.u)) + jnp.sum(target)

  @jax.jit
  def optimiser(ls, key):
    """n Adam + target steps carried through the scan (a step that did not depend on the
    carry would be hoisted out of the loop), gradients = the current parameters."""
    names = ls.opt_state.keys() if isinstance(ls.opt_state, dict) else None
    pick = (lambda t, n: t[n]) if names else (lambda t, n: t)  # noqa: E731

    def f(c, _):
      p, o, t = c
      out = [learner_lib.guarded_adam(pick(p, n), pick(o, n), pick(p, n), pick(t, n), hp.lr,
                                      hp.tau, jnp.bool_(True)) for n in (names or [None])]
      if names:
        return tuple({n: v[i] for n, v in zip(names, out)} for i in range(3)), ()
      return out[0], ()
    p, _, t = jax.lax.scan(f, (ls.params, ls.opt_state, ls.target_params), None, length=n)[0]
    return sum(jnp.sum(a) for a in jax.tree.leaves((p, t)))

  @jax.jit
  def update(ls, key):
    def f(ls, k):
      return lr.update(ls, replay.sample(buffer, k, cfg.batch_size), hp)[0], ()
    return jax.lax.scan(f, ls, jax.random.split(key, n))[0].updates

  key = jax.random.PRNGKey(4)
  out = {}
  for name, fn in (("sample", scan(sample)), ("forward", scan(forward)),
                   ("optimiser", optimiser), ("update", update)):
    jax.block_until_ready(fn(ls, key))
    out[f"{name}_us"] = 1e6 * timed(fn, ls, key) / n
  out["backward_us"] = (out["update_us"] - out["sample_us"] - out["forward_us"]
                        - out["optimiser_us"])
  # XLA's cost analysis counts a loop's body once, whatever its trip count: one update,
  # compiled on its own, is what it can count.
  one = jax.jit(lr.update).lower(ls, replay.sample(buffer, key, cfg.batch_size), hp)
  cost = one.compile().cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  out["xla_flop_per_update"] = float(cost.get("flops", float("nan")))
  out["xla_bytes_accessed_per_update"] = float(cost.get("bytes accessed", float("nan")))
  return out


def update_matmul_flops(cfg, task) -> float:
  """Matmul FLOPs of one update on a batch (2 per multiply-add): forward of every layer,
  backward (weight and input gradients, none for the first layer) and the target
  network's forward, by the learner's own count (`update_matmul_flops` of its module,
  jaxnaf/variants.py); NaN for a learner that gives none."""
  count = variants.learner_hook(cfg.algo, "update_matmul_flops")
  return count(cfg, task) if count else float("nan")


def update_flops(tr, state, hp) -> float:
  """XLA's FLOP count of one learner update on a batch (cost analysis of the compiled op)."""
  batch = replay.sample(state.replay, jax.random.PRNGKey(0), tr.cfg.batch_size)
  exe = jax.jit(tr.learner.update).lower(state.learner, batch, hp).compile()
  cost = exe.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", float("nan")))


def measure_sweep(cfg, sizes: list[int], member_batch: str, repeats: int) -> list[dict]:
  """For each sweep size N: the compile time of the sweep's training step and the
  aggregate and per-member env-steps/s (medians of `repeats` chunks); member_batch as
  `sweep.make` takes it, or a number (capped at N). Every size's state is checked against
  the device's memory before the first is measured (UsageError)."""
  tr = trainer.make(cfg)

  def make(n):
    # n members: the lr grid of the paper cycled over seeds 0..n-1 (values do not matter
    # for speed; distinct seeds and lrs make every member's work real).
    lrs = [1e-4, 1e-3, 1e-2]
    m = sweep.members([HParams()], range(n))
    m = m._replace(hp=m.hp._replace(lr=np.asarray([lrs[i % 3] for i in range(n)], np.float32)))
    b = member_batch
    return sweep.make(tr, m, member_batch=b if b in ("auto", "all") else min(int(b), n))

  def check(sw, compiled: bool):
    memory.check_sweep(sw.need(compiled), sw.members.n, sw.devices, cfg.buffer_capacity,
                       max(cfg.batch_size, cfg.min_replay), what="sweep-sizes",
                       capacity_flag="--buffer-capacity")

  for n in sizes:  # every size's state, before the first is measured
    check(make(n), compiled=False)
  out = []
  for n in sizes:
    sw = make(n)
    t0 = time.perf_counter()
    with compile_cache.Watch() as cached:
      check(sw, compiled=True)  # compiles the step and the test episodes from the shapes
    compile_s = time.perf_counter() - t0
    state = sw.init()
    jax.block_until_ready(state)
    step = sw.compile(state)
    state, _ = step(state)  # past the warm-up: every timed chunk runs I updates per step
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      state, met = step(state)
      jax.block_until_ready(met)
      times.append(time.perf_counter() - t0)
    chunk_s = float(np.median(times))
    res = {"members": n, "padded_members": sw.members.n, "devices": sw.devices,
           "member_batch": sw.member_batch,
           "compile_s": compile_s, "compile_from_cache": cached.all_cached, "chunk_s": chunk_s,
           "aggregate_env_steps_per_s": n * tr.steps_per_chunk / chunk_s,
           "per_member_env_steps_per_s": tr.steps_per_chunk / chunk_s}
    if n == sizes[0]:
      single = jax.tree.map(lambda a: a[0], state)
      res["update_flops"] = update_flops(tr, single, HParams().as_arrays())
    print(f"  N={n}: compile {compile_s:.1f} s, {res['aggregate_env_steps_per_s']:.0f} "
          f"env-steps/s aggregate, {res['per_member_env_steps_per_s']:.1f} per member",
          file=sys.stderr, flush=True)
    out.append(res)
    del state, step, sw
  return out


def model_based_parts(cfg, variants: dict, repeats: int = 5) -> dict:
  """Algorithm 2's step in parts, each a jitted function at the run's shapes, timed side by
  side in this process for each variant: {name: {part: {compile_s, call_ms,
  per_env_step_ms, call_cpu_ms, per_env_step_cpu_ms}}, plus the sums per env step and the
  env-steps/s the wall sum bounds}. The cpu figures are the process's CPU time per call
  (single-threaded XLA): on a shared core they stay near the idle wall time while the
  wall time grows with the load, so compare them with `full_step`'s cpu figures.

  variants: {name: (Model, task)}, the same model kind built different ways (e.g. the
  true model's Jacobians by jacfwd or by differences). B and B_old are n episodes of
  uniform random actions in the real env; R_f holds 1,000 zero transitions (an update's
  cost does not depend on the values). Parts and how often a run pays them:
  env_step (a scan of T real env steps, each step's share; every env step); imagine (one
  round of m rollouts of l steps, every m env steps); refit (M <- fit(B)), linear (M's
  linear form: the Jacobians for iLQG) and ilqg (one iLQG step on it), each every n
  episodes; updates_I (I updates from R) and updates_Il (I * l from R_f), every env step.
  The step's other work (the scan, stores, conds) is not in the sum.
  """
  tr = trainer.make(cfg)
  task, learner, hp = tr.task, tr.learner, HParams()
  T, du, n, m = task.horizon, task.action_size, cfg.refit_episodes, cfg.rollouts
  I, Il = cfg.updates_per_step, cfg.updates_per_step * cfg.rollout_length
  ls = jax.jit(tr.init)(jax.random.PRNGKey(0), hp).learner

  def timed(fn, *a):
    """(first call's seconds, median wall seconds, median process CPU seconds of a call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*a))
    first = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(repeats):
      t0, c0 = time.perf_counter(), time.process_time()
      jax.block_until_ready(fn(*a))
      times.append(time.perf_counter() - t0)
      cpu.append(time.process_time() - c0)
    return first, float(np.median(times)), float(np.median(cpu))

  def episode(key):
    def f(s, k):
      u = jax.random.uniform(k, (du,), minval=-1.0, maxval=1.0)
      nxt = task.step(s, task.to_env(u))
      return nxt, (task.model.state(s), u, task.model.state(nxt))
    return jax.lax.scan(f, task.reset(key), jax.random.split(key, T))[1]

  with jax.numpy_rank_promotion("allow"):
    x, u, xn = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(1), n))
  b = imagination.EpisodeBuffer(x, u, xn, jnp.ones((n, T)))
  zero = replay.zero_transition(task.obs_size, du)
  buf = replay.add_batch(replay.init(1000, zero),
                         jax.tree.map(lambda a: jnp.broadcast_to(a, (1000,) + a.shape), zero))
  per = {"env_step": 1.0 / T, "imagine": 1.0 / m, "refit": 1.0 / (n * T), "linear": 1.0 / (n * T),
         "ilqg": 1.0 / (n * T), "updates_I": 1.0, "updates_Il": 1.0}
  env_state = task.reset(jax.random.PRNGKey(2))
  out = {}
  for name, (model, vtask) in variants.items():
    parts = {}

    def put(part, fn, *a):
      first, call, cpu = timed(jax.jit(fn), *a)
      parts[part] = {"compile_s": first - call, "call_ms": 1e3 * call,
                     "per_env_step_ms": 1e3 * call * per[part], "call_cpu_ms": 1e3 * cpu,
                     "per_env_step_cpu_ms": 1e3 * cpu * per[part]}
      print(f"  {name} {part}: compile {first - call:.1f} s, call {1e3 * call:.2f} ms",
            file=sys.stderr, flush=True)

    # A scan of T steps: one jitted call per step would time its dispatch (~0.7 ms), not
    # the step (0.03 ms on reacher3_single).
    put("env_step", lambda s: jax.lax.scan(
        lambda s, _: (vtask.step(s, vtask.to_env(jnp.zeros(du))), None), s, None,
        length=T)[0], env_state)
    dyn = jax.jit(lambda k: model.refit(model.init(k), k, b, b))(jax.random.PRNGKey(3))
    put("refit", lambda k: model.refit(model.init(k), k, b, b), jax.random.PRNGKey(3))

    def imagine(ls, key):
      x0, t0 = imagination.sample_starts(b, key, m)
      return imagination.rollout(
          lambda k, x, u, t: model.step(dyn, k, x, u, t), lambda o: learner.policy(ls, o),
          vtask, x0, t0, key, length=cfg.rollout_length, noise_std=0.1,
          box=imagination.data_box(b) if model.bounded else None)

    put("imagine", imagine, ls, jax.random.PRNGKey(4))
    put("linear", lambda d: model.linear(d, b), dyn)
    if cfg.ilqg_mix > 0:
      guide = model_based.ilqg_guide(cfg, vtask, learner)
      mb = model_based._init(cfg, vtask, model, guide, jax.random.PRNGKey(5))
      lin = jax.jit(lambda d: model.linear(d, b))(dyn)
      put("ilqg", lambda mb, ls: guide.plan(mb, lambda: lin, b, ls, hp), mb, ls)
    for part, k in (("updates_I", I), ("updates_Il", Il)):
      put(part, lambda ls, key, k=k: minibatch_updates(learner, ls, buf, key, hp, k,
                                                       cfg.batch_size)[0],
          ls, jax.random.PRNGKey(6))
    total = sum(p["per_env_step_ms"] for p in parts.values())
    out[name] = {"parts": parts, "sum_per_env_step_ms": total,
                 "parts_bound_env_steps_per_s": 1e3 / total,
                 "sum_per_env_step_cpu_ms": sum(p["per_env_step_cpu_ms"]
                                                for p in parts.values()),
                 "compile_sum_s": sum(p["compile_s"] for p in parts.values())}
  return out
