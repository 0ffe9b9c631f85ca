"""Outputs that appear only when complete: written under a temporary name (with this process's PID) beside
the target, committed by rename (or, without --force, by an exclusive link) only when the whole write
succeeded; never on an exception. Several outputs of one run commit together (`OutputGroup`)."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

from toolkit.errors import InputError, OutputExistsError, ToolkitError, write_error

TEMP_RE = re.compile(r"^\..+\.partial-(\d+)$")
_RENAME_NOREPLACE = 1


def temp_name(target: Path) -> Path:
    """The temporary name of `target` while this process writes it: `.name.partial-PID` in the same folder."""
    return target.with_name(f".{target.name}.partial-{os.getpid()}")


def check_writable(path: Path, force: bool) -> None:
    """Refuse an existing output unless `force`; fail early, before any work is done."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass --force to overwrite it")
    if path.exists() and path.is_dir():
        raise OutputExistsError(f"{path} is a directory; give a file name")


def check_not_input(outputs: Iterable[str | os.PathLike[str]], inputs: Iterable[str | os.PathLike[str]]) -> None:
    """Refuse an output that is one of the inputs (the same file by device and inode, whatever its name)."""
    ins = []
    for p in inputs:
        with contextlib.suppress(OSError):
            st = os.stat(p)
            ins.append((Path(p), st.st_dev, st.st_ino))
    for out in outputs:
        try:
            st = os.stat(out)
        except OSError:
            continue
        for p, dev, ino in ins:
            if (st.st_dev, st.st_ino) == (dev, ino):
                raise InputError(f"{out} is the input {p}; writing it would destroy the input: choose another name")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    except OverflowError:
        return False
    return True


def remove_stale_temps(folder: Path) -> list[Path]:
    """Remove the temporary files left in `folder` by processes that died (their PID is in the name)."""
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = TEMP_RE.match(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        p = Path(folder) / name
        with contextlib.suppress(OSError):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
    return removed


def _remove(p: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink()


def _renameat2_noreplace(src: Path, dst: Path) -> bool:
    """rename(src, dst) failing with FileExistsError when dst exists (Linux renameat2); False: unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    rc = fn(at_fdcwd, os.fsencode(src), at_fdcwd, os.fsencode(dst), _RENAME_NOREPLACE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(dst))


def _publish_exclusive(tmp: Path, target: Path) -> None:
    """Give `tmp` the name `target` unless `target` exists (two runs cannot both win)."""
    if not tmp.is_dir():
        try:
            os.link(tmp, target)
            tmp.unlink()
            return
        except FileExistsError:
            raise
        except OSError as err:
            if err.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
                raise
    if _renameat2_noreplace(tmp, target):
        return
    if target.exists() or target.is_symlink():  # no exclusive primitive here: the best check there is
        raise FileExistsError(errno.EEXIST, "File exists", str(target))
    os.rename(tmp, target)


class OutputGroup:
    """The outputs of one run: each written to `temp(path)`, all committed together by `commit()`.

    Without `force` the commit is exclusive: when any target exists by then (another run won the race),
    nothing of this group is published and OutputExistsError is raised. With `force` an old file keeps
    its name until the new one is complete. Uncommitted temporaries are removed by `discard()`."""

    def __init__(self, targets: Iterable[str | os.PathLike[str]], force: bool = False) -> None:
        self.force = force
        self.targets = [Path(t) for t in targets]
        self.temps: dict[Path, Path] = {}
        for t in self.targets:
            check_writable(t, force)

    def temp(self, target: str | os.PathLike[str]) -> Path:
        """The temporary path to write `target` into (its folder is created; dead runs' temps there removed)."""
        target = Path(target)
        if target not in self.temps:
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise write_error(err, target) from err
            remove_stale_temps(target.parent)
            tmp = temp_name(target)
            _remove(tmp)
            self.temps[target] = tmp
        return self.temps[target]

    def commit(self) -> None:
        """Publish every temporary under its final name (exclusively unless `force`)."""
        pending = [(self.temps[t], t) for t in self.targets if t in self.temps]
        for tmp, _t in pending:
            if not tmp.exists():
                raise ToolkitError(f"internal: {tmp} was never written")
        try:
            if self.force:
                for tmp, t in pending:
                    if tmp.is_dir() and t.is_dir():
                        old = t.with_name(f".{t.name}.old-{os.getpid()}")
                        os.rename(t, old)
                        os.rename(tmp, t)
                        shutil.rmtree(old, ignore_errors=True)
                    else:
                        os.replace(tmp, t)
                return
            done: list[Path] = []
            try:
                for tmp, t in pending:
                    _publish_exclusive(tmp, t)
                    done.append(t)
            except FileExistsError:
                for t in done:  # ours, published a moment ago: take them back so the run leaves nothing
                    _remove(t)
                raise OutputExistsError(
                    f"{t} appeared while this run was writing it (another run?); nothing written: "
                    "pass --force to overwrite"
                ) from None
        finally:
            self.discard()

    def discard(self) -> None:
        """Remove every temporary still there."""
        for tmp in self.temps.values():
            _remove(tmp)


@contextlib.contextmanager
def output_group(targets: Iterable[str | os.PathLike[str]], force: bool = False) -> Iterator[OutputGroup]:
    """`with output_group([a, b], force) as g:` write `g.temp(a)`, `g.temp(b)`; committed together on success."""
    group = OutputGroup(targets, force)
    try:
        yield group
        group.commit()
    finally:
        group.discard()


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], force: bool = True) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; publish it as `path` only if the body succeeds."""
    with output_group([path], force) as group:
        yield group.temp(path)


def write_text(path: str | os.PathLike[str], text: str, force: bool = True) -> Path:
    """Write a UTF-8 text file all-or-nothing (atomic_output); returns its path."""
    with atomic_output(path, force) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike[str], names: Iterable[str], force: bool = False) -> Iterator[Path]:
    """Yield a folder to write the files `names` into, published as the folder `path` when the body succeeds.

    A new folder is built under a temporary name and renamed into place whole; into an existing folder,
    the files are committed together (`OutputGroup`), so other files there are kept."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out} is a file; give a folder")
    if not out.exists():
        with output_group([out], force=False) as group:
            tmp = group.temp(out)
            tmp.mkdir()
            yield tmp
        return
    names = list(names)
    stage = out / f".staging.partial-{os.getpid()}"
    with output_group([out / n for n in names], force) as group:
        remove_stale_temps(out)
        stage.mkdir(exist_ok=True)
        try:
            yield stage
            for n in names:
                if (stage / n).exists():
                    os.rename(stage / n, group.temp(out / n))
            group.targets = [out / n for n in names if (out / n) in group.temps]
        finally:
            _remove(stage)
