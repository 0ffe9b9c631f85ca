"""Record opcodes of the two container formats: ROS 1 bag 2.0 (with its magic and index entry) and MCAP (one
table each), and the reader of MCAP message index records (info and the topic reader both locate messages
through them)."""

from __future__ import annotations

import struct
from enum import IntEnum
from typing import BinaryIO

import numpy as np

BAG_MAGIC = b"#ROSBAG V2.0\n"  # a ROS 1 bag's first line
BAG_INDEX_ENTRY = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("offset", "<u4")])  # of an index data record


class Ros1Op(IntEnum):
    """The `op` header field of a ROS 1 bag (format 2.0) record."""

    MSG_DATA = 0x02
    BAG_HEADER = 0x03
    INDEX_DATA = 0x04
    CHUNK = 0x05
    CHUNK_INFO = 0x06
    CONNECTION = 0x07

    @property
    def field(self) -> bytes:
        """The op as a record header field value (one byte)."""
        return bytes([self.value])


class McapOp(IntEnum):
    """The opcode byte that starts an MCAP record (the records the toolkit builds or locates itself; mcap's
    reader and writer handle the others)."""

    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07


def message_index(fh: BinaryIO, offset: int) -> np.ndarray:
    """(n, 2) uint64 (log time, offset in the chunk) of the MCAP message index record at `offset`."""
    fh.seek(offset)
    head = fh.read(15)
    if len(head) < 15 or head[0] != McapOp.MESSAGE_INDEX:
        raise ValueError("message index offset does not point at a message index")
    (nbytes,) = struct.unpack_from("<I", head, 11)
    return np.frombuffer(fh.read(nbytes), dtype="<u8").reshape(-1, 2)
