"""Chunked runs of a batch of seeds (and scenarios): progress, metrics on disk, checkpoints, resume.

Between jitted chunks of `chunk_episodes` episodes the runner checks for numerical faults, appends
the chunk's metrics to CSV files, saves the full state with orbax and updates a progress bar. A
resumed run restores the newest good checkpoint, drops the metric rows written after it and
continues; it gives the same results as an uninterrupted run.
"""
from __future__ import annotations

import collections
import csv
import dataclasses
import json
import os
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from gmbcd_jax.config import Config, to_dict
from gmbcd_jax.envs.schedules import Scenario, stack
from gmbcd_jax.trainer.checkpoint import Checkpointer
from gmbcd_jax.trainer.train import (FAULT_BITS, EpisodeMetrics, RunState, TrainParams, make_train,
                                     vmap_runs)
from gmbcd_jax.validation import ConfigError, check_same_run

BATCH_AXIS = "runs"
EPISODE_COLUMNS = [f.name for f in dataclasses.fields(EpisodeMetrics)
                   if f.name not in ("episode", "t_end", "z_blocks", "truth_blocks", "trace")]
CSV_NAMES = {"ret": "return"}  # EpisodeMetrics field -> episodes.csv column
EVENT_COLUMNS = ["algorithm", "seed", "step", "source", "target", "was_new", "full"]


class NumericalFault(RuntimeError):
    """A NaN or Inf appeared; names the component, the seed and the steps."""


@dataclasses.dataclass
class RunResult:
    state: RunState
    out_dir: str
    episodes_done: int
    resumed_from: int | None


def _fault_names(bits: int) -> list[str]:
    return [name for name, bit in FAULT_BITS.items() if bits & bit]


def check_oracle_slots(cfg: Config, scenarios: Scenario | Sequence[Scenario]) -> None:
    """With cusum.oracle every true context of a run takes a library slot: refuses a scenario
    with more distinct true contexts in the run's steps than cusum.k_max (the oracle would find
    the library full at every step of each further one)."""
    if not (cfg.uses_detection and cfg.cusum.oracle):
        return
    for scn in [scenarios] if isinstance(scenarios, Scenario) else scenarios:
        start, duration, truth = (np.asarray(x).reshape(-1, np.shape(x)[-1])
                                  for x in (scn.start, scn.duration, scn.truth_id))
        for s, d, t in zip(start, duration, truth):
            n = len(set(t[(d > 0) & (s < cfg.total_steps)].tolist()))
            if n > cfg.cusum.k_max:
                raise ConfigError("cusum.k_max", cfg.cusum.k_max,
                                  f"must be >= the scenario's {n} distinct true contexts: "
                                  "cusum.oracle gives each its own slot")


def check_writable(out_dir: str) -> None:
    """Fails early with a clear message if out_dir cannot take files."""
    try:
        os.makedirs(out_dir, exist_ok=True)
        probe = os.path.join(out_dir, ".write_probe")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise ConfigError("--out", out_dir, f"must be a writable directory ({e.strerror})") from None


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A 1-D mesh over the devices along the batch of runs (None on one device)."""
    devices = list(devices if devices is not None else jax.devices())
    if len(devices) == 1:
        return None
    return Mesh(np.array(devices), (BATCH_AXIS,))


def shard_runs(tree, mesh: Mesh | None, device: jax.Device | None = None):
    """Places every leaf's leading (runs) axis across the mesh, or commits it to one device (so
    fresh, chunk-produced and restored states share one compiled signature)."""
    sharding = (NamedSharding(mesh, PartitionSpec(BATCH_AXIS)) if mesh is not None
                else jax.sharding.SingleDeviceSharding(device or jax.devices()[0]))
    return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


class BatchRun:
    """One algorithm, a batch of runs (seed, scenario), vmapped and sharded over `devices`
    (default: every visible device). A batch that does not divide evenly over the devices is
    padded with copies of its last run, which are computed and never reported."""

    def __init__(self, cfg: Config, scenarios: Scenario | Sequence[Scenario], seeds: Sequence[int],
                 devices: Sequence[jax.Device] | None = None):
        if isinstance(scenarios, Scenario):
            scenarios = [scenarios] * len(seeds)
        if len(seeds) == 0:
            raise ConfigError("seeds", list(seeds), "must name at least one seed")
        if len(scenarios) != len(seeds):
            raise ConfigError("scenarios", len(scenarios), f"need one scenario per seed ({len(seeds)})")
        self.cfg, self.seeds = cfg, list(seeds)
        self.trainer = make_train(cfg, batch_axis=BATCH_AXIS)
        self.mesh = make_mesh(devices)
        self.device = (list(devices) if devices is not None else jax.devices())[0]
        n_dev = 1 if self.mesh is None else self.mesh.size
        self.n_pad = -len(seeds) % n_dev
        if self.n_pad:
            print(f"[gmbcd_jax] {len(seeds)} runs over {n_dev} devices: padding with {self.n_pad} "
                  "copies of the last run (not reported)")
        self._run_seeds = self.seeds + [self.seeds[-1]] * self.n_pad
        scenarios = list(scenarios) + [scenarios[-1]] * self.n_pad
        self.scenarios = self.place(stack(scenarios))
        self.params = self.place(jax.jit(jax.vmap(self.trainer.default_params))(self.scenarios))

    def init(self) -> RunState:
        keys = self.place(jnp.stack([jax.random.key(s) for s in self._run_seeds]))
        return self.place(_jitted(self.cfg, "init", lambda: jax.vmap(self.trainer.init))(keys, self.scenarios))

    def place(self, tree):
        return shard_runs(tree, self.mesh, self.device)

    def chunk(self, n_episodes: int):
        """The jitted, vmapped chunk of n_episodes (one compilation per config and batch shape)."""
        return _jitted(self.cfg, n_episodes, lambda: vmap_runs(
            lambda s, p: self.trainer.run_chunk(s, p, n_episodes), BATCH_AXIS), donate_argnums=0)


# Compiled programs of the JIT_CONFIGS most recently used configs stay alive, the older ones are
# released: XLA's CPU backend maps memory per compiled kernel, and a process that kept every
# trainer it compiled met Linux's default limit of 65530 memory mappings (vm.max_map_count) after
# about a dozen tiny-preset trainers, where the next mapping aborts the process.
JIT_CONFIGS = 3
_JIT_CACHE: collections.OrderedDict = collections.OrderedDict()  # config -> {what: jitted}


def _jitted(cfg: Config, what, build, **jit_kwargs):
    """One jitted function per (config, what), shared by every BatchRun of that config."""
    fns = _JIT_CACHE.setdefault(cfg, {})
    _JIT_CACHE.move_to_end(cfg)
    while len(_JIT_CACHE) > JIT_CONFIGS:
        _JIT_CACHE.popitem(last=False)
    if what not in fns:
        fns[what] = jax.jit(build(), **jit_kwargs)
    return fns[what]


def chunk_sizes(start: int, total: int, size: int) -> list[int]:
    """The episodes of each chunk from episode start to total: chunks of size, the last one shorter."""
    return [min(size, total - e) for e in range(start, total, size)]


def run(cfg: Config, scenarios: Scenario | Sequence[Scenario], seeds: Sequence[int], out_dir: str, *,
        resume: bool = False, progress: bool = True, devices=None, label: str | None = None,
        max_chunks: int | None = None, run_dirs: Sequence[str] | None = None,
        tune: Callable[[TrainParams], TrainParams] | None = None) -> RunResult:
    """Trains every seed for cfg.total_steps, writing metrics and checkpoints under out_dir.

    run_dirs: where each run's metrics go (default out_dir for all; a batch of several studies).
    tune: maps the batch's traced parameters (leading axis: runs) to the ones to train with, e.g.
    per-run CUSUM thresholds in one compilation; config.json records cfg only, so a resume must pass
    the same tune.
    max_chunks stops after that many chunks (for tests and time-boxed sessions; resume continues).
    resume continues from the newest usable checkpoint, with the config saved in out_dir only.
    """
    if run_dirs is not None and len(run_dirs) != len(seeds):
        raise ConfigError("run_dirs", len(run_dirs), f"need one directory per seed ({len(seeds)})")
    check_writable(out_dir)
    saved = os.path.join(out_dir, "config.json")
    if resume and os.path.exists(saved):
        check_same_run(saved, to_dict(cfg))
    label = label or cfg.algorithm
    check_oracle_slots(cfg, scenarios)
    batch = BatchRun(cfg, scenarios, seeds, devices)
    if tune is not None:
        batch.params = batch.place(tune(batch.params))
    state = batch.init()
    ckpt = Checkpointer(os.path.join(out_dir, "checkpoints"))
    start, resumed_from = 0, None
    if resume and ckpt.steps():
        start, state = ckpt.restore_latest(state)
        state = batch.place(state)
        resumed_from = start
    elif resume:
        print(f"[gmbcd_jax] nothing to resume in {out_dir}: starting from scratch")
    writer = MetricsWriter(run_dirs or [out_dir] * len(batch.seeds), label, batch.seeds, cfg)
    writer.truncate(start)
    for d in dict.fromkeys([out_dir, *writer.runs]):  # the batch's and each run's directory
        _write_json(os.path.join(d, "config.json"), to_dict(cfg))

    total, ep_len, n_runs = cfg.n_episodes, cfg.episode_length, len(batch.seeds)
    bar = tqdm(total=cfg.total_steps, initial=start * ep_len, unit="step", disable=not progress,
               desc=f"{label} x{n_runs}", dynamic_ncols=True)
    episode, warned = start, set()
    timing = TimingLog(os.path.join(out_dir, "timing.csv"), n_runs, ep_len, fresh=start == 0)
    try:
        for n in chunk_sizes(start, total, cfg.chunk_episodes)[:max_chunks]:
            t0 = time.perf_counter()
            state, metrics = batch.chunk(n)(state, batch.params)
            metrics = jax.device_get(metrics)
            elapsed = time.perf_counter() - t0
            writer.append(metrics, state)  # padded runs are past len(seeds) and not written
            _raise_on_fault(metrics, batch.seeds, ep_len, label, ckpt)
            warned = _warn_once(state, batch.seeds, cfg, label, warned)
            episode += n
            ckpt.save(episode, state)
            timing.append(episode, elapsed)
            bar.set_postfix_str(f"{n * ep_len * n_runs / elapsed:,.0f} env steps/s over {n_runs} runs")
            bar.update(n * ep_len)
    finally:
        bar.close()
        ckpt.close()
    return RunResult(state=state, out_dir=out_dir, episodes_done=episode, resumed_from=resumed_from)


def _warn_once(state: RunState, seeds, cfg, label: str, warned: set) -> set:
    """Says once per run when its context library first refused a new context (the run goes on
    in the live context; summary.md counts every refusal) and when it has logged more detection
    events than max_events keeps (the later ones are counted in episodes.csv's n_switches, not
    stored in events.csv); warned holds the (kind, run index) pairs already said."""
    full = np.asarray(state.lib.n_full_events)[:len(seeds)]
    logged = np.asarray(state.events.n)[:len(seeds)]
    for r in range(len(seeds)):
        if full[r] > 0 and ("full", r) not in warned:
            ev = jax.device_get(jax.tree.map(lambda x: x[r], state.events))
            at = [int(s) for s, f in zip(ev.step[:min(int(ev.n), cfg.max_events)], ev.full) if f]
            print(f"[gmbcd_jax] warning: {label} seed {seeds[r]}: the context library is full "
                  f"(cusum.k_max = {cfg.cusum.k_max}); a new context detected "
                  f"{f'at step {at[0]}' if at else 'past max_events (its event not stored)'} "
                  f"was refused and the live one kept (cusum.full_library = "
                  f"{cfg.cusum.full_library!r}; 'recycle_lru' reuses the least recently used slot)")
            warned = warned | {("full", r)}
        if logged[r] > cfg.max_events and ("lost", r) not in warned:
            print(f"[gmbcd_jax] warning: {label} seed {seeds[r]}: more than max_events = "
                  f"{cfg.max_events} detection events; the later ones are not stored in events.csv "
                  f"(summary.md counts them as events not stored; raise max_events)")
            warned = warned | {("lost", r)}
    return warned


def _raise_on_fault(m: EpisodeMetrics, seeds, ep_len: int, label: str, ckpt: Checkpointer) -> None:
    bad = np.argwhere(np.asarray(m.nonfinite)[:len(seeds)] != 0)  # [run, episode]
    if not len(bad):
        return
    r, e = bad[0]
    t_end = int(m.t_end[r, e])
    comps = ", ".join(_fault_names(int(m.nonfinite[r, e])))
    good = ckpt.steps()
    raise NumericalFault(
        f"{label}: NaN/Inf in {comps} for seed {seeds[r]} during env steps {t_end - ep_len}-{t_end} "
        f"(episode {int(m.episode[r, e])}); the run stopped; last good checkpoint: "
        + (f"episode {good[-1]} in {ckpt.directory}" if good else "none"))


class TimingLog:
    """timing.csv: the wall time of each chunk (the first of a process includes its compile) and
    since the run's start, for runs-per-minute figures measured to any step."""
    HEADER = ["episodes", "env_steps", "runs", "chunk_s", "since_start_s"]

    def __init__(self, path: str, n_runs: int, ep_len: int, fresh: bool):
        self.path, self.n_runs, self.ep_len, self.t0 = path, n_runs, ep_len, time.perf_counter()
        if fresh or not os.path.exists(path):
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(self.HEADER)

    def append(self, episodes: int, chunk_s: float) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([episodes, episodes * self.ep_len, self.n_runs, f"{chunk_s:.3f}",
                                    f"{time.perf_counter() - self.t0:.3f}"])


class MetricsWriter:
    """Appends per-episode rows (episodes.csv), per-block context rows (contexts.csv) and
    rewrites the event log (events.csv) of one algorithm's batch; run r writes to run_dirs[r]."""

    def __init__(self, run_dirs: Sequence[str], label: str, seeds, cfg: Config):
        self.label, self.seeds, self.cfg = label, list(seeds), cfg
        self.runs: dict[str, list[int]] = {}  # directory -> its runs
        for r, d in enumerate(run_dirs):
            self.runs.setdefault(d, []).append(r)
        self.files = {"episodes": ["algorithm", "seed", "episode", "t_end"]
                      + [CSV_NAMES.get(c, c) for c in EPISODE_COLUMNS],
                      "contexts": ["algorithm", "seed", "t_end", "detected", "truth"]}

    def truncate(self, episodes_kept: int) -> None:
        """Keeps only the rows of episodes before `episodes_kept` (all files get a header)."""
        limit_t = episodes_kept * self.cfg.episode_length
        for d in self.runs:
            os.makedirs(d, exist_ok=True)
            for name, header in self.files.items():
                path, rows = os.path.join(d, f"{name}.csv"), []
                if os.path.exists(path) and episodes_kept > 0:
                    with open(path) as f:
                        col = "episode" if name == "episodes" else "t_end"
                        rows = [r for r in csv.DictReader(f)
                                if (int(r[col]) < episodes_kept if col == "episode" else int(r[col]) <= limit_t)]
                with open(path, "w", newline="") as f:
                    w = csv.DictWriter(f, header)
                    w.writeheader()
                    w.writerows(rows)
            if episodes_kept == 0:
                with open(os.path.join(d, "events.csv"), "w", newline="") as f:
                    csv.writer(f).writerow(EVENT_COLUMNS)

    def append(self, m: EpisodeMetrics, state: RunState) -> None:
        block, ev = self.cfg.metrics_block, jax.device_get(state.events)
        for d, runs in self.runs.items():
            with open(os.path.join(d, "episodes.csv"), "a", newline="") as f:
                w = csv.writer(f)
                for r in runs:
                    for e in range(m.ret.shape[1]):
                        w.writerow([self.label, self.seeds[r], int(m.episode[r, e]), int(m.t_end[r, e])]
                                   + [_fmt(getattr(m, c)[r, e]) for c in EPISODE_COLUMNS])
                _sync(f)
            with open(os.path.join(d, "contexts.csv"), "a", newline="") as f:
                w = csv.writer(f)
                for r in runs:
                    for e in range(m.ret.shape[1]):
                        t0 = int(m.t_end[r, e]) - self.cfg.episode_length
                        for b in range(m.z_blocks.shape[2]):
                            w.writerow([self.label, self.seeds[r], t0 + (b + 1) * block,
                                        int(m.z_blocks[r, e, b]), int(m.truth_blocks[r, e, b])])
                _sync(f)
            with open(os.path.join(d, "events.csv"), "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(EVENT_COLUMNS)
                for r in runs:
                    for i in range(min(int(ev.n[r]), self.cfg.max_events)):
                        w.writerow([self.label, self.seeds[r], int(ev.step[r, i]), int(ev.source[r, i]),
                                    int(ev.target[r, i]), int(ev.was_new[r, i]), int(ev.full[r, i])])
                _sync(f)


def _fmt(x) -> str:
    x = np.asarray(x).item()
    return repr(x) if isinstance(x, float) else str(int(x))


def _sync(f) -> None:
    f.flush()
    os.fsync(f.fileno())


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=str)
    os.replace(tmp, path)
