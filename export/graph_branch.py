"""The event branch in torch, by definition (no torch_geometric): spline convolutions, DAGr
``Layer`` blocks with skips, voxel pooling and the per-node detection head.

Graph structure (edges, pooling clusters, positions) depends only on the events and comes from
the runtime's numpy code (`eventad.runtime.gnn.build_structure`): the graph is built once, in one
place. Parameter names follow DAGr/PyG so checkpoints map by name:
``conv.weight`` [K*K, C_in, C_out], ``conv.lin.weight`` (root, [C_out, C_in]), ``norm``
(BatchNorm1d), ``lin.weight`` and ``norm_skip`` in the skip block.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from eventad.runtime.config import ModelConfig
from eventad.runtime.gnn import StageGraph
from eventad.runtime.spline import edge_attributes, layer_max_offsets, spline_basis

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


def sample_nodes(fmap: torch.Tensor, pos: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """grid_sample(align_corners=True) of fmap [1, C, h, w] at pixel positions pos [N, 2] -> [N, C]."""
    if pos.shape[0] == 0:
        return fmap.new_zeros((0, fmap.shape[1]))
    gx = 2 * pos[:, 0] / (width - 1) - 1
    gy = 2 * pos[:, 1] / (height - 1) - 1
    grid = torch.stack([gx, gy], dim=-1).view(1, 1, -1, 2).to(fmap.dtype)
    return F.grid_sample(fmap, grid, mode="bilinear", align_corners=True)[0, :, 0].t()


def pool_features(x: torch.Tensor, g: StageGraph, reduce: str) -> torch.Tensor:
    """Max or mean of member features per pooled node (structure from the runtime's voxel_pool)."""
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
        """polarity [N_events] float; fusion_maps: 5 x [1, C_l, h_l, w_l]. Returns each stage's output."""
        w, h = self.cfg.sensor.width, self.cfg.sensor.height
        inputs = self.stage_inputs(graphs)
        pos0 = torch.from_numpy(graphs[0].pos).float()
        x = torch.cat([polarity[:, None], sample_nodes(fusion_maps[0], pos0, w, h)], dim=1)
        outs = []
        for i, name in enumerate(STAGE_NAMES):
            g = graphs[i]
            pos = torch.from_numpy(g.pos).float()
            norm_pos = torch.stack([pos[:, 0] / w, pos[:, 1] / h], dim=1)
            out = getattr(self, name)(torch.cat([x, norm_pos], dim=1), inputs[i])
            outs.append(out)
            if g.pool is None:
                break
            x = torch.cat([out, sample_nodes(fusion_maps[i + 1], pos, w, h)], dim=1)
            x = pool_features(x, g, self.pool_reduce[i])
        return outs


class GraphDetHead(nn.Module):
    """Per-node YOLOX-style head on the stage-4 and stage-5 outputs: stem (Linear, BN, SiLU) and one
    prediction Linear -> [reg 4, obj 1, cls num_classes]; node outputs are scatter-averaged into the
    CNN head's map of the same scale and added to it (runtime/gnn.py `_det_map`)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.detection
        self.stems = nn.ModuleList(
            nn.Sequential(
                nn.Linear(cfg.graph.widths[i], d.graph_width),
                nn.BatchNorm1d(d.graph_width),
                nn.SiLU(),
            )
            for i in (4, 5)
        )
        self.preds = nn.ModuleList(nn.Linear(d.graph_width, 5 + d.num_classes) for _ in range(2))

    def forward(
        self,
        feats: torch.Tensor,
        pos: np.ndarray,
        scale: int,
        hw: tuple[int, int],
        width: int,
        height: int,
    ) -> torch.Tensor:
        """Dense map [5 + nc, h, w] of the scatter-mean of node predictions."""
        hh, ww = hw
        c = self.preds[scale].out_features
        if feats.shape[0] == 0:
            return feats.new_zeros((c, hh, ww))
        y = self.preds[scale](self.stems[scale](feats))
        cell = torch.from_numpy((pos[:, 1] * hh // height) * ww + pos[:, 0] * ww // width)
        total = feats.new_zeros((hh * ww, c)).index_add(0, cell, y)
        n = torch.bincount(cell, minlength=hh * ww).clamp(min=1).to(feats.dtype)
        return (total / n[:, None]).t().reshape(c, hh, ww)
