"""The end-to-end trainer on the tiny preset (Algorithm 4, baselines, schedule, vmap, resume)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from gmbcd_jax.config import make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.trainer import runner
from gmbcd_jax.trainer.train import schedule_value

EP = 100  # tiny preset episode length
# v_target jumps 1.5 -> 3.0 (the thesis's abrupt_vel jump, a reward change only), then comes back;
# the first 1000 steps after min_steps are a stationary stretch as long as the changed one.
# These 32 x 32 models are too uncertain for the public code's gate and floor: their members'
# spread is above 0.5 once the change moves the states, and their variance puts the "new"
# Gaussian's density below 1e-8, so neither is used here. With the per-block "new" hypothesis
# (cusum.new_shift) and h = 100, seeds 0-1 detected the jump after 3 and 5 steps and recalled
# context 0 after 5 and 4, while max W stayed below 20 in the stationary stretch.
RECUR = [{"duration": 1700}, {"duration": 1000, "target_velocity": 3.0},
         {"duration": 1000, "target_velocity": 1.5}]
JUMP, BACK, DELAY = 1700, 2700, 20  # change points and the detection delay allowed
DETECT = {"total_steps": 3700, "chunk_episodes": 5,
          "model": {"hidden": [32, 32]}, "fit": {"max_epochs": 30},
          "m2ac": {"n_starts": 256},
          "sac": {"hidden": [64, 64], "batch_size": 64, "init_alpha": 0.1},
          "schedule": {"eta_values": [2.0]},
          "cusum": {"min_steps": 700, "k_max": 3, "h": 100.0, "disagreement_gate": 1e6,
                    "density_floor": 0.0}}


def _rows(path):
    import csv
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def recur_run(tmp_path_factory):
    cfg = make_config("game_mbcd", "tiny", DETECT)
    out = tmp_path_factory.mktemp("recur")
    res = runner.run(cfg, schedules.from_contexts(RECUR), [0, 1], str(out), progress=False)
    return cfg, res, out


def test_game_mbcd_detects_the_change_and_recalls_context_0(recur_run):
    """A target-velocity jump opens a new context within DELAY steps, the jump back recalls context
    0 within DELAY steps, and the stationary stretch before (as long, gate open) raises no alarm."""
    cfg, res, out = recur_run
    events = _rows(out / "events.csv")
    for seed in ("0", "1"):
        ev = [e for e in events if e["seed"] == seed and e["full"] == "0"]
        assert ev, f"seed {seed}: no context switch"
        first = ev[0]
        assert JUMP <= int(first["step"]) < JUMP + DELAY and first["was_new"] == "1" and first["target"] == "1"
        back = [e for e in ev if int(e["step"]) >= BACK]
        assert back and back[0]["target"] == "0" and back[0]["was_new"] == "0"
        assert int(back[0]["step"]) < BACK + DELAY
        assert [int(e["step"]) for e in ev] == [int(first["step"]), int(back[0]["step"])]  # no other
    assert np.asarray(res.state.lib.n_contexts).tolist() == [2, 2]


def test_warm_up_horizon_ramp_and_sim_rows_follow_the_schedule(recur_run):
    """In the recur run's compiled chunk (every setting here is traced), two runs of seed 0 that
    differ only in learning_starts: uniform random actions for the first random_steps steps in
    both, no SAC step before learning_starts, and the M2AC horizon and D_sim rows at each training
    step as the public code's ramp puts them (numpy replay)."""
    cfg = recur_run[0]
    s = cfg.schedule
    batch = runner.BatchRun(cfg, schedules.from_contexts(RECUR), [0, 0])
    starts = (300, 0)
    params = batch.place(batch.params.replace(learning_starts=jnp.asarray(starts, jnp.int32)))
    state, m = batch.chunk(cfg.chunk_episodes)(batch.init(), params)
    f, eta, n_ep = s.f_values[0], s.eta_values[0], cfg.chunk_episodes
    train_steps = np.arange(f, n_ep * EP + 1, f)                     # global clock, no switch yet
    assert int(np.asarray(state.lib.n_switches).max()) == 0
    for r, start in enumerate(starts):
        want = [round(eta * f) * sum(1 for t in train_steps if e * EP < t <= (e + 1) * EP and t >= start)
                for e in range(n_ep)]
        assert np.asarray(m.n_sac_updates[r]).tolist() == want
    # horizon: floor(1 + (n - a) / (b - a) * (H - 1)) clipped to [1, H], from rollout_start on
    (a, b), h_max = s.horizon_ramp, cfg.m2ac.horizon
    h = {t: int(np.clip(np.floor(1 + (t - a) / (b - a) * (h_max - 1)), 1, h_max))
         for t in train_steps if t >= s.rollout_start}
    assert set(h.values()) == {1, h_max}                              # the ramp really ramps here
    for e in range(n_ep):
        hs = [v for t, v in h.items() if e * EP < t <= (e + 1) * EP]
        np.testing.assert_allclose(np.asarray(m.horizon[:, e]), np.mean(hs) if hs else 0.0)
    rows = sum(sum(cfg.m2ac.keep_counts[:v]) for v in h.values())
    np.testing.assert_array_equal(np.asarray(state.sim.count), min(rows, s.sim_capacity))
    # actions: the same uniform draws before random_steps whatever the policy, the policies after
    actions = np.asarray(state.lib.slots.data.data.action[:, 0, :n_ep * EP])   # [runs, t, act]
    early, late = actions[:, :s.random_steps], actions[:, max(starts) + 1:]
    np.testing.assert_array_equal(early[0], early[1])
    assert stats.kstest(early[0].ravel(), "uniform", args=(-1, 2)).pvalue > 1e-3
    assert np.abs(late[0] - late[1]).max() > 1e-3


def test_metrics_are_finite_and_work_follows_the_schedule(recur_run):
    cfg, res, out = recur_run
    rows = _rows(out / "episodes.csv")
    assert len(rows) == 2 * cfg.n_episodes
    for r in rows:
        for k, v in r.items():
            if k != "algorithm":
                assert np.isfinite(float(v)), (k, v)
        assert r["nonfinite"] == "0"
    tot = jax.device_get(res.state.totals)
    # F = 100 on the global clock: a fit at every 100th step, switches or not
    steps = np.asarray(res.state.lib.slots.steps)          # [runs, K_max]
    f = cfg.schedule.f_values[0]
    for r in range(2):
        fits = tot["fits"][r]
        assert int(res.state.lib.n_switches[r]) >= 2 and fits == cfg.total_steps // f
        events = jax.tree.map(lambda x: np.asarray(x)[r], res.state.events)
        due, n = _reference_fits("global", events, cfg.total_steps, f, cfg.k_max)
        warm = (due == 1) & (n >= cfg.schedule.learning_starts)  # new contexts wait again
        per_fit = round(cfg.schedule.eta_values[0] * f)
        assert tot["sac_updates"][r] == warm.sum() * per_fit < fits * per_fit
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


SWITCHY = {"total_steps": 1000, "max_events": 1000, "schedule": {"f_values": [30]},
           "cusum": {"h": 1.0, "delta": 0.5, "min_steps": 10, "disagreement_gate": 1e6, "density_floor": 0.0,
                     "n_drop": 0, "k_max": 8}}


def _reference_fits(clock: str, events, total: int, f: int, k_max: int):
    """Fits per step from the switch log, by the clock's rule, and the live context's samples at
    each step (numpy, one run)."""
    n = int(events.n)
    moves = {int(s): int(z) for s, z, full in zip(events.step[:n], events.target[:n], events.full[:n])
             if not full}
    z, since, steps = 0, np.zeros(k_max, int), np.zeros(k_max, int)
    fits, live_steps = np.zeros(total, int), np.zeros(total, int)
    for t in range(total):  # a slot is fresh (0 samples) until first live: "stay" never recycles
        z = moves.get(t, z)
        since[z] += 1
        steps[z] += 1
        live_steps[t] = steps[z]
        if (t + 1) % f == 0 if clock == "global" else since[z] >= f:
            fits[t], since[z] = 1, 0
    return fits, live_steps


@pytest.mark.parametrize("clock", ["global", "context"])
def test_training_periods_follow_the_clock_across_switches(clock, tmp_path):
    """Under either clock the fits land where a numpy replay of the run's switch log puts them."""
    cfg = make_config("game_mbcd", "tiny", {**SWITCHY, "schedule": {**SWITCHY["schedule"], "clock": clock}})
    res = runner.run(cfg, schedules.builtin("abrupt_vel", 1000), [0], str(tmp_path), progress=False)
    events = jax.tree.map(lambda x: np.asarray(x)[0], res.state.events)
    assert int(res.state.lib.n_switches[0]) >= 3 and int(events.n) < cfg.max_events
    fits = _reference_fits(clock, events, cfg.total_steps, 30, cfg.k_max)[0]
    per_episode = [int(r["n_fits"]) for r in _rows(tmp_path / "episodes.csv")]
    assert per_episode == list(fits.reshape(-1, EP).sum(1))
    if clock == "global":
        assert fits.sum() == cfg.total_steps // 30


def test_schedule_value():
    b, v = jnp.array([250, 5000]), jnp.array([10, 100, 175])
    assert [int(schedule_value(b, v, n)) for n in (0, 249, 250, 4999, 5000, 10**6)] == [10, 10, 100, 100, 175, 175]
    assert int(schedule_value(jnp.zeros(0, jnp.int32), jnp.array([7]), 123)) == 7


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
    cfg = make_config("game_mbcd", "tiny", {"total_steps": 1000})
    scn = schedules.builtin("abrupt_vel", 1000)
    both = runner.run(cfg, scn, [0, 1], str(tmp_path / "both"), progress=False)
    part = runner.run(cfg, scn, [0, 1], str(tmp_path / "part"), progress=False, max_chunks=1)
    assert part.episodes_done == 5
    resumed = runner.run(cfg, scn, [0, 1], str(tmp_path / "part"), progress=False, resume=True)
    assert resumed.resumed_from == 5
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
    batch = runner.BatchRun(cfg, schedules.from_contexts([{"duration": 300}, {"duration": 700, "leg_factor": 0.0}]), [0, 1])
    chunk = batch.chunk(cfg.chunk_episodes)
    before = chunk._cache_size()
    chunk(batch.init(), batch.params)
    assert chunk._cache_size() == before == 1
