"""Recovery of an unfinished or truncated recording: the one part that ``mcap``
cannot do, since its reader needs a footer.

``mcap``'s own: the scan in file order (``StreamReader``, record parsing), chunk
decompression and the chunk CRC (``breakup_chunk(validate_crc=True)``), and the writing
of the recovered file (:class:`~torchpromp.io.mcap_sink.McapSink`, the same sink as
:class:`~torchpromp.io.mcap_writer.Recorder`). Written here: where to stop (the first
record that is truncated or fails its CRC), which messages count (those up to each
chunk's commit record) and the rewrite's layout, so that the result equals the file a
clean run stopped there writes.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import os
import struct
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import (
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Statistics,
    SummaryOffset,
)
from mcap.records import Schema as McapSchema
from mcap.stream_reader import breakup_chunk

from .mcap_reader import _PARSE_ERRORS, _check_magic, _Collector
from .mcap_sink import McapSink
from .schemas import (
    _CHUNK_COMPRESSION,
    _STANDALONE_TOPICS,
    MCAP_MAGIC,
    TOPIC_TRAJECTORY,
    Recording,
    RecordingError,
)


def recover_recording(path: str | os.PathLike,
                      out_path: str | os.PathLike | None = None) -> Recording:
    """Recover an unfinished, truncated or damaged recording by scanning it in file order.

    Records are read one after the other; at one that is truncated, cannot be parsed or
    fails its CRC, the scan goes on at the next intact chunk: the one the file's
    summary (a complete file's chunk index) places after it where the summary is
    intact, else the first offset past the damage where a chunk record starts (its
    opcode, a length and fields that agree with each other, and its CRC). The damaged
    part is counted in ``Recording.skipped`` and its messages, where its message
    indexes tell how many, in ``Recording.dropped``; the channels and schemas a skipped
    chunk defined come from the summary (its index or the schema and channel records
    after the data section). A trajectory counts when its commit record
    (``/torchpromp/trajectory``, the last message of its chunk) was read intact;
    messages of an uncommitted trailing trajectory are dropped (counted in
    ``Recording.dropped``) too. With ``out_path``, the recovered content is rewritten
    as a valid, indexed MCAP file (same layout and compression as the original; a
    killed run rewritten this way equals, byte for byte, the file a clean run that
    stopped at the same trajectory writes).

    Raises :class:`RecordingError` when the file is not MCAP or is truncated before its
    torchpromp metadata (nothing to recover).
    """
    path = Path(path)
    _check_magic(path)
    with open(path, "rb") as f:
        scan = _Scan(f, path.stat().st_size)
        scan.run()
    if scan.header is None:
        raise RecordingError(f"{path} is truncated beyond recovery (no MCAP header)")
    if not scan.complete and "torchpromp.format" not in scan.col.metadata:
        raise RecordingError(f"{path} is truncated beyond recovery (it ends before the "
                             "torchpromp metadata)")
    recording = scan.col.recording(path, complete=scan.complete, dropped=scan.dropped)
    recording.skipped = scan.skipped
    compression = scan.compression
    if compression is False:
        compression = _normalise_compression(recording.format.get("compression"))
    if out_path is not None:
        _rewrite(Path(out_path), scan.header, scan.metadata_order, scan.schemas,
                 scan.channel_order, scan.committed, compression)
    return recording


class _Scan:
    """The records of one file in file order, past damaged parts (see
    :func:`recover_recording`)."""

    def __init__(self, f, size: int) -> None:
        self.f, self.size = f, size
        self.col = _Collector()
        self.header: Header | None = None
        self.metadata_order: list[tuple[str, dict[str, str]]] = []
        self.schemas: dict[int, McapSchema] = {}
        self.channel_order: list[McapChannel] = []
        self.committed: list[list[tuple[str, Message]]] = []  # per chunk: (topic, message)
        self.compression: str | bool | None = False  # False: not seen yet
        self.complete = False
        self.dropped = self.skipped = 0  # messages dropped; damaged parts skipped
        self.in_summary = False  # past the data section (DataEnd)
        self.index: list[ChunkIndex] | None = None  # the summary's, once damage is met
        self.deferred: list[int] = []  # offsets of intact chunks on channels not yet known

    def run(self) -> None:
        pos = len(MCAP_MAGIC)
        while pos < self.size:
            try:
                rec, length = _read_record(self.f, pos, self.size)
                self.record(rec, pos)
            except RecordingError:
                raise
            except _PARSE_ERRORS:
                if self.header is None:
                    break
                pos = self.past_damage(pos)
                if pos is None:
                    break
                continue
            if isinstance(rec, Footer):
                self.complete = not self.skipped
                break
            pos += 9 + length
        self.take_deferred()

    def record(self, rec, pos: int) -> None:
        if isinstance(rec, Header):
            self.header = rec
        elif isinstance(rec, Metadata):
            self.col.metadata[rec.name] = dict(rec.metadata)
            self.metadata_order.append((rec.name, dict(rec.metadata)))
        elif isinstance(rec, Chunk):
            if self.deferred:  # in file order, after the deferred ones
                breakup_chunk(rec, validate_crc=True)  # raises on damage, as take does
                self.deferred.append(pos)
            elif not self.take(rec):
                self.deferred.append(pos)
        elif isinstance(rec, DataEnd):
            self.in_summary = True
        elif isinstance(rec, McapSchema | McapChannel) and self.in_summary:
            self.define([rec])  # the summary's copy: for chunks a skipped one defined

    def take(self, rec: Chunk, unknown_is_error: bool = True) -> bool:
        """One intact chunk's messages, up to its last commit record; False (nothing
        taken) where a message is on a channel a skipped chunk defined."""
        inner = breakup_chunk(rec, validate_crc=True)  # raises on damage
        self.define(r for r in inner if isinstance(r, McapSchema | McapChannel))
        channels = self.col.channels
        unknown = [r.channel_id for r in inner
                   if isinstance(r, Message) and r.channel_id not in channels]
        if unknown:
            if self.skipped or not unknown_is_error:
                return False
            raise RecordingError(f"message on unknown channel {unknown[0]}")
        if self.compression is False:
            self.compression = _CHUNK_COMPRESSION.get(rec.compression)
        group = [(channels[r.channel_id].topic, r) for r in inner if isinstance(r, Message)]
        # Commit up to the last trajectory record of the chunk (a chunk is written whole,
        # so this is all of it, unless a chunk of standalone messages (primitives, robot
        # description) closed the file).
        keep = 1 + max((i for i, (tp, _) in enumerate(group) if tp == TOPIC_TRAJECTORY),
                       default=-1)
        if all(tp in _STANDALONE_TOPICS for tp, _ in group[keep:]):
            keep = len(group)
        for _, m in group[:keep]:
            self.col.message(m)
        self.dropped += len(group) - keep
        if keep:
            self.committed.append(group[:keep])
        self.col.chunks += 1
        return True

    def define(self, records) -> None:
        """Schemas and channels, the first definition of each id kept."""
        for r in records:
            if isinstance(r, McapSchema):
                self.schemas.setdefault(r.id, r)
            elif r.id not in self.col.channels:
                self.col.channels[r.id] = r
                self.channel_order.append(r)

    def past_damage(self, pos: int) -> int | None:
        """Where the scan goes on after the damaged record at ``pos`` (the next intact
        chunk; None: none), counting what is skipped."""
        if self.in_summary:  # past the data: nothing to skip to, nothing lost
            return None
        if self.index is None:
            summary = _summary(self.f)
            self.index = [] if summary is None else sorted(
                summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            if summary is not None:  # a damaged chunk may define channels later ones use
                self.define(v for _, v in sorted(summary.schemas.items()))
                self.define(v for _, v in sorted(summary.channels.items()))
        if self.index:
            later = [ci.chunk_start_offset for ci in self.index if ci.chunk_start_offset > pos]
            nxt = later[0] if later else None
            lost = [ci for ci in self.index if pos <= ci.chunk_start_offset < (nxt or self.size)]
            if lost or nxt is None:
                self.skipped += 1
            self.dropped += sum(_indexed_messages(self.f, ci, self.size) for ci in lost)
            return nxt
        nxt = _next_chunk(self.f, pos + 1, self.size)
        self.skipped += 1
        self.dropped += _messages_indexed_between(self.f, pos, nxt or self.size, self.size)
        return nxt

    def take_deferred(self) -> None:
        """The chunks whose channels a skipped chunk defined, now that the summary's
        definitions were read (a chunk still on an unknown channel is dropped)."""
        for pos in self.deferred:
            rec, _ = _read_record(self.f, pos, self.size)
            if not self.take(rec, unknown_is_error=False):
                self.skipped += 1
                self.dropped += sum(isinstance(r, Message) for r in breakup_chunk(rec))


# the records a torchpromp recording holds outside chunks, and inside the summary
_RECORDS = {Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.METADATA: Metadata,
            Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex,
            Opcode.DATA_END: DataEnd, Opcode.SCHEMA: McapSchema, Opcode.CHANNEL: McapChannel,
            Opcode.STATISTICS: Statistics, Opcode.CHUNK_INDEX: ChunkIndex,
            Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset}


def _read_record(f, pos: int, size: int):
    """``(record, content length)`` of the record at file offset ``pos``. Raises
    ``ValueError`` where it runs past the end, has an opcode such a file never holds,
    or its content does not fill its length exactly (a damaged length or opcode)."""
    f.seek(pos)
    head = f.read(9)
    if len(head) < 9:
        raise EOFError(f"the file ends inside a record header at {pos}")
    opcode, length = struct.unpack("<BQ", head)
    if length > size - pos - 9:
        raise ValueError(f"the record at {pos} runs past the end of the file")
    kind = _RECORDS.get(opcode)
    if kind is None:
        raise ValueError(f"unexpected opcode {opcode:#x} at {pos}")
    stream = ReadDataStream(io.BytesIO(f.read(length)))
    rec = kind.read(stream)
    if stream.count != length:
        raise ValueError(f"the record at {pos} does not fill its length")
    return rec, length


_COMPRESSIONS = (b"", b"zstd", b"lz4")


def _next_chunk(f, start: int, end: int) -> int | None:
    """The first offset in ``[start, end)`` where an intact chunk record starts: its
    opcode, a length that fits in the file, a compression mcap knows, a records length
    that fills the record exactly, and its CRC. None where there is none."""
    with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        i = mm.find(b"\x06", start, end)
        while i >= 0:
            if i + 9 + 40 <= end:
                length = int.from_bytes(mm[i + 1:i + 9], "little")
                n = int.from_bytes(mm[i + 37:i + 41], "little")  # compression name length
                if 40 <= length <= end - i - 9 and n <= 4 and \
                        mm[i + 41:i + 41 + n] in _COMPRESSIONS and \
                        40 + n + int.from_bytes(mm[i + 41 + n:i + 49 + n], "little") == length:
                    with contextlib.suppress(*_PARSE_ERRORS):
                        rec, _ = _read_record(f, i, end)
                        breakup_chunk(rec, validate_crc=True)
                        return i
            i = mm.find(b"\x06", i + 1, end)
    return None


def _messages_indexed_between(f, pos: int, end: int, size: int) -> int:
    """Messages of a damaged chunk at ``pos`` whose length still reads right: the message
    index records between its end and ``end`` (the next intact chunk), when they are all
    intact; 0 otherwise (how many is then unknown)."""
    try:
        f.seek(pos)
        _, length = struct.unpack("<BQ", f.read(9))
        at, n, rec = pos + 9 + length, 0, None
        while at < end:
            rec, length = _read_record(f, at, size)
            if not isinstance(rec, MessageIndex):
                break
            n += len(rec.records)
            at += 9 + length
        return n if at == end or isinstance(rec, DataEnd) else 0
    except _PARSE_ERRORS:
        return 0


def _summary(f):
    """The file's summary (schemas, channels, chunk index); None where the footer or the
    summary is damaged (nothing beyond the scan can be located then)."""
    try:
        f.seek(0)  # the reader checks the magic where the stream stands
        return make_reader(f).get_summary()
    except _PARSE_ERRORS:
        return None


def _indexed_messages(f, ci: ChunkIndex, size: int) -> int:
    """How many messages a chunk held, from its message index records (written after the
    chunk, so usually intact when the chunk is not); 0 where they are damaged too."""
    n = 0
    for offset in ci.message_index_offsets.values():
        try:
            rec, _ = _read_record(f, offset, size)
        except _PARSE_ERRORS:
            continue
        if isinstance(rec, MessageIndex):
            n += len(rec.records)
    return n


def _normalise_compression(name: str | None) -> str | None:
    return None if name in (None, "", "none") else name


def _rewrite(out: Path, header: Header, metadata: list[tuple[str, dict[str, str]]],
             schemas: dict[int, McapSchema], channels: list[McapChannel],
             groups: list[list[tuple[str, Message]]], compression: str | None) -> None:
    """Write the recovered content as a valid indexed file: one chunk per group."""
    if not groups:  # nothing committed: a valid file with the run metadata only
        channels, schemas = [], {}
    ordered = [schemas[k] for k in sorted(schemas)]
    if [s.id for s in ordered] != list(range(1, len(ordered) + 1)):
        raise RecordingError("cannot rewrite: schema ids are not 1..n")
    with open(out, "wb") as f:
        sink = McapSink(f, compression, header.library, metadata,
                     [(s.name, s.encoding, s.data) for s in ordered],
                     [(c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
                      for c in channels])
        for group in groups:
            for topic, m in group:
                sink.add(topic, m.log_time, m.data, m.sequence)
            sink.commit()
        sink.finish()
