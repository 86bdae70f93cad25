"""CUSUM change-point detection over the context library (thesis §5.2, eqs. 14-18, Algorithm 1).

For every known context k and a "new" hypothesis, W_k = max(0, W_k + log p^C_k(Y|X) - log p^C_z(Y|X))
with Y = (s' - s, r), X = (s, a), each likelihood from the combined Gaussian (eqs. 2-4) of that
context's CUSUM ensemble. A switch fires when max_k W_k > h, to the argmax; then every W is reset.
As in the public MBCD code, which h = 100 was tuned with, every likelihood is log(p + density_floor)
and the combined variance has 1e-6 added; the gate is on the norm of the members' spread.
Every likelihood goes through per-block `Evidence` (sums over the dynamics block s' - s and the
reward), which is also what the detector benchmark records and replays (benchmarks/detector.py).

Split between static and traced settings: `CusumConfig` (frozen, validated) holds everything;
`CusumConfig.params()` turns it into `CusumParams`, whose values (h, delta, gates, floor, n_drop,
new_shift, calibration, new_cost, recall_cost, llr_clip, clip_scope, shared_block, new_tau) are traced
leaves, so sweeping them (or vmapping over them) reuses one compilation, while new_mode,
full_library, oracle and the library shape (k_max, dataset_capacity) are static.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gmbcd_jax.models.ensemble import (LOG_2PI, VAR_EPS, EnsembleConfig, EnsembleState, combine,
                                       ensemble_apply, gaussian_log_prob, model_targets)
from gmbcd_jax.validation import ConfigError, check_choice, check_number

NEW_MODES = ("std", "var", "mean")
NEW_SHIFTS = ("joint", "per_block")
CALIBRATIONS = ("off", "inflate", "full")
CLIP_SCOPES = ("all", "recalls")
FULL_LIBRARY_MODES = ("stay", "recycle_lru")


@struct.dataclass
class CusumParams:
    """Detector settings as traced values (plus the static choices new_mode and full_library)."""
    h: jax.Array                  # switch threshold on max_k W_k
    delta: jax.Array              # shift of the "new" hypothesis
    min_steps: jax.Array          # W updates only once the live context has > min_steps samples
    disagreement_gate: jax.Array  # ... and while the live CUSUM ensemble's disagreement is below it
    density_floor: jax.Array      # every likelihood is log(p + density_floor); 0 = none
    n_drop: jax.Array             # transitions removed from the old context's dataset on a switch
    per_block: jax.Array          # bool: new_shift == "per_block"
    calibration: jax.Array        # int32: index of cusum.calibration in CALIBRATIONS
    new_cost: jax.Array           # nats charged to the "new" hypothesis every step
    recall_cost: jax.Array        # nats charged to every known hypothesis every step
    llr_clip: jax.Array           # each step's best log-ratio at most llr_clip, order kept; 0 = none
    clip_recalls: jax.Array       # bool: clip_scope == "recalls" ("new" bounded from below only)
    shared_block: jax.Array       # blocks a known slot predicts like the live one: scored by the live one
    new_tau: jax.Array            # time constant of the residuals' running mean (new_mode "mean")
    new_mode: str = struct.field(pytree_node=False, default="std")
    full_library: str = struct.field(pytree_node=False, default="stay")


@dataclasses.dataclass(frozen=True)
class CusumConfig:
    """CUSUM detector and context library settings (thesis h = 100; public-code gates).

    new_mode: the "new" hypothesis is the live model's Gaussian centred delta * scale away from the
      observation (eqs. 16-17), scale = the standard deviation for "std" (public code) or
      diag(Sigma) for "var" (thesis eq. 16 as written); or, for "mean" (not in [A] or the thesis),
      the live model's Gaussian moved by m standard deviations per output, m the running mean
      (time constant new_tau) of the live model's standardized residuals over the steps W moved
      since the last reset, taken before each step: a larger variance gains on the live model
      only where residuals are large, a mean shift wherever they keep one sign (delta unused;
      joint log-ratio sum_d (u_d m_d - m_d^2 / 2)). A refit of the live model keeps m, as it keeps
      W; one outlying residual u moves m by u / new_tau, after which "new" lies at the floor until
      m decays (about new_tau ln(|u| / new_tau) steps).
    new_shift: which outputs that shift moves. "joint" (public code): all of Y = (s' - s, r) at
      once, so its log-ratio to the live model is (sum_d z_d^2 - D delta^2) / 2 and a change of the
      reward alone (1 of D = 18 outputs) only counts beyond about 7.4 predicted stds. "per_block":
      a uniform mixture of three hypotheses, the dynamics block s' - s shifted, the reward r
      shifted, or both, the unshifted outputs under the live model; a reward change then counts
      beyond delta stds (the quick and tiny presets' choice: their reward heads spread widely).
    calibration: how each context's predicted variance is scaled by its CUSUM ensemble's holdout
      calibration (EnsembleState.calibration, per output) before any likelihood: "off" (public
      code), "inflate" (by the calibration where it is above 1: never sharpened) or "full".
    new_cost: nats per step charged to the "new" hypothesis (CUSUM's reference value): "new" must
      beat the live model by more than this on average, and a known context that explains the
      data as well as "new" wins.
    recall_cost: nats per step charged to every known context's hypothesis: a known context must
      beat the live one by more than this on average. Contexts that differ in the reward only
      share their dynamics, and there an older context's model (more data) beats a younger one's by
      a few nats a step whichever context is live; the cost keeps that from switching.
    llr_clip: bounds each step's log-ratios to the live model (0: none): every hypothesis moves
      down by what the best one's ratio exceeds llr_clip by, then each is clipped to
      [-llr_clip, llr_clip]. No fewer than h / llr_clip steps can cross h, and the clip keeps the
      hypotheses' order (a plain clip makes every saturated one equal, and the target of a switch
      a matter of float rounding).
    clip_scope: what llr_clip bounds. "all": every hypothesis, as above. "recalls": the shift is
      the excess of the best known context's ratio alone, and "new" is clipped from below only, so
      no recall crosses h in fewer than h / llr_clip steps while "new" keeps the few large steps
      by which the joint "new" finds a change of the reward alone; the order is kept as under
      "all" (a known context that leads "new" still leads it after the shift).
    shared_block: a known context's hypothesis takes the live model's likelihood on every output
      block (dynamics s' - s, reward r) that the two predict alike: where the mean over the block's
      outputs of (mu_k - mu_z)^2 / (var_k + var_z) is below shared_block (0: never). Contexts that
      differ in the reward only share their dynamics, and there the better-fitted of two models
      that predict the same would otherwise win by a few nats a step: the block that cannot tell
      the contexts apart then carries no evidence between them.
    disagreement_gate: W moves only while the L2 norm over output dims of the live CUSUM
      ensemble's member-mean standard deviations is below it (public code's max_std).
    density_floor: added to every likelihood before the log (public code: 1e-8), which bounds
      what one outlying transition adds to W.
    full_library: what a "new" detection does when all k_max slots are taken: "stay" keeps the
      live context (W reset, counted in n_full_events); "recycle_lru" overwrites the least recently
      used non-live context with the new one (also counted in n_full_events).
    oracle: switch at the scenario's true change points to the true context's slot (a new slot on
      a first visit) instead of by CUSUM: perfect detection, for benchmarks and ablations.
    new_tau: the time constant, in steps, of new_mode "mean"'s running mean.
    k_max, dataset_capacity: library shape (static), for library_init and slot_init.
    """
    h: float = 100.0
    delta: float = 2.0
    new_mode: str = "std"
    new_shift: str = "joint"
    calibration: str = "off"
    new_cost: float = 0.0
    recall_cost: float = 0.0
    llr_clip: float = 0.0
    clip_scope: str = "all"
    shared_block: float = 0.0
    new_tau: float = 50.0
    min_steps: int = 5000
    disagreement_gate: float = 0.5
    density_floor: float = 1e-8
    n_drop: int = 100
    full_library: str = "stay"
    oracle: bool = False
    k_max: int = 8
    dataset_capacity: int = 100_000

    def validate(self, where: str = "cusum.") -> None:
        check_number(f"{where}h", self.h, lo=0, lo_open=True)
        check_number(f"{where}delta", self.delta, lo=0, lo_open=True)
        check_choice(f"{where}new_mode", self.new_mode, NEW_MODES)
        check_choice(f"{where}new_shift", self.new_shift, NEW_SHIFTS)
        check_choice(f"{where}calibration", self.calibration, CALIBRATIONS)
        check_number(f"{where}new_cost", self.new_cost, lo=0)
        check_number(f"{where}recall_cost", self.recall_cost, lo=0)
        check_number(f"{where}llr_clip", self.llr_clip, lo=0)
        check_choice(f"{where}clip_scope", self.clip_scope, CLIP_SCOPES)
        check_number(f"{where}shared_block", self.shared_block, lo=0)
        check_number(f"{where}new_tau", self.new_tau, lo=1)
        check_number(f"{where}min_steps", self.min_steps, lo=0, integer=True)
        check_number(f"{where}disagreement_gate", self.disagreement_gate, lo=0, lo_open=True)
        check_number(f"{where}density_floor", self.density_floor, lo=0)
        check_number(f"{where}n_drop", self.n_drop, lo=0, integer=True)
        check_choice(f"{where}full_library", self.full_library, FULL_LIBRARY_MODES)
        if not isinstance(self.oracle, bool):
            raise ConfigError(f"{where}oracle", self.oracle, "must be true or false")
        check_number(f"{where}k_max", self.k_max, lo=2, integer=True)
        check_number(f"{where}dataset_capacity", self.dataset_capacity, lo=1, integer=True)

    def params(self) -> CusumParams:
        return CusumParams(h=jnp.float32(self.h), delta=jnp.float32(self.delta),
                           min_steps=jnp.int32(self.min_steps),
                           disagreement_gate=jnp.float32(self.disagreement_gate),
                           density_floor=jnp.float32(self.density_floor),
                           n_drop=jnp.int32(self.n_drop),
                           per_block=jnp.bool_(self.new_shift == "per_block"),
                           calibration=jnp.int32(CALIBRATIONS.index(self.calibration)),
                           new_cost=jnp.float32(self.new_cost),
                           recall_cost=jnp.float32(self.recall_cost),
                           llr_clip=jnp.float32(self.llr_clip),
                           clip_recalls=jnp.bool_(self.clip_scope == "recalls"),
                           shared_block=jnp.float32(self.shared_block),
                           new_tau=jnp.float32(self.new_tau),
                           new_mode=self.new_mode, full_library=self.full_library)


# ---- the evidence: per slot and output block (s' - s, r), each calibration -----------------------

@struct.dataclass
class Evidence:
    """Per output block (last axis: dynamics s' - s, reward r) of one Gaussian at one transition."""
    loglik: jax.Array  # log N(y; mu, var) summed over the block
    logvar: jax.Array  # sum of log var over the block
    var: jax.Array     # sum of var over the block
    obs_dim: int = struct.field(pytree_node=False, default=17)  # outputs of the dynamics block

    @property
    def block_dims(self) -> jax.Array:
        return jnp.array([self.obs_dim, 1.0])


def block_sums(x) -> jax.Array:
    """[..., D] -> [..., 2]: sums over the dynamics block (the first D - 1) and the reward (last)."""
    return jnp.stack([x[..., :-1].sum(-1), x[..., -1]], axis=-1)


def evidence(y, mu, var) -> Evidence:
    """The block sums of log N(y; mu, var), log var and var (per output dims on the last axis)."""
    per_dim = gaussian_log_prob(y[..., None], mu[..., None], var[..., None])
    return Evidence(loglik=block_sums(per_dim), logvar=block_sums(jnp.log(var)), var=block_sums(var),
                    obs_dim=y.shape[-1] - 1)


def block_gaps(mu, var, z) -> jax.Array:
    """[K, D] means and variances -> [K, 2]: between every slot k and slot z, the mean over each
    block's outputs of (mu_k - mu_z)^2 / (var_k + var_z)."""
    d = mu.shape[-1]
    return block_sums((mu - mu[z]) ** 2 / (var + var[z])) / jnp.array([d - 1.0, 1.0])


def calibrated_var(var, calibration, mode) -> jax.Array:
    """var scaled by the holdout calibration under CALIBRATIONS[mode] (traced index)."""
    scale = jnp.where(mode == 1, jnp.maximum(calibration, 1.0), calibration)
    return var * jnp.where(mode == 0, 1.0, scale)


def context_gaussians(ens_cfg: EnsembleConfig, cusum_models: EnsembleState, obs, act, reward, next_obs):
    """Y = (s' - s, r) and every library slot's combined Gaussian at X = (s, a) (variance + VAR_EPS,
    uncalibrated): (y [D], mu [K_max, D], var [K_max, D], disagreement [K_max])."""
    y = model_targets(obs, reward, next_obs)
    mean, var = jax.vmap(lambda m: ensemble_apply(ens_cfg, m, obs, act))(cusum_models)  # [K, N, d]
    mu, v = jax.vmap(combine)(mean, var)
    return y, mu, v + VAR_EPS, jax.vmap(ensemble_disagreement)(mean)


def new_hypothesis_blocks(ev: Evidence, delta, new_mode: str) -> jax.Array:
    """The "new" hypothesis (eqs. 16-17) per block: log N(y; y + delta * scale, diag(var)) with
    scale = sqrt(var) ("std") or var ("var"); it depends on y only through the block's shape."""
    shift2 = delta ** 2 * (ev.block_dims if new_mode == "std" else ev.var)  # sum of (shift / std)^2
    return -0.5 * (shift2 + ev.logvar + ev.block_dims * LOG_2PI)


def mean_shift_blocks(live, resid, resid_mean) -> jax.Array:
    """new_mode "mean" per block: log N(y; mu + m std, var) = the live block's log density plus the
    block sum of u m - m^2 / 2 (u = (y - mu) / std, m = resid_mean)."""
    return live + block_sums(resid * resid_mean - resid_mean ** 2 / 2)


def running_mean(resid_mean, resid, tau, gate_open) -> jax.Array:
    """m + (u - m) / tau while the gate is open (W moves), else m."""
    return jnp.where(gate_open, resid_mean + (resid - resid_mean) / tau, resid_mean)


def new_log_likelihood(live, new, per_block) -> jax.Array:
    """Unfloored log p_new from per-block log densities [..., 2] under the live model and under the
    shifted Gaussian: "per_block" (traced bool) the uniform mixture of the dynamics block shifted,
    the reward shifted, or both (the unshifted block under the live model); else both shifted."""
    blocks = jnp.array([[True, False], [False, True], [True, True]])
    lp = jnp.where(blocks, new[..., None, :], live[..., None, :]).sum(-1)
    return jnp.where(per_block, jax.nn.logsumexp(lp, axis=-1) - jnp.log(3.0), lp[..., 2])


def floored(log_p, density_floor) -> jax.Array:
    """log(p + density_floor) from log p."""
    return jnp.logaddexp(log_p, jnp.log(density_floor))


def ensemble_disagreement(member_means) -> jax.Array:
    """L2 norm over output dims of the standard deviation of the member means (axis 0 = members)."""
    return jnp.linalg.norm(jnp.std(member_means, axis=0), axis=-1)


def hypothesis_log_likelihoods(ev: Evidence, gap, z, params: CusumParams, resid=None, resid_mean=None):
    """(loglik_known [K_max], loglik_new), floored, from every slot's evidence [K_max, 2], its block
    gaps to the live slot z [K_max, 2] (block_gaps) and z, which the "new" hypothesis shifts; a
    block slot k shares with z (gap below shared_block) counts z's likelihood. new_mode "mean"
    also takes the live slot's standardized residuals [D] and their running mean [D]."""
    if params.new_mode == "mean" and (resid is None or resid_mean is None):
        raise ConfigError("cusum.new_mode", "mean", "needs the live slot's standardized residuals "
                          "and their running mean (resid, resid_mean); 'std' and 'var' do not")
    live = jax.tree.map(lambda x: x[z], ev)
    shifted = (mean_shift_blocks(live.loglik, resid, resid_mean) if params.new_mode == "mean"
               else new_hypothesis_blocks(live, params.delta, params.new_mode))
    new = new_log_likelihood(live.loglik, shifted, params.per_block)
    known = jnp.where(gap < params.shared_block, live.loglik, ev.loglik).sum(-1)
    return floored(known, params.density_floor), floored(new, params.density_floor)


def context_log_likelihoods(ens_cfg: EnsembleConfig, cusum_models: EnsembleState, obs, act, reward,
                            next_obs, z, params: CusumParams, resid_mean):
    """Log-likelihoods of Y given X under every library slot's CUSUM ensemble.

    cusum_models has a leading K_max axis; resid_mean [D] is new_mode "mean"'s running mean.
    Returns (loglik_known [K_max], loglik_new, disagreement, resid): the combined-Gaussian
    log-likelihood per slot (variance calibrated per params.calibration; blocks it shares with the
    live slot scored by the live slot), the "new" hypothesis built from live slot z (both
    floored), the live ensemble's disagreement at X and its standardized residuals (y - mu) / std [D].
    """
    y, mu, var, disagreement = context_gaussians(ens_cfg, cusum_models, obs, act, reward, next_obs)
    var = calibrated_var(var, cusum_models.calibration, params.calibration)
    resid = jnp.nan_to_num((y - mu[z]) / jnp.sqrt(var[z]))
    known, new = hypothesis_log_likelihoods(evidence(y, mu, var), block_gaps(mu, var, z), z, params,
                                            resid, resid_mean)
    return known, new, disagreement[z], resid


def cusum_gate(steps, disagreement, params: CusumParams) -> jax.Array:
    """W moves only while the live context holds more than min_steps samples and its CUSUM
    ensemble's disagreement is below the gate (steps, disagreement: the live slot's)."""
    return (steps > params.min_steps) & (disagreement < params.disagreement_gate)


def cusum_statistics(W, loglik_known, loglik_new, active, z, gate_open,
                     params: CusumParams) -> jax.Array:
    """One step of eq. 15 on W [K_max + 1] (last = "new"); unchanged while the gate is closed.

    The "new" hypothesis pays params.new_cost and every known one params.recall_cost; then, with
    llr_clip > 0, every ratio moves down by the excess of the largest over llr_clip and is clipped
    to [-llr_clip, llr_clip] (clip_recalls: the largest known one's excess, "new" not bounded above).
    Inactive slots and the live slot z stay at 0. Non-finite ratios count as no evidence (NaN) or as
    the largest finite float (+-inf).
    """
    k_max = active.shape[-1]
    slot = jnp.arange(k_max + 1)
    ratio = jnp.nan_to_num(jnp.append(loglik_known, loglik_new) - loglik_known[z], nan=0.0)
    ratio = ratio - jnp.where(slot == k_max, params.new_cost, params.recall_cost)
    counts = jnp.append(active, True) & (slot != z)
    clip = params.llr_clip
    free_new = params.clip_recalls & (slot == k_max)  # "new", when only recalls are bounded
    excess = jnp.maximum(0.0, jnp.max(jnp.where(counts & ~free_new, ratio, -jnp.inf)) - clip)
    upper = jnp.where(free_new, jnp.inf, clip)
    ratio = jnp.where(clip > 0, jnp.clip(ratio - excess, -clip, upper), ratio)
    updated = jnp.where(counts, jnp.maximum(0.0, W + ratio), 0.0)
    return jnp.where(gate_open, updated, W)


def cusum_decide(W, z, h):
    """Eq. 18: (W, switch, target) with target = argmax W if max W > h, else z; W reset after a switch."""
    switch = jnp.max(W) > h
    target = jnp.where(switch, jnp.argmax(W), z).astype(jnp.int32)
    return jnp.where(switch, jnp.zeros_like(W), W), switch, target


def cusum_update(W, loglik_known, loglik_new, active, z, gate_open, params: CusumParams):
    """Eqs. 15 and 18 for one transition: (W, switch, target); target == K_max means a new context."""
    W = cusum_statistics(W, loglik_known, loglik_new, active, z, gate_open, params)
    return cusum_decide(W, z, params.h)
