"""The global flags (``--json``, ``--quiet``): every command has them, on either side of its name."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from eventad.cli import build_parser, main
from eventad.commands.global_flags import GLOBAL_FLAGS


def _leaf_parsers(parser: argparse.ArgumentParser, prog: tuple[str, ...] = ()):
    """(command words, parser) of every command (``bench async`` etc. included)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prog, parser
    for sub in subs:
        for name, p in sub.choices.items():
            yield from _leaf_parsers(p, (*prog, name))


def test_every_command_has_every_global_flag():
    leaves = list(_leaf_parsers(build_parser()))
    names = {" ".join(words) for words, _ in leaves}
    assert {"export", "info", "run", "bench budget", "bench async"} <= names
    for words, p in leaves:
        options = {o for a in p._actions for o in a.option_strings}
        assert set(GLOBAL_FLAGS) <= options, " ".join(words)


@pytest.mark.parametrize(
    "words", [["info", "F"], ["export", "C", "--out", "B"], ["bench", "budget"]]
)
def test_global_flags_on_either_side(words):
    parse = build_parser().parse_args
    args = parse(words)
    assert (args.json, args.quiet) == (False, False)
    cmd = words[: 2 if words[0] == "bench" else 1]
    rest = words[len(cmd) :]
    for argv in (
        ["--json", "--quiet", *words],  # before the command
        [*words, "--quiet", "--json"],  # after it
        ["--json", *words, "--quiet"],  # one on each side
        [*cmd[:1], "--quiet", *cmd[1:], *rest, "--json"],  # between bench and its kind
    ):
        args = parse(argv)
        assert (args.json, args.quiet) == (True, True), argv


def test_export_quiet_after_the_command_is_accepted(tmp_path, capsys):
    """The issue's command line: refused before as 'unrecognized arguments: --quiet'."""
    for argv in (
        ["export", str(tmp_path / "no.pt"), "--out", str(tmp_path / "b"), "--quiet"],
        ["--quiet", "export", str(tmp_path / "no.pt"), "--out", str(tmp_path / "b")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "no such checkpoint file" in err and "unrecognized" not in err


def test_json_before_the_command(tmp_path, capsys):
    from eventad.runtime.core.events import EVENT_DTYPE
    from eventad.runtime.io.readers.npz import write_npz

    ev = np.zeros(4, EVENT_DTYPE)
    ev["t"], ev["p"] = [1, 2, 3, 9], 1
    write_npz(tmp_path / "e.npz", ev, width=8, height=8)
    assert main(["--json", "info", str(tmp_path / "e.npz")]) == 0
    before = json.loads(capsys.readouterr().out)
    assert main(["info", str(tmp_path / "e.npz"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == before and before["count"] == 4
    assert main(["--json", "info", str(tmp_path / "none.npz")]) == 2  # a failure: JSON too
    err = json.loads(capsys.readouterr().out)["error"]
    assert err["exit_code"] == 2 and "none.npz" in err["message"]


def test_quiet_before_the_command_silences_progress(tmp_path, capsys):
    argv = ["simulate", "--frames", "3", "--fps", "2", "--width", "64", "--height", "48"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert "3/3" in capsys.readouterr().err  # progress by default
    assert main(["--quiet", *argv, "--out", str(tmp_path / "b")]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "wrote" in out
