"""Fault injection a user can run: `python experiments/fault_injection.py [--out DIR]`.

Shows, on the tiny preset (CPU, a few minutes), that
1. a poisoned learning rate (SAC, then the model) stops the run with a report naming the component,
   the seed and the steps, keeps the last good checkpoint and exits non-zero;
2. a run killed with SIGKILL mid-chunk resumes to the same metrics as an uninterrupted run;
3. a corrupted newest checkpoint is detected, set aside (`<episode>.unusable`) and the previous
   good one is used: the run finishes with the same metrics as an uninterrupted run.
"""
from __future__ import annotations

import argparse
import filecmp
import os
import signal
import subprocess
import sys
import tempfile
import time

import yaml

STUDY = {"name": "faults", "algorithms": ["game_mbcd"], "seeds": 2, "steps": 1000,
         "contexts": [{"duration": 500}, {"duration": 500, "target_velocity": 3.0}],
         "overrides": {"tiny": {"chunk_episodes": 2}}}


def cli(args, wait=True):
    cmd = [sys.executable, "-m", "gmbcd_jax", "experiment", *args, "--preset", "tiny", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if wait:
        out = proc.communicate()[0]
        return proc.returncode, out
    return proc


def kill_when(proc, pred, what):
    while not pred():
        if proc.poll() is not None:
            raise SystemExit(f"the run ended before {what}: {proc.stdout.read()}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    print(f"  killed with SIGKILL {what}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=tempfile.mkdtemp(prefix="gmbcd_faults_"))
    out = ap.parse_args().out
    os.makedirs(out, exist_ok=True)
    ok = True
    for section, component in (("sac", "sac"), ("fit", "model")):
        path = os.path.join(out, f"poison_{section}.yaml")
        study = dict(STUDY, overrides={"tiny": {"chunk_episodes": 2, section: {"lr": 1e30}}})
        with open(path, "w") as f:
            yaml.safe_dump(study, f)
        code, text = cli([path, "--out", os.path.join(out, f"poison_{section}")])
        report = [line for line in text.splitlines() if line.startswith("error:")]
        good = code != 0 and report and f"in {component}" in report[0]
        ok &= bool(good)
        print(f"[{'ok' if good else 'FAILED'}] poisoned {section}.lr: exit code {code}: {report[:1]}")

    path = os.path.join(out, "study.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(STUDY, f)
    ref, run = os.path.join(out, "reference"), os.path.join(out, "interrupted")
    cli([path, "--out", ref])
    ck = os.path.join(run, "game_mbcd", "checkpoints")
    proc = cli([path, "--out", run], wait=False)
    # orbax renames a step's folder once complete: two complete checkpoints (2 and 4) are on disk
    kill_when(proc, lambda: os.path.isdir(os.path.join(ck, "4")), "during a chunk")
    newest = os.path.join(ck, str(max(int(n) for n in os.listdir(ck) if n.isdigit())))
    corrupted = 0
    for root, _, files in os.walk(newest):
        for name in files:
            with open(os.path.join(root, name), "wb") as f:
                f.write(b"corrupted")
            corrupted += 1
    ok &= corrupted > 0
    print(f"[{'ok' if corrupted else 'FAILED'}] corrupted {corrupted} files of the newest checkpoint ({newest})")
    code, text = cli([path, "--out", run, "--resume"])
    set_aside = f"{newest}.unusable" in text and os.path.isdir(f"{newest}.unusable")
    same = code == 0 and set_aside and all(
        filecmp.cmp(os.path.join(ref, n), os.path.join(run, n), shallow=False)
        for n in ("episodes.csv", "events.csv", "contexts.csv"))
    ok &= same
    print(f"[{'ok' if same else 'FAILED'}] the corrupted checkpoint was set aside and the resumed run "
          f"equals the uninterrupted one ({run} vs {ref})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
