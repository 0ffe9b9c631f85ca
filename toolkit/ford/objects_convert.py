"""`convert`'s policy for visualization_msgs/MarkerArray (synth's `/ground_truth/objects`): CDR, ENU, GPS time.

The scene's object truth (toolkit.ford.lidar_msgs: one CUBE marker per car, header.frame_id `map`, pose = the
box centre and its FRD car axes in NED) is converted like every other frame: positions p_enu = C p_ned,
orientations R' = C R D (the FLU car axes in ENU), header stamps shifted to the GPS timeline, frame_id kept
(`map` is then ENU). A marker whose frame_id names no world frame is in a body frame: p' = D p, R' = D R D.
Marker `points` are in the marker's own (FRD car) axes: p' = D p. Scale (length, width, height) is a size and
stays. The ROS 2 Marker has fields the ROS 1 one lacks (texture_resource, texture, uv_coordinates, mesh_file):
they are written empty. With --frame ned the markers keep NED/FRD and are only re-encoded. Frame ids get the
vehicle's tf prefix (toolkit.io.frames.prefixed_frame: `map` is shared and stays, a body frame becomes `v2/body`).

Columnar, marker by marker: a MarkerArray's shape changes with every message (the number of cars, their
names), and the codec's walk over a sequence of messages costs per field and element index, so the arrays
are cut into their markers (ROS 1 is packed: each marker's bytes are a ROS 1 Marker; `marker_spans`, one
compiled pass), the markers decoded and encoded as top-level messages with the one codec
(toolkit.ros.columns), and the CDR arrays put together from them: a CDR marker's padding depends on where it
starts modulo 8 (0 or 4: it starts 4-aligned), so each is encoded both ways (a Marker message starts at 0, the
element of a one-marker MarkerArray at 4) and the assembly takes the one that fits (`assemble_arrays`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from toolkit.errors import InputError
from toolkit.geometry import frd_to_flu_vector, ned_frd_to_enu_flu_quat, ned_to_enu_vector
from toolkit.io.frames import is_world_frame, prefixed_frame
from toolkit.ros.columns import decode, encode
from toolkit.ros.layout import CDR_LE_HEADER, list_fields
from toolkit.ros.transcode import u32_at
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

MARKERS_MSGTYPE = "visualization_msgs/msg/MarkerArray"
MARKER_MSGTYPE = "visualization_msgs/msg/Marker"
# the ROS 2 Marker's fields that ROS 1 lacks, written empty: strings, sequence counts, zero stamps
ROS2_ONLY_STRINGS = ("texture_resource", "texture.header.frame_id", "texture.format", "mesh_file.filename")
ROS2_ONLY_SEQUENCES = (("texture.data", np.uint8), ("mesh_file.data", np.uint8))
ROS2_ONLY_ZEROS = (("texture.header.stamp.sec", np.int32), ("texture.header.stamp.nanosec", np.uint32))
_SKIP, _STRING, _SEQUENCE = 0, 1, 2  # steps of a ROS 1 walk: fixed bytes, u32 + n bytes, u32 + n elements


@dataclass
class MarkersToCdr:
    """Turns a connection's MarkerArray ROS 1 payloads into CDR payloads (ENU/FLU when `to_enu`)."""

    topic: str
    offset_ns: int | None = None  # subtracted from header stamps (GPS timeline)
    to_enu: bool = True
    frame_prefix: str = ""  # the vehicle's tf prefix of non-shared frame ids ("": as recorded)
    markers: int = 0

    msgtype = MARKERS_MSGTYPE

    def __call__(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pool, sizes) of the CDR MarkerArrays of the ROS 1 ones buf[off:off+length]."""
        counts, m_off, m_len = marker_spans(buf, off, length, self.topic)
        try:
            cols = decode(buf, m_off, m_len, MARKER_MSGTYPE, "ros1", ros1_typestore())
        except InputError as err:
            raise InputError(f"{self.topic}: a MarkerArray does not match its definition ({err})") from None
        cols.pop("header.seq")
        k = len(m_off)
        frames = cols["header.frame_id"]
        stamps = cols["header.stamp.sec"].astype(np.int64) * 1_000_000_000 + cols["header.stamp.nanosec"]
        if self.offset_ns is not None:
            stamps = stamps - self.offset_ns
            if stamps.size and stamps.min() < 0:
                raise InputError(f"{self.topic}: a marker stamp falls before time zero on the GPS timeline")
            cols["header.stamp.sec"] = (stamps // 1_000_000_000).astype(np.int32)
            cols["header.stamp.nanosec"] = (stamps % 1_000_000_000).astype(np.uint32)
        names, inv = np.unique(frames, return_inverse=True)
        inv = inv.reshape(-1)
        if self.to_enu:
            _to_enu(cols, np.array([is_world_frame(f.decode()) for f in names], dtype=bool)[inv])
        if self.frame_prefix and k:
            cols["header.frame_id"] = np.array([prefixed_frame(f.decode(), self.frame_prefix).encode()
                                                for f in names], dtype="S")[inv]  # fmt: skip
        for name in ROS2_ONLY_STRINGS:
            cols[name] = np.zeros(k, "S1")
        for name, dt in ROS2_ONLY_SEQUENCES:
            cols[name + "#n"] = np.zeros(k, np.int64)
            cols[name] = np.zeros(0, dt)
        for name, dt in ROS2_ONLY_ZEROS:
            cols[name] = np.zeros(k, dt)
        cols["uv_coordinates#n"] = np.zeros(k, np.int64)
        cols["uv_coordinates[].u"] = cols["uv_coordinates[].v"] = np.zeros(0, np.float32)
        store2 = ros2_typestore()
        at0 = encode(cols, MARKER_MSGTYPE, "cdr", n=k, store=store2)  # each marker starting at 0 (mod 8)
        one = {"markers#n": np.ones(k, np.int64), **{"markers[]." + key: v for key, v in cols.items()}}
        at4 = encode(one, MARKERS_MSGTYPE, "cdr", n=k, store=store2)  # ... at 4: after a count
        self.markers += k
        return assemble_arrays(counts, at0.buf, at0.off + 4, at0.length - 4, at4.buf, at4.off + 8, at4.length - 8)


def _to_enu(cols: dict[str, np.ndarray], world: np.ndarray) -> None:
    """Marker poses and points NED/FRD -> ENU/FLU in place (world or body by each marker's frame_id)."""
    p = np.stack([cols[f"pose.position.{c}"] for c in "xyz"], axis=1)
    q = np.stack([cols[f"pose.orientation.{c}"] for c in "xyzw"], axis=1)
    p2 = np.where(world[:, None], ned_to_enu_vector(p), frd_to_flu_vector(p))
    body_q = q * np.array([1.0, -1.0, -1.0, 1.0])  # D R D: the vector part turned by D
    q2 = np.where(world[:, None], ned_frd_to_enu_flu_quat(q), body_q)
    pts = frd_to_flu_vector(np.stack([cols[f"points[].{c}"] for c in "xyz"], axis=1).reshape(-1, 3))
    for j, c in enumerate("xyz"):
        cols[f"pose.position.{c}"] = p2[:, j]
        cols[f"points[].{c}"] = pts[:, j]
    for j, c in enumerate("xyzw"):
        cols[f"pose.orientation.{c}"] = q2[:, j]


@lru_cache(maxsize=8)
def ros1_walk(msgtype: str) -> np.ndarray:
    """(k, 2) int64 steps (kind, bytes) that walk one ROS 1 message of `msgtype` from the store's definition:
    fixed bytes, a string (u32 count + bytes) or a sequence of fixed-size elements (u32 count + count x bytes).
    ValueError for a type whose sequence elements are not fixed-size."""
    fields = list_fields(msgtype, "ros1", ros1_typestore())
    steps: list[list[int]] = []

    def fixed(n: int) -> None:
        if steps and steps[-1][0] == _SKIP:
            steps[-1][1] += n
        else:
            steps.append([_SKIP, n])

    def size(f) -> int:
        return np.dtype(f.dtype).itemsize * (f.count or 1)

    for f in fields:
        if f.within:
            continue
        if f.kind in ("primitive", "array"):
            fixed(size(f))
        elif f.kind == "string":
            steps.append([_STRING, 1])
        elif f.kind == "sequence" and f.dtype is not None:
            steps.append([_SEQUENCE, np.dtype(f.dtype).itemsize])
        else:
            inner = [g for g in fields if g.within == f.path]
            if any(g.kind not in ("primitive", "array") for g in inner):
                raise ValueError(f"{msgtype}.{f.path}: elements of variable size")
            n = sum(size(g) for g in inner)
            if f.kind == "sequence":
                steps.append([_SEQUENCE, n])
            else:
                fixed(n * (f.count or 1))
    return np.array(steps, np.int64).reshape(-1, 2)


def marker_spans(buf: np.ndarray, off: np.ndarray, length: np.ndarray, what: str):
    """(markers per array, offset, length of each marker's ROS 1 bytes) of the MarkerArrays buf[off:+length]."""
    off = np.ascontiguousarray(off, np.int64)
    length = np.ascontiguousarray(length, np.int64)
    steps = ros1_walk(MARKER_MSGTYPE)
    smallest = int(steps[steps[:, 0] == _SKIP, 1].sum() + 4 * (steps[:, 0] != _SKIP).sum())  # all empty
    if len(off) and (length < 4).any():
        raise InputError(f"{what}: a MarkerArray is shorter than its marker count")
    counts = u32_at(buf, off)
    if len(off) and (counts * smallest > length - 4).any():
        raise InputError(f"{what}: a MarkerArray counts more markers than its bytes can hold")
    m_off = np.zeros(int(counts.sum()), np.int64)
    m_len = np.zeros(len(m_off), np.int64)
    bad = _marker_spans(buf, off, length, counts, steps, m_off, m_len)
    if bad >= 0:
        raise InputError(f"{what}: a MarkerArray does not match its definition (message {bad} of the call runs "
                         "past its bytes or has bytes left over)")  # fmt: skip
    return counts, m_off, m_len


@numba.njit(cache=True, nogil=True)
def _marker_spans(buf, off, length, counts, steps, m_off, m_len):  # pragma: no cover - compiled
    j = 0
    for i in range(off.shape[0]):
        pos = off[i] + 4
        end = off[i] + length[i]
        for _ in range(counts[i]):
            start = pos
            for s in range(steps.shape[0]):
                kind = steps[s, 0]
                if kind == 0:
                    pos += steps[s, 1]
                else:
                    if pos + 4 > end:
                        return i
                    c = np.int64(buf[pos]) | (np.int64(buf[pos + 1]) << 8) | (np.int64(buf[pos + 2]) << 16)
                    c |= np.int64(buf[pos + 3]) << 24
                    pos += 4 + c * steps[s, 1]
                if pos > end:
                    return i
            m_off[j] = start
            m_len[j] = pos - start
            j += 1
        if pos != end:
            return i
    return -1


def assemble_arrays(counts, buf0, off0, len0, buf4, off4, len4) -> tuple[np.ndarray, np.ndarray]:
    """(pool, sizes) of CDR MarkerArrays of counts[i] markers each, marker j's bytes taken from its encoding
    at phase 0 (buf0[off0[j]:+len0[j]]) or 4 (buf4...) modulo 8, whichever its place in the array has."""
    counts = np.ascontiguousarray(counts, np.int64)
    sizes = np.zeros(len(counts), np.int64)
    args = (np.ascontiguousarray(off0, np.int64), np.ascontiguousarray(len0, np.int64),
            np.ascontiguousarray(off4, np.int64), np.ascontiguousarray(len4, np.int64))  # fmt: skip
    head = np.frombuffer(CDR_LE_HEADER, np.uint8)
    _assemble(counts, buf0, buf4, *args, head, np.zeros(0, np.uint8), sizes, False)
    pool = np.zeros(int(sizes.sum()), np.uint8)  # the padding between markers stays zero
    _assemble(counts, buf0, buf4, *args, head, pool, sizes, True)
    return pool, sizes


@numba.njit(cache=True, nogil=True)
def _assemble(counts, buf0, buf4, off0, len0, off4, len4, head, pool, sizes, write):  # pragma: no cover - compiled
    j = 0
    o = 0
    for i in range(counts.shape[0]):
        if write:
            pool[o : o + 4] = head
            c = counts[i]
            for b in range(4):
                pool[o + 4 + b] = (c >> (8 * b)) & 0xFF
        pos = 4  # in the CDR body (after the encapsulation header): the count, then the markers
        for _ in range(counts[i]):
            pos = (pos + 3) // 4 * 4
            if pos % 8 == 0:
                src, at, n = buf0, off0[j], len0[j]
            else:
                src, at, n = buf4, off4[j], len4[j]
            if write:
                pool[o + 4 + pos : o + 4 + pos + n] = src[at : at + n]
            pos += n
            j += 1
        if write:
            o += sizes[i]
        else:
            sizes[i] = 4 + pos
