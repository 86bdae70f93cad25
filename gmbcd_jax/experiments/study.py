"""Thesis studies: a YAML file names a scenario, algorithms, seeds and steps (or, for a suite,
several studies); `run_study` runs every algorithm's seeds, and the scenarios of a suite's studies
that share a config, as one vmapped batch, and writes results/<name>/ (tables and figures)."""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import json
import os
import shutil
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gmbcd_jax.config import make_config, to_dict
from gmbcd_jax.envs import schedules
from gmbcd_jax.models.ensemble import ensemble_apply, gaussian_log_prob, model_targets
from gmbcd_jax.trainer import runner
from gmbcd_jax.validation import (ConfigError, Study, Suite, check_run_args, check_same_run, seed_range,
                                  seed_text)

RESULT_FILES = ("episodes", "contexts", "events", "loglik")
QUICK_SEEDS = 2
LOCK = ".lock"  # in each algorithm's results folder, naming the PID of the run writing it
STAGING = "seeds_{}-{}"  # in an algorithm's folder: a run of seeds added beside earlier ones


def default_preset() -> str:
    return "quick" if jax.default_backend() == "cpu" else "thesis"


def run_study(study: Study | Suite, *, seeds: int | str | None = None,
              algorithms: Sequence[str] | None = None, steps: int | None = None,
              preset: str | None = None, out: str | None = None, force: bool = False,
              resume: bool = False, progress: bool = True) -> list[str]:
    """Runs a study (out: its results directory, default results/<name>) or a suite (out: the
    folder of its studies' directories, default results/); returns the results directories.
    seeds: a count or a range "A:B"; seeds added beside an algorithm's earlier ones join its tables."""
    check_run_args(seeds, algorithms, steps, preset)
    preset = preset or default_preset()
    if isinstance(study, Suite):
        root, studies = out or "results", study.studies
        dirs = [os.path.join(root, s.name) for s in studies]
        batch_root = os.path.join(root, study.name)
    else:
        studies, dirs = (study,), [out or os.path.join("results", study.name)]
        batch_root = None
    contexts = [study_contexts(s) for s in studies]
    pad_to = max(len(c) for c in contexts)  # scenarios of one shape stack into a batch
    plans = [_plan(s, c, d, seeds, _algorithms(s, algorithms, in_suite=batch_root is not None), steps,
                   preset, pad_to) for s, c, d in zip(studies, contexts, dirs)]
    plans = [p for p in plans if p.cfgs]
    if not plans:
        raise ConfigError("--algos", ",".join(algorithms), "names no algorithm of the suite's studies")
    # everything is checked before anything is written or compiled
    places = {p.out_dir: _check_out(p, preset, force, resume) for p in plans}
    batches = []  # (algorithm, its plans, the batch's checkpoint directory, the folder locked for it)
    for i, group in enumerate(_batches(plans)):
        for algo in dict.fromkeys(a for p in group for a in p.cfgs):
            members = [p for p in group if algo in p.cfgs]
            if batch_root is not None and len(members) > 1:
                lock = os.path.join(batch_root, f"batch{i}", algo)
                added = any(places[p.out_dir][algo].added for p in members)
                out_dir = os.path.join(lock, STAGING.format(members[0].seeds[0], members[0].seeds[-1])) if added else lock
                _refuse_overwrite(out_dir, force, resume)
                batches.append((algo, members, out_dir, lock))
            else:
                out_dir = places[members[0].out_dir][algo].run_dir
                batches.append((algo, members, out_dir, None))
    algo_dirs = [os.path.join(p.out_dir, a) for p in plans for a in p.cfgs] + [b[3] for b in batches if b[3]]
    with _sole_writer(algo_dirs):
        if force and not resume:  # a study directory without experiment.json holds no run
            for d in [p.out_dir for p in plans if not os.path.exists(os.path.join(p.out_dir, "experiment.json"))] + \
                     [pl.run_dir for ps in places.values() for pl in ps.values()] + [b[2] for b in batches]:
                if os.path.isdir(d):
                    _clear(d)
        for p in plans:
            with _locked(p.out_dir):
                _write_experiment(p, preset, places[p.out_dir])
        for algo, members, out_dir, lock in batches:
            lanes = [(p, s, places[p.out_dir][algo].run_dir) for p in members for s in p.seeds]
            cfg = members[0].cfgs[algo]
            print(f"[gmbcd_jax] {algo}: {' + '.join(p.study.name for p in members)}, "
                  f"{len(lanes)} runs in one batch")
            result = runner.run(cfg, [p.scenario for p, *_ in lanes], [s for _, s, _ in lanes], out_dir,
                                resume=resume, progress=progress, label=algo,
                                run_dirs=[d for *_, d in lanes])
            if members[0].study.record and cfg.uses_models:
                _write_loglik(cfg, result.state, algo, lanes)
            for p in members:
                if places[p.out_dir][algo].added:
                    with _locked(p.out_dir):
                        _add_seeds(places[p.out_dir][algo])
                        _write_experiment(p, preset, places[p.out_dir], finished=(algo,))
            if lock and out_dir != lock:
                shutil.rmtree(out_dir)
        for p in plans:
            with _locked(p.out_dir):
                redraw(p.out_dir)
    return [p.out_dir for p in plans]


@contextlib.contextmanager
def _sole_writer(dirs: Sequence[str]):
    """Holds each algorithm results folder's lock file for the whole run; a folder that another run
    holds is refused, naming that run's PID."""
    with contextlib.ExitStack() as held:
        for d in sorted(set(dirs)):
            runner.check_writable(d)
            f = held.enter_context(open(os.path.join(d, LOCK), "a+"))
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                raise ConfigError("--out", d, f"is being written by another run (PID "
                                  f"{f.read().strip() or 'unknown'}): wait for it to end, or pass "
                                  "another --out") from None
            f.truncate(0)
            f.write(str(os.getpid()))
            f.flush()
        yield


@contextlib.contextmanager
def _locked(out_dir: str):
    """Serialises the writers of a study's shared files (runs of other algorithms may run beside)."""
    fd = os.open(out_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def redraw(out_dir: str) -> list:
    """Merges the algorithms' tables found in out_dir and re-draws its summaries and figures."""
    from gmbcd_jax.experiments import analysis
    with open(os.path.join(out_dir, "experiment.json")) as f:
        algorithms = json.load(f)["algorithms"]
    merge_results(out_dir, algorithms)
    return analysis.write_all(out_dir)


def _algorithms(study: Study, algorithms, in_suite: bool) -> tuple:
    """ALGOS for one study; in a suite, those of ALGOS that the study lists."""
    if not algorithms:
        return study.algorithms
    return tuple(a for a in algorithms if a in study.algorithms) if in_suite else tuple(algorithms)


@dataclasses.dataclass(frozen=True)
class _Plan:
    """One study as it will run: its scaled scenario, seeds and each algorithm's config."""
    study: Study
    out_dir: str
    seeds: tuple
    steps: int
    contexts: list
    scenario: schedules.Scenario
    cfgs: dict
    loglik_batch: int


def study_contexts(study: Study) -> list[dict]:
    """The study's contexts: its own, or its built-in scenario's."""
    return list(study.contexts or schedules.builtin_contexts(study.scenario, study.scenario_steps))


def _plan(study: Study, contexts: list, out_dir: str, seeds, algorithms, steps, preset,
          pad_to: int) -> _Plan:
    if seeds is None:  # the quick preset is the CPU default: keep it to minutes
        seeds = study.seeds[:QUICK_SEEDS] if preset == "quick" else study.seeds
    seeds = seed_range("--seeds", seeds) if isinstance(seeds, (int, str)) else tuple(seeds)
    total = study.steps if steps is None else steps
    scale = total / study.steps
    contexts = _scaled(contexts, scale, steps) if scale != 1 else contexts
    scenario = schedules.from_contexts(contexts, where=f"{study.name}: contexts", pad_to=pad_to)
    cfgs = {}
    for algo in algorithms:
        over = dict(study.overrides.get(preset, {}) or {})
        over["total_steps"] = total
        if study.record:
            over["record_start"] = int(study.record["start"] * scale)
            over["record_length"] = int(study.record["length"] * scale)
        try:
            cfgs[algo] = make_config(algo, preset, over)
        except ConfigError as e:  # the steps the user gave, by the name they gave them
            if e.field != "total_steps":
                raise
            raise ConfigError("--steps" if steps else f"{study.name}: steps", total, e.allowed) from None
    batch = (int(study.record["batch"] * max(scale, 1e-9)) or 1) if study.record else 0
    return _Plan(study, out_dir, seeds, total, contexts, scenario, cfgs, batch)


def _batches(plans: Sequence[_Plan]) -> list[list[_Plan]]:
    """Plans whose configs agree (per algorithm) and whose scenarios stack, in one batch each."""
    groups: list[list[_Plan]] = []
    for p in plans:
        for g in groups:
            q = g[0]
            if (p.loglik_batch == q.loglik_batch and p.scenario.n_contexts == q.scenario.n_contexts
                    and all(q.cfgs.get(a, c) == c for a, c in p.cfgs.items())):
                g.append(p)
                break
        else:
            groups.append([p])
    return groups


def _scaled(contexts: list, scale: float, steps: int) -> list[dict]:
    """The contexts with their boundaries scaled (so the durations add up to the scaled total)."""
    ends = np.rint(np.cumsum([c["duration"] for c in contexts]) * scale).astype(int)
    durations = np.diff(ends, prepend=0)
    if durations.min() < 1:
        raise ConfigError("--steps", steps, f"is too few for the scenario's {len(contexts)} contexts")
    return [dict(c, duration=int(d)) for c, d in zip(contexts, durations)]


SAME_STUDY = ("name", "steps", "preset", "episode_length", "contexts")  # what every run in a folder shares


@dataclasses.dataclass(frozen=True)
class _Place:
    """Where one algorithm of a study runs: in its folder (algo_dir), or, for seeds added beside
    earlier ones, in a staging folder whose tables join algo_dir's when the run ends (replacing
    the rows of the seeds in `drop`, run again with --force)."""
    algo_dir: str
    run_dir: str
    added: bool = False
    drop: frozenset = frozenset()


def _check_out(plan: _Plan, preset: str, force: bool, resume: bool) -> dict[str, _Place]:
    """Where each algorithm of the plan runs. A study's directory takes the algorithms' results;
    one that holds anything but runs of this study (experiment.json) counts as results throughout.
    Seeds join an algorithm's earlier ones if the study and config are the same; a seed already
    there is refused unless forced; a resumed run must be the saved one."""
    d, path = plan.out_dir, os.path.join(plan.out_dir, "experiment.json")
    saved = _read_json(path) if os.path.exists(path) else None
    if saved is None:
        _refuse_overwrite(d, force, resume)
    else:
        now = _experiment(plan, preset)
        same = {**{k: now[k] for k in SAME_STUDY},
                "configs": {a: c for a, c in now["configs"].items() if a in saved.get("configs", {})}}
        try:
            check_same_run(path, same, "--resume continues" if resume else "added seeds join")
        except ConfigError:
            if not force:
                raise
            saved = None  # --force: the study starts over
    places = {}
    for algo in plan.cfgs:
        algo_dir, seeds = os.path.join(d, algo), set(plan.seeds)
        have = set(_saved_seeds(saved, algo)) if saved else set()
        staging = os.path.join(algo_dir, STAGING.format(plan.seeds[0], plan.seeds[-1]))
        both, unfinished = have & seeds, _holds_results(staging)  # unfinished: an added run cut short
        if unfinished:
            _refuse_overwrite(staging, force, resume)
        elif both and resume and have != seeds:
            raise ConfigError("seeds", list(plan.seeds), f"--resume continues the run saved in {path}, "
                              f"which has {sorted(have)}: pass the same inputs, or --force to start over")
        elif both and not (force or resume):
            free = max(have) + 1
            raise ConfigError("--seeds", seed_text(plan.seeds), f"seeds {sorted(both)} of {algo} are "
                              f"already in {algo_dir}: pass --force to run them again, --resume to "
                              f"continue them, or other seeds (next free: {free}:{free + len(seeds)})")
        if unfinished or have - seeds:
            places[algo] = _Place(algo_dir, staging, True, frozenset(both))
        else:
            _refuse_overwrite(algo_dir, force, resume)
            places[algo] = _Place(algo_dir, algo_dir)
    return places


def _saved_seeds(saved: dict, algo: str) -> list:
    """The seeds of algo's runs in experiment.json (older files: one list for every algorithm)."""
    seeds = saved.get("seeds", {})
    if isinstance(seeds, list):
        return seeds if algo in saved.get("configs", {}) else []
    return seeds.get(algo, [])


def _read_json(path: str):
    with open(path) as f:
        return json.load(f)


def _holds_results(d: str) -> bool:
    return os.path.isdir(d) and any(e.name != LOCK for e in os.scandir(d))


def _refuse_overwrite(d: str, force: bool, resume: bool) -> None:
    """A directory with results is kept unless forced (or resumed)."""
    if _holds_results(d) and not (force or resume):
        raise ConfigError("--out", d, "already holds results: pass --force to overwrite them, "
                          "--resume to continue, or another --out")


def _clear(d: str) -> None:
    """Deletes what d holds, except lock files (their runs hold them)."""
    for e in os.scandir(d):
        if e.is_dir(follow_symlinks=False):
            _clear(e.path)
            if not any(os.scandir(e.path)):
                os.rmdir(e.path)
        elif e.name != LOCK:
            os.remove(e.path)


def context_rows(contexts: list, scn) -> list[dict]:
    """experiment.json's "contexts": each context's type, duration, values, start and truth id,
    from the study's contexts and their schedule (schedules.from_contexts)."""
    values, starts, truth = (np.asarray(x) for x in (scn.values, scn.start, scn.truth_id))
    return [{"type": c.get("type", "stationary"), "duration": int(c["duration"]),
             "leg_factor": float(values[i, 0]), "target_velocity": float(values[i, 1]),
             "wind": float(values[i, 2]), "start": int(starts[i]), "truth_id": int(truth[i])}
            for i, c in enumerate(contexts)]


def _experiment(plan: _Plan, preset: str) -> dict:
    """The study, its true contexts and the configs of the algorithms of this invocation."""
    rows = context_rows(plan.contexts, plan.scenario)
    return {"name": plan.study.name, "algorithms": [], "seeds": {}, "cards": {}, "steps": plan.steps,
            "preset": preset, "episode_length": next(iter(plan.cfgs.values())).episode_length,
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "contexts": rows, "configs": {a: to_dict(c) for a, c in plan.cfgs.items()}}


def _write_experiment(plan: _Plan, preset: str, places: dict[str, _Place], finished=()) -> None:
    """experiment.json: the study, its true contexts, the configs of the algorithms run so far and
    the seeds of each one's runs with the card (jax device kind) of each seed. Seeds added beside
    earlier ones count once their run has ended (`finished`)."""
    path = os.path.join(plan.out_dir, "experiment.json")
    doc = _experiment(plan, preset)
    old = _read_json(path) if os.path.exists(path) else {}
    if old and all(old.get(k) == doc[k] for k in SAME_STUDY):
        doc["configs"] = {**old.get("configs", {}), **doc["configs"]}
        doc["seeds"] = {a: _saved_seeds(old, a) for a in old.get("configs", {})}
        doc["cards"] = old.get("cards", {})
    card = jax.devices()[0].device_kind
    for algo, place in places.items():
        if place.added and algo not in finished:
            continue
        kept = doc["seeds"].get(algo, []) if place.added else []
        doc["seeds"][algo] = sorted(set(kept) | set(plan.seeds))
        doc["cards"][algo] = {**(doc["cards"].get(algo, {}) if place.added else {}),
                              **{str(s): card for s in plan.seeds}}
    doc["algorithms"] = [a for a in dict.fromkeys(plan.study.algorithms + tuple(doc["configs"]))
                         if a in doc["configs"]]
    with open(path, "w") as f:
        json.dump(doc, f, indent=2)


def _add_seeds(place: _Place) -> None:
    """Joins the tables of a finished run of added seeds to its algorithm's (the rows of the
    seeds in place.drop replaced), then deletes its staging folder."""
    for name in RESULT_FILES:
        new = os.path.join(place.run_dir, f"{name}.csv")
        if not os.path.exists(new):
            continue
        path = os.path.join(place.algo_dir, f"{name}.csv")
        header, added = _read_table(new)
        rows = _read_table(path)[1] if os.path.exists(path) else []
        col = header.index("seed")
        _write_csv(path + ".tmp", header, [r for r in rows if int(r[col]) not in place.drop] + added)
        os.replace(path + ".tmp", path)
    shutil.rmtree(place.run_dir)


CUT_BY = {"episodes": ("t_end", 0), "contexts": ("t_end", 0), "events": ("step", 1), "loglik": ("batch_end", 0)}


def cut(src: str, dst: str, steps: int) -> list:
    """Writes into dst the first `steps` env steps of src's runs (each table cut there) with their
    summaries and figures, src's merged as `redraw` merges them."""
    from gmbcd_jax.experiments import analysis
    with open(os.path.join(src, "experiment.json")) as f:
        experiment = json.load(f)
    merge_results(src, experiment["algorithms"])
    os.makedirs(dst, exist_ok=True)
    with open(os.path.join(dst, "experiment.json"), "w") as f:
        json.dump({**experiment, "cut_steps": steps}, f, indent=1)
    for name, (column, before) in CUT_BY.items():  # before: the step itself is past the cut
        path = os.path.join(src, f"{name}.csv")
        if os.path.exists(path):
            header, rows = _read_table(path)
            i = header.index(column)
            _write_csv(os.path.join(dst, f"{name}.csv"), header,
                       [r for r in rows if float(r[i]) + before <= steps])
    return analysis.write_all(dst)


def merge_results(out_dir: str, algorithms: Sequence[str]) -> None:
    """Concatenates every algorithm's tables into out_dir/{episodes,contexts,events,loglik}.csv."""
    for name in RESULT_FILES:
        header, rows = None, []
        for algo in algorithms:
            path = os.path.join(out_dir, algo, f"{name}.csv")
            if os.path.exists(path):
                h, r = _read_table(path)
                header, rows = header or h, rows + r
        if header:
            _write_csv(os.path.join(out_dir, f"{name}.csv"), header, rows)


def _read_table(path: str) -> tuple[list, list]:
    """A CSV file's header and rows."""
    with open(path) as f:
        reader = csv.reader(f)
        return next(reader), list(reader)


def _write_csv(path: str, header, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def member_loglik_batches(ens_cfg, model, record, batch: int) -> jax.Array:
    """Mean log-likelihood of each member on consecutive batches of `record`: [n_batches, N]."""
    n = (record.reward.shape[0] // batch) * batch
    mean, var = ensemble_apply(ens_cfg, model, record.obs[:n], record.action[:n])
    y = model_targets(record.obs[:n], record.reward[:n], record.next_obs[:n])
    lp = gaussian_log_prob(y, mean, var)  # [N, n]
    return lp.reshape(lp.shape[0], -1, batch).mean(-1).T


def _write_loglik(cfg, state, algo: str, lanes) -> None:
    """Figure 4: the live rollout model at the end of the run on the recorded window, written to
    each lane's (plan, seed, run folder) loglik.csv."""
    z = state.lib.z
    models = jax.tree.map(lambda x: x[jnp.arange(x.shape[0]), z], state.lib.slots.rollout_model)
    batch = lanes[0][0].loglik_batch
    ll = np.asarray(jax.vmap(lambda m, rec: member_loglik_batches(cfg.model, m, rec, batch))(
        models, state.record))
    rows: dict[str, list] = {}
    for r, (_, seed, run_dir) in enumerate(lanes):
        for b in range(ll.shape[1]):
            start = cfg.record_start + b * batch
            for member in range(ll.shape[2]):
                rows.setdefault(run_dir, []).append(
                    [algo, seed, member, start, start + batch, float(ll[r, b, member])])
    for run_dir, rs in rows.items():
        _write_csv(os.path.join(run_dir, "loglik.csv"),
                   ["algorithm", "seed", "member", "batch_start", "batch_end", "mean_loglik"], rs)
