"""Masked model rollouts, M2AC (Pan et al. 2020; thesis §5.4, Algorithm 2, eqs. 22-24).

B start states are drawn with replacement from the context dataset. At each of H steps every sample
takes a ~ pi(s), a random member n (uniform over all N, or over the `n_elites` members of least
holdout MSE at the last fit, as MBPO's and MBCD's code) predicts (s' - s, r) ~ N(mu_n, Sigma_n),
and its uncertainty is u = KL(N_n || N_{-n}) against the other members' combined Gaussian. The
keep_h samples with the smallest u enter D_sim with reward r - alpha u; all B samples continue from
their s' ("non-stop").

Keep schedules (static, so shapes are too):
- "constant": keep_h = floor(w B) at every step (the thesis).
- "m2ac": the M2AC paper's rate decaying linearly with depth, w_h = w (H - h) / H, i.e.
  (H - h) / (2H) for w = 0.5: keep_h = floor(w_h B), from floor(w B) at h = 0 down to
  floor(w B / H) at h = H - 1.
The output holds sum_h keep_h rows, step-major (step 0's kept samples first), lowest u first.

model_dtype "bfloat16" evaluates the members with bfloat16 parameters and activations (about 1.8x
faster on an H100, where the float32 member MLPs are memory-bound) at ~3 significant digits in the
predicted means and variances; u, the sampling and the outputs stay float32.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gmbcd_jax.agents.sac import SACConfig, select_action
from gmbcd_jax.buffers import RingBuffer, Transition, buffer_sample
from gmbcd_jax.models.ensemble import (EnsembleConfig, EnsembleState, elite_members,
                                       ensemble_apply, gaussian_kl, one_vs_rest)
from gmbcd_jax.validation import ConfigError, check_choice, check_number

KEEP_SCHEDULES = ("constant", "m2ac")
MODEL_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True)
class M2ACConfig:
    """Rollout sizes (thesis Appendix B: B = 100000, H_max = 10, w = 0.5, alpha = 0.001)."""
    n_starts: int = 100_000
    horizon: int = 10
    keep_ratio: float = 0.5
    penalty: float = 0.001
    keep_schedule: str = "constant"
    model_dtype: str = "float32"
    n_elites: int = 0  # members drawn from: the n_elites of least holdout MSE; 0 = all

    def validate(self, where: str = "m2ac.") -> None:
        check_number(f"{where}n_starts", self.n_starts, lo=1, integer=True)
        check_number(f"{where}horizon", self.horizon, lo=1, integer=True)
        check_number(f"{where}keep_ratio", self.keep_ratio, lo=0, hi=1, lo_open=True)
        check_number(f"{where}penalty", self.penalty, lo=0)
        check_choice(f"{where}keep_schedule", self.keep_schedule, KEEP_SCHEDULES)
        check_choice(f"{where}model_dtype", self.model_dtype, MODEL_DTYPES)
        check_number(f"{where}n_elites", self.n_elites, lo=0, integer=True)
        if min(self.keep_counts) < 1:
            raise ConfigError(f"{where}keep_ratio", self.keep_ratio,
                              f"must keep at least one sample per step: keep counts "
                              f"{self.keep_counts} with n_starts={self.n_starts}")

    @property
    def keep_counts(self) -> tuple[int, ...]:
        """keep_h for h = 0 .. H-1."""
        h_max, b, w = self.horizon, self.n_starts, self.keep_ratio
        rates = (w,) * h_max if self.keep_schedule == "constant" else \
            tuple(w * (h_max - h) / h_max for h in range(h_max))
        return tuple(math.floor(round(r * b, 6)) for r in rates)  # round: 0.29 * 100 -> 29, not 28

    @property
    def n_rows(self) -> int:
        """Rows returned by one rollout call."""
        return sum(self.keep_counts)


def m2ac_step(ens_cfg: EnsembleConfig, model: EnsembleState, obs: jax.Array, action: jax.Array,
              member: jax.Array, noise: jax.Array, keep: int, penalty: float):
    """One rollout step, its random draws given: member [B] ints, noise [B, obs_dim + 1] N(0, 1).

    The members run in the dtype of `model` (see model_dtype), the rest in obs.dtype. Returns the
    `keep` lowest-u samples (Transition, reward r - penalty u, lowest u first), their u, and
    next_obs, u of all B samples.
    """
    dtype = model.normalizer.mean.dtype
    mean, var = ensemble_apply(ens_cfg, model, obs.astype(dtype), action.astype(dtype))
    mean, var = mean.astype(obs.dtype), var.astype(obs.dtype)  # [N, B, obs_dim + 1]
    # Centre the members on their average before the moment formulas (eqs. 23-24): same KL,
    # no cancellation between mu^2 and Sigma when |mu| >> sigma.
    centre = mean.mean(0)
    mean = mean - centre
    rest_mean, rest_var = one_vs_rest(mean, var)
    # Eq. 24 is at least the others' mean variance; the bound keeps rounding from crossing zero.
    rest_var = jnp.maximum(rest_var, (var.sum(0) - var) / (ens_cfg.n_members - 1))
    one_hot = jax.nn.one_hot(member, ens_cfg.n_members, axis=0, dtype=mean.dtype)[..., None]

    def pick(x):  # member n of every sample, as a one-hot reduction (no gather)
        return jnp.sum(one_hot * x, axis=0)

    mean_n, var_n = pick(mean), pick(var)
    u = gaussian_kl(mean_n, var_n, pick(rest_mean), pick(rest_var))
    y = centre + mean_n + jnp.sqrt(var_n) * noise
    next_obs = obs + y[..., :-1]
    reward = y[..., -1] - penalty * u
    neg_u_kept, idx = jax.lax.top_k(-u, keep)
    kept = Transition(obs=obs[idx], action=action[idx], reward=reward[idx], next_obs=next_obs[idx])
    return kept, -neg_u_kept, next_obs, u


def m2ac_rollout(ens_cfg: EnsembleConfig, m2ac_cfg: M2ACConfig, sac_cfg: SACConfig,
                 model: EnsembleState, policy_params: list, data: RingBuffer, key: jax.Array,
                 horizon: jax.Array | None = None, any_run: Callable = lambda pred: pred):
    """Masked rollouts from B starts drawn from the valid part of `data` (count > 0).

    horizon (traced, 1 .. m2ac_cfg.horizon; default the latter): the steps taken. The output keeps
    its static shape: rows of the steps past it are zeros after the valid ones. A step is computed
    only where any_run(step < horizon) holds (a batch's trainer passes its any-run reduction, so
    that the step is skipped unless some run of the batch takes it).

    Returns (Transition with m2ac_cfg.n_rows rows, metrics): metrics are n_valid (the valid rows, a
    prefix), the mean u over all samples of the steps taken, the mean u over kept samples and the
    mean (penalised) reward of the kept samples.
    """
    b, d, h_max = m2ac_cfg.n_starts, ens_cfg.out_dim, m2ac_cfg.horizon
    counts = m2ac_cfg.keep_counts
    horizon = jnp.int32(h_max) if horizon is None else jnp.clip(horizon, 1, h_max).astype(jnp.int32)
    k_start, k_steps = jax.random.split(key)
    starts = buffer_sample(data, k_start, b).obs
    members = elite_members(model, m2ac_cfg.n_elites)
    model = jax.tree.map(lambda x: x.astype(MODEL_DTYPES[m2ac_cfg.model_dtype]), model)
    zero_rows = jax.tree.map(lambda x: jnp.zeros((counts[0],) + x.shape[1:], x.dtype),
                             Transition(obs=starts, action=jnp.zeros((b, ens_cfg.act_dim)),
                                        reward=jnp.zeros(b), next_obs=starts))

    def step(obs, k):
        k_act, k_member, k_noise = jax.random.split(k, 3)
        action = select_action(sac_cfg, policy_params, obs, k_act)
        member = members[jax.random.randint(k_member, (b,), 0, members.shape[0])]
        noise = jax.random.normal(k_noise, (b, d), obs.dtype)
        kept, u_kept, next_obs, u = m2ac_step(ens_cfg, model, obs, action, member, noise,
                                              counts[0], m2ac_cfg.penalty)
        return next_obs, (kept, u_kept, u.mean())

    def skip(obs, k):
        return obs, (zero_rows, jnp.zeros(counts[0], obs.dtype), jnp.zeros((), obs.dtype))

    def maybe_step(obs, hk):
        h, k = hk
        return jax.lax.cond(any_run(h < horizon), step, skip, obs, k)

    steps = jnp.arange(h_max)
    _, (kept, u_kept, u_mean) = jax.lax.scan(maybe_step, starts, (steps, jax.random.split(k_steps, h_max)))
    taken = steps < horizon
    kept, u_kept = jax.tree.map(lambda x: jnp.where(taken.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0),
                                (kept, u_kept))
    kept, u_kept = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), (kept, u_kept))
    row_step = np.concatenate([np.full(c, h) for h, c in enumerate(counts)])
    if len(set(counts)) > 1:  # step h keeps the first counts[h] of its counts[0] lowest-u samples
        rows = np.concatenate([h * counts[0] + np.arange(c) for h, c in enumerate(counts)])
        kept, u_kept = jax.tree.map(lambda x: x[rows], (kept, u_kept))
    n_valid = jnp.asarray(np.cumsum(counts), jnp.int32)[horizon - 1]
    valid = jnp.asarray(row_step) < horizon
    per_row = lambda x: jnp.sum(jnp.where(valid, x, 0)) / n_valid
    return kept, {"n_valid": n_valid, "u_mean": jnp.sum(jnp.where(taken, u_mean, 0)) / horizon,
                  "u_kept_mean": per_row(u_kept), "reward_mean": per_row(kept.reward)}
