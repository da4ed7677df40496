"""`eventad bench graph-cost`: MACs and bytes per event of graph.onnx's formulation against the
numba CSR path, per built-in config, on a simulated clip at the config's sensor size.

    eventad bench graph-cost [--configs tiny,paper] [--bundle NAME=DIR] [--clip NAME=DIR]
                             [--work DIR] [--fps 20] [--no-timing] --json [--out FILE.json]

Per config: a random-init bundle (`eventad.benchmarks.fixtures.random_init_bundle`, unless
``--bundle``), one rush-out clip (seed 0, 60 frames) at its sensor size (unless ``--clip``), then
runtime/capacity/graph_structure_stats.measure_structure on up to 16 windows (with the one-thread
timing of the structure against the numba features unless ``--no-timing``) and graph_cost:
``graph_onnx`` and ``numba_csr`` totals per event (batch windows: x fps x window_us / 1e6),
every step, and the structure statistics (slot width S_l vs mean degree, pooling rows).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

HELP = "MACs and bytes per event: graph.onnx's formulation vs the numba CSR path, per config"


def _pairs(items: list[str], flag: str) -> dict[str, str]:
    from eventad.runtime.core.errors import InputError

    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise InputError(flag, "", expected="NAME=DIR", got=item)
        out[name] = path
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--configs", default="tiny,paper", help="built-in configs (default tiny,paper)")
    p.add_argument("--bundle", action="append", default=[], metavar="NAME=DIR")
    p.add_argument("--clip", action="append", default=[], metavar="NAME=DIR")
    p.add_argument("--work", metavar="DIR", help="where bundles and clips are made (default: temp)")
    p.add_argument("--fps", type=float, default=20.0, help="frame rate of the batch windows")
    p.add_argument("--no-timing", action="store_true", help="skip the structure-vs-features timing")


def run(args: argparse.Namespace) -> dict:
    from eventad.benchmarks.fixtures import random_init_bundle, simulated_clip
    from eventad.runtime.capacity.graph_gpu_cost import graph_cost
    from eventad.runtime.capacity.graph_structure_stats import measure_structure
    from eventad.runtime.core.config import load_config
    from eventad.runtime.io.clip_folders import read_clip
    from eventad.runtime.model.bundle import load_bundle

    bundles, clips = _pairs(args.bundle, "--bundle"), _pairs(args.clip, "--clip")
    work = Path(args.work or tempfile.mkdtemp(prefix="eventad-graph-cost-"))
    result: dict = {"kind": "graph-cost", "configs": {}}
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        cfg = load_config(name)
        w, h = cfg.sensor.width, cfg.sensor.height
        bpath = bundles.get(name) or random_init_bundle(name, work)
        cpath = clips.get(name) or simulated_clip(work / f"clip-{w}x{h}", width=w, height=h)
        bundle = load_bundle(bpath)
        events = read_clip(cpath).events
        stats = measure_structure(
            events,
            bundle.manifest,
            fps=args.fps,
            bundle=None if args.no_timing else bundle,
            source=str(cpath),
        )
        cost = graph_cost(bundle.manifest, stats, "fp32").to_dict()
        result["configs"][name] = {
            "bundle": str(bpath),
            "clip": str(cpath),
            "sensor": [w, h],
            **cost,
        }
    return result


def format_human(result: dict) -> str:
    lines = [
        f"{'config':<8} {'graph.onnx MACs/ev':>19} {'B/ev':>10} {'CSR MACs/ev':>12} "
        f"{'B/ev':>10} {'MACs x':>7} {'bytes x':>8} {'struct/feat':>11}"
    ]
    for name, c in result["configs"].items():
        g, n, r = c["graph_onnx"], c["numba_csr"], c["ratio"]
        lines.append(
            f"{name:<8} {g['macs_per_event']:>19.4g} {g['bytes_per_event']:>10.4g} "
            f"{n['macs_per_event']:>12.4g} {n['bytes_per_event']:>10.4g} {r['macs']:>7.3g} "
            f"{r['bytes']:>8.3g} {c['structure']['structure_ratio']:>11.3g}"
        )
    return "\n".join(lines)
