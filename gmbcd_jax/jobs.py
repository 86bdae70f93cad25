"""The job plan (experiments/jobs.tsv): the thesis suite cut into GPU jobs of whole runs, each
job one `experiment` command (a study, its algorithms, a seed range), with its status read from
the results that have landed. No jax import."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys

from gmbcd_jax.validation import STUDY_DIR, check_number, load, load_study, seed_range, seed_text

PLAN = STUDY_DIR / "jobs.tsv"
SUITE = "thesis"
ALGORITHMS = ("game_mbcd", "mbcd", "pal")
EXTRA = (("stationary", "sac"),)  # the model-free reference
FIELDS = {"runs_per_job": 2, "preset": "thesis", "out": "docs/results"}  # the plan's fields, defaults
HEADER = ("job", "study", "algos", "seeds", "status")
ABOUT = """\
# The thesis suite as GPU jobs (issue 26): experiments/thesis.yaml's studies x game_mbcd, mbcd, pal
# (and sac on stationary) x each study's seeds, cut into jobs of about runs_per_job whole runs (one
# algorithm and runs_per_job seeds, or all seeds of runs_per_job // seeds algorithms). A job is done
# when every one of its runs has all its steps in <out>/<study>/episodes.csv at the plan's preset.
# `python -m gmbcd_jax jobs` lists them and the next job's command; `jobs --write` rewrites this
# file (after a change of the fields below, or when results have landed).
"""


@dataclasses.dataclass(frozen=True)
class Job:
    number: int
    study: str
    algos: tuple
    seeds: tuple
    status: str = "todo"

    def command(self, fields: dict, python: str = "python") -> str:
        """The shell command that runs the job (from the repository root)."""
        return (f"{python} -m gmbcd_jax experiment {self.study} --algos {','.join(self.algos)} "
                f"--seeds {seed_text(self.seeds)} --preset {fields['preset']} "
                f"--out {os.path.join(fields['out'], self.study)} --no-progress")


def make_jobs(runs_per_job: int) -> list[Job]:
    """The suite's jobs in study order, each algorithm's seeds in ranges of runs_per_job."""
    check_number("runs_per_job", runs_per_job, lo=1, integer=True)
    work = [(s, [a for a in ALGORITHMS if a in s.algorithms]) for s in load(SUITE).studies]
    work += [(load_study(study), [algo]) for study, algo in EXTRA]
    jobs = []
    for study, algos in work:
        n = len(study.seeds)
        if runs_per_job >= n:  # whole algorithms per job
            k = runs_per_job // n
            parts = [(tuple(algos[i:i + k]), study.seeds) for i in range(0, len(algos), k)]
        else:
            parts = [((a,), study.seeds[i:i + runs_per_job]) for a in algos for i in range(0, n, runs_per_job)]
        jobs += [Job(len(jobs) + i + 1, study.name, a, s) for i, (a, s) in enumerate(parts)]
    return jobs


def read_plan(path: os.PathLike | str = PLAN) -> tuple[dict, list[Job]]:
    """The plan's fields and jobs."""
    fields, jobs = dict(FIELDS), []
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f, delimiter="\t") if r and not r[0].startswith("#")]
    for row in rows:
        if row[0] in FIELDS:
            fields[row[0]] = int(row[1]) if isinstance(FIELDS[row[0]], int) else row[1]
        elif row[0].isdigit():
            jobs.append(Job(int(row[0]), row[1], tuple(row[2].split(",")), seed_range("seeds", row[3]), row[4]))
    return fields, jobs


def write_plan(path: os.PathLike | str, fields: dict, jobs: list[Job]) -> None:
    with open(path, "w", newline="") as f:
        f.write(ABOUT)
        w = csv.writer(f, delimiter="\t", lineterminator="\n")
        w.writerows([k, v] for k, v in fields.items())
        w.writerow(HEADER)
        w.writerows([j.number, j.study, ",".join(j.algos), seed_text(j.seeds), j.status] for j in jobs)


def landed(fields: dict, study: str) -> dict[str, set]:
    """Per algorithm, the seeds whose runs in <out>/<study>/episodes.csv reached the study's steps,
    if that folder holds runs at the plan's preset."""
    d = STUDY_DIR.parent / fields["out"] / study
    if not (d / "episodes.csv").exists() or not (d / "experiment.json").exists():
        return {}
    exp = json.loads((d / "experiment.json").read_text())
    if exp.get("preset") != fields["preset"]:
        return {}
    out: dict[str, set] = {}
    with open(d / "episodes.csv", newline="") as f:
        for r in csv.DictReader(f):
            if int(r["t_end"]) >= exp["steps"]:
                out.setdefault(r["algorithm"], set()).add(int(r["seed"]))
    return out


def with_status(fields: dict, jobs: list[Job]) -> list[Job]:
    """The jobs with their status from the results that have landed."""
    done = {s: landed(fields, s) for s in {j.study for j in jobs}}
    return [dataclasses.replace(j, status="done" if all(set(j.seeds) <= done[j.study].get(a, set())
                                                       for a in j.algos) else "todo") for j in jobs]


def main(next_n: int, print_commands: bool, write: bool, path: os.PathLike | str = PLAN) -> int:
    """`python -m gmbcd_jax jobs`: the plan with done/total and the next undone jobs' commands."""
    check_number("--next", next_n, lo=0, integer=True)
    fields, jobs = read_plan(path)
    if write:
        jobs = make_jobs(fields["runs_per_job"])
    jobs = with_status(fields, jobs)
    if write:
        write_plan(path, fields, jobs)
    todo = [j for j in jobs if j.status == "todo"][:next_n]
    commands = [j.command(fields, sys.executable if print_commands else "python") for j in todo]
    if print_commands:
        print("\n".join(commands))
        return 0
    done = sum(j.status == "done" for j in jobs)
    print(f"{path}: {done}/{len(jobs)} jobs done; runs_per_job {fields['runs_per_job']}, preset "
          f"{fields['preset']}, results in {fields['out']}/<study>/")
    for j in jobs:
        print(f"{j.number:>4}  {j.status:<4}  {j.study:<13} {','.join(j.algos):<20} {seed_text(j.seeds)}")
    if commands:
        print("next:\n" + "\n".join(commands))
    return 0

