"""Time of one CUSUM detect_step (likelihoods under K_max contexts + W update + switch), per env step.

Measured inside a lax.scan over a stream of transitions, for 1 and 8 vmapped seeds, with every
library slot active (so a "new" detection recycles the LRU slot and the switch path is exercised).
The agent is an opaque stand-in pytree with about as many floats as a SAC state (2 x 256 nets,
twin Q, targets, Adam moments).
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp

from benchmarks import timed
from gmbcd_jax.buffers import Transition
from gmbcd_jax.detection import (CusumConfig, detect_step, library_init, record_transition,
                                 slot_init)
from gmbcd_jax.models.ensemble import EnsembleConfig, ensemble_init

PRESETS = {
    "thesis": dict(k_max=8, n_members=5, hidden=(200, 200, 200, 200), capacity=100_000,
                   steps=1000, agent_floats=800_000, repeats=5),
    "tiny": dict(k_max=3, n_members=2, hidden=(8, 8), capacity=1000, steps=50, agent_floats=100,
                 repeats=2),
}
SEEDS = (1, 8)


def _library(key, ens_cfg: EnsembleConfig, p: dict):
    keys = jax.random.split(key, 2 * p["k_max"])
    agent = {"params": jnp.zeros(p["agent_floats"] // 2), "opt_state": jnp.zeros(p["agent_floats"] // 2)}
    slot = slot_init(ensemble_init(keys[0], ens_cfg), ensemble_init(keys[1], ens_cfg), agent,
                     p["capacity"], ens_cfg.obs_dim, ens_cfg.act_dim)
    lib = library_init(slot.replace(steps=jnp.int32(10 * p["steps"])), p["k_max"])
    cusum = jax.vmap(lambda k: ensemble_init(k, ens_cfg))(keys[p["k_max"]:])
    slots = lib.slots.replace(cusum_model=cusum)
    return lib.replace(slots=slots, active=jnp.ones(p["k_max"], bool), n_contexts=jnp.int32(p["k_max"]))


def _stream(key, ens_cfg: EnsembleConfig, n: int) -> Transition:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    obs = jax.random.normal(k1, (n, ens_cfg.obs_dim))
    return Transition(obs=obs, action=jax.random.uniform(k2, (n, ens_cfg.act_dim), minval=-1, maxval=1),
                      reward=jax.random.normal(k3, (n,)),
                      next_obs=obs + 0.1 * jax.random.normal(k4, (n, ens_cfg.obs_dim)))


def run(preset: str = "thesis") -> dict:
    p = PRESETS[preset]
    ens_cfg = EnsembleConfig(n_members=p["n_members"], hidden=p["hidden"])
    cfg = CusumConfig(k_max=p["k_max"], dataset_capacity=p["capacity"], min_steps=0,
                      full_library="recycle_lru")
    ens_cfg.validate()
    cfg.validate()
    params = cfg.params()
    fresh = jax.jit(lambda k: ensemble_init(k, ens_cfg))(jax.random.key(1))

    def scan(record: bool):
        def body(lib, xs):
            tr, t = xs
            lib, ev = detect_step(ens_cfg, lib, tr, fresh, t, params)
            return (record_transition(lib, tr) if record else lib), ev.switched

        def go(lib, stream):
            lib, switched = jax.lax.scan(body, lib, (stream, jnp.arange(p["steps"])))
            return lib.W, switched.sum()
        return go

    all_libs, all_streams = jax.jit(jax.vmap(lambda k: (_library(k, ens_cfg, p),
                                                         _stream(k, ens_cfg, p["steps"]))))(
        jax.random.split(jax.random.key(0), max(SEEDS)))
    out = {}
    for seeds in SEEDS:
        libs, streams = jax.tree.map(lambda x: x[:seeds], (all_libs, all_streams))
        for record in (False, True):
            fn = jax.jit(jax.vmap(scan(record)))
            name = "detect_and_record" if record else "detect_step"
            seconds = timed(fn, libs, streams, max_s=float("inf"), repeats=p["repeats"])
            out[f"{name}_us_seeds{seeds}"] = 1e6 * seconds / p["steps"]
        switches = float(fn(libs, streams)[1].mean())
        out[f"switches_per_1000_seeds{seeds}"] = switches * 1000 / p["steps"]
    return out


if __name__ == "__main__":
    import sys
    print(json.dumps(run(sys.argv[1] if len(sys.argv) > 1 else "thesis"), indent=1))
