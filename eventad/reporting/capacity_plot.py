"""The capacity figure: does it fit, and what binds (matplotlib, Agg backend).

Left panel: per chip and power mode, one row per engine (the graph's CPU, the CNN/head's GPU,
DLA or total figure, DRAM bandwidth) with its utilisation (required at sustained efficiency /
available) at the normal, p99 and peak load as nested bars on a log axis, the 100 % line, the
binding engine marked and each engine's efficiency labelled measured or assumed. Right panel:
max events/s per chip against the stream's normal and p99 rates. The paper's own analysis rows
(profiles/paper-*.toml, one "total" engine) get their own pair of panels below.

Every drawn value is read from the budget rows (`capacity.capacity_rows`); bars carry a gid
"<chip key>|<engine>|<level>" and "<chip key>|max_events_per_s" so tests can read them back.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from eventad.reporting import plots
from eventad.reporting.capacity import (
    BANDWIDTH,
    LEVELS,
    ChipCapacity,
    capacity_rows,
    utilisation_limit,
    verdict_level,
    verdict_line,
)

ENGINE_COLOURS = {
    "cpu": "#4c72b0",
    "gpu": "#55a868",
    "dla": "#937860",
    "total": "#8c8c8c",
    BANDWIDTH: "#8172b3",
}
LEVEL_ALPHA = {"normal": 1.0, "p99": 0.5, "peak": 0.22}
TEXT_COLOURS = {  # the verdict colours, dark enough for text on white
    "fits": "#1e7b1e",
    "fits normal only": "#9a6200",
    "does not fit": "#c0392b",
    "unknown": "#7a7a7a",
}
BINDS = "#c0392b"
LIMIT_LINE = "#c0392b"
UNIT_IN = 0.2  # inches per row of the figure
GAP = 0.5  # rows between chips


def compact(u: float) -> str:
    """'13.1x' from 100 % up, else '41%' / '0.3%' / '<0.01%'."""
    if u >= 1.0:
        return f"{u:.3g}x"
    return "<0.01%" if u < 1e-4 else f"{100 * u:.2g}%"


def rate_text(v: float | None) -> str:
    """events/s as '1.66G', '51.4k', '-' for None."""
    if v is None:
        return "-"
    for div, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if v >= div:
            return f"{v / div:.3g}{unit}"
    return f"{v:.3g}"


def _layout(rows: list[ChipCapacity]) -> tuple[list[float], list[list[float]], float]:
    """y of each chip's header and of its engines (top to bottom), and the total height."""
    heads, engines, y = [], [], 0.0
    for c in rows:
        heads.append(y)
        engines.append([y + 1 + k for k in range(len(c.engines))])
        y += 1 + len(c.engines) + GAP
    return heads, engines, y - GAP


def _util_range(rows: list[ChipCapacity], limit: float) -> tuple[float, float]:
    vals = [v for c in rows for e in c.engines for v in e.utilisation.values() if v > 0]
    lo = 10 ** math.floor(math.log10(min([*vals, limit, 0.5]) / 2))
    hi = max([*vals, limit, 1.0]) * 10**2.6  # room for the "binds" mark and the values column
    return lo, hi


def _draw_util(ax, rows: list[ChipCapacity], level: str, limit: float, lo: float, hi: float):
    heads, ys, bottom = _layout(rows)
    ticks, labels, bold = [], [], []
    for c, yh, yes in zip(rows, heads, ys, strict=True):
        ticks.append(yh)
        labels.append(c.key)
        bold.append(True)
        ax.text(
            0.004,
            yh,
            verdict_line(c, level, limit),
            transform=ax.get_yaxis_transform(),
            va="center",
            ha="left",
            fontsize=7.5,
            style="italic",
            color=TEXT_COLOURS.get(c.verdict, plots.OTHER),
            zorder=6,
            bbox={"facecolor": "white", "edgecolor": "none", "pad": 0.6, "alpha": 0.85},
        )
        for e, y in zip(c.engines, yes, strict=True):
            binds = c.binding is not None and c.binding[level] == e.key
            ticks.append(y)
            labels.append(f"{e.label}  ({e.efficiency_label})")
            bold.append(binds)
            colour = ENGINE_COLOURS.get(e.key, plots.OTHER)
            for lvl in sorted(LEVELS, key=lambda k: -e.utilisation[k]):
                v = e.utilisation[lvl]
                ax.barh(
                    y,
                    max(v, lo) - lo,
                    left=lo,
                    height=0.72,
                    color=colour,
                    alpha=LEVEL_ALPHA[lvl],
                    edgecolor="black" if binds and lvl == level else "none",
                    linewidth=1.3 if binds and lvl == level else 0,
                    gid=f"{c.key}|{e.key}|{lvl}",
                    zorder=3,
                )
            if binds:
                ax.text(
                    max(e.utilisation.values()) * 1.3,
                    y,
                    "\u25c0 binds",
                    va="center",
                    fontsize=7,
                    fontweight="bold",
                    color=BINDS,
                    gid=f"{c.key}|binds",
                    zorder=6,
                )
            ax.text(
                0.998,
                y,
                " / ".join(compact(e.utilisation[lvl]) for lvl in LEVELS),
                transform=ax.get_yaxis_transform(),
                va="center",
                ha="right",
                fontsize=7,
                fontweight="bold" if binds else "normal",
                color=BINDS if binds and e.utilisation[level] > limit else "#222222",
            )
    ax.axvline(1.0, color=LIMIT_LINE, lw=1.4, ls="--", zorder=5)
    ax.text(1.0, -0.9, " 100 % of the usable peak", color=LIMIT_LINE, fontsize=7.5, va="center")
    if limit != 1.0:
        ax.axvline(limit, color=LIMIT_LINE, lw=1.0, ls=":", zorder=5)
    ax.text(
        0.998,
        -0.9,
        "normal / p99 / peak",
        transform=ax.get_yaxis_transform(),
        ha="right",
        va="center",
        fontsize=7,
    )
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(bottom + 0.7, -1.6)
    ax.set_yticks(ticks, labels, fontsize=7.5)
    for t, b in zip(ax.get_yticklabels(), bold, strict=True):
        t.set_fontweight("bold" if b else "normal")
    ax.tick_params(axis="y", length=0)
    ax.grid(axis="x", which="major", alpha=0.25)


def _draw_rates(ax, rows: list[ChipCapacity], load: dict[str, Any]) -> None:
    heads, _, bottom = _layout(rows)
    normal, p99 = load.get("normal_ev_per_s"), load.get("p99_ev_per_s")
    rates = [r for r in (normal, p99) if r]
    vals = [c.max_events_per_s for c in rows if c.max_events_per_s]
    lo = 10 ** math.floor(math.log10(min([*vals, *rates, 1e3]) / 3))
    hi = max([*vals, *rates, 1e4]) * 10**1.6
    for c, y in zip(rows, heads, strict=True):
        v = c.max_events_per_s
        if v is None:
            ax.text(lo * 1.3, y, "not judged", va="center", fontsize=7, color=plots.OTHER)
            continue
        ok = "fits" if p99 and v >= p99 else "fits normal only" if normal and v >= normal else ""
        colour = plots.VERDICT_COLOURS.get(ok or "does not fit")
        ax.barh(
            y,
            max(v, lo) - lo,
            left=lo,
            height=0.8,
            color=colour,
            linewidth=0,
            gid=f"{c.key}|max_events_per_s",
        )
        ax.text(
            max(v, lo) * 1.3,
            y,
            f"{rate_text(v)} ({c.rate_bound})" if c.rate_bound else rate_text(v),
            va="center",
            fontsize=7,
            zorder=6,
            bbox={"facecolor": "white", "edgecolor": "none", "pad": 0.5, "alpha": 0.8},
        )
    for r, name, ls, ha in ((normal, "normal", "-", "right"), (p99, "p99", "--", "left")):
        if r:
            ax.axvline(r, color="black", lw=1.1, ls=ls, zorder=5)
            ax.text(r, -0.9, f" {name} {rate_text(r)} ", fontsize=7, va="center", ha=ha)
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(bottom + 0.7, -1.6)
    ax.tick_params(axis="y", left=False, labelleft=False)
    ax.grid(axis="x", which="major", alpha=0.25)
    ax.set_xlabel("max events/s")


def capacity_figure(report: dict[str, Any], source: str = "profile"):
    """The figure (a matplotlib Figure, not saved) for ``report`` (`budget_report`'s dict)."""
    plt = plots._plt()
    rows = capacity_rows(report, source)
    level, limit = verdict_level(report), utilisation_limit(report)
    groups = [(g, [c for c in rows if c.paper == g]) for g in (False, True)]
    groups = [(g, rs) for g, rs in groups if rs]
    if not groups:
        from eventad.runtime.core.errors import InputError

        raise InputError(source, "no chip rows to draw", field="chips")
    units = [_layout(rs)[2] + 2.3 for _, rs in groups]
    height = UNIT_IN * sum(units) + 0.9 * len(groups) + 0.7
    fig = plt.figure(figsize=(14.0, height))
    gs = fig.add_gridspec(
        len(groups),
        2,
        height_ratios=units,
        width_ratios=(3.3, 1.0),
        wspace=0.03,
        hspace=0.9 / (sum(units) * UNIT_IN / len(groups)),
        top=1 - 0.85 / height,
        bottom=0.5 / height,
    )
    lo, hi = _util_range(rows, limit)
    load = (report.get("stream") or {}).get("load") or {}
    work = report.get("work") or {}
    opts = report.get("options") or {}
    for k, (paper, rs) in enumerate(groups):
        ax = fig.add_subplot(gs[k, 0])
        axr = fig.add_subplot(gs[k, 1])
        _draw_util(ax, rs, level, limit, lo, hi)
        _draw_rates(axr, rs, load)
        if paper:
            ax.set_title(
                "The paper's own analysis rows (profiles/paper-*.toml): graph, CNN and head on "
                "one 'total' engine\nat the paper's table figure; set apart, not comparable "
                "with the chips above",
                loc="left",
                fontsize=8.5,
            )
        else:
            ax.set_title(
                "Utilisation per engine = required at sustained efficiency / available "
                f"(log scale; dark: normal, mid: p99, light: peak load; verdict at {level})",
                loc="left",
                fontsize=8.5,
            )
        axr.set_title("Max events/s vs the stream", loc="left", fontsize=8.5)
        ax.set_xlabel("utilisation (1 = 100 % of the usable peak)")
    engines = [e for e in ENGINE_COLOURS if any(x.key == e for c in rows for x in c.engines)]
    handles = [plt.Rectangle((0, 0), 1, 1, color=ENGINE_COLOURS[e]) for e in engines]
    labels = ["DRAM bandwidth" if e == BANDWIDTH else e for e in engines]
    handles += [plt.Rectangle((0, 0), 1, 1, color="#555555", alpha=LEVEL_ALPHA[k]) for k in LEVELS]
    labels += [f"{k} load" for k in LEVELS]
    handles += [
        plt.Rectangle((0, 0), 1, 1, facecolor="white", edgecolor="black", lw=1.3),
        plt.Line2D([], [], color=LIMIT_LINE, ls="--", lw=1.4),
    ]
    labels += [f"binding engine (at {level})", "100 % of the usable peak"]
    fig.legend(
        handles,
        labels,
        loc="upper left",
        bbox_to_anchor=(0.01, 1 - 0.38 / height),
        ncol=len(labels),
        frameon=False,
        fontsize=7.5,
    )
    fig.suptitle(
        f"Capacity: does it fit, and what binds? {work.get('config', '?')}, "
        f"{opts.get('precision', '?')} dense, {work.get('mode', '?')} runtime; stream normal "
        f"{rate_text(load.get('normal_ev_per_s'))}, p99 {rate_text(load.get('p99_ev_per_s'))}, peak "
        f"{rate_text(load.get('peak_ev_per_s'))} ev/s",
        x=0.01,
        y=1 - 0.1 / height,
        ha="left",
        va="top",
        fontsize=10.5,
    )
    return fig


def plot_capacity(report: dict[str, Any], path: str | Path, source: str = "profile") -> Path:
    """Write `capacity_figure` as a PNG (atomically)."""
    return plots._save(capacity_figure(report, source), Path(path))
