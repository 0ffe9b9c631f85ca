"""Record opcodes of the two container formats: ROS 1 bag 2.0 and MCAP (one table each)."""

from __future__ import annotations

from enum import IntEnum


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
    """The opcode byte that starts an MCAP record."""

    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    CHUNK_INDEX = 0x08
    ATTACHMENT = 0x09
    ATTACHMENT_INDEX = 0x0A
    STATISTICS = 0x0B
    METADATA = 0x0C
    METADATA_INDEX = 0x0D
    SUMMARY_OFFSET = 0x0E
    DATA_END = 0x0F
