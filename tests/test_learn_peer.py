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
    start = jax.device_get(ours.batch.trainer.env.reset(key).pipeline_state)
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
