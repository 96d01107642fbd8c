"""Algorithm 2 inside the compiled step: imagination rollouts under the fitted, true and
NN models on a real (small) task compile once, keep their bookkeeping straight, switch
off on schedule, and the true model reproduces real transitions; iLQG-guided episodes
(with the fitted model) mix in at the configured rate; with K envs, B takes K episodes
per vector episode into the right slots, refits every n / K of them, imagines at the
paper's rate, and draws iLQG episodes per env."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_pinned, fingerprint

from jaxnaf import envs, model_based
from jaxnaf.config import MODELS, HParams, TrainConfig
from jaxnaf.model_based import imagination
from jaxnaf.training import trainer


@pytest.fixture(autouse=True, scope="module")
def _allow_brax_broadcasting():
  with jax.numpy_rank_promotion("allow"):
    yield


T, N_EP, M, L, I, OFF = 20, 2, 8, 3, 1, 5


def config(model):
  return TrainConfig(env="inverted_pendulum", horizon=T, buffer_capacity=1000, batch_size=8,
                     hidden=(16, 16), updates_per_step=I, eval_episodes=1, model=model,
                     rollout_length=L, rollout_every=M, refit_episodes=N_EP,
                     imagination_episodes=OFF, fictional_capacity=400, model_hidden=(16, 16),
                     model_buffer=500, ilqg_mix=0.5 if model in ("fitted", "true") else 0.0)


class Compiled:
  def __init__(self, cfg):
    self.tr = trainer.make(cfg)
    def step(state):
      return self.tr.train_step(state)

    # chex fails the call that traces the step a second time (a recompile). It counts per
    # definition site and name, so each instance's step gets a name of its own.
    step.__name__ = f"train_step_{id(self)}"
    self.step = jax.jit(chex.assert_max_traces(step, n=1))
    self.init = jax.jit(self.tr.init)


@pytest.fixture(scope="module", params=["fitted", "true", "nn"])
def run(request):
  """10 chunks of one episode (T steps) each, the metrics of every chunk."""
  c = Compiled(config(request.param))
  state = c.init(jax.random.PRNGKey(0), HParams())
  starts, ms = [], []
  for _ in range(10):
    starts.append(jax.device_get(state))
    state, m = c.step(state)
    ms.append(jax.device_get(m))
  return request.param, c, starts, state, ms


def test_compiles_once_even_for_new_hparams(run):
  _, c, _, state, _ = run
  # A retrace for the new values would fail this call (chex.assert_max_traces).
  c.step(state._replace(hp=HParams(lr=3e-4, noise_scale=0.1, model_lr=1e-4).as_arrays()))


def test_bookkeeping(run):
  model, c, starts, state, ms = run
  mb = jax.device_get(state.mb)
  episodes = int(state.episodes)
  assert episodes >= 10  # one per chunk at least (the pendulum also terminates early)
  assert int(mb.refits) == episodes // N_EP
  assert bool(mb.ready)
  # B_old holds the last full batch: every episode a prefix of valid steps, none empty.
  w = mb.B_old.w
  assert np.all(np.diff(w, axis=1) <= 0) and np.all(w[:, 0] == 1)
  # Imagination ran, then stopped once OFF episodes were done; fictional updates come
  # in blocks of I * l per env step and stop with it.
  assert int(mb.imagined) > 0 and int(mb.fictional.size) == min(int(mb.imagined), 400)
  assert int(mb.fictional_updates) > 0 and int(mb.fictional_updates) % (I * L) == 0
  for s, m in zip(starts, ms):
    if int(s.episodes) >= OFF:
      assert m["imagined"] == float(s.mb.imagined)
      assert m["fictional_updates"] == float(s.mb.fictional_updates)
  # Every update, real or fictional, is counted once.
  assert int(state.learner.updates) + int(state.learner.nonfinite) == (
      int(mb.fictional_updates) + _real_updates(c, ms))


def _real_updates(c, ms):
  """I updates per env step once R holds `warmup` transitions."""
  steps = int(ms[-1]["env_steps"])
  return I * max(0, steps - c.tr.cfg.warmup + 1)


def test_fictional_transitions_are_consistent(run):
  """Stored imagined transitions: time indices in range, finite, and (true model on this
  task, whose observation is the state) exactly one simulator step apart."""
  model, c, _, state, _ = run
  task = c.tr.task
  f = jax.device_get(state.mb.fictional)
  n = int(f.size)
  d = jax.tree.map(lambda a: np.asarray(a[:n]), f.data)
  assert np.all((d.t >= 0) & (d.t < T))
  assert np.all(np.isfinite(d.x)) and np.all(np.isfinite(d.x_next)) and np.all(d.r == 1.0)
  np.testing.assert_array_equal(d.terminal, (np.abs(d.x_next[:, 1]) > 0.2).astype(np.float32))
  if model == "true":
    np.testing.assert_allclose(simulate_rows(task, d.x[:64], d.u[:64]), d.x_next[:64],
                               atol=1e-5)
  if model == "fitted":
    dyn = jax.device_get(state.mb.dynamics)
    assert np.all(np.isfinite(dyn.F)) and np.linalg.eigvalsh(dyn.N).min() > 0
  if model == "nn":
    assert np.isfinite(jax.device_get(state.mb.dynamics.loss))


def test_ilqg_episodes_mix_in(run):
  """iLQG plans on the fitted F_t, f_t, or (true model) on the simulator linearised at B's
  samples; the nn run has it off."""
  model, c, starts, state, ms = run
  if model == "nn":
    assert "ilqg_episodes" not in ms[-1]
    return
  mb = jax.device_get(state.mb)
  n_ilqg, episodes = int(mb.ilqg_episodes), int(state.episodes)
  assert 0 < n_ilqg < episodes  # p = 0.5 of the episodes after the first refit
  for leaf in mb.controller:
    assert np.all(np.isfinite(leaf))
  assert mb.controller.K.shape == (T, 1, c.tr.task.model.state_size)
  # No iLQG episode before the first controller exists.
  for s in starts:
    if int(s.mb.refits) == 0:
      assert not bool(s.mb.use_ilqg)
  assert ms[-1]["ilqg_iterations"] >= 1


ROWS = 64


@functools.cache
def _simulate_rows(task):
  return jax.jit(jax.vmap(lambda x, u: task.model.simulate(x, task.to_env(u))))


def simulate_rows(task, x, u):
  """The simulator restarted at each row (x [n, dx], u [n, du], n <= ROWS): one program of
  ROWS rows for both tests that need it (rows padded with zeros, dropped after)."""
  n = x.shape[0]
  pad = lambda a: np.concatenate([a, np.zeros((ROWS - n, a.shape[1]), a.dtype)])  # noqa: E731
  return np.asarray(_simulate_rows(task)(pad(np.asarray(x)), pad(np.asarray(u))))[:n]


def test_true_model_linearisation_matches_finite_differences(run):
  """What iLQG plans on with the true model: the simulator's Jacobians at B's samples,
  averaged per t, against central differences of the simulator (float32, eps 1e-3)."""
  model, c, _, state, _ = run
  if model != "true":
    return
  task = c.tr.task
  b = jax.tree.map(lambda a: np.asarray(a)[:2, :3], jax.device_get(state.mb.B_old))
  assert np.all(b.w == 1)  # 3 steps of 2 episodes, none past a termination
  lin = jax.jit(model_based.true_model(c.tr.cfg, task).linear)((), b)
  xu = np.concatenate([b.x, b.u], -1).reshape(-1, b.x.shape[-1] + b.u.shape[-1])  # [6, dxu]
  dx, eps = b.x.shape[-1], 1e-3
  steps = np.eye(xu.shape[-1]) * eps
  pts = np.concatenate([xu[:, None] + steps[None], xu[:, None] - steps[None]], 1)  # [6, 2d, d]
  d = xu.shape[-1]
  flat = pts.reshape(-1, d).astype(np.float32)
  y = simulate_rows(task, flat[:, :dx], flat[:, dx:]).reshape(6, 2 * d, dx).astype(np.float64)
  J = np.swapaxes((y[:, :d] - y[:, d:]) / (2 * eps), 1, 2)  # [6, dx, d]
  J = J.reshape(2, 3, dx, d).mean(0)  # per t, over the 2 episodes
  np.testing.assert_allclose(lin.F, J, atol=2e-3 * max(1.0, np.abs(J).max()))


def test_true_model_differences_are_near_its_jacfwd(run):
  """The true model's Jacobians by central differences (the default) against forward mode
  through the simulator (jacobian="jacfwd", the old path) at B's samples: F, f within
  float32 differencing error of the exact derivative."""
  model, c, _, state, _ = run
  if model != "true":
    return
  task = c.tr.task
  b = jax.tree.map(lambda a: np.asarray(a)[:, :4], jax.device_get(state.mb.B_old))
  lin = {j: jax.jit(model_based.true_model(c.tr.cfg, task, j).linear)((), b)
         for j in ("fd", "jacfwd")}
  scale = max(1.0, float(np.abs(lin["jacfwd"].F).max()))
  np.testing.assert_allclose(lin["fd"].F, lin["jacfwd"].F, atol=1e-3 * scale)
  np.testing.assert_allclose(lin["fd"].f, lin["jacfwd"].f, atol=1e-3 * scale)
  assert float(np.abs(lin["jacfwd"].F).max()) > 0.5  # not vacuous: the Jacobians are there


# The `run` fixture's final state per model, from the code as it was before Algorithm 2
# became a component of the step (true: see its note): the learner's parameters (sum |w|
# per leaf), the model (fitted: F, f, N; nn: its parameters), the iLQG controller, and the
# counters.
PINNED = {
    "fitted": [0.07864962518, 1.02862343, 0.01644554175, 0.3419857391, 16.17962426, 50.91160005,
        8.741388717, 107.5806967, 0.09544109553, 1.628127651, 174.2693455, 0.02733726345,
        0.0005790432778, 0.2088653453, 0.01784465043, 5.91834696e-05, 0.3752923855, 0.5575824957,
        0.2399999835, 2.190890163, 1666.66687, 286, 17, 8, 87, 93, 7],
    "nn": [0.07891582698, 0.9923180693, 0.01893047802, 0.2563925444, 16.08526714, 50.59085078,
        8.735675127, 106.9398155, 0.09470927715, 1.483621854, 3.149423495, 20.54743368,
        2.353280611, 36.1105719, 0.4765611812, 10.24955497, 262, 22, 11, 71, 69, 0],
    # Re-pinned when the true model's run took iLQG (planned on the simulator's Jacobians):
    # the pendulum's reward is constant, so the plan keeps the linearised policy, as the
    # fitted run's does.
    "true": [0.07865029573, 1.028633235, 0.01644418761, 0.3417082371, 16.18079079, 50.93074725,
        8.741403327, 107.5880256, 0.0954400897, 1.628206708, 0.3752923205, 0.5575824957,
        0.2399999835, 2.190890163, 1666.66687, 286, 17, 8, 87, 93, 7],
}


def test_results_are_pinned(run):
  model, _, _, state, _ = run
  mb = state.mb
  dyn = {"fitted": mb.dynamics, "true": (), "nn": getattr(mb.dynamics, "params", ())}[model]
  got = fingerprint(state.learner.params) + fingerprint(dyn) + fingerprint(mb.controller) + [
      float(v) for v in (state.learner.updates, state.episodes, mb.refits, mb.imagined,
                         mb.fictional_updates, mb.ilqg_episodes)]
  # The fitted N_t and its Cholesky factor: the residual covariance of a nearly
  # deterministic pendulum, a difference of near-equal second moments. An AMD EPYC (AVX2)
  # gives them 0.34% and 0.16% away from the Intel machines they were pinned on, with
  # every other value within 1e-3.
  n_learner = len(jax.tree.leaves(state.learner.params))
  loose = {n_learner + 2: 1e-2, n_learner + 3: 1e-2} if model == "fitted" else None
  assert_pinned(got, PINNED.get(model, []), model, loose)


def test_true_model_rollout_reproduces_real_steps():
  """From a real state, imagination under the simulator restarted from x with the same
  actions gives the real next observations and rewards."""
  task = envs.make("reacher")
  spec = task.model
  u = jnp.array([0.7, -0.4])

  def real_and_imagined(key):
    s = task.reset(key)
    x0 = spec.state(s)

    def step(s, _):  # a scan: one MJX step in the program, not three
      s = task.step(s, task.to_env(u))
      return s, (s.obs, s.reward)

    _, real = jax.lax.scan(step, s, None, length=3)
    out, valid = imagination.rollout(
        lambda k, x, a, t: spec.simulate(x, task.to_env(a)),
        lambda obs: jnp.broadcast_to(u, (1, 2)), task, x0[None], jnp.zeros(1, jnp.int32), key,
        length=3, noise_std=0.0)
    return real, out, valid

  real, out, valid = jax.jit(real_and_imagined)(jax.random.PRNGKey(3))
  assert bool(jnp.all(valid))
  np.testing.assert_allclose(out.x_next, real[0], atol=1e-5)
  np.testing.assert_allclose(out.r, real[1], atol=1e-5)
  np.testing.assert_array_equal(out.t, [0, 1, 2])


def test_every_model_kind_has_one_implementation():
  """The config's model kinds and model_based's table agree; "none" is Algorithm 2 off,
  with no state in TrainState."""
  assert set(model_based.MODELS) == set(MODELS) - {"none"}
  tr = trainer.make(config("none"))
  assert jax.eval_shape(tr.init, jax.random.PRNGKey(0), HParams()).mb is None


def test_model_on_a_task_without_a_spec_is_refused():
  with pytest.raises(ValueError, match=r"^model: env 'ant' has no known reward function"):
    TrainConfig(env="ant", model="fitted").validate()
  with pytest.raises(ValueError, match=r"^model: unknown model 'gp'"):
    TrainConfig(env="reacher", model="gp").validate()
  with pytest.raises(ValueError, match=r"^fictional_capacity:"):
    TrainConfig(env="reacher", model="true", fictional_capacity=100).validate()
  with pytest.raises(ValueError, match=r"^ilqg_mix: iLQG plans on a model of the dynamics"):
    TrainConfig(env="reacher", model="none", ilqg_mix=0.5).validate()
  for model in ("fitted", "true", "nn"):  # iLQG plans on any of them
    TrainConfig(env="reacher", model=model, ilqg_mix=0.5).validate()
  with pytest.raises(ValueError, match=r"^ilqg_mix: is a probability"):
    TrainConfig(env="reacher", model="fitted", ilqg_mix=1.5).validate()
  with pytest.raises(ValueError, match=r"^kl_step:"):
    TrainConfig(env="reacher", model="fitted", ilqg_mix=0.5, kl_step=0.0).validate()


def test_episode_scan_equals_the_flat_step_also_vmapped():
  """On a fixed-length task the chunk scans episodes and does the refit, the iLQG step
  and the reset once per episode: the same computation as the flat per-step scan (which
  under vmap would run them, as selects, on every step)."""
  cfg = TrainConfig(env="lqr", horizon=10, buffer_capacity=500, batch_size=8,
                    hidden=(16, 16), updates_per_step=1, eval_episodes=1, model="fitted",
                    rollout_length=2, rollout_every=5, refit_episodes=2, episodes_per_chunk=2,
                    fictional_capacity=100, ilqg_mix=0.5)
  flat, nested = trainer.make(cfg, episode_scan=False), trainer.make(cfg)
  with pytest.raises(ValueError, match="episode_scan: env 'inverted_pendulum' ends"):
    trainer.make(config("none"), episode_scan=True)
  keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
  hp = HParams().as_arrays()
  runs = {}
  for name, tr, batched in (("flat", flat, False), ("nested", nested, False),
                            ("nested_vmap", nested, True)):
    f = jax.vmap(tr.train_step) if batched else tr.train_step
    init = jax.vmap(tr.init, in_axes=(0, None)) if batched else tr.init
    step = jax.jit(f)
    state = jax.jit(init)(keys if batched else keys[0], hp)
    for _ in range(3):  # 6 episodes: 3 refits, iLQG episodes drawn after the first
      state, m = step(state)
    runs[name] = jax.tree.map(lambda a: a[0], state) if batched else state
  a, b, c = runs["flat"], runs["nested"], runs["nested_vmap"]
  assert int(b.mb.refits) == 3 and int(b.episodes) == 6 and int(b.t) == 0
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
  # Batched matmuls round apart, and the per-t dynamics fit (few samples) amplifies that:
  # the vmapped member is compared on its parameters, loosely, and on every counter.
  for y, z in zip(jax.tree.leaves(b.learner.params), jax.tree.leaves(c.learner.params)):
    np.testing.assert_allclose(y, z, rtol=1e-2, atol=2e-3)
  for f in ("refits", "imagined", "fictional_updates", "ilqg_episodes"):
    assert int(getattr(c.mb, f)) == int(getattr(b.mb, f)), f
  assert int(c.learner.updates) == int(b.learner.updates) > 0
  for s in (b, c):
    assert int(s.mb.ilqg_episodes) == int(a.mb.ilqg_episodes)
    np.testing.assert_array_equal(s.env_state.obs, a.env_state.obs)


# --- Algorithm 2 with K envs side by side -------------------------------------------------

TK, K, NK, MK, LK = 10, 4, 8, 3, 2  # T, envs, n (a multiple of K), m (< K: 1 or 2 rounds), l


def config_k():
  """K = 4 envs on a fixed-length task: B takes 4 episodes per vector episode, a refit every
  n / K = 2 of them (= 2 chunks); m = 3 < K, so a vector step runs 1 or 2 rounds."""
  return TrainConfig(env="lqr", horizon=TK, buffer_capacity=500, batch_size=8,
                     hidden=(16, 16), updates_per_step=I, eval_episodes=1, model="fitted",
                     rollout_length=LK, rollout_every=MK, refit_episodes=NK, num_envs=K,
                     fictional_capacity=400, ilqg_mix=0.5)


@pytest.fixture(scope="module")
def run_k():
  """4 chunks of one vector episode (T vector steps, K episodes) each: 2 refits."""
  c = Compiled(config_k())
  state = c.init(jax.random.PRNGKey(0), HParams())
  starts = []
  for _ in range(4):
    starts.append(jax.device_get(state))
    state, _ = c.step(state)
  return c, starts, jax.device_get(state)


def test_k_envs_compile_once_and_count(run_k):
  c, starts, state = run_k
  c.step(state._replace(hp=HParams(lr=3e-4, noise_scale=0.1).as_arrays()))  # no retrace
  assert int(state.env_steps) == 4 * TK * K and int(state.episodes) == 4 * K
  assert int(state.mb.refits) == int(state.episodes) // NK == 2
  assert [int(s.mb.refits) for s in starts] == [0, 0, 1, 1]
  assert int(state.learner.nonfinite) == 0


def test_k_envs_fill_their_episode_slots(run_k):
  """Vector step i stores env j's transition as R's slot i K + j and as step t of B's
  episode slot (episodes + j) % n: chunk 1 fills slots 0..3 of B, chunk 2 slots 4..7,
  after which B is full, refits and becomes B_old."""
  c, starts, state = run_k
  s1 = starts[1]  # after the first vector episode: B half full, no refit yet
  np.testing.assert_array_equal(s1.mb.B.w, np.repeat([[1.0], [0.0]], K, 0) * np.ones(TK))
  u = s1.replay.data.u[:TK * K].reshape(TK, K, -1).transpose(1, 0, 2)  # [K, T, du]
  np.testing.assert_array_equal(s1.mb.B.u[:K], u)
  s2 = starts[2]  # after the second: refitted, B_old = both vector episodes, B empty
  assert np.all(s2.mb.B_old.w == 1.0) and np.all(s2.mb.B.w == 0.0)
  u2 = s2.replay.data.u[TK * K:2 * TK * K].reshape(TK, K, -1).transpose(1, 0, 2)
  np.testing.assert_array_equal(s2.mb.B_old.u[K:], u2)
  np.testing.assert_array_equal(s2.mb.B_old.u[:K], u)
  # Consecutive steps of one slot are one env's trajectory: x' at t is x at t + 1.
  np.testing.assert_allclose(s2.mb.B_old.x[:, 1:], s2.mb.B_old.x_next[:, :-1], atol=1e-6)


def test_k_envs_imagine_at_the_paper_rate(run_k):
  """Imagination starts once B_old exists (the second refit's chunks), one round of m
  rollouts per m env steps, and the I * l fictional updates run per vector step."""
  c, starts, state = run_k
  mb = state.mb
  assert int(starts[2].mb.imagined) == 0
  rounds = sum(int(model_based.imagination_rounds(e, K, MK))
               for e in range(2 * TK * K, 4 * TK * K, K))
  assert rounds == 27  # the multiples of 3 in [80, 160): 81, 84, .., 159
  # Branches stop at the horizon or where they leave B_old's box: at most m * l per round,
  # and more than one round per vector step would give at most (2 T vector steps).
  assert 2 * TK * MK * LK < int(mb.imagined) <= rounds * MK * LK
  assert int(mb.fictional.size) == int(mb.imagined)
  # Once R_f holds a batch (from the second imagining vector step on: the first runs one
  # round, <= m * l = 6 < 8 transitions), every vector step: I * l updates.
  assert int(mb.fictional_updates) == (2 * TK - 1) * I * LK


def test_k_envs_draw_ilqg_episodes_independently(run_k):
  """use_ilqg is per env ([K]); each chunk is one vector episode, so the envs' draws at its
  start are its iLQG episodes, and ilqg_episodes counts them over all envs."""
  c, starts, state = run_k
  assert state.mb.use_ilqg.shape == (K,) and state.mb.controller.K.shape[0] == TK
  kinds = np.stack([s.mb.use_ilqg for s in starts])  # [chunks, K]
  assert not kinds[:2].any()  # no controller before the first refit
  assert int(state.mb.ilqg_episodes) == int(kinds.sum()) > 0
  assert 0 < kinds[2:].sum() < 2 * K  # ilqg_mix = 0.5, drawn per env


def test_k_envs_imagination_rounds():
  """Multiples of m in [e, e + k): at k = 1 the paper's every m env steps."""
  rounds = lambda e, k, m: int(model_based.imagination_rounds(jnp.int32(e), k, m))  # noqa: E731
  assert [rounds(e, 1, 3) for e in range(7)] == [1, 0, 0, 1, 0, 0, 1]
  assert [rounds(e, 4, 3) for e in range(0, 24, 4)] == [2, 1, 1, 2, 1, 1]
  assert [rounds(e, 8, 2) for e in range(0, 24, 8)] == [4, 4, 4]
  assert sum(rounds(e, 4, 64) for e in range(0, 640, 4)) == 10


def test_k_envs_buffers_take_k_transitions_as_k_single_adds():
  """B's and the nn model's batched adds equal K single adds (the K = 1 functions)."""
  from jaxnaf.model_based import nn_dynamics
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  x, u, x_next = (jax.random.normal(k, (3, d)) for k, d in zip(keys, (4, 2, 4)))
  slots, t = jnp.array([5, 6, 7]), jnp.array([2, 2, 2])
  b = imagination.buffer_init(8, 5, 4, 2)
  one = b
  for j in range(3):
    one = imagination.buffer_add(one, slots[j], t[j], x[j], u[j], x_next[j])
  for a, c in zip(imagination.buffer_add_batch(b, slots, t, x, u, x_next), one):
    np.testing.assert_array_equal(a, c)
  d = nn_dynamics.init(jax.random.PRNGKey(1), 4, 2, (8,), 10)
  one = d
  for j in range(3):
    one = nn_dynamics.observe(one, x[j], u[j], x_next[j])
  for a, c in zip(jax.tree.leaves(nn_dynamics.observe_batch(d, x, u, x_next)),
                  jax.tree.leaves(one)):
    np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-7)  # scanned vs eager Welford


def test_k_envs_vmapped_member_matches_the_run_alone(run_k):
  """A sweep of two members with K envs each: member 0 (the fixture's seed and hparams)
  equals the fixture's run after 2 chunks (a refit, counters exact, parameters to
  batched-matmul rounding)."""
  c, starts, _ = run_k
  keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
  hps = jax.tree.map(lambda *v: jnp.asarray(v), HParams(), HParams(lr=1e-2))
  state = jax.jit(jax.vmap(c.tr.init))(keys, hps)
  step = jax.jit(jax.vmap(c.tr.train_step))
  for _ in range(2):
    state, _ = step(state)
  got, alone = jax.tree.map(lambda a: a[0], jax.device_get(state)), starts[2]
  for f in ("refits", "ilqg_episodes"):
    assert int(getattr(got.mb, f)) == int(getattr(alone.mb, f)), f
  np.testing.assert_array_equal(got.mb.use_ilqg, alone.mb.use_ilqg)
  assert int(got.learner.updates) == int(alone.learner.updates) > 0
  for a, b in zip(jax.tree.leaves(got.learner.params), jax.tree.leaves(alone.learner.params)):
    np.testing.assert_allclose(a, b, rtol=1e-2, atol=2e-3)
  np.testing.assert_allclose(got.mb.B_old.x, alone.mb.B_old.x, rtol=1e-3, atol=1e-4)
