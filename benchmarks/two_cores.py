"""Can one seed use both cores? The NAF update at ant sizes (dx 27, du 8, three 2x200
trunks, batch 64, the package's loss and fused guarded Adam) on one single-threaded CPU
device, against two layouts over two single-threaded CPU devices in this one process
(`--xla_force_host_platform_device_count=2`, `shard_map`), all measured side by side in
one run, round-robin, each the best of --repeats scans of --updates updates:

- **batch split**: each device runs all three trunks on half the minibatch; the halves'
  gradients are averaged (`pmean`, ~140k floats per update); Adam runs on both.
- **trunk split**: the V, mu and L trunks, padded with a zero fourth, two per device, the
  heads stacked beside them (padded to du(du+1)/2 outputs); each device applies and
  updates its two, the [4, B, 36] outputs are gathered for the loss (computed on both),
  and their cotangents scattered back.
- **collectives alone**: a scan of psums / all_gathers of the sizes above, for what the
  layouts pay to talk.

Each layout's parameters after 50 updates are compared with the one-device update's
(float rounding apart, the same maths). Writes benchmarks/results/cpu_two_cores.json.

    python benchmarks/two_cores.py [--updates 500] [--repeats 5] [--out PATH]

Run it with nothing else on the machine: both devices need a core each.
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           " --xla_force_host_platform_device_count=2"
                           " --xla_cpu_multi_thread_eigen=false").strip()

import argparse  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import shard_map  # noqa: E402
from jax.sharding import Mesh, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

from jaxnaf.algos import naf, networks  # noqa: E402
from jaxnaf.infra import machine  # noqa: E402
from jaxnaf import config as jcfg  # noqa: E402
from jaxnaf.algos import learner as lrn  # noqa: E402
from jaxnaf.algos.replay import Transition  # noqa: E402

DX, DU, BATCH, DATA = 27, 8, 64, 4096
N_L = DU * (DU + 1) // 2  # L's entries: the widest head


def setup():
  task = types.SimpleNamespace(obs_size=DX, action_size=DU,
                               action_low=-np.ones(DU, np.float32),
                               action_high=np.ones(DU, np.float32))
  cfg = jcfg.TrainConfig().validate()
  k = jax.random.split(jax.random.PRNGKey(0), 4)
  data = Transition(jax.random.normal(k[0], (DATA, DX)),
                    jax.random.uniform(k[1], (DATA, DU), minval=-1, maxval=1),
                    jax.random.normal(k[2], (DATA,)), jax.random.normal(k[3], (DATA, DX)),
                    jnp.zeros(DATA), jnp.zeros(DATA, jnp.int32))
  return cfg, naf.make(cfg, task), jcfg.HParams().validate().as_arrays(), data


def layouts(cfg, learner, hp, data, mesh):
  """{name: (scan(carry, keys) -> carry, carry from a LearnerState, params of a carry as
  the one-device layout's)}."""
  bounds = (-jnp.ones(DU), jnp.ones(DU))

  def batch(k):
    return jax.tree.map(lambda a: a[jax.random.randint(k, (BATCH,), 0, DATA)], data)

  def scan(update):
    return lambda carry, keys: jax.lax.scan(lambda c, k: (update(c, batch(k)), None),
                                            carry, keys)[0]

  one = scan(lambda st, b: learner.update(st, b, hp)[0])

  # Batch split: the package's NAF loss (batch norm off, no weight decay) on each half.
  def half_grads(params, target, b):
    def loss(p):
      y = b.r + hp.gamma * (1.0 - b.terminal) * networks.naf_value(target, {}, b.x_next)
      (v, mu, l_mat, pre), _ = networks.naf_apply(p, {}, b.x, False, bounds,
                                                  cfg.l_diag_bound, with_pre=True)
      q = v + naf.advantage(mu, l_mat, b.u)
      return jnp.mean((jax.lax.stop_gradient(y) - q) ** 2) + hp.mu_reg * jnp.mean(pre**2)
    obj, g = jax.value_and_grad(loss)(params)
    return jax.lax.pmean(obj, "d"), jax.lax.pmean(g, "d")

  def batch_split(st, b):
    obj, g = shard_map(half_grads, mesh=mesh, in_specs=(P(), P(), P("d")),
                       out_specs=(P(), P()), check_vma=False)(st.params, st.target_params, b)
    ok = jnp.isfinite(obj) & lrn.all_finite(g)
    p, o, t = lrn.guarded_adam(g, st.opt_state, st.params, st.target_params, hp.lr, hp.tau,
                               ok)
    return st._replace(params=p, opt_state=o, target_params=t)

  # Trunk split: {'trunk' [4, ...], 'head' {w [4, H, N_L], b [4, N_L]}}, sharded on axis 0.
  def to_split(params):
    trunk = jax.tree.map(lambda a: jnp.concatenate([a, jnp.zeros_like(a[:1])]),
                         params["trunk"])

    def pad(d):
      n = d["w"].shape[1]
      return {"w": jnp.pad(d["w"], ((0, 0), (0, N_L - n))), "b": jnp.pad(d["b"], (0, N_L - n))}
    heads = [pad(params[n]) for n in ("v", "mu", "l")]
    heads.append(jax.tree.map(jnp.zeros_like, heads[-1]))
    return {"trunk": trunk, "head": jax.tree.map(lambda *a: jnp.stack(a), *heads)}

  def outputs(p, x):  # this device's trunks: [n, B, N_L]
    h, _ = jax.vmap(networks.trunk_apply, in_axes=(0, None, None, None))(p["trunk"], {}, x,
                                                                         False)
    return jnp.einsum("tbh,thk->tbk", h, p["head"]["w"]) + p["head"]["b"][:, None, :]

  def local_update(params, target, opt, b):
    def loss(p):
      first = jax.tree.map(lambda a: a[:1], target)  # device 0's first trunk is V's
      v_next = jax.lax.all_gather(outputs(first, b.x_next), "d", tiled=True)[0, :, 0]
      y = b.r + hp.gamma * (1.0 - b.terminal) * v_next
      out = jax.lax.all_gather(outputs(p, b.x), "d", tiled=True)
      v, pre = out[0, :, 0], out[1, :, :DU]
      l_mat = networks.lower_triangular(out[2], DU, cfg.l_diag_bound)
      q = v + naf.advantage(networks.squash(pre, bounds), l_mat, b.u)
      obj = jnp.mean((jax.lax.stop_gradient(y) - q) ** 2) + hp.mu_reg * jnp.mean(pre**2)
      return obj / 2, obj  # computed on both devices: the scatter adds the two cotangents
    (_, obj), g = jax.value_and_grad(loss, has_aux=True)(params)
    ok = jnp.isfinite(obj) & (jax.lax.pmin(lrn.all_finite(g).astype(jnp.int32), "d") > 0)
    return lrn.guarded_adam(g, opt, params, target, hp.lr, hp.tau, ok)

  spec = (P("d"), lrn.AdamState(P(), P("d"), P("d")), P("d"))
  trunk_update = shard_map(lambda c, b: local_update(c[0], c[2], c[1], b), mesh=mesh,
                           in_specs=(spec, P()), out_specs=spec, check_vma=False)

  def split_carry(st):
    sh, rep = NamedSharding(mesh, P("d")), NamedSharding(mesh, P())
    opt = lrn.adam_init(to_split(st.params))
    return (jax.device_put(to_split(st.params), sh),
            lrn.AdamState(jax.device_put(opt.count, rep), jax.device_put(opt.mu, sh),
                          jax.device_put(opt.nu, sh)),
            jax.device_put(to_split(st.target_params), sh))

  d0, rep = jax.devices()[0], NamedSharding(mesh, P())
  return {
      "one_device": (one, lambda st: jax.device_put(st, d0), lambda c: to_split(c.params)),
      "batch_split": (scan(batch_split), lambda st: jax.device_put(st, rep),
                      lambda c: to_split(c.params)),
      "trunk_split": (scan(trunk_update), split_carry, lambda c: c[0]),
  }


def collectives(mesh, n: int) -> dict:
  """Microseconds per psum / all_gather of each size the layouts move, in a scan."""
  out = {}
  for name, size in (("outputs_4x64x36", 4 * BATCH * N_L), ("grads_140k", 140_000)):
    x = jax.device_put(jnp.ones(2 * size), NamedSharding(mesh, P("d")))
    for op, f in (("psum", lambda c: 0.5 * jax.lax.psum(c, "d")),
                  ("all_gather", lambda c: 0.5 * jax.lax.all_gather(c, "d", tiled=True)[
                      :c.shape[0]])):
      fn = jax.jit(shard_map(
          lambda x, f=f: jax.lax.scan(lambda c, _: (f(c), None), x, None, length=n)[0],
          mesh=mesh, in_specs=P("d"), out_specs=P("d"), check_vma=False))
      jax.block_until_ready(fn(x))
      t = time.perf_counter()
      jax.block_until_ready(fn(x))
      out[f"{op}_{name}_us"] = (time.perf_counter() - t) / n * 1e6
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--updates", type=int, default=500, help="updates per timed scan")
  p.add_argument("--repeats", type=int, default=5, help="timed scans per layout (best kept)")
  p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                               "cpu_two_cores.json"))
  args = p.parse_args(argv)
  if len(jax.devices()) < 2:
    raise SystemExit("two_cores: needs 2 CPU devices (XLA_FLAGS was set too late)")
  cfg, learner, hp, data = setup()
  mesh = Mesh(jax.devices()[:2], ("d",))
  runs = layouts(cfg, learner, hp, data, mesh)
  st = learner.init(jax.random.PRNGKey(0))
  keys = jax.random.split(jax.random.PRNGKey(2), args.updates)
  fns, carries, params = {}, {}, {}
  for name, (fn, carry, _) in runs.items():
    fns[name] = jax.jit(fn)
    carries[name] = carry(st)
    jax.block_until_ready(fns[name](carries[name], keys))  # compile + warm
  best = {name: float("inf") for name in runs}
  for _ in range(args.repeats):  # round-robin, so a busy spell hits every layout alike
    for name in runs:
      t = time.perf_counter()
      jax.block_until_ready(fns[name](carries[name], keys))
      best[name] = min(best[name], time.perf_counter() - t)
  check = keys[:50]
  for name, (_, carry, as_one) in runs.items():
    params[name] = as_one(jax.device_get(fns[name](carry(st), check)))
  diff = {name: max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                    for a, b in zip(jax.tree.leaves(params["one_device"]),
                                    jax.tree.leaves(params[name])))
          for name in runs if name != "one_device"}
  us = {name: best[name] / args.updates * 1e6 for name in runs}
  results = {
      "us_per_update": us,
      "speedup_vs_one_device": {n: us["one_device"] / us[n] for n in runs},
      "max_param_diff_after_50_updates": diff,
      "collectives": collectives(mesh, 2000),
  }
  for name in runs:
    print(f"{name}: {us[name]:.0f} us/update ({us['one_device'] / us[name]:.2f}x one device)")
  print("collectives (us):", {k: round(v) for k, v in results["collectives"].items()})
  machine.write_report(args.out, {
      "machine": machine.machine(), "command": "python benchmarks/two_cores.py",
      "updates": args.updates, "repeats": args.repeats, "results": results})
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
