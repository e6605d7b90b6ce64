"""Optional simulator packages: each adapter's simulator is an extra of `equibridge-adapters`, so
that the core installs alone and a missing simulator is reported in one line naming its extra."""

from __future__ import annotations

import importlib
from typing import Any

DIST = "equibridge-adapters"


class MissingExtra(ImportError):
    """A simulator package that is not installed; the message says which extra brings it."""

    def __init__(self, extra: str, cause: ImportError) -> None:
        missing = cause.name or str(cause)
        super().__init__(f"{DIST}[{extra}] is needed: pip install '{DIST}[{extra}]' (cannot import {missing})",
                         name=cause.name)
        self.extra = extra


class Absent:
    """Stands in for a package of an extra that is not installed: any use raises `MissingExtra`,
    so the adapter module still imports and its `main` can say so in one line."""

    def __init__(self, error: MissingExtra) -> None:
        self.error = error

    def __getattr__(self, name: str) -> Any:
        raise self.error


def optional_import(module: str, extra: str) -> Any:
    """`module`, or an `Absent` naming `extra` when it cannot be imported."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        return Absent(MissingExtra(extra, e))


def require(*modules: Any) -> None:
    """Exits with the one-line message of the first missing package (for an adapter's `main`)."""
    for m in modules:
        if isinstance(m, Absent):
            raise SystemExit(str(m.error))
