"""Results analysis: summary tables (JSON, markdown) and figures from a run's metrics files.

Reads `results/<name>/` (experiment.json, episodes.csv, contexts.csv, events.csv and, for the
Figure-4 study, loglik.csv) and writes summary.json, summary.md, returns.png and loglik.png beside
them; nothing else there is touched. `DEFINITIONS` states the rule behind every number (it is
written into both summaries). Steps are global env steps; an episode with `t_end` covers the
steps [t_end - episode_length, t_end), so it belongs to the context that holds at step t_end - 1.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
import pandas as pd
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

K_PRE = 5            # episodes before a change that give the pre-change level
N_POST = 10          # episodes after a change searched for the minimum
N_FINAL = 5          # last episodes that give the final return
RECOVER_SHARE = 0.9  # share of the drop to win back
WINDOW_EPISODES = 5  # default attribution window of a switch to a change, in episodes
AFTER_DETECTION = 5000  # steps after a change's detecting switch whose SAC updates and rollouts are counted
PROMPT_STEPS = 200   # a detection this many steps after its change or fewer is prompt
FIG_SIZE = (10, 7)   # inches; at DPI this is 1000 x 700 px
DPI = 100
LINE_STYLES = ("-", "--", ":", "-.")  # per algorithm, so that curves which coincide stay visible
# Algorithms without the CUSUM detector (config.UNUSED_SECTIONS lists "cusum" for them); not
# imported from there, since gmbcd_jax.config pulls in the whole JAX/MJX stack.
NO_DETECTOR = ("pal", "sac")

COLUMNS = {
    "episodes.csv": ("algorithm", "seed", "episode", "t_end", "return", "n_contexts"),
    "contexts.csv": ("algorithm", "seed", "t_end", "detected", "truth"),
    "events.csv": ("algorithm", "seed", "step", "source", "target", "was_new", "full"),
    "loglik.csv": ("algorithm", "seed", "member", "batch_start", "batch_end", "mean_loglik"),
}

DEFINITIONS = {
    "episode context": "an episode belongs to the true context that holds at its last step t_end - 1.",
    "change point": "the start of every true context after the first; kind 'abrupt' between two "
                    "stationary contexts, 'drift_start' into a drift, 'drift_end' out of one.",
    "statistics": "mean ± std (population std, ddof=0) over seeds of one value per seed; seeds "
                  "where the value is undefined are left out and the count kept is shown as (n/N).",
    "mean return per context": "mean return of the run's episodes that belong to the context.",
    "pre-change level": "mean return of the last {k} episodes ending at or before the change.",
    "drop": "pre-change level minus the minimum return among the first {n_post} episodes ending "
            "after the change (and inside the post-change context); negative if returns rose.",
    "recovery steps": "env steps from the change to the end of the first episode, from the one of "
                      "that minimum on and inside the post-change context, whose return is >= "
                      "pre - {lost:g} * drop (90% of the drop won back; with drop <= 0 the episode "
                      "of the minimum itself); 'not recovered' if none.",
    "final return": "mean return of the last {n_final} episodes.",
    "evaluation": "a deterministic episode (tanh of the policy mean) of the live policy in the true "
                  "context of the run's step, from a reset shared by every run and algorithm, "
                  "every eval_every episodes; 'before' a change: the last one at or before it; "
                  "'final': the run's last one; velocity: its mean x-velocity (m/s).",
    "auc": "area under the return-versus-episode curve: the sum of all episodic returns "
           "(= mean episodic return x number of episodes).",
    "switch": "an events.csv row whose target differs from its source (full-library refusals "
              "that keep the live context are counted apart as full_refusals).",
    "detection delay": "steps from a change to the first switch at or after it whose target is "
                       "not the context live at the change, before the post-change context ends; "
                       "'not detected' if none (for a drift a missing switch is what following "
                       "the drift means). 'new at detection': share of seeds whose detecting "
                       "switch created a context (a recall of a recurring context should not).",
    "handled right": "per abrupt change, 1 if it is detected at most {prompt} steps after it by a "
                     "switch to the right context, else 0 (other changes, and changes the run did "
                     "not reach {prompt} steps past or to their end: undefined); right: a new "
                     "context on the first visit of the post-change truth id, on a revisit the "
                     "detected context created while that truth id held (context 0: the first true "
                     "context's; a context whose slot a later new context reuses, "
                     "cusum.full_library = recycle_lru, until then). Per run, 'share': its mean over "
                     "the run's abrupt changes.",
    "false alarms": "switches not attributable to a true change: a switch is attributed to a "
                    "change when it is that change's detecting switch or falls less than window = "
                    "{window} steps after the latest change at or before it; otherwise, inside "
                    "a drift interval it is a drift switch; any other switch (before the first "
                    "change, or later than the window outside drifts) "
                    "is a false alarm.",
    "events not stored": "events (switches and full-library refusals) a run logged past "
                         "max_events, which events.csv does not hold (the n_switches sum of "
                         "episodes.csv minus its rows): every detection figure counts only the "
                         "stored ones.",
    "switches after detection": "switches attributed to a change that are not its detecting "
                                "switch (less than window = {window} steps after it): a recall "
                                "that does not hold, or a detection corrected; 0 when every "
                                "detection holds until the window ends.",
    "learning after detection": "SAC updates and rollout calls of the episodes ending in the "
                                "{after} steps after a change's detecting switch (episode "
                                "granularity); not detected: none counted.",
    "contexts created": "the run's largest n_contexts, against the number of distinct "
                        "stationary true contexts (recurring ones counted once).",
    "loglik slope": "per seed, the least-squares slope of the members' mean log-likelihood against "
                    "batch start, per 1000 steps (> 0: the model fits recent batches best).",
}


class Results(NamedTuple):
    experiment: dict
    episodes: pd.DataFrame
    contexts: pd.DataFrame
    events: pd.DataFrame
    loglik: pd.DataFrame | None


def _read_csv(path: Path) -> pd.DataFrame:
    df = pd.read_csv(path)
    missing = [c for c in COLUMNS[path.name] if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing} (needs {list(COLUMNS[path.name])})")
    return df


def load_results(results_dir: str | Path) -> Results:
    """The metrics files of one results directory (loglik is None without loglik.csv)."""
    d = Path(results_dir)
    experiment = json.loads((d / "experiment.json").read_text())
    events = _read_csv(d / "events.csv")
    events = events.astype({"was_new": bool, "full": bool})
    loglik = _read_csv(d / "loglik.csv") if (d / "loglik.csv").exists() else None
    return Results(experiment, _read_csv(d / "episodes.csv"), _read_csv(d / "contexts.csv"),
                   events, loglik)


# ---- the scenario ------------------------------------------------------------------------------

def true_contexts(experiment: Mapping[str, Any]) -> list[dict]:
    """The scenario's contexts, each with its [start, end) steps."""
    out = []
    for i, c in enumerate(experiment["contexts"]):
        start = int(c["start"])
        out.append(dict(c, index=i, start=start, end=start + int(c["duration"]),
                        truth_id=int(c["truth_id"])))
    return out


def change_points(contexts: Sequence[Mapping[str, Any]]) -> list[dict]:
    """One entry per true change: its step, kind and the contexts before and after it."""
    out = []
    for i in range(1, len(contexts)):
        pre, post = contexts[i - 1], contexts[i]
        kind = ("drift_start" if post["type"] == "drift" else
                "drift_end" if pre["type"] == "drift" else "abrupt")
        out.append({"index": i - 1, "step": post["start"], "kind": kind, "pre_context": i - 1,
                    "post_context": i, "post_end": post["end"]})
    return out


def distinct_stationary(contexts: Sequence[Mapping[str, Any]]) -> int:
    """Number of distinct stationary true contexts (a recurring one counts once)."""
    return len({c["truth_id"] for c in contexts if c["type"] == "stationary"})


def context_at(step: np.ndarray, contexts: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Index of the true context holding at each step."""
    starts = np.array([c["start"] for c in contexts])
    return np.clip(np.searchsorted(starts, np.asarray(step), side="right") - 1, 0, len(starts) - 1)


def episode_context(t_end: np.ndarray, contexts: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Index of the true context holding at each episode's last step t_end - 1."""
    return context_at(np.asarray(t_end) - 1, contexts)


# ---- per-run return metrics (arrays sorted by t_end) ------------------------------------------

def mean_return_per_context(t_end: np.ndarray, ret: np.ndarray,
                            contexts: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """[C] mean return of the episodes in each true context (NaN where none)."""
    idx = episode_context(t_end, contexts)
    return np.array([ret[idx == i].mean() if np.any(idx == i) else np.nan for i in range(len(contexts))])


def pre_change_level(t_end: np.ndarray, ret: np.ndarray, step: int, k: int = K_PRE) -> float:
    """Mean return of the last k episodes ending at or before `step` (NaN if none)."""
    before = ret[t_end <= step][-k:]
    return float(before.mean()) if before.size else math.nan


def drop_and_recovery(t_end: np.ndarray, ret: np.ndarray, step: int, end: int,
                      k: int = K_PRE, n_post: int = N_POST) -> tuple[float, float, float]:
    """(pre-change level, drop, recovery steps) of the change at `step`; its context ends at `end`."""
    pre = pre_change_level(t_end, ret, step, k)
    after = np.flatnonzero((t_end > step) & (t_end <= end))
    if after.size == 0 or math.isnan(pre):
        return pre, math.nan, math.nan
    first = after[:n_post]
    low = first[np.argmin(ret[first])]
    drop = pre - float(ret[low])
    later = after[after >= low]
    ok = later[ret[later] >= pre - (1 - RECOVER_SHARE) * drop]
    return pre, drop, float(t_end[ok[0]] - step) if ok.size else math.nan


# ---- per-run detection metrics (events sorted by step) -----------------------------------------

def live_context_at(ev_step: np.ndarray, ev_target: np.ndarray, is_switch: np.ndarray,
                    step: int) -> int:
    """The detected context live at `step`: the target of the last switch before it (0 at start)."""
    before = np.flatnonzero(is_switch & (ev_step < step))
    return int(ev_target[before[-1]]) if before.size else 0


def detection_delay(ev_step: np.ndarray, ev_target: np.ndarray, is_switch: np.ndarray,
                    step: int, end: int) -> tuple[float, int]:
    """(delay, index of the detecting event) of the change at `step`; (NaN, -1) if not detected."""
    live = live_context_at(ev_step, ev_target, is_switch, step)
    hit = np.flatnonzero(is_switch & (ev_step >= step) & (ev_step < end) & (ev_target != live))
    return (float(ev_step[hit[0]] - step), int(hit[0])) if hit.size else (math.nan, -1)


def slot_truths(ev_step: np.ndarray, ev_target: np.ndarray, was_new: np.ndarray,
                contexts: Sequence[Mapping[str, Any]], upto: int | None = None) -> dict[int, int]:
    """Per detected context, the truth id holding when it was created (context 0: the first's),
    by the events before index `upto` (all by default): a slot reused by a later new context
    (cusum.full_library = recycle_lru) belongs to it only from then on."""
    out = {0: int(contexts[0]["truth_id"])}
    for i in np.flatnonzero(was_new[:upto]):
        out[int(ev_target[i])] = int(contexts[int(context_at(ev_step[i], contexts))]["truth_id"])
    return out


def right_context(change: Mapping[str, Any], event: int, ev_target: np.ndarray, was_new: np.ndarray,
                  slots: Mapping[int, int], contexts: Sequence[Mapping[str, Any]]) -> float:
    """1.0 if the abrupt change's detecting event (-1: none) created a context on a first visit or
    recalled the truth's context on a revisit, else 0.0; NaN for other changes."""
    if change["kind"] != "abrupt":
        return math.nan
    if event < 0:
        return 0.0
    truth = int(contexts[change["post_context"]]["truth_id"])
    revisit = truth in {int(c["truth_id"]) for c in contexts[:change["post_context"]]}
    if not revisit:
        return float(was_new[event])
    return float(not was_new[event] and slots.get(int(ev_target[event])) == truth)


def classify_switches(ev_step: np.ndarray, changes: Sequence[Mapping[str, Any]],
                      contexts: Sequence[Mapping[str, Any]], window: int,
                      detecting: Sequence[int] = ()) -> np.ndarray:
    """Per event: 'detection' (a detecting event), 'change' (else within `window` after the latest
    change), 'drift' (else inside a drift) or 'false_alarm'."""
    steps = np.array([c["step"] for c in changes], dtype=np.int64)
    out = np.full(len(ev_step), "false_alarm", dtype=object)
    for i, s in enumerate(ev_step):
        latest = steps[steps <= s]
        if i in detecting:
            out[i] = "detection"
        elif latest.size and s - latest[-1] < window:
            out[i] = "change"
        elif any(c["type"] == "drift" and c["start"] <= s < c["end"] for c in contexts):
            out[i] = "drift"
    return out


def run_metrics(episodes: pd.DataFrame, events: pd.DataFrame, contexts: Sequence[Mapping[str, Any]],
                window: int, k: int = K_PRE, n_post: int = N_POST, detector: bool = True) -> dict:
    """Every per-seed number of one run (its rows of episodes.csv and events.csv); without a
    detector no change is judged handled right or not (NaN)."""
    ep = episodes.sort_values("t_end")
    t_end, ret = ep["t_end"].to_numpy(np.int64), ep["return"].to_numpy(np.float64)
    ev = events.sort_values("step", kind="stable")
    ev_step, ev_target = ev["step"].to_numpy(np.int64), ev["target"].to_numpy(np.int64)
    is_switch = ev_target != ev["source"].to_numpy(np.int64)
    was_new = ev["was_new"].to_numpy(bool)
    changes = change_points(contexts)
    started = [bool(t_end.size) and t_end[-1] > c["step"] for c in changes]  # else no figure of it
    nan3 = (math.nan,) * 3
    per_change = [drop_and_recovery(t_end, ret, c["step"], c["post_end"], k, n_post) if ok else nan3
                  for c, ok in zip(changes, started)]
    detections = [detection_delay(ev_step, ev_target, is_switch, c["step"], c["post_end"]) for c in changes]
    kinds = classify_switches(ev_step, changes, contexts, window, [d[1] for d in detections])[is_switch]
    reached = [t_end.size and t_end[-1] >= min(c["step"] + PROMPT_STEPS, c["post_end"]) for c in changes]
    handled = [right_context(c, d[1], ev_target, was_new, slot_truths(ev_step, ev_target, was_new, contexts, d[1]),
                             contexts) * (d[0] <= PROMPT_STEPS)
               if detector and r else math.nan for c, d, r in zip(changes, detections, reached)]
    scored = [h for h in handled if not math.isnan(h)]  # the changes right_context scores
    ev_ret, ev_vel = (ep[c].to_numpy(np.float64) if c in ep.columns else np.full(len(ep), np.nan)
                      for c in ("eval_return", "eval_velocity"))
    ev_ok = np.isfinite(ev_ret)
    ev_t, ev_ret, ev_vel = t_end[ev_ok], ev_ret[ev_ok], ev_vel[ev_ok]
    before = lambda x, step: float(x[ev_t <= step][-1]) if np.any(ev_t <= step) else math.nan
    out = {
        "mean_return_per_context": mean_return_per_context(t_end, ret, contexts).tolist(),
        "eval_before_change": [before(ev_ret, c["step"]) if ok else math.nan for c, ok in zip(changes, started)],
        "eval_velocity_before_change": [before(ev_vel, c["step"]) if ok else math.nan
                                        for c, ok in zip(changes, started)],
        "eval_final": float(ev_ret[-1]) if ev_ret.size else math.nan,
        "eval_velocity_final": float(ev_vel[-1]) if ev_vel.size else math.nan,
        "pre_change_level": [p[0] for p in per_change],
        "drop": [p[1] for p in per_change],
        "recovery_steps": [p[2] for p in per_change],
        "final_return": float(ret[-N_FINAL:].mean()),
        "auc": float(ret.sum()),
        "detection_delay": [d[0] for d in detections],
        "sac_updates_after_detection": [_work_after(ep, t_end, ev_step, d[1], "n_sac_updates") for d in detections],
        "rollouts_after_detection": [_work_after(ep, t_end, ev_step, d[1], "n_rollouts") for d in detections],
        "new_at_detection": [float(was_new[d[1]]) if d[1] >= 0 else math.nan for d in detections],
        "handled_right": handled,
        "handled_right_share": float(np.mean(scored)) if scored else math.nan,
        "n_switches": int(is_switch.sum()),
        "false_alarms": int(np.sum(kinds == "false_alarm")),
        "switches_after_detection": int(np.sum(kinds == "change")),
        "drift_switches": int(np.sum(kinds == "drift")),
        "full_refusals": int(np.sum(ev["full"].to_numpy(bool) & ~is_switch)),
        "contexts_created": int(ep["n_contexts"].max()),
    }
    if "n_switches" in ep.columns:  # events the run logged (switches and refusals) past max_events
        out["events_not_stored"] = int(ep["n_switches"].sum()) - len(ev)
    if "nonfinite" in ep.columns:
        out["nonfinite_episodes"] = int(np.sum(ep["nonfinite"].to_numpy() > 0))
    return out


def _work_after(ep: pd.DataFrame, t_end: np.ndarray, ev_step: np.ndarray, event: int, column: str) -> float:
    """The column's sum over the episodes ending in the AFTER_DETECTION steps after event (NaN:
    no event, or no such column)."""
    if event < 0 or column not in ep.columns:
        return math.nan
    at = ev_step[event]
    return float(ep[column].to_numpy(np.float64)[(t_end > at) & (t_end <= at + AFTER_DETECTION)].sum())


def loglik_slope(loglik: pd.DataFrame) -> float:
    """Least-squares slope (per 1000 steps) of the members' mean log-likelihood over batch start."""
    by_batch = loglik.groupby("batch_start")["mean_loglik"].mean()
    if by_batch.size < 2:
        return math.nan
    return float(np.polyfit(by_batch.index.to_numpy(np.float64), by_batch.to_numpy(np.float64), 1)[0] * 1000)


# ---- aggregation -------------------------------------------------------------------------------

def stat(values: Sequence[float]) -> dict:
    """{'mean', 'std', 'n'} over the finite values (mean/std None where there are none)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return {"mean": float(v.mean()) if v.size else None, "std": float(v.std()) if v.size else None,
            "n": int(v.size)}


def has_detector(algorithm: str) -> bool:
    """Whether the algorithm runs the CUSUM detector (pal and sac do not)."""
    return algorithm not in NO_DETECTOR


def _finite_or_none(x):
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _algorithms(res: Results, frame: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(frame["algorithm"]))
    return [a for a in res.experiment.get("algorithms", []) if a in present] + \
           [a for a in present if a not in res.experiment.get("algorithms", [])]


def summary_from(res: Results, k: int = K_PRE, n_post: int = N_POST, window: int | None = None) -> dict:
    """The summary dict (as written to summary.json) of loaded results."""
    exp = res.experiment
    contexts = true_contexts(exp)
    changes = change_points(contexts)
    window = WINDOW_EPISODES * int(exp["episode_length"]) if window is None else int(window)
    per_alg, per_seed = {}, {}
    for alg in _algorithms(res, res.episodes):
        ep = res.episodes[res.episodes["algorithm"] == alg]
        ev = res.events[res.events["algorithm"] == alg]
        seeds = sorted(ep["seed"].unique().tolist())
        runs = {s: run_metrics(ep[ep["seed"] == s], ev[ev["seed"] == s], contexts, window, k, n_post,
                               has_detector(alg)) for s in seeds}
        if res.loglik is not None and alg in set(res.loglik["algorithm"]):
            ll = res.loglik[res.loglik["algorithm"] == alg]
            for s in seeds:
                runs[s]["loglik_slope"] = loglik_slope(ll[ll["seed"] == s])
        agg = {"n_seeds": len(seeds), "has_detector": has_detector(alg),
               "steps_run": int(ep.groupby("seed")["t_end"].max().min())}
        for key, first in runs[seeds[0]].items():
            column = [runs[s][key] for s in seeds]
            agg[key] = [stat(vals) for vals in zip(*column)] if isinstance(first, list) else stat(column)
        per_alg[alg] = agg
        per_seed[alg] = {str(s): runs[s] for s in seeds}
    rules = {name: text.format(k=k, n_post=n_post, lost=1 - RECOVER_SHARE, n_final=N_FINAL, window=window,
                               after=AFTER_DETECTION, prompt=PROMPT_STEPS)
             for name, text in DEFINITIONS.items()}
    return _finite_or_none({
        "name": exp.get("name"), "preset": exp.get("preset"), "steps": exp.get("steps"),
        **({"cut_steps": exp["cut_steps"]} if "cut_steps" in exp else {}),
        "episode_length": exp["episode_length"],
        "parameters": {"k_pre": k, "n_post": n_post, "n_final": N_FINAL,
                       "recover_share": RECOVER_SHARE, "window": window},
        "contexts": [{key: c[key] for key in ("index", "type", "start", "end", "truth_id")}
                     for c in contexts],
        "changes": changes, "true_distinct_contexts": distinct_stationary(contexts),
        "algorithms": per_alg, "per_seed": per_seed, "definitions": rules})


# ---- markdown ----------------------------------------------------------------------------------

def format_stat(s: Mapping[str, Any], n_total: int, digits: int = 1, none: str = "—") -> str:
    """'mean ± std', with '(n/N)' when some seeds are left out and `none` when all are."""
    if s["mean"] is None:
        return none
    text = f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"
    return text + (f" ({s['n']}/{n_total})" if s["n"] < n_total else "")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
           ["| " + " | ".join(r) + " |" for r in rows]


def markdown(summary: Mapping[str, Any]) -> str:
    """summary.md: one table per section, then the definitions."""
    algs, chg = summary["algorithms"], summary["changes"]
    ctx_names = [f"c{c['index']} {c['type']} [{c['start']}, {c['end']}) id {c['truth_id']}"
                 for c in summary["contexts"]]
    chg_names = [f"{c['kind']} @ {c['step']}" for c in chg]
    lines = [f"# Summary: {summary['name']}", "",
             f"Preset `{summary['preset']}`, {summary['steps']} steps, episodes of "
             f"{summary['episode_length']} steps; mean ± std over seeds (see Definitions).", ""]
    cut = summary.get("cut_steps")
    if cut:
        lines += [f"**Cut at {cut} steps** of {summary['steps']} (`results --steps`): every run's "
                  "episodes ending by then and its events and context blocks before it; the figures "
                  "below cover only those steps (a change after them: not reached).", ""]
    short = [f"{a} {s['steps_run']}" for a, s in algs.items() if s["steps_run"] < (cut or summary["steps"] or 0)]
    if short:
        lines += [f"**Incomplete runs** (steps reached by every seed): {', '.join(short)} of "
                  f"{cut or summary['steps']}; the figures below cover only those steps (a change after "
                  "them: not reached).", ""]

    lost = [f"{a} seed {seed} {r['events_not_stored']}" for a, runs in summary.get("per_seed", {}).items()
            for seed, r in runs.items() if r.get("events_not_stored", 0) > 0]
    if lost:
        lines += [f"**Events not stored** (logged past max_events): {', '.join(lost)}; the detection "
                  "figures below count only the stored ones (raise max_events).", ""]

    def section(title, header, rows):
        lines.extend([f"## {title}", ""] + _table(header, rows) + [""])

    def per_alg(title, header, cells):  # one row per algorithm
        section(title, ["algorithm", "seeds"] + header,
                [[a, str(s["n_seeds"])] + cells(s) for a, s in algs.items()])

    def per_change(title, header, cells):  # one row per (change, algorithm); none past the steps run
        section(title, ["change", "algorithm", "seeds"] + header,
                [[name, a, str(s["n_seeds"])] + (cells(s, j) if chg[j]["step"] < s["steps_run"]
                                                 else ["not reached"] * len(header))
                 for j, name in enumerate(chg_names) for a, s in algs.items()])

    section("Mean return per true context",
            ["context"] + [f"{a} ({s['n_seeds']} seeds)" for a, s in algs.items()],
            [[name] + [format_stat(s["mean_return_per_context"][i], s["n_seeds"]) for s in algs.values()]
             for i, name in enumerate(ctx_names)])
    if chg:
        per_change("Drop at each change and steps to recover 90% of it",
                   ["pre-change level", "drop", "recovery steps"],
                   lambda s, j: [format_stat(s["pre_change_level"][j], s["n_seeds"]),
                                 format_stat(s["drop"][j], s["n_seeds"]),
                                 format_stat(s["recovery_steps"][j], s["n_seeds"], 0, "not recovered")])
    per_alg("Final return and area under the return curve",
            ["final return", "auc (sum of returns)", "final evaluation", "its velocity"],
            lambda s: [format_stat(s["final_return"], s["n_seeds"]), format_stat(s["auc"], s["n_seeds"]),
                       format_stat(s["eval_final"], s["n_seeds"]),
                       format_stat(s["eval_velocity_final"], s["n_seeds"], 2)])
    if chg:
        per_change("Evaluation before each change", ["return", "velocity"],
                   lambda s, j: [format_stat(s["eval_before_change"][j], s["n_seeds"]),
                                 format_stat(s["eval_velocity_before_change"][j], s["n_seeds"], 2)])
    na = "n/a (no detector)"
    if chg:
        per_change("Detection delay at each change", ["delay (steps)", "new at detection",
                                                      f"handled right (≤ {PROMPT_STEPS} steps)",
                                                      f"SAC updates, rollouts in {AFTER_DETECTION} steps after"],
                   lambda s, j: [format_stat(s["detection_delay"][j], s["n_seeds"], 0, "not detected"),
                                 format_stat(s["new_at_detection"][j], s["n_seeds"], 2),
                                 format_stat(s["handled_right"][j], s["n_seeds"], 2),
                                 format_stat(s["sac_updates_after_detection"][j], s["n_seeds"], 0) + ", "
                                 + format_stat(s["rollouts_after_detection"][j], s["n_seeds"], 0)]
                   if s["has_detector"] else [na] * 4)
    per_alg("Detection: false alarms and contexts created",
            ["false alarms", "switches after detection", "drift switches", "full refusals",
             "abrupt changes handled right", "contexts created / true distinct"],
            lambda s: ([format_stat(s[key], s["n_seeds"], digits)
                        for key, digits in (("false_alarms", 1), ("switches_after_detection", 1),
                                            ("drift_switches", 1), ("full_refusals", 1),
                                            ("handled_right_share", 2))]
                       if s["has_detector"] else [na] * 5) +
            [f"{format_stat(s['contexts_created'], s['n_seeds'])} / {summary['true_distinct_contexts']}"])
    if any("loglik_slope" in s for s in algs.values()):
        per_alg("Rollout-model log-likelihood during the drift (Figure 4)", ["slope per 1000 steps"],
                lambda s: [format_stat(s["loglik_slope"], s["n_seeds"], 3) if "loglik_slope" in s else "—"])
    if any("nonfinite_episodes" in s for s in algs.values()):
        per_alg("Health", ["episodes with non-finite values"],
                lambda s: [format_stat(s["nonfinite_episodes"], s["n_seeds"])
                           if "nonfinite_episodes" in s else "—"])
    lines.extend(["## Definitions", ""] +
                 [f"- **{k}**: {v}" for k, v in summary["definitions"].items()] + [""])
    return "\n".join(lines)


def summarize(results_dir: str | Path, k: int = K_PRE, n_post: int = N_POST,
              window: int | None = None) -> dict:
    """Writes summary.json and summary.md into results_dir and returns the summary dict."""
    d = Path(results_dir)
    summary = summary_from(load_results(d), k, n_post, window)
    (d / "summary.json").write_text(json.dumps(summary, indent=1))
    (d / "summary.md").write_text(markdown(summary))
    return summary


# ---- figures -----------------------------------------------------------------------------------

CMAP = ListedColormap([f"C{i}" for i in range(10)])


def _mark_changes(ax, contexts: Sequence[Mapping[str, Any]]) -> None:
    for c in contexts:
        if c["type"] == "drift":
            ax.axvspan(c["start"], c["end"], color="0.85", zorder=0, lw=0)
    for c in contexts[1:]:
        ax.axvline(c["start"], color="k", ls="--", lw=1)


def _strip(ax, edges: np.ndarray, values: np.ndarray, label: str) -> None:
    ax.pcolormesh(edges, [0, 1], (np.asarray(values) % 10)[None, :], cmap=CMAP, vmin=-0.5, vmax=9.5)
    ax.set_yticks([])
    ax.set_ylabel(label, rotation=0, ha="right", va="center", fontsize=8)


def plot_returns(res: Results, path: str | Path) -> Path:
    """Episodic return vs steps (mean ± std over seeds) above strips of detected and true contexts."""
    contexts = true_contexts(res.experiment)
    algs = _algorithms(res, res.episodes)
    fig = Figure(figsize=FIG_SIZE, dpi=DPI)
    gs = fig.add_gridspec(2 + len(algs), 1, height_ratios=[6.0] + [0.5] * (1 + len(algs)),
                          hspace=0.3, left=0.15, right=0.98, top=0.94, bottom=0.08)
    ax = fig.add_subplot(gs[0])
    for i, alg in enumerate(algs):
        ep = res.episodes[res.episodes["algorithm"] == alg]
        g = ep.groupby("t_end")["return"]
        x, m, s = g.mean().index.to_numpy(), g.mean().to_numpy(), g.std(ddof=0).to_numpy()
        ax.plot(x, m, color=f"C{i}", ls=LINE_STYLES[i % len(LINE_STYLES)], lw=1.5,
                label=f"{alg} (n={ep['seed'].nunique()})")
        ax.fill_between(x, m - s, m + s, color=f"C{i}", alpha=0.25, lw=0)
    _mark_changes(ax, contexts)
    ax.set_xlim(0, contexts[-1]["end"])
    ax.set_ylabel("episodic return")
    ax.set_title(f"{res.experiment.get('name')}: episodic return, mean ± std over seeds "
                 "(dashed: true changes, grey: drifts)", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    ax.tick_params(labelbottom=False)
    strips = []
    for j, alg in enumerate(algs):
        sa = fig.add_subplot(gs[1 + j], sharex=ax)
        runs = res.contexts[res.contexts["algorithm"] == alg]
        if len(runs):
            seed = sorted(runs["seed"].unique())[0]
            run = runs[runs["seed"] == seed].sort_values("t_end")
            t = run["t_end"].to_numpy()
            _strip(sa, np.concatenate([[0], t]), run["detected"].to_numpy(), f"{alg}\nseed {seed}")
        else:
            _strip(sa, np.array([0, contexts[-1]["end"]]), np.array([0]), f"{alg}\n(no data)")
        strips.append(sa)
    if strips:
        strips[0].set_title("detected context (colour = live context index)", fontsize=8, loc="left")
    st = fig.add_subplot(gs[-1], sharex=ax)
    _strip(st, np.array([c["start"] for c in contexts] + [contexts[-1]["end"]]),
           np.array([c["truth_id"] for c in contexts]), "true")
    for a in strips + [st]:
        _mark_changes(a, contexts)
        a.tick_params(labelbottom=a is st)
    st.set_xlabel("env steps")
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def plot_loglik(res: Results, path: str | Path) -> Path:
    """Figure 4: per algorithm, each member's mean log-likelihood per batch of real steps."""
    ll = res.loglik
    algs = _algorithms(res, ll)
    fig = Figure(figsize=FIG_SIZE, dpi=DPI)
    axes = fig.subplots(1, len(algs), sharey=True, squeeze=False)[0]
    fig.subplots_adjust(left=0.09, right=0.98, top=0.9, bottom=0.1, wspace=0.08)
    for ax, alg in zip(axes, algs):
        la = ll[ll["algorithm"] == alg]
        seed = sorted(la["seed"].unique())[0]
        run = la[la["seed"] == seed]
        for m in sorted(run["member"].unique()):
            pts = run[run["member"] == m]
            ax.scatter(pts["batch_start"], pts["mean_loglik"], s=14, color=f"C{int(m) % 10}",
                       label=f"member {m}")
        mean = la.groupby("batch_start")["mean_loglik"].mean()
        ax.plot(mean.index, mean.to_numpy(), color="k", lw=1,
                label=f"mean over members, {la['seed'].nunique()} seeds")
        ax.set_title(f"{alg} (dots: seed {seed})", fontsize=10)
        ax.set_xlabel("batch start step")
        ax.legend(fontsize=7, loc="best")
    axes[0].set_ylabel("mean log-likelihood")
    fig.suptitle("Live rollout model's mean log-likelihood on consecutive batches of real steps", fontsize=11)
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def plot_all(results_dir: str | Path) -> list[Path]:
    """Writes returns.png (and loglik.png when loglik.csv exists); returns their paths."""
    d = Path(results_dir)
    res = load_results(d)
    paths = [plot_returns(res, d / "returns.png")]
    if res.loglik is not None and len(res.loglik):
        paths.append(plot_loglik(res, d / "loglik.png"))
    return paths


def write_all(results_dir: str | Path) -> list[Path]:
    """Summary files and figures; returns every path written."""
    d = Path(results_dir)
    summarize(d)
    return [d / "summary.json", d / "summary.md"] + plot_all(d)
