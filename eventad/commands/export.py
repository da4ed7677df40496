"""`eventad export`: checkpoint (or seeded random init) -> deployment bundle.

Without ``--config`` the config is inferred from the checkpoint (DAGr's ``args``, else tensor
shapes; docs/checkpoints.md). With ``--config`` that config is used and every key where it
disagrees with the checkpoint's inferred config is reported.
"""

from __future__ import annotations

import argparse
import sys

HELP = "export a checkpoint (or a seeded random init) to a verified deployment bundle"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from eventad.runtime.core.config import BUILTIN_CONFIGS

    p.add_argument("checkpoint", nargs="?", help="checkpoint file (ours, EventAD or DAGr layout)")
    p.add_argument(
        "--config",
        help=f"built-in config ({', '.join(BUILTIN_CONFIGS)}) or a TOML file; default: inferred "
        "from the checkpoint (required with --random-init)",
    )
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument(
        "--random-init", action="store_true", help="no checkpoint: seeded random weights"
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --random-init (default 0)")
    p.add_argument("--force", action="store_true", help="replace an existing bundle folder")
    p.add_argument(
        "--geometry",
        choices=("eventad", "dagr"),
        default="eventad",
        help="sensor/image size when inferring the config: eventad = 213x160 (EventAD's DSEC "
        "loader, default), dagr = 320x215 (DAGr's own loader)",
    )
    p.add_argument(
        "--parity-rtol",
        type=float,
        default=None,
        help="parity gate: max|ours-ref| <= atol + rtol*max|ref| per output vs float64 torch "
        "(default 1024 x float32 eps = 1.22e-4)",
    )
    p.add_argument(
        "--parity-atol",
        type=float,
        default=None,
        help="parity gate absolute floor (default 8 x float32 eps = 9.5e-7)",
    )


def _config(args: argparse.Namespace, log) -> tuple[object, object, dict | None]:
    """(config, checkpoint or None, config report) for the command line."""
    from eventad.export.checkpoint import open_checkpoint
    from eventad.export.config_infer import compare, infer_config
    from eventad.runtime.core.config import load_config
    from eventad.runtime.core.errors import InputError

    if args.checkpoint is None:
        if args.config is None:
            raise InputError("--config", "--random-init needs --config (nothing to infer from)")
        return load_config(args.config), None, None
    ckpt = open_checkpoint(args.checkpoint)
    inferred = infer_config(
        ckpt.obj, ckpt.layout, ckpt.our_state(), geometry=args.geometry, source=args.checkpoint
    )
    report = {"inferred": inferred.to_dict(), "given": args.config, "disagreements": []}
    for note in inferred.notes:
        log(f"note: {note}")
    if args.config is None:
        log(
            f"config inferred from {args.checkpoint}: '{inferred.config.name}'"
            + (f" (= {', '.join(inferred.matches)})" if inferred.matches else "")
        )
        return inferred.config, ckpt, report
    cfg = load_config(args.config)
    diff = compare(inferred, cfg)
    report["disagreements"] = diff
    for d in diff:
        log(
            f"config '{cfg.name}' overrides {d['key']}: checkpoint {d['checkpoint']!r} "
            f"({d['source']}) -> {d['config']!r}"
        )
    return cfg, ckpt, report


def run(args: argparse.Namespace) -> dict:
    from eventad.runtime.core.errors import InputError, require_module

    if (args.checkpoint is None) == (not args.random_init):
        raise InputError("--random-init", "give either a CHECKPOINT or --random-init (not both)")
    for name in ("parity_rtol", "parity_atol"):
        v = getattr(args, name)
        if v is not None and not v >= 0:
            raise InputError(f"--{name.replace('_', '-')}", "", expected=">= 0", got=v)
    require_module("torch", "export")
    require_module("onnx", "export")
    from eventad.export.exporter import PARITY_ATOL, PARITY_RTOL, export_bundle

    quiet = args.json or args.quiet  # progress lines only; warnings below go out regardless
    log = (lambda s: None) if quiet else (lambda s: print(s, file=sys.stderr))
    cfg, ckpt, config_report = _config(args, log)
    manifest = export_bundle(
        cfg,
        args.out,
        checkpoint=ckpt,
        seed=args.seed if args.random_init else None,
        overwrite=args.force,
        log=log,
        parity_rtol=PARITY_RTOL if args.parity_rtol is None else args.parity_rtol,
        parity_atol=PARITY_ATOL if args.parity_atol is None else args.parity_atol,
        config_report=config_report,
    )
    warnings = []
    missing = (manifest.get("source") or {}).get("load_report", {}).get("missing", [])
    if any(str(k).startswith("anomaly.") for k in missing):
        warnings.append(
            "the checkpoint has no anomaly head (a DAGr detector checkpoint?): the head keeps "
            "its initialisation, so the bundle's risk scores are meaningless until it is trained"
        )
    for w in warnings:  # in every output mode: a script must not miss it
        print(f"eventad export: warning: {w}", file=sys.stderr)
    return {
        "bundle": str(args.out),
        "config": cfg.name,
        "warnings": warnings,
        "config_report": config_report,
        "parity": manifest["parity"],
        "parity_gate": manifest.get("parity_gate"),
        "macs": manifest["macs"],
        "files": manifest["files"],
        "source": manifest["source"],
        "export_seconds": round(manifest["export_seconds"], 2),
    }


def format_human(r: dict) -> str:
    lines = [f"bundle {r['bundle']} (config {r['config']}, {r['export_seconds']} s)"]
    gate = r.get("parity_gate") or {}
    if gate:
        lines.append(
            f"  parity vs float64 torch: max|err| <= {gate['atol']:.2g} + "
            f"{gate['rtol']:.2g} x max|ref| per output"
        )
        lines += [
            f"    {name:18s} {o['max_abs_error']:.2e} <= {o['bound']:.2e}"
            for name, o in gate["outputs"].items()
        ]
    else:
        lines += [f"  parity {k:6s} max abs error {v:.2e}" for k, v in r["parity"].items()]
    rep = r.get("config_report") or {}
    for d in rep.get("disagreements", []):
        lines.append(f"  override {d['key']}: checkpoint {d['checkpoint']} -> {d['config']}")
    lines += [
        f"  {name:10s} {f['size'] / 1e6:8.2f} MB  sha256 {f['sha256'][:16]}"
        for name, f in r["files"].items()
    ]
    lines.append(
        f"  MACs: cnn {r['macs']['cnn_per_frame'] / 1e6:.1f} M/frame, "
        f"head {r['macs']['head_per_object'] / 1e6:.2f} M/object"
    )
    return "\n".join(lines)
