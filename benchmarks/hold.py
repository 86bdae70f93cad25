"""Long GPU work in the background of a held device machine, collected in pieces.

A device command may run 10 minutes, a held machine 30. `start` launches a plan of jobs in its
own process session (setsid), so they outlive the command that started them; each later
command runs `collect`, which waits (at most --wait seconds, or until every job has ended) and
packs what finished since the last collect, plus a snapshot of the jobs in flight, into at most
three files under --out ($OUT): losing the machine loses only the jobs in flight.

The plan is a TSV file: `phase<TAB>name<TAB>timeout_s<TAB>command`. The jobs of a phase run side by
side; a phase starts when the one before has ended. A command runs from a copy of the checkout's
code taken at start (`<dir>/src`: later edits don't reach the jobs) with `$JOB` set to its own
folder (give it `--out $JOB/...`); the JAX compilation cache is shared by every job (`<dir>/xla`).
Everything lives in `<dir>` (default `runs/hold`, git-ignored).

    python -m benchmarks.hold start PLAN.tsv          # returns at once
    python -m benchmarks.hold collect --wait 540 --out "$OUT"
    python -m benchmarks.hold status
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time

DIR = os.path.join("runs", "hold")
CODE = ("gmbcd_jax", "benchmarks", "experiments")  # copied into <dir>/src at start
SKIP = ("checkpoints", "xla")  # folders never packed (large; of no use at home)
SNAPSHOT_MAX_BYTES = 4 << 20   # the in-flight snapshot takes files up to this size


def read_plan(path: str) -> list[dict]:
    """The plan's jobs, in phase order; errors name the line and the field."""
    jobs, names = [], set()
    with open(path, newline="") as f:
        for i, row in enumerate(csv.reader(f, delimiter="\t"), 1):
            if not row or row[0].startswith("#"):
                continue
            if len(row) != 4 or not row[0].isdigit() or not row[2].isdigit():
                sys.exit(f"error: {path}:{i}: want phase<TAB>name<TAB>timeout_s<TAB>command "
                         "(phase and timeout_s integers)")
            phase, name, timeout, command = int(row[0]), row[1], int(row[2]), row[3]
            if not name.replace("_", "").replace("-", "").isalnum() or name in names:
                sys.exit(f"error: {path}:{i}: name {name!r} must be unique, of letters, digits, '_', '-'")
            names.add(name)
            jobs.append({"phase": phase, "name": name, "timeout_s": timeout, "command": command})
    if not jobs:
        sys.exit(f"error: {path}: no jobs")
    return sorted(jobs, key=lambda j: j["phase"])


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _read_json(path: str):
    with open(path) as f:
        return json.load(f)


def start(plan: str, root: str) -> None:
    jobs = read_plan(plan)
    if os.path.exists(os.path.join(root, "worker.json")):
        state = status(root)
        if state["running"]:
            sys.exit(f"error: a plan is already running in {root} (worker PID {state['worker_pid']})")
    os.makedirs(os.path.join(root, "jobs"), exist_ok=True)
    src = os.path.join(root, "src")  # the code the jobs run: later edits of the checkout don't reach them
    shutil.rmtree(src, ignore_errors=True)
    for folder in CODE:
        shutil.copytree(folder, os.path.join(src, folder), ignore=shutil.ignore_patterns("__pycache__"))
    _write_json(os.path.join(root, "plan.json"), jobs)
    log = open(os.path.join(root, "worker.log"), "a")
    worker = subprocess.Popen([sys.executable, "-m", "benchmarks.hold", "_work", "--dir", root],
                              stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                              start_new_session=True)
    _write_json(os.path.join(root, "worker.json"), {"pid": worker.pid, "started": time.time()})
    print(f"[hold] {len(jobs)} jobs in {len({j['phase'] for j in jobs})} phases started "
          f"(worker PID {worker.pid}, {root})")


def work(root: str) -> None:
    """The worker: runs each phase's jobs side by side, records each job's end in done.json."""
    jobs = _read_json(os.path.join(root, "plan.json"))
    src = os.path.abspath(os.path.join(root, "src"))
    env = dict(os.environ, PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([src] + [p for p in [os.environ.get("PYTHONPATH")] if p]),
               JAX_COMPILATION_CACHE_DIR=os.path.abspath(os.path.join(root, "xla")),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1")
    for phase in sorted({j["phase"] for j in jobs}):
        running = []
        for j in (j for j in jobs if j["phase"] == phase):
            d = os.path.abspath(os.path.join(root, "jobs", j["name"]))
            if os.path.exists(os.path.join(d, "done.json")):
                continue
            os.makedirs(d, exist_ok=True)
            log = open(os.path.join(d, "log.txt"), "w")
            p = subprocess.Popen(["bash", "-c", j["command"]], stdout=log, stderr=subprocess.STDOUT,
                                 env=dict(env, JOB=d), cwd=src, start_new_session=True)
            _write_json(os.path.join(d, "started.json"), {"pid": p.pid, "t": time.time(), **j})
            running.append((j, d, p, time.time()))
        while running:
            time.sleep(1.0)
            for item in list(running):
                j, d, p, t0 = item
                timed_out = time.time() - t0 > j["timeout_s"]
                if p.poll() is None and timed_out:
                    os.killpg(p.pid, signal.SIGTERM)
                    try:
                        p.wait(20)
                    except subprocess.TimeoutExpired:
                        os.killpg(p.pid, signal.SIGKILL)
                        p.wait()
                if p.poll() is not None:
                    _write_json(os.path.join(d, "done.json"), {
                        "rc": p.returncode, "wall_s": round(time.time() - t0, 1), "end": time.time(),
                        "timed_out": timed_out, **j})
                    running.remove(item)


def status(root: str) -> dict:
    jobs = _read_json(os.path.join(root, "plan.json")) if os.path.exists(os.path.join(root, "plan.json")) else []
    worker = _read_json(os.path.join(root, "worker.json")) if os.path.exists(os.path.join(root, "worker.json")) else {}
    alive = False
    if worker:
        try:
            os.kill(worker["pid"], 0)
            alive = True
        except OSError:
            pass
    rows = []
    for j in jobs:
        d = os.path.join(root, "jobs", j["name"])
        if os.path.exists(os.path.join(d, "done.json")):
            done = _read_json(os.path.join(d, "done.json"))
            rows.append({"name": j["name"], "state": "done", "rc": done["rc"], "wall_s": done["wall_s"],
                         "timed_out": done["timed_out"]})
        elif os.path.exists(os.path.join(d, "started.json")):
            t = _read_json(os.path.join(d, "started.json"))["t"]
            rows.append({"name": j["name"], "state": "running" if alive else "lost",
                         "elapsed_s": round(time.time() - t, 1)})
        else:
            rows.append({"name": j["name"], "state": "queued" if alive else "not started"})
    return {"worker_pid": worker.get("pid"), "running": alive, "jobs": rows, "t": time.time()}


def _add_tree(tar: tarfile.TarFile, path: str, arc: str, max_bytes: int | None = None) -> None:
    for base, dirs, files in os.walk(path):
        dirs[:] = [d for d in dirs if d not in SKIP]
        for f in files:
            full = os.path.join(base, f)
            if f.endswith(".tmp") or (max_bytes is not None and os.path.getsize(full) > max_bytes):
                continue
            tar.add(full, os.path.join(arc, os.path.relpath(full, path)))


def collect(root: str, out: str, wait: float) -> dict:
    """Waits until every job has ended or `wait` seconds pass, then packs into `out`:
    done_<n>.tar.gz (the jobs finished since the last collect), inflight.tar.gz (the running jobs'
    files so far, checkpoints excepted) and status.json."""
    t_end = time.time() + wait
    while time.time() < t_end:
        s = status(root)
        if not s["running"] or all(r["state"] == "done" for r in s["jobs"]):
            break
        time.sleep(min(5.0, max(0.0, t_end - time.time())))
    s = status(root)
    os.makedirs(out, exist_ok=True)
    packed_path = os.path.join(root, "packed.json")
    packed = _read_json(packed_path) if os.path.exists(packed_path) else []
    new = [r["name"] for r in s["jobs"] if r["state"] == "done" and r["name"] not in packed]
    if new:
        n = len([f for f in os.listdir(root) if f.startswith("done_")]) + 1
        name = f"done_{n}.tar.gz"
        with tarfile.open(os.path.join(root, name), "w:gz") as tar:
            for job in new:
                _add_tree(tar, os.path.join(root, "jobs", job), job)
        os.replace(os.path.join(root, name), os.path.join(out, name))
        open(os.path.join(root, name), "w").close()  # keeps the count
        _write_json(packed_path, packed + new)
        s["packed"] = new
    flying = [r["name"] for r in s["jobs"] if r["state"] == "running"]
    if flying:
        with tarfile.open(os.path.join(out, "inflight.tar.gz"), "w:gz") as tar:
            for job in flying:
                _add_tree(tar, os.path.join(root, "jobs", job), job, SNAPSHOT_MAX_BYTES)
    _write_json(os.path.join(out, "status.json"), s)
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.hold", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    st = sub.add_parser("start", help="launch a plan in the background (setsid)")
    st.add_argument("plan")
    co = sub.add_parser("collect", help="wait, then pack what finished")
    co.add_argument("--wait", type=float, default=540.0)
    co.add_argument("--out", default=os.environ.get("OUT", "hold_out"))
    sub.add_parser("status")
    sub.add_parser("_work")
    for s in sub.choices.values():
        s.add_argument("--dir", default=DIR)
    a = p.parse_args(argv)
    if a.cmd == "start":
        start(a.plan, a.dir)
    elif a.cmd == "_work":
        work(a.dir)
    else:
        s = collect(a.dir, a.out, a.wait) if a.cmd == "collect" else status(a.dir)
        for r in s["jobs"]:
            print("  ".join(f"{k}={v}" for k, v in r.items()))
        print(f"[hold] worker {'running' if s['running'] else 'ended'}; packed now: {s.get('packed', [])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
