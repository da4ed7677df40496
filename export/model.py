"""The whole EventAD reference network in torch, and a backend running it in the runtime's loop.

image       ImageBranch   ResNet -> 5 fusion maps (1x1 convs) + YOLOX CNN head (layer3/4)
graph       GraphBranch   spline-conv layers over the event graph, image features sampled in
graph_head  GraphDetHead  DAGr GNNHead: spline-conv head on stage 4/5 -> dense maps (+ CNN head)
anomaly     AnomalyHead   per-object GRUs, attention over objects, fusion MLP -> risk
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from eventad.export.anomaly_head import AnomalyHead
from eventad.export.graph_branch import GraphBranch, GraphDetHead
from eventad.export.image import ImageBranch
from eventad.runtime.core.config import ModelConfig
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.network import GraphOutput, GraphState, build_structure


def detection_map_sizes(cfg: ModelConfig) -> list[tuple[int, int]]:
    """(h, w) of the two detection maps: DAGr's output sizes, the pool3 and pool4 grids."""
    return [tuple(hw) for hw in cfg.detection_maps]


class EventADModel(nn.Module):
    """The reference model; submodules as in the module docstring."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.image = ImageBranch(cfg)
        self.graph = GraphBranch(cfg)
        self.graph_head = GraphDetHead(cfg)
        self.anomaly = AnomalyHead(cfg)


def build_model(cfg: ModelConfig, seed: int | None = None) -> EventADModel:
    """A model in eval mode; with ``seed``, deterministic random init (and non-trivial BN stats)."""
    if seed is not None:
        torch.manual_seed(seed)
    model = EventADModel(cfg)
    if seed is not None:
        gen = torch.Generator().manual_seed(seed + 1)
        for m in model.modules():
            if isinstance(m, nn.BatchNorm1d | nn.BatchNorm2d):
                # random-init nets would otherwise have identity BN: give the export real folding work
                m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.05)
                m.running_var.copy_(torch.rand(m.num_features, generator=gen) * 0.5 + 0.75)
    return model.eval()


class TorchBackend:
    """The reference model behind the runtime's Backend protocol (eventad.runtime.loops.batch)."""

    def __init__(self, model: EventADModel) -> None:
        self.model = model.eval()
        cfg = model.cfg
        self.params = GraphParams.from_config(cfg)
        self.grids = [*cfg.graph.pool_grids, None]
        self.det_maps = detection_map_sizes(cfg)

    @torch.no_grad()
    def image(self, frame: np.ndarray):
        outs = self.model.image(torch.from_numpy(frame))
        self._maps_t = list(outs[:5])
        return [o[0].numpy() for o in outs[:5]], [o[0].numpy() for o in outs[5:]]

    @torch.no_grad()
    def graph(self, events: np.ndarray, fusion_maps) -> GraphOutput:
        cfg = self.model.cfg
        graphs = build_structure(
            events, self.params, self.grids, time_window_us=cfg.graph.time_window_us
        )
        maps = [torch.from_numpy(np.ascontiguousarray(m))[None] for m in fusion_maps]
        outs = self.model.graph(torch.from_numpy(events["p"].astype(np.float32)), graphs, maps)
        states = [
            GraphState(g.pos, o.numpy(), g.src, g.dst, g.pos_norm, g.batch)
            for g, o in zip(graphs, outs)
        ]
        terms = self.model.graph.stage_inputs(graphs)[3:5]
        det = [
            self.model.graph_head(outs[3 + s], terms[s], graphs[3 + s].pos, s).numpy()
            for s in range(2)
        ]
        return GraphOutput(states[3], states[4], det, {"events": int(events.shape[0])})

    @torch.no_grad()
    def head(self, feats, boxes, h_event, h_box):
        risk, logits, he, hb = self.model.anomaly(
            torch.from_numpy(feats),
            torch.from_numpy(boxes),
            torch.from_numpy(h_event),
            torch.from_numpy(h_box),
        )
        return risk.numpy(), logits.numpy(), he.numpy(), hb.numpy()
