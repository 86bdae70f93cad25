"""MJX HalfCheetah: env step latency, and the solver-tolerance study (docs/ENV_SOLVER.md).

(a) Latency: microseconds per env step inside one jitted `lax.scan` of `scan_steps` steps, at the
project's EnvConfig, for vmapped batches of 1, 8, 64 and 1024 envs (the trainer always vmaps
over runs, so "1" is a vmapped batch of one), for one unbatched env, and with the other physics
(`EnvConfig.physics`: MJX, or MuJoCo's C engine on the host) by batch; one host-physics call
alone by rows and threads (`host_call_us`).
(b) Solver settings (Newton/CG iterations, line-search iterations, tolerance): each one's
single-env latency and, in the study (on by default off a GPU), its physics against brax's
default (4, 50): free rollouts of `study_steps` steps from `study_seeds` reset states under five
action families (smooth noise, uniform noise, sine gaits, bang-bang, a held pose), giving the
rollouts that turned non-finite, the state error (max and mean abs; the median step where it
first passes 0.01), the episode return's error per rollout and of the mean return, and the
one-step error from the reference's own states every `stride` steps (the model error that the
agent sees: max, 99th percentile, share of states reproduced exactly). A perturbed reference
(initial qvel + 1e-6) shows what chaos alone does to single rollouts.

`python -m benchmarks.bench_env study` runs the whole study here and writes
benchmarks/env_solver.json (read back by a later GPU run for its recommendation).
"""
from __future__ import annotations

import dataclasses
import json
import os
import pickle
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from benchmarks import Deadline, aot_compile, timed
from gmbcd_jax.envs.halfcheetah import (ACT_DIM, PHYSICS, EnvConfig, EnvParams,
                                        EnvState, HostPhysics, NonStationaryHalfCheetah)

STUDY_JSON = os.path.join(os.path.dirname(__file__), "env_solver.json")  # tracked: travels
FAMILIES = ("smooth", "uniform", "gait", "bang", "hold")
# Tolerance of the recommendation (against REFERENCE): every rollout finite, the one-step state
# error (max abs over obs dims) within TOL_STEP_ABS at every sampled state, and the mean episode
# return within TOL_RETURN_REL. Single rollouts are chaotic (see the perturbed reference), so the
# return is compared in the mean over all rollouts.
TOL_RETURN_REL = 0.01
TOL_STEP_ABS = 1e-3


@dataclasses.dataclass(frozen=True)
class Setting:
    name: str
    iterations: int
    ls_iterations: int
    opt: tuple = ()  # further (sys.opt field, value) pairs
    physics: str = "mjx"

    def env(self) -> NonStationaryHalfCheetah:
        env = NonStationaryHalfCheetah(EnvConfig(solver_iterations=self.iterations,
                                                 ls_iterations=self.ls_iterations, physics=self.physics))
        if self.opt:
            base = env.base.unwrapped
            base.sys = base.sys.tree_replace({f"opt.{k}": v for k, v in self.opt})
        return env


REFERENCE = Setting("newton_4_50", 4, 50)  # brax's default
SETTINGS = (  # in the order their latency is measured (the likeliest candidates first)
    Setting("newton_4_4", 4, 4),
    Setting("mujoco_c_4_4", 4, 4, physics="mujoco_c"),  # MuJoCo's C engine on the host
    Setting("newton_4_3", 4, 3),
    REFERENCE,
    Setting("newton_4_2", 4, 2),
    Setting("newton_3_4", 3, 4),
    Setting("newton_1_4", 1, 4),
    Setting("newton_2_4", 2, 4),
    Setting("newton_3_2", 3, 2),
    Setting("newton_4_1", 4, 1),
    Setting("newton_4_8", 4, 8),
    Setting("newton_2_2", 2, 2),
    Setting("newton_1_2", 1, 2),
    Setting("newton_1_8", 1, 8),
    Setting("newton_1_1", 1, 1),
    Setting("cg_4_4", 4, 4, (("solver", mjx.SolverType.CG),)),
    Setting("newton_4_4_tol1e-5", 4, 4, (("tolerance", jnp.float32(1e-5)),)),
    Setting("newton_100_50", 100, 50),  # converged: how far the reference itself is
)

PRESETS = {
    "thesis": dict(scan_steps=1000, batches=(1, 8, 64, 1024), repeats=3, settings=SETTINGS,
                   setting_steps=200,
                   host_rows=(1, 8, 64, 1024),
                   setting_kinds=("vmap1", "unbatched"),
                   variants=True, study=True, study_steps=1000, study_seeds=8, stride=10, budget_s=300),
    # CPU smoke test: one setting's latency, no study (`study tiny` runs a small one).
    "tiny": dict(scan_steps=20, batches=(1,), repeats=2, setting_steps=20,
                 settings=tuple(s for s in SETTINGS if s.name == "newton_1_1"),
                 setting_kinds=("vmap1",), variants=False,
                 host_rows=(1, 8),
                 study=False, study_steps=40,
                 study_seeds=1, stride=10, budget_s=120),
}


def project_setting() -> str:
    """Name of the SETTINGS entry equal to the project's default EnvConfig (or a new name)."""
    c = EnvConfig()
    for s in SETTINGS:
        if (s.iterations, s.ls_iterations, s.opt, s.physics) == (c.solver_iterations, c.ls_iterations,
                                                                 (), c.physics):
            return s.name
    return f"newton_{c.solver_iterations}_{c.ls_iterations}"


def actions(steps: int, seeds: int) -> np.ndarray:
    """[steps, families * seeds, 6] actions in [-1, 1]: each family for each seed."""
    dt = 0.05
    t = np.arange(steps)[:, None] * dt
    out = []
    for family in FAMILIES:
        for seed in range(seeds):
            rng = np.random.default_rng(1000 * FAMILIES.index(family) + seed)
            if family == "smooth":  # unit-variance AR(1) noise, correlation time 3 to 50 steps
                a = rng.uniform(0.02, 0.3)
                x, xs = rng.normal(size=ACT_DIM), []
                for _ in range(steps):
                    x = (1 - a) * x + np.sqrt(2 * a - a * a) * rng.normal(size=ACT_DIM)
                    xs.append(x)
                act = np.clip(np.stack(xs), -1, 1)
            elif family == "uniform":
                act = rng.uniform(-1, 1, (steps, ACT_DIM))
            elif family in ("gait", "bang"):
                f = rng.uniform(1.0, 4.0)
                wave = np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi, ACT_DIM))
                act = (np.clip(rng.uniform(0.6, 1.2) * wave + rng.uniform(-0.2, 0.2, ACT_DIM), -1, 1)
                       if family == "gait" else np.sign(wave))
            else:  # hold: one random pose
                act = np.broadcast_to(rng.uniform(-1, 1, ACT_DIM), (steps, ACT_DIM))
            out.append(act)
    return np.stack(out, axis=1).astype(np.float32)


def _scan_fn(env: NonStationaryHalfCheetah, batched: bool):
    """(states, actions [T, (R,) 6]) -> (final obs, return): the latency probe."""
    params = EnvParams.default()
    step = jax.vmap(env.step, in_axes=(0, 0, None)) if batched else env.step

    def run(state, acts):
        def f(s, a):
            s, info = step(s, a, params)
            return s, info.reward
        s, r = jax.lax.scan(f, state, acts)
        return s.obs, r.sum(0)
    return jax.jit(run)


def latency_us(env, state, steps: int, repeats: int) -> tuple[float, float]:
    """(us per env step, compile seconds) of a `steps`-long scan from `state` (a batch of
    EnvStates, or one unbatched EnvState)."""
    batched = state.obs.ndim == 2
    n = state.obs.shape[0] if batched else 1
    state = state.replace(pipeline_state=env.physics_state(state.pipeline_state))
    acts = actions(steps, 1)[:, :1]
    acts = jnp.asarray(np.tile(acts, (1, n, 1)) if batched else acts[:, 0])
    compiled, lower_s, compile_s = aot_compile(_scan_fn(env, batched), state, acts)
    return 1e6 * timed(compiled, state, acts, repeats=repeats) / steps, lower_s + compile_s


# env options measured beside the default, by the kind in their result keys
# (env_step_us_<kind>_<mode>_<batch>): (EnvConfig field, modes)
ENV_OPTIONS = {"physics": ("physics", PHYSICS)}


def variant_us(env: dict, kind: str) -> dict:
    """{mode: {batch: us per env step}} of an env option (kind "physics")
    from the env part: the default mode's are its `env_step_us` (an env part without the option's
    key predates it: "mjx")."""
    key, modes = ENV_OPTIONS[kind]
    default = env.get(key, "mjx")
    return {m: dict(env.get("env_step_us") or {}) if m == default else
            {k.rsplit("_", 1)[1]: v for k, v in env.items() if k.startswith(f"env_step_us_{kind}_{m}_")}
            for m in modes}


def host_call_us(rows: tuple[int, ...], repeats: int) -> dict:
    """{rows: {threads: us}} of one `HostPhysics` call alone (physics="mujoco_c", no JAX) on that
    many reset states with random controls, by thread count (1 to the cores, powers of 2; every
    thread takes at least one row)."""
    env = NonStationaryHalfCheetah(EnvConfig(physics="mujoco_c"))
    host, m, n_max = env.host, env.host.model, max(rows)
    ctrl = np.random.default_rng(0).uniform(-1, 1, (n_max, m.nu))
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), n_max)).pipeline_state
    packed = np.asarray(jax.vmap(host.pack)(states, ctrl, np.zeros((n_max, m.nbody, 6))))
    out = {}
    for n in rows:
        threads = [t for t in (1, 2, 4, 8, 16, 32, 64) if t <= min(n, os.cpu_count() or 1)]
        out[str(n)] = {str(t): 1e6 * timed(HostPhysics(m, host.n_frames, t, min_rows=1), packed[:n],
                                           repeats=max(repeats, 3000 // n)) for t in threads}
    return out


def reset_states(n: int) -> EnvState:
    """n reset states of the project env (the initial state of every setting's rollouts)."""
    env = NonStationaryHalfCheetah(EnvConfig())
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), n))


# ---- the study ---------------------------------------------------------------------------------

def _study_fn(env: NonStationaryHalfCheetah, stride: int):
    """Free rollouts of a batch, with snapshots every `stride` steps, and one-step predictions
    from given snapshots. Rollouts run one after another (`lax.map`): vmapped, MJX's solver
    conditionals become selects and run every iteration, which is far slower on a CPU."""
    params = EnvParams.default()

    def rollout(state, acts):  # one rollout: acts [T, 6]
        state = state.replace(pipeline_state=env.physics_state(state.pipeline_state))
        def block(s, a_blk):
            def f(s, a):
                s, info = env.step(s, a, params)
                return s, (s.obs, info.reward)
            s1, out = jax.lax.scan(f, s, a_blk)
            return s1, (out, s.pipeline_state)
        _, ((obs, rew), snaps) = jax.lax.scan(block, state, acts.reshape(-1, stride, acts.shape[-1]))
        return obs.reshape(acts.shape[0], -1), rew.reshape(-1), snaps

    def one_step(snap, act):
        s, info = env.step(EnvState(pipeline_state=env.physics_state(snap), obs=jnp.zeros(17)), act, params)
        return s.obs, info.reward

    def run(states, acts, snaps, acts0):
        """states [R], acts [T, R, 6], snaps [B, R], acts0 [B, R, 6] -> ([T, R] outputs, snaps
        [B, R]) and the one-step ([B, R]) outputs."""
        obs, rew, new_snaps = jax.lax.map(lambda x: rollout(*x), (states, acts.swapaxes(0, 1)))
        b, r = acts0.shape[:2]
        flat = lambda x: x.reshape((b * r,) + x.shape[2:])
        obs1, rew1 = jax.lax.map(lambda x: one_step(*x), (jax.tree.map(flat, snaps), flat(acts0)))
        swap = lambda x: x.swapaxes(0, 1)
        return ((swap(obs), swap(rew), jax.tree.map(swap, new_snaps)),
                (obs1.reshape(b, r, -1), rew1.reshape(b, r)))

    return jax.jit(run)


def _metrics(obs, rew, ref_obs, ref_rew, step_obs=None, ref_step_obs=None) -> dict:
    """Free-rollout errors over the rollouts that stayed finite, the returns' errors (per
    rollout, and of the mean return: chaos makes single rollouts diverge, not their statistics),
    and the one-step errors."""
    finite = np.isfinite(obs).all((0, 2)) & np.isfinite(rew).all(0)          # [R]
    err = np.abs(obs.astype(np.float64) - ref_obs)[:, finite]                 # [T, R', 17]
    ret, ref_ret = rew.astype(np.float64).sum(0), ref_rew.sum(0)
    rel = np.abs(ret - ref_ret) / np.abs(ref_ret)
    past = err.max(-1) > 1e-2                                                 # [T, R']
    first = np.where(past.any(0), past.argmax(0), obs.shape[0])
    n_seeds = obs.shape[1] // len(FAMILIES)
    fam = lambda x, i: x[i * n_seeds:(i + 1) * n_seeds]
    bias = lambda a, b: float(abs(a.mean() - b.mean()) / abs(b.mean()))
    out = {"nonfinite_rollouts": int((~finite).sum()),
           "state_err_max": float(err.max()), "state_err_mean": float(err.mean()),
           "qpos_err_max": float(err[..., :8].max()),
           "steps_to_0.01_median": float(np.median(first)),
           "return_rel_err_mean": float(rel.mean()), "return_rel_err_max": float(rel.max()),
           "mean_return_bias": bias(ret, ref_ret),
           "mean_return_bias_by_family": {f: bias(fam(ret, i), fam(ref_ret, i)) for i, f in enumerate(FAMILIES)},
           "return_rel_err_by_family": {f: float(fam(rel, i).mean()) for i, f in enumerate(FAMILIES)}}
    if step_obs is not None:
        e1 = np.abs(step_obs.astype(np.float64) - ref_step_obs).max(-1).ravel()  # per state
        e1 = np.where(np.isfinite(e1), e1, np.inf)
        out.update({"step1_err_max": float(e1.max()), "step1_err_mean": float(e1[np.isfinite(e1)].mean()),
                    "step1_err_p99": float(np.quantile(e1, 0.99)),
                    "step1_share_over_1e-3": float((e1 > 1e-3).mean()),
                    "step1_share_exact": float((e1 == 0).mean())})
    return out


def study(p: dict, deadline: Deadline, log=print, done: dict | None = None, save=None) -> dict:
    """Accuracy of every setting against REFERENCE (see the module docstring); rows in `done`
    (of an interrupted study of the same sizes) are kept, `save(result)` follows every row."""
    steps, stride = p["study_steps"], p["stride"]
    acts = jnp.asarray(actions(steps, p["study_seeds"]))
    a0 = acts[::stride]                                      # actions at the snapshots
    rows = {}
    t0 = time.perf_counter()
    state = reset_states(acts.shape[1])                      # seed i's state starts all families
    state = jax.tree.map(lambda x: x[np.arange(acts.shape[1]) % p["study_seeds"]], state)
    cache = os.path.join(tempfile.gettempdir(), f"gmbcd_env_reference_{steps}_{acts.shape[1]}_{stride}.pkl")
    if os.path.exists(cache):  # the reference's rollouts of an interrupted study
        with open(cache, "rb") as f:
            ref_obs, ref_rew, snaps, rows["reference_qvel+1e-6"] = pickle.load(f)
    else:
        ref_fn = _study_fn(REFERENCE.env(), stride)
        dummy = jax.tree.map(lambda x: jnp.broadcast_to(x, (steps // stride,) + x.shape), state.pipeline_state)
        (ref_obs, ref_rew, snaps), _ = jax.device_get(ref_fn(state, acts, dummy, a0))
        nudged = state.replace(pipeline_state=state.pipeline_state.replace(
            qvel=state.pipeline_state.qvel + 1e-6))
        (obs, rew, _), _ = jax.device_get(ref_fn(nudged, acts, dummy, a0))
        rows["reference_qvel+1e-6"] = _metrics(obs, rew, ref_obs, ref_rew)
        with open(cache, "wb") as f:
            pickle.dump((ref_obs, ref_rew, snaps, rows["reference_qvel+1e-6"]), f)
    ref_step_obs = ref_obs[::stride]                         # obs after the step from each snapshot
    ref_obs, ref_rew = np.asarray(ref_obs, np.float64), np.asarray(ref_rew, np.float64)
    log(f"[bench_env] study reference: {time.perf_counter() - t0:.0f}s")
    rows[REFERENCE.name] = _metrics(ref_obs, ref_rew, ref_obs, ref_rew, ref_step_obs, ref_step_obs)
    result = {"steps": steps, "rollouts": int(acts.shape[1]), "families": list(FAMILIES),
              "stride": stride, "rows": rows}
    for s in p["settings"]:
        if s == REFERENCE:
            continue
        if done and "skipped" not in done.get(s.name, {"skipped": 1}):
            rows[s.name] = done[s.name]
            continue
        if deadline.over():
            rows[s.name] = {"skipped": "time budget spent"}
            continue
        t0 = time.perf_counter()
        (obs, rew, _), (step_obs, _) = jax.device_get(_study_fn(s.env(), stride)(state, acts, snaps, a0))
        rows[s.name] = _metrics(obs, rew, ref_obs, ref_rew, step_obs, ref_step_obs)
        log(f"[bench_env] study {s.name}: {time.perf_counter() - t0:.0f}s "
            f"mean_return_bias={rows[s.name]['mean_return_bias']:.2e} "
            f"step1_err_max={rows[s.name]['step1_err_max']:.2e}")
        if save:
            save(result)
    return result


def recommend(accuracy: dict, latency: dict) -> dict:
    """The fastest setting within tolerance (TOL_RETURN_REL, TOL_STEP_ABS) with a latency."""
    ok = [n for n, r in accuracy.items()
          if r.get("nonfinite_rollouts", 1) == 0 and r.get("mean_return_bias", 1.0) <= TOL_RETURN_REL
          and r.get("step1_err_max", 1.0) <= TOL_STEP_ABS and n in latency]
    best = min(ok, key=lambda n: latency[n]) if ok else None
    return {"setting": best, "latency_us": latency.get(best), "within": sorted(ok),
            "tolerance": {"nonfinite_rollouts": 0, "mean_return_bias": TOL_RETURN_REL,
                          "step1_err_max": TOL_STEP_ABS}}


def run(preset: str = "thesis", study_on: bool | None = None, budget_s: float | None = None,
        log=print, done: dict | None = None, save=None, **overrides) -> dict:
    """The latencies and, if study_on, the study (`done`, `save`: see `study`); overrides
    replace entries of the preset."""
    p = dict(PRESETS[preset], **overrides)
    deadline = Deadline(p["budget_s"] if budget_s is None else budget_s)
    study_on = p["study"] and jax.default_backend() == "cpu" if study_on is None else study_on
    steps, reps = p["scan_steps"], p["repeats"]
    default = project_setting()
    env = NonStationaryHalfCheetah(EnvConfig())
    out = {"device": jax.devices()[0].device_kind, "preset": preset, "project_setting": default,
           "solver_loops": env.cfg.solver_loops, "physics": env.cfg.physics,
           "scan_steps": steps, "env_step_us": {}, "env_steps_per_s": {}, "env_compile_s": {}}
    states = reset_states(max(p["batches"]))
    first = lambda n: jax.tree.map(lambda x: x[:n], states)
    one = jax.tree.map(lambda x: x[0], states)
    others = {ph: NonStationaryHalfCheetah(EnvConfig(physics=ph)) for ph in PHYSICS if ph != env.cfg.physics}

    def variant(name, e, st):
        if deadline.over():
            out.setdefault("skipped", []).append(name)
            return
        out[f"env_step_us_{name}"], out["env_compile_s"][name] = latency_us(e, st, steps, reps)
        log(f"[bench_env] {name}: {out[f'env_step_us_{name}']:.1f} us/step "
            f"(compile {out['env_compile_s'][name]:.1f}s)")

    for n in p["batches"]:  # each batch with the project's env, then with the other physics
        us, comp = latency_us(env, first(n), steps, reps)
        out["env_step_us"][str(n)], out["env_compile_s"][str(n)] = us, comp
        out["env_steps_per_s"][str(n)] = n * 1e6 / us
        log(f"[bench_env] batch {n}: {us:.1f} us/step (compile {comp:.1f}s)")
        for ph, e in others.items() if p["variants"] else ():
            variant(f"physics_{ph}_{n}", e, first(n))
    if p["host_rows"] and not deadline.over():
        out["host_call_us"] = host_call_us(p["host_rows"], reps)
    if p["variants"]:  # one unbatched env
        variant("unbatched_1", env, one)

    latency, unbatched, skipped = {default: out["env_step_us"]["1"]}, {}, []
    for kind in p["setting_kinds"]:  # every setting's vmapped latency first, then unbatched
        for s in p["settings"]:
            table = latency if kind == "vmap1" else unbatched
            if s.name in table:
                continue
            if deadline.over():
                skipped.append(f"{s.name}:{kind}")
                continue
            table[s.name] = latency_us(s.env(), first(1) if kind == "vmap1" else one,
                                       p["setting_steps"], reps)[0]
            log(f"[bench_env] {s.name} {kind}: {table[s.name]:.1f} us/step")
    out["solver_latency_us"], out["solver_latency_unbatched_us"] = latency, unbatched
    if skipped:
        out.setdefault("skipped", []).extend(skipped)

    if study_on:
        out["study"] = study(p, deadline, log, done, save)
        accuracy, source = out["study"]["rows"], "this run"
    elif os.path.exists(STUDY_JSON):
        with open(STUDY_JSON) as f:
            saved = json.load(f)
        accuracy, source = saved["study"]["rows"], f"{STUDY_JSON} ({saved.get('device')})"
    else:
        accuracy, source = {}, "none"
    out["recommended"] = dict(recommend(accuracy, latency), accuracy_from=source)
    return out


def markdown(result: dict) -> str:
    """The study as a markdown table (docs/ENV_SOLVER.md)."""
    cols = ("nonfinite_rollouts", "step1_err_max", "step1_err_p99", "step1_share_exact",
            "state_err_mean", "steps_to_0.01_median", "return_rel_err_mean", "mean_return_bias")
    lines = ["| setting | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in result["study"]["rows"].items():
        f = lambda k: "-" if k not in r else (f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]))
        cells = ["skipped"] * len(cols) if "skipped" in r else [f(k) for k in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "study":  # the full study on this machine, saved (and resumed)
        preset = args[1] if len(args) > 1 else "thesis"
        sizes = {k: PRESETS[preset][k] for k in ("study_steps", "study_seeds", "stride")}

        def save_json(obj):
            with open(STUDY_JSON + ".tmp", "w") as fh:
                json.dump(obj, fh, indent=1)
            os.replace(STUDY_JSON + ".tmp", STUDY_JSON)
        old = json.load(open(STUDY_JSON)) if os.path.exists(STUDY_JSON) else {}
        done = old["study"]["rows"] if old.get("sizes") == sizes else None
        res = run(preset, study_on=True, budget_s=float(args[2]) if len(args) > 2 else 3600,
                  batches=(1,), variants=False, setting_kinds=(), done=done,
                  save=lambda st: save_json({"device": jax.devices()[0].device_kind, "sizes": sizes,
                                             "partial": True, "study": st}))
        save_json(dict(res, sizes=sizes))
        print(markdown(res))
        print(json.dumps(res["recommended"], indent=1))
    else:
        print(json.dumps(run(args[0] if args else "thesis"), indent=1))
