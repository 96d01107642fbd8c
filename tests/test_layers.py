"""The package is laid out by layer, and imports point down: a module imports only modules of
its own layer or a lower one, module-level and function-level imports alike, and no two
modules import each other, directly or round a cycle.

Function-level imports are for what must wait: jax (and what imports it) behind argparse,
so that every command's --help and bad input answer at once; XLA flags and CPU threading set
before jax starts; matplotlib, tensorboardX, rich, scipy and importlib.metadata, each slow
to import, in the one function that uses them; and the lazy API of `jaxnaf/__init__.py`.
Everything else is imported at the top of the module.
"""

from __future__ import annotations

import ast
import os

SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")

# Lowest first. A module's layer is that of its longest prefix here.
LAYERS = (
    ("envs", ("jaxnaf.envs",)),  # the tasks and their models (Brax, MJX, lqr)
    ("core", ("jaxnaf.config", "jaxnaf.options", "jaxnaf.variants")),  # TrainConfig, HParams,
    # their options, the registries of learners and model kinds
    ("algos", ("jaxnaf.algos",)),  # NAF, DDPG and their parts (Algorithm 1)
    ("model_based", ("jaxnaf.model_based",)),  # Algorithm 2: models, iLQG, imagination
    ("infra", ("jaxnaf.infra",)),  # run directory, logs, reports, cache, rendering, machine
    ("training", ("jaxnaf.training",)),  # trainer, sweep, driver, checkpoints, memory
    ("cli", ("jaxnaf.cli",)),  # the commands: train, sweep, eval, bench
    ("api", ("jaxnaf.api", "jaxnaf")),  # the Python API and the package's lazy front
)


def layer(module: str) -> int:
  best = max(((len(p), i) for i, (_, ps) in enumerate(LAYERS) for p in ps
              if module == p or module.startswith(p + ".")), default=None)
  assert best is not None, f"{module}: in no layer of tests/test_layers.py"
  return best[1]


def modules(src: str = SRC) -> dict[str, str]:
  """Every module of the package: its dotted name -> its file."""
  out = {}
  for root, _, files in os.walk(os.path.join(src, "jaxnaf")):
    for f in files:
      if f.endswith(".py"):
        path = os.path.join(root, f)
        name = os.path.relpath(path, src)[:-3].replace(os.sep, ".")
        out[name.removesuffix(".__init__")] = path
  return out


def imports(mods: dict[str, str]) -> dict[str, dict[str, int]]:
  """module -> {module of the package it imports (at any depth of its code): line}."""
  out = {}
  for m, path in mods.items():
    with open(path) as f:
      tree = ast.parse(f.read())
    got = {}
    for node in ast.walk(tree):
      if isinstance(node, ast.Import):
        targets = [a.name for a in node.names]
      elif isinstance(node, ast.ImportFrom):
        base = node.module or ""
        if node.level:
          parts = m.split(".")
          keep = len(parts) - node.level + (1 if path.endswith("__init__.py") else 0)
          base = ".".join(parts[:keep] + ([base] if base else []))
        subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
        targets = subs or [base]  # `from pkg import mod` imports mod, not pkg's __init__
      else:
        continue
      for t in targets:
        while t and t not in mods:  # `import jaxnaf.envs.lqr.x`: the module it names
          t = t.rpartition(".")[0]
        # a submodule importing its own package's __init__ is that package's API surface
        if t and t != m and not m.startswith(t + "."):
          got.setdefault(t, node.lineno)
    out[m] = got
  return out


def upward(graph) -> list[str]:
  return sorted(f"{m}:{line} imports {t} ({LAYERS[layer(t)][0]} is above "
                f"{LAYERS[layer(m)][0]})" for m, ts in graph.items() for t, line in ts.items()
                if layer(t) > layer(m))


def cycles(graph) -> list[list[str]]:
  """The strongly connected components of more than one module (Tarjan)."""
  index, low, stack, on, out = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on.add(v)
    for w in graph[v]:
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      comp = []
      while True:
        w = stack.pop()
        on.discard(w)
        comp.append(w)
        if w == v:
          break
      if len(comp) > 1:
        out.append(sorted(comp))

  for v in sorted(graph):
    if v not in index:
      visit(v)
  # envs' package and its task modules import each other: its registry, not a layering
  return [c for c in out if not all(x.startswith("jaxnaf.envs") for x in c)]


def test_every_module_has_a_layer():
  for m in modules():
    layer(m)


def test_imports_point_down():
  assert upward(imports(modules())) == []


def test_no_import_cycle():
  assert cycles(imports(modules())) == []


def test_an_upward_import_is_caught(tmp_path):
  """A planted `from jaxnaf.training import trainer` in an algos module fails the rule."""
  mods = modules()
  planted = tmp_path / "replay.py"
  with open(mods["jaxnaf.algos.replay"]) as f:
    planted.write_text(f.read() + "\n\ndef _f():\n  from jaxnaf.training import trainer\n")
  graph = imports(dict(mods, **{"jaxnaf.algos.replay": str(planted)}))
  assert any(u.startswith("jaxnaf.algos.replay:") and "jaxnaf.training.trainer" in u
             for u in upward(graph))
  assert cycles(graph)  # trainer imports replay
