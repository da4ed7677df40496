"""`eventad verify BUNDLE REFERENCE_DIR`: the bundle stage by stage against recorded outputs."""

from __future__ import annotations

import argparse
from typing import Any

from eventad.commands.graph_engine_arg import add_graph_engine_argument

HELP = "compare a bundle stage by stage with outputs recorded from the training code"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", help="bundle folder written by `eventad export`")
    p.add_argument(
        "reference",
        help="reference folder: meta.json + cnn/graph/objects/head/e2e .npz (docs/verify.md)",
    )
    p.add_argument(
        "--factor",
        type=float,
        default=10.0,
        help="float tolerance = factor x the reference's recorded f32-vs-f64 gap (default 10)",
    )
    p.add_argument(
        "--stage",
        action="append",
        default=None,
        help="run only this stage (repeatable; default: every stage with a reference file)",
    )
    add_graph_engine_argument(p)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from eventad.runtime.core.errors import InputError
    from eventad.runtime.model.bundle import load_bundle
    from eventad.runtime.verify.compare import open_reference, verify_bundle
    from eventad.runtime.verify.stages import STAGES

    if not args.factor > 0:
        raise InputError("--factor", "", expected="> 0", got=args.factor)
    stages = STAGES
    if args.stage:
        unknown = [s for s in args.stage if s not in STAGES]
        if unknown:
            raise InputError("--stage", "", expected=f"one of {', '.join(STAGES)}", got=unknown[0])
        stages = {s: STAGES[s] for s in args.stage}
    bundle = load_bundle(args.bundle)
    ref = open_reference(args.reference)
    result = verify_bundle(
        bundle, ref, factor=args.factor, stages=stages, graph_engine=args.graph_engine
    )
    result["exit_code"] = 0 if result["pass"] else 1
    return result


def format_human(result: dict[str, Any]) -> str:
    lines = [
        f"reference: {result['reference']}  (float tolerance factor {result['factor']:g}, "
        f"graph engine {result.get('graph_engine', 'numba')})"
    ]
    for name, st in result["stages"].items():
        flag = "PASS" if st["pass"] else "FAIL"
        lines.append(f"{flag}  {name:16s} max_abs {st['max_abs']:.3g}  max_rel {st['max_rel']:.3g}")
        if st.get("error"):
            lines.append(f"      error: {st['error']}")
        for cname, c in st["checks"].items():
            if not c["pass"]:
                extra = f" ({c['detail']})" if c.get("detail") else ""
                lines.append(
                    f"      {cname}: max_abs {c['max_abs']:.3g} > tolerance {c['tolerance']:.3g}{extra}"
                )
    lines.append("verify: " + ("every stage passes" if result["pass"] else "FAILED"))
    return "\n".join(lines)
