"""Checkpoint layouts: ours, EventAD's and DAGr's key names (shared/reference/model.md) load onto
our modules with a report; shape mismatches and code-executing pickles are refused."""

from __future__ import annotations

import argparse
import pickle

import pytest
import torch

from eventad.export.checkpoint import load_into, save_checkpoint
from eventad.export.model import build_model
from eventad.runtime.config import load_config
from eventad.runtime.errors import InputError


def dagr_name(ours: str) -> str | None:
    """Our key -> the DAGr/EventAD name, written from the layout facts (independent of map_key)."""
    if ours.startswith("image.resnet."):
        return "backbone.net.module." + ours[len("image.resnet.") :]
    if ours.startswith("image.fusion."):
        return "backbone.net.feature_dconv." + ours[len("image.fusion.") :]
    if ours.startswith("image.head."):
        return "head.cnn_head." + ours[len("image.head.") :]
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
    model_dict["dagr_model.backbone.net.output_dconv.0.weight"] = torch.zeros(256, 1024, 1, 1)
    path = tmp_path / "eventad.pth"
    torch.save(
        {"epoch": 3, "model": model_dict, "optimizer": {}, "best_auc": 0.8, "best_ap": 0.5}, path
    )
    target = build_model(load_config("paper"), seed=4)
    report = load_into(target, path)
    assert report.layout == "eventad"
    assert "dagr_model.backbone.net.output_dconv.0.weight" in report.unexpected
    assert all(k.startswith("graph_head.") for k in report.missing)  # only our per-node head
    got = target.state_dict()
    for k in (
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
