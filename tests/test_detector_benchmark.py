"""benchmarks/detector.py: its replay is the trainer's detector, its scoring counts by the rules."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import detector
from gmbcd_jax.config import make_config
from gmbcd_jax.detection.cusum import CusumConfig
from gmbcd_jax.envs import schedules
from gmbcd_jax.trainer.runner import BatchRun
from gmbcd_jax.validation import ConfigError

# gates open from 100 samples, no floor, a low threshold: switches within a 1500-step tiny run
LOOSE = {"h": 100.0, "min_steps": 300, "disagreement_gate": 1e6, "density_floor": 0.0, "llr_clip": 8.0}


def test_replay_equals_the_closed_loop_detector_until_its_first_switch():
    """Fed the evidence a closed-loop run recorded, the replay of that run's own settings alarms at
    the step and with the target of the run's first switch, for every seed and for per_block and
    joint, calibrated or not (per-run traced settings: one batch, one compilation); the trace's W
    at that step is the state the switch crossed h from, and W and m are reset the step after."""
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
        parts.append(detector.per_step(m.trace, len(runs)))
    trace = {k: jnp.asarray(np.concatenate([p[k] for p in parts], 1)) for k in detector.TRACE_FIELDS}
    W, resid_mean = (np.concatenate([p[k] for p in parts], 1) for k in ("W", "resid_mean"))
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
        # the trace's W is the state each step starts from: one clipped step below h, then reset
        assert LOOSE["h"] - LOOSE["llr_clip"] < W[r, step].max() <= LOOSE["h"]
        if step + 1 < W.shape[1]:
            assert not W[r, step + 1].any() and not resid_mean[r, step + 1].any()
        firsts.append(step)
    assert len(firsts) >= 3 and len(set(firsts)) > 1  # switches happened, not one trajectory's


def test_the_oracles_slot_of_a_context_the_variant_has_not_opened_is_no_hypothesis():
    """A first visit at step 20 (the oracle's slot 1 active from 21, its own model explaining the
    data, 40 nats a step above the live model, which would cross h = 100 at step 23): the replayed
    variant never knew slot 1, so its alarm is "new" (K_max), at the step the "new" hypothesis's
    own ratio (numpy float64) crosses h."""
    from gmbcd_jax.models.ensemble import LOG_2PI
    T, K, D = 60, 3, 18
    loglik = np.zeros((T, K, 3, 2))
    loglik[:, 0] = [-20.0, -1.0]
    loglik[20:, 0] = [-60.0, -1.0]  # the change: the live model loses 40 nats on the dynamics
    loglik[:, 1] = [-20.0, -1.0]    # the oracle's slot of the new context
    loglik[:, 2] = -1e3
    trace = {"loglik": loglik, "logvar": np.zeros((T, K, 3, 2)), "var": np.ones((T, K, 3, 2)),
             "gap": np.zeros((T, K, 3, K, 2)), "disagreement": np.zeros((T, K)),
             "steps": np.full((T, K), 10_000), "active": np.arange(K)[None] < np.where(np.arange(T) >= 21, 2, 1)[:, None],
             "z": np.where(np.arange(T) >= 21, 1, 0), "truth": np.where(np.arange(T) >= 20, 1, 0)}
    base = CusumConfig(h=100.0, delta=2.0, new_shift="joint", min_steps=0, disagreement_gate=1.0,
                       density_floor=0.0)
    alarm, target, live = (np.asarray(x) for x in detector._replay_one(
        {k: jnp.asarray(v) for k, v in trace.items()}, detector.variant_params(base, {}), D - 1))
    new_ratio = -0.5 * D * (4.0 + LOG_2PI) - (-61.0)  # log N(y; y + 2 std, var = 1) - live, per step
    slot1_cross = 21 + int(100.0 // 40.0)              # were slot 1 a hypothesis
    first = int(np.flatnonzero(alarm)[0])
    assert first == 20 + int(100.0 // new_ratio) > slot1_cross
    assert int(target[first]) == K and np.all(live[:first + 1] == 0)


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
    assert s["changes"] == [{"step": 10, "delay": 2, "revisit": False, "right": True, "to": -1},
                            {"step": 20, "delay": 3, "revisit": True, "right": True, "to": 0}]
    target[23] = 3  # the revisit opened a new context
    s = detector.score(alarm, target, truth, z, k_max=3)
    assert not s["changes"][1]["right"] and s["changes"][1]["to"] == -1
    target[12] = 0  # the first visit recalled slot 0, whose true context is 0
    assert detector.score(alarm, target, truth, z, k_max=3)["changes"][0] == \
        {"step": 10, "delay": 2, "revisit": False, "right": False, "to": 0}
    row = detector.summarize([s], steps=30)
    assert row["recalled"] == 0.0 and row["new_on_first_visit"] == 1.0 and row["found_within_200"] == 1.0
    assert row["false_alarms_per_60k_max"] == 2 * 60000 / 30 and not detector.meets_target(row)


def test_a_miss_names_what_the_change_got_instead():
    base = {"revisit": True, "to_label": None}
    assert detector.miss({**base, "right": True, "delay": 150, "to": 0}) is None
    assert detector.miss({**base, "right": True, "delay": 201, "to": 0}) == "late"
    assert detector.miss({**base, "right": False, "delay": None, "to": None}) == "none"
    assert detector.miss({**base, "right": False, "delay": 40, "to": -1, "to_label": "new"}) == "new"
    assert detector.miss({**base, "right": False, "delay": 40, "to": 0, "to_label": "healthy"}) == "healthy"
    labels = detector.truth_labels(detector.scenario("cycle", 0, 60000))
    assert sorted(labels.values()) == ["3 m/s", "healthy", "leg 0", "wind -4 N"]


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


def _window_trace(seed: int):
    """A 700-step trace, 3 slots, healthy -> 3 m/s (at 200, a first visit) -> healthy (at 400, a
    revisit of slot 0); the oracle switches one step after each change. Random evidence."""
    rng = np.random.default_rng(seed)
    T, K, C = 700, 3, len(detector.CALIBRATIONS)
    truth = np.repeat([0, 1, 0], [200, 200, 300])
    z = np.repeat([0, 1, 0], [201, 200, 299])
    disagreement = rng.uniform(0.0, 1.2, (T, K)).astype(np.float32)  # gate 1.0: closed on a sixth
    return {"loglik": rng.normal(-20.0, 3.0, (T, K, C, 2)).astype(np.float32),
            "logvar": rng.normal(-30.0, 2.0, (T, K, C, 2)).astype(np.float32),
            "var": rng.uniform(0.1, 1.0, (T, K, C, 2)).astype(np.float32),
            "gap": rng.uniform(0.0, 3.0, (T, K, C, K, 2)).astype(np.float32),
            "disagreement": disagreement, "steps": np.full((T, K), 6000, np.int32),
            "active": np.arange(K)[None, :] <= z.max(initial=0) * (np.arange(T) > 200)[:, None],
            "z": z.astype(np.int32), "truth": truth.astype(np.int32)}


def test_evidence_within_is_the_cusum_of_the_right_hypothesis_from_each_change():
    """Against numpy float64: the first visit's "new" (joint shift: -(delta^2 D + sum log var + D
    log 2 pi) / 2) and the revisit's slot 0 against the live slot, each W = max(0, W + ratio) from 0
    at the change over PROMPT_STEPS + 1 steps, frozen where the live slot's gate is closed; no
    cost, clip, shared block or floor; over seeds, and both below and above h."""
    obs_dim, delta, gate = 17, 2.0, 1.0
    cfg = CusumConfig(new_shift="joint", density_floor=0.0, min_steps=5000, disagreement_gate=gate, delta=delta)
    maxima = []
    for seed in range(4):
        trace = _window_trace(seed)
        windows, live, right, where = detector.change_windows([trace])
        assert list(live) == [0, 1] and list(right) == [3, 0] and where == [(0, 0), (0, 1)]
        got = np.asarray(detector.evidence_within({k: jnp.asarray(v) for k, v in windows.items()},
                                                  jnp.asarray(live), jnp.asarray(right),
                                                  jax.tree.map(lambda x: x[None], cfg.params()), obs_dim))[0]
        D = obs_dim + 1
        for n, c in enumerate((200, 400)):
            t = c + np.arange(detector.PROMPT_STEPS + 1)
            ll = trace["loglik"][t, :, 0].astype(np.float64).sum(-1)  # [S, K], calibration off
            z0 = live[n]
            if right[n] == 3:
                lv = trace["logvar"][t, z0, 0].astype(np.float64).sum(-1)
                ratio = -0.5 * (delta ** 2 * D + lv + D * np.log(2 * np.pi)) - ll[:, z0]
            else:
                ratio = ll[:, right[n]] - ll[:, z0]
            W, best = 0.0, 0.0
            for r, open_ in zip(ratio, trace["disagreement"][t, z0] < gate):
                W = max(0.0, W + r) if open_ else W
                best = max(best, W)
            np.testing.assert_allclose(got[n], best, rtol=1e-4, atol=1e-3)
            maxima.append(best)
    assert min(maxima) < 100.0 < max(maxima)  # the windows fall on both sides of h


def test_change_kinds_name_each_change_by_its_context_values_not_its_truth_id():
    """cycle's wind is truth id 2, the random family's pool puts 3 m/s there: labels come from values."""
    scn = schedules.builtin("cycle", 60000)
    truth = np.repeat(np.asarray(scn.truth_id), np.asarray(scn.duration))
    kinds = detector.change_kinds(scn, {"truth": truth, "z": truth, "active": np.ones((len(truth), 4), bool)})
    assert [k[1] for k in kinds[:4]] == ["leg 0, first visit", "wind -4 N, first visit",
                                         "3 m/s, first visit", "healthy, revisit"]
    assert [k[0] for k in kinds] == [7500 * i for i in range(1, 8)] and [k[2] for k in kinds] == [False] * 3 + [True] * 4
    rnd = detector.scenario("random", 0, 60000)
    ids, vals = np.asarray(rnd.truth_id), np.asarray(rnd.values)
    labels = {int(i): detector.context_label(v) for i, v in zip(ids, vals) if int(i) < 4}
    assert labels == {0: "healthy", 1: "leg 0", 2: "3 m/s", 3: "wind -4 N"}  # seed 0 visits all four


def test_vary_and_ranks_parse_and_name_the_field_of_bad_input():
    grid = detector.grid_with(["disagreement_gate=1,1.5", "new_cost=5", "calibration=off,full", "min_steps=900",
                               "clip_scope=all,recalls"])
    assert grid["disagreement_gate"] == (1.0, 1.5) and grid["new_cost"] == (5.0,) and grid["min_steps"] == (900,)
    assert grid["clip_scope"] == ("all", "recalls") and "clip_scope" not in detector.GRID
    assert grid["calibration"] == ("off", "full") and grid["shared_block"] == detector.GRID["shared_block"]
    for bad, field in (("k_max=3,4", "--vary"), ("gate=1", "--vary"), ("delta", "--vary"),
                       ("delta=1,two", "--vary delta"), ("min_steps=0.5", "--vary min_steps")):
        with pytest.raises(ConfigError) as e:
            detector.grid_with([bad])
        assert e.value.field == field
    assert detector.parse_ranks("1, 13,247") == [1, 13, 247] and detector.parse_ranks("") == []
    for bad in ("0", "1,x", "-2", "1.5"):
        with pytest.raises(ConfigError) as e:
            detector.parse_ranks(bad)
        assert e.value.field == "--ranks"
    with pytest.raises(ConfigError) as e:  # a value out of range: named before anything compiles
        detector.variant_params(CusumConfig(), {"disagreement_gate": -1.0})
    assert e.value.field == "cusum.disagreement_gate"


def test_a_mean_shift_new_hypothesis_is_refused_before_recording(tmp_path):
    """new_mode "mean" needs per-output residuals the trace does not keep: record names the field
    before training anything or writing a file."""
    with pytest.raises(ConfigError) as e:
        detector.record("game_mbcd", "tiny", ["stationary"], [0], 200, str(tmp_path),
                        overrides={"cusum": {"new_mode": "mean"}})
    assert e.value.field == "cusum.new_mode" and not list(tmp_path.iterdir())


def test_a_recording_without_changes_replays_to_false_alarms_alone(tmp_path):
    """A stationary recording (no true change): the replay scores every alarm as false, here the 20
    steps on which the live model loses 1000 nats (each crosses h alone), and tables it."""
    from gmbcd_jax.config import to_dict
    T, K, C = 1000, 3, len(detector.CALIBRATIONS)
    cfg = make_config("game_mbcd", "tiny", {"total_steps": T, "cusum": {
        "min_steps": 0, "disagreement_gate": 1e6, "density_floor": 0.0}})
    loglik = np.tile(np.float32([-20.0, -1.0]), (T, K, C, 1))
    loglik[300:320, 0, :, 0] = -1000.0
    trace = {"loglik": loglik, "logvar": np.zeros((T, K, C, 2), np.float32),
             "var": np.ones((T, K, C, 2), np.float32), "gap": np.zeros((T, K, C, K, 2), np.float32),
             "disagreement": np.zeros((T, K), np.float32), "steps": np.full((T, K), 6000, np.int32),
             "active": np.arange(K)[None].repeat(T, 0) == 0, "z": np.zeros(T, np.int32),
             "truth": np.zeros(T, np.int32), "ret": np.zeros(1), "eval_return": np.zeros(1),
             "eval_velocity": np.zeros(1)}
    np.savez_compressed(tmp_path / "stationary_0.npz", **trace)
    meta = {"algorithm": "game_mbcd", "preset": "tiny", "steps": T, "config": to_dict(cfg),
            "runs": [["stationary", 0]], "device": "cpu"}
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    res = detector.replay(str(tmp_path), {"new_shift": ("joint", "per_block")}, log=lambda *_: None)
    assert res["changes"] == [] and len(res["rows"]) == 2
    for row in res["rows"]:
        assert row["changes"] == 0 and row["per_run"][0]["false_alarm_steps"] == list(range(300, 320))
        assert row["false_alarms_per_60k_mean"] == 20 * 60000 / T
    shown = [r["variant"] for r in detector.ranked(res)]
    assert "| stationary | 1200.00, 1200 |" in detector.table(res, shown)
    assert detector.per_change_table(res, shown).count("\n") == 1  # its head alone


def test_the_closed_trace_tables_the_gate_share_and_the_mean_shifts_gain_per_step():
    """Two 4-step windows of a synthetic trace: the gate opens on samples > min_steps and
    disagreement < gate; the gain is ||m||^2 / 2 - new_cost - 2 D / (2 (2 new_tau - 1)), m at the
    window's last step (new_tau 50, D = 18: noise 0.0909...)."""
    from benchmarks import closed_trace
    cfg = make_config("game_mbcd", "tiny", {"cusum": {"new_mode": "mean", "new_cost": 0.5, "new_tau": 50.0,
                                                     "min_steps": 100, "disagreement_gate": 1.0}})
    T, D, K = 8, 18, cfg.k_max
    m = np.zeros((1, T, D))
    m[0, 3, :2] = [1.2, 0.9]  # ||m|| = 1.5 at the first window's end
    W = np.zeros((1, T, K + 1))
    W[0, 5, -1] = 42.0
    d = {"W": W, "resid_mean": m, "z": np.zeros((1, T), int), "truth": np.zeros((1, T), int),
         "samples": np.array([[50, 150, 150, 150, 150, 150, 150, 150]]),
         "disagreement": np.array([[0.1, 0.1, 2.0, 0.5, 0.5, 0.5, 0.5, 3.0]])}
    rows = closed_trace.windows(cfg, d, 4).splitlines()[2:]
    gain = 1.5 ** 2 / 2 - 0.5 - 2 * D / (2 * (2 * 50 - 1))
    assert rows[0] == f"| 0 | 0-4 | 0 | 0 | 0.0 | 0.50 | 1.50 | {gain:+.2f} |"
    assert rows[1] == f"| 0 | 4-8 | 0 | 0 | 42.0 | 0.75 | 0.00 | {-0.5 - 2 * D / 198:+.2f} |"


def test_the_closed_trace_tables_the_gate_around_each_true_change_and_its_first_switch():
    """A synthetic trace, true id 0 -> 1 at step 4 and 1 -> 0 at step 8: per change the median
    disagreement and the gate's open share (samples > 100, disagreement < 1) in the 2 steps before
    it, the 2 after it and the 2 after those, and the first switch before the next change (the
    first change's at step 6; none after the second, whose live slot stays 1; step 6 has 50 samples)."""
    from benchmarks import closed_trace
    cfg = make_config("game_mbcd", "tiny", {"cusum": {"min_steps": 100, "disagreement_gate": 1.0}})
    dis = np.array([[0.1, 0.1, 0.2, 0.4, 3.0, 5.0, 0.6, 0.8, 0.1, 2.0, 0.3, 0.3]])
    d = {"truth": np.array([[0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0]]),
         "z": np.array([[0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1]]),
         "samples": np.array([[150] * 6 + [50, 150, 150, 150, 150, 150]]), "disagreement": dis}
    rows = closed_trace.changes(cfg, d, 2, after=((0, 2), (2, 4))).splitlines()
    assert rows[0].count("disagreement, open") == 3 and len(rows) == 4
    assert rows[2] == "| 0 | 4 | 0 -> 1 | 0, 150 | 0.30, 1.00 | 4.00, 0.00 | 0.70, 0.50 | 6: 0 -> 1 |"
    assert rows[3] == "| 0 | 8 | 1 -> 0 | 1, 150 | 0.70, 0.50 | 1.05, 0.50 | 0.30, 1.00 | none |"


def test_the_closed_trace_tables_w_news_moves_after_each_change_split_by_the_disagreement():
    """A synthetic trace, true id 0 -> 1 at step 4 (switch processed at step 8) and 1 -> 0 at step 10:
    the open-gate steps (samples > 100, disagreement < 1) from the change to the step before the
    switch's, split at disagreement 0.5: steps 4 and 7 below (moves +3 from 0, not kept, and +5),
    step 6 above (-2); step 5's gate is shut (50 samples). The second change has no open step."""
    from benchmarks import closed_trace
    cfg = make_config("game_mbcd", "tiny", {"cusum": {"min_steps": 100, "disagreement_gate": 1.0}})
    K = cfg.k_max
    W = np.zeros((1, 12, K + 1))
    W[0, 4:10, -1] = [0.0, 3.0, 3.0, 1.0, 6.0, 0.0]
    W[0, 5:9, 0] = 50.0  # a known hypothesis's W is not tabled
    d = {"W": W, "truth": np.array([[0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0]]),
         "z": np.array([[0] * 9 + [1] * 3]),
         "samples": np.array([[150] * 5 + [50] + [150] * 6]),
         "disagreement": np.array([[0.1] * 4 + [0.2, 0.2, 0.8, 0.3, 0.3, 0.1, 2.0, 2.0]])}
    rows = closed_trace.moves(cfg, d, 0.5).splitlines()
    assert "disagreement < 0.5" in rows[0] and len(rows) == 4
    assert rows[2] == "| 0 | 4 | 0 -> 1 | 2, 1 | +5.00, -2.00 | 1.00, 0.00 |"
    assert rows[3] == "| 0 | 10 | 1 -> 0 | 0, 0 | -, - | -, - |"


def test_the_closed_trace_scores_its_switches_as_the_run_summary_does(tmp_path):
    """Healthy 8 steps, the leg failure 8, healthy 20 (episodes of 2 steps: a switch more than 10
    steps after the last change is a false alarm). The trace's z moves a step after the switching
    transition: a new context logged at step 9 (delay 1, right), context 0 recalled at 17 (delay 1,
    right), then context 1 at 30 (14 steps after the change: a false alarm)."""
    from benchmarks import closed_trace
    (tmp_path / "s.yaml").write_text(
        "name: s\nalgorithms: [game_mbcd]\nseeds: 1\nsteps: 36\ncontexts:\n"
        "  - {type: stationary, duration: 8}\n  - {type: stationary, duration: 8, leg_factor: 0.0}\n"
        "  - {type: stationary, duration: 20, leg_factor: 1.0}\n")
    study, cfg = closed_trace.study_config(str(tmp_path / "s.yaml"), "tiny", {"env": {"episode_length": 2}, "metrics_block": 1})
    z = np.array([[0] * 10 + [1] * 8 + [0] * 13 + [1] * 5])
    ret = -np.arange(18.0)[None]
    d = {"z": z, "truth": np.array([[0] * 8 + [1] * 8 + [0] * 20]), "ret": ret}
    episodes, events = closed_trace.trace_results(cfg, d, 0)
    assert events["step"].tolist() == [9, 17, 30] and events["was_new"].tolist() == [True, False, False]
    contexts = closed_trace.study_true_contexts(study)
    assert [(c["start"], c["end"], c["truth_id"]) for c in contexts] == [(0, 8, 0), (8, 16, 1), (16, 36, 0)]
    assert episodes["n_contexts"].tolist()[-1] == 2
    rows = closed_trace.detections(study, cfg, d).splitlines()
    auc, final = ret.sum(), ret[0, -5:].mean()
    assert rows[2] == f"| 0 | 1, 1 | 2 of 2 | 1 | 0 | 2 | {auc:,.0f} | {final:,.0f} |"


def test_per_step_joins_a_chunks_episodes_and_drops_the_padding_runs():
    """[runs 3 (the last a padding copy), episodes 2, steps 3, 2] -> [2, 6, 2], each run's steps in
    order: run r's value at episode e, step j is 100 r + 10 e + j."""
    r, e, j = np.meshgrid(np.arange(3), np.arange(2), np.arange(3), indexing="ij")
    x = np.stack([100 * r + 10 * e + j] * 2, axis=-1)
    out = detector.per_step({"x": x, "z": x[..., 0]}, 2)
    want = np.array([[100 * run + 10 * ep + st for ep in range(2) for st in range(3)] for run in range(2)])
    np.testing.assert_array_equal(out["z"], want)
    np.testing.assert_array_equal(out["x"], np.stack([want] * 2, axis=-1))
