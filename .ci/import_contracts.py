"""Check the import contracts of pyproject.toml ``[tool.importlinter]`` (run by `make lint`).

import-linter's engine (grimp) finds a package's modules by walking its folder on disk, and this
distribution maps ``eventad.runtime`` to ``./runtime`` (setuptools ``package-dir``): in the
editable install ``eventad/`` has no ``runtime/`` below it, so grimp would not see the runtime
at all. This script lays the packages out as a normal install does (a copy of every package's
``.py`` files, from ``package-dir``) in a temporary folder, puts that folder first on the path
and runs the contracts there. Exit status: 0 every contract kept, 1 one broken (or none found).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lay_out(dest: Path) -> int:
    """Copy each package of pyproject.toml's package-dir to its installed place; returns files."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    n = 0
    for package, folder in cfg["package-dir"].items():
        target = dest.joinpath(*package.split("."))
        target.mkdir(parents=True, exist_ok=True)
        for src in (ROOT / folder).glob("*.py"):
            shutil.copy2(src, target / src.name)
            n += 1
    return n


def main() -> int:
    """Lay the packages out, then run ``lint-imports`` on the copy with this repo's config."""
    with tempfile.TemporaryDirectory(prefix="eventad-imports-") as tmp:
        n = lay_out(Path(tmp))
        print(f"import contracts: {n} modules laid out as installed in {tmp}")
        env = dict(os.environ, PYTHONPATH=tmp + os.pathsep + os.environ.get("PYTHONPATH", ""))
        exe = Path(sys.executable).with_name("lint-imports")
        cmd = [str(exe), "--config", str(ROOT / "pyproject.toml"), "--no-cache", "--no-logo"]
        return subprocess.run(cmd, cwd=tmp, env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
