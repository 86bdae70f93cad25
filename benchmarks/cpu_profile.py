"""Where a run's time goes (issue 34): each part's unit cost on this machine times the work a
finished run did, per 1000 env steps and phase of the schedule, beside the run's measured time.

Units are timed at the run's own config and batch (its seeds vmapped, as `make experiment` runs
them): an env step, a CUSUM detect step, a SAC update, one epoch of each fit at its rows, one
rollout step. The work comes from the run's episodes.csv (fits and their epochs, rollouts and
their horizon, SAC updates); the measured time from its timing.csv (the first chunk's compile
taken out by the steady chunks' rate). Unit costs measured alone miss what the trainer adds
around them (conds, the batch's union of periods), so "other" is measured minus their sum.

    python -m benchmarks.cpu_profile results/drift_leg/game_mbcd [--out profile.json]
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import timed
from gmbcd_jax.agents.sac import sac_init, sac_train
from gmbcd_jax.buffers import RingBuffer, Transition, buffer_sample
from gmbcd_jax.config import Config, from_dict
from gmbcd_jax.detection.library import detect_step, library_init, slot_init
from gmbcd_jax.envs.halfcheetah import EnvParams, NonStationaryHalfCheetah
from gmbcd_jax.models.ensemble import ensemble_init
from gmbcd_jax.models.training import make_fit
from gmbcd_jax.rollouts.m2ac import m2ac_rollout

PHASES = ((0, 5000), (5000, 20000), (20000, 30000), (30000, 60000))
PARTS = ("env", "detection", "fits", "rollouts", "sac")


def _buffer(key, cfg: Config, rows: int) -> RingBuffer:
    k = jax.random.split(key, 4)
    o, a = cfg.model.obs_dim, cfg.model.act_dim
    data = Transition(obs=jax.random.normal(k[0], (rows, o)), action=jax.random.uniform(k[1], (rows, a), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (rows,)), next_obs=jax.random.normal(k[3], (rows, o)))
    return RingBuffer(data=data, ptr=jnp.int32(0), count=jnp.int32(rows))


def units(cfg: Config, seeds: int, repeats: int = 3) -> dict:
    """Seconds per unit of each part for `seeds` vmapped runs of cfg (per run: divided by seeds)."""
    keys = jax.random.split(jax.random.key(0), seeds)
    vm = lambda f: jax.jit(jax.vmap(f))
    out = {}
    env = NonStationaryHalfCheetah(cfg.env)
    steps = 200

    def env_run(k):
        def f(s, a):
            s, info = env.step(s, a, EnvParams.default())
            return s, info.reward
        acts = jax.random.uniform(k, (steps, cfg.model.act_dim), minval=-1, maxval=1)
        return jax.lax.scan(f, env.reset(k), acts)[1].sum()
    out["env_step"] = timed(vm(env_run), keys, repeats=repeats, max_s=float("inf")) / steps / seeds
    sac_cfg, ens = cfg.sac, cfg.model
    real = jax.vmap(lambda k: _buffer(k, cfg, 20000))(keys)
    n_up = 64

    def sac(k, buf):
        state = sac_init(k, sac_cfg, ens.obs_dim, ens.act_dim)
        return sac_train(sac_cfg, state, k, jnp.int32(n_up), lambda kk: buffer_sample(buf, kk, sac_cfg.batch_size))[0]
    init_t = timed(vm(lambda k, b: sac_init(k, sac_cfg, ens.obs_dim, ens.act_dim)), keys, real, repeats=repeats, max_s=float("inf"))
    out["sac_update"] = max(timed(vm(sac), keys, real, repeats=repeats, max_s=float("inf")) - init_t, 0.0) / n_up / seeds
    if not cfg.uses_models:
        return out
    model = jax.vmap(lambda k: ensemble_init(k, ens))(keys)
    for name, rows in (("fit_epoch_sub", cfg.schedule.d_sub_size), ("fit_epoch_all", all_rows(cfg))):
        epochs = 3
        fit = make_fit(ens, dataclasses.replace(cfg.fit, max_epochs=epochs, patience=epochs + 1))
        cap = cfg.schedule.d_sub_size if name == "fit_epoch_sub" else cfg.cusum.dataset_capacity
        data = jax.vmap(lambda k: _buffer(k, cfg, cap).data)(keys)
        mask = jnp.broadcast_to(jnp.arange(cap) < rows, (seeds, cap))
        out[name] = timed(vm(lambda k, m, d, w: fit(k, m, d, w)), keys, model, data, mask, repeats=repeats, max_s=float("inf")) / epochs / seeds
    h = cfg.m2ac.horizon
    policy = jax.vmap(lambda k: sac_init(k, sac_cfg, ens.obs_dim, ens.act_dim).policy_params)(keys)

    def roll(m, p, b, k):  # a sum of every output, so that nothing is left out of the program
        kept, metrics = m2ac_rollout(ens, cfg.m2ac, sac_cfg, m, p, b, k, jnp.int32(h))
        return sum(x.sum() for x in jax.tree.leaves(kept)) + metrics["u_mean"]
    out["rollout_step"] = timed(vm(roll), model, policy, real, keys, repeats=repeats, max_s=float("inf")) / h / seeds
    if cfg.uses_detection:
        k_max = cfg.k_max
        lib = jax.vmap(lambda k, m: library_init(slot_init(m, m, {"x": jnp.zeros(1)}, 16, ens.obs_dim, ens.act_dim)
                                                 .replace(steps=jnp.int32(10 ** 6)), k_max))(keys, model)
        lib = lib.replace(active=jnp.ones((seeds, k_max), bool))
        params = cfg.cusum.params()
        stream = jax.vmap(lambda k: _buffer(k, cfg, steps).data)(keys)

        def det(lib, tr, m):  # the live context kept, every step's max W summed
            def body(l, x):
                new, ev = detect_step(ens, l, x, m, 0, params)
                return l.replace(W=jnp.where(ev.switched, l.W, new.W)), ev.max_W
            return jax.lax.scan(body, lib, tr)[1].sum()
        out["detect_step"] = timed(vm(det), lib, stream, model, repeats=repeats, max_s=float("inf")) / steps / seeds
    return out


def all_rows(cfg: Config) -> int:
    """Rows an epoch of the all-data fit visits at most (fit.max_epoch_rows, else the capacity)."""
    return min(cfg.fit.max_epoch_rows or cfg.cusum.dataset_capacity, cfg.cusum.dataset_capacity)


def _rows(path: str) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def profile(run_dir: str, repeats: int = 3) -> dict:
    """The profile of one algorithm's results folder (config.json, episodes.csv, timing.csv)."""
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = from_dict(Config, json.load(f)).validate()
    eps = _rows(os.path.join(run_dir, "episodes.csv"))
    timing = _rows(os.path.join(run_dir, "timing.csv"))
    seeds = int(timing[0]["runs"])
    u = units(cfg, seeds, repeats)
    ep_len = cfg.episode_length
    per_run = lambda col: np.array([[float(r[col]) for r in eps if int(r["episode"]) == e]
                                    for e in sorted({int(r["episode"]) for r in eps})]).mean(1)
    t_end = (np.arange(len(per_run("n_fits"))) + 1) * ep_len
    fits, rolls, sac = per_run("n_fits"), per_run("n_rollouts"), per_run("n_sac_updates")
    # an epoch's cost grows with the context's rows up to the fit's cap (one context assumed)
    sub_scale = np.minimum(t_end, cfg.schedule.d_sub_size) / cfg.schedule.d_sub_size
    all_scale = np.minimum(t_end, all_rows(cfg)) / all_rows(cfg)
    work = {"env": ep_len * u["env_step"] * np.ones_like(fits),
            "detection": ep_len * u.get("detect_step", 0.0) * np.ones_like(fits),
            "sac": sac * u["sac_update"]}
    if cfg.uses_models:
        e_sub = per_run("fit_epochs") * fits
        e_all = per_run("fit_epochs_cusum") * fits if cfg.uses_detection and not cfg.shared_model else 0 * fits
        work["fits"] = (e_sub * (u["fit_epoch_all"] * all_scale if cfg.shared_model else u["fit_epoch_sub"] * sub_scale)
                        + e_all * u["fit_epoch_all"] * all_scale)
        work["rollouts"] = rolls * per_run("horizon") * u["rollout_step"]
    chunk_t = np.array([float(r["chunk_s"]) for r in timing]) / seeds  # per run of the batch
    chunk_end = np.array([int(r["env_steps"]) for r in timing])
    steady = chunk_t[1:].sum() / max(chunk_end[-1] - chunk_end[0], 1) if len(chunk_t) > 1 else chunk_t[0] / chunk_end[0]
    measured = np.interp(t_end, chunk_end, np.cumsum(chunk_t))
    measured_ep = np.diff(np.concatenate([[0.0], measured]))
    first = chunk_end[0] // ep_len
    measured_ep[:first] = measured_ep[:first] - (chunk_t[0] - steady * chunk_end[0]) / first  # no compile
    phases = []
    for a, b in PHASES:
        sel = (t_end > a) & (t_end <= b)
        if not sel.any():
            continue
        k = 1000 / (sel.sum() * ep_len)
        row = {"steps": f"{a // 1000}K-{b // 1000}K", **{p: float(work[p][sel].sum() * k) for p in PARTS if p in work}}
        row["measured"] = float(measured_ep[sel].sum() * k)
        row["other"] = row["measured"] - sum(row[p] for p in PARTS if p in row)
        phases.append(row)
    return {"run": run_dir, "algorithm": cfg.algorithm, "seeds": seeds, "units_s": u,
            "compile_s": float((chunk_t[0] - steady * chunk_end[0]) * seeds), "per_1000_steps_s": phases,
            "device": jax.devices()[0].device_kind}


def table(p: dict) -> str:
    cols = [c for c in PARTS if c in p["per_1000_steps_s"][0]] + ["other", "measured"]
    lines = [f"{p['algorithm']} ({p['seeds']} seeds vmapped), seconds per 1000 env steps per run:",
             "| steps | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for r in p["per_1000_steps_s"]:
        lines.append(f"| {r['steps']} | " + " | ".join(f"{r[c]:.2f}" for c in cols) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", help="results/<study>/<algorithm> folders")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    res = [profile(d) for d in a.run_dirs]
    for p in res:
        print(table(p), "\n")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
