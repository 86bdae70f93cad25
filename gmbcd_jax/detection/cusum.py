"""CUSUM change-point detection over the context library (thesis §5.2, eqs. 14-18, Algorithm 1).

For every known context k and a "new" hypothesis, W_k = max(0, W_k + log p^C_k(Y|X) - log p^C_z(Y|X))
with Y = (s' - s, r), X = (s, a), each likelihood from the combined Gaussian (eqs. 2-4) of that
context's CUSUM ensemble. A switch fires when max_k W_k > h, to the argmax; then every W is reset.
As in the public MBCD code, which h = 100 was tuned with, every likelihood is log(p + density_floor)
and the combined variance has 1e-6 added; the gate is on the norm of the members' spread.

Split between static and traced settings: `CusumConfig` (frozen, validated) holds everything;
`CusumConfig.params()` turns it into `CusumParams`, whose numbers (h, delta, min_steps,
disagreement_gate, density_floor, n_drop) are traced leaves, so sweeping them (or vmapping over
them) reuses one compilation, while the two choices (new_mode, full_library) and the library
shape (k_max, dataset_capacity) are static.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gmbcd_jax.models.ensemble import (EnsembleConfig, EnsembleState, combine, ensemble_apply,
                                       gaussian_log_prob, model_targets)
from gmbcd_jax.validation import check_choice, check_number

NEW_MODES = ("std", "var")
NEW_SHIFTS = ("joint", "per_block")
FULL_LIBRARY_MODES = ("stay", "recycle_lru")
VAR_EPS = 1e-6  # added to the combined variance (public code)


@struct.dataclass
class CusumParams:
    """Detector settings as traced scalars (plus the two static choices)."""
    h: jax.Array                  # switch threshold on max_k W_k
    delta: jax.Array              # shift of the "new" hypothesis
    min_steps: jax.Array          # W updates only once the live context has > min_steps samples
    disagreement_gate: jax.Array  # ... and while the live CUSUM ensemble's disagreement is below it
    density_floor: jax.Array      # every likelihood is log(p + density_floor); 0 = none
    n_drop: jax.Array             # transitions removed from the old context's dataset on a switch
    new_mode: str = struct.field(pytree_node=False, default="std")
    new_shift: str = struct.field(pytree_node=False, default="per_block")
    full_library: str = struct.field(pytree_node=False, default="stay")


@dataclasses.dataclass(frozen=True)
class CusumConfig:
    """CUSUM detector and context library settings (thesis h = 100; public-code gates).

    new_mode: the "new" hypothesis is the live model's Gaussian centred delta * scale away from the
      observation (eqs. 16-17), scale = the standard deviation for "std" (public code) or
      diag(Sigma) for "var" (thesis eq. 16 as written).
    new_shift: which outputs that shift moves. "joint" (public code): all of Y = (s' - s, r) at
      once, so its log-ratio to the live model is (sum_d z_d^2 - D delta^2) / 2 and a change of the
      reward alone (1 of D = 18 outputs) only counts beyond about 7.4 predicted stds. "per_block":
      a uniform mixture of three hypotheses, the dynamics block s' - s shifted, the reward r
      shifted, or both, the unshifted outputs under the live model; a reward change then counts
      beyond delta stds (issue 28: on the quick preset, a 1.5 -> 3.0 m/s jump is 5-10 stds).
    disagreement_gate: W moves only while the L2 norm over output dims of the live CUSUM
      ensemble's member-mean standard deviations is below it (public code's max_std).
    density_floor: added to every likelihood before the log (public code: 1e-8), which bounds
      what one outlying transition adds to W.
    full_library: what a "new" detection does when all k_max slots are taken: "stay" keeps the
      live context (W reset, counted in n_full_events); "recycle_lru" overwrites the least recently
      used non-live context with the new one (also counted in n_full_events).
    k_max, dataset_capacity: library shape (static), for library_init and slot_init.
    """
    h: float = 100.0
    delta: float = 2.0
    new_mode: str = "std"
    new_shift: str = "per_block"
    min_steps: int = 5000
    disagreement_gate: float = 0.5
    density_floor: float = 1e-8
    n_drop: int = 100
    full_library: str = "stay"
    k_max: int = 8
    dataset_capacity: int = 100_000

    def validate(self, where: str = "cusum.") -> None:
        check_number(f"{where}h", self.h, lo=0, lo_open=True)
        check_number(f"{where}delta", self.delta, lo=0, lo_open=True)
        check_choice(f"{where}new_mode", self.new_mode, NEW_MODES)
        check_choice(f"{where}new_shift", self.new_shift, NEW_SHIFTS)
        check_number(f"{where}min_steps", self.min_steps, lo=0, integer=True)
        check_number(f"{where}disagreement_gate", self.disagreement_gate, lo=0, lo_open=True)
        check_number(f"{where}density_floor", self.density_floor, lo=0)
        check_number(f"{where}n_drop", self.n_drop, lo=0, integer=True)
        check_choice(f"{where}full_library", self.full_library, FULL_LIBRARY_MODES)
        check_number(f"{where}k_max", self.k_max, lo=2, integer=True)
        check_number(f"{where}dataset_capacity", self.dataset_capacity, lo=1, integer=True)

    def params(self) -> CusumParams:
        return CusumParams(h=jnp.float32(self.h), delta=jnp.float32(self.delta),
                           min_steps=jnp.int32(self.min_steps),
                           disagreement_gate=jnp.float32(self.disagreement_gate),
                           density_floor=jnp.float32(self.density_floor),
                           n_drop=jnp.int32(self.n_drop),
                           new_mode=self.new_mode, new_shift=self.new_shift,
                           full_library=self.full_library)


def new_hypothesis_log_prob(y, var, delta, new_mode: str) -> jax.Array:
    """The "new" hypothesis (eqs. 16-17): log N(y; y + delta * scale, diag(var)), with scale = sqrt(var)
    for new_mode "std", var for "var"; it depends on y only through its shape."""
    scale = jnp.sqrt(var) if new_mode == "std" else var
    return gaussian_log_prob(y, y + delta * scale, var)


def shifted_blocks(new_shift: str, out_dim: int) -> jax.Array:
    """[n, out_dim] bool: the outputs each "new" hypothesis shifts ("joint": all; "per_block": the
    dynamics block s' - s, the reward r, or both)."""
    reward, every = jnp.arange(out_dim) == out_dim - 1, jnp.ones(out_dim, bool)
    return every[None] if new_shift == "joint" else jnp.stack([~reward, reward, every])


def new_log_likelihood(live, new, new_shift: str) -> jax.Array:
    """Unfloored log p_new from per-output log densities [..., D] under the live model and under the
    shifted Gaussian: the uniform mixture over the hypotheses of shifted_blocks."""
    blocks = shifted_blocks(new_shift, live.shape[-1])
    lp = jnp.where(blocks, new[..., None, :], live[..., None, :]).sum(-1)
    return jax.nn.logsumexp(lp, axis=-1) - jnp.log(blocks.shape[0])


def floored(log_p, density_floor) -> jax.Array:
    """log(p + density_floor) from log p."""
    return jnp.logaddexp(log_p, jnp.log(density_floor))


def ensemble_disagreement(member_means) -> jax.Array:
    """L2 norm over output dims of the standard deviation of the member means (axis 0 = members)."""
    return jnp.linalg.norm(jnp.std(member_means, axis=0), axis=-1)


def output_log_probs(ens_cfg: EnsembleConfig, cusum_models: EnsembleState, obs, act, reward, next_obs,
                     z, params: CusumParams):
    """Unfloored log densities of Y given X per output dimension of Y = (s' - s, r).

    cusum_models has a leading K_max axis. Returns (known [K_max, ..., D], new [..., D],
    disagreement): each slot's combined Gaussian, the "new" hypothesis built from live slot z, and
    the live ensemble's disagreement at X.
    """
    y = model_targets(obs, reward, next_obs)
    mean, var = jax.vmap(lambda m: ensemble_apply(ens_cfg, m, obs, act))(cusum_models)  # [K, N, ..., d]
    mu, v = jax.vmap(combine)(mean, var)                                                # [K, ..., d]
    v = v + VAR_EPS
    known = gaussian_log_prob(y[..., None], mu[..., None], v[..., None])
    new = new_hypothesis_log_prob(y[..., None], v[z][..., None], params.delta, params.new_mode)
    return known, new, ensemble_disagreement(mean[z])


def context_log_likelihoods(ens_cfg: EnsembleConfig, cusum_models: EnsembleState, obs, act, reward,
                            next_obs, z, params: CusumParams):
    """Log-likelihoods of Y given X under every library slot's CUSUM ensemble.

    cusum_models has a leading K_max axis. Returns (loglik_known [K_max], loglik_new, disagreement):
    the combined-Gaussian log-likelihood per slot, the "new" hypothesis built from live slot z (both
    floored), and the live ensemble's disagreement at X.
    """
    known, new, disagreement = output_log_probs(ens_cfg, cusum_models, obs, act, reward, next_obs, z, params)
    return (floored(known.sum(-1), params.density_floor),
            floored(new_log_likelihood(known[z], new, params.new_shift), params.density_floor), disagreement)


def cusum_statistics(W, loglik_known, loglik_new, active, z, gate_open) -> jax.Array:
    """One step of eq. 15 on W [K_max + 1] (last = "new"); unchanged while the gate is closed.

    Inactive slots and the live slot z stay at 0. Non-finite ratios count as no evidence (NaN) or as
    the largest finite float (+-inf).
    """
    k_max = active.shape[-1]
    ratio = jnp.nan_to_num(jnp.append(loglik_known, loglik_new) - loglik_known[z], nan=0.0)
    counts = jnp.append(active, True) & (jnp.arange(k_max + 1) != z)
    updated = jnp.where(counts, jnp.maximum(0.0, W + ratio), 0.0)
    return jnp.where(gate_open, updated, W)


def cusum_decide(W, z, h):
    """Eq. 18: (W, switch, target) with target = argmax W if max W > h, else z; W reset after a switch."""
    switch = jnp.max(W) > h
    target = jnp.where(switch, jnp.argmax(W), z).astype(jnp.int32)
    return jnp.where(switch, jnp.zeros_like(W), W), switch, target


def cusum_update(W, loglik_known, loglik_new, active, z, gate_open, params: CusumParams):
    """Eqs. 15 and 18 for one transition: (W, switch, target); target == K_max means a new context."""
    return cusum_decide(cusum_statistics(W, loglik_known, loglik_new, active, z, gate_open), z, params.h)
