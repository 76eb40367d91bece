"""Read trials back from MCAP files, CRCs checked, one chunk at a time.

The file is walked record by record (no index needed, so a truncated file is read up to the
cut). Every chunk's decompressed bytes are checked against its CRC, the data section against
the DataEnd CRC and the summary against the Footer CRC.

- Strict reading (`iter_chunks`, `read_recording`): the first damage raises RecordingError
  naming the file, the chunk and its byte offset.
- Salvage (`scan_recording`, then `iter_chunks(..., salvage=scan)`): damaged chunks are
  skipped, the walk resynchronises on the next intact chunk (through the summary's chunk
  index when it is intact, else by searching for a well-formed chunk record), and the scan
  says which log-time intervals were lost so that callers can drop the trials that touch them.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import lz4.frame
import numpy as np
import zstandard

from pipeline import schema
from pipeline.errors import RecordingError
from pipeline.trajectory import Trajectory

MAGIC = b"\x89MCAP0\r\n"

# MCAP record opcodes (mcap.opcode.Opcode, spelled out so the walker is one self-contained loop).
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
MESSAGE_INDEX, CHUNK_INDEX, ATTACHMENT, ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
STATISTICS, METADATA, METADATA_INDEX, SUMMARY_OFFSET, DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F
_DATA_OPCODES = {HEADER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX, ATTACHMENT, METADATA}
_SUMMARY_OPCODES = {SCHEMA, CHANNEL, CHUNK_INDEX, ATTACHMENT_INDEX, STATISTICS, METADATA_INDEX, SUMMARY_OFFSET}

_REC = struct.Struct("<BQ")  # opcode, content length
_MSG = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows)
_MSG_DATA = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_FOOTER_LEN = 9 + 20
_ZSTD = zstandard.ZstdDecompressor()


class _Damage(Exception):
    """A damaged record; `framing` when the record boundaries themselves cannot be trusted."""

    def __init__(self, offset: int, chunk: int | None, what: str, framing: bool = False):
        super().__init__(what)
        self.offset, self.chunk, self.what, self.framing = offset, chunk, what, framing


@dataclass
class TopicMessages:
    """Messages of one topic in one chunk, in file order: MCAP sequence, log time (ns), data."""

    sequence: list[int] = field(default_factory=list)
    log_time: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class Chunk:
    """The messages of one intact chunk (or of one message record outside any chunk)."""

    index: int  # chunk number in the file, 0-based, in file order
    offset: int  # byte offset of the record in the file
    start_ns: int
    end_ns: int
    topics: dict[str, TopicMessages]


@dataclass(frozen=True)
class DamageReport:
    """One damaged place in a file."""

    offset: int  # byte offset where the damage was found
    chunk: int | None  # number of the damaged chunk, when known
    what: str
    # Whether messages may have been lost (False for damage outside chunks, e.g. an index).
    lost_messages: bool = True

    def describe(self) -> str:
        where = f"chunk {self.chunk} at byte offset {self.offset}" if self.chunk is not None else f"byte offset {self.offset}"
        return f"{where}: {self.what}"


@dataclass
class Scan:
    """What a salvage scan of one file found."""

    path: Path
    size: int
    good: list[tuple[int, int]]  # (chunk index, byte offset) of every intact chunk or loose message
    damage: list[DamageReport]
    # Log-time intervals [lo, hi) in ns whose messages may be lost.
    lost_intervals: list[tuple[int, int]]
    metadata: dict[str, dict[str, str]]

    @property
    def damaged(self) -> bool:
        return bool(self.damage)


@dataclass
class Recording:
    """The contents of one MCAP file."""

    path: Path
    metadata: dict[str, dict[str, str]]
    trials: list[dict[str, Any]]
    # trial_id -> trajectory, for trials that have one.
    trajectories: dict[str, Trajectory] = field(default_factory=dict)


# --- record parsing ---------------------------------------------------------------------


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise ValueError("string runs past its record")
    return bytes(buf[pos : pos + n]).decode(), pos + n


def _string_map(buf, pos: int) -> dict[str, str]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out = {}
    while pos < end:
        k, pos = _string(buf, pos)
        v, pos = _string(buf, pos)
        out[k] = v
    return out


def _channel(buf, s: int) -> tuple[int, str]:
    (cid,) = _U16.unpack_from(buf, s)
    topic, _ = _string(buf, s + 4)
    return cid, topic


def _metadata(buf, s: int) -> tuple[str, dict[str, str]]:
    name, pos = _string(buf, s)
    return name, _string_map(buf, pos)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        declared = zstandard.frame_content_size(data)
        if declared not in (-1, size):
            raise ValueError(f"zstd frame declares {declared} bytes, chunk header says {size}")
        return _ZSTD.decompress(data, max_output_size=size)
    if compression == "lz4":
        return lz4.frame.decompress(data)
    if compression == "":
        return data
    raise ValueError(f"unknown chunk compression {compression!r}")


def _chunk_header(body: bytes) -> tuple[int, int, int, int, str, int]:
    """(start_ns, end_ns, uncompressed size, crc, compression, offset of records) of a chunk body."""
    start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    pos = _CHUNK_HEAD.size
    if clen > 16 or pos + clen + 8 > len(body):
        raise ValueError(f"implausible compression name length {clen}")
    compression = body[pos : pos + clen].decode()
    pos += clen
    (rlen,) = _U64.unpack_from(body, pos)
    pos += 8
    if pos + rlen != len(body):
        raise ValueError(f"records length {rlen} does not match the chunk record length {len(body)}")
    return start, end, usize, crc, compression, pos


def _decode_chunk(
    body: bytes, offset: int, index: int, channels: dict[int, str], topics: set[str] | None
) -> Chunk:
    """Decompress, CRC-check and split one chunk body into messages by topic."""
    try:
        start, end, usize, crc, compression, pos = _chunk_header(body)
        raw = _decompress(compression, body[pos:], usize)
    except (ValueError, struct.error, zstandard.ZstdError, RuntimeError, UnicodeDecodeError) as e:
        raise _Damage(offset, index, f"chunk cannot be decompressed: {e}") from None
    if len(raw) != usize:
        raise _Damage(offset, index, f"chunk decompressed to {len(raw)} bytes, header says {usize}")
    if crc and zlib.crc32(raw) != crc:
        raise _Damage(offset, index, f"chunk CRC mismatch (stored {crc:#010x}, computed {zlib.crc32(raw):#010x})")
    out: dict[str, TopicMessages] = {}
    sinks: dict[int, TopicMessages | None] = {}
    n = len(raw)
    p = 0
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    try:
        while p < n:
            op, ln = unpack_rec(raw, p)
            s = p + 9
            e = s + ln
            if e > n:
                raise ValueError(f"record at {p} inside the chunk runs past its end")
            if op == MESSAGE:
                cid, seq, lt = unpack_msg(raw, s)
                sink = sinks.get(cid, False)
                if sink is False:
                    topic = channels.get(cid)
                    if topic is None:
                        raise ValueError(f"message on channel {cid}, which no channel record defines")
                    sink = out.setdefault(topic, TopicMessages()) if topics is None or topic in topics else None
                    sinks[cid] = sink
                if sink is not None:
                    sink.sequence.append(seq)
                    sink.log_time.append(lt)
                    sink.data.append(raw[s + _MSG_DATA : e])
            elif op == CHANNEL:
                cid, topic = _channel(raw, s)
                channels[cid] = topic
                sinks.pop(cid, None)
            elif op != SCHEMA:
                raise ValueError(f"unexpected record opcode {op:#x} inside a chunk")
            p = e
    except (ValueError, struct.error, UnicodeDecodeError) as e:
        raise _Damage(offset, index, f"chunk records are malformed: {e}") from None
    return Chunk(index=index, offset=offset, start_ns=start, end_ns=end, topics=out)


def _loose_message(body: bytes, offset: int, index: int, channels: dict[int, str], topics) -> Chunk | None:
    cid, seq, lt = _MSG.unpack_from(body, 0)
    topic = channels.get(cid)
    if topic is None:
        raise _Damage(offset, None, f"message on channel {cid}, which no channel record defines")
    msgs = TopicMessages([seq], [lt], [body[_MSG_DATA:]])
    keep = {topic: msgs} if topics is None or topic in topics else {}
    return Chunk(index=index, offset=offset, start_ns=lt, end_ns=lt, topics=keep)


# --- the walker -------------------------------------------------------------------------


def _summary(f, size: int) -> tuple[dict[int, str], list[int], bool]:
    """Channels and chunk offsets from the summary section, and whether its CRC is valid."""
    if size < 8 + _FOOTER_LEN + 8:
        return {}, [], False
    f.seek(size - 8 - _FOOTER_LEN)
    tail = f.read(_FOOTER_LEN + 8)
    if tail[-8:] != MAGIC or tail[0] != FOOTER:
        return {}, [], False
    summary_start, _offset_start, crc = struct.unpack_from("<QQI", tail, 9)
    if not 0 < summary_start < size - 8 - _FOOTER_LEN:
        return {}, [], False
    f.seek(summary_start)
    data = f.read(size - 8 - _FOOTER_LEN - summary_start)
    ok = crc == 0 or zlib.crc32(tail[:9 + 16], zlib.crc32(data)) == crc
    channels: dict[int, str] = {}
    chunks: list[int] = []
    p = 0
    try:
        while p < len(data):
            op, ln = _REC.unpack_from(data, p)
            s, e = p + 9, p + 9 + ln
            if op == CHANNEL:
                cid, topic = _channel(data, s)
                channels[cid] = topic
            elif op == CHUNK_INDEX:
                chunks.append(_U64.unpack_from(data, s + 16)[0])
            p = e
    except (ValueError, struct.error, UnicodeDecodeError):
        ok = False
    return channels, chunks, ok


def _plausible_chunk(buf: bytes, p: int, size_left: int) -> bool:
    """Whether a well-formed chunk record starts at buf[p] (used to resynchronise)."""
    if p + 9 + _CHUNK_HEAD.size + 8 > len(buf) or buf[p] != CHUNK:
        return False
    (ln,) = _U64.unpack_from(buf, p + 1)
    if ln > size_left or p + 9 + ln > len(buf):
        return False
    try:
        _chunk_header(buf[p + 9 : p + 9 + ln])
    except (ValueError, struct.error, UnicodeDecodeError):
        return False
    return True


def _walk(path: Path, topics: set[str] | None, salvage: bool, only: set[int] | None = None, chunks: bool = True):
    """Yield ("chunk", Chunk) for every intact chunk, ("metadata", name, map), ("damage",
    DamageReport); strict mode raises on the first damage instead. With `chunks` False,
    chunks are skipped undecoded (their bytes still count in the data-section CRC)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        summary_channels, summary_chunks, summary_ok = _summary(f, size) if salvage else ({}, [], True)
        channels: dict[int, str] = dict(summary_channels) if summary_ok else {}
        f.seek(0)
        magic = f.read(8)
        if magic != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (bad magic bytes at offset 0)")
        crc = zlib.crc32(magic)
        pos = 8
        index = 0  # chunk counter
        crc_valid = True  # the running data CRC still means something
        saw_data_end = False

        def damage(d: _Damage, lost: bool = True):
            if not salvage:
                raise RecordingError(f"{path}: damaged MCAP: {DamageReport(d.offset, d.chunk, d.what).describe()}")
            return ("damage", DamageReport(d.offset, d.chunk, d.what, lost))

        while True:
            head = f.read(9)
            try:
                if len(head) < 9:
                    raise _Damage(pos, None, f"file ends at byte {size} before the end of the data section (truncated)", True)
                op, ln = _REC.unpack(head)
                if pos + 9 + ln > size:
                    what = "chunk" if op == CHUNK else f"record (opcode {op:#x})"
                    raise _Damage(pos, index if op == CHUNK else None,
                                  f"{what} of {ln} bytes runs past the end of the file at byte {size} (truncated or damaged)", True)
                if op not in _DATA_OPCODES and op != DATA_END:
                    raise _Damage(pos, None, f"unexpected record opcode {op:#x} in the data section", True)
            except _Damage as d:
                yield damage(d)
                nxt = _resync(f, pos + 1, size, summary_chunks if summary_ok else [])
                if nxt is None:
                    break
                crc_valid = False
                if summary_ok and nxt in summary_chunks:
                    index = summary_chunks.index(nxt)
                pos = nxt
                f.seek(pos)
                continue
            body = f.read(ln)
            if op == DATA_END:
                saw_data_end = True
                (stored,) = _U32.unpack_from(body, 0) if ln >= 4 else (0,)
                if crc_valid and stored and stored != crc:
                    yield damage(_Damage(pos, None, f"data section CRC mismatch (stored {stored:#010x}, computed {crc:#010x}): damage outside the chunks"), lost=False)
                pos += 9 + ln
                break
            crc = zlib.crc32(body, zlib.crc32(head, crc))
            try:
                if op == CHUNK:
                    if not chunks:
                        pass
                    elif only is None or index in only:
                        ch = _decode_chunk(body, pos, index, channels, topics)
                        yield ("chunk", ch)
                    index += 1
                elif op == MESSAGE:
                    if only is None or index in only:
                        yield ("chunk", _loose_message(body, pos, index, channels, topics))
                    index += 1
                elif op == CHANNEL:
                    cid, topic = _channel(body, 0)
                    channels[cid] = topic
                elif op == METADATA:
                    name, data = _metadata(body, 0)
                    yield ("metadata", name, data)
            except _Damage as d:
                if op == CHUNK or op == MESSAGE:
                    index += 1
                crc_valid = False
                yield damage(d)
            except (ValueError, struct.error, UnicodeDecodeError) as e:
                crc_valid = False
                yield damage(_Damage(pos, None, f"record (opcode {op:#x}) is malformed: {e}"), lost=op in (CHANNEL, SCHEMA))
            pos += 9 + ln
        if saw_data_end:
            if not salvage:
                _, _, summary_ok = _summary(f, size)
            if not summary_ok:
                yield damage(_Damage(pos, None, "summary section or footer is cut or fails its CRC"), lost=False)


def _resync(f, start: int, size: int, chunk_offsets: list[int]) -> int | None:
    """Offset of the next chunk record at or after `start`, or None."""
    later = [o for o in chunk_offsets if o >= start]
    if chunk_offsets:
        return min(later) if later else None
    f.seek(start)
    buf = f.read()
    p = buf.find(bytes([CHUNK]))
    while p >= 0:
        if _plausible_chunk(buf, p, size - start - p):
            return start + p
        p = buf.find(bytes([CHUNK]), p + 1)
    return None


def iter_chunks(path: str | Path, topics: list[str] | None = None, salvage: Scan | None = None) -> Iterator[Chunk]:
    """Every intact chunk of `path` in file order, with messages of `topics` (all if None).

    Without `salvage`, any damage raises RecordingError naming the file, chunk and offset.
    With a Scan from `scan_recording`, only the chunks it found intact are yielded.
    """
    path = Path(path)
    wanted = set(topics) if topics is not None else None
    only = {i for i, _ in salvage.good} if salvage is not None else None
    try:
        for event in _walk(path, wanted, salvage is not None, only):
            if event[0] == "chunk":
                yield event[1]
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e}") from None


def scan_recording(path: str | Path) -> Scan:
    """Walk `path` without stopping at damage: which chunks are intact, what is lost."""
    path = Path(path)
    good: list[tuple[int, int]] = []
    damage: list[DamageReport] = []
    metadata: dict[str, dict[str, str]] = {}
    # Sequence of ("good", start, end) / ("lost",) in file order, to compute lost intervals.
    events: list[tuple] = []
    try:
        walker = _walk(path, set(), True)
        for event in walker:
            if event[0] == "chunk":
                ch = event[1]
                good.append((ch.index, ch.offset))
                events.append(("good", ch.start_ns, ch.end_ns))
            elif event[0] == "metadata":
                metadata[event[1]] = event[2]
            else:
                damage.append(event[1])
                if event[1].lost_messages:
                    events.append(("lost",))
        size = path.stat().st_size
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e}") from None
    return Scan(path, size, good, damage, _lost_intervals(events), metadata)


def _lost_intervals(events: list[tuple]) -> list[tuple[int, int]]:
    """[end of the last intact chunk before a damaged run, start of the first intact one after)."""
    out = []
    last_end = -1
    pending = False
    for ev in events:
        if ev[0] == "lost":
            pending = True
        else:
            if pending:
                out.append((last_end, ev[1]))
                pending = False
            last_end = ev[2]
    if pending:
        out.append((last_end, 2**63))
    return out


def interval_lost(start_ns: int, end_ns: int, lost: list[tuple[int, int]]) -> bool:
    """Whether a trial spanning [start_ns, end_ns] may have messages in a lost interval [lo, hi)."""
    return any(start_ns < hi and end_ns >= lo for lo, hi in lost)


# --- whole-file helpers kept for every stage ----------------------------------------------


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records of an MCAP file (name -> {key: value}).

    RecordingError if the file's framing, data-section CRC or summary is damaged (chunks are
    not decompressed here: use iter_chunks or read_recording to check them)."""
    path = Path(path)
    out: dict[str, dict[str, str]] = {}
    try:
        for event in _walk(path, set(), False, chunks=False):
            if event[0] == "metadata":
                out[event[1]] = event[2]
    except OSError as e:
        raise RecordingError(f"{path}: cannot read MCAP metadata: {e}") from None
    return out


def _trajectory(messages: list[dict], t0: int) -> Trajectory:
    """One trial's FrameTransforms messages -> its Trajectory, every pose placed by its
    transform's own timestamp: files of this version hold one message with every sample,
    earlier ones one message per sample time (stamped with its log time); both read alike."""
    bodies: dict[str, int] = {}
    at: dict[int, dict[int, tuple]] = {}
    for msg in messages:
        for tr in msg["transforms"]:
            b = bodies.setdefault(tr["child_frame_id"], len(bodies))
            s = tr["timestamp"]
            p, q = tr["translation"], tr["rotation"]
            at.setdefault(s["sec"] * 1_000_000_000 + s["nsec"], {})[b] = (
                p["x"], p["y"], p["z"], q["x"], q["y"], q["z"], q["w"],
            )
    times = sorted(at)
    poses = np.full((len(bodies), len(times), 7), np.nan)
    for i, ns in enumerate(times):
        for b, pose in at[ns].items():
            poses[b, i] = pose
    ts = np.array([(ns - t0) / 1e9 for ns in times])
    return Trajectory(
        bodies=tuple(bodies), t=ts, positions=np.ascontiguousarray(poses[:, :, :3]),
        quaternions=np.ascontiguousarray(poses[:, :, 3:]),
    )


def read_recording(path: str | Path, trajectories: bool = True) -> Recording:
    """Every trial (and, if asked, trajectory) of one MCAP file, CRCs validated."""
    path = Path(path)
    trials: list[dict[str, Any]] = []
    samples: dict[int, list[dict]] = {}
    metadata: dict[str, dict[str, str]] = {}
    topics = {schema.TRIAL_TOPIC} | ({schema.TRAJECTORY_TOPIC} if trajectories else set())
    seq_of: list[int] = []
    try:
        for event in _walk(path, topics, False):
            if event[0] == "metadata":
                metadata[event[1]] = event[2]
                continue
            ch = event[1]
            tm = ch.topics.get(schema.TRIAL_TOPIC)
            if tm:
                for seq, data in zip(tm.sequence, tm.data):
                    trials.append(json.loads(data))
                    seq_of.append(seq)
            tf = ch.topics.get(schema.TRAJECTORY_TOPIC)
            if tf:
                for seq, data in zip(tf.sequence, tf.data):
                    samples.setdefault(seq, []).append(json.loads(data))
    except (OSError, ValueError) as e:
        raise RecordingError(f"{path}: damaged or unreadable MCAP: {type(e).__name__}: {e}") from None
    trajs: dict[str, Trajectory] = {}
    for seq, trial in zip(seq_of, trials):
        s = samples.get(seq)
        if trial.get("has_trajectory") and s:
            trajs[trial["trial_id"]] = _trajectory(s, trial["t_start_ns"])
    return Recording(path=path, metadata=metadata, trials=trials, trajectories=trajs)
