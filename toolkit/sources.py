"""A hash of some of the toolkit's own source files: what a cache is keyed by, so that results made by
other code are not reused."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parent  # the toolkit package


def source_hash(files: Iterable[Path], length: int = 16) -> str:
    """A hash of each file's path (relative to the package) and contents, in the order given."""
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(ROOT)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:length]
