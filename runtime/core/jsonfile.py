"""Reading JSON documents the user gives us, with one clear error per problem."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from eventad.runtime.core.errors import InputError


def read_json(path: str | Path, *, want_object: bool = True) -> Any:
    """Parse ``path``; InputError when it is missing, not JSON, or (``want_object``) not an object."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    if want_object and not isinstance(data, dict):
        raise InputError(path, "", expected="a JSON object", got=type(data).__name__)
    return data
