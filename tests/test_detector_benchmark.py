"""benchmarks/detector.py: its replay is the trainer's detector, its scoring counts by the rules."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import detector
from gmbcd_jax.config import make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.trainer.runner import BatchRun
from gmbcd_jax.validation import ConfigError

# gates open from 100 samples, no floor, a low threshold: switches within a 1500-step tiny run
LOOSE = {"h": 100.0, "min_steps": 300, "disagreement_gate": 1e6, "density_floor": 0.0, "llr_clip": 8.0}


def test_replay_equals_the_closed_loop_detector_until_its_first_switch():
    """Fed the evidence a closed-loop run recorded, the replay of that run's own settings alarms at
    the step and with the target of the run's first switch, for every seed and for per_block and
    joint, calibrated or not (per-run traced settings: one batch, one compilation)."""
    cfg = make_config("game_mbcd", "tiny", {"total_steps": 1500, "trace_detection": True, "cusum": LOOSE})
    scn = schedules.from_contexts([{"duration": 700}, {"duration": 800, "target_velocity": 3.0, "leg_factor": 0.0}])
    variants = [{"new_shift": "per_block", "calibration": "off"}, {"new_shift": "joint", "calibration": "inflate"}]
    runs = [(v, s) for v in range(len(variants)) for s in (0, 1, 2)]
    batch = BatchRun(cfg, scn, [s for _, s in runs])
    own = jax.tree.map(lambda *x: jnp.stack(x), *[detector.variant_params(cfg.cusum, variants[v]) for v, _ in runs])
    batch.params = batch.place(batch.params.replace(cusum=own))
    state, parts = batch.init(), []
    for _ in range(cfg.n_episodes // cfg.chunk_episodes):
        state, m = batch.chunk(cfg.chunk_episodes)(state, batch.params)
        parts.append(jax.tree.map(lambda x: np.asarray(x).reshape((len(runs), -1) + x.shape[3:]), m.trace))
    trace = {k: jnp.asarray(np.concatenate([p[k] for p in parts], 1)) for k in detector.TRACE_FIELDS}
    alarm, target, live = (np.asarray(x) for x in detector.replay_runs(trace, own, cfg.model.obs_dim))
    ev = jax.device_get(state.events)
    firsts = []
    for r in range(len(runs)):  # run r replayed under its own settings: variant index r
        if int(ev.n[r]) == 0:  # no switch in the closed loop: no alarm in the replay
            assert not alarm[r, r].any()
            continue
        step = int(ev.step[r, 0])
        tgt = cfg.k_max if bool(ev.was_new[r, 0]) else int(ev.target[r, 0])
        first = int(np.flatnonzero(alarm[r, r])[0])
        assert (first, int(target[r, r, first])) == (step, tgt)
        assert np.all(live[r, r, :first + 1] == 0)
        firsts.append(step)
    assert len(firsts) >= 3 and len(set(firsts)) > 1  # switches happened, not one trajectory's


def test_score_counts_delays_recalls_and_false_alarms():
    """A run healthy -> 3 m/s -> healthy (changes at 10 and 20): alarms at 5 (false), 12 (new),
    15 (false), 23 (recall of slot 0, the truth's); k_max 3 (target 3 = new)."""
    truth = np.array([0] * 10 + [1] * 10 + [0] * 10)
    z = np.array([0] * 11 + [1] * 10 + [0] * 9)  # the oracle's live slot (switched one step after)
    alarm = np.zeros(30, bool)
    alarm[[5, 12, 15, 23]] = True
    target = np.zeros(30, int)
    target[[5, 12, 15, 23]] = [3, 3, 0, 0]
    s = detector.score(alarm, target, truth, z, k_max=3)
    assert s["false_alarms"] == 2 and s["false_alarm_steps"] == [5, 15]
    assert s["changes"] == [{"step": 10, "delay": 2, "revisit": False, "right": True},
                            {"step": 20, "delay": 3, "revisit": True, "right": True}]
    target[23] = 3  # the revisit opened a new context
    s = detector.score(alarm, target, truth, z, k_max=3)
    assert not s["changes"][1]["right"]
    row = detector.summarize([s], steps=30)
    assert row["recalled"] == 0.0 and row["new_on_first_visit"] == 1.0 and row["found_within_200"] == 1.0
    assert row["false_alarms_per_60k_max"] == 2 * 60000 / 30 and not detector.meets_target(row)


def test_random_family_scenarios_differ_per_seed_and_revisit():
    a, b = (detector.scenario("random", s, 60000) for s in (0, 1))
    assert a.n_contexts == b.n_contexts == detector.PAD
    assert not np.array_equal(np.asarray(a.start), np.asarray(b.start))
    ids = [int(i) for i, d in zip(np.asarray(a.truth_id), np.asarray(a.duration)) if d > 0]
    assert len(ids) > len(set(ids)) and ids[0] == 0  # starts healthy, some context recurs


def test_records_of_one_config_add_up_in_one_folder_and_others_are_refused(tmp_path):
    """A second record into out adds its runs to out's meta.json (a re-recorded family replaces
    its earlier record); a record of another length or config is refused before training, naming
    --out, unless fresh."""
    meta = {"algorithm": "game_mbcd", "preset": "quick", "steps": 60000, "config": {"cusum": {"h": 100.0}}}
    cycle = {"runs": [["cycle", 0], ["cycle", 1]], "device": "cpu", "wall_s": 10.0}
    (tmp_path / "meta.json").write_text(json.dumps({**meta, **cycle}))  # a record's meta without "records"
    earlier = detector._earlier_records(str(tmp_path), meta, fresh=False)
    assert earlier == [cycle]
    both = detector.with_record(meta, earlier, {"runs": [("random", 0)], "device": "NVIDIA H100", "wall_s": 5.0})
    assert both["runs"] == [("cycle", 0), ("cycle", 1), ("random", 0)] and both["wall_s"] == 15.0
    assert both["device"] == "cpu, NVIDIA H100"
    again = detector.with_record(meta, both["records"], {**cycle, "wall_s": 12.0})
    assert again["runs"] == [("random", 0), ("cycle", 0), ("cycle", 1)] and again["wall_s"] == 17.0
    for key, value in (("steps", 30000), ("config", {"cusum": {"h": 60.0}})):
        with pytest.raises(ConfigError) as e:
            detector._earlier_records(str(tmp_path), {**meta, key: value}, fresh=False)
        assert e.value.field == "--out" and key in str(e.value) and "--fresh" in str(e.value)
        assert detector._earlier_records(str(tmp_path), {**meta, key: value}, fresh=True) == []


def test_ranked_puts_variants_without_false_alarms_first_then_the_most_changes_handled_right():
    change = lambda delay, right: {"step": 0, "delay": delay, "revisit": False, "right": right}
    row = lambda v, fam, fa, changes: {"variant": {"c": v}, "family": fam, "runs_with_false_alarm": fa,
                                       "per_run": [{"changes": changes}]}
    result = {"rows": [row(0, "cycle", 0, [change(10, True)] * 4), row(0, "stationary", 1, []),
                       row(1, "cycle", 0, [change(10, True), change(300, True), change(5, False), change(None, False)]),
                       row(1, "stationary", 0, []),
                       row(2, "cycle", 0, [change(10, True), change(20, True), change(200, True), change(201, True)]),
                       row(2, "stationary", 0, [])]}
    order = [(v["variant"]["c"], v["runs_with_false_alarm"], v["right_within_200"]) for v in detector.ranked(result)]
    assert order == [(2, 0, 0.75), (1, 0, 0.25), (0, 1, 1.0)]
