"""The deployment bundle: the one format export and quantize write and the runtime reads.

A bundle is a folder (docs/bundle.md):
    manifest.json   format, version, config, geometry, graph parameters, files with sha256 and size,
                    precision per file, tool versions, parity results, MAC counts, provenance
    cnn.onnx        frame -> 5 fusion maps + 2 CNN detection maps
    head.onnx       one step of the anomaly head (object axis N dynamic)
    graph.npz       graph layers as arrays (LUTs / folded kernels, roots, biases, skips, det head)
Bundles are written to a temporary folder and renamed (`new_bundle`), so a failed write leaves
nothing behind; loading verifies every file's size and sha256 before anything is used.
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
from eventad.runtime.atomic import atomic_dir
from eventad.runtime.config import ModelConfig, config_from_dict
from eventad.runtime.errors import ChecksumError, InputError
from eventad.runtime.jsonfile import read_json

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


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class Bundle:
    """A loaded, verified bundle."""

    path: Path
    manifest: dict[str, Any]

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

    def graph_network(self):
        """The numpy graph branch (eventad.runtime.gnn.GraphNetwork)."""
        from eventad.runtime.gnn import GraphNetwork

        arrays = self.graph_arrays()
        try:
            return GraphNetwork.from_arrays(arrays, self.manifest["graph"])
        except KeyError as exc:
            raise InputError(
                self.file("graph.npz"), "missing array", field=str(exc.args[0])
            ) from None


def load_bundle(path: str | Path, *, verify: bool = True) -> Bundle:
    """Read ``manifest.json`` of a bundle folder and verify each listed file's size and sha256."""
    path = Path(path)
    mpath = path / MANIFEST
    if not path.is_dir():
        raise InputError(path, "no such bundle folder")
    if not mpath.is_file():
        raise InputError(mpath, "missing manifest (is this a bundle written by `eventad export`?)")
    manifest = read_json(mpath)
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
    files = manifest["files"]
    for name in REQUIRED_FILES:
        if name not in files:
            raise InputError(mpath, "file not listed", field=f"files.{name}")
    if verify:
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
    return Bundle(path, manifest)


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
