"""MCAP output with ROS 2 (cdr + ros2msg) or ROS 1 (ros1msg) channels, zstd chunks, written atomically."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from toolkit.errors import InputError
from toolkit.io.atomic import atomic_output


class McapWriter:
    """Write messages to an MCAP file: `with McapWriter(path) as w: w.write(topic, msgtype, t_ns, msg)`.

    The file appears under `path` only when the block finishes without an exception. ROS 2 messages
    are serialized with rosbags' typestore; `write_raw` takes already-serialized bytes.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        force: bool = True,
        profile: str = "ros2",
        chunk_size: int = 4 * 1024 * 1024,
        typestore: Any = None,
    ) -> None:
        if profile not in ("ros1", "ros2"):
            raise InputError(f"unknown MCAP profile {profile!r}; use ros1 or ros2")
        self.path = Path(path)
        self.force = force
        self.profile = profile
        self.chunk_size = chunk_size
        self._typestore = typestore
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._ctx = None
        self._file = None
        self._writer = None

    @property
    def typestore(self):
        if self._typestore is None:
            from toolkit.ford.schema import ros1_typestore, ros2_typestore

            self._typestore = ros2_typestore() if self.profile == "ros2" else ros1_typestore()
        return self._typestore

    def __enter__(self) -> McapWriter:
        from mcap.writer import CompressionType, Writer

        self._ctx = atomic_output(self.path, force=self.force)
        tmp = self._ctx.__enter__()
        self._file = open(tmp, "wb")
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=self.profile, library="toolkit")
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._writer.finish()
        finally:
            self._file.close()
            self._ctx.__exit__(exc_type, exc, tb)

    def schema_id(self, msgtype: str, msgdef: str | None = None) -> int:
        """Register (once) the schema of `msgtype` (rosbags name, e.g. `nav_msgs/msg/Odometry`)."""
        sid = self._schemas.get(msgtype)
        if sid is None:
            if msgdef is None:
                msgdef = self.typestore.generate_msgdef(msgtype, ros_version=2 if self.profile == "ros2" else 1)[0]
            encoding = "ros2msg" if self.profile == "ros2" else "ros1msg"
            name = msgtype.replace("/msg/", "/") if self.profile == "ros1" else msgtype
            sid = self._writer.register_schema(name=name, encoding=encoding, data=msgdef.encode())
            self._schemas[msgtype] = sid
        return sid

    def channel_id(
        self, topic: str, msgtype: str, msgdef: str | None = None, metadata: dict[str, str] | None = None
    ) -> int:
        """Register (once) the channel of `topic` carrying `msgtype`."""
        key = (topic, msgtype)
        cid = self._channels.get(key)
        if cid is None:
            sid = self.schema_id(msgtype, msgdef)
            encoding = "cdr" if self.profile == "ros2" else "ros1"
            cid = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=sid, metadata=metadata or {}
            )
            self._channels[key] = cid
        return cid

    def write(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        """Serialize a rosbags message object and write it with log and publish time `t_ns`."""
        cid = self.channel_id(topic, msgtype)
        if self.profile == "ros2":
            data = self.typestore.serialize_cdr(msg, msgtype)
        else:
            data = self.typestore.serialize_ros1(msg, msgtype)
        self._writer.add_message(cid, log_time=int(t_ns), data=bytes(data), publish_time=int(t_ns))

    def write_raw(self, channel_id: int, t_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        """Write already-serialized bytes on a registered channel."""
        pt = int(t_ns) if publish_time_ns is None else int(publish_time_ns)
        self._writer.add_message(channel_id, log_time=int(t_ns), data=data, publish_time=pt)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """An MCAP metadata record (string to string map)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})
