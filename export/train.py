"""Training of the EventAD model on simulated clips (CPU, minutes for the tiny config).

What is trained (docs/training.md):
- always the anomaly head (two GRUs, attention, fusion MLP) with Adam (lr 1e-3) and the paper's
  class-weighted cross-entropy (weights 0.27 negative / 1 positive);
- with ``train_graph`` the graph branch and with ``train_cnn`` the ResNet + fusion convs too,
  with AdamW (lr 2e-4). Batch norms stay in eval mode (running statistics frozen), so the
  trained network is the one the runtime folds.
Both optimizers follow ReduceLROnPlateau on the validation object AUC (mode max). The epoch
with the best validation AUC is kept (ties: the earlier epoch).

Object features are the runtime's own quantities: per frame, the events of
(t - window_us, t] go through `eventad.runtime.graph.network.build_structure` and the graph branch; a
box's feature is `object_feature_weights(stage-5 node positions, box) @ stage-5 features`.
With the image and graph branches frozen (default) these are computed once per clip and frame
(`extract_clip`), then the head is trained over the per-track sequences (`head_sequence`):
B clips at a time, all tracks of a clip in slots, frames processed in order with truncated
back-propagation through time every ``bptt_frames`` frames. A slot's GRU state is updated
only in frames where its track is present, and attention is a softmax over the present
objects of each clip's frame: the same recurrence as `eventad.runtime.loops.batch.run_clip`.

Deterministic by seed: init (`build_model(cfg, seed)`), clip order (numpy Generator) and
dropout (torch generator) are seeded; torch runs single-process on CPU.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from eventad.export.anomaly_head import AnomalyHead
from eventad.export.checkpoint import save_checkpoint
from eventad.export.model import EventADModel, build_model
from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.core.config import ModelConfig, config_from_dict
from eventad.runtime.core.errors import InputError
from eventad.runtime.eval.evaluate import clip_labels, clip_name, read_clip_path
from eventad.runtime.eval.metrics import average_precision, roc_auc
from eventad.runtime.graph.event_graph import GraphParams
from eventad.runtime.graph.network import build_structure
from eventad.runtime.io.clip_folders import split_paths
from eventad.runtime.model.object_features import node_xy, normalised_boxes, object_feature_weights
from eventad.runtime.model.preprocess import preprocess_image

NEG_MASK = -1e9  # attention logit of an absent slot: exp() underflows to exactly 0


@dataclass(frozen=True)
class TrainOptions:
    """Training settings (defaults: the paper's optimizers and class weights)."""

    epochs: int = 12
    seed: int = 0
    lr_head: float = 1e-3  # Adam, anomaly head
    lr_backbone: float = 2e-4  # AdamW, graph branch / ResNet when trained
    weight_decay: float = 1e-2  # AdamW
    class_weights: tuple[float, float] = (0.27, 1.0)  # (negative, positive)
    clips_per_batch: int = 4
    bptt_frames: int = 20  # truncation length of back-propagation through time, frames
    grad_clip: float = 5.0  # max global gradient norm
    plateau_patience: int = 2
    plateau_factor: float = 0.5
    train_graph: bool = False
    train_cnn: bool = False

    def __post_init__(self) -> None:
        src = "TrainOptions"
        ints = {"epochs": 1, "clips_per_batch": 1, "bptt_frames": 1, "plateau_patience": 0}
        for name, low in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise InputError(src, "", field=name, expected=f"an integer >= {low}", got=repr(v))
        for name in ("lr_head", "lr_backbone", "grad_clip"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise InputError(src, "", field=name, expected="a number > 0", got=repr(v))
        if not 0 < self.plateau_factor < 1:
            raise InputError(
                src, "", field="plateau_factor", expected="0 < factor < 1", got=self.plateau_factor
            )
        w = self.class_weights
        if len(w) != 2 or any(not math.isfinite(x) or x <= 0 for x in w):
            raise InputError(
                src,
                "",
                field="class_weights",
                expected="two weights > 0 (negative, positive)",
                got=w,
            )

    @property
    def frozen_features(self) -> bool:
        return not (self.train_graph or self.train_cnn)


# --------------------------------------------------------------------------------------------
# per-clip layout and features
# --------------------------------------------------------------------------------------------


@dataclass
class ClipSample:
    """One clip laid out for training: T frames x S track slots.

    track_ids [S] (slot s holds track track_ids[s]); times_us [T]; per frame the present
    tracks' slots and pixel boxes (x, y, w, h); dense boxes [T, S, 4] (x/W, y/H, w/W, h/H),
    mask [T, S] (track present), labels [T, S] (0/1, 0 where absent); feats [T, S, C] when the
    features are precomputed (frozen branches), else None. ``clip`` is kept only when features
    are computed live.
    """

    clip_id: str
    track_ids: np.ndarray
    times_us: np.ndarray
    slots: list[np.ndarray]
    boxes_px: list[np.ndarray]
    boxes: Tensor
    mask: Tensor
    labels: Tensor
    feats: Tensor | None = None
    clip: object | None = None

    @property
    def n_frames(self) -> int:
        return int(self.times_us.shape[0])

    @property
    def n_slots(self) -> int:
        return int(self.track_ids.shape[0])


def clip_layout(clip: object, cfg: ModelConfig, clip_id: str) -> ClipSample:
    """Slots, boxes and labels of a clip (no features yet)."""
    times = np.asarray(clip.frame_times_us, dtype=np.int64)  # type: ignore[attr-defined]
    per_frame = [clip.boxes_at_frame(i) for i in range(times.size)]  # type: ignore[attr-defined]
    all_ids = [np.asarray(ids, dtype=np.int64) for ids, _ in per_frame]
    track_ids = np.unique(np.concatenate(all_ids)) if all_ids else np.zeros(0, np.int64)
    if track_ids.size > cfg.anomaly.max_objects:
        raise InputError(
            clip_id,
            "too many tracks in one clip",
            field="track_id",
            expected=f"<= {cfg.anomaly.max_objects}",
            got=int(track_ids.size),
        )
    T, S = times.size, max(1, track_ids.size)
    boxes = np.zeros((T, S, 4), np.float32)
    mask = np.zeros((T, S), bool)
    labels = np.zeros((T, S), np.int64)
    slots, boxes_px = [], []
    for i, (ids, bx) in enumerate(per_frame):
        ids = np.asarray(ids, dtype=np.int64)
        bx = np.asarray(bx, dtype=np.float32).reshape(-1, 4)
        if np.unique(ids).size != ids.size:
            raise InputError(clip_id, f"frame {i}: a track id appears twice", field="track_id")
        s = np.searchsorted(track_ids, ids)
        slots.append(s)
        boxes_px.append(bx)
        if ids.size:
            boxes[i, s] = normalised_boxes(bx, cfg.sensor.width, cfg.sensor.height)
            mask[i, s] = True
            labels[i, s] = clip_labels(clip, ids, int(times[i]))
    return ClipSample(
        clip_id,
        track_ids,
        times,
        slots,
        boxes_px,
        torch.from_numpy(boxes),
        torch.from_numpy(mask),
        torch.from_numpy(labels),
    )


class FeatureExtractor:
    """The runtime's object features with the torch model (gradients when a branch trains)."""

    def __init__(self, model: EventADModel) -> None:
        self.model = model
        cfg = model.cfg
        self.cfg = cfg
        self.params = GraphParams.from_config(cfg)
        self.grids = [*cfg.graph.pool_grids, None]

    def frame(
        self,
        clip: object,
        i: int,
        boxes_px: np.ndarray,
        *,
        grad_cnn: bool = False,
        grad_graph: bool = False,
        exact: bool = False,
    ) -> Tensor:
        """Object features [n, C] of frame ``i`` for its boxes (pixels, [n, 4]).

        ``exact``: apply the weights in float64 like the runtime (frozen features)."""
        cfg, img = self.cfg, self.cfg.image
        x = preprocess_image(clip.frame(i), img)  # type: ignore[attr-defined]
        with torch.set_grad_enabled(grad_cnn):
            maps = list(self.model.image(torch.from_numpy(x))[:5])
        t = int(np.asarray(clip.frame_times_us)[i])  # type: ignore[attr-defined]
        ev = clip.events  # type: ignore[attr-defined]
        lo = np.searchsorted(ev["t"], t - cfg.graph.window_us, side="right")
        hi = np.searchsorted(ev["t"], t, side="right")
        window = ev[lo:hi]
        graphs = build_structure(
            window, self.params, self.grids, time_window_us=cfg.graph.time_window_us
        )
        with torch.set_grad_enabled(grad_cnn or grad_graph):
            outs = self.model.graph(torch.from_numpy(window["p"].astype(np.float32)), graphs, maps)
            nodes = outs[4]
            W, H = cfg.sensor.width, cfg.sensor.height
            q = node_xy(graphs[4].pos, W, H)
            w = object_feature_weights(q, boxes_px, W, H, cfg.anomaly.nearest_nodes)
            if exact:
                return (torch.from_numpy(w) @ nodes.double()).float()
            return torch.from_numpy(w).float() @ nodes

    @torch.no_grad()
    def clip_features(self, sample: ClipSample, clip: object) -> Tensor:
        """Dense features [T, S, C] of every present box of a clip (no gradients)."""
        C = self.cfg.object_feature_dim
        out = torch.zeros((sample.n_frames, sample.boxes.shape[1], C))
        for i in range(sample.n_frames):
            if sample.slots[i].size:
                out[i, torch.from_numpy(sample.slots[i])] = self.frame(
                    clip, i, sample.boxes_px[i], exact=True
                )
        return out


def extract_clip(
    extractor: FeatureExtractor, clip: object, clip_id: str, *, frozen: bool
) -> ClipSample:
    """Layout of a clip plus, with frozen branches, its precomputed features."""
    sample = clip_layout(clip, extractor.cfg, clip_id)
    if frozen:
        sample.feats = extractor.clip_features(sample, clip)
    else:
        sample.clip = clip
    return sample


def frozen_digest(model: EventADModel) -> str:
    """sha256 of the config and the image + graph weights: what frozen features depend on."""
    h = hashlib.sha256(json.dumps(model.cfg.to_dict(), sort_keys=True).encode())
    for key, value in sorted(model.state_dict().items()):
        if key.startswith(("image.", "graph.")):
            h.update(key.encode())
            h.update(value.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def clip_digest(path: Path) -> str:
    """sha256 of what a clip's features depend on: clip.json, timestamps, tracks, frames and
    the events (by the size and CRC-32 of the .npz member ``events.npy``, so that re-simulated
    identical arrays give the same digest although zip timestamps or other members differ)."""
    h = hashlib.sha256()
    files = [
        "clip.json",
        "images/timestamps.txt",
        "tracks.npy",
        *sorted(f"images/{p.name}" for p in (path / "images").glob("*.png")),
    ]
    for name in files:
        f = path / name
        h.update(name.encode())
        if f.is_file():
            h.update(f.read_bytes())
    events = path / "events.npz"
    if events.is_file():
        try:
            with zipfile.ZipFile(events) as zf:
                infos = [i for i in zf.infolist() if i.filename == "events.npy"] or sorted(
                    zf.infolist(), key=lambda i: i.filename
                )
                for info in infos:
                    h.update(f"{info.filename}:{info.file_size}:{info.CRC}".encode())
        except zipfile.BadZipFile:
            h.update(events.read_bytes())
    return h.hexdigest()


class FeatureCache:
    """Frozen features on disk: ``DIR/<clip folder name>-<key>.npy`` with key =
    sha256(frozen weights digest, clip digest)[:20]; anything else is recomputed."""

    def __init__(self, folder: str | Path, model_digest: str) -> None:
        self.folder = Path(folder)
        self.model_digest = model_digest

    def path(self, clip_path: Path) -> Path:
        key = hashlib.sha256((self.model_digest + clip_digest(clip_path)).encode()).hexdigest()
        return self.folder / f"{clip_path.name}-{key[:20]}.npy"

    def load(self, clip_path: Path, shape: tuple[int, ...]) -> Tensor | None:
        p = self.path(clip_path)
        if not p.is_file():
            return None
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError):
            return None
        return torch.from_numpy(arr) if arr.shape == shape and arr.dtype == np.float32 else None

    def store(self, clip_path: Path, feats: Tensor) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path(clip_path)) as tmp, open(tmp, "wb") as fh:
            np.save(fh, feats.numpy())


_WORKER: dict[str, Any] = {}


def _worker_init(cfg_dict: dict, state: dict[str, Tensor]) -> None:
    torch.set_num_threads(1)
    cfg = config_from_dict(cfg_dict, source="worker config")
    model = build_model(cfg)
    model.load_state_dict(state, strict=False)
    _WORKER["extractor"] = FeatureExtractor(model.eval())


def _worker_features(job: tuple[int, str]) -> tuple[int, np.ndarray]:
    k, path = job
    extractor: FeatureExtractor = _WORKER["extractor"]
    clip = read_clip_path(path)
    sample = clip_layout(clip, extractor.cfg, Path(path).name)
    return k, extractor.clip_features(sample, clip).numpy()


# --------------------------------------------------------------------------------------------
# the head over sequences
# --------------------------------------------------------------------------------------------


def _attention(h: Tensor, weight: Tensor, mask: Tensor) -> Tensor:
    """alpha [B*S, 1] = softmax over each clip's present slots of tanh(h) @ w (0 if absent)."""
    B, S = mask.shape
    logits = (torch.tanh(h) @ weight).reshape(B, S).masked_fill(~mask, NEG_MASK)
    return torch.softmax(logits, dim=1).reshape(B * S, 1)


def initial_states(head: AnomalyHead, batch: int, slots: int) -> tuple[Tensor, Tensor]:
    """Zero GRU states for B clips x S slots: [L, B*S, He], [1, B*S, Hb]."""
    return head.initial_state(batch * slots)


def head_sequence(
    head: AnomalyHead, feats: Tensor, boxes: Tensor, mask: Tensor, h_event: Tensor, h_box: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The anomaly head over K frames of B clips with S track slots each.

    feats [K, B, S, C], boxes [K, B, S, 4], mask [K, B, S] (present), states [L, B*S, He],
    [1, B*S, Hb] -> (logits [K, B, S, 2], h_event', h_box'). Per frame, exactly
    `AnomalyHead.forward` on each clip's present objects; absent slots keep their state.
    """
    K, B, S = mask.shape
    out = []
    for k in range(K):
        m = mask[k]
        he = head.gru_net_event(feats[k].reshape(B * S, -1), h_event)
        hb = head.gru_net_cor(boxes[k].reshape(B * S, 4), h_box)
        # EventAD: the fusion reads the un-attended top layer; the attention (per layer, over
        # each clip's present slots) scales the carried states (AnomalyHead's docstring)
        out.append(head.fusion_module(he[-1], hb[-1]).reshape(B, S, 2))
        he = torch.stack([x * _attention(x, head.soft_attention.weight, m) for x in he])
        hb = torch.stack([x * _attention(x, head.soft_attention_cor.weight, m) for x in hb])
        keep = m.reshape(1, B * S, 1)
        h_event = torch.where(keep, he, h_event)
        h_box = torch.where(keep, hb, h_box)
    return torch.stack(out, 0), h_event, h_box


def weighted_loss(
    logits: Tensor, labels: Tensor, mask: Tensor, class_weights: Sequence[float]
) -> Tensor:
    """Class-weighted cross-entropy over present objects: sum_i w_{y_i} CE_i / sum_i w_{y_i}."""
    w = torch.tensor(list(class_weights), dtype=logits.dtype)
    return F.cross_entropy(logits[mask], labels[mask], weight=w)


def _pad(
    samples: Sequence[ClipSample],
    t0: int,
    t1: int,
    extractor: FeatureExtractor | None,
    options: TrainOptions | None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Frames [t0, t1) of B clips padded to the batch's slots: feats, boxes, mask, labels."""
    K, B = t1 - t0, len(samples)
    S = max(s.boxes.shape[1] for s in samples)
    live = samples[0].feats is None
    if live and extractor is None:
        raise ValueError("samples without precomputed features need a FeatureExtractor")
    c_dim = extractor.cfg.object_feature_dim if live else samples[0].feats.shape[2]
    boxes = torch.zeros((K, B, S, 4))
    mask = torch.zeros((K, B, S), dtype=torch.bool)
    labels = torch.zeros((K, B, S), dtype=torch.int64)
    cols = []
    for b, s in enumerate(samples):
        lo, hi = min(t0, s.n_frames), min(t1, s.n_frames)
        n, ss = hi - lo, s.boxes.shape[1]
        boxes[:n, b, :ss] = s.boxes[lo:hi]
        mask[:n, b, :ss] = s.mask[lo:hi]
        labels[:n, b, :ss] = s.labels[lo:hi]
        if not live:
            f = torch.zeros((K, S, c_dim))
            f[:n, :ss] = s.feats[lo:hi]
            cols.append(f)
            continue
        frames = []
        for i in range(t0, t1):
            f = torch.zeros((S, c_dim))
            if i < s.n_frames and s.slots[i].size:
                grad = options is not None
                fi = extractor.frame(
                    s.clip,
                    i,
                    s.boxes_px[i],
                    grad_cnn=grad and options.train_cnn,
                    grad_graph=grad and options.train_graph,
                )
                f = f.index_put((torch.from_numpy(s.slots[i]),), fi)
            frames.append(f)
        cols.append(torch.stack(frames, 0))
    feats = torch.stack(cols, 1)
    # EventAD's forward skips an object whose feature sums to zero: no score, no state update
    mask &= feats.detach().sum(-1) != 0
    return feats, boxes, mask, labels


def predict(
    model: EventADModel,
    samples: Sequence[ClipSample],
    extractor: FeatureExtractor | None = None,
    chunk: int = 64,
) -> list[np.ndarray]:
    """Risk [T, S] per clip (softmax probability; eval mode, no gradients)."""
    head = model.anomaly
    was = head.training
    head.eval()
    out = []
    with torch.no_grad():
        for s in samples:
            he, hb = initial_states(head, 1, s.boxes.shape[1])
            risks = []
            for t0 in range(0, s.n_frames, chunk):
                t1 = min(s.n_frames, t0 + chunk)
                f, b, m, _ = _pad([s], t0, t1, extractor, None)
                logits, he, hb = head_sequence(head, f, b, m, he, hb)
                risks.append(torch.softmax(logits, dim=-1)[..., 1][:, 0])
            out.append(torch.cat(risks, 0).numpy())
    head.train(was)
    return out


def score_samples(
    model: EventADModel,
    samples: Sequence[ClipSample],
    extractor: FeatureExtractor | None,
    class_weights: Sequence[float],
) -> dict[str, float | None]:
    """Object-level AUC / AP (runtime metrics) and the weighted loss on ``samples``."""
    risks = predict(model, samples, extractor)
    y = np.concatenate([s.labels.numpy()[s.mask.numpy()] for s in samples])
    p = np.concatenate([r[s.mask.numpy()] for r, s in zip(risks, samples, strict=True)])
    out: dict[str, float | None] = {"auc": None, "ap": None, "loss": None}
    if y.size:
        w = np.asarray(class_weights, np.float64)[y]
        pc = np.clip(p.astype(np.float64), 1e-7, 1 - 1e-7)
        ce = -(y * np.log(pc) + (1 - y) * np.log(1 - pc))
        out["loss"] = float(np.sum(w * ce) / np.sum(w))
    if 0 < y.sum() < y.size:
        out["auc"] = roc_auc(y, p)
        out["ap"] = average_precision(y, p)
    return out


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """The trained model (best validation epoch) and what happened."""

    model: EventADModel
    history: list[dict[str, Any]] = field(default_factory=list)
    best_epoch: int = 0
    best_val_auc: float | None = None
    seconds: float = 0.0


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _trainable(model: EventADModel, options: TrainOptions) -> list[torch.nn.Parameter]:
    params: list[torch.nn.Parameter] = []
    if options.train_graph:
        params += list(model.graph.parameters())
    if options.train_cnn:
        params += list(model.image.resnet.parameters()) + list(model.image.fusion.parameters())
    return params


def train_samples(
    model: EventADModel,
    train: Sequence[ClipSample],
    val: Sequence[ClipSample],
    options: TrainOptions,
    *,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train ``model`` in place on prepared samples; restore the best-validation weights.

    With no validation samples (or no positive/negative pair in them) the validation AUC is
    None and the last epoch is kept.
    """
    from eventad.runtime.core.progress import Progress

    if not train:
        raise InputError("train", "no training clips")
    log = log or Progress().write  # stderr, between bar redraws
    t_start = time.perf_counter()
    torch.manual_seed(options.seed)
    rng = np.random.default_rng(options.seed)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    head = model.anomaly
    for p in head.parameters():
        p.requires_grad_(True)
    backbone = _trainable(model, options)
    for p in backbone:
        p.requires_grad_(True)
    extractor = None if options.frozen_features else FeatureExtractor(model)
    opts = [torch.optim.Adam(head.parameters(), lr=options.lr_head)]
    if backbone:
        opts.append(
            torch.optim.AdamW(backbone, lr=options.lr_backbone, weight_decay=options.weight_decay)
        )
    scheds = [
        torch.optim.lr_scheduler.ReduceLROnPlateau(
            o, mode="max", factor=options.plateau_factor, patience=options.plateau_patience
        )
        for o in opts
    ]
    params = [p for o in opts for g in o.param_groups for p in g["params"]]
    result = TrainResult(model)
    best_state = None
    best_key: tuple[float, float] = (-math.inf, -math.inf)
    n_batches = math.ceil(len(train) / options.clips_per_batch)
    bar = Progress(enabled=progress).bar(options.epochs * n_batches, "train", "batch")
    for epoch in range(1, options.epochs + 1):
        t_epoch = time.perf_counter()
        head.train()
        order = rng.permutation(len(train))
        total, weight = 0.0, 0
        for bi in range(n_batches):
            batch = [
                train[j]
                for j in order[bi * options.clips_per_batch : (bi + 1) * options.clips_per_batch]
            ]
            T = max(s.n_frames for s in batch)
            he, hb = initial_states(head, len(batch), max(s.boxes.shape[1] for s in batch))
            for t0 in range(0, T, options.bptt_frames):
                t1 = min(T, t0 + options.bptt_frames)
                f, b, m, y = _pad(batch, t0, t1, extractor, options)
                if not bool(m.any()):
                    continue
                logits, he, hb = head_sequence(head, f, b, m, he, hb)
                loss = weighted_loss(logits, y, m, options.class_weights)
                for o in opts:
                    o.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, options.grad_clip)
                for o in opts:
                    o.step()
                he, hb = he.detach(), hb.detach()
                n = int(m.sum())
                total += float(loss.detach()) * n
                weight += n
            bar.update(1)
        head.eval()
        val_scores = (
            score_samples(model, val, extractor, options.class_weights)
            if val
            else {"auc": None, "ap": None, "loss": None}
        )
        row = {
            "epoch": epoch,
            "train_loss": total / max(weight, 1),
            "val_loss": val_scores["loss"],
            "val_auc": val_scores["auc"],
            "val_ap": val_scores["ap"],
            "lr_head": opts[0].param_groups[0]["lr"],
            "seconds": time.perf_counter() - t_epoch,
        }
        result.history.append(row)
        auc = val_scores["auc"]
        key = auc if auc is not None else (-(val_scores["loss"] or 0.0) if val else epoch)
        for sch in scheds:
            sch.step(key)
        rank = (key, -(val_scores["loss"] or 0.0))  # equal AUC (e.g. 1.0): lower val loss
        if rank > best_key:
            best_key, result.best_epoch = rank, epoch
            result.best_val_auc = auc
            best_state = copy.deepcopy(model.state_dict())
        log(
            f"epoch {epoch}/{options.epochs}  train loss {row['train_loss']:.4f}  "
            f"val loss {_fmt(row['val_loss'])}  val AUC {_fmt(auc)}  AP {_fmt(row['val_ap'])}  "
            f"lr {row['lr_head']:.1e}  ({row['seconds']:.1f} s)"
        )
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    result.seconds = time.perf_counter() - t_start
    return result


def prepare(
    model: EventADModel,
    items: Sequence[object],
    options: TrainOptions,
    *,
    names: Sequence[str] | None = None,
    cache: FeatureCache | None = None,
    workers: int = 1,
    progress: bool = True,
    desc: str = "features",
) -> list[ClipSample]:
    """Layouts and (frozen branches) features of clips, from ``cache`` where present.

    ``items``: clip objects or clip folder paths. A path is read when needed and, with frozen
    branches, not kept in memory. ``workers`` > 1 computes missing features of path items in
    that many processes (one torch thread each). Names default to the clip folder name.
    """
    from eventad.runtime.core.progress import Progress

    cfg = model.cfg
    extractor = FeatureExtractor(model)
    frozen = options.frozen_features
    samples: list[ClipSample] = []
    pooled: list[tuple[int, Path]] = []
    bar = Progress(enabled=progress).bar(len(items), desc, "clip")
    for k, item in enumerate(items):
        path = Path(item) if isinstance(item, str | Path) else None
        clip = read_clip_path(path) if path is not None else item
        if (clip.width, clip.height) != (cfg.sensor.width, cfg.sensor.height):
            raise InputError(
                path or f"clip {k}",
                "clip sensor differs from the config's",
                field="sensor",
                expected=f"{cfg.sensor.width}x{cfg.sensor.height}",
                got=f"{clip.width}x{clip.height}",
            )
        name = names[k] if names is not None else clip_name(clip, f"clip{k:04d}")
        sample = clip_layout(clip, cfg, name)
        samples.append(sample)
        if not frozen:
            sample.clip = clip
            bar.update(1)
            continue
        shape = (sample.n_frames, sample.boxes.shape[1], cfg.object_feature_dim)
        if cache is not None and path is not None:
            sample.feats = cache.load(path, shape)
        if sample.feats is None and workers > 1 and path is not None:
            pooled.append((k, path))
            continue
        if sample.feats is None:
            sample.feats = extractor.clip_features(sample, clip)
            if cache is not None and path is not None:
                cache.store(path, sample.feats)
        bar.update(1)
    if pooled:
        import multiprocessing as mp

        state = {k: v for k, v in model.state_dict().items() if k.startswith(("image.", "graph."))}
        ctx = mp.get_context("spawn")
        with ctx.Pool(
            min(workers, len(pooled)), initializer=_worker_init, initargs=(cfg.to_dict(), state)
        ) as pool:
            jobs = [(k, str(p)) for k, p in pooled]
            for k, feats in pool.imap_unordered(_worker_features, jobs):
                samples[k].feats = torch.from_numpy(feats)
                if cache is not None:
                    cache.store(dict(pooled)[k], samples[k].feats)
                bar.update(1)
    bar.close()
    return samples


def _split_stats(samples: Sequence[ClipSample]) -> dict[str, int]:
    return {
        "clips": len(samples),
        "frames": int(sum(s.n_frames for s in samples)),
        "objects": int(sum(int(s.mask.sum()) for s in samples)),
        "positive_objects": int(sum(int(s.labels[s.mask].sum()) for s in samples)),
    }


def train_dataset(
    cfg: ModelConfig,
    data_dir: str | Path,
    out: str | Path,
    options: TrainOptions,
    *,
    cache_dir: str | Path | None = None,
    workers: int = 1,
    threads: int = 1,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """`eventad train`: read the train/val splits, train, write the checkpoint; a JSON summary.

    The checkpoint is ours (`save_checkpoint`) with ``meta``: the options, history, best
    epoch, dataset path, split sizes, timings and the command line. ``cache_dir``: frozen
    features are read from / written to it (`FeatureCache`). ``threads``: torch intra-op
    threads of this process (1 by default: on a busy machine more threads spin and are many
    times slower; parallelism comes from ``workers`` processes instead).
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _train_dataset(
            cfg,
            data_dir,
            out,
            options,
            cache_dir=cache_dir,
            workers=workers,
            progress=progress,
            log=log,
            command=command,
        )
    finally:
        torch.set_num_threads(previous)


def _train_dataset(
    cfg: ModelConfig,
    data_dir: str | Path,
    out: str | Path,
    options: TrainOptions,
    *,
    cache_dir: str | Path | None,
    workers: int,
    progress: bool,
    log: Callable[[str], None] | None,
    command: str | None,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    torch.manual_seed(options.seed)
    model = build_model(cfg, seed=options.seed)
    cache = FeatureCache(cache_dir, frozen_digest(model)) if cache_dir is not None else None
    t_feat = time.perf_counter()
    split_of: list[str] = []
    all_paths: list[Path] = []
    for split in ("train", "val"):
        try:
            paths = split_paths(data_dir, split)
        except InputError:
            if split == "train":
                raise
            paths = []
        all_paths += paths
        split_of += [split] * len(paths)
    samples = prepare(
        model,
        all_paths,
        options,
        cache=cache,
        workers=workers,
        progress=progress,
        desc="features (train + val)",
    )
    loaded = {
        split: [s for s, k in zip(samples, split_of, strict=True) if k == split]
        for split in ("train", "val")
    }
    feat_s = time.perf_counter() - t_feat
    result = train_samples(
        model, loaded["train"], loaded["val"], options, progress=progress, log=log
    )
    meta = {
        "trained_by": "eventad train",
        "command": command,
        "dataset": str(data_dir),
        "options": asdict(options),
        "history": result.history,
        "best_epoch": result.best_epoch,
        "best_val_auc": result.best_val_auc,
        "splits": {k: _split_stats(v) for k, v in loaded.items()},
        "feature_seconds": feat_s,
        "train_seconds": result.seconds,
        "torch": str(torch.__version__),
    }
    save_checkpoint(model, cfg, out, meta=meta)
    total = time.perf_counter() - t0
    return {
        "checkpoint": str(out),
        "config": cfg.name,
        "seed": options.seed,
        "best_epoch": result.best_epoch,
        "best_val_auc": result.best_val_auc,
        "history": result.history,
        "splits": meta["splits"],
        "feature_seconds": round(feat_s, 2),
        "train_seconds": round(result.seconds, 2),
        "total_seconds": round(total, 2),
        "checkpoint_bytes": Path(out).stat().st_size,
        "trained": ["anomaly"]
        + (["graph"] if options.train_graph else [])
        + (["cnn"] if options.train_cnn else []),
    }
