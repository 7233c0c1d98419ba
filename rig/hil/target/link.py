"""The target's side of the wire: a UDP socket, and the faults the tests inject into it.

* :class:`UdpLink` - a non-blocking UDP socket: :meth:`~UdpLink.send`,
  :meth:`~UdpLink.wait` for a datagram, :meth:`~UdpLink.drain` what is
  queued with a bounded number of reads, into one reused buffer (the
  handler gets a memoryview of it, valid until it returns).
* :class:`FaultyLink` - the same interface wrapped around a :class:`UdpLink`,
  injecting :class:`testconfig.schema.TargetFaults` (``[target.faults]``):
  outgoing drops, duplicates, reordering, delay, garbage and packets of
  another session, incoming drops, and outages (nothing sent or received: a
  pulled cable) at given times after the session's first ENABLE. It follows
  the session from the packets it carries alone: a session is open from its
  first packet (the HELLO_ACK) until :meth:`~FaultyLink.reset`, and the
  outage clock starts when the target acknowledges an ENABLE with OK for the
  first time, at the arrival of that ENABLE.

Both keep to one interface: ``send(data, addr)`` for the session's traffic,
``reply(data, addr)`` for answers outside the session (never faulted),
``drain(handle)`` calling ``handle(data, addr, now_ns)`` per datagram,
``flush(now_ns)`` once per sample (a delayed packet that is due goes out),
``pending()`` whether a datagram is queued (a poll, no read), ``reset()`` when
a session ends, ``wait(timeout_s)``, ``address``, ``close()``.
"""
from __future__ import annotations

import random
import select
import socket
import time
from typing import Callable

from rig.hil import protocol as P
from rig.hil.protocol import MsgType, Result, TargetState

__all__ = ["UdpLink", "FaultyLink", "RECV_MAX", "DRAIN_MAX"]

#: largest datagram read [bytes]: more than any UDP payload of one Ethernet frame (1472), so that an
#: oversized datagram is read whole and refused by its size, never cut to a valid-looking packet
RECV_MAX = 2048
#: datagrams read per drain (bounded: a flood cannot stall a sample)
DRAIN_MAX = 256
_MEASUREMENT = int(MsgType.MEASUREMENT)
_STATUS = int(MsgType.STATUS)
_STATUS_SIZE = P.packet_size(MsgType.STATUS)
_ACK_TYPE = P.HEADER_SIZE          # STATUS payload: ack_type, result, ... (docs/hil-protocol.md 4.6)


class UdpLink:
    """A non-blocking UDP socket.

    Parameters
    ----------
    sock : a bound datagram socket (made non-blocking here); anything with
        ``sendto``, ``recvfrom``, ``getsockname``, ``close`` (and a ``fileno``
        for :meth:`wait`) will do.
    clock : integer nanosecond clock that stamps each datagram read [ns].
    """

    def __init__(self, sock, clock: Callable[[], int] = time.perf_counter_ns):
        self.sock = sock
        self.clock = clock
        if hasattr(sock, "setblocking"):
            sock.setblocking(False)
        self._buf = bytearray(RECV_MAX)
        self._view = memoryview(self._buf)
        self._poll = _poller(sock)

    @classmethod
    def bind(cls, host: str, port: int, clock: Callable[[], int] = time.perf_counter_ns) -> "UdpLink":
        """A link on a new UDP socket bound to ``(host, port)`` (port 0: a free one)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((host, int(port)))
        except OSError:
            sock.close()
            raise
        return cls(sock, clock)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return tuple(self.sock.getsockname()[:2])

    def send(self, data: bytes, addr) -> None:
        """Send one datagram; a failure is ignored (an unreachable host is the watchdog's business)."""
        try:
            self.sock.sendto(data, addr)
        except OSError:
            pass

    reply = send

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for a datagram; whether one is queued."""
        try:
            r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except InterruptedError:
            return False
        return bool(r)

    def pending(self) -> bool:
        """Whether a datagram is queued: one ``poll`` of the socket with no wait, nothing read.

        0.7 us here, against 2.4 us for a read that finds nothing (the ``BlockingIOError`` it raises);
        a socket that cannot be polled (no ``fileno``, or no ``select.poll`` on this system) says False.
        """
        return self._poll is not None and bool(self._poll(0))

    def drain(self, handle: Callable[[bytes, tuple, int], None]) -> None:
        """``handle(data, addr, now_ns)`` for each queued datagram, at most :data:`DRAIN_MAX` of them.

        ``data`` is a memoryview of the link's buffer (a socket without ``recvfrom_into``: bytes),
        stamped ``now_ns`` when read; a handler that keeps it must copy it.
        """
        clock = self.clock
        recv_into = getattr(self.sock, "recvfrom_into", None)
        if recv_into is None:
            recv = self.sock.recvfrom
            for _ in range(DRAIN_MAX):
                try:
                    data, addr = recv(RECV_MAX)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:      # e.g. ICMP port unreachable of an earlier send
                    continue
                handle(data, addr, clock())
            return
        buf, view = self._buf, self._view
        for _ in range(DRAIN_MAX):
            try:
                m, addr = recv_into(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:          # e.g. ICMP port unreachable of an earlier send
                continue
            handle(view[:m], addr, clock())

    def flush(self, now_ns: int) -> None:
        """Nothing is ever held back here."""

    def reset(self) -> None:
        """Nothing is kept per session here."""

    def close(self) -> None:
        self.sock.close()


def _poller(sock):
    """The ``poll`` method of a :func:`select.poll` object watching ``sock`` for input, or None."""
    if not hasattr(select, "poll") or not hasattr(sock, "fileno"):
        return None
    try:
        p = select.poll()
        p.register(sock.fileno(), select.POLLIN)
    except (OSError, ValueError, TypeError):
        return None
    return p.poll


def _acks_enable(data: bytes) -> bool:
    """``data`` is a STATUS acknowledging an ENABLE with OK."""
    return (len(data) == _STATUS_SIZE and data[5] == _STATUS and data[_ACK_TYPE] == MsgType.ENABLE
            and data[_ACK_TYPE + 1] == Result.OK)


class FaultyLink:
    """A :class:`UdpLink` with faults injected (for tests). Probabilities are per packet.

    Parameters
    ----------
    inner : the :class:`UdpLink` that carries what gets through.
    faults : :class:`testconfig.schema.TargetFaults` - ``drop`` (outgoing), ``drop_in``
        (incoming, while a session is open), ``dup``, and after each MEASUREMENT:
        ``reorder`` (held back, sent after the next one), ``late`` (sent ``late_s``
        [s] later, at the first :meth:`flush` due), ``garbage`` (random bytes or the
        packet with one bit flipped, sent after it), ``foreign`` (a STATUS of
        another session, sent after it); ``outages``: ``(start_s, duration_s)``
        rows [s] after the session's first ENABLE, during which nothing is sent
        or received. ``seed`` seeds one random generator for the link's life.
    """

    def __init__(self, inner: UdpLink, faults):
        self.inner = inner
        self.faults = faults
        self.clock = inner.clock
        self._rng = random.Random(faults.seed)
        self._late_ns = int(faults.late_s * 1e9)
        self._outages = tuple((float(a), float(d)) for a, d in faults.outages)
        self._handle = None
        self._rx_now = 0
        self.reset()

    @property
    def sock(self):
        return self.inner.sock

    @property
    def address(self) -> tuple[str, int]:
        return self.inner.address

    def reset(self) -> None:
        """The session is over: forget it (held and delayed packets are dropped)."""
        self.open = False                 # a session is open (its first packet went out)
        self.epoch_ns: int | None = None  # arrival of the session's first ENABLE [ns]
        self._held: tuple | None = None   # reorder: one (data, addr) held back
        self._delayed: list = []          # late: [(due_ns, data, addr)]

    def in_outage(self, now_ns: int) -> bool:
        """Whether ``now_ns`` [ns] falls in an outage."""
        if not self._outages or self.epoch_ns is None:
            return False
        t = (now_ns - self.epoch_ns) * 1e-9
        return any(a <= t < a + d for a, d in self._outages)

    # -- out ---------------------------------------------------------------------
    def reply(self, data: bytes, addr) -> None:
        """An answer outside the session: never faulted."""
        self.inner.send(data, addr)

    def send(self, data: bytes, addr) -> None:
        """One packet of the session, through the faults."""
        f = self.faults
        self.open = True
        if self.epoch_ns is None and _acks_enable(data):
            self.epoch_ns = self._rx_now          # the ENABLE it answers arrived then
        now = self.clock()
        if self.in_outage(now):
            return
        rng = self._rng
        rnd = rng.random
        sendto = self.inner.send
        measurement = data[5] == _MEASUREMENT
        if f.drop and rnd() < f.drop:
            return
        if measurement and f.late and rnd() < f.late:
            self._delayed.append((now + self._late_ns, data, addr))
            return
        if measurement and f.reorder and self._held is None and rnd() < f.reorder:
            self._held = (data, addr)
            return
        sendto(data, addr)
        if f.dup and rnd() < f.dup:
            sendto(data, addr)
        if self._held is not None and measurement:
            sendto(*self._held)
            self._held = None
        if measurement and f.garbage and rnd() < f.garbage:
            if rnd() < 0.5:
                junk = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 120)))
            else:                                   # a real packet with one bit flipped: CRC catches it
                b = bytearray(data)
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
                junk = bytes(b)
            sendto(junk, addr)
        if measurement and f.foreign and rnd() < f.foreign:
            other = (int.from_bytes(data[8:12], "little") ^ 0x5A5A5A5A) or 1
            sendto(P.pack_status(other, rng.getrandbits(32), now, ack_type=0, result=0,
                                 state=TargetState.ENABLED, trip=0, ack_seq=0, status=0, sample=0,
                                 reason="a packet of another session"), addr)

    def flush(self, now_ns: int) -> None:
        """Send the delayed packets that are due at ``now_ns`` [ns] (unless in an outage)."""
        if self._delayed:
            due = [d for d in self._delayed if d[0] <= now_ns]
            if due:
                self._delayed = [d for d in self._delayed if d[0] > now_ns]
                for _, data, addr in due:
                    if not self.in_outage(now_ns):
                        self.inner.send(data, addr)

    # -- in ----------------------------------------------------------------------
    def wait(self, timeout_s: float) -> bool:
        return self.inner.wait(timeout_s)

    def pending(self) -> bool:
        """As :meth:`UdpLink.pending` (what is queued may yet be dropped by :meth:`drain`)."""
        return self.inner.pending()

    def drain(self, handle: Callable[[bytes, tuple, int], None]) -> None:
        """As :meth:`UdpLink.drain`; while a session is open, datagrams are lost in an outage and
        with probability ``drop_in``."""
        self._handle = handle
        self.inner.drain(self._incoming)

    def _incoming(self, data: bytes, addr, now: int) -> None:
        if self.open and (self.in_outage(now) or (self.faults.drop_in and self._rng.random() < self.faults.drop_in)):
            return
        self._rx_now = now
        self._handle(data, addr, now)

    def close(self) -> None:
        self.inner.close()
