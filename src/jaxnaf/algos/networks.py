"""Networks as pure functions on parameter pytrees.

NAF's V(x), mu(x) and L(x) each get their own 2x200 ReLU trunk, as in the paper; the three
trunks are stored stacked along a leading axis and applied with one `vmap`, so XLA sees
one batched matmul per layer instead of three small ones (same maths as three nets).
`shared_trunk` uses one trunk for all three heads. The DDPG actor and critic have the
same widths; the critic takes the action at its second layer, as in DDPG.

Every apply returns `(outputs, new_stats)`: `stats` holds batch-norm running moments
(empty when batch norm is off). `train=True` normalises with batch moments and updates
the running ones; `train=False` uses the running moments (acting, targets).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Params = Any
BN_MOMENTUM = 0.99  # running-moment decay, as in DDPG's batch norm
BN_EPS = 1e-5


def _uniform(key, shape, bound):
  return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def dense_init(key, n_in: int, n_out: int, final: bool = False) -> dict:
  """DDPG's init: fan-in uniform for hidden layers, U[-3e-3, 3e-3] for the output."""
  kw, kb = jax.random.split(key)
  bound = 3e-3 if final else 1.0 / jnp.sqrt(n_in)
  return {"w": _uniform(kw, (n_in, n_out), bound), "b": _uniform(kb, (n_out,), bound)}


def _rows(v: jax.Array, x: jax.Array) -> jax.Array:
  """A per-feature vector v [n] shaped to broadcast over x [..., n] explicitly (the
  package runs under jax_numpy_rank_promotion="raise")."""
  return jnp.reshape(v, (1,) * (jnp.ndim(x) - jnp.ndim(v)) + jnp.shape(v))


def dense(p: dict, x: jax.Array, dot_dtype=None) -> jax.Array:
  """x: [..., n_in] -> [..., n_out], f32. `dot_dtype` (bf16): x and w enter the matmul in
  it and the products accumulate in f32 (`preferred_element_type`); w stays f32 (the
  master copy Adam updates), and the bias and all that follows are f32."""
  if dot_dtype is None:
    return x @ p["w"] + _rows(p["b"], x)
  y = jnp.matmul(x.astype(dot_dtype), p["w"].astype(dot_dtype),
                 preferred_element_type=jnp.float32)
  return y + _rows(p["b"], y)


def bn_init(n: int) -> tuple[dict, dict]:
  """Returns (params {scale, bias}: [n], stats {mean, var}: [n])."""
  return ({"scale": jnp.ones(n), "bias": jnp.zeros(n)},
          {"mean": jnp.zeros(n), "var": jnp.ones(n)})


def batch_norm(p: dict, s: dict, x: jax.Array, train: bool) -> tuple[jax.Array, dict]:
  """x: [B, n]. Normalises over the batch (train) or with running moments."""
  if train:
    mean, var = jnp.mean(x, 0), jnp.var(x, 0)
    s = {"mean": BN_MOMENTUM * s["mean"] + (1 - BN_MOMENTUM) * jax.lax.stop_gradient(mean),
         "var": BN_MOMENTUM * s["var"] + (1 - BN_MOMENTUM) * jax.lax.stop_gradient(var)}
  else:
    mean, var = s["mean"], s["var"]
  rsd = jax.lax.rsqrt(var + BN_EPS)
  return ((x - _rows(mean, x)) * _rows(rsd, x) * _rows(p["scale"], x) + _rows(p["bias"], x),
          s)


# --- trunk: an MLP of ReLU layers, batch norm on its input and hidden layers ---------


def trunk_init(key, n_in: int, hidden: tuple[int, ...], batch_norm_on: bool):
  """Returns (params, stats) of a ReLU MLP n_in -> hidden[0] -> ... -> hidden[-1]."""
  keys = jax.random.split(key, len(hidden))
  sizes = (n_in,) + tuple(hidden)
  params = {"layers": [dense_init(k, a, b) for k, a, b in zip(keys, sizes[:-1], sizes[1:])]}
  stats = {}
  if batch_norm_on:
    bns = [bn_init(n) for n in sizes[:-1]]
    params["bn"] = [p for p, _ in bns]
    stats = {"bn": [s for _, s in bns]}
  return params, stats


def trunk_apply(params, stats, x: jax.Array, train: bool, extra=None, dot_dtype=None):
  """x: [B, n_in] -> h: [B, hidden[-1]]. `extra` [B, k] joins the second layer's input.
  `dot_dtype`: the layers' matmul inputs (see `dense`)."""
  new_bn = []
  h = x
  for i, layer in enumerate(params["layers"]):
    if "bn" in params:
      h, s = batch_norm(params["bn"][i], stats["bn"][i], h, train)
      new_bn.append(s)
    if i == 1 and extra is not None:
      h = jnp.concatenate([h, extra], -1)
    h = jax.nn.relu(dense(layer, h, dot_dtype))
  return h, ({"bn": new_bn} if new_bn else {})


def _stack(trees):
  return jax.tree.map(lambda *a: jnp.stack(a), *trees)


# --- NAF: V(x), mu(x), L(x) -----------------------------------------------------------


def naf_init(key, obs_size: int, action_size: int, hidden, batch_norm_on: bool,
             shared_trunk: bool):
  """Returns (params, stats). params['trunk'] leaves are stacked [n_trunks, ...]."""
  n_trunks = 1 if shared_trunk else 3
  k_trunk, k_v, k_mu, k_l = jax.random.split(key, 4)
  trunks = [trunk_init(k, obs_size, hidden, batch_norm_on)
            for k in jax.random.split(k_trunk, n_trunks)]
  n_l = action_size * (action_size + 1) // 2
  params = {
      "trunk": _stack([p for p, _ in trunks]),
      "v": dense_init(k_v, hidden[-1], 1, final=True),
      "mu": dense_init(k_mu, hidden[-1], action_size, final=True),
      "l": dense_init(k_l, hidden[-1], n_l, final=True),
  }
  stats = {"trunk": _stack([s for _, s in trunks])} if batch_norm_on else {}
  return params, stats


def _trunks(params, stats, x, train, dot_dtype=None):
  """-> h: [n_trunks, B, H] (vmap over the stacked trunks), new stats."""
  s = stats.get("trunk", {})
  h, s_new = jax.vmap(lambda p, s: trunk_apply(p, s, x, train, dot_dtype=dot_dtype))(
      params["trunk"], s)
  return h, ({"trunk": s_new} if stats else {})


def naf_apply(params, stats, x: jax.Array, train: bool, bounds, l_diag_bound: float,
              with_pre: bool = False, dot_dtype=None):
  """x: [B, dx] -> (V: [B], mu: [B, du], L: [B, du, du] lower-triangular), new stats.

  mu = tanh scaled to the action bounds (low, high: [du]); L's diagonal is exp of a
  pre-activation bounded smoothly to (-l_diag_bound, l_diag_bound), so P = L L^T stays
  finite and positive definite. `with_pre` appends mu's pre-tanh activation [B, du].
  `dot_dtype` (bf16) applies to the trunks' matmuls; the V, mu and L heads stay f32, so
  L's entries (exponentiated on the diagonal) and P carry no bf16 rounding.
  """
  h, stats = _trunks(params, stats, x, train, dot_dtype)
  h_v, h_mu, h_l = (h[0], h[0], h[0]) if h.shape[0] == 1 else (h[0], h[1], h[2])
  v = dense(params["v"], h_v)[:, 0]
  pre = dense(params["mu"], h_mu)
  mu = squash(pre, bounds)
  l_mat = lower_triangular(dense(params["l"], h_l), mu.shape[-1], l_diag_bound)
  return ((v, mu, l_mat, pre) if with_pre else (v, mu, l_mat)), stats


def naf_value(params, stats, x: jax.Array, bn_train: bool = False,
              dot_dtype=None) -> jax.Array:
  """V(x): [B] alone (the target needs only V: skips the mu and L trunks)."""
  p1 = jax.tree.map(lambda a: a[0], params["trunk"])
  s1 = jax.tree.map(lambda a: a[0], stats["trunk"]) if stats else {}
  h, _ = trunk_apply(p1, s1, x, bn_train, dot_dtype=dot_dtype)
  return dense(params["v"], h)[:, 0]


def squash(pre: jax.Array, bounds) -> jax.Array:
  low, high = (_rows(jnp.asarray(b), pre) for b in bounds)
  return low + (high - low) * (jnp.tanh(pre) + 1.0) / 2.0


def lower_triangular(flat: jax.Array, du: int, l_diag_bound: float) -> jax.Array:
  """flat: [B, du(du+1)/2] -> L: [B, du, du]; diagonal exp(b tanh(z / b))."""
  # A constant 0/1 matrix places the entries (a matmul: far cheaper than a scatter on CPU).
  rows, cols = np.tril_indices(du)
  place = np.zeros((len(rows), du * du), np.float32)
  place[np.arange(len(rows)), rows * du + cols] = 1.0
  is_diag = (rows == cols).astype(np.float32)
  bounded = l_diag_bound * jnp.tanh(flat / l_diag_bound)
  is_diag = _rows(jnp.asarray(is_diag), flat)
  entries = flat * (1.0 - is_diag) + jnp.exp(bounded) * is_diag
  # HIGHEST: exact placement on accelerators too (TF32 would round L's entries).
  out = jnp.matmul(entries, place.astype(flat.dtype), precision=jax.lax.Precision.HIGHEST)
  return out.reshape(flat.shape[:-1] + (du, du))


# --- DDPG: actor mu(x) and critic Q(x, u) ----------------------------------------------


def ddpg_init(key, obs_size: int, action_size: int, hidden, batch_norm_on: bool):
  """Returns (params, stats) with 'actor' and 'critic' entries."""
  ka, kah, kc, kch = jax.random.split(key, 4)
  a_trunk, a_stats = trunk_init(ka, obs_size, hidden, batch_norm_on)
  # The critic's second layer also reads u: widen its input by du.
  c_trunk, c_stats = trunk_init(kc, obs_size, hidden, batch_norm_on)
  c_trunk["layers"][1] = dense_init(jax.random.fold_in(kc, 1), hidden[0] + action_size,
                                    hidden[1])
  params = {
      "actor": {"trunk": a_trunk, "out": dense_init(kah, hidden[-1], action_size, final=True)},
      "critic": {"trunk": c_trunk, "out": dense_init(kch, hidden[-1], 1, final=True)},
  }
  stats = {"actor": a_stats, "critic": c_stats} if batch_norm_on else {}
  return params, stats


def ddpg_actor(params, stats, x, train: bool, bounds, with_pre: bool = False,
               dot_dtype=None):
  """x: [B, dx] -> mu: [B, du] (and its pre-tanh activation if with_pre), new stats.
  `dot_dtype` (bf16): the trunk's matmuls; the output layer stays f32."""
  h, s = trunk_apply(params["actor"]["trunk"], stats.get("actor", {}), x, train,
                     dot_dtype=dot_dtype)
  pre = dense(params["actor"]["out"], h)
  return ((squash(pre, bounds), pre) if with_pre else squash(pre, bounds)), s


def ddpg_critic(params, stats, x, u, train: bool, dot_dtype=None):
  """x: [B, dx], u: [B, du] -> Q: [B], new critic stats. u enters at the second layer.
  `dot_dtype` (bf16): the trunk's matmuls; the output layer stays f32."""
  h, s = trunk_apply(params["critic"]["trunk"], stats.get("critic", {}), x, train, extra=u,
                     dot_dtype=dot_dtype)
  return dense(params["critic"]["out"], h)[:, 0], s


def mlp_macs(sizes: tuple[int, ...], out: int, extra_in: int = 0) -> tuple[int, int]:
  """(forward, backward) multiply-adds per sample of an MLP with layer sizes `sizes`
  (input first), `extra_in` more inputs entering the second layer (DDPG's u) and an `out`
  head. Backward: the weight and input gradients, none w.r.t. the input x."""
  layers = [(a + (extra_in if i == 1 else 0), b)
            for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))] + [(sizes[-1], out)]
  fwd = sum(a * b for a, b in layers)
  return fwd, 2 * fwd - layers[0][0] * layers[0][1]
