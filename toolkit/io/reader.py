"""Read messages from ROS 1 bags and MCAP files (ROS 1 or ROS 2 encoding) through rosbags' AnyReader.

Every low-level failure (truncated file, bad chunk, unknown type) is re-raised as InputError naming
the file, so the CLI can print one line instead of a traceback.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from toolkit.errors import InputError

SUPPORTED_SUFFIXES = (".bag", ".mcap")


@dataclass(frozen=True)
class Message:
    """One deserialized message: topic, rosbags type name, log (record) time, message object."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


def _reader_errors() -> tuple[type[BaseException], ...]:
    # rosbags raises these (and AssertionError/KeyError/RuntimeError/struct.error on corrupt data).
    import struct

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    return (
        AnyReaderError,
        Reader1Error,
        Reader2Error,
        SerdeError,
        AssertionError,
        KeyError,
        RuntimeError,
        ValueError,
        EOFError,
        struct.error,
        OSError,
    )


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


@contextlib.contextmanager
def open_reader(paths: Path | str | Sequence[Path | str]) -> Iterator[Any]:
    """An open rosbags AnyReader over one MCAP or one or more ROS 1 bags, errors mapped to InputError."""
    from toolkit.ros.typestores import ros1_typestore

    if isinstance(paths, str | Path):
        paths = [paths]
    plist = [check_input(p) for p in paths]
    errors = _reader_errors()
    from rosbags.highlevel import AnyReader

    name = ", ".join(str(p) for p in plist)
    try:
        reader = AnyReader(plist, default_typestore=ros1_typestore())
        reader.open()
    except errors as err:
        raise InputError(
            f"{name}: cannot read ({type(err).__name__}: {err}); is the file complete and a valid bag/MCAP?"
        ) from None
    try:
        yield reader
    except errors as err:
        if isinstance(err, InputError):
            raise
        raise InputError(
            f"{name}: read failed ({type(err).__name__}: {err}); the file may be truncated or corrupt"
        ) from None
    finally:
        with contextlib.suppress(*errors):
            reader.close()


def iter_messages(path: Path | str, topics: Iterable[str] | None = None) -> Iterator[Message]:
    """Deserialized messages of `topics` (all when None) in log-time order."""
    wanted = None if topics is None else set(topics)
    with open_reader(path) as reader:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for conn, t_ns, raw in reader.messages(connections=conns):
            yield Message(conn.topic, conn.msgtype, int(t_ns), reader.deserialize(raw, conn.msgtype))


def topic_types(path: Path | str) -> dict[str, str]:
    """topic -> rosbags message type of a bag or MCAP."""
    with open_reader(path) as reader:
        return {c.topic: c.msgtype for c in reader.connections}
