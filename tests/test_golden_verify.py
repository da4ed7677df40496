"""`eventad verify` against the outputs recorded from the published code (shared/golden).

Checkpoints in both published layouts (written from layout.json by the fixture README's weight
generator, tests/golden_ckpt.py) export without ``--config``; the EventAD file's bundle then
passes every stage of seed0: structure exactly, floats within 10x the reference's own recorded
float32-vs-float64 gap (runtime/verify/compare.py). A perturbed reference fails (exit 1) on the stage
it touches; a malformed one is bad input (exit 2).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from eventad.cli import main
from tests.golden import GOLDEN, dagr_state_dict, golden_state_dict, layout
from tests.golden_ckpt import write_dagr, write_eventad

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")

SEED0 = None if GOLDEN is None else GOLDEN / "seed0"
ALL_STAGES = {"preprocess", "cnn", "graph_structure", "graph_layers", "objects", "head", "e2e"}
HEAD_FREE = {"preprocess", "cnn", "graph_structure", "graph_layers", "objects"}


def _json(capsys) -> dict:
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, out
    return json.loads(out[0])


@pytest.fixture(scope="module")
def golden_sd():
    return golden_state_dict(0)


@pytest.fixture(scope="module")
def eventad_bundle(golden_sd, tmp_path_factory):
    d = tmp_path_factory.mktemp("golden_verify")
    ckpt = d / "latest_checkpoint.pth"
    write_eventad(ckpt, golden_sd)
    assert main(["export", str(ckpt), "--out", str(d / "bundle"), "--json"]) == 0
    return d / "bundle"


def test_eventad_checkpoint_exports_without_config_and_verifies(eventad_bundle, capsys):
    capsys.readouterr()
    rc = main(["verify", str(eventad_bundle), str(SEED0), "--json"])
    result = _json(capsys)
    assert rc == 0 and result["pass"] is True and result["exit_code"] == 0
    assert set(result["stages"]) == ALL_STAGES
    for name, stage in result["stages"].items():
        assert stage["pass"], (name, stage)
    manifest = json.loads((eventad_bundle / "manifest.json").read_text())
    assert manifest["config"]["name"] == "paper"  # inferred, never given
    # structural checks are exact: zero differing elements
    for check in result["stages"]["graph_structure"]["checks"].values():
        assert check["max_abs"] == 0
    assert result["stages"]["head"]["checks"]["obj_track_id"]["max_abs"] == 0


def test_graph_onnx_engine_verifies_every_stage(eventad_bundle, capsys):
    """The features on graph.onnx (onnxruntime CPU) pass every stage of seed0 as numba does."""
    capsys.readouterr()
    rc = main(["verify", str(eventad_bundle), str(SEED0), "--graph-engine", "onnx", "--json"])
    result = _json(capsys)
    assert rc == 0 and result["pass"] is True and result["graph_engine"] == "onnx"
    assert set(result["stages"]) == ALL_STAGES
    for name, stage in result["stages"].items():
        assert stage["pass"], (name, stage)


def test_dagr_checkpoint_exports_without_config(golden_sd, tmp_path, capsys):
    """DAGr's Checkpointer file (args, scheduler partial, numpy lrs) exports with exit 0; it has
    no anomaly head, so the stages before the head verify and the head is reported missing."""
    spec = layout()["dagr_checkpoint"]
    ckpt = tmp_path / "dagr_s_50.pth"
    write_dagr(ckpt, dagr_state_dict(golden_sd), spec["args"], spec["optimizer"]["n_params"])
    bundle = tmp_path / "bundle"
    capsys.readouterr()
    assert main(["export", str(ckpt), "--out", str(bundle), "--json"]) == 0
    captured = capsys.readouterr()
    exported = json.loads(captured.out)
    assert "warning: the checkpoint has no anomaly head" in captured.err
    assert "anomaly." in json.dumps(exported["source"]["load_report"]["missing"])  # said
    assert any("no anomaly head" in w for w in exported["warnings"])
    args = ["verify", str(bundle), str(SEED0), "--json"]
    for stage in sorted(HEAD_FREE):
        args += ["--stage", stage]
    assert main(args) == 0
    result = _json(capsys)
    assert set(result["stages"]) == HEAD_FREE and result["pass"]


def _copy_reference(tmp_path, names=("graph", "head")):
    ref = tmp_path / "ref"
    ref.mkdir()
    shutil.copy(SEED0 / "meta.json", ref / "meta.json")
    for n in names:
        shutil.copy(SEED0 / f"{n}.npz", ref / f"{n}.npz")
    return ref


def _rewrite(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v(arrays[k])
    np.savez_compressed(path, **arrays)


def _flip_edge(e: np.ndarray) -> np.ndarray:
    e = e.copy()
    e[0, 1000] = (e[0, 1000] + 7) % (e.max() + 1)
    return e


def test_perturbed_reference_fails_on_its_stage(eventad_bundle, tmp_path, capsys):
    ref = _copy_reference(tmp_path)
    _rewrite(ref / "graph.npz", edge_index=_flip_edge)
    _rewrite(
        ref / "head.npz",
        logits=lambda a: a + np.float32(1e-3) * (np.arange(a.size) == 5).reshape(a.shape),
    )
    capsys.readouterr()
    rc = main(["verify", str(eventad_bundle), str(ref), "--json"])
    result = _json(capsys)
    assert rc == 1 and result["pass"] is False
    edges = result["stages"]["graph_structure"]["checks"]["edges"]
    assert not edges["pass"] and "missing 1, extra 1" in edges["detail"]
    logits = result["stages"]["head"]["checks"]["logits"]
    assert not logits["pass"] and logits["max_abs"] == pytest.approx(1e-3, rel=1e-3)
    assert result["stages"]["head"]["checks"]["obj_track_id"]["pass"]


@pytest.mark.parametrize(
    "damage, needle",
    [
        ("no_meta", "meta.json"),
        ("missing_array", "edge_index"),
        ("not_npz", "graph.npz"),
        ("empty", "no reference arrays"),
    ],
)
def test_malformed_reference_is_bad_input(eventad_bundle, tmp_path, capsys, damage, needle):
    ref = _copy_reference(tmp_path, names=("graph",))
    if damage == "no_meta":
        (ref / "meta.json").unlink()
    elif damage == "missing_array":
        _rewrite(ref / "graph.npz", edge_index=None)
    elif damage == "not_npz":
        (ref / "graph.npz").write_bytes(b"not a zip")
    else:
        (ref / "graph.npz").unlink()
    capsys.readouterr()
    rc = main(["verify", str(eventad_bundle), str(ref), "--json"])
    captured = capsys.readouterr()
    assert rc == 2 and needle in captured.err
    assert json.loads(captured.out)["error"]["exit_code"] == 2
