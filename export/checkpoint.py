"""Checkpoints: our own format, EventAD's and DAGr's layouts, mapped onto EventADModel.

Loading never executes code from the file: `eventad.export.unpickle` resolves pickle globals
from an allow-list (tensors, OrderedDict, argparse.Namespace, PosixPath, functools.partial,
numpy dtype/scalar, ...); any other global becomes an inert placeholder, and a file that asks
to *call* one (a ``__reduce__`` payload) is refused with an InputError.

Layouts (shared/golden/README.md "Checkpoint file layouts"):
- ours: {"format": "eventad-checkpoint", "format_version": 1, "config": {...},
  "state_dict": {...}, "meta": {...}}
- EventAD (utils/model.py save_checkpoint): {"epoch", "model", "optimizer", "best_auc",
  "best_ap"}; ``model`` holds ``dagr_model.*`` plus ``gru_net_event.*``, ``gru_net_cor.*``,
  ``fusion_module.*``, ``soft_attention*``.
- DAGr (Checkpointer): {"ema", "ema_updates", "model", "optimizer", "scheduler", "epoch",
  "args"}; ``ema`` (what inference uses) is loaded, the raw ``model`` weights are ignored.
Key mapping (DAGr names -> ours, `map_key`): ``backbone.net.module.`` -> ``image.resnet.``,
``backbone.net.feature_dconv.i`` -> ``image.fusion.i``, ``backbone.net.output_dconv.i`` ->
``image.output_dconv.i``, ``head.cnn_head.`` -> ``image.head.``, ``backbone.<stage>.`` ->
``graph.<stage>.``, DAGr's spline graph head ``head.{stem,cls_conv,reg_conv,cls_pred,reg_pred,
obj_pred}{1,2}.`` -> ``graph_head.<same>.``; inside those ``norm.module.`` -> ``norm.``,
``norm_skip.module.`` -> ``norm_skip.``, ``lin.mlp.`` -> ``lin.``; EventAD's head keys ->
``anomaly.*`` unchanged.

The load report (`LoadReport`) sorts every checkpoint entry into matched, missing (model keys
the file lacks), unexpected (file tensors with no model key) and ignored (with the reason):
optimizer / scheduler / EMA counters / args, the ResNet ``fc`` and the YOLOX parts of DAGr's
GNNHead (``head.{stems,cls_convs,reg_convs,cls_preds,reg_preds,obj_preds}.*``) and EventAD's
``fusion_module.attention.*`` (all unused by the published forward), and the spline
``kernel_size`` / ``is_open_spline`` buffers (checked to be [K, K] / open first). A missing
tensor on the anomaly path (ResNet, fusion convs, graph layers, anomaly head) is an error; a
DAGr file, a detector checkpoint, carries no anomaly head at all: that head is reported missing.
"""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from eventad.export.unpickle import RefusedGlobal, restricted_torch_load
from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.core.config import ModelConfig, config_from_dict
from eventad.runtime.core.errors import InputError

OUR_FORMAT = "eventad-checkpoint"
OUR_VERSION = 1
GRAPH_STAGES = ("conv_block1", "layer2", "layer3", "layer4", "layer5")
HEAD_PREFIXES = (
    "gru_net_event.",
    "gru_net_cor.",
    "fusion_module.",
    "soft_attention.",
    "soft_attention_cor.",
)
GRAPH_HEAD_MODULES = tuple(
    f"{m}{s}"
    for s in (1, 2)
    for m in ("stem", "cls_conv", "reg_conv", "cls_pred", "reg_pred", "obj_pred")
)
# Our model's tensors the anomaly score depends on: missing ones are an error.
ANOMALY_PATH = ("image.resnet.", "image.fusion.", "graph.", "anomaly.")
# Checkpoint tensors the published forward never uses (DAGr / EventAD names, after dagr_model.).
UNUSED_PREFIXES = {
    "backbone.net.module.fc.": "ResNet classifier, unused by DAGr's HookModule",
    **{
        f"head.{m}.": "YOLOXHead part of DAGr's GNNHead, unused by its forward"
        for m in ("stems", "cls_convs", "reg_convs", "cls_preds", "reg_preds", "obj_preds")
    },
    "fusion_module.attention.": "EventAD's MultiheadAttention, unused by its forward",
}
TOP_LEVEL_IGNORED = {
    "optimizer": "optimizer state",
    "scheduler": "learning-rate scheduler state",
    "ema_updates": "EMA update counter",
    "epoch": "training epoch",
    "args": "training arguments (used for the config)",
    "best_auc": "training metric",
    "best_ap": "training metric",
    "meta": "training metadata",
    "format": "format tag",
    "format_version": "format version",
    "config": "config (checked against the model)",
}


@dataclass
class LoadReport:
    """What a checkpoint load matched; printed by `eventad export` and stored in the manifest.

    ``ignored`` maps checkpoint entries (top-level keys or tensor names) to the reason.
    ``opaque_globals`` names the pickle globals that were replaced by inert placeholders.
    """

    layout: str
    matched: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # model keys the checkpoint lacks
    unexpected: list[str] = field(default_factory=list)  # checkpoint keys with no model key
    mismatched: list[str] = field(default_factory=list)  # "key: checkpoint [..] vs model [..]"
    ignored: dict[str, str] = field(default_factory=dict)
    opaque_globals: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "layout": self.layout,
            "matched": len(self.matched),
            "missing": self.missing,
            "unexpected": self.unexpected,
            "mismatched": self.mismatched,
            "ignored": _summarise_ignored(self.ignored),
            "opaque_globals": self.opaque_globals,
        }


def _summarise_ignored(ignored: dict[str, str]) -> dict[str, int | str]:
    """Top-level entries by name, tensors grouped per reason with their count."""
    out: dict[str, int | str] = {}
    per_reason: dict[str, int] = {}
    for key, why in ignored.items():
        if key in TOP_LEVEL_IGNORED or key == "model":
            out[key] = why
        else:
            per_reason[why] = per_reason.get(why, 0) + 1
    out.update({f"tensors: {why}": n for why, n in per_reason.items()})
    return out


def read_checkpoint_file(path: str | Path, opaque: list[str] | None = None) -> dict:
    """The checkpoint dict through the restricted unpickler; clear errors for bad files.

    ``opaque`` (if given) receives the names of globals replaced by inert placeholders.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    try:
        obj, names = restricted_torch_load(path)
    except RefusedGlobal as exc:
        raise InputError(
            path,
            f"refused to load: unpickling asks to call '{exc.name}', which is not on the "
            "allow-list (loading never executes code)",
        ) from None
    except pickle.UnpicklingError as exc:
        detail = [ln for ln in str(exc).splitlines() if ln.strip()] or [type(exc).__name__]
        raise InputError(path, f"not a readable torch checkpoint ({detail[-1][:200]})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError, TypeError) as exc:
        raise InputError(path, f"not a readable torch checkpoint ({exc})") from None
    if not isinstance(obj, dict):
        raise InputError(path, "", expected="a dict checkpoint", got=type(obj).__name__)
    if opaque is not None:
        opaque.extend(names)
    return obj


def detect_layout(obj: dict) -> tuple[str, dict]:
    """(layout name, raw state dict) of a checkpoint dict."""
    if obj.get("format") == OUR_FORMAT:
        return "eventad-deploy", obj["state_dict"]
    if "ema" in obj and isinstance(obj["ema"], dict):
        return "dagr", obj["ema"]
    model = obj.get("model")
    if isinstance(model, dict):
        if any(k.startswith(("dagr_model.", *HEAD_PREFIXES)) for k in model):
            return "eventad", model
        if any(k.startswith(("backbone.", "head.")) for k in model):
            return "dagr", model
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return "state_dict", obj
    raise ValueError("unrecognised checkpoint layout")


def map_key(key: str, layout: str) -> str | None:
    """Our parameter name for a checkpoint key, or None when our model has no counterpart."""
    if layout in ("eventad-deploy", "state_dict"):
        return key
    if key.startswith("dagr_model."):
        key = key[len("dagr_model.") :]
    elif key.startswith(HEAD_PREFIXES):
        return "anomaly." + key
    rules = (
        ("backbone.net.module.", "image.resnet."),
        ("backbone.net.feature_dconv.", "image.fusion."),
        ("backbone.net.output_dconv.", "image.output_dconv."),
        ("head.cnn_head.", "image.head."),
    )
    for old, new in rules:
        if key.startswith(old):
            return new + key[len(old) :]
    for old, new in [(f"backbone.{s}.", f"graph.{s}.") for s in GRAPH_STAGES] + [
        (f"head.{m}.", f"graph_head.{m}.") for m in GRAPH_HEAD_MODULES
    ]:
        if key.startswith(old):
            rest = key[len(old) :]
            rest = rest.replace("norm.module.", "norm.").replace("norm_skip.module.", "norm_skip.")
            rest = rest.replace("lin.mlp.", "lin.")
            return new + rest
    return None


def ignore_reason(key: str) -> str | None:
    """Why a checkpoint tensor is deliberately not loaded (unused by the published forward)."""
    if key.startswith("dagr_model."):
        key = key[len("dagr_model.") :]
    for prefix, why in UNUSED_PREFIXES.items():
        if key.startswith(prefix):
            return f"ignored (unused by the published forward): {why}"
    return None


@dataclass
class Checkpoint:
    """A read checkpoint: the whole object, its layout, its state dict and the opaque globals."""

    path: Path
    obj: dict[str, Any]
    layout: str
    raw: dict[str, Any]
    opaque_globals: list[str]

    def our_state(self) -> dict[str, torch.Tensor]:
        """Its tensors under our key names (`map_key`), unmappable ones left out."""
        out = {}
        for key, value in self.raw.items():
            ours = map_key(key, self.layout)
            if ours is not None and isinstance(value, torch.Tensor):
                out[ours] = value
        return out


def open_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint file and detect its layout (InputError if unrecognised)."""
    path = Path(path)
    opaque: list[str] = []
    obj = read_checkpoint_file(path, opaque)
    try:
        layout, raw = detect_layout(obj)
    except ValueError:
        raise InputError(
            path,
            "unrecognised checkpoint layout",
            field="keys",
            expected="ours ('format'), EventAD ('model' with dagr_model.*) or DAGr "
            "('ema'/'model' with backbone.*)",
            got=sorted(map(str, obj))[:6],
        ) from None
    return Checkpoint(path, obj, layout, raw, opaque)


def _check_config(ckpt: Checkpoint, model: torch.nn.Module) -> None:
    ckpt_cfg = ckpt.obj.get("config")
    if ckpt_cfg is None or not hasattr(model, "cfg") or ckpt_cfg == model.cfg.to_dict():
        return
    theirs = config_from_dict(ckpt_cfg, source=f"{ckpt.path}: config")
    if theirs.to_dict() != model.cfg.to_dict():
        diff = [k for k in ckpt_cfg if ckpt_cfg[k] != model.cfg.to_dict().get(k)]
        raise InputError(
            ckpt.path,
            "checkpoint was trained with another config",
            field=f"config.{diff[0]}" if diff else "config",
            expected=f"config '{model.cfg.name}'",
            got=f"'{theirs.name}'",
        )


def _check_spline_buffer(path: Path, key: str, value: torch.Tensor, k: int | None) -> str:
    """Validate a SplineConv ``kernel_size`` ([K, K]) / ``is_open_spline`` ([1, 1]) buffer."""
    vals = [int(v) for v in value.reshape(-1).tolist()]
    if key.endswith(".kernel_size"):
        want = [k, k] if k is not None else [vals[0]] * 2 if vals else [0, 0]
        if vals != want:
            raise InputError(path, "", field=key, expected=f"{want} (kernel_size)", got=vals)
        return f"ignored: spline kernel_size buffer (checked: {want})"
    if vals != [1] * len(vals) or len(vals) != 2:
        raise InputError(path, "", field=key, expected="[1, 1] (open B-splines)", got=vals)
    return "ignored: spline is_open_spline buffer (checked: open)"


def load_into(model: torch.nn.Module, path: str | Path | Checkpoint) -> LoadReport:
    """Load a checkpoint of any supported layout into ``model``.

    Shape mismatches, bad spline buffers and missing anomaly-path tensors are InputErrors.
    """
    ckpt = path if isinstance(path, Checkpoint) else open_checkpoint(path)
    path, layout, raw = ckpt.path, ckpt.layout, ckpt.raw
    if layout == "eventad-deploy":
        _check_config(ckpt, model)
    cfg = getattr(model, "cfg", None)
    k = cfg.graph.kernel_size if cfg is not None else None
    own = model.state_dict()
    report = LoadReport(layout, opaque_globals=list(ckpt.opaque_globals))
    state_key = {"eventad-deploy": "state_dict", "dagr": "ema" if "ema" in ckpt.obj else "model"}
    source = state_key.get(layout, "model" if layout == "eventad" else None)
    for top in ckpt.obj:
        if top == source or layout == "state_dict":
            continue
        if layout == "dagr" and top == "model":
            report.ignored[top] = "raw training weights (the EMA weights 'ema' are loaded)"
        else:
            report.ignored[str(top)] = TOP_LEVEL_IGNORED.get(str(top), "not a model entry")
    mapped: dict[str, torch.Tensor] = {}
    for key, value in raw.items():
        if not isinstance(value, torch.Tensor):
            report.unexpected.append(key)
            continue
        why = ignore_reason(key)
        if why is None and key.endswith((".kernel_size", ".is_open_spline")):
            why = _check_spline_buffer(path, key, value, k)
        if why is not None and layout not in ("eventad-deploy", "state_dict"):
            report.ignored[key] = why
            continue
        ours = map_key(key, layout)
        if ours is None or ours not in own:
            report.unexpected.append(key)
            continue
        if tuple(value.shape) != tuple(own[ours].shape):
            report.mismatched.append(
                f"{key}: checkpoint {list(value.shape)} vs model {list(own[ours].shape)} ({ours})"
            )
            continue
        mapped[ours] = value
        report.matched.append(ours)
    if report.mismatched:
        first = "; ".join(report.mismatched[:3])
        raise InputError(
            path,
            f"shapes do not fit the config '{cfg.name if cfg is not None else None}'"
            f" ({len(report.mismatched)} mismatching): {first}",
        )
    if not mapped:
        raise InputError(
            path, "no checkpoint key matches the model", field="keys", got=sorted(raw)[:5]
        )
    report.missing = sorted(set(own) - set(mapped))
    exempt = ("anomaly.",) if layout == "dagr" else ()
    lost = [m for m in report.missing if m.startswith(ANOMALY_PATH) and not m.startswith(exempt)]
    if lost:
        raise InputError(
            path,
            f"{len(lost)} tensors on the anomaly path are missing (first: {', '.join(lost[:3])})",
            field=lost[0],
        )
    own.update(mapped)
    model.load_state_dict(own)
    return report


def save_checkpoint(
    model: torch.nn.Module, cfg: ModelConfig, path: str | Path, meta: dict | None = None
) -> None:
    """Write our own checkpoint format atomically."""
    payload = {
        "format": OUR_FORMAT,
        "format_version": OUR_VERSION,
        "config": cfg.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "meta": meta or {},
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
