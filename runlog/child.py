"""The writer process of the run log: frames from a pipe in, an MCAP file out.

:class:`runlog.writer.McapLogger` starts this file as a script::

    python -c BOOT .../runlog/child.py --writer-child OUT_FD

(``BOOT`` runs it with :func:`runpy.run_path`), so the process imports this
file, numpy, the ``mcap`` package's record classes and the chunk codec (lz4
or zstandard) and nothing else: no package ``__init__`` of this project. It
reads the frames that the logger writes into its standard input, writes the
file (:class:`McapFile`) and finishes it when the pipe reaches end of file,
whatever ended the logging process.

Why its own writer: the compiled loop makes a tick in 2-3 us and logs every
tick. The pure-Python ``mcap`` writer adds one message in about 5 us, and
foxglove-sdk's Rust writer in about 2.3 us from Python (``Channel.log``, one
call per message; measured), so either writer set the pace of a headless
loop with logging on. :class:`McapFile` builds a block of tick rows as MCAP
Message records with numpy and compresses the chunk as a stream: ~0.7 us a
row with lz4, ~0.1 us uncompressed. The file is standard MCAP
(``runlog.reader`` and ``mcap.reader`` read it); message ``sequence``
numbers count from 1.

Wire format
-----------
A frame is ``<kind u32><length u32>`` (little-endian, :data:`FRAME`) and
``length`` bytes of payload. The first frame is :data:`K_CONFIG`. A
:data:`K_TICKS` payload is ``n`` rows of ``width`` little-endian float64 (the
tick values, nothing else); the child prepends :data:`CDR_HEADER` to each row
to make the CDR message. The logger builds the frames (``runlog.writer``);
this module defines their layout because it is the one module the writer
process loads.

The process
-----------
* ignores SIGINT (and SIGTSTP): Ctrl-C is for the logging process, which
  then closes the log; it also runs in its own process group;
* runs at SCHED_IDLE, else nice 19 (:func:`lower_priority`), and gets the normal policy
  back when the log is closed (:func:`normal_priority`, where the system allows it);
* reads the pipe non-blocking and sleeps when it is empty
  (:class:`FrameReader`), 5 ms or the log's ``poll_s`` (a headless loop's
  0.5 ms): a reader blocked in ``read`` is woken by every write, which cost
  the parent 15-100 us per ``os.write`` on a VM;
* writes, last, the ``end`` metadata: how the log ended (``closed``,
  ``exception``, ``atexit``, ``interrupted``, or ``eof`` when the pipe closed
  without a goodbye), ``ticks_written``, ``writer_seconds`` (life time of the
  process) and ``write_seconds`` (time spent logging ticks, chunk
  compression and file writes included).
"""
from __future__ import annotations

import json
import os
import signal
import struct
import sys
import time
import zlib
from typing import Any

import numpy as np

__all__ = [
    "FRAME", "JSON_HEAD", "CDR_HEADER", "CDR_LE", "MAGIC", "MESSAGE_HEAD", "tick_record",
    "K_CONFIG", "K_TICKS", "K_CHANNEL", "K_JSON", "K_ATTACH", "K_META", "K_END",
    "FrameReader", "McapFile", "compressor", "lower_priority", "software_metadata", "child_main", "write_file",
    "spare_main",
]

# --------------------------------------------------------------------------- wire format
FRAME = struct.Struct("<II")  # kind, payload length [bytes]
K_CONFIG, K_TICKS, K_CHANNEL, K_JSON, K_ATTACH, K_META, K_END = range(1, 8)
JSON_HEAD = struct.Struct("<HQ")  # channel key, log_time [ns]
CDR_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0


class FrameReader:
    """Frames from the pipe, read without ever being woken by the parent.

    A reader blocked in ``read`` makes every ``os.write`` of the parent wake
    it: on a VM that costs the parent 15-100 us per write and invites the
    scheduler to run the writer on the parent's CPU. So the pipe is read
    non-blocking, and when it is empty the child sleeps ``poll`` seconds. A
    full pipe still wakes a blocked parent as soon as the child reads.

    It reads at most 64 KiB (about one batch) at a time: after a 1 MiB read
    the child spent ~20 ms writing those ticks before it read again, and a
    parent that had filled the pipe meanwhile waited that long.

    Parameters
    ----------
    fd : int
        Read end of the pipe.
    poll : float
        Sleep when the pipe is empty [s].
    """

    def __init__(self, fd: int, poll: float = 0.005) -> None:
        self.fd = fd
        self.poll = poll
        self.buf = bytearray()
        self.pos = 0
        self.eof = False
        os.set_blocking(fd, False)

    def next(self) -> tuple[int, bytes] | None:
        """The next complete frame ``(kind, payload)``.

        Returns
        -------
        tuple of (int, bytes) or None
            None at end of file; a partial last frame (the parent died in
            the middle of a write) is dropped.
        """
        while True:
            avail = len(self.buf) - self.pos
            if avail >= FRAME.size:
                kind, ln = FRAME.unpack_from(self.buf, self.pos)
                if avail - FRAME.size >= ln:
                    a = self.pos + FRAME.size
                    body = bytes(self.buf[a : a + ln])
                    self.pos = a + ln
                    return kind, body
            if self.eof:
                return None
            if self.pos:
                del self.buf[: self.pos]
                self.pos = 0
            try:
                data = os.read(self.fd, 1 << 16)
            except BlockingIOError:
                time.sleep(self.poll)
                continue
            if not data:
                self.eof = True
            else:
                self.buf += data


#: the writer builds and compresses at most this many tick rows between two offers of its core to
#: anything else that is runnable (sched_yield; ~0.1 ms of work): a core taken from a paced loop or a
#: HIL target is given back within that, not at the next scheduler tick (milliseconds: at SCHED_IDLE
#: a slice runs until the tick)
YIELD_ROWS = 128
_yield = getattr(os, "sched_yield", lambda: None)

MAGIC = b"\x89MCAP0\r\n"
#: the head of a Message record (MCAP specification: opcode 0x05, record length, channel_id, sequence,
#: log_time, publish_time), then the message data; packed, 31 bytes (the reader parses the same layout)
MESSAGE_HEAD = [("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("lt", "<u8"), ("pt", "<u8")]
_MESSAGE_HEAD = np.dtype(MESSAGE_HEAD)
CDR_LE = int.from_bytes(CDR_HEADER, "little")  # the CDR header read as one little-endian u32


def tick_record(width: int) -> np.dtype:
    """A Message record whose data is a CDR tick of ``width`` float64 (packed: no padding)."""
    return np.dtype(MESSAGE_HEAD + [("cdr", "<u4"), ("v", "<f8", (width,))])


_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode 0x06, record length, message start/end time, uncompressed size, crc
_INDEX_HEAD = struct.Struct("<BQHI")    # opcode 0x07, record length, channel id, byte length of the entries
_U32, _U64 = struct.Struct("<I"), struct.Struct("<Q")


def _record(rec: Any) -> bytes:
    """The bytes of one ``mcap.records`` record (the low-rate ones: header, schema, summary...)."""
    from mcap.data_stream import RecordBuilder

    b = RecordBuilder()
    rec.write(b)
    return b.end()


def compressor(name: str) -> tuple[str, Any]:
    """The chunk compression as the file names it and a factory of streaming compressors.

    ``"lz4"`` (LZ4 frame) and ``"zstd"`` (Zstandard frame) are what MCAP readers decompress;
    ``"none"`` is written ``""``. A codec that is not importable falls back to ``""``.

    Returns
    -------
    tuple of (str, callable or None)
        The ``compression`` field of the chunks, and a function returning ``(c, head)``: an object
        with ``compress(bytes) -> bytes`` and ``flush() -> bytes``, and the bytes that start its
        frame (None: uncompressed).
    """
    if name == "lz4":
        try:
            import lz4.frame
        except ImportError:
            return "", None

        def make_lz4():
            c = lz4.frame.LZ4FrameCompressor()
            return c, c.begin()

        return "lz4", make_lz4
    if name == "zstd":
        try:
            import zstandard
        except ImportError:
            return "", None
        z = zstandard.ZstdCompressor()
        return "zstd", lambda: (z.compressobj(), b"")
    if name == "none":
        return "", None
    raise ValueError(f"unknown compression {name!r}")


class McapFile:
    """An MCAP file written to a file descriptor: chunked, indexed, with a summary.

    The tick rows are built as MCAP Message records with numpy, a block of rows at a time, and
    compressed as they come (a streaming LZ4 or Zstandard frame per chunk), so a row costs well
    under a microsecond; foxglove-sdk's ``Channel.log`` took ~2.3 us per message from Python, and the
    writer process then set the pace of a headless loop that logs every tick. The records follow the
    MCAP specification (https://mcap.dev/spec); the low-rate ones (header, schemas, channels,
    attachments, metadata, the summary) are serialized by the ``mcap`` package's
    :mod:`mcap.records`. Each chunk is written with its message indexes in one system call, so a file
    cut short (the writer killed) ends after its last whole chunk, attachment or metadata record.

    Parameters
    ----------
    fd : int
        File descriptor, open for writing at offset 0.
    compression : {"lz4", "zstd", "none"}
        Chunk compression.
    chunk_size : int
        Uncompressed size at which a chunk is closed [bytes].
    library : str
        The header's ``library`` field.

    Notes
    -----
    Schema and channel ids count from 1, and so does each channel's message ``sequence``
    (mod 2**32). Schema and Channel records go into the chunk that holds the first message after
    them and are repeated in the summary, as the ``mcap`` package's writer does.
    """

    def __init__(self, fd: int, compression: str = "lz4", chunk_size: int = 1 << 20,
                 library: str = "rtht-rig runlog") -> None:
        from mcap.records import Header

        self.fd = fd
        self.pos = 0  # bytes written [bytes]
        self.compression, self._compressor = compressor(compression)
        self.chunk_size = max(1, int(chunk_size))
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self.channel_message_counts: dict[int, int] = {}   # also each channel's last sequence number
        self._chunk_indexes: list[Any] = []
        self._attachment_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._tick_blocks: dict[int, np.ndarray] = {}
        self.seconds = 0.0  # time spent adding tick rows, compression and file writes included [s]
        self._new_chunk()
        self._write(MAGIC, _record(Header(profile="", library=library)))

    # -- the file --------------------------------------------------------------
    def _write(self, *parts: bytes) -> None:
        views = [memoryview(p).cast("B") for p in parts if len(p)]
        while views:
            done = os.writev(self.fd, views)
            self.pos += done
            while views and done >= len(views[0]):
                done -= len(views.pop(0))
            if done:
                views[0] = views[0][done:]

    # -- the open chunk --------------------------------------------------------
    def _new_chunk(self) -> None:
        self._c_out: list[bytes] = []
        self._c_size = 0
        self._c_crc = 0
        self._c_t0, self._c_t1 = -1, 0
        self._c_index: dict[int, list[np.ndarray]] = {}
        self._c_comp = None
        if self._compressor is not None:
            self._c_comp, head = self._compressor()
            self._c_out.append(head)

    def _append(self, data: bytes) -> None:
        self._c_crc = zlib.crc32(data, self._c_crc)
        self._c_size += len(data)
        if self._c_comp is None:
            self._c_out.append(data)
        else:
            out = self._c_comp.compress(data)
            if out:
                self._c_out.append(out)

    def _close_chunk(self) -> None:
        """Write the open chunk and its message indexes (one system call); start a new chunk."""
        from mcap.records import ChunkIndex

        if self._c_size == 0:
            return
        if self._c_comp is not None:
            self._c_out.append(self._c_comp.flush())
        data = b"".join(self._c_out)
        name = self.compression.encode()
        t0, t1 = max(self._c_t0, 0), self._c_t1
        c_size, c_crc, c_index = self._c_size, self._c_crc, self._c_index
        self._new_chunk()            # before the write: a failed write (a full disk) leaves no flushed compressor
        length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data)
        head = (_CHUNK_HEAD.pack(0x06, length, t0, t1, c_size, c_crc)
                + _U32.pack(len(name)) + name + _U64.pack(len(data)))
        start = self.pos
        chunk_length = len(head) + len(data)
        parts, offsets, at = [head, data], {}, start + chunk_length
        for cid in sorted(c_index):
            entries = np.concatenate(c_index[cid]).astype("<u8", copy=False)
            rec = _INDEX_HEAD.pack(0x07, 2 + 4 + entries.nbytes, cid, entries.nbytes) + entries.tobytes()
            offsets[cid] = at
            at += len(rec)
            parts.append(rec)
        self._write(*parts)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t0, message_end_time=t1, chunk_start_offset=start, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=at - start - chunk_length,
            compression=self.compression, compressed_size=len(data), uncompressed_size=c_size))

    def _counted(self, cid: int, n: int, t0: int, t1: int) -> int:
        """Count ``n`` messages of channel ``cid`` between log times ``t0`` and ``t1``; the first sequence."""
        seq = self.channel_message_counts[cid]
        self.channel_message_counts[cid] = seq + n
        if self._c_t0 < 0 or t0 < self._c_t0:
            self._c_t0 = t0
        if t1 > self._c_t1:
            self._c_t1 = t1
        return seq + 1

    # -- records ---------------------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema; its id."""
        from mcap.records import Schema

        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(s)
        self._append(_record(s))
        return s.id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """Register a channel; its id."""
        from mcap.records import Channel

        c = Channel(id=len(self._channels) + 1, schema_id=schema_id, topic=topic,
                    message_encoding=message_encoding, metadata={})
        self._channels.append(c)
        self.channel_message_counts[c.id] = 0
        self._append(_record(c))
        return c.id

    def add_message(self, cid: int, log_time: int, data: bytes) -> None:
        """One message of channel ``cid`` (``publish_time = log_time`` [ns])."""
        seq = self._counted(cid, 1, log_time, log_time) & 0xFFFFFFFF
        off = self._c_size
        head = np.array((0x05, _MESSAGE_HEAD.itemsize - 9 + len(data), cid, seq, log_time, log_time), _MESSAGE_HEAD)
        self._append(head.tobytes() + data)
        self._c_index.setdefault(cid, []).append(np.array([[log_time, off]], np.uint64))
        if self._c_size >= self.chunk_size:
            self._close_chunk()

    def _tick_block(self, cid: int, width: int) -> np.ndarray:
        block = self._tick_blocks.get(cid)
        if block is None or block.dtype["v"].shape != (width,):
            dt = tick_record(width)
            block = np.zeros(YIELD_ROWS, dt)
            block["op"], block["len"], block["ch"], block["cdr"] = 0x05, dt.itemsize - 9, cid, CDR_LE
            self._tick_blocks[cid] = block
        return block

    def add_ticks(self, cid: int, rows: np.ndarray) -> int:
        """Tick rows as CDR messages of channel ``cid``, one per row; the number of rows.

        Parameters
        ----------
        cid : int
            The tick channel.
        rows : numpy.ndarray
            ``(n, width)`` float64. ``log_time = publish_time = round(t * 1e9)`` ns with ``t`` the
            first value of the row (0 for a non-finite or non-positive ``t``).
        """
        c0 = time.perf_counter()
        n = rows.shape[0]
        block = self._tick_block(cid, rows.shape[1])
        size = block.dtype.itemsize
        t = rows[:, 0]
        with np.errstate(invalid="ignore", over="ignore"):
            lt = np.where(np.isfinite(t) & (t > 0), np.rint(t * 1e9), 0.0)
        lt = np.minimum(lt, 1.8e19).astype(np.uint64)
        i = 0
        while i < n:
            room = self.chunk_size - self._c_size
            k = min(YIELD_ROWS, n - i, max(1, -(-room // size)))
            b = block[:k]
            times = lt[i : i + k]
            seq = self._counted(cid, k, int(times.min()), int(times.max()))
            b["seq"] = np.arange(seq, seq + k, dtype=np.uint64) & 0xFFFFFFFF
            b["lt"] = times
            b["pt"] = times
            b["v"] = rows[i : i + k]
            index = np.empty((k, 2), np.uint64)
            index[:, 0] = times
            index[:, 1] = np.arange(self._c_size, self._c_size + k * size, size, dtype=np.uint64)
            self._c_index.setdefault(cid, []).append(index)
            self._append(b.tobytes())
            i += k
            if self._c_size >= self.chunk_size:
                self._close_chunk()
            _yield()
        self.seconds += time.perf_counter() - c0
        return n

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int = 0, create_time: int = 0) -> None:
        """An attachment record, written at once (outside the chunks)."""
        from mcap.records import Attachment, AttachmentIndex

        rec = _record(Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                                 data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=self.pos, length=len(rec), log_time=log_time, create_time=create_time, data_size=len(data),
            name=name, media_type=media_type))
        self._write(rec)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written at once (outside the chunks)."""
        from mcap.records import Metadata, MetadataIndex

        rec = _record(Metadata(name=name, metadata={str(k): str(v) for k, v in data.items()}))
        self._metadata_indexes.append(MetadataIndex(offset=self.pos, length=len(rec), name=name))
        self._write(rec)

    def finish(self) -> None:
        """The last chunk, the data end, the summary (with its offsets and CRC), the footer, the magic."""
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self._close_chunk()
        self._write(_record(DataEnd(data_section_crc=0)))
        timed = [c for c in self._chunk_indexes if c.message_index_offsets]    # the chunks that hold messages
        start = self.pos
        groups: list[tuple[int, list[bytes]]] = [
            (Opcode.SCHEMA, [_record(s) for s in self._schemas]),
            (Opcode.CHANNEL, [_record(c) for c in self._channels]),
            (Opcode.STATISTICS, [_record(Statistics(
                message_count=sum(self.channel_message_counts.values()), schema_count=len(self._schemas),
                channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
                metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
                message_start_time=min((c.message_start_time for c in timed), default=0),
                message_end_time=max((c.message_end_time for c in timed), default=0),
                channel_message_counts=dict(self.channel_message_counts)))]),
            (Opcode.CHUNK_INDEX, [_record(c) for c in self._chunk_indexes]),
            (Opcode.ATTACHMENT_INDEX, [_record(a) for a in self._attachment_indexes]),
            (Opcode.METADATA_INDEX, [_record(m) for m in self._metadata_indexes]),
        ]
        summary, offsets, at = [], [], start
        for opcode, recs in groups:
            n = sum(len(r) for r in recs)
            if n:
                offsets.append(_record(SummaryOffset(group_opcode=opcode, group_start=at, group_length=n)))
                summary += recs
                at += n
        offset_start = at
        body = b"".join(summary + offsets)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, start, offset_start), zlib.crc32(body))
        self._write(body, _record(Footer(summary_start=start, summary_offset_start=offset_start, summary_crc=crc)),
                    MAGIC)


def lower_priority() -> None:
    """Make the writer yield the CPU to everything else (the paced loop above all).

    Compressing a chunk costs the writer 4.5-9 ms of CPU; on a 2-core machine
    that also runs ``rig serve`` it would otherwise take a core from the loop
    or the emulator for that long. SCHED_IDLE (Linux) runs it only on a core
    that nothing else wants; elsewhere nice 19. If the writer starves, the
    pipe fills and the parent's ``os.write`` waits, which frees the CPU for it:
    nothing is lost.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return
    except (AttributeError, OSError):
        pass
    try:
        os.nice(19)
    except (AttributeError, OSError):
        pass


def normal_priority(pid: int = 0) -> bool:
    """Give process ``pid`` (0: this one) the normal scheduling policy back; True if it took.

    The logging process calls it on its writer when it closes the log: the test is over, and a
    writer at SCHED_IDLE on a machine that other work keeps busy could otherwise wait for a free
    core for as long as that work runs, and the close with it. Leaving SCHED_IDLE takes
    CAP_SYS_NICE or a permissive RLIMIT_NICE; without them the writer finishes at its low priority.
    """
    try:
        if os.sched_getscheduler(pid) == os.SCHED_IDLE:
            os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, OSError):
        return False


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "unknown"


def software_metadata() -> dict[str, str]:
    """Versions of the software that wrote the log (the ``software`` metadata record)."""
    import platform

    mujoco = _version("mujoco")
    if mujoco == "unknown":
        mujoco = _version("mujoco-core")
    return {
        "rtht-rig": _version("rtht-rig"),
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "mujoco": mujoco,
        "numpy": np.__version__,
        "foxglove-sdk": _version("foxglove-sdk"),
        "mcap": _version("mcap"),
        "platform": platform.platform(),
    }


def child_main(out_fd: int, inp_fd: int = 0) -> int:
    """Run the writer: frames from ``inp_fd`` into an MCAP file on ``out_fd``.

    Parameters
    ----------
    out_fd : int
        The output file, opened for writing by the parent.
    inp_fd : int
        Read end of the pipe (standard input).

    Returns
    -------
    int
        Exit code: 0, or 1 when an error cut the stream short (the file is
        finished all the same, with ``writer_error`` in the ``end`` record).
    """
    _ignore_terminal_signals()
    lower_priority()
    code, _ = write_file(out_fd, FrameReader(inp_fd), ready_fd=1)
    return code


def _ignore_terminal_signals() -> None:
    """Ctrl-C (SIGINT) is for the logging process, which then closes the log; SIGTSTP likewise."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "SIGTSTP"):
        signal.signal(signal.SIGTSTP, signal.SIG_IGN)


def write_file(out_fd: int, inp: FrameReader, ready_fd: int, at_end: bool = False) -> tuple[int, bool]:
    """One log: frames from ``inp`` into an MCAP file on ``out_fd``, which it closes.

    Says ``R`` on ``ready_fd`` once the file is open. Reads until end of file of the pipe, or, with
    ``at_end``, until the log's end frame (a kept writer, which then serves the next log: the frames
    of the next log come after it on the same pipe). Returns ``(exit code, whether the pipe ended)``.
    """
    out: McapFile | None = None
    tick_cid, width = 0, 0
    end: dict[str, Any] | None = None
    error = ""
    io_error = ""          # an OSError of the loop or of finishing (a full disk): one line on stderr, no traceback
    unfinished = False     # finishing the file failed: no summary
    eof = False
    t0_ns = time.time_ns()
    try:
        frame = inp.next()
        if frame is None:
            eof = True
            raise EOFError("no configuration received")
        kind, body = frame
        if kind != K_CONFIG:
            raise ValueError("protocol error: the first frame is not the configuration")
        cfg = json.loads(body)
        # the parent opened (and truncated) the file, so that path errors surface there
        out = McapFile(out_fd, cfg["compression"], int(cfg["chunk_size"]))
        inp.poll = float(cfg.get("poll_s", inp.poll))     # this log's sleep on an empty pipe
        width = int(cfg["width"])
        tick_cid = out.add_channel(cfg["topic"], "cdr",
                                   out.add_schema(cfg["schema_name"], "ros2msg", cfg["schema"].encode()))
        try:
            os.write(ready_fd, b"R")  # ready: the parent may stop waiting
        except OSError:
            pass  # the parent did not wait
        if ready_fd == 1:
            os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
        json_cids: dict[int, int] = {}

        while True:
            frame = inp.next()
            if frame is None:
                eof = True
                break  # end of file; a partial last frame (parent died mid-write) is dropped
            kind, body = frame
            if kind == K_TICKS:
                rows = np.frombuffer(body, dtype="<f8")
                n = len(rows) // width
                out.add_ticks(tick_cid, rows[: n * width].reshape(n, width))
            elif kind == K_JSON:
                key, lt = JSON_HEAD.unpack_from(body)
                out.add_message(json_cids[key], lt, bytes(body[JSON_HEAD.size :]))
            elif kind == K_CHANNEL:
                c = json.loads(body)
                sid = out.add_schema(str(c["schema"].get("title", c["topic"])), "jsonschema",
                                     json.dumps(c["schema"]).encode())
                json_cids[c["key"]] = out.add_channel(c["topic"], "json", sid)
            elif kind == K_ATTACH:
                (hl,) = struct.unpack_from("<I", body)
                h = json.loads(body[4 : 4 + hl])
                out.add_attachment(h["name"], h["media_type"], bytes(body[4 + hl :]), log_time=0,
                                   create_time=h["create_time"])
            elif kind == K_META:
                m = json.loads(body)
                out.add_metadata(m["name"], m["data"])
            elif kind == K_END:
                end = json.loads(body)
                if at_end:
                    break
            else:
                raise ValueError(f"protocol error: unknown frame kind {kind}")
    except OSError as e:  # a system call failed (the file's write: a full disk, a lost mount): reported below
        error = io_error = f"{type(e).__name__}: {e}"
    except Exception as e:  # finish the file with what we have
        import traceback

        traceback.print_exc()
        error = f"{type(e).__name__}: {e}"
    finally:
        if out is not None:
            if end is None:
                end = {"status": "eof", "reason": error or "pipe closed without close(): the logging process ended"}
            end = {k: str(v) for k, v in end.items()}
            end["ticks_written"] = str(out.channel_message_counts.get(tick_cid, 0))
            end["writer_seconds"] = f"{(time.time_ns() - t0_ns) * 1e-9:.3f}"
            end["write_seconds"] = f"{out.seconds:.3f}"
            if error:
                end["writer_error"] = error
            try:
                try:
                    out.add_metadata("end", end)
                finally:
                    out.finish()
            except OSError as e:             # (the write that failed above fails again): the file stays cut short
                io_error = io_error or f"{type(e).__name__}: {e}"
                error = error or io_error
                unfinished = True
        if io_error:
            print(f"MCAP writer: {io_error}; the log ends at byte {out.pos if out is not None else 0}"
                  + (" without its summary (readable up to its last whole chunk)" if unfinished else ""),
                  file=sys.stderr, flush=True)
        os.close(out_fd)
    return (1 if error else 0), (eof or bool(error))


def spare_main() -> int:
    """A kept writer (``runlog.writer._Spare``): log after log, each file's descriptor from the socket.

    Standard output is a Unix socket to the logging process. For each log the descriptor comes over
    it (SCM_RIGHTS), ``R`` goes back once the file is open, and ``D`` with the exit code once the
    file is finished at the log's end frame. End of file of the socket before a descriptor came
    (the logging process ended, was killed, forked away from us, or let us go) is a quiet exit; end
    of file of the pipe mid-log finishes that file (``eof``) and exits, as any writer.
    """
    import socket

    _ignore_terminal_signals()
    import mcap.records  # noqa: F401 - what McapFile and the default codec import, loaded before the wait
    compressor("lz4")
    sock_fd = os.dup(1)
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)   # nothing printed can reach the socket
    sock = socket.socket(fileno=sock_fd)
    inp = FrameReader(0)
    while True:
        lower_priority()
        try:
            _, fds, _, _ = socket.recv_fds(sock, 1, 1)
        except OSError:
            fds = []
        if not fds:
            return 0
        code, gone = write_file(fds[0], inp, ready_fd=sock_fd, at_end=True)
        if gone:
            return code
        try:
            os.write(sock_fd, b"D" + bytes([code]))
        except OSError:
            return code


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--writer-child":
        code = spare_main() if sys.argv[2] == "spare" else child_main(int(sys.argv[2]))
        # the file is finished and its fd closed (raw writes, nothing buffered): skip the interpreter's
        # teardown, numpy's and every module's finalization (~40 ms here), which the parent's close() waits for
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    print("usage: runlog/child.py --writer-child OUT_FD|spare (started by runlog.McapLogger)", file=sys.stderr)
    sys.exit(2)
