"""Where a jitted computation spends its device time: kernels by total time, from a profiler trace.

`python -m benchmarks.kernel_profile [CASE ...] [--seeds 1,8] [--top 25] [--out PATH]` runs each
case (thesis sizes, vmapped over seeds) once to compile and warm up, once timed, then once under
`jax.profiler.trace`, and prints JSON (also written to --out): wall seconds, device busy seconds
(the union of the device's kernel intervals), kernel launches, time by kernel class (gemm, copy,
XLA's fusion kinds) and the kernels of most total time.
Busy close to wall means the kernels' own run time is the cost; busy far below it, their
launches and the gaps between them.

Cases: sac (sac_train, 256 updates on the trainer's mixed batches), fit_sub and fit_all (3
epochs of a convergence fit on D_sub = 4096 rows, and on 60000 rows of a 100000-row buffer),
rollout and rollout_bf16 (one M2AC rollout call, members in float32 or bfloat16), env_steps
(the trainer's first episode with no training period, `physics="mujoco_c"`: the env step with
nothing due, host callbacks included; needs brax and MuJoCo). The first call's time (compile
included) and XLA_FLAGS are reported too, so a flag sweep is one process per flag set.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import shutil
import sys
import tempfile
import time

import jax

from benchmarks import bench_agent, bench_models, bench_trainer
from gmbcd_jax.models.ensemble import ensemble_init
from gmbcd_jax.envs.schedules import builtin
from gmbcd_jax.models.training import FitConfig, make_fit
from gmbcd_jax.trainer.runner import BatchRun

SAC_UPDATES = 256
FIT_EPOCHS = 3


def _sac_case(seeds: int):
    fn, args = bench_agent.sac_case(bench_agent.PRESETS["thesis"], seeds, "train", SAC_UPDATES)
    return fn, args, {"updates": SAC_UPDATES}


def _rollout_case(model_dtype: str):
    def build(seeds: int):
        fn, args, flops = bench_agent.rollout_case(bench_agent.PRESETS["thesis"], seeds, model_dtype)
        return fn, args, {"rollouts": 1, "gflop": flops / 1e9}
    return build


def _fit_case(name: str):
    def build(seeds: int):
        p = bench_models.PRESETS["thesis"]
        ens = bench_models.ensemble_config(p)
        cfg = FitConfig(batch_size=p["batch"], max_epochs=FIT_EPOCHS, patience=FIT_EPOCHS + 1)
        data, mask = bench_models.datasets(p)[name][1]
        fit = jax.vmap(make_fit(ens, cfg), in_axes=(0, None, None, None))
        keys = jax.random.split(jax.random.key(0), seeds)
        return fit, (keys, ensemble_init(jax.random.key(1), ens), data, mask), {"epochs": FIT_EPOCHS}
    return build


def _env_steps_case(seeds: int):
    cfg = bench_trainer.config("thesis", overrides={"env": {"physics": "mujoco_c"}})
    batch = BatchRun(cfg, builtin("drift_leg", cfg.total_steps), list(range(seeds)))
    params = bench_trainer.probe_params(batch.params, "none")
    return batch.chunk(1), (batch.init(), params), {"env_steps": cfg.episode_length}


CASES = {"sac": _sac_case, "fit_sub": _fit_case("sub"), "fit_all": _fit_case("all"),
         "rollout": _rollout_case("float32"), "rollout_bf16": _rollout_case("bfloat16"),
         "env_steps": _env_steps_case}


def _device_pids(meta: list) -> set:
    return {e["pid"] for e in meta if e.get("name") == "process_name"
            and "/device:" in e.get("args", {}).get("name", "")}


def kernel_class(name: str) -> str:
    """gemm (matmuls, XLA's or cuBLAS's), copy, cub (CUB's sorts and scans), or XLA's fusion kind
    (loop, input = reduction, ...) read from a kernel's name."""
    low = name.lower()
    if "gemm" in low or "cutlass" in low or "cublas" in low or "dot" in low:
        return "gemm"
    if "memcpy" in low or "memset" in low or low.startswith("copy"):
        return "copy"
    if "cub::" in low:
        return "cub"
    return low.split("_")[0]


def kernel_summary(events: list, top: int) -> dict:
    """Busy time (the union of the device's intervals), launches, time by kernel class and the
    top kernels by total time, from the events of a perfetto trace (times in us)."""
    pids = _device_pids([e for e in events if e.get("ph") == "M"])
    spans = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids]
    by, by_class = collections.defaultdict(lambda: [0.0, 0]), collections.defaultdict(float)
    for e in spans:
        by[e["name"]][0] += e["dur"]
        by[e["name"]][1] += 1
        by_class[kernel_class(e["name"])] += e["dur"]
    busy, end = 0.0, float("-inf")
    for s, d in sorted((e["ts"], e["dur"]) for e in spans):
        busy += max(0.0, s + d - max(s, end))
        end = max(end, s + d)
    first = min((e["ts"] for e in spans), default=0.0)
    return {"busy_s": busy / 1e6, "device_span_s": (end - first) / 1e6 if spans else 0.0,
            "launches": len(spans),
            "class_us": {k: round(v, 1) for k, v in sorted(by_class.items(), key=lambda kv: -kv[1])},
            "top": [{"name": k[:160], "us": round(v[0], 1), "n": v[1]}
                    for k, v in sorted(by.items(), key=lambda kv: -kv[1][0])[:top]]}


def profile(fn, args, top: int, save: str | None = None) -> dict:
    """Wall time of the first call of jit(fn)(*args) (compile included) and of a warm call,
    untraced and traced, and the traced call's kernel summary (Python calls untraced: host
    callbacks keep their cost); the trace is copied to save."""
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    jax.block_until_ready(jitted(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(jitted(*args))
    untraced = time.perf_counter() - t0
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True, profiler_options=options):
            t0 = time.perf_counter()
            jax.block_until_ready(jitted(*args))
            wall = time.perf_counter() - t0
        path = glob.glob(os.path.join(d, "**", "perfetto_trace.json.gz"), recursive=True)[0]
        if save:
            shutil.copyfile(path, save)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    names = sorted({e["args"]["name"] for e in events if e.get("name") == "process_name"})
    return {"wall_s": wall, "untraced_wall_s": untraced, "first_call_s": first, "processes": names,
            **kernel_summary(events, top)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help=f"of {', '.join(CASES)} (default: all)")
    ap.add_argument("--seeds", default="1,8")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--save-dir", help="where to copy each case's perfetto trace")
    ap.add_argument("--out", help="also write the JSON here")
    a = ap.parse_args(argv)
    for case in a.cases:
        if case not in CASES:
            ap.error(f"case {case!r}: choose from {', '.join(CASES)}")
    a.cases = a.cases or list(CASES)
    out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__,
           "xla_flags": os.environ.get("XLA_FLAGS", "")}
    for case in a.cases:
        for seeds in (int(s) for s in a.seeds.split(",")):
            fn, args, units = CASES[case](seeds)
            save = a.save_dir and os.path.join(a.save_dir, f"trace_{case}_{seeds}.json.gz")
            r = profile(fn, args, a.top, save)
            out[f"{case}_{seeds}seed"] = {**units, **r}
            print(f"[profile] {case} x{seeds}: wall {r['wall_s']:.4f} s ({r['untraced_wall_s']:.4f} s "
                  f"untraced), busy {r['busy_s']:.4f} s, {r['launches']} launches", file=sys.stderr, flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
