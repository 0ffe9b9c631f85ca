"""The toolkit's exception types: a bad input raises one of these, the CLI prints it on one line."""

from __future__ import annotations

import errno
import os


class ToolkitError(Exception):
    """Base of every error the toolkit raises for a user mistake or a bad input."""


class InputError(ToolkitError):
    """An input file or stream is missing, unreadable, malformed or lacks what is needed."""


class ConfigError(ToolkitError):
    """A configuration key or value is unknown, of the wrong type or out of range; `key` and `value` name the
    offending entry when there is one (callers decide by them, never by the message text)."""

    def __init__(self, message: str, *, key: str | None = None, value: object = None) -> None:
        super().__init__(message)
        self.key = key
        self.value = value


class AlignmentError(InputError):
    """Trajectories cannot be aligned (the matched positions do not spread)."""


class OutputExistsError(ToolkitError):
    """An output file exists and overwriting was not asked for."""


class MissingTopicError(InputError):
    """An input lacks topics that are needed; `missing` names them, `present` maps every topic there to its type."""

    def __init__(self, message: str, missing: tuple[str, ...], present: dict[str, str]) -> None:
        super().__init__(message)
        self.missing = tuple(missing)
        self.present = dict(present)


class DependencyError(ToolkitError):
    """An optional dependency that the requested feature needs is not installed."""


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: unwound like Ctrl-C (temporary outputs removed), reported as `error: terminated`, exit 143."""


# a full disk, a file-size or disk quota, a read-only filesystem: the output is not written (and nothing of it
# is left, toolkit.io.atomic), the user is told on one line
WRITE_FAULTS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS)

# errors of the file system, not of the toolkit: said on one line with what to do
_OS_HINTS = {
    errno.ENOSPC: "free some space or write elsewhere",
    errno.EDQUOT: "free some space or write elsewhere",
    errno.EFBIG: "the file system (or a file-size limit) refuses a file this large; write elsewhere",
    errno.EACCES: "check the permissions, or write elsewhere",
    errno.EPERM: "check the permissions, or write elsewhere",
    errno.EROFS: "write elsewhere",
    errno.ENOENT: "check that the folder exists",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "give a file name, not a folder",
    errno.EEXIST: "a file is in the way of an output; remove it or write elsewhere",
    errno.ENAMETOOLONG: "use a shorter name",
}


def os_error_message(err: OSError, filename: object = None) -> str | None:
    """One line for a file-system error (disk full, file too large, permission, missing folder), or None
    for an error that is not one of these (a bug: let its traceback show)."""
    hint = _OS_HINTS.get(err.errno) if isinstance(err.errno, int) else None
    if hint is None:
        return None
    what = err.strerror or os.strerror(err.errno)
    name = filename if filename is not None else err.filename
    where = f"{name}: " if name is not None else "writing an output: "
    if err.errno in WRITE_FAULTS:  # the output could not be written (disk full, file too large, read-only)
        where = f"cannot write {where}"
    return f"{where}{what.lower() if what else 'cannot write'}; {hint}"


def write_error(err: OSError, target: object) -> ToolkitError:
    """The one-line error for an output that could not be written: the final name, the reason, what to do."""
    what = err.strerror.lower() if err.strerror else str(err)
    hint = _OS_HINTS.get(err.errno) if isinstance(err.errno, int) else None
    return ToolkitError(f"cannot write {target}: {what}" + (f"; {hint}" if hint else ""))
