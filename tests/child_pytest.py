"""Run test modules again in a child pytest with another environment (a numba CPU target, a
thread count), and read its junit counts (the summary line is not printed under -q -q)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

ROOT = Path(__file__).resolve().parents[1]


def run_child_pytest(args: list[str], env: dict, report: Path, timeout: int) -> dict[str, int]:
    """``python -m pytest ARGS`` in the project root with ``env``; asserts exit 0 (the tail of
    its output in the message) and returns {tests, failures, errors, skipped} of its junit
    report ``report``."""
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", f"--junitxml={report}", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, f"child pytest {args} failed:\n{tail}"
    suite = ElementTree.parse(report).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    return {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
