"""Input validation: every input a user gives (flags, study and scenario files, configs) is checked
here, with no jax or MuJoCo import, so a bad input fails at once; errors name the field, its value
and what is allowed."""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import pathlib
import re
from typing import Any, Iterable, Mapping, Sequence

import yaml

ALGORITHMS = ("game_mbcd", "mbcd", "pal", "sac")
PRESETS = {"thesis": "Appendix-B sizes (the accelerator default)",
           "quick": ("the thesis's SAC on real data, one update per env step, CPU-sized models and "
                     "rollouts (the CPU default)"),
           "tiny": "test-sized: 100-step episodes, MuJoCo's C physics, seconds per thousand steps"}
INT32_MAX = 2**31 - 1  # steps and durations are int32 on the device
MAX_SEEDS = 1024       # the seeds of an algorithm run as one vmapped batch


class ConfigError(ValueError):
    """Bad user input, raised before any compilation."""

    def __init__(self, field: str, value: Any, allowed: str):
        self.field, self.value, self.allowed = field, value, allowed
        super().__init__(f"{field}={value!r} is invalid: {allowed}")


def did_you_mean(name: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def check_keys(where: str, given: Iterable[str], known: Iterable[str]) -> None:
    known = list(known)
    for key in given:
        if key not in known:
            raise ConfigError(f"{where}{key}", "<unknown key>",
                              f"known keys are {sorted(known)}{did_you_mean(key, known)}")


def check_number(field: str, value: Any, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, hi_open: bool = False, integer: bool = False) -> None:
    kind = "an integer" if integer else "a number"
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or (not integer and not math.isfinite(value)):
        raise ConfigError(field, value, f"must be {kind}{_range_text(lo, hi, lo_open, hi_open)}")
    bad_lo = lo is not None and (value <= lo if lo_open else value < lo)
    bad_hi = hi is not None and (value >= hi if hi_open else value > hi)
    if bad_lo or bad_hi:
        raise ConfigError(field, value, f"must be {kind}{_range_text(lo, hi, lo_open, hi_open)}")


def check_choice(field: str, value: Any, choices: Iterable[Any]) -> None:
    choices = list(choices)
    if value not in choices:
        hint = did_you_mean(value, [str(c) for c in choices]) if isinstance(value, str) else ""
        raise ConfigError(field, value, f"must be one of {choices}{hint}")


def _range_text(lo, hi, lo_open, hi_open) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" {'>' if lo_open else '>='} {lo}"
    if lo is None:
        return f" {'<' if hi_open else '<='} {hi}"
    return f" in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def check_name(field: str, value: Any) -> None:
    """A name used as a folder name: letters, digits, '_', '-', '.', not starting with '.' or '-'."""
    if not isinstance(value, str) or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", value):
        raise ConfigError(field, value, "must be a folder name: letters, digits, '_', '-' and '.', "
                          "not starting with '.' or '-'")


def first_difference(saved: Any, now: Any, where: str = "") -> str | None:
    """The path of the first field of `now` whose value differs in `saved` (None if none does)."""
    if isinstance(saved, Mapping) and isinstance(now, Mapping):
        return next((d for k in now if (d := first_difference(
            saved.get(k), now.get(k), f"{where}.{k}" if where else str(k)))), None)
    if isinstance(saved, list) and isinstance(now, list) and len(saved) == len(now):
        return next((d for i, (a, b) in enumerate(zip(saved, now))
                     if (d := first_difference(a, b, f"{where}[{i}]"))), None)
    return None if saved == now else where


def check_same_run(path: str, now: Mapping[str, Any], doing: str = "--resume continues") -> None:
    """A resumed run (or seeds added beside earlier ones: `doing`) must be the run saved in `path`
    (a JSON file): names the first differing field."""
    with open(path) as f:
        saved = json.load(f)
    now = json.loads(json.dumps(now, default=str))
    where = first_difference(saved, now)
    if where is not None:
        raise ConfigError(where, _at(now, where), f"{doing} the run saved in {path}, "
                          f"which has {_at(saved, where)!r}: pass the same inputs, or --force to "
                          "start over")


def _at(doc: Any, where: str) -> Any:
    for key in re.findall(r"[^.\[\]]+", where):
        doc = (doc[int(key)] if isinstance(doc, list) else doc.get(key)) if doc is not None else None
    return doc


class _StrictLoader(yaml.SafeLoader):
    """Safe YAML that refuses duplicate keys, reads 1e3 and 1.0e308 as numbers and 3:5 as text
    (YAML 1.2: no base-60 integers)."""

    def construct_mapping(self, node, deep=False):
        mapping = super().construct_mapping(node, deep)
        keys = [self.construct_object(k, deep=deep) for k, _ in node.value]
        if len(keys) != len(mapping):
            key_node = next(k for i, (k, _) in enumerate(node.value) if keys[i] in keys[:i])
            raise yaml.MarkedYAMLError(problem=f"duplicate key {self.construct_object(key_node)!r}",
                                       problem_mark=key_node.start_mark)
        return mapping


_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))
for _digit in "0123456789":
    _StrictLoader.yaml_implicit_resolvers[_digit].insert(0, ("tag:yaml.org,2002:str", re.compile(r"^[0-9]+:[0-9]+$")))


def read_yaml(path: os.PathLike | str) -> Any:
    """The YAML document in a file; an unreadable file or bad YAML is a ConfigError naming it."""
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.load(f, Loader=_StrictLoader)
    except OSError as e:
        raise ConfigError("NAME", str(path), f"cannot be read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError("NAME", str(path), f"is not UTF-8 text (byte {e.start})") from None
    except yaml.MarkedYAMLError as e:
        raise ConfigError("NAME", str(path), f"is not valid YAML: line {e.problem_mark.line + 1}: "
                          f"{e.problem}") from None
    except yaml.YAMLError as e:
        raise ConfigError("NAME", str(path), f"is not valid YAML: {e}") from None


# Scenario contexts (README "Scenario files"); gmbcd_jax.envs.schedules builds them.
SCENARIOS = ("stationary", "abrupt_leg", "abrupt_vel", "drift_leg", "drift_vel", "cycle")
CONTEXT_VALUES = ("leg_factor", "target_velocity", "wind")
CONTEXT_KEYS = ("type", "duration") + CONTEXT_VALUES


def check_contexts(contexts: Any, where: str) -> int:
    """Checks a list of context mappings; returns the sum of their durations."""
    if not isinstance(contexts, list) or not contexts:
        raise ConfigError(where, contexts, "must be a non-empty list of contexts")
    prev = "drift"
    for i, ctx in enumerate(contexts):
        at = f"{where}[{i}]"
        if not isinstance(ctx, Mapping):
            raise ConfigError(at, ctx, "must be a mapping with keys " + ", ".join(CONTEXT_KEYS))
        check_keys(at + ".", ctx.keys(), CONTEXT_KEYS)
        kind = ctx.get("type", "stationary")
        check_choice(at + ".type", kind, ("stationary", "drift"))
        if kind == prev == "drift":
            raise ConfigError(at + ".type", kind, "a drift must follow a stationary context "
                              "(not be the first context, nor follow another drift)")
        if "duration" not in ctx:
            raise ConfigError(at + ".duration", None, "is required: a positive integer number of steps")
        check_number(at + ".duration", ctx["duration"], lo=1, hi=INT32_MAX, integer=True)
        for name in CONTEXT_VALUES:
            if name in ctx:
                check_number(f"{at}.{name}", ctx[name], **({"lo": 0.0, "hi": 1.0} if name == "leg_factor" else {}))
        prev = kind
    total = sum(c["duration"] for c in contexts)
    check_number(f"{where}: the sum of durations", total, hi=INT32_MAX, integer=True)
    return total


STUDY_DIR = pathlib.Path(__file__).resolve().parents[1] / "experiments"
STUDY_KEYS = ("name", "scenario", "contexts", "scenario_steps", "algorithms", "seeds", "steps",
              "record", "overrides")
STUDY_SET = ("total_steps", "record_start", "record_length")  # config fields a study sets


@dataclasses.dataclass(frozen=True)
class Study:
    """A checked study file: a built-in `scenario` (of `scenario_steps`) or its own `contexts`."""
    name: str
    scenario: str | None
    scenario_steps: int
    contexts: tuple | None
    algorithms: tuple
    seeds: tuple            # seed_range's
    steps: int
    record: Mapping[str, int] | None = None   # {start, length, batch}: the Figure-4 window
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # per preset


@dataclasses.dataclass(frozen=True)
class Suite:
    """Several studies run together: each algorithm's runs of every study with the same steps,
    record window and overrides are one vmapped batch (scenarios are traced)."""
    name: str
    studies: tuple


def known_studies() -> list[str]:
    return sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))


def listing() -> str:
    """One line per built-in study: its name, a suite's studies, and the comment atop its file."""
    lines = []
    for name in known_studies():
        text = (STUDY_DIR / f"{name}.yaml").read_text()
        about = " ".join(ln.lstrip("# ") for ln in text.splitlines() if ln.startswith("#"))
        doc = yaml.safe_load(text)
        kind = f"[suite: {', '.join(doc['studies'])}] " if "studies" in doc else ""
        lines.append(f"{name:<14} {kind}{about}")
    return "\n".join(lines)


def study_path(name_or_path: str) -> pathlib.Path:
    """experiments/<name>.yaml for a built-in name, else the user's YAML file."""
    if name_or_path in known_studies():
        return STUDY_DIR / f"{name_or_path}.yaml"
    path = pathlib.Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or os.sep in name_or_path:
        if not path.exists():
            raise ConfigError("NAME", name_or_path, "no such file")
        return path
    raise ConfigError("NAME", name_or_path, f"must be one of {known_studies()} or the path of a "
                      f"YAML study or scenario file{did_you_mean(name_or_path, known_studies())}")


def load(name_or_path: str) -> Study | Suite:
    """A study, or a suite (a YAML file with `studies: [names or paths]`), checked whole."""
    path = study_path(name_or_path)
    doc = read_yaml(path)
    if not (isinstance(doc, Mapping) and "studies" in doc):
        return _study(path, doc)
    check_keys(f"{path}: ", doc.keys(), ("name", "studies"))
    names = doc["studies"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"{path}: studies", names, "must be a non-empty list of study names or paths")
    studies = tuple(load_study(n) for n in names)
    dup = sorted({s.name for s in studies if [t.name for t in studies].count(s.name) > 1})
    if dup:
        raise ConfigError(f"{path}: studies", names, f"name the studies {dup} once each")
    name = doc.get("name", path.stem)
    check_name(f"{path}: name", name)
    return Suite(name=name, studies=studies)


def load_study(name_or_path: str) -> Study:
    """A study by name (experiments/<name>.yaml) or from a user's YAML path."""
    path = study_path(name_or_path)
    return _study(path, read_yaml(path))


def _study(path: pathlib.Path, doc: Any) -> Study:
    at = f"{path}: "
    if not isinstance(doc, Mapping):
        raise ConfigError(str(path), doc, "must be a YAML mapping")
    check_keys(at, doc.keys(), STUDY_KEYS)
    name = doc.get("name", path.stem)
    check_name(at + "name", name)
    if "contexts" in doc and "scenario" in doc:
        raise ConfigError(at + "scenario", doc["scenario"], "give either `scenario` (a built-in "
                          "name) or `contexts` (a scenario of your own), not both")
    if "contexts" not in doc and "scenario" not in doc:
        raise ConfigError(at + "scenario", None, "is required (a built-in name) unless the file "
                          "gives `contexts`")
    if "contexts" in doc:
        if "scenario_steps" in doc:
            raise ConfigError(at + "scenario_steps", doc["scenario_steps"], "only scales a built-in "
                              "`scenario`: a file's `contexts` give their own durations")
        total = check_contexts(doc["contexts"], at + "contexts")
        steps = doc.get("steps", total)
        check_number(at + "steps", steps, lo=1, hi=INT32_MAX, integer=True)
        if steps != total:
            raise ConfigError(at + "steps", steps, f"must equal the sum of the contexts' durations "
                              f"({total}); --steps scales the whole scenario")
        scenario, scenario_steps, contexts = None, total, tuple(doc["contexts"])
    else:
        scenario = doc["scenario"]
        check_choice(at + "scenario", scenario, SCENARIOS)
        steps = doc.get("steps", 60000)
        check_number(at + "steps", steps, lo=1, hi=INT32_MAX, integer=True)
        scenario_steps = doc.get("scenario_steps", steps)
        check_number(at + "scenario_steps", scenario_steps, lo=1, hi=INT32_MAX, integer=True)
        if steps > scenario_steps:
            raise ConfigError(at + "steps", steps, f"must be <= scenario_steps ({scenario_steps}): "
                              "a run longer than its scenario would stretch the last context")
        contexts = None
    algorithms = doc.get("algorithms", ["game_mbcd", "mbcd", "pal"])
    check_algorithms(at + "algorithms", algorithms)
    seeds = seed_range(at + "seeds", doc.get("seeds", 5))
    return Study(name=name, scenario=scenario, scenario_steps=scenario_steps, contexts=contexts,
                 algorithms=tuple(algorithms), seeds=seeds, steps=steps,
                 record=_record(at + "record", doc.get("record"), steps),
                 overrides=_overrides(at + "overrides", doc.get("overrides")))


def check_algorithms(field: str, names: Any) -> None:
    if not isinstance(names, list) or not names:
        raise ConfigError(field, names, f"must be a non-empty list of algorithms from {list(ALGORITHMS)}")
    for i, a in enumerate(names):
        check_choice(f"{field}[{i}]", a, ALGORITHMS)
    if len(set(names)) < len(names):
        raise ConfigError(field, names, "must name each algorithm once")


def _record(field: str, record: Any, steps: int) -> dict | None:
    """The Figure-4 window: {start, length} (and batch, default 200) inside the run's steps."""
    if record is None:
        return None
    if not isinstance(record, Mapping):
        raise ConfigError(field, record, "must be a mapping {start, length, batch}")
    check_keys(field + ".", record.keys(), ("start", "length", "batch"))
    for key in ("start", "length"):
        if key not in record:
            raise ConfigError(f"{field}.{key}", None, "is required: an integer number of steps")
    record = {"batch": 200, **record}
    check_number(field + ".start", record["start"], lo=0, hi=steps - 1, integer=True)
    check_number(field + ".length", record["length"], lo=1, hi=steps - record["start"], integer=True)
    check_number(field + ".batch", record["batch"], lo=1, hi=record["length"], integer=True)
    return record


def _overrides(field: str, overrides: Any) -> dict:
    """Per preset config overrides, checked whole by gmbcd_jax.config.make_config."""
    if overrides is None:
        return {}
    if not isinstance(overrides, Mapping):
        raise ConfigError(field, overrides, f"must be a mapping from presets {list(PRESETS)} to config overrides")
    check_keys(field + ".", overrides.keys(), PRESETS)
    for preset, over in overrides.items():
        if over is not None and not isinstance(over, Mapping):
            raise ConfigError(f"{field}.{preset}", over, "must be a mapping of config overrides")
        for key in STUDY_SET:
            if key in (over or {}):
                raise ConfigError(f"{field}.{preset}.{key}", over[key], "is set by the study "
                                  "(`steps`, `record`, --steps): remove it")
    return dict(overrides)


def seed_range(field: str, value: Any) -> tuple[int, ...]:
    """The seeds that a count n (seeds 0..n-1) or a range "A:B" (seeds A..B-1) names."""
    if isinstance(value, str) and value.strip().isdigit():  # the command line gives text
        value = int(value)
    text = value.strip() if isinstance(value, str) else None
    if text and re.fullmatch(r"[0-9]+:[0-9]+", text):
        a, b = (int(x) for x in text.split(":"))
        if a < b <= INT32_MAX and b - a <= MAX_SEEDS:
            return tuple(range(a, b))
    elif isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= MAX_SEEDS:
        return tuple(range(value))
    raise ConfigError(field, value, f"must be an integer count in [1, {MAX_SEEDS}] or a range A:B "
                      f"of seeds A..B-1 (A < B <= {INT32_MAX}, at most {MAX_SEEDS} seeds)")


def seed_text(seeds: Sequence[int]) -> str:
    """A contiguous run of seeds as the range "A:B" that names it."""
    return f"{seeds[0]}:{seeds[-1] + 1}"


def check_run_args(seeds: Any = None, algorithms: Sequence[str] | None = None, steps: Any = None,
                   preset: str | None = None) -> None:
    """The command line's --seeds, --algos, --steps and --preset (None: the study's, or default)."""
    if seeds is not None:
        seed_range("--seeds", seeds)
    if steps is not None:
        check_number("--steps", steps, lo=1, hi=INT32_MAX, integer=True)
    if preset is not None:
        check_choice("--preset", preset, PRESETS)
    for a in algorithms if algorithms is not None else ():
        check_choice("--algos", a, ALGORITHMS)
    if algorithms is not None and (not algorithms or len(set(algorithms)) < len(algorithms)):
        raise ConfigError("--algos", ",".join(algorithms), "must name each algorithm once")
