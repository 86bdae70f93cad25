"""Command line: `python -m gmbcd_jax experiment NAME|study.yaml [...]`, `results`, `compare`,
`list`, `jobs`, `claims`."""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import os
import sys
import warnings

from gmbcd_jax.validation import PRESETS, STUDY_DIR, ConfigError, check_run_args, listing, load

EPILOG = """presets (--preset):
{presets}

exit codes:
  0  done
  2  bad input, or a refusal: results that would be overwritten, a --resume of a different run,
     a results folder that another run is writing (its PID is named); nothing was written
  3  the run failed: NaN/Inf (the component, seed and steps are named) or a checkpoint failure

a run writes, in --out (default results/<name>/):
  experiment.json                 the study, its contexts and each algorithm's config
  episodes.csv contexts.csv events.csv (loglik.csv)   every algorithm's metrics, merged
  summary.md summary.json returns.png (loglik.png)    the analysis
  <algo>/                         that algorithm's tables, config.json, checkpoints/ (--resume)
"""


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (exit code 2)."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see --help)\n")


def _parser() -> argparse.ArgumentParser:
    presets = "\n".join(f"  {name:<7} {about}" for name, about in PRESETS.items())
    p = _Parser(prog="python -m gmbcd_jax", description=__doc__, epilog=EPILOG.format(presets=presets),
                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("experiment", help="run a thesis study (or a YAML study/scenario file)",
                       epilog=EPILOG.format(presets=presets), formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("name", metavar="NAME", help="a study or suite name (see `list`) or a path to a YAML file")
    e.add_argument("--seeds", help="a number of seeds n (seeds 0..n-1) or a range A:B (seeds A..B-1), which "
                   "joins the seeds already in --out (default: the study's; at most 2 at the quick preset)")
    e.add_argument("--algos", help="comma-separated algorithms: game_mbcd,mbcd,pal,sac (default: the study's)")
    e.add_argument("--steps", type=int, help="env steps per run (scales the scenario)")
    e.add_argument("--preset", help=f"one of {', '.join(PRESETS)} (below); default: thesis on an "
                   "accelerator, quick on a CPU")
    e.add_argument("--out", help="results directory (default results/<name>; for a suite, the "
                   "folder of its studies' directories, default results/)")
    e.add_argument("--force", action="store_true", help="overwrite an existing results directory (with "
                   "--seeds, only those seeds' results)")
    e.add_argument("--resume", action="store_true", help="continue the same run from its last checkpoints")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--verbose", action="store_true", help="show third-party warnings and messages")
    r = sub.add_parser("results", help="merge the algorithms' saved metrics and re-draw figures and tables")
    r.add_argument("name", metavar="NAME", help="a study name (results/<name>) or a results directory")
    r.add_argument("--out", help="results directory (default results/<name>; with --steps, the new "
                   "folder of the cut)")
    r.add_argument("--steps", type=int, help="summarize only every run's first N env steps (a multiple "
                   "of the episode length), into --out, a new folder: runs compared at one horizon")
    r.add_argument("--verbose", action="store_true", help="show third-party warnings and messages")
    c = sub.add_parser("compare", help="two results' runs side by side: per-seed measures, their "
                       "difference and Welch's t")
    c.add_argument("a", metavar="A", help="DIR or DIR:ALGO, a results folder (ALGO: its algorithm, "
                   "needed where it holds several)")
    c.add_argument("b", metavar="B", help="DIR or DIR:ALGO, runs of A's steps and contexts")
    sub.add_parser("list", help="list the built-in studies (and suites) with what each runs")
    j = sub.add_parser("jobs", help="the thesis suite's GPU jobs (experiments/jobs.tsv): done/total "
                       "and the next undone jobs' commands")
    j.add_argument("--next", type=int, default=1, metavar="N", help="show the commands of the next N "
                   "undone jobs (default 1)")
    j.add_argument("--print-commands", action="store_true", help="print only those commands, one a "
                   "line: eval \"$(python -m gmbcd_jax jobs --next 1 --print-commands)\"")
    j.add_argument("--write", action="store_true", help="rewrite the plan from its fields and the "
                   "results that have landed")
    sub.add_parser("claims", help="rewrite docs/RESULTS.md's claims table from the results of the job "
                   "plan that have landed (run `results` first where tables changed)")
    return p


def _enable_compilation_cache() -> None:
    """Reuse compiled trainers across invocations (JAX's persistent cache)."""
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "gmbcd_jax", "xla"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")


def _check_cut(src: str, out: str | None, steps: int) -> None:
    """`results --steps`: src's run is longer than steps, a multiple of its episode length, and
    out is a new (or empty) folder."""
    with open(os.path.join(src, "experiment.json")) as f:
        experiment = json.load(f)
    total, length = int(experiment.get("cut_steps", experiment["steps"])), int(experiment["episode_length"])
    if not 0 < steps < total or steps % length:
        raise ConfigError("--steps", steps, f"a multiple of the episode length ({length}) below the "
                          f"run's {total} steps")
    if not out or os.path.realpath(out) == os.path.realpath(src) or (os.path.isdir(out) and os.listdir(out)):
        raise ConfigError("--out", out, "a new or empty folder for the cut (the full summary in NAME stays)")


def _import_runtime(verbose: bool):
    """The study runner (jax, MuJoCo); unless verbose, their import chatter, warnings, logs and
    MuJoCo's warning log file (MUJOCO_LOG.TXT) stay off the terminal and the disk."""
    if not verbose:
        warnings.simplefilter("ignore")
        logging.getLogger("jax").setLevel(logging.ERROR)
    with contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO()):
        import mujoco
        from gmbcd_jax.experiments import study
    if not verbose:
        mujoco.set_mju_user_warning(lambda message: None)
    return study


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "list":
            print(listing())
            return 0
        if args.command == "jobs":
            from gmbcd_jax import jobs
            return jobs.main(args.next, args.print_commands, args.write)
        if args.command == "compare":
            from gmbcd_jax.experiments import claims
            print(claims.compare(args.a, args.b))
            return 0
        if args.command == "claims":
            from gmbcd_jax import jobs
            from gmbcd_jax.experiments import claims
            fields, _ = jobs.read_plan()
            doc = STUDY_DIR.parent / "docs" / "RESULTS.md"
            claims.write(doc, STUDY_DIR.parent / fields["out"], fields["preset"])
            print(doc)
            return 0
        if args.command == "results":
            src = args.name if os.path.isdir(args.name) else os.path.join("results", args.name)
            read = src if args.steps is not None else (args.out or src)  # --steps writes the cut to --out
            if not os.path.exists(os.path.join(read, "experiment.json")):
                raise ConfigError("NAME", args.name, f"no saved metrics in {read} (run `make experiment` first)")
            if args.steps is not None:
                _check_cut(src, args.out, args.steps)
                paths = _import_runtime(args.verbose).cut(src, args.out, args.steps)
            else:
                paths = _import_runtime(args.verbose).redraw(read)
            for path in paths:
                print(path)
            return 0
        s = load(args.name)  # every input is checked before jax and MuJoCo are imported
        algorithms = args.algos.split(",") if args.algos is not None else None
        check_run_args(args.seeds, algorithms, args.steps, args.preset)
        _enable_compilation_cache()
        outs = _import_runtime(args.verbose).run_study(
            s, seeds=args.seeds, algorithms=algorithms, steps=args.steps, preset=args.preset,
            out=args.out, force=args.force, resume=args.resume, progress=not args.no_progress)
        for out in outs:
            print(f"[gmbcd_jax] results in {out}: summary.md, returns.png, episodes.csv")
        return 0
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # numerical faults and checkpoint failures
        print(f"error: {e}", file=sys.stderr)
        return 3
