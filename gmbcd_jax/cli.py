"""Command line: `python -m gmbcd_jax experiment NAME|study.yaml [...]`, `results`, `list`."""
from __future__ import annotations

import argparse
import os
import sys

from gmbcd_jax.validation import ConfigError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gmbcd_jax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("experiment", help="run a thesis study (or a YAML study/scenario file)")
    e.add_argument("name", help="a study or suite name (see `list`) or a path to a YAML file")
    e.add_argument("--seeds", type=int, help="number of seeds (default: the study's)")
    e.add_argument("--algos", help="comma-separated algorithms: game_mbcd,mbcd,pal,sac")
    e.add_argument("--steps", type=int, help="env steps per run (scales the scenario)")
    e.add_argument("--preset", help="thesis (Appendix B sizes) or quick (CPU-sized); "
                   "default: thesis on an accelerator, quick on a CPU")
    e.add_argument("--out", help="results directory (default results/<name>; for a suite, the "
                   "folder of its studies' directories, default results/)")
    e.add_argument("--force", action="store_true", help="overwrite an existing results directory")
    e.add_argument("--resume", action="store_true", help="continue from the last checkpoints")
    e.add_argument("--no-progress", action="store_true")
    r = sub.add_parser("results", help="merge the algorithms' saved metrics and re-draw figures and tables")
    r.add_argument("name", help="a study name (results/<name>) or a results directory")
    r.add_argument("--out", help="results directory (default results/<name>)")
    sub.add_parser("list", help="list the built-in studies")
    return p


def _enable_compilation_cache() -> None:
    """Reuse compiled trainers across invocations (JAX's persistent cache)."""
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "gmbcd_jax", "xla"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    _enable_compilation_cache()
    try:
        from gmbcd_jax.experiments import study as studies
        if args.command == "list":
            print("\n".join(studies.known_studies()))
            return 0
        if args.command == "results":
            out = args.out or (args.name if os.path.isdir(args.name) else os.path.join("results", args.name))
            if not os.path.exists(os.path.join(out, "experiment.json")):
                raise ConfigError("NAME", args.name, f"no saved metrics in {out} (run `make experiment` first)")
            for path in studies.redraw(out):
                print(path)
            return 0
        s = studies.load(args.name)
        outs = studies.run_study(
            s, seeds=args.seeds, algorithms=args.algos.split(",") if args.algos else None,
            steps=args.steps, preset=args.preset, out=args.out, force=args.force,
            resume=args.resume, progress=not args.no_progress)
        for out in outs:
            print(f"[gmbcd_jax] results in {out}: summary.md, returns.png, episodes.csv")
        return 0
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # numerical faults and checkpoint failures
        print(f"error: {e}", file=sys.stderr)
        return 3
