"""The end-to-end trainer on the tiny preset (Algorithm 4, baselines, schedule, vmap, resume)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from benchmarks.detector import RECALL_CONTEXTS as RECUR, RECALL_SETTINGS as DETECT
from gmbcd_jax.config import make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.trainer import runner
from gmbcd_jax.trainer.train import schedule_value

EP = 100  # tiny preset episode length
# The recall scenario and detector settings of benchmarks/detector.py (its "recall" family):
# v_target jumps 1.5 -> 3.0 (the thesis's abrupt_vel jump, a reward change only), then comes back;
# the first 1000 steps after min_steps are a stationary stretch as long as the changed one.
# These 2 x 32 x 32 models are too uncertain for the public code's gate and floor: their members'
# spread is above 0.5 once the change moves the states, and their variance puts the "new"
# Gaussian's density below 1e-8. Here W moves while the spread is below 4 (above it on the worst
# steps of a young context's model; at most 4-7 in context 0's stationary stretch), without the
# floor single steps meet log-ratios in the hundreds, which llr_clip = 10 bounds (no switch in
# fewer than h / 10 = 10 steps), and "new" pays new_cost = 3 nats a step. Contexts 0 and 1 differ
# in the reward only: shared_block = 2 scores a known context's block by the live model where the
# two predict alike, so the older context's better-fitted dynamics do not win a young context's
# data. RECALL_SEEDS run with the per-block "new" hypothesis, JOINT_SEEDS in the same batch with the
# public code's joint one, which does not see this reward change within DELAY steps. Measured by
# replaying the detector over 16 seeds of this run with perfect detection (docs/RESULTS.md,
# "Detection"): the jump opened a new context after 10-17 steps and the return recalled context 0
# within 10 steps with no other switch on 16 of 16 seeds for every shared_block in [1, 3], gate in
# [3, 5] and h of 60 or 100 (15 of 16 without shared_block at this gate).
JUMP, BACK, DELAY = 1700, 2700, 20  # change points and the detection delay allowed
RECALL_SEEDS, JOINT_SEEDS = (0, 1, 2, 3), (0, 1)


def _rows(path):
    import csv
    with open(path) as f:
        return list(csv.DictReader(f))


def _joint_for_last(n_joint):
    """tune for runner.run: the last n_joint runs use new_shift = joint (a traced flag)."""
    def tune(p):
        per_block = p.cusum.per_block.at[-n_joint:].set(False)
        return p.replace(cusum=p.cusum.replace(per_block=per_block))
    return tune


@pytest.fixture(scope="module")
def recur_run(tmp_path_factory):
    cfg = make_config("game_mbcd", "tiny", DETECT)
    out = tmp_path_factory.mktemp("recur")
    dirs = [str(out / "per_block")] * len(RECALL_SEEDS) + [str(out / "joint")] * len(JOINT_SEEDS)
    res = runner.run(cfg, schedules.from_contexts(RECUR), RECALL_SEEDS + JOINT_SEEDS, str(out),
                     progress=False, run_dirs=dirs, tune=_joint_for_last(len(JOINT_SEEDS)))
    return cfg, res, out / "per_block"


def _switches(out, seed):
    return [e for e in _rows(out / "events.csv") if e["seed"] == str(seed) and e["full"] == "0"]


def _moves(out, seed):
    """(step, target slot, was_new) of each switch of one seed."""
    return [(int(e["step"]), int(e["target"]), int(e["was_new"])) for e in _switches(out, seed)]


def test_game_mbcd_detects_the_reward_change_by_a_new_context(recur_run):
    """On every seed, no switch in the stationary stretch before the target-velocity jump, and the
    jump opens a new context within DELAY steps."""
    cfg, res, out = recur_run
    for seed in RECALL_SEEDS:
        got = _moves(out, seed)
        assert got and JUMP <= got[0][0] < JUMP + DELAY and got[0][1:] == (1, 1), f"seed {seed}: {got}"


def test_game_mbcd_recalls_context_0_and_it_holds(recur_run):
    """On every seed, the jump back recalls context 0 within DELAY steps and it holds: no other
    switch among the two contexts after the recall."""
    cfg, res, out = recur_run
    for seed in RECALL_SEEDS:
        got = _moves(out, seed)
        assert len(got) == 2, f"seed {seed}: switches {got}"
        assert BACK <= got[1][0] < BACK + DELAY and got[1][1:] == (0, 0), f"seed {seed}: {got}"
    assert np.asarray(res.state.lib.n_contexts)[:len(RECALL_SEEDS)].tolist() == [2] * len(RECALL_SEEDS)


def test_joint_new_hypothesis_misses_the_reward_change(recur_run):
    """The same runs under the public code's joint "new" hypothesis (same batch, same models until
    the jump): a change of the reward alone is not detected within DELAY steps."""
    cfg, res, out = recur_run
    for seed in JOINT_SEEDS:
        early = [e for e in _switches(out.parent / "joint", seed) if JUMP <= int(e["step"]) < JUMP + DELAY]
        assert not early, f"joint seed {seed}: {early}"


def test_warm_up_horizon_ramp_and_sim_rows_follow_the_schedule(recur_run):
    """In the recur run's compiled chunk (every setting here is traced), two runs of seed 0 that
    differ only in learning_starts and random_steps: uniform random actions for the first 100
    steps in both, no SAC step before learning_starts nor during the random steps (run 1: the
    first training step, at 100, has none), and the M2AC horizon and D_sim rows at each training
    step as the public code's ramp puts them (numpy replay)."""
    cfg = recur_run[0]
    s = cfg.schedule
    batch = runner.BatchRun(cfg, schedules.from_contexts(RECUR), [0, 0])
    starts, randoms = (300, 0), (100, 150)
    params = batch.place(batch.params.replace(learning_starts=jnp.asarray(starts, jnp.int32),
                                              random_steps=jnp.asarray(randoms, jnp.int32)))
    state, m = batch.chunk(cfg.chunk_episodes)(batch.init(), params)
    f, eta, n_ep = s.f_values[0], s.eta_values[0], cfg.chunk_episodes
    train_steps = np.arange(f, n_ep * EP + 1, f)                     # global clock, no switch yet
    assert int(np.asarray(state.lib.n_switches).max()) == 0 and s.random_steps == min(randoms)
    for r, start in enumerate(starts):
        want = [round(eta * f) * sum(1 for t in train_steps if e * EP < t <= (e + 1) * EP
                                     and t >= max(start, randoms[r])) for e in range(n_ep)]
        assert np.asarray(m.n_sac_updates[r]).tolist() == want
    # horizon: floor(1 + (n - a) / (b - a) * (H - 1)) clipped to [1, H], from rollout_start on,
    # once the context holds learning_starts samples
    (a, b), h_max = s.horizon_ramp, cfg.m2ac.horizon
    for r, start in enumerate(starts):
        h = {t: int(np.clip(np.floor(1 + (t - a) / (b - a) * (h_max - 1)), 1, h_max))
             for t in train_steps if t >= s.rollout_start and t >= start}
        assert set(h.values()) == {1, h_max}                          # the ramp really ramps here
        for e in range(n_ep):
            hs = [v for t, v in h.items() if e * EP < t <= (e + 1) * EP]
            np.testing.assert_allclose(np.asarray(m.horizon[r, e]), np.mean(hs) if hs else 0.0)
        rows = sum(sum(cfg.m2ac.keep_counts[:v]) for v in h.values())
        np.testing.assert_array_equal(np.asarray(state.sim.count[r]), min(rows, s.sim_capacity))
    assert np.asarray(m.n_rollouts[0]).sum() < np.asarray(m.n_rollouts[1]).sum()  # run 0 waited
    # actions: the same uniform draws before random_steps whatever the policy, the policies after
    actions = np.asarray(state.lib.slots.data.data.action[:, 0, :n_ep * EP])   # [runs, t, act]
    early, late = actions[:, :s.random_steps], actions[:, max(starts) + 1:]
    np.testing.assert_array_equal(early[0], early[1])
    assert stats.kstest(early[0].ravel(), "uniform", args=(-1, 2)).pvalue > 1e-3
    assert np.abs(late[0] - late[1]).max() > 1e-3


def test_metrics_are_finite_and_work_follows_the_schedule(recur_run):
    cfg, res, out = recur_run
    rows = _rows(out / "episodes.csv")
    assert len(rows) == len(RECALL_SEEDS) * cfg.n_episodes
    for r in rows:
        evaluated = (int(r["episode"]) + 1) % cfg.eval_every == 0  # a deterministic episode
        for k, v in r.items():
            if k != "algorithm" and (evaluated or not k.startswith("eval_")):
                assert np.isfinite(float(v)), (k, v)
        assert r["nonfinite"] == "0" and (evaluated or r["eval_return"] == "nan")
    tot = jax.device_get(res.state.totals)
    # F = 100 on the global clock: a fit at every 100th step, switches or not
    steps = np.asarray(res.state.lib.slots.steps)          # [runs, K_max]
    f = cfg.schedule.f_values[0]
    for r in range(len(RECALL_SEEDS)):
        fits = tot["fits"][r]
        assert int(res.state.lib.n_switches[r]) >= 2 and fits == cfg.total_steps // f
        events = jax.tree.map(lambda x: np.asarray(x)[r], res.state.events)
        ref = _reference_schedule(cfg, events, cfg.total_steps)
        per_fit = round(cfg.schedule.eta_values[0] * f)
        assert ref["fits"].sum() == fits
        assert tot["sac_updates"][r] == ref["sac"].sum() < fits * per_fit  # new contexts wait again
        assert sum(int(x["n_fits"]) for x in rows if x["seed"] == str(r)) == fits
        assert steps[r].sum() <= cfg.total_steps


def test_learning_signal(tmp_path):
    """SAC on real data (the policy player alone, cheap enough for a CPU test) improves the return."""
    cfg = make_config("sac", "tiny", {
        "total_steps": 4000, "chunk_episodes": 10,
        "sac": {"hidden": [64, 64], "batch_size": 128, "init_alpha": 0.05, "lr": 1e-3},
        "schedule": {"f_values": [50], "eta_values": [4.0]}})
    runner.run(cfg, schedules.builtin("stationary", 4000), [0, 1], str(tmp_path), progress=False)
    rows = _rows(tmp_path / "episodes.csv")
    ret = np.array([[float(r["return"]) for r in rows if r["seed"] == s] for s in ("0", "1")])
    first, last = ret[:, :10].mean(), ret[:, -10:].mean()
    # the initial policy scores about -170 per 100-step episode; seen: about +20 after 40 episodes
    assert last > first + 10, (first, last)


# Detection on a hair trigger (h = 1, small gates) over contexts that alternate every episode:
# many new contexts, refusals of a full library and recalls.
SWITCHY = {"total_steps": 1000, "max_events": 1000, "schedule": {"f_values": [30]},
           "cusum": {"h": 1.0, "delta": 3.0, "min_steps": 10, "disagreement_gate": 1e6, "density_floor": 0.0,
                     "n_drop": 0, "k_max": 3}}
ALTERNATING = [{"duration": EP, "target_velocity": 1.5 if i % 2 == 0 else 3.0,
                "leg_factor": 1.0 if i % 2 == 0 else 0.0} for i in range(10)]
# Two F and eta values, a new context's counter inside the first (F = 30 for its first 50 samples),
# rollouts from counter 280 and a horizon ramp over counters 260-400 (tiny: H = 2).
SCHEDULED = {"f_bounds": [300], "f_values": [30, 50], "eta_bounds": [300], "eta_values": [0.5, 0.2],
             "new_context_steps": 250, "rollout_start": 280, "learning_starts": 20,
             "horizon_ramp": [260, 400]}


def _reference_schedule(cfg, events, total: int) -> dict:
    """Per step, from a run's switch log (numpy, one run): model fits, rollouts and their horizon,
    SAC updates, and the live context's samples, as ScheduleConfig's rules put them."""
    s, k_max, horizon = cfg.schedule, cfg.k_max, cfg.m2ac.horizon
    n = int(events.n)
    moves = {int(t): (int(z), bool(new)) for t, z, new, full in
             zip(events.step[:n], events.target[:n], events.was_new[:n], events.full[:n]) if not full}
    value = lambda bounds, values, c: values[sum(c >= b for b in bounds)]
    a, b = s.horizon_ramp
    ramp = lambda c: horizon if b == 0 else int(np.clip(np.floor(1 + (c - a) / max(b - a, 1) * (horizon - 1)), 1, horizon))
    z, since, steps, start = 0, np.zeros(k_max, int), np.zeros(k_max, int), np.zeros(k_max, int)
    out = {k: np.zeros(total, int) for k in ("fits", "rollouts", "horizon", "sac", "live_steps")}
    for t in range(total):  # a slot is fresh (0 samples) until first live: "stay" never recycles
        recall = False
        if t in moves:
            z, new = moves[t]
            start[z] = s.new_context_steps if new else start[z]
            recall = not new
        since[z] += 1
        steps[z] += 1
        c, warm = start[z] + steps[z], steps[z] >= s.learning_starts
        out["live_steps"][t] = steps[z]
        f = value(s.f_bounds, s.f_values, c)
        due = ((t + 1) % f == 0 if s.clock == "global" else since[z] >= f) or (recall and s.train_on_recall)
        if due:
            out["fits"][t], since[z] = 1, 0
            if c >= s.rollout_start and warm:
                out["rollouts"][t], out["horizon"][t] = 1, ramp(c)
        period = s.sac_every if s.sac_every else f
        sac_due = (t + 1) % s.sac_every == 0 if s.sac_every else due
        if sac_due and warm and t + 1 >= s.random_steps:  # none during the random warm-up
            out["sac"][t] = round(float(np.float32(value(s.eta_bounds, s.eta_values, c)) * np.float32(period)))
    return out


def _context_clock_for_last(n):
    """tune for runner.run: the last n runs train on the context clock (a traced flag)."""
    return lambda p: p.replace(context_clock=p.context_clock.at[-n:].set(True))


@pytest.mark.parametrize("algo", ["game_mbcd", "mbcd"])
def test_training_periods_follow_the_schedule_across_switches(algo, tmp_path):
    """Under either clock the fits, rollouts (with their horizon) and SAC updates land where a
    numpy replay of the run's switch log puts them: a new context continues the schedule from
    new_context_steps (its first rollout as soon as it holds learning_starts samples), and mbcd
    trains at once on a recall. game_mbcd's batch runs seeds 0 and 1 on the global clock and again
    on the context clock: one compilation serves both."""
    scheduled = {k: v for k, v in SCHEDULED.items() if algo == "game_mbcd" or k != "new_context_steps"}
    cfg = make_config(algo, "tiny", {**SWITCHY, "schedule": {**SWITCHY["schedule"], **scheduled}})
    assert (cfg.schedule.new_context_steps, cfg.schedule.train_on_recall) == ((250, False) if algo == "game_mbcd" else (0, True))
    clocks = ["global", "global"] + (["context", "context"] if algo == "game_mbcd" else [])
    dirs = [str(tmp_path / c) for c in clocks]
    res = runner.run(cfg, schedules.from_contexts(ALTERNATING), [0, 1, 0, 1][:len(clocks)], str(tmp_path),
                     progress=False, run_dirs=dirs, tune=_context_clock_for_last(2) if algo == "game_mbcd" else None)
    per_ep = lambda x: list(x.reshape(-1, EP).sum(1))
    early, recalls, fits = [], [], {}
    for r, clock in enumerate(clocks):
        run_cfg = dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, clock=clock))
        events = jax.tree.map(lambda x: np.asarray(x)[r], res.state.events)
        n = int(events.n)
        assert n < cfg.max_events and int(events.was_new[:n].sum()) == cfg.k_max - 1
        ref = _reference_schedule(run_cfg, events, cfg.total_steps)
        mine = [x for x in _rows(tmp_path / clock / "episodes.csv") if x["seed"] == str(r % 2)]
        assert [int(x["n_fits"]) for x in mine] == per_ep(ref["fits"])
        assert [int(x["n_rollouts"]) for x in mine] == per_ep(ref["rollouts"])
        assert [int(x["n_sac_updates"]) for x in mine] == per_ep(ref["sac"])
        np.testing.assert_allclose([float(x["horizon"]) for x in mine],
                                   [h / max(k, 1) for h, k in zip(per_ep(ref["horizon"]), per_ep(ref["rollouts"]))],
                                   rtol=1e-6)
        fits[r] = np.flatnonzero(ref["fits"])
        first_new = int(events.step[np.flatnonzero(events.was_new[:n])[0]])
        early += [t for t in np.flatnonzero(ref["rollouts"]) if t >= first_new
                  and ref["live_steps"][t] < cfg.schedule.rollout_start]
        recalls += [int(t) for t, new, full in zip(events.step[:n], events.was_new[:n], events.full[:n])
                    if not new and not full]
        if algo == "mbcd":  # the recall rule moved fits: without it the replay disagrees
            off = _reference_schedule(dataclasses.replace(run_cfg, schedule=dataclasses.replace(
                run_cfg.schedule, train_on_recall=False)), events, cfg.total_steps)
            assert per_ep(off["fits"]) != per_ep(ref["fits"])
    assert recalls, "no recall happened"
    if algo == "game_mbcd":  # the situation arose: a new context rolled out from its first samples,
        assert early          # and the two clocks put the fits of some run at other steps
        assert any(not np.array_equal(fits[r], fits[r + 2]) for r in (0, 1))
    else:  # mbcd: a new context's fresh model waits for rollout_start samples; a recall fits at once
        assert not early


def test_schedule_value():
    b, v = jnp.array([250, 5000]), jnp.array([10, 100, 175])
    assert [int(schedule_value(b, v, n)) for n in (0, 249, 250, 4999, 5000, 10**6)] == [10, 10, 100, 100, 175, 175]
    assert int(schedule_value(jnp.zeros(0, jnp.int32), jnp.array([7]), 123)) == 7
    # the thesis preset at 45K context samples: Appendix B's final F = 500 and eta = 2
    s = make_config("game_mbcd").schedule
    at = lambda bounds, values, n: float(schedule_value(jnp.asarray(bounds), jnp.asarray(values, jnp.float32), n))
    assert (at(s.f_bounds, s.f_values, 45000), at(s.eta_bounds, s.eta_values, 45000)) == (500, 2)
    assert (at(s.f_bounds, s.f_values, 30000), at(s.eta_bounds, s.eta_values, 30000)) == (250, 10)


# mbcd as its public code trains SAC: eta updates every env step (sac_every = 1), here without
# switches (h out of reach) so that the live context's sample count is the step count.
BASELINES = {"mbcd": {"schedule": {"sac_every": 1, "eta_values": [2.0]}, "cusum": {"h": 1e9}},
             "pal": {}, "sac": {}}


@pytest.mark.parametrize("algo", ["mbcd", "pal", "sac"])
def test_baselines_run_end_to_end(algo, tmp_path):
    cfg = make_config(algo, "tiny", {"total_steps": 500, **BASELINES[algo]})
    res = runner.run(cfg, schedules.builtin("abrupt_vel", 500), [0], str(tmp_path), progress=False)
    rows = _rows(tmp_path / "episodes.csv")
    assert len(rows) == 5 and all(r["nonfinite"] == "0" for r in rows)
    assert all(np.isfinite(float(r["return"])) for r in rows)
    tot = jax.device_get(res.state.totals)
    assert tot["fits"][0] == (0 if algo == "sac" else 5)  # the global clock: every 100th step
    assert int(res.state.lib.n_switches[0]) == 0 and int(res.state.lib.n_contexts[0]) == 1
    # SAC steps: none before the context holds learning_starts samples, then eta per F (pal, sac:
    # at steps 100, 200, ...) or eta every step (mbcd: steps 100 .. 500)
    s = cfg.schedule
    if s.sac_every:
        want = [round(s.eta_values[0]) * sum(t >= s.learning_starts for t in range(e * EP + 1, (e + 1) * EP + 1))
                for e in range(5)]
    else:
        want = [round(s.eta_values[0] * s.f_values[0]) * ((e + 1) * EP >= s.learning_starts) for e in range(5)]
    assert [int(r["n_sac_updates"]) for r in rows] == want and sum(want) > 0


def test_vmapped_seeds_equal_separate_runs_and_resume_is_exact(tmp_path):
    """The trainer on MJX's physics (the accelerator default; the tiny preset's other tests use
    MuJoCo's C engine): vmapped seeds are independent, a resumed run is bit-exact."""
    cfg = make_config("game_mbcd", "tiny", {"total_steps": 600, "chunk_episodes": 2, "env": {"physics": "mjx"}})
    scn = schedules.builtin("abrupt_vel", 600)
    both = runner.run(cfg, scn, [0, 1], str(tmp_path / "both"), progress=False)
    part = runner.run(cfg, scn, [0, 1], str(tmp_path / "part"), progress=False, max_chunks=1)
    assert part.episodes_done == 2
    resumed = runner.run(cfg, scn, [0, 1], str(tmp_path / "part"), progress=False, resume=True)
    assert resumed.resumed_from == 2
    for a, b in zip(jax.tree.leaves(both.state), jax.tree.leaves(resumed.state)):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert _rows(tmp_path / "both" / "episodes.csv") == _rows(tmp_path / "part" / "episodes.csv")
    # runs in a batch are independent: seed 0 gives the same bits beside seed 1 or beside seed 7
    # (the batch-wide "is anyone due" decision never changes a run's own results). A batch of
    # another size compiles other kernels: float32 reassociation then grows through the chaotic
    # contact dynamics (tests/test_env.py shows the per-step agreement), so lanes are compared here.
    other = runner.run(cfg, scn, [0, 7], str(tmp_path / "other"), progress=False)
    lane0 = lambda d: [r for r in _rows(tmp_path / d / "episodes.csv") if r["seed"] == "0"]
    assert lane0("both") == lane0("other")
    seed7 = [r for r in _rows(tmp_path / "other" / "episodes.csv") if r["seed"] == "7"]
    assert [r["return"] for r in seed7] != [r["return"] for r in lane0("other")]
    del other
    # a different scenario of the same shape reuses the compiled chunk
    batch = runner.BatchRun(cfg, schedules.from_contexts([{"duration": 200}, {"duration": 400, "leg_factor": 0.0}]), [0, 1])
    chunk = batch.chunk(cfg.chunk_episodes)
    before = chunk._cache_size()
    chunk(batch.init(), batch.params)
    assert chunk._cache_size() == before == 1
