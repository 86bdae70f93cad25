"""Ensemble formulas (eqs. 2-5, 23-24, KL) and convergence training, against numpy float64."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.stats import norm

from gmbcd_jax.buffers import Transition, buffer_add_batch, buffer_drop_last, buffer_init
from gmbcd_jax.models.ensemble import (EnsembleConfig, EnsembleState, Normalizer, combine,
                                       ensemble_init, gaussian_kl, gaussian_log_prob,
                                       gaussian_nll, log_likelihood, one_vs_rest)
from gmbcd_jax.models.training import (FitConfig, all_valid, d_sub, ensemble_loss, fit_optimizer,
                                       make_fit)
from gmbcd_jax.validation import ConfigError

RTOL = 1e-5


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12))


# ---------------------------------------------------------------- numpy float64 references

def np_combine(mean, var):
    """Law of total variance over the members (eqs. 2-4)."""
    mu = mean.mean(0)
    return mu, var.mean(0) + ((mean - mu) ** 2).mean(0)


def np_log_prob(y, mean, var):
    return norm.logpdf(y, loc=mean, scale=np.sqrt(var)).sum(-1)


def np_kl(m1, v1, m2, v2):
    s1, s2 = np.sqrt(v1), np.sqrt(v2)
    return (np.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5).sum(-1)


def np_softplus(x):
    return np.logaddexp(0.0, x)


def np_member(p, mean_in, std_in, x):
    """One member's forward pass in float64: SiLU MLP, then soft-bounded log-variance."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), p)["params"]
    h = (np.asarray(x, np.float64) - mean_in) / std_in
    dense = sorted((k for k in p if k.startswith("Dense")), key=lambda k: int(k.split("_")[1]))
    for k in dense[:-1]:
        h = h @ p[k]["kernel"] + p[k]["bias"]
        h = h / (1.0 + np.exp(-h))
    out = h @ p[dense[-1]]["kernel"] + p[dense[-1]]["bias"]
    mean, logvar = np.split(out, 2, axis=-1)
    logvar = p["max_logvar"] - np_softplus(p["max_logvar"] - logvar)
    logvar = p["min_logvar"] + np_softplus(logvar - p["min_logvar"])
    return mean, logvar


def member_params(params, n):
    return jax.tree.map(lambda a: a[n], params)


# ---------------------------------------------------------------- formulas

def test_combine_one_vs_rest_kl_log_prob_match_numpy():
    rng = np.random.default_rng(0)
    n, b, d = 5, 7, 18
    mean = rng.normal(size=(n, b, d))
    var = np.exp(rng.normal(size=(n, b, d)))
    y = rng.normal(size=(b, d))
    with jax.enable_x64(True):
        mu, v = combine(jnp.asarray(mean), jnp.asarray(var))
        mu_r, v_r = one_vs_rest(jnp.asarray(mean), jnp.asarray(var))
        kl = gaussian_kl(jnp.asarray(mean), jnp.asarray(var), mu_r, v_r)
        lp = gaussian_log_prob(jnp.asarray(y), mu, v)
        nll = gaussian_nll(jnp.asarray(mean), jnp.log(jnp.asarray(var)), jnp.asarray(y))
    ref_mu, ref_v = np_combine(mean, var)
    assert rel_err(mu, ref_mu) < RTOL and rel_err(v, ref_v) < RTOL
    for k in range(n):
        others = np.delete(np.arange(n), k)
        m_k, v_k = np_combine(mean[others], var[others])
        assert rel_err(mu_r[k], m_k) < RTOL and rel_err(v_r[k], v_k) < RTOL
        assert rel_err(kl[k], np_kl(mean[k], var[k], m_k, v_k)) < RTOL
    assert rel_err(lp, np_log_prob(y, ref_mu, ref_v)) < RTOL
    assert rel_err(nll, -np_log_prob(y, mean, var)) < RTOL


def test_log_likelihood_matches_numpy_network():
    cfg = EnsembleConfig(obs_dim=3, act_dim=2, n_members=4, hidden=(16, 16))
    rng = np.random.default_rng(1)
    b = 11
    obs, act = rng.normal(size=(b, 3)), rng.uniform(-1, 1, size=(b, 2))
    reward, next_obs = rng.normal(size=b), obs + 0.1 * rng.normal(size=(b, 3))
    norm_mean, norm_std = rng.normal(size=5), np.exp(rng.normal(size=5))
    state = jax.jit(ensemble_init, static_argnums=1)(jax.random.key(0), cfg)
    with jax.enable_x64(True):
        state = EnsembleState(jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), state.params),
                              Normalizer(jnp.asarray(norm_mean), jnp.asarray(norm_std)), state.holdout_mse,
                              state.calibration)
        ll = jax.jit(lambda *a: log_likelihood(cfg, *a))(
            state, *map(jnp.asarray, (obs, act, reward, next_obs)))
    x = np.concatenate([obs, act], -1)
    outs = [np_member(member_params(state.params, n), norm_mean, norm_std, x) for n in range(4)]
    mean = np.stack([m for m, _ in outs])
    var = np.exp(np.stack([lv for _, lv in outs]))
    y = np.concatenate([next_obs - obs, reward[:, None]], -1)
    assert rel_err(ll, np_log_prob(y, *np_combine(mean, var))) < RTOL


def test_training_loss_matches_numpy():
    cfg = EnsembleConfig(obs_dim=2, act_dim=1, n_members=3, hidden=(8,))
    fit_cfg = FitConfig(logvar_penalty=0.01)
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(3, 6, 3)), rng.normal(size=(3, 6, 3))
    w = np.array([1, 1, 1, 1, 0, 0], np.float64)
    state = jax.jit(ensemble_init, static_argnums=1)(jax.random.key(3), cfg)
    norm_mean, norm_std = rng.normal(size=3), np.exp(rng.normal(size=3))
    with jax.enable_x64(True):
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), state.params)
        loss, nll = jax.jit(lambda *a: ensemble_loss(cfg, fit_cfg, *a))(
            params, Normalizer(jnp.asarray(norm_mean), jnp.asarray(norm_std)),
            *map(jnp.asarray, (x, y, w)))
    ref_nll, ref_loss = [], 0.0
    for n in range(3):
        p = member_params(params, n)
        mean, logvar = np_member(p, norm_mean, norm_std, x[n])
        per_row = -np_log_prob(y[n], mean, np.exp(logvar))
        ref_nll.append((per_row * w).sum() / w.sum())
        q = jax.tree.map(lambda a: np.asarray(a, np.float64), p)["params"]
        ref_loss += ref_nll[-1] + 0.01 * (q["max_logvar"].sum() - q["min_logvar"].sum())
    assert rel_err(nll, ref_nll) < RTOL and rel_err(loss, ref_loss) < RTOL


def test_weight_decay_is_per_layer_l2_under_adam():
    """Two steps of the fit's optimiser against numpy Adam on g + d_l * kernel_l (biases and the
    log-variance bounds undecayed)."""
    decay = (0.3, 0.1, 0.05)
    cfg = EnsembleConfig(obs_dim=2, act_dim=1, n_members=2, hidden=(4, 4), weight_decay=decay)
    fit_cfg = FitConfig(lr=0.01)
    params = jax.tree.map(lambda a: np.asarray(a, np.float64),
                          jax.jit(ensemble_init, static_argnums=1)(jax.random.key(4), cfg).params)
    rng = np.random.default_rng(5)
    grads = [jax.tree.map(lambda a: 0.1 * rng.normal(size=a.shape), params) for _ in range(2)]
    opt = fit_optimizer(cfg, fit_cfg)
    with jax.enable_x64(True):
        p, state = jax.tree.map(jnp.asarray, params), None
        state = opt.init(p)
        for g in grads:
            upd, state = opt.update(jax.tree.map(jnp.asarray, g), state, p)
            p = optax.apply_updates(p, upd)

    def adam(decays, path, w, *gs):  # numpy Adam (b1 0.9, b2 0.999, eps 1e-8), decayed gradients
        name = jax.tree_util.keystr(path)
        d = next((decays[i] for i in range(3) if f"Dense_{i}']['kernel" in name), 0.0)
        m = v = 0.0
        for t, g in enumerate(gs, 1):
            g = g + d * w
            m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g ** 2
            w = w - 0.01 * (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
        return w

    want = jax.tree_util.tree_map_with_path(functools.partial(adam, decay), params, *grads)
    plain = jax.tree_util.tree_map_with_path(functools.partial(adam, (0, 0, 0)), params, *grads)
    for got, w in zip(jax.tree.leaves(p), jax.tree.leaves(want)):
        np.testing.assert_allclose(got, w, rtol=1e-9, atol=1e-12)
    for i in range(3):  # the decay moved every kernel, and nothing else
        k = lambda t: np.asarray(t["params"][f"Dense_{i}"]["kernel"])
        assert np.abs(k(want) - k(plain)).max() > 1e-4
    np.testing.assert_allclose(want["params"]["Dense_0"]["bias"], plain["params"]["Dense_0"]["bias"])


# ---------------------------------------------------------------- D_sub / D from a ring buffer

def _numbered(ts):
    ts = np.asarray(ts, np.float32)
    return Transition(obs=jnp.asarray(ts[:, None]), action=jnp.zeros((len(ts), 1)),
                      reward=jnp.asarray(ts), next_obs=jnp.asarray(ts[:, None] + 1))


def test_d_sub_selects_most_recent_after_wrap_around():
    buf = buffer_add_batch(buffer_init(10, 1, 1), _numbered(range(14)))   # wrapped: 4..13 kept
    for m, expect in [(4, range(10, 14)), (10, range(4, 14)), (1, [13])]:
        data, mask = d_sub(buf, m)
        assert mask.all() and np.array_equal(data.reward, np.asarray(expect, np.float32))
    data, mask = all_valid(buf)
    assert mask.all() and np.array_equal(np.sort(data.reward), np.arange(4, 14))
    dropped = buffer_drop_last(buf, 3)                                      # 4..10 remain
    data, mask = d_sub(dropped, 4)
    assert mask.all() and np.array_equal(data.reward, np.arange(7, 11))
    data, mask = all_valid(dropped)
    assert mask.sum() == 7 and np.array_equal(np.sort(data.reward[mask]), np.arange(4, 11))


def test_d_sub_of_partly_filled_buffer_masks_missing_rows():
    buf = buffer_add_batch(buffer_init(10, 1, 1), _numbered(range(3)))
    data, mask = d_sub(buf, 5)
    assert np.array_equal(mask, [False, False, True, True, True])
    assert np.array_equal(data.reward[mask], [0, 1, 2])


# ---------------------------------------------------------------- training to convergence

CFG = EnsembleConfig(obs_dim=1, act_dim=1, n_members=3, hidden=(32, 32))
FIT_CFG = FitConfig(lr=3e-3, batch_size=32, max_epochs=300, stop_metric="nll")  # "mse": below
ROWS = 1000
SIGMA = np.array([0.1, 0.1])         # noise std of Δs and r
ENTROPY = float(np.sum(0.5 * np.log(2 * np.pi * np.e * SIGMA ** 2)))


def synthetic(rng, n):
    """s' = s + sin(3s) + a/2 + N(0, .1²), r = cos(2a) + N(0, .1²)."""
    s, a = rng.uniform(-1, 1, (n, 1)), rng.uniform(-1, 1, (n, 1))
    ns = s + np.sin(3 * s) + 0.5 * a + SIGMA[0] * rng.normal(size=(n, 1))
    r = np.cos(2 * a[:, 0]) + SIGMA[1] * rng.normal(size=n)
    return Transition(*(jnp.asarray(v, jnp.float32) for v in (s, a, r, ns)))


@pytest.fixture(scope="module")
def fit():
    return jax.jit(make_fit(CFG, FIT_CFG))


@pytest.fixture(scope="module")
def data():
    return synthetic(np.random.default_rng(0), ROWS)


@pytest.fixture(scope="module")
def init():
    return jax.jit(ensemble_init, static_argnums=1)(jax.random.key(0), CFG)


def np_member_on(state, n, d: Transition):
    """Member n's (mean, logvar) on d's rows, and d's targets."""
    x = np.concatenate([d.obs, d.action], -1)
    y = np.concatenate([d.next_obs - d.obs, np.asarray(d.reward)[:, None]], -1)
    mean, logvar = np_member(member_params(state.params, n), np.asarray(state.normalizer.mean),
                             np.asarray(state.normalizer.std), x)
    return mean, logvar, y


def np_nll(state, n, d: Transition):
    mean, logvar, y = np_member_on(state, n, d)
    return -np_log_prob(y, mean, np.exp(logvar))


def np_mse(state, n, d: Transition):
    mean, _, y = np_member_on(state, n, d)
    return ((y - mean) ** 2).mean(-1)


def np_stop_epoch(history, patience, min_improvement, cap):
    """MBPO's rule replayed: stop after `patience` epochs in which no member improved its
    reference holdout NLL (updated only on an improvement) by more than min_improvement."""
    ref, since = history[0].astype(np.float64), 0
    for e in range(1, cap + 1):
        significant = ref - history[e] > min_improvement * np.abs(ref)
        ref = np.where(significant, history[e], ref)
        since = 0 if significant.any() else since + 1
        if since >= patience:
            return e
    return cap


def test_converges_to_noise_entropy_stops_early_and_returns_best(fit, data, init):
    state, info = fit(jax.random.key(1), init, data, jnp.ones(ROWS, bool))
    assert int(info.n_holdout) == 200 and int(info.n_train) == 800
    assert int(info.holdout.sum()) == 200
    # stopped by the patience rule, well before the cap
    epochs = int(info.epochs)
    history = np.asarray(info.history)
    assert np.isfinite(history[:epochs + 1]).all() and np.isnan(history[epochs + 1:]).all()
    assert epochs == np_stop_epoch(history, FIT_CFG.patience, FIT_CFG.min_improvement,
                                   FIT_CFG.max_epochs) < FIT_CFG.max_epochs
    # on fresh data every member's expected NLL is close to the noise entropy (its lower bound)
    fresh = synthetic(np.random.default_rng(99), 20000)
    for n in range(CFG.n_members):
        assert ENTROPY - 0.05 < np_nll(state, n, fresh).mean() < ENTROPY + 0.2
    # the returned parameters are each member's best on the holdout, not the last ones
    hold = jax.tree.map(lambda a: np.asarray(a)[np.asarray(info.holdout)], data)
    ref = [np_nll(state, n, hold).mean() for n in range(CFG.n_members)]
    np.testing.assert_allclose(info.holdout_nll, ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(info.holdout_nll, history[:epochs + 1].min(0))
    assert np.any(info.holdout_nll < history[epochs])
    mse = [np_mse(state, n, hold).mean() for n in range(CFG.n_members)]
    np.testing.assert_allclose(info.holdout_mse, mse, rtol=1e-4)
    np.testing.assert_array_equal(state.holdout_mse, info.holdout_mse)  # what elites rank by
    # the combined Gaussian's calibration: per output, the holdout mean of (y - mu)^2 / var; a
    # converged fit of Gaussian noise is near 1
    outs = [np_member_on(state, n, hold) for n in range(CFG.n_members)]
    mu, var = np_combine(np.stack([o[0] for o in outs]), np.exp(np.stack([o[1] for o in outs])))
    calibration = ((outs[0][2] - mu) ** 2 / (var + 1e-6)).mean(0)
    np.testing.assert_allclose(state.calibration, calibration, rtol=1e-3)
    assert np.all((calibration > 0.7) & (calibration < 1.3)), calibration
    # normaliser refit on the training rows only
    train = ~np.asarray(info.holdout)
    x = np.concatenate([data.obs, data.action], -1)[train].astype(np.float64)
    np.testing.assert_allclose(state.normalizer.mean, x.mean(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(state.normalizer.std, x.std(0), rtol=1e-4)


def test_mse_stop_metric_stops_and_selects_on_the_holdout_mse(data, init):
    """stop_metric="mse" (MBPO's and MBCD's code): the patience rule and the returned parameters
    follow the holdout MSE of the mean, not the NLL."""
    cfg = dataclasses.replace(FIT_CFG, stop_metric="mse")
    state, info = jax.jit(make_fit(CFG, cfg))(jax.random.key(1), init, data, jnp.ones(ROWS, bool))
    epochs, history = int(info.epochs), np.asarray(info.history)
    assert epochs == np_stop_epoch(history, cfg.patience, cfg.min_improvement, cfg.max_epochs) < cfg.max_epochs
    hold = jax.tree.map(lambda a: np.asarray(a)[np.asarray(info.holdout)], data)
    mse = np.array([np_mse(state, n, hold).mean() for n in range(CFG.n_members)])
    nll = np.array([np_nll(state, n, hold).mean() for n in range(CFG.n_members)])
    np.testing.assert_allclose(history[:epochs + 1].min(0), mse, rtol=1e-4)  # the history is MSE
    np.testing.assert_allclose(info.holdout_mse, mse, rtol=1e-4)
    np.testing.assert_allclose(info.holdout_nll, nll, rtol=1e-4, atol=1e-5)
    assert np.all(mse < 1.5 * np.sum(SIGMA ** 2) / 2)  # near the noise floor: mean of 2 variances
    # the history is not the NLL's: NLL is negative here, MSE positive
    assert np.all(history[:epochs + 1] > 0) and np.all(nll < 0)


def test_garbage_past_valid_rows_changes_nothing(fit, data, init):
    mask = np.arange(ROWS) >= 300                                   # D_sub of a part-filled buffer
    clean = jax.tree.map(lambda a: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0),
                         data)
    rng = np.random.default_rng(5)
    garbage = jax.tree.map(lambda a: jnp.where(
        mask.reshape((-1,) + (1,) * (a.ndim - 1)), a,
        jnp.asarray(rng.choice([np.nan, np.inf, 1e30, -7.0], size=a.shape), jnp.float32)), data)
    out_clean = fit(jax.random.key(2), init, clean, jnp.asarray(mask))
    out_garbage = fit(jax.random.key(2), init, garbage, jnp.asarray(mask))
    for a, b in zip(jax.tree.leaves(out_clean), jax.tree.leaves(out_garbage)):
        np.testing.assert_array_equal(a, b)                         # exact (NaN = unused history)
    info = out_clean[1]
    assert int(info.n_holdout) + int(info.n_train) == 700
    assert not np.any(np.asarray(info.holdout) & ~mask)
    assert np.all(np.isfinite(jax.tree.leaves(out_clean[0].params)[0]))


def test_vmap_over_seeds_equals_separate_fits(fit, data, init):
    keys = jax.random.split(jax.random.key(7), 3)
    masks = jnp.asarray(np.stack([np.arange(ROWS) < n for n in (1000, 600, 250)]))
    states, infos = jax.jit(jax.vmap(fit, in_axes=(0, None, None, 0)))(keys, init, data, masks)
    epochs = []
    for i in range(3):
        state, info = fit(keys[i], init, data, masks[i])
        epochs.append(int(info.epochs))
        assert int(infos.epochs[i]) == epochs[-1]
        for a, b in zip(jax.tree.leaves((state, info)), jax.tree.leaves((states, infos))):
            # batched matmuls round differently and Adam amplifies that in near-zero gradients;
            # a wrong update (one Adam step moves a weight by ~lr = 3e-3) is 10x outside this
            np.testing.assert_allclose(b[i], a, rtol=1e-3, atol=3e-4)
    assert len(set(epochs)) > 1                                     # each seed stopped on its own


def test_epoch_layout_does_not_change_training(fit, data, init):
    """One masked static scan per epoch (scan_batches=0) = the default: chunks of 16, then the
    remainder one step at a time."""
    assert FIT_CFG.scan_batches == 16 and -(-800 // FIT_CFG.batch_size) == 25
    mask = jnp.arange(ROWS) < 900
    whole = jax.jit(make_fit(CFG, dataclasses.replace(FIT_CFG, scan_batches=0)))
    a = fit(jax.random.key(4), init, data, mask)
    b = whole(jax.random.key(4), init, data, mask)
    assert int(a[1].epochs) == int(b[1].epochs)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(u, v, rtol=1e-5, atol=1e-6)


def test_max_epoch_rows_bounds_each_epoch_and_still_converges(fit, data, init):
    """An epoch of max_epoch_rows uniform draws of the training rows: 2 minibatches of 32 move
    no weight by more than two Adam steps (~lr each), a whole epoch of 25 does; a cap at or above
    the training rows changes nothing; with a cap of 5 minibatches (a fifth of an epoch, patience
    five times as long) the fit still reaches the noise entropy."""
    capped = lambda rows, **kw: jax.jit(make_fit(CFG, dataclasses.replace(FIT_CFG, max_epoch_rows=rows,
                                                                           **kw)))
    moved = lambda st: max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
                           for a, b in zip(jax.tree.leaves(st.params), jax.tree.leaves(init.params)))
    one_epoch = jnp.ones(ROWS, bool)
    assert moved(capped(64, max_epochs=1)(jax.random.key(6), init, data, one_epoch)[0]) <= 2.05 * FIT_CFG.lr
    assert moved(capped(0, max_epochs=1)(jax.random.key(6), init, data, one_epoch)[0]) > 4 * FIT_CFG.lr
    a = fit(jax.random.key(4), init, data, one_epoch)
    b = capped(800)(jax.random.key(4), init, data, one_epoch)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(u, v)
    state, info = capped(160, patience=5 * FIT_CFG.patience, max_epochs=1500)(jax.random.key(1), init, data,
                                                                              one_epoch)
    fresh = synthetic(np.random.default_rng(99), 20000)
    for n in range(CFG.n_members):
        assert ENTROPY - 0.05 < np_nll(state, n, fresh).mean() < ENTROPY + 0.2


@pytest.mark.parametrize("n_valid", [0, 1, 3, 40])
def test_few_valid_rows(fit, data, init, n_valid):
    mask = jnp.arange(ROWS) < n_valid
    state, info = fit(jax.random.key(3), init, data, mask)
    hold, train = FIT_CFG.split_sizes(n_valid)
    assert (int(info.n_holdout), int(info.n_train)) == (hold, train)
    leaves, init_leaves = jax.tree.leaves(state), jax.tree.leaves(init)
    if n_valid < 2:
        assert int(info.epochs) == 0 and all(np.array_equal(a, b) for a, b in zip(leaves, init_leaves))
    else:
        assert int(info.epochs) >= 1 and hold >= 1 and train >= 1
        assert all(np.all(np.isfinite(a)) for a in leaves)
        assert np.all(np.isfinite(info.holdout_nll))


def test_split_sizes_traced_equals_static():
    cfg = FitConfig(holdout_ratio=0.2, max_holdout=50)
    ns = list(range(0, 40)) + [249, 250, 251, 4096, 100000]
    traced = jax.jit(jax.vmap(cfg.split_sizes))(jnp.asarray(ns, jnp.int32))
    assert [cfg.split_sizes(n) for n in ns] == list(zip(*(np.asarray(t).tolist() for t in traced)))


@pytest.mark.parametrize("field,value", [("batch_size", 0), ("holdout_ratio", 1.0), ("lr", -1.0),
                                         ("patience", 1.5), ("bootstrap", "yes"),
                                         ("max_epochs", 0), ("scan_batches", -1)])
def test_fit_config_rejects_bad_values(field, value):
    with pytest.raises(ConfigError) as err:
        make_fit(CFG, FitConfig(**{field: value}))
    assert err.value.field == f"fit.{field}"
