"""Scenarios: sequences of stationary and drift contexts as traced pytrees (SPEC.md table).

A stationary context holds its values (a jump at its start is an abrupt change); a drift context
moves linearly from the previous context's end values to its own. The global step t maps to the
environment parameters and to the ground-truth context index. The last context holds forever.
"""
from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from flax import struct

from gmbcd_jax.envs.halfcheetah import EnvParams
from gmbcd_jax.validation import (CONTEXT_VALUES, ConfigError, check_choice, check_contexts, check_keys,
                                  check_number)

PARAM_NAMES = CONTEXT_VALUES  # EnvParams fields a context sets
DEFAULT_VALUES = {"leg_factor": 1.0, "target_velocity": 1.5, "wind": 0.0}


@struct.dataclass
class Scenario:
    start: jax.Array     # [C] first global step of each context
    duration: jax.Array  # [C] steps (0 only for padding)
    drift: jax.Array     # [C] bool
    values: jax.Array    # [C, 3] end values (leg_factor, target_velocity, wind)
    truth_id: jax.Array  # [C] ground-truth context id (equal stationary values share an id)

    @property
    def n_contexts(self) -> int:
        return self.start.shape[-1]

    @property
    def total_steps(self) -> int:
        return int(np.asarray(self.start)[-1] + np.asarray(self.duration)[-1])


def context_at(scn: Scenario, t: jax.Array) -> jax.Array:
    """Index of the (non-empty) context that holds at global step t."""
    live = (scn.start <= t) & (scn.duration > 0)
    return jnp.max(jnp.where(live, jnp.arange(scn.n_contexts), 0))


def params_at(scn: Scenario, t: jax.Array) -> tuple[EnvParams, jax.Array]:
    """Environment parameters and ground-truth context id at global step t."""
    c = context_at(scn, t)
    prev = scn.values[jnp.maximum(c - 1, 0)]  # a drift always follows a non-empty stationary context
    frac = jnp.clip((t - scn.start[c]) / jnp.maximum(scn.duration[c], 1), 0.0, 1.0)
    v = jnp.where(scn.drift[c], prev + (scn.values[c] - prev) * frac, scn.values[c])
    return EnvParams(leg_factor=v[0], target_velocity=v[1], wind=v[2]), scn.truth_id[c]


def from_contexts(contexts: Sequence[Mapping[str, Any]], where: str = "contexts",
                  pad_to: int | None = None) -> Scenario:
    """Builds a validated Scenario from a list of context dicts (the YAML format)."""
    check_contexts(list(contexts) if isinstance(contexts, tuple) else contexts, where)
    rows, start, prev = [], 0, dict(DEFAULT_VALUES)
    for ctx in contexts:
        vals = {name: float(ctx.get(name, prev[name])) for name in PARAM_NAMES}
        rows.append((start, int(ctx["duration"]), ctx.get("type", "stationary") == "drift",
                     [vals[n] for n in PARAM_NAMES]))
        start += int(ctx["duration"])
        prev = vals
    n = len(rows)
    if pad_to is not None:
        if pad_to < n:
            raise ConfigError("pad_to", pad_to, f"must be >= the number of contexts ({n})")
        rows += [(start, 0, False, rows[-1][3])] * (pad_to - n)
    ids, seen = [], {}
    for s, d, drift, v in rows:
        key = ("drift", s) if drift else tuple(v)
        ids.append(seen.setdefault(key, len(seen)))
    return Scenario(start=jnp.array([r[0] for r in rows], jnp.int32),
                    duration=jnp.array([r[1] for r in rows], jnp.int32),
                    drift=jnp.array([r[2] for r in rows]),
                    values=jnp.array([r[3] for r in rows], jnp.float32),
                    truth_id=jnp.array(ids, jnp.int32))


def _thesis(second: Mapping[str, Any], total: int) -> list[dict]:
    half = total // 2
    return [{"type": "stationary", "duration": half}, dict(second, duration=total - half)]


def builtin_contexts(name: str, total_steps: int = 60000) -> list[dict]:
    """The thesis studies (SPEC.md), scaled to `total_steps` (60K in the thesis)."""
    k = total_steps / 60000
    table = {
        "stationary": [{"type": "stationary", "duration": total_steps}],
        "abrupt_leg": _thesis({"type": "stationary", "leg_factor": 0.0}, total_steps),
        "abrupt_vel": _thesis({"type": "stationary", "target_velocity": 3.0}, total_steps),
        "drift_leg": [{"type": "stationary", "duration": int(30000 * k)},
                      {"type": "drift", "duration": int(20000 * k), "leg_factor": 0.0},
                      {"type": "stationary", "duration": total_steps - int(30000 * k) - int(20000 * k)}],
        "drift_vel": _thesis({"type": "drift", "target_velocity": 3.0}, total_steps),
    }
    check_choice("scenario", name, list(table) + ["cycle"])
    if name == "cycle":
        return cycle_contexts(total_steps)
    return table[name]


def cycle_contexts(total_steps: int = 120000, repeats: int = 2) -> list[dict]:
    """MBCD-paper style: normal, leg failure, wind, target velocity, repeated so contexts recur."""
    base = [{"leg_factor": 1.0, "target_velocity": 1.5, "wind": 0.0},
            {"leg_factor": 0.0, "target_velocity": 1.5, "wind": 0.0},
            {"leg_factor": 1.0, "target_velocity": 1.5, "wind": -4.0},
            {"leg_factor": 1.0, "target_velocity": 3.0, "wind": 0.0}]
    n = len(base) * repeats
    d = total_steps // n
    return [dict(base[i % len(base)], type="stationary", duration=d if i < n - 1 else total_steps - d * (n - 1))
            for i in range(n)]


def builtin(name: str, total_steps: int = 60000, pad_to: int | None = None) -> Scenario:
    return from_contexts(builtin_contexts(name, total_steps), where=f"scenario[{name}]", pad_to=pad_to)


def load_yaml(path: str | os.PathLike, pad_to: int | None = None) -> Scenario:
    """Loads a scenario file: a mapping with a `contexts` list (format in README.md)."""
    with open(path) as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, Mapping):
        raise ConfigError(str(path), doc, "must be a YAML mapping with a 'contexts' list")
    check_keys(f"{path}: ", doc.keys(), ("name", "contexts"))
    return from_contexts(doc.get("contexts"), where=f"{path}: contexts", pad_to=pad_to)


def random_scenario(key: jax.Array, n_stationary: int, min_duration: int, max_duration: int,
                    p_drift: float = 0.5, pool: jax.Array | None = None) -> Scenario:
    """A random scenario of static shape [2 * n_stationary - 1] from a PRNG key (jit/vmap-able).

    Stationary contexts draw their values from `pool` [P, 3] (revisits allowed, never the previous
    one); between two stationary contexts a drift of random duration appears with probability
    p_drift (else a zero-duration placeholder keeps the shape). Durations are multiples of 1000.
    """
    check_number("n_stationary", n_stationary, lo=1, integer=True)
    check_number("min_duration", min_duration, lo=1000, integer=True)
    check_number("max_duration", max_duration, lo=min_duration, integer=True)
    check_number("p_drift", p_drift, lo=0.0, hi=1.0)
    if pool is None:
        pool = jnp.array([[1.0, 1.5, 0.0], [0.0, 1.5, 0.0], [1.0, 3.0, 0.0], [1.0, 1.5, -4.0]])
    pool = jnp.asarray(pool, jnp.float32)
    k_pick, k_dur, k_drift, k_ddur = jax.random.split(key, 4)
    n_pool = pool.shape[0]
    steps = jax.random.randint(k_pick, (n_stationary,), 1, max(n_pool, 2))
    picks = jnp.cumsum(steps.at[0].set(0)) % n_pool  # consecutive picks always differ
    lo, hi = min_duration // 1000, max_duration // 1000 + 1
    dur_s = 1000 * jax.random.randint(k_dur, (n_stationary,), lo, hi)
    has_drift = jax.random.bernoulli(k_drift, p_drift, (n_stationary - 1,))
    dur_d = has_drift * 1000 * jax.random.randint(k_ddur, (n_stationary - 1,), lo, hi)
    n = 2 * n_stationary - 1
    is_drift = jnp.arange(n) % 2 == 1
    values = pool[picks[(jnp.arange(n) + 1) // 2]]
    duration = jnp.zeros(n, jnp.int32).at[0::2].set(dur_s).at[1::2].set(dur_d)
    start = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(duration)[:-1]])
    truth = jnp.where(is_drift, n_pool + jnp.arange(n), picks[(jnp.arange(n) + 1) // 2])
    return Scenario(start=start, duration=duration, drift=is_drift, values=values, truth_id=truth)


def stack(scenarios: Sequence[Scenario]) -> Scenario:
    """Stacks scenarios of one shape into a batch for jax.vmap."""
    shapes = {s.n_contexts for s in scenarios}
    if len(shapes) != 1:
        raise ConfigError("scenarios", sorted(shapes), "must all have the same number of contexts "
                          "(use pad_to= when building them)")
    return jax.tree.map(lambda *x: jnp.stack(x), *scenarios)
