"""Fixed-capacity ring buffers of transitions with a valid count (datasets D_z, D_sim)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array


@struct.dataclass
class RingBuffer:
    data: Transition  # every leaf has leading axis `capacity`
    ptr: jax.Array    # next write position
    count: jax.Array  # number of valid entries (<= capacity)

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def transition_zeros(obs_dim: int, act_dim: int, batch: tuple[int, ...] = ()) -> Transition:
    return Transition(obs=jnp.zeros(batch + (obs_dim,)), action=jnp.zeros(batch + (act_dim,)),
                      reward=jnp.zeros(batch), next_obs=jnp.zeros(batch + (obs_dim,)))


def buffer_init(capacity: int, obs_dim: int, act_dim: int) -> RingBuffer:
    return RingBuffer(data=transition_zeros(obs_dim, act_dim, (capacity,)),
                      ptr=jnp.int32(0), count=jnp.int32(0))


def buffer_add(buf: RingBuffer, item: Transition) -> RingBuffer:
    """Appends one transition, overwriting the oldest when full."""
    data = jax.tree.map(lambda d, x: d.at[buf.ptr].set(x), buf.data, item)
    cap = buf.capacity
    return RingBuffer(data=data, ptr=(buf.ptr + 1) % cap, count=jnp.minimum(buf.count + 1, cap))


def buffer_add_batch(buf: RingBuffer, items: Transition, n: jax.Array | None = None) -> RingBuffer:
    """Appends a batch in order; only the last `capacity` items survive a batch larger than the buffer.

    n (traced, batches no larger than the buffer): append only the first n items."""
    cap = buf.capacity
    size = jax.tree.leaves(items)[0].shape[0]
    if n is not None:
        if size > cap:
            raise ValueError(f"a batch of {size} rows with a traced count needs a buffer of at least "
                             f"that many rows (capacity {cap})")
        n = jnp.clip(jnp.asarray(n, jnp.int32), 0, size)
        idx = jnp.where(jnp.arange(size) < n, (buf.ptr + jnp.arange(size)) % cap, cap)  # cap: dropped
        data = jax.tree.map(lambda d, x: d.at[idx].set(x, mode="drop"), buf.data, items)
        return RingBuffer(data=data, ptr=(buf.ptr + n) % cap, count=jnp.minimum(buf.count + n, cap))
    skipped = max(size - cap, 0)
    items = jax.tree.map(lambda x: x[skipped:], items)
    idx = (buf.ptr + skipped + jnp.arange(size - skipped)) % cap
    data = jax.tree.map(lambda d, x: d.at[idx].set(x), buf.data, items)
    return RingBuffer(data=data, ptr=(buf.ptr + size) % cap, count=jnp.minimum(buf.count + size, cap))


def buffer_sample(buf: RingBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample with replacement from the valid entries (requires count > 0)."""
    idx = valid_index(buf, jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.count, 1)))
    return jax.tree.map(lambda d: d[idx], buf.data)


def buffer_sample_mixed(real: RingBuffer, sim: RingBuffer, key: jax.Array, batch_size: int,
                        real_share: jax.Array) -> Transition:
    """A batch whose rows come from `real` with probability real_share, else from `sim`."""
    k_real, k_sim, k_mix = jax.random.split(key, 3)
    take_real = jax.random.uniform(k_mix, (batch_size,)) < real_share
    return jax.tree.map(lambda r, s: jnp.where(take_real.reshape((-1,) + (1,) * (r.ndim - 1)), r, s),
                        buffer_sample(real, k_real, batch_size), buffer_sample(sim, k_sim, batch_size))


def valid_index(buf: RingBuffer, i: jax.Array) -> jax.Array:
    """Maps i in [0, count) (0 = oldest) to its storage position: the valid entries are the
    count positions before ptr, also after a clear or a drop."""
    return (buf.ptr - buf.count + i) % buf.capacity


def recent_indices(buf: RingBuffer, m: int) -> tuple[jax.Array, jax.Array]:
    """Storage positions of the m most recent entries (oldest first) and their validity mask (D_sub)."""
    age = m - jnp.arange(m)  # 1 = newest
    idx = (buf.ptr - age) % buf.capacity
    return idx, age <= buf.count


def buffer_clear(buf: RingBuffer, pred: jax.Array | bool = True) -> RingBuffer:
    """Empties the buffer where pred holds (the storage is kept; later writes go on from ptr)."""
    return buf.replace(count=jnp.where(pred, 0, buf.count))


def buffer_drop_last(buf: RingBuffer, n: jax.Array) -> RingBuffer:
    """Forgets the n most recent entries (the ones recorded just before a detected change)."""
    n = jnp.minimum(n, buf.count)
    return buf.replace(ptr=(buf.ptr - n) % buf.capacity, count=buf.count - n)
