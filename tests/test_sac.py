"""SAC on a discounted linear-quadratic regulator with a closed-form optimum."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmbcd_jax.agents.networks import tanh_gaussian_sample
from gmbcd_jax.agents.sac import SACConfig, sac_init, sac_train, select_action, temperature_loss
from gmbcd_jax.buffers import (Transition, buffer_add_batch, buffer_init, buffer_sample,
                               buffer_sample_mixed)
from gmbcd_jax.validation import ConfigError

# x' = clip(x + DT a, -X_MAX, X_MAX), r = -(x^2 + a^2), a in [-1, 1]. From |x| <= 1 the optimal
# unconstrained LQR action -K x stays inside [-1, 1] and x shrinks, so LQR is the optimum there.
GAMMA, DT, X_MAX = 0.9, 0.5, 2.0
CFG = SACConfig(hidden=(64, 64), gamma=GAMMA)
N_UPDATES = 3000
MARGIN = 0.02  # learned discounted return within 2% of the optimum's


def _riccati():
    p = 1.0
    for _ in range(2000):
        p = 1.0 + GAMMA * p - (GAMMA * p * DT) ** 2 / (1.0 + GAMMA * DT ** 2 * p)
    return p, GAMMA * p * DT / (1.0 + GAMMA * DT ** 2 * p)


def lqr_step(x, a):
    return jnp.clip(x + DT * a, -X_MAX, X_MAX), -(x ** 2 + a ** 2)[..., 0]


def lqr_batch(key, n=CFG.batch_size):
    """Off-policy data: uniform states and actions, the true next state and reward."""
    kx, ka = jax.random.split(key)
    x = jax.random.uniform(kx, (n, 1), minval=-X_MAX, maxval=X_MAX)
    a = jax.random.uniform(ka, (n, 1), minval=-1.0, maxval=1.0)
    next_x, r = lqr_step(x, a)
    return Transition(obs=x, action=a, reward=r, next_obs=next_x)


def discounted_return(policy, x0, steps=80):
    def body(carry, _):
        x, discount, ret = carry
        next_x, r = lqr_step(x, policy(x))
        return (next_x, discount * GAMMA, ret + discount * r), None
    init = (x0, jnp.ones(x0.shape[0]), jnp.zeros(x0.shape[0]))
    return jax.lax.scan(body, init, None, steps)[0][2].mean()


train = jax.jit(sac_train, static_argnums=(0, 4))
init = jax.jit(sac_init, static_argnums=(1, 2, 3))


def test_sac_learns_the_lqr_optimum():
    p, k = _riccati()
    x0 = jnp.linspace(-1.0, 1.0, 21)[:, None]
    optimum = -p * float(np.mean(np.asarray(x0) ** 2))  # V*(x) = -P x^2
    np.testing.assert_allclose(discounted_return(lambda x: -k * x, x0), optimum, rtol=1e-4)
    state = init(jax.random.key(0), CFG, 1, 1)
    state, metrics = train(CFG, state, jax.random.key(1), N_UPDATES, lqr_batch)
    learned = discounted_return(
        lambda x: select_action(CFG, state.policy_params, x, None, deterministic=True), x0)
    do_nothing = discounted_return(jnp.zeros_like, x0)  # the greedy action a = 0
    assert int(state.n_updates) == N_UPDATES
    assert float(learned) >= optimum * (1 + MARGIN), (float(learned), optimum)
    assert float(do_nothing) < 3 * optimum
    # the entropy was above its target -|A| = -1 and beta decreased
    assert float(metrics["entropy"]) > -1.0
    assert float(jnp.exp(state.log_alpha)) < float(metrics["alpha"]) < 1.0


@pytest.mark.parametrize("squash_eps", [0.0, 1e-6, 0.1])
def test_tanh_log_prob_matches_change_of_variables(squash_eps):
    """log pi(a) = log N(atanh a) - sum log(1 - a^2 + squash_eps) (exact for 0; SB3's is 1e-6)."""
    mean, log_std = jnp.array([[0.3, -1.2]]), jnp.array([[-0.5, 0.4]])
    a, log_prob = tanh_gaussian_sample(mean, log_std, jax.random.key(0), squash_eps)
    a64 = np.asarray(a, np.float64)
    pre = np.arctanh(a64)
    std = np.exp(np.asarray(log_std, np.float64))
    log_normal = -0.5 * ((pre - np.asarray(mean)) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi))
    want = np.sum(log_normal - np.log(1 - a64 ** 2 + squash_eps), axis=-1)
    np.testing.assert_allclose(log_prob, want, rtol=1e-4)


def test_saturated_actions_cost_at_most_the_squash_eps_bound():
    """Where tanh saturates (pre-tanh 30, float32 tanh = 1), the exact log-det term is
    -log(1 - tanh(30)^2) = 2 (30 - log 2) per dimension; with squash_eps it is -log(squash_eps)."""
    mean, log_std = jnp.full((1, 3), 30.0), jnp.full((1, 3), -20.0)
    a, exact = tanh_gaussian_sample(mean, log_std, jax.random.key(0))
    _, capped = tanh_gaussian_sample(mean, log_std, jax.random.key(0), 1e-6)
    assert np.all(np.asarray(a) == 1.0)  # saturated
    want = 3 * (2 * (30.0 - np.log(2.0)) + np.log(1e-6))  # same Gaussian part cancels
    assert float(exact[0] - capped[0]) == pytest.approx(want, rel=1e-4)


@pytest.mark.parametrize("init", ["lecun_normal", "glorot_uniform", "torch"])
def test_network_init_matches_its_distribution(init):
    """lecun_normal: weights N(0, 1/fan_in), zero biases; glorot_uniform: weights
    U(-sqrt(6/(fan_in + fan_out)), +...), zero biases; torch (nn.Linear's default): weights and
    biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)). KS tests per layer."""
    from scipy import stats
    state = sac_init(jax.random.key(3), dataclasses.replace(CFG, init=init), 17, 6)
    layers = list(state.policy_params) + [jax.tree.map(lambda x: x[0], l) for l in state.q_params]
    for layer in layers:
        w, b = np.asarray(layer["w"], np.float64).ravel(), np.asarray(layer["b"], np.float64)
        fan_in, fan_out = layer["w"].shape
        bound = 1.0 / np.sqrt(fan_in)
        if init == "glorot_uniform":
            g = np.sqrt(6.0 / (fan_in + fan_out))
            assert np.abs(w).max() <= g and not b.any()
            assert stats.kstest(w, stats.uniform(-g, 2 * g).cdf).pvalue > 1e-3
        elif init == "torch":
            for x in (w, b):
                assert np.abs(x).max() <= bound
                assert stats.kstest(x, stats.uniform(-bound, 2 * bound).cdf).pvalue > 1e-3
        else:
            assert stats.kstest(w, stats.norm(0, bound).cdf).pvalue > 1e-3 and not b.any()


def _buffer(seed, count):
    buf = buffer_init(64, 3, 2)
    rng = np.random.default_rng(seed)
    items = Transition(obs=rng.normal(size=(count, 3)).astype(np.float32),
                       action=rng.uniform(-1, 1, size=(count, 2)).astype(np.float32),
                       reward=rng.normal(size=count).astype(np.float32),
                       next_obs=rng.normal(size=(count, 3)).astype(np.float32))
    return buffer_add_batch(buf, items)


def test_mixed_batches_take_real_rows_at_the_real_share():
    """buffer_sample_mixed (the trainer's SAC batches): each row whole from one buffer, real with
    probability real_share (binomial bounds at 5 sigma), only valid rows."""
    def tagged(sign, count):  # obs[:, 0] and reward = sign * (row + 1)
        row = np.arange(count, dtype=np.float32) + 1
        return buffer_add_batch(buffer_init(64, 3, 2), Transition(
            obs=np.stack([sign * row] * 3, 1), action=np.zeros((count, 2), np.float32),
            reward=sign * row, next_obs=np.zeros((count, 3), np.float32)))
    real, sim, n = tagged(1.0, 40), tagged(-1.0, 64), 4096
    sample = jax.jit(buffer_sample_mixed, static_argnums=3)
    for share in (0.0, 0.25, 1.0):
        b = jax.tree.map(np.asarray, sample(real, sim, jax.random.key(2), n, jnp.float32(share)))
        np.testing.assert_array_equal(b.obs[:, 0], b.reward)
        is_real = b.reward > 0
        assert np.all(b.reward[is_real] <= 40) and np.all(b.reward[~is_real] >= -64)
        assert abs(is_real.mean() - share) <= 5 * np.sqrt(share * (1 - share) / n)


# 2-D tanh-Gaussian entropy is <= 2 log 2 < 2: the target is out of reach, beta must rise.
SMALL = SACConfig(hidden=(16, 16), batch_size=32, target_entropy=2.0)


def _train_on(state, key, n, buf):
    return sac_train(SMALL, state, key, n, lambda k: buffer_sample(buf, k, SMALL.batch_size))


train_small = jax.jit(_train_on)


def test_vmapped_seeds_equal_separate_runs():
    seeds, counts, n = (0, 1), (40, 64), (3, 7)  # different datasets and update counts per seed
    states = [init(jax.random.key(s), SMALL, 3, 2) for s in seeds]
    bufs = [_buffer(s, c) for s, c in zip(seeds, counts)]
    keys = [jax.random.key(10 + s) for s in seeds]
    stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    batched = jax.jit(jax.vmap(_train_on))(stack(states), stack(keys), jnp.array(n), stack(bufs))
    for i in range(len(seeds)):
        want = train_small(states[i], keys[i], n[i], bufs[i])
        for got, ref in zip(jax.tree.leaves(batched), jax.tree.leaves(want)):
            np.testing.assert_allclose(got[i], ref, rtol=1e-5, atol=1e-6)
    assert list(np.asarray(batched[0].n_updates)) == list(n)


def test_update_count_is_traced():
    state, buf = init(jax.random.key(0), SMALL, 3, 2), _buffer(0, 40)
    sizes = []
    for n in (0, 2, 5):
        out, metrics = train_small(state, jax.random.key(1), n, buf)
        assert int(out.n_updates) == n
        sizes.append(train_small._cache_size())
    assert sizes[0] == sizes[-1]  # no recompilation for another n
    assert set(metrics) == {"q_loss", "policy_loss", "alpha", "entropy"}
    assert float(metrics["q_loss"]) > 0


def test_chunks_of_updates_are_the_updates_one_by_one():
    """updates_per_chunk draws a chunk's batches at once and scans them: the same n updates."""
    state, buf = init(jax.random.key(0), SMALL, 3, 2), _buffer(0, 40)
    sample = lambda k: buffer_sample(buf, k, SMALL.batch_size)  # noqa: E731
    for n in (3, 10):  # fewer than a chunk; two chunks and a remainder of two
        chunked = train(dataclasses.replace(SMALL, updates_per_chunk=4), state, jax.random.key(1), n, sample)
        single = train(dataclasses.replace(SMALL, updates_per_chunk=1), state, jax.random.key(1), n, sample)
        assert int(chunked[0].n_updates) == n
        for got, want in zip(jax.tree.leaves(chunked), jax.tree.leaves(single)):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_temperature_rises_when_entropy_is_below_target():
    """(The LQR test covers the other direction: entropy above -|A| lowers beta.)"""
    state, metrics = train_small(init(jax.random.key(0), SMALL, 3, 2), jax.random.key(1), 200,
                                 _buffer(0, 40))
    assert float(metrics["entropy"]) < 2.0 * np.log(2.0)
    assert SMALL.init_alpha < float(metrics["alpha"]) < float(jnp.exp(state.log_alpha))


@pytest.mark.parametrize("alpha_loss", ["alpha", "log_alpha"])
def test_temperature_loss_gradient(alpha_loss):
    """d/d log alpha: alpha (H - target) (eq. 18 in alpha) or H - target (in log alpha)."""
    cfg = SACConfig(alpha_loss=alpha_loss)
    log_alpha, entropy, target = jnp.log(0.2), jnp.float32(-4.0), -6.0
    grad = float(jax.grad(temperature_loss, argnums=1)(cfg, log_alpha, entropy, target))
    assert grad == pytest.approx((0.2 if alpha_loss == "alpha" else 1.0) * 2.0, rel=1e-5)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="sac.gamma"):
        SACConfig(gamma=1.0).validate()
    with pytest.raises(ConfigError, match="sac.hidden"):
        SACConfig(hidden=()).validate()
    with pytest.raises(ConfigError, match="sac.alpha_loss"):
        SACConfig(alpha_loss="alfa").validate()
    with pytest.raises(ConfigError, match="agent.tau"):
        SACConfig(tau=0.0).validate("agent.")
    SACConfig().validate()
    assert SACConfig().entropy_target(6) == -6.0
