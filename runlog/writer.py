"""The run logger: one MCAP file per run, written by a child process.

Why a child process
-------------------
The pure-Python ``mcap`` writer blocks for 4.5-9 ms each time it compresses
and writes a 1 MiB chunk, and a writer *thread* does not help because the GIL
is held meanwhile. So :class:`McapLogger` only packs each tick into a
preallocated buffer (``struct.Struct.pack_into``, well under a microsecond)
and, every ``batch`` ticks, hands the batch to a pipe with one ``os.write``.
A child process (this file run as a script with ``--writer-child FD``) reads
the pipe and writes the file with :class:`mcap.writer.Writer`.

The child reads the pipe non-blocking and sleeps 5 ms when it is empty: a
reader blocked in ``read`` is woken by every write, which on a VM made each
``os.write`` cost the parent 15-100 us. The pipe is enlarged to 1 MiB.

The child finishes the file (last chunk, summary, footer) when the pipe
reaches end-of-file. That happens on :meth:`McapLogger.close`, at interpreter
exit (``atexit``), when the parent dies of an exception, of Ctrl-C, and even
of ``SIGKILL`` (the kernel closes the parent's end of the pipe). The child
ignores ``SIGINT`` and runs in its own process group, so Ctrl-C in a terminal
never reaches it. What can be lost is what was never handed to the pipe: at
most the last ``batch - 1`` ticks when the parent is killed with ``SIGKILL``
(or dies in C code without running ``atexit``). Call :meth:`McapLogger.flush`
to bound that at a chosen moment.

File layout (see ``docs/logging.md``)
-------------------------------------
* ``/hybrid/tick`` (or ``topic``): schema encoding ``ros2msg``, message
  encoding ``cdr``. Every field is ``float64`` or ``float64[N]``, so the CDR
  payload is the 4-byte encapsulation header ``00 01 00 00`` (little-endian
  CDR) followed by the packed little-endian doubles: CDR aligns a double to 8
  bytes *relative to the end of the encapsulation header*, and all members are
  8 bytes wide, so there is never padding. ``log_time = publish_time =
  round(t * 1e9)`` ns with ``t`` the first field; ``sequence`` is the tick
  index.
* Low-rate channels (``/events``, ``/identification``, ``/summary``, ...):
  schema encoding ``jsonschema``, message encoding ``json``.
* Attachments: ``config.toml`` (when given), the MJCF file(s) and whatever the
  caller passes.
* Metadata records: ``software`` (versions), ``fields`` (unit, size and
  description of every tick field), ``logger``, the caller's records (e.g.
  ``run``), and ``end`` (how the log ended: closed, exception, atexit, or
  ``eof`` when the parent vanished without closing).

Compression: both ``lz4`` and ``zstandard`` are hard dependencies of
``mcap`` 1.6, so chunks are compressed (``lz4`` by default: cheaper per chunk;
``zstd`` gives ~10 % smaller files of our signals). If neither is importable
the file is written uncompressed.

Not thread-safe: record, event, message and flush belong to one thread.
"""
from __future__ import annotations

import atexit
import dataclasses
import datetime as _dt
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Field",
    "McapLogger",
    "McapWriterError",
    "NotMcapError",
    "LogContents",
    "read_log",
    "read_ticks",
    "read_json_channel",
    "read_attachments",
    "read_metadata",
    "schema_text",
    "parse_schema",
    "HYBRID_TICK_FIELDS",
    "hybrid_tick_fields",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
CDR_HEADER = b"\x00\x01\x00\x00"  # CDR_LE encapsulation, options 0
DEFAULT_TOPIC = "/hybrid/tick"
DEFAULT_SCHEMA_NAME = "rtht_rig/msg/HybridTick"

_NAME_RE = re.compile(r"^[a-z](?:[a-z0-9]|_(?!_))*(?<!_)$")  # ROS 2 field-name rule


@dataclass(frozen=True)
class Field:
    """One tick field: a float64 scalar (``size == 1``) or a fixed float64[size]."""

    name: str
    size: int = 1
    unit: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise ValueError(
                f"field name {self.name!r} is not a valid ros2msg field name "
                "(lower case letters, digits and single underscores, starting with a letter)"
            )
        if not isinstance(self.size, int) or isinstance(self.size, bool) or self.size < 1:
            raise ValueError(f"field {self.name!r}: size must be an int >= 1, got {self.size!r}")


class McapWriterError(RuntimeError):
    """The MCAP writer process is gone or failed."""


class NotMcapError(ValueError):
    """The file is not an MCAP file (bad magic) or is damaged."""


# --------------------------------------------------------------------------- schema
def _one_line(s: str) -> str:
    return " ".join(str(s).split())


def schema_text(fields: Sequence[Field], name: str = DEFAULT_SCHEMA_NAME) -> str:
    """The ``ros2msg`` text of the tick message: ``float64 gap  # m, interface gap``."""
    lines = [f"# {name}: generated by runlog.writer; every field is float64, units in comments"]
    for f in fields:
        typ = "float64" if f.size == 1 else f"float64[{f.size}]"
        comment = ", ".join(x for x in (_one_line(f.unit), _one_line(f.description)) if x)
        lines.append(f"{typ} {f.name}" + (f"  # {comment}" if comment else ""))
    return "\n".join(lines) + "\n"


_SCHEMA_LINE = re.compile(r"^float64(?:\[(\d+)\])?\s+([A-Za-z][A-Za-z0-9_]*)$")


def parse_schema(text: str) -> list[Field]:
    """Field layout of a tick schema written by :func:`schema_text` (units from comments)."""
    fields = []
    for raw in text.splitlines():
        body, _, comment = raw.partition("#")
        body = body.strip()
        if not body:
            continue
        m = _SCHEMA_LINE.match(body)
        if not m:
            raise ValueError(f"unsupported line in tick schema (only float64 fields): {raw!r}")
        unit, _, desc = comment.strip().partition(", ")
        fields.append(Field(m.group(2), int(m.group(1) or 1), unit.strip(), desc.strip()))
    return fields


# --------------------------------------------------------------------------- the hybrid tick
# The fields of /hybrid/tick written by the hybrid-test loop, in order. Sizes:
# "1" scalar, "vir" one per virtual DOF, "iface" one per interface DOF,
# "theta" 2 * n_omega * n_iface. docs/logging.md lists the same table.
HYBRID_TICK_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("t", "1", "s", "rig time of the tick; the MCAP log time"),
    ("phase", "1", "-", "0 identification, 1 adaptation, 2 stopped"),
    ("f_ext", "vir", "N", "external force on each virtual DOF"),
    ("y_vir", "iface", "m", "virtual interface displacement G q"),
    ("y_exp", "iface", "m", "measured experimental interface displacement"),
    ("gap", "iface", "m", "interface gap y_vir - y_exp (Eq. 4)"),
    ("gap_rate", "iface", "m/s", "time derivative of the gap (estimate)"),
    ("force", "iface", "N", "interface force lambda measured by the load cell"),
    ("u", "iface", "m", "actuator demand after the peak filter"),
    ("u_ff", "iface", "m", "feedforward W theta before the peak filter"),
    ("power_in", "1", "W", "power inflow lambda . gap_rate (Eq. 12)"),
    ("energy_in", "1", "J", "energy inflow, the time integral of power_in"),
    ("mu", "1", "1/s", "normalized adaptation gain"),
    ("mu_bar", "1", "-", "per-sample LMS step dt mu / (lambda_max + gamma)"),
    ("gamma", "1", "-", "regularization factor"),
    ("nu", "1", "-", "leakage factor 1 - mu_bar gamma"),
    ("a_mu", "1", "-", "supervisor variable a_mu (Algorithm 1)"),
    ("a_gamma", "1", "-", "supervisor variable a_gamma (Algorithm 1)"),
    ("violation", "1", "-", "1 when power_in < P_lim, else 0"),
    ("theta", "theta", "m", "filter coefficients [cos_1, sin_1, ...], each block n_iface long"),
    ("status", "1", "-", "rig status flags (rig.driver.Status)"),
    ("lateness", "1", "s", "tick start minus its deadline (real time only)"),
    ("compute_time", "1", "s", "time from tick start to command written"),
)


def hybrid_tick_fields(n_iface: int = 1, n_vir: int = 1, n_omega: int = 1) -> list[Field]:
    """The :class:`Field` list of ``/hybrid/tick`` for the given dimensions."""
    sizes = {"1": 1, "vir": n_vir, "iface": n_iface, "theta": 2 * n_omega * n_iface}
    return [Field(n, sizes[k], u, d) for n, k, u, d in HYBRID_TICK_FIELDS]


# --------------------------------------------------------------------------- framing
# Parent -> child frames: <kind u32><length u32> + payload.
_FRAME = struct.Struct("<II")
_K_CONFIG, _K_TICKS, _K_CHANNEL, _K_JSON, _K_ATTACH, _K_META, _K_END = range(1, 8)
_JSON_HEAD = struct.Struct("<HQ")  # channel key, log_time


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


def _dumps(obj: Any) -> bytes:
    # round trip through json once with a default hook so numpy values become
    # plain Python, then scrub non-finite floats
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
    if obj is None:
        return {}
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


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "unknown"


def _software_metadata() -> dict[str, str]:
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
        "mcap": _version("mcap"),
        "platform": platform.platform(),
    }


# --------------------------------------------------------------------------- parent
_LIVE: "weakref.WeakSet[McapLogger]" = weakref.WeakSet()


def _after_fork_in_child() -> None:
    # A forked child must not keep the pipe open (the writer would never see
    # EOF) and must not write into it.
    for lg in list(_LIVE):
        lg._forget_after_fork()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)

_BOOT = "import runpy, sys; f = sys.argv.pop(1); sys.argv[0] = f; runpy.run_path(f, run_name='__main__')"
_BLOCK_SIGINT = hasattr(signal, "pthread_sigmask")
_SIGINT_SET = {signal.SIGINT}


class McapLogger:
    """Log one run to an MCAP file. See the module docstring for the design.

    ``record(*values)`` takes one tick, the fields flattened in order; ``t`` is
    the first field. ``record_array(row)`` takes a float64 array of ``width``.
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
        if not isinstance(batch, int) or batch < 1:
            raise ValueError("batch must be an int >= 1")
        if compression not in ("lz4", "zstd", "none"):
            raise ValueError("compression must be 'lz4', 'zstd' or 'none'")

        self._path = Path(path)
        self._fields = tuple(fields)
        self._topic = topic
        self.width = sum(f.size for f in fields)
        self._closed = False
        self._fd = -1
        self._proc: subprocess.Popen | None = None
        self._json_keys: dict[str, int] = {}
        self._ticks_sent = 0

        # --- hot path state: [frame header][rows: CDR header + width doubles]
        self._stride = 4 + 8 * self.width
        self._batch = batch
        self._buf = bytearray(_FRAME.size + batch * self._stride)
        for i in range(batch):
            o = _FRAME.size + i * self._stride
            self._buf[o : o + 4] = CDR_HEADER
        self._mv = memoryview(self._buf)
        self._first = _FRAME.size + 4  # offset of the first double of row 0
        self._off = self._first
        self._end = self._first + batch * self._stride
        self._pack_into = struct.Struct(f"<{self.width}d").pack_into

        # --- output file opened here so that path errors surface in the caller
        out_fd = os.open(self._path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            # this file runs as a script: the writer imports numpy and mcap
            # only, whatever rig_sim/__init__.py grows to import
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, str(Path(__file__).resolve()), "--writer-child", str(out_fd)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,  # one byte "ready", then closed
                pass_fds=(out_fd,),
                process_group=0,  # Ctrl-C in the terminal goes to the foreground group only
            )
        finally:
            os.close(out_fd)
        self._fd = self._proc.stdin.fileno()  # type: ignore[union-attr]
        try:
            import fcntl

            fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), 1 << 20)
        except OSError:
            pass  # best effort: unprivileged limit is /proc/sys/fs/pipe-max-size
        _LIVE.add(self)
        atexit.register(self._atexit)

        try:
            self._send_header(fields, topic, schema_name, compression, chunk_size, batch,
                              metadata, config_toml, attachments)
            if wait_ready:
                self._wait_ready(ready_timeout)
        except BaseException:
            try:
                self.close(status="exception", reason="failed to open the log")
            except McapWriterError:
                pass
            raise

    def _wait_ready(self, timeout: float) -> None:
        import select

        out = self._proc.stdout  # type: ignore[union-attr]
        try:
            r, _, _ = select.select([out], [], [], timeout)
            ok = bool(r) and os.read(out.fileno(), 1) == b"R"  # type: ignore[union-attr]
        finally:
            out.close()  # type: ignore[union-attr]
        if not ok:
            code = self._proc.poll()  # type: ignore[union-attr]
            raise McapWriterError(
                f"the MCAP writer process for {self._path} did not start "
                + (f"(exit code {code}; see its stderr)" if code is not None else f"within {timeout} s")
            )

    def _send_header(self, fields, topic, schema_name, compression, chunk_size, batch,
                     metadata, config_toml, attachments) -> None:
        # header frames (buffered in the pipe while the child starts)
        schema = schema_text(fields, schema_name)
        self._send(
            _K_CONFIG,
            json.dumps(
                {
                    "topic": topic,
                    "schema_name": schema_name,
                    "schema": schema,
                    "width": self.width,
                    "compression": compression,
                    "chunk_size": int(chunk_size),
                }
            ).encode(),
        )
        now = time.time_ns()
        self._send_meta("software", None)  # filled in by the child (keeps the parent fast)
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
        """Log one tick; ``values`` flattened in field order, ``len == width``."""
        off = self._off
        self._pack_into(self._buf, off, *values)
        off += self._stride
        self._off = off
        if off >= self._end:
            self._flush_ticks()

    def record_array(self, row: np.ndarray) -> None:
        """Log one tick from a C-contiguous float64 array of ``width`` values."""
        off = self._off
        m = memoryview(row)
        if m.format != "d":
            raise TypeError(f"record_array needs float64 values, got format {m.format!r}")
        self._mv[off : off + 8 * self.width] = m.cast("B")
        off += self._stride
        self._off = off
        if off >= self._end:
            self._flush_ticks()

    # ------------------------------------------------------------------ low rate
    def event(self, t: float, kind: str, message: str, **data: Any) -> None:
        """An entry on ``/events``: ``{"t", "kind", "message", "data"}``."""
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
        """
        if topic == self._topic:
            raise ValueError(f"{topic} is the tick channel")
        self._message(topic, t, obj, schema)

    def _message(self, topic: str, t: float, obj: Any, schema: dict | None) -> None:
        self._check_open()
        payload = _dumps(obj)
        key = self._json_keys.get(topic)
        if key is None:
            key = len(self._json_keys) + 1
            if schema is None:
                schema = _json_schema_of(json.loads(payload))
                schema.setdefault("title", topic.strip("/").replace("/", "."))
            self._json_keys[topic] = key
            self._send(_K_CHANNEL, json.dumps({"key": key, "topic": topic, "schema": schema}).encode())
        self._flush_ticks()  # keep the file in time order
        self._send(_K_JSON, _JSON_HEAD.pack(key, _log_time(t)) + payload)

    def attach(
        self,
        name: str,
        data: bytes | str | os.PathLike,
        *,
        media_type: str | None = None,
        create_time: int | None = None,
    ) -> None:
        """Add an attachment: ``bytes``, ``str`` (text, UTF-8) or a path to read."""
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
        self._send(_K_ATTACH, struct.pack("<I", len(head)) + head + bytes(data))

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record (values are converted with ``str``)."""
        self._check_open()
        self._send_meta(str(name), {str(k): str(v) for k, v in data.items()})

    def _send_meta(self, name: str, data: dict[str, str] | None) -> None:
        self._send(_K_META, json.dumps({"name": name, "data": data}).encode())

    # ------------------------------------------------------------------ plumbing
    @property
    def path(self) -> Path:
        return self._path

    @property
    def fields(self) -> tuple[Field, ...]:
        return self._fields

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def ticks(self) -> int:
        """Ticks recorded so far (sent or pending)."""
        return self._ticks_sent + (self._off - self._first) // self._stride

    def flush(self) -> None:
        """Hand the pending ticks to the writer process (safe from then on)."""
        if not self._closed:
            self._flush_ticks()

    def _flush_ticks(self) -> None:
        nbytes = self._off - self._first
        if nbytes <= 0:
            return
        n = nbytes // self._stride
        _FRAME.pack_into(self._buf, 0, _K_TICKS, n * self._stride)
        self._off = self._first  # mark consumed first: a signal never makes us send twice
        self._ticks_sent += n
        self._write(self._mv[: _FRAME.size + n * self._stride])

    def _send(self, kind: int, payload: bytes) -> None:
        self._write(_FRAME.pack(kind, len(payload)) + payload)

    def _write(self, data: bytes | memoryview) -> None:
        if self._fd < 0:
            raise McapWriterError(f"MCAP logger for {self._path} is closed")
        # SIGINT is held during the write so a Ctrl-C cannot cut a frame in two
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT_SET) if _BLOCK_SIGINT else None
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view) :]
        except BrokenPipeError:
            code = self._proc.poll() if self._proc is not None else None
            raise McapWriterError(
                f"the MCAP writer process for {self._path} is gone (exit code {code}); see its stderr"
            ) from None
        finally:
            if old is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def _check_open(self) -> None:
        if self._closed:
            raise McapWriterError(f"MCAP logger for {self._path} is closed")

    def close(self, status: str = "closed", reason: str = "", timeout: float = 120.0) -> None:
        """Flush, end the stream and wait until the child has finished the file. Idempotent."""
        if self._closed:
            return
        try:
            if self._fd >= 0:
                try:
                    self._flush_ticks()
                    self._send(
                        _K_END,
                        json.dumps({"status": status, "reason": reason, "ticks": self._ticks_sent}).encode(),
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
            if proc is not None:
                for f in (proc.stdin, proc.stdout):
                    try:
                        if f is not None:
                            f.close()
                    except OSError:
                        pass
                try:
                    code = proc.wait(timeout=timeout)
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

    def _closed_record(self, *_: Any) -> None:
        raise McapWriterError(f"MCAP logger for {self._path} is closed")

    def _atexit(self) -> None:
        try:
            self.close(status="atexit", reason="closed at interpreter exit")
        except Exception as e:  # never raise from atexit
            print(f"runlog.writer: {e}", file=sys.stderr)

    def _forget_after_fork(self) -> None:
        proc = self._proc
        if proc is not None:
            for f in (proc.stdin, proc.stdout):
                try:
                    if f is not None:
                        f.close()  # our copy of the pipe: the writer must still see EOF
                except OSError:
                    pass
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


def _log_time(t: float) -> int:
    t = float(t)
    if not math.isfinite(t) or t <= 0.0:
        return 0
    return min(round(t * 1e9), (1 << 64) - 1)


# --------------------------------------------------------------------------- child
def _fast_writer_class():
    """A Writer that adds a whole batch of tick messages with numpy.

    It uses the private state of ``mcap.writer.Writer`` (1.x); when that is not
    there, :func:`_child_main` falls back to ``Writer.add_message`` per tick.
    """
    from mcap.records import MessageIndex
    from mcap.writer import Writer

    class _ArrayMessageIndex(MessageIndex):
        def __init__(self, channel_id: int) -> None:
            super().__init__(channel_id=channel_id, records=[])
            self.parts: list[np.ndarray] = []

        def write(self, stream) -> None:  # the same bytes MessageIndex.write produces
            from mcap.opcode import Opcode

            entries = np.concatenate(self.parts) if self.parts else np.zeros((0, 2), "<u8")
            stream.start_record(Opcode.MESSAGE_INDEX)
            stream.write2(self.channel_id)
            stream.write4(entries.nbytes)
            stream.write(entries.tobytes())
            stream.finish_record()

    class _BatchWriter(Writer):
        def fast_ok(self) -> bool:
            cb = getattr(self, "_Writer__chunk_builder", None)
            st = getattr(self, "_Writer__statistics", None)
            return (
                cb is not None
                and st is not None
                and callable(getattr(self, "_Writer__maybe_finalize_chunk", None))
                and isinstance(getattr(self, "_Writer__chunk_size", None), int)
                and all(hasattr(cb, a) for a in ("record_writer", "message_indices", "num_messages",
                                                  "message_start_time", "message_end_time"))
                and all(hasattr(st, a) for a in ("message_count", "message_start_time",
                                                  "message_end_time", "channel_message_counts"))
            )

        def add_batch(self, channel_id: int, rows: np.ndarray, log_times: np.ndarray, seq0: int) -> None:
            """``rows``: (n,) of void(stride) = CDR payloads; ``log_times``: (n,) uint64.

            Chunks are cut exactly where ``add_message`` per row would cut them.
            """
            n = len(rows)
            if n == 0:
                return
            s = rows.dtype.itemsize
            rec = np.empty(n, dtype=_record_dtype(s))
            rec["op"] = 0x05
            rec["len"] = 22 + s
            rec["ch"] = channel_id
            rec["seq"] = (np.arange(seq0, seq0 + n, dtype=np.uint64) & 0xFFFFFFFF).astype(np.uint32)
            rec["lt"] = log_times
            rec["pt"] = log_times
            rec["data"] = rows
            rs = rec.dtype.itemsize
            limit = self._Writer__chunk_size  # type: ignore[attr-defined]
            i = 0
            while i < n:
                cb = self._Writer__chunk_builder  # type: ignore[attr-defined]
                # add_message finalizes the chunk right after the first record
                # that takes it past chunk_size
                k = min(n - i, max(1, (limit - cb.record_writer.count) // rs + 1))
                self._add_run(channel_id, rec[i : i + k], log_times[i : i + k])
                self._Writer__maybe_finalize_chunk()  # type: ignore[attr-defined]
                i += k

        def _add_run(self, channel_id: int, rec: np.ndarray, log_times: np.ndarray) -> None:
            cb = self._Writer__chunk_builder  # type: ignore[attr-defined]
            st = self._Writer__statistics  # type: ignore[attr-defined]
            n = len(rec)
            base = cb.record_writer.count
            cb.record_writer.write(rec.tobytes())
            idx = cb.message_indices.get(channel_id)
            if idx is None:
                idx = cb.message_indices[channel_id] = _ArrayMessageIndex(channel_id)
            entries = np.empty((n, 2), "<u8")
            entries[:, 0] = log_times
            entries[:, 1] = base + np.arange(n, dtype=np.uint64) * rec.dtype.itemsize
            idx.parts.append(entries)
            lo, hi = int(log_times.min()), int(log_times.max())
            if cb.num_messages == 0:
                cb.message_start_time = lo
            else:
                cb.message_start_time = min(cb.message_start_time, lo)
            cb.message_end_time = max(cb.message_end_time, hi)
            cb.num_messages += n
            if st.message_count == 0:
                st.message_start_time = lo
            else:
                st.message_start_time = min(st.message_start_time, lo)
            st.message_end_time = max(st.message_end_time, hi)
            st.channel_message_counts[channel_id] += n
            st.message_count += n

    return _BatchWriter


def _record_dtype(s: int) -> np.dtype:
    return np.dtype(
        [("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("lt", "<u8"), ("pt", "<u8"), ("data", f"V{s}")]
    )


class _FrameReader:
    """Frames from the pipe, read without ever being woken by the parent.

    A reader blocked in ``read`` makes every ``os.write`` of the parent wake
    it: on a VM that costs the parent 15-100 us per write and invites the
    scheduler to run the writer on the parent's CPU. So the pipe is read
    non-blocking, and when it is empty the child sleeps ``poll`` seconds. A
    full pipe still wakes a blocked parent as soon as the child reads.
    """

    def __init__(self, fd: int, poll: float = 0.005) -> None:
        self.fd = fd
        self.poll = poll
        self.buf = bytearray()
        self.pos = 0
        self.eof = False
        os.set_blocking(fd, False)

    def next(self) -> tuple[int, bytes] | None:
        """The next complete frame, or None at end of file (a partial last frame is dropped)."""
        while True:
            avail = len(self.buf) - self.pos
            if avail >= _FRAME.size:
                kind, ln = _FRAME.unpack_from(self.buf, self.pos)
                if avail - _FRAME.size >= ln:
                    a = self.pos + _FRAME.size
                    body = bytes(self.buf[a : a + ln])
                    self.pos = a + ln
                    return kind, body
            if self.eof:
                return None
            if self.pos:
                del self.buf[: self.pos]
                self.pos = 0
            try:
                data = os.read(self.fd, 1 << 20)
            except BlockingIOError:
                time.sleep(self.poll)
                continue
            if not data:
                self.eof = True
            else:
                self.buf += data


def _lower_priority() -> None:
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


def _child_main(out_fd: int, inp_fd: int = 0, force_slow: bool = False) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _lower_priority()
    if hasattr(signal, "SIGTSTP"):
        signal.signal(signal.SIGTSTP, signal.SIG_IGN)
    from mcap.writer import CompressionType

    inp = _FrameReader(inp_fd)
    out = open(out_fd, "wb", buffering=1 << 20)
    writer = None
    end: dict[str, Any] | None = None
    ticks = 0
    error = ""
    t0_ns = time.time_ns()
    try:
        frame = inp.next()
        if frame is None:
            raise EOFError("no configuration received")
        kind, body = frame
        if kind != _K_CONFIG:
            raise ValueError("protocol error: the first frame is not the configuration")
        cfg = json.loads(body)
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[
            cfg["compression"]
        ]
        if comp is CompressionType.LZ4:
            try:
                import lz4.frame  # noqa: F401
            except ImportError:
                comp = CompressionType.NONE
        elif comp is CompressionType.ZSTD:
            try:
                import zstandard  # noqa: F401
            except ImportError:
                comp = CompressionType.NONE
        from mcap.writer import __version__ as mcap_version

        writer = _fast_writer_class()(out, chunk_size=cfg["chunk_size"], compression=comp)
        writer.start(profile="", library=f"rtht-rig runlog.writer; mcap-python/{mcap_version}")
        fast = writer.fast_ok() and not force_slow
        sid = writer.register_schema(cfg["schema_name"], "ros2msg", cfg["schema"].encode())
        tick_cid = writer.register_channel(cfg["topic"], "cdr", sid)
        try:
            os.write(1, b"R")  # ready: the parent may stop waiting
        except OSError:
            pass  # the parent did not wait
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
        stride = 4 + 8 * cfg["width"]
        row_dtype = np.dtype([("hdr", "V4"), ("v", "<f8", (cfg["width"],))])
        json_cids: dict[int, int] = {}

        while True:
            frame = inp.next()
            if frame is None:
                break  # end of file; a partial last frame (parent died mid-write) is dropped
            kind, body = frame
            ln = len(body)
            if kind == _K_TICKS:
                n = ln // stride
                rows = np.frombuffer(body, dtype=row_dtype, count=n)
                tt = rows["v"][:, 0]
                with np.errstate(invalid="ignore", over="ignore"):
                    lt = np.where(np.isfinite(tt) & (tt > 0), np.rint(tt * 1e9), 0.0)
                lt = np.minimum(lt, 1.8e19).astype(np.uint64)
                if fast:
                    writer.add_batch(tick_cid, np.frombuffer(body, dtype=f"V{stride}", count=n), lt, ticks)
                else:
                    mv = memoryview(body)
                    for i, x in enumerate(lt.tolist()):
                        writer.add_message(tick_cid, x, bytes(mv[i * stride : (i + 1) * stride]), x,
                                           (ticks + i) & 0xFFFFFFFF)
                ticks += n
            elif kind == _K_JSON:
                key, lt = _JSON_HEAD.unpack_from(body)
                writer.add_message(json_cids[key], lt, body[_JSON_HEAD.size :], lt)
            elif kind == _K_CHANNEL:
                c = json.loads(body)
                s = writer.register_schema(
                    str(c["schema"].get("title", c["topic"])), "jsonschema", json.dumps(c["schema"]).encode()
                )
                json_cids[c["key"]] = writer.register_channel(c["topic"], "json", s)
            elif kind == _K_ATTACH:
                (hl,) = struct.unpack_from("<I", body)
                h = json.loads(body[4 : 4 + hl])
                writer.add_attachment(h["create_time"], 0, h["name"], h["media_type"], body[4 + hl :])
            elif kind == _K_META:
                m = json.loads(body)
                writer.add_metadata(m["name"], _software_metadata() if m["data"] is None else m["data"])
            elif kind == _K_END:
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
            end["ticks_written"] = str(ticks)
            end["writer_seconds"] = f"{(time.time_ns() - t0_ns) * 1e-9:.3f}"
            if error:
                end["writer_error"] = error
            try:
                writer.add_metadata("end", end)
            finally:
                writer.finish()
        out.close()
    return 1 if error else 0


# --------------------------------------------------------------------------- reading
_REC = struct.Struct("<BQ")
_REC_CH = struct.Struct("<BQH")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes
    count: int = 0


@dataclass
class LogContents:
    """Everything :func:`read_log` found in one pass over a file."""

    path: Path
    complete: bool  # footer and closing magic present
    channels: dict[int, ChannelInfo]
    fields: list[Field]  # tick layout (units from the 'fields' metadata)
    ticks: dict[str, np.ndarray]
    json: dict[str, list[tuple[float, Any]]]  # topic -> [(t, obj)]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    attachment_types: dict[str, str]
    start_ns: int | None
    end_ns: int | None

    def topic(self, name: str) -> ChannelInfo | None:
        return next((c for c in self.channels.values() if c.topic == name), None)


def _str(buf, p: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, p)
    return bytes(buf[p + 4 : p + 4 + n]).decode(), p + 4 + n


def _map(buf, p: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, p)
    end = p + 4 + n
    p += 4
    out = {}
    while p < end:
        k, p = _str(buf, p)
        v, p = _str(buf, p)
        out[k] = v
    return out, end


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == "":
        return data
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if kind == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    raise NotMcapError(f"unsupported chunk compression {kind!r}")


def read_log(path: str | os.PathLike, topic: str = DEFAULT_TOPIC, *, ticks: bool = True) -> LogContents:
    """Read a log in one pass: tick arrays, JSON channels, metadata, attachments.

    The tick channel is gathered with numpy through the message indexes that
    follow each chunk (a chunk without them is walked record by record). A
    file without footer (its writer was killed) is read up to its last
    complete record. Raises ``FileNotFoundError`` and :class:`NotMcapError`.
    """
    path = Path(path)
    data = path.read_bytes()
    if data[: len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise NotMcapError(f"{path} is not an MCAP file (bad magic)")
    sc = _Scanner(path, topic, ticks)
    mv = memoryview(data)
    p, n = len(MCAP_MAGIC), len(data)
    in_summary = False
    complete = False
    while p + 9 <= n:
        op, ln = _REC.unpack_from(data, p)
        b, e = p + 9, p + 9 + ln
        if e > n:
            break  # truncated record
        if op == 0x06 and not in_summary:  # chunk, followed by its message indexes
            _, _, usize, _ = struct.unpack_from("<QQQI", data, b)
            comp, q = _str(data, b + 28)
            (clen,) = _U64.unpack_from(data, q)
            raw = _decompress(comp, bytes(mv[q + 8 : q + 8 + clen]), usize)
            index: dict[int, np.ndarray] = {}
            while e + 9 <= n:
                op2, ln2 = _REC.unpack_from(data, e)
                if op2 != 0x07 or e + 9 + ln2 > n:
                    break
                cid, nb = struct.unpack_from("<HI", data, e + 9)
                if nb:
                    index[cid] = np.frombuffer(data, "<u8", count=nb // 8, offset=e + 15).reshape(-1, 2)
                e += 9 + ln2
            if not (index and sc.indexed_chunk(raw, index)):
                sc.walk(raw, 0, len(raw))
        elif op == 0x03:
            sc.on_schema(data, b)
        elif op == 0x04:
            sc.on_channel(data, b)
        elif op == 0x05 and not in_summary:  # a message outside chunks
            sc.walk(mv, p, e)
        elif op == 0x09 and not in_summary:  # attachment
            name, q = _str(data, b + 16)
            media, q = _str(data, q)
            (alen,) = _U64.unpack_from(data, q)
            sc.attachments[name] = bytes(mv[q + 8 : q + 8 + alen])
            sc.att_types[name] = media
        elif op == 0x0C and not in_summary:  # metadata
            name, q = _str(data, b)
            sc.metadata[name], _ = _map(data, q)
        elif op == 0x0F:  # data end: the summary section follows
            in_summary = True
        elif op == 0x02:  # footer
            complete = data[e : e + len(MCAP_MAGIC)] == MCAP_MAGIC
            break
        p = e
    return sc.result(complete)


class _Scanner:
    """State of :func:`read_log`."""

    def __init__(self, path: Path, topic: str, ticks: bool) -> None:
        self.path, self.topic, self.want_ticks = path, topic, ticks
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.tick_cid: int | None = None
        self.tick_rec_len: int | None = None
        self.tick_blocks: list[np.ndarray] = []  # (n, 8 * width) uint8
        self.json_msgs: dict[int, list[tuple[int, bytes]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.att_types: dict[str, str] = {}
        self.tmin: int | None = None
        self.tmax: int | None = None

    # -- records
    def on_schema(self, buf, b: int) -> None:
        (sid,) = _U16.unpack_from(buf, b)
        name, p = _str(buf, b + 2)
        enc, p = _str(buf, p)
        (n,) = _U32.unpack_from(buf, p)
        self.schemas.setdefault(sid, (name, enc, bytes(buf[p + 4 : p + 4 + n])))

    def on_channel(self, buf, b: int) -> None:
        cid, sid = struct.unpack_from("<HH", buf, b)
        if cid in self.channels:
            return
        top, p = _str(buf, b + 4)
        menc, p = _str(buf, p)
        sname, senc, sdata = self.schemas.get(sid, ("", "", b""))
        self.channels[cid] = ChannelInfo(cid, top, menc, sname, senc, sdata)
        if top == self.topic and self.tick_cid is None and senc == "ros2msg" and menc == "cdr":
            self.tick_cid = cid

    def _times(self, lo: int, hi: int) -> None:
        self.tmin = lo if self.tmin is None else min(self.tmin, lo)
        self.tmax = hi if self.tmax is None else max(self.tmax, hi)

    def _tick_len(self, ln: int) -> None:
        if self.tick_rec_len is None:
            self.tick_rec_len = ln
        elif ln != self.tick_rec_len:
            raise NotMcapError(f"{self.path}: tick messages of different sizes ({ln} and {self.tick_rec_len} bytes)")

    def _message(self, buf, o: int, ln: int, ch: int) -> None:
        """A non-tick message record at ``o`` (record start)."""
        c = self.channels.get(ch)
        if c is None:
            return
        c.count += 1
        (lt,) = _U64.unpack_from(buf, o + 15)
        self._times(lt, lt)
        if c.message_encoding == "json":
            self.json_msgs.setdefault(ch, []).append((lt, bytes(buf[o + 31 : o + 9 + ln])))

    # -- chunk content
    def walk(self, buf, p: int, end: int) -> None:
        """Records in ``buf[p:end]`` one by one."""
        unpack = _REC_CH.unpack_from
        tick = self.tick_cid
        starts: list[int] = []
        while p + 11 <= end:
            op, ln, ch = unpack(buf, p)
            if op == 0x05:
                if ch == tick and tick is not None:
                    starts.append(p)
                    self._tick_len(ln)
                else:
                    self._message(buf, p, ln, ch)
            elif op == 0x03:
                self.on_schema(buf, p + 9)
            elif op == 0x04:
                self.on_channel(buf, p + 9)
                tick = self.tick_cid
            p += 9 + ln
        if starts:
            self._ticks(np.frombuffer(buf, np.uint8), np.asarray(starts, np.int64))

    def indexed_chunk(self, raw: bytes, index: dict[int, np.ndarray]) -> bool:
        """Use the message indexes; False if they do not fit the chunk (then walk it)."""
        u8 = np.frombuffer(raw, np.uint8)
        offs = np.sort(np.concatenate([v[:, 1] for v in index.values()])).astype(np.int64)
        if len(offs) == 0 or offs[0] < 0 or offs[-1] + 31 > len(raw) or not np.all(u8[offs] == 0x05):
            return False
        lens = _gather_u64(u8, offs + 1)
        ends = offs + 9 + lens
        if ends[-1] > len(raw) or np.any(ends[:-1] > offs[1:]):
            return False
        # the gaps between indexed messages hold the schema and channel records
        gap_a = np.concatenate([[0], ends])
        gap_b = np.concatenate([offs, [len(raw)]])
        for a, b in zip(gap_a[gap_a < gap_b].tolist(), gap_b[gap_a < gap_b].tolist()):
            self.walk(raw, a, b)
        for ch, entries in index.items():
            o = np.sort(entries[:, 1].astype(np.int64))
            if ch == self.tick_cid:
                ln = _gather_u64(u8, o + 1)
                if np.any(ln != ln[0]):
                    raise NotMcapError(f"{self.path}: tick messages of different sizes")
                self._tick_len(int(ln[0]))
                self._ticks(u8, o)
            else:
                for oo in o.tolist():
                    (ln1,) = _U64.unpack_from(raw, oo + 1)
                    self._message(raw, oo, ln1, ch)
        return True

    def _ticks(self, u8: np.ndarray, o: np.ndarray) -> None:
        """Tick records starting at offsets ``o`` (sorted) of ``u8``."""
        c = self.channels[self.tick_cid]  # type: ignore[index]
        c.count += len(o)
        lt = _gather_u64(u8, o[[0, -1]] + 15)
        self._times(int(lt.min()), int(lt.max()))
        if not self.want_ticks:
            return
        rec = int(self.tick_rec_len)  # type: ignore[arg-type]
        if bytes(u8[o[0] + 31 : o[0] + 35]) != CDR_HEADER:
            raise NotMcapError(f"{self.path}: tick payload is not little-endian CDR")
        # runs of back-to-back tick records are strided views: one copy each
        brk = np.flatnonzero(np.diff(o) != 9 + rec) + 1
        for a, b in zip(np.concatenate([[0], brk]).tolist(), np.concatenate([brk, [len(o)]]).tolist()):
            start, cnt = int(o[a]), b - a
            block = u8[start : start + cnt * (9 + rec)].reshape(cnt, 9 + rec)
            self.tick_blocks.append(block[:, 35 : 9 + rec])

    def result(self, complete: bool) -> LogContents:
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
            width = sum(f.size for f in fields)
            if self.want_ticks:
                if self.tick_rec_len is not None and self.tick_rec_len != 26 + 8 * width:
                    raise NotMcapError(f"{self.path}: tick payload size does not match the schema ({width} doubles)")
                if self.tick_blocks:
                    table = np.concatenate(self.tick_blocks).view("<f8")
                else:
                    table = np.zeros((0, width))
                cols = np.ascontiguousarray(table.T)  # one transposing pass, then rows are fields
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


def _gather_u64(u8: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Little-endian uint64 values at byte offsets ``at`` of ``u8``."""
    return u8[at[:, None] + np.arange(8)].copy().view("<u8")[:, 0].astype(np.int64)


def read_ticks(path: str | os.PathLike, topic: str = DEFAULT_TOPIC) -> dict[str, np.ndarray]:
    """The tick channel as arrays: name -> (N,) or (N, size) float64."""
    log = read_log(path, topic)
    if log.topic(topic) is None:
        raise KeyError(f"{path}: no ros2msg/cdr channel {topic!r}")
    return log.ticks


def read_json_channel(path: str | os.PathLike, topic: str) -> list[tuple[float, dict]]:
    """``[(t, obj)]`` of a JSON channel, t = log time in s."""
    return read_log(path, ticks=False).json.get(topic, [])


def read_attachments(path: str | os.PathLike) -> dict[str, bytes]:
    return read_log(path, ticks=False).attachments


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    return read_log(path, ticks=False).metadata


# --------------------------------------------------------------------------- bench
def _bench(argv: list[str]) -> int:
    """``python -m runlog.writer bench``: record() cost, writer throughput, worst block."""
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(prog="python -m runlog.writer bench")
    ap.add_argument("--ticks", type=int, default=600_000, help="ticks per phase (600k = 60 s at 10 kHz)")
    ap.add_argument("--width", type=int, default=25)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--compression", default="lz4")
    ap.add_argument("--rate", type=float, default=0.0,
                    help="pace the timed phase at this tick rate [Hz] (0: as fast as possible)")
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    fields = [Field("t", unit="s")] + [Field(f"x{i}") for i in range(a.width - 1)]
    rng = np.random.default_rng(0)
    walk = [tuple(r) for r in np.cumsum(rng.normal(size=(4096, a.width - 1)) * 1e-3, axis=0).tolist()]
    tmp = tempfile.mkdtemp()
    pc = time.perf_counter

    # 1) throughput: a bare loop, end to end (until the file is complete)
    out1 = a.out or os.path.join(tmp, "throughput.mcap")
    t_open = pc()
    lg = McapLogger(out1, fields, batch=a.batch, compression=a.compression)
    t_start = pc()
    rec = lg.record
    row = walk[7]
    k = a.batch - 1
    windows = []
    for w in range(40):  # windows of batch - 1 calls: no pipe write inside
        lg.flush()
        c0 = pc()
        for i in range(k):
            rec(i * 1e-4, *row)
        windows.append((pc() - c0) / k)
    per_call = float(np.median(windows))
    k *= 40
    t0 = pc()
    for i in range(a.ticks):
        rec(i * 1e-4, *walk[i & 4095])
    t_rec = pc() - t0
    lg.close()
    t_total = pc() - t0
    size = os.path.getsize(out1)

    # 2) worst block: every call timed, optionally paced to a real-time rate
    out2 = os.path.join(tmp, "timed.mcap")
    lg = McapLogger(out2, fields, batch=a.batch, compression=a.compression)
    rec = lg.record
    worst = [0.0, 0.0]  # calls that only pack / calls that also write a batch to the pipe
    hist = [[0] * 8, [0] * 8]  # <1us, <10us, <100us, <1ms, <10ms, <100ms, <1s, more
    dt = 1.0 / a.rate if a.rate else 0.0
    floor, log10 = math.floor, math.log10
    b = a.batch
    t_begin = pc()
    for i in range(a.ticks):
        if dt:
            while pc() - t_begin < i * dt:
                pass
        c0 = pc()
        rec(i * 1e-4, *walk[i & 4095])
        d = pc() - c0
        w = 1 if i % b == b - 1 else 0
        if d > worst[w]:
            worst[w] = d
        hist[w][min(7, max(0, floor(log10(max(d, 1e-12))) + 7))] += 1
    c0 = pc()
    lg.flush()
    worst[1] = max(worst[1], pc() - c0)
    lg.close()

    import shutil

    shutil.rmtree(tmp, ignore_errors=True)  # the logs themselves (not --out)
    print(f"logger start-up (constructor)   {1e3 * (t_start - t_open):8.2f} ms")
    print(f"record() warm, no pipe write    {1e6 * per_call:8.3f} us/call (median of 40 windows; width {a.width},"
          " *args from a tuple)")
    print(f"record() mean, burst            {1e6 * t_rec / a.ticks:8.3f} us/call (incl. pipe writes)")
    print(f"writer throughput end-to-end    {(a.ticks + k) / t_total:10.0f} ticks/s (record..file complete)")
    print(f"file size {size / 1e6:.2f} MB = {size / (a.ticks + k):.1f} B/tick ({a.compression})")
    mode = f"paced at {a.rate:g} Hz" if a.rate else "burst"
    print(f"timed phase ({a.ticks} ticks, {mode}): worst record()/flush() block {1e3 * max(worst):.3f} ms")
    for w, what in ((0, "pack only"), (1, "pipe write")):
        print(f"  {what:<10} worst {1e3 * worst[w]:8.3f} ms; <1us %d, <10us %d, <100us %d, <1ms %d, "
              "<10ms %d, <100ms %d, <1s %d, more %d" % tuple(hist[w]))
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "--writer-child":
        sys.exit(_child_main(int(sys.argv[2]), force_slow=os.environ.get("RIG_MCAPLOG_SLOW") == "1"))
    if len(sys.argv) >= 2 and sys.argv[1] == "bench":
        sys.exit(_bench(sys.argv[2:]))
    print("usage: python -m runlog.writer bench [--ticks N] [--width W] [--rate HZ]\n"
          "(--writer-child FD is the writer process started by McapLogger)", file=sys.stderr)
    sys.exit(2)
