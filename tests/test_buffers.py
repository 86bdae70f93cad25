"""Ring buffers (D_z, D_sim) against a plain Python list model of the same ring."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmbcd_jax.buffers import (Transition, buffer_add, buffer_add_batch, buffer_clear,
                               buffer_drop_last, buffer_init, buffer_sample, recent_indices,
                               valid_index)

CAP = 7


def _items(ids):
    ids = jnp.asarray(ids, jnp.float32)
    return Transition(obs=ids[..., None], action=ids[..., None], reward=ids, next_obs=ids[..., None])


add = jax.jit(lambda b, i: buffer_add(b, _items(i)))
add_batch = jax.jit(lambda b, ids: buffer_add_batch(b, _items(ids)))
add_first = jax.jit(lambda b, ids, n: buffer_add_batch(b, _items(ids), n))
drop = jax.jit(buffer_drop_last)
clear = jax.jit(buffer_clear)


def _valid(buf):
    """The valid ids, oldest first, as the buffer's own index map reads them."""
    idx = valid_index(buf, jnp.arange(int(buf.count)))
    return np.asarray(buf.data.reward[idx]).astype(int).tolist()


def _replay(seed, n_ops=60):
    """A random sequence of add / add_batch (all rows or the first n) / drop / clear on the buffer
    and on a list."""
    rng = np.random.default_rng(seed)
    buf, ring, next_id = buffer_init(CAP, 1, 1), [], 1
    for _ in range(n_ops):
        op = rng.choice(["add", "batch", "first", "drop", "clear"], p=[0.3, 0.2, 0.2, 0.2, 0.1])
        if op == "add":
            buf, ring, next_id = add(buf, next_id), ring + [next_id], next_id + 1
        elif op == "batch":
            n = int(rng.choice([3, 10]))  # 10 > CAP: only the last CAP survive
            ids = list(range(next_id, next_id + n))
            buf, ring, next_id = add_batch(buf, jnp.asarray(ids)), ring + ids, next_id + n
        elif op == "first":  # a traced count of a 5-row batch
            n = int(rng.integers(0, 6))
            ids = list(range(next_id, next_id + 5))
            buf, ring, next_id = add_first(buf, jnp.asarray(ids), n), ring + ids[:n], next_id + 5
        elif op == "drop":
            n = int(rng.integers(0, 5))
            buf, ring = drop(buf, n), ring[:len(ring) - min(n, len(ring))]
        else:
            buf, ring = clear(buf), []
        ring = ring[-CAP:]
        yield op, buf, ring


@pytest.mark.parametrize("seed", range(4))
def test_valid_entries_and_recent_window_follow_the_list_model(seed):
    ops = set()
    for op, buf, ring in _replay(seed):
        ops.add(op)
        assert int(buf.count) == len(ring)
        assert _valid(buf) == ring, op
        for m in (3, CAP):
            idx, mask = recent_indices(buf, m)
            got = np.asarray(buf.data.reward[idx]).astype(int)[np.asarray(mask)].tolist()
            assert got == ring[-m:], (op, m)
    assert ops == {"add", "batch", "first", "drop", "clear"}


def test_samples_after_a_clear_come_only_from_rows_written_since():
    """D_sim emptied on a context switch, then partly refilled: no draw reads the old rows."""
    buf = add_batch(buffer_init(CAP, 1, 1), jnp.arange(1, 6))      # old context: ids 1-5
    buf = add_batch(clear(buf), jnp.asarray([11, 12, 13]))          # new context: 11-13
    assert int(buf.ptr) == 1 and int(buf.count) == 3                # the writes wrapped around
    draws = np.asarray(buffer_sample(buf, jax.random.key(0), 1000).reward).astype(int)
    assert set(draws) == {11, 12, 13}


def test_samples_after_a_drop_on_a_full_ring_skip_the_dropped_rows():
    buf = add_batch(buffer_init(CAP, 1, 1), jnp.arange(1, 11))      # full: ids 4-10
    buf = drop(buf, 2)                                               # forget 9, 10
    draws = np.asarray(buffer_sample(buf, jax.random.key(1), 2000).reward).astype(int)
    assert set(draws) == {4, 5, 6, 7, 8}
