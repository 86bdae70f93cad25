"""The context library (mixture model) of fixed capacity K_max, held as stacked arrays (thesis §5.2).

Slot k holds context k's rollout ensemble, CUSUM ensemble, agent state and dataset D_k. Slots are
filled in order 0, 1, ...; `active` marks the ones in use and `z` is the live one. Every operation is
array updates (no Python control flow on traced values), so it works under jit and vmap.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from gmbcd_jax.buffers import RingBuffer, Transition, buffer_drop_last, buffer_init
from gmbcd_jax.detection.cusum import (CusumParams, context_log_likelihoods, cusum_decide,
                                       cusum_gate, cusum_statistics, running_mean)
from gmbcd_jax.models.ensemble import EnsembleConfig, EnsembleState


@struct.dataclass
class ContextSlot:
    rollout_model: EnsembleState  # p_theta_z, trained on D_sub
    cusum_model: EnsembleState    # p^C_theta_z, trained on all of D_z
    agent: Any                    # the context's SAC state (opaque pytree)
    data: RingBuffer              # D_z
    steps: jax.Array              # real samples collected in this context
    since_train: jax.Array        # real samples since the context's last model training
    schedule_start: jax.Array     # the context's schedule counter at its start (counter = this + steps)


@struct.dataclass
class Library:
    slots: ContextSlot        # every leaf has a leading K_max axis
    active: jax.Array         # [K_max] bool, slots in use
    z: jax.Array              # live slot
    n_contexts: jax.Array     # K, slots in use
    last_used: jax.Array      # [K_max] global step when each context was last entered or left
    W: jax.Array              # [K_max + 1] CUSUM statistics, last = "new"
    resid_mean: jax.Array     # [D] running mean of the live model's standardized residuals (reset with W)
    n_switches: jax.Array
    n_new: jax.Array
    n_recalls: jax.Array
    n_full_events: jax.Array  # "new" detections met by a full library

    @property
    def k_max(self) -> int:
        return self.active.shape[-1]


@struct.dataclass
class DetectionEvent:
    """What one detect_step did (all scalars)."""
    detected: jax.Array      # max W crossed h
    switched: jax.Array      # the live context changed
    target: jax.Array        # CUSUM target (K_max = "new"), z when nothing was detected
    was_new: jax.Array       # the switch created a context
    full: jax.Array          # a "new" detection met a full library
    max_W: jax.Array         # max W after this step's update, before any reset
    gate_open: jax.Array
    disagreement: jax.Array  # live CUSUM ensemble's disagreement at X


def slot_init(rollout_model: EnsembleState, cusum_model: EnsembleState, agent: Any, capacity: int,
              obs_dim: int, act_dim: int) -> ContextSlot:
    """A context with an empty dataset of the given capacity."""
    return ContextSlot(rollout_model=rollout_model, cusum_model=cusum_model, agent=agent,
                       data=buffer_init(capacity, obs_dim, act_dim), steps=jnp.int32(0),
                       since_train=jnp.int32(0), schedule_start=jnp.int32(0))


def library_init(slot0: ContextSlot, k_max: int) -> Library:
    """A library whose only context (slot 0, live) is slot0; the other slots hold copies, inactive."""
    slots = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x)[None], k_max, axis=0), slot0)
    zero = jnp.int32(0)
    return Library(slots=slots, active=jnp.arange(k_max) == 0, z=zero, n_contexts=jnp.int32(1),
                   last_used=jnp.zeros(k_max, jnp.int32), W=jnp.zeros(k_max + 1, jnp.float32),
                   resid_mean=jnp.zeros(slot0.data.data.obs.shape[-1] + 1, jnp.float32),
                   n_switches=zero, n_new=zero, n_recalls=zero, n_full_events=zero)


def live_slot(lib: Library) -> ContextSlot:
    return jax.tree.map(lambda x: x[lib.z], lib.slots)


def set_live_slot(lib: Library, slot: ContextSlot) -> Library:
    return set_live_fields(lib, **{f.name: getattr(slot, f.name) for f in dataclasses.fields(slot)})


def set_live_fields(lib: Library, **fields) -> Library:
    """The live slot's named fields set to the given values; the others are left untouched (a
    field left out is not written at all: under a `lax.cond`, a branch that writes the datasets
    back makes XLA copy them on every call of the branch that does not)."""
    put = lambda xs, x: xs.at[lib.z].set(x)
    return lib.replace(slots=lib.slots.replace(
        **{k: jax.tree.map(put, getattr(lib.slots, k), v) for k, v in fields.items()}))


def record_transition(lib: Library, item: Transition) -> Library:
    """Appends a real transition to the live context's dataset D_z (Algorithm 1, last line)."""
    z, s = lib.z, lib.slots
    ptr, count = s.data.ptr[z], s.data.count[z]
    cap = jax.tree.leaves(s.data.data)[0].shape[1]
    ring = RingBuffer(data=jax.tree.map(lambda d, x: d.at[z, ptr].set(x), s.data.data, item),
                      ptr=s.data.ptr.at[z].set((ptr + 1) % cap),
                      count=s.data.count.at[z].set(jnp.minimum(count + 1, cap)))
    return lib.replace(slots=s.replace(data=ring, steps=s.steps.at[z].add(1),
                                       since_train=s.since_train.at[z].add(1)))


def switch_context(lib: Library, target, fresh_cusum_model: EnsembleState, t,
                   params: CusumParams, schedule_start=0) -> Library:
    """Makes `target` live (K_max = a new context); target == z changes nothing.

    Any switch drops the last n_drop transitions of the old context's dataset (at most those it
    recorded since it last became live, one a step: older ones cannot be the new context's) and
    resets W and the residuals' running mean.
    A new context takes the next free slot (or, full with "recycle_lru", the least recently used
    non-live one) with copies of the live rollout model and agent, the given fresh CUSUM model, an
    empty dataset, zero sample counters and its schedule counter at `schedule_start`; a known
    context becomes live unchanged. A "new" target with a
    full library and "stay" keeps z and the datasets, resets W and counts a full event.
    """
    k_max = lib.k_max
    old, s = lib.z, lib.slots
    idx = jnp.arange(k_max)
    requested = target != old
    want_new = target == k_max
    full = lib.n_contexts >= k_max
    full_event = requested & want_new & full
    if params.full_library == "stay":
        do = requested & ~full_event
        free = lib.n_contexts
    else:
        do = requested
        lru = jnp.argmin(jnp.where(lib.active & (idx != old), lib.last_used, jnp.iinfo(jnp.int32).max))
        free = jnp.where(full, lru, lib.n_contexts)
    is_new = do & want_new
    dest = jnp.where(want_new, free, target).astype(jnp.int32)
    new_z = jnp.where(do, dest, old)

    write = jnp.where(is_new, dest, k_max)  # k_max is out of range: the write is dropped

    def put(xs, x):
        return xs.at[write].set(x, mode="drop")

    t = jnp.asarray(t, jnp.int32)
    since_entry = t - lib.last_used[old]  # rows the old context recorded since it became live
    n_drop = jnp.where(do & (idx == old), jnp.minimum(params.n_drop, since_entry), 0)
    dropped = jax.vmap(buffer_drop_last)(s.data, n_drop)
    data = dropped.replace(ptr=put(dropped.ptr, 0), count=put(dropped.count, 0))
    slots = ContextSlot(
        rollout_model=jax.tree.map(lambda xs: put(xs, xs[old]), s.rollout_model),
        cusum_model=jax.tree.map(put, s.cusum_model, fresh_cusum_model),
        agent=jax.tree.map(lambda xs: put(xs, xs[old]), s.agent),
        data=data, steps=put(s.steps, 0), since_train=put(s.since_train, 0),
        schedule_start=put(s.schedule_start, jnp.asarray(schedule_start, jnp.int32)))

    last_used = lib.last_used.at[jnp.where(do, old, k_max)].set(t, mode="drop")
    last_used = last_used.at[jnp.where(do, new_z, k_max)].set(t, mode="drop")
    return lib.replace(
        slots=slots, active=put(lib.active, True), z=new_z,
        n_contexts=lib.n_contexts + (is_new & ~full), last_used=last_used,
        W=jnp.where(do | full_event, jnp.zeros_like(lib.W), lib.W),
        resid_mean=jnp.where(do | full_event, jnp.zeros_like(lib.resid_mean), lib.resid_mean),
        n_switches=lib.n_switches + do, n_new=lib.n_new + is_new,
        n_recalls=lib.n_recalls + (do & ~want_new), n_full_events=lib.n_full_events + full_event)


def detect_step(ens_cfg: EnsembleConfig, lib: Library, transition: Transition,
                fresh_cusum_model: EnsembleState, t, params: CusumParams,
                schedule_start=0) -> tuple[Library, DetectionEvent]:
    """CUSUM for one real transition: likelihoods, gates, W update, maybe a switch (Algorithm 1).

    fresh_cusum_model becomes the CUSUM ensemble of a context created by this step (e.g. a spare
    ensemble_init the caller re-draws after event.was_new), schedule_start its schedule counter's
    start (switch_context). The transition itself is not recorded:
    call record_transition after this, so that it lands in the context now live.
    """
    tr, z = transition, lib.z
    loglik_known, loglik_new, disagreement, resid = context_log_likelihoods(
        ens_cfg, lib.slots.cusum_model, tr.obs, tr.action, tr.reward, tr.next_obs, z, params,
        lib.resid_mean)
    gate_open = cusum_gate(lib.slots.steps[z], disagreement, params)
    W = cusum_statistics(lib.W, loglik_known, loglik_new, lib.active, z, gate_open, params)
    W_reset, detected, target = cusum_decide(W, z, params.h)
    resid_mean = running_mean(lib.resid_mean, resid, params.new_tau, gate_open)
    new = switch_context(lib.replace(W=W_reset, resid_mean=resid_mean), target, fresh_cusum_model, t,
                         params, schedule_start)
    return new, DetectionEvent(detected=detected, switched=new.n_switches > lib.n_switches,
                               target=target, was_new=new.n_new > lib.n_new,
                               full=new.n_full_events > lib.n_full_events, max_W=jnp.max(W),
                               gate_open=gate_open, disagreement=disagreement)


def oracle_switch(lib: Library, slot_truth: jax.Array, truth, fresh_cusum_model: EnsembleState, t,
                  params: CusumParams, schedule_start=0) -> tuple[Library, DetectionEvent, jax.Array]:
    """Perfect detection (cusum.oracle): on a change of the true context id `truth`, switch to the
    slot that holds it, or to a new slot on its first visit (switch_context's rules, a full
    library included, with n_drop 0: every transition recorded belongs to the context it went
    to). slot_truth [K_max] is each slot's true id (-1: none); returns it updated."""
    k_max, z = lib.k_max, lib.z
    known = (slot_truth == truth) & lib.active
    target = jnp.where(slot_truth[z] == truth, z, jnp.where(known.any(), jnp.argmax(known), k_max))
    new = switch_context(lib.replace(W=jnp.zeros_like(lib.W)), target, fresh_cusum_model, t,
                         params.replace(n_drop=jnp.zeros_like(params.n_drop)), schedule_start)
    was_new = new.n_new > lib.n_new
    slot_truth = slot_truth.at[jnp.where(was_new, new.z, k_max)].set(truth, mode="drop")
    zero = jnp.float32(0.0)
    return new, DetectionEvent(detected=target != z, switched=new.n_switches > lib.n_switches,
                               target=target.astype(jnp.int32), was_new=was_new,
                               full=new.n_full_events > lib.n_full_events, max_W=zero,
                               gate_open=jnp.bool_(False), disagreement=zero), slot_truth
