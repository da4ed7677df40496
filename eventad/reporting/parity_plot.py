"""The export's parity gate as a figure: per output, the largest error against its bound.

``manifest["parity_gate"]`` (docs/bundle.md): per output ``{max_abs_error, max_abs_ref, bound,
ok}`` with ``bound = atol + rtol * max_abs_ref``, measured at export against the float64 torch
model. Bars carry the gid "<output>|error" so tests can read them back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eventad.reporting import plots
from eventad.runtime.core.errors import InputError

OK = "#2ca02c"
FAIL = "#d62728"


def gate_rows(gate: Any, source: str = "manifest.json") -> list[tuple[str, dict[str, Any]]]:
    """(output, entry) per output of a parity gate, checked; InputError names the field."""
    if not isinstance(gate, dict):
        raise InputError(source, "missing key", field="parity_gate")
    outputs = gate.get("outputs")
    if not isinstance(outputs, dict) or not outputs:
        raise InputError(source, "missing key", field="parity_gate.outputs")
    rows = []
    for name, e in outputs.items():
        for key in ("max_abs_error", "bound", "ok"):
            kind = bool if key == "ok" else (int, float)
            if not isinstance(e, dict) or not isinstance(e.get(key), kind):
                raise InputError(
                    source, "missing or not a number", field=f"parity_gate.outputs.{name}.{key}"
                )
        rows.append((str(name), e))
    return rows


def parity_figure(gate: dict[str, Any], source: str = "manifest.json"):
    """Horizontal bars of max |ours - ref| per output (log x), the bound as a black tick."""
    plt = plots._plt()
    rows = gate_rows(gate, source)
    n = len(rows)
    fig, ax = plt.subplots(figsize=(8.6, 0.26 * n + 1.4))
    vals = [v for _, e in rows for v in (e["max_abs_error"], e["bound"]) if v > 0]
    lo = min([*vals, 1e-9]) / 5
    hi = max([*vals, 1e-6]) * 20
    for y, (name, e) in enumerate(rows):
        err, bound = e["max_abs_error"], e["bound"]
        colour = OK if e["ok"] else FAIL
        ax.barh(y, max(err, lo) - lo, left=lo, height=0.6, color=colour, gid=f"{name}|error")
        ax.plot([bound, bound], [y - 0.38, y + 0.38], color="black", lw=2.0, gid=f"{name}|bound")
        ax.text(
            bound * 1.25,
            y,
            f"{err:.2g} / {bound:.2g}" + ("" if e["ok"] else "  FAIL"),
            va="center",
            fontsize=7,
            color="#222222" if e["ok"] else FAIL,
        )
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    ax.set_yticks(range(n), [name for name, _ in rows], fontsize=7.5)
    ax.set_ylim(n - 0.4, -0.6)
    ax.set_xlabel("max |bundle - float64 torch| (bar) and its bound atol + rtol x max|ref| (tick)")
    ok = sum(bool(e["ok"]) for _, e in rows)
    ax.set_title(
        f"Export parity gate: {ok} of {n} outputs within their bound "
        f"(rtol {gate.get('rtol', 0):.3g}, atol {gate.get('atol', 0):.3g})",
        loc="left",
    )
    ax.grid(axis="x", alpha=0.25)
    fig.tight_layout()
    return fig


def plot_parity(gate: dict[str, Any], path: str | Path, source: str = "manifest.json") -> Path:
    """Write `parity_figure` as a PNG (atomically)."""
    return plots._save(parity_figure(gate, source), Path(path))
