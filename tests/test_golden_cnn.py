"""The image branch against the published code's recorded outputs (shared/golden cnn.npz).

Weights: the fixture README's splitmix64 v1 state dict (seed 0), DAGr's ``backbone.net.*`` and
``head.cnn_head.*`` tensors loaded into our ImageBranch by a name map. Input: the recorded raw
480x640 BGR frame. Tolerances: integer/exact arrays must match exactly; float maps must lie
within 10x the recorded float32-vs-float64 gap of the published code itself (meta.json
``files.cnn.npz.f32_vs_f64``; the README's suggestion for a float32 implementation that sums in
another order).
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from eventad.export.image import ImageBranch
from eventad.runtime.core.config import load_config
from eventad.runtime.model.preprocess import preprocess_image
from tests.golden import GOLDEN, golden_state_dict, load_npz

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")

FACTOR = 10  # x the recorded f32-vs-f64 gap (README "Tolerances observed")
PREFIXES = (  # EventAD key prefix -> our ImageBranch prefix
    ("dagr_model.backbone.net.module.", "resnet."),
    ("dagr_model.backbone.net.feature_dconv.", "fusion."),
    ("dagr_model.backbone.net.output_dconv.", "output_dconv."),
    ("dagr_model.head.cnn_head.", "head."),
)
FLOAT_ARRAYS = (
    *(f"hook_raw.{n}" for n in ("conv1", "layer1", "layer2", "layer3", "layer4")),
    *(f"feat{i}" for i in range(5)),
    "out0",
    "out1",
    "head_in0",
    "head_in1",
    *(f"head.{k}_output{s}" for s in range(2) for k in ("cls", "reg", "obj")),
)


def _gaps() -> dict[str, float]:
    meta = json.loads((GOLDEN / "seed0" / "meta.json").read_text())
    return {k: v["max_abs"] for k, v in meta["files"]["cnn.npz"]["f32_vs_f64"].items()}


@pytest.fixture(scope="module")
def cnn() -> dict[str, np.ndarray]:
    return load_npz("cnn")


@pytest.fixture(scope="module")
def branch() -> ImageBranch:
    cfg = load_config("paper")
    m = ImageBranch(cfg).eval()
    own = m.state_dict()
    mapped = {}
    for key, value in golden_state_dict(0).items():
        for old, new in PREFIXES:
            if key.startswith(old) and (new + key[len(old) :]) in own:
                mapped[new + key[len(old) :]] = torch.from_numpy(value)
    assert sorted(set(own) - set(mapped)) == []  # every parameter comes from the published layout
    m.load_state_dict(mapped, strict=True)
    return m


def test_preprocessing_is_the_published_tensor(cnn) -> None:
    """Exact: the same uint8 frame through OpenCV's INTER_CUBIC (fixed-point integer arithmetic
    for 8-bit images, so the output does not depend on the build: 4.14.0 recorded, 5.x here),
    then one correctly rounded float32 division by 255 and no mean/std."""
    cfg = load_config("paper")
    bgr = cnn["image_raw_u8"]
    resized = cv2.resize(bgr, (213, 160), interpolation=cv2.INTER_CUBIC)
    np.testing.assert_array_equal(resized, cnn["image_resized_u8"])
    rgb = np.ascontiguousarray(bgr[..., ::-1])  # what our frame readers deliver
    x = preprocess_image(rgb, cfg.image)
    assert x.dtype == np.float32 and x.shape == (1, 3, 160, 213)
    np.testing.assert_array_equal(x, cnn["image_input"])
    # the options matter: RGB order or INTER_LINEAR give another tensor
    for change in ({"channel_order": "rgb"}, {"resize": "linear"}):
        other = preprocess_image(rgb, dataclasses.replace(cfg.image, **change))
        assert np.abs(other - cnn["image_input"]).max() > 0.01, change


def test_detection_maps_are_the_published_output_sizes(cnn) -> None:
    assert [list(hw) for hw in load_config("paper").detection_maps] == cnn[
        "head_output_sizes"
    ].tolist()


def test_image_branch_matches_published(cnn, branch: ImageBranch) -> None:
    gaps = _gaps()
    with torch.no_grad():
        got = {k: v.numpy() for k, v in branch.stages(torch.from_numpy(cnn["image_input"])).items()}
    assert set(FLOAT_ARRAYS) <= set(got)
    report = {}
    for name in FLOAT_ARRAYS:
        ref = cnn[name]
        assert got[name].shape == ref.shape, name
        err = float(np.abs(got[name].astype(np.float64) - ref).max())
        report[name] = (err, FACTOR * gaps[name])
        assert err <= FACTOR * gaps[name], (name, err, gaps[name])
    # the comparisons are not vacuous: every map carries signal well above its tolerance
    assert all(np.abs(cnn[n]).max() > 1e3 * tol for n, (_, tol) in report.items())
    # the det outputs the runtime consumes are [reg, obj, cls] of the raw head outputs
    for s in range(2):
        want = np.concatenate([cnn[f"head.{k}_output{s}"] for k in ("reg", "obj", "cls")], 1)
        gap = max(gaps[f"head.{k}_output{s}"] for k in ("reg", "obj", "cls"))
        assert np.abs(got[f"det{s}"] - want).max() <= FACTOR * gap


@pytest.mark.slow
def test_onnx_image_model_matches_published(cnn, branch: ImageBranch, tmp_path) -> None:
    """The exported ONNX (what the runtime runs) against the published outputs, same rule."""
    import onnxruntime as ort

    from eventad.export.onnx_export import export_cnn

    cfg = load_config("paper")
    res = export_cnn(branch, cfg, tmp_path / "cnn.onnx")
    sess = ort.InferenceSession(res["path"], providers=["CPUExecutionProvider"])
    names = list(ImageBranch.output_names)
    out = dict(zip(names, sess.run(names, {"frame": cnn["image_input"]}), strict=True))
    gaps = _gaps()
    for i in range(5):
        assert np.abs(out[f"fusion{i}"] - cnn[f"feat{i}"]).max() <= FACTOR * gaps[f"feat{i}"]
    for s in range(2):
        for k, sl in (("reg", slice(0, 4)), ("obj", slice(4, 5)), ("cls", slice(5, None))):
            name = f"head.{k}_output{s}"
            assert np.abs(out[f"det{s}"][:, sl] - cnn[name]).max() <= FACTOR * gaps[name], name
