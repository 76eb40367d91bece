"""The chunk CRC is what catches a change inside a chunk that leaves the file well formed.

A recording written by TrialWriter is copied with mcap's own writer into uncompressed
chunks (the MCAP spec allows `compression: ""`), so a trial's JSON sits in the file as it is.
One digit of one trial's xOff is changed and the data-section CRC (DataEnd) recomputed: the
framing, the record lengths, the summary and the JSON all stay valid, and the altered value
would pass for data. Only the chunk's CRC tells.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline import schema
from pipeline.cli import main
from pipeline.errors import RecordingError
from pipeline.recording.reader import read_recording, scan_recording
from pipeline.recording.writer import TrialWriter
from pipeline.tasks import load_task

N = 12
# Trial 7's xOff: a value that occurs once in the file, so the flip is unambiguous.
MARK, ALTERED = b"0.0123457", b"0.0123458"


def trials() -> list[dict]:
    out = []
    for k in range(N):
        out.append({
            "trial_id": f"cube_stacking-default-s0-{k:07d}", "task": "cube_stacking", "source": "sim",
            "seed": 0, "profile": "default", "steps": 100 + k, "sim_seconds": 0.5, "capped": False,
            "xOff": 0.0123457 if k == 7 else round(0.001 * k, 4), "yOff": -0.002, "dropOff": 0.01 + 0.001 * k,
            "colorUp": "Red", "colorDown": "Blue", "onTop": k % 3 != 0,
        })
    return out


def uncompressed_copy(src: Path, dst: Path, chunk_size: int) -> None:
    """Rewrite every schema, channel, message and metadata record of `src` with mcap's writer,
    chunks uncompressed, CRCs on."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, compression=CompressionType.NONE, chunk_size=chunk_size, enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library="whyfail-test")
        schemas, channels = {}, {}
        for sch, ch, msg in reader.iter_messages(log_time_order=False):
            if sch.id not in schemas:
                schemas[sch.id] = w.register_schema(name=sch.name, encoding=sch.encoding, data=sch.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(topic=ch.topic, message_encoding=ch.message_encoding,
                                                     schema_id=schemas[sch.id], metadata=dict(ch.metadata))
            w.add_message(channel_id=channels[ch.id], log_time=msg.log_time, data=msg.data,
                          publish_time=msg.publish_time, sequence=msg.sequence)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        w.finish()


def fix_data_crc(data: bytearray) -> None:
    """Recompute the DataEnd record's CRC of the data section (every byte before DataEnd)."""
    pos = 8
    while data[pos] != 0x0F:
        (ln,) = struct.unpack_from("<Q", data, pos + 1)
        pos += 9 + ln
    struct.pack_into("<I", data, pos + 9, zlib.crc32(bytes(data[:pos])))


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("crc")
    zstd = root / "zstd.mcap"
    with open(zstd, "wb") as f:
        w = TrialWriter(f, load_task("cube_stacking"), {"seed": 0})
        for t in trials():
            w.write_trial(t)
        w.finish()
    clean = root / "clean.mcap"
    uncompressed_copy(zstd, clean, chunk_size=900)
    data = bytearray(clean.read_bytes())
    assert data.count(MARK) == 1
    i = data.index(MARK)
    data[i : i + len(MARK)] = ALTERED
    fix_data_crc(data)
    flipped = root / "flipped.mcap"
    flipped.write_bytes(bytes(data))
    # The same flip with the chunk's CRC field zeroed (MCAP: 0 = no CRC): nothing else objects.
    chunk = next(o for _, o in scan_recording(clean).good if _holds(data, o, i))
    data[chunk + 9 + 24 : chunk + 9 + 28] = b"\0\0\0\0"  # start, end, size (3 x u64), then the CRC
    fix_data_crc(data)
    no_crc = root / "no_crc.mcap"
    no_crc.write_bytes(bytes(data))
    return {"clean": clean, "flipped": flipped, "no_crc": no_crc, "offset": chunk}


def _holds(data: bytearray, record: int, i: int) -> bool:
    (ln,) = struct.unpack_from("<Q", data, record + 1)
    return record < i < record + 9 + ln


def test_the_copy_has_uncompressed_chunks_and_reads_back(files):
    with open(files["clean"], "rb") as f:
        summary = make_reader(f).get_summary()
    comps = {ci.compression for ci in summary.chunk_indexes}
    assert comps == {""} and len(summary.chunk_indexes) >= 4
    rec = read_recording(files["clean"])
    assert [t["trial_id"] for t in rec.trials] == [t["trial_id"] for t in trials()]
    assert rec.trials[7]["xOff"] == 0.0123457


def test_without_the_chunk_crc_the_altered_value_would_pass(files):
    # The positive control: the flip keeps the file well formed, so only a CRC can see it.
    rec = read_recording(files["no_crc"])
    assert rec.trials[7]["xOff"] == 0.0123458 and len(rec.trials) == N


def test_strict_read_names_the_chunk_and_its_crc(files):
    off = files["offset"]
    index = [o for _, o in scan_recording(files["clean"]).good].index(off)
    with pytest.raises(RecordingError, match=rf"flipped\.mcap: damaged MCAP: chunk {index} at byte offset {off}: chunk CRC mismatch"):
        read_recording(files["flipped"])


def test_tabulate_rejects_it_and_writes_nothing(files, tmp_path, capsys):
    out = tmp_path / "strict"
    assert main(["tabulate", str(files["flipped"]), "--out", str(out)]) == 2
    assert "chunk CRC mismatch" in capsys.readouterr().err
    assert not (out / schema.TRIALS_FILE).exists()


def test_salvage_drops_only_that_chunk(files, tmp_path):
    assert main(["tabulate", str(files["clean"]), "--out", str(tmp_path / "clean")]) == 0
    clean = pd.read_parquet(tmp_path / "clean" / schema.TRIALS_FILE)
    out = tmp_path / "salvaged"
    assert main(["tabulate", str(files["flipped"]), "--salvage", "--out", str(out)]) == 0
    got = pd.read_parquet(out / schema.TRIALS_FILE)
    report = json.loads((out / "salvage.json").read_text())
    assert report["damaged_files"] == 1 and "chunk CRC mismatch" in report["damaged"][0]["damage"][0]
    # The damaged chunk's trials (trial 7 among them) are gone; every other row is the clean row.
    with open(files["clean"], "rb") as f:
        n_chunks = len(make_reader(f).get_summary().chunk_indexes)
    assert "cube_stacking-default-s0-0000007" not in set(got.trial_id)
    assert 0 < N - len(got) < N and report["damaged"][0]["intact_chunks"] == n_chunks - 1
    assert report["damaged"][0]["missing_trial_indexes"] and 0.0123458 not in set(got.xOff)
    ref = clean.set_index("trial_id").loc[got.trial_id]
    cols = [c for c in got.columns if c not in ("trial_id", "recording")]
    pd.testing.assert_frame_equal(got.set_index("trial_id")[cols], ref[cols], check_categorical=False)
