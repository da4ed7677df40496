"""Bundle: what export writes, checksum verification, atomic writes, CLI errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest

from eventad.cli import main
from eventad.runtime.core.errors import ChecksumError, InputError
from eventad.runtime.model.bundle import load_bundle
from tests.tolerance import EPS32


def test_manifest_records_parity_and_files(tiny_bundle):
    b = load_bundle(tiny_bundle)
    m = b.manifest
    assert m["format"] == "eventad-bundle" and m["format_version"] == 1
    assert set(m["files"]) == {"cnn.onnx", "head.onnx", "graph.npz", "graph.onnx"}
    assert set(m["parity"]) == {"cnn", "head", "graph", "graph_onnx", "lut"}
    # parity against the float64 reference, per output, under the recorded derived gate
    # (export/parity.py: atol + rtol * max|ref|, rtol = 1024 eps32, atol = 8 eps32)
    gate = m["parity_gate"]
    assert gate["rtol"] == 1024 * EPS32 and gate["atol"] == 8 * EPS32
    outs = gate["outputs"]
    assert {name.split(".")[0] for name in outs} == {"cnn", "head", "graph", "graph_onnx"}
    for name, o in outs.items():
        assert o["ok"] and o["max_abs_error"] <= o["bound"], name
        assert o["bound"] == gate["atol"] + gate["rtol"] * o["max_abs_ref"], name
        assert o["max_abs_ref"] > 0, name  # a non-trivial reference
    for part in ("cnn", "head", "graph", "graph_onnx"):
        worst = max(o["max_abs_error"] for n, o in outs.items() if n.startswith(part + "."))
        assert m["parity"][part] == worst, part
    assert m["precision"] == {
        "cnn.onnx": "fp32",
        "head.onnx": "fp32",
        "graph.npz": "fp32",
        "graph.onnx": "fp32",
    }
    assert b.config.name == "tiny"
    for name in ("cnn.onnx", "head.onnx"):
        onnx.checker.check_model(str(tiny_bundle / name))
    head = onnx.load(str(tiny_bundle / "head.onnx"))
    ops = {n.op_type for n in head.graph.node}
    assert "GRU" not in ops and ops & {"MatMul", "Gemm"} and "Sigmoid" in ops
    dims = [d.dim_param for d in head.graph.input[0].type.tensor_type.shape.dim]
    assert dims[0]  # dynamic object axis
    arrays = b.graph_arrays()
    layers = m["graph"]["layers"]
    assert [layer["name"] for layer in layers] == ["conv1", "layer2", "layer3", "layer4", "layer5"]
    r = layers[0]["lut_radius"]
    assert arrays["conv1.conv_a.lut"].shape == (2 * r + 1, 2 * r + 1, 19, 16)
    assert arrays["conv1.conv_a.lut"].dtype == np.float32
    # each LUT entry is a float64 weight rounded once to float32 (<= eps32 / 2 relative); x2
    lut_max = max(float(np.abs(a).max()) for k, a in arrays.items() if k.endswith(".lut"))
    assert m["parity"]["lut"] <= EPS32 * lut_max


def _copy(bundle, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(bundle, dst)
    return dst


def test_corrupted_file_fails_checksum(tiny_bundle, tmp_path):
    b = _copy(tiny_bundle, tmp_path)
    data = bytearray((b / "graph.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (b / "graph.npz").write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match=r"graph.npz: sha256: checksum mismatch"):
        load_bundle(b)


def test_truncated_and_missing_files(tiny_bundle, tmp_path):
    b = _copy(tiny_bundle, tmp_path)
    (b / "head.onnx").write_bytes((b / "head.onnx").read_bytes()[:100])
    with pytest.raises(ChecksumError, match="head.onnx: size: size differs"):
        load_bundle(b)
    (b / "head.onnx").unlink()
    with pytest.raises(InputError, match="head.onnx: listed in the manifest but missing"):
        load_bundle(b)


def test_manifest_errors(tiny_bundle, tmp_path):
    b = _copy(tiny_bundle, tmp_path)
    m = json.loads((b / "manifest.json").read_text())
    m["format_version"] = 99
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(
        InputError, match="format_version: unsupported bundle version; expected 1, got 99"
    ):
        load_bundle(b)
    (b / "manifest.json").write_text("{")
    with pytest.raises(InputError, match="manifest.json: not valid JSON"):
        load_bundle(b)
    with pytest.raises(InputError, match="no such bundle folder"):
        load_bundle(tmp_path / "absent")


def test_failed_export_leaves_nothing(tmp_path, monkeypatch):
    from eventad.export import exporter
    from eventad.runtime.core.config import load_config

    def broken(*a, **k):
        raise RuntimeError("baking failed")

    monkeypatch.setattr(exporter, "bake_graph", broken)
    out = tmp_path / "b"
    with pytest.raises(RuntimeError):
        exporter.export_bundle(load_config("tiny"), out, seed=0)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temp folder left either


def test_cli_export_errors(tmp_path, capsys):
    assert main(["export", "--config", "tiny", "--out", str(tmp_path / "b")]) == 2
    assert "give either a CHECKPOINT or --random-init" in capsys.readouterr().err
    assert main(["export", "--config", "nope", "--random-init", "--out", str(tmp_path / "b")]) == 2
    assert "no such config file" in capsys.readouterr().err
    assert (
        main(
            [
                "export",
                str(tmp_path / "missing.pt"),
                "--config",
                "tiny",
                "--out",
                str(tmp_path / "b"),
            ]
        )
        == 2
    )
    assert "missing.pt: no such checkpoint file" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_cli_run_rejects_corrupt_bundle(tiny_bundle, tmp_path, capsys):
    b = _copy(tiny_bundle, tmp_path)
    (b / "cnn.onnx").write_bytes(b"junk")
    assert main(["run", str(b), str(tmp_path / "x.npz")]) == 2
    assert "cnn.onnx" in capsys.readouterr().err


# ------------------------------------------------- manifest checks (placeholder bundles, cheap)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m["files"].update({"../evil": m["files"]["cnn.onnx"]}), "files.../evil"),
        (lambda m: m["files"].update({"sub/x": m["files"]["cnn.onnx"]}), "files.sub/x"),
        (lambda m: m["files"]["cnn.onnx"].update(size="3000"), "files.cnn.onnx.size"),
        (lambda m: m["files"]["cnn.onnx"].update(size=True), "files.cnn.onnx.size"),
        (lambda m: m["files"]["head.onnx"].pop("sha256"), "files.head.onnx.sha256"),
        (lambda m: m["files"].update({"graph.npz": "abc"}), "files.graph.npz"),
        (lambda m: m["precision"].update({"other.bin": "fp32"}), "precision.other.bin"),
        (lambda m: m["precision"].update({"cnn.onnx": "int4"}), "precision.cnn.onnx"),
        (lambda m: m.update(graph=None), "graph"),
        (lambda m: m.pop("macs"), "macs"),
        (lambda m: m["config"].pop("graph"), "graph"),
    ],
)
def test_manifest_structure_errors_name_the_field(tmp_path, edit, field):
    from tests._bundles import write_bundle

    b = write_bundle(tmp_path / "b")
    mpath = b / "manifest.json"
    m = json.loads(mpath.read_text())
    edit(m)
    mpath.write_text(json.dumps(m))
    with pytest.raises(InputError) as exc:
        load_bundle(b)
    assert exc.value.field == field and str(mpath) in str(exc.value), str(exc.value)
    assert not isinstance(exc.value, ChecksumError)  # structure is checked before any hashing


def test_unlisted_files_beside_the_manifest_are_allowed(tmp_path):
    from eventad.runtime.model.bundle import is_bundle
    from tests._bundles import write_bundle

    b = write_bundle(tmp_path / "b")
    (b / "quant_report.md").write_text("report")  # written by eventad quantize, not listed
    bundle = load_bundle(b)
    assert bundle.verified and set(bundle.summary()["files"]) == set(bundle.manifest["files"])
    assert is_bundle(b) and not is_bundle(tmp_path) and not is_bundle(b / "cnn.onnx")
