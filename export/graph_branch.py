"""The event branch in torch, by definition (no torch_geometric): spline convolutions, DAGr
``Layer`` blocks with skips, voxel pooling and the per-node detection head.

Graph structure (edges, pooling clusters, positions) depends only on the events and comes from
the runtime's numpy code (`eventad.runtime.graph.network.build_structure`, DAGr's float32 voxel pooling in
`eventad.runtime.graph.voxel_pooling`): the graph is built once, in one place. Parameter names follow
DAGr/PyG so checkpoints map by name:
``conv.weight`` [K*K, C_in, C_out], ``conv.lin.weight`` (root, [C_out, C_in]), ``norm``
(BatchNorm1d), ``lin.weight`` and ``norm_skip`` in the skip block.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from eventad.runtime.core.config import ModelConfig
from eventad.runtime.graph.detection_maps import dense_cells, last_writer
from eventad.runtime.graph.network import StageGraph
from eventad.runtime.graph.spline import edge_attributes, layer_max_offsets, spline_basis

STAGE_NAMES = ("conv_block1", "layer2", "layer3", "layer4", "layer5")


class SplineConv(nn.Module):
    """f_i' = W_root f_i + sum_{j -> i} sum_k B_k(e_ji) W_k f_j (+ bias); degree-1 open B-splines, dim 2.

    Computed in the factored form: Z = x W_all [N, K*K, C_out], message = sum of the 4 non-zero
    basis terms of Z[src]. forward(x [N, C_in], src, dst [E], index [E, 4], weight [E, 4]) -> [N, C_out].
    """

    def __init__(self, c_in: int, c_out: int, kernel_size: int, bias: bool) -> None:
        super().__init__()
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(kernel_size * kernel_size, c_in, c_out))
        self.lin = nn.Linear(c_in, c_out, bias=False)
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        bound = 1.0 / np.sqrt(c_in * kernel_size * kernel_size)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(
        self,
        x: torch.Tensor,
        src: torch.Tensor,
        dst: torch.Tensor,
        index: torch.Tensor,
        weight: torch.Tensor,
    ) -> torch.Tensor:
        out = self.lin(x)
        if src.numel():
            kk, c_in, c_out = self.weight.shape
            z = (x @ self.weight.permute(1, 0, 2).reshape(c_in, kk * c_out)).reshape(-1, c_out)
            gathered = z[src[:, None] * kk + index]  # [E, 4, C_out]
            msgs = (gathered * weight[..., None]).sum(1)
            out = out.index_add(0, dst, msgs)
        if self.bias is not None:
            out = out + self.bias
        return out


class ConvBlock(nn.Module):
    """relu(BN(spline_conv(x)))."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = SplineConv(c_in, c_out, kernel_size, bias=False)
        self.norm = nn.BatchNorm1d(c_out)

    def forward(self, x, graph):
        return F.relu(self.norm(self.conv(x, *graph)))


class ConvBlockWithSkip(nn.Module):
    """relu(BN(spline_conv(h)) + BN_skip(x_skip W_skip))."""

    def __init__(self, c: int, c_skip: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = SplineConv(c, c, kernel_size, bias=False)
        self.norm = nn.BatchNorm1d(c)
        self.lin = nn.Linear(c_skip, c, bias=False)
        self.norm_skip = nn.BatchNorm1d(c)

    def forward(self, h, x_skip, graph):
        return F.relu(self.norm(self.conv(h, *graph)) + self.norm_skip(self.lin(x_skip)))


class Layer(nn.Module):
    """DAGr ``Layer``: ConvBlock(C_in -> C_out), then ConvBlockWithSkip with the layer input."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int) -> None:
        super().__init__()
        self.conv_block1 = ConvBlock(c_in, c_out, kernel_size)
        self.conv_block2 = ConvBlockWithSkip(c_out, c_in, kernel_size)

    def forward(self, x, graph):
        return self.conv_block2(self.conv_block1(x, graph), x, graph)


def sample_nodes(
    fmaps: torch.Tensor,
    pos_norm: torch.Tensor,
    batch: torch.Tensor,
    width: int,
    height: int,
) -> torch.Tensor:
    """DAGr ``sample_features``: fmaps [B, C, h, w] at float32 positions pos_norm [N, >=2] of
    frames batch [N] -> [N, C].

    x = pos_x W, grid (2 x / (W - 1) - 1, 2 y / (H - 1) - 1, 2 b / (B' - 1) - 1) with
    B' = max(B, 2), trilinear ``grid_sample`` on [1, C, B, h, w] with align_corners=True.
    """
    if pos_norm.shape[0] == 0:
        return fmaps.new_zeros((0, fmaps.shape[1]))
    gx = 2 * (pos_norm[:, 0] * width) / (width - 1) - 1
    gy = 2 * (pos_norm[:, 1] * height) / (height - 1) - 1
    nb = max(int(fmaps.shape[0]), 2)
    gb = 2 * batch.to(pos_norm.dtype) / (nb - 1) - 1
    grid = torch.stack([gx, gy, gb], dim=-1).view(1, 1, 1, -1, 3).to(fmaps.dtype)
    vol = fmaps.permute(1, 0, 2, 3).unsqueeze(0)  # [1, C, B, h, w]
    out = F.grid_sample(vol, grid, mode="bilinear", align_corners=True)
    return out.view(fmaps.shape[1], -1).t()


def pool_features(x: torch.Tensor, g: StageGraph, reduce: str) -> torch.Tensor:
    """Max or mean of member features per pooled node (structure: runtime/graph/voxel_pooling.py).

    Mean = float32 scatter_add in input order / count, as DAGr's ``_avg_pool_x``.
    """
    m = g.pool.num_nodes
    cluster = torch.from_numpy(g.pool.cluster)
    idx = cluster[:, None].expand(-1, x.shape[1])
    if reduce == "max":
        out = x.new_full((m, x.shape[1]), float("-inf"))
        return out.scatter_reduce(0, idx, x, reduce="amax", include_self=True)
    total = x.new_zeros((m, x.shape[1])).scatter_add(0, idx, x)
    return total / torch.from_numpy(g.pool.counts).to(x.dtype)[:, None]


class GraphBranch(nn.Module):
    """conv_block1, pool1, layer2, pool2, layer3, pool3, layer4 (scale 1), pool4, layer5 (scale 2)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        k = cfg.graph.kernel_size
        io = cfg.layer_io()
        for name, (c_in, c_out) in zip(STAGE_NAMES, io):
            setattr(self, name, Layer(c_in, c_out, k))
        self.max_offsets = layer_max_offsets(
            cfg.sensor.width, cfg.graph.radius, cfg.graph.pool_grids
        )
        self.pool_reduce = ["max", "max", "max", "mean"]

    def stage_inputs(self, graphs: list[StageGraph]) -> list[tuple[torch.Tensor, ...]]:
        """(src, dst, basis index, basis weight) per stage as tensors."""
        w, h = self.cfg.sensor.width, self.cfg.sensor.height
        out = []
        for g, m in zip(graphs, self.max_offsets):
            dx = g.pos[g.src, 0] - g.pos[g.dst, 0]
            dy = g.pos[g.src, 1] - g.pos[g.dst, 1]
            index, weight = spline_basis(
                edge_attributes(dx, dy, w, h, m), self.cfg.graph.kernel_size
            )
            out.append(
                (
                    torch.from_numpy(g.src),
                    torch.from_numpy(g.dst),
                    torch.from_numpy(index),
                    torch.from_numpy(weight).float(),
                )
            )
        return out

    def forward(
        self, polarity: torch.Tensor, graphs: list[StageGraph], fusion_maps: list[torch.Tensor]
    ) -> list[torch.Tensor]:
        """polarity [N_events] float; fusion_maps: 5 x [B, C_l, h_l, w_l] (B frames of a batched
        structure, else 1). Returns each stage's output. Positions are the structure's float32
        DAGr positions: feature pos_norm[:, :2], image sampling at pos_norm * (W, H)."""
        w, h = self.cfg.sensor.width, self.cfg.sensor.height
        inputs = self.stage_inputs(graphs)
        g0 = graphs[0]
        x = torch.cat(
            [
                polarity[:, None],
                sample_nodes(
                    fusion_maps[0],
                    torch.from_numpy(g0.pos_norm),
                    torch.from_numpy(g0.batch),
                    w,
                    h,
                ),
            ],
            dim=1,
        )
        outs = []
        for i, name in enumerate(STAGE_NAMES):
            g = graphs[i]
            pos_norm = torch.from_numpy(g.pos_norm)
            out = getattr(self, name)(torch.cat([x, pos_norm[:, :2]], dim=1), inputs[i])
            outs.append(out)
            if g.pool is None:
                break
            img = sample_nodes(fusion_maps[i + 1], pos_norm, torch.from_numpy(g.batch), w, h)
            x = pool_features(torch.cat([out, img], dim=1), g, self.pool_reduce[i])
        return outs


DET_PARTS = ("stem", "cls_conv", "cls_pred", "reg_conv", "reg_pred", "obj_pred")


class GraphDetHead(nn.Module):
    """DAGr ``GNNHead``'s graph part. Scale s = 1, 2 runs on the stage-4 / stage-5 output graph
    (same edges, edge attributes and LUT parameters as that stage; width n_reg =
    ``detection.graph_width``, DAGr's max(widths[4], widths[5])):

        x = stem_s(f);  c = cls_conv_s(x);  r = reg_conv_s(x)      ConvBlock: relu(BN(S(.)))
        cls = cls_pred_s(c);  reg = reg_pred_s(r);  obj = obj_pred_s(r)   S(.) + bias, no BN

    (``*_pred`` = ``SplineConvToDense``: a spline conv with root and bias). The node outputs
    ``cat([reg, obj, cls])`` go into a dense ``[5 + K, *cfg.detection_maps[s - 1]]`` map
    (`eventad.runtime.graph.detection_maps.dense_map`: cell of the scale's pool grid, last node wins, 0
    where empty), to which the CNN head's map is added. Names mirror DAGr's ``head.*``.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        k = cfg.graph.kernel_size
        w = cfg.graph.widths
        n_reg = cfg.detection.graph_width  # DAGr: max(widths[4], widths[5])
        nc = cfg.detection.num_classes
        for s, c_in in ((1, w[4]), (2, w[5])):
            setattr(self, f"stem{s}", ConvBlock(c_in, n_reg, k))
            setattr(self, f"cls_conv{s}", ConvBlock(n_reg, n_reg, k))
            setattr(self, f"cls_pred{s}", SplineConv(n_reg, nc, k, bias=True))
            setattr(self, f"reg_conv{s}", ConvBlock(n_reg, n_reg, k))
            setattr(self, f"reg_pred{s}", SplineConv(n_reg, 4, k, bias=True))
            setattr(self, f"obj_pred{s}", SplineConv(n_reg, 1, k, bias=True))
        self.detection_maps = [tuple(hw) for hw in cfg.detection_maps]

    def part(self, name: str, scale: int) -> nn.Module:
        """Module ``name`` (one of `DET_PARTS`) of scale index 0 or 1."""
        return getattr(self, f"{name}{scale + 1}")

    def node_outputs(self, feats: torch.Tensor, terms: tuple[torch.Tensor, ...], scale: int):
        """Per node ``cat([reg, obj, cls])`` [N, 5 + K]; ``terms`` = the stage's
        (src, dst, basis index, basis weight) (`GraphBranch.stage_inputs`)."""
        x = self.part("stem", scale)(feats, terms)
        c = self.part("cls_conv", scale)(x, terms)
        r = self.part("reg_conv", scale)(x, terms)
        cls = self.part("cls_pred", scale)(c, *terms)
        reg = self.part("reg_pred", scale)(r, *terms)
        obj = self.part("obj_pred", scale)(r, *terms)
        return torch.cat([reg, obj, cls], dim=1)

    def forward(
        self,
        feats: torch.Tensor,
        terms: tuple[torch.Tensor, ...],
        pos: np.ndarray,
        scale: int,
    ) -> torch.Tensor:
        """Dense map [5 + K, h, w] of scale index ``scale`` (0: stage 4, 1: stage 5) from the
        stage's output features [N, C], its edge terms and whole-pixel positions [N, 2]."""
        hh, ww = self.detection_maps[scale]
        c = 5 + self.cfg.detection.num_classes
        out = feats.new_zeros((hh * ww, c))
        if feats.shape[0] == 0:
            return out.t().reshape(c, hh, ww)
        y = self.node_outputs(feats, terms, scale)
        cells = dense_cells(pos, (ww, hh), self.cfg.sensor.width, self.cfg.sensor.height)
        hit, node = last_writer(cells, hh * ww)
        out[torch.from_numpy(hit)] = y[torch.from_numpy(node)]
        return out.t().reshape(c, hh, ww)
