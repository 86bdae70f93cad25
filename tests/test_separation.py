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
    with pytest.raises(ConfigError, match="--preset"):
        separation.separation({"wind": -4.0}, steps=10, preset="huge")
