"""Non-stationary HalfCheetah on the MJX backend of brax (SPEC.md, "The setting").

Environment parameters (`EnvParams`) are passed to `step` explicitly (gymnax style), so drift
schedules stay traced: r = -|v_x - v_target| - 0.1 ||a||^2, the back-leg actuators' actions are
scaled by `leg_factor`, and `wind` is a constant force (N) along +x on every body.
The physics is MJX's (`EnvConfig.physics="mjx"`, on the accelerator) or, with `"mujoco_c"`,
MuJoCo's C engine on the host CPU, called from the jitted step (docs/ENV_SOLVER.md).
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
import queue
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import brax.envs
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.mjx import pipeline as mjx_pipeline
from flax import struct
from mujoco.mjx._src import solver as mjx_solver

from gmbcd_jax.validation import ConfigError, check_choice, check_number

OBS_DIM = 17
ACT_DIM = 6
# How the constraint solver's loops are built: "mjx" as MJX builds them (a data-dependent while
# loop over solver iterations, a line search with a conditional per iteration, brax's scan over
# the physics substeps); "scan" a fixed number of masked iterations (the same results, no
# data-dependent control flow); "unrolled" the same with every loop unrolled (straight-line code).
SOLVER_LOOPS = ("mjx", "scan", "unrolled")
# Where the physics runs: "mjx" (MJX, on the accelerator: the whole step stays on the device) or
# "mujoco_c" (MuJoCo's C engine on the host CPU through a callback, the same model and solver
# settings in float64; one device-host round trip per env step).
PHYSICS = ("mjx", "mujoco_c")
# Which action the control cost charges: the one the actuators receive after the leg fault's
# scaling ("applied": the public code; the thesis's "energy consumed to activate the actuators")
# or the policy's ("action").
CTRL_COST_ON = ("action", "applied")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment settings. MJX solver settings trade physics accuracy for GPU latency
    (docs/PERFORMANCE.md); the defaults are the fastest setting found within tolerance."""
    leg_actuators: Sequence[int] = (1, 2)
    episode_length: int = 1000
    ctrl_cost: float = 0.1
    ctrl_cost_on: str = "applied"
    solver_iterations: int = 4
    ls_iterations: int = 4
    solver_loops: str = "mjx"
    physics: str = "mjx"
    host_threads: int = 0  # physics="mujoco_c": threads stepping a batch of envs (0: cores, at most 4)
    reset_noise_scale: float = 0.1

    def validate(self, where: str = "env.") -> None:
        if len(self.leg_actuators) == 0 or len(set(self.leg_actuators)) != len(self.leg_actuators):
            raise ConfigError(f"{where}leg_actuators", list(self.leg_actuators),
                              "must be a non-empty list of distinct actuator indices in [0, 5]")
        for i, a in enumerate(self.leg_actuators):
            check_number(f"{where}leg_actuators[{i}]", a, lo=0, hi=ACT_DIM - 1, integer=True)
        check_number(f"{where}episode_length", self.episode_length, lo=1, integer=True)
        check_number(f"{where}ctrl_cost", self.ctrl_cost, lo=0)
        check_choice(f"{where}ctrl_cost_on", self.ctrl_cost_on, CTRL_COST_ON)
        check_number(f"{where}solver_iterations", self.solver_iterations, lo=1, integer=True)
        check_number(f"{where}ls_iterations", self.ls_iterations, lo=1, integer=True)
        if self.solver_loops not in SOLVER_LOOPS:
            raise ConfigError(f"{where}solver_loops", self.solver_loops,
                              f"must be one of {list(SOLVER_LOOPS)}")
        if self.physics not in PHYSICS:
            raise ConfigError(f"{where}physics", self.physics, f"must be one of {list(PHYSICS)}")
        if self.physics == "mujoco_c" and self.solver_loops != "mjx":
            raise ConfigError(f"{where}solver_loops", self.solver_loops,
                              'must be "mjx" with physics "mujoco_c" (the loops are MJX\'s)')
        check_number(f"{where}host_threads", self.host_threads, lo=0, integer=True)
        check_number(f"{where}reset_noise_scale", self.reset_noise_scale, lo=0)


@struct.dataclass
class EnvParams:
    leg_factor: jax.Array       # scale of the leg actuators' actions, 1 healthy, 0 disabled
    target_velocity: jax.Array  # v_target in m/s
    wind: jax.Array             # force along +x on every body, N (a headwind is negative)

    @staticmethod
    def default() -> "EnvParams":
        return EnvParams(jnp.float32(1.0), jnp.float32(1.5), jnp.float32(0.0))


@struct.dataclass
class HostState:
    """The physics state that MuJoCo's C engine carries between env steps (physics="mujoco_c")."""
    qpos: jax.Array
    qvel: jax.Array
    qacc_warmstart: jax.Array


@struct.dataclass
class EnvState:
    pipeline_state: brax.base.State | HostState
    obs: jax.Array


@struct.dataclass
class StepInfo:
    x_velocity: jax.Array
    reward: jax.Array


def make_base_env(cfg: EnvConfig) -> brax.envs.Env:
    """brax's MJX HalfCheetah with the configured solver settings (also the reference in tests)."""
    env = brax.envs.get_environment("halfcheetah", backend="mjx",
                                    reset_noise_scale=cfg.reset_noise_scale)
    env.unwrapped.sys = env.unwrapped.sys.tree_replace(
        {"opt.iterations": cfg.solver_iterations, "opt.ls_iterations": cfg.ls_iterations})
    return env


class _FixedLoopsLax:
    """`jax.lax` as MJX's solver sees it under `fixed_solver_loops`."""

    def __init__(self, iterations: int, unroll: bool):
        self._iterations, self._unroll = iterations, unroll

    def __getattr__(self, name):
        return getattr(jax.lax, name)

    def while_loop(self, cond_fun, body_fun, init_val):
        def step(val, _):
            return self.cond(cond_fun(val), body_fun, lambda v: v, val), None
        return self.scan(step, init_val, None, length=self._iterations)[0]

    @staticmethod
    def cond(pred, true_fun, false_fun, *operands):
        return jax.tree.map(lambda a, b: jnp.where(pred, a, b), true_fun(*operands), false_fun(*operands))

    def scan(self, *args, **kwargs):
        return jax.lax.scan(*args, **kwargs, unroll=self._unroll)


class _FixedLoopsJax:
    def __init__(self, iterations: int, unroll: bool):
        self.lax = _FixedLoopsLax(iterations, unroll)

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def fixed_solver_loops(iterations: int, unroll: bool):
    """While tracing inside it, MJX's solver runs `iterations` masked iterations (its loop stops
    at `opt.iterations` too, so results are the same) and its conditionals are selects."""
    saved = mjx_solver.jax
    mjx_solver.jax = _FixedLoopsJax(iterations, unroll)
    try:
        yield
    finally:
        mjx_solver.jax = saved


class HostPhysics:
    """Steps packed rows [qpos, qvel, qacc_warmstart, ctrl, xfrc_applied] (float32, any leading
    batch shape) by `n_frames` MuJoCo C steps, returning [qpos, qvel, qacc_warmstart]; the batch is
    split over up to `threads` threads of at least `min_rows` rows each (the calling thread takes
    one share). MjData come from a shared free list (XLA calls back from its own threads, whose
    Python thread state, thread-locals included, lasts one call)."""

    STATE_IN = (mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_WARMSTART
                | mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED)  # the packed order
    STATE_OUT = mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_WARMSTART
    DEFAULT_MAX_THREADS = 4  # more were slower on a 16-core host (the rows' Python calls share the GIL)

    def __init__(self, model: mujoco.MjModel, n_frames: int, threads: int, min_rows: int = 16):
        if model.na or model.nmocap:
            raise ValueError("HostPhysics carries qpos, qvel and qacc_warmstart only: the model "
                             f"has {model.na} activations and {model.nmocap} mocap bodies")
        self.model, self.n_frames, self.min_rows = model, n_frames, min_rows
        nq, nv = model.nq, model.nv
        self.n_out = mujoco.mj_stateSize(model, self.STATE_OUT)
        self.n_in = mujoco.mj_stateSize(model, self.STATE_IN)
        self._cols = np.cumsum([0, nq, nv, nv])
        self.threads = threads or min(self.DEFAULT_MAX_THREADS, os.cpu_count() or 1)
        self._free = queue.SimpleQueue()
        self._pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None

    def _rows(self, x: np.ndarray, out: np.ndarray, start: int, stop: int) -> None:
        try:
            d = self._free.get_nowait()
        except queue.Empty:
            d = mujoco.MjData(self.model)
        for i in range(start, stop):
            mujoco.mj_setState(self.model, d, x[i], self.STATE_IN)
            mujoco.mj_step(self.model, d, nstep=self.n_frames)
            mujoco.mj_getState(self.model, d, out[i], self.STATE_OUT)
        self._free.put(d)

    def __call__(self, packed) -> np.ndarray:
        packed = np.asarray(packed)
        x = packed.reshape(-1, self.n_in).astype(np.float64)
        out = np.empty((x.shape[0], self.n_out))
        rows = x.shape[0]
        n = max(1, min(self.threads, rows // self.min_rows))
        bounds = [rows * k // n for k in range(n + 1)]
        shares = [self._pool.submit(self._rows, x, out, bounds[k], bounds[k + 1]) for k in range(1, n)]
        self._rows(x, out, bounds[0], bounds[1])
        for share in shares:
            share.result()
        return out.astype(np.float32).reshape(packed.shape[:-1] + (self.n_out,))

    @staticmethod
    def pack(state: HostState, ctrl: jax.Array, xfrc_applied: jax.Array) -> jax.Array:
        """One env's row in STATE_IN's order."""
        return jnp.concatenate([state.qpos, state.qvel, state.qacc_warmstart, ctrl,
                                xfrc_applied.reshape(-1)]).astype(jnp.float32)

    def step(self, state: HostState, ctrl: jax.Array, xfrc_applied: jax.Array) -> HostState:
        """The jitted side: one callback with every vmapped env's row."""
        out = jax.pure_callback(self, jax.ShapeDtypeStruct((self.n_out,), jnp.float32),
                                self.pack(state, ctrl, xfrc_applied), vmap_method="broadcast_all")
        c = self._cols
        return HostState(qpos=out[c[0]:c[1]], qvel=out[c[1]:c[2]], qacc_warmstart=out[c[2]:c[3]])


class NonStationaryHalfCheetah:
    """reset(key) -> EnvState; step(state, action, params) -> (EnvState, StepInfo)."""

    obs_dim = OBS_DIM
    act_dim = ACT_DIM

    def __init__(self, cfg: EnvConfig = EnvConfig()):
        cfg.validate()
        self.cfg = cfg
        self.base = make_base_env(cfg)
        self.dt = float(self.base.dt)
        self._leg_mask = jnp.zeros(ACT_DIM).at[jnp.array(cfg.leg_actuators)].set(1.0)
        self._bodies = jnp.arange(self.base.sys.nbody) > 0  # every body but the world
        self._n_frames = int(round(self.dt / float(self.base.sys.opt.timestep)))
        self.host = None
        if cfg.physics == "mujoco_c":
            model = copy.deepcopy(self.base.unwrapped.sys.mj_model)
            model.opt.iterations, model.opt.ls_iterations = cfg.solver_iterations, cfg.ls_iterations
            self.host = HostPhysics(model, self._n_frames, cfg.host_threads)

    def physics_state(self, ps: brax.base.State | HostState) -> brax.base.State | HostState:
        """This env's physics state from an MJX one (e.g. brax's reset)."""
        if self.host is None or isinstance(ps, HostState):
            return ps
        return HostState(qpos=ps.qpos, qvel=ps.qvel, qacc_warmstart=ps.qacc_warmstart)

    def reset(self, key: jax.Array) -> EnvState:
        """brax's reset; with physics="mujoco_c" its state without MJX's forward pass (the
        observation needs none), so no MJX code is compiled."""
        if self.host is None:
            s = self.base.reset(key)
            return EnvState(pipeline_state=s.pipeline_state, obs=s.obs)
        _, k_q, k_v = jax.random.split(key, 3)  # brax's draws
        sys, noise = self.base.sys, self.cfg.reset_noise_scale
        qpos = sys.init_q + jax.random.uniform(k_q, (sys.q_size(),), minval=-noise, maxval=noise)
        qvel = noise * jax.random.normal(k_v, (sys.qd_size(),))
        ps = HostState(qpos=qpos, qvel=qvel, qacc_warmstart=jnp.zeros_like(qvel))
        return EnvState(pipeline_state=ps, obs=jnp.concatenate([qpos[1:], qvel]))

    def action_scale(self, params: EnvParams) -> jax.Array:
        return 1.0 - self._leg_mask * (1.0 - params.leg_factor)

    def step(self, state: EnvState, action: jax.Array, params: EnvParams):
        ps0 = state.pipeline_state
        xfrc = jnp.zeros((self._bodies.shape[0], 6)).at[:, 0].set(self._bodies * params.wind)
        ctrl = action * self.action_scale(params)
        if self.host:
            ps = self.host.step(ps0, ctrl, xfrc)
        else:
            ps = self._physics(ps0.replace(xfrc_applied=xfrc), ctrl)
        x_velocity = (ps.qpos[0] - ps0.qpos[0]) / self.dt
        reward = self.reward(x_velocity, action, params)
        obs = jnp.concatenate([ps.qpos[1:], ps.qvel])
        return EnvState(pipeline_state=ps, obs=obs), StepInfo(x_velocity=x_velocity, reward=reward)

    def reward(self, x_velocity: jax.Array, action: jax.Array, params: EnvParams) -> jax.Array:
        """-|v_x - v_target| - ctrl_cost ||a||^2, a the policy's action or the applied one."""
        charged = action if self.cfg.ctrl_cost_on == "action" else action * self.action_scale(params)
        return -jnp.abs(x_velocity - params.target_velocity) - self.cfg.ctrl_cost * jnp.sum(jnp.square(charged))

    def _physics(self, ps, ctrl):
        if self.cfg.solver_loops == "mjx":
            return self.base.pipeline_step(ps, ctrl)
        with fixed_solver_loops(self.cfg.solver_iterations, unroll=self.cfg.solver_loops == "unrolled"):
            if self.cfg.solver_loops == "scan":
                return self.base.pipeline_step(ps, ctrl)
            for _ in range(self._n_frames):
                ps = mjx_pipeline.step(self.base.unwrapped.sys, ps, ctrl)
            return ps
