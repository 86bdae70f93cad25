"""Learning benchmark (issue 24): the project's model-free `sac` beside Stable-Baselines3's SAC on
the same brax half_cheetah.xml, reward r = -|v_x - 1.5| - 0.1 ||a||^2 and 1000-step episodes.

- sb3: gymnasium's HalfCheetah-v5 with brax's XML, dt 0.05 (frame_skip x the XML's timestep),
  reset noise 0.1, the reward above and a 1000-step time limit (truncation); SB3 SAC at `SB3_SAC`
  (1 update per env step after 5000 steps of uniform random actions; SB3's defaults for the rest),
  torch on one CPU thread.
- ours: `make_config("sac", preset, overrides)` with `env.physics=mujoco_c` (MuJoCo's C engine on
  the CPU), the seeds vmapped in one batch, `--set SECTION.FIELD=VALUE` overrides on top.

At each evaluation point (default 10K, 20K, 30K env steps) each run plays one deterministic episode
(tanh of the policy mean) in an env of its own from one fixed start per side (`EVAL_SEED`; the two
sides draw it with their own RNGs): its return and mean x-velocity are recorded. Results are
merged into `--out` per (agent, settings, seed), with the machine, package versions and wall time,
and the returns are printed as a markdown table.

The reference needs `pip install -c constraints.txt -e '.[peer]'` (torch's CPU build: check with
`pip install --dry-run` that no CUDA wheel comes); `make test` never imports it.

    python -m benchmarks.learn_peer --agents sb3,ours --seeds 0,1,2 --steps 30000 --out FILE.json
    python -m benchmarks.learn_peer --agents ours --seeds 0,1,2 --out FILE.json --set sac.init_alpha=0.1
"""
from __future__ import annotations

import argparse
import fcntl
import hashlib
import json
import math
import os
import platform
import statistics
import tempfile
import time
from typing import Sequence

import jax
import numpy as np

from benchmarks.run import set_overrides, versions
from gmbcd_jax.config import make_config, to_dict
from gmbcd_jax.detection.library import live_slot
from gmbcd_jax.envs.halfcheetah import EnvConfig, EnvParams
from gmbcd_jax.envs.schedules import builtin
from gmbcd_jax.trainer.evaluate import evaluate_policy
from gmbcd_jax.trainer.runner import BatchRun

EVAL_SEED = 1234
EVALS = (10_000, 20_000, 30_000)
_ENV = EnvConfig()  # the project's env defaults, which the reference copies
TARGET_VELOCITY = float(EnvParams.default().target_velocity)
CTRL_COST, EPISODE, RESET_NOISE = _ENV.ctrl_cost, _ENV.episode_length, _ENV.reset_noise_scale
DT = 0.05  # brax's HalfCheetah: 5 frames of the XML's 0.01 s
SB3_SAC = dict(learning_starts=5000, train_freq=1, gradient_steps=1, batch_size=256, learning_rate=3e-4,
               gamma=0.99, tau=0.005, ent_coef="auto", policy_kwargs={"net_arch": [256, 256]})
SB3_ENV = dict(env="HalfCheetah-v5", reset_noise_scale=RESET_NOISE, dt=DT, episode=EPISODE,
               xml="brax half_cheetah.xml")


def machine() -> dict:
    """CPU model and core count of this host."""
    with open("/proc/cpuinfo") as f:
        model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    return {"cpu": model or platform.processor(), "cores": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0))}


def brax_xml() -> str:
    import brax
    return os.path.join(os.path.dirname(brax.__file__), "envs", "assets", "half_cheetah.xml")


# ---- Stable-Baselines3 ---------------------------------------------------------------------------

def sb3_env():
    """HalfCheetah-v5 on brax's XML with the project's dt, reset noise, reward and time limit."""
    import gymnasium as gym
    import mujoco

    xml = brax_xml()
    timestep = mujoco.MjModel.from_xml_path(xml).opt.timestep
    frame_skip = round(DT / timestep)
    assert math.isclose(frame_skip * timestep, DT), (timestep, DT)

    class TrackVelocity(gym.Wrapper):
        """r = -|x_velocity - v_target| - c ||a||^2."""

        def step(self, action):
            obs, _, terminated, truncated, info = self.env.step(action)
            reward = -abs(info["x_velocity"] - TARGET_VELOCITY) - CTRL_COST * float(np.sum(np.square(action)))
            return obs, reward, terminated, truncated, info

    env = gym.make(SB3_ENV["env"], xml_file=xml, frame_skip=frame_skip,
                   reset_noise_scale=SB3_ENV["reset_noise_scale"], max_episode_steps=EPISODE)
    return TrackVelocity(env)


def sb3_evaluate(model, env) -> dict:
    """One deterministic episode from the EVAL_SEED start."""
    obs, _ = env.reset(seed=EVAL_SEED)
    ret, vel, done = 0.0, [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, r, terminated, truncated, info = env.step(action)
        ret, done = ret + r, terminated or truncated
        vel.append(info["x_velocity"])
    return {"return": float(ret), "mean_x_velocity": float(np.mean(vel)), "length": len(vel)}


def run_sb3(seed: int, steps: int, evals: Sequence[int], log=print) -> dict:
    """One SB3 SAC run, evaluated at `evals` env steps."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    eval_env = sb3_env()

    class Evaluate(BaseCallback):
        def __init__(self):
            super().__init__()
            self.evals = []

        def _on_step(self) -> bool:
            if self.num_timesteps in evals:
                self.evals.append({"steps": self.num_timesteps, **sb3_evaluate(self.model, eval_env),
                                   "wall_s": time.perf_counter() - t0})
                log(f"[learn_peer] sb3 seed {seed} at {self.num_timesteps}: {self.evals[-1]}")
            return True

    t0 = time.perf_counter()
    model = SAC("MlpPolicy", sb3_env(), buffer_size=max(steps, 1_000_000), seed=seed, device="cpu",
                verbose=0, **SB3_SAC)
    callback = Evaluate()
    model.learn(total_timesteps=steps, callback=callback)
    return {"evals": callback.evals, "wall_s": time.perf_counter() - t0}


def sb3_settings(steps: int) -> dict:
    return {"steps": steps, "sac": SB3_SAC, "env": SB3_ENV}


# ---- the project's sac -----------------------------------------------------------------------------

class Ours:
    """The project's `sac` on a batch of seeds (vmapped): chunks of training, and a deterministic
    evaluation episode of each run's live policy on the project's env (default EnvParams)."""

    def __init__(self, seeds: Sequence[int], steps: int, overrides: dict, preset: str = "thesis"):
        settings = {"total_steps": steps, "env": {"physics": "mujoco_c"}}
        for section, fields in overrides.items():
            settings[section] = {**settings.get(section, {}), **fields}
        self.cfg = make_config("sac", preset, settings)
        self.batch = BatchRun(self.cfg, builtin("stationary", steps), seeds)
        self.evaluate = jax.jit(jax.vmap(self._episode, in_axes=(0, None)))

    def _episode(self, state, key):
        """Rewards and x-velocities of one deterministic episode of state's live policy from reset(key)."""
        return evaluate_policy(self.batch.trainer.env, self.cfg.sac, live_slot(state.lib).agent.policy_params, key)

    def run(self, evals: Sequence[int], log=print) -> tuple[list[dict], float, object]:
        """Per seed {"evals", "train_returns"}, the batch's wall seconds and its final state."""
        ep = self.cfg.episode_length
        if any(e % ep for e in evals):
            raise SystemExit(f"--evals {list(evals)}: expected multiples of the episode length ({ep})")
        chunk = math.gcd(*evals) // ep
        t0 = time.perf_counter()
        state = self.batch.init()
        out = [{"evals": [], "train_returns": []} for _ in self.batch.seeds]
        for t in range(chunk * ep, max(evals) + 1, chunk * ep):
            state, m = self.batch.chunk(chunk)(state, self.batch.params)
            for o, ret in zip(out, np.asarray(m.ret)):
                o["train_returns"] += ret.tolist()
            if t not in evals:
                continue
            rewards, vel = jax.device_get(self.evaluate(state, jax.random.key(EVAL_SEED)))
            for o, r, v in zip(out, rewards, vel):
                o["evals"].append({"steps": t, "return": float(r.sum()), "mean_x_velocity": float(v.mean()),
                                   "length": len(r), "wall_s": time.perf_counter() - t0})
            log(f"[learn_peer] ours at {t}: returns {[round(o['evals'][-1]['return'], 1) for o in out]}")
        return out, time.perf_counter() - t0, state


# ---- results ---------------------------------------------------------------------------------------

def merge(path: str, records: list[dict]) -> list[dict]:
    """Writes records into the JSON list at path, replacing those of the same (agent, settings,
    seed); locked, so parallel processes can share one file. Returns the file's records."""
    key = lambda r: (r["agent"], json.dumps(r["settings"], sort_keys=True), r["seed"])
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    digest = hashlib.sha1(path.encode()).hexdigest()[:12]
    lock_path = os.path.join(tempfile.gettempdir(), f"learn_peer_{digest}.lock")
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        old = []
        if os.path.exists(path):
            with open(path) as f:
                old = json.load(f)
        new = {key(r): r for r in old + records}
        out = sorted(new.values(), key=lambda r: (key(r)[:2], r["seed"]))
        with open(path + ".tmp", "w") as f:
            json.dump(out, f, indent=1)
        os.replace(path + ".tmp", path)
    return out


def table(records: list[dict]) -> str:
    """Returns at each evaluation point, mean +- std over seeds, per (agent, settings)."""
    groups: dict = {}
    for r in records:
        groups.setdefault((r["agent"], json.dumps(r["settings"], sort_keys=True)), []).append(r)
    points = sorted({e["steps"] for r in records for e in r["evals"]})
    lines = ["| agent | settings | seeds | " + " | ".join(f"{p // 1000}K" if p % 1000 == 0 else str(p)
                                                     for p in points) + " | wall s/run |",
             "|---|---|---|" + "---|" * (len(points) + 1)]
    for (agent, _), runs in groups.items():
        cells = []
        for p in points:
            x = [e["return"] for r in runs for e in r["evals"] if e["steps"] == p]
            std = statistics.stdev(x) if len(x) > 1 else 0.0
            cells.append(f"{statistics.mean(x):.0f} +- {std:.0f}" if x else "-")
        s = runs[0]["settings"]
        label = json.dumps(s.get("set") or {}, sort_keys=True) if agent == "ours" else "SB3_SAC"
        wall = statistics.mean(r["wall_s"] for r in runs)
        lines.append(f"| {agent} | {label}, {s['steps']} steps | {','.join(str(r['seed']) for r in runs)} | "
                     + " | ".join(cells) + f" | {wall:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.learn_peer", description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="sb3,ours", help="comma-separated: sb3, ours")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=EVALS[-1])
    ap.add_argument("--evals", default=None, help="env steps of the evaluations (default 10K, 20K, 30K "
                                                   "within --steps)")
    ap.add_argument("--preset", default="thesis", help="ours: the config preset")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="ours: a config override (repeatable; VALUE read as JSON, else text)")
    ap.add_argument("--out", default="benchmarks/results/learn_peer.json")
    args = ap.parse_args(argv)
    agents = args.agents.split(",")
    if set(agents) - {"sb3", "ours"}:
        ap.error(f"--agents {args.agents}: expected sb3 and/or ours")
    seeds = [int(s) for s in args.seeds.split(",")]
    evals = ([int(e) for e in args.evals.split(",")] if args.evals
             else [e for e in EVALS if e <= args.steps])
    if not evals or max(evals) > args.steps:
        ap.error(f"--evals {evals}: expected env steps up to --steps {args.steps}")
    overrides = set_overrides(args.set)
    common = {"machine": machine(), "jax_backend": jax.default_backend(),
              "device": jax.devices()[0].device_kind}
    records = []
    if "ours" in agents:
        ours = Ours(seeds, args.steps, overrides, args.preset)
        runs, wall, _ = ours.run(evals)
        settings = {"steps": args.steps, "preset": args.preset, "set": overrides}
        records += [{"agent": "ours", "settings": settings, "seed": s, **r, "wall_s": wall,
                     "batch_seeds": seeds, "config": to_dict(ours.cfg), **common, "versions": versions()}
                    for s, r in zip(seeds, runs)]
        merge(args.out, records)
    for seed in seeds if "sb3" in agents else ():
        r = run_sb3(seed, args.steps, evals)
        records.append({"agent": "sb3", "settings": sb3_settings(args.steps), "seed": seed, **r, **common,
                        "versions": versions()})
        merge(args.out, records[-1:])
    print(table(records))
    return records


if __name__ == "__main__":
    main()
