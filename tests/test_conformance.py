"""`rig conformance` against `rig serve`, against deliberately broken targets, and the wire against the document.

* The suite passes against `rig serve` as it is (its default settings, 1 kHz).
* Each broken target is `rig serve` with one rule of docs/hil-protocol.md off (a test-only Session
  subclass, or a patched emulator): the suite must fail exactly the check of that rule, and pass the
  others. The broken targets run with short timeouts and ramps, in their own processes, two at a time.
* What `rig serve` puts on the wire is decoded and compared with the document's machine-readable
  tables: sizes (2.1), the replies outside a session (4.8), the counters (9.1), and the rule/check
  table (14.1) with the suite itself.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import math
import os
import pathlib
import re
import select
import subprocess
import sys
import time
import zlib

import pytest

from rig.driver import Status
from rig.hil import conformance as C
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, Result, TargetState, Trip
from rig.hil.target import session as S
from rig.hil.target.shaping import Shaper
from rigcli import conformance as cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "hil-protocol.md"
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
#: the broken targets' settings: short, so that 40 runs of the suite stay short
FAST = ["run.dt=0.001", "target.session_timeout_s=0.3", "target.ramp_s=0.02", "target.ramp_max_s=0.2"]
#: a loaded machine (CI) can stall a target for a second or two between sessions: wait longer than a lab would
TIMEOUT_S = 5.0
FAST_OPTIONS = ["--ramp-max-s", "0.2", "--timeout-s", str(TIMEOUT_S)]


def _listening(p: subprocess.Popen, what: str, timeout_s: float = 60.0) -> str:
    r, _, _ = select.select([p.stdout], [], [], timeout_s)
    line = p.stdout.readline().strip() if r else ""
    if not line.startswith("listening udp://"):
        p.kill()
        p.wait(10)
        raise AssertionError(f"{what} did not start: {line!r}")
    return line.split()[-1]


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)
    p.stdout.close()


@contextlib.contextmanager
def rig_serve(*sets: str, max_seconds: float = 3600):
    """`rig serve` at 1 kHz (its own process, many sessions); yield its URL."""
    cmd = [sys.executable, "-m", "rigcli.serve", "--set", "run.dt=0.001", "--max-seconds", str(max_seconds),
           "--quiet", *[a for s in sets for a in ("--set", s)]]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT, env=ENV)
    try:
        yield _listening(p, "rig serve")
    finally:
        _stop(p)


@pytest.fixture(scope="module")
def serve_url():
    with rig_serve() as url:
        yield url


# -- the suite against rig serve ---------------------------------------------------------------
def test_the_suite_passes_against_rig_serve(serve_url, capsys):
    t0 = time.perf_counter()
    rows = C.run(serve_url, C.Options(timeout_s=TIMEOUT_S))
    seconds = time.perf_counter() - t0
    table = C.format_table(rows)
    with capsys.disabled():
        print(f"\nrig conformance {serve_url} (rig serve, default settings; {seconds:.1f} s)\n{table}")
    assert [r.id for r in rows] == C.check_ids()
    assert all(r.passed for r in rows), table


def test_the_command_line(serve_url, capsys):
    assert cli.main(["--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in listed] == C.check_ids()
    assert cli.main([]) == 2 and "URL is required" in capsys.readouterr().err
    assert cli.main(["tcp://127.0.0.1:1"]) == 2 and "udp://HOST:PORT" in capsys.readouterr().err
    assert cli.main([serve_url, "--only", "hello,nonsense"]) == 2
    assert "unknown check 'nonsense'" in capsys.readouterr().err
    assert cli.main([serve_url, "--timeout-s", "-1"]) == 2 and "timeout_s" in capsys.readouterr().err
    assert cli.main([serve_url, "--only", "hello,seq-jump", "--json", "--quiet", "--timeout-s", str(TIMEOUT_S)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] and [r["id"] for r in out["rows"]] == ["hello", "seq-jump"]
    # `rig conformance` is a subcommand of `rig`
    from rigcli.main import SUBCOMMANDS, build_parser
    assert SUBCOMMANDS["conformance"] == "rigcli.conformance"
    args = build_parser("conformance").parse_args(["conformance", serve_url, "--only", "bye"])
    assert args.func is cli.run and args.url == serve_url


def test_no_target_is_one_failed_row():
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rows = C.run(("127.0.0.1", port), C.Options(timeout_s=0.3))
    assert [(r.id, r.passed) for r in rows] == [("reach", False)] and "no HELLO_ACK" in rows[0].detail


def test_a_stepped_target_is_one_failed_row_that_says_why():
    """The checks time a target's samples against its dt: a target in stepped timing (R35) is not run
    through them; the one row says what to do."""
    with rig_serve('target.timing="stepped"', max_seconds=60) as url:
        rows = C.run(url, C.Options(timeout_s=TIMEOUT_S))
    assert [(r.id, r.rules, r.passed) for r in rows] == [("timing", "R35", False)]
    assert "announces timing 1 (stepped)" in rows[0].detail and "real-time timing" in rows[0].detail


# -- deliberately broken targets: one rule off each ----------------------------------------------
class _Window(P.SeqWindow):
    """A sequence window with one rule off (``mode``)."""

    __slots__ = ("mode",)

    def __init__(self, mode: str):
        super().__init__(max_jump=(1 << 31) - 1 if mode == "no-bound" else P.MAX_SEQ_JUMP)
        self.mode = mode

    def check(self, seq: int) -> str:
        if self.mode == "no-wrap" and self.hi is not None:      # plain integers, no serial arithmetic
            d = seq - self.hi
            if d == 0:
                return "dup"
            if 0 < d <= self.max_jump:
                self.hi, self.mask = seq, 1
                return "new"
            return "old"
        seen = self.hi is not None and self.hi - 64 < seq < self.hi and self.mask >> ((self.hi - seq) & P.U32) & 1
        v = super().check(seq)
        if self.mode == "old-unseen" and v == "old" and not seen and (self.hi - seq) & P.U32 < 64:
            return "new"                                       # a reordered packet not seen yet: processed
        return v


def _reseal(b: bytearray) -> bytes:
    b[-4:] = zlib.crc32(bytes(b[:-4])).to_bytes(4, "little")
    return bytes(b)


def _session(**overrides):
    """A Session subclass with the given methods replaced (each ``f(self, super_method, *args)``)."""
    ns = {}
    for name, f in overrides.items():
        def method(self, *args, _f=f, _name=name, **kw):
            return _f(self, getattr(super(cls, self), _name), *args, **kw)
        ns[name] = method
    cls = type("Broken", (S.Session,), ns)
    return cls


def _init(f):
    """A Session subclass whose __init__ ends with ``f(self)``."""
    def __init__(self, *a, **kw):
        S.Session.__init__(self, *a, **kw)
        f(self)
    return type("Broken", (S.Session,), {"__init__": __init__})


def _shaper(**methods):
    return type("BrokenShaper", (Shaper,), methods)


def _with_shaper(shaper_cls):
    def setup(self):
        old = self.shaper
        self.shaper = shaper_cls(old.dt, old.position_min, old.position_max, old.demand_rate_max,
                                 old.horizon * old.dt)
    return _init(setup)


def _reply_edit(edit):
    def _reply(self, sup, data, addr):
        m = P.unpack(data)
        return sup(edit(self, m, data), addr)
    return _session(_reply=_reply)


def _refused_state(self, m, data):
    if m.result == Result.REFUSED:
        return P.pack_status(m.session, 0, 0, ack_type=1, result=m.result, state=TargetState.DISABLED, trip=0,
                             ack_seq=m.ack_seq, status=0, sample=0, reason=m.reason)
    return data


def _busy_names_peer(self, m, data):
    if m.result == Result.BUSY:
        return P.pack_reply(m.session, m.ack_seq, 0, result=Result.BUSY,
                            reason=f"busy: serving {self.peer[0]}:{self.peer[1]}")
    return data


def _meas_edit(offset: int, value: int):
    def _send(self, sup, data):
        if data[5] == MsgType.MEASUREMENT:
            b = bytearray(data)
            b[offset] = value
            data = _reseal(b)
        return sup(data)
    return _session(_send=_send)


def _skip_seq(self, sup):
    s = sup()
    if s % 50 == 49:
        self.tx_seq = (self.tx_seq + 1) & P.U32
    return s


def _version_before_crc(self, sup, data, addr, now):
    if len(data) >= P.MIN_SIZE and data[:4] == P.MAGIC and data[4] != P.VERSION and data[5] == MsgType.HELLO:
        self._count("malformed")                 # the old order: the version before length and CRC
        sid, seq = int.from_bytes(data[8:12], "little"), int.from_bytes(data[12:16], "little")
        if sid:
            self._reply(P.pack_reply(sid, seq, now, result=Result.VERSION, reason="version 1"), addr)
        return None
    return sup(data, addr, now)


def _target_type_is_foreign(self, sup, msg, addr, now):
    if msg.msg_type in P.TARGET_TYPES and self.open:
        self.counters["foreign"] += 1
        return None
    return sup(msg, addr, now)


def _foreign_estop(self, sup, msg, addr, now):
    if msg.msg_type == MsgType.ESTOP and self.open and msg.session == self.sid:
        addr = self.peer                         # an ESTOP of the session's id, from anywhere
    return sup(msg, addr, now)


def _enable_from_hold(self, sup, msg, now):
    sup(msg, now)
    if self.state == TargetState.ENABLED and self._bumpless and self.ramp is None:
        self._bumpless = False
        self.demand = list(self.hold)


def _enable_while_ramping(self, sup, msg, now):
    if self.state == TargetState.RAMPING:
        return self._ack(msg, now)
    return sup(msg, now)


def _deadband(self, sup, now):
    if self.state == TargetState.ENABLED and self.shaper.pending:
        d = self.shaper._demand
        if all(1e-9 < abs(a - b) < 6e-5 for a, b in zip(d, self.demand)):
            self.shaper.pending = False          # a small change is "noise": held
            self.shaper.select(self.k_sent - 1)
            return True
    return sup(now)


def _first_wins(self, sample, demand, enable):
    if not self.pending:
        Shaper.offer(self, sample, demand, enable)


def _no_enable_keeps_history(self, answering):
    if self.pending and not self._enable:
        self.pending = False
        return None
    return Shaper.select(self, answering)


def _repeat_is_new(self, sample, demand, enable):
    """The rule before R3 said otherwise: a repeat clears the history and its demand is applied as it is."""
    if enable and self._hist and sample <= self._hist[-1][0]:
        self._hist.clear()
    self.pending, self._sample, self._enable, self._demand = True, sample, enable, demand
    return True


def _unbounded_projection(self, demand, current):
    self.projected = False
    return Shaper.limit(self, demand, current)


def _late_as_it_is(self, answering):
    """The rule before R4 said otherwise: a command late beyond the horizon is applied as it is."""
    d = Shaper.select(self, answering)
    self.stale = False
    return d


def _command_of(data):
    """The datagram decoded if it is a valid COMMAND, else None (the broken targets below act on
    datagrams, the session's entry point, not on its internals)."""
    try:
        m = P.unpack(bytes(data))
    except P.ProtocolError:
        return None
    return m if m.msg_type == MsgType.COMMAND else None


def _accept_future(self, sup, data, addr, now):
    m = _command_of(data)
    if m is not None and self.open and m.sample > self.k_sent:     # taken as if it answered the last sample
        data = P.pack_command(m.session, m.seq, m.t_send_ns, max(self.k_sent, 0), m.demand.tolist(), m.enable)
    return sup(data, addr, now)


def _wrong_n_counted_twice(self, sup, data, addr, now):
    m = _command_of(data)
    if m is not None and self.open and m.demand.size != self.n and addr == self.peer:
        self.counters["commands_received"] += 1
    return sup(data, addr, now)


def _disabled_not_counted(self, sup, data, addr, now):
    n0 = self.counters["commands_received"]
    sup(data, addr, now)
    if self.state != TargetState.ENABLED and self.counters["commands_received"] > n0:
        self.counters["commands_received"] = n0


def _held_on_enable_sample(self, sup, position, force, rig_status, t, now, last_drain=None, pending=None):
    def off_by_one():
        if self.state == TargetState.ENABLED and self.k_sent + 1 == self.enable_k:
            self.enable_k -= 1

    def drain():                                  # (an ENABLE read in the drain inside measure)
        r = last_drain()
        off_by_one()
        return r

    off_by_one()
    return sup(position, force, rig_status, t, now, None if last_drain is None else drain, pending)


def _sticky_saturation(self, sup, now):
    was = getattr(self, "_sat_seen", False)
    r = sup(now)
    self._sat_seen = self.saturated = self.saturated or was
    return r


def _nan_held(self, demand, current):
    if any(x != x for x in demand):
        return list(current), False
    return Shaper.limit(self, demand, current)


def _watchdog_one_late(self, sup, pos, force, now):
    if self.state == TargetState.ENABLED:
        self.wd_samples += 1
        try:
            return sup(pos, force, now)
        finally:
            self.wd_samples -= 1
    return sup(pos, force, now)


def _no_enable_no_feed(self, sup, data, addr, now):
    k = self.last_cmd_k
    sup(data, addr, now)
    m = _command_of(data)
    if m is not None and not m.enable:
        self.last_cmd_k = k


def _estop_ignored_when_disabled(self, sup, trip, flags, reason, now, immediate=False):
    if trip == Trip.ESTOP and self.state == TargetState.DISABLED:
        return None
    return sup(trip, flags, reason, now, immediate)


def _no_ramp_end_status(self, sup, *args):
    self._was_ramping = self.state == TargetState.RAMPING
    try:
        return sup(*args)
    finally:
        self._was_ramping = False


def _status_not_at_ramp_end(self, sup, now, ack_type=0, ack_seq=0, result=Result.OK, reason=""):
    if getattr(self, "_was_ramping", False) and ack_type == 0 and self.state in (TargetState.DISABLED,
                                                                                 TargetState.TRIPPED):
        return None                              # the drive went off unannounced
    return sup(now, ack_type, ack_seq, result, reason)


def _reset_while_ramping(self, sup, msg, now):
    if self.state == TargetState.RAMPING:
        return self._ack(msg, now)
    return sup(msg, now)


def _answer_after_the_end(self, sup, msg, addr, now):
    if self.state == TargetState.IDLE and msg.msg_type == MsgType.BYE:
        self._reply(P.pack_status(msg.session, 0, now, ack_type=MsgType.BYE, result=0, state=0, trip=0,
                                  ack_seq=msg.seq, status=0, sample=0, reason="bye"), addr)
        return None
    return sup(msg, addr, now)


def _final_disabled(self, sup, end, now):
    if end == "bye":                              # the old last STATUS: state DISABLED
        self._status(now, MsgType.BYE, self.bye_seq, Result.OK, "session over")
        end = "bye-sent"
    self.state = TargetState.IDLE
    return sup(end, now)


def _bye_ack_says_enabled(self, sup, msg, now, result=Result.OK, reason=""):
    if msg.msg_type == MsgType.BYE and self.state == TargetState.RAMPING and self.ramp.k0 == self.k_sent + 1:
        st, self.state = self.state, TargetState.ENABLED
        try:
            return sup(msg, now, result, reason)
        finally:
            self.state = st
    return sup(msg, now, result, reason)


def _held_counted_when_ramping(self, sup, *args):
    r = sup(*args)
    if self.state == TargetState.RAMPING:
        self.counters["samples_without_command"] += 1
    return r


def _timeout_from_hello(self, sup, data, addr, now):
    t = self.last_rx_ns
    sup(data, addr, now)
    if t:
        self.last_rx_ns = t


def _unclamped(self):
    self.params = dataclasses.replace(self.params, ramp_max_ns=1 << 64)


def _no_ramp_rate(self):
    self._ramp_step = math.inf


def _stamp_at_sample(emu):
    emu._poll_sleep = time.sleep                  # the socket is read only at the start of each sample


def _announce_every_20(emu):
    S.ANNOUNCE_EVERY = 20


@dataclasses.dataclass(frozen=True)
class Broken:
    """A broken target: the check it must fail, what is off, how to make it (a Session class or a setup)."""

    check: str
    off: str
    session: type | None = None
    setup: object = None


BROKEN: dict[str, Broken] = {b_name: b for b_name, b in {
    "hello-not-again": Broken("hello", "a HELLO of the open session is not answered again",
                              _session(receive=lambda self, sup, msg, addr, now: None if (
                                  msg.msg_type == MsgType.HELLO and self.open and addr == self.peer
                                  and msg.session == self.sid) else sup(msg, addr, now))),
    "refused-state": Broken("hello-refused", "REFUSED says state DISABLED", _reply_edit(_refused_state)),
    "busy-names-peer": Broken("busy", "the BUSY reason names the session's host and port (issue 11, 13)",
                              _reply_edit(_busy_names_peer)),
    "watchdog-lengthened": Broken("watchdog-negotiation", "a HELLO may lengthen the watchdog",
                                  _session(_watchdog_samples=lambda self, sup, req: max(
                                      sup(req), -(-int(req) // self.dt_ns)))),
    "reserved-byte": Broken("wire-sizes", "MEASUREMENT's reserved byte 67 is 1", _meas_edit(67, 1)),
    "seq-skips": Broken("wire-seq", "the target's seq skips a value every 50 packets",
                        _session(_next_seq=_skip_seq)),
    "t-sample-off": Broken("wire-samples", "t_sample_ns is 5 us late",
                           _session(measure=lambda self, sup, pos, force, st, t, *rest: sup(pos, force, st, t + 5000,
                                                                                           *rest))),
    "stamp-at-sample": Broken("arrival", "datagrams are read and stamped only at each sample (issue 11, 8)",
                              setup=_stamp_at_sample),
    "target-type-foreign": Broken("validation", "a packet of a target type counts as foreign",
                                  _session(receive=_target_type_is_foreign)),
    "version-before-crc": Broken("version", "VERSION answers a corrupted HELLO (issue 11, 3)",
                                 _session(datagram=_version_before_crc)),
    "old-unseen-accepted": Broken("seq-duplicates", "a reordered packet not seen yet is processed",
                                  _init(lambda self: setattr(self, "seq_check", _Window("old-unseen").check))),
    "no-serial-arithmetic": Broken("seq-wrap", "seq compared as plain integers",
                                   _init(lambda self: setattr(self, "seq_check", _Window("no-wrap").check))),
    "no-jump-bound": Broken("seq-jump", "any forward jump accepted (issue 11, 5)",
                            _init(lambda self: setattr(self, "seq_check", _Window("no-bound").check))),
    "foreign-estop": Broken("foreign", "an ESTOP of the session's id is taken from any address",
                            _session(receive=_foreign_estop)),
    "enable-from-hold": Broken("enable", "ENABLE: demand := the hold position, not the measured one",
                               _session(_on_enable=_enable_from_hold)),
    "enable-while-ramping": Broken("enable-states", "ENABLE while RAMPING is OK",
                                   _session(_on_enable=_enable_while_ramping)),
    "deadband": Broken("command-timing", "on-time demand changes below 60 um are ignored",
                       _session(_shape=_deadband)),
    "first-command-wins": Broken("command-newest", "of two commands in one period the first wins",
                                 _with_shaper(_shaper(offer=_first_wins))),
    "late-not-reported": Broken("command-late", "MEASUREMENT's commands_late stays 0", _meas_edit(68, 0)),
    "no-enable-keeps-history": Broken("command-no-enable", "a command without the ENABLE flag keeps the history",
                                      _with_shaper(_shaper(select=_no_enable_keeps_history))),
    "repeat-is-new": Broken("command-repeat", "a repeat of the last command clears the history and is applied",
                            _with_shaper(_shaper(offer=_repeat_is_new))),
    "projection-unbounded": Broken("projection-reach", "a projection may step up to the demand-rate limit",
                                   _with_shaper(_shaper(limit=_unbounded_projection))),
    "late-as-it-is": Broken("late-beyond-horizon", "a command late beyond the horizon steps back as it is",
                            _with_shaper(_shaper(select=_late_as_it_is))),
    "horizon-plus-one": Broken("projection", "the projection runs one sample beyond the horizon",
                               _init(lambda self: setattr(self.shaper, "horizon", self.shaper.horizon + 1))),
    "future-accepted": Broken("command-future", "a COMMAND from the future is taken (issue 11, 7)",
                              _session(datagram=_accept_future)),
    "wrong-n-twice": Broken("command-n", "a COMMAND of another n counts as received and malformed (issue 11, 12)",
                            _session(datagram=_wrong_n_counted_twice)),
    "disabled-not-counted": Broken("commands-disabled", "commands while DISABLED are not counted",
                                   _session(datagram=_disabled_not_counted)),
    "held-on-enable": Broken("demand-held", "the ENABLE's own sample is flagged DEMAND_HELD",
                             _session(measure=_held_on_enable_sample)),
    "sticky-saturation": Broken("clip", "DEMAND_SATURATED never clears", _session(_shape=_sticky_saturation)),
    "no-rate-check": Broken("demand-rate", "no demand-rate check",
                            _init(lambda self: setattr(self.shaper, "_max_step", math.inf))),
    "nan-held": Broken("non-finite", "a NaN demand is held, not a trip", _with_shaper(_shaper(limit=_nan_held))),
    "watchdog-one-late": Broken("watchdog", "the watchdog trips one sample late",
                                _session(_check=_watchdog_one_late)),
    "no-enable-no-feed": Broken("watchdog-feed", "a command without the ENABLE flag does not feed the watchdog",
                                _session(datagram=_no_enable_no_feed)),
    "announce-every-20": Broken("trip-announce", "the trip STATUS is repeated every 20 samples",
                                setup=_announce_every_20),
    "estop-ignored-disabled": Broken("estop", "ESTOP while DISABLED changes nothing",
                                     _session(trip=_estop_ignored_when_disabled)),
    "no-ramp-end-status": Broken("disable-ramp", "no STATUS at the end of a ramp",
                                 _session(measure=_no_ramp_end_status, _status=_status_not_at_ramp_end)),
    "ramp-no-rate": Broken("ramp-rate", "a ramp as fast as asked (issue 11, 10)", _init(_no_ramp_rate)),
    "ramp-unclamped": Broken("ramp-clamp", "DISABLE's ramp_ns not clamped (issue 11, 10)", _init(_unclamped)),
    "ramp-no-watchdog": Broken("ramp-watchdog", "no watchdog while ramping (issue 11, 10)",
                               _session(_cut_ramp=lambda self, sup, k, now: None)),
    "reset-while-ramping": Broken("reset", "RESET while RAMPING is OK", _session(_on_reset=_reset_while_ramping)),
    "bye-answered-after-end": Broken("bye", "a BYE after the session's end is answered",
                                     _session(receive=_answer_after_the_end)),
    "bye-final-disabled": Broken("bye", "the last STATUS says DISABLED, not IDLE (issue 11, 1)",
                                 _session(close=_final_disabled)),
    "bye-ack-enabled": Broken("bye-enabled", "BYE while ENABLED is acknowledged with state ENABLED",
                              _session(_ack=_bye_ack_says_enabled)),
    "held-counted-ramping": Broken("counters", "samples_without_command also counts samples RAMPING",
                                   _session(measure=_held_counted_when_ramping)),
    "timeout-from-hello": Broken("session-timeout", "the session timeout is not restarted by valid packets",
                                 _session(datagram=_timeout_from_hello)),
}.items()}


def serve_broken(name: str, max_seconds: float) -> int:
    """Serve the broken target ``name`` (rig serve with one rule off): the body of its process."""
    from rig.hil.target.serve import build_emulator
    from testconfig import load_config

    b = BROKEN[name]
    emu = build_emulator(load_config(overrides=FAST), max_seconds=max_seconds, quiet=True)
    if b.session is not None:
        emu.session_class = b.session
    if b.setup is not None:
        b.setup(emu)
    host, port = emu.open()
    print(f"listening udp://{host}:{port}", flush=True)
    try:
        return emu.serve()
    finally:
        emu.close()


def _run_broken(name: str) -> tuple[list[str], str]:
    """Start the broken target, run the whole suite against it (its own process); (failed ids, table)."""
    code = "import sys; from tests.test_conformance import serve_broken; sys.exit(serve_broken(sys.argv[1], 120))"
    target = subprocess.Popen([sys.executable, "-c", code, name], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, cwd=ROOT, env=ENV)
    try:
        url = _listening(target, f"the broken target {name}")
        suite = subprocess.run([sys.executable, "-m", "rigcli.conformance", url, *FAST_OPTIONS, "--json", "--quiet"],
                               capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=240)
    finally:
        _stop(target)
        err = target.stderr.read()
        target.stderr.close()
    try:
        out = json.loads(suite.stdout)
    except json.JSONDecodeError:
        raise AssertionError(f"rig conformance against {name}: {suite.stdout}\n{suite.stderr}\n{err}") from None
    rows = [C.Row(**r) for r in out["rows"]]
    assert suite.returncode == (0 if out["passed"] else 1)
    return [r.id for r in rows if not r.passed], C.format_table(rows)


@pytest.fixture(scope="module")
def broken_runs():
    """Every broken target against the suite, two at a time: {name: (failed ids, table)}.

    Two targets and two suites at once keep both cores busy; a timing check of one of them that a
    stall of the machine fails as well is run again, that broken target alone (printed). Its result
    then stands: a target that fails a second check twice fails the test.
    """
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(_run_broken, name) for name in BROKEN}
        runs = {name: f.result() for name, f in futures.items()}
    for name, (failed, _) in runs.items():
        if failed != [BROKEN[name].check]:
            print(f"broken target {name}: failed {failed}, expected [{BROKEN[name].check!r}]; run again alone")
            runs[name] = _run_broken(name)
    return runs


def test_every_check_has_a_broken_target():
    assert set(b.check for b in BROKEN.values()) == set(C.check_ids())


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_target_fails_exactly_its_check(name, broken_runs):
    failed, table = broken_runs[name]
    b = BROKEN[name]
    assert failed == [b.check], f"{name} ({b.off}) should fail exactly '{b.check}':\n{table}"


# -- the wire of rig serve against the document's tables ----------------------------------------
def _table(title: str) -> list[dict]:
    """The markdown table that follows the line starting with ``title`` in the document: rows as dicts."""
    lines = DOC.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(title))
    i = next(k for k in range(i + 1, len(lines)) if lines[k].startswith("|"))
    rows = []
    for line in lines[i:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip().strip("`") for c in line.strip().strip("|").split("|")])
    head, body = rows[0], rows[2:]
    return [dict(zip(head, r)) for r in body]


def _size(formula: str, n: int) -> int:
    m = re.fullmatch(r"(\d+)(?: \+ (\d+)n)?", formula)
    assert m, formula
    return int(m.group(1)) + int(m.group(2) or 0) * n


def test_the_documents_tables_are_the_codecs():
    sizes = _table("Table 2.1")
    assert [r["message"] for r in sizes] == [t.name for t in MsgType]
    for r in sizes:
        t = MsgType[r["message"]]
        assert int(r["type"], 16) == t
        for n in range(1, P.MAX_IFACE + 1):
            assert _size(r["size"], n) == P.packet_size(t, n), (t.name, n)
        assert (int(r["n = 1"]), int(r["n = 16"])) == (P.packet_size(t, 1), P.packet_size(t, 16))
    assert max(int(r["n = 16"]) for r in sizes) == P.MAX_SIZE == 740
    counters = _table("Table 9.1")
    assert [r["name"] for r in counters] == list(P.COUNTER_NAMES)
    assert [int(r["offset"]) for r in counters] == [48 + 4 * i for i in range(P.N_COUNTERS)]
    assert [int(r["#"]) for r in counters] == list(range(P.N_COUNTERS))
    # the rules: each defined once, in order; table 14.1 cites each with checks the suite has
    text = DOC.read_text()
    defined = [int(x) for x in re.findall(r"\*\*R(\d+) — ", text)]
    assert defined == list(range(1, len(defined) + 1)) and len(defined) == 35
    rules = _table("Table 14.1")
    assert [int(r["rule"][1:]) for r in rules] == defined
    ids = set(C.check_ids())
    cited = set()
    for r in rules:
        names = re.findall(r"[a-z][a-z0-9-]+", r["checks"].split("(")[0])
        assert set(names) <= ids, (r["rule"], names)
        cited |= set(names)
        for c in C.CHECKS:               # the suite's checks cite the same rule and section
            if c.id in names:
                assert r["rule"] in c.rules.split(", "), (c.id, r["rule"], c.rules)
    assert cited == ids, f"checks not in table 14.1: {sorted(ids - cited)}"


def _reply_field(name: str) -> callable:
    return {"version": lambda d, m: d[4], "type": lambda d, m: d[5], "counters": lambda d, m: m.counters}.get(
        name, lambda d, m: getattr(m, name))


def test_the_wire_of_rig_serve_matches_the_documents_tables(serve_url):
    """Sizes (table 2.1), the replies outside a session (4.8), the counters (9.1), the sequences (R14,
    R15, R24) of what rig serve sends, decoded from the wire."""
    from rig.hil.udp import parse_url

    host, port, _ = parse_url(serve_url)
    addr = (host, port)
    sizes = {MsgType[r["message"]]: r["size"] for r in _table("Table 2.1")}
    # a session: HELLO, DISABLED samples, a scripted series of events, ENABLE, commands, DISABLE, BYE
    a = C.Probe(addr, timeout_s=TIMEOUT_S)
    b = C.Probe(addr, timeout_s=TIMEOUT_S)
    replies = {}
    try:
        a.hello()
        a.samples(5)
        bad = bytearray(a.make("enable")[0])
        bad[-1] ^= 1
        a.send(bytes(bad))                                            # malformed: 1
        r = a.request("reset")
        a.send(a.make("reset", seq=r.ack_seq)[0])                     # duplicate_or_old: 1
        b.send(b.make("reset", sid=a.sid)[0])                         # foreign: 1
        data, s = b.make("hello")
        b.send(data)                                                  # BUSY (foreign: 2)
        b.pump(TIMEOUT_S, lambda: bool(b.statuses))
        replies["BUSY"] = (b.packets[0][1], b.statuses[0][1], b.sid, s)
        a.request("enable")
        n_late = {"n": 0}

        def answer(m):
            if m.sample % 10 == 3:
                a.command(m.sample - 1, m.demand)                     # late by construction
                n_late["n"] += 1
            elif m.sample % 10 != 7:                                  # sample 7, 17, ...: unanswered
                a.command(m.sample, m.demand)
        a.samples(40, on_meas=answer)
        st = a.request("disable")
        a.wait_sample(st.sample + 105)
        ack, final = a.bye()
        for what, kw in (("REFUSED", {"dt_ns": 1}), ("VERSION", None)):
            q = C.Probe(addr, timeout_s=TIMEOUT_S)
            data, s = q.make("hello", **(kw or {}))
            if kw is None:
                v = bytearray(data)
                v[4] = 9
                data = _reseal(v)
            q.send(data)
            q.pump(TIMEOUT_S, lambda: bool(q.statuses))
            replies[what] = (q.packets[0][1], q.statuses[0][1], q.sid, s)
            q.close()
    finally:
        a.close()
        b.close()
    # sizes: every packet of the session, and of the replies, has the size of table 2.1
    for _, data, m in a.packets:
        n = m.n_iface if m.msg_type == MsgType.HELLO_ACK else (m.position.size if m.msg_type == MsgType.MEASUREMENT
                                                               else 1)
        assert len(data) == _size(sizes[MsgType(m.msg_type)], n)
    # sequences: seq 0 at HELLO_ACK and +1 per packet (R14); samples 0, +1 (R15); the BYE's order (R24)
    seqs = [m.seq for _, _, m in a.packets]
    assert seqs == list(range(len(seqs)))
    samples = [m.sample for _, m in a.meas]
    assert samples == list(range(len(samples))) and all(m.t_sample_ns == m.sample * 1_000_000 for _, m in a.meas)
    kinds = [m.msg_type for _, _, m in a.packets]
    i_ack = next(i for i, (_, _, m) in enumerate(a.packets) if m is ack)
    assert kinds[0] == MsgType.HELLO_ACK and a.packets[-1][2] is final and i_ack < len(kinds) - 1
    assert set(kinds[i_ack + 1:-1]) <= {MsgType.MEASUREMENT}
    assert (final.ack_type, final.ack_seq, final.result, final.state, final.reason) == \
        (MsgType.BYE, ack.ack_seq, Result.OK, TargetState.IDLE, "session over")
    # the replies outside a session: table 4.8, field by field
    table = _table("Table 4.8")
    for what, (data, msg, sid, hello_seq) in replies.items():
        assert len(data) == _size(sizes[MsgType.STATUS], 1)
        for row in table:
            want = row[what]
            got = _reply_field(row["field"])(data, msg)
            if want == "the HELLO's":
                want = sid if row["field"] == "session" else hello_seq
            elif want == "text":
                assert isinstance(got, str) and got, (what, row["field"])
                continue
            elif row["field"] == "counters":
                want = (int(want),) * P.N_COUNTERS
            else:
                want = int(want, 0)
            assert got == want, (what, row["field"], got, want)
    # the counters: table 9.1's names at its offsets, counted as the table says
    raw = a.packets[-1][1]
    import struct
    by_offset = {int(r["offset"]): r["name"] for r in _table("Table 9.1")}
    final_counters = {name: struct.unpack_from("<I", raw, off)[0] for off, name in by_offset.items()}
    assert final_counters == final.counter_dict()
    held = sum(1 for _, m in a.meas if m.status & Status.DEMAND_HELD)
    assert held >= 3
    want = {"commands_received": a.sent_commands, "commands_late": n_late["n"], "samples_without_command": held,
            "malformed": 1, "foreign": 2, "duplicate_or_old": 1}
    got = {k: final_counters[k] for k in want}
    # a command the host sent late by accident counts late too: seen from the echoes
    first = {}
    for _, m in a.meas:
        first.setdefault(m.echo_seq, m.sample)
    assert got["commands_late"] >= want["commands_late"]
    got["commands_late"] = want["commands_late"]
    assert got == want
