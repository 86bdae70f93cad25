"""Numerical faults stop loudly; killed runs and corrupted checkpoints resume exactly; outputs are safe."""
import csv
import dataclasses
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import yaml
from PIL import Image
from test_bad_inputs import tree_hash

from gmbcd_jax.cli import main as cli_main
from gmbcd_jax.config import make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.experiments.analysis import COLUMNS
from gmbcd_jax.trainer import runner
from gmbcd_jax.trainer.checkpoint import Checkpointer
from gmbcd_jax.validation import ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[1]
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


def _env():
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))


def _cli(args):
    return subprocess.Popen([sys.executable, "-m", "gmbcd_jax", *args], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(pred, proc, timeout=600):
    t0 = time.time()
    while not pred():
        assert proc.poll() is None, proc.stdout.read()
        assert time.time() - t0 < timeout
        time.sleep(0.05)


def _corrupt(step_dir) -> int:
    """Overwrites every file of a checkpoint step; returns how many it overwrote."""
    files = [f for f in step_dir.rglob("*") if f.is_file()]
    for f in files:
        f.write_bytes(b"\0garbage" * 8)
    return len(files)


def _steps(ckdir):
    return sorted(int(p.name) for p in ckdir.iterdir() if p.name.isdigit())


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the tiny study: (study file, results folder)."""
    root = tmp_path_factory.mktemp("reference")
    study = _study(root)
    assert cli_main(["experiment", str(study), "--preset", "tiny", "--out", str(root / "ref"),
                     "--no-progress"]) == 0
    assert _steps(root / "ref" / "game_mbcd" / "checkpoints") == [8, 10]
    return study, root / "ref"


def _same_results(out, ref):
    assert _episodes(out / "episodes.csv") == _episodes(ref / "episodes.csv")
    for name in ("events.csv", "contexts.csv"):
        assert (out / name).read_text() == (ref / name).read_text()


def _resume(study, out, *args):
    return cli_main(["experiment", str(study), "--preset", "tiny", "--out", str(out), "--resume",
                     "--no-progress", *args])


def _copy(reference, tmp_path):
    shutil.copytree(reference[1], tmp_path / "out")
    return tmp_path / "out", tmp_path / "out" / "game_mbcd" / "checkpoints"


def test_sigkill_mid_chunk_resumes_exactly(tmp_path, reference):
    study, ref = reference
    out = tmp_path / "killed"
    ckdir = out / "game_mbcd" / "checkpoints"
    proc = _cli(["experiment", str(study), "--preset", "tiny", "--out", str(out), "--no-progress"])
    _wait_for(lambda: (ckdir / "4").is_dir(), proc)  # orbax renames a step's folder once complete
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL and _steps(ckdir)[-1] < 10  # killed before the end
    assert _resume(study, out) == 0
    _same_results(out, ref)


def test_corrupted_newest_checkpoint_is_set_aside_and_the_run_finishes(tmp_path, reference, capsys):
    out, ckdir = _copy(reference, tmp_path)
    assert _corrupt(ckdir / "10") > 0
    assert _resume(reference[0], out) == 0  # resumes from 8 and writes episode 10 again
    log = capsys.readouterr().out
    assert "checkpoint of episode 10" in log and f"to {ckdir / '10'}.unusable" in log
    assert _steps(ckdir) == [8, 10] and (ckdir / "10.unusable").is_dir()
    _same_results(out, reference[1])
    assert _resume(reference[0], out) == 0  # and it resumes again (nothing left to run)
    _same_results(out, reference[1])


def test_stale_tmp_folder_of_a_killed_checkpoint_write_resumes_exactly(tmp_path, reference):
    out, ckdir = _copy(reference, tmp_path)
    shutil.rmtree(ckdir / "10")  # killed while writing episode 10: only orbax's tmp folder is left
    (ckdir / "10.orbax-checkpoint-tmp").mkdir()
    (ckdir / "10.orbax-checkpoint-tmp" / "partial").write_bytes(b"half a checkpoint")
    assert _steps(ckdir) == [8]
    assert _resume(reference[0], out) == 0
    assert _steps(ckdir) == [8, 10]
    _same_results(out, reference[1])


def test_all_checkpoints_unreadable_is_a_clear_error(tmp_path, reference, capsys):
    out, ckdir = _copy(reference, tmp_path)
    assert all(_corrupt(ckdir / str(s)) > 0 for s in _steps(ckdir))
    assert _resume(reference[0], out) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no usable checkpoint" in err and "--force" in err
    assert _steps(ckdir) == [8, 10]  # left as they were for the user to inspect


def test_a_second_writer_is_refused_naming_the_holder(tmp_path, reference, capsys):
    out, _ = _copy(reference, tmp_path)
    holder = subprocess.Popen(  # another run, writing game_mbcd's folder
        [sys.executable, "-c", "import sys; from gmbcd_jax.experiments import study; "
         "held = study._sole_writer([sys.argv[1]]); held.__enter__(); print('holding', flush=True); "
         "sys.stdin.read()",
         str(out / "game_mbcd")], env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert "holding\n" in iter(holder.stdout.readline, "")  # past the imports' chatter
        before = tree_hash(out)
        for flag in ("--force", "--resume"):
            assert cli_main(["experiment", str(reference[0]), "--preset", "tiny", "--out", str(out),
                             flag, "--no-progress"]) == 2
            assert capsys.readouterr().err.strip() == (
                f"error: --out='{out / 'game_mbcd'}' is invalid: is being written by another run "
                f"(PID {holder.pid}): wait for it to end, or pass another --out")
        assert tree_hash(out) == before
    finally:
        holder.communicate("")


@pytest.mark.parametrize("args,start", [
    (["--steps", "2000"], "error: steps=2000 is invalid: --resume continues the run saved in {saved}, which has 1000:"),
    (["--seeds", "1"], "error: seeds=[0] is invalid: --resume continues the run saved in {saved}, which has [0, 1]:"),
    (["--preset", "quick"], "error: preset='quick' is invalid: --resume continues the run saved in {saved}, which has 'tiny':"),
], ids=["steps", "seeds", "preset"])
def test_resume_refuses_a_different_run(tmp_path, reference, capsys, args, start):
    out, _ = _copy(reference, tmp_path)
    before = tree_hash(out)
    assert _resume(reference[0], out, *args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(start.format(saved=out / "experiment.json")) and len(err.splitlines()) == 1, err
    assert tree_hash(out) == before


def test_resume_refuses_another_study(tmp_path, reference, capsys):
    out, _ = _copy(reference, tmp_path)
    before = tree_hash(out)
    assert _resume(_study(tmp_path, "another_study"), out) == 2
    assert capsys.readouterr().err.startswith(
        "error: name='another_study' is invalid: --resume continues the run saved in")
    assert tree_hash(out) == before


def test_resume_refuses_another_config_in_the_runner(tmp_path, reference):
    out, _ = _copy(reference, tmp_path)
    cfg = make_config("game_mbcd", "tiny", dict(TINY, cusum={"h": 7.0}))
    with pytest.raises(ConfigError, match=r"^cusum.h=7.0 is invalid: --resume continues the run saved in"):
        runner.run(cfg, schedules.from_contexts(SCN), [0, 1], str(out / "game_mbcd"), progress=False, resume=True)


@pytest.mark.parametrize("args,line", [
    (["--steps", "1550"], "error: --steps=1550 is invalid: must be a multiple of env.episode_length (100)"),
    (["--steps", "1"], "error: --steps=1 is invalid: is too few for the scenario's 2 contexts"),
], ids=["steps_not_episodes", "steps_too_few"])
def test_bad_steps_found_by_the_config_change_nothing(tmp_path, reference, capsys, args, line):
    out, _ = _copy(reference, tmp_path)
    before = tree_hash(tmp_path)
    assert cli_main(["experiment", str(reference[0]), "--preset", "tiny", "--out", str(out), "--force", *args]) == 2
    assert capsys.readouterr().err.strip() == line
    assert tree_hash(tmp_path) == before


def test_added_seeds_join_the_tables_with_the_bits_of_a_batch_of_that_width(tmp_path, reference):
    """`--seeds 1:3 --force` on seeds 0-1: seed 1 runs again beside seed 2, with the bits it had
    beside seed 0 (a batch of another width would differ: test_trainer), and joins seed 0's rows."""
    out, _ = _copy(reference, tmp_path)
    assert cli_main(["experiment", str(reference[0]), "--preset", "tiny", "--out", str(out),
                     "--seeds", "1:3", "--force", "--no-progress"]) == 0
    for name in ("episodes.csv", "contexts.csv", "events.csv"):
        ref, now = (_episodes(d / "game_mbcd" / name) for d in (reference[1], out))
        seed = lambda rows, s: [r for r in rows if r["seed"] == s]
        assert seed(now, "0") == seed(ref, "0") and seed(now, "1") == seed(ref, "1"), name
        assert {r["seed"] for r in now} == {"0", "1", "2"} or name == "events.csv", name  # seed 2: none
    assert [p.name for p in (out / "game_mbcd").iterdir() if p.name.startswith("seeds_")] == []
    exp = json.loads((out / "experiment.json").read_text())
    assert exp["seeds"] == {"game_mbcd": [0, 1, 2]} and sorted(exp["cards"]["game_mbcd"]) == ["0", "1", "2"]
    assert exp["cards"]["game_mbcd"]["2"] == jax.devices()[0].device_kind
    assert json.loads((out / "summary.json").read_text())["algorithms"]["game_mbcd"]["n_seeds"] == 3


@pytest.mark.parametrize("args,line", [
    (["--seeds", "1:3"], "error: --seeds='1:3' is invalid: seeds [1] of game_mbcd are already in "
     "{out}/game_mbcd: pass --force to run them again, --resume to continue them, or other seeds "
     "(next free: 2:4)"),
    (["--seeds", "2:4", "--steps", "2000"], "error: steps=2000 is invalid: added seeds join the run "
     "saved in {out}/experiment.json, which has 1000: pass the same inputs, or --force to start over"),
], ids=["seed_present", "other_steps"])
def test_added_seeds_that_do_not_fit_are_refused_and_change_nothing(tmp_path, reference, capsys, args, line):
    out, _ = _copy(reference, tmp_path)
    before = tree_hash(tmp_path)
    assert cli_main(["experiment", str(reference[0]), "--preset", "tiny", "--out", str(out), *args]) == 2
    assert capsys.readouterr().err.strip() == line.format(out=out)
    assert tree_hash(tmp_path) == before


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


def test_compiled_programs_of_older_configs_are_released():
    """The runner keeps the programs of its JIT_CONFIGS most recent configs (each compiled
    program holds memory mappings; a process keeping all of them met Linux's limit and aborted)."""
    import gc
    import weakref
    base = make_config("sac", "tiny", TINY)
    cfgs = [dataclasses.replace(base, total_steps=100 * (i + 1)) for i in range(runner.JIT_CONFIGS + 2)]
    refs = []
    for i, c in enumerate(cfgs):
        fn = runner._jitted(c, "probe", lambda i=i: (lambda x: x + i))
        assert int(fn(1)) == 1 + i  # compiled
        refs.append(weakref.ref(fn))
        del fn
    runner._jitted(cfgs[-runner.JIT_CONFIGS], "probe", None)  # a hit: no build, most recent again
    gc.collect()
    alive = [r() is not None for r in refs]
    assert alive == [False] * 2 + [True] * runner.JIT_CONFIGS, alive
    assert list(runner._JIT_CACHE)[-1] == cfgs[-runner.JIT_CONFIGS]


@pytest.mark.parametrize("start, total, size, want", [(0, 3, 2, [2, 1]), (0, 60, 5, [5] * 12),
                                                      (4, 10, 5, [5, 1]), (10, 10, 5, [])])
def test_chunk_sizes_cover_every_episode_once(start, total, size, want):
    """Every episode from start to total in one chunk, none longer than size (the runner's and the
    detector benchmark's record loop)."""
    assert runner.chunk_sizes(start, total, size) == want


def test_a_full_library_and_events_past_max_events_are_each_said_once_per_run(capsys):
    """Two runs of a batch: run 0 refused a new context at step 700 and logged 5 events where
    max_events keeps 4; run 1 neither. Each warning names run 0's seed, once over two chunks; a
    refusal whose event was not stored says so."""
    from types import SimpleNamespace
    from gmbcd_jax.trainer.train import EventLog
    cfg = make_config("game_mbcd", "tiny", {"max_events": 4})
    ev = EventLog(step=np.array([[100, 300, 700, 800], [0, 0, 0, 0]]), source=np.zeros((2, 4), int),
                  target=np.zeros((2, 4), int), was_new=np.zeros((2, 4), bool),
                  full=np.array([[False, False, True, False], [False] * 4]), n=np.array([5, 0]))
    state = SimpleNamespace(events=ev, lib=SimpleNamespace(n_full_events=np.array([1, 0])))
    warned = set()
    for _ in range(2):
        warned = runner._warn_once(state, [7, 8], cfg, "game_mbcd", warned)
    out = capsys.readouterr().out.splitlines()
    assert warned == {("full", 0), ("lost", 0)} and len(out) == 2
    assert "seed 7: the context library is full" in out[0] and "detected at step 700" in out[0]
    assert "seed 7: more than max_events = 4 detection events" in out[1]
    late = SimpleNamespace(events=ev.replace(full=np.zeros((2, 4), bool)), lib=state.lib)
    runner._warn_once(late, [7, 8], cfg, "game_mbcd", {("lost", 0)})
    assert "detected past max_events (its event not stored) was refused" in capsys.readouterr().out


def test_the_oracle_refuses_more_true_contexts_than_slots_before_compiling(tmp_path, monkeypatch):
    """Three true contexts (one recurs) in two slots: a ConfigError naming cusum.k_max before any
    batch is built or file written; the scenario's first 500 steps (two contexts) pass."""
    scn = schedules.from_contexts([{"duration": 250, "leg_factor": f, "target_velocity": v}
                                   for f, v in ((1.0, 1.5), (0.0, 1.5), (1.0, 3.0), (1.0, 1.5))])
    cfg = make_config("game_mbcd", "tiny", {"total_steps": 1000, "cusum": {"oracle": True, "k_max": 2}})
    monkeypatch.setattr(runner, "BatchRun", lambda *a, **k: pytest.fail("a batch was built"))
    with pytest.raises(ConfigError, match=r"cusum.k_max.*3 distinct true contexts"):
        runner.run(cfg, scn, [0], str(tmp_path / "r"), progress=False)
    assert not (tmp_path / "r" / "config.json").exists()
    short = make_config("game_mbcd", "tiny", {"total_steps": 500, "cusum": {"oracle": True, "k_max": 2}})
    runner.check_oracle_slots(short, scn)  # the first 500 steps: two true contexts
    runner.check_oracle_slots(short, [scn, scn])
