"""M2AC masked rollouts against a numpy float64 re-computation of thesis eqs. 22-24."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmbcd_jax.agents.sac import SACConfig, sac_init
from gmbcd_jax.buffers import Transition, buffer_add_batch, buffer_init
from gmbcd_jax.models.ensemble import EnsembleConfig, Normalizer, ensemble_init
from gmbcd_jax.rollouts.m2ac import M2ACConfig, m2ac_rollout, m2ac_step
from gmbcd_jax.validation import ConfigError

ENS = EnsembleConfig(obs_dim=3, act_dim=2, n_members=4, hidden=(8, 8))
SAC = SACConfig(hidden=(8,))
ALL = M2ACConfig(n_starts=200, horizon=3, keep_ratio=1.0)  # keeps every sample, sorted by u
SENTINEL = 1e6
CAPACITY = 32

# Jitted once per module (static configs), so tests share compiled code.
rollout = jax.jit(m2ac_rollout, static_argnums=(0, 1, 2))
step = jax.jit(m2ac_step, static_argnums=(0, 6, 7))
_ensemble_init = jax.jit(ensemble_init, static_argnums=1)
_sac_init = jax.jit(sac_init, static_argnums=(1, 2, 3))


def _model(seed=0):
    rng = np.random.default_rng(seed)
    norm = Normalizer(jnp.asarray(rng.normal(size=ENS.in_dim), jnp.float32),
                      jnp.asarray(rng.uniform(0.5, 2.0, size=ENS.in_dim), jnp.float32))
    return _ensemble_init(jax.random.key(seed), ENS).replace(normalizer=norm)


def _identical(model):
    same = jax.tree.map(lambda p: np.broadcast_to(p[:1], p.shape), model.params)
    return model.replace(params=same)


def _policy(seed=1):
    return _sac_init(jax.random.key(seed), SAC, ENS.obs_dim, ENS.act_dim).policy_params


def _dataset(n_valid, seed=2):
    """A buffer whose rows are all SENTINEL, then n_valid rows with obs in [0, 1) appended."""
    buf = buffer_init(CAPACITY, ENS.obs_dim, ENS.act_dim)
    buf = buf.replace(data=jax.tree.map(lambda x: jnp.full_like(x, SENTINEL), buf.data))
    obs = np.random.default_rng(seed).uniform(size=(n_valid, ENS.obs_dim)).astype(np.float32)
    items = Transition(obs=obs, action=np.zeros((n_valid, ENS.act_dim), np.float32),
                       reward=np.zeros(n_valid, np.float32), next_obs=obs)
    return buffer_add_batch(buf, items), obs


def _softplus(x):
    return np.logaddexp(0.0, x)


def _np_members(model, obs, act):
    """mean, var [N, B, obs_dim + 1] of every member, float64 (the GaussianMLP written out)."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), model.params)["params"]
    x = (np.concatenate([obs, act], -1) - np.asarray(model.normalizer.mean, np.float64)) \
        / np.asarray(model.normalizer.std, np.float64)
    n_layers = len(ENS.hidden) + 1
    means, variances = [], []
    for n in range(ENS.n_members):
        h = x
        for i in range(n_layers):
            h = h @ p[f"Dense_{i}"]["kernel"][n] + p[f"Dense_{i}"]["bias"][n]
            if i < n_layers - 1:
                h = h / (1.0 + np.exp(-h))
        mean, logvar = np.split(h, 2, axis=-1)
        hi, lo = p["max_logvar"][n], p["min_logvar"][n]
        logvar = hi - _softplus(hi - logvar)
        logvar = lo + _softplus(logvar - lo)
        means.append(mean)
        variances.append(np.exp(logvar))
    return np.stack(means), np.stack(variances)


def _np_step(model, obs, act, member, noise, keep, penalty):
    """Eqs. 22-24 with explicit sums over the other members, then Algorithm 2's rank-and-keep."""
    mean, var = _np_members(model, obs, act)
    n_members, b = mean.shape[:2]
    u = np.zeros(b)
    for i in range(b):
        n = member[i]
        others = [j for j in range(n_members) if j != n]
        mu_rest = mean[others, i].mean(0)
        var_rest = (var[others, i] + mean[others, i] ** 2).mean(0) - mu_rest ** 2
        u[i] = 0.5 * np.sum(np.log(var_rest / var[n, i])
                            + (var[n, i] + (mean[n, i] - mu_rest) ** 2) / var_rest - 1.0)
    rows = np.arange(b)
    y = mean[member, rows] + np.sqrt(var[member, rows]) * noise
    next_obs = obs + y[:, :-1]
    order = np.argsort(u)[:keep]
    return order, u, next_obs, y[:, -1] - penalty * u


def _draws(b, seed=3):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(b, ENS.obs_dim)).astype(np.float32),
            rng.uniform(-1, 1, size=(b, ENS.act_dim)).astype(np.float32),
            rng.integers(0, ENS.n_members, size=b).astype(np.int32),
            rng.normal(size=(b, ENS.out_dim)).astype(np.float32))


B, PENALTY = 40, 0.1
KEEP = M2ACConfig(n_starts=B, keep_ratio=0.3).keep_counts[0]


def test_step_keeps_the_lowest_u_and_penalises_their_reward():
    assert KEEP == math.floor(0.3 * B)
    model = _model()
    obs, act, member, noise = _draws(B)
    kept, u_kept, next_obs, u = step(ENS, model, obs, act, member, noise, KEEP, PENALTY)

    obs64, act64, noise64 = (x.astype(np.float64) for x in (obs, act, noise))
    order, u_ref, next_ref, reward_ref = _np_step(model, obs64, act64, member, noise64, KEEP,
                                                  PENALTY)
    assert u_ref.min() > 0 and len(np.unique(u_ref)) == B
    np.testing.assert_allclose(u, u_ref, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(next_obs, next_ref, rtol=1e-4, atol=1e-5)
    assert kept.obs.shape == (KEEP, ENS.obs_dim)
    np.testing.assert_array_equal(kept.obs, obs[order])  # exactly the KEEP lowest-u rows, in order
    np.testing.assert_array_equal(kept.action, act[order])
    np.testing.assert_allclose(u_kept, u_ref[order], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(kept.reward, reward_ref[order], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(kept.next_obs, next_ref[order], rtol=1e-4, atol=1e-5)
    assert u_kept.max() <= np.sort(u_ref)[KEEP] * (1 + 1e-5)


def test_identical_members_give_zero_uncertainty():
    model = _identical(_model())
    *_, u = step(ENS, model, *_draws(B), KEEP, PENALTY)
    np.testing.assert_allclose(u, 0.0, atol=1e-5)
    out, metrics = rollout(ENS, ALL, SAC, model, _policy(), _dataset(20)[0], jax.random.key(4))
    assert abs(float(metrics["u_mean"])) < 1e-5 and abs(float(metrics["u_kept_mean"])) < 1e-5


def test_bfloat16_members_approximate_float32_uncertainty():
    model = _model()
    draws = _draws(B)
    u32 = np.asarray(step(ENS, model, *draws, KEEP, PENALTY)[3])
    model16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), model)
    kept, _, next_obs, u16 = step(ENS, model16, *draws, KEEP, PENALTY)
    assert next_obs.dtype == kept.reward.dtype == jnp.float32
    np.testing.assert_allclose(u16, u32, rtol=0.1, atol=0.05 * u32.mean())
    lowest = set(np.argsort(u32)[:KEEP])
    assert len(lowest & set(np.argsort(np.asarray(u16))[:KEEP])) >= 0.8 * KEEP


@pytest.mark.parametrize("n_valid", [20, 50])  # 50 > CAPACITY: a wrapped buffer
def test_starts_come_only_from_valid_rows(n_valid):
    data, obs = _dataset(n_valid)
    valid = obs[-min(n_valid, CAPACITY):]  # a wrapped buffer holds the newest CAPACITY rows
    out, _ = rollout(ENS, ALL, SAC, _model(), _policy(), data, jax.random.key(5))
    starts = np.asarray(out.obs[:ALL.n_starts])  # step 0 keeps every start
    assert np.all(starts < SENTINEL)
    match = np.all(starts[:, None, :] == valid[None, :, :], axis=-1)  # [B, n]
    assert np.all(match.any(1))  # every start is a valid row
    assert np.all(match.any(0))  # and every valid row is drawn (200 draws of <= 32 rows)


def _sorted_rows(x):
    x = np.asarray(x)
    return x[np.lexsort(x.T[::-1])]


def test_every_sample_continues_from_its_next_state():
    out, _ = rollout(ENS, ALL, SAC, _model(), _policy(), _dataset(20)[0], jax.random.key(6))
    obs, next_obs = (np.asarray(x).reshape(ALL.horizon, ALL.n_starts, -1)
                     for x in (out.obs, out.next_obs))
    for h in range(ALL.horizon - 1):
        np.testing.assert_array_equal(_sorted_rows(obs[h + 1]), _sorted_rows(next_obs[h]))


def test_m2ac_schedule_keeps_the_lowest_u_prefix_of_each_step():
    sched = M2ACConfig(n_starts=ALL.n_starts, horizon=ALL.horizon, keep_schedule="m2ac")
    assert sched.keep_counts == (100, 66, 33)  # floor(B (H - h) / (2H))
    assert M2ACConfig(n_starts=100, horizon=4, keep_schedule="m2ac").keep_counts == (50, 37, 25, 12)
    assert M2ACConfig(n_starts=100, horizon=4).keep_counts == (50,) * 4
    args = (_model(), _policy(), _dataset(20)[0], jax.random.key(7))
    full, _ = rollout(ENS, ALL, SAC, *args)  # the same draws, every sample kept in u order
    part, metrics = rollout(ENS, sched, SAC, *args)
    rows = np.concatenate([h * ALL.n_starts + np.arange(c)
                           for h, c in enumerate(sched.keep_counts)])
    assert part.obs.shape == (sched.n_rows, ENS.obs_dim)
    for got, want in zip(jax.tree.leaves(part), jax.tree.leaves(full)):
        np.testing.assert_allclose(got, np.asarray(want)[rows], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(metrics["reward_mean"], np.asarray(full.reward)[rows].mean(),
                               rtol=1e-5)


def test_rollouts_vmap_over_seeds():
    seeds = (0, 1)
    args = [(_model(s), _policy(s), _dataset(20 + 10 * s, seed=s)[0], jax.random.key(10 + s))
            for s in seeds]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *args)
    batched = jax.jit(jax.vmap(lambda *a: m2ac_rollout(ENS, ALL, SAC, *a)))(*stacked)
    for s in seeds:
        single = rollout(ENS, ALL, SAC, *args[s])
        for got, want in zip(jax.tree.leaves(batched), jax.tree.leaves(single)):
            np.testing.assert_allclose(got[s], want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("keep_schedule", ["constant", "m2ac"])
def test_a_traced_horizon_takes_a_prefix_of_the_full_rollout(keep_schedule):
    """Horizon h: the first sum(keep_counts[:h]) rows of the H-step rollout (same draws), zeros
    after; vmapped with the batch's any-run reduction, each run gets its own prefix."""
    cfg = M2ACConfig(n_starts=ALL.n_starts, horizon=ALL.horizon, keep_schedule=keep_schedule)
    args = (_model(), _policy(), _dataset(20)[0], jax.random.key(8))
    full, _ = rollout(ENS, cfg, SAC, *args)
    prefix = np.cumsum(cfg.keep_counts)
    batched = jax.jit(jax.vmap(
        lambda h: m2ac_rollout(ENS, cfg, SAC, *args, horizon=h,
                               any_run=lambda p: jax.lax.pmax(p.astype(jnp.int32), "runs") > 0),
        axis_name="runs"))(jnp.arange(1, cfg.horizon + 1))
    for h in range(1, cfg.horizon + 1):
        part, m = rollout(ENS, cfg, SAC, *args, jnp.int32(h))
        n = int(prefix[h - 1])
        assert int(m["n_valid"]) == n
        for got, want, got_b in zip(jax.tree.leaves(part), jax.tree.leaves(full), jax.tree.leaves(batched[0])):
            np.testing.assert_allclose(got[:n], np.asarray(want)[:n], rtol=1e-6, atol=1e-6)
            assert not np.any(np.asarray(got[n:]))
            np.testing.assert_allclose(got_b[h - 1], got, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(m["reward_mean"], np.asarray(full.reward)[:n].mean(), rtol=1e-5)


def _labelled(holdout_mse):
    """Member n predicts Δs = n (every dim) with std e^-5 whatever its input; given holdout MSEs."""
    out = f"Dense_{len(ENS.hidden)}"
    p = jax.tree.map(np.array, _model().params)
    p["params"][out]["kernel"][:] = 0.0
    p["params"][out]["bias"][:, :ENS.out_dim] = np.arange(ENS.n_members)[:, None]
    p["params"][out]["bias"][:, ENS.out_dim:] = -20.0
    return _model().replace(params=jax.tree.map(jnp.asarray, p),
                            holdout_mse=jnp.asarray(holdout_mse, jnp.float32))


@pytest.mark.parametrize("n_elites, members", [(0, {0, 1, 2, 3}), (2, {1, 3}), (1, {1})])
def test_elites_are_the_members_of_least_holdout_mse(n_elites, members):
    """MBPO's / MBCD's elites: each sample's member is uniform over the n_elites of least holdout
    MSE (all members for 0)."""
    cfg = M2ACConfig(n_starts=400, horizon=1, keep_ratio=1.0, n_elites=n_elites)
    out, _ = rollout(ENS, cfg, SAC, _labelled([0.3, 0.1, 0.4, 0.2]), _policy(), _dataset(20)[0],
                     jax.random.key(9))
    delta = np.asarray(out.next_obs - out.obs)
    used = np.rint(delta[:, 0]).astype(int)
    np.testing.assert_allclose(delta, np.broadcast_to(used[:, None], delta.shape), atol=0.05)  # readable labels
    counts = np.bincount(used, minlength=ENS.n_members)
    assert set(np.flatnonzero(counts)) == members
    expect = cfg.n_starts / len(members)  # uniform: each within 5 binomial std of its mean
    assert np.all(np.abs(counts[sorted(members)] - expect) < 5 * np.sqrt(expect))


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="m2ac.keep_ratio"):
        M2ACConfig(keep_ratio=0.0).validate()
    with pytest.raises(ConfigError, match="m2ac.keep_ratio"):  # floor(w B / H) = 0 at the last step
        M2ACConfig(n_starts=10, horizon=20, keep_schedule="m2ac").validate()
    with pytest.raises(ConfigError, match="did you mean 'm2ac'"):
        M2ACConfig(keep_schedule="m2ak").validate()
    with pytest.raises(ConfigError, match="m2ac.model_dtype"):
        M2ACConfig(model_dtype="float16").validate()
    assert M2ACConfig(n_starts=100, keep_ratio=0.29).keep_counts[0] == 29
    with pytest.raises(ConfigError, match="m2ac.horizon"):
        M2ACConfig(horizon=0).validate()
    with pytest.raises(ConfigError, match="m2ac.n_elites"):
        M2ACConfig(n_elites=-1).validate()
    M2ACConfig().validate()
