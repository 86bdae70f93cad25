"""Bootstrap ensemble of probabilistic networks p^n(Δs, r | s, a) = N(μ^n, Σ^n) (thesis §5.1).

Inputs are (s, a) normalised with the training data's statistics; outputs are y = (s' - s, r).
Member parameters are stacked along a leading axis of size N and evaluated with `jax.vmap`.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from gmbcd_jax.validation import ConfigError, check_number

LOG_2PI = jnp.log(2.0 * jnp.pi)
VAR_EPS = 1e-6  # added to the combined variance where a likelihood is taken (public code)
PUBLIC_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)  # per Dense layer, public code (MBPO)


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Static sizes of one ensemble (thesis Appendix B: N = 5, 4 x 200, lr 1e-3).

    weight_decay: L2 decay d of each Dense layer's kernel (d/2 ||W||^2 added to the loss), input
      layer first, one value per hidden layer and the output layer; empty: none. None: the public
      code's (MBPO's) 2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4 for 4 hidden layers (2.5e-5 up to 1e-4
      evenly spread for other depths), times out_dim / 2: its NLL averages over the output
      dimensions where eq. 5 here sums half of them, so the decay keeps its weight against the data.
    """
    obs_dim: int = 17
    act_dim: int = 6
    n_members: int = 5
    hidden: Sequence[int] = (200, 200, 200, 200)
    weight_decay: Sequence[float] | None = None

    @property
    def in_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def out_dim(self) -> int:
        return self.obs_dim + 1

    @property
    def layer_decays(self) -> tuple[float, ...]:
        if self.weight_decay is not None:
            return tuple(self.weight_decay)
        n, lo, hi = len(self.hidden) + 1, PUBLIC_DECAYS[0], PUBLIC_DECAYS[-1]
        public = PUBLIC_DECAYS if n == len(PUBLIC_DECAYS) else [lo + (hi - lo) * i / max(n - 1, 1)
                                                                 for i in range(n)]
        return tuple(d * self.out_dim / 2 for d in public)

    def validate(self, where: str = "model.") -> None:
        check_number(f"{where}n_members", self.n_members, lo=2, integer=True)
        for i, h in enumerate(self.hidden):
            check_number(f"{where}hidden[{i}]", h, lo=1, integer=True)
        if self.weight_decay and len(self.weight_decay) != len(self.hidden) + 1:
            raise ConfigError(f"{where}weight_decay", list(self.weight_decay),
                              f"needs one value per Dense layer ({len(self.hidden) + 1} for "
                              f"hidden={list(self.hidden)}), or none")
        for i, d in enumerate(self.weight_decay or ()):
            check_number(f"{where}weight_decay[{i}]", d, lo=0)


class GaussianMLP(nn.Module):
    """One member: SiLU MLP to a mean and a soft-bounded log-variance (PETS/MBPO style)."""
    hidden: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.silu(nn.Dense(width)(x))
        out = nn.Dense(2 * self.out_dim)(x)
        mean, logvar = jnp.split(out, 2, axis=-1)
        max_logvar = self.param("max_logvar", nn.initializers.constant(0.5), (self.out_dim,))
        min_logvar = self.param("min_logvar", nn.initializers.constant(-10.0), (self.out_dim,))
        logvar = max_logvar - nn.softplus(max_logvar - logvar)
        logvar = min_logvar + nn.softplus(logvar - min_logvar)
        return mean, logvar


@struct.dataclass
class Normalizer:
    mean: jax.Array
    std: jax.Array


@struct.dataclass
class EnsembleState:
    params: dict          # member parameters, leading axis N
    normalizer: Normalizer
    holdout_mse: jax.Array  # [N] each member's holdout MSE at its last fit (0 before any)
    calibration: jax.Array  # [out_dim] holdout mean of (y - mu)^2 / (var + VAR_EPS) per output under
                            # the combined Gaussian at the last fit (1 before any)


def _net(cfg: EnsembleConfig) -> GaussianMLP:
    return GaussianMLP(hidden=tuple(cfg.hidden), out_dim=cfg.out_dim)


def ensemble_init(key: jax.Array, cfg: EnsembleConfig) -> EnsembleState:
    keys = jax.random.split(key, cfg.n_members)
    params = jax.vmap(lambda k: _net(cfg).init(k, jnp.zeros((1, cfg.in_dim))))(keys)
    return EnsembleState(params=params,
                         normalizer=Normalizer(jnp.zeros(cfg.in_dim), jnp.ones(cfg.in_dim)),
                         holdout_mse=jnp.zeros(cfg.n_members), calibration=jnp.ones(cfg.out_dim))


def fit_normalizer(x: jax.Array, mask: jax.Array) -> Normalizer:
    """Mean and std of the rows of x where mask is true."""
    w = mask.astype(x.dtype)[:, None]
    n = jnp.maximum(w.sum(), 1.0)
    mean = (w * x).sum(0) / n
    var = (w * (x - mean) ** 2).sum(0) / n
    std = jnp.sqrt(var)
    return Normalizer(mean, jnp.where(std < 1e-6, 1.0, std))


def model_inputs(obs: jax.Array, act: jax.Array) -> jax.Array:
    return jnp.concatenate([obs, act], axis=-1)


def model_targets(obs, reward, next_obs) -> jax.Array:
    return jnp.concatenate([next_obs - obs, reward[..., None]], axis=-1)


def member_apply(cfg: EnsembleConfig, params: dict, normalizer: Normalizer, x: jax.Array):
    """Every member on the same inputs x [..., in_dim] -> mean, logvar [N, ..., out_dim]."""
    xn = (x - normalizer.mean) / normalizer.std
    return jax.vmap(lambda p: _net(cfg).apply(p, xn))(params)


def member_apply_each(cfg: EnsembleConfig, params: dict, normalizer: Normalizer, x: jax.Array):
    """Member n on its own inputs x[n] [N, ..., in_dim] (bootstrap training)."""
    xn = (x - normalizer.mean) / normalizer.std
    return jax.vmap(lambda p, xi: _net(cfg).apply(p, xi))(params, xn)


def ensemble_apply(cfg: EnsembleConfig, state: EnsembleState, obs, act):
    """mean, var of every member for (s, a): [N, ..., obs_dim + 1]."""
    mean, logvar = member_apply(cfg, state.params, state.normalizer, model_inputs(obs, act))
    return mean, jnp.exp(logvar)


def gaussian_nll(mean, logvar, y) -> jax.Array:
    """Per-sample Gaussian negative log-likelihood, summed over dimensions (thesis eq. 5)."""
    return 0.5 * jnp.sum((y - mean) ** 2 * jnp.exp(-logvar) + logvar + LOG_2PI, axis=-1)


def squared_error(mean, y) -> jax.Array:
    """Per-sample squared error of the mean, averaged over dimensions (MBPO's holdout MSE)."""
    return jnp.mean((y - mean) ** 2, axis=-1)


def elite_members(state: EnsembleState, n_elites: int) -> jax.Array:
    """Indices of the n_elites members of least holdout MSE, best first; every member, in order,
    for n_elites = 0."""
    if not n_elites:
        return jnp.arange(state.holdout_mse.shape[0])
    return jnp.argsort(state.holdout_mse)[:n_elites]


def gaussian_log_prob(y, mean, var) -> jax.Array:
    """log N(y; mean, diag(var)), summed over the last axis."""
    return -0.5 * jnp.sum((y - mean) ** 2 / var + jnp.log(var) + LOG_2PI, axis=-1)


def combine(mean, var):
    """Combined ensemble Gaussian over axis 0 (thesis eqs. 2-4)."""
    mu = mean.mean(0)
    return mu, (var + mean ** 2).mean(0) - mu ** 2


def one_vs_rest(mean, var):
    """For every member n, the Gaussian of the other N-1 members (thesis eqs. 23-24): [N, ...]."""
    n = mean.shape[0]
    mu = (mean.sum(0) - mean) / (n - 1)
    second = ((var + mean ** 2).sum(0) - (var + mean ** 2)) / (n - 1)
    return mu, second - mu ** 2


def gaussian_kl(mean1, var1, mean2, var2) -> jax.Array:
    """KL(N1 || N2) of diagonal Gaussians, summed over the last axis."""
    return 0.5 * jnp.sum(jnp.log(var2 / var1) + (var1 + (mean1 - mean2) ** 2) / var2 - 1.0, axis=-1)


def log_likelihood(cfg: EnsembleConfig, state: EnsembleState, obs, act, reward, next_obs):
    """log p(s', r | s, a) under the combined ensemble Gaussian."""
    mean, var = ensemble_apply(cfg, state, obs, act)
    mu, v = combine(mean, var)
    return gaussian_log_prob(model_targets(obs, reward, next_obs), mu, v)
