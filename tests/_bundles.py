"""Cheap bundles for CLI tests: a real manifest (tiny config, hand-sized graph layers) written
through the production writer (`new_bundle`, which checksums every file), with seeded random
bytes in place of the ONNX/npz payloads. Commands that only read the manifest (info, profile
without --measure-*) accept them; anything that loads the payloads would refuse them, which is
what corruption tests need: verification must fail before any payload is parsed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from eventad.runtime.core.config import load_config
from eventad.runtime.model.bundle import new_bundle

PAYLOAD_BYTES = {"cnn.onnx": 3000, "head.onnx": 2000, "graph.npz": 1000}
PARITY = {"cnn": 4.2e-6, "head": 8.3e-7, "graph": 3.6e-7, "lut": 1.9e-9}
MACS = {"cnn_per_frame": 1000, "head_per_object": 50}


def _layer(name: str, c_in: int, c_out: int, pool: Any, convs=("conv_a", "conv_b")) -> dict:
    return {
        "name": name,
        "c_in": c_in,
        "c_out": c_out,
        "convs": list(convs),
        "skip": len(convs) == 2,
        "pool": pool,
        "mode": "lut",
        "lut_radius": 1,
    }


def write_bundle(
    folder: Path,
    *,
    precision: dict[str, str] | None = None,
    extra: dict[str, Any] | None = None,
    seed: int = 0,
) -> Path:
    """A placeholder bundle at ``folder`` (must not exist); returns ``folder``."""
    cfg = load_config("tiny").to_dict()
    precision = {name: "fp32" for name in PAYLOAD_BYTES} | (precision or {})
    rng = np.random.default_rng(seed)
    layers = [
        _layer("conv1", 3, 2, {"grid": [4, 3], "reduce": "max"}, ("conv_a",)),
        _layer("layer2", 4, 3, {"grid": [2, 2], "reduce": "max"}),
        _layer("layer3", 5, 2, {"grid": [2, 1], "reduce": "max"}),
        _layer("layer4", 2, 2, {"grid": [1, 1], "reduce": "mean"}, ("conv_a",)),
        _layer("layer5", 2, 1, None),
    ]
    with new_bundle(folder) as draft:
        for name, n in PAYLOAD_BYTES.items():
            draft.path(name, precision[name]).write_bytes(rng.bytes(n))
        draft.manifest.update(
            config=cfg,
            sensor=dict(cfg["sensor"]),
            frame={"height": 128, "width": 160},
            graph={"layers": layers, "max_neighbors": 4, "window_us": 50_000},
            cnn={"file": "cnn.onnx"},
            head={"file": "head.onnx"},
            parity=dict(PARITY),
            macs=dict(MACS),
            source={"checkpoint": None, "random_init_seed": seed},
        )
        draft.manifest.update(extra or {})
    return folder
