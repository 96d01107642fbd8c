"""Machine identification: the CPU in a few words, the machine a benchmark ran on, and the
versions a result came from (run logs, sweeps, benchmarks and experiments name their
hardware with these)."""

from __future__ import annotations

import json
import os
import platform


def _cpuinfo() -> dict:
  """The first CPU's /proc/cpuinfo fields ({} where there is none)."""
  info = {}
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        k, _, v = line.partition(":")
        info.setdefault(k.strip(), v.strip())
  except OSError:
    pass
  return info


def cpu_model() -> str:
  """The CPU's model name (Linux; platform.processor() is empty there), or ""."""
  return _cpuinfo().get("model name", "")


def cpu_description() -> str:
  """The CPU in a few words: model name, family and model (which tell apart CPUs that share
  a name, as EPYC generations do), its widest vector ISA, and the core count."""
  info = _cpuinfo()
  if not info:
    return "unknown"
  flags = info.get("flags", "").split()
  isa = ("amx" if "amx_bf16" in flags else "avx512" if "avx512f" in flags
         else "avx2" if "avx2" in flags else "no avx2")
  return (f"{info.get('model name', '?')} (family {info.get('cpu family', '?')} model "
          f"{info.get('model', '?')}, {isa}), {os.cpu_count()} cores")


def machine(**extra) -> dict:
  """The machine a benchmark ran on, for its JSON."""
  import jax

  return {"platform": platform.platform(), "processor": platform.processor(),
          "cpu": cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
          "jax": jax.__version__, **extra}


def write_report(path: str, report: dict) -> None:
  """Writes a benchmark's JSON to `path` (nothing when empty)."""
  if path:
    with open(path, "w") as f:
      json.dump(report, f, indent=2)
    print(f"wrote {path}")


def versions() -> dict:
  """What a result came from: the packages' versions and the machine (the CPU, and the
  devices jax trains on), so that a throughput figure names its hardware."""
  from importlib import metadata  # here: ~0.1 s that --help does not wait for

  import jax

  out = {"python": platform.python_version()}
  for pkg in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "jaxnaf"):
    try:
      out[pkg] = metadata.version(pkg)
    except metadata.PackageNotFoundError:
      out[pkg] = None
  devices = jax.devices()
  out["machine"] = f"{cpu_description()}; {len(devices)} x {devices[0].device_kind}"
  return out
