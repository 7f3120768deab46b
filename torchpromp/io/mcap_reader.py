"""Reading recordings back into tensors.

``mcap``'s own: the reader (``make_reader``: footer, summary with its chunk indexes,
channels and statistics, the metadata records), every record parse (``StreamReader``,
``Chunk``/``MessageIndex``/``Message.read``), chunk decompression and the chunk CRC
(``get_chunk_data_stream(validate_crc=True)``, ``breakup_chunk``), and the message counts
per topic (the summary's ``Statistics``).

Written here, because ``mcap``'s seeking reader does not do it: the summary CRC (in the
footer) and the data-section CRC (in DataEnd) checks, and the selection of the messages
to parse: through each chunk's message indexes, only torchpromp's own messages (the
primitive and trajectory records, 1-2 a chunk) are parsed, not the ~100 JointState
messages beside them (``breakup_chunk`` parses them all, which costs more than the rest
of the read). Then the decoding of torchpromp's own messages into tensors.
"""

from __future__ import annotations

import itertools
import json
import os
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, ChunkIndex, Message, MessageIndex, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from .schemas import (
    _STANDALONE_TOPICS,
    MCAP_MAGIC,
    TOPIC_JOINT_STATES,
    TOPIC_PRIMITIVE,
    TOPIC_TRAJECTORY,
    PrimitiveRecord,
    Recording,
    RecordingError,
    TrajectoryRecord,
    _decode_tensor,
    _opt_decode,
)


# ---------------------------------------------------------------------------- reading
def _decode_primitive(data: bytes) -> PrimitiveRecord:
    try:
        obj = json.loads(data)
        return PrimitiveRecord(
            id=obj["id"], name=obj["name"], n_dof=int(obj["n_dof"]),
            mean=_decode_tensor(obj["mean"], "mean"), cov=_decode_tensor(obj["cov"], "cov"),
            centers=_decode_tensor(obj["centers"], "centers"),
            width=_decode_tensor(obj["width"], "width"),
            duration=_decode_tensor(obj["duration"], "duration"),
            noise_cov=_opt_decode(obj["noise_cov"], "noise_cov"))
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"malformed primitive record: {e}") from None


def _decode_trajectory(data: bytes) -> TrajectoryRecord:
    try:
        obj = json.loads(data)
        tm, ts = obj["tube_mean"], obj["tube_std"]
        return TrajectoryRecord(
            index=int(obj["index"]), t=_decode_tensor(obj["t"], "t"),
            q=_decode_tensor(obj["q"], "q"), qd=_decode_tensor(obj["qd"], "qd"),
            primitive=obj["primitive"], status=obj["status"],
            context={k: _decode_tensor(v, k) for k, v in obj["context"].items()},
            obstacles=_opt_decode(obj["obstacles"], "obstacles"),
            obstacle_radii=_opt_decode(obj["obstacle_radii"], "obstacle_radii"),
            ee_path=_opt_decode(obj["ee_path"], "ee_path"),
            tube=None if tm is None else (_decode_tensor(tm, "tube_mean"),
                                          _decode_tensor(ts, "tube_std")),
            weights=_opt_decode(obj["weights"], "weights"),
            mean=_opt_decode(obj.get("mean"), "mean"),
            cov_factor=_opt_decode(obj.get("cov_factor"), "cov_factor"),
            info=dict(obj["info"]),
            start_ns=int(obj["start_ns"]))
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"malformed trajectory record: {e}") from None


def _check_magic(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path} is not an MCAP file (it does not start with the MCAP "
                             "magic bytes)")


# Everything a damaged file can make the mcap parser raise (zstd/lz4 errors included).
_PARSE_ERRORS: tuple[type[BaseException], ...] = (
    McapError, struct.error, ValueError, EOFError, RuntimeError, MemoryError, OverflowError,
    zstandard.ZstdError)


class _Collector:
    """Turns records in file order into a :class:`Recording`."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, McapChannel] = {}
        self.primitives: dict[str, PrimitiveRecord] = {}
        self.trajectories: list[TrajectoryRecord] = []
        self.topics: Counter[str] = Counter()
        self.chunks = 0

    def message(self, msg: Message) -> None:
        self.payload(msg.channel_id, msg.data)

    def payload(self, channel_id: int, data: bytes | memoryview) -> None:
        ch = self.channels.get(channel_id)
        if ch is None:
            raise RecordingError(f"message on unknown channel {channel_id}")
        self.topics[ch.topic] += 1
        if ch.topic == TOPIC_PRIMITIVE:
            p = _decode_primitive(bytes(data))
            self.primitives[p.id] = p
        elif ch.topic == TOPIC_TRAJECTORY:
            self.trajectories.append(_decode_trajectory(bytes(data)))

    def indexed_chunk(self, f: IO[bytes], ci: ChunkIndex, size: int) -> None:
        """Read one chunk of a complete file: its torchpromp messages, found through the
        chunk's message indexes (all of its records with ``breakup_chunk`` when it has
        none)."""
        chunk = _record_at(f, ci.chunk_start_offset, Chunk, size)
        own = [cid for cid, ch in self.channels.items() if ch.topic in _OWN_TOPICS
               and cid in ci.message_index_offsets]
        if not ci.message_index_offsets:
            for r in breakup_chunk(chunk, validate_crc=True):
                if isinstance(r, Message) and r.channel_id in own:
                    self.message(r)
            self.chunks += 1
            return
        offsets = sorted(off for cid in own for _, off in
                         _record_at(f, ci.message_index_offsets[cid], MessageIndex, size).records)
        stream, length = get_chunk_data_stream(chunk, validate_crc=True)
        if length != chunk.uncompressed_size:
            raise RecordingError("a chunk decompresses to the wrong size: the file is damaged")
        for off in offsets:
            if not stream.count <= off < length:
                raise RecordingError("a message index points outside its chunk")
            stream.read(off - stream.count)  # skip to the record (no parsing)
            opcode, rec_len = stream.read1(), stream.read8()
            if opcode != Opcode.MESSAGE or stream.count + rec_len > length:
                raise RecordingError("a message index points at a record that is not a "
                                     "message: the file is damaged")
            self.message(Message.read(stream, rec_len))
        self.chunks += 1

    def count_topics(self, stats: Statistics | None, f: IO[bytes],
                     chunk_indexes: list[ChunkIndex], size: int) -> None:
        """Messages per topic: the summary's statistics, else the message indexes."""
        counts: Counter[int] = Counter()
        if stats is not None:
            counts.update(stats.channel_message_counts)
        else:
            for ci in chunk_indexes:
                for cid, off in ci.message_index_offsets.items():
                    counts[cid] += len(_record_at(f, off, MessageIndex, size).records)
        for cid, n in counts.items():
            ch = self.channels.get(cid)
            if ch is None:
                raise RecordingError(f"message on unknown channel {cid}")
            self.topics[ch.topic] = n

    def recording(self, path: Path, complete: bool, dropped: int = 0) -> Recording:
        fmt = self.metadata.get("torchpromp.format")
        if fmt is None or fmt.get("format") != "torchpromp-recording":
            raise RecordingError(f"{path} is an MCAP file but not a torchpromp recording "
                                 "(no torchpromp.format metadata)")
        return Recording(metadata=dict(self.metadata.get("torchpromp.run", {})),
                         format=dict(fmt), primitives=self.primitives,
                         trajectories=self.trajectories, complete=complete, dropped=dropped,
                         topics=dict(self.topics), chunks=self.chunks)


def read_recording(path: str | os.PathLike) -> Recording:
    """Read a finished recording back into tensors (bit-identical to what was written).

    The file must be complete: footer and summary present (the summary's CRC is checked),
    and every chunk's CRC and the data section's CRC are validated while reading. An
    unfinished or damaged file raises :class:`RecordingError` (try
    :func:`recover_recording`); a file that is not MCAP too.
    """
    path = Path(path)
    _check_magic(path)
    with open(path, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()  # seeking before the start is an OSError
        except (*_PARSE_ERRORS, OSError):
            raise RecordingError(
                f"{path} has no valid footer and summary: the recording is unfinished or "
                "truncated; recover it with recover_recording() or "
                "`torchpromp replay --recover`") from None
        if summary is None or (not summary.chunk_indexes and summary.statistics is None):
            raise RecordingError(f"{path} has no summary section; recover it with "
                                 "recover_recording()")
        col = _Collector()
        try:
            summary_start = _check_summary_crc(f, path)
            _check_data_crc(f, path, summary_start)
            col.channels = dict(summary.channels)
            for m in reader.iter_metadata():
                col.metadata[m.name] = dict(m.metadata)
            size = f.seek(0, os.SEEK_END)
            chunk_indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            for ci in chunk_indexes:  # file order
                col.indexed_chunk(f, ci, size)
            col.count_topics(summary.statistics, f, chunk_indexes, size)
        except RecordingError:
            raise
        except _PARSE_ERRORS as e:
            raise RecordingError(f"{path} is damaged ({type(e).__name__}: {e}); "
                                 "recover_recording() keeps the intact prefix") from None
    return col.recording(path, complete=True)


_OWN_TOPICS = (TOPIC_PRIMITIVE, TOPIC_TRAJECTORY)


def _record_at(f: IO[bytes], offset: int, kind: type, size: int):
    """The record at file ``offset``, parsed by ``mcap``'s StreamReader; it must be a
    ``kind`` (what the summary's index says is there)."""
    f.seek(offset)
    rec = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True,
                                 record_size_limit=size).records), None)
    if not isinstance(rec, kind):
        raise RecordingError(f"the summary's index points at a {type(rec).__name__}, not a "
                             f"{kind.__name__}: the file is damaged")
    return rec


def _check_summary_crc(f: IO[bytes], path: Path) -> int:
    """Validate the closing magic and the footer's summary CRC (the seeking mcap reader
    checks neither); return the offset where the summary starts (0: no summary)."""
    f.seek(-(8 + 20 + 1 + 8), os.SEEK_END)  # footer record (opcode, length, 20 B) + magic
    raw = f.read(29)
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise RecordingError(f"{path} does not end with the MCAP magic bytes: the file is "
                             "damaged or truncated; recover_recording() keeps the intact data")
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", raw)
    if opcode != Opcode.FOOTER or length != 20:
        raise RecordingError(f"{path}: no footer record before the closing magic")
    if crc == 0 or summary_start == 0:
        return summary_start
    end = f.seek(0, os.SEEK_END) - 8 - 29
    f.seek(summary_start)
    body = f.read(end - summary_start)
    calc = zlib.crc32(raw[:-4], zlib.crc32(body))
    if calc != crc:
        raise RecordingError(f"{path}: summary CRC mismatch (expected {crc}, got {calc}); "
                             "the file is damaged; recover_recording() keeps the intact data")
    return summary_start


def _check_data_crc(f: IO[bytes], path: Path, summary_start: int) -> None:
    """Validate the data-section CRC stored in the DataEnd record (everything from the
    leading magic up to DataEnd), in 1 MiB blocks."""
    if summary_start == 0:
        return
    data_end = summary_start - 13  # DataEnd: opcode, length 4, crc u32
    f.seek(data_end)
    opcode, length, crc = struct.unpack("<BQI", f.read(13))
    if opcode != Opcode.DATA_END or length != 4:
        raise RecordingError(f"{path}: no DataEnd record before the summary")
    if crc == 0:
        return
    f.seek(0)
    calc, left = 0, data_end
    while left > 0:
        block = f.read(min(left, 1 << 20))
        if not block:
            break
        calc = zlib.crc32(block, calc)
        left -= len(block)
    if calc != crc:
        raise RecordingError(f"{path}: data-section CRC mismatch (expected {crc}, got "
                             f"{calc}); the file is damaged; recover_recording() keeps the "
                             "intact prefix")


@dataclass
class CopyPlan:
    """What :meth:`Recorder.append_recording` copies from a recording: its primitives
    ``(id, message data)``, its trajectory chunks (in file order) with their messages
    per channel, the trajectory count and the last message's log time."""

    primitives: list[tuple[str, bytes]]
    chunks: list[ChunkIndex]
    counts: dict[int, int]
    n_trajectories: int
    end_ns: int


def copyable_chunks(path: str | os.PathLike, sink, count: int, clock_ns: int | None,
                    gap_ns: int) -> CopyPlan | None:
    """How the recording at ``path`` can be appended as bytes to the file ``sink``
    writes (holding ``count`` trajectories, its timeline at ``clock_ns``, None before
    the first), or None where it cannot: other schemas or channels, chunks that mix
    standalone and trajectory messages, or a timeline that does not continue the
    file's. Both CRCs of the file are checked first (:class:`RecordingError` if it is
    damaged or unfinished)."""
    path = Path(path)
    _check_magic(path)
    with open(path, "rb") as f:
        try:
            summary = make_reader(f, validate_crcs=True).get_summary()
        except (*_PARSE_ERRORS, OSError):
            return None  # read_recording says what is wrong with it
        if summary is None or summary.statistics is None:
            return None
        _check_data_crc(f, path, _check_summary_crc(f, path))
        same = [(s.name, s.encoding, s.data) for s in sink.schemas] == [
            (s.name, s.encoding, s.data) for _, s in sorted(summary.schemas.items())] and [
            (c.id, c.topic, c.message_encoding, c.schema_id) for c in sink.channels] == [
            (c.id, c.topic, c.message_encoding, c.schema_id)
            for _, c in sorted(summary.channels.items())]
        if not same:
            return None
        standalone = {c.id for c in sink.channels if c.topic in _STANDALONE_TOPICS}
        primitive = sink.channel_ids[TOPIC_PRIMITIVE]
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        head = 0
        while head < len(chunks) and set(chunks[head].message_index_offsets) <= standalone:
            head += 1
        traj = chunks[head:]
        if any(set(c.message_index_offsets) & standalone for c in traj):
            return None
        counts = Counter(summary.statistics.channel_message_counts)
        primitives = []
        size = f.seek(0, os.SEEK_END)
        for ci in chunks[:head]:
            for r in breakup_chunk(_record_at(f, ci.chunk_start_offset, Chunk, size),
                                   validate_crc=True):
                if isinstance(r, Message):
                    counts[r.channel_id] -= 1
                    if r.channel_id == primitive:
                        primitives.append((json.loads(r.data)["id"], bytes(r.data)))
    expected, end = clock_ns, 0
    for i, ci in enumerate(traj):
        if expected is None:
            expected = count * (ci.message_end_time - ci.message_start_time + gap_ns)
        if ci.message_start_time != expected or (i and ci.chunk_start_offset != (
                traj[i - 1].chunk_start_offset + traj[i - 1].chunk_length
                + traj[i - 1].message_index_length)):
            return None
        end = ci.message_end_time
        expected = end + gap_ns
    n = counts.get(sink.channel_ids[TOPIC_TRAJECTORY], 0)
    if n != len(traj):
        return None
    return CopyPlan(primitives, traj, {k: v for k, v in counts.items() if v}, n, end)


def iter_joint_states(path: str | os.PathLike) -> Iterator[tuple[int, Any]]:
    """Decode the ``/joint_states`` channel with mcap-ros2-support's decoder:
    yields ``(log_time_ns, JointState)``, as a ROS 2 tool would see them."""
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, msg, decoded in reader.iter_decoded_messages(topics=[TOPIC_JOINT_STATES]):
            yield msg.log_time, decoded


def summarize(recording: Recording) -> list[tuple[str, str]]:
    """Rows ``(key, value)`` describing a recording (what ``torchpromp replay`` prints)."""
    trajs = recording.trajectories
    rows = [("complete", "yes" if recording.complete else "no (recovered)"),
            ("torchpromp version", recording.format.get("torchpromp_version", "?")),
            ("compression", recording.format.get("compression", "?")),
            ("chunks", str(recording.chunks)),
            ("primitives", str(len(recording.primitives))),
            ("trajectories", str(len(trajs)))]
    for k in sorted(recording.metadata):
        v = recording.metadata[k]
        first = v.splitlines()[0] if v else ""
        more = f" ... ({len(v.splitlines())} lines)" if "\n" in v.strip() else ""
        rows.append((f"metadata.{k}", (first[:60] + more)))
    if trajs:
        lengths = [r.t.numel() for r in trajs]
        dofs = sorted({r.q.shape[1] for r in trajs})
        durations = [float(r.t[-1] - r.t[0]) for r in trajs]
        rows += [("steps per trajectory", _range(lengths)),
                 ("DoF", ",".join(map(str, dofs))),
                 ("duration [s]", _range(durations, "{:.4g}")),
                 ("dtype", ",".join(sorted({str(r.q.dtype).replace('torch.', '')
                                            for r in trajs})))]
        for status, n in sorted(Counter(r.status for r in trajs).items()):
            rows.append((f"status.{status}", str(n)))
        n_obs = [0 if r.obstacles is None else r.obstacles.shape[0] for r in trajs]
        rows.append(("obstacles per trajectory", _range(n_obs)))
    if recording.skipped:
        rows.append(("damaged parts skipped", str(recording.skipped)))
        missing = _missing([r.index for r in trajs])
        if missing:
            rows.append(("trajectories missing", missing))
    if recording.dropped:
        rows.append(("dropped messages", str(recording.dropped)))
    for topic in sorted(recording.topics):
        rows.append((f"messages {topic}", str(recording.topics[topic])))
    return rows


def _missing(indexes: list[int]) -> str:
    """The trajectory indexes missing between the first and the last recovered one, as
    ranges (``"3, 7-9"``); those after the last recovered one cannot be told."""
    gaps = [(i + 1, j - 1) for i, j in itertools.pairwise(indexes) if j > i + 1]
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in gaps)


def _range(xs: Iterable[float], fmt: str = "{}") -> str:
    xs = list(xs)
    lo, hi = min(xs), max(xs)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)} .. {fmt.format(hi)}"
