"""Algorithm 2 inside the compiled step: imagination rollouts under the fitted, true and
NN models on a real (small) task compile once, keep their bookkeeping straight, switch
off on schedule, and the true model reproduces real transitions; iLQG-guided episodes
(with the fitted model) mix in at the configured rate."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_pinned, fingerprint

from jaxnaf import envs, imagination, model_based, trainer
from jaxnaf.config import MODELS, HParams, TrainConfig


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
                     model_buffer=500, ilqg_mix=0.5 if model == "fitted" else 0.0)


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
    sim = jax.jit(jax.vmap(lambda x, u: task.model.simulate(x, task.to_env(u))))
    np.testing.assert_allclose(sim(d.x[:64], d.u[:64]), d.x_next[:64], atol=1e-5)
  if model == "fitted":
    dyn = jax.device_get(state.mb.dynamics)
    assert np.all(np.isfinite(dyn.F)) and np.linalg.eigvalsh(dyn.N).min() > 0
  if model == "nn":
    assert np.isfinite(jax.device_get(state.mb.dynamics.loss))


def test_ilqg_episodes_mix_in(run):
  model, c, starts, state, ms = run
  if model != "fitted":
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


# The `run` fixture's final state per model, from the code as it was before Algorithm 2
# became a component of the step: the learner's parameters (sum |w| per leaf), the model
# (fitted: F, f, N; nn: its parameters), the iLQG controller, and the counters.
PINNED = {
    "fitted": [0.07864962518, 1.02862343, 0.01644554175, 0.3419857391, 16.17962426, 50.91160005,
        8.741388717, 107.5806967, 0.09544109553, 1.628127651, 174.2693455, 0.02733726345,
        0.0005790432778, 0.2088653453, 0.01784465043, 5.91834696e-05, 0.3752923855, 0.5575824957,
        0.2399999835, 2.190890163, 1666.66687, 286, 17, 8, 87, 93, 7],
    "nn": [0.07891582698, 0.9923180693, 0.01893047802, 0.2563925444, 16.08526714, 50.59085078,
        8.735675127, 106.9398155, 0.09470927715, 1.483621854, 3.149423495, 20.54743368,
        2.353280611, 36.1105719, 0.4765611812, 10.24955497, 262, 22, 11, 71, 69, 0],
    "true": [0.0768500641, 0.9782416055, 0.01696765795, 0.3402435654, 16.10006513, 50.87390072,
        8.71528404, 107.7777183, 0.09530823678, 1.6556825, 292, 18, 9, 109, 99, 0],
}


def test_results_are_pinned(run):
  model, _, _, state, _ = run
  mb = state.mb
  dyn = {"fitted": mb.dynamics, "true": (), "nn": getattr(mb.dynamics, "params", ())}[model]
  got = fingerprint(state.learner.params) + fingerprint(dyn) + fingerprint(mb.controller) + [
      float(v) for v in (state.learner.updates, state.episodes, mb.refits, mb.imagined,
                         mb.fictional_updates, mb.ilqg_episodes)]
  assert_pinned(got, PINNED.get(model, []), model)


def test_true_model_rollout_reproduces_real_steps():
  """From a real state, imagination under the simulator restarted from x with the same
  actions gives the real next observations and rewards."""
  task = envs.make("reacher")
  spec = task.model
  u = jnp.array([0.7, -0.4])

  def real_and_imagined(key):
    s = task.reset(key)
    x0 = spec.state(s)
    real = []
    for _ in range(3):
      s = task.step(s, task.to_env(u))
      real.append((s.obs, s.reward))
    out, valid = imagination.rollout(
        lambda k, x, a, t: spec.simulate(x, task.to_env(a)),
        lambda obs: jnp.broadcast_to(u, (1, 2)), task, x0[None], jnp.zeros(1, jnp.int32), key,
        length=3, noise_std=0.0)
    return real, out, valid

  real, out, valid = jax.jit(real_and_imagined)(jax.random.PRNGKey(3))
  assert bool(jnp.all(valid))
  np.testing.assert_allclose(out.x_next, jnp.stack([o for o, _ in real]), atol=1e-5)
  np.testing.assert_allclose(out.r, jnp.stack([r for _, r in real]), atol=1e-5)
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
  with pytest.raises(ValueError, match=r"^ilqg_mix: iLQG plans on the fitted"):
    TrainConfig(env="reacher", model="nn", ilqg_mix=0.5).validate()
  with pytest.raises(ValueError, match=r"^ilqg_mix: is a probability"):
    TrainConfig(env="reacher", model="fitted", ilqg_mix=1.5).validate()
  with pytest.raises(ValueError, match=r"^kl_step:"):
    TrainConfig(env="reacher", model="fitted", ilqg_mix=0.5, kl_step=0.0).validate()


def test_episode_scan_equals_the_flat_step_also_vmapped():
  """On a fixed-length task the chunk scans episodes and does the refit, the iLQG step
  and the reset once per episode: the same computation as the flat per-step scan (which
  under vmap would run them, as selects, on every step)."""
  cfg = TrainConfig(env="reacher_single", horizon=10, buffer_capacity=500, batch_size=8,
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
