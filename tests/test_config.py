"""TrainConfig.validate and HParams.validate: defaults pass, each bad field names itself."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxnaf import envs
from jaxnaf.config import ALGOS, BACKENDS, EXPLORATIONS, PRECISIONS, HParams, TrainConfig


def test_defaults_validate():
  cfg = TrainConfig()
  assert cfg.validate() is cfg
  hp = HParams()
  assert hp.validate() is hp


@pytest.mark.parametrize("kw", [
    dict(algo="ddpg"),
    dict(algo="ddpg", exploration="gaussian", hidden=(8, 8, 8)),
    dict(exploration="pinv", pinv_start_step=50_000),
    dict(shared_trunk=True, batch_norm=True),
    dict(twin_q=True, shared_trunk=True, exploration="pinv"),
    dict(twin_q=True, algo="ddpg", batch_norm=True),
    dict(l_diag_bound=40.0),  # the closed end of (0, 40]
    dict(num_envs=8, noise_spread=1.0),
    dict(alpha=0.1),  # soft targets, OU behaviour
    dict(alpha=0.05, exploration="boltzmann", twin_q=True, num_envs=4),
    dict(l_diag_bound=1e-3),
    dict(batch_size=64, buffer_capacity=64),
    dict(min_replay=64, batch_size=64, buffer_capacity=64),
    dict(hidden=(1,)),
    dict(env="swimmer", backend="generalized"),
    dict(env="reacher_single", model="fitted", num_envs=4, refit_episodes=8, ilqg_mix=0.5),
    dict(env="cartpole_swingup", model="nn", num_envs=5),  # n = 5, a multiple of K = 5
    dict(env="inverted_pendulum", model="true", num_envs=1),  # K = 1 may terminate
] + [dict(backend=b) for b in BACKENDS] + [dict(env=e) for e in envs.names()])
def test_valid_configs(kw):
  cfg = TrainConfig(**kw)
  assert cfg.validate() is cfg


# (overrides, the field the error must name first)
INVALID = [
    (dict(env="nope"), "env"),
    (dict(backend="cuda"), "backend"),
    (dict(algo="sac"), "algo"),
    (dict(exploration="epsilon"), "exploration"),
    (dict(exploration="pinv", algo="ddpg"), "exploration"),
    (dict(alpha=-0.1), "alpha"),
    (dict(alpha=float("nan")), "alpha"),
    (dict(alpha=0.1, algo="ddpg"), "alpha"),
    (dict(exploration="boltzmann"), "exploration"),  # alpha 0: no temperature
    (dict(exploration="boltzmann", alpha=0.1, num_envs=4, noise_spread=0.5), "exploration"),
    (dict(exploration="boltzmann", alpha=0.1, env="reacher_single", model="fitted"),
     "exploration"),
    (dict(horizon=-1), "horizon"),
    (dict(episodes=-1), "episodes"),
    (dict(min_replay=-1), "min_replay"),
    (dict(pinv_start_step=-5), "pinv_start_step"),
    (dict(episodes_per_chunk=0), "episodes_per_chunk"),
    (dict(buffer_capacity=0), "buffer_capacity"),
    (dict(batch_size=0), "batch_size"),
    (dict(updates_per_step=0), "updates_per_step"),
    (dict(eval_every=0), "eval_every"),
    (dict(eval_episodes=0), "eval_episodes"),
    (dict(hidden=()), "hidden"),
    (dict(hidden=(32, 0)), "hidden"),
    (dict(algo="ddpg", hidden=(64,)), "hidden"),
    (dict(batch_size=128, buffer_capacity=64), "batch_size"),
    (dict(min_replay=128, batch_size=32, buffer_capacity=64), "min_replay"),
    (dict(min_replay=16, batch_size=32), "min_replay"),
    (dict(l_diag_bound=0.0), "l_diag_bound"),
    (dict(l_diag_bound=-1.0), "l_diag_bound"),
    (dict(l_diag_bound=100.0), "l_diag_bound"),
    (dict(l_diag_bound=math.nan), "l_diag_bound"),
    (dict(l_diag_bound=math.inf), "l_diag_bound"),
    (dict(shared_trunk=True, algo="ddpg"), "shared_trunk"),
    (dict(noise_spread=-0.1, num_envs=4), "noise_spread"),
    (dict(noise_spread=1.5, num_envs=4), "noise_spread"),
    (dict(noise_spread=math.nan, num_envs=4), "noise_spread"),
    (dict(noise_spread=0.5), "noise_spread"),  # one env: nothing to spread over
    # Algorithm 2 with K envs: B fills with K whole episodes at a time.
    (dict(env="reacher_single", model="fitted", num_envs=2), "refit_episodes"),
    (dict(env="reacher_single", model="nn", num_envs=4, refit_episodes=6), "refit_episodes"),
    (dict(env="inverted_pendulum", model="true", num_envs=2, refit_episodes=4), "num_envs"),
    (dict(env="reacher_single", model="nn", num_envs=4, refit_episodes=4, model_buffer=2),
     "model_buffer"),
]


@pytest.mark.parametrize("kw,field", INVALID,
                         ids=[f"{f}-{'-'.join(map(str, kw.values()))}" for kw, f in INVALID])
def test_invalid_config_names_its_field(kw, field):
  cfg = TrainConfig(**kw)
  with pytest.raises(ValueError) as info:
    cfg.validate()
  msg = str(info.value)
  assert msg.startswith(f"{field}: "), msg


def test_unknown_env_lists_valid_names():
  with pytest.raises(ValueError) as info:
    TrainConfig(env="nope").validate()
  msg = str(info.value)
  assert "'nope'" in msg
  assert envs.names() and all(name in msg for name in envs.names())


@pytest.mark.parametrize("field,choices,bad", [
    ("backend", BACKENDS, "cuda"), ("algo", ALGOS, "sac"),
    ("exploration", EXPLORATIONS, "epsilon"), ("precision", PRECISIONS, "fp16")])
def test_unknown_choice_lists_valid_choices(field, choices, bad):
  with pytest.raises(ValueError) as info:
    TrainConfig(**{field: bad}).validate()
  msg = str(info.value)
  assert msg.startswith(f"{field}: ") and all(c in msg for c in choices)


def test_train_config_is_frozen_and_hashable():
  cfg = TrainConfig(hidden=(32, 32))
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.batch_size = 3  # type: ignore[misc]
  assert hash(cfg) == hash(TrainConfig(hidden=(32, 32)))
  assert cfg == TrainConfig(hidden=(32, 32)) and cfg != TrainConfig(hidden=(32, 16))


@pytest.mark.parametrize("kw,warmup", [(dict(), 64), (dict(min_replay=100), 100),
                                       (dict(batch_size=8), 8)])
def test_warmup(kw, warmup):
  assert TrainConfig(**kw).warmup == warmup


# --- HParams ----------------------------------------------------------------------------

H_INVALID = [
    ("lr", -1.0), ("lr", 0.0), ("actor_lr", 0.0), ("tau", 0.0), ("tau", 1.5), ("tau", -0.1),
    ("gamma", 1.0), ("gamma", -0.1), ("noise_scale", -0.1), ("ou_theta", 0.0),
    ("ou_sigma", -0.2), ("pinv_temperature", -1.0), ("weight_decay", -1e-2),
    ("lr", math.nan), ("tau", math.nan), ("gamma", math.nan), ("noise_scale", math.inf),
    ("actor_lr", math.inf),
]


@pytest.mark.parametrize("field,value", H_INVALID)
def test_invalid_hparams_name_their_field(field, value):
  with pytest.raises(ValueError) as info:
    HParams(**{field: value}).validate()
  msg = str(info.value)
  assert msg.startswith(f"{field}: "), msg


@pytest.mark.parametrize("kw", [
    dict(tau=1.0), dict(gamma=0.0), dict(noise_scale=0.0), dict(ou_sigma=0.0),
    dict(pinv_temperature=0.5), dict(weight_decay=1e-2), dict(lr=jnp.float32(3e-4)),
    dict(lr=np.array([1e-3, 1e-4]), actor_lr=np.array([1e-4, 1e-5])),  # a swept leaf
])
def test_valid_hparams(kw):
  hp = HParams(**kw)
  assert hp.validate() is hp


def test_hparams_sweep_with_one_bad_member_is_rejected():
  with pytest.raises(ValueError, match="^lr: "):
    HParams(lr=np.array([1e-3, -1e-3])).validate()


@pytest.mark.parametrize("field,values", [("tau", [1e-3, 1e-2]), ("gamma", [0.9, 0.99])])
def test_hparams_sweep_of_interval_fields_validates(field, values):
  hp = HParams(**{field: np.array(values)})
  assert hp.validate() is hp


def test_hparams_as_arrays():
  hp = HParams().as_arrays()
  assert all(isinstance(v, jnp.ndarray) and v.dtype == jnp.float32 and v.shape == ()
             for v in hp)
  np.testing.assert_allclose(float(hp.lr), 1e-3)
