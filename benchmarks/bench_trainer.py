"""Full-trainer throughput on drift_leg: compile, env steps/s per schedule phase, the work done,
the window's detections (new contexts, recalls), peak memory, the projected wall time of a whole
run, and the sum of component floors.

Each seed count S runs as one vmapped batch through one jitted chunk of one episode, lowered and
compiled ahead (lower_s, compile_only_s). The first seed count (the base) runs `steps` env
steps from scratch: phase A (steps before `rollout_start`: F = 10, then 100, SAC on real data)
and phase B (the rest: model fits, M2AC rollouts and SAC on D_sim every F steps). Should the
budget not reach the window's end and the probes, the rest of phase A only steps the env
(fast-forward, no training), unless the window is the whole run (`steps` = total_steps: the
run is measured, `run_60k_measured`, or stops at the budget, `truncated`). Later seed counts
save phase A: they start at `rollout_start` from the base's state (run 0) copied S times with
fresh keys, and run phase B only. Then four probe episodes with traced schedule overrides (no
recompile) and the CUSUM threshold at infinity (the detector runs, no switch: the split assumes
one context) split the time: no training period
(c_step per env step), fits only (c_work per fit epoch-row, fit_work below, at the episode's own
epochs), fits and rollouts (c_roll per rollout, the fits at their own epochs taken off), and all
the work (c_sac per SAC update is what it leaves; from phase B in results saved before this
probe existed). A switch in phase B (any run of the batch: a new context's F = 10 makes the
whole batch train every 10 steps) therefore no longer enters c_sac. `probes.switched` names any
record that switched.

Projection of a whole run of T = cfg.total_steps steps (one context, no switch), with the
schedule's periods k (context step n_k, u_k = round(eta * F) SAC updates, r_k = n_k >=
rollout_start):
    cost(a, b) = (b - a) * c_step + sum over periods in (a, b] of
                 [c_work * fit_work(n_k) + c_roll * r_k + u_k * c_sac]
    run_60k_s  = compile_s + init_s + phase A + phase B (measured) + cost(W, T)
where W is the window's end and fit_work(n) is the rows each epoch touches times the epochs (a
fit's valid rows, at most its capacity and fit.max_epoch_rows), epochs held
at the probes' mean (c_fit_s reports one fit at the probes' mid-point). Phase A is the measured
time up to m (rollout_start, or where the fast-forward began; 0 for the later seed counts) plus
cost(m, rollout_start) x calibration, the calibration being the measured part over its
cost(0, m) (the base's, for the later seed counts). `run_60k_flat_s` (no probes needed) takes
phase A per step as measured (scaled by the phase-B ratio for later seed counts) and phase B's
time per step to T. `run_60k_basis` says which of the three a seed count's figure is: the
projection's cost model knows no switch, so it under-states a run whose window ends before the
detector's first switch (drift_leg's false alarms and the batch's union of training periods).
"""
from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import Deadline, aot_compile, bench_env, memory_stats
from gmbcd_jax.config import Config, make_config
from gmbcd_jax.envs.schedules import builtin
from gmbcd_jax.trainer.runner import BatchRun

PRESETS = {
    "thesis": dict(config_preset="thesis", algorithm="game_mbcd", scenario="drift_leg",
                   seeds=(1, 8, 32), steps=6000, probes=True, budget_s=480),
    "tiny": dict(config_preset="tiny", algorithm="game_mbcd", scenario="drift_leg",
                 seeds=(1,), steps=400, probes=True, budget_s=180),
}
NEVER = 2 ** 30  # a schedule value no run reaches
SEED_KEYS = ("by_seeds", "run_60k_s", "compile_s", "steps_per_s", "peak_mib")  # dicts by seed count


def config(preset: str, algorithm: str | None = None, overrides: dict | None = None) -> Config:
    p = PRESETS[preset]
    return make_config(algorithm or p["algorithm"], p["config_preset"], overrides)


def schedule_periods(cfg: Config, start: int, end: int) -> list[tuple[int, int, float, int, bool]]:
    """The training periods of one context live from the run's start (no switch: its step n is
    the run's step t) with n in (start, end]: (n, F, eta, SAC updates, rollouts) each, as the
    trainer schedules them."""
    s = cfg.schedule
    f = lambda n: s.f_values[sum(n >= b for b in s.f_bounds)]
    eta = lambda n: s.eta_values[sum(n >= b for b in s.eta_bounds)]
    out, since = [], 0
    for n in range(1, end + 1):
        since += 1
        if (n % f(n) == 0) if s.clock == "global" else (since >= f(n)):
            if n > start:
                out.append((n, f(n), eta(n), int(np.round(np.float32(eta(n)) * np.float32(f(n)))),
                            cfg.uses_models and n >= s.rollout_start))
            since = 0
    return out


def schedule_counts(cfg: Config, start: int, end: int) -> dict:
    periods = schedule_periods(cfg, start, end)
    return {"periods": len(periods), "fits": len(periods) if cfg.uses_models else 0,
            "rollouts": sum(p[4] for p in periods), "sac_updates": sum(p[3] for p in periods)}


def fit_work(cfg: Config, n: int, e_sub: float, e_all: float) -> float:
    """Epoch-rows of one period's fits at context step n (the fit cost model, see above)."""
    if not cfg.uses_models:
        return 0.0
    rows = lambda cap: min(n, cap, cfg.fit.max_epoch_rows or cap)
    cap_all = cfg.cusum.dataset_capacity
    if cfg.shared_model:
        return e_all * rows(cap_all)
    work = e_sub * rows(cfg.schedule.d_sub_size)
    return work + (e_all * rows(cap_all) if cfg.uses_detection else 0.0)


def _episode_record(m, seconds: float) -> dict:
    """One chunk's figures: work per run (mean over runs), epochs (max over runs: the batch's)."""
    per_run = lambda x: float(np.asarray(x).sum(1).mean())
    fits = np.maximum(np.asarray(m.n_fits).sum(1), 1)
    return {"t_end": int(np.asarray(m.t_end)[0, -1]), "s": seconds,
            "fits": per_run(m.n_fits), "rollouts": per_run(m.n_rollouts),
            "sac_updates": per_run(m.n_sac_updates), "switches": per_run(m.n_switches),
            "fit_epochs": float((np.asarray(m.fit_epochs * m.n_fits).sum(1) / fits).max()),
            "fit_epochs_cusum": float((np.asarray(m.fit_epochs_cusum * m.n_fits).sum(1) / fits).max()),
            "return": float(np.asarray(m.ret).mean()), "nonfinite": bool(np.asarray(m.nonfinite).any())}


def phases(cfg: Config, eps: list[dict], window_end: int) -> tuple[dict, dict]:
    """Phase A (before rollout_start) and phase B (to window_end) of a run's measured episodes
    (fast-forwarded ones left out)."""
    measured, rs = [e for e in eps if not e["fast_forward"]], cfg.schedule.rollout_start
    return _phase(cfg, measured, 0, rs), _phase(cfg, measured, rs, window_end)


def _phase(cfg: Config, eps: list[dict], start: int, end: int) -> dict:
    eps = [e for e in eps if start < e["t_end"] <= end]
    if not eps:
        return {}
    steps = eps[-1]["t_end"] - eps[0]["t_end"] + cfg.episode_length
    s = sum(e["s"] for e in eps)
    first = eps[0]["t_end"] - cfg.episode_length
    out = {"steps": steps, "s": s, "steps_per_s": steps / s,
           "expected": schedule_counts(cfg, first, eps[-1]["t_end"])}
    for k in ("fits", "rollouts", "sac_updates", "switches"):
        out[k] = sum(e[k] for e in eps)
    for k in ("fit_epochs", "fit_epochs_cusum"):  # per fit
        out[k] = sum(e[k] * e["fits"] for e in eps) / max(out["fits"], 1)
    out["t_end"] = eps[-1]["t_end"]
    out["steps_per_fit"] = steps / out["fits"] if out["fits"] else None
    return out


def replicate(state1, n: int, seed: int = 12345):
    """A batch of n runs from run 0 of `state1`, each with its own PRNG key."""
    key = jax.random.split(jax.random.key(seed), n)
    plain = state1.replace(key=jnp.zeros(1))
    return jax.tree.map(lambda x: jnp.repeat(x[:1], n, axis=0), plain).replace(key=key)


def measure(cfg: Config, n_seeds: int, steps: int, probes: bool, deadline: Deadline,
            scenario: str = "drift_leg", base: dict | None = None, log=print):
    """One seed count (module docstring): from scratch, or, given `base` (the first seed
    count's figures and its state at rollout_start), from that state for phase B only.
    Returns (figures, the state at rollout_start or None)."""
    ep_len, rs = cfg.episode_length, cfg.schedule.rollout_start
    batch = BatchRun(cfg, builtin(scenario, cfg.total_steps), list(range(n_seeds)))
    t0 = time.perf_counter()
    state = jax.block_until_ready(batch.init() if base is None
                                  else batch.place(replicate(base["state"], n_seeds)))
    out = {"seeds": n_seeds, "init_s": time.perf_counter() - t0,
           "from": "scratch" if base is None else f"the base's state at step {rs}"}
    compiled, out["lower_s"], out["compile_only_s"] = aot_compile(batch.chunk(1), state, batch.params)
    out["compile_s"] = out["lower_s"] + out["compile_only_s"]
    out["state_mib"] = sum(x.nbytes for x in jax.tree.leaves(state)) / 2 ** 20
    try:
        ma = compiled.memory_analysis()
        out["executable_mib"] = {k: getattr(ma, f"{k}_size_in_bytes") / 2 ** 20
                                 for k in ("argument", "output", "temp", "generated_code")}
    except Exception as e:  # backends without memory analysis
        out["executable_mib"] = f"unavailable: {e}"
    log(f"[bench_trainer] seeds={n_seeds}: compile {out['compile_s']:.1f}s "
        f"(lower {out['lower_s']:.1f}s), state {out['state_mib']:.0f} MiB")

    def chunk(st, params):
        t = time.perf_counter()
        st, m = compiled(st, params)
        m = jax.device_get(m)
        return st, _episode_record(m, time.perf_counter() - t)

    # Phase A's episodes run with the schedule unless the budget would then not reach the end of
    # the window and the probes: the rest of phase A then only steps the env (fast-forward).
    # A window of the whole run is measured as it runs, to its end or to the budget.
    no_training = batch.params.replace(f_values=jnp.full_like(batch.params.f_values, NEVER))
    eps, saved, ff_from = [], None, None
    t_now = 0 if base is None else rs
    while t_now + ep_len <= steps:
        if deadline.over():
            out["truncated"] = f"time budget spent at step {t_now}"
            break
        if t_now < rs and ff_from is None and eps and steps < cfg.total_steps:
            per_ep = max(e["s"] for e in (eps[1:] or eps))
            left_eps = (steps - t_now) // ep_len + (len(PROBES) if probes else 0)
            if deadline.left() < left_eps * per_ep:
                ff_from = t_now
                log(f"[bench_trainer] seeds={n_seeds}: fast-forward from step {t_now} to {rs}")
        fast = ff_from is not None and t_now < rs
        state, rec = chunk(state, no_training if fast else batch.params)
        rec["fast_forward"] = fast
        eps.append(rec)
        t_now = rec["t_end"]
        if t_now == rs and base is None:
            keyless = state.replace(key=jnp.zeros(n_seeds))  # replicate draws new keys
            saved = jax.block_until_ready(jax.tree.map(lambda x: jnp.copy(x[:1]), keyless))
        log(f"[bench_trainer] seeds={n_seeds} t={t_now}: {rec['s']:.2f}s fits={rec['fits']:.0f} "
            f"rollouts={rec['rollouts']:.0f} sac={rec['sac_updates']:.0f}" + (" (fast-forward)" if fast else ""))
    out["episodes"] = eps
    out["window_end"], out["window_s"] = t_now, sum(e["s"] for e in eps)
    out["first_chunk_s"] = eps[0]["s"] if eps else None
    out["phase_a"], out["phase_b"] = phases(cfg, eps, t_now)
    out["phase_a_measured_to"] = ff_from if ff_from is not None else (min(t_now, rs) if base is None else 0)
    out["totals_per_run"] = {k: float(np.asarray(v).mean()) for k, v in jax.device_get(state.totals).items()}
    counts = jax.device_get({k: getattr(state.lib, k)  # the window's detections (probes never switch)
                             for k in ("n_contexts", "n_switches", "n_new", "n_recalls", "n_full_events")})
    out["library_per_run"] = {k: float(np.asarray(v).mean()) for k, v in counts.items()}
    total, b = cfg.total_steps, out["phase_b"]
    if base is None and t_now >= total and ff_from is None:
        out["run_60k_s"] = out["compile_s"] + out["init_s"] + out["window_s"]
        out["run_60k_measured"] = True
        out["run_60k_basis"] = "measured"
    elif b:  # phase A extrapolated per step (the base's, scaled by phase B's ratio for others)
        a = out["phase_a"]
        if base is None:
            a_s = a["s"] * rs / a["steps"] if a else None
        else:
            bb = base["figures"]["phase_b"]
            a_s = base["phase_a_s"] * (b["s"] / b["steps"]) / (bb["s"] / bb["steps"])
        if a_s is not None:
            out["phase_a_flat_s"] = a_s
            out["run_60k_flat_s"] = (out["compile_s"] + out["init_s"] + a_s + b["s"]
                                     + (total - t_now) * b["s"] / b["steps"])
            out["run_60k_basis"] = (f"flat: measured to step {t_now}, then phase B's time per step "
                                    f"({b['switches']:.2g} switches per run in it)")
    if probes and b and t_now < total:
        _probes(cfg, out, chunk, state, batch.params, deadline,
                None if base is None else base["figures"].get("calibration"), log)
    out["memory_mib"] = memory_stats()
    return out, saved


PROBES = ("none", "fits", "fits_rollouts", "all")  # the probe episodes, in order (docstring)


def probe_params(params, name: str):
    """The traced parameters of probe `name`: its share of the work, one context."""
    work = {"none": lambda p: p.replace(f_values=jnp.full_like(p.f_values, NEVER)),
            "fits": lambda p: p.replace(eta_values=jnp.zeros_like(p.eta_values),
                                        rollout_start=jnp.full_like(p.rollout_start, NEVER)),
            "fits_rollouts": lambda p: p.replace(eta_values=jnp.zeros_like(p.eta_values)),
            "all": lambda p: p}[name](params)
    # the cost split assumes one context: CUSUM runs as always but never switches in the probes
    return work.replace(cusum=work.cusum.replace(h=jnp.full_like(work.cusum.h, jnp.inf)))


def _probes(cfg, out, chunk, state, params, deadline, calibration, log) -> None:
    """The probe episodes and the projection (module docstring), into `out`."""
    recs = {}
    for name in PROBES:
        if deadline.over():
            out["probes"] = f"skipped: time budget spent before probe {name!r}"
            return
        state, recs[name] = chunk(state, probe_params(params, name))
    project(cfg, out, recs, calibration, log)


def project(cfg, out, recs: dict, calibration, log=print) -> None:
    """The cost split and the 60K projection (module docstring) from the probe records `recs`
    and out's phase records, into `out` (pure: re-run it on a saved result)."""
    ep_len, b, window, rs = cfg.episode_length, out["phase_b"], out["window_end"], cfg.schedule.rollout_start

    def fits_work(r):  # epoch-rows of a record's fits, at its own epochs and mid-point step
        mid = r["t_end"] - r.get("steps", ep_len) // 2
        return r["fits"] * fit_work(cfg, mid, r["fit_epochs"], r["fit_epochs_cusum"])

    c_step = recs["none"]["s"] / ep_len
    c_work = (recs["fits"]["s"] - ep_len * c_step) / max(fits_work(recs["fits"]), 1.0)  # s per epoch-row
    fr = recs["fits_rollouts"]
    c_roll = (fr["s"] - ep_len * c_step - c_work * fits_work(fr)) / max(fr["rollouts"], 1)
    w = recs.get("all", b)  # the one-context probe of all the work (phase B in older results)
    c_sac = ((w["s"] - w.get("steps", ep_len) * c_step - c_work * fits_work(w) - w["rollouts"] * c_roll)
             / max(w["sac_updates"], 1))
    e_sub = float(np.mean([recs[k]["fit_epochs"] for k in ("fits", "fits_rollouts")]))
    e_all = float(np.mean([recs[k]["fit_epochs_cusum"] for k in ("fits", "fits_rollouts")]))
    c_fit = c_work * fit_work(cfg, window + 2 * ep_len, e_sub, e_all)  # one fit at the probes' mid-point

    def cost(a: int, z: int) -> dict:
        periods = schedule_periods(cfg, a, z)
        return {"steps": (z - a) * c_step,
                "fits": sum(c_work * fit_work(cfg, n, e_sub, e_all) for n, *_ in periods),
                "rollouts": sum(c_roll for *_, r in periods if r),
                "sac": sum(u * c_sac for _, _, _, u, _ in periods)}

    out["probes"] = {"episodes": recs, "c_step_ms": 1e3 * c_step, "c_fit_s": c_fit,
                     "c_rollout_s": c_roll, "c_sac_update_ms": 1e3 * c_sac,
                     "fit_epochs": e_sub, "fit_epochs_cusum": e_all,
                     "negative": [k for k, v in (("c_fit", c_fit), ("c_roll", c_roll), ("c_sac", c_sac))
                                  if v < 0],
                     "switched": [k for k, r in (*recs.items(), ("phase_b", b)) if r["switches"]]}
    # phase A: measured up to m, the cost model (calibrated on the measured part) for the rest
    m = out["phase_a_measured_to"]
    a_measured = out["phase_a"]["s"] if out["phase_a"] else 0.0
    out["phase_a_model_s"] = cost(0, rs)
    out["calibration"] = (a_measured / sum(cost(0, m).values())) if m else (calibration or 1.0)
    a_s = a_measured + sum(cost(m, rs).values()) * out["calibration"]
    out["phase_a_s"] = a_s
    rest = cost(window, cfg.total_steps)
    out["projection_rest_s"] = rest
    out["run_60k_s"] = out["compile_s"] + out["init_s"] + a_s + b["s"] + sum(rest.values())
    out["run_60k_basis"] = (f"projected: measured to step {window} ({b['switches']:.2g} switches per "
                            "run), then one context without switches")
    log(f"[bench_trainer] seeds={out['seeds']}: c_step {1e3 * c_step:.2f} ms, fit {c_fit:.2f}s, "
        f"rollout {c_roll:.2f}s, sac {1e3 * c_sac:.3f} ms/update, calibration "
        f"{out['calibration']:.2f} -> run {out['run_60k_s']:.0f}s")


def run(preset: str = "thesis", seeds=None, steps: int | None = None, budget_s: float | None = None,
        algorithm: str | None = None, overrides: dict | None = None, log=print, on_seed=None) -> dict:
    """Every seed count in turn, sharing what is left of the budget with weights 2, 2, 1, 1...
    (the base and the next first); a later one is skipped when its share cannot pay a compile
    and two episodes as long as the base's. `on_seed(result so far)` after each."""
    p = PRESETS[preset]
    cfg = config(preset, algorithm, overrides)
    seeds = tuple(seeds or p["seeds"])
    steps = steps or p["steps"]
    deadline = Deadline(p["budget_s"] if budget_s is None else budget_s)
    out = {"preset": preset, "algorithm": cfg.algorithm, "scenario": p["scenario"],
           "device": jax.devices()[0].device_kind, "window_steps": steps,
           "solver_loops": cfg.env.solver_loops, "physics": cfg.env.physics, "overrides": overrides or {},
           "total_steps": cfg.total_steps, "schedule_total": schedule_counts(cfg, 0, cfg.total_steps),
           **{k: {} for k in SEED_KEYS}}
    base = None
    for i, s in enumerate(seeds):
        weights = [2 if j < 2 else 1 for j in range(i, len(seeds))]
        share = Deadline(deadline.left() * weights[0] / sum(weights))
        key = str(s)
        if base is not None:
            need = base["figures"]["compile_s"] + 2 * base["figures"]["phase_b"]["s"]
            if share.left() < need:
                out["by_seeds"][key] = {"skipped": f"~{need:.0f}s needed, {share.left():.0f}s left"}
                log(f"[bench_trainer] seeds={s} skipped: {out['by_seeds'][key]['skipped']}")
                continue
        try:
            r, saved = measure(cfg, s, steps, p["probes"], share, p["scenario"], base, log)
        except Exception as e:  # e.g. out of memory at 32 seeds: keep the others
            out["by_seeds"][key] = {"error": f"{type(e).__name__}: {e}"[:2000]}
            log(f"[bench_trainer] seeds={s} failed: {type(e).__name__}: {str(e)[:300]}")
            continue
        if base is None and saved is not None and r["phase_b"]:  # later seed counts start here
            base = {"state": saved, "figures": r,
                    "phase_a_s": r.get("phase_a_s", r.get("phase_a_flat_s"))}
        out["by_seeds"][key] = r
        out["compile_s"][key] = r["compile_s"]
        if "run_60k_s" in r or "run_60k_flat_s" in r:
            out["run_60k_s"][key] = r.get("run_60k_s", r.get("run_60k_flat_s"))
        out["steps_per_s"][key] = {ph: r[ph]["steps_per_s"] for ph in ("phase_a", "phase_b") if r[ph]}
        out["peak_mib"][key] = r["memory_mib"].get("peak_mib_in_use")
        if on_seed:
            on_seed(out)
    return out


def merge(acc: dict, new: dict) -> dict:
    """Joins two results of `run` (other seed counts) into one."""
    out = dict(acc, **{k: v for k, v in new.items() if k not in SEED_KEYS})
    for k in SEED_KEYS:
        out[k] = dict(acc.get(k, {}), **new.get(k, {}))
    return out


def trainer_env_us(parts: dict) -> float | None:
    """The env part's single-env latency with the trainer part's env physics; None if the env
    part did not measure it."""
    env, tr = parts["env"], parts.get("trainer") if isinstance(parts.get("trainer"), dict) else {}
    for kind, (key, _) in bench_env.ENV_OPTIONS.items():
        mode = tr.get(key, "mjx")
        if mode != env.get(key, "mjx"):
            return bench_env.variant_us(env, kind)[mode].get("1")
    return env["env_step_us"]["1"]


def floor_sum_60k(parts: dict, preset: str = "thesis") -> dict:
    """Sum of the component floors over a whole run (one seed, one context) from the figures of
    bench_env, bench_detection, bench_models and bench_agent: every step's env step and
    detect+record, and per period of the schedule a D_sub fit, a fit on all of D_z (the fit time
    interpolated linearly in rows between bench_models' two warm fits), a rollout when due and
    round(eta * F) SAC updates."""
    cfg = config(preset)
    need = (("env", "env_step_us"), ("detection", "detect_and_record_us_seeds1"),
            ("agent", "rollout_ms_default"), ("agent", "sac_train_us_per_update_1seed"))
    missing = [f"{part}: {key}" for part, key in need
               if not isinstance(parts.get(part), dict) or key not in parts[part]]
    fits = sorted((int(k.split("_")[1]), v) for k, v in (parts.get("models") or {}).items()
                  if k.startswith("fit_") and k.endswith("_warm_s") and k.split("_")[1].isdigit())
    if len(fits) < 2:
        missing.append("models: two fit_<rows>_warm_s figures")
    if not missing and trainer_env_us(parts) is None:
        missing.append("env: the single-env latency with the trainer's env options")
    if missing:
        return {"floor_sum_60k_s": None, "floor_missing": missing}
    env_us = trainer_env_us(parts)
    det_us = parts["detection"]["detect_and_record_us_seeds1"]
    roll_s = parts["agent"]["rollout_ms_default"] / 1e3
    sac_s = parts["agent"]["sac_train_us_per_update_1seed"] / 1e6
    (r0, t0), (r1, t1) = fits[0], fits[-1]

    def fit_s(n):
        return t0 * n / r0 if n <= r0 else t0 + (t1 - t0) * (n - r0) / (r1 - r0)

    periods = schedule_periods(cfg, 0, cfg.total_steps)
    breakdown = {"env": cfg.total_steps * env_us / 1e6, "detect": cfg.total_steps * det_us / 1e6,
                 "fit_sub": sum(fit_s(min(n, cfg.schedule.d_sub_size)) for n, *_ in periods),
                 "fit_all": sum(fit_s(min(n, cfg.cusum.dataset_capacity)) for n, *_ in periods),
                 "rollouts": roll_s * sum(r for *_, r in periods),
                 "sac": sac_s * sum(p[3] for p in periods)}
    return {"floor_sum_60k_s": sum(breakdown.values()), "floor_breakdown_s": breakdown,
            "floor_inputs": {"env_step_us": env_us, "detect_and_record_us": det_us,
                             "fit_rows_s": dict(fits), "rollout_s": roll_s, "sac_update_us": sac_s * 1e6},
            "floor_counts": schedule_counts(cfg, 0, cfg.total_steps)}


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1] if len(sys.argv) > 1 else "thesis"), indent=1, default=str))
