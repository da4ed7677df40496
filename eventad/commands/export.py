"""`eventad export`: checkpoint (or seeded random init) -> deployment bundle."""

from __future__ import annotations

import argparse
import sys

HELP = "export a checkpoint (or a seeded random init) to a verified deployment bundle"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", nargs="?", help="checkpoint file (ours, EventAD or DAGr layout)")
    p.add_argument(
        "--config", required=True, help="built-in config name (tiny, paper) or a TOML file"
    )
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument(
        "--random-init", action="store_true", help="no checkpoint: seeded random weights"
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --random-init (default 0)")
    p.add_argument("--force", action="store_true", help="replace an existing bundle folder")


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.config import load_config
    from eventad.runtime.errors import InputError, require_module

    if (args.checkpoint is None) == (not args.random_init):
        raise InputError("--random-init", "give either a CHECKPOINT or --random-init (not both)")
    require_module("torch", "export")
    require_module("onnx", "export")
    from eventad.export.exporter import export_bundle

    cfg = load_config(args.config)
    log = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr))
    manifest = export_bundle(
        cfg,
        args.out,
        checkpoint=args.checkpoint,
        seed=args.seed if args.random_init else None,
        overwrite=args.force,
        log=log,
    )
    return {
        "bundle": str(args.out),
        "config": cfg.name,
        "parity": manifest["parity"],
        "macs": manifest["macs"],
        "files": manifest["files"],
        "source": manifest["source"],
        "export_seconds": round(manifest["export_seconds"], 2),
    }


def format_human(r: dict) -> str:
    lines = [f"bundle {r['bundle']} (config {r['config']}, {r['export_seconds']} s)"]
    lines += [f"  parity {k:6s} max abs error {v:.2e}" for k, v in r["parity"].items()]
    lines += [
        f"  {name:10s} {f['size'] / 1e6:8.2f} MB  sha256 {f['sha256'][:16]}"
        for name, f in r["files"].items()
    ]
    lines.append(
        f"  MACs: cnn {r['macs']['cnn_per_frame'] / 1e6:.1f} M/frame, "
        f"head {r['macs']['head_per_object'] / 1e6:.2f} M/object"
    )
    return "\n".join(lines)
