"""EventAD anomaly head: two GRUs (as explicit matmuls), attention over objects, fusion MLP.

One call processes one frame. Dim 0 of every per-object tensor indexes the N >= 1 objects the
frame scores (N is dynamic); the GRUs' time axis is the frame sequence, so their states are
explicit inputs and outputs. As EventAD's ``EventADModel.forward`` computes it (models/EventAD.py
:178-333, golden fixture README item 9):

    h_e' = GRU_event(f, h_e)        f   [N, C]  object features (C = graph.widths[-1])
    h_b' = GRU_box(b, h_b)          b   [N, 4]  box (x/W, y/H, w/W, h/H)
    logits = fusion(event_proj(h_e'[-1]), coord_proj(h_b'[-1]))               [N, 2]
           fusion = cat -> Linear(2F, F) -> ReLU -> Dropout -> Linear(F, 2)
    risk = softmax(logits)[:, 1]                                              [N]
    a_e[l] = softmax_over_objects(tanh(h_e'[l]) @ w_e)   per GRU layer l      [L, N, 1]
    a_b[0] = softmax_over_objects(tanh(h_b'[0]) @ w_b)                        [1, N, 1]
    carried: h_e'' = h_e' * a_e,  h_b'' = h_b' * a_b   (every layer)          outputs 3, 4

The fusion MLP reads the GRUs' *un-attended* top-layer outputs; the attention (EventAD's
``SpatialAttention``: softmax over the frame's scored objects, separately per layer) only
rescales the states carried to the next frame. ``w_e`` is ``soft_attention.weight`` [He, 1],
``w_b`` is ``soft_attention_cor.weight`` [Hb, 1].
The published evaluation scores the raw ``logits[:, 1]`` (utils/test.py:108-111); ``risk`` is
the softmax probability, for alerts.

The GRU is PyTorch's (``linear_before_reset`` form), gate order (r, z, n):

    r  = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
    z  = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
    n  = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h

written as plain matmuls so it exports to MatMul/Gemm + Sigmoid/Tanh (no ONNX ``GRU`` op,
quantizable on every backend). Parameter names and shapes equal ``nn.GRU``'s
(``weight_ih_l{k}`` [3H, I], ``weight_hh_l{k}`` [3H, H], ``bias_ih_l{k}``, ``bias_hh_l{k}`` [3H]),
so EventAD's ``gru_net_event.gru.weight_ih_l0`` [768, 64] loads directly.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eventad.runtime.core.config import ModelConfig
from eventad.runtime.core.errors import InputError


class MatmulGRU(nn.Module):
    """Multi-layer GRU with ``nn.GRU``'s parameters and equations, sequence-first.

    ``forward(x [T, N, I], h0 [L, N, H]) -> (out [T, N, H], h_n [L, N, H])``; ``step`` does one
    time step. Dropout (training only) is applied to each layer's output except the last.
    Init: biases 0, Kaiming-normal input weights, orthogonal hidden weights (per gate).
    """

    def __init__(
        self, input_size: int, hidden_size: int, num_layers: int = 1, dropout: float = 0.0
    ) -> None:
        super().__init__()
        self.input_size = input_size
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        self.dropout = dropout
        H = hidden_size
        for k in range(num_layers):
            i = input_size if k == 0 else H
            self.register_parameter(f"weight_ih_l{k}", nn.Parameter(torch.empty(3 * H, i)))
            self.register_parameter(f"weight_hh_l{k}", nn.Parameter(torch.empty(3 * H, H)))
            self.register_parameter(f"bias_ih_l{k}", nn.Parameter(torch.zeros(3 * H)))
            self.register_parameter(f"bias_hh_l{k}", nn.Parameter(torch.zeros(3 * H)))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        H = self.hidden_size
        for k in range(self.num_layers):
            nn.init.kaiming_normal_(getattr(self, f"weight_ih_l{k}"))
            w_hh = getattr(self, f"weight_hh_l{k}")
            for g in range(3):
                nn.init.orthogonal_(w_hh.data[g * H : (g + 1) * H])
            nn.init.zeros_(getattr(self, f"bias_ih_l{k}"))
            nn.init.zeros_(getattr(self, f"bias_hh_l{k}"))

    def step(self, x: Tensor, h: Tensor) -> Tensor:
        """One time step: ``x [N, I]``, ``h [L, N, H]`` -> ``h' [L, N, H]``."""
        H = self.hidden_size
        inp = x
        new = []
        for k in range(self.num_layers):
            hk = h[k]
            gi = F.linear(inp, getattr(self, f"weight_ih_l{k}"), getattr(self, f"bias_ih_l{k}"))
            gh = F.linear(hk, getattr(self, f"weight_hh_l{k}"), getattr(self, f"bias_hh_l{k}"))
            r = torch.sigmoid(gi[:, :H] + gh[:, :H])
            z = torch.sigmoid(gi[:, H : 2 * H] + gh[:, H : 2 * H])
            n = torch.tanh(gi[:, 2 * H :] + r * gh[:, 2 * H :])
            hk = (1.0 - z) * n + z * hk
            new.append(hk)
            inp = hk
            if k < self.num_layers - 1 and self.dropout > 0:
                inp = F.dropout(inp, self.dropout, self.training)
        return torch.stack(new, 0)

    def forward(self, x: Tensor, h0: Tensor) -> tuple[Tensor, Tensor]:
        h = h0
        outs = []
        for t in range(x.shape[0]):
            h = self.step(x[t], h)
            outs.append(h[-1])
        return torch.stack(outs, 0), h


class GRUNet(nn.Module):
    """Wrapper holding ``.gru`` so keys read ``gru_net_event.gru.weight_ih_l0`` like EventAD's."""

    def __init__(self, input_size: int, hidden_size: int, num_layers: int, dropout: float) -> None:
        super().__init__()
        self.gru = MatmulGRU(input_size, hidden_size, num_layers, dropout)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        """``x [N, I]``, ``h [L, N, H]`` -> ``h' [L, N, H]`` (one frame)."""
        return self.gru.step(x, h)


class SoftAttention(nn.Module):
    """EventAD's ``SpatialAttention``: ``alpha = softmax_objects(tanh(H) @ w)``, ``H * alpha``.

    ``weight`` is ``w`` [hidden, 1]. ``H`` is ``[L, N, hidden]`` (or ``[N, hidden]``); the softmax
    runs over the object axis N (dim -2), separately for every layer l.
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(hidden, 1))
        nn.init.normal_(self.weight, std=hidden**-0.5)

    def alpha(self, h: Tensor) -> Tensor:
        """``h [..., N, hidden]`` -> alpha ``[..., N, 1]``, summing to 1 over the N objects."""
        return torch.softmax(torch.tanh(h) @ self.weight, dim=-2)

    def forward(self, h: Tensor) -> Tensor:
        """``h [..., N, hidden]`` -> ``h * alpha`` (same shape)."""
        return h * self.alpha(h)


class FusionModule(nn.Module):
    """``event_proj``, ``coord_proj``, concat, ``fusion`` = Linear -> ReLU -> Dropout -> Linear."""

    def __init__(self, event_hidden: int, box_hidden: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.event_proj = nn.Linear(event_hidden, hidden)
        self.coord_proj = nn.Linear(box_hidden, hidden)
        self.fusion = nn.Sequential(
            nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, 2)
        )

    def forward(self, h_event: Tensor, h_box: Tensor) -> Tensor:
        """``[N, He]``, ``[N, Hb]`` -> logits ``[N, 2]``."""
        z = torch.cat([self.event_proj(h_event), self.coord_proj(h_box)], dim=1)
        return self.fusion(z)


class HeadStep(NamedTuple):
    """Everything one frame of the head computes (shapes for N objects)."""

    risk: Tensor  # [N] softmax(logits)[:, 1]
    logits: Tensor  # [N, 2] (normal, anomaly); the published score is logits[:, 1]
    h_event_carried: Tensor  # [L, N, He] h_event_gru * alpha_event (next frame's input)
    h_box_carried: Tensor  # [1, N, Hb] h_box_gru * alpha_box
    h_event_gru: Tensor  # [L, N, He] GRU outputs before attention
    h_box_gru: Tensor  # [1, N, Hb]
    alpha_event: Tensor  # [L, N, 1] softmax over the N objects, per layer
    alpha_box: Tensor  # [1, N, 1]


class AnomalyHead(nn.Module):
    """The EventAD head for one frame (see the module docstring for the equations).

    ``forward(object_features [N, C], boxes [N, 4], h_event [L, N, He], h_box [1, N, Hb])
    -> (risk [N], logits [N, 2], h_event'' [L, N, He], h_box'' [1, N, Hb])``, the last two the
    attended states to carry to the next frame. ``step`` returns every intermediate (`HeadStep`).
    """

    input_names = ("object_features", "boxes", "h_event", "h_box")
    output_names = ("risk", "logits", "h_event_out", "h_box_out")

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        a = cfg.anomaly
        self.feature_dim = cfg.object_feature_dim
        self.event_hidden = a.event_hidden
        self.event_layers = a.event_layers
        self.box_hidden = a.box_hidden
        self.gru_net_event = GRUNet(self.feature_dim, a.event_hidden, a.event_layers, a.dropout)
        self.gru_net_cor = GRUNet(4, a.box_hidden, 1, 0.0)
        self.soft_attention = SoftAttention(a.event_hidden)
        self.soft_attention_cor = SoftAttention(a.box_hidden)
        self.fusion_module = FusionModule(a.event_hidden, a.box_hidden, a.fusion_hidden, a.dropout)

    def initial_state(self, n: int) -> tuple[Tensor, Tensor]:
        """Zero states for ``n`` objects: ``h_event [L, n, He]``, ``h_box [1, n, Hb]``."""
        p = self.fusion_module.event_proj.weight
        return (
            p.new_zeros(self.event_layers, n, self.event_hidden),
            p.new_zeros(1, n, self.box_hidden),
        )

    def _check(self, f: Tensor, b: Tensor, he: Tensor, hb: Tensor) -> None:
        n = f.shape[0] if f.dim() == 2 else -1
        want = {
            "object_features": (f, (n, self.feature_dim)),
            "boxes": (b, (n, 4)),
            "h_event": (he, (self.event_layers, n, self.event_hidden)),
            "h_box": (hb, (1, n, self.box_hidden)),
        }
        for name, (t, shape) in want.items():
            if tuple(t.shape) != shape or n < 1:
                raise InputError(
                    "AnomalyHead",
                    "",
                    field=name,
                    expected=f"shape {list(shape)} (N >= 1 objects)",
                    got=list(t.shape),
                )

    def step(
        self, object_features: Tensor, boxes: Tensor, h_event: Tensor, h_box: Tensor
    ) -> HeadStep:
        """One frame with every intermediate; see the module docstring."""
        if not (torch.jit.is_tracing() or torch.compiler.is_compiling()):
            self._check(object_features, boxes, h_event, h_box)
        he = self.gru_net_event(object_features, h_event)
        hb = self.gru_net_cor(boxes, h_box)
        logits = self.fusion_module(he[-1], hb[-1])
        risk = torch.softmax(logits, dim=1)[:, 1]
        a_e = self.soft_attention.alpha(he)
        a_b = self.soft_attention_cor.alpha(hb)
        return HeadStep(risk, logits, he * a_e, hb * a_b, he, hb, a_e, a_b)

    def forward(
        self, object_features: Tensor, boxes: Tensor, h_event: Tensor, h_box: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        s = self.step(object_features, boxes, h_event, h_box)
        return s.risk, s.logits, s.h_event_carried, s.h_box_carried
