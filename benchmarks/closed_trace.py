"""The detector's own state in a closed-loop run (issue 32): what W, the mean shift's m and the gate did.

Runs a study's contexts for one algorithm at a preset, the seeds as one vmapped batch, with
`Config.trace_detection` (the detector decides: no oracle), and saves per seed and step the state
each step starts from, W [K_max + 1] (last: "new") and resid_mean m [D], with the live slot z, the
true context id and the gate's inputs (the live CUSUM ensemble's disagreement and samples). It
tables windows of --window steps: live and true context, the largest W of "new", the share of steps
the gate was open, ||m|| at the window's end and what "new" under cusum.new_mode mean gains per
step on a steady shift mu of the standardized residuals, ||mu||^2 / 2 - new_cost - noise, with
noise = D / (2 (2 new_tau - 1)) the running mean's own (its variance is 1 / (2 new_tau - 1) per
output): above 0 for W to grow at all, above h / 200 for a change to be found within 200 steps.
The table estimates it from the observed m, whose E||m||^2 = ||mu||^2 + 2 noise:
||m||^2 / 2 - new_cost - 2 noise. A second table shows the gate around every true change: the live
slot's disagreement (median) and the gate's open share in the --window steps before it, in the
first 300 steps after it and in the 700 after those, and the first switch after it. A third
shows where the evidence for "new" came from after every change: W of "new"'s moves on the open-gate
steps split by the disagreement at --split (the public code's gate, 0.5, by default).

    python -m benchmarks.closed_trace benchmarks/holds/wind_thesis_models_mean.yaml --seeds 0,1 --from 10000 --out runs/trace_mean.npz
    python -m benchmarks.closed_trace benchmarks/holds/wind_thesis_models_mean.yaml --load runs/trace_mean.npz  # redraws the tables
"""
from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
import pandas as pd

from benchmarks.detector import per_step
from gmbcd_jax.config import make_config, merge
from gmbcd_jax.detection.cusum import cusum_gate
from gmbcd_jax.envs import schedules
from gmbcd_jax.experiments.analysis import PROMPT_STEPS, WINDOW_EPISODES, run_metrics, true_contexts
from gmbcd_jax.experiments.study import context_rows, study_contexts
from gmbcd_jax.trainer.runner import BatchRun, chunk_sizes
from gmbcd_jax.validation import load_study

FIELDS = ("W", "resid_mean", "z", "truth")


def study_config(study_path: str, preset: str, overrides=None, algorithm: str | None = None):
    """(study, the Config its run at the preset traces)."""
    study = load_study(study_path)
    over = merge(dict(study.overrides.get(preset, {}) or {}), overrides or {})
    return study, make_config(algorithm or study.algorithms[0], preset,
                              {**over, "total_steps": study.steps, "trace_detection": True})


def trace(study, cfg, seeds) -> dict:
    """Per-seed arrays [seeds, steps, ...] of FIELDS plus the live slot's disagreement and samples,
    and per-episode returns [seeds, episodes], of the study run under cfg (study_config)."""
    batch = BatchRun(cfg, schedules.from_contexts(study_contexts(study)), list(seeds))
    state, parts, t0 = batch.init(), [], time.perf_counter()
    for n in chunk_sizes(0, cfg.n_episodes, cfg.chunk_episodes):
        state, m = batch.chunk(n)(state, batch.params)
        flat = per_step(jax.device_get(m.trace), len(seeds))
        z = flat["z"][..., None]
        parts.append({**{k: flat[k] for k in FIELDS},
                      "disagreement": np.take_along_axis(flat["disagreement"], z, -1)[..., 0],
                      "samples": np.take_along_axis(flat["steps"], z, -1)[..., 0],
                      "ret": np.asarray(jax.device_get(m.ret))[:len(seeds)]})
        print(f"[closed_trace] {sum(p['z'].shape[1] for p in parts)} steps, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}


def windows(cfg, d: dict, window: int, start: int = 0) -> str:
    """The markdown table of every seed's windows from step `start` on."""
    c = cfg.cusum
    noise = d["resid_mean"].shape[-1] / (2 * (2 * c.new_tau - 1))
    gate = np.asarray(cusum_gate(d["samples"], d["disagreement"], c.params()))
    rows = ["| seed | steps | live z | true id | max W new | gate open | ||m|| at end | ||m||^2/2 - cost - 2 noise |",
            "|---|---|---|---|---|---|---|---|"]
    for s in range(d["z"].shape[0]):
        for t in range(start, d["z"].shape[1], window):
            w = slice(t, t + window)
            m = np.linalg.norm(d["resid_mean"][s, min(t + window, d["z"].shape[1]) - 1])
            rows.append(f"| {s} | {t}-{t + window} | {d['z'][s, t]} | {d['truth'][s, t]} | "
                        f"{d['W'][s, w, -1].max():.1f} | {gate[s, w].mean():.2f} | {m:.2f} | "
                        f"{m * m / 2 - c.new_cost - 2 * noise:+.2f} |")
    return "\n".join(rows)


CHANGE_SPANS = ((0, 300), (300, 1000))  # steps after a change the changes table splits


def changes(cfg, d: dict, window: int, after=CHANGE_SPANS) -> str:
    """The markdown table of the gate around every seed's true changes (where the true id moves):
    the window before each and the spans `after` it."""
    gate = np.asarray(cusum_gate(d["samples"], d["disagreement"], cfg.cusum.params()))
    spans = [(-window, 0), *after]
    head = " | ".join(f"{a:+d}..{b:+d}: disagreement, open" for a, b in spans)
    rows = [f"| seed | change | true id | live z, its samples | {head} | first switch (step: from -> to) |",
            "|---|---|---|---|" + "---|" * len(spans) + "---|"]
    n = d["z"].shape[1]
    for s in range(d["z"].shape[0]):
        truth, z = d["truth"][s], d["z"][s]
        at = np.flatnonzero(np.diff(truth)) + 1
        for i, t in enumerate(at):
            cells = []
            for a, b in spans:
                w = slice(max(t + a, 0), min(t + b, n))
                cells.append(f"{np.median(d['disagreement'][s, w]):.2f}, {gate[s, w].mean():.2f}")
            end = at[i + 1] if i + 1 < len(at) else n
            moved = np.flatnonzero(z[t:end] != z[t - 1])
            sw = f"{t + moved[0]}: {z[t - 1]} -> {z[t + moved[0]]}" if moved.size else "none"
            rows.append(f"| {s} | {t} | {truth[t - 1]} -> {truth[t]} | {z[t - 1]}, {d['samples'][s, t - 1]} | "
                        + " | ".join(cells) + f" | {sw} |")
    return "\n".join(rows)


def moves(cfg, d: dict, split: float, span: int = 1000) -> str:
    """The markdown table of what W of "new" did on the open-gate steps after every seed's true
    changes, until the first switch, the next change or `span` steps: the steps split by the live
    slot's disagreement (below `split` or not), their count, the mean move of W on those where W
    stays above 0 (the step's log-ratio, after costs and clip) and the share on which W rose."""
    gate = np.asarray(cusum_gate(d["samples"], d["disagreement"], cfg.cusum.params()))
    rows = [f"| seed | change | true id | open steps: disagreement < {split:g}, not | "
            "W new's mean move where it stays > 0: below, not | W new rose: below, not |",
            "|---|---|---|---|---|---|"]
    n = d["z"].shape[1]
    for s in range(d["z"].shape[0]):
        truth, z, W = d["truth"][s], d["z"][s], d["W"][s, :, -1]
        at = np.flatnonzero(np.diff(truth)) + 1
        for i, t in enumerate(at):
            end = min(t + span, at[i + 1] if i + 1 < len(at) else n, n - 1)
            moved = np.flatnonzero(z[t:end + 1] != z[t - 1])
            end = t + moved[0] - 1 if moved.size else end  # the switch's step resets W: left out
            step = np.arange(t, max(end, t))
            step = step[gate[s, step]]
            below = d["disagreement"][s, step] < split
            dW = W[step + 1] - W[step]
            kept = (W[step] > 0) & (W[step + 1] > 0)
            cells = [(below.sum(), (~below).sum()),
                     [f"{dW[m].mean():+.2f}" if m.any() else "-" for m in (below & kept, ~below & kept)],
                     [f"{(dW[m] > 0).mean():.2f}" if m.any() else "-" for m in (below, ~below)]]
            rows.append(f"| {s} | {t} | {truth[t - 1]} -> {truth[t]} | "
                        + " | ".join(f"{a}, {b}" for a, b in cells) + " |")
    return "\n".join(rows)


def study_true_contexts(study) -> list[dict]:
    """The study's true contexts as a run's analysis reads them from experiment.json."""
    contexts = study_contexts(study)
    return true_contexts({"contexts": context_rows(contexts, schedules.from_contexts(contexts))})


def trace_results(cfg, d: dict, s: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Seed s's trace as the run's tables (episodes, events); an event's step is the transition
    that switched (z moves on the next step), as the trainer logs it."""
    z = d["z"][s]
    at = np.flatnonzero(np.diff(z)) + 1
    seen = np.maximum.accumulate(np.r_[0, z[at]])  # the highest slot opened so far
    events = pd.DataFrame({"step": at - 1, "source": z[at - 1], "target": z[at],
                           "was_new": z[at] > seen[:-1], "full": False})
    ret = d["ret"][s]
    t_end = cfg.episode_length * np.arange(1, ret.size + 1)
    episodes = pd.DataFrame({"t_end": t_end, "return": ret,
                             "n_contexts": 1 + np.searchsorted(events["step"][events["was_new"]].to_numpy(), t_end)})
    return episodes, events


def detections(study, cfg, d: dict) -> str:
    """The markdown table of every seed's switches and returns in the run summary's terms
    (gmbcd_jax.experiments.analysis.run_metrics): each change's delay, false alarms, switches after
    detection, changes handled right, contexts, AUC and final return (a delay counts to the
    switching transition, a step before the second table's first switch, where z has moved)."""
    rows = [f"| seed | delay per change (steps) | handled right (≤ {PROMPT_STEPS}) | false alarms | "
            "switches after detection | contexts | AUC | final return |", "|---|---|---|---|---|---|---|---|"]
    contexts = study_true_contexts(study)
    for s in range(d["z"].shape[0]):
        episodes, events = trace_results(cfg, d, s)
        m = run_metrics(episodes, events, contexts, WINDOW_EPISODES * cfg.episode_length)
        delays = ", ".join("-" if np.isnan(x) else f"{x:.0f}" for x in m["detection_delay"])
        right = [h for h in m["handled_right"] if not np.isnan(h)]
        rows.append(f"| {s} | {delays} | {int(sum(right))} of {len(right)} | {m['false_alarms']} | "
                    f"{m['switches_after_detection']} | {m['contexts_created']} | {m['auc']:,.0f} | "
                    f"{m['final_return']:,.0f} |")
    return "\n".join(rows)


def main(argv=None) -> None:
    from benchmarks.run import set_overrides
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("study", help="a study name or YAML path")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--algorithm", default=None, help="default: the study's first")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--window", type=int, default=250)
    ap.add_argument("--from", dest="start", type=int, default=0, help="first step tabled")
    ap.add_argument("--out", default=os.path.join("runs", "closed_trace.npz"))
    ap.add_argument("--split", type=float, default=0.5, help="disagreement that splits the "
                    "open-gate steps after each change in the third table (default: the public "
                    "code's gate)")
    ap.add_argument("--load", metavar="FILE.npz", help="table a saved trace (of this study, preset "
                    "and --set) instead of running")
    a = ap.parse_args(argv)
    study, cfg = study_config(a.study, a.preset, set_overrides(a.set), a.algorithm)
    if a.load:
        with np.load(a.load) as f:
            d = {k: f[k] for k in f.files}
    else:
        seeds = [int(s) for s in a.seeds.split(",")]
        d = trace(study, cfg, seeds)
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        np.savez_compressed(a.out, seeds=np.asarray(seeds), **d)
    print(windows(cfg, d, a.window, a.start))
    print()
    print(changes(cfg, d, a.window))
    print()
    print(moves(cfg, d, a.split))
    print()
    print(detections(study, cfg, d))


if __name__ == "__main__":
    main()
