"""CLI robustness (issue 11.4 and 11.6): every command that reads a bundle verifies it first
through the one opening path; with --json every failure prints one JSON error object."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError, MissingExtraError
from tests._bundles import write_bundle

ERROR_KEYS = {"message", "source", "field", "exit_code"}


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


CORRUPTIONS = {
    "flipped byte": (_flip, "sha256", "checksum mismatch"),
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:-1]), "size", "size differs"),
    "missing": (lambda p: p.unlink(), None, "listed in the manifest but missing"),
}


def _commands(b: Path, tmp: Path) -> dict[str, list[str]]:
    """Every command that opens a user-given bundle; the other inputs are deliberately absent,
    so a command that read anything before verifying the bundle would name another file."""
    return {
        "profile": ["profile", str(b), "--chip", "paper-orin"],
        "profile calibrate": ["profile", "calibrate", "--out", str(tmp / "h.toml"), "--quick"]
        + ["--bundle", str(b)],
        "run": ["run", str(b), str(tmp / "absent.npz")],
        "eval": ["eval", str(b), "--data", str(tmp / "absent-data")],
        "quantize": ["quantize", str(b), "--calib", str(tmp / "absent"), "--out", str(tmp / "q")],
        "info": ["info", str(b)],
    }


def _run(capsys, argv: list[str]) -> tuple[int, str, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture
def bundle(tmp_path) -> Path:
    return write_bundle(tmp_path / "bundle")


def test_intact_bundle_is_accepted(bundle, tmp_path, capsys):
    """Control: the same commands pass verification on the intact placeholder bundle."""
    code, out, _ = _run(capsys, ["profile", str(bundle), "--chip", "paper-orin"])
    assert code == 0 and "verdict" in out
    code, out, _ = _run(capsys, ["info", str(bundle)])
    assert code == 0 and "verified" in out


@pytest.mark.parametrize("command", list(_commands(Path("b"), Path("t"))))
@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_every_bundle_command_refuses_a_corrupt_file(bundle, tmp_path, capsys, command, corruption):
    damage, field, text = CORRUPTIONS[corruption]
    damage(bundle / "cnn.onnx")
    argv = _commands(bundle, tmp_path)[command]
    code, out, err = _run(capsys, argv)
    assert code == 2, err
    assert out == ""  # no capacity table, no summary for a bundle that cannot run
    (line,) = err.strip().splitlines()[-1:]
    assert f"{bundle / 'cnn.onnx'}" in line and text in line, line
    code, out, err = _run(capsys, [*argv, "--json"])
    e = json.loads(out)["error"]
    assert code == 2 and set(e) == ERROR_KEYS and e["exit_code"] == 2
    assert Path(e["source"]) == bundle / "cnn.onnx" and e["field"] == field
    assert not (tmp_path / "q").exists() and not (tmp_path / "h.toml").exists()


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m["files"].pop("graph.npz"), "files.graph.npz"),
        (lambda m: m["files"]["cnn.onnx"].update(sha256="abc"), "files.cnn.onnx.sha256"),
        (lambda m: m.update(parity=[1, 2]), "parity"),
    ],
)
def test_profile_refuses_a_bad_manifest(bundle, capsys, edit, field):
    mpath = bundle / "manifest.json"
    m = json.loads(mpath.read_text())
    edit(m)
    mpath.write_text(json.dumps(m))
    code, out, err = _run(capsys, ["profile", str(bundle), "--json"])
    e = json.loads(out)["error"]
    assert code == 2 and Path(e["source"]) == mpath and e["field"] == field, err


# --------------------------------------------------------------------------- --json errors


def test_input_error_as_json(tmp_path, capsys):
    missing = tmp_path / "missing.dat"
    code, out, err = _run(capsys, ["info", str(missing), "--json"])
    assert code == 2
    (obj_line,) = out.splitlines()  # exactly one JSON object
    e = json.loads(obj_line)["error"]
    assert set(e) == ERROR_KEYS
    assert e == {
        "message": f"{missing}: no such file or folder",
        "source": str(missing),
        "field": None,
        "exit_code": 2,
    }
    assert err.strip() == f"eventad info: error: {e['message']}"
    code, out, err = _run(capsys, ["info", str(missing)])  # without --json: stdout stays empty
    assert code == 2 and out == "" and str(missing) in err


@pytest.mark.parametrize(
    ("argv", "field", "text"),
    [
        (["run", "B", "IN", "--fps", "fast"], "--fps", "invalid float value"),
        (["nope"], "COMMAND", "invalid choice"),
        (["info"], "usage", "required: file"),
        (["info", "x", "--bogus"], "usage", "unrecognized arguments: --bogus"),
    ],
)
def test_usage_error_as_json(capsys, argv, field, text):
    code, out, err = _run(capsys, [*argv, "--json"])
    e = json.loads(out)["error"]
    assert code == 2 and e["exit_code"] == 2 and e["field"] == field and text in e["message"]
    assert e["message"] in err
    code, out, _ = _run(capsys, argv)
    assert code == 2 and out == ""


def test_no_command_as_json(capsys):
    code, out, _ = _run(capsys, [])
    assert code == 2 and out == ""
    code, out, _ = _run(capsys, ["--json"])
    assert code == 2 and json.loads(out)["error"]["exit_code"] == 2


@pytest.mark.parametrize(
    ("exc", "code", "source", "field"),
    [
        (RuntimeError("boom"), 1, None, None),
        (MissingExtraError("matplotlib", "report"), 2, None, None),
        (InputError("--x", "bad", field="f"), 2, "--x", "f"),
        (KeyboardInterrupt(), 130, None, None),
    ],
)
def test_every_failure_kind_as_json(monkeypatch, capsys, exc, code, source, field):
    from eventad.commands import info

    def fail(args):
        raise exc

    monkeypatch.setattr(info, "run", fail)
    rc, out, err = _run(capsys, ["info", "whatever", "--json"])
    e = json.loads(out)["error"]
    assert rc == code == e["exit_code"]
    assert (e["source"], e["field"]) == (source, field)
    if code == 1:
        assert "boom" in e["message"] and "Traceback" in err  # internal: traceback on stderr


def test_json_error_through_a_real_process(tmp_path):
    """What a script sees: rc 2, one JSON line on stdout, one message line on stderr."""
    b = write_bundle(tmp_path / "b")
    _flip(b / "graph.npz")
    proc = subprocess.run(
        [sys.executable, "-m", "eventad", "profile", str(b), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    (line,) = proc.stdout.splitlines()
    e = json.loads(line)["error"]
    assert Path(e["source"]) == b / "graph.npz" and e["field"] == "sha256"
    assert proc.stderr.strip().splitlines() == [f"eventad profile: error: {e['message']}"]
