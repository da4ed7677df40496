"""Execution providers (runtime/onnx/sessions.py, `--providers` of run / eval / bench), on CPU:
the fallback order and the exit-2 error naming what onnxruntime reports."""

from __future__ import annotations

import json

import onnxruntime as ort
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import InputError
from eventad.runtime.onnx import sessions
from eventad.runtime.onnx.sessions import (
    CPU,
    ProviderChoice,
    parse_providers,
    resolve_providers,
    set_default_providers,
)

TRT, CUDA = "TensorrtExecutionProvider", "CUDAExecutionProvider"
#: a provider no onnxruntime build has: its absence is certain on every machine
MISSING = "NoSuchExecutionProvider"


@pytest.fixture(autouse=True)
def _reset_default():
    yield
    sessions._default = None


def test_parse_aliases_order_and_duplicates():
    assert parse_providers("tensorrt,cuda,cpu") == (TRT, CUDA, CPU)
    assert parse_providers(" CUDA , cpu,cuda ") == (CUDA, CPU)
    assert parse_providers([CPU]) == (CPU,)
    assert parse_providers(None) == parse_providers("") == (CPU,)
    with pytest.raises(InputError, match=r"--providers: unknown execution provider 'gpu'"):
        parse_providers("gpu,cpu")


def test_a_later_available_provider_is_used_and_said():
    avail = ("AzureExecutionProvider", CPU)
    c = resolve_providers("tensorrt,cuda,cpu", available=avail)
    assert c.used == (CPU,) and c.primary == CPU and c.missing == (TRT, CUDA)
    assert c.note == (
        f"{TRT}, {CUDA} not available (onnxruntime reports: AzureExecutionProvider, {CPU}); "
        f"using {CPU}"
    )
    # every available one is kept, in the requested order (onnxruntime assigns each node to
    # the first that supports it)
    c = resolve_providers("tensorrt,cuda,cpu", available=(CPU, CUDA))
    assert c.used == (CUDA, CPU) and c.primary == CUDA
    assert resolve_providers("cpu", available=avail).note is None


def test_nothing_available_is_an_input_error_naming_onnxruntimes_list():
    with pytest.raises(InputError) as exc:
        resolve_providers("tensorrt,cuda", available=("AzureExecutionProvider", CPU))
    msg = str(exc.value)
    assert exc.value.exit_code == 2 and exc.value.source == "--providers"
    assert f"({TRT}, {CUDA})" in msg and f"AzureExecutionProvider, {CPU}" in msg


def test_real_onnxruntime_list_is_named(tmp_path):
    with pytest.raises(InputError) as exc:
        resolve_providers(MISSING)
    for name in ort.get_available_providers():
        assert name in str(exc.value)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "BUNDLE", "CLIP"],
        ["eval", "BUNDLE", "--data", "DATA"],
        ["bench", "quantize"],
        ["bench", "budget"],
    ],
)
def test_cli_exit_2_names_available_providers(argv, capsys):
    """The providers are resolved before anything is read: a missing one is exit 2 first."""
    code = main([*argv, "--providers", MISSING, "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 2 and out["error"]["exit_code"] == 2
    assert out["error"]["source"] == "--providers"
    for name in ort.get_available_providers():
        assert name in out["error"]["message"]


def test_cli_run_falls_back_and_says_which(tiny_bundle, tmp_path, capsys):
    clip = tmp_path / "clip"
    assert (
        main(
            ["simulate", "--scenario", "normal", "--seed", "1", "--frames", "4"]
            + [
                "--out",
                str(clip),
            ]
        )
        == 0
    )
    capsys.readouterr()
    base = ["run", str(tiny_bundle), str(clip), "--json"]
    assert main([*base, "--out", str(tmp_path / "a.jsonl")]) == 0
    a = json.loads(capsys.readouterr().out)
    assert main([*base, "--providers", f"{MISSING},cpu", "--out", str(tmp_path / "b.jsonl")]) == 0
    b = json.loads(capsys.readouterr().out)
    assert a["providers"]["used"] == b["providers"]["used"] == [CPU]
    assert a["providers"]["note"] is None
    assert b["providers"]["note"].startswith(f"{MISSING} not available")
    assert (tmp_path / "a.jsonl").read_text() == (tmp_path / "b.jsonl").read_text()
    # without --json the note goes to stderr
    assert main(base[:-1] + ["--providers", f"{MISSING},cpu"]) == 0
    assert f"providers: {MISSING} not available" in capsys.readouterr().err


def test_default_choice_reaches_sessions(tmp_path):
    c = set_default_providers(f"{MISSING},cpu")
    assert isinstance(c, ProviderChoice) and sessions.default_providers() is c
    set_default_providers(None)
    assert sessions.default_providers().used == (CPU,)
