"""The MCAP file writer behind :class:`~torchpromp.io.Recorder`, recovery and the merge.

``mcap``'s own ``Writer`` builds each message as a Python object and serialises it
through a ``BytesIO`` (~20 us a message: most of a trajectory's recording time, at 161
joint states a trajectory). This sink writes the same records from whole arrays: the
messages of a batch of equal-size payloads are one numpy structured array, a chunk
is one ``bytes`` join, and a finished file's chunks are copied into another file as
bytes (:meth:`McapSink.copy_chunks`), their indexes shifted, never decoded.

The layout is ``mcap.Writer``'s (checked against it in the tests): header, metadata,
then chunks (the first one carrying the schemas and channels), each followed by its
message indexes; data end with the data-section CRC; the summary (schemas, channels,
statistics, chunk indexes, an empty attachment-index group, metadata indexes, the
summary offsets) and the footer with the summary CRC.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Sequence
from typing import IO

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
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

MCAP0_MAGIC = b"\x89MCAP0\r\n"

# A message record's head: opcode, record length, channel, sequence, log and publish time.
_MSG_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"),
                      ("log", "<u8"), ("pub", "<u8")])
_MSG_HEAD_SIZE = _MSG_HEAD.itemsize  # 31: packed, as MCAP lays it out
_MSG_FIXED = _MSG_HEAD_SIZE - 9  # the record length counts what follows opcode and length


def message_records(channel_id: int, log_times: np.ndarray, sequences: np.ndarray,
                    payloads: np.ndarray) -> bytes:
    """Message records of ``n`` payloads of one size: ``log_times (n,)`` ns (also the
    publish times), ``sequences (n,)``, ``payloads (n, size) uint8`` -> their bytes."""
    n, size = payloads.shape
    rec = np.empty(n, dtype=np.dtype([("head", _MSG_HEAD), ("data", "u1", (size,))]))
    head = rec["head"]
    head["op"] = Opcode.MESSAGE
    head["len"] = _MSG_FIXED + size
    head["ch"] = channel_id
    head["seq"] = sequences
    head["log"] = log_times
    head["pub"] = log_times
    rec["data"] = payloads
    return rec.tobytes()


def message_record(channel_id: int, log_time: int, data: bytes, sequence: int = 0) -> bytes:
    """One message record (publish time = log time)."""
    return struct.pack("<BQHIQQ", Opcode.MESSAGE, _MSG_FIXED + len(data), channel_id,
                       sequence, log_time, log_time) + data


def _record(rec) -> bytes:
    b = RecordBuilder()
    rec.write(b)
    return b.end()


class _Compressor:
    """Chunk compression: zstd frames with the content size (level 1: on the job's
    chunks 1.5x faster than ``mcap.Writer``'s level 3 for 3 % more bytes), lz4 frames as
    ``mcap.Writer``'s; one zstd context kept for the file instead of one a chunk."""

    def __init__(self, compression: str | None, zstd_level: int = 1) -> None:
        if compression not in (None, "zstd", "lz4"):
            raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        self.name = compression or ""
        self._zstd = zstandard.ZstdCompressor(level=zstd_level) if compression == "zstd" \
            else None

    def __call__(self, data: bytes) -> bytes:
        if self._zstd is not None:
            return self._zstd.compress(data)
        if self.name == "lz4":
            return lz4.frame.compress(data)
        return data


class McapSink:
    """An indexed, chunked MCAP file with CRCs, written chunk by chunk.

    Messages queued with :meth:`add` / :meth:`add_batch` become one chunk at
    :meth:`commit`; :meth:`copy_chunks` appends the chunks of another file of the same
    channels as bytes; :meth:`finish` writes the summary and the footer (the stream is
    not closed)."""

    def __init__(self, stream: IO[bytes], compression: str | None, library: str,
                 metadata: Sequence[tuple[str, dict[str, str]]],
                 schemas: Sequence[tuple[str, str, bytes]],
                 channels: Sequence[tuple[str, str, int, dict[str, str]]],
                 zstd_level: int = 1) -> None:
        self.stream = stream
        self._compress = _Compressor(compression, zstd_level)
        self._crc = 0
        self._pos = 0
        self.schemas = [Schema(id=i + 1, name=n, encoding=e, data=d)
                        for i, (n, e, d) in enumerate(schemas)]
        self.channels = [Channel(id=i + 1, topic=t, message_encoding=e, schema_id=s,
                                 metadata=dict(m)) for i, (t, e, s, m) in enumerate(channels)]
        self.channel_ids = {c.topic: c.id for c in self.channels}
        self._prelude = b"".join(_record(r) for r in (*self.schemas, *self.channels))
        self._queue: list[tuple[int, bytes, np.ndarray, np.ndarray]] = []
        self._chunk_indexes = bytearray()  # serialized ChunkIndex records
        self.counts: dict[int, int] = {}  # messages per channel, in order of the first
        self.n_chunks = 0
        self.t_start: int | None = None
        self.t_end = 0
        self._metadata_indexes: list[MetadataIndex] = []
        self._write(MCAP0_MAGIC + _record(Header(profile="", library=library)))
        for name, data in metadata:
            offset = self._pos
            raw = _record(Metadata(name=name, metadata=dict(data)))
            self._write(raw)
            self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(raw),
                                                        name=name))

    def _write(self, data: bytes | memoryview) -> None:
        self.stream.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    # ------------------------------------------------------------------ messages
    def add(self, topic: str, log_time: int, data: bytes, sequence: int = 0) -> None:
        """Queue one message for the next chunk (publish time = log time)."""
        ch = self.channel_ids[topic]
        self._queue.append((ch, message_record(ch, log_time, data, sequence),
                            np.array([log_time], dtype=np.int64), np.zeros(1, np.int64)))

    def add_batch(self, topic: str, log_times: np.ndarray, sequences: np.ndarray,
                  payloads: np.ndarray) -> None:
        """Queue ``n`` messages of equal size (``payloads (n, size) uint8``)."""
        ch = self.channel_ids[topic]
        size = _MSG_HEAD_SIZE + payloads.shape[1]
        self._queue.append((ch, message_records(ch, log_times, sequences, payloads),
                            np.asarray(log_times, dtype=np.int64),
                            np.arange(payloads.shape[0], dtype=np.int64) * size))

    def commit(self, fsync: bool = False) -> None:
        """Write the queued messages as one chunk with its message indexes and push them
        to the OS (and to disk with ``fsync``); nothing when the queue is empty."""
        if self._queue:
            self._write_chunk()
        self.stream.flush()
        if fsync:
            os.fsync(self.stream.fileno())

    def _write_chunk(self) -> None:
        prelude = self._prelude if self.n_chunks == 0 else b""
        parts, index, base = [prelude], {}, len(prelude)
        for ch, records, logs, offsets in self._queue:
            index.setdefault(ch, []).append((logs, offsets + base))
            parts.append(records)
            base += len(records)
            self.counts[ch] = self.counts.get(ch, 0) + logs.size
        self._queue.clear()
        data = b"".join(parts)
        logs = np.concatenate([lg for entries in index.values() for lg, _ in entries])
        start, end = int(logs.min()), int(logs.max())
        packed = self._compress(data)
        comp = self._compress.name.encode()
        head = struct.pack("<BQQQQI", Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8
                           + len(packed), start, end, len(data), zlib.crc32(data))
        chunk = head + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(packed))
        chunk_start = self._pos
        self._write(chunk)
        self._write(packed)
        mi_start, offsets, mi = self._pos, {}, []
        for ch, entries in index.items():
            pairs = np.stack([np.concatenate([lg for lg, _ in entries]),
                              np.concatenate([off for _, off in entries])], 1).astype("<u8")
            offsets[ch] = mi_start + sum(map(len, mi))
            mi.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + pairs.nbytes, ch,
                                  pairs.nbytes) + pairs.tobytes())
        self._write(b"".join(mi))
        self._index_chunk(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start,
            chunk_length=len(chunk) + len(packed), message_index_offsets=offsets,
            message_index_length=self._pos - mi_start, compression=self._compress.name,
            compressed_size=len(packed), uncompressed_size=len(data)))

    def _index_chunk(self, ci: ChunkIndex) -> None:
        self._chunk_indexes += _record(ci)
        self.n_chunks += 1
        self.t_start = ci.message_start_time if self.t_start is None else min(
            self.t_start, ci.message_start_time)
        self.t_end = max(self.t_end, ci.message_end_time)

    # ---------------------------------------------------------------- copying
    def copy_chunks(self, src: IO[bytes], chunk_indexes: Sequence[ChunkIndex],
                    counts: dict[int, int]) -> None:
        """Append chunks of another MCAP file as bytes: ``chunk_indexes`` (consecutive
        in ``src``, each followed by its message indexes; channel ids as this file's)
        and ``counts``, their messages per channel id. The chunks' CRCs travel with them;
        the caller checks that ``src`` is intact."""
        if not chunk_indexes:
            return
        if self.n_chunks == 0:
            raise ValueError("the first chunk carries the schemas and channels: commit one "
                             "before copying chunks")
        first, last = chunk_indexes[0], chunk_indexes[-1]
        begin = first.chunk_start_offset
        stop = last.chunk_start_offset + last.chunk_length + last.message_index_length
        shift = self._pos - begin
        src.seek(begin)
        left = stop - begin
        while left:
            block = src.read(min(left, 1 << 22))
            if not block:
                raise ValueError("the source ends inside a chunk it indexes")
            self._write(block)
            left -= len(block)
        for ci in chunk_indexes:
            self._index_chunk(ChunkIndex(
                message_start_time=ci.message_start_time, message_end_time=ci.message_end_time,
                chunk_start_offset=ci.chunk_start_offset + shift, chunk_length=ci.chunk_length,
                message_index_offsets={k: v + shift for k, v in ci.message_index_offsets.items()},
                message_index_length=ci.message_index_length, compression=ci.compression,
                compressed_size=ci.compressed_size, uncompressed_size=ci.uncompressed_size))
        for ch, n in counts.items():
            self.counts[ch] = self.counts.get(ch, 0) + n

    # ----------------------------------------------------------------- summary
    def finish(self) -> None:
        """Data end, summary and footer (the layout and CRCs of ``mcap.Writer.finish``)."""
        if self._queue:
            self._write_chunk()
        self._write(_record(DataEnd(self._crc)))
        summary_start = self._pos
        groups: list[tuple[int, bytes]] = [
            (Opcode.SCHEMA, b"".join(_record(s) for s in self.schemas)),
            (Opcode.CHANNEL, b"".join(_record(c) for c in self.channels)),
            (Opcode.STATISTICS, _record(Statistics(
                message_count=sum(self.counts.values()), schema_count=len(self.schemas),
                channel_count=len(self.channels), attachment_count=0,
                metadata_count=len(self._metadata_indexes), chunk_count=self.n_chunks,
                message_start_time=self.t_start or 0, message_end_time=self.t_end,
                channel_message_counts=self.counts))),
            (Opcode.CHUNK_INDEX, bytes(self._chunk_indexes)),
            (Opcode.ATTACHMENT_INDEX, b""),
            (Opcode.METADATA_INDEX, b"".join(_record(m) for m in self._metadata_indexes)),
        ]
        body, offsets, at = [], [], summary_start
        for opcode, data in groups:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=at,
                                         group_length=len(data)))
            body.append(data)
            at += len(data)
        summary_offset_start = at
        body += [_record(o) for o in offsets]
        summary = b"".join(body)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start,
                                     summary_offset_start), zlib.crc32(summary))
        self.stream.write(summary)
        self.stream.write(_record(Footer(summary_start=summary_start,
                                         summary_offset_start=summary_offset_start,
                                         summary_crc=crc)) + MCAP0_MAGIC)
        self.stream.flush()
