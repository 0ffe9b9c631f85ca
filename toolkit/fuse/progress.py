"""The progress callback of a fuse run: called with each stage's name ("load", "filter", ...) as it starts."""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[str], None]


def no_progress(_stage: str) -> None:
    """The default callback: report nothing."""
