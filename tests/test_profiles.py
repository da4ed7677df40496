"""Chip profiles: every shipped profile loads; schema errors name the file and the key."""

from __future__ import annotations

import re
import tomllib
from importlib import resources

import pytest

from eventad.runtime.capacity.chip_profiles import (
    ASSUMPTION_NAMES,
    list_profiles,
    load_all_profiles,
    load_profile,
)
from eventad.runtime.core.errors import InputError

EXPECTED = {
    "paper-parker",
    "paper-xavier",
    "paper-orin",
    "paper-atlan",
    "paper-thor",
    "jetson-agx-orin-64gb",
    "jetson-agx-orin-32gb",
    "jetson-orin-nx-16gb",
    "jetson-orin-nx-8gb",
    "jetson-orin-nano-8gb",
    "jetson-orin-nano-4gb",
    "drive-agx-orin",
    "jetson-agx-xavier",
    "jetson-tx2",
    "jetson-agx-thor",
}

# Figures typed in from shared/reference/chips.md (independent of the TOML files).
PAPER_TABLE = {
    "paper-parker": (1, "TOPS"),
    "paper-xavier": (30, "TOPS"),
    "paper-orin": (254, "TOPS"),
    "paper-atlan": (1000, "TOPS"),
    "paper-thor": (2000, "TFLOPS"),
}
AGX_ORIN_64_MODES = {  # sparse INT8 GPU / 2 DLAs / total
    "MAXN": (60, 171, 105, 275),
    "50W": (50, 109, 92, 200),
    "30W": (30, 41, 90, 131),
    "15W": (15, 14, 40, 54),
}
MODULE_SPARSE_TOTAL = {
    "jetson-agx-orin-64gb": 275,
    "jetson-agx-orin-32gb": 200,
    "jetson-orin-nx-16gb": 100,
    "jetson-orin-nx-8gb": 70,
    "jetson-orin-nano-8gb": 40,
    "jetson-orin-nano-4gb": 20,
}
BANDWIDTH = {
    "jetson-agx-orin-64gb": 204.8,
    "jetson-agx-orin-32gb": 204.8,
    "jetson-orin-nx-16gb": 102,
    "jetson-orin-nx-8gb": 102,
    "jetson-orin-nano-8gb": 68,
    "jetson-orin-nano-4gb": 34,
    "drive-agx-orin": 204.8,
    "jetson-agx-xavier": 137,
    "jetson-tx2": 59.7,
    "jetson-agx-thor": 273,
}


def test_shipped_profiles_are_package_data():
    files = {p.name for p in resources.files("eventad.profiles").iterdir()}
    assert {f"{n}.toml" for n in EXPECTED} <= files
    assert set(list_profiles()) == EXPECTED


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_shipped_profile_loads(name):
    p = load_profile(name)
    assert p.name == name
    assert p.compute, "at least one compute figure"
    for c in p.compute + tuple(c for m in p.power_modes for c in m.compute):
        assert c.value > 0
        assert c.figure.source.strip()
        if c.figure.basis == "derived":
            assert c.figure.derivation
        assert c.figure.unit == ("TOPS" if c.precision == "int8" else c.figure.unit)
    for a in ("gather_efficiency", "dense_efficiency", "bandwidth_efficiency"):
        fac = p.assumption(a)
        assert fac is not None and fac.assumption and 0 < fac.value <= 1 and fac.note
        assert fac.precision is None and fac.key == a
        assert p.assumption(a, "int8") is fac  # no int8-scoped entry shipped: the generic one


def test_paper_table_figures_and_atlan_cancelled():
    for name, (value, unit) in PAPER_TABLE.items():
        p = load_profile(name)
        assert p.kind == "paper-table"
        assert (p.headline.value, p.headline.figure.unit) == (value, unit)
        assert len(p.compute) == 1
    assert load_profile("paper-atlan").status == "cancelled"
    assert load_profile("paper-thor").headline.precision == "fp8"
    assert all(load_profile(n).status == "released" for n in EXPECTED - {"paper-atlan"})


def test_module_figures_match_chips_md():
    for name, sparse in MODULE_SPARSE_TOTAL.items():
        p = load_profile(name)
        assert p.headline.label() == f"total int8 sparse {sparse:g} TOPS"
        dense = p.find_compute("total", "int8", "dense")
        assert dense is not None and dense.value == pytest.approx(sparse / 2)
    for name, bw in BANDWIDTH.items():
        p = load_profile(name)
        assert p.memory.bandwidth.value == pytest.approx(bw)
        assert p.memory.bandwidth.unit == "GB/s"


def test_dense_figures_derived_from_sparse_are_half():
    for p in load_all_profiles():
        for mode in [None, *[m.name for m in p.power_modes]]:
            figs = p.compute if mode is None else p.mode(mode).compute
            for c in figs:
                if c.sparsity != "dense" or c.figure.basis != "derived":
                    continue
                sparse = p.find_compute(c.engine, c.precision, "sparse", mode)
                if sparse is not None and "sparse / 2" in (c.figure.derivation or ""):
                    assert c.value == pytest.approx(sparse.value / 2), (p.name, mode, c.label())


def test_agx_orin_64gb_power_modes():
    p = load_profile("jetson-agx-orin-64gb")
    assert [m.name for m in p.power_modes] == list(AGX_ORIN_64_MODES)
    for name, (watts, gpu, dla, total) in AGX_ORIN_64_MODES.items():
        m = p.mode(name)
        assert m.watts == watts
        assert p.find_compute("gpu", "int8", "sparse", name).value == gpu
        assert p.find_compute("dla", "int8", "sparse", name).value == dla
        assert p.find_compute("total", "int8", "sparse", name).value == total
        assert p.find_compute("gpu", "int8", "dense", name).value == pytest.approx(gpu / 2)
    with pytest.raises(InputError, match="no power mode 'TURBO'"):
        p.mode("TURBO")


def test_missing_figures_are_absent_not_zero():
    thor = load_profile("jetson-agx-thor")
    assert thor.find_compute("total", "int8", "dense") is None
    assert thor.find_compute("gpu", "fp32", "dense") is None
    assert load_profile("drive-agx-orin").memory.size is None
    assert load_profile("paper-orin").memory.bandwidth is None
    nano = load_profile("jetson-orin-nano-8gb")
    assert nano.find_compute("dla", "int8", "sparse") is None  # the Nano has no DLA
    super_mode = nano.mode("MAXN Super")
    assert super_mode.memory.bandwidth.value == 102 and super_mode.watts == 25


def test_drive_orin_dense_figure_is_labelled_assumption():
    c = load_profile("drive-agx-orin").find_compute("total", "int8", "dense")
    assert c.value == 127 and c.figure.assumption and c.figure.basis == "derived"


# --------------------------------------------------------------------------- schema errors

VALID = """\
schema = 1
name = "my-chip"
display_name = "My chip"
kind = "module"
status = "released"
source = "test"

[[compute]]
engine = "gpu"
precision = "int8"
sparsity = "dense"
value = 10
unit = "TOPS"
basis = "vendor-peak"
source = "test"

[memory.bandwidth]
value = 100
unit = "GB/s"
basis = "vendor-peak"
source = "test"

[[power_modes]]
name = "10W"
watts = 10
source = "test"

[assumptions.gather_efficiency]
value = 0.1
unit = "fraction"
assumption = true
note = "test"
"""


def _write(tmp_path, text, name="my-chip"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_valid_fixture_loads(tmp_path):
    p = load_profile(_write(tmp_path, VALID))
    assert p.find_compute("gpu", "int8", "dense").value == 10
    assert p.memory.bandwidth.value == 100 and p.power_modes[0].watts == 10
    assert tomllib.loads(VALID)["name"] == p.name


@pytest.mark.parametrize(
    ("old", "new", "key", "what"),
    [
        ('unit = "TOPS"\n', "", "compute[0].unit", "missing key"),
        ('unit = "TOPS"', 'unit = "GOPS"', "compute[0].unit", "wrong unit"),
        ('unit = "TOPS"', 'unit = "TFLOPS"', "compute[0].unit", "'TOPS'"),
        ("value = 10\n", "valu = 10\n", "compute[0].valu", "unknown key"),
        ('unit = "GB/s"', 'unit = "GB"', "memory.bandwidth.unit", "wrong unit"),
        (
            'unit = "fraction"',
            'unit = "percent"',
            "assumptions.gather_efficiency.unit",
            "wrong unit",
        ),
        ("value = 0.1", "value = 1.5", "assumptions.gather_efficiency.value", "<= 1"),
        ("value = 10\n", "value = 0\n", "compute[0].value", "> 0"),
        ('sparsity = "dense"', 'sparsity = "half"', "compute[0].sparsity", "'sparse'"),
        (
            'basis = "vendor-peak"\nsource = "test"\n\n[memory',
            'basis = "derived"\nsource = "test"\n\n[memory',
            "compute[0].derivation",
            "how it was derived",
        ),
        ('kind = "module"', 'kind = "host"', "compute[0].basis", "host profile"),
        ('status = "released"', 'status = "shipping?"', "status", "'cancelled'"),
        ('name = "my-chip"', 'name = "other"', "name", "my-chip"),
        ("schema = 1", "schema = 2", "schema", "expected 1"),
        ("watts = 10", 'watts = "10"', "power_modes[0].watts", "a number"),
        (
            'source = "test"\n\n[[compute]]',
            'source = "test"\ncolour = "red"\n\n[[compute]]',
            "colour",
            "unknown key",
        ),
        ('display_name = "My chip"\n', "", "display_name", "missing key"),
        (
            "assumption = true",
            "assumption = false",
            "assumptions.gather_efficiency.source",
            "measurement",
        ),
    ],
)
def test_schema_errors_name_file_and_key(tmp_path, old, new, key, what):
    assert old in VALID
    path = _write(tmp_path, VALID.replace(old, new, 1))
    with pytest.raises(InputError) as exc:
        load_profile(path)
    msg = str(exc.value)
    assert msg.startswith(str(path)), msg
    assert f": {key}:" in msg or msg.endswith(f": {key}") or f": {key}: " in msg, msg
    assert what in msg, msg


def test_duplicate_compute_figure_is_an_error(tmp_path):
    block = VALID[VALID.index("[[compute]]") : VALID.index("[memory")]
    path = _write(tmp_path, VALID.replace(block, block + block, 1))
    with pytest.raises(InputError, match=re.escape("compute[1]") + ".*duplicate"):
        load_profile(path)


def test_invalid_toml_and_unknown_name(tmp_path):
    path = _write(tmp_path, "name = [unclosed")
    with pytest.raises(InputError, match=re.escape(str(path)) + ".*not valid TOML"):
        load_profile(path)
    with pytest.raises(InputError, match="unknown chip profile 'no-such-chip'.*paper-orin"):
        load_profile("no-such-chip")


# --------------------------------------------------------------------------- per-precision factors

SCOPED = (
    VALID
    + """
[assumptions.dense_efficiency]
value = 0.5
unit = "fraction"
assumption = true
note = "test"

[assumptions.async_gather_efficiency]
value = 0.02
unit = "fraction"
assumption = true
note = "test"

[assumptions.update_overhead_us]
value = 40
unit = "us"
assumption = true
note = "test"

[assumptions.int8.gather_efficiency]
value = 0.05
unit = "fraction"
assumption = true
note = "int8 gather"

[assumptions.int8.update_overhead_us]
value = 25.5
unit = "us"
assumption = false
note = "int8 overhead"
source = "measured here"
"""
)


def test_precision_scoped_factors_and_fallback(tmp_path):
    p = load_profile(_write(tmp_path, SCOPED))
    assert [a.key for a in p.assumptions] == [
        "gather_efficiency",
        "dense_efficiency",
        "async_gather_efficiency",
        "update_overhead_us",
        "int8.gather_efficiency",
        "int8.update_overhead_us",
    ]
    g, g8 = p.assumption("gather_efficiency"), p.assumption("gather_efficiency", "int8")
    assert (g.value, g.precision) == (0.1, None)
    assert (g8.value, g8.precision, g8.note, g8.unit) == (0.05, "int8", "int8 gather", "fraction")
    # no fp16 entry: the generic one; no entry at all: None
    assert p.assumption("gather_efficiency", "fp16") is g
    assert p.assumption("dense_efficiency", "int8").value == 0.5
    assert p.assumption("bandwidth_efficiency") is None
    assert p.assumption("bandwidth_efficiency", "int8") is None
    # the new names: a fraction, and a duration in microseconds (no upper bound of 1)
    assert p.assumption("async_gather_efficiency", "int8").value == 0.02
    u, u8 = p.assumption("update_overhead_us"), p.assumption("update_overhead_us", "int8")
    assert (u.value, u.unit, u.precision) == (40.0, "us", None)
    assert (u8.value, u8.assumption, u8.source) == (25.5, False, "measured here")
    with pytest.raises(ValueError, match="gather_eff"):
        p.assumption("gather_eff")
    with pytest.raises(ValueError, match="int4"):
        p.assumption("gather_efficiency", "int4")
    assert "update_overhead_us" in ASSUMPTION_NAMES


@pytest.mark.parametrize(
    ("old", "new", "key", "what"),
    [
        (
            'value = 40\nunit = "us"',
            'value = 40\nunit = "fraction"',
            "assumptions.update_overhead_us.unit",
            "'us'",
        ),
        (
            'value = 40\nunit = "us"',
            'value = 0\nunit = "us"',
            "assumptions.update_overhead_us.value",
            "> 0",
        ),
        (
            'value = 0.02\nunit = "fraction"',
            'value = 2\nunit = "fraction"',
            "assumptions.async_gather_efficiency.value",
            "<= 1",
        ),
        (
            'value = 0.02\nunit = "fraction"',
            'value = 0.02\nunit = "us"',
            "assumptions.async_gather_efficiency.unit",
            "'fraction'",
        ),
        (
            "[assumptions.int8.gather_efficiency]",
            "[assumptions.int4.gather_efficiency]",
            "assumptions.int4",
            "unknown key",
        ),
        (
            "[assumptions.int8.gather_efficiency]",
            "[assumptions.int8.gather]",
            "assumptions.int8.gather",
            "unknown key",
        ),
        ("value = 0.05", "value = 1.5", "assumptions.int8.gather_efficiency.value", "<= 1"),
        (
            'value = 0.05\nunit = "fraction"',
            'value = 0.05\nunit = "us"',
            "assumptions.int8.gather_efficiency.unit",
            "wrong unit",
        ),
        (
            'value = 25.5\nunit = "us"',
            'value = 25.5\nunit = "ms"',
            "assumptions.int8.update_overhead_us.unit",
            "'us'",
        ),
        (
            'note = "int8 gather"',
            'note = "int8 gather"\ncolour = 1',
            "assumptions.int8.gather_efficiency.colour",
            "unknown key",
        ),
        (
            'source = "measured here"\n',
            "",
            "assumptions.int8.update_overhead_us.source",
            "measurement",
        ),
        ('note = "int8 overhead"', "", "assumptions.int8.update_overhead_us.note", "missing key"),
    ],
)
def test_scoped_schema_errors_name_the_dotted_key(tmp_path, old, new, key, what):
    assert old in SCOPED
    path = _write(tmp_path, SCOPED.replace(old, new, 1))
    with pytest.raises(InputError) as exc:
        load_profile(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: {key}: "), msg
    assert what in msg, msg


def test_scoped_factor_in_a_host_profile_must_be_measured(tmp_path):
    host = (
        SCOPED.replace('kind = "module"', 'kind = "host"')
        .replace("vendor-peak", "measured")
        .replace("assumption = true", "assumption = false")
        .replace('note = "test"', 'note = "test"\nsource = "m"')
        .replace('note = "int8 gather"', 'note = "int8 gather"\nsource = "m"')
    )
    p = load_profile(_write(tmp_path, host))
    assert p.kind == "host" and not any(a.assumption for a in p.assumptions)
    bad = host.replace(
        'assumption = false\nnote = "int8 gather"', 'assumption = true\nnote = "int8 gather"'
    )
    with pytest.raises(
        InputError,
        match=re.escape("assumptions.int8.gather_efficiency.assumption")
        + ".*host profile is measured",
    ):
        load_profile(_write(tmp_path, bad))


# --------------------------------------------------------------------------- the cpu engine

MODULES = [n for n in EXPECTED if not n.startswith("paper-")]
_DERIVATION = re.compile(
    r"^(\d+) cores x ([\d.]+) GHz x (\d+) (FLOP|int8 ops)/cycle/core = ([\d.]+) (TFLOPS|TOPS); "
)


def _cpu_cores(hardware_cpu: str) -> int:
    """Cores from the [hardware] cpu string (chips.md's CPU column): '12x Arm Cortex-A78AE',
    '2x NVIDIA Denver2 + 4x Arm Cortex-A57'."""
    return sum(int(n) for n in re.findall(r"(\d+)x ", hardware_cpu))


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_has_a_derived_cpu_engine(name):
    """fp32 and int8 dense cpu figures, derived = cores x clock x ops/cycle/core, with the core
    count equal to the profile's chips.md CPU column and the arithmetic redone here."""
    p = load_profile(name)
    cores = _cpu_cores(dict(p.hardware)["cpu"])
    per_cycle = {}
    for precision, unit, kind in (("fp32", "TFLOPS", "FLOP"), ("int8", "TOPS", "int8 ops")):
        c = p.find_compute("cpu", precision, "dense")
        assert c is not None and c.figure.basis == "derived" and c.figure.unit == unit
        m = _DERIVATION.match(c.figure.derivation)
        assert m, c.figure.derivation
        n, ghz, ops, what, value, u = m.groups()
        assert (int(n), what, u) == (cores, kind, unit)
        assert float(value) == pytest.approx(c.value, rel=1e-5)
        assert c.value == pytest.approx(cores * float(ghz) * int(ops) / 1e3, rel=1e-5)
        assert "chips.md" in c.figure.source and "clock" in c.figure.source
        per_cycle[precision] = int(ops)
    # SIMD arithmetic: int8 at least twice fp32 per cycle (4 bytes vs 1 per lane, dot or MAC)
    assert per_cycle["int8"] >= 2 * per_cycle["fp32"]
    a = p.assumption("cpu_gather_efficiency")
    a8 = p.assumption("cpu_gather_efficiency", "int8")
    assert a is not None and a.assumption and a.source and "per core" in a.source
    assert a8 is not None and a8.precision == "int8" and a8.value < a.value
    assert "Planning factor" in a.note


def test_cpu_clock_and_core_assumptions_are_labelled():
    # no clock for DRIVE Orin in chips.md; Carmel / Denver2+A57 SIMD widths are assumed
    for name in ("drive-agx-orin", "jetson-agx-xavier", "jetson-tx2"):
        assert load_profile(name).find_compute("cpu", "int8", "dense").figure.assumption
    assert (
        not load_profile("jetson-agx-orin-64gb")
        .find_compute("cpu", "fp32", "dense")
        .figure.assumption
    )
    assert load_profile("jetson-agx-orin-64gb").find_compute("cpu", "fp32", "dense").value == (
        pytest.approx(12 * 2.2 * 16 / 1e3)
    )


def test_paper_rows_have_no_cpu_engine():
    for name in EXPECTED:
        if name.startswith("paper-"):
            assert load_profile(name).find_compute("cpu", "int8", "dense") is None


def test_cpu_gather_efficiency_is_a_fraction(tmp_path):
    text = (resources.files("eventad.profiles") / "jetson-orin-nx-8gb.toml").read_text()
    bad = text.replace(
        "[assumptions.cpu_gather_efficiency]\nvalue = 0.08",
        "[assumptions.cpu_gather_efficiency]\nvalue = 1.5",
    )
    assert bad != text
    path = tmp_path / "jetson-orin-nx-8gb.toml"
    path.write_text(bad)
    with pytest.raises(InputError, match=r"assumptions\.cpu_gather_efficiency\.value"):
        load_profile(path)
