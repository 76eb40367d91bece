"""The lean MCAP writer against mcap's own Writer: the same calls give the same file."""

import io

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.recording.chunked import ChunkedWriter


def _calls(seed: int, n: int):
    """A call sequence like a recording's: schemas, channels, metadata before and among
    messages (log times that go back and forth), messages on two channels."""
    rng = np.random.default_rng(seed)
    calls = [("start", dict(profile="", library="whyfail")),
             ("register_schema", dict(name="a.Trial", encoding="jsonschema", data=b'{"type":"object"}')),
             ("register_schema", dict(name="foxglove.FrameTransforms", encoding="jsonschema", data=b"{}" * 50)),
             ("register_channel", dict(topic="/trial", message_encoding="json", schema_id=1)),
             ("register_channel", dict(topic="/tf", message_encoding="json", schema_id=2, metadata={"k": "v"})),
             ("add_metadata", dict(name="run", data={"params": "{}", "x": "1"}))]
    t = 0
    for k in range(n):
        t += int(rng.integers(0, 3)) * 1_000_000_000 - (500 if k % 7 == 3 else 0)
        t = max(t, 0)
        size = int(rng.integers(0, 3000)) if k % 5 else 0
        data = bytes(rng.integers(32, 127, size, dtype=np.uint8))
        calls.append(("add_message", dict(channel_id=1 + int(rng.integers(0, 2)), log_time=t, publish_time=t + k,
                                          sequence=k, data=data)))
        if k == n // 2:
            calls.append(("add_metadata", dict(name="middle", data={})))
    calls.append(("add_metadata", dict(name="chunk", data={"index": "0"})))
    return calls


def _run(writer, calls):
    for name, kw in calls:
        getattr(writer, name)(**kw)
    writer.finish()


@pytest.mark.parametrize("n,chunk_size", [(0, 4096), (1, 4096), (40, 4096), (300, 20_000), (300, 1 << 20), (9, 10)])
def test_the_same_calls_write_the_bytes_of_mcaps_writer(n, chunk_size):
    calls = _calls(n, n)
    ours, theirs = io.BytesIO(), io.BytesIO()
    _run(ChunkedWriter(ours, chunk_size=chunk_size, zstd_level=3), calls)
    _run(Writer(theirs, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True,
                enable_data_crcs=True), calls)
    assert ours.getvalue() == theirs.getvalue()


def test_level_1_files_read_back_with_every_crc_checked():
    calls = _calls(5, 200)
    buf = io.BytesIO()
    _run(ChunkedWriter(buf, chunk_size=20_000), calls)
    sent = [kw for name, kw in calls if name == "add_message"]
    reader = make_reader(io.BytesIO(buf.getvalue()), validate_crcs=True)
    got = [(c.topic, m.sequence, m.log_time, m.publish_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert got == [({1: "/trial", 2: "/tf"}[kw["channel_id"]], kw["sequence"], kw["log_time"], kw["publish_time"], kw["data"])
                   for kw in sent]
    summary = make_reader(io.BytesIO(buf.getvalue())).get_summary()
    assert summary.statistics.message_count == 200
    assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 1
    assert {m.name for m in make_reader(io.BytesIO(buf.getvalue())).iter_metadata()} == {"run", "middle", "chunk"}
