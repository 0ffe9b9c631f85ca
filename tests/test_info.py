"""`toolkit info` on real .bag, .mcap and .rrd files, checked against independent readers."""

from __future__ import annotations

import numpy as np
import pytest
from bagfactory import write_ford_like_bag, write_generic_bag
from typer.testing import CliRunner

from toolkit.cli import app
from toolkit.errors import InputError
from toolkit.io.info import file_info, format_info

runner = CliRunner()


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    from toolkit.ford.synth import write_ford_bags

    out = tmp_path_factory.mktemp("info")
    return write_ford_bags(out, duration_s=10.0, seed=5, compression="lz4")


def test_bag_info_matches_rosbags(bags):
    from rosbags.rosbag1 import Reader

    path = bags.bags[2]
    info = file_info(path)
    with Reader(path) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        types = {c.topic: c.msgtype for c in r.connections}
        first, last = {}, {}
        for c, t, _ in r.messages():
            first.setdefault(c.topic, t)
            last[c.topic] = t
        assert info.start_ns == r.start_time and info.end_ns == r.end_time - 1
    assert {t.topic: t.count for t in info.topics} == counts
    assert {t.topic: t.msgtype for t in info.topics} == types
    for t in info.topics:
        assert (t.first_ns, t.last_ns) == (first[t.topic], last[t.topic])
        expect = (t.count - 1) / ((last[t.topic] - first[t.topic]) / 1e9)
        assert t.rate_hz == pytest.approx(expect)
    rates = {t.topic: t.rate_hz for t in info.topics}
    # nominal 200 and 20 Hz, less the dropped messages (8 % of the intervals, as the real V2's)
    assert 170 < rates["/pose_raw"] < 201 and 17 < rates["/pose_localized"] < 20.1
    assert info.details["compression"] == "lz4"
    assert info.duration_s == pytest.approx(10.0, abs=0.1)


def test_mcap_info_matches_mcap_reader(bags, tmp_path):
    from mcap.reader import make_reader

    from toolkit.ford.convert import convert

    out = tmp_path / "x.mcap"
    convert([bags.bags[1], bags.bags[2]], out)
    info = file_info(out)
    counts, first, last, types = {}, {}, {}, {}
    with open(out, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            first.setdefault(ch.topic, m.log_time)
            last[ch.topic] = m.log_time
            types[ch.topic] = schema.name
    assert {t.topic: t.count for t in info.topics} == counts
    assert {t.topic: t.msgtype for t in info.topics} == types
    assert {t.topic: (t.first_ns, t.last_ns) for t in info.topics} == {k: (first[k], last[k]) for k in counts}
    assert info.start_ns == min(first.values()) and info.end_ns == max(last.values())
    assert "host_minus_gps_ns" in info.metadata["clock_sync/v2"]
    text = format_info(info)
    assert "/v2/pose_raw" in text and "clock_sync/v1" in text and str(counts["/v1/imu"]) in text


def test_mcap_info_of_a_foreign_unchunked_file(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start(profile="", library="test")
        sid = w.register_schema("Blob", "jsonschema", b"{}")
        a = w.register_channel("/a", "json", sid)
        b = w.register_channel("/b", "json", sid)
        for i in range(11):
            w.add_message(a, log_time=i * 100_000_000, data=b"{}", publish_time=0)
        w.add_message(b, log_time=5, data=b"{}", publish_time=0)
        w.finish()
    info = file_info(path)
    assert {t.topic: t.count for t in info.topics} == {"/a": 11, "/b": 1}
    assert info.start_ns == 0 and info.end_ns == 1_000_000_000


def test_rrd_info_entities_and_rows(tmp_path):
    import rerun as rr

    path = tmp_path / "rec.rrd"
    rec = rr.RecordingStream("toolkit_info_test")
    rec.save(path)
    for i in range(7):
        rec.set_time("t", duration=i * 0.5)
        rec.log("world/car", rr.Points3D([[i, 0.0, 0.0]]))
    rec.send_columns(
        "plot/err",
        indexes=[rr.TimeColumn("t", duration=np.arange(5) * 0.1)],
        columns=rr.Scalars.columns(scalars=np.arange(5.0)),
    )
    rec.flush()
    del rec
    info = file_info(path)
    rows = {t.topic: t.count for t in info.topics}
    assert rows["/world/car"] == 7 and rows["/plot/err"] == 5
    assert "Points3D:positions" in next(t.msgtype for t in info.topics if t.topic == "/world/car")
    assert "t" in info.details["timelines"].split(",")
    r = runner.invoke(app, ["info", str(path)])
    assert r.exit_code == 0 and "/world/car" in r.stdout


def test_generic_bag_and_cli(tmp_path):
    path = tmp_path / "g.bag"
    counts = write_generic_bag(path, "bz2", n=12)
    info = file_info(path)
    assert {t.topic: t.count for t in info.topics} == counts
    r = runner.invoke(app, ["info", str(path)])
    assert r.exit_code == 0
    assert "/reading" in r.stdout and "acme_msgs/msg/Reading" in r.stdout and "bz2" in r.stdout


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        file_info(tmp_path / "none.bag")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(InputError, match="unsupported"):
        file_info(tmp_path / "x.txt")
    bag = tmp_path / "2017-07-24-V1-Log1.bag"
    write_ford_like_bag(bag, 0, n=20)
    bag.write_bytes(bag.read_bytes()[:3000])
    r = runner.invoke(app, ["info", str(bag)])
    assert r.exit_code == 2 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1
    m = tmp_path / "broken.mcap"
    m.write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 50)
    r = runner.invoke(app, ["info", str(m)])
    assert r.exit_code == 2 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1
    rrd = tmp_path / "broken.rrd"
    rrd.write_bytes(b"not a recording")
    with pytest.raises(InputError, match=r"broken\.rrd"):
        file_info(rrd)
