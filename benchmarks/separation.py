"""How far apart two contexts are per transition: the ceiling on any detector of a change (issue 32).

From the same (s, a) (the states of a uniform random policy in the reference context, reset every
episode), the difference d between the two contexts' outcomes Y = (s' - s, r) per output, against
the spread (std) of Y over those transitions; and the largest predictive std, as one share f of
that spread in every output, at which the context's own Gaussian model gathers h nats on the
reference context's model within `within` steps: the mean over transitions of the KL between the
two, sum_d d_d^2 / (2 (f spread_d)^2) per step, times `within`, equals h.

    python -m benchmarks.separation --context wind=-4
    python -m benchmarks.separation --context target_velocity=3 --steps 5000
    python -m benchmarks.separation --context wind=-4 --steps 20000 --preset quick  # and its model's std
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


def transitions(context: dict, reference: dict, steps: int, episode_length: int, seed: int) -> dict:
    """Per transition of a uniform random policy in the reference context: Y under the reference
    (y [T, D]), under the context from the same (s, a) (y_context), and the reference's x velocity."""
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
        actions = jax.random.uniform(k_act, (episode_length, env.act_dim), minval=-1.0, maxval=1.0)
        return jax.lax.scan(step, env.reset(k_reset), actions)[1]

    keys = jax.random.split(jax.random.key(seed), -(-steps // episode_length))
    parts = [jax.device_get(episode(k)) for k in keys]
    y, y_ctx, v, obs, act = (np.concatenate([p[i] for p in parts])[:steps] for i in range(5))
    return {"y": y, "y_context": y_ctx, "x_velocity": v, "obs": obs, "action": act}


def model_std(preset: str, t: dict, seed: int = 0) -> np.ndarray:
    """The preset's CUSUM ensemble fit on the first 80% of the reference transitions (as a context's
    fit: holdout split, early stop): per output, the median over the last 20% of its combined
    Gaussian's predictive std."""
    cfg = make_config("game_mbcd", preset)
    n = int(0.8 * len(t["y"]))
    obs, y = jnp.asarray(t["obs"]), jnp.asarray(t["y"])
    data = Transition(obs=obs[:n], action=jnp.asarray(t["action"][:n]), reward=y[:n, -1],
                      next_obs=obs[:n] + y[:n, :-1])
    k_init, k_fit = jax.random.split(jax.random.key(seed))
    state, _ = jax.jit(make_fit(cfg.model, cfg.fit))(k_fit, ensemble_init(k_init, cfg.model), data,
                                                       jnp.ones(n, bool))
    mean, var = ensemble_apply(cfg.model, state, obs[n:], jnp.asarray(t["action"][n:]))
    return np.median(np.sqrt(np.asarray(combine(mean, var)[1])), axis=0)


def separation(context: dict, reference: dict | None = None, steps: int = 3000, episode_length: int = 1000,
               seed: int = 0, h: float = 100.0, within: int = 200, preset: str | None = None) -> dict:
    """Per output of Y: mean |d|, mean d and the spread of Y; f_needed (the module's docstring);
    with a preset, its fitted model's predictive std per output (model_std) and what the change
    gives a detector at that std (_with_model)."""
    check_number("--steps", steps, lo=1, integer=True)
    check_number("--within", within, lo=1, integer=True)
    check_number("--h", h, lo=0, lo_open=True)
    if preset is not None:
        check_choice("--preset", preset, PRESETS)
    t = transitions(context, reference or {}, steps, episode_length, seed)
    d = (t["y_context"] - t["y"]).astype(np.float64)
    spread = t["y"].astype(np.float64).std(0)
    kl_at_spread = nats_per_step(d, spread)  # f = 1
    return {"context": context, "reference": reference or {}, "steps": steps,
            "mean_abs_d": np.abs(d).mean(0).tolist(), "mean_d": d.mean(0).tolist(), "spread": spread.tolist(),
            "f_needed": float(np.sqrt(kl_at_spread * within / h)), "h": h, "within": within,
            **({} if preset is None else _with_model(d, model_std(preset, t, seed), h))}


def nats_per_step(d: np.ndarray, std: np.ndarray) -> float:
    """Mean over transitions of the KL between two Gaussians of one std whose means differ by d,
    sum_d d^2 / (2 std^2) (gaussian_kl's value, in float64 numpy)."""
    return float(np.mean(np.sum(d ** 2 / (2 * np.asarray(std, np.float64) ** 2), axis=-1)))


def _with_model(d: np.ndarray, std: np.ndarray, h: float) -> dict:
    """The fitted model's std and, were its mean exact, the nats a step the change gives and the
    steps to gather h."""
    kl = nats_per_step(d, std)
    return {"model_std": std.tolist(), "model_nats_per_step": kl,
            "model_steps_to_h": int(np.ceil(h / kl)) if kl else None}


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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--context", required=True, metavar="NAME=V,...", help="the changed context's values")
    ap.add_argument("--reference", default="", metavar="NAME=V,...", help="default: healthy")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--h", type=float, default=100.0)
    ap.add_argument("--within", type=int, default=200)
    ap.add_argument("--preset", default=None, help="also fit this preset's ensemble on the reference "
                    "transitions and table its predictive std")
    a = ap.parse_args(argv)
    ctx, ref = parse_context(a.context), parse_context(a.reference, "--reference")
    r = separation(ctx, ref, a.steps, seed=a.seed, h=a.h, within=a.within, preset=a.preset)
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


if __name__ == "__main__":
    main()
