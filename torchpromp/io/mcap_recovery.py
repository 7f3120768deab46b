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

import io
import os
import struct
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, ChunkIndex, Footer, Header, Message, MessageIndex, Metadata
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader, breakup_chunk

from .mcap_reader import _PARSE_ERRORS, _check_magic, _Collector
from .mcap_sink import McapSink
from .schemas import (
    _CHUNK_COMPRESSION,
    _STANDALONE_TOPICS,
    TOPIC_TRAJECTORY,
    Recording,
    RecordingError,
)


def recover_recording(path: str | os.PathLike,
                      out_path: str | os.PathLike | None = None) -> Recording:
    """Recover an unfinished or truncated recording by scanning it in file order.

    Records are read until the first one that is truncated or fails its CRC; where the
    file's summary (a complete file's chunk index) is intact, every chunk after that one
    is then read at the offset the index gives, and a damaged chunk is skipped (its
    messages, as the index counts them, added to ``Recording.dropped``). A trajectory
    counts when its commit record (``/torchpromp/trajectory``, the last message of its
    chunk) was read intact; messages of an uncommitted trailing trajectory are dropped
    (counted in ``Recording.dropped``) too. With ``out_path``, the
    recovered content is rewritten as a valid, indexed MCAP file (same layout and
    compression as the original; a killed run rewritten this way equals, byte for byte,
    the file a clean run that stopped at the same trajectory writes).

    Raises :class:`RecordingError` when the file is not MCAP or is truncated before its
    torchpromp metadata (nothing to recover).
    """
    path = Path(path)
    _check_magic(path)
    col = _Collector()
    header: Header | None = None
    metadata_order: list[tuple[str, dict[str, str]]] = []
    schemas: dict[int, McapSchema] = {}
    channel_order: list[McapChannel] = []
    committed: list[list[tuple[str, Message]]] = []  # per chunk: (topic, message)
    compression: str | bool | None = False  # False: not seen yet
    complete = False
    pending = skipped = 0  # messages dropped; damaged chunks skipped
    size = path.stat().st_size

    def take(rec: Chunk) -> None:
        """One intact chunk's messages, up to its last commit record."""
        nonlocal compression, pending
        inner = breakup_chunk(rec, validate_crc=True)  # raises on damage
        if compression is False:
            compression = _CHUNK_COMPRESSION.get(rec.compression)
        group: list[tuple[str, Message]] = []
        for r in inner:
            if isinstance(r, McapSchema):
                schemas[r.id] = r
            elif isinstance(r, McapChannel):
                col.channels[r.id] = r
                channel_order.append(r)
            elif isinstance(r, Message):
                ch = col.channels.get(r.channel_id)
                if ch is None:
                    raise RecordingError(f"message on unknown channel {r.channel_id}")
                group.append((ch.topic, r))
        # Commit up to the last trajectory record of the chunk (a chunk is written whole,
        # so this is all of it, unless a chunk of standalone messages (primitives, robot
        # description) closed the file).
        keep = 1 + max((i for i, (tp, _) in enumerate(group) if tp == TOPIC_TRAJECTORY),
                       default=-1)
        if all(tp in _STANDALONE_TOPICS for tp, _ in group[keep:]):
            keep = len(group)
        for _, m in group[:keep]:
            col.message(m)
        pending += len(group) - keep
        if keep:
            committed.append(group[:keep])
        col.chunks += 1

    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=size)
        try:
            for rec in reader.records:
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Metadata):
                    col.metadata[rec.name] = dict(rec.metadata)
                    metadata_order.append((rec.name, dict(rec.metadata)))
                elif isinstance(rec, Chunk):
                    take(rec)
                elif isinstance(rec, Footer):
                    complete = True
                    break
        except RecordingError:
            raise
        except _PARSE_ERRORS:
            pass  # the intact prefix is what we keep
        if not complete and header is not None:
            # the scan stopped at damage: where the file's summary still indexes the
            # chunks after it, each is read at its own offset and a damaged one skipped
            summary = _summary(f)
            indexes = [] if summary is None else sorted(summary.chunk_indexes,
                                                        key=lambda c: c.chunk_start_offset)
            if indexes:  # a damaged chunk may have defined the channels later ones use
                for sid, sch in sorted(summary.schemas.items()):
                    schemas.setdefault(sid, sch)
                for cid, ch in sorted(summary.channels.items()):
                    if cid not in col.channels:
                        col.channels[cid] = ch
                        channel_order.append(ch)
            for ci in indexes[col.chunks + skipped:]:
                try:
                    take(_record_at(f, ci.chunk_start_offset, ci.chunk_length, size))
                except RecordingError:
                    raise
                except _PARSE_ERRORS:
                    skipped += 1
                    pending += _indexed_messages(f, ci, size)
    if header is None:
        raise RecordingError(f"{path} is truncated beyond recovery (no MCAP header)")
    if not complete and "torchpromp.format" not in col.metadata:
        raise RecordingError(f"{path} is truncated beyond recovery (it ends before the "
                             "torchpromp metadata)")
    recording = col.recording(path, complete=complete, dropped=pending)
    if compression is False:
        compression = _normalise_compression(recording.format.get("compression"))
    if out_path is not None:
        _rewrite(Path(out_path), header, metadata_order, schemas, channel_order, committed,
                 compression)
    return recording


def _summary(f):
    """The file's summary (schemas, channels, chunk index); None where the footer or the
    summary is damaged (nothing beyond the scan can be located then)."""
    try:
        f.seek(0)  # the reader checks the magic where the stream stands
        return make_reader(f).get_summary()
    except _PARSE_ERRORS:
        return None


def _record_at(f, offset: int, length: int, size: int):
    """The one record at ``offset`` (``length`` bytes), parsed by mcap's stream reader."""
    if not 0 < offset < size or not 0 < length <= size - offset:
        raise ValueError(f"record at {offset} (+{length}) lies outside the file")
    f.seek(offset)
    data = f.read(length)
    records = StreamReader(io.BytesIO(data), skip_magic=True, emit_chunks=True,
                           record_size_limit=length).records
    return next(records)


def _indexed_messages(f, ci: ChunkIndex, size: int) -> int:
    """How many messages a chunk held, from its message index records (written after the
    chunk, so usually intact when the chunk is not); 0 where they are damaged too."""
    n = 0
    for offset in ci.message_index_offsets.values():
        try:
            f.seek(offset)
            _, length = struct.unpack("<BQ", f.read(9))  # opcode, content length
            rec = _record_at(f, offset, 9 + length, size)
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
