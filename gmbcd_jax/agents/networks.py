"""SAC networks as pure functions: ReLU MLPs, a tanh-Gaussian policy and twin Q critics.

Parameters are plain pytrees (a list of {"w", "b"} layers); output sizes are read from them, so the
same functions serve any observation and action size. Twin critics carry a leading axis of size 2
and are evaluated with one batched matmul chain.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

LOG_2PI = jnp.log(2.0 * jnp.pi)
N_CRITICS = 2
# Weight draws: "lecun_normal", N(0, 1/fan_in) weights and zero biases; "glorot_uniform", Glorot
# uniform weights and zero biases (TF1's tf.layers.dense, the public MBCD code's Stable Baselines
# SAC); "torch", PyTorch nn.Linear's default (Stable-Baselines3's SAC), weights and biases
# U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
INITS = ("lecun_normal", "glorot_uniform", "torch")


def _layer_init(key: jax.Array, n_in: int, n_out: int, init: str) -> dict:
    if init == "lecun_normal":
        return {"w": jax.random.normal(key, (n_in, n_out)) / jnp.sqrt(n_in), "b": jnp.zeros(n_out)}
    k_w, k_b = jax.random.split(key)
    if init == "glorot_uniform":
        return {"w": jax.nn.initializers.glorot_uniform()(k_w, (n_in, n_out)), "b": jnp.zeros(n_out)}
    bound = 1.0 / jnp.sqrt(n_in)
    return {"w": jax.nn.initializers.variance_scaling(1 / 3, "fan_in", "uniform")(k_w, (n_in, n_out)),
            "b": jax.random.uniform(k_b, (n_out,), minval=-bound, maxval=bound)}


def mlp_init(key: jax.Array, sizes: Sequence[int], init: str) -> list[dict]:
    """Layers sizes[0] -> ... -> sizes[-1], drawn by `init` (one of INITS)."""
    keys = jax.random.split(key, len(sizes) - 1)
    return [_layer_init(k, n_in, n_out, init) for k, n_in, n_out in zip(keys, sizes[:-1], sizes[1:])]


def mlp_apply(params: list[dict], x: jax.Array) -> jax.Array:
    """ReLU on every hidden layer, linear output."""
    for layer in params[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]


def policy_init(key: jax.Array, hidden: Sequence[int], obs_dim: int, act_dim: int,
                init: str) -> list[dict]:
    return mlp_init(key, (obs_dim, *hidden, 2 * act_dim), init)


def policy_apply(params: list[dict], obs: jax.Array, log_std_min: float, log_std_max: float):
    """Pre-tanh Gaussian (mean, log_std) of pi(.|obs), log_std clipped to [min, max]."""
    mean, log_std = jnp.split(mlp_apply(params, obs), 2, axis=-1)
    return mean, jnp.clip(log_std, log_std_min, log_std_max)


def tanh_gaussian_sample(mean: jax.Array, log_std: jax.Array, key: jax.Array, squash_eps: float = 0.0):
    """a = tanh(mean + std * eps) and log pi(a), with the change-of-variables term of the tanh:
    exact where squash_eps = 0, else log(1 - a^2 + squash_eps) (Stable-Baselines3: 1e-6)."""
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    pre = mean + jnp.exp(log_std) * eps
    log_prob = jnp.sum(-0.5 * eps ** 2 - log_std - 0.5 * LOG_2PI, axis=-1)
    if squash_eps == 0.0:  # log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x)), stable for large |x|
        log_prob -= jnp.sum(2.0 * (jnp.log(2.0) - pre - jax.nn.softplus(-2.0 * pre)), axis=-1)
    else:
        log_prob -= jnp.sum(jnp.log(1.0 - jnp.tanh(pre) ** 2 + squash_eps), axis=-1)
    return jnp.tanh(pre), log_prob


def q_init(key: jax.Array, hidden: Sequence[int], obs_dim: int, act_dim: int,
           init: str) -> list[dict]:
    """Twin critics, parameters stacked along a leading axis of size 2."""
    keys = jax.random.split(key, N_CRITICS)
    return jax.vmap(lambda k: mlp_init(k, (obs_dim + act_dim, *hidden, 1), init))(keys)


def q_apply(params: list[dict], obs: jax.Array, act: jax.Array) -> jax.Array:
    """Q_1(s, a), Q_2(s, a): [2, ...]."""
    x = jnp.concatenate([obs, act], axis=-1)
    return jax.vmap(lambda p: mlp_apply(p, x)[..., 0])(params)
