"""Config validation: every bad input is refused before compilation, naming field, value, allowed."""
import pathlib

import pytest

from gmbcd_jax.config import make_config
from gmbcd_jax.validation import PRESETS, ConfigError, load_study

BAD = [
    ({"model": {"n_membrs": 3}}, "model.n_membrs", "did you mean 'n_members'"),
    ({"totl_steps": 10}, "totl_steps", "did you mean 'total_steps'"),
    ({"model": {"n_members": 1}}, "model.n_members", ">= 2"),
    ({"model": {"n_members": 2.5}}, "model.n_members", "integer"),
    ({"model": {"hidden": 200}}, "model.hidden", "list"),
    ({"m2ac": {"keep_ratio": 0.0}}, "m2ac.keep_ratio", "(0, 1]"),
    ({"m2ac": {"keep_ratio": 1.5}}, "m2ac.keep_ratio", "(0, 1]"),
    ({"m2ac": {"horizon": 0}}, "m2ac.horizon", ">= 1"),
    ({"m2ac": {"keep_schedule": "linear"}}, "m2ac.keep_schedule", "constant"),
    ({"cusum": {"h": 0.0}}, "cusum.h", "> 0"),
    ({"cusum": {"h": -5.0}}, "cusum.h", "> 0"),
    ({"cusum": {"h": "high"}}, "cusum.h", "number"),
    ({"cusum": {"k_max": 0}}, "cusum.k_max", ">= 2"),
    ({"cusum": {"new_mode": "sigma"}}, "cusum.new_mode", "std"),
    ({"cusum": {"full_library": "crash"}}, "cusum.full_library", "recycle_lru"),
    ({"schedule": {"d_sub_size": 200000}}, "schedule.d_sub_size", "dataset_capacity"),
    ({"schedule": {"learning_starts": 200000}}, "schedule.learning_starts", "dataset_capacity"),
    ({"schedule": {"f_values": [10, 100]}}, "schedule.f_values", "one value more"),
    ({"schedule": {"f_bounds": [5000, 250, 1], "f_values": [1, 2, 3, 4]}}, "schedule.f_bounds", "increasing"),
    ({"schedule": {"real_ratio": 2.0}}, "schedule.real_ratio", "[0, 1]"),
    ({"schedule": {"sac_every": 1, "eta_values": [20, 15, 10, 0.2]}}, "schedule.eta_values[3]",
     "0.2 SAC steps a period: must be whole"),
    ({"total_steps": -1000}, "total_steps", ">= 1"),
    ({"total_steps": 1500}, "total_steps", "multiple of env.episode_length"),
    ({"sac": {"gamma": 1.0}}, "sac.gamma", "[0, 1)"),
    ({"sac": {"lr": 0.0}}, "sac.lr", "> 0"),
    ({"sac": {"batch_size": True}}, "sac.batch_size", "integer"),
    ({"fit": {"patience": 0}}, "fit.patience", ">= 1"),
    ({"fit": {"holdout_ratio": 1.0}}, "fit.holdout_ratio", "(0, 1)"),
    ({"env": {"leg_actuators": [1, 7]}}, "env.leg_actuators[1]", "[0, 5]"),
    ({"env": {"leg_actuators": []}}, "env.leg_actuators", "non-empty"),
    ({"env": {"solver_iterations": 0}}, "env.solver_iterations", ">= 1"),
    ({"chunk_episodes": 0}, "chunk_episodes", ">= 1"),
    ({"metrics_block": 333}, "metrics_block", "divide"),
    ({"model": "big"}, "model", "mapping"),
    ({"m2ac": {"n_elites": 6}}, "m2ac.n_elites", "model.n_members (5)"),
    ({"fit": {"stop_metric": "mae"}}, "fit.stop_metric", "'mse'"),
    ({"sac": {"init": "xavier"}}, "sac.init", "'torch'"),
    ({"sac": {"squash_eps": -1e-6}}, "sac.squash_eps", "[0, 1]"),
]


@pytest.mark.parametrize("overrides,field,fragment", BAD, ids=[b[1] for b in BAD])
def test_bad_config_names_field_value_and_allowed(overrides, field, fragment):
    with pytest.raises(ConfigError) as err:
        make_config("game_mbcd", "thesis", overrides)
    assert err.value.field == field, str(err.value)
    assert fragment in str(err.value)
    assert repr(err.value.value) in str(err.value) or err.value.value == "<unknown key>"


@pytest.mark.parametrize("algo,section", [("sac", "m2ac"), ("sac", "model"), ("sac", "cusum"), ("pal", "cusum")])
def test_options_an_algorithm_does_not_use_are_refused(algo, section):
    with pytest.raises(ConfigError, match=f"not used by algorithm '{algo}'"):
        make_config(algo, "thesis", {section: {}})


def test_unknown_algorithm_preset_and_study():
    with pytest.raises(ConfigError, match="game_mbcd"):
        make_config("game-mbcd")
    with pytest.raises(ConfigError, match="did you mean 'quick'"):
        make_config("game_mbcd", "quik")
    with pytest.raises(ConfigError, match="drift_leg") as err:
        load_study("drift_legs")
    assert err.value.field == "NAME"


def test_presets_resolve_for_every_algorithm():
    for algo in ("game_mbcd", "mbcd", "pal", "sac"):
        for preset in PRESETS:
            cfg = make_config(algo, preset)
            assert cfg.algorithm == algo
    thesis = make_config("game_mbcd")
    assert (thesis.model.n_members, tuple(thesis.model.hidden), thesis.m2ac.n_starts, thesis.m2ac.horizon,
            thesis.m2ac.keep_ratio, thesis.m2ac.penalty, thesis.schedule.d_sub_size, thesis.cusum.h,
            thesis.sac.lr, thesis.sac.gamma) == (5, (200,) * 4, 100000, 10, 0.5, 0.001, 4096, 100.0, 3e-4, 0.99)
    mbcd = make_config("mbcd")
    assert mbcd.m2ac.horizon == 1 and mbcd.m2ac.keep_ratio == 1.0 and tuple(mbcd.schedule.eta_values) == (20,)
    assert (mbcd.m2ac.n_elites, thesis.m2ac.n_elites) == (2, 0)  # MBCD's code: its 2 elites
    # every model-based algorithm's fits stop on the holdout MSE (both public codes), at every preset
    assert {make_config(a, p).fit.stop_metric for a in ("game_mbcd", "mbcd", "pal")
            for p in PRESETS} == {"mse"}
    # Appendix B's F 10 -> 500 and eta 20 -> 2 at the public code's bounds; a new context's schedule
    # counter starts at 5000 (Game-MBCD's code), MBCD's at 0, and MBCD trains at once on a recall
    s = thesis.schedule
    assert (s.f_values[0], s.f_values[-1], s.eta_values[0], s.eta_values[-1]) == (10, 500, 20, 2)
    assert (s.new_context_steps, s.train_on_recall) == (5000, False)
    assert (mbcd.schedule.new_context_steps, mbcd.schedule.train_on_recall) == (0, True)
    assert (thesis.sac.alpha_loss, thesis.env.ctrl_cost_on) == ("log_alpha", "applied")
    # the detector's "new" hypothesis: the public code's joint shift at the thesis preset (for both
    # detecting algorithms), per output block at the quick and tiny presets (docs/RESULTS.md)
    assert {(a, p): make_config(a, p).cusum.new_shift for a in ("game_mbcd", "mbcd") for p in PRESETS} == {
        (a, p): "joint" if p == "thesis" else "per_block" for a in ("game_mbcd", "mbcd") for p in PRESETS}
    # the quick preset: every model-based algorithm's SAC on real data at one step per env step,
    # a fifth after 40K (its F still the algorithm's, x4); the thesis preset keeps its own
    for algo in ("game_mbcd", "mbcd", "pal"):
        q, t = make_config(algo, "quick").schedule, make_config(algo).schedule
        assert (tuple(q.eta_bounds), tuple(q.eta_values), q.real_ratio) == ((40000,), (1.0, 0.2), 1.0)
        assert tuple(q.f_values) == tuple(4 * f for f in t.f_values)
    assert make_config("mbcd", "quick").schedule.sac_every == 5  # 1 and 0.2 a step: 5 and 1 a period


SHIPPED = sorted(p for d in ("experiments", "benchmarks/holds") for p in
                 (pathlib.Path(__file__).resolve().parents[1] / d).glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_shipped_study_builds_at_every_preset_it_gives_settings_for(path):
    """Each study file the project ships (experiments/, benchmarks/holds/) builds every algorithm's
    config at the quick and thesis presets (the CPU's default and the GPU's) and any other its
    overrides name, as `experiment` does before it compiles: steps, episode length and settings
    valid there."""
    from gmbcd_jax.experiments.study import _plan, study_contexts
    from gmbcd_jax.validation import load
    found = load(str(path))
    for study in getattr(found, "studies", (found,)):
        contexts = study_contexts(study)
        for preset in sorted({"quick", "thesis", *study.overrides}):
            plan = _plan(study, contexts, "unused", None, study.algorithms, None, preset, len(contexts))
            assert set(plan.cfgs) == set(study.algorithms)
