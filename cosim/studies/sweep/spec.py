"""The sweep spec: reading and validating it, the grid points, the run plan and run ids."""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cosim.sim.scenario import (
    SEED_MAX,
    Scenario,
    ScenarioError,
    apply_overrides,
    from_dict,
    load_scenario,
    read_toml,
    with_seed,
)
from cosim.sim.schema import ConfigError, build, check_range, join_key, parse, require

SPEC_KEYS = ("base", "seeds", "grid", "timeout_s", "save_runs", "seed_from_scenario")
DENSITY_KEY = "oncoming.flow_veh_per_hour"  # the preferred x axis of the plots
SEEDS_MAX = 100_000
POINTS_MAX = 10_000  # grid points x base scenarios (each validated up front)
RUNS_MAX = 1_000_000  # runs in one sweep (four days at the density sweep's pace, 2 cores)

RunFunction = Callable[..., Any]  # run_scenario(scenario, seed=..., out_dir=...) -> RunSummary


class SweepError(ScenarioError):
    """A sweep spec or invocation is invalid. One line, naming the key or file."""



@dataclass(frozen=True)
class GridPoint:
    label: str  # the scenario's label (its name, or the base path if names clash)
    params: tuple[tuple[str, Any], ...]  # (grid key, value) in spec order
    scenario: Scenario  # the base scenario with this point's overrides applied

    @property
    def overrides(self) -> tuple[str, ...]:
        return tuple(f"{k}={toml_literal(v)}" for k, v in self.params)


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    bases: tuple[Path, ...]
    seeds: int
    grid: tuple[tuple[str, tuple[Any, ...]], ...]  # (key, values) in spec order
    timeout_s: float | None
    save_runs: bool
    points: tuple[GridPoint, ...]  # scenario-major, then the grid's product in spec order
    # True: a base's seeds are its own [scenario] seed + 0..seeds-1 instead of 0..seeds-1, so
    # the scenarios of a batch (e.g. a randomized campaign) see different traffic
    seed_from_scenario: bool = False

    @property
    def grid_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.grid)

    @property
    def is_batch(self) -> bool:
        return len(self.bases) > 1

    @property
    def n_runs(self) -> int:
        return len(self.points) * self.seeds


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run (pickled to the worker and the run process).

    The scenario travels as its plain TOML-shaped dict and is rebuilt (and validated) where it
    runs: a pickled ``Scenario`` would carry this process's class layout, and a run process
    or Dask worker with a newer ``cosim.sim.scenario`` (a field added since) would then fail.
    """

    index: int  # position in the deterministic plan order
    run_id: str
    label: str
    params: tuple[tuple[str, Any], ...]
    seed: int
    scenario_data: Mapping[str, Any]  # Scenario.to_dict() of the resolved scenario, seeded
    source: str | None = None  # the base scenario file (error messages, relative paths)
    timeout_s: float | None = None
    out_dir: str | None = None  # per-run output directory (save_runs), else nothing written
    run_fn: RunFunction | None = None  # None: cosim.sim.runner.run_scenario (tests inject others)

    def build_scenario(self) -> Scenario:
        source = Path(self.source) if self.source else None
        return from_dict(self.scenario_data, base_dir=source.parent if source else None,
                         source=source)



def toml_safe(value: Any) -> Any:
    """``value`` ready for a TOML writer: TOML has no null, so None entries are dropped
    (they are the scenario's defaults anyway)."""
    if isinstance(value, dict):
        return {k: toml_safe(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [toml_safe(v) for v in value]
    return value


def toml_literal(value: Any) -> str:
    """``value`` as a TOML literal, for ``apply_overrides`` ("key=<literal>")."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 'inf' / 'nan' / '1e+20' are valid TOML floats
    if isinstance(value, str):
        # JSON escapes are valid TOML basic-string escapes; ensure_ascii=False avoids the
        # surrogate pairs TOML rejects.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_literal(v)}"
                               for k, v in value.items()) + "}"
    raise SweepError(f"cannot use {value!r} ({type(value).__name__}) as an override value")


def _spec_bases(value: Any, key: str, base: Path) -> tuple[str, ...]:
    items = value if isinstance(value, list) else [value]
    if not items or not all(isinstance(b, str) and b for b in items):
        raise ConfigError(f"expected a file path string or a non-empty list of them, got "
                          f"{value!r}", key=key)
    return tuple(items)


def _spec_grid(value: Any, key: str, base: Path) -> dict[str, tuple[Any, ...]]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"expected a table of key = [values], got {value!r}", key=key)
    grid: dict[str, tuple[Any, ...]] = {}
    for name, values in value.items():
        where = join_key(key, json.dumps(name))
        if isinstance(values, Mapping):
            # An unquoted dotted key (oncoming.flow = [...]) parses as a nested table.
            raise ConfigError(f"expected a list of values; quote dotted keys: "
                              f"\"{name}.<key>\" = [...]", key=where)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"expected a non-empty list of values, got {values!r}", key=where)
        if name in ("scenario.seed", "seed"):
            raise ConfigError("seeds are set by the top-level 'seeds' key", key=where)
        literals = [toml_literal(v) for v in values]
        dupes = sorted({lit for lit in literals if literals.count(lit) > 1})
        if dupes:
            raise ConfigError(f"duplicate value {dupes[0]}", key=where)
        grid[name] = tuple(values)
    return grid


@dataclass(frozen=True)
class SweepSpecFile:
    """A sweep spec's TOML as written (built by ``cosim.sim.schema``); ``load_sweep_spec``
    resolves it into a ``SweepSpec``."""

    base: tuple[str, ...] = field(metadata=parse(_spec_bases))  # paths as written
    seeds: int
    grid: Mapping[str, tuple[Any, ...]] = field(default_factory=dict,
                                                metadata=parse(_spec_grid))
    timeout_s: float | None = None  # [s]
    save_runs: bool = False
    seed_from_scenario: bool = False

    def __post_init__(self) -> None:
        require(self.seeds >= 1, "seeds", f"must be >= 1, got {self.seeds}")
        # every grid point runs this many times: more is a typo, not a sweep
        check_range(self.seeds, "seeds", 1, SEEDS_MAX)
        require(self.timeout_s is None or self.timeout_s > 0, "timeout_s",
                f"expected a number of seconds > 0, got {self.timeout_s!r}")


def load_sweep_spec(path: str | Path) -> SweepSpec:
    """Read and fully validate a sweep spec: every grid point's overrides are applied to every
    base scenario here, so a bad key or value fails before anything runs or is written."""
    path = Path(path)
    raw = read_toml(path, "sweep spec", SweepError)
    spec_dir = path.resolve().parent
    try:
        written = build(SweepSpecFile, raw, base=spec_dir, list_keys=True)
    except ConfigError as exc:
        raise exc.located(path, SweepError) from None
    base_list = list(written.base)
    bases = []
    for as_written in base_list:
        p = Path(as_written).expanduser()
        bases.append(p if p.is_absolute() else (spec_dir / p).resolve())
    if len(set(bases)) != len(bases):
        raise SweepError("lists the same scenario file twice", file=path, key="base")
    seeds, timeout_s = written.seeds, written.timeout_s
    save_runs, seed_from_scenario = written.save_runs, written.seed_from_scenario
    grid: list[tuple[str, tuple[Any, ...]]] = list(written.grid.items())

    scenarios = []
    for b in bases:
        try:
            scenarios.append(load_scenario(b))
        except ScenarioError as exc:
            raise SweepError(str(exc), file=path, key="base") from None
    if seed_from_scenario:  # seeds run up from each base's own seed: SUMO's range caps them
        for written_base, sc in zip(base_list, scenarios):
            last = sc.scenario.seed + seeds - 1
            if last > SEED_MAX:
                raise SweepError(f"seed_from_scenario: {written_base} starts at seed "
                                 f"{sc.scenario.seed}, "
                                 f"its last seed {last} exceeds {SEED_MAX}", file=path,
                                 key="seeds")
    names = [s.scenario.name for s in scenarios]
    if len(set(names)) == len(names):
        labels = names
    else:  # clashing names: the path as written in the spec tells them apart
        labels = [str(b) for b in base_list]

    n_points = len(scenarios) * math.prod(len(vals) for _, vals in grid)
    if n_points > POINTS_MAX or n_points * seeds > RUNS_MAX:
        # refused before each point is built (10 million runs took minutes to plan)
        raise SweepError(f"plans {n_points} grid point(s) x {seeds} seed(s) = "
                         f"{n_points * seeds} runs; at most {POINTS_MAX} points and "
                         f"{RUNS_MAX} runs", file=path, key="grid")
    points: list[GridPoint] = []
    for label, sc in zip(labels, scenarios):
        combos = itertools.product(*(vals for _, vals in grid)) if grid else [()]
        for combo in combos:
            params = tuple((k, v) for (k, _), v in zip(grid, combo))
            overrides = [f"{k}={toml_literal(v)}" for k, v in params]
            try:
                resolved = apply_overrides(sc, overrides)
                # Keys addressing one field (an alias, a sub-table path) would let the last
                # one win silently, and runs.csv would show a value that was not used.
                if len(overrides) > 1 and config_hash(resolved) != config_hash(
                        apply_overrides(sc, overrides[::-1])):
                    raise SweepError(f"grid keys {', '.join(k for k, _ in grid)}: two of them "
                                     f"set the same scenario field")
            except ScenarioError as exc:
                point = ", ".join(overrides)
                raise SweepError(f"grid point {point} on {label}: {exc}", file=path) from None
            points.append(GridPoint(label, params, resolved))
    spec = SweepSpec(path=path.resolve(), bases=tuple(bases), seeds=seeds, grid=tuple(grid),
                     timeout_s=timeout_s, save_runs=save_runs, points=tuple(points),
                     seed_from_scenario=seed_from_scenario)
    _check_distinct(spec)
    return spec


def _check_distinct(spec: SweepSpec) -> None:
    """Two grid points resolving to one configuration (e.g. a key and its alias) would share
    run ids; say so instead of silently merging them."""
    seen: dict[str, GridPoint] = {}
    for p in spec.points:
        digest = config_hash(p.scenario)
        if digest in seen:
            a, b = seen[digest], p
            raise SweepError(
                f"{spec.path}: grid: points {', '.join(a.overrides) or '(none)'} on {a.label} "
                f"and {', '.join(b.overrides) or '(none)'} on {b.label} resolve to the same "
                f"scenario")
        seen[digest] = p


@functools.lru_cache(maxsize=64)
def _file_digest(path: str) -> str:
    try:
        return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return path


def config_hash(scenario: Scenario | Mapping[str, Any]) -> str:
    """Hash of a resolved scenario (its seed included), stable across machines and checkouts:
    the TOML-shaped dict serialised with sorted keys, data files named by content."""
    d = json.loads(json.dumps(scenario if isinstance(scenario, Mapping) else scenario.to_dict()))
    for key in ("net_file", "vtypes_file"):
        if isinstance(d["scenario"].get(key), str):
            d["scenario"][key] = _file_digest(d["scenario"][key])
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def plan_runs(
    spec: SweepSpec, out_dir: Path | None = None, run_fn: RunFunction | None = None
) -> tuple[RunTask, ...]:
    """All runs of the spec in the deterministic order: scenario, grid point, seed."""
    tasks: list[RunTask] = []
    for point in spec.points:
        first = point.scenario.scenario.seed if spec.seed_from_scenario else 0
        for seed in range(first, first + spec.seeds):
            data = with_seed(point.scenario, seed).to_dict()
            run_id = config_hash(data)[:16]
            run_out = str(out_dir / "runs" / run_id) if (spec.save_runs and out_dir) else None
            source = point.scenario.source
            tasks.append(RunTask(index=len(tasks), run_id=run_id, label=point.label,
                                 params=point.params, seed=seed, scenario_data=data,
                                 source=str(source) if source else None,
                                 timeout_s=spec.timeout_s, out_dir=run_out, run_fn=run_fn))
    return tuple(tasks)
