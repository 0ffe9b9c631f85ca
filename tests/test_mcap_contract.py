"""The batched MCAP writer (toolkit.io.mcap_writer.BatchChunker) relies on private parts of mcap's Writer.

These tests fail loudly, naming the attribute, when an mcap release renames or changes one of them, instead
of the batched writer producing a broken file.
"""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest

from toolkit.io.mcap_writer import PRIVATE_WRITER_ATTRS, McapWriter


def _started_writer():
    from mcap.writer import CompressionType, Writer

    w = Writer(io.BytesIO(), compression=CompressionType.ZSTD, use_chunking=False)
    w.start(profile="ros2", library="contract-test")
    return w


@pytest.mark.parametrize("attr", PRIVATE_WRITER_ATTRS)
def test_mcap_writer_has_the_private_attribute(attr):
    w = _started_writer()
    assert hasattr(w, f"_Writer__{attr}"), (
        f"mcap.writer.Writer has no private attribute __{attr} any more (mcap version change): "
        "toolkit.io.mcap_writer.BatchChunker must be adapted"
    )


def test_mcap_private_attributes_behave_as_the_batched_writer_expects():
    from mcap.records import ChunkIndex

    w = _started_writer()
    stream = w._Writer__stream
    for method in ("tell", "write"):
        assert callable(getattr(stream, method, None)), f"Writer.__stream has no {method}() any more"
    assert isinstance(w._Writer__chunk_indices, list), "Writer.__chunk_indices is no longer a list"
    assert callable(w._Writer__flush), "Writer.__flush is no longer callable"
    st = w._Writer__statistics
    for name in ("message_count", "chunk_count", "message_start_time", "message_end_time"):
        assert isinstance(getattr(st, name, None), int), f"Writer.__statistics has no int field {name} any more"
    st.channel_message_counts[7] += 1  # BatchChunker adds to channels it never registered with the Writer
    assert st.channel_message_counts[7] == 1, "Writer.__statistics.channel_message_counts is not a defaultdict(int)"
    fields = set(ChunkIndex.__dataclass_fields__)
    need = {
        "message_start_time",
        "message_end_time",
        "chunk_start_offset",
        "chunk_length",
        "message_index_offsets",
        "message_index_length",
        "compression",
        "compressed_size",
        "uncompressed_size",
    }
    assert need <= fields, f"mcap.records.ChunkIndex lost fields {sorted(need - fields)}"


def test_batched_file_reads_back_with_its_index_and_statistics(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "b.mcap"
    n = 50
    data = np.arange(n * 8, dtype=np.uint8)
    with McapWriter(path, profile="ros2", batched=True, chunk_size=128) as w:
        cid = w.channel_id("/x", "std_msgs/msg/UInt64")
        payload = np.concatenate([np.frombuffer(b"\x00\x01\x00\x00", np.uint8), data[:8]])
        pool = np.tile(payload, 10)
        for k in range(0, n, 10):  # five batches of ~150 bytes: one chunk each (chunk_size 128)
            w.write_batch(
                np.full(10, cid, np.int64),
                np.arange(k, k + 10, dtype=np.int64) * 1000,
                pool,
                np.arange(10, dtype=np.int64) * len(payload),
                np.full(10, len(payload), np.int64),
            )
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == n
        assert summary.statistics.channel_message_counts[cid] == n
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) == 5
        got = [(m.log_time, m.data) for _s, _c, m in reader.iter_messages()]
    assert [t for t, _ in got] == list(range(0, n * 1000, 1000))
    assert all(d == payload.tobytes() for _, d in got)
    assert struct.unpack_from("<Q", got[0][1], 4)[0] == struct.unpack_from("<Q", data[:8].tobytes())[0]
