"""The peer: Stable-Baselines3 SAC (PyTorch) on gymnasium's HalfCheetah-v5 (MuJoCo) with
`gradient_steps` (20) SAC updates per env step, seconds per 1000 env steps after
`learning_starts`, on CUDA when torch sees a GPU; beside it the project's `sac` algorithm with the
same update ratio (F = 50 env steps, eta = 20: 1000 updates every 50 steps) per 1000 env steps.

SB3 and gymnasium are optional (benchmarks/peer_wheels.sh fetches their wheels for the GPU
machine): without them the SB3 figures read "unavailable: <reason>". mbrl-lib's MBPO is not
measured: `MBPO_STATUS` says why.
"""
from __future__ import annotations

import functools
import json
import statistics
import sys
import time

import jax

from benchmarks import aot_compile
from gmbcd_jax.config import make_config
from gmbcd_jax.envs.schedules import builtin
from gmbcd_jax.trainer.runner import BatchRun

PRESETS = {
    "thesis": dict(config_preset="thesis", learning_starts=1000, measure_steps=200,
                   gradient_steps=20, batch_size=256, hidden=(256, 256), sac_episodes=1),
    "tiny": dict(config_preset="tiny", learning_starts=100, measure_steps=20, gradient_steps=20,
                 batch_size=32, hidden=(16, 16), sac_episodes=1),
}
MBPO_STATUS = (
    "unavailable: mbrl-lib 0.2.0 (its latest release) pins gymnasium==0.26.3, hydra-core==1.0.3 "
    "and omegaconf<2.1; hydra-core 1.0.3 needs antlr4-python3-runtime==4.8, which PyPI has only "
    "as a source distribution (no wheel for the offline GPU machine), and mbrl also requires "
    "jupyter, tensorboard, sk-video and pytest; gymnasium 0.26.3 cannot share one environment "
    "with Stable-Baselines3 (gymnasium>=0.29.1)")


def sb3(p: dict, log=print) -> dict:
    """SB3 SAC seconds per 1000 env steps with training, and its env-only step time."""
    try:
        import gymnasium as gym
        import torch
        from stable_baselines3 import SAC
        from stable_baselines3.common.callbacks import BaseCallback
        import stable_baselines3
    except Exception as e:  # not installed here
        return {"sb3": f"unavailable: {type(e).__name__}: {e}"}
    starts, n = p["learning_starts"], p["measure_steps"]
    device = "cuda" if torch.cuda.is_available() else "cpu"

    class Clock(BaseCallback):
        """Wall time after env steps 1 and `starts` (SB3 trains after each later step)."""

        def __init__(self):
            super().__init__()
            self.marks = {}

        def _on_step(self) -> bool:
            if self.num_timesteps in (1, starts):
                self.marks[self.num_timesteps] = time.perf_counter()
            return True

    env = gym.make("HalfCheetah-v5")
    model = SAC("MlpPolicy", env, learning_starts=starts, train_freq=1,
                gradient_steps=p["gradient_steps"], batch_size=p["batch_size"],
                buffer_size=starts + n + 1, policy_kwargs={"net_arch": list(p["hidden"])},
                device=device, seed=0, verbose=0)
    clock = Clock()
    model.learn(total_timesteps=starts + n, callback=clock)
    if device == "cuda":
        torch.cuda.synchronize()
    end = time.perf_counter()
    per_step = (end - clock.marks[starts]) / n
    env_step = (clock.marks[starts] - clock.marks[1]) / (starts - 1)
    out = {"sb3_s_per_1000_steps": 1000 * per_step, "sb3_env_step_us": 1e6 * env_step,
           "sb3_update_ms": 1e3 * (per_step - env_step) / p["gradient_steps"],
           "sb3_device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
           "sb3_versions": {"stable_baselines3": stable_baselines3.__version__,
                            "gymnasium": gym.__version__, "torch": torch.__version__},
           "sb3_measured_steps": n, "gradient_steps": p["gradient_steps"]}
    log(f"[bench_peer] SB3 SAC: {out['sb3_s_per_1000_steps']:.1f} s per 1000 steps on {device}")
    return out


def project_sac(p: dict, log=print, env: dict | None = None) -> dict:
    """The project's `sac` at F = 50, eta = 20, one seed: seconds per 1000 env steps (`env`:
    EnvConfig overrides)."""
    cfg = make_config("sac", p["config_preset"], {"schedule": {"f_values": [50], "eta_values": [20]},
                                                  "env": env or {}})
    batch = BatchRun(cfg, builtin("stationary", cfg.total_steps), [0])
    state = batch.init()
    compiled, lower_s, compile_s = aot_compile(batch.chunk(1), state, batch.params)
    times = []
    for _ in range(1 + p["sac_episodes"]):  # the first episode warms up
        t0 = time.perf_counter()
        state, m = compiled(state, batch.params)
        updates = int(jax.device_get(m.n_sac_updates).sum())
        times.append(time.perf_counter() - t0)
    per_1000 = statistics.median(times[1:]) * 1000 / cfg.episode_length
    log(f"[bench_peer] project sac: {per_1000:.1f} s per 1000 steps")
    return {"sac_s_per_1000_steps": per_1000, "sac_compile_s": lower_s + compile_s, "sac_env": env or {},
            "sac_updates_per_episode": updates, "sac_episode_s": times}


def run(preset: str = "thesis", log=print, env: dict | None = None) -> dict:
    """SB3's figures, and the project sac's with `env` (EnvConfig overrides)."""
    p = PRESETS[preset]
    out = {"preset": preset, "device": jax.devices()[0].device_kind}
    for part in (sb3, functools.partial(project_sac, env=env)):  # one failing leaves the other
        try:
            out.update(part(p, log))
        except Exception as e:
            out[getattr(part, "func", part).__name__] = f"failed: {type(e).__name__}: {e}"[:1000]
    out["mbpo"] = MBPO_STATUS
    return out


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1] if len(sys.argv) > 1 else "thesis"), indent=1))
