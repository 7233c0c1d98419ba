"""The run logger, parent side: one MCAP file per run, written by a child process.

Why a child process
-------------------
The pure-Python ``mcap`` writer blocks for several milliseconds each time it
compresses and writes a 1 MiB chunk, and a writer *thread* does not help
because the GIL is held meanwhile. So :class:`McapLogger` only packs each
tick into a preallocated batch buffer and, every ``batch`` ticks, hands the
batch to a pipe with one ``os.write``. A child process (``runlog/child.py``
run as a script, so that it imports numpy and mcap only) reads the pipe and
writes the file through the public API of :class:`mcap.writer.Writer`.

The batch buffer
----------------
``batch`` rows of ``width`` float64 values: a C-contiguous numpy array of
shape ``(batch, width)``, the raw tick values and nothing else, preceded in
memory by the 8-byte frame header so that header and rows leave in one
``os.write``. :meth:`McapLogger.record` packs a row into it
(``struct.Struct.pack_into``, under a microsecond), :meth:`~McapLogger.record_array`
copies one float64 row, :meth:`~McapLogger.record_rows` takes an ``(n, width)``
block and hands it over with one ``os.writev`` per frame (at most 16 MiB).
The child adds the 4-byte CDR encapsulation header to each row.

Framing (parent -> child)
-------------------------
Frames are ``<kind u32><length u32>`` + payload; the layout constants live
in :mod:`runlog.child` (the only module the writer process loads). In order:
``K_CONFIG`` (JSON: topic, schema, width, compression, chunk size, the writer's poll),
``K_META`` for ``software`` (looked up once per process), ``fields`` and
``logger`` and the caller's records, ``K_ATTACH`` for the attachments, then
``K_TICKS`` batches, ``K_CHANNEL`` + ``K_JSON`` for low-rate JSON messages
(the pending ticks go first, so the file stays in time order) and ``K_END``
(how the log ended) from :meth:`McapLogger.close`.

The kept writer
---------------
A writer's start (a new interpreter importing numpy and the codec) took
0.10-0.16 s here, in every constructor. ``McapLogger(keep_writer=True)``
(the runner's runs when more follow in the process) writes through the
writer the previous such log of this process kept: that writer finished its
file at the end frame, said so, and waits on a Unix socket for the next file
descriptor (:class:`_Spare`).

What survives what
------------------
The child finishes the file (last chunk, summary, footer) when the pipe
reaches end of file. That happens on :meth:`McapLogger.close`, at interpreter
exit (``atexit``), when the parent dies of an exception, of Ctrl-C, and even
of ``SIGKILL`` (the kernel closes the parent's end of the pipe). The child
ignores ``SIGINT`` and runs in its own process group, so Ctrl-C in a terminal
never reaches it. SIGINT is blocked in the parent during a pipe write, so a
Ctrl-C never cuts a frame in two; a forked process closes its copy of the
pipe. What can be lost is what was never handed to the pipe: at most the last
``batch - 1`` ticks when the parent is killed with ``SIGKILL`` (or dies in C
code without running ``atexit``). :meth:`McapLogger.flush` bounds that at a
chosen moment.

Not thread-safe: record, event, message and flush belong to one thread.
"""
from __future__ import annotations

import array
import atexit
import collections
import dataclasses
import datetime as _dt
import functools
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

try:                              # POSIX: FIONREAD says when the writer has read the pipe empty
    import fcntl
    import termios
except ImportError:               # elsewhere a held backlog waits for close() (or its cap)
    fcntl = termios = None

import numpy as np

from runlog.child import (FRAME, JSON_HEAD, K_ATTACH, K_CHANNEL, K_CONFIG, K_END, K_JSON, K_META, K_TICKS, normal_priority,
                          software_metadata)
from runlog.fields import DEFAULT_SCHEMA_NAME, DEFAULT_TOPIC, Field, schema_text

__all__ = ["McapLogger", "McapWriterError", "HEADLESS_POLL_S"]

_CHILD = Path(__file__).resolve().with_name("child.py")
#: the ``software`` metadata, looked up once per process: it takes 30-100 ms (importlib.metadata), which
#: the writer process once spent while the loop's first ticks filled the pipe, and the loop waited
_software = functools.cache(software_metadata)
_MAX_FRAME = 1 << 24  # bytes of tick rows in one frame of record_rows()
#: the most bytes of messages a logger with ``hold_messages`` holds before it writes them
HOLD_MAX_BYTES = 64 << 10
#: the writer's sleep on an empty pipe for a headless loop [s] (``McapLogger(poll_s=...)``): that loop
#: makes a tick row (~250 bytes) every ~1 us, so the 1 MiB pipe is full ~5 ms after the writer last
#: read it, and with the default 5 ms sleep the loop waited on it (the numerical case on this project's
#: VM, each run against the bare step measured beside it, medians of 8 alternating runs: 1.40x with the
#: log at 5 ms, 1.08x at 0.5 ms, 1.00x without the log; 1.07x at 1 ms and 1.05x at 0.3 ms in another
#: round). Waking every 0.5 ms costs the writer's idle core ~1 % of its time.
HEADLESS_POLL_S = 0.0005
#: with a backlog held, a hand-over that finds the pipe empty offers it one write of at most this
#: many of the oldest held bytes (at 16-row blocks of a 10 kHz tick, up to 40 MB/s; the tick makes 2)
BACKLOG_OFFER_BYTES = 64 << 10
assert FRAME.size == 8  # the frame header takes the place of one float64 before row 0


class McapWriterError(RuntimeError):
    """The MCAP writer process is gone or failed."""


# --------------------------------------------------------------------------- JSON channels
def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    raise TypeError(f"object of type {type(o).__name__} is not JSON serializable")


def _finite(o: Any) -> Any:
    """Replace NaN/inf (invalid JSON, Foxglove would refuse the message) by None."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


#: compact JSON of plain values, NaN and infinity refused (one encoder: making one costs a few us a call)
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def _dumps(obj: Any) -> bytes:
    # plain JSON at once (the common case: 3-5 us instead of 3 times that); else a round trip
    # through json with a default hook so numpy values become plain Python, then scrub non-finite
    # floats (the same bytes either way)
    try:
        return _ENCODE(obj).encode()
    except (TypeError, ValueError):
        pass
    plain = json.loads(json.dumps(obj, default=_json_default))
    return json.dumps(_finite(plain), separators=(",", ":"), allow_nan=False).encode()


def _json_schema_of(obj: Any) -> dict:
    """A JSON schema inferred from a sample message (so Foxglove knows the fields)."""
    if isinstance(obj, bool):
        return {"type": "boolean"}
    if isinstance(obj, (int, float)):
        return {"type": "number"}
    if isinstance(obj, str):
        return {"type": "string"}
    if obj is None:              # undefined in the sample (a metric not reached): numbers when defined
        return {"type": "number", "description": "null when undefined"}
    if isinstance(obj, list):
        return {"type": "array", "items": _json_schema_of(obj[0]) if obj else {}}
    if isinstance(obj, dict):
        return {"type": "object", "properties": {k: _json_schema_of(v) for k, v in obj.items()}}
    return {}


_EVENT_SCHEMA = {
    "title": "rtht_rig.Event",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "event class, e.g. phase, violation, safety_stop"},
        "message": {"type": "string"},
        "t": {"type": "number", "description": "run time [s]"},
        "data": {"type": "object"},
    },
    "required": ["kind", "message"],
}


def _media_type(name: str) -> str:
    ext = name.rsplit(".", 1)[-1].lower() if "." in name else ""
    return {
        "toml": "application/toml",
        "xml": "application/xml",
        "mjcf": "application/xml",
        "json": "application/json",
        "txt": "text/plain",
        "md": "text/markdown",
        "csv": "text/csv",
        "png": "image/png",
        "stl": "model/stl",
        "obj": "model/obj",
    }.get(ext, "application/octet-stream")


# --------------------------------------------------------------------------- parent
def wait_exit(proc: subprocess.Popen, timeout: float) -> int:
    """``proc.wait(timeout)``, woken by the exit itself where the system says it (Linux: a pidfd).

    ``Popen.wait`` with a timeout polls, its sleeps doubling up to 50 ms: it returned 15 ms after the
    writer's exit here, in every close. Raises ``subprocess.TimeoutExpired`` as it does.
    """
    if proc.returncode is None and hasattr(os, "pidfd_open"):
        try:
            fd = os.pidfd_open(proc.pid)
        except OSError:                  # a kernel without pidfds (before Linux 5.3): Popen's own wait
            return proc.wait(timeout=timeout)
        try:
            exited, _, _ = select.select([fd], [], [], timeout)
        finally:
            os.close(fd)
        if not exited:
            raise subprocess.TimeoutExpired(proc.args, timeout)
    return proc.wait(timeout=timeout)


_LIVE: "weakref.WeakSet[McapLogger]" = weakref.WeakSet()


def _after_fork_in_child() -> None:
    # A forked child must not keep the pipe open (the writer would never see
    # EOF) and must not write into it; nor take its parent's kept writer.
    global _spare, _spare_lock
    for lg in list(_LIVE):
        lg._forget_after_fork()
    _spare_lock = threading.Lock()   # a fork may have caught another thread holding it
    s, _spare = _spare, None
    if s is not None:
        s.forget()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def _writer_process(arg: str, stdout: Any, pass_fds: tuple = ()) -> subprocess.Popen:
    """Start ``runlog/child.py --writer-child ARG`` with its frames' pipe as standard input.

    child.py runs as a script: the writer imports numpy and mcap only, whatever the package
    ``__init__`` files grow to import.
    """
    return subprocess.Popen(
        [sys.executable, "-c", _BOOT, str(_CHILD), "--writer-child", arg],
        env={**os.environ, **_CHILD_ENV},
        stdin=subprocess.PIPE,
        stdout=stdout,
        pass_fds=pass_fds,
        process_group=0,  # Ctrl-C in the terminal goes to the foreground group only
    )


class _Spare:
    """A writer process kept for the next log: booted (Python, numpy, the codec) and waiting for its file.

    A writer's start is a new interpreter importing numpy and the codec: ~0.14 s on this project's VM,
    which every headless run waited for in :class:`McapLogger`'s constructor (a study's runs are a
    second or less each). A writer started for ``McapLogger(keep_writer=True)`` serves one log after
    another: it waits in ``recvmsg`` on a Unix socket for the file descriptor of its next log
    (SCM_RIGHTS), says ready on the socket, writes the file from the frames of its standard input,
    finishes it at the log's end frame and says done (``D`` and its exit code), and waits again. The
    logger gives it back to this module when it closes (:func:`_put_back`), and the next logger takes
    it. It exits on end of file: of its socket before a file came (this process ends, is killed, or
    lets it go), or of its pipe mid-file (then it finishes the file first, as any writer).
    """

    def __init__(self) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self.proc = _writer_process("spare", stdout=theirs.fileno())
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        self.sock = ours
        self.owner = os.getpid()

    def hand(self, out_fd: int) -> bool:
        """Give the writer its next file; False when it is gone (then it is let go, and nothing was sent)."""
        if self.proc.poll() is not None:
            self.close()
            return False
        try:
            socket.send_fds(self.sock, [b"F"], [out_fd])
        except OSError:
            self.close()
            return False
        return True

    def close(self) -> None:
        """Let the writer go: it sees end of file and exits (finishing a file it has, first)."""
        _close_quietly(self.sock, self.proc.stdin)

    def reap(self, timeout: float = 5.0) -> None:
        """:meth:`close`, and wait for the exit (kill after ``timeout`` s)."""
        self.close()
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def forget(self) -> None:
        """In a forked child: close this process's copies only (the parent's writer stays the parent's)."""
        self.close()
        self.proc.returncode = 0     # not our child here: never wait for it nor warn about it


def _close_quietly(*files: Any) -> None:
    """Close each of ``files`` that is not None; an OSError closing one does not keep the others open."""
    for f in files:
        try:
            if f is not None:
                f.close()
        except OSError:
            pass


#: the kept writer of this process (:class:`_Spare`), idle, given back by the last ``McapLogger(keep_writer=True)``
_spare: _Spare | None = None
#: loggers may be made in several threads (a sweep's worker): one of them takes the kept writer
_spare_lock = threading.Lock()


def _take_spare() -> "_Spare | None":
    global _spare
    with _spare_lock:
        s, _spare = _spare, None
    if s is not None and s.owner != os.getpid():
        s.forget()
        s = None
    return s


def _kept_writer_for(out_fd: int) -> "_Spare | None":
    """The kept writer, handed ``out_fd``; a new one if there is none or it is gone; None if none starts."""
    s = _take_spare()
    if s is not None and s.hand(out_fd):
        return s
    try:
        s = _Spare()
    except OSError:
        return None
    return s if s.hand(out_fd) else None


def _put_back(s: _Spare) -> None:
    """A writer done with its log becomes this process's kept writer (or goes, if there is one already)."""
    global _spare
    with _spare_lock:
        if _spare is None and s.owner == os.getpid():
            _spare, s = s, None
    if s is not None:
        s.reap()


def _drop_spare() -> None:
    """Let this process's kept writer go, and reap it (at exit; a test that wants none)."""
    s = _take_spare()
    if s is not None:
        s.reap()


atexit.register(_drop_spare)

_BOOT = "import runpy, sys; f = sys.argv.pop(1); sys.argv[0] = f; runpy.run_path(f, run_name='__main__')"
#: the writer child's environment: no BLAS thread pool (it multiplies no matrices; OpenBLAS starting one
#: per core doubled the CPU of the child's start, ~0.1 s of it per run on a 2-core machine)
_CHILD_ENV = {k: "1" for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
_BLOCK_SIGINT = hasattr(signal, "pthread_sigmask")
#: a pipe write of at most this many bytes is atomic (POSIX: PIPE_BUF, at least 512; 4096 on Linux)
_PIPE_BUF = getattr(select, "PIPE_BUF", 512)
_SIGINT_SET = {signal.SIGINT}


class McapLogger:
    """Log one run to an MCAP file through a writer child process.

    Parameters
    ----------
    path : str or os.PathLike
        The file to write (created or truncated here, so path errors show at once).
    fields : sequence of Field
        Tick layout; the first field is the time ``t`` [s], a scalar.
    topic : str
        Tick channel.
    config_toml : str
        The run configuration, attached as ``config.toml`` when not empty.
    attachments : mapping of str to bytes, str or os.PathLike, optional
        More attachments: bytes, text (UTF-8) or a file to read.
    metadata : mapping of str to mapping, optional
        Metadata records (values are converted with ``str``).
    batch : int
        Ticks per pipe write (the rows of the batch buffer).
    compression : {"lz4", "zstd", "none"}
        Chunk compression (the child falls back to none when the codec is
        not importable).
    chunk_size : int
        Uncompressed chunk size at which the writer starts a new chunk [bytes].
    schema_name : str
        Name of the tick schema.
    wait_ready : bool
        Wait until the writer runs, so that its errors show in the constructor.
    ready_timeout : float
        How long to wait for it [s].
    backlog_max_bytes : int
        When the writer falls behind (the pipe is full), keep up to this many
        bytes here, in order, and hand them over as the pipe takes them,
        instead of waiting for the writer; beyond it, wait as with 0.
        0 (the default): every write waits until the pipe has taken it. A
        real-time loop sets it: on a machine whose cores the loop and a HIL
        target keep busy, a writer that yields to them falls behind, and a
        loop that waited for it would stall for milliseconds. What is held
        here is lost if this process is killed with SIGKILL (an exception,
        Ctrl-C or the interpreter's exit hand it over in :meth:`close`).
    hold_messages : bool
        Hold events and the other JSON messages until the next hand-over of
        ticks (a full batch, :meth:`record_rows`, :meth:`flush`, :meth:`close`,
        any other write), in order behind the ticks recorded before them,
        instead of a pipe write each (two: the pending ticks go first): a
        message then costs its JSON encoding, a few microseconds. A real-time
        loop sets it; written at once, an event cost a 10 kHz HIL host
        35-100 us on this project's VM, a third of a period to a whole one,
        and a drain of the driver's events several of them in a row. At most
        :data:`HOLD_MAX_BYTES` are held (then they are written). What is held
        is lost only if this process is killed with SIGKILL, as the backlog.
    keep_writer : bool
        Write through the writer process this process kept from its last
        such log, if any, and keep the writer when this log closes: it
        finishes the file, says so, and waits for the next (:class:`_Spare`).
        A writer's start (~0.14 s here: a new interpreter importing numpy and
        the codec) is then paid once per process, not once per log. For
        callers that log run after run in one process (a study's or a sweep's
        workers); never in real time. The file, and what survives what, are
        the same.
    poll_s : float
        How long the writer sleeps when the pipe is empty [s] (it reads the pipe
        non-blocking: :class:`runlog.child.FrameReader`). The default, 5 ms, wakes it
        rarely, for a real-time loop whose cores it shares. A headless loop fills
        the 1 MiB pipe in ~5 ms, and waited for a writer that slept: it sets
        :data:`HEADLESS_POLL_S`. In (0, 1].

    Attributes
    ----------
    width : int
        float64 values per tick, the sum of the field sizes.
    backlog_peak_bytes : int
        The most bytes held back at once (0 when the writer always kept up).

    Notes
    -----
    ``record(*values)`` takes one tick, the fields flattened in order;
    ``record_array(row)`` one float64 row of ``width``; ``record_rows(rows)``
    an ``(n, width)`` float64 block. See the module docstring for the design.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fields: Sequence[Field],
        *,
        topic: str = DEFAULT_TOPIC,
        config_toml: str = "",
        attachments: Mapping[str, bytes | str | os.PathLike] | None = None,
        metadata: Mapping[str, Mapping[str, Any]] | None = None,
        batch: int = 256,
        compression: str = "lz4",
        chunk_size: int = 1 << 20,
        schema_name: str = DEFAULT_SCHEMA_NAME,
        wait_ready: bool = True,
        ready_timeout: float = 30.0,
        backlog_max_bytes: int = 0,
        hold_messages: bool = False,
        keep_writer: bool = False,
        poll_s: float = 0.005,
    ) -> None:
        fields = list(fields)
        if not fields:
            raise ValueError("at least one field (t) is required")
        for f in fields:
            if not isinstance(f, Field):
                raise TypeError(f"fields must be Field instances, got {f!r}")
        names = [f.name for f in fields]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate field names: {dup}")
        if fields[0].size != 1:
            raise ValueError(f"the first field ({fields[0].name}) is the time and must be a scalar")
        width = sum(f.size for f in fields)
        if not isinstance(batch, int) or isinstance(batch, bool) or batch < 1:
            raise ValueError("batch must be an int >= 1")
        if batch * 8 * width > _MAX_FRAME:
            raise ValueError(f"batch * width * 8 must be at most {_MAX_FRAME} bytes")
        if compression not in ("lz4", "zstd", "none"):
            raise ValueError("compression must be 'lz4', 'zstd' or 'none'")
        if not isinstance(backlog_max_bytes, int) or isinstance(backlog_max_bytes, bool) or backlog_max_bytes < 0:
            raise ValueError(f"backlog_max_bytes must be an int >= 0, got {backlog_max_bytes!r}")
        if isinstance(poll_s, bool) or not isinstance(poll_s, (int, float)) or not 0 < poll_s <= 1:
            raise ValueError(f"poll_s must be a number of seconds in (0, 1], got {poll_s!r}")

        self._path = Path(path)
        self._fields = tuple(fields)
        self._topic = topic
        self.width = width
        self._closed = False
        self._fd = -1
        self._proc: subprocess.Popen | None = None
        self._json_keys: dict[str, int] = {}
        self._ticks_sent = 0
        self._backlog_max = backlog_max_bytes
        self._backlog: collections.deque[memoryview] = collections.deque()  # bytes the pipe did not take yet
        self._backlog_bytes = 0
        self.backlog_peak_bytes = 0
        self._unread = array.array("i", [0])  # FIONREAD's answer
        self._hold_messages = bool(hold_messages)
        self._held: list[bytes] = []  # frames held for the next write (hold_messages), in order
        self._held_bytes = 0

        # --- hot path state: one float64 array, [frame header][batch rows of width]
        self._batch = batch
        self._row_bytes = 8 * width
        self._raw = np.zeros(1 + batch * width, dtype="<f8")
        self._buffer = self._raw[1:].reshape(batch, width)  # C-contiguous (batch, width) view
        self._mv = memoryview(self._raw).cast("B")
        self._first = FRAME.size  # byte offset of row 0
        self._off = self._first  # byte offset of the next row
        self._end = self._first + batch * self._row_bytes
        self._pack_into = struct.Struct(f"<{width}d").pack_into

        # --- output file opened here so that path errors surface in the caller
        out_fd = os.open(self._path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._kept: _Spare | None = None  # the kept writer this log goes through (keep_writer)
        self._kept_ready = False  # its "R" is read (wait_ready)
        try:
            kept = _kept_writer_for(out_fd) if keep_writer and hasattr(socket, "send_fds") else None
            if kept is not None:
                self._kept, self._proc = kept, kept.proc
            else:   # stdout: one byte "ready", then closed
                self._proc = _writer_process(str(out_fd), stdout=subprocess.PIPE, pass_fds=(out_fd,))
        finally:
            os.close(out_fd)
        self._fd = self._proc.stdin.fileno()  # type: ignore[union-attr]
        try:
            fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except (OSError, AttributeError):
            pass  # best effort: unprivileged limit is /proc/sys/fs/pipe-max-size
        if backlog_max_bytes:
            os.set_blocking(self._fd, False)
        _LIVE.add(self)
        atexit.register(self._atexit)

        try:
            self._send_header(fields, topic, schema_name, compression, chunk_size, batch,
                              metadata, config_toml, attachments, float(poll_s))
            if wait_ready:
                self._wait_ready(ready_timeout)
        except BaseException:
            try:
                self.close(status="exception", reason="failed to open the log")
            except McapWriterError:
                pass
            raise

    def _wait_ready(self, timeout: float) -> None:
        if self._kept is not None:                 # its socket stays: "done" comes back on it
            got, _ = _recv_exactly(self._kept.sock, 1, timeout)
            ok = self._kept_ready = got == b"R"
            r = bool(got) or self._kept.proc.poll() is not None
        else:
            out = self._proc.stdout  # type: ignore[union-attr]
            try:
                r, _, _ = select.select([out], [], [], timeout)
                ok = bool(r) and os.read(out.fileno(), 1) == b"R"
            finally:
                out.close()
        if not ok:
            try:  # end of file on stdout: the writer is exiting; its exit code comes at once
                code = self._proc.wait(timeout=1.0) if r else self._proc.poll()  # type: ignore[union-attr]
            except subprocess.TimeoutExpired:
                code = None
            raise McapWriterError(
                f"the MCAP writer process for {self._path} did not start "
                + (f"(exit code {code}; see its stderr)" if code is not None else f"within {timeout} s")
            )

    def _send_header(self, fields, topic, schema_name, compression, chunk_size, batch,
                     metadata, config_toml, attachments, poll_s) -> None:
        # header frames (buffered in the pipe while the child starts)
        schema = schema_text(fields, schema_name)
        self._send(
            K_CONFIG,
            json.dumps(
                {
                    "topic": topic,
                    "schema_name": schema_name,
                    "schema": schema,
                    "width": self.width,
                    "compression": compression,
                    "chunk_size": int(chunk_size),
                    "poll_s": poll_s,
                }
            ).encode(),
        )
        now = time.time_ns()
        self._send_meta("software", _software())
        self._send_meta(
            "fields",
            {
                f.name: json.dumps({"size": f.size, "unit": f.unit, "description": f.description})
                for f in fields
            },
        )
        self._send_meta(
            "logger",
            {
                "topic": topic,
                "schema_name": schema_name,
                "width": str(self.width),
                "batch": str(batch),
                "compression": compression,
                "log_time": "run time t of each tick, in ns (t = 0 at the start of the run)",
                "wall_start_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
            },
        )
        for name, rec in (metadata or {}).items():
            self._send_meta(str(name), {str(k): str(v) for k, v in rec.items()})
        if config_toml:
            self.attach("config.toml", config_toml, media_type="application/toml", create_time=now)
        for name, data in (attachments or {}).items():
            self.attach(name, data, create_time=now)

    # ------------------------------------------------------------------ hot path
    def record(self, *values: float) -> None:
        """Log one tick.

        Parameters
        ----------
        *values : float
            The ``width`` values, fields flattened in order; ``t`` [s] first.
        """
        off = self._off
        self._pack_into(self._mv, off, *values)
        off += self._row_bytes
        self._off = off
        if off >= self._end:
            self._flush_ticks()

    def record_array(self, row: np.ndarray) -> None:
        """Log one tick from a C-contiguous float64 array of ``width`` values.

        Raises
        ------
        TypeError
            When ``row`` is not float64 (or not contiguous).
        ValueError
            When it does not hold ``width`` values.
        """
        off = self._off
        m = memoryview(row)
        if m.format != "d":
            raise TypeError(f"record_array needs float64 values, got format {m.format!r}")
        self._mv[off : off + self._row_bytes] = m.cast("B")
        off += self._row_bytes
        self._off = off
        if off >= self._end:
            self._flush_ticks()

    def record_rows(self, rows: np.ndarray) -> None:
        """Log ``n`` ticks from an ``(n, width)`` float64 array.

        Fewer than the free rows of the batch buffer are copied into it (and
        leave with the batch, as with :meth:`record`). Otherwise the pending
        rows and all of ``rows`` are handed to the writer at once, without a
        copy, one ``os.writev`` per frame of at most 16 MiB.

        Parameters
        ----------
        rows : numpy.ndarray
            Shape ``(n, width)``, dtype float64; each row as for :meth:`record`.

        Raises
        ------
        TypeError
            When ``rows`` is not a float64 array.
        ValueError
            When its shape is not ``(n, width)``.
        McapWriterError
            When the logger is closed or the writer is gone.
        """
        self._check_open()
        if not isinstance(rows, np.ndarray) or rows.dtype != np.dtype("<f8"):
            raise TypeError(f"record_rows needs a float64 array, got {getattr(rows, 'dtype', type(rows))}")
        if rows.ndim != 2 or rows.shape[1] != self.width:
            raise ValueError(f"record_rows needs shape (n, {self.width}), got {rows.shape}")
        n = rows.shape[0]
        if n == 0:
            return
        rb = self._row_bytes
        p = (self._off - self._first) // rb  # pending rows
        if p + n < self._batch:
            self._buffer[p : p + n] = rows
            self._off += n * rb
            return
        data = memoryview(np.ascontiguousarray(rows)).cast("B")
        per = _MAX_FRAME // rb  # rows per frame
        k = min(n, per - p)  # the first frame also carries the pending rows
        FRAME.pack_into(self._mv, 0, K_TICKS, (p + k) * rb)
        self._off = self._first  # consumed first: a signal never makes us send twice
        self._ticks_sent += p + n
        self._write(self._mv[: self._first + p * rb], data[: k * rb])
        while k < n:
            m = min(n - k, per)
            self._write(FRAME.pack(K_TICKS, m * rb), data[k * rb : (k + m) * rb])
            k += m

    # ------------------------------------------------------------------ low rate
    def event(self, t: float, kind: str, message: str, **data: Any) -> None:
        """An entry on ``/events``: ``{"t", "kind", "message", "data"}``.

        Parameters
        ----------
        t : float
            Run time of the event [s]; also its log time.
        kind : str
            Event class, e.g. ``phase``, ``violation``, ``safety_stop``.
        message : str
            What happened, for a person.
        **data
            JSON-serializable details (numpy values allowed; NaN/inf become null).
        """
        obj: dict[str, Any] = {"t": float(t), "kind": str(kind), "message": str(message)}
        if data:
            obj["data"] = data
        self._message("/events", t, obj, _EVENT_SCHEMA)

    def message(self, topic: str, t: float, obj: dict, schema: dict | None = None) -> None:
        """A JSON message on a low-rate channel (``/identification``, ``/summary``...).

        The channel's JSON schema is ``schema`` or inferred from the first message.
        Each call also hands the pending ticks to the writer (one pipe write,
        a few microseconds), so the file stays in time order: log events on
        transitions, not on every tick.

        Parameters
        ----------
        topic : str
            The channel (not the tick channel).
        t : float
            Run time [s]; the log time of the message.
        obj : dict
            The message, JSON-serializable.
        schema : dict, optional
            JSON schema of the channel, used on its first message.
        """
        if topic == self._topic:
            raise ValueError(f"{topic} is the tick channel")
        self._message(topic, t, obj, schema)

    def _message(self, topic: str, t: float, obj: Any, schema: dict | None) -> None:
        self._check_open()
        payload = _dumps(obj)
        key = self._json_keys.get(topic)
        frames = []
        if key is None:
            key = len(self._json_keys) + 1
            if schema is None:
                schema = _json_schema_of(json.loads(payload))
                schema.setdefault("title", topic.strip("/").replace("/", "."))
            self._json_keys[topic] = key
            channel = json.dumps({"key": key, "topic": topic, "schema": schema}).encode()
            frames.append(FRAME.pack(K_CHANNEL, len(channel)) + channel)
        body = JSON_HEAD.pack(key, _log_time(t)) + payload
        frames.append(FRAME.pack(K_JSON, len(body)) + body)
        if not self._hold_messages:
            self._flush_ticks()  # keep the file in time order
            self._write(*frames)
            return
        self._hold_ticks()       # the ticks recorded before it go first
        self._held += frames
        self._held_bytes += sum(len(f) for f in frames)
        if self._held_bytes > HOLD_MAX_BYTES:
            self._write()

    def _hold_ticks(self) -> None:
        """The pending ticks as a frame held for the next write (hold_messages)."""
        ticks = self._take_ticks()
        if ticks is not None:
            self._held.append(bytes(ticks))  # the batch buffer is reused: a copy
            self._held_bytes += len(ticks)

    def attach(
        self,
        name: str,
        data: bytes | str | os.PathLike,
        *,
        media_type: str | None = None,
        create_time: int | None = None,
    ) -> None:
        """Add an attachment.

        Parameters
        ----------
        name : str
            Attachment name, e.g. ``config.toml``.
        data : bytes, str or os.PathLike
            Content: bytes, text (UTF-8) or a file to read.
        media_type : str, optional
            Guessed from the extension when not given.
        create_time : int, optional
            Creation time [ns since the Unix epoch]; now when not given.
        """
        self._check_open()
        if isinstance(data, os.PathLike):
            data = Path(data).read_bytes()
        elif isinstance(data, str):
            data = data.encode()
        head = json.dumps(
            {
                "name": str(name),
                "media_type": media_type or _media_type(str(name)),
                "create_time": int(time.time_ns() if create_time is None else create_time),
            }
        ).encode()
        self._send(K_ATTACH, struct.pack("<I", len(head)) + head + bytes(data))

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record (values are converted with ``str``)."""
        self._check_open()
        self._send_meta(str(name), {str(k): str(v) for k, v in data.items()})

    def _send_meta(self, name: str, data: dict[str, str] | None) -> None:
        self._send(K_META, json.dumps({"name": name, "data": data}).encode())

    # ------------------------------------------------------------------ plumbing
    @property
    def path(self) -> Path:
        """The log file."""
        return self._path

    @property
    def fields(self) -> tuple[Field, ...]:
        """The tick layout."""
        return self._fields

    @property
    def batch(self) -> int:
        """Rows of the batch buffer: ticks per pipe write of :meth:`record`."""
        return self._batch

    @property
    def pending(self) -> int:
        """Ticks recorded but not yet handed to the writer (< ``batch``)."""
        return (self._off - self._first) // self._row_bytes

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran (or in a forked process)."""
        return self._closed

    @property
    def ticks(self) -> int:
        """Ticks recorded so far (sent or pending)."""
        return self._ticks_sent + (self._off - self._first) // self._row_bytes

    def flush(self) -> None:
        """Hand the pending ticks and held messages to the writer process (safe from then on)."""
        if not self._closed:
            self._flush_ticks()
            if self._held:
                self._write()

    def _take_ticks(self) -> memoryview | None:
        """The pending ticks framed in the batch buffer, marked consumed; None when there are none."""
        nbytes = self._off - self._first
        if nbytes <= 0:
            return None
        FRAME.pack_into(self._mv, 0, K_TICKS, nbytes)
        self._off = self._first  # mark consumed first: a signal never makes us send twice
        self._ticks_sent += nbytes // self._row_bytes
        return self._mv[: self._first + nbytes]

    def _flush_ticks(self) -> None:
        ticks = self._take_ticks()
        if ticks is not None:
            self._write(ticks)

    def _send(self, kind: int, payload: bytes, last: bool = False) -> None:
        self._write(FRAME.pack(kind, len(payload)) + payload, last=last)

    def _write(self, *parts: bytes | memoryview, last: bool = False) -> None:
        """Write ``parts`` to the pipe in one system call (more if the pipe takes less).

        With a backlog, what the pipe does not take is held; ``last`` (the end of the stream) waits
        until everything held is handed over."""
        if self._fd < 0:
            raise McapWriterError(f"MCAP logger for {self._path} is closed")
        if self._held:                       # held messages (and the ticks before them) go first
            parts = (*self._held, *parts)
            self._held = []
            self._held_bytes = 0
        if self._backlog and not last:
            # the writer is behind: hold a copy, in order; only once the pipe is empty (the writer
            # is not in the middle of a read) offer it one write of the oldest held bytes. A write
            # into a pipe that its SCHED_IDLE reader is reading waits on the pipe's lock for as
            # long as the reader is off the CPU: 27.6 ms once in a 10 kHz HIL run, where host and
            # target spin on both cores. (A write tried at each hand-over under the SIGINT mask,
            # and all the pipe took written, cost that host 23-28 us p50 every 16 ticks.)
            data = b"".join(parts)
            self._backlog.append(memoryview(data))
            self._backlog_bytes += len(data)
            if self._backlog_bytes > self.backlog_peak_bytes:
                self.backlog_peak_bytes = self._backlog_bytes
            if self._backlog_bytes <= self._backlog_max and not self._pipe_empty():
                return
            old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT_SET) if _BLOCK_SIGINT else None
            try:
                if self._backlog_bytes > self._backlog_max:
                    self._drain_backlog(wait=True, down_to=self._backlog_max)
                else:
                    self._offer_backlog()
            finally:
                if old is not None:
                    signal.pthread_sigmask(signal.SIG_SETMASK, old)
            return
        if self._backlog_max and not self._backlog and not last:
            # one write of at most PIPE_BUF bytes to a non-blocking pipe is all or nothing and never
            # waits, so no signal can cut it: the real-time blocks skip the two sigmask calls below
            # (4 us each on this project's VM, a third of such a block's hand-over)
            n = 0
            for p in parts:
                n += memoryview(p).nbytes
            if n <= _PIPE_BUF:
                try:
                    os.writev(self._fd, parts)
                    return
                except BlockingIOError:
                    pass                     # the pipe is full: held below, as any write
                except BrokenPipeError:
                    raise self._gone() from None
        # SIGINT is held during the write so a Ctrl-C cannot cut a frame in two
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT_SET) if _BLOCK_SIGINT else None
        try:
            if self._backlog_max:
                self._write_or_hold(parts)
                if last:
                    self._drain_backlog(wait=True)
            elif len(parts) == 1:
                view = memoryview(parts[0])
                while view:
                    view = view[os.write(self._fd, view) :]
            else:
                views = [memoryview(p) for p in parts if len(p)]
                while views:
                    _taken(views, os.writev(self._fd, views))
        except BrokenPipeError:
            raise self._gone() from None
        finally:
            if old is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def _gone(self) -> McapWriterError:
        code = self._proc.poll() if self._proc is not None else None
        return McapWriterError(f"the MCAP writer process for {self._path} is gone (exit code {code}); see its stderr")

    def _write_or_hold(self, parts) -> None:
        """Write what the non-blocking pipe takes now; hold the rest (copied), in order, behind the backlog."""
        q = self._backlog
        if q:
            self._drain_backlog(wait=False)
        views = [memoryview(p).cast("B") for p in parts if len(p)]
        if not q:
            while views:
                try:
                    _taken(views, os.writev(self._fd, views))
                except BlockingIOError:
                    break
        for v in views:                      # the batch buffer is reused: hold a copy
            q.append(memoryview(bytes(v)))
            self._backlog_bytes += len(v)
        if self._backlog_bytes > self.backlog_peak_bytes:
            self.backlog_peak_bytes = self._backlog_bytes
        if self._backlog_bytes > self._backlog_max:
            self._drain_backlog(wait=True, down_to=self._backlog_max)

    def _pipe_empty(self) -> bool:
        """Whether the writer has read everything handed to the pipe (FIONREAD; without it: never)."""
        if fcntl is None:
            return False
        try:
            fcntl.ioctl(self._fd, termios.FIONREAD, self._unread, True)
        except OSError:
            return False
        return self._unread[0] == 0

    def _offer_backlog(self) -> None:
        """One non-blocking write of the oldest held bytes, at most :data:`BACKLOG_OFFER_BYTES`."""
        q = self._backlog
        views, n = [], 0
        for v in q:
            views.append(v)
            n += len(v)
            if n >= BACKLOG_OFFER_BYTES or len(views) >= 64:
                break
        try:
            done = os.writev(self._fd, views)
        except BlockingIOError:
            return
        except BrokenPipeError:
            raise self._gone() from None
        self._backlog_bytes -= done
        _taken(q, done)

    def _drain_backlog(self, wait: bool, down_to: int = 0) -> None:
        """Hand held bytes to the pipe: what it takes now, or (``wait``) until at most ``down_to`` are held."""
        q = self._backlog
        while q and self._backlog_bytes > down_to:
            try:
                n = os.write(self._fd, q[0])
            except BlockingIOError:
                if not wait:
                    return
                select.select([], [self._fd], [], 1.0)
                continue
            self._backlog_bytes -= n
            _taken(q, n)

    def _check_open(self) -> None:
        if self._closed:
            raise McapWriterError(f"MCAP logger for {self._path} is closed")

    def close(self, status: str = "closed", reason: str = "", timeout: float = 120.0) -> None:
        """Flush, end the stream and wait until the child has finished the file. Idempotent.

        Parameters
        ----------
        status : str
            ``end.status`` of the log: ``closed``, ``exception``, ``interrupted``, ``atexit``.
        reason : str
            ``end.reason``, e.g. the exception.
        timeout : float
            How long to wait for the writer [s]; then it is killed.

        Raises
        ------
        McapWriterError
            When the writer did not finish in time or exited with an error.
        """
        if self._closed:
            return
        try:
            if self._fd >= 0:
                try:
                    if self._backlog_max and self._proc is not None:
                        normal_priority(self._proc.pid)    # held bytes to hand over: let the writer run
                    self._flush_ticks()
                    self._send(
                        K_END,
                        json.dumps({"status": status, "reason": reason, "ticks": self._ticks_sent}).encode(),
                        last=True,
                    )
                except McapWriterError:
                    pass  # reported below through the exit code
        finally:
            self._closed = True
            self.record = self._closed_record  # type: ignore[method-assign]
            self.record_array = self._closed_record  # type: ignore[method-assign]
            atexit.unregister(self._atexit)
            _LIVE.discard(self)
            self._fd = -1
            proc, self._proc = self._proc, None
            kept, self._kept = self._kept, None
            if kept is not None and proc is not None:
                self._close_kept(kept, timeout)
            elif proc is not None:
                _close_quietly(proc.stdin, proc.stdout)
                normal_priority(proc.pid)    # the run is over: its writer need not yield any more
                try:
                    code = wait_exit(proc, timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    raise McapWriterError(f"the MCAP writer for {self._path} did not finish in {timeout} s")
                except BaseException:
                    # interrupted while waiting (Ctrl-C): the child finishes the
                    # file on its own; reap it so it does not linger as a zombie
                    try:
                        proc.wait(timeout=timeout)
                    finally:
                        raise
                if code != 0:
                    raise McapWriterError(f"the MCAP writer for {self._path} exited with code {code}")

    def _close_kept(self, kept: _Spare, timeout: float) -> None:
        """Wait for the kept writer's "done" (it finished the file at the end frame), and give it back."""
        normal_priority(kept.proc.pid)           # the run is over: its writer need not yield any more
        want = b"D" if self._kept_ready else b"RD"  # a logger made without wait_ready has its "R" unread
        try:
            got, eof = _recv_exactly(kept.sock, len(want) + 1, timeout)
        except BaseException:
            # interrupted while waiting (Ctrl-C): let the writer go, it finishes the file on its own;
            # reap it so it does not linger as a zombie
            try:
                kept.reap(timeout)
            finally:
                raise
        if len(got) == len(want) + 1 and got.startswith(want):
            _put_back(kept)                          # done: the file is finished, the writer waits
            if got[-1]:
                raise McapWriterError(f"the MCAP writer for {self._path} ended the file with code {got[-1]}")
            return
        if not eof:                                  # no answer in time (or not the protocol's)
            kept.proc.kill()
            kept.reap()
            raise McapWriterError(f"the MCAP writer for {self._path} did not finish in {timeout} s")
        kept.reap(timeout)                           # it exited instead: its exit code says how
        code = kept.proc.returncode
        if code != 0:
            raise McapWriterError(f"the MCAP writer for {self._path} exited with code {code}")

    def _closed_record(self, *_: Any) -> None:
        raise McapWriterError(f"MCAP logger for {self._path} is closed")

    def _atexit(self) -> None:
        try:
            self.close(status="atexit", reason="closed at interpreter exit")
        except Exception as e:  # never raise from atexit
            print(f"runlog.writer: {e}", file=sys.stderr)

    def _forget_after_fork(self) -> None:
        proc = self._proc
        if self._kept is not None:
            self._kept.forget()                    # our copies of its pipe and socket
            self._kept = None
        if proc is not None:
            _close_quietly(proc.stdin, proc.stdout)   # our copy of the pipe: the writer must still see EOF
            proc.returncode = 0  # not our child here: never wait for it nor warn about it
        self._fd = -1
        self._closed = True
        self._proc = None
        self.record = self._closed_record  # type: ignore[method-assign]
        self.record_array = self._closed_record  # type: ignore[method-assign]
        try:
            atexit.unregister(self._atexit)
        except Exception:
            pass

    def __enter__(self) -> "McapLogger":
        return self

    def __exit__(self, et, ev, tb) -> None:
        if et is None:
            self.close()
        else:
            status = "interrupted" if issubclass(et, KeyboardInterrupt) else "exception"
            try:
                self.close(status=status, reason=f"{et.__name__}: {ev}")
            except McapWriterError as e:  # do not hide the original exception
                print(f"runlog.writer: {e}", file=sys.stderr)

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<McapLogger {self._path} {state} width={self.width} ticks={self.ticks}>"


def _recv_exactly(sock: socket.socket, n: int, timeout: float) -> tuple[bytes, bool]:
    """Up to ``n`` bytes from ``sock`` within ``timeout`` s, and whether the socket reached end of file."""
    got = b""
    end = time.monotonic() + timeout
    while len(got) < n:
        r, _, _ = select.select([sock], [], [], max(0.0, end - time.monotonic()))
        if not r:
            return got, False
        chunk = sock.recv(n - len(got))
        if not chunk:
            return got, True
        got += chunk
    return got, False


def _taken(views, n: int) -> None:
    """Drop the ``n`` bytes a write took from the front of ``views`` (a list or deque of byte views)."""
    while views and n >= len(views[0]):
        n -= len(views[0])
        del views[0]
    if n:
        views[0] = views[0][n:]


def _log_time(t: float) -> int:
    """Log time [ns] of run time ``t`` [s]: ``round(t * 1e9)``, 0 for t <= 0 or not finite."""
    t = float(t)
    if not math.isfinite(t) or t <= 0.0:
        return 0
    return min(round(t * 1e9), (1 << 64) - 1)
