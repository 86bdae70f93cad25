"""Soft Actor-Critic, the policy player (Haarnoja et al. 2018; thesis §5.4, SPEC "SAC").

Twin Q critics with Polyak-averaged targets, a tanh-Gaussian policy and an automatic entropy
temperature beta = exp(log_alpha) driven toward the target entropy (default -|A|).

Transitions carry no terminal flag: HalfCheetah never terminates and the 1000-step episode end is a
time-limit truncation, not a terminal, so every target bootstraps: y = r + gamma (min Q'(s', a') -
beta log pi(a'|s')).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gmbcd_jax.agents.networks import (INITS, policy_apply, policy_init, q_apply, q_init,
                                       tanh_gaussian_sample)
from gmbcd_jax.buffers import Transition
from gmbcd_jax.validation import ConfigError, check_choice, check_number

METRICS = ("q_loss", "policy_loss", "alpha", "entropy")
# The temperature's loss: alpha (entropy - target) ("alpha", Haarnoja et al. 2018b eq. 18) or
# log alpha (entropy - target) ("log_alpha", softlearning's and Stable-Baselines3's code).
ALPHA_LOSSES = ("alpha", "log_alpha")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC hyper-parameters (thesis Appendix B: 2 x 256, lr 3e-4, batch 256, gamma 0.99)."""
    hidden: Sequence[int] = (256, 256)
    lr: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    init_alpha: float = 1.0
    alpha_loss: str = "log_alpha"
    target_entropy: float | None = None  # None: -act_dim
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    init: str = "glorot_uniform"  # networks.INITS; the public code's (TF1 Stable Baselines) draws
    squash_eps: float = 0.0  # 0: exact tanh log-det; Stable-Baselines3 adds 1e-6 inside the log
    updates_per_chunk: int = 32  # updates per device loop iteration, their batches drawn at once

    def validate(self, where: str = "sac.") -> None:
        if len(self.hidden) == 0:
            raise ConfigError(f"{where}hidden", self.hidden, "needs at least one hidden layer")
        for i, h in enumerate(self.hidden):
            check_number(f"{where}hidden[{i}]", h, lo=1, integer=True)
        check_number(f"{where}lr", self.lr, lo=0, lo_open=True)
        check_number(f"{where}batch_size", self.batch_size, lo=1, integer=True)
        check_number(f"{where}gamma", self.gamma, lo=0, hi=1, hi_open=True)
        check_number(f"{where}tau", self.tau, lo=0, hi=1, lo_open=True)
        check_number(f"{where}init_alpha", self.init_alpha, lo=0, lo_open=True)
        check_choice(f"{where}alpha_loss", self.alpha_loss, ALPHA_LOSSES)
        if self.target_entropy is not None:
            check_number(f"{where}target_entropy", self.target_entropy)
        check_number(f"{where}log_std_min", self.log_std_min)
        check_number(f"{where}log_std_max", self.log_std_max, lo=self.log_std_min, lo_open=True)
        check_choice(f"{where}init", self.init, INITS)
        check_number(f"{where}squash_eps", self.squash_eps, lo=0, hi=1)
        check_number(f"{where}updates_per_chunk", self.updates_per_chunk, lo=1, integer=True)

    def entropy_target(self, act_dim: int) -> float:
        return -float(act_dim) if self.target_entropy is None else float(self.target_entropy)


@struct.dataclass
class SACState:
    policy_params: list
    q_params: list         # twin critics, leading axis 2
    target_q_params: list
    log_alpha: jax.Array
    policy_opt_state: optax.OptState
    q_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    n_updates: jax.Array


def _optimizer(cfg: SACConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.lr)


def sac_init(key: jax.Array, cfg: SACConfig, obs_dim: int, act_dim: int) -> SACState:
    k_pi, k_q = jax.random.split(key)
    policy_params = policy_init(k_pi, cfg.hidden, obs_dim, act_dim, cfg.init)
    q_params = q_init(k_q, cfg.hidden, obs_dim, act_dim, cfg.init)
    log_alpha = jnp.log(jnp.float32(cfg.init_alpha))
    opt = _optimizer(cfg)
    return SACState(policy_params=policy_params, q_params=q_params, target_q_params=q_params,
                    log_alpha=log_alpha, policy_opt_state=opt.init(policy_params),
                    q_opt_state=opt.init(q_params), alpha_opt_state=opt.init(log_alpha),
                    n_updates=jnp.int32(0))


def sample_action(cfg: SACConfig, policy_params: list, obs: jax.Array, key: jax.Array):
    """a ~ pi(.|obs) and log pi(a|obs)."""
    mean, log_std = policy_apply(policy_params, obs, cfg.log_std_min, cfg.log_std_max)
    return tanh_gaussian_sample(mean, log_std, key, cfg.squash_eps)


def select_action(cfg: SACConfig, policy_params: list, obs: jax.Array, key: jax.Array,
                  deterministic: bool = False) -> jax.Array:
    """a ~ pi(.|obs), or tanh(mean) when deterministic."""
    if deterministic:
        mean, _ = policy_apply(policy_params, obs, cfg.log_std_min, cfg.log_std_max)
        return jnp.tanh(mean)
    return sample_action(cfg, policy_params, obs, key)[0]


def temperature_loss(cfg: SACConfig, log_alpha: jax.Array, entropy: jax.Array, target: float) -> jax.Array:
    """The temperature's loss (cfg.alpha_loss), its entropy term held fixed."""
    coef = jnp.exp(log_alpha) if cfg.alpha_loss == "alpha" else log_alpha
    return coef * jax.lax.stop_gradient(entropy - target)


def sac_update(cfg: SACConfig, state: SACState, batch: Transition, key: jax.Array):
    """One gradient step on critics, then policy, then temperature; then the target update."""
    opt = _optimizer(cfg)
    k_next, k_pi = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    next_action, next_log_prob = sample_action(cfg, state.policy_params, batch.next_obs, k_next)
    next_q = q_apply(state.target_q_params, batch.next_obs, next_action).min(0)
    target = jax.lax.stop_gradient(batch.reward + cfg.gamma * (next_q - alpha * next_log_prob))

    def q_loss_fn(q_params):
        q = q_apply(q_params, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0))

    q_loss, q_grad = jax.value_and_grad(q_loss_fn)(state.q_params)
    q_step, q_opt_state = opt.update(q_grad, state.q_opt_state)
    q_params = optax.apply_updates(state.q_params, q_step)

    def policy_loss_fn(policy_params):
        action, log_prob = sample_action(cfg, policy_params, batch.obs, k_pi)
        q = q_apply(q_params, batch.obs, action).min(0)
        return jnp.mean(alpha * log_prob - q), log_prob

    (policy_loss, log_prob), pi_grad = jax.value_and_grad(policy_loss_fn, has_aux=True)(
        state.policy_params)
    pi_step, policy_opt_state = opt.update(pi_grad, state.policy_opt_state)
    policy_params = optax.apply_updates(state.policy_params, pi_step)

    entropy = -jnp.mean(log_prob)
    target_entropy = cfg.entropy_target(batch.action.shape[-1])
    alpha_grad = jax.grad(temperature_loss, argnums=1)(cfg, state.log_alpha, entropy, target_entropy)
    alpha_step, alpha_opt_state = opt.update(alpha_grad, state.alpha_opt_state)
    log_alpha = optax.apply_updates(state.log_alpha, alpha_step)

    new_state = SACState(
        policy_params=policy_params, q_params=q_params,
        target_q_params=optax.incremental_update(q_params, state.target_q_params, cfg.tau),
        log_alpha=log_alpha, policy_opt_state=policy_opt_state, q_opt_state=q_opt_state,
        alpha_opt_state=alpha_opt_state, n_updates=state.n_updates + 1)
    metrics = {"q_loss": q_loss, "policy_loss": policy_loss, "alpha": alpha, "entropy": entropy}
    return new_state, metrics


def sac_train(cfg: SACConfig, state: SACState, key: jax.Array, n_updates: jax.Array,
              sample_batch: Callable[[jax.Array], Transition]):
    """n_updates (traced) SAC steps on batches from sample_batch(key); returns the mean metrics.

    Update i uses fold_in(key, i), so a run of n updates is a prefix of a run of m > n. The updates
    run as chunks of cfg.updates_per_chunk (a static scan whose batches are drawn at once), then
    one by one for the remainder: the same updates, with fewer device loop iterations and kernels.
    """
    u = cfg.updates_per_chunk

    def keys(i):  # [k_batch, k_update] of update i
        return jax.random.split(jax.random.fold_in(key, i))

    def update(carry, batch_and_key):
        state, sums = carry
        state, metrics = sac_update(cfg, state, *batch_and_key)
        return (state, jax.tree.map(jnp.add, sums, metrics)), None

    def chunk(c, carry):
        k = jax.vmap(keys)(c * u + jnp.arange(u))
        return jax.lax.scan(update, carry, (jax.vmap(sample_batch)(k[:, 0]), k[:, 1]))[0]

    def one(i, carry):
        k = keys(i)
        return update(carry, (sample_batch(k[0]), k[1]))[0]

    zeros = {name: jnp.zeros((), jnp.float32) for name in METRICS}
    n_updates = jnp.asarray(n_updates, jnp.int32)
    carry, done = (state, zeros), jnp.int32(0)
    if u > 1:
        carry, done = jax.lax.fori_loop(0, n_updates // u, chunk, carry), n_updates // u * u
    state, sums = jax.lax.fori_loop(done, n_updates, one, carry)
    return state, jax.tree.map(lambda s: s / jnp.maximum(n_updates, 1), sums)
