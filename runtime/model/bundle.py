"""The deployment bundle: the one format export and quantize write and the runtime reads.

A bundle is a folder (docs/bundle.md):
    manifest.json   format, version, config, geometry, graph parameters, files with sha256 and size,
                    precision per file, tool versions, parity results, MAC counts, provenance
    cnn.onnx        frame -> 5 fusion maps + 2 CNN detection maps
    head.onnx       one step of the anomaly head (object axis N dynamic)
    graph.npz       graph layers as arrays (LUTs / folded kernels, roots, biases, skips, det head)
Bundles are written to a temporary folder and renamed (`new_bundle`), so a failed write leaves
nothing behind. `load_bundle` is the one way every command opens a bundle: it checks the manifest
(keys, types, file names, config) and every listed file's size and sha256 before anything is
used, and raises InputError (exit 2) naming the offending file and field.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventad import __version__
from eventad.runtime.core.atomic import atomic_dir
from eventad.runtime.core.config import ModelConfig, config_from_dict
from eventad.runtime.core.errors import ChecksumError, InputError
from eventad.runtime.core.jsonfile import read_json

FORMAT = "eventad-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
REQUIRED_FILES = ("cnn.onnx", "head.onnx", "graph.npz")
REQUIRED_KEYS = (
    "format",
    "format_version",
    "config",
    "files",
    "precision",
    "graph",
    "frame",
    "sensor",
    "cnn",
    "head",
    "parity",
    "macs",
    "tools",
)
OBJECT_KEYS = tuple(k for k in REQUIRED_KEYS if k not in ("format", "format_version"))
PRECISIONS = ("fp32", "fp16", "int8")
_HEX = frozenset("0123456789abcdef")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc})") from None
    return h.hexdigest()


def is_bundle(path: str | Path) -> bool:
    """Whether ``path`` is a folder with a ``manifest.json`` (what `load_bundle` opens)."""
    path = Path(path)
    return path.is_dir() and (path / MANIFEST).is_file()


@dataclass(frozen=True)
class Bundle:
    """A loaded, verified bundle."""

    path: Path
    manifest: dict[str, Any]
    verified: bool = True

    @property
    def config(self) -> ModelConfig:
        return config_from_dict(self.manifest["config"], source=f"{self.path / MANIFEST}: config")

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def precision(self) -> dict[str, str]:
        return dict(self.manifest["precision"])

    def graph_arrays(self) -> dict[str, np.ndarray]:
        """All arrays of graph.npz (no pickles)."""
        path = self.file("graph.npz")
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        except (ValueError, OSError, zipfile.BadZipFile) as exc:
            raise InputError(path, f"not a readable npz archive ({exc})") from None

    def summary(self) -> dict[str, Any]:
        """What `eventad info BUNDLE` shows: config, files (precision, bytes, sha256), total
        bytes, parity (max abs error at export), MACs and provenance (created, source, tools,
        quantization). JSON-able; sizes in bytes."""
        m = self.manifest
        precision = self.precision
        files = {
            name: {
                "precision": precision.get(name),
                "size_bytes": int(entry["size"]),
                "sha256": entry["sha256"],
            }
            for name, entry in sorted(m["files"].items())
        }
        provenance = {
            "created": m.get("created"),
            "source": m.get("source"),
            "tools": m["tools"],
        }
        if "quantization" in m:
            provenance["quantization"] = m["quantization"]
        return {
            "kind": "bundle",
            "path": str(self.path),
            "format": m["format"],
            "format_version": m["format_version"],
            "verified": self.verified,
            "config": m["config"],
            "precision": precision,
            "files": files,
            "size_bytes": sum(f["size_bytes"] for f in files.values()),
            "parity": m["parity"],
            "macs": m["macs"],
            "provenance": provenance,
        }

    def graph_engine(self, engine: str = "numba", *, threads: int | None = None, providers=None):
        """The graph branch on ``engine``: "numba" (`graph_network`) or "onnx" (the features on
        graph.onnx in onnxruntime on ``providers``, runtime/graph/onnx_engine.py)."""
        from eventad.runtime.graph.onnx_engine import GRAPH_ENGINES, OnnxGraphNetwork

        if engine not in GRAPH_ENGINES:
            raise InputError(
                "--graph-engine", "unknown engine", expected=" or ".join(GRAPH_ENGINES), got=engine
            )
        net = self.graph_network()
        if engine == "numba":
            return net
        if "graph.onnx" not in self.manifest["files"]:
            raise InputError(
                self.path / MANIFEST,
                "this bundle has no graph.onnx (an older export): export or quantize it again "
                "with this version, or use --graph-engine numba",
                field="files",
            )
        return OnnxGraphNetwork(
            net,
            self.manifest["graph"],
            self.file("graph.onnx"),
            threads=threads,
            providers=providers,
        )

    def graph_network(self):
        """The numpy graph branch (eventad.runtime.graph.network.GraphNetwork)."""
        from eventad.runtime.graph.network import GraphNetwork

        arrays = self.graph_arrays()
        try:
            return GraphNetwork.from_arrays(arrays, self.manifest["graph"])
        except KeyError as exc:
            raise InputError(
                self.file("graph.npz"), "missing array", field=str(exc.args[0])
            ) from None


def load_bundle(path: str | Path, *, verify: bool = True) -> Bundle:
    """Open a bundle folder: the one path every command uses.

    Checks ``manifest.json`` (`check_manifest`) and, with ``verify`` (default), each listed
    file's size and sha256 (`verify_files`). Raises InputError / ChecksumError naming the file.
    """
    path = Path(path)
    mpath = path / MANIFEST
    if not path.is_dir():
        raise InputError(path, "no such bundle folder")
    if not mpath.is_file():
        raise InputError(mpath, "missing manifest (is this a bundle written by `eventad export`?)")
    manifest = read_json(mpath)
    check_manifest(manifest, mpath)
    if verify:
        verify_files(path, manifest["files"])
    return Bundle(path, manifest, verified=verify)


def check_manifest(manifest: dict[str, Any], mpath: Path) -> None:
    """Structure of a manifest: required keys and their types, format and version, file entries
    (plain names, 64-hex sha256, integer size), precision per listed file, a valid config."""
    for key in REQUIRED_KEYS:
        if key not in manifest:
            raise InputError(mpath, "missing key", field=key)
    if manifest["format"] != FORMAT:
        raise InputError(
            mpath, "", field="format", expected=repr(FORMAT), got=repr(manifest["format"])
        )
    if manifest["format_version"] != FORMAT_VERSION:
        raise InputError(
            mpath,
            "unsupported bundle version",
            field="format_version",
            expected=str(FORMAT_VERSION),
            got=manifest["format_version"],
        )
    for key in OBJECT_KEYS:
        if not isinstance(manifest[key], dict):
            raise InputError(
                mpath, "", field=key, expected="a JSON object", got=type(manifest[key]).__name__
            )
    files = manifest["files"]
    for name in REQUIRED_FILES:
        if name not in files:
            raise InputError(mpath, "file not listed", field=f"files.{name}")
    for name, entry in files.items():
        _check_file_entry(mpath, name, entry)
    for name, prec in manifest["precision"].items():
        if name not in files:
            raise InputError(mpath, "names a file not listed in files", field=f"precision.{name}")
        if prec not in PRECISIONS:
            raise InputError(
                mpath, "", field=f"precision.{name}", expected=" | ".join(PRECISIONS), got=prec
            )
    config_from_dict(manifest["config"], source=f"{mpath}: config")


def _check_file_entry(mpath: Path, name: str, entry: Any) -> None:
    field = f"files.{name}"
    if not name or name in (".", "..", MANIFEST) or "/" in name or "\\" in name:
        raise InputError(
            mpath, "", field=field, expected="a plain file name inside the bundle", got=repr(name)
        )
    if not isinstance(entry, dict):
        raise InputError(
            mpath, "", field=field, expected="{sha256, size}", got=type(entry).__name__
        )
    digest, size = entry.get("sha256"), entry.get("size")
    if not (isinstance(digest, str) and len(digest) == 64 and set(digest) <= _HEX):
        raise InputError(
            mpath, "", field=f"{field}.sha256", expected="64 lowercase hex digits", got=digest
        )
    if isinstance(size, bool) or not isinstance(size, int) or size < 0:
        raise InputError(mpath, "", field=f"{field}.size", expected="an integer >= 0", got=size)


def verify_files(path: Path, files: dict[str, Any]) -> None:
    """Each listed file exists with the manifest's size and sha256 (size first: it is free)."""
    for name, entry in files.items():
        fpath = path / name
        if not fpath.is_file():
            raise InputError(fpath, "listed in the manifest but missing")
        size = fpath.stat().st_size
        if size != entry["size"]:
            raise ChecksumError(
                fpath,
                "size differs from the manifest",
                field="size",
                expected=str(entry["size"]),
                got=size,
            )
        digest = sha256_file(fpath)
        if digest != entry["sha256"]:
            raise ChecksumError(
                fpath,
                "checksum mismatch (file changed or corrupted)",
                field="sha256",
                expected=entry["sha256"],
                got=digest,
            )


class BundleDraft:
    """A bundle being written in a temporary folder; `finalize` writes the manifest last."""

    def __init__(self, folder: Path) -> None:
        self.dir = folder
        self.manifest: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION}
        self.precision: dict[str, str] = {}

    def path(self, name: str, precision: str = "fp32") -> Path:
        """Path to write file ``name`` of the bundle; records its precision."""
        self.precision[name] = precision
        return self.dir / name

    def finalize(self) -> dict[str, Any]:
        files = {}
        for name in sorted(self.precision):
            fpath = self.dir / name
            if not fpath.is_file():
                raise FileNotFoundError(f"bundle file {name} was not written")
            files[name] = {"sha256": sha256_file(fpath), "size": fpath.stat().st_size}
        self.manifest["files"] = files
        self.manifest["precision"] = dict(self.precision)
        self.manifest.setdefault("created", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
        tools = self.manifest.setdefault("tools", {})
        tools.setdefault("eventad", __version__)
        tools.setdefault("numpy", np.__version__)
        (self.dir / MANIFEST).write_text(
            json.dumps(self.manifest, indent=2, sort_keys=False) + "\n"
        )
        return self.manifest


@contextlib.contextmanager
def new_bundle(out: str | Path, *, overwrite: bool = False) -> Iterator[BundleDraft]:
    """Write a bundle atomically: files go to a temp folder renamed onto ``out`` on success."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise InputError(out, "already exists (use --force to replace it)")
    with atomic_dir(out, overwrite=overwrite) as tmp:
        draft = BundleDraft(tmp)
        yield draft
        draft.finalize()
