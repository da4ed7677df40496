"""Config schema: built-ins carry the published numbers; bad files give one clear error."""

from __future__ import annotations

import pytest

from eventad.runtime.core.config import load_config
from eventad.runtime.core.errors import InputError

TINY_TEXT = (
    __import__("importlib.resources")
    .resources.files("eventad.runtime.configs")
    .joinpath("tiny.toml")
    .read_text()
)


def test_paper_config_has_published_numbers():
    """shared/golden/README.md: 213x160 (640x480 / 3), ResNet-50 on BGR/255, radius 3 px."""
    cfg = load_config("paper")
    assert cfg.image.arch == "resnet50" and (cfg.image.input_height, cfg.image.input_width) == (
        160,
        213,
    )
    assert (cfg.sensor.width, cfg.sensor.height) == (213, 160)
    im = cfg.image
    assert (im.resize, im.channel_order, im.conv1_hook, im.output_width) == (
        "cubic",
        "bgr",
        "conv",
        256,
    )
    assert im.mean == (0.0, 0.0, 0.0) and im.std == (1.0, 1.0, 1.0)
    assert cfg.graph.widths == (1, 16, 64, 64, 64, 64)
    assert cfg.layer_io() == [(19, 16), (82, 64), (130, 64), (130, 64), (130, 64)]
    assert cfg.radius_px == 3 and cfg.graph.time_gate_us == 10_000
    assert cfg.detection_maps == [(10, 14), (5, 7)]
    assert cfg.graph.pool_grids == ((56, 40), (28, 20), (14, 10), (7, 5))
    assert cfg.graph.max_neighbors == 16 and cfg.graph.kernel_size == 5
    a = cfg.anomaly
    assert (a.event_hidden, a.event_layers, a.box_hidden, a.fusion_hidden) == (256, 2, 32, 256)


def test_tiny_config_graph_widths():
    assert load_config("tiny").graph.widths == (1, 16, 64, 32, 32, 32)


@pytest.mark.parametrize(
    "name, stem_width",
    [("dagr-n", 0.25), ("dagr-s", 0.5), ("dagr-l", 1.0)],
)
def test_dagr_variants_follow_the_yaml(name, stem_width):
    """uzh-rpg/dagr config/dagr-*-dsec.yaml: base_width 0.5, after_pool_width 1, net_stem_width
    -> widths per net.py [1, int(32*0.5), int(64*1), int(128*s) x3]; EventAD's resnet50 and
    213x160 geometry; everything else as `paper`."""
    cfg, paper = load_config(name), load_config("paper")
    s = int(stem_width * 128)
    assert cfg.name == name and cfg.graph.widths == (1, 16, 64, s, s, s)
    assert cfg.detection.graph_width == s
    assert cfg.image == paper.image and cfg.sensor == paper.sensor and cfg.anomaly == paper.anomaly
    assert cfg.graph.pool_grids == paper.graph.pool_grids and cfg.graph.radius == 0.01
    if name == "dagr-s":
        assert cfg.to_dict() | {"name": "paper"} == paper.to_dict()


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda s: s.replace("radius = 0.01", "radius = 0.01\nradious = 2"),
            "graph.radious: unknown key",
        ),
        (lambda s: s.replace("kernel_size = 5\n", ""), "graph.kernel_size: missing key"),
        (
            lambda s: s.replace("kernel_size = 5", 'kernel_size = "5"'),
            "graph.kernel_size: expected an integer",
        ),
        (
            lambda s: s.replace('arch = "resnet18"', 'arch = "vgg"'),
            "image.arch: expected 'resnet18' or 'resnet50'",
        ),
        (
            lambda s: s.replace("input_height = 128", "input_height = 0"),
            "image.input_height: expected > 0",
        ),
        (
            lambda s: s.replace("widths = [1, 16, 64, 32, 32, 32]", "widths = [1, 16]"),
            "graph.widths: expected 6 widths",
        ),
        (
            lambda s: s.replace("mean = [0.0, 0.0, 0.0]", "mean = [0.5]"),
            "image.mean: expected a list of 3",
        ),
        (lambda s: s.replace("[anomaly]", "[anomaly]\ncolour = 1"), "anomaly.colour: unknown key"),
        (lambda s: s + "\n[extra]\nx = 1\n", "extra: unknown key"),
        (lambda s: s.replace("degree = 1", "degree = 2"), "graph.degree: expected 1"),
    ],
)
def test_schema_errors_name_file_and_key(tmp_path, edit, message):
    path = tmp_path / "bad.toml"
    path.write_text(edit(TINY_TEXT))
    with pytest.raises(InputError) as exc:
        load_config(path)
    assert str(exc.value).startswith(str(path))
    assert message in str(exc.value)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(InputError, match="no such config file"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("name = ")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(bad)


def test_file_config_round_trip(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(TINY_TEXT.replace('name = "tiny"', 'name = "mine"'))
    cfg = load_config(path)
    assert cfg.name == "mine" and cfg.graph == load_config("tiny").graph
