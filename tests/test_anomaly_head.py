"""Anomaly head: matmul GRU == nn.GRU, EventAD key layout, numpy reference of the equations.

Tolerances (issue 11): float32 results are compared with a float64 reference, never with a bare
constant. `f32_tol` is the rounding bound of a chain of float32 dot products. One dot product
of K terms has |error| <= lambda sqrt(K) u sum_k |w_k x_k| (Higham & Mary's probabilistic
bound, any summation order, FMA or not; u = eps32 / 2). With lambda = 8 it fails with
probability <= 2 exp(-lambda^2 / 2) ~ 3e-14 per dot product: |error| <= 4 eps32 sqrt(K) sum|w x|.
Sigmoid and tanh are 1-Lipschitz and h' = (1 - z) n + z h is a convex combination, so one
step's error adds to the carried error with gain ~1: along a chain of ``depth`` dot products
the bounds add. ``scale`` is the largest absolute-term sum of any dot product, in float64.
Golden-fixture tolerances live in tests/test_golden_*.py (10x the recorded f32-vs-f64 gaps).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eventad.export.anomaly_head import AnomalyHead, MatmulGRU
from eventad.runtime.core.config import load_config
from eventad.runtime.core.errors import InputError

EPS32 = float(np.finfo(np.float32).eps)


def f32_tol(k: int, scale: float, depth: int, c: float = 4.0) -> float:
    """Bound on |float32 - float64| after ``depth`` chained dot products of length <= ``k``
    whose absolute terms sum to <= ``scale`` (module docstring)."""
    return c * EPS32 * np.sqrt(k) * scale * depth


def _randomise(module: torch.nn.Module, seed: int) -> None:
    """Non-zero biases, weights of std 1.5/sqrt(fan_in): every term of the equations matters
    and the gates are neither saturated nor linear."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            fan_in = (p.shape[1] if p.shape[1] > 1 else p.shape[0]) if p.dim() == 2 else 0
            std = 1.5 / fan_in**0.5 if fan_in else 0.2
            p.copy_(std * torch.randn(p.shape, generator=g))


def _np_gru(sd: dict[str, np.ndarray], prefix: str, x, h, n_layers: int, scale: list[float]):
    """One GRU step in float64 numpy (model.md equations); appends each layer's largest
    absolute-term sum |W||x| + |b| to ``scale``."""
    out = []
    for k in range(n_layers):
        Wi, Wh = sd[f"{prefix}weight_ih_l{k}"], sd[f"{prefix}weight_hh_l{k}"]
        bi, bh = sd[f"{prefix}bias_ih_l{k}"], sd[f"{prefix}bias_hh_l{k}"]
        hk = h[k]
        scale.append(float((np.abs(x) @ np.abs(Wi).T + np.abs(bi)).max()))
        scale.append(float((np.abs(hk) @ np.abs(Wh).T + np.abs(bh)).max()))
        gi, gh = x @ Wi.T + bi, hk @ Wh.T + bh
        ir, iz, in_ = np.split(gi, 3, axis=-1)
        hr, hz, hn = np.split(gh, 3, axis=-1)
        r, z = _sig(ir + hr), _sig(iz + hz)
        n = np.tanh(in_ + r * hn)
        x = (1 - z) * n + z * hk
        out.append(x)
    return np.stack(out)


def _gru_case(layers: int, inp: int, hid: int):
    torch.manual_seed(0)
    ref = torch.nn.GRU(inp, hid, layers).eval()
    _randomise(ref, 1)
    x = torch.randn(9, 5, inp)
    h0 = torch.randn(layers, 5, hid)
    sd = {k: v.double().numpy() for k, v in ref.state_dict().items()}
    scale: list[float] = []
    h = h0.double().numpy()
    outs = []
    for t in range(x.shape[0]):
        h = _np_gru(sd, "", x[t].double().numpy(), h, layers, scale)
        outs.append(h[-1])
    # K = inp + hid + 2 terms per gate pre-activation; T steps through L layers
    tol = f32_tol(inp + hid + 2, max(scale), x.shape[0] * layers)
    return ref, x, h0, np.stack(outs), h, tol


@pytest.mark.parametrize(("layers", "inp", "hid"), [(1, 4, 32), (2, 64, 256), (3, 7, 5)])
def test_matmul_gru_equals_torch_gru(layers: int, inp: int, hid: int) -> None:
    """Ours and nn.GRU (both float32) against a float64 reference, within `f32_tol`."""
    ref, x, h0, want_out, want_h, tol = _gru_case(layers, inp, hid)
    ours = MatmulGRU(inp, hid, layers).eval()
    ours.load_state_dict(ref.state_dict())  # same names and shapes, strict
    with torch.no_grad():
        t_out, t_h = ref(x, h0)
        got_out, got_h = ours(x, h0)
        d_out, d_h = ref.double()(x.double(), h0.double())
    # the float64 numpy equations are nn.GRU's (float64 torch agrees to a few eps64)
    np.testing.assert_allclose(d_out.numpy(), want_out, rtol=0, atol=1e-12)
    for got in (got_out, t_out):
        np.testing.assert_allclose(got.numpy(), want_out, rtol=0, atol=tol)
    for got in (got_h, t_h):
        np.testing.assert_allclose(got.numpy(), want_h, rtol=0, atol=tol)
    assert tol < 1e-2  # the bound stays far below the effect of any real bug (next test)


@pytest.mark.parametrize(("layers", "inp", "hid"), [(1, 4, 32), (2, 64, 256)])
def test_gru_tolerance_catches_swapped_gates(layers: int, inp: int, hid: int) -> None:
    """Swapping the r and z rows of one weight must break the comparison above."""
    ref, x, h0, want_out, _, tol = _gru_case(layers, inp, hid)
    ours = MatmulGRU(inp, hid, layers).eval()
    ours.load_state_dict(ref.state_dict())
    with torch.no_grad():
        w = ours.weight_hh_l0
        w.copy_(torch.cat([w[hid : 2 * hid], w[:hid], w[2 * hid :]]))
        got_out, _ = ours(x, h0)
    err = np.abs(got_out.numpy() - want_out).max()
    assert err > 100 * tol
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(got_out.numpy(), want_out, rtol=0, atol=tol)


def test_gru_dropout_only_between_layers_in_training() -> None:
    torch.manual_seed(0)
    gru = MatmulGRU(8, 16, 2, dropout=0.5)
    x, h = torch.randn(6, 8), torch.randn(2, 6, 16)
    gru.eval()
    with torch.no_grad():
        e = gru.step(x, h)
        gru.train()
        t = gru.step(x, h)
    assert torch.equal(e[0], t[0])  # layer 0 sees the undropped input
    assert not torch.allclose(e[1], t[1])


def test_gru_init() -> None:
    torch.manual_seed(0)
    gru = MatmulGRU(64, 256, 2)
    H = 256
    for k in range(2):
        assert torch.count_nonzero(getattr(gru, f"bias_ih_l{k}")) == 0
        assert torch.count_nonzero(getattr(gru, f"bias_hh_l{k}")) == 0
        w_hh = getattr(gru, f"weight_hh_l{k}").detach()
        for g in range(3):
            w = w_hh[g * H : (g + 1) * H]
            # float32 QR (orthogonal_) loses ~H eps32 of orthogonality; W W^T adds sqrt(H) eps32
            tol = 4 * H * EPS32  # was a bare 1e-4; 4 * 256 * 1.19e-7 = 1.2e-4
            np.testing.assert_allclose((w @ w.T).numpy(), np.eye(H), rtol=0, atol=tol)
        w_ih = getattr(gru, f"weight_ih_l{k}").detach()
        fan_in = w_ih.shape[1]
        # Kaiming normal: the sample std of n normals has relative s.e. 1 / sqrt(2 n); 6 s.e.
        rel = 6 / np.sqrt(2 * w_ih.numel())  # was a bare 0.05; 0.019 (n = 49152) or less
        assert abs(w_ih.std().item() / np.sqrt(2.0 / fan_in) - 1) < rel


def test_state_dict_matches_eventad_layout() -> None:
    torch.manual_seed(0)
    sd = AnomalyHead(load_config("paper")).state_dict()
    want = {
        "gru_net_event.gru.weight_ih_l0": (768, 64),
        "gru_net_event.gru.weight_hh_l0": (768, 256),
        "gru_net_event.gru.bias_ih_l0": (768,),
        "gru_net_event.gru.bias_hh_l0": (768,),
        "gru_net_event.gru.weight_ih_l1": (768, 256),
        "gru_net_event.gru.weight_hh_l1": (768, 256),
        "gru_net_event.gru.bias_ih_l1": (768,),
        "gru_net_event.gru.bias_hh_l1": (768,),
        "gru_net_cor.gru.weight_ih_l0": (96, 4),
        "gru_net_cor.gru.weight_hh_l0": (96, 32),
        "gru_net_cor.gru.bias_ih_l0": (96,),
        "gru_net_cor.gru.bias_hh_l0": (96,),
        "soft_attention.weight": (256, 1),
        "soft_attention_cor.weight": (32, 1),
        "fusion_module.event_proj.weight": (256, 256),
        "fusion_module.event_proj.bias": (256,),
        "fusion_module.coord_proj.weight": (256, 32),
        "fusion_module.coord_proj.bias": (256,),
        "fusion_module.fusion.0.weight": (256, 512),
        "fusion_module.fusion.0.bias": (256,),
        "fusion_module.fusion.3.weight": (2, 256),
        "fusion_module.fusion.3.bias": (2,),
    }
    assert {k: tuple(v.shape) for k, v in sd.items()} == want


def _sig(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _numpy_reference(sd: dict[str, np.ndarray], f, b, he, hb, layers: int):
    """The published equations (module docstring of export/anomaly_head.py, EventAD.py:178-333)
    in float64 numpy, written independently of the module. Returns (risk, logits, carried
    h_event, carried h_box, scale), scale the largest absolute-term sum of any dot product."""
    scale: list[float] = []
    he2 = _np_gru(sd, "gru_net_event.gru.", f, he, layers, scale)
    hb2 = _np_gru(sd, "gru_net_cor.gru.", b, hb, 1, scale)

    def attend(h, w):  # h [L, N, H]: softmax over the objects, per layer
        m = np.tanh(h)
        scale.append(float((np.abs(m) @ np.abs(w)).max()))
        s = m @ w
        e = np.exp(s - s.max(1, keepdims=True))
        return h * (e / e.sum(1, keepdims=True))

    def lin(name, x):
        w, bias = sd[f"{name}.weight"], sd[f"{name}.bias"]
        scale.append(float((np.abs(x) @ np.abs(w).T + np.abs(bias)).max()))
        return x @ w.T + bias

    z = np.concatenate(
        [lin("fusion_module.event_proj", he2[-1]), lin("fusion_module.coord_proj", hb2[-1])], 1
    )
    logits = lin("fusion_module.fusion.3", np.maximum(lin("fusion_module.fusion.0", z), 0))
    p = np.exp(logits - logits.max(1, keepdims=True))
    risk = (p / p.sum(1, keepdims=True))[:, 1]
    ce = attend(he2, sd["soft_attention.weight"])
    cb = attend(hb2, sd["soft_attention_cor.weight"])
    return (risk, logits, ce, cb), max(scale)


def _head_tol(cfg, scale: float) -> float:
    """`f32_tol` for one head step: the longest dot product is the fusion layer's 2F (or a GRU
    gate's C + He); depth = event GRU layers + attention (or event_proj, fusion.0, fusion.3)."""
    a = cfg.anomaly
    k = max(2 * a.fusion_hidden, cfg.object_feature_dim + a.event_hidden, 2 * a.event_hidden) + 2
    return f32_tol(k, scale, a.event_layers + 3)


@pytest.mark.parametrize("name", ["tiny", "paper"])
@pytest.mark.parametrize("n", [1, 4])
def test_head_matches_numpy_reference(name: str, n: int) -> None:
    cfg = load_config(name)
    torch.manual_seed(0)
    head = AnomalyHead(cfg).eval()
    _randomise(head, 2)
    with torch.no_grad():
        head.soft_attention.weight.mul_(2)  # make alpha clearly non-uniform
    a = cfg.anomaly
    f = torch.relu(torch.randn(n, cfg.object_feature_dim))
    b = torch.rand(n, 4)
    he = torch.rand(a.event_layers, n, a.event_hidden) * 2 - 1
    hb = torch.rand(1, n, a.box_hidden) * 2 - 1
    with torch.no_grad():
        got = head(f, b, he, hb)
    sd = {k: v.double().numpy() for k, v in head.state_dict().items()}
    want, scale = _numpy_reference(
        sd, *(t.double().numpy() for t in (f, b, he, hb)), a.event_layers
    )
    tol = _head_tol(cfg, scale)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_allclose(g.numpy(), w, atol=tol, rtol=0)
    assert got[0].shape == (n,)
    assert torch.all((got[0] > 0) & (got[0] < 1))
    if n > 1:  # the published semantics are distinguishable from ours before issue 12
        att = torch.softmax(torch.tanh(got[2][-1]) @ head.soft_attention.weight, 0)
        assert np.abs(got[2].numpy() - _unattended(head, f, he).numpy()).max() > 100 * tol
        assert att.min() < 0.99 / n


def _unattended(head: AnomalyHead, f: torch.Tensor, he: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return head.gru_net_event.gru.step(f, he)


def test_fusion_reads_unattended_outputs_and_attention_scales_the_carried_state() -> None:
    cfg = load_config("tiny")
    torch.manual_seed(0)
    head = AnomalyHead(cfg).eval()
    _randomise(head, 3)
    n = 5
    f, b = torch.randn(n, cfg.object_feature_dim), torch.rand(n, 4)
    he, hb = head.initial_state(n)
    with torch.no_grad():
        s = head.step(f, b, he, hb)
        _, logits, he2, hb2 = head(f, b, he, hb)
        plain = head.gru_net_event.gru.step(f, he)
        plain_b = head.gru_net_cor.gru.step(b, hb)
        want = head.fusion_module(plain[-1], plain_b[-1])  # un-attended top layer
        alpha = torch.softmax(torch.tanh(plain) @ head.soft_attention.weight, 1)  # per layer
        alpha_b = torch.softmax(torch.tanh(plain_b) @ head.soft_attention_cor.weight, 1)
    # the same float32 operations on the same inputs: bitwise equal
    assert torch.equal(logits, want)
    assert torch.equal(he2, plain * alpha) and torch.equal(hb2, plain_b * alpha_b)
    assert torch.equal(s.h_event_gru, plain) and torch.equal(s.alpha_event, alpha)
    assert s.alpha_event.shape == (cfg.anomaly.event_layers, n, 1)
    # alpha sums to 1 over the objects of each layer: n terms, float32 sum: n * eps32
    sums = alpha.sum(1).flatten()
    np.testing.assert_allclose(sums.numpy(), 1.0, rtol=0, atol=n * EPS32)
    assert not torch.allclose(alpha[0], alpha[1])  # one softmax per layer


def test_single_object_attention_is_identity_and_objects_are_permutation_equivariant() -> None:
    cfg = load_config("tiny")
    torch.manual_seed(0)
    head = AnomalyHead(cfg).eval()
    _randomise(head, 4)
    n = 6
    f, b = torch.randn(n, cfg.object_feature_dim), torch.rand(n, 4)
    he, hb = torch.randn(2, n, 256), torch.randn(1, n, 32)
    perm = torch.randperm(n)
    with torch.no_grad():
        out = head(f, b, he, hb)
        outp = head(f[perm], b[perm], he[:, perm], hb[:, perm])
        one = head(f[:1], b[:1], he[:, :1], hb[:, :1])
        plain = head.gru_net_event.gru.step(f[:1], he[:, :1])
        plain_b = head.gru_net_cor.gru.step(b[:1], hb[:, :1])
        one_want = head.fusion_module(plain[-1], plain_b[-1])
    sd = {k: v.double().numpy() for k, v in head.state_dict().items()}
    _, scale = _numpy_reference(sd, *(t.double().numpy() for t in (f, b, he, hb)), 2)
    # permuting rows changes only float32 summation order (GEMM blocking, the softmax sum):
    # both sides are within _head_tol of the float64 result, so of each other within twice it
    tol = 2 * _head_tol(cfg, scale)
    for k in range(4):
        want = out[k][perm] if k < 2 else out[k][:, perm]
        np.testing.assert_allclose(outp[k].numpy(), want.numpy(), rtol=0, atol=tol)
    # one object: softmax of one value is exactly 1, so the carried state is the GRU output
    assert torch.equal(one[2], plain) and torch.equal(one[3], plain_b)
    assert torch.equal(one[1], one_want)
    assert torch.equal(one[0], torch.softmax(one[1], 1)[:, 1])


def test_initial_state_and_bad_shapes() -> None:
    cfg = load_config("tiny")
    torch.manual_seed(0)
    head = AnomalyHead(cfg).eval()
    he, hb = head.initial_state(3)
    assert tuple(he.shape) == (2, 3, 256) and tuple(hb.shape) == (1, 3, 32)
    assert torch.count_nonzero(he) == 0 and torch.count_nonzero(hb) == 0
    f = torch.randn(3, cfg.object_feature_dim)
    with pytest.raises(InputError, match="boxes"):
        head(f, torch.rand(3, 5), he, hb)
    with pytest.raises(InputError, match="h_event"):
        head(f, torch.rand(3, 4), he[:, :2], hb)
    with pytest.raises(InputError, match="object_features"):
        head(torch.randn(3, 7), torch.rand(3, 4), he, hb)
    e0, b0 = head.initial_state(0)
    with pytest.raises(InputError, match="N >= 1"):
        head(torch.randn(0, cfg.object_feature_dim), torch.rand(0, 4), e0, b0)
