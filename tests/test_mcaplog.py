"""The MCAP run logger: values, standard readers, robustness, cost."""
from __future__ import annotations

import io
import json
import os
import re
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from runlog import (
    Field,
    McapLogger,
    McapWriterError,
    parse_schema,
    read_attachments,
    read_json_channel,
    read_log,
    read_metadata,
    read_ticks,
    schema_text,
)
from runlog.child import CDR_HEADER

ROOT = Path(__file__).resolve().parents[1]
FIELDS = [Field("t", unit="s", description="run time"), Field("gap", 3, "m", "interface gap"),
          Field("mu", unit="1/s"), Field("theta", 4, "m")]
WIDTH = 1 + 3 + 1 + 4


def _rows(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(n, WIDTH)) * 10.0 ** rng.integers(-300, 300, size=(n, WIDTH))
    rows[:, 0] = np.arange(n) * 1e-4
    return rows


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype="<f8").view("<u8")


def _chunk_records(raw: bytes) -> list:
    """The records of a decompressed chunk, parsed by mcap (a chunk has no footer: it ends at EndOfFile)."""
    from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    from mcap.stream_reader import StreamReader

    out, records = [], StreamReader(io.BytesIO(raw), skip_magic=True).records
    while True:
        try:
            out.append(next(records))
        except EndOfFile:
            return out


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# ---------------------------------------------------------------------------- values
def test_round_trip_is_bit_exact(tmp_path):
    rows = _rows(3000)
    # special values survive unchanged
    rows[5, 1:5] = [-0.0, np.inf, -np.inf, 5e-324]
    rows[6, 1] = np.frombuffer(np.uint64(0x7FF8DEADBEEF0001).tobytes(), "<f8")[0]  # NaN with payload
    path = tmp_path / "rt.mcap"
    with McapLogger(path, FIELDS, batch=64) as lg:
        assert lg.width == WIDTH
        for r in rows[:2000].tolist():
            lg.record(*r)
        for r in rows[2000:]:
            lg.record_array(np.ascontiguousarray(r))
        assert lg.ticks == 3000
    ticks = read_ticks(path)
    assert list(ticks) == ["t", "gap", "mu", "theta"]
    assert ticks["t"].shape == (3000,) and ticks["gap"].shape == (3000, 3) and ticks["theta"].shape == (3000, 4)
    got = np.column_stack([ticks["t"], ticks["gap"], ticks["mu"], ticks["theta"]])
    np.testing.assert_array_equal(_bits(got), _bits(rows))


def test_record_rejects_wrong_width(tmp_path):
    with McapLogger(tmp_path / "w.mcap", FIELDS, wait_ready=False) as lg:
        with pytest.raises(Exception):
            lg.record(0.0, 1.0)
        with pytest.raises(TypeError):
            lg.record_array(np.arange(WIDTH))  # int64: same size, wrong type
        with pytest.raises(ValueError):
            lg.record_array(np.zeros(WIDTH - 1))
        lg.record(*([0.0] * WIDTH))
    assert len(read_ticks(tmp_path / "w.mcap")["t"]) == 1


def test_record_rows_round_trip_with_record_and_record_array(tmp_path):
    rows = _rows(5000, seed=17)
    path = tmp_path / "rows.mcap"
    with McapLogger(path, FIELDS, batch=64, wait_ready=False) as lg:
        assert (lg.width, lg.batch, lg.pending) == (WIDTH, 64, 0)
        for r in rows[:10].tolist():
            lg.record(*r)
        lg.record_rows(rows[10:40])  # fits the buffer: pending, like record()
        assert lg.pending == 40 and lg.ticks == 40
        lg.record_array(np.ascontiguousarray(rows[40]))
        lg.record_rows(rows[41:3041])  # pending + 3000 rows leave together
        assert lg.pending == 0 and lg.ticks == 3041
        lg.record_rows(rows[3041:4000][::-1][::-1])  # a view: copied as needed
        lg.record_rows(np.asfortranarray(rows[4000:4500]))  # not C-contiguous
        lg.record_rows(np.zeros((0, WIDTH)))  # nothing
        for r in rows[4500:4510].tolist():
            lg.record(*r)
        lg.record_rows(rows[4510:])
        assert lg.ticks == 5000
    ticks = read_ticks(path)
    got = np.column_stack([ticks["t"], ticks["gap"], ticks["mu"], ticks["theta"]])
    np.testing.assert_array_equal(_bits(got), _bits(rows))


def test_record_rows_hands_over_with_one_write_per_frame(tmp_path, monkeypatch):
    import runlog.writer as writer_module

    calls = []
    real_write, real_writev = os.write, os.writev
    rows = _rows(2000, seed=19)
    path = tmp_path / "frames.mcap"
    with McapLogger(path, FIELDS, batch=64) as lg:
        monkeypatch.setattr(os, "write", lambda fd, b: calls.append(("write", len(b))) or real_write(fd, b))
        monkeypatch.setattr(os, "writev", lambda fd, bs: calls.append(("writev", sum(map(len, bs))))
                            or real_writev(fd, bs))
        lg.record_rows(rows[:63])  # fills the buffer but one row: no write
        assert calls == []
        lg.record_rows(rows[63:1000])  # 63 pending + 937 rows: one frame, one system call
        assert calls == [("writev", 8 + 1000 * 8 * WIDTH)]
        calls.clear()
        # frames of at most _MAX_FRAME bytes: 1000 rows leave as 600 + 400, one system call each
        monkeypatch.setattr(writer_module, "_MAX_FRAME", 600 * 8 * WIDTH)
        lg.record_rows(rows[1000:2000])
        assert calls == [("writev", 8 + 600 * 8 * WIDTH), ("writev", 8 + 400 * 8 * WIDTH)]
        monkeypatch.undo()
    np.testing.assert_array_equal(_bits(read_ticks(path)["theta"]), _bits(rows[:, 5:]))


def test_record_rows_rejects_wrong_arrays(tmp_path):
    with McapLogger(tmp_path / "bad_rows.mcap", FIELDS, wait_ready=False) as lg:
        with pytest.raises(TypeError):
            lg.record_rows(np.zeros((3, WIDTH), dtype=np.float32))
        with pytest.raises(TypeError):
            lg.record_rows(np.zeros((3, WIDTH), dtype=np.int64))
        with pytest.raises(TypeError):
            lg.record_rows([[0.0] * WIDTH])
        with pytest.raises(ValueError):
            lg.record_rows(np.zeros((3, WIDTH + 1)))
        with pytest.raises(ValueError):
            lg.record_rows(np.zeros(WIDTH))
        lg.record_rows(np.ones((2, WIDTH)))
    with pytest.raises(McapWriterError):
        lg.record_rows(np.ones((2, WIDTH)))
    np.testing.assert_array_equal(read_ticks(tmp_path / "bad_rows.mcap")["mu"], [1.0, 1.0])


def test_field_validation(tmp_path):
    with pytest.raises(ValueError):
        Field("Bad-Name")
    with pytest.raises(ValueError):
        Field("x", size=0)
    with pytest.raises(ValueError):
        McapLogger(tmp_path / "a.mcap", [Field("t", 2)])
    with pytest.raises(ValueError):
        McapLogger(tmp_path / "b.mcap", [Field("t"), Field("x"), Field("x")])
    with pytest.raises(FileNotFoundError):
        McapLogger(tmp_path / "no" / "such" / "dir.mcap", FIELDS)


def test_schema_text_and_parse():
    text = schema_text(FIELDS)
    assert "float64[3] gap  # m, interface gap" in text
    assert "float64 mu  # 1/s\n" in text
    assert "float64[4] theta  # m" in text
    assert parse_schema(text) == [Field("t", 1, "s", "run time"), Field("gap", 3, "m", "interface gap"),
                                  Field("mu", 1, "1/s", ""), Field("theta", 4, "m", "")]


# ---------------------------------------------------------------------------- standard readers
@pytest.fixture(scope="module")
def full_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "full.mcap"
    rows = _rows(1500, seed=3)
    with McapLogger(
        path,
        FIELDS,
        config_toml="[case]\nmu = 10.0\n",
        attachments={"rig.xml": b"<mujoco model='rig'/>", "notes.txt": "hello"},
        metadata={"run": {"experiment": "unit", "y_amp_ref": 0.0125}},
        batch=100,
        chunk_size=32 * 1024,
    ) as lg:
        for i, r in enumerate(rows.tolist()):
            lg.record(*r)
            if i == 700:
                lg.event(r[0], "phase", "adaptation starts", phase=1, theta=np.arange(2.0))
        lg.event(0.15, "violation", "P_in below P_lim", p_in=float("nan"))
        lg.message("/identification", 0.01, {"lambda_max": np.float64(2.5), "H": [[1.0, -0.5]]})
        lg.message("/summary", 0.2, {"gap_final": 1e-6, "ok": True})
    return path, rows


def test_standard_reader_decodes_ticks_by_field_name(full_log):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, rows = full_log
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 1500 + 4
        got = []
        for i, (schema, channel, message, tick) in enumerate(reader.iter_decoded_messages(topics=["/hybrid/tick"])):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert message.data[:4] == CDR_HEADER and len(message.data) == 4 + 8 * WIDTH
            assert message.log_time == message.publish_time == round(rows[i, 0] * 1e9)
            assert message.sequence == i + 1          # the writer numbers from 1
            got.append([tick.t, *tick.gap, tick.mu, *tick.theta])
    np.testing.assert_array_equal(_bits(np.array(got)), _bits(rows))


def test_json_channels_decode_with_json(full_log):
    from mcap.reader import make_reader

    path, _ = full_log
    seen = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=["/events", "/identification", "/summary"]):
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            json.loads(schema.data)
            # strict JSON: no NaN/Infinity tokens
            obj = json.loads(message.data, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
            seen.setdefault(channel.topic, []).append((message.log_time, obj))
    kinds = [o["kind"] for _, o in seen["/events"]]
    assert sorted(kinds) == ["phase", "violation"]
    phase = next(o for _, o in seen["/events"] if o["kind"] == "phase")
    assert phase["data"] == {"phase": 1, "theta": [0.0, 1.0]} and phase["message"] == "adaptation starts"
    viol = next(o for _, o in seen["/events"] if o["kind"] == "violation")
    assert viol["data"] == {"p_in": None}
    assert seen["/identification"][0][1] == {"lambda_max": 2.5, "H": [[1.0, -0.5]]}
    # our reader gives the same
    ev = read_json_channel(path, "/events")
    assert [o["kind"] for _, o in ev] == ["phase", "violation"]
    assert ev[1][0] == pytest.approx(0.15)
    assert read_json_channel(path, "/summary") == [(pytest.approx(0.2), {"gap_final": 1e-6, "ok": True})]


def test_attachments_and_metadata(full_log):
    from mcap.reader import make_reader

    path, _ = full_log
    with open(path, "rb") as f:
        reader = make_reader(f)
        att = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert att["config.toml"] == ("application/toml", b"[case]\nmu = 10.0\n")
    assert att["rig.xml"] == ("application/xml", b"<mujoco model='rig'/>")
    assert att["notes.txt"][1] == b"hello"
    assert read_attachments(path) == {k: v[1] for k, v in att.items()}
    assert meta["run"] == {"experiment": "unit", "y_amp_ref": "0.0125"}
    sw = meta["software"]
    for key in ("rtht-rig", "python", "mujoco", "numpy", "mcap"):
        assert sw[key], key
    assert sw["numpy"] == np.__version__
    assert json.loads(meta["fields"]["gap"]) == {"size": 3, "unit": "m", "description": "interface gap"}
    assert meta["end"]["status"] == "closed" and meta["end"]["ticks_written"] == "1500"
    assert read_metadata(path) == meta
    log = read_log(path)
    assert log.complete
    assert [f.unit for f in log.fields] == ["s", "m", "1/s", "m"]
    assert {c.topic: c.count for c in log.channels.values()} == {
        "/hybrid/tick": 1500, "/events": 2, "/identification": 1, "/summary": 1}


def test_public_api_writer_records_decode_and_its_indexes_agree(tmp_path):
    """The one writer path (the writer process's McapFile): mcap_ros2 decodes the rows, the summary fits."""
    import lz4.frame
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message, MessageIndex
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    rows = _rows(2500, seed=5)
    path = tmp_path / "public.mcap"
    with McapLogger(path, FIELDS, batch=97, chunk_size=64 * 1024, wait_ready=False) as lg:
        for i, r in enumerate(rows.tolist()):
            lg.record(*r)
            if i % 600 == 0:
                lg.event(r[0], "tick", f"at {i}")
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(m.sequence, [d.t, *d.gap, d.mu, *d.theta])
                   for _, _, m, d in reader.iter_decoded_messages(topics=["/hybrid/tick"])]
        summary = reader.get_summary()
    assert [s for s, _ in decoded] == list(range(1, 2501))     # the writer numbers from 1
    np.testing.assert_array_equal(_bits(np.array([v for _, v in decoded])), _bits(rows))
    np.testing.assert_array_equal(_bits(read_ticks(path)["gap"]), _bits(rows[:, 1:4]))  # our reader agrees

    by_topic = {c.topic: c.id for c in summary.channels.values()}
    tick, events = by_topic["/hybrid/tick"], by_topic["/events"]
    st = summary.statistics
    assert st.message_count == 2500 + 5
    assert dict(st.channel_message_counts) == {tick: 2500, events: 5}
    assert st.chunk_count == len(summary.chunk_indexes) > 3  # several chunks
    assert (st.message_start_time, st.message_end_time) == (0, round(rows[-1, 0] * 1e9))

    indexed = {tick: 0, events: 0}
    with open(path, "rb") as f:
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset)
            chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            assert isinstance(chunk, Chunk) and chunk.compression == ci.compression == "lz4"
            assert (chunk.message_start_time, chunk.message_end_time) == (ci.message_start_time, ci.message_end_time)
            assert len(chunk.data) == ci.compressed_size and chunk.uncompressed_size == ci.uncompressed_size
            # the message indexes follow the chunk record, within message_index_length
            mi_start = ci.chunk_start_offset + ci.chunk_length
            raw = lz4.frame.decompress(chunk.data)
            in_chunk = [r for r in _chunk_records(raw) if isinstance(r, Message)]
            entries = []
            for cid, off in ci.message_index_offsets.items():
                assert mi_start <= off < mi_start + ci.message_index_length
                f.seek(off)
                mi = next(StreamReader(f, skip_magic=True).records)
                assert isinstance(mi, MessageIndex) and mi.channel_id == cid
                for log_time, moff in mi.records:  # each entry points at its message
                    msg = next(StreamReader(io.BytesIO(raw[moff:]), skip_magic=True).records)
                    assert isinstance(msg, Message) and msg.channel_id == cid and msg.log_time == log_time
                    entries.append((moff, cid))
                indexed[cid] += len(mi.records)
            assert len(entries) == len(in_chunk)  # every message of the chunk is indexed, once
            assert min(m.log_time for m in in_chunk) == ci.message_start_time
            assert max(m.log_time for m in in_chunk) == ci.message_end_time
    assert indexed == {tick: 2500, events: 5}


# ---------------------------------------------------------------------------- robustness
def test_the_reader_parses_message_indexes_as_mcap_does_and_rejects_one_that_does_not_fit(tmp_path):
    """The reader parses a MessageIndex record with numpy (mcap's parser costs ~1 us per message): the
    offsets are mcap's, and an index offset that points elsewhere, or at another channel's index, is a
    damaged file."""
    from mcap.reader import make_reader
    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader

    from runlog.reader import NotMcapError, _Reader

    path = tmp_path / "index.mcap"
    with McapLogger(path, FIELDS, batch=97, chunk_size=64 * 1024, wait_ready=False) as lg:
        for i, r in enumerate(_rows(3000, seed=7).tolist()):
            lg.record(*r)
            if i % 700 == 0:
                lg.event(r[0], "tick", f"at {i}")
    rd = _Reader(path, "/hybrid/tick", ticks=True)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        n = 0
        for ci in summary.chunk_indexes:
            for cid, off in ci.message_index_offsets.items():
                f.seek(off)
                mi = next(StreamReader(f, skip_magic=True).records)
                assert isinstance(mi, MessageIndex)
                got = rd._message_index(f, off, cid)
                assert got.dtype == np.int64 and got.tolist() == [o for _, o in mi.records]
                n += len(got)
                other = next(c for c in summary.channels if c != cid)
                with pytest.raises(NotMcapError, match=f"message index of channel {other}"):
                    rd._message_index(f, off, other)
            with pytest.raises(NotMcapError, match="does not point at the message index"):
                rd._message_index(f, ci.chunk_start_offset, cid)          # a chunk, not an index
        assert n == summary.statistics.message_count == 3000 + 5


def test_exception_inside_with_leaves_a_readable_file(tmp_path):
    path = tmp_path / "exc.mcap"
    rows = _rows(1234, seed=7)
    with pytest.raises(RuntimeError, match="boom"):
        with McapLogger(path, FIELDS, wait_ready=False) as lg:
            for r in rows.tolist():
                lg.record(*r)
            raise RuntimeError("boom")
    assert lg.closed
    log = read_log(path)
    assert log.complete
    np.testing.assert_array_equal(_bits(log.ticks["theta"]), _bits(rows[:, 5:]))
    assert log.metadata["end"]["status"] == "exception"
    assert "boom" in log.metadata["end"]["reason"]


def test_close_is_idempotent_and_reaps_the_writer(tmp_path):
    lg = McapLogger(tmp_path / "c.mcap", FIELDS)
    pid = lg._proc.pid
    lg.record(*([1.0] * WIDTH))
    lg.close()
    lg.close()
    with pytest.raises(McapWriterError):
        lg.record(*([1.0] * WIDTH))
    with pytest.raises(McapWriterError):
        lg.event(0.0, "x", "y")
    stat = Path(f"/proc/{pid}/stat")
    assert not stat.exists() or stat.read_text().split()[2] != "Z"  # reaped, no zombie
    assert len(read_ticks(tmp_path / "c.mcap")["t"]) == 1


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_process_does_not_hold_the_pipe_open(tmp_path):
    path = tmp_path / "fork.mcap"
    lg = McapLogger(path, FIELDS)
    lg.record(*([1.0] * WIDTH))
    pid = os.fork()
    if pid == 0:  # the forked child: the logger is unusable here and the pipe closed
        ok = lg.closed
        try:
            lg.record(*([2.0] * WIDTH))
            ok = False
        except McapWriterError:
            pass
        time.sleep(1.0)
        os._exit(0 if ok else 1)
    try:
        lg.record(*([3.0] * WIDTH))
        t0 = time.monotonic()
        lg.close()  # would hang until the forked child exits if it held the pipe
        assert time.monotonic() - t0 < 0.7
    finally:
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    np.testing.assert_array_equal(read_ticks(path)["mu"], [1.0, 3.0])


def test_pipe_is_enlarged(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    limit = int(Path("/proc/sys/fs/pipe-max-size").read_text())
    if limit < 1 << 20:
        pytest.skip("pipe-max-size below 1 MiB")
    with McapLogger(tmp_path / "p.mcap", FIELDS, wait_ready=False) as lg:
        assert fcntl.fcntl(lg._fd, getattr(fcntl, "F_GETPIPE_SZ", 1032)) == 1 << 20


_SCRIPT = """
import os, signal, sys, time
# as from a terminal: a shell that starts the suite in the background leaves SIGINT ignored, and
# Python then installs no KeyboardInterrupt handler of its own
signal.signal(signal.SIGINT, signal.default_int_handler)
from runlog import McapLogger, Field
fields = [Field("t", unit="s"), Field("x", 2)]
mode = sys.argv[2]
spare = mode.endswith("_spare")     # the logger under test writes through the writer a first log kept
mode = mode.removesuffix("_spare")
if spare:
    McapLogger(sys.argv[1] + ".first", fields, keep_writer=True).close()
    kept = __import__("runlog.writer").writer._spare.proc.pid
lg = McapLogger(sys.argv[1], fields, batch=100, keep_writer=spare)
assert not spare or lg._proc.pid == kept
if mode == "atexit":
    for i in range(333):
        lg.record(i * 1e-3, i, -i)
    sys.exit(0)           # never closed: atexit finishes the file
with lg:
    i = 0
    for i in range(1050):
        lg.record(i * 1e-3, i, -i)
    lg.flush()
    for i in range(1050, 1080):  # recorded, not flushed
        lg.record(i * 1e-3, i, -i)
    print("ready", lg._proc.pid, flush=True)
    if mode == "kill":
        time.sleep(60)
    i = 1080
    while True:               # until Ctrl-C
        lg.record(i * 1e-3, i, -i)
        i += 1
        if i % 100 == 0:
            time.sleep(0.001)
"""


def _start_script(tmp_path, mode):
    script = tmp_path / "logger_script.py"
    script.write_text(textwrap.dedent(_SCRIPT))
    path = tmp_path / f"{mode}.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(path), mode], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_child_env(), process_group=0)
    return proc, path


def _wait_writer_done(pid: int, timeout: float = 15.0) -> None:
    stat = Path(f"/proc/{pid}/stat")
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if stat.read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return
        except (FileNotFoundError, ProcessLookupError):
            return
        time.sleep(0.02)
    raise AssertionError("the writer process did not finish")


def _check_ticks(path, at_least, exactly=None):
    from mcap.reader import make_reader

    log = read_log(path)
    assert log.complete, "no footer: the writer did not finish the file"
    with open(path, "rb") as f:  # the standard reader sees the summary
        assert make_reader(f).get_summary() is not None
    t, x = log.ticks["t"], log.ticks["x"]
    n = len(t)
    assert n >= at_least
    if exactly is not None:
        assert n == exactly
    np.testing.assert_array_equal(x[:, 0], np.arange(n))
    np.testing.assert_array_equal(x[:, 1], -np.arange(n))
    return log


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_the_writer_yields_while_logging_and_not_while_closing(tmp_path, monkeypatch):
    """At SCHED_IDLE the writer runs only on a core nothing else wants; on a machine that other work
    keeps busy its close would wait for that work (a Ctrl-C'd run hung for 40 s under two busy
    processes). close() gives it the normal policy back before it waits."""
    import runlog.writer as W
    from runlog.child import normal_priority

    seen = []
    real = W.normal_priority
    monkeypatch.setattr(W, "normal_priority", lambda pid: seen.append((pid, os.sched_getscheduler(pid))) or real(pid))
    lg = McapLogger(tmp_path / "p.mcap", [Field("t", unit="s")], batch=10)
    pid = lg._proc.pid
    lg.record(0.0)
    lg.close()
    assert seen == [(pid, os.SCHED_IDLE)]          # idle while logging, raised once, at close
    # the function itself, on a process of our own at SCHED_IDLE
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        os.sched_setscheduler(p.pid, os.SCHED_IDLE, os.sched_param(0))
        took = normal_priority(p.pid)
        assert (os.sched_getscheduler(p.pid) == os.SCHED_OTHER) == took
        if os.geteuid() == 0:
            assert took
    finally:
        p.kill()
        p.wait()


@pytest.mark.parametrize("spare", ["", "_spare"])
def test_ctrl_c_of_the_process_group_leaves_a_readable_file(tmp_path, spare):
    proc, path = _start_script(tmp_path, "sigint" + spare)
    try:
        line = proc.stdout.readline()
        assert line.startswith("ready"), proc.stderr.read()
        time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert "KeyboardInterrupt" in err
    log = _check_ticks(path, at_least=1080)
    assert log.metadata["end"]["status"] == "interrupted"


@pytest.mark.parametrize("spare", ["", "_spare"])
def test_sigkill_of_the_logging_process_leaves_a_complete_file(tmp_path, spare):
    proc, path = _start_script(tmp_path, "kill" + spare)
    try:
        line = proc.stdout.readline()
        assert line.startswith("ready"), proc.stderr.read()
        writer_pid = int(line.split()[1])
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    _wait_writer_done(writer_pid)
    # every flushed tick is there; the 30 unflushed ones (< batch) are lost
    log = _check_ticks(path, at_least=1050, exactly=1050)
    assert log.metadata["end"]["status"] == "eof"


@pytest.mark.parametrize("spare", ["", "_spare"])
def test_never_closed_logger_is_finished_at_exit(tmp_path, spare):
    proc, path = _start_script(tmp_path, "atexit" + spare)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    log = _check_ticks(path, at_least=333, exactly=333)
    assert log.metadata["end"]["status"] == "atexit"


def test_a_logger_with_a_backlog_never_waits_for_a_stopped_writer_and_loses_nothing(tmp_path):
    """backlog_max_bytes: with the writer stopped (SIGSTOP: a writer that gets no CPU) 8 MB of rows go
    in without a wait, past the 1 MiB pipe, held in order; once it runs again close() hands them over
    and every row is in the file, bit for bit. Without a backlog the same writes would wait for the
    writer for ever (the alarm turns that into a failure, not a hung suite)."""
    path = tmp_path / "backlog.mcap"
    rows = _rows(75_000, seed=5)                       # ~5.4 MB of rows, incompressible
    lg = McapLogger(path, FIELDS, backlog_max_bytes=64 << 20)
    os.kill(lg._proc.pid, signal.SIGSTOP)
    old = signal.signal(signal.SIGALRM, lambda *a: pytest.fail("a write waited for the stopped writer"))
    signal.alarm(60)
    try:
        for i in range(0, len(rows), 500):
            lg.record_rows(rows[i:i + 500])
            lg.event(float(rows[i, 0]), "marker", f"block {i // 500}")
        held = lg.backlog_peak_bytes
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        os.kill(lg._proc.pid, signal.SIGCONT)
    assert held > 4 << 20                              # most of it was held here, not in the pipe
    lg.close()
    log = read_log(path)
    assert log.complete and log.metadata["end"]["status"] == "closed"
    got = np.column_stack([log.ticks["t"], log.ticks["gap"], log.ticks["mu"], log.ticks["theta"]])
    np.testing.assert_array_equal(_bits(got), _bits(rows))
    assert [m["message"] for _, m in log.json["/events"] if m["kind"] == "marker"] == [f"block {i}" for i in range(150)]


def test_real_time_blocks_of_at_most_pipe_buf_skip_the_sigint_mask_and_a_full_pipe_still_holds_them(tmp_path,
                                                                                                        monkeypatch):
    """A block that fits in PIPE_BUF goes to the non-blocking pipe in one all-or-nothing write, without
    the two sigmask calls (no signal can cut it); once the pipe is full (writer stopped) the blocks are
    held in order as any write, and every row is in the file, bit for bit."""
    import select

    path = tmp_path / "small.mcap"
    rows = _rows(75_000, seed=6)
    lg = McapLogger(path, FIELDS, backlog_max_bytes=64 << 20, batch=16)
    assert 8 + 16 * 8 * WIDTH <= select.PIPE_BUF
    calls = []
    real = signal.pthread_sigmask
    monkeypatch.setattr(signal, "pthread_sigmask", lambda *a: (calls.append(a), real(*a))[1])
    for i in range(0, 1600, 16):
        lg.record_rows(rows[i:i + 16])
    assert calls == [] and lg.backlog_peak_bytes == 0
    os.kill(lg._proc.pid, signal.SIGSTOP)
    try:
        for i in range(1600, len(rows), 16):
            lg.record_rows(rows[i:i + 16])
        held = lg.backlog_peak_bytes
    finally:
        os.kill(lg._proc.pid, signal.SIGCONT)
    assert held > 3 << 20 and calls                    # the full pipe: held, through the masked write
    lg.close()
    log = read_log(path)
    assert log.complete and log.metadata["end"]["status"] == "closed"
    got = np.column_stack([log.ticks["t"], log.ticks["gap"], log.ticks["mu"], log.ticks["theta"]])
    np.testing.assert_array_equal(_bits(got), _bits(rows))


def test_a_held_backlog_costs_no_write_while_the_pipe_is_full_and_drains_once_it_has_room(tmp_path, monkeypatch):
    """With a backlog held, a hand-over copies its block behind it and polls the pipe: no write that
    fails, no SIGINT mask, while the writer gets no CPU (SIGSTOP); once it runs again, hand-overs that
    find room write the oldest held bytes, the backlog drains before close(), and every row is in the
    file, in order, bit for bit."""
    path = tmp_path / "held_backlog.mcap"
    rows = _rows(60_000, seed=7)
    lg = McapLogger(path, FIELDS, backlog_max_bytes=64 << 20, batch=16)
    fd, writes, masks = lg._fd, [], []
    real_write, real_writev, real_mask = os.write, os.writev, signal.pthread_sigmask
    monkeypatch.setattr(os, "write", lambda f, b: (f == fd and writes.append(1)) or real_write(f, b))
    monkeypatch.setattr(os, "writev", lambda f, bs: (f == fd and writes.append(1)) or real_writev(f, bs))
    monkeypatch.setattr(signal, "pthread_sigmask", lambda *a: (masks.append(a), real_mask(*a))[1])
    os.kill(lg._proc.pid, signal.SIGSTOP)
    try:
        i = 0
        while not lg._backlog:                           # fill the 1 MiB pipe
            lg.record_rows(rows[i:i + 16])
            i += 16
        writes.clear()
        masks.clear()
        for i in range(i, 40_000, 16):
            lg.record_rows(rows[i:i + 16])
        assert writes == [] and masks == []               # held: a copy and a poll each
        held = lg._backlog_bytes
        assert held > 1 << 20
    finally:
        os.kill(lg._proc.pid, signal.SIGCONT)
    deadline = time.monotonic() + 60
    i = 40_000
    while lg._backlog and i < len(rows):                  # hand-overs with room offer the held bytes
        lg.record_rows(rows[i:i + 16])
        i += 16
        time.sleep(0.0005)
        assert time.monotonic() < deadline
    assert not lg._backlog and writes                     # drained before close, by the hand-overs
    lg.record_rows(rows[i:])
    monkeypatch.undo()
    lg.close()
    log = read_log(path)
    assert log.complete
    got = np.column_stack([log.ticks["t"], log.ticks["gap"], log.ticks["mu"], log.ticks["theta"]])
    np.testing.assert_array_equal(_bits(got), _bits(rows))


def test_the_writer_offers_its_core_every_yield_rows(monkeypatch, tmp_path):
    """At SCHED_IDLE a writer that got a core keeps it until the next scheduler tick (milliseconds of
    a paced loop or a HIL target); it offers it back (sched_yield) after every YIELD_ROWS rows it built
    and compressed, and after a chunk's end (a block stops there)."""
    import runlog.child as C

    calls = []
    monkeypatch.setattr(C, "_yield", lambda: calls.append(1))
    fd = os.open(tmp_path / "y.mcap", os.O_WRONLY | os.O_CREAT)
    f = C.McapFile(fd, "lz4", chunk_size=1 << 30)
    cid = f.add_channel("/t", "cdr", f.add_schema("s", "ros2msg", b"float64 t"))
    assert f.add_ticks(cid, _rows(1000)) == 1000
    assert len(calls) == -(-1000 // C.YIELD_ROWS) == 8
    f.finish()
    os.close(fd)


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_the_file_writer_makes_standard_mcap_with_crcs_and_chunks_cut_at_their_size(tmp_path, compression):
    """McapFile directly: mcap's reader, validating every CRC, reads back every row bit for bit and the
    JSON message between them; chunks close at chunk_size, each with its message indexes; ids and
    sequences count from 1."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    import runlog.child as C

    rows = _rows(5000, seed=9)
    path = tmp_path / f"f_{compression}.mcap"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    f = C.McapFile(fd, compression, chunk_size=64 * 1024)
    tick = f.add_channel("/hybrid/tick", "cdr", f.add_schema("tick", "ros2msg", b"float64 t"))
    ev = f.add_channel("/events", "json", f.add_schema("events", "jsonschema", b"{}"))
    f.add_attachment("a.txt", "text/plain", b"hello", create_time=5)
    f.add_ticks(tick, rows[:2000])
    f.add_message(ev, round(rows[1999, 0] * 1e9), b'{"kind": "x"}')
    f.add_ticks(tick, rows[2000:])
    f.add_metadata("end", {"status": "closed"})
    f.finish()
    os.close(fd)
    assert (tick, ev) == (1, 2)
    size = 2 + 4 + 8 + 8 + 4 + 8 * WIDTH + 9           # one tick record [bytes]
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        msgs = [(c.topic, m) for _, c, m in reader.iter_messages(log_time_order=False)]
        assert [a.data for a in reader.iter_attachments()] == [b"hello"]
        assert {m.name: m.metadata for m in reader.iter_metadata()} == {"end": {"status": "closed"}}
    ticks = [m for t, m in msgs if t == "/hybrid/tick"]
    assert [m.sequence for m in ticks] == list(range(1, 5001))
    assert [m.data for t, m in msgs if t == "/events"] == [b'{"kind": "x"}']
    np.testing.assert_array_equal(
        _bits(np.array([np.frombuffer(m.data[4:], "<f8") for m in ticks])), _bits(rows))
    st = summary.statistics
    assert st.message_count == 5001 and dict(st.channel_message_counts) == {1: 5000, 2: 1}
    assert (st.message_start_time, st.message_end_time) == (0, round(rows[-1, 0] * 1e9))
    assert st.chunk_count == len(summary.chunk_indexes) == -(-(5000 * size + 13 + 31) // (64 * 1024))
    for ci in summary.chunk_indexes[:-1]:                # every chunk but the last ends within a row of the size
        assert 64 * 1024 <= ci.uncompressed_size < 64 * 1024 + size
        assert ci.compression == ("" if compression == "none" else compression)
    with open(path, "rb") as fh:                        # read record by record (as of an unfinished file)
        kinds = [type(r).__name__ for r in StreamReader(fh, emit_chunks=True).records]
    assert kinds[0] == "Header" and kinds[-1] == "Footer" and kinds.count("Chunk") == st.chunk_count
    assert kinds.count("MessageIndex") == st.chunk_count + 1   # the chunk with the event indexes both channels


def test_a_full_backlog_waits_for_the_writer_and_a_logger_without_one_never_holds(tmp_path):
    """Beyond backlog_max_bytes a write waits until the writer has taken enough (as without a
    backlog), and backlog 0 keeps the pipe blocking: nothing is ever held in the logging process."""
    import threading

    rows = _rows(40_000, seed=6)                       # ~2.9 MB
    lg = McapLogger(tmp_path / "cap.mcap", FIELDS, backlog_max_bytes=512 << 10)
    os.kill(lg._proc.pid, signal.SIGSTOP)
    resumed = []
    t = threading.Timer(0.5, lambda: (resumed.append(time.monotonic()), os.kill(lg._proc.pid, signal.SIGCONT)))
    t.start()
    lg.record_rows(rows)                               # more than pipe + cap: waits for the SIGCONT
    done = time.monotonic()
    t.join()
    assert resumed and done >= resumed[0]
    assert lg.backlog_peak_bytes > 512 << 10           # it held what it could, then waited
    lg.close()
    got = read_log(tmp_path / "cap.mcap")
    np.testing.assert_array_equal(_bits(got.ticks["t"]), _bits(rows[:, 0]))
    plain = McapLogger(tmp_path / "plain.mcap", FIELDS)
    assert os.get_blocking(plain._fd) and plain.backlog_peak_bytes == 0
    plain.record_rows(rows)
    assert plain.backlog_peak_bytes == 0
    plain.close()


def test_killed_writer_leaves_a_file_read_up_to_its_last_complete_chunk(tmp_path):
    """SIGKILL of the writer process mid-run: no footer; every complete chunk is read."""
    from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    path = tmp_path / "killed.mcap"
    rows = _rows(60_000, seed=23)  # ~6.4 MB of incompressible ticks
    lg = McapLogger(path, FIELDS, chunk_size=256 * 1024, metadata={"run": {"experiment": "killed"}})
    lg.record_rows(rows)
    t_end = time.monotonic() + 30
    while path.stat().st_size < 2_000_000 and time.monotonic() < t_end:  # several chunks on disk
        time.sleep(0.005)
    os.kill(lg._proc.pid, signal.SIGKILL)
    with pytest.raises(McapWriterError, match="exited with code"):
        lg.close()

    # what mcap itself finds: messages of every chunk before the cut
    expected = 0
    with open(path, "rb") as f:
        records = StreamReader(f).records
        tick = None
        while True:
            try:
                rec = next(records)
            except (EndOfFile, struct.error, RecordLengthLimitExceeded, OverflowError):  # the cut record (a
                break                 # chunk the writer had not finished has a length still all ones)
            if isinstance(rec, Channel) and rec.topic == "/hybrid/tick":
                tick = rec.id
            elif isinstance(rec, Message) and rec.channel_id == tick:
                expected += 1
    log = read_log(path)
    assert not log.complete
    n = len(log.ticks["t"])
    assert 0 < n == expected < len(rows)
    got = np.column_stack([log.ticks["t"], log.ticks["gap"], log.ticks["mu"], log.ticks["theta"]])
    np.testing.assert_array_equal(_bits(got), _bits(rows[:n]))
    assert log.topic("/hybrid/tick").count == n
    assert log.metadata["run"] == {"experiment": "killed"} and "end" not in log.metadata


def test_truncated_file_is_read_up_to_the_last_complete_record(tmp_path, full_log):
    src, rows = full_log
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    log = read_log(cut)
    assert not log.complete
    n = len(log.ticks["t"])
    assert 0 < n < len(rows)
    np.testing.assert_array_equal(_bits(log.ticks["mu"]), _bits(rows[:n, 4]))


# ---------------------------------------------------------------------------- cost
def test_record_writes_to_the_pipe_once_per_batch(tmp_path, monkeypatch):
    """record() only packs; the pipe sees one write per full batch (its cost: benchmarks/log.py)."""
    import runlog.writer as W
    with McapLogger(tmp_path / "cost.mcap", FIELDS, batch=256) as lg:
        calls = []
        real = W.os.write

        def counting(fd, data):
            if fd == lg._fd:
                calls.append(len(data))
            return real(fd, data)
        monkeypatch.setattr(W.os, "write", counting)
        row = tuple(float(i) for i in range(lg.width - 1))
        for i in range(1000):
            lg.record(i * 1e-4, *row)
        assert len(calls) == 1000 // 256                 # 3 full batches, 232 rows still packed
        assert lg.ticks == 1000
        monkeypatch.setattr(W.os, "write", real)


def test_file_size_is_reasonable(tmp_path):
    n = 20_000
    rows = _rows(n, seed=11)
    per_tick = 9 + 22 + 4 + 8 * WIDTH  # MCAP record + CDR header + doubles
    with McapLogger(tmp_path / "noise.mcap", FIELDS, wait_ready=False) as lg:
        for r in rows.tolist():
            lg.record(*r)
    raw = n * per_tick
    size = os.path.getsize(tmp_path / "noise.mcap")
    # incompressible data: record + 16 B index entry per tick, plus a fixed overhead
    assert size < n * (per_tick + 16) * 1.02 + 64 * 1024
    with McapLogger(tmp_path / "smooth.mcap", FIELDS, wait_ready=False) as lg:
        for i in range(n):
            lg.record(i * 1e-4, *([0.25] * (WIDTH - 1)))
    assert os.path.getsize(tmp_path / "smooth.mcap") < 0.5 * size  # chunk compression works


# ---------------------------------------------------------------------------- docs
def test_fields_table_in_docs_matches_the_code():
    text = (ROOT / "docs" / "logging.md").read_text()
    table = text.split("<!-- BEGIN FIELDS TABLE")[1].split("<!-- END FIELDS TABLE -->")[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table.splitlines()
            if line.startswith("| `")]
    from controller.record import TICK_FIELDS, TickLayout
    from runner.build import tick_fields
    sizes = {"1": "1", "vir": "n_vir", "iface": "n_iface", "theta": "2 n_Omega n_iface", "coef": "3 n_iface"}
    assert [(r[0].strip("`"), r[1], r[2]) for r in rows] == [(f.name, sizes[f.size], f.unit) for f in TICK_FIELDS]
    f = tick_fields(TickLayout(n_iface=2, n_vir=3, n_omega=4))
    by = {x.name: x.size for x in f}
    assert by["f_ext"] == 3 and by["gap"] == 2 and by["theta"] == 16 and by["t"] == 1
    assert [x.name for x in f][0] == "t"
    assert re.match(r"^float64 t\b", schema_text(f).splitlines()[1])


def test_a_chunk_whose_data_length_is_not_written_yet_ends_the_read(tmp_path, full_log):
    """A writer killed between writing a chunk's header and patching its lengths leaves a length of all
    ones (mcap's parser then raises OverflowError, not RecordLengthLimitExceeded): the file is read up
    to the chunk before it."""
    from mcap.reader import make_reader

    src, rows = full_log
    data = bytearray(src.read_bytes())
    with open(src, "rb") as f:
        ci = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    o = ci.chunk_start_offset
    comp_len = int.from_bytes(data[o + 1 + 8 + 28:o + 1 + 8 + 32], "little")
    records_len_at = o + 1 + 8 + 32 + comp_len                   # after times, size, crc, compression
    data[records_len_at:records_len_at + 8] = b"\xff" * 8
    cut = tmp_path / "unpatched.mcap"
    cut.write_bytes(bytes(data[:records_len_at + 8 + 100]))
    log = read_log(cut)
    assert not log.complete
    n = len(log.ticks["t"])
    assert 0 < n < len(rows)
    np.testing.assert_array_equal(_bits(log.ticks["mu"]), _bits(rows[:n, 4]))


def test_held_messages_cost_no_write_and_leave_in_time_order_with_the_next_ticks(tmp_path, monkeypatch):
    """hold_messages: an event is encoded, not written; the next hand-over of ticks carries it, in one
    system call, behind the ticks recorded before it and ahead of those after it."""
    from mcap.reader import make_reader

    rows = _rows(40, seed=23)
    path = tmp_path / "held.mcap"
    calls = []
    real_write, real_writev = os.write, os.writev
    with McapLogger(path, FIELDS, batch=16, hold_messages=True, backlog_max_bytes=1 << 20) as lg:
        fd = lg._fd
        monkeypatch.setattr(os, "write", lambda f, b: (f == fd and calls.append("write")) or real_write(f, b))
        monkeypatch.setattr(os, "writev", lambda f, bs: (f == fd and calls.append("writev")) or real_writev(f, bs))
        lg.record_rows(rows[:5])
        lg.event(rows[4, 0], "first", "after five ticks", k=5)
        lg.record_rows(rows[5:10])
        lg.event(rows[9, 0], "second", "numpy and NaN take the long way", x=np.float64(2.5), y=float("nan"))
        assert calls == [] and lg.ticks == 10
        lg.record_rows(rows[10:30])                       # a full batch: one system call for all of it
        assert calls == ["writev"]
        lg.event(rows[29, 0], "third", "then a flush with no ticks pending")
        lg.flush()
        assert calls == ["writev", "writev"]
        lg.record_rows(rows[30:])
        monkeypatch.undo()
    events = read_json_channel(path, "/events")
    assert [(e["kind"], e.get("data")) for _, e in events] == [
        ("first", {"k": 5}), ("second", {"x": 2.5, "y": None}), ("third", None)]
    np.testing.assert_array_equal(_bits(read_ticks(path)["theta"]), _bits(rows[:, 5:]))
    with open(path, "rb") as fh:                          # the file's own order is the time order
        order = [(c.topic, m.log_time) for _, c, m in make_reader(fh).iter_messages(log_time_order=False)]
    kinds = [i for i, (topic, _) in enumerate(order) if topic == "/events"]
    assert kinds == [5, 11, 32]                           # after ticks 0-4, then 5-9, then 10-29
    times = [t for _, t in order]
    assert times == sorted(times)


def test_held_messages_are_bounded_and_survive_close(tmp_path, monkeypatch):
    """Beyond HOLD_MAX_BYTES held messages are written at once; close() hands over what is held."""
    import runlog.writer as W

    monkeypatch.setattr(W, "HOLD_MAX_BYTES", 2000)
    path = tmp_path / "bound.mcap"
    with McapLogger(path, FIELDS, batch=16, hold_messages=True) as lg:
        lg.event(0.0, "x", "a" * 500)
        lg.event(0.0, "x", "b" * 500)
        assert lg._held                                  # ~1.1 kB: held
        lg.event(0.0, "x", "c" * 1000)
        assert not lg._held                              # over 2000 bytes: written
        lg.event(0.0, "x", "d")
    assert [e["message"][0] for _, e in read_json_channel(path, "/events")] == ["a", "b", "c", "d"]


def test_the_fast_json_encoding_gives_the_bytes_of_the_round_trip():
    """_dumps writes plain JSON at once; the numpy / NaN round trip it skips gives the same bytes."""
    import runlog.writer as W

    def slow(o):
        plain = json.loads(json.dumps(o, default=W._json_default))
        return json.dumps(W._finite(plain), separators=(",", ":"), allow_nan=False).encode()
    plain = {"t": 0.1, "kind": "skip", "message": "3 rig sample(s) \u00b5", "data": {"missed": 3, "w": [1.5, -2e-300],
                                                                                    "n": None, "ok": True, "k": (1, 2)}}
    assert W._dumps(plain) == slow(plain)
    special = {"a": np.float64(1.25), "b": float("inf"), "c": np.arange(3)}
    assert W._dumps(special) == slow(special) == b'{"a":1.25,"b":null,"c":[0,1,2]}'


def test_close_waits_for_the_writers_exit_and_no_longer_than_its_timeout():
    """``wait_exit`` (what ``close`` waits with) gives the exit code of a process that has exited, and
    raises ``TimeoutExpired`` for one that has not by the timeout, leaving it running (``close`` kills it)."""
    from runlog.writer import wait_exit
    p = subprocess.Popen([sys.executable, "-c", "import os; os._exit(3)"])
    assert wait_exit(p, 30.0) == 3 and p.returncode == 3
    assert wait_exit(p, 30.0) == 3                       # reaped already: the code it had
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            wait_exit(p, 0.2)
        assert p.poll() is None
    finally:
        p.kill()
        p.wait()


def _gone(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (FileNotFoundError, ProcessLookupError):
        return True


def test_a_kept_writer_writes_log_after_log_and_goes_when_let_go(tmp_path):
    import runlog.writer as W
    W._drop_spare()
    pid = None
    for k, n in enumerate((100, 300, 50)):
        lg = McapLogger(tmp_path / f"{k}.mcap", FIELDS, keep_writer=True)
        pid = pid or lg._proc.pid
        assert lg._proc.pid == pid                      # one writer process for the three logs
        lg.record_rows(_rows(n, k))
        lg.event(0.01, "note", f"log {k}")
        lg.close()
        assert W._spare is not None and W._spare.proc.pid == pid and W._spare.proc.poll() is None
        log = read_log(tmp_path / f"{k}.mcap")             # finished when close() returned
        assert log.complete and log.metadata["end"]["status"] == "closed"
        assert log.metadata["end"]["ticks_written"] == str(n)
        np.testing.assert_array_equal(read_ticks(tmp_path / f"{k}.mcap")["gap"], _rows(n, k)[:, 1:4])
    W._drop_spare()                                     # let go: it exits and writes nothing more
    assert W._spare is None and _gone(pid)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.mcap", "1.mcap", "2.mcap"]
    plain = McapLogger(tmp_path / "p.mcap", FIELDS)     # without keep_writer: its own, which exits at close
    ppid = plain._proc.pid
    plain.close()
    assert W._spare is None and _gone(ppid)


def test_a_dead_kept_writer_is_replaced_by_a_writer_started_there_and_then(tmp_path):
    import runlog.writer as W
    W._drop_spare()
    McapLogger(tmp_path / "a.mcap", FIELDS, keep_writer=True).close()
    dead = W._spare.proc
    dead.kill()
    dead.wait()
    lg = McapLogger(tmp_path / "b.mcap", FIELDS, keep_writer=True)
    assert lg._proc.pid != dead.pid
    lg.record_rows(_rows(50, 3))
    lg.close()
    np.testing.assert_array_equal(read_ticks(tmp_path / "b.mcap")["mu"], _rows(50, 3)[:, 4])
    W._drop_spare()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_process_leaves_its_parents_kept_writer_alone(tmp_path):
    import runlog.writer as W
    W._drop_spare()
    McapLogger(tmp_path / "a.mcap", FIELDS, keep_writer=True).close()
    kept = W._spare.proc.pid
    pid = os.fork()
    if pid == 0:                                       # the child starts a writer of its own
        code = 1
        try:
            ok = W._spare is None
            with McapLogger(tmp_path / "child.mcap", FIELDS, keep_writer=True) as lg:
                ok = ok and lg._proc.pid != kept
                lg.record_rows(_rows(20, 4))
            code = 0 if ok else 1
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert not _gone(kept)                             # the child's exit did not end the parent's writer
    with McapLogger(tmp_path / "b.mcap", FIELDS, keep_writer=True) as lg:
        assert lg._proc.pid == kept
        lg.record_rows(_rows(30, 5))
    np.testing.assert_array_equal(read_ticks(tmp_path / "child.mcap")["mu"], _rows(20, 4)[:, 4])
    np.testing.assert_array_equal(read_ticks(tmp_path / "b.mcap")["mu"], _rows(30, 5)[:, 4])
    W._drop_spare()


def test_a_kept_writer_goes_with_its_process(tmp_path):
    script = tmp_path / "spare_exit.py"
    script.write_text(textwrap.dedent("""
        import sys
        from runlog import McapLogger, Field
        import runlog.writer as W
        McapLogger(sys.argv[1], [Field("t")], keep_writer=True).close()
        print(W._spare.proc.pid, flush=True)
        if sys.argv[2] == "kill":
            import os, signal
            os.kill(os.getpid(), signal.SIGKILL)
    """))
    for how in ("exit", "kill"):
        out = subprocess.run([sys.executable, str(script), str(tmp_path / f"{how}.mcap"), how], capture_output=True,
                             text=True, env=_child_env(), timeout=60)
        pid = int(out.stdout.split()[0])
        t_end = time.monotonic() + 10
        while not _gone(pid) and time.monotonic() < t_end:
            time.sleep(0.02)
        assert _gone(pid), how
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exit.mcap", "kill.mcap", "spare_exit.py"]


def test_loggers_open_at_once_in_several_threads_never_share_a_writer(tmp_path):
    import threading
    import runlog.writer as W
    W._drop_spare()
    lock, active, pids, errors = threading.Lock(), set(), [], []

    def worker(k):
        try:
            for j in range(4):
                with McapLogger(tmp_path / f"t{k}_{j}.mcap", FIELDS, keep_writer=True) as lg:
                    with lock:
                        assert lg._proc.pid not in active     # no other open log writes through it
                        active.add(lg._proc.pid)
                        pids.append(lg._proc.pid)
                    lg.record_rows(_rows(40, 10 * k + j))
                    time.sleep(0.01)
                    with lock:
                        active.discard(lg._proc.pid)
        except Exception as e:      # noqa: BLE001 - reported below
            errors.append(e)
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    assert len(pids) == 16 and len(set(pids)) < 16              # writers were kept and used again
    for k in range(4):
        for j in range(4):
            np.testing.assert_array_equal(read_ticks(tmp_path / f"t{k}_{j}.mcap")["mu"], _rows(40, 10 * k + j)[:, 4])
    W._drop_spare()


def test_a_kept_writer_without_wait_ready_and_one_that_hangs_at_close(tmp_path):
    import runlog.writer as W
    W._drop_spare()
    lg = McapLogger(tmp_path / "a.mcap", FIELDS, keep_writer=True, wait_ready=False)   # its "R" never read
    pid = lg._proc.pid
    lg.record_rows(_rows(60, 6))
    lg.close()
    assert W._spare is not None and W._spare.proc.pid == pid          # kept all the same
    with McapLogger(tmp_path / "b.mcap", FIELDS, keep_writer=True) as lg2:
        assert lg2._proc.pid == pid
        lg2.record_rows(_rows(70, 7))
    for name, n, seed in (("a", 60, 6), ("b", 70, 7)):
        np.testing.assert_array_equal(read_ticks(tmp_path / f"{name}.mcap")["mu"], _rows(n, seed)[:, 4])
    hung = McapLogger(tmp_path / "c.mcap", FIELDS, keep_writer=True)
    hung.record_rows(_rows(10, 8))
    os.kill(pid, signal.SIGSTOP)                                      # never says done
    try:
        t0 = time.monotonic()
        with pytest.raises(McapWriterError, match="did not finish in 0.5 s"):
            hung.close(timeout=0.5)
        assert time.monotonic() - t0 < 10
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    assert _gone(pid) and W._spare is None                            # killed, reaped, not kept
    W._drop_spare()


def test_poll_s_is_checked_and_named(tmp_path):
    for bad in (0, -0.001, 2.0, "0.001", True):
        with pytest.raises(ValueError, match="poll_s"):
            McapLogger(tmp_path / "p.mcap", FIELDS, poll_s=bad)


def test_the_writer_sleeps_as_long_as_the_log_asks(tmp_path):
    """The header's ``poll_s`` becomes the writer's sleep on an empty pipe, for that log only."""
    from runlog.child import FRAME, K_CONFIG, FrameReader, write_file

    r, w = os.pipe()
    cfg = {"topic": "/ticks", "schema_name": "T", "schema": "float64 t\n", "width": 1, "compression": "none",
           "chunk_size": 1 << 20, "poll_s": 0.0007}
    body = json.dumps(cfg).encode()
    os.write(w, FRAME.pack(K_CONFIG, len(body)) + body)
    os.close(w)
    inp = FrameReader(r)
    assert inp.poll == 0.005                                  # the default, for a real-time loop
    out = os.open(tmp_path / "one.mcap", os.O_WRONLY | os.O_CREAT, 0o644)
    ready_r, ready_w = os.pipe()
    code, ended = write_file(out, inp, ready_fd=ready_w)
    os.close(r), os.close(ready_w), os.close(ready_r)
    assert (code, ended) == (0, True) and inp.poll == 0.0007
    assert read_log(tmp_path / "one.mcap").metadata["end"]["status"] == "eof"


def test_a_full_disk_ends_the_writer_with_its_error_named_and_the_file_read_to_its_last_chunk(tmp_path, monkeypatch,
                                                                                               capsys):
    """The disk fills mid-log (the file's writes fail with ENOSPC from the 10th kB on): the writer
    exits 1 with the error named in one line of its stderr (before, finishing the file flushed the
    failed chunk's compressor again: "ValueError: No compression context supplied" hid it), and the
    file reads as an unfinished log: every tick of its complete chunks, in order, and nothing else."""
    import errno

    from runlog.child import FRAME, K_CONFIG, K_TICKS, FrameReader, write_file

    r, w = os.pipe()
    cfg = {"topic": "/ticks", "schema_name": "T", "schema": "float64 t\n", "width": 1, "compression": "lz4",
           "chunk_size": 4096}
    body = json.dumps(cfg).encode()
    t = np.arange(4000) * 1e-4
    frames = [FRAME.pack(K_CONFIG, len(body)) + body]
    for part in np.split(t, 40):
        frames.append(FRAME.pack(K_TICKS, part.nbytes) + part.astype("<f8").tobytes())
    os.write(w, b"".join(frames))                 # 33 kB: within the pipe's buffer
    os.close(w)
    path = tmp_path / "full.mcap"
    out = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    real, left = os.writev, [10_000]

    def writev(fd, views):
        n = sum(len(v) for v in views)
        if fd == out:
            if n > left[0]:
                left[0] = 0                       # full: every write from here fails
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            left[0] -= n
        return real(fd, views)
    monkeypatch.setattr(os, "writev", writev)
    ready_r, ready_w = os.pipe()
    code, ended = write_file(out, FrameReader(r), ready_fd=ready_w)
    monkeypatch.undo()
    os.close(r), os.close(ready_w), os.close(ready_r)
    err = capsys.readouterr().err
    assert (code, ended) == (1, True)
    assert "No space left on device" in err and "compression context" not in err and "Traceback" not in err
    assert err.count("MCAP writer:") == 1                     # the error once, with where the file ends
    log = read_log(path, topic="/ticks")
    assert not log.complete
    got = np.concatenate([np.ravel(v) for v in log.ticks.values()])
    assert 0 < got.size < t.size and np.array_equal(got, t[: got.size])
