"""benchmarks/separation.py: the per-transition gap between two contexts, against numpy float64."""
import numpy as np
import pytest

from benchmarks import separation
from gmbcd_jax.validation import ConfigError


def test_a_target_velocity_change_moves_the_reward_alone_by_the_formula():
    """3 m/s against 1.5 m/s from the same (s, a): s' - s identical, the reward's difference
    |v - 1.5| - |v - 3| (numpy float64, v the reference's x velocity); over two seeds, f_needed
    from the KL formula."""
    for seed in (0, 1):
        t = separation.transitions({"target_velocity": 3.0}, {}, 60, 30, seed)
        d = t["y_context"].astype(np.float64) - t["y"]
        v = t["x_velocity"].astype(np.float64)
        assert np.all(d[:, :-1] == 0.0) and np.abs(d[:, -1]).max() > 0
        np.testing.assert_allclose(d[:, -1], np.abs(v - 1.5) - np.abs(v - 3.0), atol=1e-5)
    r = separation.separation({"target_velocity": 3.0}, steps=60, episode_length=30, seed=1, h=50.0, within=20)
    spread = t["y"].astype(np.float64).std(0)
    kl = np.mean(np.sum(d ** 2 / (2 * spread ** 2), axis=-1))
    np.testing.assert_allclose(r["f_needed"], np.sqrt(kl * 20 / 50.0), rtol=1e-5)
    np.testing.assert_allclose(r["mean_d"][:-1], 0.0)


def test_a_headwind_slows_the_cheetah_and_bad_input_names_the_field():
    """-4 N on every body: the x velocity (obs 8) after every transition lower than without it."""
    t = separation.transitions({"wind": -4.0}, {}, 40, 20, 0)
    dv = t["y_context"][:, 8] - t["y"][:, 8]
    assert np.all(dv < 0)
    with pytest.raises(ConfigError, match="--context"):
        separation.parse_context("gust=-4")
    with pytest.raises(ConfigError, match="NAME=NUMBER"):
        separation.parse_context("wind")
    with pytest.raises(ConfigError, match=r"--reference\[0\]\.leg_factor"):  # a scenario's ranges
        separation.parse_context("leg_factor=2", "--reference")
    assert separation.parse_context("wind=-4,leg_factor=0") == {"wind": -4.0, "leg_factor": 0.0}


def test_a_presets_fitted_model_gives_its_std_and_the_changes_nats_a_step():
    """The tiny preset's ensemble, fit on 200 random-policy transitions: a positive predictive std
    per output, and the nats a step of the change at that std by the KL formula (numpy float64);
    an unknown preset is an error naming --preset."""
    r = separation.separation({"wind": -4.0}, steps=200, episode_length=100, preset="tiny")
    std, spread = np.array(r["model_std"]), np.array(r["spread"])
    assert std.shape == spread.shape and np.all(std > 0)
    t = separation.transitions({"wind": -4.0}, {}, 200, 100, 0)
    d = t["y_context"].astype(np.float64) - t["y"]
    kl = np.mean(np.sum(d ** 2 / (2 * std ** 2), axis=-1))
    np.testing.assert_allclose(r["model_nats_per_step"], kl, rtol=1e-5)
    assert r["model_steps_to_h"] == int(np.ceil(100.0 / kl))
    rows = r["detectors"]  # the variance "new" and 3 x 3 mean-shift ones, on the 40 held-out steps
    assert [x["new"] for x in rows] == ["variance"] + ["mean_shift"] * 9
    assert all(x["reference_steps"] == 40 and x["reference_max_W"] >= 0 for x in rows)
    with pytest.raises(ConfigError, match="--preset"):
        separation.separation({"wind": -4.0}, steps=10, preset="huge")
    with pytest.raises(ConfigError, match="--tau"):
        separation.separation({"wind": -4.0}, steps=10, preset="tiny", taus=(0.5,))
    with pytest.raises(ConfigError, match="--cost"):
        separation.parse_numbers("0,x", "--cost")


def test_the_mean_shift_cusum_gathers_a_constant_shift_by_the_closed_form():
    """Residuals b in one output from step 1: the running mean after k steps is b (1 - (1 - 1/tau)^k),
    so each step adds b^2 q - b^2 q^2 / 2 - cost (q of the steps before); at tau 1 that is b^2 / 2 - cost
    from step 2, h = 100 crossed at step 52 for b = 2. The variance one adds (sum u^2 - D delta^2) / 2."""
    b, tau, cost, T = 2.0, 10.0, 0.25, 300
    u = np.zeros((T, 3))
    u[:, 1] = b
    q = 1 - (1 - 1 / tau) ** np.arange(T, dtype=np.float64)
    llr = b * b * q - b * b * q * q / 2 - cost
    W, w = [], 0.0
    for x in llr:
        w = max(0.0, w + x)
        W.append(w)
    np.testing.assert_allclose(separation.mean_shift_cusum(u, tau, cost), W, rtol=1e-12)
    assert separation.first_crossing(separation.mean_shift_cusum(u, 1.0, 0.0), 100.0) == 52
    assert separation.first_crossing(separation.mean_shift_cusum(-u, 1.0, 2.5), 100.0) is None
    np.testing.assert_allclose(separation.variance_cusum(u, 1.0), np.arange(1, T + 1) * (b * b - 3) / 2)
    assert separation.first_crossing(separation.variance_cusum(u, 2.0), 1.0) is None


def test_a_smoothed_policy_keeps_its_actions_close_and_is_held_out_fresh():
    """smooth 0 is the uniform policy (the same actions); smooth 0.9 gives a lag-1 autocorrelation
    near 0.9 in every actuator (clipping lowers it a little), the uniform one near 0. With
    held_smooth the detectors run on as many fresh transitions as the 20% they replace; a value
    out of [0, 1) names --held-smooth."""
    uniform = separation.transitions({"wind": -4.0}, {}, 200, 200, 3)
    np.testing.assert_array_equal(separation.transitions({"wind": -4.0}, {}, 200, 200, 3, 0.0)["action"],
                                  uniform["action"])
    smooth = separation.transitions({"wind": -4.0}, {}, 200, 200, 3, 0.9)["action"].astype(np.float64)
    lag1 = lambda a: np.array([np.corrcoef(a[:-1, j], a[1:, j])[0, 1] for j in range(a.shape[1])])
    assert np.all(lag1(smooth) > 0.75) and np.all(np.abs(lag1(uniform["action"].astype(np.float64))) < 0.25)
    assert np.abs(smooth).max() <= 1.0
    r = separation.separation({"wind": -4.0}, steps=200, episode_length=100, preset="tiny", taus=(50.0,),
                              costs=(0.5,), held_smooth=0.9)
    assert [x["reference_steps"] for x in r["detectors"]] == [40, 40]
    with pytest.raises(ConfigError, match="--held-smooth"):
        separation.separation({"wind": -4.0}, steps=10, preset="tiny", held_smooth=1.0)
