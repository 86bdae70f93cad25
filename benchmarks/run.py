"""`python -m benchmarks.run` (`make bench`): every benchmark in one process, a table, a JSON file.

Parts, in this order (by priority): env (step latency, solver settings), trainer (full runs for
1, 8, 32 seeds; early, so that its peak memory is its own), peer (SB3 SAC beside the project's
sac), agent (rollouts, SAC), detection (CUSUM), models (fits). The thesis preset fits one
10-minute device call (--total-budget, 540 s): each part gets its budget while the total lasts,
plus what is left over beyond the later parts' budgets; the harness's own parts (env, trainer)
stop measuring when theirs is spent, the others are interrupted (SIGALRM) GRACE_S past it, and
a part without time left is skipped. The component parts run reduced presets (`--components
floors`: the figures that the floor sum needs) unless `--components full`. A part that fails is
recorded and the next one runs. The JSON is rewritten after every part (and trainer seed count)
to --out and, when the variable OUT is set, to $OUT/latest.json; a later run with the same
preset and device merges its parts into the same file (--fresh starts anew), so the parts can
be spread over several calls. `--set SECTION.FIELD=VALUE` (repeatable) overrides the trainer's
config, checked before any part runs.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import platform
import signal
import sys
import time
import traceback

import jax

from benchmarks import Deadline, bench_env, bench_trainer
from gmbcd_jax.envs.halfcheetah import PHYSICS

PARTS = ("env", "trainer", "peer", "agent", "detection", "models")  # by priority
BUDGET_S = {  # per part; the trainer's is shared by its seed counts
    "thesis": {"env": 60, "trainer": 290, "peer": 60, "agent": 35, "detection": 35, "models": 60},
    "tiny": {"env": 120, "trainer": 240, "peer": 150, "agent": 60, "detection": 60, "models": 60},
}
TOTAL_S = {"thesis": 540.0, "tiny": None}
GRACE_S = 30  # how long past its budget a part that cannot stop by itself is let run
# --components floors: the other parts' thesis presets cut to the figures the floor sum needs
FLOORS = {"models": lambda p: dict(p, batches=(), layouts=(), repeats=1),
          "agent": lambda p: dict(p, variants=p["variants"][:1], sac_variants=("train",), repeats=3),
          "detection": lambda p: dict(p, repeats=2)}
TARGETS = {"run_60k_s_1": 300, "run_60k_s_8": 480, "compile_s": 90, "floor_ratio": 2.0}


class PartTimeout(Exception):
    pass


def _alarm(signum, frame):
    raise PartTimeout("time budget spent (interrupted)")


def versions() -> dict:
    """Python and the versions of the packages the benchmarks use (those installed)."""
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx", "torch",
                 "stable-baselines3", "gymnasium"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def _load(path: str, preset: str, device: str) -> dict:
    """The earlier results at path if they are of this preset and device, else an empty dict."""
    try:
        with open(path) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return {}
    if old.get("preset") != preset or old.get("device") != device:
        print(f"[bench] {path} holds another preset or device: starting anew", flush=True)
        return {}
    return old


def _part(res: dict, name: str) -> dict:
    """A part's results ({} when it is missing or failed)."""
    part = res["parts"].get(name)
    return part if isinstance(part, dict) else {}


def summarize(res: dict) -> dict:
    """The headline keys, computed from the raw parts present."""
    parts = res["parts"]
    env, tr, peer = (_part(res, k) for k in ("env", "trainer", "peer"))
    out = {"env_step_us": env.get("env_step_us"),
           "env_step_us_by_physics": bench_env.variant_us(env, "physics"),
           "env_solver_recommended": env.get("recommended"),
           "run_60k_s": tr.get("run_60k_s"), "compile_s": tr.get("compile_s"),
           "run_60k_no_compile_s": {k: v.get("run_60k_s", v.get("run_60k_flat_s")) - v["compile_s"] - v["init_s"]
                                    for k, v in (tr.get("by_seeds") or {}).items()
                                    if "run_60k_s" in v or "run_60k_flat_s" in v},
           "run_60k_basis": {k: v["run_60k_basis"] for k, v in (tr.get("by_seeds") or {}).items()
                             if "run_60k_basis" in v},
           "steps_per_s": tr.get("steps_per_s"), "peak_gpu_mib": tr.get("peak_mib")}
    out.update(bench_trainer.floor_sum_60k(parts, res["preset"]))
    peer = dict(peer)
    one = (tr.get("by_seeds") or {}).get("1") or {}
    if one.get("phase_b"):
        peer["game_mbcd_s_per_1000_steps"] = 1000 / one["phase_b"]["steps_per_s"]
    out["peer"] = peer
    out["targets"] = _targets(out)
    return out


def _targets(s: dict) -> dict:
    """Where the run stands against issue 8's targets (None: not measured)."""
    run, comp = s.get("run_60k_s") or {}, s.get("compile_s") or {}
    floor = s.get("floor_sum_60k_s")
    check = lambda v, lim: None if v is None else {"value": v, "limit": lim, "met": v <= lim}
    no_compile = s.get("run_60k_no_compile_s", {}).get("1")
    basis = s.get("run_60k_basis") or {}

    def run_check(n, lim):  # with the figure's kind (measured, projected or flat) where recorded
        c = check(run.get(n), lim)
        return dict(c, basis=basis[n].split(":")[0]) if c and n in basis else c
    return {"game_mbcd_1_seed_60k_s": run_check("1", TARGETS["run_60k_s_1"]),
            "game_mbcd_8_seeds_60k_s": run_check("8", TARGETS["run_60k_s_8"]),
            "compile_s_1_seed": check(comp.get("1"), TARGETS["compile_s"]),
            # the run without its compiles (chunk and init) against the floor sum (one seed)
            "trainer_over_floor_sum": check(no_compile / floor if no_compile and floor else None,
                                            TARGETS["floor_ratio"])}


def write(res: dict, path: str) -> None:
    for k in res.pop("summary_keys", []):  # recomputed from the parts
        res.pop(k, None)
    summary = summarize(res)
    res.update(summary, summary_keys=list(summary))
    for p in [path] + ([os.path.join(os.environ["OUT"], "latest.json")] if os.environ.get("OUT") else []):
        os.makedirs(os.path.dirname(os.path.abspath(p)), exist_ok=True)
        tmp = p + ".tmp"
        with open(tmp, "w") as f:
            json.dump(res, f, indent=1, default=str)
        os.replace(tmp, p)


def _run_part(name: str, args, budget: float, total: Deadline, res: dict, out_path: str):
    """One part's results (the trainer's also written after each of its seed counts)."""
    if name == "trainer":
        old = res["parts"].get("trainer") or {}  # seed counts of an earlier call stay

        def on_seed(new):
            res["parts"]["trainer"] = bench_trainer.merge(old, new)
            write(res, out_path)
        overrides = {**args.overrides,
                     "env": {**args.overrides.get("env", {}), **env_overrides(args, res)}}
        new = bench_trainer.run(args.preset, seeds=args.seeds, steps=args.steps, budget_s=budget,
                                algorithm=trainer_algorithm(args), on_seed=on_seed,
                                overrides={k: v for k, v in overrides.items() if v} or None)
        return bench_trainer.merge(old, new)
    if name == "env":
        return bench_env.run(args.preset, budget_s=budget)
    module = importlib.import_module(f"benchmarks.bench_{name}")
    preset = args.preset
    if preset == "thesis" and args.components == "floors" and name in FLOORS:
        module.PRESETS["thesis_floors"] = FLOORS[name](module.PRESETS["thesis"])
        preset = "thesis_floors"
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(max(1, int(min(budget + GRACE_S, total.left() - 5))))
    try:
        return module.run(preset, **({"env": env_overrides(args, res)} if name == "peer" else {}))
    finally:
        signal.alarm(0)


def fastest(res: dict, kind: str) -> str | None:
    """The mode of an env option with the least single-env latency in the env part (None: not
    measured)."""
    us = {m: by_batch["1"] for m, by_batch in bench_env.variant_us(_part(res, "env"), kind).items()
          if "1" in by_batch}
    return min(us, key=us.get) if us else None


def env_overrides(args, res: dict) -> dict:
    """The trainer's and the peer's env options from --physics ("auto": the env part's fastest)."""
    out = {}
    for kind, (key, _) in bench_env.ENV_OPTIONS.items():
        value = getattr(args, key)
        value = fastest(res, kind) if value == "auto" else value
        if value:
            out[key] = value
    return out


def trainer_algorithm(args) -> str | None:
    """The trainer part's algorithm: the first of --algos (None: the preset's)."""
    return args.algos.split(",")[0] if args.algos else None


def set_overrides(items) -> dict:
    """--set SECTION.FIELD=VALUE items as a config overrides dict (VALUE read as JSON, else text)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, field = key.partition(".")
        if not (sep and dot and section and field):
            raise SystemExit(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. m2ac.model_dtype=bfloat16")
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
        out.setdefault(section, {})[field] = value
    return out


def table(res: dict) -> str:
    f = lambda v, fmt="{:.1f}": "-" if v is None else (fmt.format(v) if isinstance(v, (int, float)) else str(v))
    by = lambda d, fmt="{:.1f}": "  ".join(f"{k}: {f(v, fmt)}" for k, v in (d or {}).items()) or "-"
    rec = res.get("env_solver_recommended") or {}
    env = _part(res, "env")
    peer = res.get("peer") or {}
    sps = {k: "/".join(f(v.get(ph), "{:.0f}") for ph in ("phase_a", "phase_b"))
           for k, v in (res.get("steps_per_s") or {}).items()}
    rows = [("device", res["device"]), ("jax", res["jax_version"]),
            ("env step us by batch", by(res.get("env_step_us"))),
            ("env step us unbatched", f(env.get("env_step_us_unbatched_1"))),
            *((f"env step us, {kind} {m}, by batch", by(us))
              for kind in bench_env.ENV_OPTIONS for m, us in bench_env.variant_us(env, kind).items()),
            ("env solver recommended", f"{rec.get('setting')} ({f(rec.get('latency_us'))} us/step)"),
            *((f"trainer env.{key}", (res["parts"].get("trainer") or {}).get(key, "-"))
              for key, _ in bench_env.ENV_OPTIONS.values()),
            ("trainer compile s by seeds", by(res.get("compile_s"))),
            ("trainer steps/s phase A/B", by(sps, "{}")),
            ("run 60K s by seeds", by(res.get("run_60k_s"), "{:.0f}")),
            *((f"run 60K s, {k} seeds, basis", v) for k, v in (res.get("run_60k_basis") or {}).items()),
            ("peak GPU MiB by seeds", by(res.get("peak_gpu_mib"), "{:.0f}")),
            ("floor sum 60K s", f(res.get("floor_sum_60k_s"), "{:.0f}")),
            ("SB3 SAC s/1000 steps", f(peer.get("sb3_s_per_1000_steps"))),
            ("project sac s/1000 steps", f(peer.get("sac_s_per_1000_steps"))),
            ("game_mbcd s/1000 steps (B, 1 seed)", f(peer.get("game_mbcd_s_per_1000_steps")))]
    for k, v in ((res["parts"].get("trainer") or {}).get("by_seeds") or {}).items():
        lib = v.get("library_per_run") if isinstance(v, dict) else None
        if lib:
            rows.append((f"trainer {k} seeds: switches per run in the window",
                         f"{lib['n_switches']:.1f} ({lib['n_new']:.1f} new, {lib['n_recalls']:.1f} recalls, "
                         f"{lib['n_full_events']:.1f} full-library refusals)"))
        pr = v.get("probes") if isinstance(v, dict) else None
        if isinstance(pr, dict):
            rows.append((f"trainer {k} seeds: step ms / fit s / rollout s / SAC ms",
                         f"{pr['c_step_ms']:.2f} / {pr['c_fit_s']:.2f} / {pr['c_rollout_s']:.2f} / "
                         f"{pr['c_sac_update_ms']:.3f}"
                         + "".join(f" ({', '.join(pr[k])}: {k})" for k in ("negative", "switched") if pr.get(k))))
    for k, v in (_part(res, "env").get("host_call_us") or {}).items():
        rows.append((f"host physics call us, {k} rows, by threads", "  ".join(f"{t}: {us:.0f}" for t, us in v.items())))
    for k, v in (res.get("targets") or {}).items():
        rows.append((f"target {k}", "not measured" if v is None else
                     f"{v['value']:.1f} vs {v['limit']} -> {'met' if v['met'] else 'MISSED'}"
                     + (f" ({v['basis']})" if "basis" in v else "")))
    for k, v in res.get("part_status", {}).items():
        rows.append((f"part {k}", v))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{k.ljust(w)}  {v}" for k, v in rows)


def parser() -> argparse.ArgumentParser:
    """The command line of `python -m benchmarks.run` (tests/test_docs_commands.py parses the
    docs' commands with it)."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="thesis", choices=sorted(BUDGET_S))
    ap.add_argument("--only", default=",".join(PARTS), help="comma list of parts, of: " + ",".join(PARTS))
    ap.add_argument("--skip", default="", help="comma list of parts to leave out")
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "latest.json"))
    ap.add_argument("--seeds", type=lambda s: tuple(int(x) for x in s.split(",")), default=None,
                    help="trainer seed counts, e.g. 1,8,32")
    ap.add_argument("--steps", type=int, default=None, help="trainer window in env steps (thesis 6000)")
    ap.add_argument("--algos", default=None, help="trainer algorithm (default game_mbcd)")
    ap.add_argument("--physics", default=None, choices=PHYSICS + ("auto",),
                    help="the trainer's and the project sac's env.physics (auto: the env part's fastest)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="a trainer config override, e.g. m2ac.model_dtype=bfloat16 (repeatable)")
    ap.add_argument("--budget", default="", help="per-part seconds, e.g. trainer=400,env=200")
    ap.add_argument("--total-budget", type=float, default=None,
                    help="seconds for the whole command (thesis: 540, tiny: none); 0 = none")
    ap.add_argument("--components", default="floors", choices=("floors", "full"),
                    help="detection/agent/models: the floor figures only, or their full thesis presets")
    ap.add_argument("--fresh", "--force", action="store_true", help="do not merge into --out")
    return ap


def main(argv=None) -> dict:
    ap = parser()
    args = ap.parse_args(argv)
    sys.stdout.reconfigure(line_buffering=True)
    only = [p.strip() for p in args.only.split(",") if p.strip()]
    skip = {p.strip() for p in args.skip.split(",") if p.strip()}
    unknown = [p for p in only + list(skip) if p not in PARTS]
    if unknown:
        ap.error(f"unknown parts {unknown}; choose from {','.join(PARTS)}")
    budgets = dict(BUDGET_S[args.preset])
    for item in filter(None, args.budget.split(",")):
        k, v = item.split("=")
        budgets[k.strip()] = float(v)
    total_s = TOTAL_S[args.preset] if args.total_budget is None else (args.total_budget or None)
    total = Deadline(total_s)
    args.overrides = set_overrides(args.set)
    for key, _ in bench_env.ENV_OPTIONS.values():  # --physics and --set env.physics must agree
        flag, given = getattr(args, key), args.overrides.get("env", {}).get(key)
        if flag and given is not None and given != flag:
            ap.error(f"--{key.replace('_', '-')} {flag} and --set env.{key}={given} disagree; give one")
    if "trainer" in only and "trainer" not in skip:  # bad --set input fails before any part runs
        bench_trainer.config(args.preset, trainer_algorithm(args), args.overrides)

    device = jax.devices()[0].device_kind
    res = {} if args.fresh else _load(args.out, args.preset, device)
    res.update(device=device, backend=jax.default_backend(), jax_version=jax.__version__,
               preset=args.preset, versions=versions())
    res.setdefault("parts", {})
    res.setdefault("part_seconds", {})
    res.setdefault("part_status", {})
    print(f"[bench] {device}, jax {jax.__version__}, preset {args.preset}: {', '.join(only)}")
    todo = [p for p in PARTS if p in only and p not in skip]
    for i, name in enumerate(todo):
        # its own budget (while the total lasts) plus what the later parts' budgets leave over
        left = total.left() - 15
        budget = (budgets[name] if total_s is None else
                  min(left, budgets[name] + max(0.0, left - sum(budgets[p] for p in todo[i:]))))
        if budget < 15:
            res["part_status"][name] = "skipped: the command's total budget is spent"
            write(res, args.out)
            continue
        print(f"[bench] --- {name} (budget {budget:.0f}s)")
        t0 = time.perf_counter()
        try:
            res["parts"][name] = _run_part(name, args, budget, total, res, args.out)
            res["part_status"][name] = "ok"
            res.get("errors", {}).pop(name, None)  # an earlier call's failure of this part
        except Exception as e:  # PartTimeout or an error: keep the rest
            res["part_status"][name] = f"{type(e).__name__}: {e}"[:500]
            res.setdefault("errors", {})[name] = traceback.format_exc()[-4000:]
            print(f"[bench] {name} failed: {type(e).__name__}: {e}", flush=True)
        res["part_seconds"][name] = time.perf_counter() - t0
        write(res, args.out)
        print(f"[bench] {name}: {res['part_seconds'][name]:.0f}s, {res['part_status'][name]}")
    res["versions"] = versions()  # torch is imported by now if the peer ran
    write(res, args.out)
    print(table(res))
    print(f"[bench] wrote {args.out}" + (f" and {os.environ['OUT']}/latest.json" if os.environ.get("OUT") else ""))
    return res


if __name__ == "__main__":
    main()
