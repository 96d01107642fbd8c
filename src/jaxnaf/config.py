"""Static training configuration and traced hyperparameters.

`TrainConfig` fixes the shape of the compiled program (environment, horizon, buffer and
network sizes, algorithm, exploration kind): it is a frozen, hashable dataclass, so it can
be closed over by `jax.jit`. `HParams` holds the scalars a sweep varies (learning rates,
tau, gamma, noise); they are traced leaves, so one compiled program serves every member of
a `vmap`ped sweep.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, NamedTuple

from jaxnaf import variants

if TYPE_CHECKING:  # jax itself is imported where it is used: the commands parse first
  import jax

ALGOS = variants.ALGO_NAMES  # the learners' registry (variants.LEARNERS), live
EXPLORATIONS = ("gaussian", "ou", "pinv", "boltzmann")
BACKENDS = ("mjx", "generalized", "positional", "spring")
MODELS = variants.MODEL_NAMES  # "none" and the model kinds (variants.MODELS), live
PRIORS = ("pooled", "gmm")
PRECISIONS = ("f32", "bf16")
ADAM_MOMENTS = ("f32", "bf16")
UPDATE_GATES = ("cond", "mask")
# A run's test episodes draw from PRNGKey(seed + EVAL_KEY_OFFSET), a stream its training
# never touches. Seeds are int32 (x64 off): a larger one would alias a smaller seed's run.
EVAL_KEY_OFFSET = 1_000_003
SEED_MAX = 2**31 - 1 - EVAL_KEY_OFFSET
INDEX_MAX = 2**31 - 1  # replay and buffer positions are int32


def seed_error(seed) -> str | None:
  """Why `seed` is not a usable seed, or None: every command accepts [0, SEED_MAX]."""
  if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
    return f"must be an integer in [0, {SEED_MAX}] (2^31 - 1 - {EVAL_KEY_OFFSET}), got {seed}"
  return None


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Everything that fixes shapes or program structure (static under jit)."""

  env: str = "ant"
  backend: str = "mjx"
  horizon: int = 0  # T; 0 = the task's default
  # Training length: `episodes` real episodes (0 = the task's default) or, when given,
  # `env_steps` env steps (counted over all K envs); see `n_chunks`.
  episodes: int = 0
  env_steps: int = 0
  episodes_per_chunk: int = 1  # one compiled train_step runs this many * T vector steps
  num_envs: int = 1  # K environments stepped in parallel (vmapped); 1 = the paper
  buffer_capacity: int = 1_000_000  # replay R (DDPG's 1e6)
  batch_size: int = 64
  updates_per_step: int = 5  # I, for NAF and DDPG alike
  min_replay: int = 0  # no updates until R holds this many transitions; 0 = batch_size
  hidden: tuple[int, ...] = (200, 200)
  batch_norm: bool = False
  shared_trunk: bool = False  # NAF: one trunk for V, mu, L instead of three nets
  obs_norm: bool = False  # running observation normalisation (obs_norm.py; not the paper)
  twin_q: bool = False  # two Q nets (DDPG: critics) on the min of their targets (not the paper)
  algo: str = "naf"
  exploration: str = "ou"
  noise_spread: float = 0.0  # K envs' noise scales spread (trainer.noise_scales; not the paper)
  pinv_start_step: int = 0  # locally invariant noise only after this many env steps
  # Soft (maximum-entropy) NAF, not in the paper: targets r + gamma V_soft(x'), V_soft the
  # soft value of the quadratic Q at temperature alpha (naf.soft_value); 0 = the paper's NAF.
  alpha: float = 0.0
  l_diag_bound: float = 5.0  # |pre-activation| of L's diagonal before exp (overflow guard)
  # The Q nets' (DDPG: actor's and critic's) hidden-layer matmul inputs: f32, or bf16 with
  # f32 accumulation (networks.dense); parameters, Adam, targets, heads, loss stay f32.
  precision: str = "f32"
  # Storage of the Q nets' (DDPG: actor's and critic's) Adam moments m, v: f32, or bf16
  # written with stochastic rounding (algos.learner.guarded_adam); the step is computed in f32.
  adam_moments: str = "f32"
  # The L2 penalty's gradient 2 weight_decay theta added inside Adam's pass instead of by
  # autodiff (algos.learner.decay_grads): the gradient is not materialised once more per update.
  decay_in_adam: bool = False
  # How a step's I updates wait for R to hold `warmup` transitions: a lax.cond (skipped
  # unrun), or computed and masked inside Adam's pass (algos.learner.gate). Under a sweep's
  # vmap the cond is a select over the whole learner state each step; the mask is not.
  update_gate: str = "cond"
  # Model-based acceleration (Algorithm 2): imagination rollouts under a model.
  model: str = "none"  # none | fitted (time-varying linear) | true (simulator) | nn
  rollout_length: int = 10  # l: steps per imagination rollout
  rollout_every: int = 0  # m: every m env steps, m rollouts from B_old; 0 = batch_size
  # n: episodes per B; refit and B_old <- B when B is full. With num_envs K > 1, B fills
  # with K episodes at a time (env j's into slot (episodes + j) % n), so n must be a
  # multiple of K: a refit then follows exactly every n / K vector episodes.
  refit_episodes: int = 5
  imagination_episodes: int = 0  # switch imagination off after this many episodes; 0 = never
  fictional_capacity: int = 100_000  # R_f capacity (transitions)
  prior_strength: float = 1.0  # weight of the NIW prior, in samples
  prior: str = "pooled"  # pooled (one global linear model) | gmm (GPS's mixture, gmm.py)
  prior_clusters: int = 0  # gmm: K clusters; 0 = GPS's rule from the samples B, B_old hold
  model_hidden: tuple[int, ...] = (200, 200)  # nn model's widths
  model_buffer: int = 100_000  # nn model: real state transitions it trains on
  imagine: bool = True  # imagination rollouts; off: the fitted model serves iLQG only
  # iLQG-guided exploration (needs a model): after each refit one KL-constrained iLQG
  # step; an episode acts with that controller with probability ilqg_mix (= 1 - p).
  ilqg_mix: float = 0.0
  kl_step: float = 0.2  # the trust region: sum_t KL(new || old) = kl_step * T
  eval_every: int = 5  # episodes between test episodes with the deterministic mu(x)
  eval_episodes: int = 5
  seed: int = 0

  def validate(self) -> TrainConfig:
    """Raises ValueError naming the first impossible field; returns self."""
    from jaxnaf import envs  # local: envs imports brax, config must stay light

    def bad(field, why):
      raise ValueError(f"{field}: {why}")

    envs.check(self.env, self.backend, self.horizon)  # "env: ..." unless it is a task
    if self.backend not in BACKENDS:
      bad("backend", f"unknown backend {self.backend!r}; valid: {', '.join(BACKENDS)}")
    if self.algo not in ALGOS:
      bad("algo", f"unknown algorithm {self.algo!r}; valid: {', '.join(ALGOS)}")
    if self.precision not in PRECISIONS:
      bad("precision", f"unknown precision {self.precision!r}; valid: {', '.join(PRECISIONS)}")
    if self.adam_moments not in ADAM_MOMENTS:
      bad("adam_moments", f"unknown dtype {self.adam_moments!r}; valid: "
          f"{', '.join(ADAM_MOMENTS)}")
    if self.update_gate not in UPDATE_GATES:
      bad("update_gate", f"unknown gate {self.update_gate!r}; valid: "
          f"{', '.join(UPDATE_GATES)}")
    if self.exploration not in EXPLORATIONS:
      bad("exploration",
          f"unknown exploration {self.exploration!r}; valid: {', '.join(EXPLORATIONS)}")
    if self.exploration == "pinv" and self.algo != "naf":
      bad("exploration", "'pinv' draws noise from NAF's P(x)^-1; it needs --algo naf")
    if not (math.isfinite(self.alpha) and self.alpha >= 0):
      bad("alpha", f"the soft-NAF temperature must be >= 0 (0 = off), got {self.alpha}")
    if self.alpha > 0 and self.algo != "naf":
      bad("alpha", "soft values need NAF's quadratic Q: --alpha needs --algo naf")
    if self.exploration == "boltzmann":
      if self.algo != "naf" or self.alpha <= 0:
        bad("exploration", "'boltzmann' acts with NAF's soft policy N(mu, alpha P(x)^-1): it "
            "needs --algo naf and --alpha > 0")
      if self.noise_spread > 0:
        bad("exploration", "'boltzmann' draws at the temperature alpha, not at a noise scale: "
            "--noise-spread does not apply")
      if self.model != "none":
        bad("exploration", "'boltzmann' is not available with imagination rollouts (--model)")
    if not (0.0 <= self.noise_spread <= 1.0):
      bad("noise_spread", f"is a fraction of noise_scale, in [0, 1]; got {self.noise_spread}")
    if self.noise_spread > 0 and self.num_envs < 2:
      bad("noise_spread", "spreads the noise scale over K envs: needs --num-envs >= 2")
    if self.episodes and self.env_steps:
      bad("env_steps", "gives the training length in env steps; --episodes gives it in "
          "episodes: give one of them")
    for f in ("horizon", "episodes", "env_steps", "min_replay", "pinv_start_step"):
      if getattr(self, f) < 0:
        bad(f, f"must be >= 0, got {getattr(self, f)}")
    for f in ("episodes_per_chunk", "num_envs", "buffer_capacity", "batch_size",
              "updates_per_step", "eval_every", "eval_episodes"):
      if getattr(self, f) < 1:
        bad(f, f"must be >= 1, got {getattr(self, f)}")
    for f in ("buffer_capacity", "fictional_capacity", "model_buffer", "batch_size"):
      if getattr(self, f) > INDEX_MAX:
        bad(f, f"at most {INDEX_MAX} (positions are int32), got {getattr(self, f)}")
    if self.horizon > INDEX_MAX:
      bad("horizon", f"at most {INDEX_MAX} steps (the step counters are int32), got "
          f"{self.horizon}")
    from jaxnaf.envs import catalog

    T = self.horizon or catalog.CATALOG.get(self.env, (0, 0, 0))[2]
    episodes = self.episodes or catalog.default_episodes(self.env)
    chunks = -(-episodes // self.chunk_episodes)  # the run trains whole chunks
    if T and chunks * self.chunk_episodes * T > INDEX_MAX:
      most = INDEX_MAX // T // self.chunk_episodes * self.chunk_episodes
      bad("episodes", f"{episodes} episodes of T={T} steps are "
          f"{chunks * self.chunk_episodes * T} env steps, more than the int32 step counter "
          f"holds ({INDEX_MAX}); at most {most} episodes at this horizon")
    if (why := seed_error(self.seed)) is not None:
      bad("seed", why)
    if not self.hidden or any(h < 1 for h in self.hidden):
      bad("hidden", f"needs one or more positive layer widths, got {self.hidden}")
    if self.algo == "ddpg" and len(self.hidden) < 2:
      bad("hidden", "DDPG's critic takes the action at its second layer: needs >= 2 layers")
    if self.batch_size > self.buffer_capacity:
      bad("batch_size", f"{self.batch_size} is larger than buffer_capacity "
          f"{self.buffer_capacity}: no batch could ever be sampled")
    if self.num_envs > self.buffer_capacity:
      bad("num_envs", f"{self.num_envs} transitions per vector step exceed buffer_capacity "
          f"{self.buffer_capacity}")
    if self.min_replay > self.buffer_capacity:
      bad("min_replay", f"{self.min_replay} exceeds buffer_capacity {self.buffer_capacity}")
    if self.min_replay and self.min_replay < self.batch_size:
      bad("min_replay", f"{self.min_replay} is below batch_size {self.batch_size}")
    if not (0 < self.l_diag_bound <= 40) or not math.isfinite(self.l_diag_bound):
      bad("l_diag_bound", f"must be in (0, 40] so exp() stays finite, got {self.l_diag_bound}")
    self._validate_model(bad)
    if not (0.0 <= self.ilqg_mix <= 1.0):
      bad("ilqg_mix", f"is a probability, in [0, 1]; got {self.ilqg_mix}")
    if self.ilqg_mix > 0 and self.model == "none":
      bad("ilqg_mix", "iLQG plans on a model of the dynamics: needs --model fitted, true "
          "or nn")
    if not (self.kl_step > 0 and math.isfinite(self.kl_step)):
      bad("kl_step", f"must be finite and > 0, got {self.kl_step}")
    if self.shared_trunk and self.algo != "naf":
      bad("shared_trunk", "applies to NAF's V, mu and L heads only")
    return self

  def _validate_model(self, bad) -> None:
    """validate's model-based fields (Algorithm 2): `bad(field, why)` raises."""
    from jaxnaf import envs

    if self.model not in MODELS:
      bad("model", f"unknown model {self.model!r}; valid: {', '.join(MODELS)}")
    if self.model != "none" and not envs.has_model(self.env, self.backend, self.horizon):
      bad("model", f"env {self.env!r} has no known reward function and state vector for "
          f"model-based training (a ModelSpec); supported: {', '.join(envs.model_names())}")
    for f in ("rollout_length", "refit_episodes", "fictional_capacity", "model_buffer"):
      if getattr(self, f) < 1:
        bad(f, f"must be >= 1, got {getattr(self, f)}")
    for f in ("rollout_every", "imagination_episodes"):
      if getattr(self, f) < 0:
        bad(f, f"must be >= 0, got {getattr(self, f)}")
    if self.model != "none" and self.num_envs > 1:
      # K envs fill B with K whole episodes side by side: all must last T steps.
      if envs.terminates(self.env, self.backend, self.horizon):
        bad("num_envs", f"Algorithm 2 with {self.num_envs} envs needs fixed-length "
            f"episodes, and env {self.env!r} ends episodes early; use --num-envs 1")
      if self.refit_episodes % self.num_envs:
        bad("refit_episodes", f"{self.refit_episodes} is not a multiple of num_envs "
            f"{self.num_envs}: B fills with K episodes at a time")
      if self.model == "nn" and self.num_envs > self.model_buffer:
        bad("model_buffer", f"{self.model_buffer} is below num_envs {self.num_envs}, "
            "the transitions the nn model stores per vector step")
    if self.model != "none":
      if self.rollout_length * self.rollouts > self.fictional_capacity:
        bad("fictional_capacity", f"{self.fictional_capacity} cannot hold one batch of "
            f"{self.rollouts} rollouts of {self.rollout_length} steps")
      if self.batch_size > self.fictional_capacity:
        bad("fictional_capacity", f"{self.fictional_capacity} is below batch_size")
      if not (self.prior_strength >= 0 and math.isfinite(self.prior_strength)):
        bad("prior_strength", f"must be finite and >= 0, got {self.prior_strength}")
      if self.prior not in PRIORS:
        bad("prior", f"unknown prior {self.prior!r}; valid: {', '.join(PRIORS)}")
      if self.prior_clusters < 0:
        bad("prior_clusters", f"must be >= 0 (0 = GPS's rule), got {self.prior_clusters}")
      if not self.model_hidden or any(h < 1 for h in self.model_hidden):
        bad("model_hidden", f"needs positive layer widths, got {self.model_hidden}")

  @property
  def dot_dtype(self):
    """The nets' matmul input dtype: None (f32 throughout) or jnp.bfloat16."""
    import jax.numpy as jnp

    return jnp.bfloat16 if self.precision == "bf16" else None

  @property
  def moments_dtype(self):
    """The Adam moments' storage dtype: jnp.float32 or jnp.bfloat16."""
    import jax.numpy as jnp

    return jnp.bfloat16 if self.adam_moments == "bf16" else jnp.float32

  @property
  def chunk_episodes(self) -> int:
    """Episodes of T steps one train_step runs: episodes_per_chunk per env, K envs."""
    return self.episodes_per_chunk * self.num_envs

  def n_chunks(self, horizon: int) -> int:
    """The run's length in chunks (`chunk_episodes` episodes of T = `horizon` steps, i.e.
    chunk_episodes * T env steps each): --env-steps N: ceil(N / (chunk_episodes * T));
    --episodes N: ceil(N / chunk_episodes), which is exact where every episode lasts T
    steps and an upper bound where episodes end early (a chunk then holds at least
    chunk_episodes of them: `episode_target` ends the run sooner)."""
    if self.env_steps:
      return -(-self.env_steps // (self.chunk_episodes * horizon))
    return -(-self.episode_target() // self.chunk_episodes)

  def horizon_t(self) -> int:
    """T: --horizon, or the task's default (a user's task is built to read it)."""
    from jaxnaf import envs
    from jaxnaf.envs import catalog

    if self.horizon or self.env in catalog.CATALOG:
      return self.horizon or catalog.CATALOG[self.env][2]
    return envs.make(self.env, self.backend, self.horizon).horizon

  def episode_target(self) -> int:
    """Episodes to train (`episodes`, or the task's default); 0 with --env-steps."""
    if self.env_steps:
      return 0
    from jaxnaf.envs import catalog

    return self.episodes or catalog.default_episodes(self.env)

  @property
  def rollouts(self) -> int:
    """m: rollouts per imagination round, one round every m env steps (Algorithm 2); with
    K envs (K env steps per vector step) one round per multiple of m a vector step
    crosses, so imagined:real transitions stay l:1 as at K = 1."""
    return self.rollout_every or self.batch_size

  @property
  def warmup(self) -> int:
    """Transitions in R before the first update."""
    return self.min_replay or self.batch_size


class HParams(NamedTuple):
  """Traced hyperparameters (scalars; a sweep stacks them along a leading axis)."""

  lr: jax.Array = 1e-3  # Adam, NAF's Q (DDPG's critic)
  actor_lr: jax.Array = 1e-4  # Adam, DDPG's actor (unused by NAF)
  tau: jax.Array = 1e-3  # soft target update
  gamma: jax.Array = 0.99
  noise_scale: jax.Array = 0.3  # u = mu(x) + noise_scale * n_t
  ou_theta: jax.Array = 0.15  # DDPG's OU process
  ou_sigma: jax.Array = 0.2
  pinv_temperature: jax.Array = 0.0  # c in N(0, c P^-1); 0 = rescale adaptively
  weight_decay: jax.Array = 0.0  # L2 on critic weights (DDPG used 1e-2)
  mu_reg: jax.Array = 1e-3  # penalty on mu's pre-tanh activation (see naf.py)
  model_lr: jax.Array = 1e-3  # Adam, the nn dynamics model

  def validate(self) -> HParams:
    """Raises ValueError naming the first impossible hyperparameter; returns self."""
    import jax.numpy as jnp
    import numpy as np

    rules = {
        "lr": (lambda v: v > 0, "must be > 0"),
        "actor_lr": (lambda v: v > 0, "must be > 0"),
        "tau": (lambda v: (0 < v) & (v <= 1), "must be in (0, 1]"),
        "gamma": (lambda v: (0 <= v) & (v < 1), "must be in [0, 1)"),
        "noise_scale": (lambda v: v >= 0, "must be >= 0"),
        "ou_theta": (lambda v: v > 0, "must be > 0"),
        "ou_sigma": (lambda v: v >= 0, "must be >= 0"),
        "pinv_temperature": (lambda v: v >= 0, "must be >= 0 (0 = adaptive)"),
        "weight_decay": (lambda v: v >= 0, "must be >= 0"),
        "mu_reg": (lambda v: v >= 0, "must be >= 0"),
        "model_lr": (lambda v: v > 0, "must be > 0"),
    }
    big = float(np.finfo(np.float32).max)
    for name, (ok, why) in rules.items():
      # A value beyond float32's range would become inf (and numpy would warn) in the
      # cast below and in the program: said as such, first.
      raw = np.asarray(getattr(self, name), np.float64)
      if np.isfinite(raw).all() and (np.abs(raw) > big).any():
        raise ValueError(f"{name}: {raw[np.abs(raw) > big].flat[0]:g} is beyond float32's "
                         f"range (at most {big:.4g}), the precision hyperparameters train in")
      v = jnp.asarray(getattr(self, name))
      if not bool(jnp.all(jnp.isfinite(v))) or not bool(jnp.all(ok(v))):
        raise ValueError(f"{name}: {why}, got {v.tolist()}")
    return self

  def as_arrays(self, dtype=None) -> HParams:
    """Every field as an array of `dtype` (float32 when None)."""
    import jax.numpy as jnp

    return HParams(*(jnp.asarray(v, dtype or jnp.float32) for v in self))
