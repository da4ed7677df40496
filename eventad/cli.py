"""The `eventad` command line.

Each subcommand is a module in ``eventad/commands/`` with ``HELP`` (one line),
``add_arguments(parser)``, ``run(args) -> dict`` and optionally ``format_human(result) -> str``.
Modules stay light to import; heavy imports (torch, onnxruntime) happen inside ``run``.

Exit codes: 0 success, 2 bad input or usage (one message on stderr), 1 internal error.
``--json`` prints one JSON object on stdout; progress goes to stderr (none with ``--quiet``).
Both are every command's flags and go before or after the command's name
(eventad/commands/global_flags.py). With ``--json`` a failure
prints one object too, ``{"error": {"message", "source", "field", "exit_code"}}``, besides the
message on stderr, so scripts never parse stderr.
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
import traceback
from collections.abc import Sequence

from eventad import __version__
from eventad.commands.global_flags import add_global_flags
from eventad.runtime.core.errors import EventADError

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
    "verify": "eventad.commands.verify",
}


class UsageError(Exception):
    """A command line argparse rejects (exit 2); ``prog`` is the (sub)command's name."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (printed by main)
        self.print_usage(sys.stderr)
        raise UsageError(self.prog, message)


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
    add_global_flags(parser, top_level=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, mod in _available().items():
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        add_global_flags(p)
        p.set_defaults(_module=mod)
    return parser


def _default_human(result: dict) -> str:
    return "\n".join(f"{k}: {v}" for k, v in result.items())


def error_object(
    message: str, exit_code: int, source: str | None = None, field: str | None = None
) -> dict[str, dict[str, object]]:
    """The one JSON object a failing command prints on stdout with ``--json``."""
    return {"error": {"message": message, "source": source, "field": field, "exit_code": exit_code}}


def _wants_json(argv: Sequence[str]) -> bool:
    """``--json`` among the options (before a ``--`` end-of-options marker), on either side
    of the command's name: a usage error is reported as JSON too."""
    for a in argv:
        if a == "--":
            return False
        if a == "--json":
            return True
    return False


def _fail(json_out: bool, line: str, err: dict[str, dict[str, object]]) -> int:
    print(line, file=sys.stderr)
    if json_out:
        print(json.dumps(err, default=_json_default), flush=True)
    return int(err["error"]["exit_code"])  # type: ignore[arg-type]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    want_json = _wants_json(argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        msg = f"{exc.prog}: error: {exc}"
        m = re.match(r"argument ([^:]+): ", str(exc))  # argparse names the argument so
        field = m.group(1) if m else "usage"
        return _fail(want_json, msg, error_object(msg, 2, source=exc.prog, field=field))
    if args.command is None:
        parser.print_help(sys.stderr)
        msg = "eventad: error: a COMMAND is required"
        return _fail(want_json, msg, error_object(msg, 2, source="eventad", field="COMMAND"))
    mod = args._module
    name = f"eventad {args.command}"
    try:
        result = mod.run(args)
    except EventADError as exc:
        text = _message(exc, args)
        err = error_object(
            text,
            exc.exit_code,
            source=getattr(exc, "source", None),
            field=getattr(exc, "field", None),
        )
        return _fail(args.json, f"{name}: error: {text}", err)
    except KeyboardInterrupt:
        return _fail(args.json, f"{name}: interrupted", error_object("interrupted", 130))
    except Exception as exc:  # internal error: short message, traceback on stderr
        traceback.print_exc(file=sys.stderr)
        msg = f"internal error: {type(exc).__name__}: {exc}"
        return _fail(args.json, f"{name}: {msg}", error_object(msg, 1))
    if args.json:
        print(json.dumps(result, indent=None, default=_json_default))
    else:
        fmt = getattr(mod, "format_human", _default_human)
        print(fmt(result))
    # a command whose result is a verdict (eventad verify) says so with "exit_code"
    return int(result.get("exit_code", 0)) if isinstance(result, dict) else 0


def _message(exc: EventADError, args: argparse.Namespace) -> str:
    """The error's message for this command: an events file out of time order ends with
    'pass --sort-events', unless the command has no --sort-events (train, quantize): then
    with the way to sort a copy (eventad convert)."""
    from eventad.runtime.core.events import CONVERT_HINT, SORT_HINT

    text = str(exc)
    if getattr(exc, "hint", None) == SORT_HINT and not hasattr(args, "sort_events"):
        return text[: -len(SORT_HINT)] + CONVERT_HINT
    return text


def _json_default(obj: object) -> object:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
