"""Model configs: frozen dataclasses loaded from TOML with strict key checking.

A config is a TOML file with the tables ``[sensor]``, ``[image]``, ``[graph]``, ``[detection]``
and ``[anomaly]`` and a top-level ``name``; docs/config.md documents every key. Built-in configs
(``tiny``, ``paper``) live in ``runtime/configs/``. Unknown keys, missing keys and wrong types are
errors naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from eventad.runtime.core.errors import InputError

BUILTIN_CONFIGS = ("tiny", "paper", "dagr-n", "dagr-s", "dagr-l")


@dataclass(frozen=True)
class SensorConfig:
    """Event sensor geometry in pixels (the graph normalises positions by it)."""

    width: int
    height: int


@dataclass(frozen=True)
class ImageConfig:
    """Image branch: a ResNet; frames are resized to (input_height, input_width)."""

    arch: str  # "resnet18" (BasicBlock [2,2,2,2]) or "resnet50" (Bottleneck [3,4,6,3])
    base_width: int  # conv1 channels; 64 is the standard ResNet
    input_height: int
    input_width: int
    mean: tuple[float, float, float]  # per input channel, frame values in [0, 1]
    std: tuple[float, float, float]
    resize: str  # "cubic" (EventAD's loader: cv2.INTER_CUBIC) or "linear"
    channel_order: str  # "bgr" (EventAD feeds cv2.imread's BGR order unchanged) or "rgb"
    conv1_hook: str  # "conv" (DAGr hooks conv1's output, before bn1/ReLU) or "relu"
    output_width: int  # DAGr output_dconv: layer3/4 -> 1x1 conv to this width (0: none)

    @property
    def stage_channels(self) -> tuple[int, int, int, int, int]:
        """Channels after conv1, layer1..layer4."""
        b = self.base_width
        if self.arch == "resnet18":
            return (b, b, 2 * b, 4 * b, 8 * b)
        return (b, 4 * b, 8 * b, 16 * b, 32 * b)


@dataclass(frozen=True)
class GraphConfig:
    """Event graph and the spline-convolution branch (DAGr)."""

    widths: tuple[int, ...]  # [input, conv_block1, layer2, layer3, layer4, layer5]
    radius: float  # normalised by the sensor width
    time_window_us: int  # normalisation of t (DAGr: 1 s)
    max_neighbors: int  # counting the self edge
    fifo_depth: int  # events kept per pixel
    kernel_size: int  # spline kernel size per dimension
    degree: int  # B-spline degree (1 supported)
    pool_grids: tuple[tuple[int, int], ...]  # (cells in x, cells in y) for pool1..pool4
    window_us: int  # batch runtime: events of (t_frame - window_us, t_frame] form one graph
    lut_max_bytes: int  # a layer's dense fp32 LUT is baked only if it fits this size

    @property
    def time_gate_us(self) -> int:
        """Time gate: int(radius * time_window)."""
        return int(self.radius * self.time_window_us)


@dataclass(frozen=True)
class DetectionConfig:
    """YOLOX-style heads on layer3/layer4 (CNN) and on graph layer4/layer5 outputs."""

    num_classes: int
    cnn_width: int  # 256 in the paper
    cnn_convs: int  # 3x3 convs per branch (YOLOX: 2)
    graph_width: int


@dataclass(frozen=True)
class AnomalyConfig:
    """EventAD anomaly head: two GRUs, attention over objects, fusion MLP."""

    event_hidden: int  # 256
    event_layers: int  # 2
    box_hidden: int  # 32
    fusion_hidden: int  # 256
    dropout: float  # 0.3
    max_objects: int  # 30
    nearest_nodes: int  # 5: fallback when no node lies in the box


@dataclass(frozen=True)
class ModelConfig:
    name: str
    sensor: SensorConfig
    image: ImageConfig
    graph: GraphConfig
    detection: DetectionConfig
    anomaly: AnomalyConfig
    source: str = field(default="<built-in>", compare=False)

    @property
    def detection_maps(self) -> list[tuple[int, int]]:
        """(h, w) of the two detection scales: DAGr's output sizes are the pool3 and pool4 grids."""
        (gx3, gy3), (gx4, gy4) = self.graph.pool_grids[2], self.graph.pool_grids[3]
        return [(gy3, gx3), (gy4, gx4)]

    @property
    def radius_px(self) -> int:
        return int(self.graph.radius * self.sensor.width + 1)

    @property
    def object_feature_dim(self) -> int:
        return self.graph.widths[-1]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("source")
        return json.loads(json.dumps(d))  # tuples -> lists

    def layer_io(self) -> list[tuple[int, int]]:
        """(C_in, C_out) of the five graph layers after fusion and position concat."""
        w = self.graph.widths
        return [(w[i] + w[i + 1] + 2, w[i + 1]) for i in range(len(w) - 1)]


_SECTIONS = {
    "sensor": SensorConfig,
    "image": ImageConfig,
    "graph": GraphConfig,
    "detection": DetectionConfig,
    "anomaly": AnomalyConfig,
}


def _coerce(value: Any, hint: Any, source: str, key: str) -> Any:
    origin = get_origin(hint)
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise InputError(source, "", field=key, expected="a list", got=repr(value))
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise InputError(
                source, "", field=key, expected=f"a list of {len(args)}", got=len(value)
            )
        return tuple(
            _coerce(v, a, source, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))
        )
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(source, "", field=key, expected="a number", got=repr(value))
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(source, "", field=key, expected="an integer", got=repr(value))
        return value
    if hint is str:
        if not isinstance(value, str):
            raise InputError(source, "", field=key, expected="a string", got=repr(value))
        return value
    raise TypeError(f"unsupported config type {hint}")  # pragma: no cover


def _section(cls: type, table: Any, source: str, prefix: str) -> Any:
    if not isinstance(table, dict):
        raise InputError(source, "", field=prefix, expected="a table", got=type(table).__name__)
    hints = get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise InputError(
            source, f"unknown key (known: {', '.join(names)})", field=f"{prefix}.{unknown[0]}"
        )
    missing = [n for n in names if n not in table]
    if missing:
        raise InputError(source, "missing key", field=f"{prefix}.{missing[0]}")
    values = {n: _coerce(table[n], hints[n], source, f"{prefix}.{n}") for n in names}
    return cls(**values)


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> ModelConfig:
    """Build and validate a ModelConfig from a parsed TOML/JSON document."""
    allowed = {"name", *_SECTIONS}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InputError(
            source, f"unknown key (known: {', '.join(sorted(allowed))})", field=unknown[0]
        )
    for key in allowed:
        if key not in data:
            raise InputError(source, "missing key", field=key)
    name = _coerce(data["name"], str, source, "name")
    parts = {k: _section(cls, data[k], source, k) for k, cls in _SECTIONS.items()}
    cfg = ModelConfig(name=name, source=source, **parts)
    _check_values(cfg, source)
    return cfg


def _check_values(cfg: ModelConfig, source: str) -> None:
    def bad(key: str, expected: str, got: object) -> InputError:
        return InputError(source, "", field=key, expected=expected, got=got)

    if cfg.image.arch not in ("resnet18", "resnet50"):
        raise bad("image.arch", "'resnet18' or 'resnet50'", repr(cfg.image.arch))
    g = cfg.graph
    if len(g.widths) != 6 or g.widths[0] != 1:
        raise bad("graph.widths", "6 widths starting with 1 (polarity)", list(g.widths))
    if len(g.pool_grids) != 4:
        raise bad("graph.pool_grids", "4 grids (pool1..pool4)", len(g.pool_grids))
    if g.degree != 1:
        raise bad("graph.degree", "1 (degree-1 open B-splines)", g.degree)
    if g.kernel_size < 2:
        raise bad("graph.kernel_size", ">= 2", g.kernel_size)
    if not 1 <= g.max_neighbors <= 64:
        raise bad("graph.max_neighbors", "1..64", g.max_neighbors)
    if g.fifo_depth < 1:
        raise bad("graph.fifo_depth", ">= 1", g.fifo_depth)
    if not 0 < g.radius < 1:
        raise bad("graph.radius", "0 < radius < 1", g.radius)
    for key, v in (
        ("sensor.width", cfg.sensor.width),
        ("sensor.height", cfg.sensor.height),
        ("image.input_height", cfg.image.input_height),
        ("image.input_width", cfg.image.input_width),
        ("graph.window_us", g.window_us),
        ("graph.time_window_us", g.time_window_us),
    ):
        if v <= 0:
            raise bad(key, "> 0", v)
    im = cfg.image
    if im.resize not in ("cubic", "linear"):
        raise bad("image.resize", "'cubic' or 'linear'", repr(im.resize))
    if im.channel_order not in ("bgr", "rgb"):
        raise bad("image.channel_order", "'bgr' or 'rgb'", repr(im.channel_order))
    if im.conv1_hook not in ("conv", "relu"):
        raise bad("image.conv1_hook", "'conv' or 'relu'", repr(im.conv1_hook))
    if im.output_width < 0:
        raise bad("image.output_width", ">= 0 (0: no output_dconv)", im.output_width)
    if cfg.anomaly.event_layers < 1:
        raise bad("anomaly.event_layers", ">= 1", cfg.anomaly.event_layers)


def load_config(name_or_path: str | Path) -> ModelConfig:
    """Load a built-in config by name (``tiny``, ``paper``) or a TOML/JSON file by path."""
    text_name = str(name_or_path)
    if text_name in BUILTIN_CONFIGS:
        ref = resources.files("eventad.runtime.configs").joinpath(f"{text_name}.toml")
        return config_from_dict(tomllib.loads(ref.read_text()), source=f"config '{text_name}'")
    path = Path(name_or_path)
    if not path.is_file():
        raise InputError(
            path, f"no such config file (built-in configs: {', '.join(BUILTIN_CONFIGS)})"
        )
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid TOML/JSON ({exc})") from None
    return config_from_dict(data, source=str(path))
