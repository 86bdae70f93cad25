"""The benchmark harness's arithmetic: the trainer's cost split and projection (synthetic
inputs with known answers; no device, no trainer run), the targets, --set overrides."""
import pytest

from benchmarks import bench_trainer as bt
from benchmarks.run import _targets, main, set_overrides

C_STEP, C_WORK, C_ROLL, C_SAC = 1.1e-3, 3e-8, 0.04, 1.4e-4  # the costs the records are built from
E_SUB, E_ALL = 12.0, 9.0                                     # epochs per fit


def _record(cfg, t_end, fits=True, rollouts=True, sac=True):
    """A probe episode ending at t_end whose time is exactly the cost model's, at these costs."""
    c = bt.schedule_counts(cfg, t_end - cfg.episode_length, t_end)
    r = {"t_end": t_end, "switches": 0.0, "fit_epochs": E_SUB, "fit_epochs_cusum": E_ALL,
         "fits": c["fits"] if fits else 0, "rollouts": c["rollouts"] if rollouts else 0,
         "sac_updates": c["sac_updates"] if sac else 0}
    mid = t_end - cfg.episode_length // 2
    r["s"] = (cfg.episode_length * C_STEP + C_WORK * r["fits"] * bt.fit_work(cfg, mid, E_SUB, E_ALL)
              + C_ROLL * r["rollouts"] + C_SAC * r["sac_updates"])
    return r


@pytest.fixture(scope="module")
def cfg():
    return bt.config("thesis")


def _result(cfg, phase_b_extra_s):
    window = 6000
    b = dict(_record(cfg, window), steps=cfg.episode_length)
    b["s"] += phase_b_extra_s  # e.g. a context switch in one run of the batch
    out = {"seeds": 8, "compile_s": 50.0, "init_s": 10.0, "window_end": window, "phase_b": b,
           "phase_a": {"s": 30.0}, "phase_a_measured_to": cfg.schedule.rollout_start}
    recs = {"none": _record(cfg, 7000, fits=False, rollouts=False, sac=False),
            "fits": _record(cfg, 8000, rollouts=False, sac=False),
            "fits_rollouts": _record(cfg, 9000, sac=False), "all": _record(cfg, 10000)}
    return out, recs


def test_projection_recovers_the_costs_and_sums_the_schedule(cfg):
    """c_step, c_work, c_roll and c_sac come back exactly, also when phase B holds time outside
    the model (a switch): c_sac is read from the one-context probe of all the work. The 60K
    projection equals compile + init + phase A + phase B + every later period's cost."""
    out, recs = _result(cfg, phase_b_extra_s=5.0)
    bt.project(cfg, out, recs, calibration=None, log=lambda *a: None)
    p = out["probes"]
    assert p["c_step_ms"] == pytest.approx(1e3 * C_STEP, rel=1e-9)
    assert p["c_rollout_s"] == pytest.approx(C_ROLL, rel=1e-6)
    assert p["c_sac_update_ms"] == pytest.approx(1e3 * C_SAC, rel=1e-6)
    assert p["negative"] == [] and p["switched"] == []
    rest = sum(C_WORK * bt.fit_work(cfg, n, E_SUB, E_ALL) + C_ROLL * r + u * C_SAC
               for n, _, _, u, r in bt.schedule_periods(cfg, 6000, cfg.total_steps))
    rest += (cfg.total_steps - 6000) * C_STEP
    expected = 50.0 + 10.0 + 30.0 + out["phase_b"]["s"] + rest
    assert out["run_60k_s"] == pytest.approx(expected, rel=1e-6)
    assert out["run_60k_basis"] == ("projected: measured to step 6000 (0 switches per run), "
                                    "then one context without switches")
    # without the probe (results saved before it existed) the switch's 5 s land in c_sac
    old, recs = _result(cfg, phase_b_extra_s=5.0)
    del recs["all"]
    bt.project(cfg, old, recs, calibration=None, log=lambda *a: None)
    b = old["phase_b"]
    assert old["probes"]["c_sac_update_ms"] == pytest.approx(1e3 * (C_SAC + 5.0 / b["sac_updates"]), rel=1e-6)


def test_schedule_periods_follow_the_clock():
    """One context from step 0: the global clock's periods fall on multiples of F (F = 175 from
    step 5000: 5075, 5250), the context clock's F samples after the last one (F = 100 up to
    4940, then 5115, 5290)."""
    glob = bt.schedule_periods(bt.config("thesis"), 4900, 5300)
    ctx = bt.schedule_periods(bt.config("thesis", overrides={"schedule": {"clock": "context"}}), 4900, 5300)
    assert [p[:2] for p in glob] == [(5075, 175), (5250, 175)]
    assert [p[:2] for p in ctx] == [(4940, 100), (5115, 175), (5290, 175)]


def test_targets_name_the_kind_of_each_60k_figure():
    t = _targets({"run_60k_s": {"1": 230.0, "8": 922.0}, "compile_s": {},
                  "run_60k_basis": {"8": "flat: measured to step 21000, then phase B's time per step"}})
    assert t["game_mbcd_8_seeds_60k_s"] == {"value": 922.0, "limit": 480, "met": False, "basis": "flat"}
    assert t["game_mbcd_1_seed_60k_s"] == {"value": 230.0, "limit": 300, "met": True}  # none recorded


def test_set_overrides_reads_json_values_and_rejects_bad_items():
    assert set_overrides(["m2ac.model_dtype=bfloat16", "m2ac.horizon=5", "env.host_threads=2"]) \
        == {"m2ac": {"model_dtype": "bfloat16", "horizon": 5}, "env": {"host_threads": 2}}
    with pytest.raises(SystemExit, match="SECTION.FIELD=VALUE"):
        set_overrides(["m2ac"])


def test_physics_flag_and_set_env_physics_must_agree(capsys):
    with pytest.raises(SystemExit):
        main(["--preset", "tiny", "--only", "trainer", "--physics", "mjx", "--set", "env.physics=mujoco_c"])
    assert "--physics mjx and --set env.physics=mujoco_c disagree" in capsys.readouterr().err
