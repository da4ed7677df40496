"""The runtime never imports torch: a fresh interpreter where importing torch fails runs a bundle."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import eventad

RUNTIME = Path(eventad.__file__).resolve().parent.parent / "runtime"


def test_runtime_runs_without_torch(tiny_bundle):
    code = textwrap.dedent(f"""
        import importlib, pkgutil, sys

        class NoTorch:
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ImportError("torch is blocked in this test")
        sys.meta_path.insert(0, NoTorch())

        import eventad.runtime as rt
        for mod in pkgutil.walk_packages(rt.__path__, "eventad.runtime."):
            importlib.import_module(mod.name)
        from eventad.runtime.model.bundle import load_bundle
        from eventad.runtime.loops.batch import OnnxBackend, run_clip
        from tests.conftest import synthetic_clip
        b = load_bundle({str(tiny_bundle)!r})
        res = run_clip(synthetic_clip(n_frames=2), OnnxBackend(b), b.config)
        assert len(res.rows) == 6, res.rows
        assert "torch" not in sys.modules
        print("ok")
    """)
    root = RUNTIME.parent
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("ok")


def test_no_torch_import_statement_in_runtime():
    offenders = [
        str(p)
        for p in RUNTIME.rglob("*.py")
        if any(
            line.strip().startswith(("import torch", "from torch"))
            for line in p.read_text().splitlines()
        )
    ]
    assert offenders == []
