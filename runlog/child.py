"""The writer process of the run log: frames from a pipe in, an MCAP file out.

:class:`runlog.writer.McapLogger` starts this file as a script::

    python -c BOOT .../runlog/child.py --writer-child OUT_FD

(``BOOT`` runs it with :func:`runpy.run_path`), so the process imports this
file, numpy and foxglove-sdk and nothing else: no package ``__init__`` of this
project. It reads the frames that the logger writes into its standard input,
writes the file with the public API of foxglove-sdk's MCAP writer
(``foxglove.open_mcap``, ``Channel.log``, ``MCAPWriter.attach``,
``write_metadata``, ``close``) and finishes the file when the pipe reaches end
of file, whatever ended the logging process.

Why foxglove-sdk's writer and not the pure-Python ``mcap`` writer: the compiled
loop makes a tick in about 2 us, and the pure-Python writer adds one message
in about 5 us (190k messages/s), so logging would set the loop's pace; the
Rust writer adds one in about 1 us (over 1M/s), on the other core. The file is
the same standard MCAP (``runlog.reader`` reads it with ``mcap.reader``);
message ``sequence`` numbers count from 1, as the SDK numbers them.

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
* reads the pipe non-blocking and sleeps 5 ms when it is empty
  (:class:`FrameReader`): a reader blocked in ``read`` is woken by every
  write, which cost the parent 15-100 us per ``os.write`` on a VM;
* writes the ``software`` metadata itself (the parent only reserves its
  place) and, last, the ``end`` metadata: how the log ended (``closed``,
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
from typing import Any

import numpy as np

__all__ = [
    "FRAME", "JSON_HEAD", "CDR_HEADER",
    "K_CONFIG", "K_TICKS", "K_CHANNEL", "K_JSON", "K_ATTACH", "K_META", "K_END",
    "FrameReader", "TickWriter", "compression_type", "lower_priority", "software_metadata", "child_main",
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


#: the writer offers its core to anything else that is runnable after this many rows (~70 us): a
#: core taken from a paced loop or a HIL target is given back within that, not at the next scheduler
#: tick (milliseconds: at SCHED_IDLE a slice runs until the tick)
YIELD_ROWS = 64
_yield = getattr(os, "sched_yield", lambda: None)


class TickWriter:
    """Tick rows into the tick channel, one message per row.

    Parameters
    ----------
    channel : foxglove.Channel
        The tick channel (CDR messages), on the writer's context.
    width : int
        float64 values per row.

    Notes
    -----
    ``log_time = publish_time = round(t * 1e9)`` ns with ``t`` the first
    value of the row (0 for a non-finite or non-positive ``t``);
    ``sequence`` is the tick index + 1 (mod 2**32).
    """

    def __init__(self, channel: Any, width: int) -> None:
        self.channel = channel
        self.width = width
        self.count = 0  # ticks written
        self.seconds = 0.0  # time spent in write() [s]

    def write(self, body: bytes | memoryview) -> int:
        """Write the rows of one :data:`K_TICKS` payload.

        Parameters
        ----------
        body : bytes-like
            ``n * width`` little-endian float64.

        Returns
        -------
        int
            ``n``, the number of messages added.
        """
        t0 = time.perf_counter()
        w = self.width
        vals = np.frombuffer(body, dtype="<f8")
        n = len(vals) // w
        vals = vals[: n * w].reshape(n, w)
        t = vals[:, 0]
        with np.errstate(invalid="ignore", over="ignore"):
            lt = np.where(np.isfinite(t) & (t > 0), np.rint(t * 1e9), 0.0)
        times = np.minimum(lt, 1.8e19).astype(np.uint64).tolist()
        s = len(CDR_HEADER) + 8 * w
        msgs = np.empty((n, s), np.uint8)
        msgs[:, : len(CDR_HEADER)] = np.frombuffer(CDR_HEADER, np.uint8)
        msgs[:, len(CDR_HEADER) :] = vals.view(np.uint8).reshape(n, 8 * w)
        data = msgs.tobytes()
        log = self.channel.log
        for i in range(n):
            log(data[i * s : (i + 1) * s], log_time=times[i])
            if i % YIELD_ROWS == YIELD_ROWS - 1:
                _yield()
        self.count += n
        self.seconds += time.perf_counter() - t0
        return n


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


def compression_type(name: str) -> Any:
    """foxglove-sdk's ``MCAPCompression`` for ``lz4``/``zstd``, None for ``none``."""
    from foxglove.mcap import MCAPCompression

    if name == "lz4":
        return MCAPCompression.Lz4
    if name == "zstd":
        return MCAPCompression.Zstd
    if name == "none":
        return None
    raise ValueError(f"unknown compression {name!r}")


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
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    lower_priority()
    if hasattr(signal, "SIGTSTP"):
        signal.signal(signal.SIGTSTP, signal.SIG_IGN)
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    inp = FrameReader(inp_fd)
    writer = None
    ticks: TickWriter | None = None
    end: dict[str, Any] | None = None
    error = ""
    t0_ns = time.time_ns()
    try:
        frame = inp.next()
        if frame is None:
            raise EOFError("no configuration received")
        kind, body = frame
        if kind != K_CONFIG:
            raise ValueError("protocol error: the first frame is not the configuration")
        cfg = json.loads(body)
        ctx = foxglove.Context()          # this writer's own: nothing else logs into it
        options = MCAPWriteOptions(compression=compression_type(cfg["compression"]), chunk_size=int(cfg["chunk_size"]),
                                   profile="", compression_threads=0)
        # the parent opened (and truncated) the file, so that path errors surface there; the writer opens it again
        writer = foxglove.open_mcap(f"/dev/fd/{out_fd}", allow_overwrite=True, context=ctx, writer_options=options)
        ticks = TickWriter(foxglove.Channel(cfg["topic"], message_encoding="cdr", context=ctx,
                                            schema=foxglove.Schema(name=cfg["schema_name"], encoding="ros2msg",
                                                                   data=cfg["schema"].encode())), int(cfg["width"]))
        try:
            os.write(1, b"R")  # ready: the parent may stop waiting
        except OSError:
            pass  # the parent did not wait
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
        json_cids: dict[int, Any] = {}

        while True:
            frame = inp.next()
            if frame is None:
                break  # end of file; a partial last frame (parent died mid-write) is dropped
            kind, body = frame
            if kind == K_TICKS:
                ticks.write(body)
            elif kind == K_JSON:
                key, lt = JSON_HEAD.unpack_from(body)
                json_cids[key].log(bytes(body[JSON_HEAD.size :]), log_time=lt)
            elif kind == K_CHANNEL:
                c = json.loads(body)
                json_cids[c["key"]] = foxglove.Channel(
                    c["topic"], message_encoding="json", context=ctx,
                    schema=foxglove.Schema(name=str(c["schema"].get("title", c["topic"])), encoding="jsonschema",
                                           data=json.dumps(c["schema"]).encode()))
            elif kind == K_ATTACH:
                (hl,) = struct.unpack_from("<I", body)
                h = json.loads(body[4 : 4 + hl])
                writer.attach(log_time=0, create_time=h["create_time"], name=h["name"], media_type=h["media_type"],
                              data=bytes(body[4 + hl :]))
            elif kind == K_META:
                m = json.loads(body)
                writer.write_metadata(m["name"], software_metadata() if m["data"] is None else m["data"])
            elif kind == K_END:
                end = json.loads(body)
            else:
                raise ValueError(f"protocol error: unknown frame kind {kind}")
    except Exception as e:  # finish the file with what we have
        import traceback

        traceback.print_exc()
        error = f"{type(e).__name__}: {e}"
    finally:
        if writer is not None:
            if end is None:
                end = {"status": "eof", "reason": error or "pipe closed without close(): the logging process ended"}
            end = {k: str(v) for k, v in end.items()}
            end["ticks_written"] = str(ticks.count if ticks is not None else 0)
            end["writer_seconds"] = f"{(time.time_ns() - t0_ns) * 1e-9:.3f}"
            end["write_seconds"] = f"{ticks.seconds if ticks is not None else 0.0:.3f}"
            if error:
                end["writer_error"] = error
            try:
                writer.write_metadata("end", end)
            finally:
                writer.close()
        os.close(out_fd)
    return 1 if error else 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--writer-child":
        sys.exit(child_main(int(sys.argv[2])))
    print("usage: runlog/child.py --writer-child OUT_FD (started by runlog.McapLogger)", file=sys.stderr)
    sys.exit(2)
