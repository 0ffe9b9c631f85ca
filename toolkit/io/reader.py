"""The one check of an input path: an existing file of a kind the reader takes (a .bag or .mcap by default)."""

from __future__ import annotations

import os
from pathlib import Path

from toolkit.errors import InputError

SUPPORTED_SUFFIXES = (".bag", ".mcap")


def check_input(
    path: str | os.PathLike[str], suffixes: tuple[str, ...] = SUPPORTED_SUFFIXES, what: str | None = None
) -> Path:
    """The path as a Path if it is an existing file named with one of `suffixes` (any case; none: any name), else
    an InputError; `what` names the kind of file wanted (default: the suffixes)."""
    p = Path(path)
    kinds = " or ".join(filter(None, [", ".join(suffixes[:-1]), *suffixes[-1:]]))
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        raise InputError(f"{p} is a directory; give a {what or kinds + ' file'}")
    if suffixes and p.suffix.lower() not in suffixes:
        raise InputError(f"{p}: unsupported file type {p.suffix!r}; expected {kinds}")
    return p
