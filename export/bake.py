"""Bake the torch graph branch into the bundle's arrays (graph.npz) with batch norm folded.

Folding: BN(z) = z s + (beta - mean s), s = gamma / sqrt(var + eps), applied to the root weight,
the kernels (or LUT) and the bias of each spline conv, and to the skip linear. A stage whose dense
fp32 LUT of conv_a fits ``graph.lut_max_bytes`` is baked as LUT[2r+1, 2r+1, C_in, C_out] (mode
"lut"); otherwise its folded kernels are stored (mode "kernel"). Every LUT is checked against a
direct evaluation of the basis for every offset (<= 1e-6).

Graph detection head (DAGr GNNHead, `GraphDetHead`): scale s (0, 1) runs on stage 3 + s's graph
with that stage's max offset and LUT radius (DAGr's cache_luts: pool3's / pool4's parameters).
Each of its six spline convs ``det{s}.{stem,cls_conv,cls_pred,reg_conv,reg_pred,obj_pred}`` is
stored like a stage conv (ConvBlock BN folded; the ``*_pred`` convs keep their own bias), LUT when
that conv's LUT fits ``graph.lut_max_bytes``; the manifest's ``detection[s].convs`` names each
conv's mode, radius and max offset.
"""

from __future__ import annotations

import numpy as np
import torch

from eventad.export.graph_branch import (
    DET_PARTS,
    STAGE_NAMES,
    ConvBlock,
    GraphBranch,
    GraphDetHead,
    SplineConv,
)
from eventad.runtime.core.config import ModelConfig
from eventad.runtime.core.errors import EventADError
from eventad.runtime.graph.spline import bake_lut, lut_max_error, saturation_radius

LUT_TOLERANCE = 1e-6
STAGE_BUNDLE_NAMES = ("conv1", "layer2", "layer3", "layer4", "layer5")


def _bn_scale_shift(bn: torch.nn.BatchNorm1d) -> tuple[np.ndarray, np.ndarray]:
    s = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().double().numpy()
    shift = bn.bias.detach().double().numpy() - bn.running_mean.double().numpy() * s
    return s, shift


def stage_lut_radius(cfg: ModelConfig, stage: int, max_offset: float) -> int:
    """Offsets in the event graph never exceed radius_px; pooled graphs use the saturation radius."""
    sat = saturation_radius(max_offset, cfg.sensor.width, cfg.sensor.height)
    return min(cfg.radius_px, sat) if stage == 0 else sat


def bake_spline(
    arrays: dict[str, np.ndarray],
    prefix: str,
    conv: SplineConv,
    bn: torch.nn.BatchNorm1d | None,
    mode: str,
    r: int,
    m: float,
    width: int,
    height: int,
) -> float | None:
    """Fold ``bn`` (if any) into ``conv`` and store ``{prefix}.root``, ``.bias`` and ``.lut``
    (mode "lut", checked against the basis: its max error is returned) or ``.kernel``."""
    if bn is None:
        s, shift = np.ones(conv.weight.shape[-1]), np.zeros(conv.weight.shape[-1])
    else:
        s, shift = _bn_scale_shift(bn)
    kernel = conv.weight.detach().double().numpy() * s
    root = conv.lin.weight.detach().double().numpy().T * s
    bias = shift + (0 if conv.bias is None else conv.bias.detach().double().numpy() * s)
    arrays[f"{prefix}.root"] = root.astype(np.float32)
    arrays[f"{prefix}.bias"] = bias.astype(np.float32)
    if mode != "lut":
        arrays[f"{prefix}.kernel"] = kernel.astype(np.float32)
        return None
    lut = bake_lut(kernel, r, width, height, m).astype(np.float32)
    err = lut_max_error(kernel, lut, r, width, height, m)
    if err > LUT_TOLERANCE:
        raise EventADError(f"LUT of {prefix} differs from the basis by {err:.3g}")
    arrays[f"{prefix}.lut"] = lut
    return err


@torch.no_grad()
def bake_graph(
    branch: GraphBranch,
    head: GraphDetHead,
    cfg: ModelConfig,
    det_maps: list[tuple[int, int]] | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays for graph.npz and the manifest's ``graph`` section (docs/bundle.md).

    ``det_maps`` (h, w) per scale must be ``cfg.detection_maps`` (the pool3/pool4 grids the head
    writes into); None takes them from the config.
    """
    want = [tuple(hw) for hw in cfg.detection_maps]
    if det_maps is not None and [tuple(hw) for hw in det_maps] != want:
        raise EventADError(
            f"detection maps {[list(hw) for hw in det_maps]} differ from the config's "
            f"{[list(hw) for hw in want]} (the pool3 / pool4 grids)"
        )
    det_maps = want
    w, h = cfg.sensor.width, cfg.sensor.height
    arrays: dict[str, np.ndarray] = {}
    layers = []
    lut_errors = []
    grids = list(cfg.graph.pool_grids) + [None]
    for i, (tname, name) in enumerate(zip(STAGE_NAMES, STAGE_BUNDLE_NAMES)):
        layer = getattr(branch, tname)
        m = branch.max_offsets[i]
        r = stage_lut_radius(cfg, i, m)
        c_in, c_out = cfg.layer_io()[i]
        mode = "lut" if (2 * r + 1) ** 2 * c_in * c_out * 4 <= cfg.graph.lut_max_bytes else "kernel"
        blocks = {
            "conv_a": (layer.conv_block1.conv, layer.conv_block1.norm),
            "conv_b": (layer.conv_block2.conv, layer.conv_block2.norm),
        }
        for part, (conv, bn) in blocks.items():
            err = bake_spline(arrays, f"{name}.{part}", conv, bn, mode, r, m, w, h)
            if err is not None:
                lut_errors.append(err)
        s, shift = _bn_scale_shift(layer.conv_block2.norm_skip)
        arrays[f"{name}.skip.weight"] = (
            layer.conv_block2.lin.weight.detach().double().numpy().T * s
        ).astype(np.float32)
        arrays[f"{name}.skip.bias"] = shift.astype(np.float32)
        grid = grids[i]
        layers.append(
            {
                "name": name,
                "c_in": c_in,
                "c_out": c_out,
                "convs": ["conv_a", "conv_b"],
                "skip": True,
                "image_channels": cfg.graph.widths[i + 1],
                "max_offset": m,
                "lut_radius": r,
                "mode": mode,
                "pool": None
                if grid is None
                else {"grid": list(grid), "reduce": branch.pool_reduce[i]},
            }
        )
    detection = []
    for sidx in range(2):
        stage = 3 + sidx  # scale 1 runs on layer4's graph (pool3's LUT params), scale 2 on layer5's
        m = branch.max_offsets[stage]
        r = stage_lut_radius(cfg, stage, m)
        convs = {}
        for part in DET_PARTS:
            mod = head.part(part, sidx)
            conv, bn = (mod.conv, mod.norm) if isinstance(mod, ConvBlock) else (mod, None)
            c_in, c_out = conv.weight.shape[1:]
            mode = (
                "lut"
                if (2 * r + 1) ** 2 * c_in * c_out * 4 <= cfg.graph.lut_max_bytes
                else "kernel"
            )
            err = bake_spline(arrays, f"det{sidx}.{part}", conv, bn, mode, r, m, w, h)
            if err is not None:
                lut_errors.append(err)
            convs[part] = {
                "c_in": int(c_in),
                "c_out": int(c_out),
                "mode": mode,
                "lut_radius": r,
                "max_offset": m,
                "activation": "relu" if bn is not None else None,
            }
        detection.append(
            {
                "stage": STAGE_BUNDLE_NAMES[stage],
                "map": list(det_maps[sidx]),
                "grid": list(cfg.graph.pool_grids[2 + sidx]),
                "channels": 5 + cfg.detection.num_classes,
                "order": ["reg", "obj", "cls"],
                "convs": convs,
            }
        )
    meta = {
        "width": w,
        "height": h,
        "radius_px": cfg.radius_px,
        "time_gate_us": cfg.graph.time_gate_us,
        "max_neighbors": cfg.graph.max_neighbors,
        "fifo_depth": cfg.graph.fifo_depth,
        "window_us": cfg.graph.window_us,
        "time_window_us": cfg.graph.time_window_us,
        "kernel_size": cfg.graph.kernel_size,
        "layers": layers,
        "detection": detection,
        "lut_max_error": max(lut_errors) if lut_errors else 0.0,
    }
    return arrays, meta
