"""Replays real transitions through a library's CUSUM ensembles, frozen, and splits the detector's
inputs per step: log-likelihood ratio of the "new" hypothesis and of every known context against
the live one, in the state part (s' - s) and the reward part (r), floor included or not, the
predicted reward std, the disagreement gate and the W the detector would build (issue 28).

`python -m benchmarks.cusum_replay` trains the quick preset's game_mbcd for `--before` steps at
1.5 m/s, then `--after` steps at 3.0 m/s, records the real transitions around the jump, replays
them through the library as it stood at the jump and prints a per-step table.
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gmbcd_jax.buffers import Transition
from gmbcd_jax.detection import (CusumParams, Library, cusum_statistics, floored, new_log_likelihood,
                                 output_log_probs)
from gmbcd_jax.models.ensemble import EnsembleConfig, combine, ensemble_apply


def replay(ens_cfg: EnsembleConfig, lib: Library, tr: Transition, params: CusumParams) -> dict:
    """Per-step detector inputs for transitions tr [T] under lib's frozen CUSUM ensembles (one run).

    Keys ([T] unless said): llr_new_state / llr_new_reward (unfloored parts of the joint "new"
    hypothesis' log-ratio to the live model, every output shifted), llr_new (params.new_shift's,
    floored, as W uses it), floor_new (floored minus unfloored), llr_known_state / llr_known_reward / llr_known [T, K_max] likewise per slot,
    z_reward (reward residual in predicted stds), std_reward, disagreement, gate_open, W [T, K_max+1].
    """
    z = lib.z

    def one(t):
        known, new, dis = output_log_probs(ens_cfg, lib.slots.cusum_model, t.obs, t.action, t.reward,
                                           t.next_obs, z, params)
        mean, var = ensemble_apply(ens_cfg, jax.tree.map(lambda x: x[z], lib.slots.cusum_model), t.obs, t.action)
        mu, v = combine(mean, var)
        sd = jnp.sqrt(v[-1])
        raw_new = new_log_likelihood(known[z], new, params.new_shift)
        lk, ln = floored(known.sum(-1), params.density_floor), floored(raw_new, params.density_floor)
        d_known, d_new = known - known[z], new - known[z]
        return dict(llr_new_state=d_new[:-1].sum(), llr_new_reward=d_new[-1], llr_new=ln - lk[z],
                    floor_new=ln - lk[z] - (raw_new - known[z].sum()), llr_known_state=d_known[:, :-1].sum(-1),
                    llr_known_reward=d_known[:, -1], llr_known=lk - lk[z],
                    z_reward=(t.reward - mu[-1]) / sd, std_reward=sd, disagreement=dis,
                    loglik_known=lk, loglik_new=ln)

    out = jax.vmap(one)(tr)
    gate = (lib.slots.steps[z] > params.min_steps) & (out["disagreement"] < params.disagreement_gate)

    def step(W, x):
        lk, ln, g = x
        W = cusum_statistics(W, lk, ln, lib.active, z, g)
        return W, W

    _, W = jax.lax.scan(step, jnp.zeros_like(lib.W), (out.pop("loglik_known"), out.pop("loglik_new"), gate))
    return {**out, "gate_open": gate, "W": W}


def summarize(r: dict, t0: int, jump: int, rows: list[tuple[int, int]]) -> str:
    """A text table: the median of each input and the largest W over the given step ranges (global
    steps, shown relative to the jump)."""
    cols = ["llr_new_state", "llr_new_reward", "floor_new", "llr_new", "z_reward", "std_reward",
            "disagreement", "gate_open"]
    head = f"{'steps':>13} " + " ".join(f"{c:>14}" for c in cols) + f" {'max W_new':>10} {'max W_k':>8}"
    lines = [head]
    for a, b in rows:
        sl = slice(a - t0, b - t0)
        vals = [np.median(np.asarray(r[c][sl], np.float64)) for c in cols]
        W = np.asarray(r["W"][sl])
        lines.append(f"{a - jump:>+6}..{b - jump:<+6} " + " ".join(f"{v:>14.3g}" for v in vals)
                     + f" {W[:, -1].max():>10.3g} {W[:, :-1].max():>8.3g}")
    return "\n".join(lines)


def main() -> None:
    from gmbcd_jax.config import make_config
    from gmbcd_jax.envs import schedules
    from gmbcd_jax.trainer import runner

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", type=int, default=10000)
    ap.add_argument("--after", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE: a cusum setting for the replay")
    a = ap.parse_args()
    window = 1000
    cfg = make_config("game_mbcd", a.preset, {
        "total_steps": a.before + a.after, "chunk_episodes": 1,
        "record_start": a.before - window, "record_length": window + a.after})
    scn = schedules.from_contexts([{"duration": a.before}, {"duration": a.after, "target_velocity": 3.0}])
    batch = runner.BatchRun(cfg, scn, [a.seed])
    state, chunk = batch.init(), batch.chunk(1)
    for _ in range(a.before // cfg.episode_length):
        state, _ = chunk(state, batch.params)
    lib = jax.device_get(jax.tree.map(lambda x: x[0], state.lib))
    for _ in range(a.after // cfg.episode_length):
        state, _ = chunk(state, batch.params)
    tr = jax.tree.map(lambda x: x[0], state.record)
    cusum = cfg.cusum
    for kv in a.set:  # the replay's detector settings, e.g. new_shift=joint
        k, v = kv.removeprefix("cusum.").split("=")
        cusum = dataclasses.replace(cusum, **{k: type(getattr(cusum, k))(v)})
    cusum.validate()
    r = jax.device_get(jax.jit(lambda l, t: replay(cfg.model, l, t, cusum.params()))(lib, tr))
    t0, j = a.before - window, a.before
    print(summarize(r, t0, j, [(t0, j)] + [(j + i, j + i + 1) for i in range(8)]
                    + [(j + 8, j + 50), (j + 50, j + a.after)]))


if __name__ == "__main__":
    main()
