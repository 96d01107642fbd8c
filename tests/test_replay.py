"""The ring buffer: wrap-around, sampling only written slots, valid=False, add_batch, jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tree_equal

from jaxnaf.algos import replay
from jaxnaf.algos.replay import Transition


def item(i):
  """A small pytree transition tagged with i (float, int and vector leaves)."""
  return {"a": jnp.asarray(float(i), jnp.float32), "v": jnp.full((2,), i, jnp.int32)}


def items(values):
  return {"a": jnp.asarray(values, jnp.float32),
          "v": jnp.repeat(jnp.asarray(values, jnp.int32)[:, None], 2, axis=1)}


add = jax.jit(replay.add)
add_batch = jax.jit(replay.add_batch)
sample = jax.jit(replay.sample, static_argnums=2)


def test_init_shapes_and_dtypes():
  example = Transition(x=jnp.zeros(3), u=jnp.zeros(2), r=jnp.zeros(()), x_next=jnp.zeros(3),
                       terminal=jnp.zeros(()), t=jnp.zeros((), jnp.int32))
  st = replay.init(7, example)
  assert replay.capacity(st) == 7
  assert st.data.x.shape == (7, 3) and st.data.u.shape == (7, 2) and st.data.r.shape == (7,)
  assert st.data.t.dtype == jnp.int32 and st.data.x.dtype == jnp.float32
  assert int(st.position) == 0 and int(st.size) == 0


def test_wraps_around():
  st = replay.init(5, item(0))
  positions, sizes = [], []
  for i in range(1, 8):  # 7 items into 5 slots
    st = add(st, item(i))
    positions.append(int(st.position))
    sizes.append(int(st.size))
  assert positions == [1, 2, 3, 4, 0, 1, 2]
  assert sizes == [1, 2, 3, 4, 5, 5, 5]
  # Slots 0, 1 were overwritten by items 6, 7; 2..4 still hold 3..5.
  np.testing.assert_array_equal(np.asarray(st.data["a"]), [6, 7, 3, 4, 5])
  np.testing.assert_array_equal(np.asarray(st.data["v"]), [[6, 6], [7, 7], [3, 3], [4, 4],
                                                          [5, 5]])
  assert sorted(np.asarray(st.data["a"]).tolist()) == [3, 4, 5, 6, 7]  # the last 5


def test_sample_only_written_slots():
  st = replay.init(100, item(0))
  for marker in (7, 8, 9):
    st = add(st, item(marker))
  batch = sample(st, jax.random.key(0), 1000)
  a, v = np.asarray(batch["a"]), np.asarray(batch["v"])
  assert a.shape == (1000,) and v.shape == (1000, 2)
  assert set(a.tolist()) == {7.0, 8.0, 9.0}  # never an unwritten (zero) slot; all three
  np.testing.assert_array_equal(v[:, 0], a.astype(np.int32))  # leaves stay aligned
  counts = np.array([np.sum(a == m) for m in (7, 8, 9)])
  assert np.all(np.abs(counts - 1000 / 3) < 70)  # uniform over the written slots


def test_sample_full_buffer_covers_every_slot():
  st = add_batch(replay.init(10, item(0)), items(np.arange(1, 11)))
  a = np.asarray(sample(st, jax.random.key(1), 2000)["a"])
  assert set(a.tolist()) == set(range(1, 11))


def test_add_invalid_is_a_noop():
  st = replay.init(5, item(0))
  st = add(st, item(1))
  st = add(st, item(2))
  same = add(st, item(99), False)
  assert tree_equal(same, st)
  same = add(st, item(99), jnp.asarray(False))
  assert tree_equal(same, st)
  moved = add(st, item(99), jnp.asarray(True))
  assert int(moved.position) == 3 and int(moved.size) == 3
  assert float(moved.data["a"][2]) == 99.0


def test_add_invalid_when_full_is_a_noop():
  st = add_batch(replay.init(3, item(0)), items([1, 2, 3]))
  same = add(st, item(99), False)
  assert tree_equal(same, st) and int(same.size) == 3 and int(same.position) == 0


@pytest.mark.parametrize("start,n", [(0, 5), (3, 4), (4, 1), (2, 3)])
def test_add_batch_matches_sequential_adds(start, n):
  st = replay.init(5, item(0))
  for i in range(start):
    st = add(st, item(100 + i))
  values = list(range(1, n + 1))
  seq = st
  for v in values:
    seq = add(seq, item(v))
  batched = add_batch(st, items(values))
  assert tree_equal(batched, seq)
  assert int(batched.position) == (start + n) % 5
  assert int(batched.size) == min(start + n, 5)


def test_add_batch_wraps():
  st = add_batch(replay.init(5, item(0)), items([1, 2, 3]))
  st = add_batch(st, items([4, 5, 6, 7]))
  np.testing.assert_array_equal(np.asarray(st.data["a"]), [6, 7, 3, 4, 5])
  assert int(st.position) == 2 and int(st.size) == 5


def test_add_batch_larger_than_capacity_raises():
  with pytest.raises(ValueError, match="exceed capacity"):
    replay.add_batch(replay.init(3, item(0)), items([1, 2, 3, 4]))


def test_under_jit_scan():
  """The trainer's use: adds with a traced `valid` flag inside a jitted scan, then sample."""

  @jax.jit
  def fill(st, values, valid):
    def body(s, xv):
      v, ok = xv
      return replay.add(s, {"a": v.astype(jnp.float32), "v": jnp.stack([v, v])}, ok), None
    return jax.lax.scan(body, st, (values, valid))[0]

  values = jnp.arange(1, 9, dtype=jnp.int32)
  valid = jnp.asarray([True, False, True, True, False, True, True, True])
  st = fill(replay.init(4, item(0)), values, valid)
  # Valid items: 1, 3, 4, 6, 7, 8 -> the last 4 in a ring of 4: slots [7, 8, 4, 6].
  np.testing.assert_array_equal(np.asarray(st.data["a"]), [7, 8, 4, 6])
  assert int(st.position) == 2 and int(st.size) == 4
  drawn = np.asarray(sample(st, jax.random.key(2), 500)["a"])
  assert set(drawn.tolist()) == {4.0, 6.0, 7.0, 8.0}


@pytest.mark.parametrize("start", [0, 3])
def test_masked_add_batch_packs_the_valid_items(start):
  st = replay.init(5, item(0))
  for i in range(start):
    st = add(st, item(100 + i))
  values, valid = [1, 2, 3, 4], [True, False, True, True]
  seq = st
  for v, ok in zip(values, valid):
    seq = add(seq, item(v), ok)
  batched = add_batch(st, items(values), jnp.asarray(valid))
  assert tree_equal(batched, seq)
  assert int(batched.size) == min(start + 3, 5)
