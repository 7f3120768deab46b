"""Reading recordings back into tensors.

Record parsing, chunk decompression and the summary are ``mcap``'s own reader
(``make_reader``, ``Chunk.read``); written here: the checks it does not make (the
summary and data-section CRCs) and the decoding of torchpromp's own messages.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, Message

from .schemas import (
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

    def chunk(self, chunk: Chunk) -> None:
        """Read a chunk's records, decoding only torchpromp's own messages: walking the
        raw records is ~10x faster than parsing every JointState into a Message."""
        data = _chunk_bytes(chunk)
        view = memoryview(data)
        off, end = 0, len(data)
        head, u16, message = _RECORD_HEAD.unpack_from, _U16.unpack_from, Opcode.MESSAGE
        counts: Counter[int] = Counter()
        own = self._own
        while off < end:
            opcode, length = head(data, off)
            off += 9
            if off + length > end:
                raise RecordingError("a record overruns its chunk")
            if opcode == message:
                # channel_id u16, sequence u32, log_time u64, publish_time u64, data
                (channel_id,) = u16(data, off)
                if channel_id in own:
                    self.payload(channel_id, view[off + 22:off + length])
                else:
                    counts[channel_id] += 1
            elif opcode == Opcode.CHANNEL:
                ch = McapChannel.read(ReadDataStream(io.BytesIO(data[off:off + length])))
                self.channels[ch.id] = ch
                own = self._own
            off += length
        for channel_id, n in counts.items():
            ch = self.channels.get(channel_id)
            if ch is None:
                raise RecordingError(f"message on unknown channel {channel_id}")
            self.topics[ch.topic] += n
        self.chunks += 1

    @property
    def _own(self) -> set[int]:
        return {k for k, c in self.channels.items() if c.topic in _OWN_TOPICS}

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
            # Chunks through the chunk index, in file order: the message indexes between
            # them are not needed here, and parsing them costs more than the chunks.
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                f.seek(ci.chunk_start_offset)
                opcode, _ = _RECORD_HEAD.unpack(f.read(9))
                if opcode != Opcode.CHUNK:
                    raise RecordingError(f"{path}: the chunk index points at a record "
                                         f"that is not a chunk (opcode {opcode})")
                col.chunk(Chunk.read(ReadDataStream(f)))
        except RecordingError:
            raise
        except _PARSE_ERRORS as e:
            raise RecordingError(f"{path} is damaged ({type(e).__name__}: {e}); "
                                 "recover_recording() keeps the intact prefix") from None
    return col.recording(path, complete=True)


_RECORD_HEAD = struct.Struct("<BQ")
_OWN_TOPICS = (TOPIC_PRIMITIVE, TOPIC_TRAJECTORY)
_U16 = struct.Struct("<H")


def _chunk_bytes(chunk: Chunk) -> bytes:
    """The decompressed records of a chunk, checked against the chunk's CRC."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise RecordingError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size or (
            chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc):
        raise RecordingError("chunk CRC mismatch: the file is damaged; recover_recording() "
                             "keeps the intact prefix")
    return data


def _check_summary_crc(f: IO[bytes], path: Path) -> int:
    """Validate the footer's summary CRC (the seeking mcap reader does not); return the
    offset where the summary starts (0: no summary)."""
    f.seek(-(8 + 20 + 1 + 8), os.SEEK_END)  # footer record (opcode, length, 20 B) + magic
    raw = f.read(29)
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
    if recording.dropped:
        rows.append(("dropped messages (uncommitted)", str(recording.dropped)))
    for topic in sorted(recording.topics):
        rows.append((f"messages {topic}", str(recording.topics[topic])))
    return rows


def _range(xs: Iterable[float], fmt: str = "{}") -> str:
    xs = list(xs)
    lo, hi = min(xs), max(xs)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)} .. {fmt.format(hi)}"
