"""The `eventad` command line.

Each subcommand is a module in ``eventad/commands/`` with ``HELP`` (one line),
``add_arguments(parser)``, ``run(args) -> dict`` and optionally ``format_human(result) -> str``.
Modules stay light to import; heavy imports (torch, onnxruntime) happen inside ``run``.

Exit codes: 0 success, 2 bad input or usage (one message on stderr), 1 internal error.
``--json`` prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import traceback
from collections.abc import Sequence

from eventad import __version__
from eventad.runtime.errors import EventADError

# name -> module; order is the order shown by --help
COMMANDS: dict[str, str] = {
    "demo": "eventad.commands.demo",
    "simulate": "eventad.commands.simulate",
    "export": "eventad.commands.export",
    "run": "eventad.commands.run",
    "profile": "eventad.commands.profile",
    "info": "eventad.commands.info",
    "convert": "eventad.commands.convert",
    "v2e": "eventad.commands.v2e",
    "quantize": "eventad.commands.quantize",
    "train": "eventad.commands.train",
    "eval": "eventad.commands.eval",
    "report": "eventad.commands.report",
    "bench": "eventad.commands.bench",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _available() -> dict[str, object]:
    mods = {}
    for name, modname in COMMANDS.items():
        try:
            mods[name] = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="eventad", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"eventad-deploy {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, mod in _available().items():
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        p.set_defaults(_module=mod)
    return parser


def _default_human(result: dict) -> str:
    return "\n".join(f"{k}: {v}" for k, v in result.items())


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    mod = args._module
    try:
        result = mod.run(args)
    except EventADError as exc:
        print(f"eventad {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"eventad {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # internal error: short message, traceback on stderr
        traceback.print_exc(file=sys.stderr)
        print(f"eventad {args.command}: internal error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=None, default=_json_default))
    else:
        fmt = getattr(mod, "format_human", _default_human)
        print(fmt(result))
    return 0


def _json_default(obj: object) -> object:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
