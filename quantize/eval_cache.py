"""An on-disk cache of the fp32 bundle's end-to-end evaluation (`eventad quantize --eval-cache`).

Every `eventad quantize` run compares its candidates with the fp32 bundle evaluated on the
held-out split; that evaluation depends only on the bundle, the split's clips and the code, so
reruns (another ``--method``, ``--max-auc-drop`` ...) can reuse it. The key is the sha256 of:
the fp32 manifest (it holds every model file's sha256), dataset.json, the split name, each
clip folder's file names and sizes and its clip.json, and the eventad version. Entries are
JSON files ``<key>.json`` written atomically; an unreadable entry is ignored (recomputed).

The cached result carries the timings of the run that made it (fps, mResponse): deltas of
those between a cached fp32 run and a fresh int8 run mix two runs' machine load.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from eventad import __version__
from eventad.runtime.core.atomic import atomic_path
from eventad.runtime.core.errors import InputError


def cache_key(manifest: Path, dataset: Path, split: str, clips: Sequence[Path]) -> str:
    """sha256 (hex) of everything the fp32 evaluation depends on (see the module doc)."""
    h = hashlib.sha256()
    h.update(f"eventad {__version__}\0split {split}\0".encode())
    h.update(manifest.read_bytes())
    h.update(dataset.read_bytes() if dataset.is_file() else b"")
    for clip in clips:
        h.update(f"\0clip {Path(clip).name}\0".encode())
        for f in sorted(Path(clip).iterdir()):
            if f.is_file():
                h.update(f"{f.name}:{f.stat().st_size}\0".encode())
        meta = Path(clip) / "clip.json"
        if meta.is_file():
            h.update(meta.read_bytes())
    return h.hexdigest()


def cached_evaluation(
    cache_dir: str | Path,
    key: str,
    compute: Callable[[], dict[str, Any]],
    default: Callable[[object], object],
) -> tuple[dict[str, Any], bool]:
    """(result, hit): the cached result under ``key``, or ``compute()`` stored there.

    ``default``: the JSON fallback for numpy values (lists come back from the cache).
    """
    folder = Path(cache_dir)
    if folder.exists() and not folder.is_dir():
        raise InputError(folder, "is not a folder", field="--eval-cache")
    path = folder / f"{key}.json"
    if path.is_file():
        try:
            return json.loads(path.read_text()), True
        except (OSError, ValueError):
            pass  # unreadable: recompute and replace
    result = compute()
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(result, default=default))
    return result, False
