"""Results analysis on a synthetic results directory built from known formulas."""
import json
import math

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from gmbcd_jax.experiments import analysis

L = 100  # episode length
CONTEXTS = [  # c3 recurs c0 (same truth id); the drift has its own id
    dict(type=t, duration=n, leg_factor=f, target_velocity=1.5, wind=0.0, start=s, truth_id=i)
    for t, n, f, s, i in (("stationary", 2000, 1.0, 0, 0), ("stationary", 1500, 0.0, 2000, 1),
                          ("drift", 1000, 1.0, 3500, 2), ("stationary", 1500, 1.0, 4500, 0))]
SEEDS = {"game_mbcd": [0, 1, 2, 3], "pal": [0, 1]}
R = [4, 5, 6, 20]  # recovery length (episodes) after the abrupt change, per seed
EPISODES = np.arange(60)
T_END = L * (EPISODES + 1)


def returns(seed, shift=0.0):
    e = EPISODES
    r = np.empty(60)
    r[:20] = 100 + 10 * seed + 2 * (e[:20] % 2)
    pre1 = 101.2 + 10 * seed  # mean of episodes 15..19 (three odd ones)
    i = e[20:35] - 20
    r[20:35] = pre1 - (50 + 5 * seed) * np.maximum(0.0, 1 - i / R[seed])
    r[35:45] = 80 + 10 * seed - 3 * (e[35:45] - 35)
    r[45:] = 120 + 10 * seed + (e[45:] - 45)
    return r + shift


def events(seed):
    """(step, source, target, was_new, full) rows; the comments give each row's expected role."""
    o = 10 * seed
    return [(1000 + o, 0, 1, True, False),   # false alarm (before the first change)
            (1100 + o, 1, 0, False, False),  # false alarm
            (2150 + o, 0, 2, True, False),   # detects the abrupt change: delay 150 + o
            (2300 + o, 2, 2, False, True),   # full-library refusal, not a switch
            (2400 + o, 2, 1, False, False),  # within the window after 2000: attributed
            (4100 + o, 1, 3, True, False),   # detects the drift start: delay 600 + o (> window)
            (4300 + o, 3, 4, True, False),   # inside the drift, past the window: drift switch
            (4600 + o, 4, 0, False, False),  # detects the drift end: delay 100 + o, a recall
            (5800 + o, 0, 2, False, False)]  # false alarm (1300 after the last change)


def truth_at(t):
    return [c["truth_id"] for c in CONTEXTS if c["start"] <= t][-1]


def write_results(d, with_loglik=True):
    d.mkdir(parents=True, exist_ok=True)
    exp = {"name": "synthetic", "algorithms": ["game_mbcd", "pal"], "seeds": [0, 1, 2, 3],
           "steps": 6000, "preset": "tiny", "episode_length": L, "contexts": CONTEXTS}
    (d / "experiment.json").write_text(json.dumps(exp))
    ep, ctx, ev, ll = [], [], [], []
    blocks = np.arange(50, 6001, 50)
    for alg, seeds in SEEDS.items():
        for s in seeds:
            rows = events(s) if alg == "game_mbcd" else []
            new_steps = np.array([r[0] for r in rows if r[3]])
            n_ctx = 1 + (new_steps[None, :] < T_END[:, None]).sum(1) if len(rows) else np.ones(60, int)
            ret = returns(s, 0.0 if alg == "game_mbcd" else -20.0)
            for e in EPISODES:
                ep.append({"algorithm": alg, "seed": s, "episode": e, "t_end": T_END[e], "return": ret[e],
                           "mean_abs_vel_err": 0.5, "max_W": 1.0, "n_contexts": n_ctx[e],
                           "n_switches": sum(T_END[e] - L <= r[0] < T_END[e] for r in rows),
                           "nonfinite": int(alg == "pal" and e == 3)})
            sw = [r for r in rows if r[1] != r[2]]
            for t in blocks:
                live = [r[2] for r in sw if r[0] < t]
                ctx.append({"algorithm": alg, "seed": s, "t_end": t, "detected": live[-1] if live else 0,
                            "truth": truth_at(t - 1)})
            ev += [dict(zip(("step", "source", "target", "was_new", "full"), r), algorithm=alg, seed=s)
                   for r in rows]
            slope = 2.0 if alg == "game_mbcd" else -1.0  # per 200-step batch
            for m in range(3):
                for b in range(10):
                    ll.append({"algorithm": alg, "seed": s, "member": m, "batch_start": 3500 + 200 * b,
                               "batch_end": 3700 + 200 * b, "mean_loglik": slope * b + 0.5 * m + 0.1 * s})
    pd.DataFrame(ep).to_csv(d / "episodes.csv", index=False)
    pd.DataFrame(ctx).to_csv(d / "contexts.csv", index=False)
    pd.DataFrame(ev, columns=list(analysis.COLUMNS["events.csv"])).to_csv(d / "events.csv", index=False)
    if with_loglik:
        pd.DataFrame(ll).to_csv(d / "loglik.csv", index=False)
    (d / "keep.txt").write_text("untouched")
    return d


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    d = write_results(tmp_path_factory.mktemp("results") / "synthetic")
    return d, analysis.write_all(d)


def test_every_output_is_written_with_its_keys(written):
    d, paths = written
    names = sorted(p.name for p in paths)
    assert names == ["loglik.png", "returns.png", "summary.json", "summary.md"]
    assert (d / "keep.txt").read_text() == "untouched"
    for png in ("returns.png", "loglik.png"):
        with Image.open(d / png) as im:
            assert im.format == "PNG" and im.size == (1000, 700)
    s = json.loads((d / "summary.json").read_text())
    assert {"name", "contexts", "changes", "true_distinct_contexts", "algorithms", "per_seed",
            "definitions", "parameters"} <= set(s)
    assert list(s["algorithms"]) == ["game_mbcd", "pal"]
    keys = {"n_seeds", "has_detector", "mean_return_per_context", "pre_change_level", "drop",
            "recovery_steps", "final_return", "auc", "detection_delay", "new_at_detection", "handled_right",
            "handled_right_share",
            "false_alarms", "switches_after_detection", "drift_switches", "full_refusals", "contexts_created",
            "loglik_slope"}
    for a in s["algorithms"].values():
        assert keys <= set(a)
        assert len(a["mean_return_per_context"]) == 4 and len(a["drop"]) == 3
        assert a["steps_run"] == 6000
    md = (d / "summary.md").read_text()
    for title in ("Mean return per true context", "Drop at each change", "Final return",
                  "Detection delay", "Detection: false alarms",
                  "Rollout-model log-likelihood", "Health", "Definitions"):
        assert f"## {title}" in md
    assert "not recovered" in md and "n/a (no detector)" in md


def test_change_points_and_episode_contexts():
    cs = analysis.true_contexts({"contexts": CONTEXTS})
    ch = analysis.change_points(cs)
    assert [(c["step"], c["kind"], c["post_end"]) for c in ch] == \
        [(2000, "abrupt", 3500), (3500, "drift_start", 4500), (4500, "drift_end", 6000)]
    assert analysis.distinct_stationary(cs) == 2
    # an episode ending at 2000 covers steps 1900..1999: still the first context
    np.testing.assert_array_equal(analysis.episode_context(np.array([100, 2000, 2100, 4500, 6000]), cs),
                                  [0, 0, 1, 2, 3])


def test_return_metrics_match_recomputation(written):
    d, _ = written
    s = json.loads((d / "summary.json").read_text())
    for alg, seeds in SEEDS.items():
        for seed in seeds:
            r = returns(seed, 0.0 if alg == "game_mbcd" else -20.0)
            got = s["per_seed"][alg][str(seed)]
            np.testing.assert_allclose(got["mean_return_per_context"],
                                       [r[:20].mean(), r[20:35].mean(), r[35:45].mean(), r[45:].mean()])
            # change at 2000: pre = episodes 15..19, min over episodes 20..29 (i = 0)
            pre = [r[15:20].mean(), r[30:35].mean(), r[40:45].mean()]
            np.testing.assert_allclose(got["pre_change_level"], pre)
            drop = [pre[0] - r[20:30].min(), pre[1] - r[35:45].min(), pre[2] - r[45:55].min()]
            np.testing.assert_allclose(got["drop"], drop)
            np.testing.assert_allclose(got["drop"][0], 50 + 5 * seed)
            np.testing.assert_allclose(got["drop"][2], -61.0)
            # by hand: 90% regained at i = ceil(0.9 R), episode 20 + i ends at 2000 + 100 (i + 1)
            rec0 = [500.0, 600.0, 700.0, None][seed]
            assert got["recovery_steps"] == [rec0, None, 100.0]
            assert got["final_return"] == pytest.approx(r[-5:].mean())
            assert got["auc"] == pytest.approx(r.sum())
    g = s["algorithms"]["game_mbcd"]
    assert g["recovery_steps"][0] == {"mean": 600.0, "std": pytest.approx(math.sqrt(20000 / 3)), "n": 3}
    assert g["recovery_steps"][1] == {"mean": None, "std": None, "n": 0}
    drops = np.array([50.0, 55.0, 60.0, 65.0])
    assert g["drop"][0] == {"mean": pytest.approx(drops.mean()), "std": pytest.approx(drops.std()), "n": 4}
    assert s["algorithms"]["pal"]["n_seeds"] == 2
    assert s["algorithms"]["pal"]["nonfinite_episodes"]["mean"] == 1.0


def test_detection_metrics_match_hand_count(written):
    d, _ = written
    s = json.loads((d / "summary.json").read_text())
    assert s["parameters"]["window"] == 5 * L and s["true_distinct_contexts"] == 2
    for seed in SEEDS["game_mbcd"]:
        got = s["per_seed"]["game_mbcd"][str(seed)]
        o = 10 * seed
        assert got["detection_delay"] == [150.0 + o, 600.0 + o, 100.0 + o]
        assert got["new_at_detection"] == [1.0, 1.0, 0.0]
        counts = [got[k] for k in ("n_switches", "false_alarms", "switches_after_detection",
                                   "drift_switches", "full_refusals")]
        assert counts == [8, 3, 1, 1, 1]  # after detection: the switch at 2400 + o
        assert got["contexts_created"] == 5
    g, p = s["algorithms"]["game_mbcd"], s["algorithms"]["pal"]
    assert g["detection_delay"][0]["mean"] == pytest.approx(165.0)
    assert g["false_alarms"] == {"mean": 3.0, "std": 0.0, "n": 4}
    assert not p["has_detector"] and g["has_detector"]
    assert p["detection_delay"][0]["n"] == 0 and p["false_alarms"]["mean"] == 0.0
    assert g["handled_right"][0]["n"] == 4 and p["handled_right"][0]["n"] == 0  # not judged: no detector
    assert p["handled_right_share"]["mean"] is None
    assert p["contexts_created"]["mean"] == 1.0


def test_right_context_on_first_visits_and_revisits(written):
    d, _ = written
    s = json.loads((d / "summary.json").read_text())
    for seed in SEEDS["game_mbcd"]:  # the abrupt change opens a new context 150 + 10 seed steps late
        got = s["per_seed"]["game_mbcd"][str(seed)]
        assert got["handled_right"] == [1.0, None, None] and got["handled_right_share"] == 1.0
    # truth ids A B A C B A; one case per change, by hand
    cycle = analysis.true_contexts({"contexts": [
        dict(type="stationary", duration=1000, start=1000 * i, truth_id=t) for i, t in enumerate((0, 1, 0, 2, 1, 0))]})
    rows = [(1100, 0, 1, True),   # B first visit, new after 100 steps: right, prompt
            (2300, 1, 0, False),  # A revisit, context 0 recalled after 300 steps: right, late
            (3050, 0, 1, False),  # C first visit, B's context recalled: wrong
            (4050, 1, 2, True),   # B revisit, a new context: wrong
            (4500, 2, 1, False)]  # 500 after 4000: past the window (500); A (5000) is never detected
    ev = pd.DataFrame(rows, columns=["step", "source", "target", "was_new"]).assign(full=False)
    ep = pd.DataFrame({"t_end": np.arange(100, 6001, 100), "return": 0.0, "n_contexts": 3})
    got = analysis.run_metrics(ep, ev, cycle, window=500)
    np.testing.assert_allclose(got["detection_delay"], [100, 300, 50, 50, np.nan])
    assert got["handled_right"] == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert got["handled_right_share"] == pytest.approx(1 / 5)
    assert (got["false_alarms"], got["switches_after_detection"]) == (1, 0)  # 4500: the window's end
    # a recall that does not hold: A's revisit recalled at 2100, then three flips to B and back
    # inside the window (none a false alarm), and one past it (a false alarm)
    flips = pd.DataFrame([(1100, 0, 1, True), (2100, 1, 0, False), (2200, 0, 1, False), (2250, 1, 0, False),
                          (2300, 0, 1, False), (2600, 1, 0, False)],
                         columns=["step", "source", "target", "was_new"]).assign(full=False)
    got = analysis.run_metrics(ep, flips, cycle, window=500)
    assert (got["false_alarms"], got["switches_after_detection"], got["handled_right"][1]) == (1, 3, 1.0)
    right = [analysis.right_context(c, i, ev["target"].to_numpy(), ev["was_new"].to_numpy(), {0: 0, 1: 1, 2: 1}, cycle)
             for c, i in zip(analysis.change_points(cycle), (0, 1, 2, 3, -1))]
    assert right == [1.0, 1.0, 0.0, 0.0, 0.0]  # the recall after 300 steps is right, but late
    assert analysis.slot_truths(ev["step"].to_numpy(), ev["target"].to_numpy(), ev["was_new"].to_numpy(),
                                cycle) == {0: 0, 1: 1, 2: 1}


def test_revisits_follow_a_recycled_slot_and_unreached_changes_are_not_judged():
    # truth ids A B A B C; k_max 2 under recycle_lru: C reuses slot 0, which held A until then
    abab = analysis.true_contexts({"contexts": [
        dict(type="stationary", duration=1000, start=1000 * i, truth_id=t) for i, t in enumerate((0, 1, 0, 1, 2))]})
    rows = [(1100, 0, 1, True), (2100, 1, 0, False), (3100, 0, 1, False), (4100, 1, 0, True)]
    ev = pd.DataFrame(rows, columns=["step", "source", "target", "was_new"]).assign(full=False)
    ep = pd.DataFrame({"t_end": np.arange(100, 5001, 100), "return": 0.0, "n_contexts": 2})
    got = analysis.run_metrics(ep, ev, abab, window=500)
    assert got["handled_right"] == [1.0, 1.0, 1.0, 1.0]  # A's revisit at 2000 recalled slot 0 while A's
    args = ev["step"].to_numpy(), ev["target"].to_numpy(), ev["was_new"].to_numpy(), abab
    assert analysis.slot_truths(*args, 1) == {0: 0, 1: 1} and analysis.slot_truths(*args) == {0: 2, 1: 1}
    # a run cut at 3150: the change at 3000 is 150 steps old, the one at 4000 unreached
    cut = analysis.run_metrics(ep[ep["t_end"] <= 3150], ev[ev["step"] < 3150], abab, window=500)
    assert cut["handled_right"][:2] == [1.0, 1.0] and all(math.isnan(h) for h in cut["handled_right"][2:])
    assert cut["handled_right_share"] == 1.0
    assert analysis.run_metrics(ep[ep["t_end"] <= 3200], ev, abab, window=500)["handled_right"][2] == 1.0
    # nothing of the unreached change is reported, not even the last figures before the cut
    assert not math.isnan(cut["pre_change_level"][2]) and not math.isnan(cut["drop"][2])
    for key in ("pre_change_level", "drop", "recovery_steps", "eval_before_change"):
        assert math.isnan(cut[key][3]), key


def _cut_by_hand(d, cut, steps, last_event, **experiment):
    """A copy of results folder d with rows up to steps (events up to last_event) and experiment.json
    updated by `experiment`."""
    cut.mkdir()
    (cut / "experiment.json").write_text(json.dumps({**json.loads((d / "experiment.json").read_text()),
                                                     **experiment}))
    for f in d.glob("*.csv"):
        df = pd.read_csv(f)
        column = "step" if f.name == "events.csv" else ("t_end" if "t_end" in df.columns else "batch_end")
        df[df[column] <= (last_event if column == "step" else steps)].to_csv(cut / f.name, index=False)
    return cut


def test_an_incomplete_run_reads_not_reached_at_the_changes_it_did_not_reach(written, tmp_path):
    d, _ = written
    cut = _cut_by_hand(d, tmp_path / "cut", 3000, last_event=3000)  # changes at 2000 (reached), 3500, 4500
    s = analysis.summarize(cut)
    g = s["algorithms"]["game_mbcd"]
    assert g["steps_run"] == 3000 and g["drop"][0]["mean"] is not None
    assert all(g[key][j]["mean"] is None for key in ("pre_change_level", "drop", "eval_before_change")
               for j in (1, 2))
    md = (cut / "summary.md").read_text()
    assert "**Incomplete runs** (steps reached by every seed): game_mbcd 3000, pal 3000 of 6000" in md
    rows = [line for line in md.splitlines() if line.startswith("| drift") or line.startswith("| abrupt")]
    assert rows and all(("not reached" in r) == (" @ 2000 " not in r) for r in rows)
    assert all("not detected" not in r and "not recovered" not in r for r in rows if " @ 2000 " not in r)


def test_events_past_max_events_are_reported(written, tmp_path):
    d, _ = written
    assert all(r["events_not_stored"] == 0 for r in json.loads((d / "summary.json").read_text())
               ["per_seed"]["game_mbcd"].values())
    cut = tmp_path / "cut"
    cut.mkdir()
    for f in d.glob("*.csv"):
        (cut / f.name).write_bytes(f.read_bytes())
    (cut / "experiment.json").write_bytes((d / "experiment.json").read_bytes())
    ev = pd.read_csv(cut / "events.csv")
    last = ev.index[(ev["algorithm"] == "game_mbcd") & (ev["seed"] == 1)][-1]
    ev.drop(index=last).to_csv(cut / "events.csv", index=False)  # seed 1's false alarm at 5810 lost
    s = analysis.summarize(cut)
    assert s["per_seed"]["game_mbcd"]["1"]["events_not_stored"] == 1
    assert s["per_seed"]["game_mbcd"]["1"]["false_alarms"] == 2  # the stored ones: 3 - 1
    assert "**Events not stored** (logged past max_events): game_mbcd seed 1 1;" in analysis.markdown(s)
    assert "Events not stored" not in (d / "summary.md").read_text()


def test_window_and_loglik_slope(written, tmp_path):
    d, _ = written
    s = json.loads((d / "summary.json").read_text())
    assert s["algorithms"]["game_mbcd"]["loglik_slope"]["mean"] == pytest.approx(10.0)  # 2 per 200 steps
    assert s["algorithms"]["pal"]["loglik_slope"]["mean"] == pytest.approx(-5.0)
    # a window of 300 steps: the switch 400 + o after the abrupt change becomes a false alarm
    narrow = analysis.summary_from(analysis.load_results(d), window=300)
    assert narrow["per_seed"]["game_mbcd"]["0"]["false_alarms"] == 4


def test_without_loglik_and_bad_columns(tmp_path):
    d = write_results(tmp_path / "r", with_loglik=False)
    assert [p.name for p in analysis.plot_all(d)] == ["returns.png"]
    assert "loglik_slope" not in analysis.summarize(d)["algorithms"]["game_mbcd"]
    pd.DataFrame(columns=list(analysis.COLUMNS["events.csv"])).to_csv(d / "events.csv", index=False)
    g = analysis.summarize(d)["algorithms"]["game_mbcd"]  # header-only events.csv: no switches
    assert g["false_alarms"]["mean"] == 0.0 and g["detection_delay"][0]["n"] == 0
    pd.read_csv(d / "contexts.csv").drop(columns="detected").to_csv(d / "contexts.csv", index=False)
    with pytest.raises(ValueError, match="detected"):
        analysis.load_results(d)
    pd.read_csv(d / "events.csv").drop(columns="target").to_csv(d / "events.csv", index=False)
    with pytest.raises(ValueError, match="target"):
        analysis.load_results(d)


def test_results_steps_summarizes_every_run_at_one_horizon(written, tmp_path, capsys):
    """`results NAME --steps 2400 --out DIR`: DIR holds the first 2400 steps of every run (episodes
    ending by then, events and context blocks before: seed 0's switch at step 2400 is past it), and
    its summary is that of the tables cut by hand; NAME's summary stays; a --steps off the episode
    grid or not below the run's (or the cut's) steps, and an --out that is NAME or not empty, are refused."""
    from gmbcd_jax import cli
    d, _ = written
    before = (d / "summary.md").read_bytes()
    out = tmp_path / "at2400"
    assert cli.main(["results", str(d), "--steps", "2400", "--out", str(out)]) == 0
    ref = _cut_by_hand(d, tmp_path / "ref", 2400, last_event=2399, cut_steps=2400)
    events = pd.read_csv(d / "events.csv")
    assert ((events["seed"] == 0) & (events["step"] == 2400)).any()  # the boundary case arose
    got = json.loads((out / "summary.json").read_text())
    assert got == json.loads(json.dumps(analysis.summarize(ref)))
    assert pd.read_csv(out / "events.csv")["step"].max() < 2400
    for s in SEEDS["game_mbcd"]:  # AUC: the returns of the 24 episodes ending by step 2400
        assert got["per_seed"]["game_mbcd"][str(s)]["auc"] == pytest.approx(returns(s)[:24].sum())
    md = (out / "summary.md").read_text()
    assert "**Cut at 2400 steps** of 6000" in md and "Incomplete runs" not in md
    assert (out / "returns.png").exists() and (d / "summary.md").read_bytes() == before
    capsys.readouterr()
    for args, field in ((["--steps", "2450", "--out", str(tmp_path / "a")], "--steps"),
                        (["--steps", "6000", "--out", str(tmp_path / "b")], "--steps"),
                        (["--steps", "2400", "--out", str(d)], "--out"),
                        (["--steps", "2400", "--out", str(out)], "--out"),
                        (["--steps", "2400"], "--out")):
        assert cli.main(["results", str(d)] + args) == 2
        assert capsys.readouterr().err.startswith(f"error: {field}=")
    assert cli.main(["results", str(out), "--steps", "3000", "--out", str(tmp_path / "c")]) == 2  # past the cut
    assert capsys.readouterr().err.startswith("error: --steps=3000 is invalid: a multiple of the episode "
                                              "length (100) below the run's 2400 steps")
    assert not any((tmp_path / x).exists() for x in "abc")


def test_compare_puts_two_algorithms_runs_side_by_side_with_welchs_t(written, tmp_path, capsys):
    """`compare DIR:game_mbcd DIR:pal`: per measure each side's mean ± population std over seeds, the
    difference and Welch's t with its two-sided p, as numpy's float64 formula (Welch-Satterthwaite
    degrees of freedom) gives them on the synthetic returns; pal's detection measures '—' (no
    detector); the counts of changes handled right, false alarms and switches after detection.
    Refused, naming the argument: runs of another length, a folder without a summary, an ALGO not in
    the folder, and no ALGO where the folder holds two."""
    from scipy import stats
    from gmbcd_jax import cli
    d, _ = written
    assert cli.main(["compare", f"{d}:game_mbcd", f"{d}:pal"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {r[0]: r[1:] for r in ([c.strip() for c in line.strip("|").split("|")]
                                  for line in out if line.startswith("| ") and "measure" not in line)}
    # events()'s comments: the abrupt change found 150-180 steps after it by a new context on every
    # seed (the drift's changes are not scored), 3 false alarms and 1 switch after detection a seed
    assert out[-2:] == ["A: right ≤ 200 steps per change: 4, -, - of 4 (4 of 4); runs with a false alarm: "
                        "4 (12); runs with switches after detection: 4 (4).", "B: no detector."]
    for measure, f in (("auc", np.sum), ("final_return", lambda r: r[-5:].mean())):
        a = np.array([f(returns(s)) for s in SEEDS["game_mbcd"]], np.float64)
        b = np.array([f(returns(s, -20.0)) for s in SEEDS["pal"]], np.float64)
        va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
        t = (a.mean() - b.mean()) / np.sqrt(va + vb)
        df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
        assert rows[measure] == [f"{a.mean():.1f} ± {a.std():.1f}", f"{b.mean():.1f} ± {b.std():.1f}",
                                 f"{a.mean() - b.mean():.1f}", f"{t:.2f}", f"{2 * stats.t.sf(abs(t), df):.2g}"]
    assert rows["false_alarms"] == ["3.0 ± 0.0", "—", "—", "—", "—"]
    short = tmp_path / "short"
    short.mkdir()
    summary = json.loads((d / "summary.json").read_text())
    summary["algorithms"]["pal"]["steps_run"] = 5000
    (short / "summary.json").write_text(json.dumps(summary))
    for args, field in (([f"{d}:game_mbcd", f"{short}:pal"], "B"), ([str(tmp_path / "none"), f"{d}:pal"], "A"),
                        ([f"{d}:sac", f"{d}:pal"], "A"), ([str(d), f"{d}:pal"], "A")):
        assert cli.main(["compare"] + args) == 2
        assert capsys.readouterr().err.startswith(f"error: {field}=")
