"""Numerical faults stop loudly; killed runs and corrupted checkpoints resume exactly; outputs are safe."""
import csv
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import yaml
from PIL import Image

from gmbcd_jax.cli import main as cli_main
from gmbcd_jax.config import make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.experiments.analysis import COLUMNS
from gmbcd_jax.trainer import runner
from gmbcd_jax.trainer.checkpoint import CheckpointError, Checkpointer
from gmbcd_jax.validation import ConfigError

TINY = {"total_steps": 1000, "chunk_episodes": 2}
SCN = [{"duration": 500}, {"duration": 500, "target_velocity": 3.0}]


def _episodes(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algo,overrides,component", [
    ("sac", {"sac": {"lr": 1e30}}, "sac"),
    ("pal", {"fit": {"lr": 1e30}}, "model"),
])
def test_numerical_fault_names_component_seed_and_step(tmp_path, algo, overrides, component):
    cfg = make_config(algo, "tiny", dict(TINY, **overrides))
    with pytest.raises(runner.NumericalFault) as err:
        runner.run(cfg, schedules.from_contexts(SCN), [3], str(tmp_path), progress=False)
    msg = str(err.value)
    assert f"in {component}" in msg and "seed 3" in msg and "env steps" in msg
    rows = _episodes(tmp_path / "episodes.csv")
    bad = [r for r in rows if r["nonfinite"] != "0"]
    assert bad and int(bad[0]["episode"]) < cfg.n_episodes  # stopped at the first bad chunk
    ckpt = Checkpointer(tmp_path / "checkpoints")
    done = max([int(r["episode"]) + 1 for r in rows])
    assert all(s < done for s in ckpt.steps())  # the faulty chunk's state was not checkpointed
    ckpt.close()


def _study(tmp_path, name="tiny_study"):
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"name": name, "contexts": SCN, "algorithms": ["game_mbcd"],
                                    "seeds": 2, "steps": TINY["total_steps"],
                                    "overrides": {"tiny": {"chunk_episodes": 2}}}))
    return path


def _cli(args):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "gmbcd_jax", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(pred, proc, timeout=600):
    t0 = time.time()
    while not pred():
        assert proc.poll() is None, proc.stdout.read()
        assert time.time() - t0 < timeout
        time.sleep(0.05)


def test_sigkill_mid_run_and_corrupted_checkpoint_resume_exactly(tmp_path):
    study = _study(tmp_path)
    ref = tmp_path / "ref"
    assert cli_main(["experiment", str(study), "--preset", "tiny", "--out", str(ref), "--no-progress"]) == 0
    out = tmp_path / "killed"
    ckdir = out / "game_mbcd" / "checkpoints"
    # 1) SIGKILL while a chunk runs (after the first checkpoint)
    proc = _cli(["experiment", str(study), "--preset", "tiny", "--out", str(out), "--no-progress"])
    _wait_for(lambda: (ckdir / "2").is_dir(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # 2) SIGKILL while a checkpoint is being written: orbax leaves a *.orbax-checkpoint-tmp dir
    proc = _cli(["experiment", str(study), "--preset", "tiny", "--out", str(out), "--resume", "--no-progress"])
    _wait_for(lambda: any(p.name.endswith("orbax-checkpoint-tmp") for p in ckdir.iterdir())
              or (ckdir / "6").is_dir(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(int(p.name) for p in ckdir.iterdir() if p.name.isdigit())
    assert done, "no complete checkpoint survived"
    # 3) corrupt the newest complete checkpoint: the previous good one must be used
    if len(done) >= 2:
        for f in (ckdir / str(done[-1])).rglob("*"):
            if f.is_file() and f.stat().st_size > 64:
                f.write_bytes(b"\0garbage" * 8)
    assert cli_main(["experiment", str(study), "--preset", "tiny", "--out", str(out), "--resume",
                     "--no-progress"]) == 0
    assert _episodes(out / "episodes.csv") == _episodes(ref / "episodes.csv")
    with open(ref / "events.csv") as a, open(out / "events.csv") as b:
        assert a.read() == b.read()


def test_all_checkpoints_unreadable_is_a_clear_error(tmp_path):
    cfg = make_config("sac", "tiny", TINY)
    runner.run(cfg, schedules.from_contexts(SCN), [0], str(tmp_path), progress=False, max_chunks=1)
    for f in (tmp_path / "checkpoints").rglob("*"):
        if f.is_file():
            f.write_bytes(b"broken")
    with pytest.raises(CheckpointError, match="no usable checkpoint"):
        runner.run(cfg, schedules.from_contexts(SCN), [0], str(tmp_path), progress=False, resume=True)


def test_existing_results_are_not_overwritten(tmp_path, capsys):
    study = _study(tmp_path, "guarded")
    out = tmp_path / "res"
    out.mkdir()
    (out / "episodes.csv").write_text("precious")
    assert cli_main(["experiment", str(study), "--preset", "tiny", "--out", str(out)]) == 2
    assert "already holds results" in capsys.readouterr().err
    assert (out / "episodes.csv").read_text() == "precious"


def test_one_results_directory_per_run(tmp_path):
    cfg = make_config("sac", "tiny", TINY)
    with pytest.raises(ConfigError, match="one directory per seed"):
        runner.run(cfg, schedules.from_contexts(SCN), [0, 1], str(tmp_path), progress=False,
                   run_dirs=[str(tmp_path / "a")])
    assert not (tmp_path / "checkpoints").exists()


def test_unwritable_output_fails_before_training(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    cfg = make_config("sac", "tiny", TINY)
    with pytest.raises(ConfigError, match="writable directory"):
        runner.run(cfg, schedules.from_contexts(SCN), [0], str(blocker / "sub"), progress=False)


def test_failed_write_is_reported_and_earlier_rows_survive(tmp_path, monkeypatch):
    cfg = make_config("sac", "tiny", TINY)
    scn = schedules.from_contexts(SCN)
    runner.run(cfg, scn, [0], str(tmp_path), progress=False, max_chunks=1)
    before = _episodes(tmp_path / "episodes.csv")

    def disk_full(fd):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space left"):
        runner.run(cfg, scn, [0], str(tmp_path), progress=False, resume=True)
    monkeypatch.undo()
    assert _episodes(tmp_path / "episodes.csv")[:len(before)] == before
    res = runner.run(cfg, scn, [0], str(tmp_path), progress=False, resume=True)
    assert res.resumed_from == 2 and len(_episodes(tmp_path / "episodes.csv")) == cfg.n_episodes


def test_memory_stays_bounded_for_longer_runs(tmp_path):
    """State size does not grow with the number of steps, and host memory stays flat per chunk."""
    import resource
    small = make_config("sac", "tiny", {"total_steps": 1000, "chunk_episodes": 2})
    long = make_config("sac", "tiny", {"total_steps": 4000, "chunk_episodes": 2})
    scn = schedules.from_contexts([{"duration": 4000}])
    size = lambda s: sum(np.asarray(x).nbytes for x in jax.tree.leaves(
        jax.tree.map(lambda l: jax.random.key_data(l) if jax.dtypes.issubdtype(l.dtype, jax.dtypes.prng_key) else l, s)))
    a = runner.BatchRun(small, scn, [0]).init()
    b = runner.BatchRun(long, scn, [0]).init()
    assert size(a) == size(b)
    runner.run(long, scn, [0], str(tmp_path / "warm"), progress=False, max_chunks=2)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    runner.run(long, scn, [0], str(tmp_path / "warm"), progress=False, resume=True)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert grown_mb < 64, grown_mb


def test_suite_runs_its_studies_as_one_batch_and_writes_each_study(tmp_path):
    """A suite's studies share one vmapped batch per algorithm; each study gets its own files,
    with its own scenario's truth, and a summary that matches its episodes table."""
    _study(tmp_path, "two_contexts")
    one = tmp_path / "one_context.yaml"
    one.write_text(yaml.safe_dump({"name": "one_context", "contexts": [{"duration": 1000}],
                                   "algorithms": ["game_mbcd"], "seeds": 1, "steps": 1000,
                                   "overrides": {"tiny": {"chunk_episodes": 2}}}))
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump({"name": "suite", "studies": [str(tmp_path / "two_contexts.yaml"), str(one)]}))
    out = tmp_path / "res"
    assert cli_main(["experiment", str(suite), "--preset", "tiny", "--seeds", "1", "--out", str(out),
                     "--no-progress"]) == 0
    assert (out / "suite" / "batch0" / "game_mbcd" / "checkpoints").is_dir()  # one batch of 2 runs
    batch_cfg = json.loads((out / "suite" / "batch0" / "game_mbcd" / "config.json").read_text())
    for name in ("two_contexts", "one_context"):  # each study has the config its runs ran with
        assert json.loads((out / name / "game_mbcd" / "config.json").read_text()) == batch_cfg
    truth = {}
    for name in ("two_contexts", "one_context"):
        d = out / name
        for f in ("experiment.json", "episodes.csv", "contexts.csv", "events.csv", "summary.json",
                  "summary.md", "returns.png"):
            assert (d / f).is_file(), f
        with Image.open(d / "returns.png") as im:
            assert im.format == "PNG" and im.size == (1000, 700)
        eps = _episodes(d / "episodes.csv")
        assert len(eps) == 10 and {r["seed"] for r in eps} == {"0"}
        assert set(COLUMNS["episodes.csv"]) <= set(eps[0])
        truth[name] = {(int(r["t_end"]) > 500, r["truth"]) for r in _episodes(d / "contexts.csv")}
        s = json.loads((d / "summary.json").read_text())["algorithms"]["game_mbcd"]
        last = [float(r["return"]) for r in eps][-5:]
        assert s["final_return"]["mean"] == pytest.approx(np.mean(last), rel=1e-6)
        assert len(json.loads((d / "experiment.json").read_text())["contexts"]) == (2 if name == "two_contexts" else 1)
    assert truth["two_contexts"] == {(False, "0"), (True, "1")} and truth["one_context"] == {(False, "0"), (True, "0")}
