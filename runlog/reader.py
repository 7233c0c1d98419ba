"""Reading run logs into numpy, through the public API of ``mcap``.

:func:`read_log` returns everything in a file as a :class:`LogContents`:
the tick channel as arrays by field name, the JSON channels, the metadata
records and the attachments. :func:`read_ticks`, :func:`read_json_channel`,
:func:`read_metadata` and :func:`read_attachments` return one part each.

How
---
A complete file (footer, summary) is read through its summary
(``mcap.reader.make_reader(f).get_summary()``): schemas and channels, and the
chunk indexes. For every chunk that holds a wanted channel, the chunk record
(``mcap.records.Chunk``) is read with ``mcap.stream_reader.StreamReader`` and
that channel's ``MessageIndex`` with numpy (its layout in the MCAP
specification; mcap's parser costs ~1 us per message), at the offsets the
chunk index gives; the chunk is decompressed as mcap does it (``lz4.frame``,
``zstandard``). The
tick messages, all of one size, are then gathered with numpy from the offsets
of their message index in one vectorized step per chunk (their header fields
checked on the way); the few JSON messages are parsed one by one by
``StreamReader``. Metadata and attachments come from ``iter_metadata`` and
``iter_attachments``. Decoding message by message (``iter_messages``) would
cost ~7 us per tick.

A file without footer or summary (its writer was killed) is read from the
start with ``StreamReader(f, emit_chunks=True)`` up to its last complete
record: each complete chunk with the message indexes that follow it, the
records between the indexed messages (schemas, channels, messages of a
channel whose index is missing) parsed by ``StreamReader``. Then
``LogContents.complete`` is False.

A damaged file raises :class:`NotMcapError`; a missing one ``FileNotFoundError``.
"""
from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.opcode import Opcode
from numpy.lib.stride_tricks import sliding_window_view

from runlog.child import CDR_HEADER, CDR_LE, MAGIC, MESSAGE_HEAD, tick_record
from runlog.fields import DEFAULT_TOPIC, Field, parse_schema

__all__ = [
    "NotMcapError",
    "ChannelInfo",
    "LogContents",
    "read_log",
    "read_ticks",
    "read_json_channel",
    "read_attachments",
    "read_metadata",
]



class NotMcapError(ValueError):
    """The file is not an MCAP file (bad magic) or is damaged."""


@dataclass
class ChannelInfo:
    """One channel of a log and the number of its messages that were read."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes
    count: int = 0


@dataclass
class LogContents:
    """Everything :func:`read_log` found in a file.

    Attributes
    ----------
    path : Path
        The file.
    complete : bool
        Footer and closing magic present (False: the writer did not finish).
    channels : dict of int to ChannelInfo
        By channel id, with message counts.
    fields : list of Field
        Tick layout, units from the ``fields`` metadata.
    ticks : dict of str to numpy.ndarray
        Field name -> ``(N,)`` (scalar) or ``(N, size)`` float64.
    json : dict of str to list of (float, Any)
        Topic -> ``[(t, obj)]``, ``t`` the log time [s].
    metadata : dict of str to dict of str to str
        Metadata records by name.
    attachments : dict of str to bytes
        Attachments by name.
    attachment_types : dict of str to str
        Their media types.
    start_ns, end_ns : int or None
        Smallest and largest log time of the messages read [ns].
    """

    path: Path
    complete: bool
    channels: dict[int, ChannelInfo]
    fields: list[Field]
    ticks: dict[str, np.ndarray]
    json: dict[str, list[tuple[float, Any]]]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    attachment_types: dict[str, str]
    start_ns: int | None
    end_ns: int | None

    def topic(self, name: str) -> ChannelInfo | None:
        """The channel of topic ``name``, or None."""
        return next((c for c in self.channels.values() if c.topic == name), None)


# The head of any record (opcode, record length), and of a Message record (the writer's layout,
# runlog.child.MESSAGE_HEAD), then the message data.
_HEAD = np.dtype([("op", "u1"), ("len", "<u8")])
_MESSAGE_HEAD_SIZE = np.dtype(MESSAGE_HEAD).itemsize  # 31 bytes
_OP_MESSAGE = int(Opcode.MESSAGE)


def read_log(path: str | os.PathLike, topic: str = DEFAULT_TOPIC, *, ticks: bool = True) -> LogContents:
    """Read a log: tick arrays, JSON channels, metadata, attachments.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP file.
    topic : str
        The tick channel (schema encoding ``ros2msg``, message encoding ``cdr``).
    ticks : bool
        Gather the tick values (False: count them only, which is faster).

    Returns
    -------
    LogContents

    Raises
    ------
    FileNotFoundError
        No such file.
    NotMcapError
        Not an MCAP file, or a damaged one.
    """
    return _Reader(Path(path), topic, ticks=ticks).read()


def read_ticks(path: str | os.PathLike, topic: str = DEFAULT_TOPIC) -> dict[str, np.ndarray]:
    """The tick channel as arrays.

    Returns
    -------
    dict of str to numpy.ndarray
        Field name -> ``(N,)`` or ``(N, size)`` float64, in field order.

    Raises
    ------
    KeyError
        When the file has no ``ros2msg``/``cdr`` channel ``topic``.
    """
    log = read_log(path, topic)
    if log.topic(topic) is None:
        raise KeyError(f"{path}: no ros2msg/cdr channel {topic!r}")
    return log.ticks


def read_json_channel(path: str | os.PathLike, topic: str) -> list[tuple[float, dict]]:
    """``[(t, obj)]`` of a JSON channel, ``t`` its log time [s]."""
    return read_log(path, ticks=False).json.get(topic, [])


def read_attachments(path: str | os.PathLike) -> dict[str, bytes]:
    """The attachments by name."""
    return _Reader(Path(path), DEFAULT_TOPIC, ticks=False, messages=False).read().attachments


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records by name."""
    return _Reader(Path(path), DEFAULT_TOPIC, ticks=False, messages=False).read().metadata


# --------------------------------------------------------------------------- reader
def _decompress(chunk: Any) -> bytes:
    """The records of a ``mcap.records.Chunk``, decompressed as mcap does it."""
    if chunk.compression == "":
        raw = chunk.data
    elif chunk.compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    else:
        raise NotMcapError(f"unsupported chunk compression {chunk.compression!r}")
    if len(raw) != chunk.uncompressed_size:
        raise NotMcapError(f"a chunk decompresses to {len(raw)} bytes, not {chunk.uncompressed_size}")
    return raw


def _offsets(records: list[tuple[int, int]]) -> np.ndarray:
    """The message offsets [bytes into the chunk] of ``MessageIndex.records`` ``[(log_time, offset)]``."""
    return np.array([o for _, o in records], dtype=np.int64)


class _Reader:
    """State of one :func:`read_log`."""

    def __init__(self, path: Path, topic: str, *, ticks: bool, messages: bool = True) -> None:
        self.path, self.topic = path, topic
        self.want_ticks = ticks
        self.want_messages = messages
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.tick_cid: int | None = None
        self.width = 0
        self.tick_dtype: np.dtype | None = None
        self.tick_blocks: list[np.ndarray] = []  # (width, n) float64 each: columns
        self.json_msgs: dict[int, list[tuple[int, bytes]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.att_types: dict[str, str] = {}
        self.tmin: int | None = None
        self.tmax: int | None = None

    def read(self) -> LogContents:
        with open(self.path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise NotMcapError(f"{self.path} is not an MCAP file (bad magic)")
            try:
                reader = self._indexed_reader(f)
                if reader is not None:
                    self._read_indexed(f, reader)
                    complete = True
                else:
                    complete = self._read_stream(f)
                return self._result(complete)
            except (NotMcapError, OSError):
                raise
            except Exception as e:  # mcap errors, bad compression, indexes that do not fit
                raise NotMcapError(f"{self.path}: damaged MCAP file ({type(e).__name__}: {e})") from None

    # -- which way
    def _indexed_reader(self, f: BinaryIO) -> Any:
        """A ``SeekingReader`` of a finished file whose summary indexes its messages, else None."""
        from mcap.reader import make_reader

        f.seek(-len(MAGIC), io.SEEK_END)
        if f.tell() < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
            return None  # no closing magic: the writer did not finish
        f.seek(0)
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except Exception:
            return None  # read it from the start, where a damage shows as such
        if summary is None or not summary.channels:
            return None
        stats = summary.statistics
        if not summary.chunk_indexes and (stats is None or stats.message_count):
            return None  # messages outside chunks: not indexed
        if any(not ci.message_index_offsets for ci in summary.chunk_indexes):
            return None  # a chunk without message indexes
        return reader

    # -- complete file: through the summary
    def _read_indexed(self, f: BinaryIO, reader: Any) -> None:
        from mcap.records import Chunk

        summary = reader.get_summary()  # cached by the reader
        for sid, s in summary.schemas.items():
            self._on_schema(sid, s.name, s.encoding, s.data)
        for ch in summary.channels.values():
            self._on_channel(ch)
        counts = summary.statistics.channel_message_counts if summary.statistics is not None else {}
        if self.want_messages:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                self._times(ci.message_start_time, ci.message_end_time)
                wanted = [cid for cid in ci.message_index_offsets if self._wanted(cid)]
                if not wanted:
                    continue
                index = {cid: self._message_index(f, ci.message_index_offsets[cid], cid) for cid in wanted}
                chunk = self._record_at(f, ci.chunk_start_offset)
                if not isinstance(chunk, Chunk):
                    raise NotMcapError(f"{self.path}: a chunk index does not point at a chunk")
                self._chunk(_decompress(chunk), index, gaps=False)
            for cid, c in self.channels.items():
                if not self._wanted(cid):
                    c.count = int(counts.get(cid, 0))
        for m in reader.iter_metadata():
            self.metadata[m.name] = dict(m.metadata)
        for a in reader.iter_attachments():
            self.attachments[a.name] = bytes(a.data)
            self.att_types[a.name] = a.media_type

    def _wanted(self, cid: int) -> bool:
        """Whether the messages of channel ``cid`` are read (not only counted)."""
        c = self.channels.get(cid)
        if c is None:
            return False
        return (cid == self.tick_cid and self.want_ticks) or c.message_encoding == "json"

    @staticmethod
    def _record_at(f: BinaryIO, offset: int) -> Any:
        from mcap.stream_reader import StreamReader

        f.seek(offset)
        return next(StreamReader(f, skip_magic=True, emit_chunks=True).records)

    def _message_index(self, f: BinaryIO, offset: int, cid: int) -> np.ndarray:
        """The message offsets of the ``MessageIndex`` record at ``offset``, read in one numpy step.

        The record as the MCAP specification lays it out: opcode (u8), record length (u64), then
        ``channel_id`` (u16) and the records' byte length (u32) followed by ``(log_time, offset)``
        u64 pairs. (mcap's own ``MessageIndex.read`` takes ~1 us per message in Python: a second of
        a 10 kHz run's 400 000 ticks.)
        """
        f.seek(offset)
        head = f.read(9 + 6)
        if len(head) < 15 or head[0] != Opcode.MESSAGE_INDEX:
            raise NotMcapError(f"{self.path}: the chunk index does not point at the message index of channel {cid}")
        length = int.from_bytes(head[1:9], "little")
        channel = int.from_bytes(head[9:11], "little")
        n_bytes = int.from_bytes(head[11:15], "little")
        if channel != cid or n_bytes % 16 or 6 + n_bytes > length:
            raise NotMcapError(f"{self.path}: the chunk index does not point at the message index of channel {cid}")
        body = f.read(n_bytes)
        if len(body) != n_bytes:
            raise NotMcapError(f"{self.path}: the message index of channel {cid} is cut short")
        return np.frombuffer(body, "<u8").reshape(-1, 2)[:, 1].astype(np.int64)

    # -- unfinished file: from the start
    def _read_stream(self, f: BinaryIO) -> bool:
        """Read records from the start up to the end or the last complete one; True if the footer is there."""
        from mcap.exceptions import RecordLengthLimitExceeded
        from mcap.records import Attachment, Channel, Chunk, Footer, Message, MessageIndex, Metadata, Schema
        from mcap.stream_reader import StreamReader

        size = os.fstat(f.fileno()).st_size
        f.seek(0)
        records = StreamReader(f, skip_magic=False, emit_chunks=True).records
        chunk: Any = None
        index: dict[int, np.ndarray] = {}
        footer = False
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except (RecordLengthLimitExceeded, OverflowError):
                footer = False
                break  # a chunk its writer had not finished: a length of it not written yet (all ones)
            except Exception:
                if f.tell() >= size:
                    footer = False
                    break  # truncated: the last record is incomplete
                raise
            if isinstance(rec, MessageIndex) and chunk is not None:
                index[rec.channel_id] = _offsets(rec.records)
                continue
            if chunk is not None:
                self._stream_chunk(chunk, index)
                chunk, index = None, {}
            if isinstance(rec, Chunk):
                chunk = rec
            elif isinstance(rec, Schema):
                self._on_schema(rec.id, rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                self._on_channel(rec)
            elif isinstance(rec, Message):
                if self.want_messages:
                    self._on_message(rec)
            elif isinstance(rec, Metadata):
                self.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                self.attachments[rec.name] = bytes(rec.data)
                self.att_types[rec.name] = rec.media_type
            elif isinstance(rec, Footer):
                footer = True
        if chunk is not None:
            self._stream_chunk(chunk, index)  # its message indexes may be cut off: the gaps cover that
        return footer

    def _stream_chunk(self, chunk: Any, index: dict[int, np.ndarray]) -> None:
        if self.want_messages:
            self._times(chunk.message_start_time, chunk.message_end_time)
            self._chunk(_decompress(chunk), index, gaps=True)

    # -- records
    def _on_schema(self, sid: int, name: str, encoding: str, data: bytes) -> None:
        self.schemas.setdefault(sid, (name, encoding, bytes(data)))

    def _on_channel(self, ch: Any) -> None:
        if ch.id in self.channels:
            return
        sname, senc, sdata = self.schemas.get(ch.schema_id, ("", "", b""))
        self.channels[ch.id] = ChannelInfo(ch.id, ch.topic, ch.message_encoding, sname, senc, sdata)
        if ch.topic == self.topic and self.tick_cid is None and senc == "ros2msg" and ch.message_encoding == "cdr":
            self.tick_cid = ch.id
            self.width = sum(f.size for f in parse_schema(sdata.decode()))
            self.tick_dtype = tick_record(self.width)

    def _on_message(self, msg: Any) -> None:
        """One message parsed by mcap (outside chunks, or not covered by a message index)."""
        c = self.channels.get(msg.channel_id)
        if c is None:
            return
        c.count += 1
        self._times(msg.log_time, msg.log_time)
        if msg.channel_id == self.tick_cid:
            if self.want_ticks:
                data = bytes(msg.data)
                self._check_tick_size(len(data) - len(CDR_HEADER))
                if data[: len(CDR_HEADER)] != CDR_HEADER:
                    raise NotMcapError(f"{self.path}: tick payload is not little-endian CDR")
                self.tick_blocks.append(np.frombuffer(data, "<f8", offset=len(CDR_HEADER))[:, None])
        elif c.message_encoding == "json":
            self.json_msgs.setdefault(msg.channel_id, []).append((msg.log_time, bytes(msg.data)))

    def _check_tick_size(self, nbytes: int) -> None:
        if nbytes != 8 * self.width:
            raise NotMcapError(f"{self.path}: tick payload size does not match the schema ({self.width} doubles)")

    def _times(self, lo: int, hi: int) -> None:
        self.tmin = lo if self.tmin is None else min(self.tmin, lo)
        self.tmax = hi if self.tmax is None else max(self.tmax, hi)

    # -- chunk content
    def _chunk(self, raw: bytes, index: dict[int, np.ndarray], gaps: bool) -> None:
        """The messages of one decompressed chunk.

        ``index``: channel id -> offsets of its messages in this chunk (from its message index).
        With ``gaps`` the records not covered by an index entry (schemas,
        channels, messages of a channel without index) are parsed too.
        """
        u8 = np.frombuffer(raw, np.uint8)
        if gaps:
            self._gaps(raw, u8, index)
        bio = None
        for cid, o in index.items():
            c = self.channels.get(cid)
            if c is None:
                continue
            if cid == self.tick_cid:
                self._indexed_ticks(u8, o)
            elif c.message_encoding == "json":
                from mcap.records import Message
                from mcap.stream_reader import StreamReader

                bio = bio or io.BytesIO(raw)
                for off in o.tolist():
                    bio.seek(off)
                    msg = next(StreamReader(bio, skip_magic=True).records)
                    if not isinstance(msg, Message) or msg.channel_id != cid:
                        raise NotMcapError(f"{self.path}: a message index of channel {cid} does not fit its chunk")
                    c.count += 1
                    self.json_msgs.setdefault(cid, []).append((msg.log_time, bytes(msg.data)))
            else:
                c.count += len(o)

    def _gaps(self, raw: bytes, u8: np.ndarray, index: dict[int, np.ndarray]) -> None:
        """Parse the records between the indexed messages of a chunk."""
        from mcap.exceptions import EndOfFile
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        if index:
            o = np.sort(np.concatenate(list(index.values())))
        else:
            o = np.zeros(0, np.int64)
        if len(o) and (o[0] < 0 or o[-1] > len(raw) - _HEAD.itemsize):
            raise NotMcapError(f"{self.path}: a message index points outside its chunk")
        head = sliding_window_view(u8, _HEAD.itemsize)[o].view(_HEAD)[:, 0] if len(o) else np.zeros(0, _HEAD)
        ends = o + _HEAD.itemsize + head["len"].astype(np.int64)
        if len(o) and (ends[-1] > len(raw) or np.any(ends[:-1] > o[1:]) or np.any(head["op"] != _OP_MESSAGE)):
            raise NotMcapError(f"{self.path}: the message indexes do not fit their chunk")
        starts = np.concatenate([[0], ends])
        stops = np.concatenate([o, [len(raw)]])
        keep = starts < stops
        for a, b in zip(starts[keep].tolist(), stops[keep].tolist()):
            bio = io.BytesIO(raw[a:b])
            records = StreamReader(bio, skip_magic=True).records
            while True:
                try:
                    rec = next(records)
                except EndOfFile:
                    if bio.tell() != b - a:
                        raise
                    break
                if isinstance(rec, Schema):
                    self._on_schema(rec.id, rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    self._on_channel(rec)
                elif isinstance(rec, Message):
                    self._on_message(rec)

    def _indexed_ticks(self, u8: np.ndarray, o: np.ndarray) -> None:
        """Tick messages at offsets ``o`` of their message index: one numpy gather."""
        c = self.channels[self.tick_cid]  # type: ignore[index]
        n = len(o)
        if n == 0:
            return
        c.count += n
        if not self.want_ticks:
            return
        dt = self.tick_dtype
        assert dt is not None
        if o.min() < 0 or o.max() > len(u8) - _HEAD.itemsize:
            raise NotMcapError(f"{self.path}: a tick message index points outside its chunk")
        head = sliding_window_view(u8, _HEAD.itemsize)[o].view(_HEAD)[:, 0]
        if np.any(head["op"] != _OP_MESSAGE):
            raise NotMcapError(f"{self.path}: the tick message index does not fit its chunk")
        data_len = head["len"].astype(np.int64) - (_MESSAGE_HEAD_SIZE - _HEAD.itemsize)
        bad = data_len != len(CDR_HEADER) + 8 * self.width
        if np.any(bad):
            self._check_tick_size(int(data_len[bad][0]) - len(CDR_HEADER))
        if o.max() > len(u8) - dt.itemsize:
            raise NotMcapError(f"{self.path}: a tick message runs past the end of its chunk")
        rec = sliding_window_view(u8, dt.itemsize)[o].view(dt)[:, 0]
        if np.any(rec["ch"] != self.tick_cid):
            raise NotMcapError(f"{self.path}: the tick message index points at another channel")
        if np.any(rec["cdr"] != CDR_LE):
            raise NotMcapError(f"{self.path}: tick payload is not little-endian CDR")
        self.tick_blocks.append(np.ascontiguousarray(rec["v"].T))  # transposed while the chunk is in cache

    # -- result
    def _result(self, complete: bool) -> LogContents:
        fields: list[Field] = []
        arrays: dict[str, np.ndarray] = {}
        if self.tick_cid is not None:
            fields = parse_schema(self.channels[self.tick_cid].schema.decode())
            meta_f = self.metadata.get("fields", {})
            for i, f in enumerate(fields):
                if f.name in meta_f:
                    try:
                        d = json.loads(meta_f[f.name])
                        fields[i] = Field(f.name, f.size, str(d.get("unit", f.unit)),
                                          str(d.get("description", f.description)))
                    except (ValueError, TypeError):
                        pass
            if self.want_ticks:
                # (width, N): each scalar field is a contiguous row
                cols = np.concatenate(self.tick_blocks, axis=1) if self.tick_blocks else np.zeros((self.width, 0))
                col = 0
                for f in fields:
                    if f.size == 1:
                        arrays[f.name] = cols[col]
                    else:
                        arrays[f.name] = np.ascontiguousarray(cols[col : col + f.size].T)
                    col += f.size
        jsons = {
            self.channels[ch].topic: [(lt * 1e-9, json.loads(b)) for lt, b in msgs]
            for ch, msgs in self.json_msgs.items()
        }
        return LogContents(self.path, complete, self.channels, fields, arrays, jsons, self.metadata,
                           self.attachments, self.att_types, self.tmin, self.tmax)
