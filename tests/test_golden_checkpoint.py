"""The two published checkpoint layouts, written exactly as layout.json records them, load
without executing code, infer the right config and land every tensor unchanged.

The files are written here (torch.save of real objects: an AdamW state dict, a LambdaLR state
dict holding ``functools.partial(dagr.utils.learning_rate_scheduler._yolox_warm_cos_lr, ...)``,
``numpy.float64`` learning rates, an ``argparse.Namespace`` with ``PosixPath`` values) from the
fixture README's splitmix64 weights. The DAGr stand-in module exists only while writing.
"""

from __future__ import annotations

import argparse
import functools
import pathlib

import numpy as np
import pytest
import torch

from eventad.export.checkpoint import ignore_reason, load_into, map_key, open_checkpoint
from eventad.export.config_infer import architecture, compare, infer_config
from eventad.export.model import build_model
from eventad.export.unpickle import is_opaque
from eventad.runtime.core.config import load_config
from tests.golden import GOLDEN, dagr_state_dict, golden_state_dict, layout
from tests.golden_ckpt import (
    LR_MODULE,
    decode,
    pickle_globals,
    write_dagr,
    write_eventad,
)

pytestmark = pytest.mark.skipif(GOLDEN is None, reason="shared/golden fixtures not present")


@pytest.fixture(scope="module")
def golden_sd() -> dict[str, np.ndarray]:
    return golden_state_dict(0)


@pytest.fixture(scope="module")
def files(golden_sd, tmp_path_factory):
    d = tmp_path_factory.mktemp("golden_ckpt")
    ev, dg = d / "latest_checkpoint.pth", d / "dagr_s_50.pth"
    write_eventad(ev, golden_sd)
    spec = layout()["dagr_checkpoint"]
    write_dagr(dg, dagr_state_dict(golden_sd), spec["args"], spec["optimizer"]["n_params"])
    return {"eventad": ev, "dagr": dg}


def test_writer_reproduces_the_recorded_pickle_globals(files):
    """Our writer emits exactly the globals layout.json recorded for both layouts."""
    assert pickle_globals(files["eventad"]) == set(layout()["eventad_checkpoint"]["pickle_globals"])
    want = set(layout()["dagr_checkpoint"]["make_ckpt_pickle_globals"])
    assert pickle_globals(files["dagr"]) == want


def _expected_ignored(names) -> set[str]:
    """Checkpoint tensors the published forward never uses, written from the README facts."""
    unused = ("backbone.net.module.fc.", "fusion_module.attention.", "head.stems.")
    unused += ("head.cls_convs.", "head.reg_convs.", "head.cls_preds.", "head.reg_preds.")
    unused += ("head.obj_preds.",)
    out = set()
    for n in names:
        bare = n.removeprefix("dagr_model.")
        if n.endswith((".kernel_size", ".is_open_spline")) or bare.startswith(unused):
            out.add(n)
    return out


@pytest.mark.parametrize("which", ["eventad", "dagr"])
def test_golden_layout_loads_infers_paper_and_matches_every_tensor(files, golden_sd, which):
    ckpt = open_checkpoint(files[which])
    assert ckpt.layout == which
    inf = infer_config(ckpt.obj, ckpt.layout, ckpt.our_state(), source=str(ckpt.path))
    paper = load_config("paper")
    assert architecture(inf.config) == architecture(paper)
    assert inf.config.name == "paper" and set(inf.matches) == {"paper", "dagr-s"}
    assert not inf.notes and not compare(inf, paper)
    model = build_model(paper, seed=7)
    report = load_into(model, ckpt)
    assert report.unexpected == [] and report.mismatched == []
    raw = golden_sd if which == "eventad" else dagr_state_dict(golden_sd)
    assert set(report.ignored) >= _expected_ignored(raw)
    tensors_ignored = {k for k in report.ignored if k in raw}
    assert tensors_ignored == _expected_ignored(raw)
    got = model.state_dict()
    for name, value in raw.items():
        if name in tensors_ignored:
            continue
        ours = map_key(name, ckpt.layout)
        assert ours in got, name
        assert torch.equal(got[ours], torch.from_numpy(value)), name  # bit-identical
    assert len(report.matched) == len(raw) - len(tensors_ignored)
    if which == "eventad":
        assert report.missing == []
        assert report.opaque_globals == []
        assert set(report.ignored) - set(raw) == {"epoch", "optimizer", "best_auc", "best_ap"}
    else:  # a detector checkpoint: no anomaly head inside
        assert report.missing and all(m.startswith("anomaly.") for m in report.missing)
        heads = {f"anomaly.{k}" for k in golden_sd if not k.startswith("dagr_model.")}
        heads -= {k for k in heads if ".attention." in k}
        assert set(report.missing) == heads
        assert report.opaque_globals == [f"{LR_MODULE}._yolox_warm_cos_lr"]
        assert {"optimizer", "scheduler", "ema_updates", "epoch", "args", "model"} <= set(
            report.ignored
        )


def test_dagr_file_non_tensor_contents(files):
    """args, scheduler (partial of an inert placeholder), numpy float64 lrs, optimizer."""
    obj = open_checkpoint(files["dagr"]).obj
    spec = layout()["dagr_checkpoint"]
    args = obj["args"]
    assert isinstance(args, argparse.Namespace)
    assert args.config == pathlib.PosixPath("config/dagr-s-dsec.yaml")
    assert isinstance(args.dataset_directory, pathlib.PosixPath)
    assert vars(args).keys() == spec["args"].keys()
    sched = obj["scheduler"]
    lr = sched["lr_lambdas"][0]["lr_func"]
    assert isinstance(lr, functools.partial) and is_opaque(lr.func)
    assert lr.func.name == f"{LR_MODULE}._yolox_warm_cos_lr"
    assert list(lr.args) == spec["scheduler"]["lr_lambdas"][0]["lr_func"]["args"]
    assert type(sched["base_lrs"][0]) is np.float64
    assert sched["base_lrs"][0] == spec["scheduler"]["base_lrs"][0]["value"]
    group = obj["optimizer"]["param_groups"][0]
    assert type(group["initial_lr"]) is np.float64 and group["betas"] == (0.9, 0.999)
    assert (obj["ema_updates"], obj["epoch"]) == (400000, 50)
    with pytest.raises(Exception, match=LR_MODULE):  # the placeholder can never run
        lr(1)


def _dagr_variant_args(variant: str) -> dict:
    """uzh-rpg/dagr config/dagr-{n,l}-dsec.yaml + the readme command's flags (FLAGS())."""
    stem = {"n": 0.25, "s": 0.5, "l": 1}[variant]
    return {
        "config": {"__type__": "pathlib.PosixPath", "value": f"config/dagr-{variant}-dsec.yaml"},
        "use_image": True, "no_events": False, "img_net": "resnet50", "batch_size": 32,
        "task": "detection", "dataset": "dsec", "radius": 0.01, "time_window_us": 1000000,
        "max_neighbors": 16, "n_nodes": 50000, "activation": "relu", "edge_attr_dim": 2,
        "aggr": "sum", "kernel_size": 5, "pooling_aggr": "max", "base_width": 0.5,
        "after_pool_width": 1, "net_stem_width": stem, "yolo_stem_width": stem,
        "num_scales": 2, "pooling_dim_at_output": "5x7", "l_r": 0.0002,
    }  # fmt: skip


def _to_dagr_names(sd: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """Our keys -> DAGr names, from the layout facts (independent of map_key)."""
    out = {}
    for k, v in sd.items():
        if k.startswith("anomaly."):
            continue
        for ours, theirs in (
            ("image.resnet.", "backbone.net.module."),
            ("image.fusion.", "backbone.net.feature_dconv."),
            ("image.output_dconv.", "backbone.net.output_dconv."),
            ("image.head.", "head.cnn_head."),
            ("graph_head.", "head."),
            ("graph.", "backbone."),
        ):
            if k.startswith(ours):
                name = theirs + k[len(ours) :]
                break
        else:  # pragma: no cover
            raise AssertionError(k)
        if not k.startswith("image."):
            name = name.replace(".norm_skip.", ".norm_skip.module.").replace(
                ".norm.", ".norm.module."
            )
            name = name.replace("conv_block2.lin.", "conv_block2.lin.mlp.")
        out[name] = v.numpy()
    return out


@pytest.mark.parametrize("variant", ["n", "l"])
def test_dagr_variant_infers_its_config(tmp_path, variant):
    cfg = load_config(f"dagr-{variant}")
    model = build_model(cfg, seed=11)
    ema = _to_dagr_names(model.state_dict())
    w = cfg.graph.widths[-1]  # GNNHead's unused YOLOX parts and the spline buffers
    ema["head.stems.0.conv.weight"] = np.zeros((int(256 * {"n": 0.25, "l": 1}[variant]), w // 2))
    ema["backbone.layer2.conv_block1.conv.kernel_size"] = np.array([5, 5])
    ema["backbone.layer2.conv_block1.conv.is_open_spline"] = np.array([1, 1], np.uint8)
    path = tmp_path / f"dagr_{variant}.pth"
    write_dagr(path, ema, _dagr_variant_args(variant), n_params=len(ema))
    ckpt = open_checkpoint(path)
    inf = infer_config(ckpt.obj, ckpt.layout, ckpt.our_state())
    assert inf.config.name == f"dagr-{variant}" and inf.matches == [f"dagr-{variant}"]
    assert inf.sources["graph.widths"].startswith("args.") and not inf.notes  # shapes agree
    assert architecture(inf.config) == architecture(cfg)
    target = build_model(inf.config, seed=12)
    report = load_into(target, ckpt)
    assert report.unexpected == [] and len(report.ignored) >= 3
    for k, v in model.state_dict().items():
        if not k.startswith("anomaly."):
            assert torch.equal(target.state_dict()[k], v), k
    # --config overrides: every disagreeing key is reported with the checkpoint's value
    diff = {d["key"]: d for d in compare(inf, load_config("paper"))}
    assert diff["graph.widths"]["checkpoint"] == list(cfg.graph.widths)
    assert diff["graph.widths"]["config"] == [1, 16, 64, 64, 64, 64]
    assert "detection.graph_width" in diff and "sensor.width" not in diff


def test_args_only_and_args_vs_shapes(golden_sd):
    """Without tensors the args decide; where they disagree with shapes, shapes win + a note."""
    args = argparse.Namespace(**decode_args(_dagr_variant_args("l")))
    inf = infer_config({"args": args}, "dagr", {})
    assert inf.config.graph.widths == (1, 16, 64, 128, 128, 128)
    assert inf.sources["graph.widths"] == "args.base_width/after_pool_width/net_stem_width"
    args.img_net = "resnet18"
    state = {"image.resnet.layer1.0.conv3.weight": torch.zeros(256, 64, 1, 1)}
    inf = infer_config({"args": args}, "dagr", state)
    assert inf.config.image.arch == "resnet50" and any("image.arch" in n for n in inf.notes)
    geo = infer_config({"args": args}, "dagr", {}, geometry="dagr").config
    assert (geo.sensor.width, geo.sensor.height) == (320, 215)
    assert (geo.image.input_width, geo.image.input_height) == (320, 215)


def decode_args(a: dict) -> dict:
    return {k: decode(v) for k, v in a.items()}


def test_unused_prefixes_are_reported_as_ignored():
    assert ignore_reason("dagr_model.head.stems.0.conv.weight").startswith("ignored (unused")
    assert ignore_reason("fusion_module.attention.in_proj_weight").startswith("ignored (unused")
    assert ignore_reason("head.cnn_head.stems.0.conv.weight") is None  # used: the CNN head
    assert ignore_reason("head.stem1.conv.weight") is None
