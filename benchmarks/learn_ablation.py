"""Learning-curve ablations of the policy player: the project's `sac` (model-free) under variants of
its traced schedule, every variant x seed one run of a single vmapped batch (one compilation),
with a deterministic evaluation episode of every run's policy every `--eval-every` env steps.

Variants (traced, so they share the compilation): F (SAC steps come as eta * F every F env steps),
learning_starts (no SAC step before the context holds that many samples) and random_steps
(uniform random actions for the run's first steps). Static changes (`--set sac.init_alpha=0.1`,
`--set env.ls_iterations=50`) need one process each.

    python -m benchmarks.learn_ablation --steps 30000 --seeds 0,1,2 --out ablation.json
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.run import set_overrides
from gmbcd_jax.config import make_config, to_dict
from gmbcd_jax.envs.schedules import builtin
from gmbcd_jax.trainer.evaluate import evaluate_policy
from gmbcd_jax.trainer.runner import BatchRun

# name: (F, learning_starts, random_steps)
VARIANTS = {
    "F50_start0": (50, 0, 0),
    "F50_start5000": (50, 5000, 5000),
    "F1_start0": (1, 0, 0),
    "F1_start100": (1, 100, 100),
    "F1_start5000": (1, 5000, 5000),
}


def run(steps: int, seeds: list[int], variants: list[str], overrides: dict, eval_every: int,
        preset: str = "thesis", save=lambda result: None, log=print) -> dict:
    """Every run's evaluations; save(result so far) after each of them."""
    cfg = make_config("sac", preset, {**overrides, "total_steps": steps})
    runs = [(v, s) for v in variants for s in seeds]
    batch = BatchRun(cfg, builtin("stationary", steps), [s for _, s in runs])
    f, starts, rand = (jnp.asarray([VARIANTS[v][i] for v, _ in runs], jnp.int32) for i in range(3))
    batch.params = batch.place(batch.params.replace(
        f_values=f[:, None], learning_starts=starts, random_steps=rand))
    episodes = eval_every // cfg.episode_length
    chunk = batch.chunk(episodes)
    trainer = batch.trainer

    @jax.jit
    def evaluate(state):
        policies = jax.tree.map(lambda x: x[:, 0], state.lib.slots.agent.policy_params)
        keys = jax.vmap(lambda i: jax.random.key(1_000_000 + i))(jnp.arange(len(runs)))
        rewards, velocity = jax.vmap(lambda p, k: evaluate_policy(trainer.env, cfg.sac, p, k))(policies, keys)
        return rewards.sum(-1), velocity.mean(-1)

    state, t0 = batch.init(), time.perf_counter()
    curves = {f"{v}/{s}": [] for v, s in runs}
    train_returns = {k: [] for k in curves}
    result = {"config": to_dict(cfg), "variants": {v: VARIANTS[v] for v in variants}, "seeds": seeds,
              "curves": curves, "train_returns": train_returns,
              "device": jax.devices()[0].device_kind, "host": platform.node()}
    for done in range(eval_every, steps + 1, eval_every):
        state, m = chunk(state, batch.params)
        ret, vel = (np.asarray(x) for x in evaluate(state))
        ep_ret = np.asarray(m.ret)  # [runs, episodes]
        for i, k in enumerate(curves):
            curves[k].append({"step": done, "eval_return": float(ret[i]), "eval_velocity": float(vel[i])})
            train_returns[k] += ep_ret[i].tolist()
        result["wall_s"] = time.perf_counter() - t0
        save(result)
        log(f"[learn_ablation] {done} steps, {result['wall_s']:.0f} s")
    return result


def table(result: dict) -> str:
    steps = [c["step"] for c in next(iter(result["curves"].values()))]
    lines = ["| variant (F, learning_starts, random_steps) | " + " | ".join(f"{s // 1000}K" for s in steps) + " |",
             "|---|" + "---|" * len(steps)]
    for v, spec in result["variants"].items():
        cells = []
        for j in range(len(steps)):
            xs = [result["curves"][f"{v}/{s}"][j]["eval_return"] for s in result["seeds"]]
            cells.append(f"{statistics.mean(xs):.0f} ± {statistics.pstdev(xs):.0f}")
        lines.append(f"| {v} {tuple(spec)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--eval-every", type=int, default=10000)
    ap.add_argument("--preset", default="thesis")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    def save(result):
        if a.out:
            with open(a.out, "w") as f:
                json.dump({**result, "set": a.set}, f, indent=1)

    res = run(a.steps, [int(s) for s in a.seeds.split(",")], a.variants.split(","),
              set_overrides(a.set), a.eval_every, a.preset, save)
    print(table(res))


if __name__ == "__main__":
    main()
