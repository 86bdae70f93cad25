"""The job plan covers the suite once, its status follows the results that landed, and the CLI
prints the next job's command without importing jax."""
import collections
import csv
import json
import subprocess
import sys

import pytest
from test_bad_inputs import PROBE, ROOT, _env

from gmbcd_jax import jobs
from gmbcd_jax.validation import load, load_study


def _runs(plan):
    return collections.Counter((j.study, a, s) for j in plan for a in j.algos for s in j.seeds)


@pytest.mark.parametrize("runs_per_job", [1, 2, 5, 10])
def test_the_plan_runs_every_run_of_the_suite_once_in_jobs_of_that_size(runs_per_job):
    plan = jobs.make_jobs(runs_per_job)
    want = {(s.name, a, seed) for s in load("thesis").studies for a in ("game_mbcd", "mbcd", "pal")
            if a in s.algorithms for seed in s.seeds} | {("stationary", "sac", s) for s in load_study("stationary").seeds}
    runs = _runs(plan)
    assert set(runs) == want and set(runs.values()) == {1}
    assert all(len(j.algos) * len(j.seeds) <= runs_per_job for j in plan)
    assert [j.number for j in plan] == list(range(1, len(plan) + 1))
    if runs_per_job == 2:
        assert len(plan) == 54 and plan[0].command(jobs.FIELDS) == (
            "python -m gmbcd_jax experiment stationary --algos game_mbcd --seeds 0:2 --preset thesis "
            "--out docs/results/stationary --no-progress")


def test_the_committed_plan_is_up_to_date():
    fields, plan = jobs.read_plan()
    assert plan == jobs.with_status(fields, jobs.make_jobs(fields["runs_per_job"]))


def _landed(root, study, preset, ends):
    """A results folder whose episodes.csv has one last episode per (algorithm, seed): ends."""
    d = root / study
    d.mkdir(parents=True)
    (d / "experiment.json").write_text(json.dumps({"preset": preset, "steps": 60000}))
    with open(d / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["algorithm", "seed", "episode", "t_end", "return"])
        for (algo, seed), t_end in ends.items():
            w.writerows([algo, seed, e, (e + 1) * 1000, -1.0] for e in range(t_end // 1000))


def test_status_and_next_commands_follow_the_results(tmp_path, capsys):
    path = tmp_path / "jobs.tsv"
    fields = dict(jobs.FIELDS, out=str(tmp_path / "res"))
    jobs.write_plan(path, fields, [])
    _landed(tmp_path / "res", "stationary", "thesis", {("game_mbcd", 0): 60000, ("game_mbcd", 1): 60000,
                                                        ("game_mbcd", 2): 60000, ("game_mbcd", 3): 30000})
    _landed(tmp_path / "res", "abrupt_leg", "quick", {("game_mbcd", 0): 60000, ("game_mbcd", 1): 60000})
    assert jobs.main(2, False, True, path) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{path}: 1/54 jobs done; runs_per_job 2, preset thesis")
    _, plan = jobs.read_plan(path)
    assert [j.status for j in plan[:4]] == ["done", "todo", "todo", "todo"]  # seed 3 did not end
    assert [j.status for j in plan if j.study == "abrupt_leg"] == ["todo"] * 9  # another preset
    assert jobs.main(2, True, False, path) == 0
    assert capsys.readouterr().out.splitlines() == [j.command(fields, sys.executable) for j in plan[1:3]]


def test_jobs_prints_the_next_command_without_importing_jax(tmp_path):
    res = subprocess.run([sys.executable, "-c", PROBE, "jobs", "--print-commands"], cwd=ROOT,
                         env=_env(), capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    fields, plan = jobs.read_plan()
    todo = [j for j in plan if j.status == "todo"]
    assert res.stdout.splitlines() == [j.command(fields, sys.executable) for j in todo[:1]]
