"""Image branch of the reference model: ResNet, 1x1 dconvs, YOLOX-style CNN head (DAGr HookModule).

Input: the preprocessed frame ``[B, 3, H, W]`` float32 of `eventad.runtime.model.preprocess` (resized to
``(input_height, input_width)``, /255, ``(x - mean) / std``; the published setup: BGR, INTER_CUBIC,
no mean/std). H and W need not be multiples of 32: map sizes follow the conv arithmetic
(`resnet_map_sizes`; 160 x 213 gives 80x107, 40x54, 20x27, 10x14, 5x7).

Hooked maps (DAGr ``HookModule``, feature_layers conv1, layer1..layer4): ``conv1`` is the raw conv1
output (before bn1/ReLU) when ``image.conv1_hook = "conv"`` (published), else relu(bn1(conv1));
the max pool always runs on relu(bn1(conv1)). Fusion conv i (DAGr ``feature_dconv``, 1x1, bias)
maps hooked map i to ``cfg.graph.widths[i + 1]``, the width of the graph layer it feeds.
``layer3`` and ``layer4`` (output_layers) pass through ``output_dconv`` (1x1, bias, to
``image.output_width``; none when 0), are resized with nearest ``F.interpolate`` to
``cfg.detection_maps`` (DAGr GNNHead; identity when the sizes agree) and feed the YOLOX head,
whose raw output per scale is ``[reg(4), obj(1), cls(num_classes)]`` (no sigmoid, no decoding).

Module names follow the published layouts so checkpoints map by prefix:
``resnet.{conv1,bn1,layer1.0.conv1,...,layer4.1.downsample.0}`` (torchvision / DAGr
``backbone.net.module.*``), ``fusion.{i}`` (``backbone.net.feature_dconv.{i}``),
``output_dconv.{i}`` (``backbone.net.output_dconv.{i}``),
``head.{stems,cls_convs,reg_convs,cls_preds,reg_preds,obj_preds}.{i}`` (YOLOX / DAGr
``head.cnn_head.*``; each conv block is ``.conv`` + ``.bn``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from eventad.runtime.core.config import ModelConfig

MapSize = tuple[int, int]


def _conv_out(n: int, kernel: int, stride: int, pad: int) -> int:
    """Output length of a conv / max pool: floor((n + 2 pad - kernel) / stride) + 1."""
    return (n + 2 * pad - kernel) // stride + 1


def resnet_map_sizes(height: int, width: int) -> list[MapSize]:
    """(h, w) of the hooked maps conv1, layer1..layer4 for a ``height x width`` input.

    conv1 7x7/2 pad 3; max pool 3x3/2 pad 1 (layer1 keeps it); layer2..4 halve with a 3x3/2 pad 1
    conv (and a 1x1/2 projection, same length): n -> floor((n - 1) / 2) + 1.
    """
    sizes = [(_conv_out(height, 7, 2, 3), _conv_out(width, 7, 2, 3))]
    sizes.append((_conv_out(sizes[0][0], 3, 2, 1), _conv_out(sizes[0][1], 3, 2, 1)))
    for _ in range(3):
        h, w = sizes[-1]
        sizes.append((_conv_out(h, 3, 2, 1), _conv_out(w, 3, 2, 1)))
    return sizes


class BasicBlock(nn.Module):
    """ResNet-18/34 block: two 3x3 convs, identity (or 1x1 projection) skip. Expansion 1."""

    expansion = 1

    def __init__(self, in_ch: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(in_ch, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _projection(in_ch, out_ch, stride)

    def forward(self, x: Tensor) -> Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + skip)


class Bottleneck(nn.Module):
    """ResNet-50 block (v1.5: the stride sits on the 3x3 conv): 1x1, 3x3, 1x1. Expansion 4."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(in_ch, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _projection(in_ch, out_ch, stride)

    def forward(self, x: Tensor) -> Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + skip)


def _projection(in_ch: int, out_ch: int, stride: int) -> nn.Sequential | None:
    """Skip projection ``downsample.0`` (1x1 conv, stride) + ``downsample.1`` (BN), if needed."""
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


ARCHS: dict[str, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, int, int, int]]] = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """The published ResNet trunk (no pooling head, no fc).

    ``forward(x [B,3,H,W]) -> (c1, l1, l2, l3, l4)`` with sizes `resnet_map_sizes` and channels
    ``(b, b*e, 2b*e, 4b*e, 8b*e)`` (b = base width, e = block expansion). ``c1`` is the raw conv1
    output (``conv1_hook="conv"``, DAGr's hook) or relu(bn1(conv1)) (``"relu"``).
    """

    def __init__(self, arch: str, base_width: int = 64, conv1_hook: str = "relu") -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"unknown arch {arch!r}; known: {', '.join(ARCHS)}")
        if conv1_hook not in ("conv", "relu"):
            raise ValueError(f"conv1_hook must be 'conv' or 'relu', got {conv1_hook!r}")
        self.conv1_hook = conv1_hook
        block, counts = ARCHS[arch]
        b = base_width
        self.conv1 = nn.Conv2d(3, b, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(b)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = b
        for i, (n, stride) in enumerate(zip(counts, (1, 2, 2, 2), strict=True)):
            planes = b * 2**i
            blocks = []
            for j in range(n):
                blocks.append(block(in_ch, planes, stride if j == 0 else 1))
                in_ch = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.channels = (b, *(b * 2**i * block.expansion for i in range(4)))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        raw = self.conv1(x)
        c1 = self.relu(self.bn1(raw))
        l1 = self.layer1(self.maxpool(c1))
        l2 = self.layer2(l1)
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        return raw if self.conv1_hook == "conv" else c1, l1, l2, l3, l4


class ConvBNAct(nn.Module):
    """YOLOX ``BaseConv``: conv (no bias, 'same' padding) -> BN -> SiLU; keys ``conv``, ``bn``."""

    def __init__(self, in_ch: int, out_ch: int, ksize: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, ksize, 1, (ksize - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(self.conv(x)))


class CNNHead(nn.Module):
    """YOLOX-style decoupled head, one set of branches per input scale.

    Per scale i: ``stem = ConvBNAct(C_i -> W, 1x1)``; ``cls_convs.i`` and ``reg_convs.i`` are
    ``n_convs`` x ``ConvBNAct(W -> W, 3x3)``; ``cls_preds.i`` (1x1, W -> K), ``reg_preds.i``
    (W -> 4), ``obj_preds.i`` (W -> 1), all with bias. Output i: ``cat([reg, obj, cls], 1)``,
    shape ``[B, 5 + K, h_i, w_i]``, raw logits / raw box regressions.
    """

    def __init__(
        self,
        in_channels: tuple[int, ...],
        width: int,
        num_classes: int,
        n_convs: int,
        prior_prob: float = 0.01,
    ) -> None:
        super().__init__()
        self.stems = nn.ModuleList(ConvBNAct(c, width, 1) for c in in_channels)

        def tower() -> nn.Sequential:
            return nn.Sequential(*(ConvBNAct(width, width, 3) for _ in range(n_convs)))

        self.cls_convs = nn.ModuleList(tower() for _ in in_channels)
        self.reg_convs = nn.ModuleList(tower() for _ in in_channels)
        self.cls_preds = nn.ModuleList(nn.Conv2d(width, num_classes, 1) for _ in in_channels)
        self.reg_preds = nn.ModuleList(nn.Conv2d(width, 4, 1) for _ in in_channels)
        self.obj_preds = nn.ModuleList(nn.Conv2d(width, 1, 1) for _ in in_channels)
        # YOLOX's prior: sigmoid(bias) = prior_prob for objectness and classes at init.
        prior = -math.log((1.0 - prior_prob) / prior_prob)
        for conv in (*self.cls_preds, *self.obj_preds):
            nn.init.constant_(conv.bias, prior)

    def branches(self, feats: list[Tensor]) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Per scale the raw ``(cls [B,K,h,w], reg [B,4,h,w], obj [B,1,h,w])`` (DAGr CNNHead)."""
        outs = []
        for i, f in enumerate(feats):
            x = self.stems[i](f)
            c = self.cls_convs[i](x)
            r = self.reg_convs[i](x)
            outs.append((self.cls_preds[i](c), self.reg_preds[i](r), self.obj_preds[i](r)))
        return outs

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        return [torch.cat([reg, obj, cls], 1) for cls, reg, obj in self.branches(feats)]


class ImageBranch(nn.Module):
    """ResNet + fusion (feature_dconv) + output_dconv + CNN detection head, from a ModelConfig.

    ``forward(frame [B,3,H,W]) -> (fusion0, .., fusion4, det0, det1)``: fusion i is
    ``[B, widths[i+1], h_i, w_i]`` with (h_i, w_i) = ``resnet_map_sizes(H, W)[i]``; det s is
    ``[B, 5+K, *cfg.detection_maps[s]]`` = ``cat([reg, obj, cls])`` of the head on
    ``interpolate(output_dconv[s](layer{3+s}))``. `stages` returns every intermediate.
    """

    output_names = ("fusion0", "fusion1", "fusion2", "fusion3", "fusion4", "det0", "det1")

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        im = cfg.image
        self.resnet = ResNet(im.arch, im.base_width, im.conv1_hook)
        chans = im.stage_channels
        if tuple(self.resnet.channels) != tuple(chans):  # pragma: no cover - config invariant
            raise ValueError(f"ResNet channels {self.resnet.channels} != config {chans}")
        widths = cfg.graph.widths
        self.fusion = nn.ModuleList(nn.Conv2d(c, widths[i + 1], 1) for i, c in enumerate(chans))
        out_w = im.output_width
        self.output_dconv = nn.ModuleList(
            nn.Conv2d(c, out_w, 1) for c in (chans[3], chans[4]) if out_w > 0
        )
        head_in = (out_w, out_w) if out_w > 0 else (chans[3], chans[4])
        d = cfg.detection
        self.head = CNNHead(head_in, d.cnn_width, d.num_classes, d.cnn_convs)
        self.input_shape = (3, im.input_height, im.input_width)
        self.map_sizes = resnet_map_sizes(im.input_height, im.input_width)
        self.detection_maps = [tuple(hw) for hw in cfg.detection_maps]

    def stages(self, frame: Tensor) -> dict[str, Tensor]:
        """Every published intermediate of one forward, named as the golden cnn.npz names them.

        ``hook_raw.{conv1,layer1..4}`` (hooked maps), ``feat{0..4}`` (= fusion maps),
        ``out{0,1}`` (after output_dconv), ``head_in{0,1}`` (resized to the detection maps),
        ``head.{cls,reg,obj}_output{0,1}`` (raw head outputs), ``det{0,1}`` (their concat).
        """
        hooked = self.resnet(frame)
        out: dict[str, Tensor] = {}
        for name, f in zip(("conv1", "layer1", "layer2", "layer3", "layer4"), hooked, strict=True):
            out[f"hook_raw.{name}"] = f
        for i, (conv, f) in enumerate(zip(self.fusion, hooked, strict=True)):
            out[f"feat{i}"] = conv(f)
        head_in = []
        for s in range(2):
            f = hooked[3 + s]
            if len(self.output_dconv):
                f = self.output_dconv[s](f)
            out[f"out{s}"] = f
            if tuple(f.shape[-2:]) != self.detection_maps[s]:
                f = F.interpolate(f, size=self.detection_maps[s], mode="nearest")
            out[f"head_in{s}"] = f
            head_in.append(f)
        for s, (cls, reg, obj) in enumerate(self.head.branches(head_in)):
            out[f"head.cls_output{s}"] = cls
            out[f"head.reg_output{s}"] = reg
            out[f"head.obj_output{s}"] = obj
            out[f"det{s}"] = torch.cat([reg, obj, cls], 1)
        return out

    def forward(self, frame: Tensor) -> tuple[Tensor, ...]:
        out = self.stages(frame)
        return tuple(out[f"feat{i}"] for i in range(5)) + (out["det0"], out["det1"])
