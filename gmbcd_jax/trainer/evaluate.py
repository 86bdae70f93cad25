"""Deterministic evaluation of a policy: one episode of tanh(mean) actions, as one `lax.scan`."""
from __future__ import annotations

import jax

from gmbcd_jax.agents.sac import SACConfig, select_action
from gmbcd_jax.envs.halfcheetah import EnvParams, NonStationaryHalfCheetah


def evaluate_policy(env: NonStationaryHalfCheetah, sac_cfg: SACConfig, policy_params: list,
                    key: jax.Array, params: EnvParams | None = None, steps: int | None = None):
    """Per-step (rewards, x-velocities) of one episode (env.cfg.episode_length steps by default)
    from env.reset(key) under fixed env params (default: healthy, 1.5 m/s, no wind); jit/vmap-able."""
    params = EnvParams.default() if params is None else params

    def step(state, _):
        action = select_action(sac_cfg, policy_params, state.obs, key, deterministic=True)
        state, info = env.step(state, action, params)
        return state, (info.reward, info.x_velocity)

    return jax.lax.scan(step, env.reset(key), None, length=steps or env.cfg.episode_length)[1]
