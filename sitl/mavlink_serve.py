"""The adapter that puts the world and the emulated autopilot behind MAVLink sockets.

Single-threaded and tick-driven (STYLE rule 8): one ``selectors`` loop reads every endpoint
without blocking, hands each decoded message to :class:`sitl.mavlink_autopilot.MavlinkAutopilot`
at once (so an ACK leaves within one select wake-up, not one tick), and once per control tick
observes the world, runs the autopilot's tick, sends the streams and advances the physics.

Endpoints (``--mavlink URL``, repeatable; everything on 127.0.0.1 unless a host is named):

- ``udpout:HOST:PORT`` -- PX4 style: the SITL sends to HOST:PORT from an ephemeral port and
  answers whoever sends to that port.
- ``udpin:HOST:PORT`` -- listen on HOST:PORT; send to every peer that has spoken (the last 8).
- ``tcpin:HOST:PORT`` -- ArduPilot SITL style: listen, accept any number of clients.

Every outgoing frame is encoded once and sent on every link (and recorded once); UDP input is
decoded per datagram (the codec is reset at each datagram boundary, reliability note §0.6).

Clocks:

- **real time** (``--realtime [--speedup K]``): a tick every ``tick_dt / K`` wall seconds.
- **lockstep** (``--lockstep``): the next tick begins when the client has answered the
  current one: a SET_POSITION_TARGET_LOCAL_NED whose ``time_boot_ms`` is at least the
  ``time_boot_ms`` of that tick's telemetry. The answer is taken in by the next tick's
  autopilot step (as a real autopilot takes a setpoint in at its next loop), so the world
  integrates the current tick (and the autopilot observes its result) while the client
  computes: the two processes overlap. Until the first answer the SITL freewheels in
  real time (so a client can connect, arm and take off); after ``lockstep_timeout`` wall
  seconds without an answer it logs a warning, carries on with the last command and
  freewheels again until the client answers a tick.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import os
import selectors
import signal
import socket
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, BinaryIO

from companion.lockstep import WaitBudget, freeze_startup_heap, pin_other_threads, select_spinning
from protocols import gate
from protocols.mavlink import urls
from protocols.mavlink.codec import Codec, Frame
from protocols.mavlink.tlog import TlogWriter

if TYPE_CHECKING:
    from companion.mavlink_signing import LinkSigning
from sitl.host import WorldHost
from sitl.mavlink_autopilot import MavlinkAutopilot, TruthSample

log = logging.getLogger("sitl.mavlink")

MAX_UDP_PEERS = 8
LOCKSTEP_REPLY_WAIT_S = 0.1
"""Lockstep: the longest wall-clock wait for a tick's outstanding Zenoh replies [s] (they
take 0.1–1 ms on loopback; a dead peer costs this once per poll). A wait that runs out lets
the tick go on without them, and the run then differs (a poll unanswered at its tick moves a
handover). 20 ms, as until 2026-12-15, ran out under a CPU hog on the 2-core machine (3 of
~1100 waits in one of two circle runs, RMS 0.157 m instead of 0.1259 m); 100 ms ran out in
none of four such runs (each 0.1259 m). Lockstep disengages after ``lockstep_timeout_s``
without a MAVLink answer, so a peer that has gone pays it at most a few times."""
MAX_TCP_BACKLOG_BYTES = 1 << 20
LOCKSTEP_SPIN_S = 0.003
"""Lockstep: how long to poll for the client's answer without blocking before sleeping in
``select`` [s] (``--lockstep-spin``). A lockstep wait lasts ~1 ms of wall time; waking from a
sleep costs the SITL (and the client, which does the same) a wake-up and a cold CPU on every
tick. Measured on the circle (2 cores, PX4, tools/bench/bench_loop.py): 0 -> 9.3-9.9x real
time, 1 ms -> 13.0x, 3 ms -> 12.8-14.8x; 3 ms covers a tick's wait with margin and bounds the
CPU burnt on a client that has stopped. Only while engaged in lockstep; the poll yields
(sched_yield), so the Zenoh threads run as soon as they have work."""


PACKED_AHEAD = "_skyleash_packed_ahead"
"""The attribute :meth:`Server._advance` puts on each message the autopilot builds ahead of
its tick (``MavlinkAutopilot.prepare_control``): the frame packed then, without its sequence
number (``Codec.encode_unsequenced``); :meth:`Server._send` numbers it
(``Codec.sequence``) -- byte for byte what encoding it at send time gives."""


class ExitStatus(enum.Enum):
    DURATION = "duration reached"
    INTERRUPTED = "interrupted"


Endpoint = urls.MavlinkUrl
SITL_URL_KINDS = ("udpout", "udpin", "tcpin")


def parse_endpoint(url: str) -> Endpoint:
    """``udpout:HOST:PORT`` / ``udpin:HOST:PORT`` / ``tcpin:HOST:PORT`` (also with ``://``);
    an empty HOST means 127.0.0.1. Raises ValueError with the reason."""
    return urls.parse_url(url, SITL_URL_KINDS)


class _Link:
    """One endpoint: its sockets, a decoder per stream, and a send method."""

    def __init__(self, ep: Endpoint) -> None:
        self.ep = ep
        self.rx_frames = 0
        self.bad_frames = 0
        self.unknown_ids = 0
        """Well-framed frames of message ids the dialect does not define: dropped by the
        codec, never acted on (the semantic gate's ``unknown_id``; also in bad_frames)."""
        self._unknown_log = gate.GateCounters()
        self.tx_errors = 0

    def sockets(self) -> list[socket.socket]:
        raise NotImplementedError

    def readable(self, sock: socket.socket) -> list[Frame]:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        for s in self.sockets():
            s.close()

    def _decode(self, codec: Codec, data: bytes, datagram: bool) -> list[Frame]:
        unknown_before = codec.stats.unknown_frames
        events = codec.receive_datagram(data) if datagram else codec.receive_frames(data)
        unknown = codec.stats.unknown_frames - unknown_before
        if unknown:
            self.unknown_ids += unknown
            if self._unknown_log.refuse(gate.Kind.UNKNOWN_ID, time.monotonic(), unknown):
                log.info("%s: gate: unknown message ids dropped, %d so far", self.ep,
                         self.unknown_ids)
        frames = [e for e in events if isinstance(e, Frame)]
        bad = len(events) - len(frames)
        if bad:
            self.bad_frames += bad
            log.warning("%s: %d undecodable frame(s) dropped", self.ep, bad)
        self.rx_frames += len(frames)
        return frames


class _UdpLink(_Link):
    def __init__(self, ep: Endpoint) -> None:
        super().__init__(ep)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peers: list[tuple[str, int]] = []
        if ep.kind == "udpin":
            self.sock.bind((ep.host, ep.port))
        else:
            self.sock.bind(("127.0.0.1" if ep.host.startswith("127.") else "0.0.0.0", 0))
            self.peers = [(ep.host, ep.port)]
        self._codec = Codec()

    def sockets(self) -> list[socket.socket]:
        return [self.sock]

    def readable(self, sock: socket.socket) -> list[Frame]:
        out: list[Frame] = []
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:   # e.g. ICMP port unreachable from a closed client
                log.debug("%s: recv: %s", self.ep, exc)
                break
            if self.ep.kind == "udpin" and addr not in self.peers:
                self.peers = ([*self.peers, addr])[-MAX_UDP_PEERS:]
                log.info("%s: peer %s:%d", self.ep, *addr)
            out += self._decode(self._codec, data, datagram=True)
        return out

    def send(self, data: bytes) -> None:
        for addr in self.peers:
            try:
                self.sock.sendto(data, addr)
            except OSError:
                self.tx_errors += 1


class _TcpInLink(_Link):
    def __init__(self, ep: Endpoint) -> None:
        super().__init__(ep)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((ep.host, ep.port))
        self.listener.listen(4)
        self.listener.setblocking(False)
        self.clients: dict[socket.socket, tuple[Codec, bytearray]] = {}
        self.on_new_socket: Callable[[socket.socket], None] | None = None
        self.on_closed_socket: Callable[[socket.socket], None] | None = None

    def sockets(self) -> list[socket.socket]:
        return [self.listener, *self.clients]

    def readable(self, sock: socket.socket) -> list[Frame]:
        if sock is self.listener:
            try:
                conn, addr = sock.accept()
            except OSError:
                return []
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients[conn] = (Codec(), bytearray())
            log.info("%s: client %s:%d", self.ep, *addr)
            if self.on_new_socket:
                self.on_new_socket(conn)
            return []
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return []
        return self._decode(self.clients[sock][0], data, datagram=False)

    def _drop(self, sock: socket.socket) -> None:
        self.clients.pop(sock, None)
        if self.on_closed_socket:
            self.on_closed_socket(sock)
        sock.close()
        log.info("%s: client gone", self.ep)

    def send(self, data: bytes) -> None:
        for sock, (_, pending) in list(self.clients.items()):
            pending += data
            try:
                n = sock.send(pending)
                del pending[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(sock)
                continue
            if len(pending) > MAX_TCP_BACKLOG_BYTES:   # a stalled client: drop the backlog
                self.tx_errors += 1
                pending.clear()


def open_link(ep: Endpoint) -> _Link:
    return _TcpInLink(ep) if ep.kind == "tcpin" else _UdpLink(ep)


@dataclasses.dataclass
class ServeStats:
    ticks: int = 0
    overruns: int = 0
    lockstep_waits: int = 0
    lockstep_timeouts: int = 0
    rx: int = 0
    tx: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    lockstep_wall_s: float = 0.0
    """Wall time of the ticks run engaged in lockstep and answered (the loop's own speed,
    without the real-time phases before the client answers, nor a last tick cut short by a
    stop while it waited: at the mission's end the companion exits, and that tick's wait ran
    until the SITL was stopped, ~1 s)."""
    lockstep_sim_s: float = 0.0
    lockstep_tick_max_s: float = 0.0
    """The longest wall time of one tick engaged in lockstep [s]: the SITL's step, the
    client's answer and every wait between (the issue's stall bound is one real control
    period, 20 ms at 50 Hz)."""
    lockstep_ticks_over_period: int = 0
    """Engaged ticks that took longer than one real control period (``tick_dt_s``)."""
    zenoh_waits: int = 0
    """Lockstep ticks that waited for something over Zenoh (a reply, a cmd_vel)."""
    zenoh_wait_timeouts: int = 0
    """... of which the wait ran out (:data:`LOCKSTEP_REPLY_WAIT_S`): the tick went on
    without it, and what it waited for lands a tick late."""


class Server:
    """The loop (module docstring). ``tickers`` are called with the simulated time once per
    tick before the physics advances, before the tick's MAVLink burst (e.g. the Zenoh rover
    node's ``tick``, or in lockstep its ``take_inputs``), ``late_tickers`` right after it
    (the node's ``flush``; in lockstep its ``tick`` first: ``RoverNode.drive_after_burst``),
    ``preparers`` with the next tick's time right after the physics advanced, while the client
    computes (the node's ``prepare``: that tick's odometry, built ahead); ``awaiting`` report
    what the last tick still waits for over Zenoh (:meth:`_await_replies`), ``answered_first``
    what this tick's tickers asked that the client must have answered before the tick's burst
    goes out (lockstep, engaged: the rover node's arbiter polls, sent a tick ahead from its
    ``prepare`` -- the companion answers them between ticks, so each takes effect at the tick
    it was sent for whatever the wall-clock speed)."""

    def __init__(self, host: WorldHost, autopilot: MavlinkAutopilot, endpoints: Sequence[Endpoint],
                 *, tick_dt_s: float = 0.02, lockstep: bool = False, speedup: float = 1.0,
                 lockstep_timeout_s: float = 1.0, lockstep_spin_s: float = LOCKSTEP_SPIN_S,
                 record: BinaryIO | None = None,
                 tickers: Sequence[Callable[[float], object]] = (),
                 late_tickers: Sequence[Callable[[float], object]] = (),
                 awaiting: Sequence[Callable[[], int]] = (),
                 answered_first: Sequence[Callable[[], int]] = (),
                 preparers: Sequence[Callable[[float], object]] = (),
                 signing: LinkSigning | None = None,
                 zenoh_cpus: frozenset[int] | None = None,
                 zenoh_thread_policy: str | None = None) -> None:
        if speedup <= 0:
            raise ValueError("speedup must be > 0")
        self.host, self.ap = host, autopilot
        self.endpoints = list(endpoints)
        self.tick_dt_s = tick_dt_s
        self.lockstep = lockstep
        self.speedup = speedup
        self.lockstep_timeout_s = lockstep_timeout_s
        if not lockstep_spin_s >= 0.0:
            raise ValueError("lockstep_spin_s must be >= 0")
        self.lockstep_spin_s = lockstep_spin_s
        self._record = TlogWriter(record) if record is not None else None
        self._tickers = list(tickers)
        self._late_tickers = list(late_tickers)
        self._awaiting = list(awaiting)
        self._answered_first = list(answered_first)
        self._engaged = False
        self._preparers = list(preparers)
        self.zenoh_cpus = zenoh_cpus
        """The CPUs for the process's other threads -- the rover node's Zenoh -- from the
        loop's start (``--zenoh-cpus``, :func:`companion.lockstep.pin_other_threads`)."""
        self.zenoh_thread_policy = zenoh_thread_policy
        """Their scheduling policy from the loop's start (``--zenoh-thread-policy``)."""
        self.signing = signing
        """MAVLink 2 signing on every link (None: off): out signed, in checked first."""
        self._codec = Codec(autopilot.sysid, autopilot.compid)
        self._record_codec = Codec(autopilot.sysid, autopilot.compid)
        """Encodes what is recorded but not sent (the ground truth off the wire,
        ``MavlinkAutopilot.truth_on_wire``): a sequence of its own, so the frames on the wire
        count theirs without a gap."""
        self.stats = ServeStats()
        self.links: list[_Link] = []
        self._sel: selectors.BaseSelector | None = None
        self._stop = False
        self._answered = False
        self._replies_due = False
        self._tick_ms = 0
        self.t_s = 0.0

    # -- plumbing -----------------------------------------------------------------------

    def open(self) -> Server:
        self._sel = selectors.DefaultSelector()
        for ep in self.endpoints:
            link = open_link(ep)
            self.links.append(link)
            for s in link.sockets():
                self._sel.register(s, selectors.EVENT_READ, link)
            if isinstance(link, _TcpInLink):
                link.on_new_socket = self._register_client(link)
                link.on_closed_socket = self._sel.unregister
            log.info("MAVLink endpoint %s (%s)", ep, self.ap.personality)
        return self

    def _register_client(self, link: _Link) -> Callable[[socket.socket], None]:
        sel = self._sel
        assert sel is not None

        def register(s: socket.socket) -> None:
            sel.register(s, selectors.EVENT_READ, link)
        return register

    def close(self) -> None:
        for link in self.links:
            link.close()
        self.links.clear()
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    def __enter__(self) -> Server:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stop(self) -> None:
        self._stop = True

    def _send(self, msgs: Sequence[Any]) -> None:
        # encode the whole burst first, then send it back to back: a client woken by the
        # first datagram finds the rest of the tick already there; a message packed ahead
        # (_advance: the tick's control streams) only gets its sequence number and CRC now
        seq, enc = self._codec.sequence, self._codec.encode
        raws = [seq(pre) if (pre := getattr(msg, PACKED_AHEAD, None)) is not None else enc(msg)
                for msg in msgs]
        if self.signing is not None:
            raws = [self.signing.sign(raw) for raw in raws]
        for raw in raws:
            for link in self.links:
                link.send(raw)
        self._write_record(raws)
        self.stats.tx += len(raws)

    def _write_record(self, raws: Sequence[bytes]) -> None:
        """Append frames to the recording (``record``), stamped now, if there is one."""
        if self._record is not None:
            t_us = int(time.time() * 1e6)
            for raw in raws:
                self._record.write_frame(t_us, raw)

    def _poll(self, timeout: float, *, spin_s: float = 0.0) -> None:
        """Handle what every endpoint has; wait up to ``timeout`` [s] for something, polling
        without blocking for the first ``spin_s`` of it (:data:`LOCKSTEP_SPIN_S`)."""
        assert self._sel is not None
        for key, _ in select_spinning(self._sel, timeout, spin_s):
            link: _Link = key.data
            for fr in link.readable(key.fileobj):  # type: ignore[arg-type]
                if self.signing is not None and not self.signing.accept(fr):
                    continue   # refused (counted, logged once a second per kind)
                self.stats.rx += 1
                if self._record is not None:
                    self._record.write_frame(int(time.time() * 1e6), fr.raw)
                msg = fr.msg
                if (msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                        and msg.time_boot_ms >= self._tick_ms):
                    self._answered = True
                replies = self.ap.receive(msg, self.t_s, (fr.header.sysid, fr.header.compid))
                self._send(replies)

    def _observe(self) -> None:
        """The autopilot's estimator takes in the world's current state (its time
        ``host.t_s``: the next tick's, when called after :meth:`_advance`)."""
        tel, _ = self.host.telemetry()
        tr = self.host.truth()
        self.ap.observe(self.host.t_s, tel, TruthSample(tr.tether_force_on_quad_n,
                                                        tr.tether_length_m, tr.rover_pose))

    def _tick_out(self) -> None:
        """Run the autopilot on what it observed, send the streams (stamped with the current
        time): the control part first, the rest built and sent after it."""
        res, control = self.ap.tick_control(self.t_s)
        self.host.setpoint = res.setpoint
        self.host.set_motors(res.motors_on)
        self._tick_ms = self.ap.time_boot_ms
        self._answered = False
        if self._replies_due:   # the rover node takes them in now: wait as late as that
            self._replies_due = False
            self._await_replies()
        # the rover node's tick first: it takes in the last tick's cmd_vel and sets the
        # wheels (in lockstep only the taking in, RoverNode.take_inputs; the rest of its tick
        # is a late ticker, after the burst; its odometry and arbiter polls of the tick went
        # out a tick ahead, from prepare: RoverNode.early_odometry/arbiter_ahead); then --
        # once the polls are answered -- what the client needs for the tick, the control
        # burst ending with ATTITUDE, and the rest while it computes
        for f in self._tickers:
            f(self.t_s)
        if self._engaged:
            self._await(self._answered_first)
        self._send(control)
        self._send(self.ap.tick_rest(self.t_s))
        off_wire = self.ap.take_truth_off_wire()   # taken every tick, framed only if kept
        if self._record is not None:
            self._write_record([self._record_codec.encode_payload(cls, payload)
                                for cls, payload in off_wire])
        for f in self._late_tickers:
            f(self.t_s)

    def _await_replies(self) -> None:
        """Lockstep: the last tick's answer is in and this tick's autopilot step is done; wait
        (at most :data:`LOCKSTEP_REPLY_WAIT_S` of wall time) before the rover node's tick for
        what the last tick awaits over Zenoh, which may trail the MAVLink answer -- the
        follower rover's cmd_vel -- so it is taken in at the next tick whatever the
        wall-clock speed: the wheels lag the answer by one tick. (The replies to the rover's
        arbiter polls are awaited before the tick's burst: ``answered_first``.)"""
        self._await(self._awaiting)

    def _await(self, awaiting: Sequence[Callable[[], int]]) -> None:
        """Wait (at most :data:`LOCKSTEP_REPLY_WAIT_S` of wall time that this process ran:
        :class:`companion.lockstep.WaitBudget`) until each of
        ``awaiting`` reports 0: polling, yielding the CPU at each poll (``os.sched_yield``:
        Zenoh's threads, which deliver what is awaited, go first) for the first
        ``lockstep_spin_s``, then in 50 µs sleeps. A sleep is no short wait: ``time.sleep``
        of 50 µs lasts 136 µs here (the kernel's timer slack), and these waits are mostly
        shorter than that."""
        waiting = [w for w in awaiting if w() > 0]
        if not waiting:
            return
        self.stats.zenoh_waits += 1
        now = time.monotonic()
        budget, spin_until = WaitBudget(LOCKSTEP_REPLY_WAIT_S), now + self.lockstep_spin_s
        while any(w() > 0 for w in waiting):
            now = time.monotonic()
            if budget.left() <= 0.0:   # a pause of the machine is not counted
                self.stats.zenoh_wait_timeouts += 1
                log.info("lockstep: waited %.0f ms for Zenoh at t=%.3f s in vain (%s)",
                          LOCKSTEP_REPLY_WAIT_S * 1e3, self.t_s,
                          ", ".join(getattr(w, "__name__", "?") for w in waiting if w() > 0))
                return
            if now < spin_until:
                os.sched_yield()
            else:
                time.sleep(50e-6)

    def _advance(self) -> None:
        """Integrate the tick's physics at once, while the client computes its answer: the
        tick runs on what :meth:`_tick_out` gave the host (the answer to this tick is taken in
        by the next one, as before), so the world's next state -- and its telemetry, drawn
        here, once per state -- is ready when the answer comes. The loop's clock
        (``self.t_s``, the time messages received meanwhile are stamped with) moves on in
        :meth:`_commit`. The autopilot observes the new state here too: a message received
        meanwhile is handled against it (it is the state the next tick's answer acts on)."""
        self.host.advance(self.tick_dt_s)
        self._observe()
        for msg in self.ap.prepare_control(self.host.t_s):
            setattr(msg, PACKED_AHEAD, self._codec.encode_unsequenced(msg))
        for f in self._preparers:
            f(self.host.t_s)

    def _commit(self) -> None:
        self.t_s = self.host.t_s
        self.stats.ticks += 1

    # -- the loop -----------------------------------------------------------------------

    def run(self, duration_s: float | None = None) -> ExitStatus:
        """Serve until ``duration_s`` of simulated time (None: until :meth:`stop` / SIGINT /
        SIGTERM)."""
        if self._sel is None:
            self.open()
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, lambda *_: self.stop())
        freeze_startup_heap()
        pin_other_threads(self.zenoh_cpus, self.zenoh_thread_policy)
        wall0 = time.monotonic()
        sim0 = self.t_s
        status = ExitStatus.INTERRUPTED
        period = self.tick_dt_s / self.speedup
        next_wall = wall0
        engaged = False
        self._observe()
        for f in self._preparers:   # the first tick's, as _advance does for every next one
            f(self.host.t_s)
        try:
            while not self._stop:
                if duration_s is not None and self.t_s - sim0 >= duration_s - 1e-9:
                    status = ExitStatus.DURATION
                    break
                it0, was_engaged, t_tick = time.monotonic(), engaged, self.t_s
                self._engaged = self.lockstep and engaged
                self._tick_out()
                it1 = time.monotonic()
                self._poll(0.0)
                self._advance()
                it2 = time.monotonic()
                if self.lockstep and engaged:
                    deadline = time.monotonic() + self.lockstep_timeout_s
                    self.stats.lockstep_waits += 1
                    while not self._answered and not self._stop:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._poll(left, spin_s=self.lockstep_spin_s)
                    if self._answered:
                        self._replies_due = True   # awaited by the next _tick_out
                    if not self._answered and not self._stop:
                        self.stats.lockstep_timeouts += 1
                        engaged = False
                        log.warning("lockstep: no answer to tick t=%.3f s (time_boot_ms %d) "
                                    "within %.2f s; carrying on with the last command, "
                                    "freewheeling in real time until the client answers",
                                    self.t_s, self._tick_ms, self.lockstep_timeout_s)
                    next_wall = time.monotonic()
                else:
                    next_wall += period
                    while not self._stop:
                        left = next_wall - time.monotonic()
                        if left <= 0 or (self.lockstep and self._answered):
                            break
                        self._poll(left)
                    if self.lockstep and self._answered:
                        if not engaged:
                            log.info("lockstep: client answered tick t=%.3f s; lockstep "
                                     "engaged", self.t_s)
                        engaged = True
                    lag = time.monotonic() - next_wall
                    if lag > 5 * period:
                        self.stats.overruns += 1
                        next_wall = time.monotonic()
                self._commit()
                if was_engaged and engaged and self._answered:   # not the one stopped in
                    tick_wall = time.monotonic() - it0
                    self.stats.lockstep_wall_s += tick_wall
                    self.stats.lockstep_sim_s += self.tick_dt_s
                    if tick_wall > self.stats.lockstep_tick_max_s:
                        self.stats.lockstep_tick_max_s = tick_wall
                    if tick_wall > self.tick_dt_s:
                        self.stats.lockstep_ticks_over_period += 1
                        log.info("lockstep: tick t=%.3f s took %.1f ms of wall time (over "
                                 "the %.0f ms period): %.1f ms for the tick (autopilot, "
                                 "burst, rover), %.1f ms integrating and preparing the next, "
                                 "%.1f ms waiting for the answer",
                                 t_tick, tick_wall * 1e3, self.tick_dt_s * 1e3,
                                 (it1 - it0) * 1e3, (it2 - it1) * 1e3,
                                 (time.monotonic() - it2) * 1e3)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.stats.wall_s += time.monotonic() - wall0
            self.stats.sim_s += self.t_s - sim0
        return status

    def summary(self) -> str:
        st = self.stats
        rtf = st.sim_s / st.wall_s if st.wall_s > 0 else float("nan")
        refused = {k: v for k, v in self.ap.stats.items() if k.startswith("refused")}
        bad = sum(lk.bad_frames for lk in self.links)
        unknown = sum(lk.unknown_ids for lk in self.links)
        lrtf = (st.lockstep_sim_s / st.lockstep_wall_s if st.lockstep_wall_s > 0
                else float("nan"))
        return (f"{st.sim_s:.2f} s simulated in {st.wall_s:.2f} s wall (real-time factor "
                f"{rtf:.2f}); in lockstep {st.lockstep_sim_s:.2f} s simulated in "
                f"{st.lockstep_wall_s:.2f} s wall (real-time factor {lrtf:.2f}; longest tick "
                f"{st.lockstep_tick_max_s * 1e3:.1f} ms, {st.lockstep_ticks_over_period} over "
                f"{self.tick_dt_s * 1e3:.0f} ms); {st.ticks} "
                f"ticks, {st.overruns} overruns, Zenoh waits {st.zenoh_waits} "
                f"({st.zenoh_wait_timeouts} ran out), rx {st.rx}, tx {st.tx}, "
                f"bad frames {bad}, lockstep timeouts {st.lockstep_timeouts}, refusals "
                f"{sum(refused.values())} {refused}, gate {self.ap.gate.summary()}, "
                f"unknown ids {unknown} (none acted on)" + self._signing_summary())

    def _signing_summary(self) -> str:
        if self.signing is None:
            return ""
        n = sum(v for k, v in self.ap.stats.items() if k.startswith("setpoint:"))
        return f"; setpoints accepted {n}; signing: {self.signing.summary()}"


__all__ = ["Endpoint", "ExitStatus", "ServeStats", "Server", "open_link", "parse_endpoint"]
