"""The detector's benchmark (issue 32): false alarms, detection delays and recalls of CUSUM variants.

`record` trains an algorithm (game_mbcd by default) at a preset on scenario families x seeds as one
vmapped batch with perfect detection (`cusum.oracle`: each true context gets its own library slot,
switched at the true change points) and `Config.trace_detection`, and saves every run's per-step
detector evidence (`train.detection_trace`: every slot's per-block log-likelihoods and block gaps
under each calibration, the gate's inputs, the live slot, the true context id) and its episodes'
returns and evaluations.

`replay` runs detector variants (values of `cusum.*`, traced) over that evidence with the trainer's
own CUSUM functions, every run x variant as one vmapped scan. A variant starts on the run's first
slot; at each of its alarms it scores the alarm and then takes the true context's slot (the one
the oracle holds), so every alarm is judged on the models a perfectly segmented run has, among
the slots the variant has been live in (the oracle's slot of a context it has not yet opened
would not exist in its closed loop): the
first alarm in a true context after its change is that change's detection (delay; a first visit
should open a new context, a revisit recall the context's slot), any other alarm is a false one.
Per kind of change it tables how many each variant handles right within 200 steps, what its
misses got instead (late, no alarm, a new context on a revisit, another context recalled), and
how many any variant could: those whose right hypothesis's statistic, from 0 at the change, crosses h
within 200 steps (the grid's ceiling on the recorded models).
Until a variant's first alarm its statistic is exactly the closed-loop detector's on the run the
evidence came from (tests/test_detector_benchmark.py checks it); after that it is an open-loop
estimate: in a real run a detection moves data and models. An oracle recording is a closed-loop
run's trajectory only up to the first true change and at the batch it was recorded in: the same
seed in a batch of another size rounds otherwise from the first policy step on, and the contacts
amplify it, so a replay and a closed-loop run of one seed are two samples. Run the chosen default
in the loop to confirm (make experiment).

    python -m benchmarks.detector record --preset quick --seeds 8 --out runs/detector
    python -m benchmarks.detector record --preset quick --families cycle --out runs/detector  # adds, or replaces cycle's runs
    python -m benchmarks.detector replay --out runs/detector --top 10  # best variants first, then the default; detector.json
    python -m benchmarks.detector replay --out runs/detector --ranks 1,13  # the variants of these ranks
    python -m benchmarks.detector replay --out runs/detector --vary disagreement_gate=1,1.5,2  # another grid
    python -m benchmarks.detector record --preset tiny --families recall --seeds 16 --out runs/recall
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from gmbcd_jax.config import make_config, merge, to_dict
from gmbcd_jax.detection.cusum import (CALIBRATIONS, CusumConfig, Evidence, cusum_decide,
                                       cusum_gate, cusum_statistics, hypothesis_log_likelihoods)
from gmbcd_jax.envs import schedules
from gmbcd_jax.experiments.analysis import PROMPT_STEPS
from gmbcd_jax.trainer.runner import BatchRun, chunk_sizes
from gmbcd_jax.validation import ConfigError

FAMILIES = ("stationary", "cycle", "random")
# The recall test's family (tests/test_trainer.py; not in FAMILIES, recorded alone): v_target
# 1.5 -> 3.0 -> 1.5 m/s, a reward change and a reward-only revisit, at the tiny preset with these
# settings, 3700 steps whatever record's --steps.
RECALL_CONTEXTS = [{"duration": 1700}, {"duration": 1000, "target_velocity": 3.0},
                   {"duration": 1000, "target_velocity": 1.5}]
RECALL_SETTINGS = {"total_steps": 3700, "chunk_episodes": 5,
                   "model": {"hidden": [32, 32]}, "fit": {"max_epochs": 30},
                   "m2ac": {"n_starts": 256},
                   "sac": {"hidden": [64, 64], "batch_size": 64, "init_alpha": 0.1},
                   "schedule": {"eta_values": [2.0]},
                   "cusum": {"min_steps": 900, "k_max": 3, "h": 100.0, "disagreement_gate": 4.0,
                             "density_floor": 0.0, "llr_clip": 10.0, "new_cost": 3.0,
                             "shared_block": 2.0}}
PAD = 11            # contexts per scenario (the random family's 6 stationary + 5 placeholders)
RANDOM = dict(n_stationary=6, min_duration=7000, max_duration=13000, p_drift=0.0)
EPISODE_FIELDS = ("ret", "eval_return", "eval_velocity")  # per episode: the runs' learning curves
TRACE_FIELDS = ("loglik", "logvar", "var", "gap", "disagreement", "steps", "active", "z", "truth")


def scenario(family: str, seed: int, steps: int) -> schedules.Scenario:
    """The family's scenario for a seed, padded to PAD contexts (random: its own change points and
    revisits per seed, contexts of 7-13K steps from the healthy, leg, 3 m/s and wind pool)."""
    if family == "random":  # 2 * n_stationary - 1 = PAD contexts (no drift: zero-length placeholders)
        return schedules.random_scenario(jax.random.key(10_000 + seed), **RANDOM)
    if family == "recall":
        return schedules.from_contexts(RECALL_CONTEXTS)
    return schedules.builtin(family, steps, pad_to=PAD)


def _earlier_records(out: str, meta: dict, fresh: bool) -> list[dict]:
    """The records out/meta.json already holds (none when fresh or absent); an error naming the
    field when they were made with another algorithm, preset, length or config."""
    path = os.path.join(out, "meta.json")
    if fresh or not os.path.exists(path):
        return []
    with open(path) as f:
        old = json.load(f)
    meta = json.loads(json.dumps(meta))  # as it reads back: tuples as lists
    for key in ("algorithm", "preset", "steps", "config"):
        if old[key] != meta[key]:
            raise ConfigError("--out", out, f"holds runs recorded with another {key} ({path}): "
                              "pass --fresh to replace them, or another --out")
    return old.get("records") or [{k: old[k] for k in ("runs", "device", "wall_s")}]


def record(algorithm: str, preset: str, families, seeds, steps: int, out: str, overrides=None,
           fresh: bool = False, log=print) -> None:
    """Trains families x seeds with the oracle and saves each run's trace to out/<family>_<seed>.npz;
    out/meta.json lists every run out holds, this record's and earlier ones' of the same config."""
    over = dict(overrides or {})
    if "recall" in families:
        if list(families) != ["recall"]:
            raise ConfigError("families", list(families), "'recall' is recorded alone (its own length)")
        over, steps = merge(RECALL_SETTINGS, over), sum(c["duration"] for c in RECALL_CONTEXTS)
    cusum = {**over.get("cusum", {}), "oracle": True}
    cfg = make_config(algorithm, preset, {**over, "total_steps": steps, "trace_detection": True,
                                          "cusum": cusum})
    replayable(cfg.cusum)
    meta = {"algorithm": algorithm, "preset": preset, "steps": steps, "config": to_dict(cfg)}
    earlier = _earlier_records(out, meta, fresh)
    runs = [(f, s) for f in families for s in seeds]
    batch = BatchRun(cfg, [scenario(f, s, steps) for f, s in runs], [s for _, s in runs])
    state, parts, t0, done = batch.init(), [], time.perf_counter(), 0
    for n in chunk_sizes(0, cfg.n_episodes, cfg.chunk_episodes):
        state, m = batch.chunk(n)(state, batch.params)
        done += n
        m = jax.device_get(m)
        parts.append({**per_step(m.trace, len(runs)),
                      **{k: np.asarray(getattr(m, k)) for k in EPISODE_FIELDS}})
        log(f"[detector] {done * cfg.episode_length} steps, {time.perf_counter() - t0:.0f} s")
    os.makedirs(out, exist_ok=True)
    for r, (family, seed) in enumerate(runs):
        np.savez_compressed(os.path.join(out, f"{family}_{seed}.npz"),
                            **{k: np.concatenate([p[k][r] for p in parts])
                               for k in TRACE_FIELDS + EPISODE_FIELDS})
    mine = {"runs": runs, "device": jax.devices()[0].device_kind,
            "wall_s": round(time.perf_counter() - t0, 1)}
    with open(os.path.join(out, "meta.json"), "w") as f:
        json.dump(with_record(meta, earlier, mine), f, indent=1)


def per_step(trace: dict, n_runs: int) -> dict:
    """A chunk's trace, [runs, episodes, steps per episode, ...] per field, as [n_runs, steps, ...]:
    the batch's first n_runs runs (BatchRun's padding runs dropped), episodes joined."""
    return {k: np.asarray(v)[:n_runs].reshape((n_runs, -1) + np.shape(v)[3:]) for k, v in trace.items()}


def with_record(meta: dict, earlier: list[dict], mine: dict) -> dict:
    """meta listing the runs of the earlier records and mine (mine replaces an earlier record
    whose runs it all holds), their devices and summed wall time."""
    runs = set(map(tuple, mine["runs"]))
    records = [r for r in earlier if not set(map(tuple, r["runs"])) <= runs] + [mine]
    return {**meta, "runs": list(dict.fromkeys(tuple(r) for rec in records for r in rec["runs"])),
            "device": ", ".join(dict.fromkeys(r["device"] for r in records)),
            "wall_s": round(sum(r["wall_s"] for r in records), 1), "records": records}


def replayable(cusum: CusumConfig) -> None:
    """A ConfigError unless the replay can compute this detector from the recorded evidence."""
    if cusum.new_mode == "mean":
        raise ConfigError("cusum.new_mode", "mean", "is not replayable: the trace keeps per-block "
                          "evidence, not the per-output residuals its running mean needs; use std or var")


def variant_params(base: CusumConfig, variant: dict):
    """The traced CusumParams of a variant (a dict of cusum fields over base)."""
    cfg = dataclasses.replace(base, **variant)
    cfg.validate()
    return cfg.params()


def _statistics(W, x: dict, z, params, obs_dim: int, known=True):
    """One step of the trainer's CUSUM statistic on a trace step x with live slot z, over the
    recorded slots that are known (bool [K_max]; all by default)."""
    mode = params.calibration
    ev = Evidence(loglik=x["loglik"][:, mode], logvar=x["logvar"][:, mode], var=x["var"][:, mode],
                  obs_dim=obs_dim)
    loglik_known, new = hypothesis_log_likelihoods(ev, x["gap"][z, mode], z, params)
    gate = cusum_gate(x["steps"][z], x["disagreement"][z], params)
    return cusum_statistics(W, loglik_known, new, x["active"] & known, z, gate, params)


def _replay_one(trace: dict, params, obs_dim: int):
    """Alarms of one variant on one run's trace: per step (alarm, target, live slot). The variant
    knows the slots it has been live in: the oracle's slot for a context the variant has not yet
    opened is no hypothesis of its own (in a closed loop it would not exist)."""
    k_max = trace["active"].shape[-1]

    def step(carry, x):
        W, z, known = carry
        W = _statistics(W, x, z, params, obs_dim, known)
        W, alarm, target = cusum_decide(W, z, params.h)
        z_next = jnp.where(alarm, x["next_z"], z)
        return (W, z_next, known | (jnp.arange(k_max) == z_next)), (alarm, target, z)

    xs = {**trace, "next_z": jnp.concatenate([trace["z"][1:], trace["z"][-1:]])}
    z0 = trace["z"][0]
    return jax.lax.scan(step, (jnp.zeros(k_max + 1), z0, jnp.arange(k_max) == z0), xs)[1]


@functools.partial(jax.jit, static_argnums=2)
def replay_runs(traces: dict, params, obs_dim: int):
    """traces [R, T, ...], params [V] -> (alarm, target, live slot), each [V, R, T]."""
    return jax.vmap(lambda p: jax.vmap(lambda t: _replay_one(t, p, obs_dim))(traces))(params)


def true_changes(truth: np.ndarray, z_oracle: np.ndarray, k_max: int) -> list[dict]:
    """A run's true changes in order: step, end (the next change or the trace's end), revisit, and
    the hypothesis that handles it right (the oracle's slot on a revisit, else k_max = "new")."""
    t_change = np.flatnonzero(truth[1:] != truth[:-1]) + 1
    seen, out = {int(truth[0])}, []
    for c, end in zip(t_change, list(t_change[1:]) + [len(truth)]):
        revisit = int(truth[c]) in seen
        seen.add(int(truth[c]))
        out.append({"step": int(c), "end": int(end), "revisit": revisit,
                    "right": int(z_oracle[min(c + 1, len(truth) - 1)]) if revisit else k_max})
    return out


def change_windows(traces: list[dict]) -> tuple[dict, np.ndarray, np.ndarray, list]:
    """Every true change's first PROMPT_STEPS + 1 trace steps (windows [N, PROMPT_STEPS + 1, ...]),
    the slot live before it, the hypothesis that handles it right (true_changes) and (run, change)
    per window; a window past a trace's end repeats its last step. No change: no windows ({})."""
    rows, live, right, where = {k: [] for k in TRACE_FIELDS}, [], [], []
    for r, t in enumerate(traces):
        for i, ch in enumerate(true_changes(t["truth"], t["z"], t["active"].shape[-1])):
            idx = np.minimum(ch["step"] + np.arange(PROMPT_STEPS + 1), len(t["truth"]) - 1)
            for k in TRACE_FIELDS:
                rows[k].append(t[k][idx])
            live.append(int(t["z"][ch["step"]]))
            right.append(ch["right"])
            where.append((r, i))
    windows = {k: np.stack(v) for k, v in rows.items()} if where else {}
    return windows, np.array(live, int), np.array(right, int), where


@functools.partial(jax.jit, static_argnums=4)
def evidence_within(windows: dict, live, right, params, obs_dim: int):
    """windows [N, S, ...], params [V] -> [V, N]: the largest W of the hypothesis that handles the
    change right, from 0 at the change, over its window, the live slot kept and no switch made."""
    def one(w, z, k, p):
        def step(W, x):
            W = _statistics(W, x, z, p, obs_dim)
            return W, W[k]
        return jax.lax.scan(step, jnp.zeros(w["active"].shape[-1] + 1), w)[1].max()
    return jax.vmap(lambda p: jax.vmap(lambda w, z, k: one(w, z, k, p))(windows, live, right))(params)


def context_label(values) -> str:
    """A context's name from its (leg_factor, target_velocity, wind): what differs from healthy."""
    parts = [fmt.format(v) for name, v, fmt in zip(schedules.PARAM_NAMES, np.asarray(values, float),
                                                   ("leg {:g}", "{:g} m/s", "wind {:g} N"))
             if v != schedules.DEFAULT_VALUES[name]]
    return ", ".join(parts) or "healthy"


def truth_labels(scn: schedules.Scenario) -> dict[int, str]:
    """Each true context id of a scenario -> its name (context_label)."""
    values, ids = np.asarray(scn.values), np.asarray(scn.truth_id)
    return {int(i): context_label(values[c]) for c, i in enumerate(ids) if np.asarray(scn.duration)[c] > 0}


def miss(change: dict) -> str | None:
    """What a change handled wrong got instead (None: handled right within 200 steps): "late"
    (right, after 200 steps), "none" (no alarm while it held), "new" (a new context on a revisit)
    or the name of the context recalled (change["to_label"], "new" for a new one)."""
    if change["right"]:
        return None if _in_time(change) else "late"
    return "none" if change["delay"] is None else change["to_label"]


def change_kinds(scn: schedules.Scenario, trace: dict) -> list[tuple[int, str, bool]]:
    """Per true change of a run's trace: (step, "<context>, first visit|revisit", revisit)."""
    values = np.asarray(scn.values)
    return [(ch["step"], f"{context_label(values[int(schedules.context_at(scn, ch['step']))])}, "
                         f"{'revisit' if ch['revisit'] else 'first visit'}", ch["revisit"])
            for ch in true_changes(trace["truth"], trace["z"], trace["active"].shape[-1])]


def score(alarm: np.ndarray, target: np.ndarray, truth: np.ndarray, z_oracle: np.ndarray,
          k_max: int) -> dict:
    """One run's alarms against its true change points: per change (step, delay or None, revisit,
    right: opened new on a first visit / recalled the truth's slot on a revisit, to: the true
    context id of the slot its first alarm switched to, -1 for a new one, None without alarm),
    false alarms."""
    alarms = np.flatnonzero(alarm)
    held = dict(zip(z_oracle[1:].tolist(), truth[:-1].tolist()))  # the oracle's slot -> true context
    changes, detecting = [], set()
    for ch in true_changes(truth, z_oracle, k_max):
        c = ch["step"]
        hit = alarms[(alarms >= c) & (alarms < ch["end"])]
        if hit.size:
            detecting.add(int(hit[0]))
        to = int(target[hit[0]]) if hit.size else None
        changes.append({"step": c, "delay": int(hit[0] - c) if hit.size else None, "revisit": ch["revisit"],
                        "right": bool(hit.size and to == ch["right"]),
                        "to": None if to is None else -1 if to == k_max else held[to]})
    false = [int(a) for a in alarms if int(a) not in detecting]
    return {"changes": changes, "false_alarms": len(false), "false_alarm_steps": false[:20]}


def _in_time(change: dict) -> bool:
    """The change was found within PROMPT_STEPS steps (the target)."""
    return change["delay"] is not None and change["delay"] <= PROMPT_STEPS


def summarize(scores: list[dict], steps: int) -> dict:
    """Per variant x family: false alarms per 60K steps (mean, max over runs), delays and shares."""
    changes = [c for s in scores for c in s["changes"]]
    delays = [c["delay"] for c in changes if c["delay"] is not None]
    fa = np.array([s["false_alarms"] for s in scores], float) * 60000 / steps
    first = [c for c in changes if not c["revisit"]]
    rev = [c for c in changes if c["revisit"]]
    share = lambda xs, f: float(np.mean([f(x) for x in xs])) if xs else None
    return {"runs": len(scores), "false_alarms_per_60k_mean": float(fa.mean()),
            "false_alarms_per_60k_max": float(fa.max()), "runs_with_false_alarm": int((fa > 0).sum()),
            "changes": len(changes), "found": len(delays),
            "found_within_200": share(changes, _in_time),
            "delay_median": float(np.median(delays)) if delays else None,
            "delay_max": int(max(delays)) if delays else None,
            "new_on_first_visit": share(first, lambda c: c["right"]),
            "revisits": len(rev), "recalled": share(rev, lambda c: c["right"])}


def meets_target(row: dict) -> bool:
    """0 false alarms on every run, every change found within 200 steps, every revisit recalled."""
    return (row["runs_with_false_alarm"] == 0 and row["found_within_200"] in (None, 1.0)
            and row["recalled"] in (None, 1.0))


GRID = {"new_shift": ("joint", "per_block"), "calibration": CALIBRATIONS, "new_cost": (0.0, 2.0, 5.0),
        "recall_cost": (0.0, 2.0, 5.0), "llr_clip": (0.0, 10.0), "shared_block": (0.0, 1.0, 2.0)}


# cusum fields a replay may vary: the traced ones (CusumParams)
VARIABLE = ("new_shift", "calibration", "new_cost", "recall_cost", "llr_clip", "clip_scope", "shared_block",
            "h", "delta", "min_steps", "disagreement_gate", "density_floor")


def grid_with(vary) -> dict:
    """GRID with FIELD=V1,V2,... items (--vary) replacing or adding axes; an error names the field."""
    grid = dict(GRID)
    for item in vary:
        field, sep, values = item.partition("=")
        if not sep or field not in VARIABLE or not values:
            raise ConfigError("--vary", item, f"want FIELD=V1,V2,... with FIELD one of {', '.join(VARIABLE)}")
        kind = type(getattr(CusumConfig(), field))
        try:
            grid[field] = tuple(kind(v) for v in values.split(","))
        except ValueError:
            raise ConfigError(f"--vary {field}", values, f"must be {kind.__name__} values, comma-separated") from None
    return grid


def parse_ranks(text: str) -> list[int]:
    """--ranks "1,13,..." as ranks (1 = best); an error naming --ranks otherwise."""
    items = [r.strip() for r in text.split(",") if r.strip()]
    if not all(r.isdigit() and int(r) >= 1 for r in items):
        raise ConfigError("--ranks", text, "must be ranks (1 = best), comma-separated")
    return [int(r) for r in items]


def replay(out: str, grid: dict | None = None, log=print, name: str = "detector.json") -> dict:
    """Every variant of the grid (the product of its values over the recorded preset's cusum
    settings) and the recorded default on every recorded run; writes out/<name> and returns it."""
    with open(os.path.join(out, "meta.json")) as f:
        meta = json.load(f)
    base = CusumConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["config"]["cusum"].items()
                          if k not in ("oracle",)})
    replayable(base)
    grid = grid or GRID
    default = {k: getattr(base, k) for k in grid}
    variants = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())]
    variants += [default] if default not in variants else []
    runs = [tuple(r) for r in meta["runs"]]
    traces = [dict(np.load(os.path.join(out, f"{f}_{s}.npz"))) for f, s in runs]
    stacked = {k: jnp.asarray(np.stack([t[k] for t in traces])) for k in TRACE_FIELDS}
    params = jax.tree.map(lambda *x: jnp.stack(x), *[variant_params(base, v) for v in variants])
    obs_dim = int(meta["config"]["model"]["obs_dim"])
    t0 = time.perf_counter()
    alarm, target, _ = (np.asarray(x) for x in replay_runs(stacked, params, obs_dim))
    log(f"[detector] {len(variants)} variants x {len(runs)} runs replayed in {time.perf_counter() - t0:.1f} s")
    k_max = stacked["active"].shape[-1]
    windows, live, right, where = change_windows(traces)
    reach = (np.asarray(evidence_within({k: jnp.asarray(v) for k, v in windows.items()}, jnp.asarray(live),
                                        jnp.asarray(right), params, obs_dim)) > np.asarray(params.h)[:, None]
             if where else np.zeros((len(variants), 0), bool))
    scns = [scenario(f, s, meta["steps"]) for f, s in runs]
    kinds = {r: change_kinds(scn, traces[r]) for r, scn in enumerate(scns)}
    labels = [truth_labels(scn) for scn in scns]
    changes = [dict(zip(("step", "kind", "revisit"), kinds[r][i]), run=list(runs[r]),
                    evidence_any=bool(reach[:, n].any())) for n, (r, i) in enumerate(where)]
    rows = []
    for v, variant in enumerate(variants):
        per_run = [{"run": list(runs[r]),
                    **score(alarm[v, r], target[v, r], traces[r]["truth"], traces[r]["z"], k_max)}
                   for r in range(len(runs))]
        for n, (r, i) in enumerate(where):
            c = per_run[r]["changes"][i]
            c.update(kind=kinds[r][i][1], evidence=bool(reach[v, n]),
                     to_label=None if c["to"] is None else "new" if c["to"] == -1 else labels[r][c["to"]])
        for family in dict.fromkeys(f for f, _ in runs):
            mine = [p for p, (f, _) in zip(per_run, runs) if f == family]
            rows.append({"variant": variant, "family": family, **summarize(mine, meta["steps"]),
                         "per_run": mine})
    result = {"meta": {k: meta[k] for k in ("algorithm", "preset", "steps", "runs", "device")},
              "default": default,
              "base": {k: getattr(base, k) for k in ("h", "delta", "min_steps", "disagreement_gate",
                                                     "density_floor")}, "changes": changes, "rows": rows}
    with open(os.path.join(out, name), "w") as f:
        json.dump(result, f, indent=1)
    return result


def ranked(result: dict) -> list[dict]:
    """Variants best first, over all families: fewest runs with a false alarm, then the largest
    share of changes handled right within 200 steps (found, and a new context on a first visit or
    the right one recalled on a revisit)."""
    per = {}
    for r in result["rows"]:
        v = per.setdefault(json.dumps(r["variant"], sort_keys=True),
                           {"variant": r["variant"], "runs_with_false_alarm": 0, "changes": []})
        v["runs_with_false_alarm"] += r["runs_with_false_alarm"]
        v["changes"] += [c for run in r["per_run"] for c in run["changes"]]
    rows = [{"variant": v["variant"], "runs_with_false_alarm": v["runs_with_false_alarm"],
             "right_within_200": float(np.mean([c["right"] and _in_time(c) for c in v["changes"]])) if v["changes"] else 1.0}
            for v in per.values()]
    return sorted(rows, key=lambda v: (v["runs_with_false_alarm"], -v["right_within_200"]))


def table(result: dict, variants=None) -> str:
    """Markdown: one line per variant x family (variants: those to table, in this order; all by default)."""
    keys = list(result["rows"][0]["variant"]) if result["rows"] else []
    head = ("| " + " | ".join(keys) + " | family | false alarms / 60K (mean, max) | "
            "found ≤ 200 | delay median (max) | new on first visit | revisits recalled |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}%"
    rows = result["rows"]
    if variants is not None:
        rows = [r for v in variants for r in rows if r["variant"] == v]
    for r in rows:
        v = r["variant"]
        lines.append("| " + " | ".join(f"{v[k]:g}" if isinstance(v[k], float) else str(v[k]) for k in keys)
                     + f" | {r['family']} | {r['false_alarms_per_60k_mean']:.2f}, {r['false_alarms_per_60k_max']:.0f} | "
                     f"{pct(r['found_within_200'])} | {r['delay_median'] if r['delay_median'] is not None else '-'} "
                     f"({r['delay_max'] if r['delay_max'] is not None else '-'}) | {pct(r['new_on_first_visit'])} | "
                     f"{pct(r['recalled'])} |")
    return "\n".join(lines)


def _variant_name(v: dict) -> str:
    return ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v.values())


def _change_kinds_in_order(result: dict) -> list[str]:
    """The kinds of change the replay met, first visits first."""
    return list(dict.fromkeys(c["kind"] for c in sorted(result["changes"], key=lambda c: c["revisit"])))


def _changes_of(result: dict, variant: dict):
    """Every scored change of a variant, over its families and runs."""
    return (c for r in result["rows"] if r["variant"] == variant for run in r["per_run"] for c in run["changes"])


def per_change_table(result: dict, variants) -> str:
    """Markdown: per kind of change (over every recorded family), how many each variant handles
    right within 200 steps, and how many any variant's right hypothesis has the evidence for
    (its W, from 0 at the change, crosses h within 200 steps: the grid's ceiling on these models)."""
    kinds = _change_kinds_in_order(result)
    right = []
    for v in variants:
        done = {k: 0 for k in kinds}
        for c in _changes_of(result, v):
            done[c["kind"]] += bool(c["right"] and _in_time(c))
        right.append(done)
    head = "| change into | " + " | ".join(_variant_name(v) for v in variants) + " | evidence ≤ 200, any variant |"
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for k in kinds:
        n = sum(c["kind"] == k for c in result["changes"])
        ev = sum(c["evidence_any"] for c in result["changes"] if c["kind"] == k)
        lines.append(f"| {k} | " + " | ".join(f"{d[k]} of {n}" for d in right) + f" | {ev} of {n} |")
    return "\n".join(lines)


def misses_table(result: dict, variants) -> str:
    """Markdown: per kind of change, what each variant's misses got instead (miss), most often first."""
    kinds = _change_kinds_in_order(result)
    got = []
    for v in variants:
        count = {k: {} for k in kinds}
        for c in _changes_of(result, v):
            m = miss(c)
            if m is not None:
                count[c["kind"]][m] = count[c["kind"]].get(m, 0) + 1
        got.append(count)
    cell = lambda d: ", ".join(f"{m} {n}" for m, n in sorted(d.items(), key=lambda x: -x[1])) or "-"
    head = "| change into | " + " | ".join(_variant_name(v) for v in variants) + " |"
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    lines += [f"| {k} | " + " | ".join(cell(g[k]) for g in got) + " |" for k in kinds]
    return "\n".join(lines)


def main(argv=None) -> None:
    from benchmarks.run import set_overrides
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("--algorithm", default="game_mbcd")
    rec.add_argument("--preset", default="quick")
    rec.add_argument("--families", default=",".join(FAMILIES))
    rec.add_argument("--seeds", type=int, default=8)
    rec.add_argument("--steps", type=int, default=60000)
    rec.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    rec.add_argument("--fresh", action="store_true", help="replace out's earlier records")
    rep = sub.add_parser("replay")
    for p in (rec, rep):
        p.add_argument("--out", default=os.path.join("runs", "detector"))
        p.add_argument("--top", type=int, default=10, help="table the best variants and the recorded default")
        p.add_argument("--ranks", default="", metavar="R,R,...",
                       help="table the variants of these ranks (1 = best) instead of the --top best")
    rep.add_argument("--vary", action="append", default=[], metavar="FIELD=V1,V2,...",
                     help=f"replace or add a grid axis (any of {', '.join(VARIABLE)}); "
                          "writes detector_vary.json")
    a = ap.parse_args(argv)
    ranks = parse_ranks(a.ranks)  # bad --ranks or --vary: an error before a record trains
    vary = getattr(a, "vary", [])
    grid = grid_with(vary)
    if a.cmd == "record":
        record(a.algorithm, a.preset, a.families.split(","), list(range(a.seeds)), a.steps, a.out,
               set_overrides(a.set), a.fresh)
    res = replay(a.out, grid, name="detector_vary.json" if vary else "detector.json")
    order = [v["variant"] for v in ranked(res)]
    if any(r > len(order) for r in ranks):
        raise ConfigError("--ranks", a.ranks, f"must be at most {len(order)}, the variants replayed")
    best = [order[r - 1] for r in ranks] if ranks else order[:a.top]
    shown = best + [res["default"]] * (res["default"] not in best)
    print(table(res, shown))
    print(per_change_table(res, shown))
    print(misses_table(res, shown))


if __name__ == "__main__":
    main()
