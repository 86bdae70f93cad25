"""The run configuration: static sizes and switches, with the algorithms and presets.

`Config` composes every component's config. `make_config(algorithm, preset, overrides)` builds
one from a nested dict (a YAML file or the CLI) and validates it before anything is compiled.
Algorithms are configurations of the same parts:
- game_mbcd: CUSUM library; rollout model on D_sub (M most recent), CUSUM model on all of D_z;
  M2AC masked rollouts; SAC on simulated data only.
- mbcd: one model on all of D_z for both roles, rollouts of length 1 without masking, 20 SAC
  steps per env step on a buffer that mixes real data into the model data.
- pal: one context (no CUSUM, no library), model on recent data, rollouts unmasked, few policy
  steps per model update.
- sac: model-free, real data only.
"""
from __future__ import annotations

import copy
import dataclasses
import typing
from typing import Any, Mapping, Sequence

from gmbcd_jax.agents.sac import SACConfig
from gmbcd_jax.detection.cusum import CusumConfig
from gmbcd_jax.envs.halfcheetah import EnvConfig
from gmbcd_jax.models.ensemble import EnsembleConfig
from gmbcd_jax.models.training import FitConfig
from gmbcd_jax.rollouts.m2ac import M2ACConfig
from gmbcd_jax.validation import ALGORITHMS, PRESETS, ConfigError, check_choice, check_keys, check_number

CLOCKS = ("global", "context")


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """When the players move (Appendix B's F 10 -> 500 and eta 20 -> 2, at the public code's steps).

    Every F steps: the model player's best response, M2AC rollouts (once the context's schedule
    counter reaches `rollout_start`; SAC trains on real data before) and eta * F SAC steps. No
    rollout-model fit, rollout or SAC step happens before the live context holds `learning_starts`
    real samples. The run acts uniformly at random for its first `random_steps` env steps, and
    no SAC step comes before their end (Stable-Baselines3's learning_starts; public code: 256 and
    256; a new context acts with the copied policy at once).
    F = f_values[i] while the live context's schedule counter is below f_bounds[i] (the last value
    after); likewise eta and the horizon ramp. The counter is the context's real samples plus
    its start: 0 for the first context, `new_context_steps` for a context a detection creates
    (the public Game-MBCD code's 5000: a new context continues the copied rollout model's
    rollouts and the schedule where they stood, the thesis's "continuity in case of drifts").
    train_on_recall: a switch to a known context trains (fit, rollouts, SAC) at once, as MBCD's
      code does, instead of waiting for the next period with D_sim emptied.
    clock: "global" trains when the run's step count t is a multiple of F (thesis Algorithms
      2-4, `t mod F = 0`), so runs whose live contexts share an F train at the same steps and a
      batch of seeds stays in step after context switches; "context" trains once the live
      context has collected F samples since its last training. Traced (TrainParams.context_clock):
      one compilation serves both.
    """
    f_bounds: Sequence[int] = (250, 5000, 20000, 40000)
    f_values: Sequence[int] = (10, 100, 175, 250, 500)
    eta_bounds: Sequence[int] = (5000, 20000, 40000)
    eta_values: Sequence[float] = (20, 15, 10, 2)
    rollout_start: int = 5000
    new_context_steps: int = 5000  # schedule counter of a context a detection creates
    train_on_recall: bool = False
    learning_starts: int = 256   # public code: no SAC update before the context holds this many
    random_steps: int = 256      # uniform random actions for the run's first steps
    # M2AC horizon over the context's samples: 1 up to m2ac.horizon linearly from the first bound to
    # the second (public code's set_rollout_length); (0, 0): m2ac.horizon from the first rollout.
    horizon_ramp: Sequence[int] = (5000, 20000)
    sac_every: int = 0           # > 0: eta * sac_every SAC steps every sac_every env steps, not with F
    d_sub_size: int = 4096      # M
    sim_capacity: int = 100_000  # |D_sim|
    real_ratio: float = 0.0      # share of real data in SAC batches once rollouts run
    clock: str = "global"

    def validate(self, where: str = "schedule.") -> None:
        for name, bounds, values in (("f", self.f_bounds, self.f_values),
                                     ("eta", self.eta_bounds, self.eta_values)):
            if len(values) != len(bounds) + 1:
                raise ConfigError(f"{where}{name}_values", list(values),
                                  f"needs one value more than {name}_bounds ({len(bounds)} bounds)")
            for i, b in enumerate(bounds):
                check_number(f"{where}{name}_bounds[{i}]", b, lo=1, integer=True)
            if list(bounds) != sorted(bounds):
                raise ConfigError(f"{where}{name}_bounds", list(bounds), "must be increasing")
        for i, v in enumerate(self.f_values):
            check_number(f"{where}f_values[{i}]", v, lo=1, integer=True)
        for i, v in enumerate(self.eta_values):
            check_number(f"{where}eta_values[{i}]", v, lo=0)
        check_number(f"{where}rollout_start", self.rollout_start, lo=1, integer=True)
        check_number(f"{where}new_context_steps", self.new_context_steps, lo=0, integer=True)
        if not isinstance(self.train_on_recall, bool):
            raise ConfigError(f"{where}train_on_recall", self.train_on_recall, "must be true or false")
        check_number(f"{where}learning_starts", self.learning_starts, lo=0, integer=True)
        check_number(f"{where}random_steps", self.random_steps, lo=0, integer=True)
        check_number(f"{where}sac_every", self.sac_every, lo=0, integer=True)
        for i, v in enumerate(self.eta_values if self.sac_every else ()):
            if abs(v * self.sac_every - round(v * self.sac_every)) > 1e-6:
                raise ConfigError(f"{where}eta_values[{i}]", v, f"x sac_every ({self.sac_every}) = "
                                  f"{v * self.sac_every:g} SAC steps a period: must be whole")
        if len(self.horizon_ramp) != 2:
            raise ConfigError(f"{where}horizon_ramp", list(self.horizon_ramp),
                              "must be [start, end] context samples ([0, 0]: no ramp)")
        for i, b in enumerate(self.horizon_ramp):
            check_number(f"{where}horizon_ramp[{i}]", b, lo=0, integer=True)
        if self.horizon_ramp[1] < self.horizon_ramp[0]:
            raise ConfigError(f"{where}horizon_ramp", list(self.horizon_ramp), "must be [start, end] with start <= end")
        check_number(f"{where}d_sub_size", self.d_sub_size, lo=2, integer=True)
        check_number(f"{where}sim_capacity", self.sim_capacity, lo=1, integer=True)
        check_number(f"{where}real_ratio", self.real_ratio, lo=0, hi=1)
        check_choice(f"{where}clock", self.clock, CLOCKS)


@dataclasses.dataclass(frozen=True)
class Config:
    algorithm: str = "game_mbcd"
    total_steps: int = 60_000
    chunk_episodes: int = 5          # episodes per jitted chunk (progress, metrics, checkpoint)
    metrics_block: int = 100         # steps per block of the per-block context strip
    max_events: int = 64             # detection events kept (later ones are counted, not stored)
    record_start: int = 0            # real transitions [record_start, record_start+record_length)
    record_length: int = 0           # are kept for the Figure-4 log-likelihood study
    trace_detection: bool = False    # per-step detector evidence in EpisodeMetrics.trace (benchmarks)
    eval_every: int = 5              # a deterministic evaluation episode every this many episodes (0: none)
    env: EnvConfig = EnvConfig()
    model: EnsembleConfig = EnsembleConfig()
    fit: FitConfig = FitConfig()
    cusum: CusumConfig = CusumConfig()
    m2ac: M2ACConfig = M2ACConfig()
    sac: SACConfig = SACConfig()
    schedule: ScheduleConfig = ScheduleConfig()

    @property
    def uses_models(self) -> bool:
        return self.algorithm != "sac"

    @property
    def uses_detection(self) -> bool:
        return self.algorithm in ("game_mbcd", "mbcd")

    @property
    def shared_model(self) -> bool:
        """MBCD: the CUSUM model (all of D_z) is also the rollout model."""
        return self.algorithm == "mbcd"

    @property
    def k_max(self) -> int:
        return self.cusum.k_max if self.uses_detection else 1

    @property
    def episode_length(self) -> int:
        return self.env.episode_length

    @property
    def n_episodes(self) -> int:
        return self.total_steps // self.env.episode_length

    def validate(self) -> "Config":
        check_choice("algorithm", self.algorithm, ALGORITHMS)
        check_number("total_steps", self.total_steps, lo=1, integer=True)
        check_number("chunk_episodes", self.chunk_episodes, lo=1, integer=True)
        self.env.validate("env.")
        if self.total_steps % self.env.episode_length:
            raise ConfigError("total_steps", self.total_steps,
                              f"must be a multiple of env.episode_length ({self.env.episode_length})")
        check_number("metrics_block", self.metrics_block, lo=1, integer=True)
        if self.env.episode_length % self.metrics_block:
            raise ConfigError("metrics_block", self.metrics_block,
                              f"must divide env.episode_length ({self.env.episode_length})")
        check_number("max_events", self.max_events, lo=1, integer=True)
        check_number("record_start", self.record_start, lo=0, integer=True)
        check_number("record_length", self.record_length, lo=0, integer=True)
        check_number("eval_every", self.eval_every, lo=0, integer=True)
        if not isinstance(self.trace_detection, bool):
            raise ConfigError("trace_detection", self.trace_detection, "must be true or false")
        self.sac.validate("sac.")
        self.schedule.validate("schedule.")
        if self.uses_models:
            self.model.validate("model.")
            self.fit.validate("fit.")
            self.m2ac.validate("m2ac.")
            if self.m2ac.n_elites > self.model.n_members:
                raise ConfigError("m2ac.n_elites", self.m2ac.n_elites,
                                  f"must be <= model.n_members ({self.model.n_members}); 0 = all members")
        self.cusum.validate("cusum.")
        if self.schedule.d_sub_size > self.cusum.dataset_capacity:
            raise ConfigError("schedule.d_sub_size", self.schedule.d_sub_size,
                              f"must be <= cusum.dataset_capacity ({self.cusum.dataset_capacity})")
        if self.schedule.learning_starts > self.cusum.dataset_capacity:  # a context could never hold it
            raise ConfigError("schedule.learning_starts", self.schedule.learning_starts,
                              f"must be <= cusum.dataset_capacity ({self.cusum.dataset_capacity})")
        return self


# What each algorithm and preset changes from the defaults (Appendix B sizes = "thesis").
ALGORITHM_DEFAULTS: dict[str, dict] = {
    "game_mbcd": {},
    # MBCD's own code (docs/ALGORITHMS.md): one all-data model, 1-step unmasked rollouts from its
    # 2 elites, 20 SAC steps every env step on model data only, its F schedule and D_sim size, a
    # 10% holdout; a new context's counter at 0 (its fresh model rolls out once it holds
    # rollout_start samples), a recall trains at once.
    "mbcd": {"m2ac": {"horizon": 1, "keep_ratio": 1.0, "penalty": 0.0, "n_elites": 2},
             "fit": {"holdout_ratio": 0.1},
             "schedule": {"f_bounds": [250, 5000, 40000, 60000], "f_values": [10, 100, 250, 5000, 2000],
                          "eta_bounds": [], "eta_values": [20], "sac_every": 1, "real_ratio": 0.0,
                          "horizon_ramp": [0, 0], "sim_capacity": 400_000, "new_context_steps": 0,
                          "train_on_recall": True}},
    "pal": {"m2ac": {"horizon": 1, "keep_ratio": 1.0, "penalty": 0.0},
            "schedule": {"eta_bounds": [], "eta_values": [2], "horizon_ramp": [0, 0]}},
    # Stable-Baselines3's SAC: one update every env step after 5000 uniform random steps.
    "sac": {"schedule": {"f_bounds": [], "f_values": [1], "eta_bounds": [], "eta_values": [1],
                         "learning_starts": 5000, "random_steps": 5000}},
}
# Sections an algorithm never reads: setting them is an error, not a silent no-op.
UNUSED_SECTIONS = {"game_mbcd": (), "mbcd": (), "pal": ("cusum",), "sac": ("model", "fit", "cusum", "m2ac")}

PRESET_DEFAULTS: dict[str, dict] = {
    # Appendix B's sizes and the public code's detector (the joint "new": in the closed loop at
    # these sizes it raises fewer false alarms than the per-block one and learns better,
    # docs/RESULTS.md "Detection").
    "thesis": {},
    # CPU-sized: the full schedule of a thesis study, 3 algorithms x 2 seeds, in minutes. The
    # thesis's SAC (its updates are most of a run's CPU time), SB3's 5000 random steps before the
    # first SAC step, small models fit to convergence (cheap), MuJoCo's C physics. SAC trains on
    # real data (QUICK_REAL_RATIO): these models' rollouts, still made, did not teach the policy
    # (docs/RESULTS.md, "The quick preset on the CPU").
    "quick": {"env": {"physics": "mujoco_c"},
              "model": {"n_members": 3, "hidden": [64, 64]},
              "fit": {"batch_size": 256, "max_epochs": 50, "max_holdout": 1000, "max_epoch_rows": 4096},
              "m2ac": {"n_starts": 20000, "horizon": 1},
              "sac": {"hidden": [256, 256], "batch_size": 256},
              "schedule": {"d_sub_size": 2048, "sim_capacity": 100000, "random_steps": 5000},
              # Its small models spread more (median 0.62) and are less sure than the public
              # code's, whose gate (0.5) and floor (1e-8) then detect nothing, and their reward
              # spread is such that the joint "new" misses a change of the reward alone (the
              # target velocity's jump): the per-block "new" sees it. The order-keeping
              # clip with a reference value on "new" and shared_block as in the recall test; the
              # replay ranks variants with fewer false alarms first; of the six run in the closed
              # loop, none detects at least as well and learns as well for both algorithms on
              # every quick study: the gate at 2 misses mbcd's leg drift, the joint "new" at gate
              # 1.5 the target velocity's jump (docs/RESULTS.md, "Detection").
              "cusum": {"new_shift": "per_block", "dataset_capacity": 60000, "k_max": 4,
                        "disagreement_gate": 1.0, "density_floor": 1e-30, "llr_clip": 10.0,
                        "new_cost": 3.0, "shared_block": 2.0}},
    # Test-sized: seconds per few thousand steps. MuJoCo's C engine steps the physics: the same
    # model, compiled in a third of MJX's time on a CPU (tests that check MJX set env.physics).
    "tiny": {"env": {"episode_length": 100, "physics": "mujoco_c"},
             "total_steps": 1000, "chunk_episodes": 5, "metrics_block": 50,
             "model": {"n_members": 2, "hidden": [16, 16]},
             "fit": {"batch_size": 64, "max_epochs": 5, "max_holdout": 200},
             "m2ac": {"n_starts": 64, "horizon": 2},
             "sac": {"hidden": [16, 16], "batch_size": 32, "updates_per_chunk": 8},  # chunks run
             "schedule": {"f_bounds": [], "f_values": [100], "eta_bounds": [], "eta_values": [0.2],
                          "rollout_start": 200, "d_sub_size": 256, "sim_capacity": 1000,
                          "learning_starts": 100, "random_steps": 100, "horizon_ramp": [200, 400]},
             "cusum": {"new_shift": "per_block", "dataset_capacity": 2000, "k_max": 3, "min_steps": 200}},
}


def make_config(algorithm: str = "game_mbcd", preset: str = "thesis",
                overrides: Mapping[str, Any] | None = None) -> Config:
    """A validated Config: defaults <- preset <- algorithm <- user overrides (nested dicts)."""
    check_choice("algorithm", algorithm, ALGORITHMS)
    check_choice("preset", preset, PRESETS)
    overrides = dict(overrides or {})
    if "algorithm" in overrides and overrides["algorithm"] != algorithm:
        raise ConfigError("algorithm", overrides["algorithm"], f"conflicts with algorithm={algorithm!r}")
    for section in UNUSED_SECTIONS[algorithm]:
        if section in overrides:
            raise ConfigError(section, overrides[section],
                              f"is not used by algorithm {algorithm!r}: remove it")
    merged = merge(merge(PRESET_DEFAULTS[preset], _adapt_algorithm(algorithm, preset)), overrides)
    merged["algorithm"] = algorithm
    return from_dict(Config, merged).validate()


# quick preset, model-based algorithms: fit every QUICK_F_SCALE x F steps, SAC batches of real
# data only.
QUICK_F_SCALE, QUICK_REAL_RATIO = 4, 1.0
# Every model-based algorithm's SAC steps per env step at the quick preset: SB3's one until the
# thesis's last eta drop (40K), then a fifth, as Game-MBCD's 10 -> 2. On real data SAC needs no
# more, and its updates are the CPU's budget (3 algorithms x 2 seeds of drift_leg in 40 minutes).
QUICK_ETA = {"eta_bounds": [40000], "eta_values": [1.0, 0.2]}
QUICK_SAC_EVERY = 5  # an algorithm on its own SAC period (mbcd) steps SAC in fives: a fifth is one


def _adapt_algorithm(algorithm: str, preset: str) -> dict:
    d = copy.deepcopy(ALGORITHM_DEFAULTS[algorithm])
    sched = d.setdefault("schedule", {})
    if preset == "tiny":  # keep the tiny schedule's step sizes
        d["schedule"] = {k: v for k, v in sched.items()
                         if k in ("real_ratio", "horizon_ramp", "new_context_steps", "train_on_recall")}
    elif preset == "quick" and algorithm != "sac":
        sched.pop("sim_capacity", None)  # the preset's, sized to its smaller rollouts
        sched["f_values"] = [v * QUICK_F_SCALE for v in sched.get("f_values", ScheduleConfig.f_values)]
        sched.update(QUICK_ETA, real_ratio=QUICK_REAL_RATIO)
        if sched.get("sac_every"):
            sched["sac_every"] = QUICK_SAC_EVERY
    return d


def merge(base: Mapping, top: Mapping) -> dict:
    """base with top's values over it, nested mappings merged key by key."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def from_dict(cls, data: Mapping[str, Any], where: str = ""):
    """Builds a (nested) frozen dataclass from a dict, checking keys and types."""
    if not isinstance(data, Mapping):
        raise ConfigError(where.rstrip(".") or cls.__name__, data, "must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    check_keys(where, data.keys(), fields)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        field = f"{where}{name}"
        if dataclasses.is_dataclass(default):
            kwargs[name] = from_dict(type(default), value, field + ".")
        else:
            kwargs[name] = _coerce(field, value, default, hints[name])
    return cls(**kwargs)


def _coerce(field: str, value: Any, default: Any, hint) -> Any:
    if isinstance(default, (tuple, list)) or (default is None and "Sequence" in str(hint)
                                               and value is not None):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(field, value, "must be a list")
        return tuple(value)
    if value is None and default is None:
        return None
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(field, value, "must be true or false")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(field, value, "must be an integer")
    elif isinstance(default, float) or (default is None and "float" in str(hint)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(field, value, "must be a number")
        return float(value)
    elif isinstance(default, str) and not isinstance(value, str):
        raise ConfigError(field, value, "must be a string")
    return value


def to_dict(cfg) -> dict:
    """The config as plain nested dicts and lists (for YAML/JSON)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out
