"""The thesis's claims tested on the results that have landed (docs/results/<study>/summary.json):
each claim is a few tests of one per-seed measure between two algorithms (or of one algorithm's
measure against 0), each with a verdict by `RULE`; `write` puts the table into docs/RESULTS.md
between the CLAIMS markers; `compare` tables two results' runs by the same kind of per-seed test.
No jax import."""
from __future__ import annotations

import json
import math
import pathlib
import warnings
from typing import NamedTuple

import numpy as np
from scipy import stats

from gmbcd_jax.experiments.analysis import PROMPT_STEPS, format_stat, has_detector, stat
from gmbcd_jax.validation import ALGORITHMS, ConfigError

ALPHA = 0.05
MIN_SEEDS = 3
START, END = "<!-- claims:start -->", "<!-- claims:end -->"
RULE = (f"Welch's t-test on the per-seed values (one-sample t-test against 0 where a claim is about "
        f"one algorithm's sign): **reproduced** when the one-sided p < {ALPHA} in the claimed "
        f"direction, **not reproduced** when it is < {ALPHA} in the opposite one, **unclear** "
        f"otherwise or with fewer than {MIN_SEEDS} seeds of an algorithm; a claim of several tests "
        "is reproduced when all are, not reproduced when one is, and unclear otherwise; **not "
        "measured** without data at the preset.")
MEASURES = {
    "auc": "AUC: the sum of the run's episodic returns",
    "final_return": "final return: mean return of the run's last 5 episodes",
    "context_return": "mean return of the run's episodes in the change's post-change context",
    "drop": "drop: mean return of the 5 episodes before the change minus the lowest of the 10 after it",
    "recovery_steps": "steps from the change until an episode wins back 90% of the drop (not "
                      "recovered: the steps to the context's end)",
    "transfer": "final return minus the mean return of the 5 episodes before the change (< 0: "
                "negative transfer)",
    "loglik_slope": "least-squares slope per 1000 steps of the live rollout model's mean "
                    "log-likelihood over the batches of 30K-38K (> 0: fits recent batches best)",
}

# `compare`'s per-seed measures of a summary.json, each with its table's digits; the detector's
# ("—" for an algorithm without one).
COMPARED = {"auc": 1, "final_return": 1, "eval_final": 1, "handled_right_share": 2,
            "false_alarms": 1, "switches_after_detection": 1, "contexts_created": 1}
DETECTION = ("handled_right_share", "false_alarms", "switches_after_detection", "contexts_created")


class Test(NamedTuple):
    """`algo`'s measure is greater (sign +1) or smaller (-1) than `other`'s, or than 0 (other None)."""
    study: str
    measure: str
    algo: str
    other: str | None
    sign: int


def _vs(study, measure, sign, others=("mbcd", "pal")):
    return [Test(study, measure, "game_mbcd", o, sign) for o in others]


CLAIMS = [
    ("Game-MBCD beats MBCD and PAL in sample efficiency and asymptotic return on a stationary "
     "context (Fig. 2)", _vs("stationary", "auc", 1) + _vs("stationary", "final_return", 1)),
    ("Model-based Game-MBCD is more sample-efficient than model-free SAC (the Dyna-style premise)",
     _vs("stationary", "auc", 1, ("sac",))),
    ("It follows a leg drift where MBCD drops, with a higher return than both (Fig. 3)",
     _vs("drift_leg", "context_return", 1) + _vs("drift_leg", "drop", -1, ("mbcd",))),
    ("Its rollout model fits recent batches best during the drift (sigmoid), MBCD's the old ones (Fig. 4)",
     [Test("loglik_drift", "loglik_slope", "game_mbcd", None, 1),
      Test("loglik_drift", "loglik_slope", "mbcd", None, -1)]),
    ("It keeps a high return under a velocity drift; MBCD and PAL drop (Fig. 5)",
     _vs("drift_vel", "context_return", 1) + _vs("drift_vel", "drop", -1)),
    ("Smaller drop and faster recovery after an abrupt leg failure; PAL shows negative transfer (Fig. 6)",
     _vs("abrupt_leg", "drop", -1) + _vs("abrupt_leg", "recovery_steps", -1)
     + [Test("abrupt_leg", "transfer", "pal", None, -1)]),
    ("The same for an abrupt velocity change (Fig. 7)",
     _vs("abrupt_vel", "drop", -1) + _vs("abrupt_vel", "recovery_steps", -1)
     + [Test("abrupt_vel", "transfer", "pal", None, -1)]),
]


def per_seed(summary: dict, algo: str, measure: str) -> list[float]:
    """The measure's value for each of algo's seeds (change and context: the study's first change)."""
    runs = summary.get("per_seed", {}).get(algo, {})
    change = summary["changes"][0] if summary.get("changes") else None
    out = []
    for run in runs.values():
        if measure in COMPARED or measure == "loglik_slope":
            v = run.get(measure)
        elif measure == "context_return":
            v = run["mean_return_per_context"][change["post_context"]]
        elif measure == "recovery_steps":
            v = run["recovery_steps"][0]
            v = change["post_end"] - change["step"] if v is None else v
        elif measure == "transfer":
            pre = run["pre_change_level"][0]
            v = None if pre is None else run["final_return"] - pre
        else:
            v = run[measure][0]
        out.append(math.nan if v is None else float(v))
    return out


def verdict(a: list[float], b: list[float] | None, sign: int) -> tuple[str, float]:
    """(verdict, one-sided p in the claimed direction) of "a > b" (sign 1) or "a < b" (-1); b None: 0."""
    a = np.asarray(a, float)[np.isfinite(a)]
    b = None if b is None else np.asarray(b, float)[np.isfinite(b)]
    if not a.size or (b is not None and not b.size):
        return "not measured", math.nan
    if a.size < MIN_SEEDS or (b is not None and b.size < MIN_SEEDS):
        return "unclear", math.nan
    side = "greater" if sign > 0 else "less"
    p = (stats.ttest_1samp(a, 0.0, alternative=side) if b is None
         else stats.ttest_ind(a, b, equal_var=False, alternative=side)).pvalue
    if p < ALPHA:
        return "reproduced", float(p)
    if 1 - p < ALPHA:  # the opposite one-sided p of a continuous t statistic
        return "not reproduced", float(p)
    return "unclear", float(p)


def combined(verdicts: list[str]) -> str:
    if "not reproduced" in verdicts:
        return "not reproduced"
    if all(v == "reproduced" for v in verdicts):
        return "reproduced"
    return "not measured" if all(v == "not measured" for v in verdicts) else "unclear"


def _study(root: pathlib.Path, study: str, preset: str):
    """The study's summary and experiment at the preset (None, None without them)."""
    d = root / study
    if not (d / "summary.json").exists():
        return None, None
    summary = json.loads((d / "summary.json").read_text())
    if summary.get("preset") != preset:
        return None, None
    return summary, json.loads((d / "experiment.json").read_text())


def rows(root: pathlib.Path, preset: str) -> list[list[str]]:
    """The claims table's rows: one per test, the claim and its verdict on the first."""
    loaded = {s: _study(root, s, preset) for s in {t.study for _, tests in CLAIMS for t in tests}}
    out = []
    for claim, tests in CLAIMS:
        cells, verdicts = [], []
        for t in tests:
            summary, exp = loaded[t.study]
            values = {a: per_seed(summary, a, t.measure) if summary else [] for a in (t.algo, t.other) if a}
            v, p = verdict(values[t.algo], values.get(t.other), t.sign)
            verdicts.append(v)
            rel = ">" if t.sign > 0 else "<"
            numbers = " vs ".join(f"{a} {format_stat(stat(x), len(x))} (n={stat(x)['n']})"
                                  for a, x in values.items()) if summary else "-"
            cards = sorted({c for a in values for c in (exp or {}).get("cards", {}).get(a, {}).values()})
            cells.append([f"`{t.study}` {t.measure}: {t.algo} {rel} {t.other or 0}", v, numbers,
                          "-" if math.isnan(p) else f"{p:.3g}", preset if summary else "-",
                          ", ".join(cards) or "-"])
        for i, c in enumerate(cells):
            out.append([claim if i == 0 else "", combined(verdicts) if i == 0 else ""] + c)
    return out


def table(root: pathlib.Path, preset: str) -> str:
    """The markdown between the markers: the table, the measures and the rule."""
    head = ["thesis claim (§6)", "claim verdict", "test", "verdict", "mean ± std per algorithm",
            "p (one-sided)", "preset", "card"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows(root, preset)]
    lines += ["", "Measures (per seed, from `summary.json`; changes and contexts: the study's first "
              "change and the context after it):"] + [f"- **{k}**: {v}" for k, v in MEASURES.items()]
    lines += ["", "Verdicts: " + RULE, ""]
    return "\n".join(lines)


def write(doc: pathlib.Path, root: pathlib.Path, preset: str) -> None:
    """Replaces the text between the claims markers of doc with the table."""
    text = doc.read_text()
    if START not in text or END not in text:
        raise ValueError(f"{doc} has no {START} ... {END} markers")
    head, rest = text.split(START, 1)
    doc.write_text(head + START + "\n" + table(root, preset) + END + rest.split(END, 1)[1])


def run_of(spec: str, field: str) -> tuple[str, dict, str]:
    """(folder, its summary, the algorithm) of `DIR` or `DIR:ALGO` (ALGO may be left out where DIR
    holds one algorithm)."""
    folder, _, algo = spec.rpartition(":")
    if algo not in ALGORITHMS:
        folder, algo = spec, None
    path = pathlib.Path(folder) / "summary.json"
    if not path.is_file():
        raise ConfigError(field, spec, "DIR or DIR:ALGO, DIR a results folder with summary.json "
                          "(`python -m gmbcd_jax results DIR` writes it)")
    summary = json.loads(path.read_text())
    algos = list(summary.get("per_seed", {}))
    if algo is None and len(algos) == 1:
        algo = algos[0]
    if algo not in algos:
        raise ConfigError(field, spec, f"DIR:ALGO with ALGO one of {algos}, the algorithms in {folder}")
    return folder, summary, algo


def _schedule(summary: dict, algo: str) -> tuple:
    """The steps algo's runs all reached (a cut's or an incomplete run's fewer), episode length, contexts."""
    return summary["algorithms"][algo]["steps_run"], summary["episode_length"], summary["contexts"]


def _welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Welch's t of mean(a) - mean(b) and its two-sided p (nan where undefined)."""
    if a.size < 2 or b.size < 2:
        return math.nan, math.nan
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = stats.ttest_ind(a, b, equal_var=False)
    return (float(r.statistic), float(r.pvalue)) if np.isfinite(r.statistic) else (math.nan, math.nan)


def _counts(summary: dict, algo: str) -> str:
    """Counts over algo's runs: changes handled right per change, runs with false alarms and with
    switches after detection (and those events)."""
    if not has_detector(algo):
        return "no detector"
    runs = list(summary["per_seed"][algo].values())
    right = np.array([[math.nan if v is None else v for v in r.get("handled_right", [])] for r in runs], float)
    per = ", ".join(str(int(np.nansum(c))) if np.isfinite(c).any() else "-" for c in right.T)
    text = [f"right ≤ {PROMPT_STEPS} steps per change: {per} of {len(runs)} ({int(np.nansum(right))} of "
            f"{int(np.isfinite(right).sum())})" if per else "no change"]
    for key, what in (("false_alarms", "a false alarm"), ("switches_after_detection", "switches after detection")):
        n = [r[key] for r in runs if r.get(key) is not None]
        text.append(f"runs with {what}: {sum(x > 0 for x in n)} ({sum(n)})" if n else f"{key}: not in this summary (`results DIR` redraws it)")
    return "; ".join(text)


def compare(a_spec: str, b_spec: str) -> str:
    """Markdown: two results' runs of one schedule side by side, per per-seed measure (mean ±
    population std over seeds), the difference of the means, Welch's t and its two-sided p; then
    each side's detection counts."""
    (da, sa, aa), (db, sb, ab) = run_of(a_spec, "A"), run_of(b_spec, "B")
    schedule = _schedule(sa, aa)
    if schedule != _schedule(sb, ab):
        raise ConfigError("B", b_spec, f"runs of A's schedule: {schedule[0]} steps of "
                          f"{sa['episode_length']}-step episodes in A's contexts (`results DIR --steps N "
                          "--out NEW` cuts a longer run)")
    n = [len(sa["per_seed"][aa]), len(sb["per_seed"][ab])]
    rows = []
    for measure, digits in COMPARED.items():
        x, y = (np.asarray(per_seed(s, al, measure) if has_detector(al) or measure not in DETECTION
                           else [], float) for s, al in ((sa, aa), (sb, ab)))
        x, y = x[np.isfinite(x)], y[np.isfinite(y)]
        t, p = _welch(x, y)
        diff = f"{x.mean() - y.mean():.{digits}f}" if x.size and y.size else "—"
        rows.append(f"| {measure} | {format_stat(stat(x), n[0], digits)} | {format_stat(stat(y), n[1], digits)}"
                    f" | {diff} | {'—' if math.isnan(t) else f'{t:.2f}'} | {'—' if math.isnan(p) else f'{p:.2g}'} |")
    return "\n".join([f"A: {da} ({aa}, {n[0]} seeds); B: {db} ({ab}, {n[1]} seeds); {schedule[0]} "
                      "steps. Mean ± population std over seeds; Welch's t on the per-seed values.", "",
                      "| measure | A | B | A - B | Welch t | p (two-sided) |", "|---|---|---|---|---|---|"]
                     + rows + ["", f"A: {_counts(sa, aa)}.", f"B: {_counts(sb, ab)}."])
