"""benchmarks/hold.py: a plan runs in its own process session, phase after phase, and collect packs
what finished, once, plus the jobs in flight."""
import json
import os
import subprocess
import sys
import tarfile
import time

import pytest

from benchmarks import hold

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "benchmarks.hold", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_plan_runs_in_phases_with_timeouts_and_collect_packs_each_job_once(tmp_path):
    plan = tmp_path / "plan.tsv"
    plan.write_text("# a comment\n"
                    "1\tfirst\t30\techo one > $JOB/out.txt; pwd > $JOB/cwd.txt\n"
                    "2\tslow\t2\tsleep 60\n"
                    "2\tside\t30\tcat $JOB/../first/out.txt > $JOB/seen.txt; sleep 4\n")
    root = tmp_path / "hold"
    assert _cli("start", str(plan), "--dir", str(root)).returncode == 0
    out1 = tmp_path / "out1"
    first = _cli("collect", "--wait", "1", "--out", str(out1), "--dir", str(root))
    assert first.returncode == 0
    # the worker runs on in its own session; wait for the plan's end and its exit
    s = {"running": True}
    for _ in range(60):
        s = hold.status(str(root))
        if all(r["state"] == "done" for r in s["jobs"]) and not s["running"]:  # the worker exited too
            break
        time.sleep(1)
    rows = {r["name"]: r for r in s["jobs"]}
    assert rows["first"]["rc"] == 0 and rows["side"]["rc"] == 0
    assert rows["slow"]["timed_out"] and rows["slow"]["rc"] != 0 and rows["slow"]["wall_s"] < 30
    # phase 2 started after phase 1 ended, from the code copy
    assert (root / "jobs" / "side" / "seen.txt").read_text().strip() == "one"
    assert (root / "jobs" / "first" / "cwd.txt").read_text().strip() == str(root / "src")
    assert (root / "src" / "benchmarks" / "hold.py").exists()
    out2 = tmp_path / "out2"
    assert _cli("collect", "--wait", "5", "--out", str(out2), "--dir", str(root)).returncode == 0
    packed = {}
    for out in (out1, out2):
        for name in os.listdir(out):
            if name.startswith("done_"):
                with tarfile.open(out / name) as tar:
                    jobs = {m.name.split("/")[0] for m in tar.getmembers()}
                assert not packed.keys() & jobs  # each finished job packed once
                packed.update(dict.fromkeys(jobs, name))
    assert set(packed) == {"first", "slow", "side"}
    status = json.loads((out2 / "status.json").read_text())
    assert not status["running"] and len(status["jobs"]) == 3
    assert len(os.listdir(out2)) <= 8


def test_plan_errors_name_the_line(tmp_path):
    plan = tmp_path / "bad.tsv"
    plan.write_text("1\tok\t10\ttrue\nx\tbad\t10\ttrue\n")
    with pytest.raises(SystemExit, match="bad.tsv:2"):
        hold.read_plan(str(plan))
    plan.write_text("1\tsame\t10\ttrue\n2\tsame\t10\ttrue\n")
    with pytest.raises(SystemExit, match="unique"):
        hold.read_plan(str(plan))
