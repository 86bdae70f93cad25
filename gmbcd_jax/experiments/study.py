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
import pathlib
import shutil
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from gmbcd_jax.config import ALGORITHMS, PRESETS, make_config
from gmbcd_jax.envs import schedules
from gmbcd_jax.models.ensemble import ensemble_apply, gaussian_log_prob, model_targets
from gmbcd_jax.trainer import runner
from gmbcd_jax.validation import ConfigError, check_choice, check_keys, check_number

STUDY_DIR = pathlib.Path(__file__).resolve().parents[2] / "experiments"
STUDY_KEYS = ("name", "scenario", "contexts", "scenario_steps", "algorithms", "seeds", "steps",
              "record", "overrides")
RESULT_FILES = ("episodes", "contexts", "events", "loglik")
QUICK_SEEDS = 2


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    contexts: tuple            # the scenario as a list of context dicts
    algorithms: tuple
    seeds: int
    steps: int
    record: Mapping[str, int] | None = None   # {start, length, batch}: the Figure-4 window
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # per preset


def known_studies() -> list[str]:
    return sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))


def load_study(name_or_path: str) -> Study:
    """A study by name (experiments/<name>.yaml) or from a user's YAML path."""
    path = _study_path(name_or_path)
    return _study_from(path, _read_yaml(path))


def _read_yaml(path: pathlib.Path):
    with open(path) as f:
        return yaml.safe_load(f)


def _study_from(path: pathlib.Path, doc) -> Study:
    if not isinstance(doc, Mapping):
        raise ConfigError(str(path), doc, "must be a YAML mapping")
    check_keys(f"{path}: ", doc.keys(), STUDY_KEYS)
    steps = doc.get("steps", 60000)
    check_number(f"{path}: steps", steps, lo=1, integer=True)
    if "contexts" in doc:  # a user's scenario file (format in README.md)
        contexts = doc["contexts"]
        schedules.from_contexts(contexts, where=f"{path}: contexts")
        steps = doc.get("steps", sum(c.get("duration", 0) for c in contexts))
    else:
        scenario = doc.get("scenario")
        if scenario is None:
            raise ConfigError(f"{path}: scenario", None, "is required (a built-in name) unless "
                              "the file gives `contexts`")
        contexts = schedules.builtin_contexts(scenario, doc.get("scenario_steps", steps))
    algorithms = tuple(doc.get("algorithms", ("game_mbcd", "mbcd", "pal")))
    for i, a in enumerate(algorithms):
        check_choice(f"{path}: algorithms[{i}]", a, ALGORITHMS)
    record = doc.get("record")
    if record is not None:
        check_keys(f"{path}: record.", record.keys(), ("start", "length", "batch"))
    overrides = doc.get("overrides", {}) or {}
    check_keys(f"{path}: overrides.", overrides.keys(), PRESETS)
    return Study(name=doc.get("name", path.stem), contexts=tuple(contexts), algorithms=algorithms,
                 seeds=int(doc.get("seeds", 5)), steps=int(steps), record=record, overrides=overrides)


def default_preset() -> str:
    return "quick" if jax.default_backend() == "cpu" else "thesis"


@dataclasses.dataclass(frozen=True)
class Suite:
    """Several studies run together: each algorithm's runs of every study with the same steps,
    record window and overrides are one vmapped batch (scenarios are traced)."""
    name: str
    studies: tuple


def load(name_or_path: str) -> Study | Suite:
    """A study, or a suite (a YAML file with `studies: [names or paths]`)."""
    path = _study_path(name_or_path)
    doc = _read_yaml(path)
    if isinstance(doc, Mapping) and "studies" in doc:
        check_keys(f"{path}: ", doc.keys(), ("name", "studies"))
        names = doc["studies"]
        if not isinstance(names, list) or not names:
            raise ConfigError(f"{path}: studies", names, "must be a non-empty list of study names or paths")
        studies = tuple(load_study(n) for n in names)
        dup = sorted({s.name for s in studies if [t.name for t in studies].count(s.name) > 1})
        if dup:
            raise ConfigError(f"{path}: studies", names, f"name the studies {dup} once each")
        return Suite(name=doc.get("name", path.stem), studies=studies)
    return _study_from(path, doc)


def run_study(study: Study | Suite, *, seeds: int | None = None,
              algorithms: Sequence[str] | None = None, steps: int | None = None,
              preset: str | None = None, out: str | None = None, force: bool = False,
              resume: bool = False, progress: bool = True) -> list[str]:
    """Runs a study (out: its results directory, default results/<name>) or a suite (out: the
    folder of its studies' directories, default results/); returns the results directories."""
    preset = preset or default_preset()
    check_choice("PRESET", preset, PRESETS)
    for i, a in enumerate(algorithms or ()):
        check_choice(f"ALGOS[{i}]", a, ALGORITHMS)
    if seeds is not None:
        check_number("SEEDS", seeds, lo=1, integer=True)
    if isinstance(study, Suite):
        root, studies = out or "results", study.studies
        dirs = [os.path.join(root, s.name) for s in studies]
        batch_root = os.path.join(root, study.name)
    else:
        studies, dirs = (study,), [out or os.path.join("results", study.name)]
        batch_root = None
    pad_to = max(len(s.contexts) for s in studies)  # scenarios of one shape stack into a batch
    plans = [_plan(s, d, seeds, _algorithms(s, algorithms, in_suite=batch_root is not None), steps,
                   preset, pad_to) for s, d in zip(studies, dirs)]
    plans = [p for p in plans if p.cfgs]
    if not plans:
        raise ConfigError("ALGOS", list(algorithms), "names no algorithm of the suite's studies")
    batches = []  # (algorithm, its plans, the batch's checkpoint directory)
    for i, group in enumerate(_batches(plans)):
        for algo in dict.fromkeys(a for p in group for a in p.cfgs):
            members = [p for p in group if algo in p.cfgs]
            shared = batch_root is not None and len(members) > 1
            batches.append((algo, members, os.path.join(batch_root, f"batch{i}", algo) if shared
                            else os.path.join(members[0].out_dir, algo)))
    for p in plans:  # everything is checked before anything is written or compiled
        _prepare_out(p, force, resume)
    for algo, members, out_dir in batches:
        if len(members) > 1:
            _refuse_overwrite(out_dir, force, resume)
    for p in plans:
        with _locked(p.out_dir):
            _write_experiment(p, preset)
    for algo, members, out_dir in batches:
        lanes = [(p, s) for p in members for s in p.seeds]
        cfg = members[0].cfgs[algo]
        print(f"[gmbcd_jax] {algo}: {' + '.join(p.study.name for p in members)}, "
              f"{len(lanes)} runs in one batch")
        result = runner.run(cfg, [p.scenario for p, _ in lanes], [s for _, s in lanes], out_dir,
                            resume=resume, progress=progress, label=algo,
                            run_dirs=[os.path.join(p.out_dir, algo) for p, _ in lanes])
        if members[0].study.record and cfg.uses_models:
            _write_loglik(cfg, result.state, algo, lanes)
    for p in plans:
        with _locked(p.out_dir):
            redraw(p.out_dir)
    return [p.out_dir for p in plans]


@contextlib.contextmanager
def _locked(out_dir: str):
    """Serialises the writers of a study's shared files (runs of other ALGOS may run beside)."""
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
    seeds: list
    steps: int
    contexts: list
    scenario: schedules.Scenario
    cfgs: dict
    loglik_batch: int


def _plan(study: Study, out_dir: str, seeds, algorithms, steps, preset, pad_to: int) -> _Plan:
    if seeds is None:  # the quick preset is the CPU default: keep it to minutes
        seeds = min(study.seeds, QUICK_SEEDS) if preset == "quick" else study.seeds
    total = study.steps if steps is None else steps
    scale = total / study.steps
    contexts = _scaled(study.contexts, scale) if scale != 1 else list(study.contexts)
    scenario = schedules.from_contexts(contexts, where=f"{study.name}: contexts", pad_to=pad_to)
    cfgs = {}
    for algo in algorithms:
        over = dict(study.overrides.get(preset, {}) or {})
        over["total_steps"] = total
        if study.record:
            over["record_start"] = int(study.record["start"] * scale)
            over["record_length"] = int(study.record["length"] * scale)
        cfgs[algo] = make_config(algo, preset, over)
    batch = (int(study.record.get("batch", 200) * max(scale, 1e-9)) or 1) if study.record else 0
    return _Plan(study, out_dir, list(range(seeds)), total, contexts, scenario, cfgs, batch)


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


def _study_path(name_or_path: str) -> pathlib.Path:
    path = pathlib.Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.exists():
        return path
    if name_or_path not in known_studies():
        raise ConfigError("NAME", name_or_path, f"must be one of {known_studies()} or the path "
                          "of a YAML study or scenario file")
    return STUDY_DIR / f"{name_or_path}.yaml"


def _scaled(contexts, scale: float) -> list[dict]:
    out = [dict(c, duration=max(1, int(round(c["duration"] * scale)))) for c in contexts]
    return out


def _prepare_out(plan: _Plan, force: bool, resume: bool) -> None:
    """A study's directory takes the algorithms' results; one that holds anything but an earlier
    run of this study (experiment.json) counts as results throughout."""
    d = plan.out_dir
    if os.path.isdir(d) and any(os.scandir(d)) and not os.path.exists(os.path.join(d, "experiment.json")):
        _refuse_overwrite(d, force, resume)
    for algo in plan.cfgs:
        _refuse_overwrite(os.path.join(d, algo), force, resume)
    runner.check_writable(d)


def _refuse_overwrite(d: str, force: bool, resume: bool) -> None:
    """A directory with results is kept unless forced (or resumed)."""
    if os.path.isdir(d) and any(os.scandir(d)):
        if not (force or resume):
            raise ConfigError("OUT", d, "already holds results: pass FORCE=1 (--force) to "
                              "overwrite them, --resume to continue, or another OUT=dir")
        if force and not resume:
            shutil.rmtree(d)


def _write_experiment(plan: _Plan, preset: str) -> None:
    """experiment.json: the study, its true contexts and the configs of the algorithms run so far
    (a later invocation with other ALGOS on the same steps, seeds and preset adds its own)."""
    from gmbcd_jax.config import to_dict
    scn = plan.scenario
    values, starts, truth = (np.asarray(x) for x in (scn.values, scn.start, scn.truth_id))
    rows = [{"type": c.get("type", "stationary"), "duration": int(c["duration"]),
             "leg_factor": float(values[i, 0]), "target_velocity": float(values[i, 1]),
             "wind": float(values[i, 2]), "start": int(starts[i]), "truth_id": int(truth[i])}
            for i, c in enumerate(plan.contexts)]
    path = os.path.join(plan.out_dir, "experiment.json")
    doc = {"name": plan.study.name, "algorithms": [], "seeds": plan.seeds, "steps": plan.steps,
           "preset": preset, "episode_length": next(iter(plan.cfgs.values())).episode_length,
           "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
           "contexts": rows, "configs": {}}
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if all(old.get(k) == doc[k] for k in ("seeds", "steps", "preset", "contexts")):
            doc["configs"] = {a: c for a, c in old.get("configs", {}).items() if a not in plan.cfgs}
    doc["configs"].update({a: to_dict(c) for a, c in plan.cfgs.items()})
    doc["algorithms"] = [a for a in dict.fromkeys(plan.study.algorithms + tuple(doc["configs"]))
                         if a in doc["configs"]]
    with open(path, "w") as f:
        json.dump(doc, f, indent=2)


def merge_results(out_dir: str, algorithms: Sequence[str]) -> None:
    """Concatenates every algorithm's tables into out_dir/{episodes,contexts,events,loglik}.csv."""
    for name in RESULT_FILES:
        header, rows = None, []
        for algo in algorithms:
            path = os.path.join(out_dir, algo, f"{name}.csv")
            if not os.path.exists(path):
                continue
            with open(path) as f:
                reader = csv.reader(f)
                h = next(reader)
                header = header or h
                rows += list(reader)
        if header:
            _write_csv(os.path.join(out_dir, f"{name}.csv"), header, rows)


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
    each lane's <study>/<algo>/loglik.csv."""
    z = state.lib.z
    models = jax.tree.map(lambda x: x[jnp.arange(x.shape[0]), z], state.lib.slots.rollout_model)
    batch = lanes[0][0].loglik_batch
    ll = np.asarray(jax.vmap(lambda m, rec: member_loglik_batches(cfg.model, m, rec, batch))(
        models, state.record))
    rows: dict[str, list] = {}
    for r, (plan, seed) in enumerate(lanes):
        for b in range(ll.shape[1]):
            start = cfg.record_start + b * batch
            for member in range(ll.shape[2]):
                rows.setdefault(plan.out_dir, []).append(
                    [algo, seed, member, start, start + batch, float(ll[r, b, member])])
    for out_dir, rs in rows.items():
        _write_csv(os.path.join(out_dir, algo, "loglik.csv"),
                   ["algorithm", "seed", "member", "batch_start", "batch_end", "mean_loglik"], rs)
