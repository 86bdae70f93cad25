"""Ensemble training speed: one gradient step, and convergence fits on D_sub and on D.

Data: a fixed random teacher network plus heteroscedastic noise (HalfCheetah's sizes).
"Warm" fits start from a fit on the previous data, as in a run: the previous rows plus F new ones
(F = 250 for D_sub of 4096 rows, F = 500 for D of 60000 rows in a capacity-100000 buffer).
Times are medians over repeats after a warm-up, in seconds unless the key says ms.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gmbcd_jax.buffers import Transition
from gmbcd_jax.models.ensemble import EnsembleConfig, ensemble_init, model_inputs
from gmbcd_jax.models.training import FitConfig, ensemble_loss, make_fit

PRESETS = {
    "thesis": dict(obs_dim=17, act_dim=6, n_members=5, hidden=(200,) * 4, batch=256,
                   sub_rows=4096, sub_new=250, all_rows=60000, all_new=500, capacity=100000,
                   batches=(512, 1024), layouts=(1, 4, 64, 0), seeds=4, repeats=3,
                   max_epochs=100),
    "thesis_quick": dict(obs_dim=17, act_dim=6, n_members=5, hidden=(200,) * 4, batch=256,
                         sub_rows=4096, sub_new=250, all_rows=60000, all_new=500,
                         capacity=100000, batches=(1024,), layouts=(1, 0), seeds=4, repeats=1,
                         max_epochs=100),
    "tiny": dict(obs_dim=3, act_dim=2, n_members=3, hidden=(16, 16), batch=32,
                 sub_rows=256, sub_new=16, all_rows=600, all_new=32, capacity=1000,
                 batches=(64,), layouts=(0,), seeds=2, repeats=2, max_epochs=20),
}


def _median_time(fn, repeats):
    """(median seconds of fn() over repeats after one warm-up call, the warm-up's output)."""
    result = jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), result


def _teacher(p):
    """Sampler of transitions from a fixed random smooth dynamics with input-dependent noise."""
    k1, k2, k3 = jax.random.split(jax.random.key(1234), 3)
    d_in, d_out = p["obs_dim"] + p["act_dim"], p["obs_dim"] + 1
    w1 = jax.random.normal(k1, (d_in, 64)) / jnp.sqrt(d_in)
    w2 = jax.random.normal(k2, (64, d_out)) / 8.0
    v = jax.random.normal(k3, (d_in, d_out)) / jnp.sqrt(d_in)

    def sample(key, n):
        ks, ka, ke = jax.random.split(key, 3)
        obs = jax.random.normal(ks, (n, p["obs_dim"]))
        act = jax.random.uniform(ka, (n, p["act_dim"]), minval=-1, maxval=1)
        x = model_inputs(obs, act)
        y = jnp.tanh(x @ w1) @ w2 + 0.05 * jnp.exp(0.5 * jnp.tanh(x @ v)) * jax.random.normal(
            ke, (n, d_out))
        return Transition(obs=obs, action=act, reward=y[:, -1], next_obs=obs + y[:, :-1])
    return sample


def _rows(data, mask_rows, capacity):
    """Pads data to `capacity` rows (zeros) and returns it with the validity mask."""
    n = jax.tree.leaves(data)[0].shape[0]
    pad = jax.tree.map(lambda a: jnp.concatenate([a, jnp.zeros((capacity - n,) + a.shape[1:])]),
                       data)
    return pad, jnp.arange(capacity) < mask_rows


def _grad_step_times(ens_cfg, fit_cfg, state, p):
    opt = optax.adam(fit_cfg.lr)
    b, n = p["batch"], ens_cfg.n_members
    key = jax.random.key(0)
    x = jax.random.normal(key, (n, b, ens_cfg.in_dim))
    y = jax.random.normal(jax.random.fold_in(key, 1), (n, b, ens_cfg.out_dim))
    w = jnp.ones(b)

    def step(params, opt_state, x, y):
        grads, _ = jax.grad(lambda q: ensemble_loss(ens_cfg, fit_cfg, q, state.normalizer,
                                                    x, y, w), has_aux=True)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    one = jax.jit(step)
    many = jax.jit(lambda params, o: jax.lax.scan(
        lambda c, _: (step(*c, x, y), None), (params, o), None, length=100)[0])
    o0 = opt.init(state.params)
    return {
        "grad_step_b%d_ms" % b: 1e3 * _median_time(lambda: one(state.params, o0, x, y),
                                                   10 * p["repeats"])[0],
        "grad_step_b%d_in_scan_ms" % b: 1e3 * _median_time(lambda: many(state.params, o0),
                                                           p["repeats"])[0] / 100,
    }


def datasets(p: dict) -> dict:
    """{"sub", "all"}: ((previous data, mask), (current data, mask)), current = previous + F new rows."""
    sample = _teacher(p)
    sub_prev = sample(jax.random.key(1), p["sub_rows"])
    sub_cur = jax.tree.map(lambda a, b: jnp.concatenate([a[p["sub_new"]:], b]), sub_prev,
                           sample(jax.random.key(2), p["sub_new"]))
    all_prev = sample(jax.random.key(3), p["all_rows"] - p["all_new"])
    all_cur = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), all_prev,
                           sample(jax.random.key(4), p["all_new"]))
    return {"sub": (_rows(sub_prev, p["sub_rows"], p["sub_rows"]),
                    _rows(sub_cur, p["sub_rows"], p["sub_rows"])),
            "all": (_rows(all_prev, p["all_rows"] - p["all_new"], p["capacity"]),
                    _rows(all_cur, p["all_rows"], p["capacity"]))}


def ensemble_config(p: dict) -> EnsembleConfig:
    """The ensemble of preset p."""
    return EnsembleConfig(obs_dim=p["obs_dim"], act_dim=p["act_dim"], n_members=p["n_members"],
                          hidden=p["hidden"])


def run(preset: str = "thesis") -> dict:
    p = PRESETS[preset]
    ens_cfg = ensemble_config(p)
    base = FitConfig(batch_size=p["batch"], max_epochs=p["max_epochs"])
    init = jax.jit(ensemble_init, static_argnums=1)(jax.random.key(0), ens_cfg)
    out = {"device": jax.devices()[0].device_kind, "preset": preset}
    out.update(_grad_step_times(ens_cfg, base, init, p))

    cases = datasets(p)
    fits = {}

    def jitted_fit(fit_cfg):
        if fit_cfg not in fits:
            fits[fit_cfg] = jax.jit(make_fit(ens_cfg, fit_cfg))
        return fits[fit_cfg]

    warm = {name: jitted_fit(base)(jax.random.key(5), init, *prev)[0]
            for name, (prev, _) in cases.items()}

    def measure(tag, fit_cfg, name, start):
        fit = jitted_fit(fit_cfg)
        data, mask = cases[name][1]
        state = warm[name] if start == "warm" else init
        key = jax.random.key(6)
        secs, (_, info) = _median_time(lambda: fit(key, state, data, mask), p["repeats"])
        epochs = int(info.epochs)
        rows = p["sub_rows"] if name == "sub" else p["all_rows"]
        t = f"{tag}fit_{rows}_{start}"
        out.update({f"{t}_s": secs, f"{t}_epochs": epochs,
                    f"{t}_per_epoch_ms": 1e3 * secs / max(epochs, 1),
                    f"{t}_holdout_nll": float(info.holdout_nll.mean())})
        print(t, f"{secs:.4f}s", epochs, file=sys.stderr, flush=True)

    for name in ("sub", "all"):
        for start in ("warm", "cold"):
            measure("", base, name, start)

    # vmap over seeds (as the trainer runs them), warm; each seed stops on its own epoch
    fit_v = jax.jit(jax.vmap(make_fit(ens_cfg, base), in_axes=(0, None, None, None)))
    keys = jax.random.split(jax.random.key(7), p["seeds"])
    for name in ("sub", "all"):
        rows = p["sub_rows"] if name == "sub" else p["all_rows"]
        secs, (_, info) = _median_time(lambda: fit_v(keys, warm[name], *cases[name][1]),
                                       p["repeats"])
        t = f"fit_{rows}_warm_vmap{p['seeds']}"
        out.update({f"{t}_s": secs, f"{t}_max_epochs": int(info.epochs.max())})
        print(t, f"{secs:.4f}s", info.epochs, file=sys.stderr, flush=True)

    # epoch layout (scan_batches: minibatches per static scan; 0 = a whole epoch sized from R)
    for layout in p["layouts"]:
        measure(f"l{layout}_", dataclasses.replace(base, scan_batches=layout), "all", "warm")
    # batch size, same stopping rule
    for b in p["batches"]:
        cfg = dataclasses.replace(base, batch_size=b)
        for name, start in (("sub", "warm"), ("all", "warm"), ("all", "cold")):
            measure(f"b{b}_", cfg, name, start)
    return out


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1] if len(sys.argv) > 1 else "thesis"), indent=1))
