"""The one check of an input path: an existing .bag or .mcap file (toolkit.io.topics reads it)."""

from __future__ import annotations

from pathlib import Path

from toolkit.errors import InputError

SUPPORTED_SUFFIXES = (".bag", ".mcap")


def check_input(path: str | Path) -> Path:
    """The path as a Path if it is an existing .bag or .mcap file, else an InputError."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        raise InputError(f"{p} is a directory; give a .bag or .mcap file")
    if p.suffix not in SUPPORTED_SUFFIXES:
        raise InputError(f"{p}: unsupported file type {p.suffix!r}; expected .bag or .mcap")
    return p
