"""The project's error types. Every user-facing failure is one of these.

`InputError` means the user gave something we cannot use (a file, a field, a flag): the CLI
prints its message on one line and exits 2. `EventADError` is the base; anything else that
escapes is an internal error (exit 1).
"""

from __future__ import annotations

from pathlib import Path


class EventADError(Exception):
    """Base class of the project's own errors."""

    exit_code = 1


class InputError(EventADError, ValueError):
    """Bad input: names the source (file or flag), the field and what was expected.

    Message form: ``<source>: <field>: <message>; expected <expected>, got <got>; <hint>``
    (parts may be omitted); ``hint`` says what the user can do about it.
    """

    exit_code = 2

    def __init__(
        self,
        source: str | Path | None,
        message: str,
        *,
        field: str | None = None,
        expected: str | None = None,
        got: object | None = None,
        hint: str | None = None,
    ) -> None:
        parts = []
        if source is not None:
            parts.append(str(source))
        if field is not None:
            parts.append(field)
        text = message
        if expected is not None:
            text += f"{'; ' if message else ''}expected {expected}"
            if got is not None:
                text += f", got {got}"
        if hint:
            text += f"{'; ' if text else ''}{hint}"
        parts.append(text)
        super().__init__(": ".join(parts))
        self.source = None if source is None else str(source)
        self.field = field
        self.hint = hint


class ChecksumError(InputError):
    """A bundle file whose sha256 or size does not match the manifest."""


class MissingExtraError(EventADError, ImportError):
    """An optional dependency is missing; says which extra installs it."""

    exit_code = 2

    def __init__(self, module: str, extra: str) -> None:
        super().__init__(
            f"this needs the optional module '{module}': pip install 'eventad-deploy[{extra}]'"
        )


def require_module(module: str, extra: str):
    """Import ``module`` or raise MissingExtraError naming the extra that provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError(module, extra) from exc
