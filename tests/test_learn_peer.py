"""benchmarks.learn_peer: the project side's evaluation episode (the env under the policy's tanh
mean) against MuJoCo's C engine and a numpy policy stepped here, its determinism and length; the
reference env's reward and time limit (skipped without gymnasium); the results file's merge."""
import jax
import mujoco
import numpy as np
import pytest

from benchmarks.learn_peer import (CTRL_COST, DT, EVAL_SEED, TARGET_VELOCITY, Ours, brax_xml, merge,
                                   table)
from gmbcd_jax.detection.library import live_slot

# Steps compared with the reference: float32 round-off (XLA's matmuls against numpy's) grows
# through the contacts to O(1) within ~30 steps, so later steps are not comparable.
MATCHED = 10


def reference_rewards(cfg, policy: list[dict], qpos, qvel, n: int) -> np.ndarray:
    """n rewards of the policy's tanh mean, stepped by MuJoCo C (its state rounded to float32
    between env steps, as the env's host callback passes it)."""
    model = mujoco.MjModel.from_xml_path(brax_xml())
    model.opt.iterations, model.opt.ls_iterations = cfg.env.solver_iterations, cfg.env.ls_iterations
    frames = round(DT / model.opt.timestep)
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    out = []
    for _ in range(n):
        x = np.concatenate([d.qpos[1:], d.qvel]).astype(np.float32)
        for i, layer in enumerate(policy):
            x = x @ layer["w"] + layer["b"]
            x = np.maximum(x, 0) if i < len(policy) - 1 else x
        action = np.tanh(x[:model.nu])
        x0 = np.float32(d.qpos[0])
        d.ctrl[:] = action
        mujoco.mj_step(model, d, nstep=frames)
        for field in (d.qpos, d.qvel, d.qacc_warmstart):
            field[:] = field.astype(np.float32)
        v = (np.float32(d.qpos[0]) - x0) / DT
        out.append(-abs(v - TARGET_VELOCITY) - CTRL_COST * np.sum(action ** 2))
    return np.array(out)


@pytest.mark.slow
def test_evaluation_is_the_policy_on_the_env_deterministic_and_full_length():
    ours = Ours([0, 1], 200, {}, preset="tiny")
    runs, _, state = ours.run((100, 200))
    key = jax.random.key(EVAL_SEED)
    rewards, vel = jax.device_get(ours.evaluate(state, key))
    n = ours.cfg.episode_length
    assert rewards.shape == vel.shape == (2, n)
    again = jax.device_get(ours.evaluate(state, key))
    np.testing.assert_array_equal(again[0], rewards)
    for r, run in zip(rewards, runs):
        assert [e["steps"] for e in run["evals"]] == [100, 200] and len(run["train_returns"]) == 2
        assert run["evals"][-1]["length"] == n
        np.testing.assert_allclose(run["evals"][-1]["return"], r.sum(), rtol=1e-6)
    start = jax.device_get(jax.jit(ours.batch.trainer.env.reset)(key).pipeline_state)
    policies = jax.device_get(jax.vmap(lambda lib: live_slot(lib).agent.policy_params)(state.lib))
    for i in range(2):
        policy = jax.tree.map(lambda x: x[i], policies)
        ref = reference_rewards(ours.cfg, policy, start.qpos, start.qvel, MATCHED)
        np.testing.assert_allclose(rewards[i, :MATCHED], ref, rtol=1e-4, atol=1e-4)


def test_reference_env_reward_dt_and_time_limit():
    pytest.importorskip("gymnasium")
    from benchmarks.learn_peer import sb3_env

    env = sb3_env()
    assert env.unwrapped.dt == pytest.approx(DT)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for t in range(1000):
        a = rng.uniform(-1, 1, 6)
        _, r, terminated, truncated, info = env.step(a)
        assert r == pytest.approx(-abs(info["x_velocity"] - TARGET_VELOCITY) - CTRL_COST * np.sum(a ** 2))
        assert not terminated and truncated == (t == 999)


def test_merge_replaces_same_agent_settings_and_seed(tmp_path):
    path = str(tmp_path / "r.json")
    rec = lambda seed, ret, steps=100: {"agent": "ours", "settings": {"steps": steps, "set": {}},
                                        "seed": seed, "evals": [{"steps": 100, "return": ret}], "wall_s": 1.0}
    merge(path, [rec(0, -10.0), rec(1, -20.0)])
    out = merge(path, [rec(0, -30.0), rec(0, -5.0, steps=200)])
    assert sorted((r["settings"]["steps"], r["seed"], r["evals"][0]["return"]) for r in out) == \
        [(100, 0, -30.0), (100, 1, -20.0), (200, 0, -5.0)]
    assert "-25 +- 7" in table(out)


def test_sac_update_matches_stable_baselines3():
    """One SAC step of the project (sac.alpha_loss = log_alpha, squash_eps = 1e-6: SB3's two
    choices) equals SB3's `SAC.train` step from the same weights, batch and Gaussian noise: 20 steps
    on random batches, every parameter and log alpha compared (skipped without the peer extras)."""
    th = pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    import collections

    import gymnasium as gym
    import jax.numpy as jnp
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    from gmbcd_jax.agents.sac import SACConfig, sac_init, sac_update
    from gmbcd_jax.buffers import Transition

    obs_dim, act_dim, hidden, b = 5, 2, (32, 32), 64
    cfg = SACConfig(hidden=hidden, batch_size=b, alpha_loss="log_alpha", squash_eps=1e-6, init="torch")

    class Spaces(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    th.set_num_threads(1)
    sb3 = SAC("MlpPolicy", Spaces(), learning_starts=0, batch_size=b, device="cpu", seed=0,
              policy_kwargs={"net_arch": list(hidden)})
    sb3.set_logger(configure(None, []))
    state = sac_init(jax.random.key(0), cfg, obs_dim, act_dim)

    def linears(module):
        return [m for m in module.modules() if isinstance(m, th.nn.Linear)]

    def load(lin, w, bias):  # torch keeps [out, in]
        lin.weight.data, lin.bias.data = th.tensor(np.asarray(w).T.copy()), th.tensor(np.asarray(bias).copy())

    def sb3_policy():  # [hidden..., mu | log_std] as the project's one output layer
        *hid, mu, log_std = linears(sb3.actor)
        return ([(l.weight.T, l.bias) for l in hid] +
                [(th.cat([mu.weight, log_std.weight]).T, th.cat([mu.bias, log_std.bias]))])

    pi = state.policy_params
    for lin, layer in zip(linears(sb3.actor.latent_pi), pi[:-1]):
        load(lin, layer["w"], layer["b"])
    load(sb3.actor.mu, pi[-1]["w"][:, :act_dim], pi[-1]["b"][:act_dim])
    load(sb3.actor.log_std, pi[-1]["w"][:, act_dim:], pi[-1]["b"][act_dim:])
    for net in (sb3.critic, sb3.critic_target):
        for c, q in enumerate(net.q_networks):
            for lin, layer in zip(linears(q), state.q_params):
                load(lin, layer["w"][c], layer["b"][c])

    noise = collections.deque()  # SB3 draws pi(.|s) first, then pi(.|s'): the project's k_pi, k_next
    normal_rsample = th.distributions.Normal.rsample
    th.distributions.Normal.rsample = lambda self, shape=th.Size(): self.loc + self.scale * noise.popleft()
    rng, update = np.random.default_rng(0), jax.jit(lambda s, bt, k: sac_update(cfg, s, bt, k))
    try:
        for i in range(20):
            bt = Transition(obs=rng.normal(size=(b, obs_dim)), action=rng.uniform(-1, 1, (b, act_dim)),
                            reward=rng.normal(size=b), next_obs=rng.normal(size=(b, obs_dim)))
            bt = jax.tree.map(lambda x: np.asarray(x, np.float32), bt)
            key = jax.random.key(100 + i)
            k_next, k_pi = jax.random.split(key)
            noise.extend(th.tensor(np.asarray(jax.random.normal(k, (b, act_dim)))) for k in (k_pi, k_next))
            t = th.tensor
            samples = ReplayBufferSamples(t(bt.obs), t(bt.action), t(bt.next_obs), th.zeros(b, 1),
                                          t(bt.reward[:, None]), None)
            sb3.replay_buffer.sample = lambda *a, **k: samples
            sb3.train(gradient_steps=1, batch_size=b)
            state, _ = update(state, jax.tree.map(jnp.asarray, bt), key)
            assert not noise  # both sides drew exactly the two noise batches
    finally:
        th.distributions.Normal.rsample = normal_rsample
    detach = lambda x: x.detach().numpy()
    for (w, bias), layer in zip(sb3_policy(), state.policy_params):
        np.testing.assert_allclose(layer["w"], detach(w), atol=2e-4)
        np.testing.assert_allclose(layer["b"], detach(bias), atol=2e-4)
    for net, params in ((sb3.critic, state.q_params), (sb3.critic_target, state.target_q_params)):
        for c, q in enumerate(net.q_networks):
            for lin, layer in zip(linears(q), params):
                np.testing.assert_allclose(layer["w"][c], detach(lin.weight).T, atol=2e-4)
                np.testing.assert_allclose(layer["b"][c], detach(lin.bias), atol=2e-4)
    np.testing.assert_allclose(float(state.log_alpha), float(sb3.log_ent_coef.detach()), atol=1e-6)
    assert float(state.log_alpha) < -20 * 3e-4 * 0.5  # 20 Adam steps moved it: the test compared updates
