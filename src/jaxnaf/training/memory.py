"""Memory planning: a program's bytes against the device's, before anything is allocated.

A run that does not fit should be refused in one line that says what would fit, not end
in an allocator's traceback minutes in (`jit_init` asking for 67 GB). What a training
program needs on each device:

- its state: `jax.eval_shape` (or a lowered init's `out_info`) gives every leaf's shape
  without allocating; the replay buffer R is most of it (capacity x transition bytes x
  members);
- the compiled step's own memory: XLA's `memory_analysis()` of the compiled executable
  (arguments + outputs - the donated buffers they alias + temporaries), which counts the
  state too; the largest over the programs that run (train step, test episodes).

What a device has: `JAXNAF_MEMORY_LIMIT` (bytes, or with a K/M/G/T suffix, binary) when
set, for tests and for leaving room to other processes; otherwise an accelerator's free
bytes (`memory_stats()`: bytes_limit - bytes_in_use) and, on CPU, the host's MemAvailable
(/proc/meminfo), which every CPU device of the process shares.

Both scale with what is swept, so the refusal can name the largest size that fits: the
state and the step's memory grow in proportion to the members per device, and the replay
buffer in proportion to its capacity.
"""

from __future__ import annotations

import os
import re
from typing import NamedTuple

from jaxnaf.infra.runtime import UsageError

LIMIT_ENV = "JAXNAF_MEMORY_LIMIT"
_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


class Limit(NamedTuple):
  """Bytes a program may use on each device (`shared`: once for all of them)."""

  bytes: int
  where: str  # for the message: "this machine's", "cuda:0's", "JAXNAF_MEMORY_LIMIT's"
  shared: bool  # the devices draw on one pool (a host's RAM)


class Need(NamedTuple):
  """Bytes one device needs for a program (all int)."""

  state: int  # its share of the training state, the replay buffer included
  replay: int  # of which the replay buffer R
  step: int  # the compiled programs' peak (state included); 0 before they are compiled

  @property
  def total(self) -> int:
    return max(self.state, self.step)


def parse_bytes(text: str) -> int:
  """'1073741824', '512M', '2G', '1.5GiB' -> bytes (binary units)."""
  m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kmgt]?)(i?b)?\s*", text, re.IGNORECASE)
  if not m:
    raise UsageError(f"{LIMIT_ENV}: expected bytes such as 8G or 512M, got {text!r}")
  return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def limit(devices=None) -> Limit | None:
  """What the program may use on each of `devices` (default: the local ones); None when
  it cannot be known (no /proc/meminfo, an accelerator without memory_stats)."""
  import jax

  devices = list(jax.local_devices() if devices is None else devices)
  shared = devices[0].platform == "cpu"
  if os.environ.get(LIMIT_ENV):
    return Limit(parse_bytes(os.environ[LIMIT_ENV]), f"{LIMIT_ENV}'s", shared)
  if shared:
    avail = _mem_available()
    return None if avail is None else Limit(avail, "this machine's available", True)
  free = []
  for d in devices:
    stats = d.memory_stats() or {}
    if "bytes_limit" not in stats:
      return None
    free.append(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
  i = min(range(len(free)), key=free.__getitem__)
  return Limit(free[i], f"{devices[i]}'s free", False)


def _mem_available() -> int | None:
  """The host's MemAvailable (what can be allocated without swapping), else its RAM."""
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024
  except OSError:
    pass
  try:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
  except (ValueError, OSError):
    return None


def tree_bytes(shapes) -> int:
  """Bytes of a pytree of arrays or ShapeDtypeStructs, without allocating."""
  import jax
  import numpy as np

  return sum(int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize
             for s in jax.tree.leaves(shapes))


def compiled_peak(compiled) -> int:
  """A compiled executable's bytes per device: its arguments and outputs (less the donated
  arguments the outputs reuse) and its temporaries, from XLA's memory_analysis(); 0 where
  the backend gives none."""
  try:
    ma = compiled.memory_analysis()
  except (NotImplementedError, AttributeError, RuntimeError):
    return 0
  if ma is None:
    return 0
  return int(ma.argument_size_in_bytes + ma.output_size_in_bytes - ma.alias_size_in_bytes
             + ma.temp_size_in_bytes)


def need(shapes, devices: int = 1, compiled=()) -> Need:
  """One device's Need for a TrainState `shapes` (leaves split evenly over `devices`) and
  the compiled executables that run on it."""
  replay = getattr(shapes, "replay", None)
  return Need(-(-tree_bytes(shapes) // devices),
              -(-tree_bytes(replay) // devices) if replay is not None else 0,
              max([compiled_peak(c) for c in compiled], default=0))


def _gib(n: float) -> str:
  for unit, size in (("GiB", 2**30), ("MiB", 2**20)):
    if n >= size / 4:
      return f"{n / size:.1f} {unit}"
  return f"{n / 2**10:.1f} KiB"


def _required(nd: Need, devices: int, lim: Limit) -> int:
  return nd.total * (devices if lim.shared else 1)


def fits(nd: Need, devices: int = 1, lim: Limit | None = None) -> bool:
  lim = limit() if lim is None else lim
  return lim is None or _required(nd, devices, lim) <= lim.bytes


def largest_capacity(nd: Need, capacity: int, devices: int, lim: Limit) -> int:
  """The largest replay capacity with which `nd` fits `lim` (R's bytes are linear in it;
  the rest stays); 0 when nothing but R already overflows."""
  room = lim.bytes // (devices if lim.shared else 1) - (nd.total - nd.replay)
  return max(0, int(capacity * room // nd.replay)) if nd.replay else 0


def check_train(shapes, capacity: int, lim: Limit | None = None) -> None:
  """jaxnaf-train's check: one state (one device) against the device's memory."""
  lim = limit() if lim is None else lim
  nd = need(shapes)
  if lim is None or nd.total <= lim.bytes:
    return
  cap = largest_capacity(nd, capacity, 1, lim)
  raise UsageError(
      f"buffer_capacity: the training state (replay buffer included) needs "
      f"{_gib(nd.total)}, more than {lim.where} {_gib(lim.bytes)}; lower --buffer-capacity"
      + (f" (at most {cap} fits)" if cap else ""))


def check_sweep(nd: Need, members: int, devices: int, capacity: int, min_capacity: int,
                lim: Limit | None = None, what: str = "memory",
                capacity_flag: str = "--buffer-capacity") -> None:
  """Refuses a sweep of `members` (padded to a multiple of `devices`) whose per-device
  Need `nd` exceeds the device's memory, naming the largest member count and the largest
  replay capacity (at least `min_capacity`, a batch) that would fit."""
  lim = limit() if lim is None else lim
  if lim is None or fits(nd, devices, lim):
    return
  required = _required(nd, devices, lim)
  per_device = -(-members // devices)
  # Everything in a vmapped sweep is per member: memory is linear in members per device.
  n_fit = devices * (per_device * lim.bytes // required)
  cap = largest_capacity(nd, capacity, devices, lim)
  pool = "in all" if lim.shared and devices > 1 else "per device" if devices > 1 else ""
  options = [f"at most {n_fit} members fit" if n_fit else "not even one member fits"]
  if cap >= min_capacity:
    options.append(f"or {members} with {capacity_flag} {cap}")
  raise UsageError(
      f"{what}: {members} members need {_gib(required)}{' ' + pool if pool else ''} (replay "
      f"buffers {_gib(nd.replay * (devices if lim.shared else 1))} of it), more than "
      f"{lim.where} {_gib(lim.bytes)}; " + ", ".join(options))
