"""Newest-value telemetry of one autopilot, and its conversion to the core's inputs (pure).

:class:`TelemetryCache` takes decoded MAVLink messages and the receive time ``now`` [s] (any
monotonic clock; the caller's) and keeps the newest of each kind with the time it arrived. It
never blocks and holds no socket: the MAVLink adapter (:mod:`companion.mavlink_link`) feeds it.

What it reads — only what a real PX4 or ArduPilot streams (mavlink-facts §2.6, §3.5):

- HEARTBEAT from the autopilot (``detect_autopilot``: autopilot 12 / 3 and a vehicle type;
  from the target system and component 1): autopilot, mode name, armed, system_status;
- ATTITUDE (roll/pitch/yaw of FRD in NED, body rates FRD) — also the lockstep tick clock
  (``time_boot_ms``; the SITL sends it every tick);
- LOCAL_POSITION_NED (position and velocity, NED, origin at the autopilot's local origin);
- ATTITUDE_TARGET ``thrust`` (normalised collective thrust, what the ESO takes), or when the
  autopilot does not stream it, HIGHRES_IMU's specific force as a fallback (see
  :func:`thrust_from_imu`: it biases the force estimate, and is flagged);
- SYS_STATUS, EXTENDED_SYS_STATE (landed state), GLOBAL_POSITION_INT (home's AMSL altitude,
  for PX4's NAV_TAKEOFF, whose param7 is AMSL), STATUSTEXT (kept for the log).

:func:`quad_telemetry` is the NED→ENU / FRD→FLU boundary for the quad: the only place where
MAVLink frames become the core's (:class:`companion.core.telemetry.QuadTelemetry`).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any

import numpy as np

from companion.core.eso import Sample
from companion.core.telemetry import QuadTelemetry
from protocols import attitude, frames
from protocols.mavlink import modes

LANDED_STATE_ON_GROUND = 1
LANDED_STATE_IN_AIR = 2


@dataclasses.dataclass(frozen=True)
class Heartbeat:
    autopilot: modes.AutopilotName
    custom_mode: int
    base_mode: int
    mode: str | None
    """Decoded mode name (``"OFFBOARD"``, ``"AUTO.LOITER"``, ``"GUIDED"``), None if unknown."""
    armed: bool
    system_status: int
    t_s: float


@dataclasses.dataclass(frozen=True)
class Attitude:
    time_boot_ms: int
    rpy_ned_frd_rad: tuple[float, float, float]
    rates_frd_rad_s: tuple[float, float, float]
    t_s: float


@dataclasses.dataclass(frozen=True)
class LocalPosition:
    time_boot_ms: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    t_s: float


@dataclasses.dataclass(frozen=True)
class Scalar:
    value: float
    t_s: float


def _finite(*v: float) -> bool:
    return all(math.isfinite(x) for x in v)


USED_MESSAGES: frozenset[str] = frozenset({
    "HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "ATTITUDE_TARGET", "HIGHRES_IMU",
    "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "SYS_STATUS", "STATUSTEXT", "COMMAND_ACK"})
"""What the companion reads: :meth:`TelemetryCache.receive`'s kinds and the ACKs
:class:`protocols.mavlink.commands.CommandSender` waits for. The link decodes only these (the
rest is CRC-checked, recorded, counted and dropped undecoded)."""


SAMPLE_QUEUE = 256
"""The stamped-sample queue's length: 1.7 s of the three 50 Hz streams (the ESO keeps 0.5 s)."""


CLOCK_SAMPLES_MAX = 512
"""At most this many ATTITUDE arrivals kept for :meth:`TelemetryCache.projected_clock`."""


class TelemetryCache:
    """Newest value of each message of interest (module docstring)."""

    def __init__(self, *, target_system: int = 1, autopilot: str = "auto") -> None:
        if autopilot not in ("auto", "px4", "ardupilot"):
            raise ValueError(f"autopilot must be auto, px4 or ardupilot, got {autopilot!r}")
        self.target_system = target_system
        self.forced: modes.AutopilotName | None = (
            None if autopilot == "auto" else autopilot)  # type: ignore[assignment]
        self.heartbeat: Heartbeat | None = None
        self.attitude: Attitude | None = None
        self.local_position: LocalPosition | None = None
        self.thrust: Scalar | None = None
        """ATTITUDE_TARGET.thrust."""
        self.imu_zacc: Scalar | None = None
        """HIGHRES_IMU.zacc (specific force along body z, FRD) [m/s²]."""
        self.landed_state: Scalar | None = None
        self.home_amsl_m: Scalar | None = None
        self.sys_status: Any = None
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=32)
        self.rejected: dict[str, int] = {}
        """Messages dropped for bad values, by kind."""
        self.mismatch = False
        """A HEARTBEAT said a different autopilot than ``--autopilot`` forced."""
        self._clock: deque[tuple[float, float]] = deque()
        """(arrival time, ``time_boot_ms``/1000 − arrival time) of each ATTITUDE, recent ones
        (:meth:`projected_clock`)."""
        self.samples: deque[tuple[str, int, tuple[float, ...]]] = deque(maxlen=SAMPLE_QUEUE)
        """Every finite ATTITUDE, LOCAL_POSITION_NED and ATTITUDE_TARGET as it arrived,
        overtaken ones included: ``(kind, time_boot_ms, values)`` (MAVLink frames; see
        :func:`eso_samples`), for the consumer to drain (the runtime, into the ESO)."""

    @property
    def autopilot(self) -> modes.AutopilotName | None:
        if self.forced is not None:
            return self.forced
        return self.heartbeat.autopilot if self.heartbeat else None

    def _reject(self, kind: str) -> None:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1

    def receive(self, msg: Any, sysid: int, compid: int, now: float) -> None:
        """Offer one decoded message from ``(sysid, compid)`` received at ``now`` [s]."""
        if sysid != self.target_system:
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            ap = modes.detect_autopilot(msg)
            if ap is None or compid != 1:
                return
            if self.forced is not None and ap != self.forced:
                self.mismatch = True
            name = self.forced or ap
            self.heartbeat = Heartbeat(
                autopilot=ap, custom_mode=int(msg.custom_mode), base_mode=int(msg.base_mode),
                mode=modes.decode_custom_mode(name, int(msg.custom_mode)),
                armed=modes.is_armed(int(msg.base_mode)), system_status=int(msg.system_status),
                t_s=now)
        elif kind == "ATTITUDE":
            v = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if not _finite(*v):
                self._reject(kind)
                return
            self.samples.append(("attitude", int(msg.time_boot_ms), v))
            self._clock.append((now, int(msg.time_boot_ms) / 1000.0 - now))
            while len(self._clock) > CLOCK_SAMPLES_MAX:
                self._clock.popleft()
            if self._overtaken(self.attitude, msg, now):
                self._reject(f"{kind}:reordered")
                return
            self.attitude = Attitude(int(msg.time_boot_ms), (v[0], v[1], v[2]),
                                     (v[3], v[4], v[5]), now)
        elif kind == "LOCAL_POSITION_NED":
            v = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not _finite(*v):
                self._reject(kind)
                return
            self.samples.append(("position", int(msg.time_boot_ms), v))
            if self._overtaken(self.local_position, msg, now):
                self._reject(f"{kind}:reordered")
                return
            self.local_position = LocalPosition(int(msg.time_boot_ms), (v[0], v[1], v[2]),
                                                (v[3], v[4], v[5]), now)
        elif kind == "ATTITUDE_TARGET":
            if not (_finite(msg.thrust) and 0.0 <= msg.thrust <= 1.0):
                self._reject(kind)
                return
            self.thrust = Scalar(float(msg.thrust), now)
            self.samples.append(("thrust", int(msg.time_boot_ms), (float(msg.thrust),)))
        elif kind == "HIGHRES_IMU":
            if not _finite(msg.zacc):
                self._reject(kind)
                return
            self.imu_zacc = Scalar(float(msg.zacc), now)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = Scalar(float(msg.landed_state), now)
        elif kind == "GLOBAL_POSITION_INT":
            self.home_amsl_m = Scalar((msg.alt - msg.relative_alt) / 1000.0, now)
        elif kind == "SYS_STATUS":
            self.sys_status = msg
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(
                "utf-8", "replace")
            self.statustexts.append((now, int(msg.severity), text.rstrip("\x00")))

    REORDER_WINDOW_S = 0.5
    """A message stamped before the cached one is dropped while that one is younger than
    this [s] (the quad-telemetry watchdog's limit); after it, any stamp is taken (a reboot)."""

    def _overtaken(self, cached: Attitude | LocalPosition | None, msg: Any, now: float) -> bool:
        """``msg`` was overtaken by the cached, newer sample: a jittery link reorders
        datagrams, and keeping the newer one keeps the vehicle clock (the newest ATTITUDE's
        ``time_boot_ms``: the core's, the mission's) monotonic."""
        return (cached is not None and int(msg.time_boot_ms) < cached.time_boot_ms
                and now - cached.t_s <= self.REORDER_WINDOW_S)

    def projected_clock(self, now: float, window_s: float) -> float | None:
        """The autopilot's clock at ``now`` [s], projected from the ATTITUDE stamps that
        arrived in the last ``window_s``: ``now`` plus the largest (stamp − arrival time) among
        them — the sample that came fastest bounds the link's delay. The newest stamp alone
        lags by each sample's own delay (1–200 ms on the chaos link, and still more while
        samples are lost or overtaken: mean 81 ms, σ 41 ms measured) and stalls and jumps with
        it. None without a recent ATTITUDE."""
        while self._clock and self._clock[0][0] < now - window_s:
            self._clock.popleft()
        if not self._clock:
            return None
        return now + max(off for _, off in self._clock)

    # -- ages and readiness ----------------------------------------------------------------

    @staticmethod
    def age(item: Any, now: float) -> float:
        """Seconds since ``item`` arrived; inf if never."""
        return math.inf if item is None else now - float(item.t_s)

    def telemetry_age(self, now: float) -> float:
        """Age of the older of ATTITUDE and LOCAL_POSITION_NED (both are needed each tick)."""
        return max(self.age(self.attitude, now), self.age(self.local_position, now))

    def thrust_age(self, now: float) -> float:
        return min(self.age(self.thrust, now), self.age(self.imu_zacc, now))


def thrust_from_imu(zacc_frd_m_s2: float, hover_thrust_norm: float, gravity_m_s2: float) -> float:
    """Normalised collective thrust from HIGHRES_IMU's body-z specific force (FRD, about −g in
    hover): ``hover_thrust_norm · (−zacc) / g``, clipped to [0, 1].

    A fallback only: the accelerometer also feels the tether (and drag), so the ESO then sees
    the tether's body-z component as thrust and estimates only the rest of the force. Prefer
    ATTITUDE_TARGET.thrust (what the core's model expects).
    """
    return min(1.0, max(0.0, hover_thrust_norm * (-zacc_frd_m_s2) / gravity_m_s2))


def quad_telemetry(att: Attitude, pos: LocalPosition, thrust_norm: float,
                   origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> QuadTelemetry:
    """The core's :class:`QuadTelemetry` (batch 1) from MAVLink values.

    ATTITUDE → Φ, Θ, Ψ of FLU in ENU (:func:`protocols.attitude.euler_ned_frd_to_enu_flu`);
    body rates FRD → FLU; LOCAL_POSITION_NED NED → ENU, plus ``origin_enu_m``: where the
    autopilot's local origin (its home) is in the shared ENU frame of the scenario and the
    rover's odometry [m].
    """
    rows = np.array([*_attitude_enu_flu(att.rpy_ned_frd_rad, att.rates_frd_rad_s),
                     *_position_enu(pos.pos_ned_m, pos.vel_ned_m_s, origin_enu_m)],
                    dtype=float)   # one array, four (1, 3) views
    return QuadTelemetry(att_rad=rows[0:1], rates_rad_s=rows[1:2], pos_m=rows[2:3],
                         vel_m_s=rows[3:4], thrust_norm=np.array([float(thrust_norm)]))


def _attitude_enu_flu(rpy_ned_frd: tuple[float, ...], rates_frd: tuple[float, ...]
                      ) -> tuple[frames.Vec3, frames.Vec3]:
    """ATTITUDE's angles and body rates as (Φ Θ Ψ of FLU in ENU, rates FLU)."""
    return (attitude.euler_ned_frd_to_enu_flu(rpy_ned_frd[0], rpy_ned_frd[1], rpy_ned_frd[2]),
            frames.frd_to_flu_xyz((rates_frd[0], rates_frd[1], rates_frd[2])))


def _position_enu(pos_ned: tuple[float, ...], vel_ned: tuple[float, ...],
                  origin_enu_m: tuple[float, float, float]) -> tuple[frames.Vec3, frames.Vec3]:
    """LOCAL_POSITION_NED as (position ENU + ``origin_enu_m``, velocity ENU)."""
    e, n, u = frames.ned_to_enu_xyz((pos_ned[0], pos_ned[1], pos_ned[2]))
    ox, oy, oz = origin_enu_m
    return (e + ox, n + oy, u + oz), frames.ned_to_enu_xyz((vel_ned[0], vel_ned[1], vel_ned[2]))


def eso_samples(entries: Any, origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
                ) -> tuple[Sample, ...]:
    """:attr:`TelemetryCache.samples` entries as the core's stamped ESO samples, with the
    frame conversions of :func:`quad_telemetry` (attitude → ENU/FLU, position → ENU +
    ``origin_enu_m``)."""
    out = []
    for kind, stamp, v in entries:
        if kind == "attitude":
            angles, rates = _attitude_enu_flu(v[0:3], v[3:6])
            vals = np.array([*angles, *rates])
        elif kind == "position":
            p, vel = _position_enu(v[0:3], v[3:6], origin_enu_m)
            vals = np.array([*p, *vel])
        else:
            vals = np.array([v[0]])
        out.append(Sample(stamp, kind, vals))
    return tuple(out)


def enu_setpoint_to_ned(sp_enu: Any, origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
                        ) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
    """A core setpoint row ``(7,)`` [x y z vx vy vz yaw] ENU → (position NED relative to the
    autopilot's local origin, velocity NED, yaw NED) for SET_POSITION_TARGET_LOCAL_NED."""
    x, y, z, vx, vy, vz, yaw_enu = np.asarray(sp_enu, dtype=float).reshape(7).tolist()
    ox, oy, oz = origin_enu_m
    return (frames.enu_to_ned_xyz((x - ox, y - oy, z - oz)), frames.enu_to_ned_xyz((vx, vy, vz)),
            float(frames.yaw_enu_to_ned(yaw_enu)))


__all__ = ["Attitude", "Heartbeat", "LocalPosition", "TelemetryCache", "enu_setpoint_to_ned",
           "eso_samples",
           "quad_telemetry", "thrust_from_imu"]
