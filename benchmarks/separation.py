"""How far apart two contexts are per transition: the ceiling on any detector of a change (issue 32).

From the same (s, a) (the states of a uniform random policy in the reference context, reset every
episode), the difference d between the two contexts' outcomes Y = (s' - s, r) per output, against
the spread (std) of Y over those transitions; and the largest predictive std, as one share f of
that spread in every output, at which the context's own Gaussian model gathers h nats on the
reference context's model within `within` steps: the mean over transitions of the KL between the
two, sum_d d_d^2 / (2 (f spread_d)^2) per step, times `within`, equals h. With --preset, also that
preset's CUSUM ensemble fit on the reference's first 80%, and on the last 20% (or, with
--held-smooth, as many fresh transitions of a smoothed policy) what two kinds of "new" hypothesis
make of its residuals, no change (the reference: largest W) and the change (the
context, from the same (s, a): steps to h): the detector's (a larger variance, eqs. 16-17) and a
mean shift by the running mean of the standardized residuals (`cusum.new_mode: mean`).

    python -m benchmarks.separation --context wind=-4
    python -m benchmarks.separation --context target_velocity=3 --steps 5000
    python -m benchmarks.separation --context wind=-4 --steps 20000 --preset quick  # and its model's std
    python -m benchmarks.separation --context wind=-4 --steps 20000 --preset thesis --held-smooth 0.9  # detectors off-policy
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from gmbcd_jax.buffers import Transition
from gmbcd_jax.config import make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.envs.halfcheetah import EnvConfig, EnvParams, NonStationaryHalfCheetah
from gmbcd_jax.models.ensemble import combine, ensemble_apply, ensemble_init, model_targets
from gmbcd_jax.models.training import make_fit
from gmbcd_jax.validation import PRESETS, ConfigError, check_choice, check_keys, check_number


def env_params(values: dict, where: str = "--context") -> EnvParams:
    """EnvParams of a context: the healthy values with values' fields replaced, checked as a
    scenario's context (names, ranges)."""
    check_keys(f"{where}.", values, schedules.PARAM_NAMES)
    return schedules.params_at(schedules.from_contexts([{**values, "duration": 1}], where), 0)[0]


def transitions(context: dict, reference: dict, steps: int, episode_length: int, seed: int,
                smooth: float = 0.0) -> dict:
    """Per transition of a random policy in the reference context: Y under the reference (y [T, D]),
    under the context from the same (s, a) (y_context), and the reference's x velocity. The policy's
    actions are a_t = smooth a_{t-1} + sqrt(1 - smooth^2) e_t, clipped to [-1, 1], e_t uniform on
    [-1, 1] (smooth 0: uniform)."""
    env = NonStationaryHalfCheetah(EnvConfig(physics="mujoco_c", episode_length=episode_length))
    ref, ctx = env_params(reference, "--reference"), env_params(context)

    def step(state, action):
        nxt, info = env.step(state, action, ref)
        alt, alt_info = env.step(state, action, ctx)
        return nxt, (model_targets(state.obs, info.reward, nxt.obs),
                     model_targets(state.obs, alt_info.reward, alt.obs), info.x_velocity, state.obs, action)

    @jax.jit
    def episode(key):
        k_reset, k_act = jax.random.split(key)
        noise = jax.random.uniform(k_act, (episode_length, env.act_dim), minval=-1.0, maxval=1.0)
        ar = lambda a, e: (lambda b: (b, b))(jnp.clip(smooth * a + np.sqrt(1 - smooth ** 2) * e, -1.0, 1.0))
        actions = jax.lax.scan(ar, jnp.zeros(env.act_dim), noise)[1]
        return jax.lax.scan(step, env.reset(k_reset), actions)[1]

    keys = jax.random.split(jax.random.key(seed), -(-steps // episode_length))
    parts = [jax.device_get(episode(k)) for k in keys]
    y, y_ctx, v, obs, act = (np.concatenate([p[i] for p in parts])[:steps] for i in range(5))
    return {"y": y, "y_context": y_ctx, "x_velocity": v, "obs": obs, "action": act}


def held_out_gaussian(preset: str, t: dict, held: dict, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The preset's CUSUM ensemble fit on the first 80% of the reference transitions t (as a
    context's fit: holdout split, early stop): its combined Gaussian's mean and std [T_held, D] on
    the held-out transitions `held`."""
    cfg = make_config("game_mbcd", preset)
    n = _n_fit(t)
    obs, y = jnp.asarray(t["obs"]), jnp.asarray(t["y"])
    data = Transition(obs=obs[:n], action=jnp.asarray(t["action"][:n]), reward=y[:n, -1],
                      next_obs=obs[:n] + y[:n, :-1])
    k_init, k_fit = jax.random.split(jax.random.key(seed))
    state, _ = jax.jit(make_fit(cfg.model, cfg.fit))(k_fit, ensemble_init(k_init, cfg.model), data,
                                                       jnp.ones(n, bool))
    mean, var = ensemble_apply(cfg.model, state, jnp.asarray(held["obs"]), jnp.asarray(held["action"]))
    mu, v = combine(mean, var)
    return np.asarray(mu, np.float64), np.sqrt(np.asarray(v, np.float64))


def cusum_path(llr: np.ndarray) -> np.ndarray:
    """W_t = max(0, W_{t-1} + llr_t) from W_0 = 0, never reset: [T]."""
    W, w = np.empty(len(llr)), 0.0
    for i, x in enumerate(llr):
        w = max(0.0, w + float(x))
        W[i] = w
    return W


def mean_shift_cusum(u: np.ndarray, tau: float, cost: float) -> np.ndarray:
    """W_t [T] of a CUSUM whose "new" hypothesis shifts the live Gaussian's mean by m std per output,
    m the running mean (time constant tau, from 0) of the standardized residuals u [T, D] before
    step t: log-ratio sum_d (u_d m_d - m_d^2 / 2) - cost."""
    before = np.empty_like(u, dtype=np.float64)
    m = np.zeros(u.shape[-1])
    for i, x in enumerate(u):
        before[i], m = m, m + (x - m) / tau
    return cusum_path((u * before).sum(-1) - (before * before).sum(-1) / 2 - cost)


def variance_cusum(u: np.ndarray, delta: float) -> np.ndarray:
    """W_t [T] under the public code's joint "new" hypothesis (eqs. 16-17, std mode, no floor): the
    live Gaussian centred delta std from the observation, log-ratio (sum_d u_d^2 - D delta^2) / 2."""
    return cusum_path(((u * u).sum(-1) - u.shape[-1] * delta ** 2) / 2)


def first_crossing(W: np.ndarray, h: float) -> int | None:
    """Steps until W first exceeds h (1 = the first step), or None."""
    hit = np.flatnonzero(W > h)
    return int(hit[0]) + 1 if hit.size else None


def _detectors(mu, std, held, h, taus, costs, delta) -> list[dict]:
    """Per "new" hypothesis: the largest W over the held-out reference transitions (no change: any
    crossing of h is a false alarm) and the steps to h on the context's from the same (s, a)."""
    u_ref, u_ctx = ((held[k] - mu) / std for k in ("y", "y_context"))
    rows = [("variance", {"delta": delta}, lambda u: variance_cusum(u, delta))]
    rows += [("mean_shift", {"tau": tau, "cost": c}, lambda u, tau=tau, c=c: mean_shift_cusum(u, tau, c))
             for tau in taus for c in costs]
    return [{"new": kind, **knobs, "reference_max_W": float(run(u_ref).max()),
             "reference_steps": len(u_ref), "context_steps_to_h": first_crossing(run(u_ctx), h)}
            for kind, knobs, run in rows]


def separation(context: dict, reference: dict | None = None, steps: int = 3000, episode_length: int = 1000,
               seed: int = 0, h: float = 100.0, within: int = 200, preset: str | None = None,
               taus=(25.0, 50.0, 100.0), costs=(0.0, 0.25, 0.5), delta: float = 2.0,
               held_smooth: float | None = None) -> dict:
    """Per output of Y: mean |d|, mean d and the spread of Y; f_needed (the module's docstring);
    with a preset, its fitted model's predictive std per output (the median over the held-out
    transitions), what the change gives a detector at that std were its mean exact (_with_model),
    and what two kinds of "new" hypothesis make of the model's own residuals (_detectors). The
    held-out transitions are the last 20% of the uniform policy's, or, with held_smooth, as many
    fresh ones of a policy of that action smoothing (transitions): a policy the model has not seen."""
    check_number("--steps", steps, lo=1, integer=True)
    check_number("--within", within, lo=1, integer=True)
    check_number("--h", h, lo=0, lo_open=True)
    if preset is not None:
        check_choice("--preset", preset, PRESETS)
    for tau in taus:
        check_number("--tau", tau, lo=1)
    for c in costs:
        check_number("--cost", c, lo=0)
    if held_smooth is not None:
        check_number("--held-smooth", held_smooth, lo=0, hi=1, hi_open=True)
    t = transitions(context, reference or {}, steps, episode_length, seed)
    d = (t["y_context"] - t["y"]).astype(np.float64)
    spread = t["y"].astype(np.float64).std(0)
    kl_at_spread = nats_per_step(d, spread)  # f = 1
    return {"context": context, "reference": reference or {}, "steps": steps,
            "mean_abs_d": np.abs(d).mean(0).tolist(), "mean_d": d.mean(0).tolist(), "spread": spread.tolist(),
            "f_needed": float(np.sqrt(kl_at_spread * within / h)), "h": h, "within": within,
            **({} if preset is None else
               _with_model(d, t, _held_out(t, held_smooth, context, reference or {}, episode_length, seed),
                           preset, seed, h, taus, costs, delta))}


def _n_fit(t: dict) -> int:
    """The transitions of t the model is fit on: the first 80%."""
    return int(0.8 * len(t["y"]))


def _held_out(t: dict, smooth, context, reference, episode_length, seed) -> dict:
    """The last 20% of t, or as many fresh transitions of the smooth policy (another seed)."""
    n = _n_fit(t)
    if smooth is None:
        return {k: v[n:] for k, v in t.items()}
    return transitions(context, reference, len(t["y"]) - n, episode_length, seed + 1, smooth)


def nats_per_step(d: np.ndarray, std: np.ndarray) -> float:
    """Mean over transitions of the KL between two Gaussians of one std whose means differ by d,
    sum_d d^2 / (2 std^2) (gaussian_kl's value, in float64 numpy)."""
    return float(np.mean(np.sum(d ** 2 / (2 * np.asarray(std, np.float64) ** 2), axis=-1)))


def _with_model(d, t, held, preset, seed, h, taus, costs, delta) -> dict:
    """The fitted model's std (median over the held-out transitions) and, were its mean exact, the
    nats a step the change gives and the steps to gather h; and its "new" hypotheses (_detectors)."""
    mu, std = held_out_gaussian(preset, t, held, seed)
    kl = nats_per_step(d, np.median(std, axis=0))
    return {"model_std": np.median(std, axis=0).tolist(), "model_nats_per_step": kl,
            "model_steps_to_h": int(np.ceil(h / kl)) if kl else None,
            "detectors": _detectors(mu, std, held, h, taus, costs, delta)}


def parse_context(text: str, where: str = "--context") -> dict:
    """"wind=-4,leg_factor=0" -> {"wind": -4.0, "leg_factor": 0.0}; an error names the item."""
    out = {}
    for item in filter(None, text.split(",")):
        name, _, value = item.partition("=")  # no "=": value "", not a number
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(where, item, "want NAME=NUMBER") from None
    env_params(out, where)  # names and ranges checked before anything compiles
    return out


def parse_numbers(text: str, where: str) -> tuple[float, ...]:
    """"25,50" -> (25.0, 50.0); an error names the option."""
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(where, text, "want comma-separated numbers") from None


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--context", required=True, metavar="NAME=V,...", help="the changed context's values")
    ap.add_argument("--reference", default="", metavar="NAME=V,...", help="default: healthy")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--h", type=float, default=100.0)
    ap.add_argument("--within", type=int, default=200)
    ap.add_argument("--preset", default=None, help="also fit this preset's ensemble on the reference "
                    "transitions and table its predictive std and its detectors")
    ap.add_argument("--tau", default="25,50,100", help="the mean-shift \"new\" hypothesis's time constants")
    ap.add_argument("--cost", default="0,0.25,0.5", help="... and its costs in nats a step")
    ap.add_argument("--delta", type=float, default=2.0, help="the variance \"new\" hypothesis's shift")
    ap.add_argument("--held-smooth", type=float, default=None, metavar="RHO",
                    help="hold out fresh transitions of a policy with this action smoothing (0 <= RHO < 1)")
    a = ap.parse_args(argv)
    ctx, ref = parse_context(a.context), parse_context(a.reference, "--reference")
    r = separation(ctx, ref, a.steps, seed=a.seed, h=a.h, within=a.within, preset=a.preset,
                   taus=parse_numbers(a.tau, "--tau"), costs=parse_numbers(a.cost, "--cost"), delta=a.delta,
                   held_smooth=a.held_smooth)
    names = [f"d_obs{i}" for i in range(len(r["spread"]) - 1)] + ["r"]
    std = r.get("model_std") or [float("nan")] * len(names)
    print("| output | mean abs d | mean d | spread | mean abs d / spread | model std / spread |\n"
          "|---|---|---|---|---|---|")
    for n, ad, md, sp, m in zip(names, r["mean_abs_d"], r["mean_d"], r["spread"], std):
        print(f"| {n} | {ad:.4g} | {md:.4g} | {sp:.4g} | {ad / sp:.3g} | {m / sp:.3g} |")
    print(f"a model of the context gathers h = {r['h']:g} nats within {r['within']} steps only if its "
          f"predictive std is at most {r['f_needed']:.3g} x the spread in every output")
    if "model_std" in r:
        steps = r["model_steps_to_h"]
        print(f"the {a.preset} model's std (its mean exact): {r['model_nats_per_step']:.4g} nats a step, "
              f"h in {'never' if steps is None else f'{steps} steps'}")
        policy = "uniform" if a.held_smooth is None else f"smoothed {a.held_smooth:g}"
        print(f"\nits \"new\" hypotheses on its own residuals ({r['detectors'][0]['reference_steps']} held-out "
              f"transitions of each context, from the same (s, a), {policy} policy; no density floor, no gate):\n"
              "| new | knobs | reference: largest W | context: steps to h |\n|---|---|---|---|")
        for row in r["detectors"]:
            knobs = ", ".join(f"{k} {row[k]:g}" for k in ("delta", "tau", "cost") if k in row)
            hit = row["context_steps_to_h"]
            print(f"| {row['new']} | {knobs} | {row['reference_max_W']:.1f} | {'never' if hit is None else hit} |")


if __name__ == "__main__":
    main()
