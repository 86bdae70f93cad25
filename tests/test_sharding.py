"""Runs sharded over several devices (4 forced CPU devices, in a subprocess) equal one-device runs
(the tiny preset's host physics: one callback steps every device's envs)."""
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import csv, sys
    import jax, numpy as np
    from gmbcd_jax.config import make_config
    from gmbcd_jax.envs import schedules
    from gmbcd_jax.trainer import runner
    assert len(jax.devices()) == 4, jax.devices()
    out = sys.argv[1]
    cfg = make_config("pal", "tiny", {"total_steps": 400, "chunk_episodes": 2})
    scn = schedules.from_contexts([{"duration": 200}, {"duration": 200, "target_velocity": 3.0}])
    sharded = runner.run(cfg, scn, [0, 1, 2, 3], out + "/sharded", progress=False)
    leaf = sharded.state.lib.slots.agent.log_alpha
    assert len(leaf.sharding.device_set) == 4, leaf.sharding
    single = runner.run(cfg, scn, [0, 1, 2, 3], out + "/single", progress=False, devices=jax.devices()[:1])
    padded = runner.run(cfg, scn, [0, 1, 2], out + "/padded", progress=False)
    rows = {k: list(csv.DictReader(open(f"{out}/{k}/episodes.csv"))) for k in ("sharded", "single", "padded")}
    # same per-device batch (one run a device): identical results, the padding run unreported
    assert sorted({r["seed"] for r in rows["padded"]}) == ["0", "1", "2"]
    assert rows["padded"] == [r for r in rows["sharded"] if r["seed"] != "3"]
    # one device, four runs: other kernels, so float32 rounding may differ and grow through the
    # chaotic contact dynamics; the work schedule and the layout of the results are the same
    cols = ["seed", "episode", "t_end", "n_fits", "n_rollouts", "n_sac_updates", "nonfinite"]
    assert [[r[c] for c in cols] for r in rows["single"]] == [[r[c] for c in cols] for r in rows["sharded"]]
    tot = lambda res: {k: np.asarray(v).tolist() for k, v in jax.device_get(res.state.totals).items()}
    assert tot(sharded) == tot(single)
    print("SHARDING-OK")
""")


def test_sharded_runs_equal_single_device_runs_and_uneven_batches_are_padded(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], env=env,
                          capture_output=True, text=True, timeout=1200)
    assert "SHARDING-OK" in proc.stdout, (f"exit status {proc.returncode} (negative: killed by that "
                                          f"signal)\n" + proc.stdout[-3000:] + proc.stderr[-3000:])
