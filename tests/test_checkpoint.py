"""Checkpoint layouts: ours, EventAD's and DAGr's key names (shared/reference/model.md) load onto
our modules with a report; shape mismatches and code-executing pickles are refused."""

from __future__ import annotations

import argparse
import functools
import json
import os
import pickle
from importlib import resources

import numpy as np
import pytest
import torch

from eventad.export.checkpoint import load_into, save_checkpoint
from eventad.export.model import build_model
from eventad.export.unpickle import RefusedGlobal, is_opaque, restricted_loads
from eventad.runtime.core.config import load_config
from eventad.runtime.core.errors import InputError


def dagr_name(ours: str) -> str | None:
    """Our key -> the DAGr/EventAD name, written from the layout facts (independent of map_key)."""
    if ours.startswith("image.resnet."):
        return "backbone.net.module." + ours[len("image.resnet.") :]
    if ours.startswith("image.fusion."):
        return "backbone.net.feature_dconv." + ours[len("image.fusion.") :]
    if ours.startswith("image.output_dconv."):
        return "backbone.net.output_dconv." + ours[len("image.output_dconv.") :]
    if ours.startswith("image.head."):
        return "head.cnn_head." + ours[len("image.head.") :]
    if ours.startswith("graph_head."):  # DAGr's spline graph head, mirrored by name
        module, rest = ours[len("graph_head.") :].split(".", 1)
        return f"head.{module}." + rest.replace("norm.", "norm.module.")
    if ours.startswith("graph."):
        stage, rest = ours[len("graph.") :].split(".", 1)
        rest = rest.replace("norm_skip.", "norm_skip.module.")
        rest = rest.replace(".norm.", ".norm.module.")
        rest = rest.replace("conv_block2.lin.", "conv_block2.lin.mlp.")
        return f"backbone.{stage}.{rest}"
    return None


@pytest.fixture(scope="module")
def paper_model():
    return build_model(load_config("paper"), seed=3)


def test_eventad_layout(paper_model, tmp_path):
    sd = paper_model.state_dict()
    model_dict = {}
    for k, v in sd.items():
        if k.startswith("anomaly."):
            model_dict[k[len("anomaly.") :]] = v.clone() + 1.0
        elif (name := dagr_name(k)) is not None:
            model_dict["dagr_model." + name] = v.clone() + 1.0
    # facts from model.md
    assert model_dict["dagr_model.backbone.conv_block1.conv_block1.conv.weight"].shape == (
        25,
        19,
        16,
    )
    assert model_dict["gru_net_event.gru.weight_ih_l0"].shape == (768, 64)
    assert model_dict["gru_net_cor.gru.weight_ih_l0"].shape == (96, 4)
    assert model_dict["soft_attention.weight"].shape == (256, 1)
    assert model_dict["soft_attention_cor.weight"].shape == (32, 1)
    model_dict["dagr_model.backbone.net.module.fc.weight"] = torch.zeros(1000, 2048)
    model_dict["fusion_module.attention.out_proj.bias"] = torch.zeros(256)
    model_dict["dagr_model.head.stems.0.conv.weight"] = torch.zeros(128, 32, 1, 1)
    path = tmp_path / "eventad.pth"
    torch.save(
        {"epoch": 3, "model": model_dict, "optimizer": {}, "best_auc": 0.8, "best_ap": 0.5}, path
    )
    target = build_model(load_config("paper"), seed=4)
    report = load_into(target, path)
    assert report.layout == "eventad"
    assert report.unexpected == [] and report.missing == []
    assert report.ignored["dagr_model.backbone.net.module.fc.weight"].startswith("ignored (unused")
    assert "fusion_module.attention.out_proj.bias" in report.ignored
    assert "dagr_model.head.stems.0.conv.weight" in report.ignored
    assert report.ignored["optimizer"] == "optimizer state"
    got = target.state_dict()
    for k in (
        "image.output_dconv.1.weight",
        "graph_head.stem2.norm.running_var",
        "graph_head.obj_pred1.lin.weight",
        "graph.conv_block1.conv_block1.conv.weight",
        "anomaly.gru_net_event.gru.weight_ih_l0",
        "image.resnet.layer1.0.conv1.weight",
        "graph.layer3.conv_block2.norm_skip.running_mean",
    ):
        torch.testing.assert_close(got[k], sd[k] + 1.0)


def test_dagr_layout_prefers_ema(paper_model, tmp_path):
    sd = paper_model.state_dict()
    ema = {dagr_name(k): v.clone() * 2 for k, v in sd.items() if dagr_name(k)}
    assert "backbone.conv_block1.conv_block1.conv.lin.weight" in ema
    assert "backbone.conv_block1.conv_block1.norm.module.running_mean" in ema
    assert "head.cnn_head.stems.0.conv.weight" in ema
    assert "backbone.net.module.layer1.0.conv1.weight" in ema
    path = tmp_path / "dagr.pth"
    torch.save(
        {
            "ema": ema,
            "ema_updates": 10,
            "model": {},
            "optimizer": {},
            "scheduler": {},
            "epoch": 1,
            "args": argparse.Namespace(radius=0.01),
        },
        path,
    )
    target = build_model(load_config("paper"), seed=4)
    report = load_into(target, path)
    assert report.layout == "dagr" and len(report.matched) == len(ema)
    assert any(k.startswith("anomaly.") for k in report.missing)
    torch.testing.assert_close(
        target.state_dict()["graph.layer5.conv_block2.lin.weight"],
        sd["graph.layer5.conv_block2.lin.weight"] * 2,
    )


def test_shape_mismatch_names_first_keys(paper_model, tmp_path):
    ema = {dagr_name(k): v for k, v in paper_model.state_dict().items() if dagr_name(k)}
    path = tmp_path / "dagr.pth"
    torch.save({"ema": ema}, path)
    tiny = build_model(load_config("tiny"), seed=0)
    with pytest.raises(InputError) as exc:
        load_into(tiny, path)
    msg = str(exc.value)
    assert msg.startswith(str(path)) and "shapes do not fit the config 'tiny'" in msg
    assert "checkpoint [" in msg and "vs model [" in msg


def test_own_format_round_trip_and_config_check(tmp_path):
    cfg = load_config("tiny")
    model = build_model(cfg, seed=5)
    path = tmp_path / "ours.pt"
    save_checkpoint(model, cfg, path, meta={"note": "x"})
    other = build_model(cfg, seed=6)
    report = load_into(other, path)
    assert report.layout == "eventad-deploy" and not report.missing and not report.unexpected
    for k, v in model.state_dict().items():
        torch.testing.assert_close(other.state_dict()[k], v)
    with pytest.raises(InputError, match="another config"):
        load_into(build_model(load_config("paper"), seed=0), path)


class _Evil:
    def __reduce__(self):
        return (print, ("this ran code",))


class _MarkerWriter:
    """A payload that would create a file if unpickling ever called it."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def test_payload_inside_args_cannot_run(paper_model, tmp_path):
    marker = tmp_path / "marker"
    ema = {dagr_name(k): v for k, v in paper_model.state_dict().items() if dagr_name(k)}
    path = tmp_path / "dagr.pth"
    args = argparse.Namespace(radius=0.01, evil=_MarkerWriter(marker))
    torch.save({"ema": ema, "args": args, "epoch": 1}, path)
    with pytest.raises(InputError, match=r"refused to load: unpickling asks to call '(posix|os)"):
        load_into(build_model(load_config("paper"), seed=0), path)
    assert not marker.exists()


def test_missing_anomaly_path_tensor_is_an_error(paper_model, tmp_path):
    sd = paper_model.state_dict()
    model_dict = {"dagr_model." + dagr_name(k): v for k, v in sd.items() if dagr_name(k)}
    model_dict.update({k[len("anomaly.") :]: v for k, v in sd.items() if k.startswith("anomaly.")})
    del model_dict["gru_net_cor.gru.bias_hh_l0"]
    path = tmp_path / "eventad.pth"
    torch.save({"model": model_dict}, path)
    with pytest.raises(InputError, match="anomaly path are missing") as exc:
        load_into(build_model(load_config("paper"), seed=0), path)
    assert "anomaly.gru_net_cor.gru.bias_hh_l0" in str(exc.value)


def test_bad_spline_buffer_is_an_error(paper_model, tmp_path):
    ema = {dagr_name(k): v for k, v in paper_model.state_dict().items() if dagr_name(k)}
    ema["backbone.layer3.conv_block1.conv.kernel_size"] = torch.tensor([3, 3])
    path = tmp_path / "dagr.pth"
    torch.save({"ema": ema}, path)
    with pytest.raises(InputError, match=r"kernel_size: expected \[5, 5\]"):
        load_into(build_model(load_config("paper"), seed=0), path)


def test_numpy1_scalar_name_and_opaque_globals_load():
    """numpy 1.x's 'numpy.core.multiarray.scalar' loads; unknown globals stay inert."""
    data = pickle.dumps({"lr": np.float64(0.25), "f": functools.partial(os.getcwd)}, protocol=2)
    data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert b"numpy.core.multiarray\nscalar" in data
    out = restricted_loads(data)
    assert type(out["lr"]) is np.float64 and out["lr"] == 0.25
    assert is_opaque(out["f"].func) and out["f"].func.name.endswith("getcwd")
    with pytest.raises(RefusedGlobal):
        out["f"]()


def test_code_executing_pickle_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pth"
    with open(path, "wb") as fh:
        torch.save({"model": {"x": _Evil()}}, fh, pickle_module=pickle)
    with pytest.raises(InputError, match="refused to load"):
        load_into(build_model(load_config("tiny"), seed=0), path)
    assert "this ran code" not in capsys.readouterr().out


@pytest.mark.parametrize(
    "content, message",
    [
        (b"not a checkpoint", "not a readable torch checkpoint"),
        (None, "no such checkpoint file"),
    ],
)
def test_bad_files(tmp_path, content, message):
    path = tmp_path / "x.pth"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        load_into(build_model(load_config("tiny"), seed=0), path)


def test_unrecognised_layout(tmp_path):
    path = tmp_path / "x.pth"
    torch.save({"weights": {"a": 1}}, path)
    with pytest.raises(InputError, match="unrecognised checkpoint layout"):
        load_into(build_model(load_config("tiny"), seed=0), path)


def test_export_infers_config_and_reports_overrides(tmp_path, capsys):
    """`eventad export CKPT` without --config uses the checkpoint's config; --config overrides
    are reported per key; the parity gate's per-output figures land in the manifest."""
    from eventad.cli import main

    cfg = load_config("tiny")
    ck = tmp_path / "tiny.pt"
    save_checkpoint(build_model(cfg, seed=2), cfg, ck)
    out = tmp_path / "b"
    assert main(["export", str(ck), "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["config"] == "tiny" and r["config_report"]["inferred"]["matches"] == ["tiny"]
    gate = json.loads((out / "manifest.json").read_text())["parity_gate"]
    assert {"cnn.fusion4", "head.risk", "graph.scale2", "graph.det1"} <= set(gate["outputs"])
    for o in gate["outputs"].values():
        assert o["ok"] and o["max_abs_error"] <= gate["atol"] + gate["rtol"] * o["max_abs_ref"]
    with pytest.raises(InputError, match="another config"):  # our format pins its config
        load_into(build_model(load_config("paper"), seed=0), ck)


def test_config_override_disagreements_per_key(paper_model, tmp_path):
    from eventad.commands.export import _config

    ema = {dagr_name(k): v for k, v in paper_model.state_dict().items() if dagr_name(k)}
    path = tmp_path / "dagr.pth"
    torch.save({"ema": ema, "args": argparse.Namespace(radius=0.01, img_net="resnet50")}, path)
    other = tmp_path / "wide.toml"
    text = resources.files("eventad.runtime.configs").joinpath("paper.toml").read_text()
    other.write_text(text.replace("radius = 0.01", "radius = 0.02").replace("= 0.3", "= 0.1"))
    lines: list[str] = []
    args = argparse.Namespace(checkpoint=str(path), config=str(other), geometry="eventad")
    cfg, ckpt, rep = _config(args, lines.append)
    assert cfg.graph.radius == 0.02 and ckpt.layout == "dagr"
    keys = {d["key"]: d for d in rep["disagreements"]}
    assert set(keys) == {"graph.radius", "anomaly.dropout"}
    assert keys["graph.radius"] == {
        "key": "graph.radius",
        "checkpoint": 0.01,
        "config": 0.02,
        "source": "args.radius",
    }
    assert any("overrides graph.radius" in s for s in lines)


def test_parity_gate_rule_and_failure_message():
    from eventad.export.parity import PARITY_ATOL, PARITY_RTOL, ParityError, ParityReport

    eps = float(np.finfo(np.float32).eps)
    assert 1024 * eps == PARITY_RTOL and 8 * eps == PARITY_ATOL
    ref = np.full((4, 4), 145.0)
    rep = ParityReport(PARITY_RTOL, PARITY_ATOL)
    ok = rep.add("cnn.det0", ref + 145.0 * 1e-6, ref)  # the old fixed 1e-4 failed this
    assert ok.ok and ok.max_abs_error > 1e-4
    bad = rep.add("graph.scale1", ref * (1 + 1e-3), ref)
    assert not bad.ok and bad.bound == pytest.approx(PARITY_ATOL + PARITY_RTOL * 145.0)
    assert not rep.add("head.risk", np.zeros(3), np.zeros(2)).ok  # shape mismatch
    assert not rep.add("head.logits", np.full(2, np.nan), np.zeros(2)).ok  # NaN fails
    with pytest.raises(ParityError) as exc:
        rep.raise_if_failed()
    msg = str(exc.value)
    assert "graph.scale1" in msg and "cnn.det0" not in msg and "--parity-rtol" in msg
    assert "max|ref| 145" in msg
