"""A chunked MCAP writer with a lean per-message path: the records of `mcap.writer.Writer`
(mcap 1.6: chunks, message indexes, CRCs on chunks and the data section, statistics, chunk
and metadata indexes, summary offsets), byte for byte, at a fraction of its per-message cost.

mcap's Writer spends ~16 µs of Python on each message (a Message dataclass, seven
struct.pack + BytesIO.write calls, the statistics and the index, then two more packs per
index entry at the chunk's end): more than the rest of a cube trial's recording. Here a
message is one struct.pack of its header appended to a list with its data, and a chunk's
message index one pack. Every other record (header, schemas, channels, chunk, chunk and
metadata indexes, statistics, data end, summary, footer) is mcap's own record class, written
by mcap's own code; tests/recording/test_recording_chunked.py compares whole files with mcap's Writer.
The one choice beyond mcap's Writer: the chunk compressor (zstd at a given level).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
# A Message record's head: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_HEAD = _MESSAGE.size  # 31 bytes
# zstd level of the chunks: level 1 compresses this project's JSON as well as mcap's default
# (level 3), faster (docs/simulate.md).
ZSTD_LEVEL = 1


class ChunkedWriter:
    """Writes one MCAP stream: `start`, schemas and channels, messages and metadata, `finish`.

    The same calls and the same file as `mcap.writer.Writer(stream, chunk_size=,
    compression=ZSTD, enable_crcs=True, enable_data_crcs=True)`, with chunks compressed by
    zstd at `zstd_level` (mcap's Writer: 3). The stream is written to as chunks fill.
    """

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024, zstd_level: int = ZSTD_LEVEL):
        self._stream = stream
        self._chunk_size = chunk_size
        self._compress = zstandard.ZstdCompressor(level=zstd_level).compress
        self._records = RecordBuilder()  # records outside chunks, not yet on the stream
        self._crc = 0  # of the data section so far
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_count = 0
        self._metadata_count = 0
        self._message_count = 0
        self._channel_counts: dict[int, int] = defaultdict(int)
        self._start_time = self._end_time = 0
        self._new_chunk()

    def _new_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[int]] = {}  # channel -> log time, offset, log time, offset...
        self._messages = 0
        self._chunk_start = self._chunk_end = 0

    def _flush(self) -> None:
        data = self._records.end()
        self._crc = zlib.crc32(data, self._crc)
        self._stream.write(data)

    def _add_to_chunk(self, record: Schema | Channel) -> None:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._parts.append(data)
        self._size += len(data)
        if self._size > self._chunk_size:
            self._finish_chunk()

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MAGIC)
        self._crc = zlib.crc32(MAGIC, self._crc)
        Header(profile, library).write(self._records)
        self._flush()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        self._schemas[schema_id] = schema = Schema(id=schema_id, data=data, encoding=encoding, name=name)
        self._add_to_chunk(schema)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict | None = None) -> int:
        channel_id = len(self._channels) + 1
        self._channels[channel_id] = channel = Channel(
            id=channel_id, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=metadata or {}
        )
        self._add_to_chunk(channel)
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """Append one message to the open chunk (written when the chunk passes chunk_size)."""
        offset = self._size
        self._parts.append(_MESSAGE.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time))
        self._parts.append(data)
        self._size = offset + _MESSAGE_HEAD + len(data)
        entries = self._index.get(channel_id)
        if entries is None:
            entries = self._index[channel_id] = []
        entries.append(log_time)
        entries.append(offset)
        if self._messages:
            if log_time < self._chunk_start:
                self._chunk_start = log_time
            if log_time > self._chunk_end:
                self._chunk_end = log_time
        else:
            self._chunk_start = self._chunk_end = log_time
        self._messages += 1
        if self._message_count:
            if log_time < self._start_time:
                self._start_time = log_time
        else:
            self._start_time = log_time
        if log_time > self._end_time:
            self._end_time = log_time
        self._message_count += 1
        self._channel_counts[channel_id] += 1
        if self._size > self._chunk_size:
            self._finish_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record, written before the open chunk (as mcap's Writer does)."""
        self._flush()
        offset = self._stream.tell()
        self._metadata_count += 1
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._records.count, name=name))
        self._flush()

    def _finish_chunk(self) -> None:
        if not self._messages:
            return
        self._chunk_count += 1
        data = b"".join(self._parts)
        compressed = self._compress(data)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data),
        )
        self._flush()
        chunk_offset = self._stream.tell()
        chunk.write(self._records)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=chunk_offset,
            chunk_length=self._records.count,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(compressed),
            uncompressed_size=chunk.uncompressed_size,
        )
        self._flush()
        index_start = self._stream.tell()
        pieces = []
        at = 0
        for channel_id, entries in self._index.items():
            index.message_index_offsets[channel_id] = index_start + at
            n = len(entries)
            # a MessageIndex record: channel id, the entries' byte length, (log time, offset) each
            piece = struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n, *entries)
            pieces.append(piece)
            at += len(piece)
        index.message_index_length = at
        self._records.write(b"".join(pieces))
        self._flush()
        self._chunk_indexes.append(index)
        self._new_chunk()

    def finish(self) -> None:
        """Write the last chunk, the data end, the summary and the footer (the stream stays open)."""
        self._finish_chunk()
        DataEnd(self._crc).write(self._records)
        self._flush()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets = []

        def group(opcode: Opcode, records) -> None:
            start = summary.count
            for r in records:
                r.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        stats = Statistics(
            attachment_count=0, channel_count=len(self._channels), channel_message_counts=self._channel_counts,
            chunk_count=self._chunk_count, message_count=self._message_count, metadata_count=self._metadata_count,
            message_start_time=self._start_time, message_end_time=self._end_time, schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        data = summary.end()
        crc = zlib.crc32(data)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start if data else 0, offset_start), crc)
        self._stream.write(data)
        Footer(summary_start=summary_start if data else 0, summary_offset_start=offset_start, summary_crc=crc).write(self._records)
        self._flush()
        self._stream.write(MAGIC)
