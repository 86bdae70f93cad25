"""M2AC rollout generation and SAC update throughput.

run("thesis"): rollouts at the paper's sizes (B = 100000, H = 10, N = 5 members of 4 x 200, policy
2 x 256) per matmul precision and member dtype (VARIANTS), with the achieved TFLOP/s of the member
and policy MLPs against a large square matmul at the same precision and dtype; SAC updates
(2 x 256, batch 256, the trainer's batches from D_z and D_sim of 100000 rows each) inside a loop
of 1000 updates, for 1 and 8 vmapped seeds: sac_train (traced count) in chunks of
updates_per_chunk (the default) and one by one, and a lax.scan of sac_update (static count).
run("tiny"): CPU smoke test.
"""
from __future__ import annotations

import dataclasses
import json
import sys

import jax
import jax.numpy as jnp

from benchmarks import timed
from gmbcd_jax.agents.sac import SACConfig, sac_init, sac_train, sac_update
from gmbcd_jax.buffers import RingBuffer, Transition, buffer_sample_mixed
from gmbcd_jax.models.ensemble import EnsembleConfig, ensemble_init
from gmbcd_jax.rollouts.m2ac import M2ACConfig, m2ac_rollout

# rollout variants: (name, jax.default_matmul_precision, M2ACConfig.model_dtype)
VARIANTS = (("default", None, "float32"), ("tensorfloat32", "tensorfloat32", "float32"),
            ("bf16matmul", "bfloat16", "float32"), ("bf16model", None, "bfloat16"))
SAC_VARIANTS = ("train", "train_chunk1", "scan")  # sac_train chunked (the default), one by one; a static scan
PRESETS = {
    "thesis": dict(n_starts=100_000, horizon=10, n_members=5, model_hidden=(200,) * 4,
                   sac_hidden=(256, 256), batch_size=256, data_size=60_000, d_sim=100_000,
                   n_updates=1000, seeds=(1, 8), matmul_n=8192, repeats=10, variants=VARIANTS,
                   sac_variants=SAC_VARIANTS),
    "tiny": dict(n_starts=1000, horizon=2, n_members=3, model_hidden=(16, 16), sac_hidden=(16, 16),
                 batch_size=32, data_size=500, d_sim=2000, n_updates=20, seeds=(1, 2), matmul_n=256,
                 sac_variants=SAC_VARIANTS,
                 repeats=2, variants=VARIANTS[::3]),
}
OBS_DIM, ACT_DIM = 17, 6


def _random_buffer(key, capacity: int) -> RingBuffer:
    k = jax.random.split(key, 4)
    data = Transition(obs=jax.random.normal(k[0], (capacity, OBS_DIM)),
                      action=jax.random.uniform(k[1], (capacity, ACT_DIM), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (capacity,)),
                      next_obs=jax.random.normal(k[3], (capacity, OBS_DIM)))
    return RingBuffer(data=data, ptr=jnp.int32(0), count=jnp.int32(capacity))


def _mlp_flops(sizes) -> int:
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def rollout_case(p: dict, model_dtype: str = "float32"):
    """(fn, args, flops per call): one M2AC rollout call of one seed (its ensemble, policy and
    start buffer)."""
    ens = EnsembleConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, n_members=p["n_members"],
                         hidden=p["model_hidden"])
    sac = SACConfig(hidden=p["sac_hidden"])
    m2ac = M2ACConfig(n_starts=p["n_starts"], horizon=p["horizon"], model_dtype=model_dtype)
    for cfg in (ens, m2ac, sac):
        cfg.validate()

    def one(k):
        k = jax.random.split(k, 4)
        return (ensemble_init(k[0], ens), sac_init(k[1], sac, OBS_DIM, ACT_DIM).policy_params,
                _random_buffer(k[2], p["data_size"]), k[3])

    per_sample = (ens.n_members * _mlp_flops((ens.in_dim, *ens.hidden, 2 * ens.out_dim))
                  + _mlp_flops((OBS_DIM, *sac.hidden, 2 * ACT_DIM)))
    flops = p["horizon"] * p["n_starts"] * per_sample
    fn = lambda m, pp, d, k: m2ac_rollout(ens, m2ac, sac, m, pp, d, k)
    return fn, one(jax.random.key(0)), flops


def _bench_rollouts(p: dict, out: dict) -> None:
    n = p["matmul_n"]
    a = jax.random.normal(jax.random.key(3), (n, n))
    for name, precision, model_dtype in p["variants"]:
        fn, args, flops = rollout_case(p, model_dtype)
        with jax.default_matmul_precision(precision):
            s = timed(jax.jit(fn), *args, max_s=float("inf"), repeats=p["repeats"])
            x = a.astype(jnp.bfloat16) if model_dtype == "bfloat16" else a
            mm = timed(jax.jit(lambda x: x @ x), x, max_s=float("inf"), repeats=p["repeats"])
        out["rollout_gflop_per_call"] = flops / 1e9
        out[f"rollout_ms_{name}"] = 1e3 * s
        out[f"rollout_tflops_{name}"] = flops / s / 1e12
        out[f"matmul{n}_tflops_{name}"] = 2 * n ** 3 / mm / 1e12


def sac_case(p: dict, seeds: int, name: str, n: int):
    """(fn, args): SAC variant `name` (SAC_VARIANTS) running n updates for `seeds` vmapped seeds
    (one seed unbatched) on the trainer's batches from D_z and D_sim at real_ratio 0."""
    cfg = SACConfig(hidden=p["sac_hidden"], batch_size=p["batch_size"])
    cfg.validate()

    def sampler(real, sim):
        return lambda k: buffer_sample_mixed(real, sim, k, cfg.batch_size, jnp.float32(0.0))

    def train(c):  # count traced
        return lambda state, real, sim, key, count: sac_train(c, state, key, count, sampler(real, sim))

    def scan(state, real, sim, key, count):  # n static; count unused
        del count

        def body(state, k):
            k_batch, k_update = jax.random.split(k)
            return sac_update(cfg, state, sampler(real, sim)(k_batch), k_update)
        return jax.lax.scan(body, state, jax.random.split(key, n))

    variants = {"train": lambda: train(cfg),
                "train_chunk1": lambda: train(dataclasses.replace(cfg, updates_per_chunk=1)),
                "scan": lambda: scan}
    keys = jax.random.split(jax.random.key(seeds), seeds)
    states = jax.vmap(lambda k: sac_init(k, cfg, OBS_DIM, ACT_DIM))(keys)
    real = jax.vmap(lambda k: _random_buffer(k, p["d_sim"]))(keys)
    sim = jax.vmap(lambda k: _random_buffer(jax.random.fold_in(k, 1), p["d_sim"]))(keys)
    args = (states, real, sim, keys, jnp.full((seeds,), n, jnp.int32))
    fn = variants[name]()
    if seeds == 1:
        return fn, jax.tree.map(lambda x: x[0], args)
    return jax.vmap(fn), args


def _bench_sac(p: dict, out: dict) -> None:
    n = p["n_updates"]
    for seeds in p["seeds"]:
        for name in p["sac_variants"]:
            fn, args = sac_case(p, seeds, name, n)
            s = timed(jax.jit(fn), *args, max_s=float("inf"), repeats=max(1, p["repeats"] // 2))
            out[f"sac_{name}_us_per_update_{seeds}seed"] = 1e6 * s / n


def run(preset: str = "thesis") -> dict:
    p = PRESETS[preset]
    out = {"preset": preset, "device": jax.devices()[0].device_kind, "jax": jax.__version__}
    _bench_rollouts(p, out)
    _bench_sac(p, out)
    return out


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1] if len(sys.argv) > 1 else "thesis"), indent=1))
