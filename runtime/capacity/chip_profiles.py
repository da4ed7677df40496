"""Chip profiles: TOML data files (package ``eventad.profiles``) loaded into frozen dataclasses.

A profile describes one chip or module: compute peaks per engine, precision and sparsity, memory
bandwidth and size, power modes with their own figures, and the planning factors a budget needs
(sustained efficiencies, the asynchronous runtime's update overhead; generic or scoped to one
execution precision), each labelled as an assumption. docs/profiles.md documents the schema.
Validation is strict: a missing key, an unknown key, a wrong type or a wrong unit is an InputError
naming the file and the key (``compute[2].unit``). Missing figures are absent, never zero.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from eventad.runtime.core.errors import InputError

SCHEMA_VERSION = 1
KINDS = ("paper-table", "module", "host")
STATUSES = ("released", "announced", "cancelled")
ENGINES = ("total", "gpu", "dla", "cpu")
PRECISIONS = ("fp32", "fp16", "fp8", "fp4", "int8", "unspecified")
SPARSITIES = ("dense", "sparse", "unspecified")
BASES = ("vendor-peak", "derived", "measured")
ASSUMPTION_NAMES = (
    "gather_efficiency",
    "dense_efficiency",
    "bandwidth_efficiency",
    "async_gather_efficiency",
    "update_overhead_us",
    "cpu_gather_efficiency",
    "cpu_parallel_fraction",
)
#: unit of each planning factor: fractions are 0 < v <= 1; "us" is any duration > 0
ASSUMPTION_UNITS = {
    "gather_efficiency": "fraction",
    "dense_efficiency": "fraction",
    "bandwidth_efficiency": "fraction",
    "async_gather_efficiency": "fraction",
    "update_overhead_us": "us",
    "cpu_gather_efficiency": "fraction",  # graph stage on the CPU engine (docs/budget.md)
    "cpu_parallel_fraction": "fraction",  # Amdahl's p of the graph stage over the CPU cores
}
#: allowed unit per precision: integer formats count ops (TOPS), float formats FLOPs (TFLOPS)
COMPUTE_UNITS = {
    "int8": ("TOPS",),
    "fp32": ("TFLOPS",),
    "fp16": ("TFLOPS",),
    "fp8": ("TFLOPS",),
    "fp4": ("TFLOPS",),
    "unspecified": ("TOPS", "TFLOPS"),
}
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9-]*$")


@dataclass(frozen=True)
class Figure:
    """One published or derived number with its unit and provenance."""

    value: float
    unit: str
    basis: str  # vendor-peak | derived | measured
    source: str
    derivation: str | None = None  # how a derived figure was computed (required when derived)
    note: str | None = None
    assumption: bool = False  # the figure rests on an interpretation we made


@dataclass(frozen=True)
class ComputeFigure:
    """Peak throughput of one engine at one precision; ``value`` in 1e12 ops/s (TOPS or TFLOPS)."""

    engine: str
    precision: str
    sparsity: str
    figure: Figure
    cores: int | None = None  # engine "cpu": the cores the figure sums over (Amdahl scaling)

    @property
    def value(self) -> float:
        return self.figure.value

    def label(self) -> str:
        return f"{self.engine} {self.precision} {self.sparsity} {self.value:g} {self.figure.unit}"


@dataclass(frozen=True)
class Memory:
    """DRAM figures: bandwidth in GB/s (1e9 bytes/s), size in GB."""

    bandwidth: Figure | None = None
    size: Figure | None = None


@dataclass(frozen=True)
class PowerMode:
    """A named power mode; ``compute``/``memory`` hold only figures published for that mode."""

    name: str
    source: str
    watts: float | None = None
    note: str | None = None
    compute: tuple[ComputeFigure, ...] = ()
    memory: Memory = Memory()


@dataclass(frozen=True)
class Assumption:
    """A planning factor: a fraction of a peak that is sustained (unit "fraction"), or a fixed
    cost (``update_overhead_us``, unit "us"); measured only on a host.

    ``precision`` None: the generic entry ``[assumptions.<name>]``; else the entry scoped to that
    execution precision, ``[assumptions.<precision>.<name>]``.
    """

    name: str
    value: float
    unit: str
    note: str
    assumption: bool
    source: str | None = None
    precision: str | None = None

    @property
    def key(self) -> str:
        """The dotted key under ``assumptions``: ``name`` or ``precision.name``."""
        return self.name if self.precision is None else f"{self.precision}.{self.name}"


@dataclass(frozen=True)
class Profile:
    name: str
    display_name: str
    kind: str
    status: str
    source: str
    path: str
    compute: tuple[ComputeFigure, ...]
    vendor: str | None = None
    notes: tuple[str, ...] = ()
    hardware: tuple[tuple[str, str], ...] = ()
    memory: Memory = Memory()
    power_range_w: tuple[float, float] | None = None
    power_modes: tuple[PowerMode, ...] = ()
    assumptions: tuple[Assumption, ...] = ()

    @property
    def headline(self) -> ComputeFigure:
        """The first compute entry: the figure the vendor (or the paper) quotes."""
        return self.compute[0]

    def mode(self, name: str) -> PowerMode:
        for m in self.power_modes:
            if m.name == name:
                return m
        known = ", ".join(m.name for m in self.power_modes) or "none"
        raise InputError(self.path, f"no power mode '{name}' (modes: {known})", field="power_modes")

    def assumption(self, name: str, precision: str | None = None) -> Assumption | None:
        """The planning factor ``name`` for execution at ``precision``: the entry scoped to that
        precision when the profile has one, else the generic entry, else None.

        ``name`` must be one of ASSUMPTION_NAMES and ``precision`` one of PRECISIONS (or None):
        a typo raises ValueError rather than silently falling back to a default.
        """
        if name not in ASSUMPTION_NAMES:
            raise ValueError(
                f"unknown planning factor {name!r}; expected one of {', '.join(ASSUMPTION_NAMES)}"
            )
        if precision is not None and precision not in PRECISIONS:
            raise ValueError(
                f"unknown precision {precision!r}; expected one of {', '.join(PRECISIONS)}"
            )
        generic = None
        for a in self.assumptions:
            if a.name != name:
                continue
            if precision is not None and a.precision == precision:
                return a
            if a.precision is None:
                generic = a
        return generic

    def find_compute(
        self, engine: str, precision: str, sparsity: str, mode: str | None = None
    ) -> ComputeFigure | None:
        """The figure for (engine, precision, sparsity) at ``mode`` (None: the module figures)."""
        figures = self.compute if mode is None else self.mode(mode).compute
        for c in figures:
            if (c.engine, c.precision, c.sparsity) == (engine, precision, sparsity):
                return c
        return None

    def summary(self) -> dict[str, Any]:
        """Short JSON-able description (for ``eventad profile --list``)."""
        h = self.headline
        bw = self.memory.bandwidth
        return {
            "name": self.name,
            "display_name": self.display_name,
            "kind": self.kind,
            "status": self.status,
            "headline": {
                "engine": h.engine,
                "precision": h.precision,
                "sparsity": h.sparsity,
                "value": h.value,
                "unit": h.figure.unit,
            },
            "bandwidth_gbps": None if bw is None else bw.value,
            "power_modes": [m.name for m in self.power_modes],
        }


# --------------------------------------------------------------------------- validation


class _Check:
    """Type/key checks that raise InputError naming ``source`` and the dotted key."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, expected: str, got: object, message: str = "") -> InputError:
        return InputError(self.source, message, field=key, expected=expected, got=got)

    def table(
        self, value: Any, key: str, required: tuple[str, ...], optional: tuple[str, ...]
    ) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(key or "<top level>", "a table", type(value).__name__)
        known = (*required, *optional)
        for k in value:
            if k not in known:
                raise InputError(
                    self.source, f"unknown key (known: {', '.join(known)})", field=_join(key, k)
                )
        for k in required:
            if k not in value:
                raise InputError(self.source, "missing key", field=_join(key, k))
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(key, "a non-empty string", repr(value))
        return value

    def choice(self, value: Any, key: str, choices: tuple[str, ...]) -> str:
        if value not in choices:
            raise self.fail(key, " | ".join(repr(c) for c in choices), repr(value))
        return value

    def number(self, value: Any, key: str, *, upper: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
            raise self.fail(key, "a number > 0", repr(value))
        if upper is not None and value > upper:
            raise self.fail(key, f"a number <= {upper:g}", repr(value))
        return float(value)

    def boolean(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(key, "true or false", repr(value))
        return value

    def array(self, value: Any, key: str) -> list[Any]:
        if not isinstance(value, list):
            raise self.fail(key, "an array", type(value).__name__)
        return value


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _opt(d: dict[str, Any], k: str, fn: Callable[[Any, str], Any], key: str) -> Any:
    return fn(d[k], _join(key, k)) if k in d else None


_COMPUTE_REQUIRED = ("engine", "precision", "sparsity", "value", "unit", "basis", "source")
_FIGURE_KEYS = ("basis", "source", "derivation", "note", "assumption")


def _figure(ck: _Check, d: dict[str, Any], key: str, units: tuple[str, ...], kind: str) -> Figure:
    value = ck.number(d["value"], _join(key, "value"))
    unit = d["unit"]
    if unit not in units:
        raise ck.fail(
            _join(key, "unit"), " | ".join(repr(u) for u in units), repr(unit), "wrong unit"
        )
    basis = ck.choice(d["basis"], _join(key, "basis"), BASES)
    if kind == "host" and basis == "vendor-peak":
        raise ck.fail(
            _join(key, "basis"), "'measured' or 'derived' in a host profile", "'vendor-peak'"
        )
    derivation = _opt(d, "derivation", ck.string, key)
    if basis == "derived" and derivation is None:
        raise InputError(
            ck.source,
            "a derived figure must say how it was derived",
            field=_join(key, "derivation"),
        )
    return Figure(
        value=value,
        unit=unit,
        basis=basis,
        source=ck.string(d["source"], _join(key, "source")),
        derivation=derivation,
        note=_opt(d, "note", ck.string, key),
        assumption=bool(_opt(d, "assumption", ck.boolean, key)),
    )


def _compute(ck: _Check, value: Any, key: str, kind: str) -> tuple[ComputeFigure, ...]:
    out: list[ComputeFigure] = []
    seen: set[tuple[str, str, str]] = set()
    for i, item in enumerate(ck.array(value, key)):
        k = f"{key}[{i}]"
        d = ck.table(item, k, _COMPUTE_REQUIRED, ("derivation", "note", "assumption", "cores"))
        engine = ck.choice(d["engine"], f"{k}.engine", ENGINES)
        precision = ck.choice(d["precision"], f"{k}.precision", PRECISIONS)
        sparsity = ck.choice(d["sparsity"], f"{k}.sparsity", SPARSITIES)
        ident = (engine, precision, sparsity)
        if ident in seen:
            raise ck.fail(
                k,
                "one entry per (engine, precision, sparsity)",
                " ".join(ident),
                "duplicate figure",
            )
        seen.add(ident)
        fig = _figure(ck, d, k, COMPUTE_UNITS[precision], kind)
        out.append(ComputeFigure(engine, precision, sparsity, fig, _cores(ck, d, k, engine)))
    return tuple(out)


def _cores(ck: _Check, d: dict, key: str, engine: str) -> int | None:
    """``cores`` of a [[compute]] entry: required for engine "cpu" (the budget scales the graph
    stage over them by Amdahl's law, docs/budget.md "Engines"), not allowed elsewhere."""
    if engine != "cpu":
        if "cores" in d:
            raise ck.fail(f"{key}.cores", "no cores (only engine 'cpu' has them)", d["cores"])
        return None
    if "cores" not in d:
        raise ck.fail(f"{key}.cores", "the number of CPU cores the figure sums over", "missing")
    n = d["cores"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ck.fail(f"{key}.cores", "an integer >= 1", repr(n))
    return int(n)


def _memory(ck: _Check, value: Any, key: str, kind: str) -> Memory:
    d = ck.table(value, key, (), ("bandwidth", "size"))
    parts: dict[str, Figure] = {}
    for name, unit in (("bandwidth", "GB/s"), ("size", "GB")):
        if name in d:
            k = f"{key}.{name}"
            t = ck.table(d[name], k, ("value", "unit", "basis", "source"), _FIGURE_KEYS[2:])
            parts[name] = _figure(ck, t, k, (unit,), kind)
    return Memory(**parts)


def _power_modes(ck: _Check, value: Any, kind: str) -> tuple[PowerMode, ...]:
    modes: list[PowerMode] = []
    for i, item in enumerate(ck.array(value, "power_modes")):
        k = f"power_modes[{i}]"
        d = ck.table(item, k, ("name", "source"), ("watts", "note", "compute", "memory"))
        name = ck.string(d["name"], f"{k}.name")
        if any(m.name == name for m in modes):
            raise ck.fail(f"{k}.name", "unique mode names", repr(name), "duplicate power mode")
        modes.append(
            PowerMode(
                name=name,
                source=ck.string(d["source"], f"{k}.source"),
                watts=_opt(d, "watts", ck.number, k),
                note=_opt(d, "note", ck.string, k),
                compute=_compute(ck, d["compute"], f"{k}.compute", kind) if "compute" in d else (),
                memory=_memory(ck, d["memory"], f"{k}.memory", kind) if "memory" in d else Memory(),
            )
        )
    return tuple(modes)


def _assumption(ck: _Check, value: Any, name: str, precision: str | None) -> Assumption:
    """One ``[assumptions.<name>]`` or ``[assumptions.<precision>.<name>]`` table."""
    k = "assumptions." + (name if precision is None else f"{precision}.{name}")
    t = ck.table(value, k, ("value", "unit", "note", "assumption"), ("source",))
    unit = ASSUMPTION_UNITS[name]
    if t["unit"] != unit:
        raise ck.fail(f"{k}.unit", repr(unit), repr(t["unit"]), "wrong unit")
    is_assumption = ck.boolean(t["assumption"], f"{k}.assumption")
    src = _opt(t, "source", ck.string, k)
    if not is_assumption and src is None:
        raise InputError(
            ck.source,
            "a factor that is not an assumption must name its measurement",
            field=f"{k}.source",
        )
    upper = 1.0 if unit == "fraction" else None
    return Assumption(
        name=name,
        value=ck.number(t["value"], f"{k}.value", upper=upper),
        unit=unit,
        note=ck.string(t["note"], f"{k}.note"),
        assumption=is_assumption,
        source=src,
        precision=precision,
    )


def _assumptions(ck: _Check, value: Any) -> tuple[Assumption, ...]:
    """Generic factors (``assumptions.<name>``) first, then per precision in PRECISIONS order
    (``assumptions.<precision>.<name>``), each in ASSUMPTION_NAMES order."""
    d = ck.table(value, "assumptions", (), (*ASSUMPTION_NAMES, *PRECISIONS))
    out = [_assumption(ck, d[name], name, None) for name in ASSUMPTION_NAMES if name in d]
    for precision in PRECISIONS:
        if precision not in d:
            continue
        scoped = ck.table(d[precision], f"assumptions.{precision}", (), ASSUMPTION_NAMES)
        out += [
            _assumption(ck, scoped[name], name, precision)
            for name in ASSUMPTION_NAMES
            if name in scoped
        ]
    return tuple(out)


_TOP_REQUIRED = ("schema", "name", "display_name", "kind", "status", "source", "compute")
_TOP_OPTIONAL = (
    "vendor",
    "notes",
    "hardware",
    "memory",
    "power_range_w",
    "power_modes",
    "assumptions",
)


def profile_from_dict(data: dict[str, Any], source: str, stem: str | None = None) -> Profile:
    """Validate a parsed profile document; ``stem`` (the file name) must equal ``name``."""
    ck = _Check(source)
    d = ck.table(data, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    if d["schema"] != SCHEMA_VERSION or isinstance(d["schema"], bool):
        raise ck.fail("schema", str(SCHEMA_VERSION), repr(d["schema"]))
    name = ck.string(d["name"], "name")
    if not _NAME_RE.match(name):
        raise ck.fail("name", "lower-case letters, digits and '-'", repr(name))
    if stem is not None and stem != name:
        raise ck.fail("name", f"the file name stem '{stem}'", repr(name))
    kind = ck.choice(d["kind"], "kind", KINDS)
    compute = _compute(ck, d["compute"], "compute", kind)
    if not compute:
        raise ck.fail("compute", "at least one compute figure", "none")
    notes = tuple(
        ck.string(n, f"notes[{i}]") for i, n in enumerate(ck.array(d.get("notes", []), "notes"))
    )
    hardware: tuple[tuple[str, str], ...] = ()
    if "hardware" in d:
        hw = ck.table(d["hardware"], "hardware", ("source",), ("gpu", "dla", "cpu"))
        hardware = tuple((k, ck.string(v, f"hardware.{k}")) for k, v in hw.items())
    power_range = None
    if "power_range_w" in d:
        pr = ck.array(d["power_range_w"], "power_range_w")
        if len(pr) != 2:
            raise ck.fail("power_range_w", "[min, max] in watts", repr(pr))
        lo, hi = (ck.number(v, f"power_range_w[{i}]") for i, v in enumerate(pr))
        if lo > hi:
            raise ck.fail("power_range_w", "min <= max", repr(pr))
        power_range = (lo, hi)
    assumptions = _assumptions(ck, d["assumptions"]) if "assumptions" in d else ()
    if kind == "host" and any(a.assumption for a in assumptions):
        bad = next(a.key for a in assumptions if a.assumption)
        raise ck.fail(f"assumptions.{bad}.assumption", "false (a host profile is measured)", "true")
    return Profile(
        name=name,
        display_name=ck.string(d["display_name"], "display_name"),
        kind=kind,
        status=ck.choice(d["status"], "status", STATUSES),
        source=ck.string(d["source"], "source"),
        path=source,
        compute=compute,
        vendor=_opt(d, "vendor", ck.string, ""),
        notes=notes,
        hardware=hardware,
        memory=_memory(ck, d["memory"], "memory", kind) if "memory" in d else Memory(),
        power_range_w=power_range,
        power_modes=_power_modes(ck, d["power_modes"], kind) if "power_modes" in d else (),
        assumptions=assumptions,
    )


# --------------------------------------------------------------------------- loading


def _package_dir():
    return resources.files("eventad.profiles")


def list_profiles() -> list[str]:
    """Names of the shipped profiles (the ``*.toml`` files of ``eventad.profiles``), sorted."""
    return sorted(
        p.name[: -len(".toml")] for p in _package_dir().iterdir() if p.name.endswith(".toml")
    )


def _parse(text: str, source: str, stem: str) -> Profile:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(source, f"not valid TOML ({exc})") from None
    return profile_from_dict(data, source, stem)


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a shipped profile by name (see ``list_profiles()``) or a profile TOML file by path."""
    text = str(name_or_path)
    if text in list_profiles():
        ref = _package_dir().joinpath(f"{text}.toml")
        return _parse(ref.read_text(encoding="utf-8"), f"profile '{text}'", text)
    path = Path(name_or_path)
    if path.suffix != ".toml" or not path.is_file():
        raise InputError(
            None,
            f"unknown chip profile '{text}'",
            expected=f"a .toml file or one of: {', '.join(list_profiles())}",
        )
    try:
        content = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read ({exc})") from None
    return _parse(content, str(path), path.stem)


def load_all_profiles() -> list[Profile]:
    """Every shipped profile, in name order."""
    return [load_profile(n) for n in list_profiles()]
