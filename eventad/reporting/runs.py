"""What a report is made of: the evaluation runs, chip profile and training history in RUN_DIR.

RUN_DIR is either one evaluation folder (written by ``eventad eval --out``; has summary.json)
or a folder holding several of them (e.g. ``fp32/`` and ``int8/``). Next to them, optionally:
- a chip-profile JSON (the output of ``eventad profile --json``: keys ``chips`` and
  ``stream``), any ``*.json`` in RUN_DIR or in a run folder, ``profile.json`` preferred;
- a training JSON (the output of ``eventad train --json``: key ``history``), ``train.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eventad.runtime.core.errors import InputError
from eventad.runtime.core.jsonfile import read_json
from eventad.runtime.eval.evaluate import SUMMARY_FILE, read_run


@dataclass(frozen=True, eq=False)
class Run:
    """One evaluation: its folder, a display label and the data (`read_run`)."""

    name: str
    label: str
    path: Path
    data: dict[str, Any]

    @property
    def precision(self) -> str:
        return str((self.data.get("bundle") or {}).get("precision", "?"))

    @property
    def clips(self) -> list[dict[str, Any]]:
        return list(self.data.get("clips") or [])


@dataclass(frozen=True, eq=False)
class ReportInputs:
    """Everything found in RUN_DIR."""

    root: Path
    runs: list[Run]
    profile: dict[str, Any] | None
    profile_path: Path | None
    training: dict[str, Any] | None
    training_path: Path | None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return None


def _is_profile(data: Any) -> bool:
    return isinstance(data, dict) and isinstance(data.get("chips"), list) and "stream" in data


def _is_training(data: Any) -> bool:
    return isinstance(data, dict) and isinstance(data.get("history"), list)


def read_profile(path: str | Path) -> dict[str, Any]:
    """A chip-profile JSON (`eventad profile --json`); InputError when it is not one."""
    data = read_json(path, want_object=False)
    if not _is_profile(data):
        raise InputError(
            path, "not an `eventad profile --json` output", field="chips", expected="a list"
        )
    return data


def _labels(folders: list[Path], datas: list[dict[str, Any]]) -> list[str]:
    """Precision as the label where it is unique among the runs, else folder (precision)."""
    precs = [str((d.get("bundle") or {}).get("precision", "?")) for d in datas]
    out = []
    for folder, p in zip(folders, precs, strict=True):
        out.append(p if precs.count(p) == 1 else f"{folder.name} ({p})")
    return out


def find_inputs(run_dir: str | Path) -> ReportInputs:
    """Discover the runs, profile and training JSON of RUN_DIR (see the module docstring)."""
    root = Path(run_dir)
    if not root.is_dir():
        raise InputError(root, "no such run folder")
    if (root / SUMMARY_FILE).is_file():
        folders = [root]
    else:
        folders = sorted(p for p in root.iterdir() if (p / SUMMARY_FILE).is_file())
    if not folders:
        raise InputError(
            root,
            f"no evaluation run here (a folder with {SUMMARY_FILE}, written "
            "by `eventad eval --out`, or a folder of such folders)",
        )
    datas = [read_run(f) for f in folders]
    labels = _labels(folders, datas)
    runs = [Run(f.name, lab, f, d) for f, lab, d in zip(folders, labels, datas, strict=True)]
    candidates = [root / "profile.json", *sorted(root.glob("*.json"))]
    for f in folders:
        candidates += [f / "profile.json", *sorted(f.glob("*.json"))]
    profile = profile_path = training = training_path = None
    for c in candidates:
        if not c.is_file() or c.name == SUMMARY_FILE:
            continue
        data = _read_json(c)
        if profile is None and _is_profile(data):
            profile, profile_path = data, c
        elif training is None and _is_training(data):
            training, training_path = data, c
    return ReportInputs(root, runs, profile, profile_path, training, training_path)


def reference_run(runs: list[Run]) -> Run:
    """The run others are compared with: the first fp32 run, else the first run."""
    return next((r for r in runs if r.precision == "fp32"), runs[0])
