"""CUSUM detection and the context library, against closed-form statistics and numpy float64."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gmbcd_jax.buffers import Transition, buffer_add_batch
from gmbcd_jax.detection import (CusumConfig, block_gaps, context_log_likelihoods, cusum_statistics,
                                 cusum_update, detect_step, evidence, hypothesis_log_likelihoods,
                                 library_init, live_slot, new_hypothesis_blocks, record_transition,
                                 set_live_fields, set_live_slot, slot_init, switch_context)
from gmbcd_jax.models.ensemble import (EnsembleConfig, EnsembleState, Normalizer, ensemble_init,
                                       gaussian_log_prob)
from gmbcd_jax.validation import ConfigError

TINY = EnsembleConfig(obs_dim=3, act_dim=2, n_members=3, hidden=(8, 8))
D = TINY.out_dim
CAP = 64
PREFILL = 30
BASE = CusumConfig(h=20.0, min_steps=10, n_drop=5, k_max=3, dataset_capacity=CAP)


# ---------------------------------------------------------------- helpers

def tree_equal(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    return ta == tb and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def slot_of(lib, k):
    return jax.tree.map(lambda x: x[k], lib.slots)


ENSEMBLE_SHAPES = jax.eval_shape(lambda: ensemble_init(jax.random.key(0), TINY))


def random_ensemble(seed, scale=0.5):
    """An ensemble with random weights and normaliser (numpy RNG: nothing to compile)."""
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: jnp.asarray(scale * rng.standard_normal(x.shape), x.dtype),
                          ENSEMBLE_SHAPES.params)
    p = params["params"]
    p["max_logvar"] = jnp.full_like(p["max_logvar"], 0.5)
    p["min_logvar"] = jnp.full_like(p["min_logvar"], -10.0)
    return EnsembleState(params=params, normalizer=Normalizer(
        jnp.asarray(rng.standard_normal(TINY.in_dim), jnp.float32),
        jnp.asarray(rng.uniform(0.5, 2.0, TINY.in_dim), jnp.float32)), holdout_mse=jnp.zeros(TINY.n_members),
        calibration=jnp.ones(TINY.out_dim))


def constant_ensemble(seed, mean, spread=0.0):
    """An ensemble whose member n outputs N(mean + spread * (n - 1), var) for every input."""
    m = random_ensemble(seed)
    p = m.params["params"]
    last = f"Dense_{len(TINY.hidden)}"
    offsets = spread * (np.arange(TINY.n_members) - (TINY.n_members - 1) / 2)
    bias = np.concatenate([mean + offsets[:, None] * np.ones((1, D)),
                           np.zeros((TINY.n_members, D))], axis=-1)
    return m.replace(params={"params": {**p, last: {"kernel": jnp.zeros_like(p[last]["kernel"]),
                                                    "bias": jnp.asarray(bias, jnp.float32)}}})


def np_member(p, x, n):
    """Member n of a float64 copy of the ensemble parameters p on normalised input x."""
    softplus = lambda v: np.logaddexp(0.0, v)
    h = x
    for i in range(len(TINY.hidden)):
        h = h @ p[f"Dense_{i}"]["kernel"][n] + p[f"Dense_{i}"]["bias"][n]
        h = h / (1.0 + np.exp(-h))
    out = h @ p[f"Dense_{len(TINY.hidden)}"]["kernel"][n] + p[f"Dense_{len(TINY.hidden)}"]["bias"][n]
    mean, lv = out[:D], out[D:]
    hi, lo = p["max_logvar"][n], p["min_logvar"][n]
    lv = hi - softplus(hi - lv)
    return mean, np.exp(lo + softplus(lv - lo))


def np_combined(model, obs, act):
    """Combined Gaussian (eqs. 2-4) and member means, in float64."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), model.params["params"])
    norm = jax.tree.map(lambda x: np.asarray(x, np.float64), model.normalizer)
    x = (np.concatenate([obs, act]) - norm.mean) / norm.std
    means, vars_ = map(np.stack, zip(*[np_member(p, x, n) for n in range(TINY.n_members)]))
    return means.mean(0), vars_.mean(0) + means.var(0), means


def stream_from(model, seed, n):
    """n transitions whose Y = (s' - s, r) is drawn from a constant model's combined Gaussian."""
    rng = np.random.default_rng(seed)
    mu, var, _ = np_combined(model, np.zeros(TINY.obs_dim), np.zeros(TINY.act_dim))
    y = mu + np.sqrt(var) * rng.standard_normal((n, D))
    obs = rng.standard_normal((n, TINY.obs_dim))
    act = rng.uniform(-1, 1, (n, TINY.act_dim))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Transition(obs=f32(obs), action=f32(act), reward=f32(y[:, -1]), next_obs=f32(obs + y[:, :-1]))


def first(tr):
    return jax.tree.map(lambda x: x[0], tr)


@functools.lru_cache(maxsize=None)
def models():
    return dict(A=constant_ensemble(0, 0.0), B=constant_ensemble(1, 6.0),
                rollout=random_ensemble(2), fresh=random_ensemble(3),
                agent={"pi": jnp.arange(5.0), "q": jnp.ones((2, 2))})


@functools.partial(jax.jit, static_argnums=0)
def _library(k_max, slot, prefill):
    return library_init(slot.replace(data=buffer_add_batch(slot.data, prefill)), k_max)


def make_library(k_max=3, cusum_model=None, steps=100):
    """Context 0 live with PREFILL transitions of A in its dataset and `steps` samples seen."""
    m = models()
    slot = slot_init(m["rollout"], m["A"] if cusum_model is None else cusum_model, m["agent"], CAP,
                     TINY.obs_dim, TINY.act_dim)
    return _library(k_max, slot.replace(steps=jnp.int32(steps)), stream_from(m["A"], 1, PREFILL))


@jax.jit
def run_stream(lib, stream, fresh, t0, params):
    """detect_step then record_transition for every transition, as the trainer does."""
    def body(lib, xs):
        tr, t = xs
        lib, ev = detect_step(TINY, lib, tr, fresh, t, params)
        return record_transition(lib, tr), ev

    return jax.lax.scan(body, lib, (stream, t0 + jnp.arange(stream.reward.shape[0])))


step = jax.jit(lambda lib, tr, fresh, t, params: detect_step(TINY, lib, tr, fresh, t, params))
switch = jax.jit(switch_context)


# ---------------------------------------------------------------- config

def test_config_validation():
    CusumConfig().validate()
    for field, value in [("h", 0.0), ("delta", -1.0), ("new_mode", "sigma"), ("min_steps", 1.5),
                         ("disagreement_gate", 0.0), ("density_floor", -1e-8), ("n_drop", -1),
                         ("full_library", "lru"), ("k_max", 1), ("new_shift", "reward"),
                         ("calibration", "on"), ("new_cost", -1.0), ("recall_cost", -2.0), ("llr_clip", -0.5),
                         ("clip_scope", "new"), ("shared_block", -0.1), ("new_tau", 0.5), ("oracle", 1)]:
        with pytest.raises(ConfigError) as err:
            CusumConfig(**{field: value}).validate("cusum.")
        assert err.value.field == f"cusum.{field}"


# ---------------------------------------------------------------- likelihoods vs numpy float64

def _np_logn(y, mu, var):
    return -0.5 * np.sum((y - mu) ** 2 / var + np.log(var) + np.log(2 * np.pi))


def _np_floored(log_p, floor=1e-8):
    """The public code's log(p + 1e-8)."""
    return np.log(np.exp(log_p) + floor)


def _np_new(y, mu, var, delta=2.0, new_mode="std", new_shift="joint", resid_mean=None):
    """log p_new: per hypothesis, the Gaussian centred delta * scale from Y (new_mode "mean": the live
    one's mean moved by resid_mean std) on the outputs it shifts (joint: all; per_block: s' - s, r, both) and
    the live one on the others; mixed uniformly."""
    per_dim = lambda d: -0.5 * (d ** 2 / var + np.log(var) + np.log(2 * np.pi))
    if new_mode == "mean":
        shifted = per_dim(y - mu - resid_mean * np.sqrt(var))
    else:
        shifted = per_dim(delta * (np.sqrt(var) if new_mode == "std" else var))
    live = per_dim(y - mu)
    reward, every = np.arange(len(y)) == len(y) - 1, np.ones(len(y), bool)
    masks = [every] if new_shift == "joint" else [~reward, reward, every]
    return np.logaddexp.reduce([np.where(mask, shifted, live).sum() for mask in masks]) - np.log(len(masks))


@pytest.mark.parametrize("new_mode,new_shift,calibration,shared", [
    ("std", "joint", "off", False), ("var", "joint", "off", False), ("std", "per_block", "off", False),
    ("var", "per_block", "off", False), ("std", "per_block", "inflate", False),
    ("var", "joint", "full", False), ("std", "per_block", "inflate", True), ("mean", "joint", "off", False),
    ("mean", "per_block", "full", False)])
def test_context_log_likelihoods_match_numpy(new_mode, new_shift, calibration, shared):
    """The public MBCD code's statistic: combined Gaussian with 1e-6 added to its variance, the
    "new" Gaussian centred delta * scale from Y (on every output, or per block mixed with the live
    model's), both as log(p + 1e-8); the gate's disagreement is the norm of the member means'
    standard deviations. With calibration, each context's variance is first scaled by its
    ensemble's holdout calibration (only where above 1 for "inflate"). With shared_block, a known
    context's block whose mean (mu_k - mu_z)^2 / (var_k + var_z) is below it takes the live
    context's log-density (the threshold: the median gap, so that both cases arise). new_mode "mean"
    moves the live Gaussian's mean by m of its stds; the residuals returned are (y - mu_z) / std_z."""
    k_max, z, delta = 3, 1, 2.0
    rng = np.random.default_rng(3)
    calib = rng.uniform(0.3, 4.0, (k_max, D))
    ens = [random_ensemble(10 + k).replace(calibration=jnp.asarray(calib[k], jnp.float32)) for k in range(k_max)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *ens)
    tr = stream_from(constant_ensemble(0, 0.3), 4, 6)
    scale = {"off": np.ones_like(calib), "inflate": np.maximum(calib, 1.0), "full": calib}[calibration]
    ref_known, ref_new, ref_dis, gaps = np.zeros((6, k_max)), np.zeros(6), np.zeros(6), []
    m, ref_u = rng.normal(0.0, 1.0, D), np.zeros((6, D))
    for i in range(6):
        obs, act, rew, nxt = (np.asarray(v[i], np.float64) for v in
                              (tr.obs, tr.action, tr.reward, tr.next_obs))
        y = np.concatenate([nxt - obs, [rew]])
        gauss = [np_combined(ens[k], obs, act) for k in range(k_max)]
        mus = [g[0] for g in gauss]
        vars_ = [(g[1] + 1e-6) * scale[k] for k, g in enumerate(gauss)]
        blocks = [np.arange(D) < D - 1, np.arange(D) == D - 1]
        ll = np.array([[_np_logn(y[b], mus[k][b], vars_[k][b]) for b in blocks] for k in range(k_max)])
        gap = np.array([[np.mean((mus[k][b] - mus[z][b]) ** 2 / (vars_[k][b] + vars_[z][b])) for b in blocks]
                        for k in range(k_max)])
        gaps.append((gap, ll))  # the known ones follow once the threshold is known
        ref_new[i] = _np_floored(_np_new(y, mus[z], vars_[z], delta, new_mode, new_shift, m))
        ref_u[i] = (y - mus[z]) / np.sqrt(vars_[z])
        ref_dis[i] = np.linalg.norm(gauss[z][2].std(0))
    others = np.array([g[np.arange(k_max) != z] for g, _ in gaps])
    threshold = float(np.median(others)) if shared else 0.0
    for i, (gap, ll) in enumerate(gaps):
        ref_known[i] = _np_floored(np.where(gap < threshold, ll[z], ll).sum(-1))
    if shared:  # the situation under test: some blocks of other slots shared, some not
        assert 0 < (others < threshold).sum() < others.size
    params = CusumConfig(delta=delta, new_mode=new_mode, new_shift=new_shift, calibration=calibration,
                         shared_block=threshold).params()
    lk, ln, dis, u = jax.jit(jax.vmap(
        lambda o, a, r, n: context_log_likelihoods(TINY, stacked, o, a, r, n, z, params,
                                                   jnp.asarray(m, jnp.float32))))(
        tr.obs, tr.action, tr.reward, tr.next_obs)
    np.testing.assert_allclose(lk, ref_known, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ln, ref_new, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(dis, ref_dis, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(u, ref_u, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- cusum_update on controlled streams

def test_cusum_update_by_hand():
    params = CusumConfig(h=3.0).params()
    active = jnp.array([True, True, False])
    W0 = jnp.array([0.0, 1.0, 0.0, 0.5])
    lk, ln = jnp.array([-1.0, -0.5, 9.0]), jnp.float32(-3.0)
    W, sw, tgt = cusum_update(W0, lk, ln, active, 0, True, params)
    np.testing.assert_allclose(W, [0.0, 1.5, 0.0, 0.0])  # slot 2 inactive, new clamps at 0
    assert not sw and tgt == 0
    W2, sw, tgt = cusum_update(W0, lk, ln, active, 0, False, params)
    np.testing.assert_array_equal(W2, W0)  # gate closed
    W3, sw, tgt = cusum_update(W, jnp.array([-1.0, 1.0, 0.0]), ln, active, 0, True, params)
    assert sw and tgt == 1  # 1.5 + 2 > 3
    np.testing.assert_array_equal(W3, 0.0)
    W4, sw, tgt = cusum_update(W0, lk, jnp.float32(4.0), active, 0, True, params)
    assert sw and tgt == 3  # 0.5 + 5 > 3: "new"
    # "new" pays new_cost per step, every known context recall_cost; every ratio is clipped to +-llr_clip
    W5, sw, _ = cusum_update(W0, lk, jnp.float32(4.0), active, 0, True, params.replace(new_cost=jnp.float32(3.0)))
    np.testing.assert_allclose(W5, [0.0, 1.5, 0.0, 2.5])  # 0.5 + 5 - 3
    assert not sw
    W7, sw, _ = cusum_update(W0, lk, ln, active, 0, True, params.replace(recall_cost=jnp.float32(0.25)))
    np.testing.assert_allclose(W7, [0.0, 1.25, 0.0, 0.0])  # 1 + 0.5 - 0.25; "new" pays none
    W6, sw, _ = cusum_update(W0, jnp.array([-1.0, -3.0, 9.0]), jnp.float32(4.0), active, 0, True,
                             params.replace(llr_clip=jnp.float32(1.5)))
    np.testing.assert_allclose(W6, [0.0, 0.0, 0.0, 2.0])  # max(0, 1 - 1.5), 0.5 + min(5, 1.5)
    assert not sw
    # the clip keeps the order: ratios 5 (slot 1) and 6 ("new") both move down by 6 - 1.5, where a
    # plain clip would give both 1.5 (and slot 1, 1 + 1.5, the lead); slot 2's 10 is inactive
    W8, sw, _ = cusum_update(W0, jnp.array([-1.0, 4.0, 9.0]), jnp.float32(5.0), active, 0, True,
                             params.replace(llr_clip=jnp.float32(1.5)))
    np.testing.assert_allclose(W8, [0.0, 1.5, 0.0, 2.0])  # 1 + (5 - 4.5), 0.5 + (6 - 4.5)
    assert not sw
    # clip_scope "recalls": the shift is the best known ratio's excess alone and "new" has no upper
    # bound; slot 1's 5 and "new"'s 7 both move down by 5 - 1.5, where "all" moves them by 7 - 1.5
    recalls = params.replace(llr_clip=jnp.float32(1.5), clip_recalls=jnp.bool_(True))
    lk9, ln9 = jnp.array([-1.0, 4.0, 9.0]), jnp.float32(6.0)
    np.testing.assert_allclose(cusum_statistics(W0, lk9, ln9, active, 0, True, recalls),
                               [0.0, 2.5, 0.0, 4.0])  # 1 + (5 - 3.5), 0.5 + (7 - 3.5)
    W9, sw, tgt = cusum_update(W0, lk9, ln9, active, 0, True, recalls)
    assert sw and tgt == 3  # "new": 4 > 3
    W9a, sw, _ = cusum_update(W0, lk9, ln9, active, 0, True, params.replace(llr_clip=jnp.float32(1.5)))
    np.testing.assert_allclose(W9a, [0.0, 0.5, 0.0, 2.0])  # 1 + (5 - 5.5), 0.5 + (7 - 5.5)
    assert not sw
    # no known context leads: no shift; slot 1's -2 is clipped to -1.5, "new" keeps its 5
    W10 = cusum_statistics(W0, jnp.array([-1.0, -3.0, 9.0]), jnp.float32(4.0), active, 0, True, recalls)
    np.testing.assert_allclose(W10, [0.0, 0.0, 0.0, 5.5])


def _alarms(new, ys, means, hs, params):
    """A CUSUM with live context 0 fed by exact unit-variance Gaussian log-likelihoods of ys [n, d],
    one per threshold in hs: alarms on known contexts, on "new", and the step of the first alarm."""
    k = means.shape[0]
    active = jnp.ones(k, bool)

    def body(carry, y):
        W, n_known, n_new, first, t = carry
        lk = gaussian_log_prob(y, means, 1.0)
        unit = evidence(y, means[0], jnp.ones_like(y))
        ln = new_hypothesis_blocks(unit, params.delta, params.new_mode).sum() if new else -jnp.inf
        W, sw, tgt = jax.vmap(lambda W, h: cusum_update(W, lk, ln, active, 0, True,
                                                        params.replace(h=h)))(W, hs)
        first = jnp.where((first == 0) & sw, t + 1, first)
        return (W, n_known + (sw & (tgt < k)), n_new + (sw & (tgt == k)), first, t + 1), None

    zeros = jnp.zeros(hs.shape[0], jnp.int32)
    init = (jnp.zeros((hs.shape[0], k + 1)), zeros, zeros, zeros, jnp.int32(0))
    return jax.lax.scan(body, init, ys)[0][1:4]


synthetic_alarms = {new: jax.jit(jax.vmap(functools.partial(_alarms, new), in_axes=(0, None, None, None)))
                    for new in (True, False)}  # vmapped over seeds (leading axis of ys)


def test_stationary_stream_no_switch_and_false_alarms_fall_with_h():
    d, n, seeds = 18, 20000, 8
    means = jnp.stack([jnp.zeros(d), 0.5 * jnp.ones(d), jnp.ones(d)])  # live z = 0
    hs = jnp.array([2.0, 5.0, 10.0, 100.0])  # traced: one compilation for every threshold
    ys = jnp.asarray(np.random.default_rng(7).standard_normal((seeds, n, d)), jnp.float32)
    n_known, n_new, _ = synthetic_alarms[True](ys, means, hs, CusumConfig().params())
    alarms = np.asarray(n_known + n_new).sum(0)
    assert alarms[3] == 0  # h = 100: no switch in 20000 steps, on any seed
    assert alarms[0] > alarms[1] > alarms[2]
    # Lorden: a CUSUM of exact likelihood ratios has ARL >= e^h, so per alternative the false-alarm
    # rate is at most e^-h (resets caused by other alternatives only lower it).
    bound = seeds * n * (means.shape[0] - 1) * np.exp(-np.asarray(hs))
    assert np.all(np.asarray(n_known).sum(0) <= bound)


def test_detection_delay_matches_lai():
    """Mean delay after a shift of KL per step: h / KL (thesis eq. 13) within 4% over 256 seeds.

    The small excess over h / KL is the overshoot of W past h (about 1% here, Siegmund's correction).
    """
    d, seeds, h, n = 2, 256, 100.0, 700
    params = CusumConfig(h=h).params()
    noise = np.random.default_rng(11).standard_normal((seeds, n, d))
    for kl in (0.5, 1.0, 2.0):
        shift = np.full(d, np.sqrt(kl))  # KL(N(m, I) || N(0, I)) = |m|^2 / 2 = kl
        means = jnp.asarray(np.stack([np.zeros(d), shift]), jnp.float32)
        n_known, _, first = synthetic_alarms[False](jnp.asarray(shift + noise, jnp.float32), means,
                                                    jnp.array([h]), params)
        assert np.all(np.asarray(first) > 0) and np.all(np.asarray(n_known) > 0)
        ratio = np.asarray(first, np.float64).mean() / (h / kl)
        assert abs(ratio - 1.0) < 0.04, (kl, ratio)


def _shifted_stream(model, b, n, seed=0):
    """n transitions whose Y is the constant model's mean moved by b of its stds (variance + 1e-6) in
    the first output and exact in the others: every standardized residual is (b, 0, ..., 0)."""
    rng = np.random.default_rng(seed)
    mu, var, _ = np_combined(model, np.zeros(TINY.obs_dim), np.zeros(TINY.act_dim))
    y = np.tile(mu + b * np.sqrt(var + 1e-6) * (np.arange(D) == 0), (n, 1))
    obs = rng.standard_normal((n, TINY.obs_dim))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Transition(obs=f32(obs), action=f32(rng.uniform(-1, 1, (n, TINY.act_dim))),
                      reward=f32(y[:, -1]), next_obs=f32(obs + y[:, :-1]))


def test_the_mean_shift_new_hypothesis_detects_a_small_persistent_shift_at_the_closed_form_step():
    """Residuals of b = 1 std in one output, from a library whose live context has 5 samples (gate
    opens at the 7th step, min_steps 10): after j open steps the running mean is b q_j,
    q_j = 1 - (1 - 1/tau)^j, so each step adds b^2 q_j - b^2 q_j^2 / 2 (numpy float64) and "new" is
    opened where that sum first exceeds h; the running mean is reset by the switch and does not
    move while the gate is closed. The larger-variance "new" (std, delta 2) loses (b^2 - D delta^2) / 2
    a step there and never switches."""
    b, tau, n = 1.0, 10.0, 120
    params = BASE.params().replace(density_floor=jnp.float32(0.0), new_tau=jnp.float32(tau))
    m = models()
    stream = _shifted_stream(m["A"], b, n)
    q = 1 - (1 - 1 / tau) ** np.arange(n, dtype=np.float64)
    open_from = 6  # steps 5 + i > min_steps 10
    W = np.cumsum(b * b * q - b * b * q * q / 2)
    expected = open_from + int(np.argmax(W > float(BASE.h)))
    assert expected < n - 5
    lib = make_library(steps=5)
    lib_mean, ev = run_stream(lib, stream, m["fresh"], 100, params.replace(new_mode="mean"))
    sw = np.flatnonzero(np.asarray(ev.switched))
    assert sw.tolist() == [expected] and ev.was_new[expected]
    assert not np.asarray(ev.gate_open)[expected + 1:].any()  # the new context's gate stays closed
    np.testing.assert_array_equal(lib_mean.resid_mean, 0.0)  # so the reset mean stays 0
    before, _ = run_stream(lib, jax.tree.map(lambda x: x[:expected], stream), m["fresh"], 100,
                           params.replace(new_mode="mean"))
    j = expected - open_from  # open steps before the switching one
    np.testing.assert_allclose(before.resid_mean, b * q[j] * (np.arange(D) == 0), atol=1e-5)
    np.testing.assert_allclose(before.W[-1], W[j - 1], rtol=1e-4)
    _, ev_std = run_stream(lib, stream, m["fresh"], 100, params)
    assert not np.asarray(ev_std.switched).any() and float(np.max(ev_std.max_W)) == 0.0


def test_the_mean_shift_new_hypothesis_without_residuals_names_the_field():
    """hypothesis_log_likelihoods under new_mode "mean" needs resid and resid_mean: a ConfigError
    naming cusum.new_mode (raised while tracing, so before any compilation); "std" takes the same call."""
    mu, var = jnp.zeros((2, D)), jnp.ones((2, D))
    ev, gap = evidence(jnp.zeros(D), mu, var), block_gaps(mu, var, 0)
    with pytest.raises(ConfigError, match="cusum.new_mode.*resid"):
        hypothesis_log_likelihoods(ev, gap, 0, BASE.params().replace(new_mode="mean"))
    known, new = hypothesis_log_likelihoods(ev, gap, 0, BASE.params())
    assert known.shape == (2,) and np.isfinite(float(new))


# ---------------------------------------------------------------- library with real small ensembles

def test_new_context_then_recall_known_bit_for_bit():
    m = models()
    params = BASE.params()
    lib = make_library()
    lib1, ev = run_stream(lib, stream_from(m["B"], 6, 8), m["fresh"], 100, params)  # context 0 live since 0
    sw = np.asarray(ev.switched)
    assert sw.sum() == 1
    i = int(np.argmax(sw))
    assert ev.was_new[i] and ev.target[i] == lib.k_max
    assert lib1.z == 1 and lib1.n_contexts == 2 and lib1.n_new == 1 and lib1.n_switches == 1
    new = slot_of(lib1, 1)
    assert tree_equal(new.rollout_model, m["rollout"]) and tree_equal(new.agent, m["agent"])
    assert tree_equal(new.cusum_model, m["fresh"])
    assert new.data.count == 8 - i and new.steps == 8 - i
    assert slot_of(lib1, 0).data.count == PREFILL + i - BASE.n_drop

    # context 1's CUSUM model gets trained (here: replaced by B); then the stream returns to A
    lib2 = set_live_slot(lib1, live_slot(lib1).replace(cusum_model=m["B"], steps=jnp.int32(100)))
    saved = jax.device_get(slot_of(lib2, 0))
    back = stream_from(m["A"], 8, 2)  # the floor bounds a step's evidence: two steps cross h = 20
    lib3, e = step(lib2, first(back), m["fresh"], 150, params)
    assert not e.switched
    lib3, e = step(lib3, jax.tree.map(lambda x: x[1], back), m["fresh"], 151, params)
    assert e.switched and not e.was_new and e.target == 0
    assert lib3.z == 0 and lib3.n_recalls == 1 and lib3.n_new == 1 and lib3.n_contexts == 2
    assert tree_equal(slot_of(lib3, 0), saved)  # parameters, agent, dataset, counters
    assert slot_of(lib3, 1).data.count == 8 - i - BASE.n_drop
    np.testing.assert_array_equal(lib3.W, 0.0)


def test_set_live_fields_writes_only_the_named_fields_of_the_live_slot():
    """The trainer's write-back after a training period: the live slot's models and counter
    change; its dataset, its other fields and every other slot are left as they were."""
    m = models()
    lib = make_library()
    lib = lib.replace(z=jnp.int32(1))
    out = set_live_fields(lib, cusum_model=m["B"], since_train=jnp.int32(0))
    assert tree_equal(slot_of(out, 1).cusum_model, m["B"]) and slot_of(out, 1).since_train == 0
    for k in (0, 2):
        assert tree_equal(slot_of(out, k), slot_of(lib, k))
    for field in ("rollout_model", "agent", "data", "steps"):
        assert tree_equal(getattr(out.slots, field), getattr(lib.slots, field))
    whole = set_live_slot(lib, live_slot(lib).replace(cusum_model=m["B"], since_train=jnp.int32(0)))
    assert tree_equal(out, whole)


def test_switch_to_new_copies_live_and_takes_fresh_cusum():
    params = BASE.params()
    lib = make_library()
    lib = set_live_slot(lib, live_slot(lib).replace(since_train=jnp.int32(3)))
    fresh = models()["fresh"]
    out = switch(lib.replace(W=jnp.ones(4)), jnp.int32(3), fresh, 7, params)
    s0, s1 = slot_of(out, 0), slot_of(out, 1)
    assert tree_equal(s1.rollout_model, s0.rollout_model) and tree_equal(s1.agent, s0.agent)
    assert tree_equal(s1.cusum_model, fresh)
    assert s1.data.count == 0 and s1.data.ptr == 0 and s1.steps == 0 and s1.since_train == 0
    np.testing.assert_array_equal(out.active, [True, True, False])
    np.testing.assert_array_equal(out.last_used, [7, 7, 0])
    np.testing.assert_array_equal(out.W, 0.0)
    # target == z is no switch at all
    assert tree_equal(switch(lib, jnp.int32(0), fresh, 7, params), lib)


def test_density_floor_bounds_each_step_and_sets_the_delay():
    """A stream far from the live model A: each step adds log(p_new + f) - log(p_A + f) to W_new,
    about log p_new - log f with the floor f = 1e-8, so "new" fires at step ceil(h / that) (numpy
    float64 replay); with f = 0 (traced: same program) the first step's huge ratio fires at once."""
    m = models()
    stream = stream_from(m["B"], 5, 12)
    mu, var, _ = np_combined(m["A"], np.zeros(TINY.obs_dim), np.zeros(TINY.act_dim))
    var = var + 1e-6
    W, fire = 0.0, None
    for i in range(12):
        y = np.concatenate([np.asarray(stream.next_obs[i] - stream.obs[i], np.float64),
                            [float(stream.reward[i])]])
        W = max(0.0, W + _np_floored(_np_new(y, mu, var)) - _np_floored(_np_logn(y, mu, var)))
        if W > 30.0:
            fire = i
            break
    assert fire is not None and fire >= 3  # at most 7.7 a step: no single transition crosses h = 30
    for floor, expected in ((1e-8, fire), (0.0, 0)):
        params = BASE.params().replace(h=jnp.float32(30.0), density_floor=jnp.float32(floor))
        _, ev = run_stream(make_library(), stream, m["fresh"], 0, params)
        assert int(np.argmax(np.asarray(ev.switched))) == expected and ev.was_new[expected]


def test_min_steps_gate():
    m = models()
    params = BASE.params().replace(h=jnp.float32(1e6))
    tr = first(stream_from(m["B"], 2, 1))
    for steps, is_open in ((BASE.min_steps, False), (BASE.min_steps + 1, True)):
        lib, ev = step(make_library(steps=steps), tr, m["fresh"], 0, params)
        assert bool(ev.gate_open) == is_open
        assert (lib.W[-1] > 0) == is_open  # the "new" statistic moves only with the gate open


def test_disagreement_gate():
    m = models()
    tr = first(stream_from(m["B"], 2, 1))
    params = BASE.params().replace(h=jnp.float32(1e6))
    for spread, gate, is_open in ((1.0, 1.5, False), (0.5, 1.5, True), (1.0, 1.7, True)):
        lib = make_library(cusum_model=constant_ensemble(4, 0.0, spread))
        lib, ev = step(lib, tr, m["fresh"], 0, params.replace(disagreement_gate=jnp.float32(gate)))
        ref = np.sqrt(D) * np.std(spread * (np.arange(3) - 1.0))  # |std of the member means|_2
        np.testing.assert_allclose(ev.disagreement, ref, rtol=1e-5)
        assert bool(ev.gate_open) == is_open and (lib.W[-1] > 0) == is_open


def test_n_drop_is_traced_and_applied_to_old_context():
    """n_drop rows leave the old context, at most those it recorded since it became live (at
    step 0 here, one a step): a switch at step 2 drops 2 of them, not the older rows."""
    lib = make_library()
    fresh = models()["fresh"]
    n_drop = jnp.array([0, 3, 1000, 3], jnp.int32)
    t = jnp.array([1000, 1000, 1000, 2], jnp.int32)
    out = jax.jit(jax.vmap(lambda n, t: switch_context(lib, jnp.int32(3), fresh, t,
                                                       BASE.params().replace(n_drop=n))))(n_drop, t)
    np.testing.assert_array_equal(out.slots.data.count[:, 0], [PREFILL, PREFILL - 3, 0, PREFILL - 2])
    np.testing.assert_array_equal(out.slots.data.ptr[:, 0], [PREFILL, PREFILL - 3, 0, PREFILL - 2])
    np.testing.assert_array_equal(out.z, 1)


def test_full_library_stay():
    m = models()
    params = CusumConfig(h=20.0, min_steps=10, n_drop=5, full_library="stay").params()
    lib = make_library(k_max=2)
    lib = switch(lib, jnp.int32(2), m["B"], 1, params)
    lib = set_live_slot(lib, live_slot(lib).replace(steps=jnp.int32(100)))
    assert lib.n_contexts == 2 and lib.z == 1
    before = lib.replace(W=jnp.array([3.0, 0.0, 4.0]))
    out = switch(before, jnp.int32(2), m["fresh"], 9, params)
    assert tree_equal(out.slots, before.slots) and out.z == 1 and out.n_contexts == 2
    assert out.n_full_events == 1 and out.n_new == 1 and out.n_switches == 1
    np.testing.assert_array_equal(out.W, 0.0)
    # the same through detect_step: a stream near, but not at, the live model B (mean 6) is "new"
    near = constant_ensemble(5, 9.0)
    lib2, ev = step(lib, first(stream_from(near, 6, 1)), m["fresh"], 9,
                    params.replace(h=jnp.float32(5.0)))
    assert ev.target == 2
    assert ev.detected and ev.full and not ev.switched and lib2.z == 1 and lib2.n_full_events == 1


def test_full_library_recycle_lru():
    params = CusumConfig(h=20.0, min_steps=10, n_drop=5, full_library="recycle_lru").params()
    lib = make_library(k_max=3)
    mark = lambda lib, v: set_live_slot(lib, live_slot(lib).replace(agent={"pi": jnp.full(5, v),
                                                                           "q": jnp.ones((2, 2))}))
    fresh = [jax.tree.map(lambda x: x + i, models()["fresh"]) for i in range(4)]
    lib = mark(lib, 0.0)
    lib = mark(switch(lib, jnp.int32(3), fresh[0], 1, params), 1.0)   # context 1 (new)
    lib = mark(switch(lib, jnp.int32(3), fresh[1], 2, params), 2.0)   # context 2 (new), full now
    lib = switch(lib, jnp.int32(0), fresh[2], 3, params)                # recall context 0
    np.testing.assert_array_equal(lib.last_used, [3, 2, 3])
    before = lib
    out = switch(lib, jnp.int32(3), fresh[3], 4, params)                # new on a full library
    assert out.z == 1 and out.n_contexts == 3 and out.n_full_events == 1 and out.n_new == 3
    s1 = slot_of(out, 1)
    np.testing.assert_array_equal(s1.agent["pi"], 0.0)  # copied from live context 0
    assert tree_equal(s1.cusum_model, fresh[3]) and s1.data.count == 0 and s1.steps == 0
    assert tree_equal(slot_of(out, 2), slot_of(before, 2))  # the others untouched
    # context 0, recalled at step 3, recorded 1 row since: 1 leaves it, not n_drop = 5 of its own
    assert slot_of(out, 0).data.count == slot_of(before, 0).data.count - 1


def test_vmapped_seeds_switch_independently():
    m = models()
    params = BASE.params()
    lib = make_library()
    far = [True, False, True, False]
    streams = [stream_from(m["B"] if f else m["A"], 20 + i, 8) for i, f in enumerate(far)]
    fresh = models()["fresh"]
    libs = jax.tree.map(lambda x: jnp.stack([x] * 4), lib)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *streams)
    out, ev = jax.jit(jax.vmap(run_stream, in_axes=(0, 0, None, None, None)))(
        libs, stacked, fresh, 0, params)
    np.testing.assert_array_equal(np.asarray(ev.switched).sum(1), [1, 0, 1, 0])
    np.testing.assert_array_equal(out.z, [1, 0, 1, 0])
    for i in range(4):
        ref, _ = run_stream(lib, streams[i], fresh, 0, params)
        mine = jax.tree.map(lambda x: x[i], out)
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(ref)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
