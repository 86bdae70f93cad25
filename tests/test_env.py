"""The non-stationary MJX HalfCheetah and its traced schedules."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gmbcd_jax.envs import schedules
from gmbcd_jax.envs.halfcheetah import EnvConfig, EnvParams, HostPhysics, NonStationaryHalfCheetah
from gmbcd_jax.validation import ConfigError

STEPS = 40
CFG = EnvConfig()


_ENV = NonStationaryHalfCheetah(CFG)


@pytest.fixture(scope="module")
def env():
    return _ENV


def _actions(seed=0, n=STEPS):
    return jax.random.uniform(jax.random.key(seed), (n, 6), minval=-1, maxval=1)


@jax.jit
def _rollout(key, actions, params):
    env = _ENV
    def f(s, a):
        s2, info = env.step(s, a, params)
        return s2, (s2.obs, info.reward, s2.pipeline_state.qpos, s.pipeline_state.qpos)
    return jax.lax.scan(f, env.reset(key), actions)[1]


@jax.jit
def _base_rollout(key, actions):
    env = _ENV
    def f(s, a):
        s2 = env.base.step(s, a)
        return s2, s2.obs
    return jax.lax.scan(f, env.base.reset(key), actions)[1]


def test_shapes_and_dt(env):
    s = jax.jit(env.reset)(jax.random.key(0))  # jitted: MJX's reset op by op takes a minute on a CPU
    assert s.obs.shape == (17,) and env.act_dim == 6
    assert env.dt == pytest.approx(0.05)


def test_leg_factor_acts_on_configured_actuators(env):
    key, acts = jax.random.key(1), _actions(1)
    params0 = EnvParams(jnp.float32(0.0), jnp.float32(1.5), jnp.float32(0.0))
    obs0 = _rollout(key, acts, params0)[0]
    zeroed = acts.at[:, jnp.array(CFG.leg_actuators)].set(0.0)
    ref0 = _base_rollout(key, zeroed)
    np.testing.assert_allclose(obs0, ref0, atol=1e-5)
    obs1 = _rollout(key, acts, EnvParams.default())[0]
    ref1 = _base_rollout(key, acts)
    np.testing.assert_allclose(obs1, ref1, atol=1e-5)
    assert np.abs(np.asarray(obs0) - np.asarray(obs1)).max() > 1e-2  # the factor changes the motion


def test_reward_matches_formula(env):
    acts = _actions(2)
    params = EnvParams(jnp.float32(0.5), jnp.float32(2.0), jnp.float32(-4.0))
    _, reward, qpos, qpos_prev = _rollout(jax.random.key(2), acts, params)
    qpos, qpos_prev, a = (np.asarray(x, np.float64) for x in (qpos, qpos_prev, acts))
    v = (qpos[:, 0] - qpos_prev[:, 0]) / 0.05
    applied = a.copy()
    applied[:, list(CFG.leg_actuators)] *= 0.5  # the default charges the action the actuators get
    expected = -np.abs(v - 2.0) - 0.1 * (applied ** 2).sum(-1)
    np.testing.assert_allclose(np.asarray(reward), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("ctrl_cost_on", ["action", "applied"])
def test_control_cost_charges_the_policy_or_the_applied_action(ctrl_cost_on):
    env = NonStationaryHalfCheetah(EnvConfig(ctrl_cost_on=ctrl_cost_on))
    a = np.random.default_rng(3).uniform(-1, 1, 6)
    params = EnvParams(jnp.float32(0.25), jnp.float32(1.5), jnp.float32(0.0))
    charged = a.copy()
    if ctrl_cost_on == "applied":
        charged[list(CFG.leg_actuators)] *= 0.25
    expected = -abs(2.0 - 1.5) - 0.1 * (charged ** 2).sum()
    assert float(env.reward(jnp.float32(2.0), jnp.asarray(a, jnp.float32), params)) == pytest.approx(expected, rel=1e-5)


def test_wind_pushes_backwards(env):
    acts = jnp.zeros((STEPS, 6))
    calm = EnvParams.default()
    windy = EnvParams(jnp.float32(1.0), jnp.float32(1.5), jnp.float32(-20.0))
    q_calm = _rollout(jax.random.key(3), acts, calm)[2]
    q_windy = _rollout(jax.random.key(3), acts, windy)[2]
    assert q_windy[-1, 0] < q_calm[-1, 0] - 0.05


@pytest.mark.parametrize("name,t,expect,ctx", [
    ("stationary", 0, (1.0, 1.5, 0.0), 0), ("stationary", 59999, (1.0, 1.5, 0.0), 0),
    ("abrupt_leg", 29999, (1.0, 1.5, 0.0), 0), ("abrupt_leg", 30000, (0.0, 1.5, 0.0), 1),
    ("abrupt_vel", 30000, (1.0, 3.0, 0.0), 1), ("abrupt_vel", 59999, (1.0, 3.0, 0.0), 1),
    ("drift_leg", 30000, (1.0, 1.5, 0.0), 1), ("drift_leg", 35000, (0.75, 1.5, 0.0), 1),
    ("drift_leg", 40000, (0.5, 1.5, 0.0), 1), ("drift_leg", 50000, (0.0, 1.5, 0.0), 2),
    ("drift_leg", 70000, (0.0, 1.5, 0.0), 2),
    ("drift_vel", 29999, (1.0, 1.5, 0.0), 0), ("drift_vel", 45000, (1.0, 2.25, 0.0), 1),
    ("drift_vel", 57000, (1.0, 2.85, 0.0), 1),
    ("cycle", 0, (1.0, 1.5, 0.0), 0), ("cycle", 15000, (0.0, 1.5, 0.0), 1),
    ("cycle", 30000, (1.0, 1.5, -4.0), 2), ("cycle", 45000, (1.0, 3.0, 0.0), 3),
    ("cycle", 60000, (1.0, 1.5, 0.0), 0), ("cycle", 75000, (0.0, 1.5, 0.0), 1),
])
def test_builtin_schedule_values(name, t, expect, ctx):
    scn = schedules.builtin(name, 120000 if name == "cycle" else 60000)
    p, c = jax.jit(schedules.params_at)(scn, jnp.int32(t))
    np.testing.assert_allclose([p.leg_factor, p.target_velocity, p.wind], expect, atol=1e-6)
    assert int(c) == ctx


def test_random_scenarios_are_well_formed():
    for seed in range(20):
        s = schedules.random_scenario(jax.random.key(seed), 4, 2000, 6000, p_drift=0.5)
        d, drift = np.asarray(s.duration), np.asarray(s.drift)
        assert (d[~drift] >= 2000).all() and (d[~drift] <= 6000).all()
        assert not drift[0] and not drift[-1] and not (drift[1:] & drift[:-1]).any()
        v = np.asarray(s.values)
        stat = v[~drift]
        assert (np.abs(np.diff(stat, axis=0)).sum(-1) > 0).all()  # consecutive contexts differ
        # a drift ends at the next stationary context's values
        for i in np.nonzero(drift & (d > 0))[0]:
            np.testing.assert_allclose(v[i], v[i + 1])
            mid = int(s.start[i] + d[i] // 2)
            p, _ = schedules.params_at(s, jnp.int32(mid))
            np.testing.assert_allclose(p.target_velocity, (v[i - 1, 1] + v[i, 1]) / 2, atol=1e-3)
    batch = jax.vmap(lambda k: schedules.random_scenario(k, 3, 1000, 2000))(jax.random.split(jax.random.key(0), 5))
    assert batch.start.shape == (5, 5)


def test_yaml_scenario(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("name: mine\ncontexts:\n"
                    "  - {type: stationary, duration: 1000}\n"
                    "  - {type: drift, duration: 1000, target_velocity: 2.5}\n"
                    "  - {type: stationary, duration: 500}\n")
    scn = schedules.load_yaml(path)
    p, c = schedules.params_at(scn, jnp.int32(1500))
    assert float(p.target_velocity) == pytest.approx(2.0) and int(c) == 1
    p, c = schedules.params_at(scn, jnp.int32(2200))
    assert float(p.target_velocity) == pytest.approx(2.5) and int(c) == 2


@pytest.mark.parametrize("contexts,field,fragment", [
    ([{"type": "stationary", "duration": 0}], "contexts[0].duration", "[1, 2147483647]"),
    ([{"type": "stationary", "duration": -5}], "contexts[0].duration", "[1, 2147483647]"),
    ([{"type": "stationary", "duration": 10, "leg_factr": 0.5}], "contexts[0].leg_factr", "leg_factor"),
    ([{"type": "drift", "duration": 10, "leg_factor": 0.0}], "contexts[0].type", "drift must follow"),
    ([{"type": "stationary", "duration": 10, "leg_factor": 1.5}], "contexts[0].leg_factor", "[0.0, 1.0]"),
    ([{"type": "abrupt", "duration": 10}], "contexts[0].type", "stationary"),
    ([{"type": "stationary"}], "contexts[0].duration", "required"),
    ([], "contexts", "non-empty"),
])
def test_bad_scenarios_name_the_field(contexts, field, fragment):
    with pytest.raises(ConfigError) as err:
        schedules.from_contexts(contexts)
    assert err.value.field == field and fragment in str(err.value)


def test_yaml_typo_is_reported(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("contexts:\n  - {type: stationary, duraton: 1000}\n")
    with pytest.raises(ConfigError, match="duraton.*did you mean 'duration'"):
        schedules.load_yaml(path)
    path.write_text("context:\n  - {type: stationary, duration: 1000}\n")
    with pytest.raises(ConfigError, match="did you mean 'contexts'"):
        schedules.load_yaml(path)


def _episode(env, key, scenario, n=STEPS):
    """A short run against a scenario with a fixed open-loop action sequence."""
    acts = _actions(7, n)

    def f(carry, a):
        s, t = carry
        params, truth = schedules.params_at(scenario, t)
        s, info = env.step(s, a, params)
        return (s, t + 1), (info.reward, truth)
    return jax.lax.scan(f, (env.reset(key), jnp.int32(0)), acts)[1]


def test_one_compilation_serves_every_scenario_and_vmap_matches(env):
    run = jax.jit(lambda k, s: _episode(env, k, s))
    a = schedules.from_contexts([{"duration": 10}, {"duration": 30, "leg_factor": 0.0}])
    b = schedules.from_contexts([{"duration": 20, "target_velocity": 3.0},
                                 {"type": "drift", "duration": 20, "target_velocity": 1.0}])
    keys = jax.random.split(jax.random.key(5), 2)
    singles = {(i, j): run(keys[i], s) for i in range(2) for j, s in enumerate((a, b))}
    assert run._cache_size() == 1
    batch = schedules.stack([a, b])
    vm = jax.jit(jax.vmap(jax.vmap(lambda k, s: _episode(env, k, s), (None, 0)), (0, None)))(keys, batch)
    # contact physics amplifies float32 reordering under vmap: compare within 0.05, far below the
    # spread between different seeds and scenarios (checked below)
    for (i, j), (rew, truth) in singles.items():
        np.testing.assert_allclose(vm[0][i, j], rew, atol=5e-2)
        np.testing.assert_array_equal(vm[1][i, j], truth)
    rewards = [np.asarray(r) for r, _ in singles.values()]
    assert min(np.abs(x - y).max() for n, x in enumerate(rewards) for y in rewards[n + 1:]) > 0.3
    assert int(singles[(0, 0)][1][15]) == 1 and int(singles[(0, 1)][1][5]) == 0


def _primitives(jaxpr) -> set:
    """Names of the primitives in a jaxpr and in every jaxpr nested in its equations."""
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for v in eqn.params.values():
            for j in (v if isinstance(v, (tuple, list)) else (v,)):
                j = getattr(j, "jaxpr", j)
                if hasattr(j, "eqns"):
                    out |= _primitives(j)
    return out


def test_fixed_solver_loops_match_mjx_without_data_dependent_control_flow(env):
    """solver_loops="scan": MJX's own loops' results bit for bit, with no while loop or
    conditional left in the step (each one a host round trip on a GPU)."""
    assert CFG.solver_loops == "mjx"
    fixed_env = NonStationaryHalfCheetah(EnvConfig(solver_loops="scan"))
    params = EnvParams.default()
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(7), 3))
    acts = jax.random.uniform(jax.random.key(8), (STEPS, 3, 6), minval=-1, maxval=1)

    def rollout(e):
        step = jax.vmap(e.step, in_axes=(0, 0, None))
        return jax.jit(lambda s, a: jax.lax.scan(lambda s, a: (step(s, a, params)[0],) * 2, s, a)[1].obs)
    np.testing.assert_array_equal(rollout(fixed_env)(states, acts), rollout(env)(states, acts))

    one = jax.tree.map(lambda x: x[0], states)
    fixed = _primitives(jax.make_jaxpr(fixed_env.step)(one, acts[0, 0], params).jaxpr)
    native = _primitives(jax.make_jaxpr(env.step)(one, acts[0, 0], params).jaxpr)
    assert {"while", "cond"} <= native and not {"while", "cond"} & fixed
    assert "scan" in fixed


def test_solver_loops_is_validated():
    with pytest.raises(ConfigError, match="env.solver_loops.*mjx"):
        EnvConfig(solver_loops="fast").validate()


def _host_reference(env, ps, actions, params):
    """physics="mujoco_c" written out: per env step, the float32 state and the step's inputs
    into an MjData, `n_frames` mj_step calls in float64, the state rounded to float32."""
    m = env.host.model
    d = mujoco.MjData(m)
    qpos, qvel, warm = (np.asarray(x, np.float32) for x in (ps.qpos, ps.qvel, ps.qacc_warmstart))
    scale = np.asarray(env.action_scale(params))
    out = []
    for a in np.asarray(actions, np.float32):
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = qpos, qvel, warm
        d.ctrl[:] = (a * scale).astype(np.float32)
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[1:, 0] = float(params.wind)
        for _ in range(5):
            mujoco.mj_step(m, d)
        qpos, qvel, warm = (np.asarray(x, np.float32) for x in (d.qpos, d.qvel, d.qacc_warmstart))
        out.append(np.concatenate([qpos[1:], qvel]))
    return np.stack(out)


def test_mujoco_c_physics_is_mujocos_c_step_in_the_jitted_scan(env):
    """physics="mujoco_c": a vmapped, jitted scan of env steps (three envs with different wind
    and leg factors) gives what MuJoCo's own mj_step loop gives, bit for bit; one step from the
    same states stays within the solver study's 1e-3 of MJX."""
    host_env = NonStationaryHalfCheetah(EnvConfig(physics="mujoco_c", host_threads=2))
    assert host_env.host.model.opt.iterations == CFG.solver_iterations
    assert host_env.host.model.opt.ls_iterations == CFG.ls_iterations
    params = EnvParams(leg_factor=jnp.array([1.0, 0.3, 0.0]), target_velocity=jnp.full(3, 1.5),
                       wind=jnp.array([0.0, -4.0, 2.0]))
    keys = jax.random.split(jax.random.key(3), 3)
    acts = jax.random.uniform(jax.random.key(4), (STEPS, 3, 6), minval=-1, maxval=1)

    def rollout(e):
        step = jax.vmap(e.step)
        return jax.jit(lambda s, a: jax.lax.scan(lambda s, a: (step(s, a, params)[0],) * 2, s,
                                                 a)[1].obs)
    states = jax.jit(jax.vmap(host_env.reset))(keys)
    obs = np.asarray(rollout(host_env)(states, acts))
    for i in range(3):
        ps_i = jax.tree.map(lambda x: x[i], states.pipeline_state)
        p_i = jax.tree.map(lambda x: x[i], params)
        np.testing.assert_array_equal(obs[:, i], _host_reference(host_env, ps_i, acts[:, i], p_i))

    one_step = lambda e, s: jax.jit(jax.vmap(e.step))(s, acts[0], params)[0].obs
    mjx_states = jax.jit(jax.vmap(env.reset))(keys)
    np.testing.assert_array_equal(states.obs, mjx_states.obs)  # brax's reset, without MJX
    for name in ("qpos", "qvel", "qacc_warmstart"):
        np.testing.assert_array_equal(getattr(states.pipeline_state, name),
                                      getattr(mjx_states.pipeline_state, name))
    np.testing.assert_allclose(one_step(host_env, states), one_step(env, mjx_states), atol=1e-3)


def test_host_physics_rows_split_over_threads_equal_one_thread():
    host = NonStationaryHalfCheetah(EnvConfig(physics="mujoco_c")).host
    rng = np.random.default_rng(0)
    x = np.zeros((7, host.n_in), np.float32)
    x[:, :host.model.nq + host.model.nv] = rng.normal(0.0, 0.1, (7, host.model.nq + host.model.nv))
    x[:, host.n_out:host.n_out + host.model.nu] = rng.uniform(-1, 1, (7, host.model.nu))
    one = HostPhysics(host.model, host.n_frames, threads=1)(x)
    split = HostPhysics(host.model, host.n_frames, threads=3, min_rows=2)  # shares of 2, 2 and 3 rows
    np.testing.assert_array_equal(split(x), one)
    np.testing.assert_array_equal(split(x.reshape(7, 1, -1))[:, 0], one)  # any leading batch shape
    assert not np.allclose(one[:, :host.model.nq], x[:, :host.model.nq])  # it stepped


def test_physics_is_validated():
    with pytest.raises(ConfigError, match="env.physics.*mujoco_c"):
        EnvConfig(physics="gpu").validate()
    with pytest.raises(ConfigError, match="env.solver_loops.*mjx"):
        EnvConfig(physics="mujoco_c", solver_loops="scan").validate()
