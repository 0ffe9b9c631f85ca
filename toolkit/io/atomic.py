"""Write outputs to a temporary name beside the target and rename on success."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from toolkit.errors import OutputExistsError


def check_writable(path: Path, force: bool) -> None:
    """Refuse an existing output unless `force`; fail early, before any work is done."""
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass --force to overwrite it")
    if path.exists() and path.is_dir():
        raise OutputExistsError(f"{path} is a directory; give a file name")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], force: bool = True) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it to `path` only if the body succeeds."""
    target = Path(path)
    check_writable(target, force)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.partial-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            if tmp.is_dir():
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink()
