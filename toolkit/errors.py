"""The toolkit's exception types: a bad input raises one of these, the CLI prints it on one line."""

from __future__ import annotations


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
