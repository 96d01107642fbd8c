"""Checkpoints of a run, and the non-finite state guard.

A checkpoint is one orbax step directory RUN_DIR/checkpoints/<chunks done>/ with two items:

  state  every non-empty leaf of the TrainState pytree, keyed by its flat index
  meta   JSON: the static config and hyperparameters it was written under, the leaf table
         (keystr path, shape, dtype of every leaf, in flatten order), and the driver's
         progress (chunk counter, evaluation history, ...) as the caller passes it

The state is treated generically: whatever fields TrainState has, they are flattened,
saved, and restored into a template of the same structure (`jax.eval_shape(tr.init, ...)`
or a freshly initialised state); a template whose leaf table differs (a field added or
removed, a shape changed) is refused naming the first differing leaves. Zero-size leaves
(MJX keeps empty arrays for absent model parts) are rebuilt from the template, as orbax
refuses to write them.

Atomicity: orbax writes <step>.orbax-checkpoint-tmp-<time>/ and renames it into place once
every item is on disk; only renamed (finalized) steps are listed, so a half-written
directory left by a crash is never picked as the latest. Saves are synchronous: the
trainer donates its state to the next chunk, so its buffers must be written first.

Not jittable: this is host-side I/O at chunk boundaries.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxnaf.infra import rundir, runtime
from jaxnaf.training import distributed

FORMAT = 1
SUBDIR = "checkpoints"
# Static fields a resumed run may change without changing the program (see cli --resume).
EXTENDABLE = ("episodes", "env_steps")


class CheckpointError(ValueError):
  """A missing, unreadable or mismatched checkpoint (the CLI's exit-2 path)."""


class WriteError(OSError):
  """A checkpoint the file system would not take (disk full, no permission): the CLI's
  operating-system exit. The previous checkpoints are untouched."""


def directory(run_dir: str) -> str:
  return os.path.join(os.path.abspath(run_dir), SUBDIR)


def manager(run_dir: str, keep: int = 3, read_only: bool = False):
  """An orbax CheckpointManager over RUN_DIR/checkpoints; keep: last k kept (0 = all)."""
  import orbax.checkpoint as ocp

  if read_only:  # orbax logs two warnings saying what read_only means
    logging.getLogger("absl").setLevel(logging.ERROR)
  opts = ocp.CheckpointManagerOptions(
      max_to_keep=(keep or None) if not read_only else None, create=not read_only,
      read_only=read_only, enable_async_checkpointing=False)
  return ocp.CheckpointManager(directory(run_dir), options=opts, item_names=("state", "meta"))


class LazyManager:
  """`manager(...)`, made on first use: a fresh run imports orbax and opens its checkpoint
  directory at its first save, not before its first chunk (start-up time)."""

  def __init__(self, run_dir: str, keep: int = 3):
    self._args, self._mngr = (run_dir, keep), None

  def __getattr__(self, name):
    if self._mngr is None:
      self._mngr = manager(*self._args)
    return getattr(self._mngr, name)


def path(mngr, step: int) -> str:
  """The directory of checkpoint `step`."""
  return os.path.join(str(mngr.directory), str(step))


def steps(run_dir: str) -> list[int]:
  """Finalized checkpoint steps (chunks done) in RUN_DIR, oldest first; [] if none."""
  if not os.path.isdir(directory(run_dir)):
    return []
  from orbax.checkpoint import path as ocp_path

  return sorted(ocp_path.step.checkpoint_steps(directory(run_dir)))


def leaf_table(tree) -> list[list]:
  """[[keystr path, shape, dtype name], ...] of every leaf, in jax.tree flatten order."""
  return [[jax.tree_util.keystr(p), list(np.shape(x)), str(np.dtype(x.dtype))]
          for p, x in jax.tree_util.tree_leaves_with_path(tree)]


def save(mngr, step: int, state, config: dict, hparams: dict, progress: dict) -> None:
  """Writes checkpoint `step` (synchronously; finalized when this returns)."""
  import orbax.checkpoint as ocp

  leaves = jax.tree.leaves(state)
  arrays = {f"{i:05d}": x for i, x in enumerate(leaves) if np.size(x)}
  meta = {"format": FORMAT, "step": int(step), "config": _jsonable(config),
          "hparams": _jsonable(hparams), "leaves": leaf_table(state), "progress": progress}
  rundir.write_point(f"checkpoint {step}")
  try:
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(arrays),
                                            meta=ocp.args.JsonSave(meta)), force=True)
    mngr.wait_until_finished()
  except Exception as e:  # tensorstore reports I/O errors as ValueError with the OS code
    import re

    from jaxnaf.training import distributed

    if (lost := distributed.peer_lost(e)) is not None:  # a barrier with a process gone
      raise lost from None

    _remove_partial(mngr, step)  # the half-written step frees its space
    code = re.search(r"os_error_code='?(\d+)", str(e))
    err = int(code.group(1)) if code else getattr(e, "errno", None)
    why = os.strerror(err) if err else f"{type(e).__name__}: {_one_line(e)}"
    prev = [s for s in mngr.all_steps() if s != step]
    raise WriteError(err or 0, f"checkpoint {path(mngr, step)} could not be written ({why}); "
                     + (f"the latest checkpoint is {path(mngr, max(prev))}, intact" if prev
                        else "no checkpoint was written before it")) from None


def _remove_partial(mngr, step: int, patience_s: float = 2.0) -> None:
  """Removes the temporary directory of a failed save of `step`. Tensorstore's writer
  threads may still add files to it for a moment after the error surfaced, recreating
  it: remove it until it stays gone (at most `patience_s`)."""
  where = str(mngr.directory)
  for _ in range(int(patience_s / 0.1)):
    left = [d for d in os.listdir(where) if d.startswith(f"{step}.orbax-checkpoint-tmp")]
    if not left:  # gone, also a pause after the last removal
      return
    for d in left:
      shutil.rmtree(os.path.join(where, d), ignore_errors=True)
    time.sleep(0.1)


def read_meta(mngr, step: int) -> dict:
  """The meta item of checkpoint `step` (no arrays read)."""
  import orbax.checkpoint as ocp

  try:
    meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
  except Exception as e:  # orbax/tensorstore raise many types; all mean "unreadable"
    raise CheckpointError(_unreadable(mngr, step, e))
  if not isinstance(meta, dict) or meta.get("format") != FORMAT:
    raise CheckpointError(f"checkpoint {path(mngr, step)} is not a jaxnaf checkpoint of "
                          f"format {FORMAT}")
  return meta


def check_config(meta: dict, config: dict | None = None, hparams: dict | None = None,
                 where: str = "") -> None:
  """Raises CheckpointError naming the static fields (EXTENDABLE aside) and
  hyperparameters that differ between `meta` and the run's config / hparams."""
  from jaxnaf.config import TrainConfig

  # A field added to TrainConfig after a checkpoint was written is absent from its meta;
  # new fields default to the behaviour that came before them, so the default matches.
  added = {f.name: _jsonable(f.default) for f in dataclasses.fields(TrainConfig)
           if f.default is not dataclasses.MISSING}
  diff = []
  for name, now, skip, defaults in (("config", config, EXTENDABLE, added),
                                    ("hparams", hparams, (), {})):
    if now is None:
      continue
    saved, now = meta.get(name, {}), _jsonable(now)
    diff += [f"{k}={_show(saved.get(k))} (run: {_show(now.get(k))})"
             for k in sorted(set(saved) | set(now))
             if k not in skip and saved.get(k) != now.get(k)
             and not (k not in saved and k in defaults and now.get(k) == defaults[k])]
  if diff:
    raise CheckpointError(f"checkpoint {where or meta.get('step')} was written for another "
                          f"configuration: {', '.join(diff)}")


def restore(mngr, step: int, template, config: dict | None = None,
            hparams: dict | None = None):
  """(state, meta) of checkpoint `step`, restored into `template`'s structure.

  template: a pytree like the saved state (arrays or jax.ShapeDtypeStruct; only its
  structure, shapes and dtypes are used). config, hparams: if given, what the state must
  have been written under (see check_config). Raises CheckpointError.
  """
  import orbax.checkpoint as ocp

  where = path(mngr, step)
  meta = read_meta(mngr, step)
  check_config(meta, config, hparams, where)
  want, have = leaf_table(template), meta.get("leaves")
  if want != have:
    raise CheckpointError(f"checkpoint {where} holds another state layout: "
                          f"{_table_diff(have or [], want)}")
  flat, treedef = jax.tree.flatten(template)
  # Read into host arrays, then place them as a fresh init's outputs are (uncommitted, on
  # the default device): a committed input would lower train_step to another program.
  target = {f"{i:05d}": np.empty(np.shape(x), x.dtype) for i, x in enumerate(flat)
            if np.size(x)}
  try:
    got = mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(target))).state
  except Exception as e:
    raise CheckpointError(_unreadable(mngr, step, e))
  leaves = [jnp.asarray(got[f"{i:05d}"]) if np.size(x) else jnp.zeros(np.shape(x), x.dtype)
            for i, x in enumerate(flat)]
  return treedef.unflatten(leaves), meta


def read(run_dir: str, step: int | None = None) -> tuple[dict, dict]:
  """({keystr path: numpy array}, meta) of a checkpoint (default: the latest), with no
  template: for inspecting and comparing checkpoints. Zero-size leaves are omitted."""
  import orbax.checkpoint as ocp

  avail = steps(run_dir)
  if not avail:
    raise CheckpointError(f"no checkpoint in {directory(run_dir)}")
  step = avail[-1] if step is None else step
  mngr = manager(run_dir, read_only=True)
  meta = read_meta(mngr, step)
  target = {f"{i:05d}": np.empty(shape, dtype)
            for i, (_, shape, dtype) in enumerate(meta["leaves"]) if np.prod(shape)}
  try:
    got = mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(target))).state
  except Exception as e:
    raise CheckpointError(_unreadable(mngr, step, e))
  return {meta["leaves"][int(i)][0]: v for i, v in got.items()}, meta


# --- the non-finite guard ----------------------------------------------------------------


class NonFiniteError(runtime.CommandError):
  """A state leaf holds NaN or inf (the training diverged past the learner's guard)."""

  exit_code = 1


def _floating(leaves):
  return [x for x in leaves if jnp.issubdtype(x.dtype, jnp.inexact) and np.size(x)]


@jax.jit
def _all_finite(tree):
  """One scalar: the per-chunk fast path (flattening and dispatch stay in C++)."""
  leaves = _floating(jax.tree.leaves(tree))
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else True


@jax.jit
def _finite_per_leaf(leaves):
  return [jnp.all(jnp.isfinite(x)) for x in leaves]


@jax.jit
def _finite_per_member(leaves):
  return [jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), axis=1) for x in leaves]


def nonfinite(tree, batched: bool = False) -> list[tuple[str, list[int]]]:
  """[(keystr path, members)] of the floating leaves holding a NaN or inf; [] if none.

  batched: leaves carry a leading member axis [N, ...] (a sweep); `members` lists the
  indices i whose slice [i] is non-finite ([] when not batched). One jitted reduction:
  only booleans leave the device.
  """
  if bool(_all_finite(tree)):
    return []
  pairs = [(p, x) for p, x in jax.tree_util.tree_leaves_with_path(tree)
           if jnp.issubdtype(x.dtype, jnp.inexact) and np.size(x)]
  fn = _finite_per_member if batched else _finite_per_leaf
  ok = distributed.host(fn([x for _, x in pairs]))  # a sweep over processes: gathered
  out = []
  for (p, _), good in zip(pairs, ok):
    good = np.asarray(good)
    if not good.all():
      out.append((jax.tree_util.keystr(p), np.flatnonzero(~good).tolist() if batched else []))
  return out


def check_finite(tree, batched: bool = False, what: str = "state", n_valid: int | None = None):
  """Raises NonFiniteError naming the first non-finite leaf (and, batched, its members).

  n_valid: batched only, members at index >= n_valid are padding (copies of the last real
  member) and are not named.
  """
  bad = nonfinite(tree, batched)
  if batched and n_valid is not None:
    bad = [(p, [i for i in m if i < n_valid] or [n_valid - 1]) for p, m in bad]
  if bad:
    path, members = bad[0]
    more = f" (and {len(bad) - 1} more leaves)" if len(bad) > 1 else ""
    who = f" of member{'s' if len(members) > 1 else ''} {', '.join(map(str, members))}" \
        if batched else ""
    raise NonFiniteError(f"non-finite values in {what}{path}{who}{more}")


# --- helpers ------------------------------------------------------------------------------


def _jsonable(d: Any):
  """Dataclass / NamedTuple / tuple values as plain JSON (tuples become lists)."""
  if dataclasses.is_dataclass(d) and not isinstance(d, type):
    d = dataclasses.asdict(d)
  if hasattr(d, "_asdict"):
    d = d._asdict()
  if isinstance(d, dict):
    return {k: _jsonable(v) for k, v in d.items()}
  if isinstance(d, list | tuple):
    return [_jsonable(v) for v in d]
  if isinstance(d, np.generic) or (hasattr(d, "shape") and np.shape(d) == ()):
    return np.asarray(d).item()
  return d


def _show(v) -> str:
  return ",".join(map(str, v)) if isinstance(v, list) else repr(v)


def _one_line(text: str, limit: int = 200) -> str:
  text = " ".join(str(text).split())
  return text if len(text) <= limit else text[:limit - 3] + "..."


def _unreadable(mngr, step: int, e: Exception) -> str:
  earlier = [s for s in mngr.all_steps() if s < step]
  hint = (f"; earlier checkpoints: {', '.join(map(str, sorted(earlier)))} (remove "
          f"{path(mngr, step)} to resume from {max(earlier)})" if earlier else "")
  return (f"checkpoint {path(mngr, step)} is unreadable ({type(e).__name__}: "
          f"{_one_line(e)}){hint}")


def _table_diff(have: list, want: list, limit: int = 3) -> str:
  """The first few leaves that differ between a saved and a wanted leaf table."""
  h, w = {r[0]: r for r in have}, {r[0]: r for r in want}
  notes = [f"{p} missing from the checkpoint" for p in w if p not in h]
  notes += [f"{p} not in this state" for p in h if p not in w]
  notes += [f"{p} is {tuple(h[p][1])} {h[p][2]} there, {tuple(w[p][1])} {w[p][2]} here"
            for p in w if p in h and h[p] != w[p]]
  if not notes:
    notes = ["same leaves in another order"]
  extra = f" (+{len(notes) - limit} more)" if len(notes) > limit else ""
  return "; ".join(notes[:limit]) + extra
