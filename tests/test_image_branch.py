"""Image branch: ResNet structure (published parameter counts), map sizes from the conv arithmetic,
DAGr's hooks (conv1 before bn1), output_dconv + nearest resize to the detection maps, key names,
head. Values against the published code: tests/test_golden_cnn.py."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from eventad.export.image import (
    BasicBlock,
    Bottleneck,
    CNNHead,
    ImageBranch,
    ResNet,
    resnet_map_sizes,
)
from eventad.runtime.core.config import load_config
from tests.tolerance import EPS32

# Published parameter counts (torchvision model cards) minus the ImageNet fc layer
RESNET18_TRUNK = 11_689_512 - (512 * 1000 + 1000)
RESNET50_TRUNK = 25_557_032 - (2048 * 1000 + 1000)


def _n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize(
    ("arch", "expected"), [("resnet18", RESNET18_TRUNK), ("resnet50", RESNET50_TRUNK)]
)
def test_resnet_parameter_count_matches_published(arch: str, expected: int) -> None:
    torch.manual_seed(0)
    assert _n_params(ResNet(arch, 64)) == expected


def test_resnet_key_layout_is_torchvision_style() -> None:
    torch.manual_seed(0)
    keys = set(ResNet("resnet50", 64).state_dict())
    for k in (
        "conv1.weight",
        "bn1.running_var",
        "layer1.0.conv3.weight",
        "layer1.0.downsample.0.weight",
        "layer1.0.downsample.1.num_batches_tracked",
        "layer3.5.bn3.bias",
        "layer4.2.conv2.weight",
        "layer4.0.downsample.1.weight",
    ):
        assert k in keys, k
    assert "layer4.3.conv1.weight" not in keys
    assert "layer1.1.downsample.0.weight" not in keys
    keys18 = set(ResNet("resnet18", 64).state_dict())
    assert "layer2.0.downsample.0.weight" in keys18
    assert "layer1.0.downsample.0.weight" not in keys18  # 64 -> 64, stride 1: identity
    assert "layer1.0.conv3.weight" not in keys18


def test_bottleneck_is_v1_5_stride_on_3x3() -> None:
    torch.manual_seed(0)
    r = ResNet("resnet50", 16)
    blk = r.layer2[0]
    assert isinstance(blk, Bottleneck)
    assert blk.conv1.stride == (1, 1) and blk.conv2.stride == (2, 2)
    assert blk.downsample[0].stride == (2, 2)
    assert isinstance(ResNet("resnet18", 16).layer1[0], BasicBlock)


@pytest.mark.parametrize(("h", "w"), [(160, 213), (128, 160), (97, 131), (32, 32)])
def test_map_sizes_follow_the_conv_arithmetic(h: int, w: int) -> None:
    """resnet_map_sizes equals what the convs produce, for sizes that are not multiples of 32."""
    torch.manual_seed(0)
    r = ResNet("resnet18", 8).eval()
    with torch.no_grad():
        got = [tuple(t.shape[-2:]) for t in r(torch.zeros(1, 3, h, w))]
    assert got == resnet_map_sizes(h, w)


def test_paper_map_sizes_are_the_published_ones() -> None:
    # cnn.npz shapes of EventAD at 160 x 213 (shared/golden meta.json): conv1..layer4
    assert resnet_map_sizes(160, 213) == [(80, 107), (40, 54), (20, 27), (10, 14), (5, 7)]


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_image_branch_output_shapes(name: str) -> None:
    cfg = load_config(name)
    torch.manual_seed(0)
    m = ImageBranch(cfg).eval()
    H, W = cfg.image.input_height, cfg.image.input_width
    with torch.no_grad():
        out = m(torch.randn(1, 3, H, W))
    assert len(out) == 7
    widths = cfg.graph.widths
    for i, hw in enumerate(resnet_map_sizes(H, W)):
        assert tuple(out[i].shape) == (1, widths[i + 1], *hw)
    k = 5 + cfg.detection.num_classes
    (gx3, gy3), (gx4, gy4) = cfg.graph.pool_grids[2:]
    assert tuple(out[5].shape) == (1, k, gy3, gx3)  # DAGr's output sizes: the pool3 grid
    assert tuple(out[6].shape) == (1, k, gy4, gx4)  # and the pool4 grid
    assert m.resnet.channels == cfg.image.stage_channels
    assert all(torch.isfinite(o).all() for o in out)


@pytest.mark.parametrize("hook", ["conv", "relu"])
def test_conv1_hook(hook: str) -> None:
    """ "conv" (published): the raw conv1 output before bn1/ReLU; "relu": relu(bn1(conv1))."""
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, image=dataclasses.replace(cfg.image, conv1_hook=hook))
    torch.manual_seed(0)
    m = ImageBranch(cfg).eval()
    x = torch.randn(2, 3, cfg.image.input_height, cfg.image.input_width)
    r = m.resnet
    with torch.no_grad():
        raw = r.conv1(x)
        want = m.fusion[0](raw if hook == "conv" else torch.relu(r.bn1(raw)))
        got = m(x)[0]
        layer1 = r.layer1(r.maxpool(torch.relu(r.bn1(raw))))  # the trunk is the same either way
        got1 = m.stages(x)["hook_raw.layer1"]
    assert torch.equal(got, want)
    assert torch.equal(got1, layer1)


def test_output_dconv_and_nearest_resize_to_detection_maps() -> None:
    """tiny: layer3/4 maps (8x10, 4x5) -> output_dconv -> nearest resize to 10x14 / 5x7.

    Reference: PyTorch's legacy "nearest" picks source index floor(i * in / out) per axis.
    """
    cfg = load_config("tiny")
    torch.manual_seed(0)
    m = ImageBranch(cfg).eval()
    x = torch.randn(1, 3, cfg.image.input_height, cfg.image.input_width)
    with torch.no_grad():
        st = m.stages(x)
        for s in range(2):
            raw = st[f"hook_raw.layer{3 + s}"]
            out = m.output_dconv[s](raw)
            assert torch.equal(st[f"out{s}"], out)
            assert out.shape[1] == cfg.image.output_width
            hh, ww = cfg.detection_maps[s]
            ih, iw = out.shape[-2:]
            rows = [i * ih // hh for i in range(hh)]
            cols = [j * iw // ww for j in range(ww)]
            assert torch.equal(st[f"head_in{s}"], out[:, :, rows][:, :, :, cols])
            cls, reg, obj = m.head.branches([st["head_in0"], st["head_in1"]])[s]
            assert torch.equal(st[f"det{s}"], torch.cat([reg, obj, cls], 1))


def test_no_output_dconv_when_width_is_zero() -> None:
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, image=dataclasses.replace(cfg.image, output_width=0))
    torch.manual_seed(0)
    m = ImageBranch(cfg).eval()
    assert len(m.output_dconv) == 0
    assert m.head.stems[0].conv.in_channels == cfg.image.stage_channels[3]
    with torch.no_grad():
        st = m.stages(torch.randn(1, 3, cfg.image.input_height, cfg.image.input_width))
    assert torch.equal(st["out1"], st["hook_raw.layer4"])


def test_fusion_convs_and_head_key_names() -> None:
    cfg = load_config("paper")
    torch.manual_seed(0)
    sd = ImageBranch(cfg).state_dict()
    assert tuple(sd["fusion.0.weight"].shape) == (16, 64, 1, 1)
    assert tuple(sd["fusion.4.weight"].shape) == (64, 2048, 1, 1)
    assert "fusion.4.bias" in sd
    # DAGr output_dconv: layer3 / layer4 -> 1x1 conv (bias) to 256, then the head's stems
    assert tuple(sd["output_dconv.0.weight"].shape) == (256, 1024, 1, 1)
    assert tuple(sd["output_dconv.1.weight"].shape) == (256, 2048, 1, 1)
    assert tuple(sd["output_dconv.1.bias"].shape) == (256,)
    assert tuple(sd["head.stems.0.conv.weight"].shape) == (256, 256, 1, 1)
    assert tuple(sd["head.stems.1.conv.weight"].shape) == (256, 256, 1, 1)
    assert "head.stems.1.bn.running_mean" in sd
    assert tuple(sd["head.cls_convs.0.1.conv.weight"].shape) == (256, 256, 3, 3)
    assert "head.reg_convs.1.1.bn.weight" in sd
    assert "head.cls_convs.0.2.conv.weight" not in sd  # cnn_convs = 2
    assert tuple(sd["head.cls_preds.1.weight"].shape) == (2, 256, 1, 1)
    assert tuple(sd["head.reg_preds.0.weight"].shape) == (4, 256, 1, 1)
    assert tuple(sd["head.obj_preds.0.bias"].shape) == (1,)


def test_head_output_channel_order_is_reg_obj_cls() -> None:
    torch.manual_seed(0)
    head = CNNHead((8, 16), width=8, num_classes=3, n_convs=1).eval()
    for preds, value in ((head.reg_preds, 1.0), (head.obj_preds, 2.0), (head.cls_preds, 3.0)):
        for conv in preds:
            torch.nn.init.zeros_(conv.weight)
            torch.nn.init.constant_(conv.bias, value)
    with torch.no_grad():
        outs = head([torch.randn(1, 8, 4, 6), torch.randn(1, 16, 2, 3)])
    want = torch.tensor([1, 1, 1, 1, 2, 3, 3, 3], dtype=torch.float32)
    for o, hw in zip(outs, ((4, 6), (2, 3)), strict=True):
        assert tuple(o.shape) == (1, 8, *hw)
        assert torch.equal(o[0, :, 0, 0], want)
        assert torch.equal(o.amax((2, 3)), o.amin((2, 3)))


def test_head_prior_bias() -> None:
    torch.manual_seed(0)
    head = CNNHead((8,), width=8, num_classes=2, n_convs=1)
    p = torch.sigmoid(head.obj_preds[0].bias).item()
    # float32 bias -log(99) (eps32 / 2 x 4.6 absolute) through a float32 sigmoid (~2 roundings):
    # |dp| / p <= (1 - p) x 2.7e-7 + 2 x eps32 / 2, inside 8 eps32 = 9.5e-7
    assert math.isclose(p, 0.01, rel_tol=8 * EPS32)
    cls = torch.sigmoid(head.cls_preds[0].bias)
    assert torch.allclose(cls, torch.full((2,), 0.01), rtol=8 * EPS32, atol=0)


def test_bn_train_mode_changes_output_eval_is_deterministic() -> None:
    cfg = load_config("tiny")
    torch.manual_seed(0)
    m = ImageBranch(cfg)
    x = torch.randn(2, 3, cfg.image.input_height, cfg.image.input_width)
    m.eval()
    with torch.no_grad():
        a, b = m(x)[6], m(x)[6]
    assert torch.equal(a, b)
    m.train()
    with torch.no_grad():
        c = m(x)[6]
    assert not torch.allclose(a, c, atol=1e-3)
