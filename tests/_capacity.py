"""A hand-made budget (the dict `budget_report` returns, only the parts the capacity figure,
the verdict lines and the report read): every number is chosen here, not computed."""

from __future__ import annotations

import copy
from typing import Any


def _eff(factor: str, value: float, measured: bool) -> dict[str, Any]:
    return {"factor": factor, "value": value, "measured": measured, "source": "hand-made"}


def _levels(normal: float, p99: float, peak: float) -> dict[str, float]:
    return {"normal": normal, "p99": p99, "peak": peak}


_BUDGET: dict[str, Any] = {
    "stream": {
        "load": {
            "normal_ev_per_s": 1.0e6,
            "p99_ev_per_s": 3.0e6,
            "peak_ev_per_s": 5.0e6,
            "source": "hand-made loads",
        }
    },
    "work": {"config": "hand", "mode": "async"},
    "options": {"verdict_load": "p99", "max_utilisation": 1.0, "precision": "int8"},
    "chips": [
        {  # graph on the cpu binds at p99; the gpu binds at normal
            "name": "chip-a",
            "kind": "module",
            "power_mode": None,
            "precision": "int8",
            "verdict": "fits normal only",
            "bound": "compute",
            "available_tops": 50.0,
            "required_tops": _levels(1.0, 2.0, 3.0),
            "engines": {
                "cpu": {
                    "stages": ["graph"],
                    "utilisation": _levels(0.3, 1.7, 4.2),
                    "efficiency": [_eff("cpu_gather_efficiency", 0.02, False)],
                },
                "gpu": {
                    "stages": ["cnn", "head"],
                    "utilisation": _levels(0.45, 0.45, 0.45),
                    "efficiency": [_eff("dense_efficiency", 0.5, True)],
                },
            },
            "bandwidth": {
                "utilisation": _levels(0.05, 0.2, 0.6),
                "efficiency": _eff("bandwidth_efficiency", 0.7, False),
            },
            "binding_utilisation": _levels(0.45, 1.7, 4.2),
            "binding_engine": {"normal": "gpu", "p99": "cpu", "peak": "cpu"},
            "max_events_per_s": {"events_per_s": 1.2e6, "bound": "compute"},
        },
        {  # a power mode where DRAM bandwidth binds
            "name": "chip-a",
            "kind": "module",
            "power_mode": "15W",
            "precision": "int8",
            "verdict": "fits",
            "bound": "bandwidth",
            "available_tops": 5.0,
            "required_tops": _levels(1.0, 2.0, 3.0),
            "engines": {
                "cpu": {
                    "stages": ["graph"],
                    "utilisation": _levels(0.011, 0.023, 0.037),
                    "efficiency": [_eff("cpu_gather_efficiency", 0.02, False)],
                },
                "gpu": {
                    "stages": ["cnn", "head"],
                    "utilisation": _levels(0.21, 0.21, 0.21),
                    "efficiency": [_eff("dense_efficiency", 0.5, True)],
                },
            },
            "bandwidth": {
                "utilisation": _levels(0.52, 0.93, 1.31),
                "efficiency": _eff("bandwidth_efficiency", 0.7, False),
            },
            "binding_utilisation": _levels(0.52, 0.93, 1.31),
            "binding_engine": {"normal": "bandwidth", "p99": "bandwidth", "peak": "bandwidth"},
            "max_events_per_s": {"events_per_s": 3.4e6, "bound": "bandwidth"},
        },
        {  # no compute figure: only bandwidth is known
            "name": "chip-b",
            "kind": "module",
            "power_mode": None,
            "precision": "int8",
            "verdict": "unknown",
            "bound": None,
            "available_tops": None,
            "required_tops": _levels(1.0, 2.0, 3.0),
            "engines": None,
            "bandwidth": {
                "utilisation": _levels(0.003, 0.011, 0.019),
                "efficiency": _eff("bandwidth_efficiency", 0.7, False),
            },
            "binding_utilisation": None,
            "binding_engine": None,
        },
        {  # the paper's own analysis: one "total" engine, no bandwidth figure
            "name": "paper-x",
            "kind": "paper-table",
            "power_mode": None,
            "precision": "int8",
            "verdict": "does not fit",
            "bound": "compute",
            "available_tops": 1.0,
            "required_tops": _levels(1.0, 2.0, 3.0),
            "engines": {
                "total": {
                    "stages": ["graph", "cnn", "head"],
                    "utilisation": _levels(2.5, 7.5, 12.5),
                    "efficiency": [
                        _eff("gather_efficiency", 0.1, False),
                        _eff("dense_efficiency", 0.5, False),
                    ],
                }
            },
            "bandwidth": None,
            "binding_utilisation": _levels(2.5, 7.5, 12.5),
            "binding_engine": {"normal": "total", "p99": "total", "peak": "total"},
            "max_events_per_s": {"events_per_s": 4.0e5, "bound": "compute"},
        },
    ],
    "paper_reference": {},
}


def hand_made_budget() -> dict[str, Any]:
    """A fresh deep copy (tests may edit it)."""
    return copy.deepcopy(_BUDGET)
