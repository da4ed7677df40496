"""Checkpoints: our own format, EventAD's and DAGr's layouts, mapped onto EventADModel.

Loading never executes code from the file: ``torch.load(weights_only=True)`` with an explicit
allow-list of harmless classes (argparse.Namespace, which DAGr stores as ``args``).

Layouts (shared/reference/model.md):
- ours: {"format": "eventad-checkpoint", "format_version": 1, "config": {...},
  "state_dict": {...}, "meta": {...}}
- EventAD: {"epoch", "model", "optimizer", "best_auc", "best_ap"}; ``model`` holds ``dagr_model.*``
  plus ``gru_net_event.*``, ``gru_net_cor.*``, ``fusion_module.*``, ``soft_attention*``.
- DAGr: {"ema", "ema_updates", "model", "optimizer", "scheduler", "epoch", "args"}; ``ema`` preferred.
Key mapping (DAGr names -> ours): ``backbone.net.module.`` -> ``image.resnet.``,
``backbone.net.feature_dconv.i`` -> ``image.fusion.i``, ``head.cnn_head.`` -> ``image.head.``,
``backbone.<stage>.`` -> ``graph.<stage>.`` with ``norm.module.`` -> ``norm.``,
``norm_skip.module.`` -> ``norm_skip.``, ``lin.mlp.`` -> ``lin.``; EventAD's head keys ->
``anomaly.*`` unchanged. Anything else is reported as unexpected (e.g. DAGr's spline-conv graph
head and ``output_dconv``, which our model does not have).
"""

from __future__ import annotations

import argparse
import pickle
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from eventad.runtime.atomic import atomic_path
from eventad.runtime.config import ModelConfig, config_from_dict
from eventad.runtime.errors import InputError

OUR_FORMAT = "eventad-checkpoint"
OUR_VERSION = 1
SAFE_GLOBALS = [argparse.Namespace]
GRAPH_STAGES = ("conv_block1", "layer2", "layer3", "layer4", "layer5")
HEAD_PREFIXES = (
    "gru_net_event.",
    "gru_net_cor.",
    "fusion_module.",
    "soft_attention.",
    "soft_attention_cor.",
)


@dataclass
class LoadReport:
    """What a checkpoint load matched; printed by `eventad export` and stored in the manifest."""

    layout: str
    matched: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # model keys the checkpoint lacks
    unexpected: list[str] = field(default_factory=list)  # checkpoint keys with no model key
    mismatched: list[str] = field(default_factory=list)  # "key: checkpoint [..] vs model [..]"

    def to_dict(self) -> dict:
        return {
            "layout": self.layout,
            "matched": len(self.matched),
            "missing": self.missing,
            "unexpected": self.unexpected,
            "mismatched": self.mismatched,
        }


def read_checkpoint_file(path: str | Path) -> dict:
    """torch.load with weights_only=True and the allow-list; clear errors for bad files."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    try:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        text = str(exc)
        match = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
        if match:
            raise InputError(
                path,
                f"refused to load: unpickling needs '{match.group(1)}', which is "
                "not on the allow-list (loading never executes code)",
            ) from None
        detail = [ln for ln in text.splitlines() if ln.strip()][-1][:200]
        raise InputError(path, f"not a readable torch checkpoint ({detail})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise InputError(path, f"not a readable torch checkpoint ({exc})") from None
    if not isinstance(obj, dict):
        raise InputError(path, "", expected="a dict checkpoint", got=type(obj).__name__)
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
        ("head.cnn_head.", "image.head."),
    )
    for old, new in rules:
        if key.startswith(old):
            return new + key[len(old) :]
    for stage in GRAPH_STAGES:
        prefix = f"backbone.{stage}."
        if key.startswith(prefix):
            rest = key[len(prefix) :]
            rest = rest.replace("norm.module.", "norm.").replace("norm_skip.module.", "norm_skip.")
            rest = rest.replace("lin.mlp.", "lin.")
            return f"graph.{stage}.{rest}"
    return None


def load_into(model: torch.nn.Module, path: str | Path) -> LoadReport:
    """Load a checkpoint of any supported layout into ``model``; shape mismatches are errors."""
    path = Path(path)
    obj = read_checkpoint_file(path)
    try:
        layout, raw = detect_layout(obj)
    except ValueError:
        raise InputError(
            path,
            "unrecognised checkpoint layout",
            field="keys",
            expected="ours ('format'), EventAD ('model' with dagr_model.*) or DAGr "
            "('ema'/'model' with backbone.*)",
            got=sorted(obj)[:6],
        ) from None
    if layout == "eventad-deploy":
        ckpt_cfg = obj.get("config")
        if ckpt_cfg is not None and hasattr(model, "cfg") and ckpt_cfg != model.cfg.to_dict():
            theirs = config_from_dict(ckpt_cfg, source=f"{path}: config")
            if theirs.to_dict() != model.cfg.to_dict():
                diff = [k for k in ckpt_cfg if ckpt_cfg[k] != model.cfg.to_dict().get(k)]
                raise InputError(
                    path,
                    "checkpoint was trained with another config",
                    field=f"config.{diff[0]}" if diff else "config",
                    expected=f"config '{model.cfg.name}'",
                    got=f"'{theirs.name}'",
                )
    own = model.state_dict()
    report = LoadReport(layout)
    mapped: dict[str, torch.Tensor] = {}
    for key, value in raw.items():
        if not isinstance(value, torch.Tensor):
            report.unexpected.append(key)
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
            f"shapes do not fit the config '{getattr(model, 'cfg', None) and model.cfg.name}'"
            f" ({len(report.mismatched)} mismatching): {first}",
        )
    if not mapped:
        raise InputError(
            path, "no checkpoint key matches the model", field="keys", got=sorted(raw)[:5]
        )
    report.missing = sorted(set(own) - set(mapped))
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
