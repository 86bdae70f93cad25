"""Game-MBCD end to end (thesis Algorithm 4) as one jitted `lax.scan` over env steps.

`make_train(cfg)` returns a `Trainer` of pure functions: `init(key, scenario)`,
`run_chunk(state, params, n_episodes)` and `train(key, scenario)`, one `jax.jit` away from
running. Every real step: act with the live context's policy, step the MJX env, update CUSUM
(maybe switching context) and append the transition to D_z. Every F steps (`schedule.clock`:
t mod F = 0, or F samples of the live context since its last training; F by the live context's
schedule counter, which a new context starts at `schedule.new_context_steps`): the model player's
best response, M2AC rollouts into D_sim, and eta * F SAC steps.

Batched runs: with `batch_axis` set, the trainer is meant to run under
`jax.vmap(..., axis_name=batch_axis)` (see `vmap_runs`). The decision to do the expensive
work is then taken once for the whole batch (`lax.pmax` of the per-run flags), so `lax.cond`
stays a real branch and runs not due are masked; under a plain `jax.vmap` the results are the
same but both branches of every cond run at every step.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gmbcd_jax.agents.sac import sac_init, sac_train, select_action
from gmbcd_jax.buffers import (RingBuffer, Transition, buffer_add_batch, buffer_clear, buffer_init,
                               buffer_sample, buffer_sample_mixed, transition_zeros)
from gmbcd_jax.config import Config
from gmbcd_jax.detection.cusum import (CALIBRATIONS, CusumParams, block_gaps, calibrated_var,
                                       context_gaussians, evidence)
from gmbcd_jax.detection.library import (Library, detect_step, library_init, live_slot, oracle_switch,
                                         record_transition, set_live_fields, slot_init)
from gmbcd_jax.envs.halfcheetah import EnvState, NonStationaryHalfCheetah
from gmbcd_jax.envs.schedules import Scenario, params_at
from gmbcd_jax.models.ensemble import EnsembleState, ensemble_init
from gmbcd_jax.models.training import all_valid, d_sub, make_fit
from gmbcd_jax.rollouts.m2ac import m2ac_rollout
from gmbcd_jax.trainer.evaluate import evaluate_policy

# Bits of EpisodeMetrics.nonfinite: which component produced a NaN or Inf.
FAULT_BITS = {"env": 1, "model": 2, "rollouts": 4, "sac": 8}
EVAL_SEED = 1_000_000  # evaluation episodes start from reset(fold_in(key(EVAL_SEED), episode)) in every run


@struct.dataclass
class TrainParams:
    """Traced run parameters: one compilation serves every value."""
    scenario: Scenario
    cusum: CusumParams
    f_bounds: jax.Array
    f_values: jax.Array
    eta_bounds: jax.Array
    eta_values: jax.Array
    rollout_start: jax.Array
    new_context_steps: jax.Array  # schedule counter of a new context
    real_ratio: jax.Array
    learning_starts: jax.Array
    random_steps: jax.Array
    horizon_ramp: jax.Array  # [2] context samples: M2AC horizon 1 at the first, H from the second
    sac_every: jax.Array     # SAC's own period in env steps (with schedule.sac_every > 0)
    context_clock: jax.Array  # schedule.clock == "context" (else the global clock)


@struct.dataclass
class EventLog:
    """Context switches (and full-library refusals), in order; n counts all, stored or not."""
    step: jax.Array
    source: jax.Array
    target: jax.Array
    was_new: jax.Array
    full: jax.Array
    n: jax.Array


# Per-episode sums (reset at every episode start), by name and dtype; EpisodeMetrics averages them.
ACCUM = {**dict.fromkeys(("ret", "abs_vel_err", "max_W", "holdout_nll", "holdout_nll_cusum", "u_mean",
                          "sim_reward", "horizon", "q_loss", "policy_loss", "alpha", "entropy"), jnp.float32),
         **dict.fromkeys(("n_fits", "fit_epochs", "fit_epochs_cusum", "n_rollouts", "n_sac_updates",
                          "n_sac_calls", "nonfinite"), jnp.int32)}


def accum_zeros() -> dict:
    return {k: jnp.zeros((), dtype) for k, dtype in ACCUM.items()}


def accum_add(acc: dict, **terms) -> dict:
    return {**acc, **{k: acc[k] + v for k, v in terms.items()}}


@struct.dataclass
class RunState:
    key: jax.Array
    t: jax.Array               # global env step
    episode: jax.Array
    env_state: EnvState
    lib: Library               # the mixture model (one slot for pal / sac)
    sim: RingBuffer            # D_sim
    spare_cusum: EnsembleState  # [K_max] fresh CUSUM models, drawn at init, for new contexts
    record: Transition         # real transitions of the record window (Figure 4)
    slot_truth: jax.Array      # [K_max] true context id of each slot (cusum.oracle; -1: none)
    events: EventLog
    acc: dict                  # ACCUM: this episode's sums
    totals: dict               # run totals: fits, rollouts, sac_updates


@struct.dataclass
class EpisodeMetrics:
    """One row per episode (per-block fields have a trailing axis of blocks)."""
    episode: jax.Array
    t_end: jax.Array
    ret: jax.Array
    mean_abs_vel_err: jax.Array
    max_W: jax.Array
    n_contexts: jax.Array
    n_switches: jax.Array
    z_blocks: jax.Array
    truth_blocks: jax.Array
    n_fits: jax.Array
    fit_epochs: jax.Array
    holdout_nll: jax.Array
    fit_epochs_cusum: jax.Array
    holdout_nll_cusum: jax.Array
    n_rollouts: jax.Array
    u_mean: jax.Array
    sim_reward: jax.Array
    horizon: jax.Array         # mean M2AC horizon of the episode's rollouts
    n_sac_updates: jax.Array
    q_loss: jax.Array
    policy_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array
    nonfinite: jax.Array
    eval_return: jax.Array     # deterministic evaluation episode after this one (NaN: none, eval_every)
    eval_velocity: jax.Array   # its mean x-velocity
    trace: dict | None = None  # Config.trace_detection: per-step detector evidence (detection_trace)


class Trainer(NamedTuple):
    config: Config
    env: NonStationaryHalfCheetah
    default_params: Callable[[Scenario], TrainParams]
    init: Callable[[jax.Array, Scenario], RunState]
    run_chunk: Callable[..., tuple[RunState, EpisodeMetrics]]
    train: Callable[[jax.Array, Scenario], tuple[RunState, EpisodeMetrics]]


def schedule_counter(lib: Library) -> jax.Array:
    """The live context's schedule counter (F, eta, rollout start, horizon ramp): its start plus
    its real samples."""
    return lib.slots.schedule_start[lib.z] + lib.slots.steps[lib.z]


def schedule_value(bounds: jax.Array, values: jax.Array, n: jax.Array) -> jax.Array:
    """values[i] for the first i with n < bounds[i] (the last value beyond every bound)."""
    return values[jnp.sum(n >= bounds)]


def rollout_horizon(ramp: jax.Array, h_max: int, n: jax.Array) -> jax.Array:
    """M2AC horizon after n context samples: 1 up to h_max linearly over [ramp[0], ramp[1]]
    (floored, as the public code's set_rollout_length); h_max throughout when ramp[1] == 0."""
    frac = (n - ramp[0]) / jnp.maximum(ramp[1] - ramp[0], 1)
    h = jnp.clip(jnp.floor(1 + frac * (h_max - 1)), 1, h_max).astype(jnp.int32)
    return jnp.where(ramp[1] == 0, h_max, h)


def _select(pred, new, old):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def detection_trace(ens_cfg, lib: Library, tr: Transition, truth) -> dict:
    """What the detector sees at one transition, before it decides (benchmarks/detector.py replays
    it): every slot's Evidence under each of CALIBRATIONS ([K_max, modes, 2 blocks] per field),
    every slot's block gaps to each slot as the live one ([K_max live, modes, K_max, 2]), each
    slot's ensemble disagreement, real samples and activity, the live slot and the true id, and the
    detector's state it starts from (W, resid_mean)."""
    y, mu, var, disagreement = context_gaussians(ens_cfg, lib.slots.cusum_model, tr.obs, tr.action,
                                                 tr.reward, tr.next_obs)
    calib = lib.slots.cusum_model.calibration
    cal = [calibrated_var(var, calib, m) for m in range(len(CALIBRATIONS))]
    ev = [evidence(y, mu, v) for v in cal]
    stacked = {f: jnp.stack([getattr(e, f) for e in ev], axis=1) for f in ("loglik", "logvar", "var")}
    every_live = jnp.arange(mu.shape[0])
    gap = jnp.stack([jax.vmap(lambda j: block_gaps(mu, v, j))(every_live) for v in cal], axis=1)
    return dict(stacked, gap=gap, disagreement=disagreement, steps=lib.slots.steps, active=lib.active,
                z=lib.z, truth=jnp.asarray(truth, jnp.int32), W=lib.W, resid_mean=lib.resid_mean)


def make_train(cfg: Config, batch_axis: str | None = None) -> Trainer:
    cfg.validate()
    env = NonStationaryHalfCheetah(cfg.env)
    obs_dim, act_dim = env.obs_dim, env.act_dim
    ens_cfg, sac_cfg, sched = cfg.model, cfg.sac, cfg.schedule
    fit = make_fit(ens_cfg, cfg.fit)
    blocks = cfg.episode_length // cfg.metrics_block

    def any_run(pred):
        """True if pred holds in any run of the batch (unbatched, so lax.cond stays a branch)."""
        if batch_axis is None:
            return pred
        return jax.lax.pmax(pred.astype(jnp.int32), batch_axis) > 0

    def cond_any(pred, fn, operand):
        """fn(operand) where pred holds, computed only when it holds somewhere in the batch."""
        return jax.lax.cond(any_run(pred), lambda x: _select(pred, fn(x), x), lambda x: x, operand)

    def default_params(scenario: Scenario) -> TrainParams:
        return TrainParams(
            scenario=scenario, cusum=cfg.cusum.params(),
            f_bounds=jnp.asarray(sched.f_bounds, jnp.int32).reshape(-1),
            f_values=jnp.asarray(sched.f_values, jnp.int32),
            eta_bounds=jnp.asarray(sched.eta_bounds, jnp.int32).reshape(-1),
            eta_values=jnp.asarray(sched.eta_values, jnp.float32),
            rollout_start=jnp.int32(sched.rollout_start),
            new_context_steps=jnp.int32(sched.new_context_steps), real_ratio=jnp.float32(sched.real_ratio),
            learning_starts=jnp.int32(sched.learning_starts), random_steps=jnp.int32(sched.random_steps),
            horizon_ramp=jnp.asarray(sched.horizon_ramp, jnp.int32),
            sac_every=jnp.int32(max(sched.sac_every, 1)), context_clock=jnp.bool_(sched.clock == "context"))

    def init(key: jax.Array, scenario: Scenario) -> RunState:
        k_env, k_roll, k_cusum, k_sac, k_spare, key = jax.random.split(key, 6)
        rollout_model = ensemble_init(k_roll, ens_cfg)
        cusum_model = rollout_model if cfg.shared_model else ensemble_init(k_cusum, ens_cfg)
        slot = slot_init(rollout_model, cusum_model, sac_init(k_sac, sac_cfg, obs_dim, act_dim),
                         cfg.cusum.dataset_capacity, obs_dim, act_dim)
        e = cfg.max_events
        zi = jnp.zeros(e, jnp.int32)
        return RunState(
            key=key, t=jnp.int32(0), episode=jnp.int32(0), env_state=env.reset(k_env),
            lib=library_init(slot, cfg.k_max),
            sim=buffer_init(sched.sim_capacity if cfg.uses_models else 1, obs_dim, act_dim),
            spare_cusum=jax.vmap(lambda k: ensemble_init(k, ens_cfg))(jax.random.split(k_spare, cfg.k_max)),
            record=transition_zeros(obs_dim, act_dim, (cfg.record_length,)),
            slot_truth=jnp.full(cfg.k_max, -1, jnp.int32).at[0].set(params_at(scenario, 0)[1]),
            events=EventLog(zi, zi, zi, zi.astype(bool), zi.astype(bool), jnp.int32(0)),
            acc=accum_zeros(), totals={k: jnp.int32(0) for k in ("fits", "rollouts", "sac_updates")})

    # ---- the model player and the policy player ------------------------------------------------

    def model_period(rs: RunState, p: TrainParams, due: jax.Array) -> RunState:
        """The model player's best response, then M2AC rollouts into D_sim (once started); the
        rollout model and the rollouts wait for learning_starts real samples of the context."""
        lib, acc = rs.lib, rs.acc
        slot = live_slot(lib)
        k_fit, k_fit_c, k_roll = jax.random.split(jax.random.fold_in(rs.key, 7), 3)
        n = schedule_counter(lib)
        warm = slot.data.count >= p.learning_starts
        started = (n >= p.rollout_start) & warm
        data_all, mask_all = all_valid(slot.data)
        if cfg.shared_model:  # MBCD: one model on all of D_z plays both roles
            rollout_model, info = fit(k_fit, slot.cusum_model, data_all, mask_all & due)
            cusum_model, info_c = rollout_model, info
        else:  # the model player's best response on D_sub; the CUSUM model on all of D_z
            data_sub, mask_sub = d_sub(slot.data, sched.d_sub_size)
            rollout_model, info = fit(k_fit, slot.rollout_model, data_sub, mask_sub & due & warm)
            cusum_model, info_c = slot.cusum_model, info
            if cfg.uses_detection:
                cusum_model, info_c = fit(k_fit_c, slot.cusum_model, data_all, mask_all & due)

        def diverged(i):  # the fit keeps its best (finite) parameters: look at what it trained
            return (i.epochs > 0) & ~(jnp.isfinite(i.train_nll).all() & jnp.isfinite(i.holdout_nll).all())
        faults = jnp.where(diverged(info) | diverged(info_c), FAULT_BITS["model"], 0)
        horizon = rollout_horizon(p.horizon_ramp, cfg.m2ac.horizon, n)

        def rollout(carry):
            sim, _ = carry
            k_gen, k_sub = jax.random.split(k_roll)
            kept, m = m2ac_rollout(ens_cfg, cfg.m2ac, sac_cfg, rollout_model,
                                   slot.agent.policy_params, slot.data, k_gen, horizon, any_run)
            n_rows = m["n_valid"]
            if cfg.m2ac.n_rows > sched.sim_capacity:  # a uniform subset of the valid rows
                u = jax.random.uniform(k_sub, (cfg.m2ac.n_rows,))
                pick = jnp.argsort(jnp.where(jnp.arange(cfg.m2ac.n_rows) < n_rows, u, 2.0))
                kept = jax.tree.map(lambda x: x[pick[:sched.sim_capacity]], kept)
                n_rows = jnp.minimum(n_rows, sched.sim_capacity)
            return (buffer_add_batch(sim, kept, n_rows),
                    jnp.stack([m["u_mean"], m["reward_mean"], horizon.astype(jnp.float32)]))

        sim, roll_m = cond_any(due & started, rollout, (rs.sim, jnp.zeros(3)))
        faults |= jnp.where(jnp.isfinite(roll_m).all(), 0, FAULT_BITS["rollouts"])
        started = due & started
        acc = accum_add(acc, n_fits=jnp.int32(1), fit_epochs=info.epochs,
                        holdout_nll=info.holdout_nll.mean(), fit_epochs_cusum=info_c.epochs,
                        holdout_nll_cusum=info_c.holdout_nll.mean(), n_rollouts=started.astype(jnp.int32),
                        u_mean=roll_m[0], sim_reward=roll_m[1], horizon=roll_m[2])
        acc["nonfinite"] = acc["nonfinite"] | faults
        totals = {**rs.totals, "fits": rs.totals["fits"] + 1,
                  "rollouts": rs.totals["rollouts"] + started}
        lib = set_live_fields(lib, rollout_model=rollout_model, cusum_model=cusum_model)
        return rs.replace(lib=lib, sim=sim, acc=acc, totals=totals)

    def policy_period(rs: RunState, p: TrainParams, due: jax.Array, period: jax.Array) -> RunState:
        """eta * period SAC steps, once the live context holds learning_starts samples and the run's
        random_steps are over: on D_sim (plus real_ratio of real data) once rollouts run, on real
        data before."""
        lib, acc = rs.lib, rs.acc
        slot = live_slot(lib)
        n = schedule_counter(lib)
        eta = schedule_value(p.eta_bounds, p.eta_values, n)
        warm = (slot.data.count >= p.learning_starts) & (rs.t >= p.random_steps)
        n_updates = jnp.where(due & warm, jnp.round(eta * period).astype(jnp.int32), 0)
        use_sim = (n >= p.rollout_start) & (rs.sim.count > 0) if cfg.uses_models else jnp.bool_(False)
        real_share = jnp.where(use_sim, p.real_ratio, 1.0)

        def sample_batch(k):
            if not cfg.uses_models:
                return buffer_sample(slot.data, k, sac_cfg.batch_size)
            return buffer_sample_mixed(slot.data, rs.sim, k, sac_cfg.batch_size, real_share)

        k_sac = jax.random.fold_in(rs.key, 11)
        agent, sac_m = sac_train(sac_cfg, slot.agent, k_sac, n_updates, sample_batch)
        fault = jnp.where(jnp.isfinite(jnp.stack(list(sac_m.values()))).all(), 0, FAULT_BITS["sac"])
        acc = accum_add(acc, n_sac_updates=n_updates, n_sac_calls=(n_updates > 0).astype(jnp.int32),
                        q_loss=sac_m["q_loss"], policy_loss=sac_m["policy_loss"], alpha=sac_m["alpha"],
                        entropy=sac_m["entropy"])
        acc["nonfinite"] = acc["nonfinite"] | fault
        totals = {**rs.totals, "sac_updates": rs.totals["sac_updates"] + n_updates}
        return rs.replace(lib=set_live_fields(lib, agent=agent), acc=acc, totals=totals)

    def train_period(rs: RunState, p: TrainParams, due: jax.Array) -> RunState:
        """Every F steps: the model player, then (unless SAC has its own period) the policy player."""
        if cfg.uses_models:
            rs = model_period(rs, p, due)
        if not sched.sac_every:
            f = schedule_value(p.f_bounds, p.f_values, schedule_counter(rs.lib))
            rs = policy_period(rs, p, due, f)
        return rs.replace(lib=set_live_fields(rs.lib, since_train=jnp.int32(0)))  # D_z is never written here

    # ---- one real step --------------------------------------------------------------------------

    def env_step(rs: RunState, p: TrainParams) -> RunState:
        key, k_act = jax.random.split(rs.key)
        lib = rs.lib
        policy = jax.tree.map(lambda x: x[lib.z], lib.slots.agent.policy_params)
        obs = rs.env_state.obs
        k_act, k_random = jax.random.split(k_act)
        action = jnp.where(rs.t < p.random_steps,
                           jax.random.uniform(k_random, (act_dim,), minval=-1.0, maxval=1.0),
                           select_action(sac_cfg, policy, obs, k_act))
        env_params, truth = params_at(p.scenario, rs.t)
        env_state, info = env.step(rs.env_state, action, env_params)
        tr = Transition(obs=obs, action=action, reward=info.reward, next_obs=env_state.obs)
        acc = accum_add(rs.acc, ret=info.reward,
                        abs_vel_err=jnp.abs(info.x_velocity - env_params.target_velocity))
        acc["nonfinite"] = acc["nonfinite"] | jnp.where(jnp.isfinite(env_state.obs).all(), 0, FAULT_BITS["env"])
        sim, events, recalled, slot_truth = rs.sim, rs.events, jnp.bool_(False), rs.slot_truth
        trace = detection_trace(ens_cfg, lib, tr, truth) if cfg.trace_detection else None
        if cfg.uses_detection:
            z_old = lib.z
            fresh = jax.tree.map(lambda x: x[jnp.minimum(lib.n_contexts, cfg.k_max - 1)], rs.spare_cusum)
            if cfg.cusum.oracle:
                lib, ev, slot_truth = oracle_switch(lib, slot_truth, truth, fresh, rs.t, p.cusum,
                                                    p.new_context_steps)
            else:
                lib, ev = detect_step(ens_cfg, lib, tr, fresh, rs.t, p.cusum, p.new_context_steps)
            recalled = ev.switched & ~ev.was_new
            sim = buffer_clear(sim, ev.switched)  # D_model <- {}
            logged = ev.switched | ev.full
            at = jnp.where(logged, events.n, cfg.max_events)  # out of range: dropped
            events = EventLog(step=events.step.at[at].set(rs.t, mode="drop"),
                              source=events.source.at[at].set(z_old, mode="drop"),
                              target=events.target.at[at].set(lib.z, mode="drop"),
                              was_new=events.was_new.at[at].set(ev.was_new, mode="drop"),
                              full=events.full.at[at].set(ev.full, mode="drop"),
                              n=events.n + logged)
            acc["max_W"] = jnp.maximum(acc["max_W"], ev.max_W)
        lib = record_transition(lib, tr)
        record = rs.record
        if cfg.record_length:
            at = jnp.where((rs.t >= cfg.record_start) & (rs.t < cfg.record_start + cfg.record_length),
                           rs.t - cfg.record_start, cfg.record_length)
            record = jax.tree.map(lambda d, x: d.at[at].set(x, mode="drop"), record, tr)
        rs = rs.replace(key=key, t=rs.t + 1, env_state=env_state, lib=lib, sim=sim,
                        record=record, slot_truth=slot_truth, events=events, acc=acc)
        f = schedule_value(p.f_bounds, p.f_values, schedule_counter(lib))
        due = jnp.where(p.context_clock, lib.slots.since_train[lib.z] >= f, rs.t % f == 0)
        if sched.train_on_recall:
            due = due | recalled
        rs = jax.lax.cond(any_run(due), lambda r: _select(due, train_period(r, p, due), r),
                          lambda r: r, rs)
        if sched.sac_every:  # SAC on its own period (global clock)
            due = rs.t % p.sac_every == 0
            rs = jax.lax.cond(any_run(due), lambda r: _select(due, policy_period(r, p, due, p.sac_every), r),
                              lambda r: r, rs)
        return rs, trace

    # ---- episodes and chunks --------------------------------------------------------------------

    def evaluate(rs: RunState, p: TrainParams):
        """(return, mean x-velocity) of one deterministic episode of the live policy in the true
        context of the run's last step, every cfg.eval_every episodes (else NaN)."""
        nan = jnp.full((), jnp.nan, jnp.float32)
        if not cfg.eval_every:
            return nan, nan
        due = (rs.episode + 1) % cfg.eval_every == 0

        def episode(r):
            policy = jax.tree.map(lambda x: x[r.lib.z], r.lib.slots.agent.policy_params)
            key = jax.random.fold_in(jax.random.key(EVAL_SEED), r.episode)
            rewards, velocity = evaluate_policy(env, sac_cfg, policy, key, params_at(p.scenario, r.t - 1)[0])
            return rewards.sum(), velocity.mean()

        ret, vel = jax.lax.cond(any_run(due), episode, lambda r: (nan, nan), rs)
        return jnp.where(due, ret, nan), jnp.where(due, vel, nan)

    def run_episode(rs: RunState, p: TrainParams):
        key, k_reset = jax.random.split(rs.key)
        switches0 = rs.events.n
        rs = rs.replace(key=key, env_state=env.reset(k_reset), acc=accum_zeros())

        def block(r, _):
            r, trace = jax.lax.scan(lambda x, _: env_step(x, p), r, None, length=cfg.metrics_block)
            return r, (r.lib.z, params_at(p.scenario, r.t - 1)[1], trace)

        rs, (z_blocks, truth_blocks, trace) = jax.lax.scan(block, rs, None, length=blocks)
        eval_return, eval_velocity = evaluate(rs, p)
        a = rs.acc
        per = lambda k, n: a[k] / jnp.maximum(a[n], 1)  # mean over the episode's fits, calls, ...
        m = EpisodeMetrics(
            episode=rs.episode, t_end=rs.t, ret=a["ret"],
            mean_abs_vel_err=a["abs_vel_err"] / cfg.episode_length, max_W=a["max_W"],
            n_contexts=rs.lib.n_contexts, n_switches=rs.events.n - switches0,
            z_blocks=z_blocks, truth_blocks=truth_blocks,
            n_fits=a["n_fits"], fit_epochs=per("fit_epochs", "n_fits"),
            holdout_nll=per("holdout_nll", "n_fits"), fit_epochs_cusum=per("fit_epochs_cusum", "n_fits"),
            holdout_nll_cusum=per("holdout_nll_cusum", "n_fits"),
            n_rollouts=a["n_rollouts"], u_mean=per("u_mean", "n_rollouts"),
            sim_reward=per("sim_reward", "n_rollouts"), horizon=per("horizon", "n_rollouts"),
            n_sac_updates=a["n_sac_updates"], q_loss=per("q_loss", "n_sac_calls"),
            policy_loss=per("policy_loss", "n_sac_calls"), alpha=per("alpha", "n_sac_calls"),
            entropy=per("entropy", "n_sac_calls"), nonfinite=a["nonfinite"],
            eval_return=eval_return, eval_velocity=eval_velocity,
            trace=jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), trace))
        return rs.replace(episode=rs.episode + 1), m

    def run_chunk(rs: RunState, p: TrainParams, n_episodes: int):
        """n_episodes (static) more episodes; metrics have a leading episode axis."""
        return jax.lax.scan(lambda r, _: run_episode(r, p), rs, None, length=n_episodes)

    def train(key: jax.Array, scenario: Scenario, params: TrainParams | None = None):
        """The whole run: final state and per-episode metrics."""
        p = default_params(scenario) if params is None else params
        return run_chunk(init(key, scenario), p, cfg.n_episodes)

    return Trainer(config=cfg, env=env, default_params=default_params, init=init,
                   run_chunk=run_chunk, train=train)


def vmap_runs(fn: Callable, batch_axis: str = "runs", in_axes=0) -> Callable:
    """jax.vmap over a batch of runs, naming the axis the trainer was built with."""
    return jax.vmap(fn, in_axes=in_axes, axis_name=batch_axis)
