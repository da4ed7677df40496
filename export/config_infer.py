"""Infer the model config from a checkpoint: DAGr's ``args``, else tensor shapes, else defaults.

Sources, per config key (recorded in `ConfigInference.sources`):

- ``args.<name>``: DAGr's Checkpointer saves its ``argparse.Namespace``. Graph widths follow
  DAGr's ``Net`` (src/dagr/model/networks/net.py): ``[1, int(32 base_width),
  int(64 after_pool_width), int(128 net_stem_width) x 3]``; ``pooling_dim_at_output = "PYxPX"``
  gives pool i (0..3) cells ``(PX 2^(3-i), PY 2^(3-i))``; ``img_net`` the ResNet; ``dataset``
  the classes (dsec 2, ncaltech101 100).
- ``tensor <our key>``: shapes of the loaded tensors (our names, `checkpoint.map_key`):
  ResNet-50 has ``layer1.0.conv3``, ResNet-18 not; a spline kernel ``[K*K, C_in, C_out]`` gives
  the stage width and K; GRU ``weight_hh_l0 [3H, H]`` the hidden sizes, and so on. Where args
  and shapes disagree, the shapes win (they are what gets loaded) and a note says so.
- ``geometry '<name>'``: sensor and image size are not stored in any checkpoint (the pooling
  buffers are non-persistent): ``eventad`` = 213x160 (EventAD's DSEC loader, 640x480 / 3,
  the default), ``dagr`` = 320x215 (DAGr's own loader: scale 2, rows cropped to 430).
- ``published code``: everything the checkpoints cannot hold (preprocessing, fifo depth, the
  anomaly head's constants) comes from `paper`, EventAD's released setup.
- ``checkpoint config``: our own format stores the whole config.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from typing import Any

import torch

from eventad.runtime.core.config import BUILTIN_CONFIGS, ModelConfig, config_from_dict, load_config
from eventad.runtime.core.errors import InputError

GEOMETRIES: dict[str, tuple[int, int]] = {"eventad": (213, 160), "dagr": (320, 215)}
# Deployment settings with no counterpart in the published code: never inferred, never compared.
DEPLOYMENT_KEYS = ("graph.window_us", "graph.lut_max_bytes")
GRAPH_STAGES = ("conv_block1", "layer2", "layer3", "layer4", "layer5")
NUM_CLASSES = {"dsec": 2, "ncaltech101": 100}
# args DAGr's Net supports in only one value here (our model implements exactly these)
FIXED_ARGS = {
    "num_scales": 2,
    "use_image": True,
    "aggr": "sum",
    "pooling_aggr": "max",
    "activation": "relu",
    "edge_attr_dim": 2,
}


@dataclass
class ConfigInference:
    """An inferred config, where each key came from, the built-ins it equals, and notes."""

    config: ModelConfig
    sources: dict[str, str]
    matches: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.config.name,
            "matches": self.matches,
            "sources": self.sources,
            "notes": self.notes,
        }


def flatten(cfg: ModelConfig | dict[str, Any]) -> dict[str, Any]:
    """``{"graph.widths": [...], ...}`` of a config (``name`` excluded)."""
    d = cfg.to_dict() if isinstance(cfg, ModelConfig) else cfg
    out: dict[str, Any] = {}
    for section, table in d.items():
        if isinstance(table, dict):
            out.update({f"{section}.{k}": v for k, v in table.items()})
    return out


def architecture(cfg: ModelConfig) -> dict[str, Any]:
    """The keys that define the computed function (all but `DEPLOYMENT_KEYS`)."""
    return {k: v for k, v in flatten(cfg).items() if k not in DEPLOYMENT_KEYS}


def builtin_matches(cfg: ModelConfig) -> list[str]:
    """Built-in configs whose `architecture` equals ``cfg``'s."""
    mine = architecture(cfg)
    return [n for n in BUILTIN_CONFIGS if architecture(load_config(n)) == mine]


def compare(inferred: ConfigInference, given: ModelConfig) -> list[dict[str, Any]]:
    """Per key where ``given`` (``--config``) differs from the checkpoint's inferred config."""
    ours, theirs = flatten(inferred.config), flatten(given)
    return [
        {
            "key": k,
            "checkpoint": ours[k],
            "config": theirs[k],
            "source": inferred.sources.get(k, "published code"),
        }
        for k in ours
        if k not in DEPLOYMENT_KEYS and ours[k] != theirs.get(k)
    ]


def _args_dict(args: Any) -> dict[str, Any]:
    if isinstance(args, argparse.Namespace):
        return dict(vars(args))
    if isinstance(args, dict):
        return dict(args)
    return {}


def _pool_grids(spec: str, source: str) -> list[list[int]]:
    try:
        py, px = (int(v) for v in str(spec).split("x"))
    except ValueError:
        raise InputError(
            source, "", field="args.pooling_dim_at_output", expected="'HxW'", got=repr(spec)
        ) from None
    return [[px * 2 ** (3 - i), py * 2 ** (3 - i)] for i in range(4)]


def _from_args(args: dict[str, Any], source: str) -> tuple[dict[str, Any], dict[str, str]]:
    vals: dict[str, Any] = {}
    src: dict[str, str] = {}
    for name, want in FIXED_ARGS.items():
        if name in args and args[name] != want:
            raise InputError(
                source,
                "the checkpoint's DAGr variant is not supported",
                field=f"args.{name}",
                expected=repr(want),
                got=repr(args[name]),
            )
    if "img_net" in args:
        if args["img_net"] not in ("resnet18", "resnet50"):
            raise InputError(
                source,
                "",
                field="args.img_net",
                expected="resnet18 or resnet50",
                got=repr(args["img_net"]),
            )
        vals["image.arch"], src["image.arch"] = args["img_net"], "args.img_net"
    if all(k in args for k in ("base_width", "after_pool_width", "net_stem_width")):
        s = int(args["net_stem_width"] * 128)
        vals["graph.widths"] = [
            1,
            int(args["base_width"] * 32),
            int(args["after_pool_width"] * 64),
            s,
            s,
            s,
        ]
        src["graph.widths"] = "args.base_width/after_pool_width/net_stem_width"
        vals["detection.graph_width"] = s  # GNNHead n_reg = max(out_channels)
        src["detection.graph_width"] = "args.net_stem_width (GNNHead n_reg)"
    for key, name in (
        ("graph.radius", "radius"),
        ("graph.time_window_us", "time_window_us"),
        ("graph.max_neighbors", "max_neighbors"),
        ("graph.kernel_size", "kernel_size"),
    ):
        if name in args:
            vals[key], src[key] = args[name], f"args.{name}"
    if "pooling_dim_at_output" in args:
        vals["graph.pool_grids"] = _pool_grids(args["pooling_dim_at_output"], source)
        src["graph.pool_grids"] = "args.pooling_dim_at_output"
    if args.get("dataset") in NUM_CLASSES:
        vals["detection.num_classes"] = NUM_CLASSES[args["dataset"]]
        src["detection.num_classes"] = "args.dataset"
    return vals, src


def _count(sd: dict[str, torch.Tensor], fmt: str) -> int:
    n = 0
    while fmt.format(n) in sd:
        n += 1
    return n


def _from_tensors(
    sd: dict[str, torch.Tensor], source: str
) -> tuple[dict[str, Any], dict[str, str]]:
    """Config values from tensor shapes; ``sd`` uses our key names."""
    vals: dict[str, Any] = {}
    src: dict[str, str] = {}

    def put(key: str, value: Any, tensor: str) -> None:
        vals[key], src[key] = value, f"tensor {tensor}"

    r = "image.resnet."
    if f"{r}layer1.0.conv3.weight" in sd:
        put("image.arch", "resnet50", f"{r}layer1.0.conv3.weight")
    elif f"{r}layer1.0.conv1.weight" in sd:
        if f"{r}layer1.2.conv1.weight" in sd:
            raise InputError(
                source,
                "",
                field="image.arch",
                expected="resnet18 or resnet50 tensors",
                got="a BasicBlock ResNet with 3 blocks in layer1 (resnet34)",
            )
        put("image.arch", "resnet18", f"{r}layer1.0.conv1.weight")
    if f"{r}conv1.weight" in sd:
        put("image.base_width", int(sd[f"{r}conv1.weight"].shape[0]), f"{r}conv1.weight")
    if any(k.startswith("image.") for k in sd):
        w = sd.get("image.output_dconv.0.weight")
        put("image.output_width", 0 if w is None else int(w.shape[0]), "image.output_dconv.0")
    kernels = [sd.get(f"graph.{s}.conv_block1.conv.weight") for s in GRAPH_STAGES]
    if all(k is not None and k.dim() == 3 for k in kernels):
        widths = [1] + [int(k.shape[2]) for k in kernels]
        put("graph.widths", widths, "graph.<stage>.conv_block1.conv.weight[K*K, in, out]")
        kk = int(kernels[0].shape[0])
        k = math.isqrt(kk)
        if k * k == kk:
            put("graph.kernel_size", k, "graph.conv_block1.conv_block1.conv.weight[0]")
    if "image.head.stems.0.conv.weight" in sd:
        put(
            "detection.cnn_width",
            int(sd["image.head.stems.0.conv.weight"].shape[0]),
            "image.head.stems.0.conv.weight",
        )
        put(
            "detection.cnn_convs",
            _count(sd, "image.head.cls_convs.0.{}.conv.weight"),
            "image.head.cls_convs.0.*",
        )
    if "image.head.cls_preds.0.weight" in sd:
        put(
            "detection.num_classes",
            int(sd["image.head.cls_preds.0.weight"].shape[0]),
            "image.head.cls_preds.0.weight",
        )
    if "graph_head.stem1.conv.weight" in sd:
        put(
            "detection.graph_width",
            int(sd["graph_head.stem1.conv.weight"].shape[2]),
            "graph_head.stem1.conv.weight",
        )
    elif "graph.widths" in vals:
        vals["detection.graph_width"] = vals["graph.widths"][-1]
        src["detection.graph_width"] = "graph.widths[-1] (GNNHead n_reg = max(out_channels))"
    g = "anomaly.gru_net_event.gru."
    if f"{g}weight_hh_l0" in sd:
        put("anomaly.event_hidden", int(sd[f"{g}weight_hh_l0"].shape[1]), f"{g}weight_hh_l0")
        put("anomaly.event_layers", _count(sd, g + "weight_ih_l{}"), f"{g}weight_ih_l*")
    c = "anomaly.gru_net_cor.gru.weight_hh_l0"
    if c in sd:
        put("anomaly.box_hidden", int(sd[c].shape[1]), c)
    f = "anomaly.fusion_module.fusion.0.weight"
    if f in sd:
        put("anomaly.fusion_hidden", int(sd[f].shape[0]), f)
    return vals, src


def infer_config(
    obj: dict[str, Any],
    layout: str,
    state: dict[str, torch.Tensor],
    *,
    geometry: str = "eventad",
    source: str = "<checkpoint>",
) -> ConfigInference:
    """The config a checkpoint was trained with; ``state`` maps our key names to its tensors."""
    if geometry not in GEOMETRIES:
        raise InputError(
            source, "", field="geometry", expected=" or ".join(GEOMETRIES), got=repr(geometry)
        )
    if layout == "eventad-deploy" and isinstance(obj.get("config"), dict):
        cfg = config_from_dict(obj["config"], source=f"{source}: config")
        sources = dict.fromkeys(flatten(cfg), "checkpoint config")
        return ConfigInference(cfg, sources, builtin_matches(cfg))
    base = load_config("paper")
    values = flatten(base)
    sources = dict.fromkeys(values, "published code (EventAD's released setup)")
    notes: list[str] = []
    w, h = GEOMETRIES[geometry]
    why = {"eventad": "EventAD's DSEC loader: 640x480 / 3", "dagr": "DAGr's loader: scale 2"}
    for key, v in (
        ("sensor.width", w),
        ("sensor.height", h),
        ("image.input_width", w),
        ("image.input_height", h),
    ):
        values[key], sources[key] = v, f"geometry '{geometry}' ({why[geometry]})"
    a_vals, a_src = _from_args(_args_dict(obj.get("args")), source)
    t_vals, t_src = _from_tensors(state, source)
    for k, v in a_vals.items():
        values[k], sources[k] = v, a_src[k]
    for k, v in t_vals.items():
        if k in a_vals and a_vals[k] != v:
            notes.append(f"{k}: {a_src[k]} says {a_vals[k]!r}, {t_src[k]} says {v!r} (shapes win)")
        if k not in a_vals or a_vals[k] != v:
            values[k], sources[k] = v, t_src[k]
    sections: dict[str, Any] = {"name": "inferred"}
    for key, v in values.items():
        sec, name = key.split(".", 1)
        sections.setdefault(sec, {})[name] = v
    cfg = config_from_dict(sections, source=f"{source}: inferred config")
    matches = builtin_matches(cfg)
    name = matches[0] if matches else f"inferred-{layout}"
    cfg = config_from_dict({**sections, "name": name}, source=f"{source}: inferred config")
    return ConfigInference(cfg, sources, matches, notes)
