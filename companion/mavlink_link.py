"""The companion's MAVLink adapter: one non-blocking UDP or TCP socket around the pure pieces.

Thin by design (STYLE rule 8): bytes from the socket go through :class:`protocols.mavlink.codec.
Codec` into :class:`companion.mavlink_state.TelemetryCache` (newest values) and
:class:`protocols.mavlink.commands.CommandSender` (ACKs); what goes out is built by pure
functions (:mod:`protocols.mavlink.modes`, :mod:`protocols.mavlink.setpoints`). The only
per-autopilot knowledge here is the mapping of the supervisor's intents to commands and the
stream requests (mavlink-facts §2.3–2.6, §3.3–3.5):

============  =================================  ==========================================
intent        PX4                                ArduPilot (Copter)
============  =================================  ==========================================
streams       SET_MESSAGE_INTERVAL (ATTITUDE,    REQUEST_DATA_STREAM (EXTRA1, POSITION,
              LOCAL_POSITION_NED, ATTITUDE_      EXTENDED_STATUS, RAW_SENSORS) *and*
              TARGET 50 Hz; EXTENDED_SYS_STATE)  SET_MESSAGE_INTERVAL (the same ids)
arm           ARM_DISARM(1), unused params NaN   ARM_DISARM(1), unused params 0
takeoff       NAV_TAKEOFF, param7 = home AMSL +  NAV_TAKEOFF, param7 = ALT above home
              ALT (PX4's param7 is AMSL)         (from GUIDED: the sequence sets it first)
control mode  DO_SET_MODE OFFBOARD (main 6)      DO_SET_MODE GUIDED (4)
hold mode     DO_SET_MODE AUTO.LOITER            DO_SET_MODE LOITER (5) or BRAKE (17)
land          NAV_LAND, params NaN (here)        NAV_LAND, params 0 (→ LAND, 9)
setpoint      SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, position + yaw (mask 2552), echoing
              the newest ATTITUDE ``time_boot_ms`` (what the SITL's lockstep waits for)
============  =================================  ==========================================

Endpoints: ``udpin:HOST:PORT`` (bind; answer whoever sent last — PX4 SITL's offboard link sends
to 14540), ``udpout:HOST:PORT`` (send there from an ephemeral port), ``tcp:HOST:PORT`` (connect,
reconnect every second while down — ArduPilot SITL's 5760). UDP input is decoded one datagram
at a time (the codec is reset at each boundary: reliability.md §0.6).
"""

from __future__ import annotations

import logging
import math
import socket
import time
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mav

from companion.mavlink_signing import LinkSigning
from companion.mavlink_state import USED_MESSAGES, TelemetryCache, enu_setpoint_to_ned
from companion.supervisor import Intent
from protocols import gate
from protocols.errors import LocalProtocolError
from protocols.mavlink import modes, setpoints, urls
from protocols.mavlink.codec import BadReason, Codec, Event, Frame
from protocols.mavlink.commands import CommandOutcome, CommandResult, CommandSender
from protocols.mavlink.tlog import TlogWriter
from protocols.mavlink.urls import MavlinkUrl

log = logging.getLogger("skyleash.companion.mavlink")

CMD_NAV_TAKEOFF, CMD_DO_SET_MODE, CMD_ARM_DISARM, CMD_SET_MESSAGE_INTERVAL = 22, 176, 400, 511
CMD_NAV_LAND = 21
MSG_ATTITUDE, MSG_LOCAL_POSITION_NED, MSG_ATTITUDE_TARGET = 30, 32, 83
MSG_HIGHRES_IMU, MSG_EXTENDED_SYS_STATE, MSG_GLOBAL_POSITION_INT = 105, 245, 33
MSG_ATTITUDE_QUATERNION, MSG_ODOMETRY, MSG_VFR_HUD, MSG_POSITION_TARGET_LOCAL_NED = 31, 331, 74, 85
PX4_UNUSED_STREAMS: tuple[int, ...] = (MSG_ATTITUDE_QUATERNION, MSG_ODOMETRY, MSG_VFR_HUD,
                                       MSG_POSITION_TARGET_LOCAL_NED)
"""What PX4's onboard link streams by default (ATTITUDE_QUATERNION 50 Hz, ODOMETRY 30 Hz,
VFR_HUD and POSITION_TARGET_LOCAL_NED 10 Hz: mavlink-facts §2.6) that the companion never reads
(:data:`companion.mavlink_state.USED_MESSAGES`): asked off (SET_MESSAGE_INTERVAL -1) with the
rates the companion needs, unless ``quiet_unused=False`` (``--keep-unused-streams``, for a
link shared with another reader). 2.0 of the 10.7 frames a 50 Hz tick brings; with the SITL's
ground truth kept off the wire too (serve ``--truth-to record``), the loop over sockets ran
2.8 % faster (8 interleaved pairs, tools/bench/bench_loop.py's circle)."""
# MAV_DATA_STREAM ids (ArduPilot's groups)
STREAM_RAW_SENSORS, STREAM_EXTENDED_STATUS, STREAM_POSITION, STREAM_EXTRA1 = 1, 2, 6, 10
GPI_INTERVAL_US = 1e6
"""GLOBAL_POSITION_INT's interval [µs] (:func:`stream_requests`): it gives home's AMSL
altitude (PX4's NAV_TAKEOFF target) and nothing the control loop reads, so 1 Hz, not the
50 Hz of PX4's onboard link / ArduPilot's POSITION group (one frame fewer in every tick's
control burst)."""
IMU_IDLE_INTERVAL_US = 2e5
"""HIGHRES_IMU's interval [µs] while ATTITUDE_TARGET brings the thrust: the IMU's body-z
specific force is only the thrust's fallback (``companion.runtime``), so 5 Hz keeps it at hand
instead of PX4's 50 Hz -- one frame fewer in every tick's control burst (8 interleaved pairs
of the circle over sockets: mean ratio 1.073, 5 of 8 faster). Once the thrust has been missing
for :data:`IMU_FALLBACK_AFTER_S`, the link asks for it at the control rate, for good."""
IMU_FALLBACK_AFTER_S = 0.25
"""No ATTITUDE_TARGET thrust for this long [s] while the telemetry flows: HIGHRES_IMU at the
control rate (before the runtime stops holding the last thrust, THRUST_MAX_AGE_S = 0.5 s)."""
STREAM_REQUEST_PERIOD_S = 5.0
"""Stream requests are repeated this often until the telemetry flows (a lost request, or an
autopilot that rebooted)."""
HEARTBEAT_PERIOD_S = 1.0
POSITION_YAW_MASK = setpoints.type_mask(position=True, yaw=True)   # 2552, MAVSDK's
POSITION_MASK = setpoints.type_mask(position=True)                 # 3576


COMPANION_URL_KINDS = ("udpin", "udpout", "tcp")


def parse_url(url: str) -> MavlinkUrl:
    """``udpin:HOST:PORT`` | ``udpout:HOST:PORT`` | ``tcp:HOST:PORT`` (``://`` also accepted);
    raises ValueError saying what is wrong."""
    return urls.parse_url(url, COMPANION_URL_KINDS)


def intent_commands(intent: Intent, autopilot: modes.AutopilotName, *, armed: bool,
                    takeoff_alt_m: float | None, home_amsl_m: float | None,
                    hold_mode: str) -> list[tuple[int, tuple[float, ...]]]:
    """(command id, params) for a supervisor intent on ``autopilot`` (table in the module
    docstring). Pure; raises LocalProtocolError when it cannot be built (PX4 takeoff without
    a known home altitude)."""
    nan = math.nan
    unused = nan if autopilot == "px4" else 0.0
    if intent is Intent.ARM:
        return [(CMD_ARM_DISARM, (1.0, 0.0, unused, unused, unused, unused, unused))]
    if intent is Intent.TAKEOFF:
        if takeoff_alt_m is None:
            raise LocalProtocolError("takeoff without an altitude")
        if autopilot == "px4":
            if home_amsl_m is None:
                raise LocalProtocolError("PX4 takeoff needs home's AMSL altitude "
                                         "(GLOBAL_POSITION_INT not received)")
            return [(CMD_NAV_TAKEOFF, (nan, nan, nan, nan, nan, nan, home_amsl_m + takeoff_alt_m))]
        return [(CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, takeoff_alt_m))]
    if intent is Intent.CONTROL_MODE:
        name = "OFFBOARD" if autopilot == "px4" else "GUIDED"
        return [(CMD_DO_SET_MODE, modes.do_set_mode_params(autopilot, name, armed=armed))]
    if intent is Intent.HOLD_MODE:
        return [(CMD_DO_SET_MODE, modes.do_set_mode_params(autopilot, hold_mode, armed=armed))]
    if intent is Intent.LAND:   # here: PX4 NaN = current position and yaw; ArduPilot 0
        return [(CMD_NAV_LAND, (unused, unused, unused, nan, nan, nan, unused))
                if autopilot == "px4" else (CMD_NAV_LAND, (0.0,) * 7)]
    raise LocalProtocolError(f"unknown intent {intent!r}")


def takeoff_steps(autopilot: modes.AutopilotName) -> tuple[Intent, ...]:
    """The takeoff sequence: ArduCopter takes off only from GUIDED (mavlink-facts §3.4), so
    the control mode comes first there; PX4 arms and takes off from its hold mode."""
    if autopilot == "ardupilot":
        return (Intent.CONTROL_MODE, Intent.ARM, Intent.TAKEOFF)
    return (Intent.ARM, Intent.TAKEOFF)


def control_mode_name(autopilot: modes.AutopilotName) -> str:
    return "OFFBOARD" if autopilot == "px4" else "GUIDED"


def default_hold_mode(autopilot: modes.AutopilotName) -> str:
    return "AUTO.LOITER" if autopilot == "px4" else "LOITER"


Commands = list[tuple[int, tuple[float, ...]]]


def _interval(msgid: int, interval_us: float) -> tuple[int, tuple[float, ...]]:
    """SET_MESSAGE_INTERVAL for ``msgid`` every ``interval_us`` [µs] (-1: off)."""
    return (CMD_SET_MESSAGE_INTERVAL, (float(msgid), float(interval_us), 0.0, 0.0, 0.0, 0.0,
                                       0.0))


def stream_requests(autopilot: modes.AutopilotName, rate_hz: float, *,
                    target_system: int = 1, quiet_unused: bool = True,
                    imu_interval_us: float = IMU_IDLE_INTERVAL_US
                    ) -> tuple[list[Any], Commands]:
    """(messages, commands) asking for the telemetry the companion needs at ``rate_hz``;
    ``quiet_unused``: and, from PX4, for none of :data:`PX4_UNUSED_STREAMS`;
    ``imu_interval_us``: HIGHRES_IMU's (:data:`IMU_IDLE_INTERVAL_US` while the thrust
    comes from ATTITUDE_TARGET)."""
    us = 1e6 / rate_hz
    cmds: Commands = [
        _interval(mid, interval)
        for mid, interval in ((MSG_ATTITUDE, us), (MSG_LOCAL_POSITION_NED, us),
                              (MSG_ATTITUDE_TARGET, us), (MSG_EXTENDED_SYS_STATE, 2e5))]
    cmds += [_interval(MSG_GLOBAL_POSITION_INT, GPI_INTERVAL_US),
             _interval(MSG_HIGHRES_IMU, imu_interval_us)]
    if autopilot == "px4" and quiet_unused:
        cmds += [_interval(mid, -1.0) for mid in PX4_UNUSED_STREAMS]
    msgs: list[Any] = []
    if autopilot == "ardupilot":
        hz = max(1, round(rate_hz))
        for sid, r in ((STREAM_EXTRA1, hz), (STREAM_POSITION, hz), (STREAM_EXTENDED_STATUS, 5),
                       (STREAM_RAW_SENSORS, hz)):
            msgs.append(mav.MAVLink_request_data_stream_message(target_system, 1, sid, r, 1))
    return msgs, cmds


class MavlinkLink:
    """The socket adapter (module docstring). Not thread-safe; called from the runtime loop."""

    def __init__(self, url: MavlinkUrl, *, autopilot: str = "auto", sysid: int = 1,
                 compid: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER, target_system: int = 1,
                 rate_hz: float = 50.0, hold_mode: str | None = None,
                 record: BinaryIO | None = None, signing: LinkSigning | None = None,
                 quiet_unused_streams: bool = True) -> None:
        self.url = url
        self.quiet_unused_streams = quiet_unused_streams
        """Ask PX4 to stop :data:`PX4_UNUSED_STREAMS` (:func:`stream_requests`)."""
        self.imu_full = False
        """HIGHRES_IMU asked at the control rate: the thrust went missing
        (:data:`IMU_FALLBACK_AFTER_S`); until then at :data:`IMU_IDLE_INTERVAL_US`."""
        self.signing = signing
        """MAVLink 2 signing (None: off): outgoing frames signed, incoming checked."""
        self.codec = Codec(sysid, compid, decode_only=frozenset(
            getattr(mav, f"MAVLINK_MSG_ID_{name}") for name in USED_MESSAGES))
        self.cache = TelemetryCache(target_system=target_system, autopilot=autopilot)
        self.commands = CommandSender(own_system=sysid, own_component=compid,
                                      target_system=target_system, target_component=1)
        self.target_system = target_system
        self.rate_hz = rate_hz
        self._hold_mode = hold_mode
        self._tlog = TlogWriter(record) if record is not None else None
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._tcp_up = False
        self._tcp_retry_s = 0.0
        self._last_heartbeat_s = -math.inf
        self._last_streams_s = -math.inf
        self._streams_for: modes.AutopilotName | None = None
        """The autopilot whose every interval request of the last round was ACCEPTED."""
        self._streams_round: tuple[modes.AutopilotName, int] | None = None
        self._streams_accepted = 0
        self._intents: dict[int, Intent] = {}
        self._outcomes: list[tuple[Intent, CommandOutcome]] = []
        self.refusals = gate.GateCounters()
        """Outgoing messages the gate's whitelist refused (gate.COMPANION_TX/_COMMANDS)."""
        self.tx = self.rx = self.tx_errors = 0
        self._memory: list[bytes] | None = None
        self.boot_s = time.monotonic()

    # -- plumbing ---------------------------------------------------------------------------

    def open(self) -> MavlinkLink:
        if self.url.kind == "tcp":
            self._tcp_connect(time.monotonic())
            return self
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        if self.url.kind == "udpin":
            s.bind((self.url.host, self.url.port))
        else:
            self._peer = (self.url.host, self.url.port)
        self._sock = s
        return self

    def _tcp_connect(self, now: float) -> None:
        self._tcp_retry_s = now + 1.0
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(False)
        err = s.connect_ex((self.url.host, self.url.port))
        if err not in (0, 115, 36, 10035):   # EINPROGRESS on Linux/macOS/Windows
            s.close()
            return
        self._sock, self._tcp_up = s, True
        self.codec.reset()

    def _tcp_drop(self, why: str) -> None:
        if self._sock is not None:
            self._sock.close()
        if self._tcp_up:
            log.warning("MAVLink %s: connection lost (%s); reconnecting every 1 s", self.url, why)
        self._sock, self._tcp_up = None, False

    def fileno(self) -> int | None:
        return self._sock.fileno() if self._sock is not None else None

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def open_memory(self) -> list[bytes]:
        """Open without a socket (the in-memory transport): every frame sent is appended to
        the returned list, for the caller to take; frames come in by :meth:`receive_bytes`.
        ``sitl.traces`` drives the link so on a manual clock, so that the golden traces pin
        what this process puts on the wire."""
        self._memory = []
        return self._memory

    def receive_bytes(self, data: bytes, now: float) -> int:
        """One datagram received outside :meth:`poll` (the in-memory transport): decoded
        and taken in as :meth:`poll` does; returns the number of messages decoded."""
        n = self._take(self._datagram_events(data), now)
        self.rx += n
        return n

    def _datagram_events(self, data: bytes) -> list[Event]:
        """One whole datagram: the codec is reset at its end (reliability.md §0.6)."""
        return self.codec.receive_datagram(data)

    def _take(self, events: list[Event], now: float) -> int:
        """Hand decoded frames on, record the undecoded good ones; the count decoded."""
        n = 0
        for fr in events:
            if isinstance(fr, Frame):
                n += 1
                self._on_frame(fr, now)
            elif fr.reason is BadReason.NOT_DECODED and self._tlog is not None:
                self._tlog.write_frame(int(time.time() * 1e6), fr.raw)   # recorded, unused
        return n

    # -- receive ----------------------------------------------------------------------------

    def poll(self, now: float, *, until_attitude: bool = False) -> int:
        """Drain the socket without blocking; returns the number of messages decoded.
        ``until_attitude``: stop after the datagram (or TCP read) that brought a new ATTITUDE
        -- in lockstep the SITL ends a tick's control burst with it and streams the rest
        after, so the tick can start before the rest is decoded (the next poll takes it)."""
        if self.url.kind == "tcp" and self._sock is None:
            if now >= self._tcp_retry_s:
                self._tcp_connect(now)
            return 0
        s = self._sock
        if s is None:
            return 0
        n = 0
        att = self.cache.attitude
        for _ in range(512):
            try:
                if self.url.kind == "tcp":
                    data = s.recv(65536)
                    if not data:
                        self._tcp_drop("closed by peer")
                        break
                    frames = self.codec.receive_frames(data)
                else:
                    data, addr = s.recvfrom(65536)
                    if self.url.kind == "udpin":
                        self._peer = addr
                    frames = self._datagram_events(data)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:    # ICMP unreachable on UDP, reset on TCP
                if self.url.kind == "tcp":
                    self._tcp_drop(str(e))
                break
            n += self._take(frames, now)
            if until_attitude and self.cache.attitude is not att:
                break
        self.rx += n
        return n

    def _on_frame(self, fr: Frame, now: float) -> None:
        if self.signing is not None and not self.signing.accept(fr):
            return   # refused (counted and logged there); not recorded, not acted on
        if self._tlog is not None:
            self._tlog.write_frame(int(time.time() * 1e6), fr.raw)
        msg = fr.msg
        self.cache.receive(msg, fr.header.sysid, fr.header.compid, now)
        if fr.header.sysid == self.target_system and self.commands.receive(msg, now):
            while (o := self.commands.next_outcome()) is not None:
                self._collect(o)

    def _collect(self, o: CommandOutcome) -> None:
        intent = self._intents.pop(o.handle, None)
        if intent is not None:
            self._outcomes.append((intent, o))
        elif o.command == CMD_SET_MESSAGE_INTERVAL and not o.result.ok:
            log.debug("SET_MESSAGE_INTERVAL refused: %s", o.result.name)
        elif o.command == CMD_SET_MESSAGE_INTERVAL and self._streams_round is not None:
            self._streams_accepted += 1
            if self._streams_accepted == self._streams_round[1]:
                self._streams_for = self._streams_round[0]

    def outcomes(self) -> list[tuple[Intent, CommandOutcome]]:
        """Finished intent commands since the last call."""
        out, self._outcomes = self._outcomes, []
        return out

    # -- send -------------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        refused = gate.check_outgoing(msg)
        if refused is not None:   # our own bug: never on the wire
            if self.refusals.refuse(refused, time.monotonic()) is not None:
                log.error("event=gate_refused output=mavlink kind=%s total=%d reason=%r",
                          refused.kind.value, self.refusals.total, refused.reason)
            return
        raw = self.codec.encode(msg)
        if self.signing is not None:
            raw = self.signing.sign(raw)
        t_us = int(time.time() * 1e6)
        try:
            self._put_on_wire(raw)
        finally:   # recorded once it is out (the peer waits for it, not for the record)
            if self._tlog is not None:
                self._tlog.write_frame(t_us, raw)

    def _put_on_wire(self, raw: bytes) -> None:
        if self._memory is not None:
            self._memory.append(raw)
            self.tx += 1
            return
        s = self._sock
        if s is None:
            return
        try:
            if self.url.kind == "tcp":
                s.send(raw)   # a full buffer drops this frame; newer values follow
            elif self._peer is not None:
                s.sendto(raw, self._peer)
            else:
                return
            self.tx += 1
        except (BlockingIOError, InterruptedError):
            self.tx_errors += 1
        except OSError as e:
            self.tx_errors += 1
            if self.url.kind == "tcp":
                self._tcp_drop(str(e))

    def send_message(self, msg: Any) -> None:
        """Send one message as it is (what no intent covers: PARAM_SET, SET_MODE)."""
        self._send(msg)

    @property
    def autopilot(self) -> modes.AutopilotName | None:
        return self.cache.autopilot

    def service(self, now: float) -> None:
        """Periodic output: our HEARTBEAT (1 Hz), stream requests until telemetry flows,
        command (re)sends and timeouts."""
        if now - self._last_heartbeat_s >= HEARTBEAT_PERIOD_S:
            self._last_heartbeat_s = now
            self._send(mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                mav.MAV_STATE_ACTIVE, 3))
        ap = self.autopilot
        # ask for our rates as soon as the autopilot is known -- its defaults are not ours
        # (PX4 streams LOCAL_POSITION_NED at 30 Hz and ATTITUDE_TARGET at 10 Hz on an onboard
        # link): again every period until each request was ACCEPTED, and whenever the
        # telemetry stops (a lost request, or an autopilot that rebooted)
        if (ap is not None and self.cache.heartbeat is not None
                and (self._streams_for != ap or self.cache.telemetry_age(now) > 0.5)
                and now - self._last_streams_s >= STREAM_REQUEST_PERIOD_S):
            self._last_streams_s = now
            msgs, cmds = stream_requests(ap, self.rate_hz, target_system=self.target_system,
                                         quiet_unused=self.quiet_unused_streams,
                                         imu_interval_us=self._imu_interval_us)
            for m in msgs:
                self._send(m)
            # every interval request, each its own command (the sender queues same-id
            # commands one after the other); none if a previous round is still outstanding
            if all(self.commands.pending(cid) == 0 for cid, _ in cmds):
                self._streams_round, self._streams_accepted = (ap, len(cmds)), 0
                for cid, params in cmds:
                    self.commands.submit(cid, params, now)
            log.info("MAVLink %s: %s detected; requesting telemetry at %g Hz", self.url, ap,
                     self.rate_hz)
        c = self.cache
        if (not self.imu_full and ap is not None and self._streams_for == ap
                and c.telemetry_age(now) <= 0.5 and c.age(c.thrust, now) > IMU_FALLBACK_AFTER_S
                and self.commands.pending(CMD_SET_MESSAGE_INTERVAL) == 0):
            self.imu_full = True
            log.info("MAVLink %s: no ATTITUDE_TARGET thrust for %.2f s: asking HIGHRES_IMU at "
                     "%g Hz (the thrust's fallback)", self.url, c.age(c.thrust, now),
                     self.rate_hz)
            self.commands.submit(*_interval(MSG_HIGHRES_IMU, self._imu_interval_us), now)
        for m in self.commands.messages_to_send(now):
            self._send(m)
        while (o := self.commands.next_outcome()) is not None:
            self._collect(o)

    @property
    def _imu_interval_us(self) -> float:
        """HIGHRES_IMU's interval [µs] to ask for (see :attr:`imu_full`)."""
        return 1e6 / self.rate_hz if self.imu_full else IMU_IDLE_INTERVAL_US

    def request(self, intent: Intent, now: float, *, takeoff_alt_m: float | None = None) -> None:
        """Issue a supervisor intent; its outcome comes back through :meth:`outcomes`."""
        ap = self.autopilot
        hb = self.cache.heartbeat
        if ap is None:
            raise LocalProtocolError("no autopilot detected yet")
        home = self.cache.home_amsl_m.value if self.cache.home_amsl_m is not None else None
        hold = self._hold_mode or default_hold_mode(ap)
        for cid, params in intent_commands(intent, ap, armed=bool(hb and hb.armed),
                                           takeoff_alt_m=takeoff_alt_m, home_amsl_m=home,
                                           hold_mode=hold):
            self._intents[self.commands.submit(cid, params, now)] = intent
        for m in self.commands.messages_to_send(now):
            self._send(m)

    def fail_intent(self, intent: Intent) -> None:
        """Report an intent that could not even be built as failed (no command sent)."""
        self._outcomes.append((intent, CommandOutcome(-1, 0, CommandResult.FAILED, 0, 0.0, 0.0)))

    def time_boot_ms(self, now: float) -> int:
        """The newest ATTITUDE ``time_boot_ms`` (the lockstep answer), else our own."""
        att = self.cache.attitude
        if att is not None:
            return att.time_boot_ms
        return int((now - self.boot_s) * 1000) & 0xFFFFFFFF

    def send_setpoint(self, sp_enu: Any, now: float,
                      origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """SET_POSITION_TARGET_LOCAL_NED for a core setpoint row ``[x y z vx vy vz yaw]`` ENU:
        position, velocity and yaw, all of the row — the leader's path velocity is the
        autopilot's velocity feed-forward, as in the in-process loop (PX4 and ArduPilot both
        take a position + velocity target; the quad follower's velocity is zero unless the core
        sets ``quad_velocity_feedforward``)."""
        pos, vel, yaw = enu_setpoint_to_ned(sp_enu, origin_enu_m)
        self.send_setpoint_ned(pos, vel, yaw, now)

    def send_setpoint_ned(self, pos: tuple[float, float, float],
                          vel: tuple[float, float, float], yaw: float, now: float) -> None:
        """:meth:`send_setpoint` from the target already in the autopilot's local NED
        (position [m] about its origin, velocity [m/s], yaw [rad])."""
        ap = self.autopilot
        msg = setpoints.position_target_local_ned(
            self.time_boot_ms(now), pos, vel, yaw, target_system=self.target_system,
            target_component=1, autopilot=ap)
        self._send(msg)


__all__ = ["MavlinkLink", "MavlinkUrl", "control_mode_name", "default_hold_mode",
           "intent_commands", "parse_url", "stream_requests", "takeoff_steps"]
