"""graph.onnx's interface: its input and output names, and the feeds built from a structure.

One place for the contract that `eventad.export.graph_onnx` (the writer) and
`runtime/graph/onnx_engine.py` (the reader) share (docs/graph_onnx.md). Per level l = 0..4
(N_l nodes, S_l slots, R_l / P_l pooling-table rows / runs):

    image0          float32 [N_0, 1 + c_0]   polarity, fusion map 0 sampled at the events
    image{l}, l>=1  float32 [N_{l-1}, c_l]   fusion map l sampled at level l-1's nodes
    pos{l}          float32 [N_l, 2]         (x/W, y/H) of the nodes
    src{l}          int32   [N_l, S_l]       slot sources (0 where padded)
    valid{l}        float32 [N_l, S_l]       1 for an edge, 0 for padding
    offset{l}       int32   [N_l, S_l]       LUT row per slot (levels with a LUT conv)
    basis_index{l}  int32   [N_l, S_l, 4]    B-spline kernel ids (levels with a kernel conv)
    basis_weight{l} float32 [N_l, S_l, 4]    their weights, 0 where padded
    chunks{l}, chunk_valid{l} [R_l, 16], groups{l}, group_valid{l} [N_{l+1}, P_l]
                                             pooling after level l (runtime/graph/fixed_degree.py)
    counts{l}       float32 [N_{l+1}, 1]     members per pooled node (mean pooling only)

Outputs: ``stage{l}`` float32 [N_l, C_l] (each stage's output) and ``det{s}`` float32
[N_{3+s}, 5 + K] (the graph detection head per node, scale s; written into the dense map on the
CPU).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eventad.runtime.core.errors import InputError
from eventad.runtime.graph.fixed_degree import (
    basis_slots,
    lut_rows,
    neighbour_slots,
    pool_dims,
    pool_tables,
    slot_width,
)

N_LEVELS = 5
DET_LEVELS = (3, 4)  # the graph detection head's scales run on layer4's and layer5's graphs
STAGE_OUTPUTS = tuple(f"stage{level}" for level in range(N_LEVELS))
DET_OUTPUTS = ("det0", "det1")


@dataclass(frozen=True)
class LevelSpec:
    """What the convs of one level read: the level's LUT radius and max offset (shared by every
    conv of the level), whether any reads LUT rows / basis terms, and the pooling after it."""

    level: int
    radius: int
    max_offset: float
    lut: bool
    basis: bool
    pool: str | None  # "max" | "mean" | None (last level)

    def input_names(self) -> list[str]:
        lv = self.level
        names = [f"image{lv}", f"pos{lv}", f"src{lv}", f"valid{lv}"]
        if self.lut:
            names.append(f"offset{lv}")
        if self.basis:
            names += [f"basis_index{lv}", f"basis_weight{lv}"]
        if self.pool is not None:
            names += [f"chunks{lv}", f"chunk_valid{lv}", f"groups{lv}", f"group_valid{lv}"]
            if self.pool == "mean":
                names.append(f"counts{lv}")
        return names


def _conv_modes(meta: dict, level: int) -> list[tuple[str, dict]]:
    """(name, conv meta) of every spline conv on a level's graph (stage convs, det head)."""
    layer = meta["layers"][level]
    convs = [(f"{layer['name']}.{part}", layer) for part in ("conv_a", "conv_b")]
    if level in DET_LEVELS:
        det = meta["detection"][DET_LEVELS.index(level)]
        convs += [(f"det{DET_LEVELS.index(level)}.{p}", c) for p, c in det["convs"].items()]
    return convs


def level_specs(meta: dict) -> list[LevelSpec]:
    """The five levels' specs from the manifest's ``graph`` section (docs/bundle.md)."""
    if len(meta["layers"]) != N_LEVELS:
        raise InputError(
            "manifest.json",
            "wrong number of graph layers",
            field="graph.layers",
            expected=str(N_LEVELS),
            got=len(meta["layers"]),
        )
    specs = []
    for level, layer in enumerate(meta["layers"]):
        convs = _conv_modes(meta, level)
        for name, c in convs:
            if int(c["lut_radius"]) != int(layer["lut_radius"]) or float(c["max_offset"]) != float(
                layer["max_offset"]
            ):
                raise InputError(
                    "manifest.json",
                    "a conv's LUT radius or max offset differs from its level's",
                    field=f"graph: {name}",
                    expected=f"{layer['lut_radius']}, {layer['max_offset']} (as {layer['name']})",
                    got=f"{c['lut_radius']}, {c['max_offset']}",
                )
        modes = {c["mode"] for _, c in convs}
        pool = layer.get("pool")
        specs.append(
            LevelSpec(
                level,
                int(layer["lut_radius"]),
                float(layer["max_offset"]),
                "lut" in modes,
                bool(modes - {"lut"}),
                None if pool is None else str(pool["reduce"]),
            )
        )
    return specs


def graph_feeds(
    specs: list[LevelSpec],
    graphs: list,
    samples: list[np.ndarray],
    width: int,
    height: int,
    kernel_size: int,
) -> dict[str, np.ndarray]:
    """The inputs of graph.onnx for a window's structure (`network.build_structure`, a list of
    `StageGraph`) and image samples (`GraphNetwork.image_samples`)."""
    feeds: dict[str, np.ndarray] = {}
    for spec, g in zip(specs, graphs, strict=True):
        lv = spec.level
        n = int(g.pos.shape[0])
        slots = neighbour_slots(n, g.src, g.dst)
        feeds[f"image{lv}"] = np.ascontiguousarray(samples[lv], np.float32)
        feeds[f"pos{lv}"] = np.ascontiguousarray(g.pos_norm[:, :2], np.float32)
        feeds[f"src{lv}"] = slots.src
        feeds[f"valid{lv}"] = slots.valid
        if spec.lut:
            feeds[f"offset{lv}"] = lut_rows(g.pos, slots, spec.radius)
        if spec.basis:
            index, weight = basis_slots(g.pos, slots, width, height, spec.max_offset, kernel_size)
            feeds[f"basis_index{lv}"], feeds[f"basis_weight{lv}"] = index, weight
        if spec.pool is not None:
            t = pool_tables(g.pool)
            feeds[f"chunks{lv}"], feeds[f"chunk_valid{lv}"] = t.chunks, t.chunk_valid
            feeds[f"groups{lv}"], feeds[f"group_valid{lv}"] = t.groups, t.group_valid
            if spec.pool == "mean":
                feeds[f"counts{lv}"] = t.counts
    return feeds


def structure_dims(graphs: list) -> dict[str, int]:
    """graph.onnx's dynamic dims for a window's structure (`graph_feeds` would build inputs of
    these sizes), without building the feeds: ``N{l}`` nodes, ``S{l}`` slots, and for the
    pooling after l ``R{l}`` table rows and ``P{l}`` runs."""
    out: dict[str, int] = {}
    for lv, g in enumerate(graphs):
        n = int(g.pos.shape[0])
        out[f"N{lv}"] = n
        out[f"S{lv}"] = slot_width(np.bincount(np.asarray(g.dst, np.int64), minlength=n))
        if g.pool is not None:
            _, out[f"R{lv}"], out[f"P{lv}"] = pool_dims(g.pool.counts)
    return out
