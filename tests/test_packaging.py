"""Every Python package folder of the source tree is listed in pyproject.toml, so a normal
(non-editable) `pip install .` ships it: editable installs hide a missing entry."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_package_folder_is_listed():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = cfg["package-dir"]
    listed = set(cfg["packages"])
    assert set(mapping) == listed
    folders = {str(Path(v)) for v in mapping.values()}
    for init in ROOT.glob("*/**/__init__.py"):
        rel = init.parent.relative_to(ROOT)
        if rel.parts[0] in ("tests", ".venv", "build") or ".venv" in rel.parts:
            continue
        assert str(rel) in folders, f"{rel} has an __init__.py but is not in pyproject packages"
