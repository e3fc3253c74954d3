"""``halo_campaign SPEC.yaml --out OUT``: Monte Carlo campaigns of lock-step missions.

A campaign flies ``runs`` perturbed copies of the demo's mission, each exactly as ``demo
--lockstep --config OUT/configs/run_NNNN.yaml --seed SEED --keep-going`` flies and judges it (the
same closed loop, :class:`~halo_ros.tools.lockstep.Lockstep`, and the same figures,
:func:`~halo_ros.tools.demo_checks.judge`; the messages the analysis reads are kept in memory by
:class:`~halo_ros.tools.lockstep.FlightTap` instead of a bag). The spec (docs/campaigns.md)::

    runs: 200
    seed: 1
    config: my_halo.yaml          # base config, relative to the spec (default: the installed one)
    short: false                  # true: the demo's --short mission, written into each config
    set:                          # fixed values for every run
      mission.object_hover: 8.0
    sample:                       # node.parameter: distribution
      simulator.plant_mass_scale: {uniform: [0.8, 1.2]}
      simulator.wind_force: {uniform: [[-4.0, -4.0, 0.0], [4.0, 4.0, 0.0]]}
      simulator.mocap_latency: {choice: [0.005, 0.01, 0.03]}
      simulator.plant_rotor_gains: {normal: {mean: 1.0, std: 0.05, size: 8}}

Distributions: ``uniform: [low, high]``, ``log_uniform: [low, high]`` (low > 0), ``normal:
{mean, std}`` (also ``[mean, std]``), ``choice: [a, b, ...]``; bounds and parameters are
scalars or vectors, ``size: N`` makes a vector of scalar ones. Keys are ``section.parameter`` of
the sections the closed loop reads (:data:`SECTIONS`); ``robot.*`` goes into the shared block.

Sampling is a pure function of (master ``seed``, run index, key) (:func:`draw`): run *i* has the
same values and simulator seed whatever ``runs`` is, whatever the executor, and adding a key
leaves the other keys' values alone. Every run's values are drawn and checked against the
schema (kind, length, range, the sections' cross-field rules) before anything flies; a bad spec
is refused with one line naming the key.

Each finished run is written at once to ``OUT/runs/run_NNNN.json`` (atomically) and the merged
``OUT/results.parquet`` is rewritten: a Ctrl-C or a killed worker loses no finished run, and
running the same spec again flies only the runs that have no record (a record made from another
spec is refused). Executors: a local process pool (``--workers N``, default every core; 0 = in
this process) or a Dask cluster (``--scheduler tcp://HOST:8786``). Results do not depend on the
executor or the worker count (only the CPU and wall times do). The report
(:mod:`halo_ros.tools.campaign_report`) is written at the end; ``halo_campaign report RESULTS``
writes it again.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import difflib
import fcntl
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import yaml

from halo_ros.core.config import (
    GRASP_OBJECT_SECTION,
    SHARED,
    ConfigError,
    GraspObjectParams,
    RobotParams,
    config_from_dict,
    default_config_path,
    node_schema,
)
from halo_ros.core.params import ParamSpec, build, specs

PROG = "halo_campaign"
#: Sections a spec may set or sample: what the lock-step closed loop reads.
SECTIONS = ("simulator", "mission", "flight_controller", "transformation_planner",
            "form_optimizer", "hardware_bridge", GRASP_OBJECT_SECTION, "robot")
#: Keys a spec may not sample, and why.
FIXED = {"simulator.seed": "each run's simulator seed is drawn from the campaign's seed"}
#: Distribution names (and their accepted spellings).
DISTRIBUTIONS = {"uniform": "uniform", "normal": "normal", "log_uniform": "log_uniform",
                 "loguniform": "log_uniform", "log-uniform": "log_uniform", "choice": "choice"}
SPEC_KEYS = ("runs", "seed", "config", "short", "set", "sample")
#: Columns of results.parquet besides the sampled values and the figures.
RUN_COLUMNS = ("run", "seed", "passed", "reason", "result", "completed", "sim_time",
               "cpu_time", "wall_time", "config")
#: Columns that measure the machine, not the run (left out of comparisons).
TIMING_COLUMNS = ("cpu_time", "wall_time")
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
#: Most values a sampled vector may hold (``size`` or vector bounds): more than any parameter.
MAX_SIZE = 4096


class SpecError(ConfigError):
    """The campaign spec is invalid; the message names the key."""


class _SpecLoader(_YAML_LOADER):  # type: ignore[misc, valid-type]
    """The YAML loader of a spec: a key given twice in one mapping is a SpecError (YAML keeps
    the last one silently)."""


def _unique_mapping(loader: Any, node: yaml.MappingNode, deep: bool = False) -> Any:
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            again = key in seen
            seen.add(key)
        except TypeError:  # an unhashable key: construct_mapping says so
            continue
        if again:
            raise SpecError(f"{key}: given twice in one mapping (line "
                            f"{key_node.start_mark.line + 1}); give each key once")
    return loader.construct_mapping(node, deep)


_SpecLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def _yaml_error(exc: yaml.YAMLError) -> str:
    """A YAML error in one line: what is wrong and where (line, column: 1-based)."""
    mark = getattr(exc, "problem_mark", None)
    what = getattr(exc, "problem", None) or " ".join(str(exc).split())
    return what + (f" (line {mark.line + 1}, column {mark.column + 1})" if mark else "")


# ------------------------------------------------------------------------------ spec
@dataclass(frozen=True)
class Distribution:
    """One sampled key: ``kind`` (uniform, log_uniform, normal, choice) with its parameters
    (``a``, ``b``: low/high or mean/std, arrays of ``size`` or scalars; ``options`` for a
    choice) and the schema entry the values must satisfy."""

    key: str
    kind: str
    spec: ParamSpec
    a: Any = None
    b: Any = None
    size: int | None = None  # None: a scalar value
    options: tuple = ()

    def draw(self, rng: np.random.Generator) -> Any:
        """One value (Python float / int / list / the chosen option)."""
        if self.kind == "choice":
            return copy.deepcopy(self.options[int(rng.integers(len(self.options)))])
        shape = () if self.size is None else (self.size,)
        if self.kind == "normal":
            x = rng.normal(self.a, self.b, size=shape)
        elif self.kind == "log_uniform":
            x = np.exp(rng.uniform(np.log(self.a), np.log(self.b), size=shape))
        elif self.spec.kind.startswith("int"):
            x = rng.integers(np.asarray(self.a, int), np.asarray(self.b, int), size=shape,
                             endpoint=True)
        else:
            x = rng.uniform(self.a, self.b, size=shape)
        if self.spec.kind.startswith("int"):
            x = np.rint(x).astype(int)
            return int(x) if self.size is None else [int(v) for v in x]
        return float(x) if self.size is None else [float(v) for v in x]


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed, validated campaign spec (module docstring). ``base``: the base config's
    path; ``source``: the spec as read."""

    runs: int
    seed: int
    base: Path
    short: bool = False
    fixed: dict[str, Any] = field(default_factory=dict)
    sample: tuple[Distribution, ...] = ()
    source: dict[str, Any] = field(default_factory=dict)


def _schema(section: str) -> type:
    if section == "robot":
        return RobotParams
    if section == GRASP_OBJECT_SECTION:
        return GraspObjectParams
    return node_schema(section)


def param_spec(key: str) -> ParamSpec:
    """The schema entry of ``section.parameter`` (SpecError naming the key when unknown)."""
    section, _, name = key.partition(".")
    if not name:
        raise SpecError(f"{key}: a key is section.parameter (e.g. simulator.plant_mass_scale)")
    if section not in SECTIONS:
        near = difflib.get_close_matches(section, SECTIONS, 1)
        hint = f"; did you mean {near[0]}?" if near else ""
        raise SpecError(f"{key}: unknown section {section!r}{hint} (a campaign sets "
                        f"{', '.join(SECTIONS)})")
    sp = specs(_schema(section))
    if name not in sp:
        near = difflib.get_close_matches(name, sp, 1)
        hint = f"; did you mean {section}.{near[0]}?" if near else ""
        raise SpecError(f"{key}: unknown parameter{hint} (docs/parameters.md lists "
                        f"{section}'s)")
    return sp[name]


def _vector(v: Any, key: str, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{key}: {what} must be numbers, got {v!r}") from exc
    if a.ndim > 1 or not np.all(np.isfinite(a)):
        raise SpecError(f"{key}: {what} must be finite scalars or a vector, got {v!r}")
    return a


def _check_value(spec: ParamSpec, key: str, value: Any, what: str) -> Any:
    """``value`` coerced by the schema (kind, length, range), SpecError naming ``key``."""
    section = key.partition(".")[0]
    try:
        return spec.coerce(value, section)
    except ConfigError as exc:
        raise SpecError(f"{exc} ({what})") from exc


def parse_distribution(key: str, body: Any) -> Distribution:
    """A :class:`Distribution` from a spec entry; every bound checked against the schema."""
    if key in FIXED:
        raise SpecError(f"{key}: not sampled: {FIXED[key]}")
    spec = param_spec(key)
    if not isinstance(body, Mapping):
        raise SpecError(f"{key}: a distribution is a mapping, one of "
                        f"{', '.join(sorted(set(DISTRIBUTIONS.values())))}, got {body!r}")
    body = dict(body)
    size = body.pop("size", None)
    names = [k for k in body if k in DISTRIBUTIONS]
    unknown = [k for k in body if k not in DISTRIBUTIONS]
    if unknown or len(names) != 1:
        bad = unknown[0] if unknown else ", ".join(names) or "nothing"
        near = difflib.get_close_matches(str(bad), DISTRIBUTIONS, 1)
        hint = f"; did you mean {near[0]}?" if near else ""
        raise SpecError(f"{key}: unknown distribution {bad!r}{hint} (one of uniform, "
                        f"log_uniform, normal, choice, with an optional size)")
    kind = DISTRIBUTIONS[names[0]]
    args = body[names[0]]
    is_list = spec.kind.endswith("[]")
    numeric = spec.kind.rstrip("[]") in ("int", "float")
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise SpecError(f"{key}: choice needs a non-empty list of values, got {args!r}")
        if size is not None:
            raise SpecError(f"{key}: choice takes no size (give vector options)")
        options = tuple(_check_value(spec, key, v, f"choice option {v!r}") for v in args)
        options = tuple(list(o) if isinstance(o, tuple) else o for o in options)
        return Distribution(key, kind, spec, options=options)
    if not numeric:
        raise SpecError(f"{key}: is a {spec.kind} parameter: only choice applies")
    if isinstance(args, Mapping):
        names_ab = ("mean", "std") if kind == "normal" else ("low", "high")
        extra = sorted(set(args) - {*names_ab, "size"})
        if extra or not set(names_ab) <= set(args):
            raise SpecError(f"{key}: {kind} takes {' and '.join(names_ab)}"
                            f"{' (and size)' if 'size' not in names_ab else ''}, got "
                            f"{sorted(args)}")
        size = args.get("size", size)
        a, b = args[names_ab[0]], args[names_ab[1]]
    elif isinstance(args, list) and len(args) == 2:
        a, b = args
    else:
        raise SpecError(f"{key}: {kind} takes [low, high] / [mean, std] or a mapping, got "
                        f"{args!r}")
    a, b = _vector(a, key, f"{kind} bounds"), _vector(b, key, f"{kind} bounds")
    dims = {x.size for x in (a, b) if x.ndim == 1}
    if len(dims) > 1:
        raise SpecError(f"{key}: {kind} bounds have different lengths {sorted(dims)}")
    if size is not None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise SpecError(f"{key}: size must be a positive integer, got {size!r}")
        if size > MAX_SIZE:
            raise SpecError(f"{key}: size must be at most {MAX_SIZE}, got {size}")
        if dims and dims != {size}:
            raise SpecError(f"{key}: size {size} but vector bounds of length {dims.pop()}")
    elif dims:
        size = dims.pop()
    if size is not None and not is_list:
        raise SpecError(f"{key}: is a scalar {spec.kind} parameter: no size or vector bounds")
    if size is None and is_list:
        raise SpecError(f"{key}: is a {spec.kind} parameter: give size: N or vector bounds")
    shape = () if size is None else (size,)
    a, b = np.broadcast_to(a, shape).copy(), np.broadcast_to(b, shape).copy()
    if kind == "normal":
        if np.any(b < 0):
            raise SpecError(f"{key}: normal std must be >= 0, got {b.tolist()}")
        _check_value(spec, key, a.tolist(), "normal mean")
    else:
        if np.any(a > b):
            raise SpecError(f"{key}: {kind} low > high: {a.tolist()} > {b.tolist()}")
        if kind == "log_uniform" and np.any(a <= 0):
            raise SpecError(f"{key}: log_uniform needs low > 0, got {a.tolist()}")
        for bound, what in ((a, "low"), (b, "high")):
            _check_value(spec, key, bound.tolist(), f"{kind} {what} bound")
    if size is None:
        a, b = float(a), float(b)
    return Distribution(key, kind, spec, a, b, size)


def load_spec(path: str | os.PathLike) -> CampaignSpec:
    """Read and validate a campaign spec file (SpecError naming the key)."""
    p = Path(path)
    try:
        raw = yaml.load(p.read_text(encoding="utf-8"), Loader=_SpecLoader)
    except OSError as exc:
        raise SpecError(f"spec: cannot read {p}: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise SpecError(f"spec: {p} is not UTF-8 text: {exc}") from exc
    except yaml.YAMLError as exc:
        raise SpecError(f"spec: {p} is not valid YAML: {_yaml_error(exc)}") from exc
    return spec_from_dict(raw, p.parent)


def spec_from_dict(raw: Any, root: Path = Path(".")) -> CampaignSpec:
    """Validate a parsed spec; ``config`` paths are relative to ``root``."""
    if not isinstance(raw, Mapping):
        raise SpecError("spec: must be a mapping with runs, seed, sample (docs/campaigns.md)")
    unknown = [k for k in raw if k not in SPEC_KEYS]
    if unknown:
        near = difflib.get_close_matches(str(unknown[0]), SPEC_KEYS, 1)
        hint = f"; did you mean {near[0]}?" if near else ""
        raise SpecError(f"{unknown[0]}: unknown spec key{hint} (known: {', '.join(SPEC_KEYS)})")
    runs, seed = raw.get("runs"), raw.get("seed", 0)
    for name, v, lo in (("runs", runs, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise SpecError(f"{name}: must be an integer >= {lo}, got {v!r}")
    short = raw.get("short", False)
    if not isinstance(short, bool):
        raise SpecError(f"short: must be true or false, got {short!r}")
    config = raw.get("config")
    if config is not None and not isinstance(config, str):
        raise SpecError(f"config: must be the path of a halo.yaml, got {config!r}")
    base = Path(config) if config else default_config_path()
    if not base.is_absolute():
        base = (root / base).resolve()
    if not base.is_file():
        raise SpecError(f"config: {base} {'is not a file' if base.exists() else 'does not exist'}")
    fixed = {}
    fixed_raw = raw.get("set") or {}
    if not isinstance(fixed_raw, Mapping):
        raise SpecError(f"set: must be a mapping of section.parameter: value, got {fixed_raw!r}")
    for key, value in fixed_raw.items():
        if key in FIXED:
            raise SpecError(f"{key}: not set by a campaign: {FIXED[key]}")
        fixed[key] = _check_value(param_spec(key), key, value, "set")
        if isinstance(fixed[key], tuple):
            fixed[key] = list(fixed[key])
    sample = raw.get("sample") or {}
    if not isinstance(sample, Mapping) or not sample:
        raise SpecError("sample: needs at least one key: distribution")
    dists = tuple(parse_distribution(str(k), v) for k, v in sample.items())
    both = sorted(set(fixed) & {d.key for d in dists})
    if both:
        raise SpecError(f"{both[0]}: both set and sampled")
    return CampaignSpec(runs, seed, base, short, fixed, dists, dict(raw))


# -------------------------------------------------------------------------- sampling
def _stream(seed: int, run: int, name: str) -> np.random.Generator:
    """The random stream of (master seed, run, key): independent of every other key and run."""
    return np.random.default_rng(np.random.SeedSequence([seed, run, zlib.crc32(name.encode())]))


def draw(spec: CampaignSpec, run: int) -> tuple[int, dict[str, Any]]:
    """(simulator seed, {key: value}) of run ``run``: a pure function of the master seed, the
    run index and each key."""
    run_seed = int(_stream(spec.seed, run, "simulator.seed").integers(0, 2**31 - 1))
    return run_seed, {d.key: d.draw(_stream(spec.seed, run, d.key)) for d in spec.sample}


def _put(raw: dict[str, Any], key: str, value: Any) -> None:
    section, _, name = key.partition(".")
    if section == "robot":
        body = raw.setdefault(SHARED, {}).setdefault("ros__parameters", {})
        body.setdefault("robot", {})[name] = value
        return
    body = raw.setdefault(section, {})
    if body.get("ros__parameters") is None:
        body["ros__parameters"] = {}
    body["ros__parameters"][name] = value


def run_config(base: dict[str, Any], spec: CampaignSpec, values: Mapping[str, Any]
               ) -> dict[str, Any]:
    """The run's parameter file: ``base`` with the spec's fixed values, the ``--short`` mission
    when asked, then the sampled ``values``."""
    from halo_ros.tools.demo_checks import DemoParams

    raw = copy.deepcopy(base)
    for key, value in spec.fixed.items():
        _put(raw, key, value)
    if spec.short:
        demo = build(DemoParams, config_from_dict(raw).node_params("demo"), "demo")
        for name, value in demo.short_values().items():
            if f"mission.{name}" not in values and f"mission.{name}" not in spec.fixed:
                _put(raw, f"mission.{name}", value)
    for key, value in values.items():
        _put(raw, key, value)
    return raw


def validate_config(raw: dict[str, Any], keys: Iterable[str]) -> None:
    """What the closed loop would refuse of a run's config: the file's rules, each touched
    section's schema with its cross-field rules, the mission the demo flies, the world."""
    from halo_ros.sim.world import simulator_params, world_config
    from halo_ros.tools.demo_checks import settings

    config = config_from_dict(raw)
    for section in sorted({k.partition(".")[0] for k in keys} - {"robot"}):
        values = (config.nodes.get(section, {}) if section == GRASP_OBJECT_SECTION
                  else config.node_params(section))
        build(_schema(section), values, section)
    settings(config)
    world_config(simulator_params(config.node_params("simulator")), config)


@dataclass(frozen=True)
class RunTask:
    """One run to fly: its index, simulator seed, parameter file (YAML text) and the sampled
    values (for its row)."""

    run: int
    seed: int
    config_text: str
    values: dict[str, Any]

    @property
    def name(self) -> str:
        return f"run_{self.run:04d}"

    @property
    def fingerprint(self) -> str:
        """What the run flies (config and seed): a record with another one is another run."""
        return hashlib.sha256(f"{self.seed}\n{self.config_text}".encode()).hexdigest()[:16]


def plan(spec: CampaignSpec) -> list[RunTask]:
    """Every run's task, each value and config validated (SpecError naming the run and key)
    before anything flies."""
    try:
        base = yaml.load(spec.base.read_text(encoding="utf-8"), Loader=_YAML_LOADER)
        config_from_dict(base, str(spec.base))
    except (OSError, yaml.YAMLError, ConfigError) as exc:
        raise SpecError(f"config: {spec.base}: {str(exc).splitlines()[0]}") from exc
    keys = [*spec.fixed, *(d.key for d in spec.sample)]
    tasks = []
    for run in range(spec.runs):
        seed, values = draw(spec, run)
        for d in spec.sample:
            v = _check_value(d.spec, d.key, values[d.key], f"run {run}, {d.kind} draw")
            values[d.key] = list(v) if isinstance(v, tuple) else v
        raw = run_config(base, spec, values)
        try:
            validate_config(raw, keys)
        except ConfigError as exc:
            raise SpecError(f"{exc} (run {run}: {_describe(values)})") from exc
        text = yaml.dump(raw, Dumper=_YAML_DUMPER, sort_keys=False, width=100)
        tasks.append(RunTask(run, seed, text, values))
    return tasks


def _describe(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in values.items())


# ---------------------------------------------------------------------------- flying
class RunAborted(OSError):
    """A run could not be flown here (its bag or another file could not be written): no
    result and no record; the campaign stops and the same command flies it again."""


def _figure_reason(c: Any) -> str:
    op = ">=" if c.at_least else "<="
    v = f"{c.value * c.scale:.2f}" if math.isfinite(c.value) else "n/a"
    return f"{c.name}: {v} {op} {c.limit * c.scale:.2f} {c.unit}".rstrip()


def fly(task: RunTask, bag_dir: str | None = None,
        clock: Callable[[], float] = time.perf_counter,
        cpu_clock: Callable[[], float] = time.process_time) -> dict[str, Any]:
    """Fly one run and judge it as ``demo --lockstep --keep-going`` does: its record (values,
    figures, pass/fail, the failure reason, times). ``bag_dir``: also write the run's bag
    there (the figures then come from it, as the demo's do; a bag of this run already there is
    what a stopped call left, and is replaced). ``clock`` / ``cpu_clock`` only
    measure the run. RunAborted when the run cannot be flown here (its bag or a file
    cannot be written): that is no result of the run."""
    from halo_ros.tools.analysis import load_flight
    from halo_ros.tools.bags import BagError
    from halo_ros.tools.demo_checks import judge, settings
    from halo_ros.tools.lockstep import FlightTap, Lockstep

    wall0, cpu0 = clock(), cpu_clock()
    rec: dict[str, Any] = {"run": task.run, "seed": task.seed, "task": task.fingerprint,
                           "values": task.values, "figures": []}
    bag = None if bag_dir is None else Path(bag_dir) / task.name
    try:
        if bag is not None and bag.exists():  # left by this run stopped before its record
            shutil.rmtree(bag)
        config = config_from_dict(yaml.load(task.config_text, Loader=_YAML_LOADER),
                                  f"configs/{task.name}.yaml")
        s = settings(config)
        tap = FlightTap(config.robot) if bag is None else None
        res = Lockstep(config, s.mission, bag=bag, sim_values={"seed": task.seed},
                       tap=tap).run()
        data = load_flight(bag, config.robot) if bag is not None else tap.flight()
        _, _, checks = judge(data, s, res.completed)
    except Exception as exc:  # a run that cannot be flown is a failed run
        if isinstance(exc, OSError) or (bag is not None and isinstance(exc, BagError)):
            # the machine's failure (a full disk, the run's own bag), not the run's
            raise RunAborted(f"{task.name}: {' '.join(str(exc).split())}") from exc
        rec.update(passed=False, reason=f"error: {type(exc).__name__}: {exc}".splitlines()[0],
                   result="error", completed=False, sim_time=math.nan)
    else:
        failing = [_figure_reason(c) for c in checks if not c.passed]
        reason = "" if not failing else "; ".join(failing)
        if not res.completed:
            reason = f"mission {res.result}" + (f"; {reason}" if reason else "")
        rec.update(passed=res.completed and not failing, reason=reason, result=res.result,
                   completed=res.completed, sim_time=res.sim_time,
                   figures=[{"name": c.name, "value": c.value, "limit": c.limit,
                             "unit": c.unit, "scale": c.scale, "at_least": c.at_least,
                             "passed": c.passed} for c in checks])
    rec.update(cpu_time=cpu_clock() - cpu0, wall_time=clock() - wall0)
    return rec


def row(rec: Mapping[str, Any]) -> dict[str, Any]:
    """A record's results.parquet row: vectors as ``key[i]`` columns, each figure's value (SI)
    and ``<figure> passed``."""
    out = {k: rec.get(k) for k in RUN_COLUMNS}
    out["config"] = f"configs/run_{rec['run']:04d}.yaml"
    for key, v in rec["values"].items():
        if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
            out.update({f"{key}[{i}]": x for i, x in enumerate(v)})
        elif isinstance(v, list):
            out[key] = json.dumps(v)
        else:
            out[key] = v
    for f in rec["figures"]:
        out[f["name"]] = f["value"]
        out[f"{f['name']} passed"] = f["passed"]
    return out


# ------------------------------------------------------------------------- executors
def _worker_init() -> None:
    """A pool worker ignores Ctrl-C (the parent stops the campaign and ends the workers) and
    dies quietly on SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class WorkerDied(RuntimeError):
    """A worker process died; the runs it had not finished are not flown."""


class LocalExecutor:
    """A local process pool of ``workers`` processes (0: in this process)."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = (os.cpu_count() or 1) if workers is None else int(workers)
        self._pool: Any = None

    def describe(self) -> str:
        return (f"local pool, {self.workers} workers" if self.workers else "in this process")

    def run(self, tasks: list[RunTask], bag_dir: str | None) -> Iterator[dict[str, Any]]:
        """The records, in the order the runs end."""
        if not self.workers:
            for t in tasks:
                yield fly(t, bag_dir)
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else None
        self._pool = ProcessPoolExecutor(self.workers, multiprocessing.get_context(method),
                                         initializer=_worker_init)
        try:
            futures = [self._pool.submit(fly, t, bag_dir) for t in tasks]
            for f in as_completed(futures):
                try:
                    yield f.result()
                except BrokenProcessPool as exc:
                    raise WorkerDied("a worker process died") from exc
        except BaseException:
            self.stop()
            raise
        pool, self._pool = self._pool, None
        pool.shutdown(wait=True)

    def stop(self) -> None:
        """End the workers now (running runs are lost; finished ones are written)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        for p in list((getattr(pool, "_processes", None) or {}).values()):
            p.terminate()
        pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """The runs as tasks of a Dask distributed cluster (``distributed.Client(address)``); a
    worker lost mid-run has its run flown again elsewhere by the scheduler."""

    def __init__(self, address: str, client: Any = None) -> None:
        self.address = address
        self._client = client
        self._futures: list = []

    def describe(self) -> str:
        n = len(self.client().scheduler_info().get("workers", {}))
        return f"Dask cluster {self.address}, {n} workers"

    def client(self) -> Any:
        if self._client is None:
            from distributed import Client

            self._client = Client(self.address)
        return self._client

    def run(self, tasks: list[RunTask], bag_dir: str | None) -> Iterator[dict[str, Any]]:
        from distributed import as_completed

        c = self.client()
        self._futures = [c.submit(fly, t, bag_dir, key=f"halo-{t.fingerprint}-{t.name}",
                                  pure=False) for t in tasks]
        try:
            for f in as_completed(self._futures):
                yield f.result()
        finally:
            self.stop()

    def stop(self) -> None:
        futures, self._futures = self._futures, []
        if futures and self._client is not None:
            self._client.cancel(futures)

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None


# --------------------------------------------------------------------------- results
#: The file in OUT a running campaign holds locked: one campaign per folder.
LOCK_FILE = ".halo_campaign.lock"


@contextlib.contextmanager
def _holding(out: Path) -> Iterator[None]:
    """Hold ``out`` for this campaign; SpecError when another process holds it. A POSIX
    record lock (``lockf``): the pool's forked workers do not inherit it, so a killed
    campaign's folder is free at once."""
    with open(out / LOCK_FILE, "a") as f:
        try:
            fcntl.lockf(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SpecError(f"{out}: in use by another halo_campaign (it holds "
                            f"{LOCK_FILE}); wait for it or use another --out") from None
        yield


def record_path(out: Path, run: int) -> Path:
    return out / "runs" / f"run_{run:04d}.json"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


#: Keys every run record has (:func:`fly`).
RECORD_KEYS = ("run", "seed", "task", "values", "figures", "passed", "reason")


def load_records(out: Path) -> dict[int, dict[str, Any]]:
    """The finished runs' records in ``out/runs`` (by run index). A file that does not read
    as the record of the run its name gives is left out: that run is flown again."""
    recs = {}
    for p in sorted((out / "runs").glob("run_*.json")):
        try:
            rec = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # not a finished record: the run is flown again
        if (not isinstance(rec, dict) or any(k not in rec for k in RECORD_KEYS)
                or type(rec["run"]) is not int or p.name != record_path(out, rec["run"]).name):
            continue
        recs[int(rec["run"])] = rec
    return recs


def figure_meta(recs: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The figures' names, limits and units (from the first record that has them)."""
    for rec in recs:
        if rec.get("figures"):
            return [{k: f[k] for k in ("name", "limit", "unit", "scale", "at_least")}
                    for f in rec["figures"]]
    return []


def write_results(out: Path, recs: Mapping[int, Mapping[str, Any]], spec: CampaignSpec
                  ) -> Path:
    """``out/results.parquet`` from the records (one row per finished run, by run index), the
    figures' limits and the spec in its metadata (key ``halo_campaign``); atomically."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    ordered = [recs[k] for k in sorted(recs)]
    df = pd.DataFrame([row(r) for r in ordered])
    table = pa.Table.from_pandas(df, preserve_index=False)
    sampled = [c for c in df.columns if c.split("[")[0] in {d.key for d in spec.sample}]
    meta = {"spec": spec.source, "seed": spec.seed, "base_config": str(spec.base),
            "runs": spec.runs, "sampled": sampled, "figures": figure_meta(ordered)}
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           b"halo_campaign": json.dumps(meta).encode()})
    path = out / "results.parquet"
    tmp = out / f".results.{os.getpid()}.parquet"
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


class Progress:
    """A progress line on ``stream``: runs done, pass rate so far, ETA (redrawn in place on a
    terminal, one line per run otherwise)."""

    def __init__(self, total: int, done: int, passed: int, stream: TextIO = sys.stderr,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.done, self.passed = total, done, passed
        self.stream, self.clock = stream, clock
        self.t0, self.flown = clock(), 0
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def line(self) -> str:
        width = 24
        fill = round(width * self.done / max(self.total, 1))
        rate = f"{100.0 * self.passed / self.done:.1f} %" if self.done else "-"
        eta = "-"
        if self.flown:
            left = (self.clock() - self.t0) / self.flown * (self.total - self.done)
            eta = f"{int(left // 60)}m{int(left % 60):02d}s"
        return (f"[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} runs, "
                f"pass {self.passed}/{self.done} ({rate}), ETA {eta}")

    def update(self, passed: bool) -> None:
        self.done += 1
        self.flown += 1
        self.passed += int(bool(passed))
        self.show()

    def show(self) -> None:
        if self.tty:
            self.stream.write("\r" + self.line())
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class Outcome:
    """How a campaign call went: runs finished before / now, and whether it was cut short."""

    total: int
    skipped: int
    flown: int
    passed: int
    interrupted: bool = False
    error: str = ""


def run_campaign(spec: CampaignSpec, out: Path, executor: Any, bags: bool = False,
                 progress: TextIO | None = sys.stderr) -> Outcome:
    """Fly the runs of ``spec`` that ``out`` has no record of on ``executor``, writing each
    record as it ends and results.parquet after each (module docstring)."""
    tasks = plan(spec)
    out.mkdir(parents=True, exist_ok=True)
    with _holding(out):
        return _run_campaign(spec, tasks, out, executor, bags, progress)


def _remove_leftovers(out: Path) -> None:
    """The temporary files of a call killed while it wrote (``_write_atomic``,
    ``write_results``); only the campaign that holds ``out`` calls this."""
    for pattern in (".results.*.parquet", ".*.tmp", "runs/.*.tmp", "configs/.*.tmp"):
        for p in out.glob(pattern):
            p.unlink(missing_ok=True)


def _run_campaign(spec: CampaignSpec, tasks: list[RunTask], out: Path, executor: Any,
                  bags: bool, progress: TextIO | None) -> Outcome:
    _remove_leftovers(out)
    (out / "runs").mkdir(exist_ok=True)
    (out / "configs").mkdir(exist_ok=True)
    recs = load_records(out)
    by_run = {t.run: t for t in tasks}
    for run, rec in sorted(recs.items()):
        t = by_run.get(run)
        if t is not None and rec.get("task") != t.fingerprint:
            raise SpecError(f"{record_path(out, run)}: flown from another spec or config "
                            f"(its config or seed differ); use another --out")
    for t in tasks:
        p = out / "configs" / f"{t.name}.yaml"
        if not p.is_file() or p.read_text(encoding="utf-8") != t.config_text:
            _write_atomic(p, t.config_text)
    _write_atomic(out / "spec.yaml", yaml.safe_dump(spec.source, sort_keys=False))
    done = {r: recs[r] for r in by_run if r in recs}
    todo = [t for t in tasks if t.run not in done]
    bar = None
    if progress is not None:
        bar = Progress(len(tasks), len(done), sum(bool(r["passed"]) for r in done.values()),
                       progress)
    outcome = Outcome(len(tasks), len(done), 0, sum(bool(r["passed"]) for r in done.values()))
    bag_dir = str(out / "bags") if bags else None
    if bag_dir:
        Path(bag_dir).mkdir(exist_ok=True)
    try:
        for rec in executor.run(todo, bag_dir):
            _write_atomic(record_path(out, rec["run"]), json.dumps(rec, indent=1))
            done[rec["run"]] = rec
            write_results(out, done, spec)
            outcome.flown += 1
            outcome.passed += int(bool(rec["passed"]))
            if bar is not None:
                bar.update(rec["passed"])
    except KeyboardInterrupt:
        executor.stop()
        outcome.interrupted = True
    except OSError:  # a record or the table cannot be written: stop the runs still flying
        executor.stop()
        raise
    except WorkerDied as exc:
        outcome.error = str(exc)
    finally:
        if bar is not None:
            bar.close()
    if done:
        write_results(out, done, spec)
    return outcome


# ------------------------------------------------------------------------------- CLI
HELP = """\
Input: a campaign spec (YAML: runs, seed, optional base config, set, sample; docs/campaigns.md).
Output: in OUT: runs/run_NNNN.json (one per finished run), results.parquet (one row per run),
configs/run_NNNN.yaml (each run's parameter file), campaign_report.md and sensitivity_*.png;
a progress line on stderr. 'halo_campaign report RESULTS' writes the report again.

Exit codes:
  0  every run of the spec finished (whatever passed)
  1  OUT cannot be written or the Dask scheduler not reached (the reason on stderr): the
     runs written before are kept
  2  bad spec or command line (nothing flown)
  3  a worker died: the finished runs are kept, the same command flies the rest
  130  interrupted (Ctrl-C, SIGTERM): the finished runs are kept, the same command resumes
"""


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, epilog=HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 description="Monte Carlo campaign of lock-step missions "
                                 "(docs/campaigns.md).")
    ap.add_argument("spec", help="campaign spec (YAML)")
    ap.add_argument("--out", required=True, help="output folder (re-used: resumes)")
    ap.add_argument("--workers", type=int, default=None,
                    help="local pool processes (default: every core; 0 = in this process)")
    ap.add_argument("--scheduler", default=None,
                    help="Dask scheduler address (tcp://HOST:8786) instead of the local pool")
    ap.add_argument("--bags", action="store_true", help="also write every run's bag "
                    "(OUT/bags/run_NNNN)")
    ap.add_argument("--no-report", action="store_true", help="no campaign_report.md / PNGs")
    ap.add_argument("--runs", type=int, default=None,
                    help="fly only the first N runs of the spec (the same runs: sampling does "
                    "not depend on the number of runs)")
    ap.add_argument("--check", action="store_true",
                    help="validate the spec and draw every run's values; fly nothing")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point: exit 0 when every run flew (whatever passed), 1 when OUT cannot be
    written or the scheduler not reached, 2 for a bad spec, 3 when a worker died (run again
    to finish), 130 on Ctrl-C (run again to resume)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--ros-args" in argv:  # `ros2 run` may append ROS arguments: not ours
        argv = argv[:argv.index("--ros-args")]
    if argv and argv[0] == "report":
        from halo_ros.tools.campaign_report import main as report_main

        return report_main(argv[1:])
    args = _parser().parse_args(argv)
    try:
        spec = load_spec(args.spec)
        if args.runs is not None:
            if args.runs < 1:
                raise SpecError(f"--runs: must be >= 1, got {args.runs}")
            spec = dataclasses.replace(spec, runs=min(args.runs, spec.runs),
                                       source={**spec.source, "runs": min(args.runs, spec.runs)})
        if args.check:
            tasks = plan(spec)
            print(f"{PROG}: {args.spec}: {len(tasks)} runs, every value valid")
            return 0
    except ConfigError as exc:
        print(f"{PROG}: spec error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if args.workers is not None and args.workers < 0:
        print(f"{PROG}: --workers must be >= 0", file=sys.stderr)
        return 2
    executor: Any = (DaskExecutor(args.scheduler) if args.scheduler
                     else LocalExecutor(args.workers))
    try:
        where = executor.describe()
    except (OSError, ValueError, TimeoutError) as exc:  # distributed's connection errors
        print(f"{PROG}: error: cannot reach the Dask scheduler {args.scheduler}: "
              f"{' '.join(str(exc).split()) or type(exc).__name__}", file=sys.stderr)
        return 1
    old = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        print(f"{PROG}: {spec.runs} runs -> {out} ({where})", file=sys.stderr)
        outcome = run_campaign(spec, out, executor, bags=args.bags)
    except ConfigError as exc:
        print(f"{PROG}: spec error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # OUT cannot be made or written (read-only, not a folder, full)
        what = (f"cannot write {exc.filename}: {exc.strerror or exc}" if exc.filename
                else " ".join(str(exc).split()) or type(exc).__name__)
        print(f"{PROG}: error: {what}; the runs written before are kept", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, old)
        if isinstance(executor, DaskExecutor):
            executor.close()
    finished = outcome.skipped + outcome.flown
    print(f"{PROG}: {finished}/{outcome.total} runs finished ({outcome.skipped} from before, "
          f"{outcome.flown} flown now), {outcome.passed} passed; results "
          f"{out / 'results.parquet'}", file=sys.stderr)
    if finished and not args.no_report:
        from halo_ros.tools.campaign_report import write_report

        report = write_report(out / "results.parquet", out)
        print(f"{PROG}: report {report}", file=sys.stderr)
    if outcome.interrupted:
        print(f"{PROG}: interrupted; run the same command again to fly the rest",
              file=sys.stderr)
        return 130
    if outcome.error:
        print(f"{PROG}: {outcome.error}; run the same command again to fly the rest",
              file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
