"""Capacity per chip, read from a budget (`eventad profile --json`, runtime/capacity/budget.budget_report).

`capacity_rows(report)` turns each budget row into a `ChipCapacity`: the row's own per-engine
utilisation at every load level, the engine that binds, each engine's efficiency factor with
its basis (measured or assumed), and the max event rate. Nothing is recomputed: the values are
the budget's, so the figure (`capacity_plot`) and the text (`verdict_line`) show the same
numbers. A malformed report raises InputError naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from eventad.runtime.core.errors import InputError

LEVELS = ("normal", "p99", "peak")
PAPER_KIND = "paper-table"  # profiles/paper-*.toml: the paper's own analysis, one "total" engine
BANDWIDTH = "bandwidth"
ENGINE_ORDER = ("cpu", "gpu", "dla", "total", BANDWIDTH)


@dataclass(frozen=True)
class EngineUse:
    """One engine of a chip row: ``utilisation`` per load level is the budget's own dict."""

    key: str  # "cpu" | "gpu" | "dla" | "total" | "bandwidth"
    stages: tuple[str, ...]  # what runs on it (empty for bandwidth: shared by every engine)
    utilisation: dict[str, float]
    efficiency: tuple[dict[str, Any], ...]  # runtime/capacity/budget.factor_basis entries

    @property
    def label(self) -> str:
        """'cpu: graph', 'gpu: cnn + head', 'DRAM bandwidth'."""
        if self.key == BANDWIDTH:
            return "DRAM bandwidth"
        return f"{self.key}: {' + '.join(self.stages)}"

    @property
    def phrase(self) -> str:
        """The engine in a sentence: 'the CPU graph stage', 'the GPU cnn + head', 'the single
        total engine' (every stage on one figure), 'DRAM bandwidth'."""
        if self.key == BANDWIDTH:
            return "DRAM bandwidth"
        if self.stages == ("graph",):
            return f"the {self.key.upper()} graph stage"
        if set(self.stages) >= {"graph", "cnn", "head"}:
            return f"the single {self.key} engine"
        return f"the {self.key.upper()} {' + '.join(self.stages)}"

    @property
    def efficiency_label(self) -> str:
        """'e 0.02 assumed'; with two factors 'gather 0.1 assumed, dense 0.5 measured'."""
        parts = []
        for f in self.efficiency:
            name = "e" if len(self.efficiency) == 1 else _short(f["factor"])
            parts.append(f"{name} {f['value']:.3g} {'measured' if f['measured'] else 'assumed'}")
        return ", ".join(parts) or "efficiency not recorded"


@dataclass(frozen=True)
class ChipCapacity:
    """One budget row (chip, power mode) as the figure and the verdict line read it."""

    key: str  # "name" or "name [mode]"
    row: dict[str, Any]  # the budget row itself
    engines: tuple[EngineUse, ...]  # compute engines (budget order), then bandwidth
    binding: dict[str, str] | None  # per level: the binding engine's key (None: not judged)
    max_events_per_s: float | None
    rate_bound: str | None
    paper: bool  # the paper's own analysis rows (kind "paper-table")

    @property
    def verdict(self) -> str:
        return str(self.row["verdict"])

    def engine(self, key: str) -> EngineUse:
        return next(e for e in self.engines if e.key == key)


def _short(factor: str) -> str:
    return factor.removesuffix("_efficiency").removeprefix("async_").removeprefix("cpu_")


def _need(d: Any, key: str, field: str, source: str, kind: type | tuple[type, ...]) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise InputError(
            source, "missing key (written by an older `eventad profile`?)", field=field
        )
    v = d[key]
    if not isinstance(v, kind) or isinstance(v, bool):
        names = {dict: "an object", list: "a list", float: "a number", str: "a string"}
        kinds = kind if isinstance(kind, tuple) else (kind,)
        raise InputError(
            source,
            "",
            field=field,
            expected=" or ".join(names.get(k, k.__name__) for k in kinds if k is not type(None)),
            got=repr(v)[:60],
        )
    return v


def _levels(d: Any, field: str, source: str) -> dict[str, float]:
    for lvl in LEVELS:
        _need(d, lvl, f"{field}.{lvl}", source, (int, float))
    return d


def _efficiency(items: Any, field: str, source: str) -> tuple[dict[str, Any], ...]:
    if items is None:
        return ()
    items = items if isinstance(items, list) else [items]
    for k, f in enumerate(items):
        for key, kind in (("factor", str), ("value", (int, float)), ("measured", (bool,))):
            if not isinstance(f, dict) or key not in f:
                raise InputError(source, "missing key", field=f"{field}[{k}].{key}")
            if not isinstance(f[key], kind):
                raise InputError(source, "", field=f"{field}[{k}].{key}", got=repr(f[key])[:60])
    return tuple(items)


def _engines(row: dict[str, Any], field: str, source: str) -> tuple[EngineUse, ...]:
    out = []
    engines = row.get("engines")
    if engines is not None:
        _need(row, "engines", f"{field}.engines", source, dict)
        for key, e in engines.items():
            f = f"{field}.engines.{key}"
            stages = _need(e, "stages", f"{f}.stages", source, list)
            f_u = f"{f}.utilisation"
            util = _levels(_need(e, "utilisation", f_u, source, dict), f_u, source)
            eff = _efficiency(e.get("efficiency"), f"{f}.efficiency", source)
            out.append(EngineUse(key, tuple(map(str, stages)), util, eff))
    bw = row.get("bandwidth")
    if bw is not None:
        f = f"{field}.bandwidth"
        f_u = f"{f}.utilisation"
        util = _levels(_need(bw, "utilisation", f_u, source, dict), f_u, source)
        eff = _efficiency(bw.get("efficiency"), f"{f}.efficiency", source)
        out.append(EngineUse(BANDWIDTH, (), util, eff))
    rank = {k: i for i, k in enumerate(ENGINE_ORDER)}
    return tuple(sorted(out, key=lambda e: rank.get(e.key, len(rank))))


def capacity_rows(report: dict[str, Any], source: str = "profile") -> list[ChipCapacity]:
    """One `ChipCapacity` per budget row of ``report`` (the dict of `budget_report`)."""
    chips = _need(report, "chips", "chips", source, list)
    rows = []
    for i, row in enumerate(chips):
        field = f"chips[{i}]"
        name = _need(row, "name", f"{field}.name", source, str)
        verdict = _need(row, "verdict", f"{field}.verdict", source, str)
        engines = _engines(row, field, source)
        binding = None
        if verdict != "unknown":
            binding = _need(row, "binding_engine", f"{field}.binding_engine", source, dict)
            keys = {e.key for e in engines}
            for lvl in LEVELS:
                b = _need(binding, lvl, f"{field}.binding_engine.{lvl}", source, str)
                if b not in keys:
                    raise InputError(
                        source,
                        "",
                        field=f"{field}.binding_engine.{lvl}",
                        expected=" | ".join(sorted(keys)),
                        got=repr(b),
                    )
        mx = row.get("max_events_per_s") or {}
        mode = row.get("power_mode")
        rows.append(
            ChipCapacity(
                key=name + (f" [{mode}]" if mode else ""),
                row=row,
                engines=engines,
                binding=binding,
                max_events_per_s=mx.get("events_per_s"),
                rate_bound=mx.get("bound"),
                paper=row.get("kind") == PAPER_KIND,
            )
        )
    return rows


def verdict_level(report: dict[str, Any]) -> str:
    """The load a "fits" verdict must survive (``options.verdict_load``, default p99)."""
    return str((report.get("options") or {}).get("verdict_load", "p99"))


def utilisation_limit(report: dict[str, Any]) -> float:
    """``options.max_utilisation`` (default 1.0: 100 % of the usable peak)."""
    return float((report.get("options") or {}).get("max_utilisation", 1.0))


def amount(u: float) -> str:
    """A utilisation in words: '13.1x over' above 100 %, else '41 %' ('<0.01 %' when tiny)."""
    if u > 1.0:
        return f"{u:.3g}x over"
    if u < 1e-4:
        return "<0.01 %"
    return f"{100 * u:.2g} %"


def verdict_line(chip: ChipCapacity, level: str = "p99", limit: float = 1.0) -> str:
    """One line: does it fit, and what binds, e.g. "fits at normal load: the CPU graph stage
    at 62 %; p99 bound by the CPU graph stage, 1.8x over"."""
    row = chip.row
    if chip.binding is None:
        prec = row.get("precision")
        return f"not judged: the profile has no {prec + ' ' if prec else ''}compute figure"
    u = row["binding_utilisation"]

    def who(lvl: str) -> str:
        return chip.engine(chip.binding[lvl]).phrase

    def at(lvl: str) -> str:
        return f"{who(lvl)}{' ' if u[lvl] > 1.0 else ' at '}{amount(u[lvl])}"

    if chip.verdict == "fits":
        line = f"fits at {level} load: {at(level)}"
        if level != "peak" and u["peak"] > limit:
            line += f"; peak bound by {who('peak')}, {amount(u['peak'])}"
    elif chip.verdict == "fits normal only":
        line = f"fits at normal load: {at('normal')}; {level} bound by {who(level)}, "
        line += amount(u[level])
    else:
        same = chip.binding["normal"] == chip.binding[level]
        tail = amount(u[level]) if same else at(level)
        line = f"does not fit: {at('normal')} at normal load, {tail} at {level}"
    return line + ("" if limit == 1.0 else f" (limit {100 * limit:.3g} %)")


def cpu_scaling_lines(report: dict[str, Any]) -> list[str]:
    """What the runtime does on each chip's CPU cores (`eventad profile --json`'s rows with the
    graph on the cpu): Amdahl's p and where it comes from, each chip's cores and speedup over
    one core; one line per distinct p and source."""
    groups: dict[tuple[float, str], list[str]] = {}
    for row in report.get("chips", []):
        sc = ((row.get("engines") or {}).get("cpu") or {}).get("scaling")
        if not sc:
            continue
        label = f"{row['name']} {sc['speedup']:.2f}x one core on {sc['cores']} cores"
        chips = groups.setdefault((float(sc["parallel_fraction"]), str(sc["source"])), [])
        if label not in chips:
            chips.append(label)
    return [
        f"cpu graph stage: Amdahl p = {p:g}: " + ", ".join(chips) + f"; p from {src}"
        for (p, src), chips in groups.items()
    ]
