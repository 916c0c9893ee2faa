"""The emulated autopilot's MAVLink face: PX4 and ArduCopter personalities (sans-I/O).

:class:`MavlinkAutopilot` takes decoded messages (pymavlink objects) and the simulated time,
and returns the messages to send; :meth:`MavlinkAutopilot.tick` runs the flight-mode rules
(:mod:`sitl.flight_modes`) once per control tick and returns the world's setpoint plus the
telemetry streams due. No sockets, no clock; the adapter (:mod:`sitl.mavlink_serve`) encodes,
sends, records and decides when time advances. Facts and sources:
``/work/shared/reference/mavlink-facts.md`` (section numbers below refer to it).

What each personality answers (see ``docs/sitl-mavlink.md`` for the user's view):

- HEARTBEAT 1 Hz from sysid/compid 1/1, type QUADROTOR, autopilot 12 / 3, base_mode from
  :func:`protocols.mavlink.modes.heartbeat_base_mode`, custom_mode per autopilot (§2.1, §3.1),
  system_status STANDBY / ACTIVE / CRITICAL (§2.2, §3.2).
- COMMAND_LONG / COMMAND_INT: always a COMMAND_ACK from compid 1 (UNSUPPORTED for unknown
  commands), refusal codes per personality (PX4 TEMPORARILY_REJECTED, ArduPilot FAILED) and a
  STATUSTEXT with the reason (§2.5, §3.4). Unused params may be NaN (PX4) or 0 (ArduPilot).
- Streams: PX4 starts with the onboard-link set (§2.6, rates capped at the tick rate); ArduPilot
  streams nothing but HEARTBEAT until REQUEST_DATA_STREAM / SET_MESSAGE_INTERVAL asks (§3.5).
- SET_POSITION_TARGET_LOCAL_NED per personality (§2.3, §3.3) with non-finite and
  out-of-envelope values refused (counted, STATUSTEXT, never flown).
- PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE (PX4 integers byte-wise, ArduPilot
  C-cast), PING and TIMESYNC replies, SITL-only ground truth as DEBUG_VECT / NAMED_VALUE_FLOAT.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.core import model as m
from companion.core.model import F64
from companion.core.telemetry import QuadTelemetry
from protocols import frames, gate
from protocols.errors import RemoteProtocolError
from protocols.mavlink import modes, setpoints
from sitl.flight_modes import (
    ExternalTarget,
    FlightModes,
    Personality,
    Phase,
    Result,
    TickResult,
    VehicleView,
)

log = logging.getLogger("sitl.mavlink")

# --- parameters -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    default: float
    is_int: bool
    lo: float
    hi: float
    doc: str
    read_only: bool = False


_PX4_PARAMS = {
    "COM_OF_LOSS_T": ParamSpec(1.0, False, 0.0, 60.0, "offboard loss timeout [s]"),
    "COM_OBL_RC_ACT": ParamSpec(0, True, 0, 7, "offboard loss action: 0 Position, 1 Altitude, "
                                "2 Stabilized (0-2 need RC: fall through to NAV_RCL_ACT), "
                                "3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm"),
    "NAV_RCL_ACT": ParamSpec(2, True, 0, 6, "RC-loss action: 1 Hold, 2 Return, 3 Land, "
                             "5 Terminate, 6 Disarm (0: hold)"),
    "MIS_TAKEOFF_ALT": ParamSpec(2.5, False, 0.5, 50.0, "takeoff altitude above home [m]"),
    "MPC_TKO_SPEED": ParamSpec(1.5, False, 0.3, 5.0, "takeoff climb speed [m/s]"),
    "MPC_LAND_SPEED": ParamSpec(0.7, False, 0.2, 3.0, "landing descent speed [m/s]"),
    "COM_DISARM_LAND": ParamSpec(2.0, False, -1.0, 20.0, "auto-disarm after landing [s] "
                                 "(<0 off)"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, False, -1.0, 60.0, "auto-disarm when no takeoff "
                                  "after arming [s] (<=0 off)"),
    "RTL_RETURN_ALT": ParamSpec(60.0, False, 0.0, 150.0, "return altitude above home [m]"),
    "MAV_SYS_ID": ParamSpec(1, True, 1, 255, "system id", read_only=True),
}
_ARDUPILOT_PARAMS = {
    "GUID_TIMEOUT": ParamSpec(3.0, False, 0.1, 5.0, "GUIDED velocity/accel target timeout "
                              "[s]; position targets never time out"),
    "DISARM_DELAY": ParamSpec(10, True, 0, 127, "auto-disarm on the ground [s] (0 off)"),
    "LAND_SPEED": ParamSpec(50, True, 30, 200, "final landing speed [cm/s]"),
    "WPNAV_SPEED_UP": ParamSpec(250.0, False, 10.0, 1000.0, "climb speed [cm/s]"),
    "RTL_ALT": ParamSpec(1500, True, 200, 300000, "return altitude [cm]"),
    "SYSID_THISMAV": ParamSpec(1, True, 1, 255, "system id", read_only=True),
}
_SIM_PARAMS = {
    "SIM_ENV_R_M": ParamSpec(100.0, False, 1.0, 10000.0, "SITL envelope: max horizontal "
                             "distance of a setpoint from home [m]"),
    "SIM_ENV_ALT_M": ParamSpec(50.0, False, 1.0, 1000.0, "SITL envelope: max setpoint "
                               "altitude above home [m]"),
    "SIM_ENV_VEL": ParamSpec(15.0, False, 0.5, 100.0, "SITL envelope: max horizontal "
                             "setpoint speed [m/s] (vertical: --param gate.max_up_speed_m_s"
                             " / gate.max_down_speed_m_s)"),
    "SIM_YAW_CTRL": ParamSpec(1, True, 0, 1, "1 (default): track yaw / yaw-rate setpoints "
                              "(the LQR works in the heading frame); 0: hold the start "
                              "heading"),
    "SIM_ENV_ACC": ParamSpec(30.0, False, 1.0, 200.0, "SITL envelope: max setpoint "
                             "|acceleration| [m/s²]"),
}
_SIM_READ_ONLY = ("SIM_TETHER_K", "SIM_TETHER_L0", "SIM_QUAD_MASS", "SIM_WIND_X",
                  "SIM_WIND_Y", "SIM_GUST_STD")

PARAMS: Mapping[Personality, Mapping[str, ParamSpec]] = {
    "px4": {**_PX4_PARAMS, **_SIM_PARAMS},
    "ardupilot": {**_ARDUPILOT_PARAMS, **_SIM_PARAMS},
}
"""The parameters each personality honours; plant/tether parameters are appended read-only
(``--param`` sets them at start)."""


def sim_param_values(world_params: Any) -> dict[str, float]:
    """The read-only SIM_* plant parameters from a WorldParams."""
    def f(v: Any) -> float:
        return float(np.asarray(v, float).reshape(-1)[0])
    return {"SIM_TETHER_K": f(world_params.tether.stiffness_n_m),
            "SIM_TETHER_L0": f(world_params.tether.rest_length_m),
            "SIM_QUAD_MASS": f(world_params.quad.mass_kg),
            "SIM_WIND_X": f(world_params.wind.steady_x_m_s),
            "SIM_WIND_Y": f(world_params.wind.steady_y_m_s),
            "SIM_GUST_STD": f(world_params.wind.gust_std_m_s)}


# --- streams ----------------------------------------------------------------------------

PX4_DEFAULT_STREAMS_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0, "ODOMETRY": 30.0, "HIGHRES_IMU": 50.0,
    "ATTITUDE_TARGET": 10.0, "GLOBAL_POSITION_INT": 50.0, "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0, "HOME_POSITION": 0.5, "SYSTEM_TIME": 1.0,
    "POSITION_TARGET_LOCAL_NED": 10.0, "GPS_RAW_INT": 5.0, "VFR_HUD": 10.0,
    "BATTERY_STATUS": 0.5,
}
"""PX4's ONBOARD link set (§2.6); rates above the tick rate are sent every tick."""

ARDUPILOT_DEFAULT_STREAMS_HZ: Mapping[str, float] = {"HEARTBEAT": 1.0}

#: REQUEST_DATA_STREAM groups (MAV_DATA_STREAM ids, §3.5).
DATA_STREAM_GROUPS: Mapping[int, tuple[str, ...]] = {
    1: ("HIGHRES_IMU",),
    2: ("SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE", "POSITION_TARGET_LOCAL_NED",
        "BATTERY_STATUS"),
    3: (),
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    10: ("ATTITUDE",),
    11: ("VFR_HUD",),
    12: ("SYSTEM_TIME",),
}

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_CMD
CMD_NAV_LOITER_UNLIM, CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 17, 20, 21, 22
CMD_DO_SET_MODE, CMD_ARM_DISARM = 176, 400
CMD_GET_HOME_POSITION, CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 410, 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_MAGIC = 21196.0
ARDUPILOT_FORCE_ARM = 2989.0

EARTH_RADIUS_M = 6_378_137.0
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
ARDUPILOT_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255
SENSORS = 1 | 2 | 4 | 8 | 32          # gyro, accel, mag, baro, GPS
PREARM_CHECK = 0x10000000
# T maps ENU to NED (swap x/y, negate z); D maps FRD to FLU (negate y and z).
_T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_D_FLU_FRD = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class Home:
    """Where the local origin is on the globe (PX4 SITL's default: Zurich)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0


def _rot_to_quat(r: F64) -> F64:
    """Rotation matrix -> (w, x, y, z), Shepperd's method."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    qa = np.array(q)
    return qa if qa[0] >= 0 else -qa


def _rot_to_quat_rows(r: Sequence[Sequence[float]]) -> F64:
    """:func:`_rot_to_quat` of a matrix given as rows of floats, the same bits (np.trace of a
    3×3 sums the diagonal in turn)."""
    tr = (r[0][0] + r[1][1]) + r[2][2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        q = [(r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s]
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2])
        q = [(r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1])
        q = [(r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s]
    return np.array(q if q[0] >= 0 else [-v for v in q])


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """One tick's estimator output, converted to the MAVLink frames (NED / FRD)."""

    t_s: float
    pos_ned_m: F64
    vel_ned_m_s: F64
    rpy_ned_rad: F64
    """roll, pitch, yaw (ZYX Euler of FRD in NED)."""
    q_ned_frd: F64
    rates_frd_rad_s: F64
    accel_frd_m_s2: F64
    """Specific force (what an accelerometer reads) [m/s²], FRD."""
    thrust_norm: float
    r_ned_frd: F64

    @classmethod
    def from_telemetry(cls, t_s: float, tel: QuadTelemetry, home_enu_m: F64,
                       prev_vel_ned: F64 | None, dt: float, g: float) -> Snapshot:
        """The snapshot of ``tel`` (batch 1). Computed on floats in the order of
        :meth:`from_telemetry_reference` (the readable numpy form), the same bits
        (tests/test_sense_fast.py): the frame changes T·R·D only permute and negate entries,
        which is exact for a nonzero finite entry however BLAS sums; a zero entry (its sign
        after the sum is BLAS's) or a non-finite one takes the reference."""
        phi, theta, psi = tel.att_rad[0].tolist()
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        # m.rotation_zyx, then T_NED_ENU (swap rows 0 and 1, negate row 2) and D_FLU_FRD
        # (negate columns 1 and 2)
        r10, r11, r12 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
        r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
        r20, r21, r22 = -st, sf * ct, cf * ct
        rows = ((r10, -r11, -r12), (r00, -r01, -r02), (-r20, r21, r22))
        if not all(v != 0.0 and math.isfinite(v) for row in rows for v in row):
            return cls.from_telemetry_reference(t_s, tel, home_enu_m, prev_vel_ned, dt, g)
        r_ned_frd = np.array(rows)
        roll = math.atan2(rows[2][1], rows[2][2])
        pitch = -math.asin(max(-1.0, min(1.0, rows[2][0])))
        yaw = math.atan2(rows[1][0], rows[0][0])
        hx, hy, hz = home_enu_m.tolist()
        px, py, pz = tel.pos_m[0].tolist()
        pos = frames.enu_to_ned_xyz((px - hx, py - hy, pz - hz))
        vx, vy, vz = tel.vel_m_s[0].tolist()
        vel = frames.enu_to_ned_xyz((vx, vy, vz))
        if prev_vel_ned is None or dt <= 0:
            acc = [0.0, 0.0, 0.0]
        else:
            acc = [(v - p) / dt for v, p in zip(vel, prev_vel_ned.tolist(), strict=True)]
        # BLAS's matrix-vector product (its order and FMA are BLAS's): by numpy itself
        f_frd = r_ned_frd.T @ np.array([acc[0] - 0.0, acc[1] - 0.0, acc[2] - g])
        rx, ry, rz = tel.rates_rad_s[0].tolist()
        return cls(t_s=t_s, pos_ned_m=np.array(pos), vel_ned_m_s=np.array(vel),
                   rpy_ned_rad=np.array([roll, pitch, yaw]), q_ned_frd=_rot_to_quat_rows(rows),
                   rates_frd_rad_s=np.array([rx, -ry, -rz]), accel_frd_m_s2=f_frd,
                   thrust_norm=float(tel.thrust_norm[0]), r_ned_frd=r_ned_frd)

    @classmethod
    def from_telemetry_reference(cls, t_s: float, tel: QuadTelemetry, home_enu_m: F64,
                                 prev_vel_ned: F64 | None, dt: float, g: float) -> Snapshot:
        """:meth:`from_telemetry` in numpy (the reference it is tested against)."""
        phi, theta, psi = (float(v) for v in tel.att_rad[0])
        r_enu_flu = m.rotation_zyx(np.array(phi), np.array(theta), np.array(psi))
        r_ned_frd = _T_NED_ENU @ r_enu_flu @ _D_FLU_FRD
        roll = math.atan2(r_ned_frd[2, 1], r_ned_frd[2, 2])
        pitch = -math.asin(max(-1.0, min(1.0, r_ned_frd[2, 0])))
        yaw = math.atan2(r_ned_frd[1, 0], r_ned_frd[0, 0])
        pos = frames.enu_to_ned(tel.pos_m[0] - home_enu_m)
        vel = frames.enu_to_ned(tel.vel_m_s[0])
        acc = np.zeros(3) if prev_vel_ned is None or dt <= 0 else (vel - prev_vel_ned) / dt
        f_frd = r_ned_frd.T @ (acc - np.array([0.0, 0.0, g]))
        return cls(t_s=t_s, pos_ned_m=pos, vel_ned_m_s=vel,
                   rpy_ned_rad=np.array([roll, pitch, yaw]), q_ned_frd=_rot_to_quat(r_ned_frd),
                   rates_frd_rad_s=frames.flu_to_frd(tel.rates_rad_s[0]),
                   accel_frd_m_s2=f_frd, thrust_norm=float(tel.thrust_norm[0]),
                   r_ned_frd=r_ned_frd)


@dataclasses.dataclass(frozen=True)
class TruthSample:
    """SITL-only ground truth for the DEBUG_VECT / NAMED_VALUE_FLOAT messages (ENU in)."""

    tether_force_on_quad_n: F64
    tether_length_m: float
    rover_pose: F64
    """x, y [m] ENU, heading [rad] ENU."""


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


CONTROL_STREAMS = frozenset({
    "STATUSTEXT", "HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT",
    "HIGHRES_IMU", "ATTITUDE_TARGET", "LOCAL_POSITION_NED", "ATTITUDE"})
"""The part of a tick's burst a companion controller reads every tick (attitude, position,
thrust, IMU, flight state, home altitude, notices), sent first, ATTITUDE last."""

SNAPSHOT_STREAMS = CONTROL_STREAMS - {"STATUSTEXT", "HEARTBEAT", "SYS_STATUS",
                                      "EXTENDED_SYS_STATE"}
"""The control streams the estimator's snapshot alone decides (not the flight-mode rules):
:meth:`MavlinkAutopilot.prepare_control` builds them ahead."""


class MavlinkAutopilot:
    """One emulated autopilot (see the module docstring)."""

    truth_on_wire = True
    """Send the SITL-only ground truth (``TRUTH``: DEBUG_VECT / NAMED_VALUE_FLOAT) with the
    streams. False (serve ``--truth-to record``): build it at its rate all the same, for
    :meth:`take_truth_off_wire` -- the serve loop writes it to its recording only."""

    def take_truth_off_wire(self) -> list[tuple[Any, bytes]]:
        """The ground-truth messages due since the last call and not sent (see
        :attr:`truth_on_wire`), each as its pymavlink class and packed payload
        (``Codec.encode_payload`` frames them): the recording needs only the bytes, and
        building the four pymavlink objects a tick cost the serve loop ~4x as much."""
        out, self._truth_off_wire = self._truth_off_wire, []
        return out

    _truth_off_wire: list[tuple[Any, bytes]]

    telemetry_faults: Any = None
    """A :class:`sitl.faults.TelemetryFaults` (serve's ``--fault sensor@…``): applied to each
    tick's messages; None sends them as they are."""

    def __init__(self, personality: Personality, *, sysid: int = 1, compid: int = 1,
                 home: Home | None = None, param_overrides: Mapping[str, float] | None = None,
                 sim_values: Mapping[str, float] | None = None, unix_epoch_s: float = 0.0,
                 truth_rate_hz: float = 10.0, tick_dt_s: float = 0.02,
                 gravity_m_s2: float = 9.81,
                 home_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 envelope: gate.Envelope | None = None) -> None:
        if personality not in PARAMS:
            raise ValueError(f"unknown personality {personality!r}")
        self.personality: Personality = personality
        self.sysid, self.compid = sysid, compid
        self.home = home or Home()
        self.home_enu_m = np.asarray(home_enu_m, dtype=float)
        """Where the local frame's origin (the EKF origin: where the quad powered up) is in the
        world, ENU [m]. Everything on the wire is relative to it, as on a real autopilot."""
        self.unix_epoch_s = unix_epoch_s
        self.tick_dt_s = tick_dt_s
        self.g = gravity_m_s2
        self.specs: dict[str, ParamSpec] = dict(PARAMS[personality])
        for name in _SIM_READ_ONLY:
            v = (sim_values or {}).get(name, 0.0)
            self.specs[name] = ParamSpec(v, False, -1e9, 1e9, "plant parameter (set with "
                                         "--param at start)", read_only=True)
        self.params: dict[str, float] = {k: float(s.default) for k, s in self.specs.items()}
        for k, v in (param_overrides or {}).items():
            if k not in self.specs:
                raise ValueError(f"{personality} has no parameter {k!r}")
            self.params[k] = float(v)
        self.modes = FlightModes(personality, self.params)
        self._mav: Any = mavlink.MAVLink(None, sysid, compid)
        defaults = (PX4_DEFAULT_STREAMS_HZ if personality == "px4"
                    else ARDUPILOT_DEFAULT_STREAMS_HZ)
        self._default_hz = dict(defaults)
        self.streams_hz: dict[str, float] = dict(defaults)
        if truth_rate_hz > 0:
            self.streams_hz["TRUTH"] = truth_rate_hz
        self._next_due: dict[str, float] = {}
        self.envelope = envelope if envelope is not None else gate.Envelope()
        """The semantic gate's envelope for incoming setpoints; its fence radius, ceiling,
        horizontal speed and acceleration are the SIM_ENV_* parameters (settable)."""
        self.gate = gate.GateCounters()
        """Refusals by the semantic gate, per kind (non-whitelisted types, setpoints)."""
        self._env_cache: tuple[tuple[float, ...], gate.Envelope] | None = None
        self.stats: Counter[str] = Counter()
        """Counters: ``rx:<TYPE>``, ``ack:<command>:<result>``, ``refused:<why>``, ..."""
        self._snap: Snapshot | None = None
        self._view: VehicleView | None = None
        self._truth: TruthSample | None = None
        self._last_text: dict[str, float] = {}
        self._ping_seq = 0
        self._rest_carry: list[Any] = []
        """What :meth:`tick_control` built that is not control, for :meth:`tick_rest`."""
        self._truth_off_wire = []
        self._builders: dict[str, Callable[[Snapshot], list[Any]]] = {
            "HEARTBEAT": lambda s: [self.heartbeat()],
            "ATTITUDE": self._attitude, "ATTITUDE_QUATERNION": self._attitude_quaternion,
            "LOCAL_POSITION_NED": self._local_position, "ODOMETRY": self._odometry,
            "HIGHRES_IMU": self._highres_imu, "ATTITUDE_TARGET": self._attitude_target,
            "GLOBAL_POSITION_INT": self._global_position, "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "HOME_POSITION": lambda s: [self.home_position()],
            "SYSTEM_TIME": self._system_time, "POSITION_TARGET_LOCAL_NED": self._pos_target,
            "GPS_RAW_INT": self._gps_raw, "VFR_HUD": self._vfr_hud,
            "BATTERY_STATUS": self._battery, "TRUTH": self._truth_msgs,
        }
        self._msg_ids = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
                         for name in self._builders if name != "TRUTH"}
        self._msg_ids["AUTOPILOT_VERSION"] = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION

    # -- the tick -----------------------------------------------------------------------

    @property
    def time_boot_ms(self) -> int:
        return round((self._snap.t_s if self._snap else 0.0) * 1000.0)

    def observe(self, now: float, tel: QuadTelemetry, truth: TruthSample | None = None) -> None:
        """Give the estimator's view at ``now`` (call once per tick before :meth:`tick`)."""
        self._drop_prepared()
        prev = self._snap
        dt = now - prev.t_s if prev is not None else 0.0
        self._snap = Snapshot.from_telemetry(now, tel, self.home_enu_m,
                                             prev.vel_ned_m_s if prev else None, dt, self.g)
        self._view = VehicleView(pos_m=tel.pos_m[0].copy(), vel_m_s=tel.vel_m_s[0].copy(),
                                 yaw_rad=float(tel.att_rad[0, 2]))
        self._truth = truth

    def prepare_control(self, now: float) -> list[Any]:
        """Build, ahead of the tick at ``now``, the control streams due then that the snapshot
        alone decides (:data:`SNAPSHOT_STREAMS`; call after :meth:`observe`): the tick's
        :meth:`tick_control` then sends these very messages -- the same values, in the same
        order -- unless something other than a position target is received meanwhile (a
        command, a rate change: then it builds them afresh). The serve loop calls this while
        the client computes, so that the tick's burst is ready when the answer comes."""
        self._drop_prepared()
        saved = dict(self._next_due)
        built: dict[str, list[Any]] = {}
        for name in self.streams_hz:
            if name in SNAPSHOT_STREAMS:
                built[name] = self._due_one(now, name)
        self._prepared = (now, built, saved)
        return [m for msgs in built.values() for m in msgs]

    _prepared: tuple[float, dict[str, list[Any]], dict[str, float]] | None = None

    def _take_prepared(self, now: float) -> dict[str, list[Any]] | None:
        """:meth:`prepare_control`'s messages by stream if they were built for ``now`` (then
        they are the tick's), else None (and any built for another time are dropped)."""
        if self._prepared is not None and self._prepared[0] != now:
            self._drop_prepared()
        prepared, self._prepared = self._prepared, None
        return None if prepared is None else prepared[1]

    def _drop_prepared(self) -> None:
        """Forget :meth:`prepare_control`'s messages; their streams become due again."""
        if self._prepared is not None:
            self._next_due = self._prepared[2]
            self._prepared = None

    def _vs(self) -> VehicleView:
        if self._view is None:
            raise RuntimeError("observe() first")
        return self._view

    def tick(self, now: float) -> tuple[TickResult, list[Any]]:
        """Run the flight-mode rules for the tick ending at ``now``; return the world's
        setpoint / motor state and the stream messages due (:meth:`tick_split`'s two parts,
        in the order the serve loop sends them)."""
        res, control, rest = self.tick_split(now)
        return res, control + rest

    def tick_split(self, now: float) -> tuple[TickResult, list[Any], list[Any]]:
        """:meth:`tick` with the burst in two: what a controller reads every tick
        (:data:`CONTROL_STREAMS`, ATTITUDE last — the lockstep trigger), then the rest (GPS,
        quaternion, odometry, HUD, battery, truth), which the serve loop sends after the
        rover's odometry so that it overlaps the client's compute. The same as
        :meth:`tick_control` then :meth:`tick_rest`, which the serve loop calls apart so that
        the rest is built after the control part is on the wire."""
        res, control = self.tick_control(now)
        return res, control, self.tick_rest(now)

    def tick_control(self, now: float) -> tuple[TickResult, list[Any]]:
        """The flight-mode rules for the tick and its control part (see :meth:`tick_split`);
        call :meth:`tick_rest` with the same ``now`` next."""
        res = self.modes.tick(now, self.tick_dt_s, self._vs())
        out: list[Any] = [self.statustext(sev, text) for sev, text in res.notices]
        for _sev, text in res.notices:
            log.info("t=%.2f %s", now, text)
        out += self._due(now, control=True, prepared=self._take_prepared(now))
        # the lockstep contract: the control part ends with the tick's ATTITUDE, so a client
        # that answers on a new ATTITUDE time_boot_ms has every control message of the tick
        # already (UDP on loopback and TCP keep the order)
        control = [m for m in out if m.get_type() in CONTROL_STREAMS and
                   m.get_type() != "ATTITUDE"] + [m for m in out if m.get_type() == "ATTITUDE"]
        self._rest_carry = [m for m in out if m.get_type() not in CONTROL_STREAMS]
        return res, control

    def tick_rest(self, now: float) -> list[Any]:
        """The tick's other streams due (after :meth:`tick_control`)."""
        rest, self._rest_carry = self._rest_carry, []
        return rest + [m for m in self._due(now, control=False)
                       if m.get_type() not in CONTROL_STREAMS]

    def _due(self, now: float, *, control: bool,
             prepared: dict[str, list[Any]] | None = None) -> list[Any]:
        """The messages of the streams due at ``now`` whose name is (``control``) or is not
        in :data:`CONTROL_STREAMS`, sensor faults applied; a stream in ``prepared``
        (:meth:`prepare_control`'s, for this ``now``) gives the messages built then."""
        out: list[Any] = []
        for name in self.streams_hz:
            if (name in CONTROL_STREAMS) is not control:
                continue
            if prepared is not None and name in prepared:
                out.extend(prepared[name])
            elif name == "TRUTH" and not self.truth_on_wire:
                if self._due_now(now, name):
                    self._truth_off_wire.extend(self._truth_payloads())
            else:
                out.extend(self._due_one(now, name))
        return out

    def _due_one(self, now: float, name: str) -> list[Any]:
        """Stream ``name``'s messages if it is due at ``now`` (then its next time is set),
        sensor faults applied; else none."""
        assert self._snap is not None
        if not self._due_now(now, name):
            return []
        msgs = self._builders[name](self._snap)
        if self.telemetry_faults is not None:   # sensor faults on the wire (sitl/faults.py)
            msgs = self.telemetry_faults.apply(now, msgs)
        return msgs

    def _due_now(self, now: float, name: str) -> bool:
        """Whether stream ``name`` is due at ``now``; if it is, its next time is set."""
        hz = self.streams_hz[name]
        if hz <= 0:
            return False
        due = self._next_due.get(name, now)
        if now + 1e-9 < due:
            return False
        period = 1.0 / hz
        self._next_due[name] = due + period if due + period > now else now + period
        return True

    # -- receiving ----------------------------------------------------------------------

    def receive(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        """Handle one decoded message from ``src`` = (sysid, compid); return the replies.
        Never raises on the peer's input: a bad message is counted, logged and answered
        with a refusal where the protocol has one."""
        kind = msg.get_type()
        self.stats[f"rx:{kind}"] += 1
        if kind not in ("SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT"):
            self._drop_prepared()   # a command or a rate change may change what is due
        refused = gate.check_message_type(kind, gate.SITL_RX)
        handler = getattr(self, f"_on_{kind.lower()}", None) if refused is None else None
        if handler is None:
            self.stats["unhandled"] += 1
            if refused is not None and self.gate.refuse(refused, now) is not None:
                log.info("t=%.2f gate: %s (%s so far)", now, refused, self.gate.summary())
            return []
        try:
            return list(handler(msg, now, src))
        except (RemoteProtocolError, ValueError, TypeError, OverflowError) as exc:
            self.stats[f"refused:{kind}"] += 1
            log.warning("t=%.2f refused %s from %s: %s", now, kind, src, exc)
            return [self.statustext(4, f"{kind} refused: {exc}")]

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def _refuse(self, now: float, key: str, text: str, severity: int = 4) -> list[Any]:
        """Count, log, and STATUSTEXT (at most once per second per key)."""
        self.stats[f"refused:{key}"] += 1
        log.warning("t=%.2f refused (%s): %s", now, key, text)
        last = self._last_text.get(key)
        if last is not None and now - last < 1.0:
            return []
        self._last_text[key] = now
        return [self.statustext(severity, text)]

    def _refuse_param(self, now: float, text: str) -> list[Any]:
        """As :meth:`_refuse`, counted under ``refused:param``, rate-limited per text."""
        self.stats["refused:param"] += 1
        log.warning("t=%.2f refused (param): %s", now, text)
        last = self._last_text.get(text)
        if last is not None and now - last < 1.0:
            return []
        self._last_text[text] = now
        return [self.statustext(4, text)]

    def _on_heartbeat(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        return []

    def _on_ping(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if msg.target_system == 0 and msg.target_component == 0:
            return [self._mav.ping_encode(msg.time_usec, msg.seq, src[0], src[1])]
        return []   # an answer to a ping of ours (we send none) or for someone else

    def _on_timesync(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if msg.tc1 != 0:
            return []
        return [self._mav.timesync_encode(int(now * 1e9), msg.ts1)]

    def _on_request_data_stream(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if not self._for_us(msg):
            return []
        if self.personality == "px4":
            return self._refuse(now, "REQUEST_DATA_STREAM", "REQUEST_DATA_STREAM unsupported "
                                "(use SET_MESSAGE_INTERVAL)")
        groups = (list(DATA_STREAM_GROUPS) if msg.req_stream_id == 0
                  else [msg.req_stream_id] if msg.req_stream_id in DATA_STREAM_GROUPS else [])
        if not groups:
            return self._refuse(now, "REQUEST_DATA_STREAM",
                                f"unknown data stream {msg.req_stream_id}")
        hz = float(msg.req_message_rate) if msg.start_stop else 0.0
        for g in groups:
            for name in DATA_STREAM_GROUPS[g]:
                self._set_rate(name, hz, now)
        return []

    def _set_rate(self, name: str, hz: float, now: float) -> None:
        self.streams_hz[name] = hz
        self._next_due[name] = now

    # -- setpoints ----------------------------------------------------------------------

    def _on_set_position_target_local_ned(self, msg: Any, now: float,
                                          src: tuple[int, int]) -> list[Any]:
        if not self._for_us(msg):
            self.stats["not_for_us"] += 1
            return []
        vs = self._vs()
        refused: gate.Refusal | None
        try:
            pt = setpoints.decode_position_target_local_ned(msg, self.personality)
        except RemoteProtocolError as exc:   # the decoder's own checks: mask, frame, finite
            refused = gate.Refusal(gate.Kind.NON_FINITE if "non-finite" in exc.reason
                                   else gate.Kind.SPEED if "beyond" in exc.reason
                                   else gate.Kind.BAD_MASK, exc.reason)
        else:
            target = self._to_enu(pt, vs)
            refused = self._check_envelope(target)
        if refused is not None:
            if self.personality == "ardupilot" and self.modes.mode == "GUIDED":
                self.modes.target = None       # ArduCopter stops and holds on bad input
            self.gate.refuse(refused, now)   # logged by _refuse, once per second
            return self._refuse(now, "setpoint", f"setpoint refused: {refused}")
        how = self.modes.external_setpoint(target, now, vs)
        self.stats[f"setpoint:{how}"] += 1
        return []

    def _to_enu(self, pt: setpoints.PositionTarget, vs: VehicleView) -> ExternalTarget:
        """Resolve the frame (§2.3 PX4, §3.3 ArduPilot) to absolute ENU axes."""
        fr = pt.frame
        body = fr in (setpoints.MavFrame.BODY_NED, setpoints.MavFrame.BODY_OFFSET_NED)
        # the vehicle's yaw and position only for the frames that need them (a LOCAL_NED
        # target -- the companion's, every tick -- needs neither)
        yaw_ned = float(frames.yaw_enu_to_ned(vs.yaw_rad)) if body else 0.0

        def rot(v: tuple[float | None, ...]) -> tuple[float | None, ...]:
            if all(c is None for c in v):
                return v
            x, y = (v[0] or 0.0), (v[1] or 0.0)
            c, s = math.cos(yaw_ned), math.sin(yaw_ned)
            xy_set = v[0] is not None or v[1] is not None
            return (x * c - y * s if xy_set else None, x * s + y * c if xy_set else None, v[2])

        pos: tuple[float | None, ...] = pt.pos_ned_m
        vel: tuple[float | None, ...] = pt.vel_ned_m_s
        acc: tuple[float | None, ...] = pt.acc_ned_m_s2
        yaw, yaw_rate = pt.yaw_rad, pt.yaw_rate_rad_s
        if body:
            vel, acc = rot(vel), rot(acc)
        if fr == setpoints.MavFrame.BODY_OFFSET_NED:
            pos = rot(pos)
        if fr in (setpoints.MavFrame.LOCAL_OFFSET_NED, setpoints.MavFrame.BODY_OFFSET_NED):
            pos_ned_now = frames.enu_to_ned(vs.pos_m - self.home_enu_m)
            pos = tuple(None if p is None else p + float(pos_ned_now[i])
                        for i, p in enumerate(pos))
        if body and self.personality == "ardupilot" and yaw is not None:
            yaw = yaw + yaw_ned
        # NED -> ENU per axis: (e, n, -d)
        def enu(v: tuple[float | None, ...]) -> tuple[float | None, float | None,
                                                      float | None]:
            return (v[1], v[0], None if v[2] is None else -v[2])
        home = self.home_enu_m
        pos_enu = tuple(None if c is None else c + float(home[i])   # local -> world
                        for i, c in enumerate(enu(pos)))
        return ExternalTarget(
            pos_m=pos_enu, vel_m_s=enu(vel), acc_m_s2=enu(acc),
            yaw_rad=None if yaw is None else float(frames.yaw_ned_to_enu(yaw)),
            yaw_rate_rad_s=None if yaw_rate is None else -yaw_rate)

    def current_envelope(self) -> gate.Envelope:
        """:attr:`envelope` with the SIM_ENV_* parameters in force (they may be PARAM_SET)."""
        p = self.params
        key = (p["SIM_ENV_R_M"], p["SIM_ENV_ALT_M"], p["SIM_ENV_VEL"], p["SIM_ENV_ACC"])
        if self._env_cache is None or self._env_cache[0] != key:
            self._env_cache = (key, dataclasses.replace(
                self.envelope, geofence_radius_m=key[0], max_alt_m=key[1],
                max_horizontal_speed_m_s=key[2], max_accel_m_s2=key[3]))
        return self._env_cache[1]

    def _check_envelope(self, t: ExternalTarget) -> gate.Refusal | None:
        """The semantic gate on a resolved target (world ENU -> NED about home)."""
        h = self.home_enu_m

        def ned(v: tuple[float | None, ...], origin: bool) -> gate.OptVec3:
            e, n, u = (None if c is None else c - (float(h[i]) if origin else 0.0)
                       for i, c in enumerate(v))
            return (n, e, None if u is None else -u)
        yr = t.yaw_rate_rad_s
        return gate.check_target(self.current_envelope(), ned(t.pos_m, True),
                                 ned(t.vel_m_s, False), ned(t.acc_m_s2, False),
                                 t.yaw_rad, None if yr is None else -yr)

    # -- commands -----------------------------------------------------------------------

    def _on_command_long(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        return self._command(msg, int(msg.command), tuple(float(v) for v in params), now, src)

    def _on_command_int(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                  msg.z)
        return self._command(msg, int(msg.command), tuple(float(v) for v in params), now, src)

    def _on_set_mode(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if msg.target_system not in (0, self.sysid):
            return []
        ack_cmd = 11 if self.personality == "ardupilot" else CMD_DO_SET_MODE
        if not msg.base_mode & modes.BaseMode.CUSTOM_MODE_ENABLED:
            return self._ack(ack_cmd, DENIED, src, now, "SET_MODE without custom mode")
        return self._set_mode(ack_cmd, int(msg.custom_mode), now, src)

    def _ack(self, command: int, result: int, src: tuple[int, int], now: float,
             reason: str = "") -> list[Any]:
        self.stats[f"ack:{command}:{result}"] += 1
        out = [self._mav.command_ack_encode(command, result, 0, 0, src[0], src[1])]
        if result != ACCEPTED:
            out += self._refuse(now, f"cmd{command}:{reason}",
                                reason or f"command {command} result {result}")
        return out

    def _result_code(self, res: Result) -> int:
        if res is Result.ACCEPTED:
            return ACCEPTED
        if res is Result.REFUSED:
            return TEMPORARILY_REJECTED if self.personality == "px4" else FAILED
        if res is Result.DENIED:
            return DENIED if self.personality == "px4" else FAILED
        return UNSUPPORTED

    def _command(self, msg: Any, cmd: int, p: tuple[float, ...], now: float,
                 src: tuple[int, int]) -> list[Any]:
        if msg.target_system not in (0, self.sysid):
            self.stats["not_for_us"] += 1
            return []
        if msg.target_component not in (0, self.compid):
            self.stats["not_for_us"] += 1
            return []
        vs = self._vs()
        fm = self.modes
        if cmd == CMD_ARM_DISARM:
            if not math.isfinite(p[0]) or round(p[0]) not in (0, 1):
                return self._ack(cmd, DENIED, src, now, f"arm: param1 {p[0]} is not 0 or 1")
            arm = round(p[0]) == 1
            if self.personality == "px4":
                force = p[1] == FORCE_MAGIC
            else:
                force = p[1] in (ARDUPILOT_FORCE_ARM, FORCE_MAGIC) if arm else p[1] == FORCE_MAGIC
            o = fm.request(("arm",) if arm else ("disarm",), now, vs, force=force)
            return self._ack(cmd, self._result_code(o.result), src, now, o.reason)
        if cmd == CMD_DO_SET_MODE:
            try:
                custom = modes.custom_mode_from_do_set_mode(self.personality, p)
            except RemoteProtocolError as exc:
                return self._ack(cmd, DENIED, src, now, f"set mode: {exc.reason}")
            return self._set_mode(cmd, custom, now, src)
        if cmd == CMD_NAV_TAKEOFF:
            alt: float | None
            if self.personality == "px4":
                if math.isnan(p[6]):
                    alt = None
                elif math.isfinite(p[6]):
                    alt = p[6] - self.home.alt_amsl_m   # PX4's param7 is AMSL
                else:
                    return self._ack(cmd, DENIED, src, now, "takeoff: altitude not finite")
            else:
                if not math.isfinite(p[6]):
                    return self._ack(cmd, FAILED, src, now, "takeoff: altitude not finite")
                alt = p[6]
            o = fm.request(("takeoff",), now, vs, altitude_m=alt)
            return self._ack(cmd, self._result_code(o.result), src, now, o.reason)
        if cmd in (CMD_NAV_LAND, CMD_NAV_RTL, CMD_NAV_LOITER_UNLIM):
            if cmd == CMD_NAV_LOITER_UNLIM:
                ev: tuple[str, ...] = ("mode", "AUTO.LOITER" if self.personality == "px4"
                                       else "LOITER")
            else:
                ev = ("land",) if cmd == CMD_NAV_LAND else ("rtl",)
            o = fm.request(ev, now, vs)
            return self._ack(cmd, self._result_code(o.result), src, now, o.reason)
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            name = self._name_of(p[0])
            if name is None or name == "AUTOPILOT_VERSION":
                return self._ack(cmd, FAILED, src, now, f"no stream for message id {p[0]}")
            if not math.isfinite(p[1]):
                return self._ack(cmd, DENIED, src, now, "interval not finite")
            if p[1] == 0:
                hz = self._default_hz.get(name, 0.0)
            elif p[1] < 0:
                hz = 0.0
            else:
                hz = 1e6 / p[1]
            self._set_rate(name, hz, now)
            return self._ack(cmd, ACCEPTED, src, now)
        if cmd == CMD_REQUEST_MESSAGE:
            name = self._name_of(p[0])
            if name is None:
                return self._ack(cmd, FAILED, src, now, f"cannot send message id {p[0]}")
            return self._ack(cmd, ACCEPTED, src, now) + self._one_message(name)
        if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [*self._ack(cmd, ACCEPTED, src, now), self.autopilot_version()]
        if cmd == CMD_GET_HOME_POSITION:
            return [*self._ack(cmd, ACCEPTED, src, now), self.home_position()]
        return self._ack(cmd, UNSUPPORTED, src, now, f"command {cmd} unsupported")

    def _name_of(self, msg_id: float) -> str | None:
        if not math.isfinite(msg_id):
            return None
        for name, i in self._msg_ids.items():
            if i == int(msg_id):
                return name
        return None

    def _one_message(self, name: str) -> list[Any]:
        if name == "AUTOPILOT_VERSION":
            return [self.autopilot_version()]
        assert self._snap is not None
        return self._builders[name](self._snap)

    def _set_mode(self, ack_cmd: int, custom: int, now: float,
                  src: tuple[int, int]) -> list[Any]:
        name = modes.decode_custom_mode(self.personality, custom)
        if name is None:
            return self._ack(ack_cmd, self._result_code(Result.DENIED), src, now,
                             f"Unsupported mode {custom}")
        o = self.modes.request(("mode", name), now, self._vs())
        out = self._ack(ack_cmd, self._result_code(o.result), src, now, o.reason)
        if o.result is Result.ACCEPTED:
            out.append(self.heartbeat())   # the new mode at once, not at the next 1 Hz beat
        return out

    # -- parameters ---------------------------------------------------------------------

    def _param_type(self, name: str) -> int:
        return (mavlink.MAV_PARAM_TYPE_INT32 if self.specs[name].is_int
                else mavlink.MAV_PARAM_TYPE_REAL32)

    def _wire_value(self, name: str) -> float:
        v = self.params[name]
        if self.specs[name].is_int and self.personality == "px4":
            # PX4 encodes integers byte-wise (capability PARAM_ENCODE_BYTEWISE).
            return float(struct.unpack("<f", struct.pack("<i", int(v)))[0])
        return float(v)

    def param_value(self, name: str) -> Any:
        names = list(self.specs)
        return self._mav.param_value_encode(name.encode(), self._wire_value(name),
                                            self._param_type(name), len(names),
                                            names.index(name))

    def _on_param_request_list(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if not self._for_us(msg):
            return []
        return [self.param_value(n) for n in self.specs]

    def _on_param_request_read(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if not self._for_us(msg):
            return []
        names = list(self.specs)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return self._refuse_param(now, f"no parameter #{msg.param_index}")
            return [self.param_value(names[msg.param_index])]
        name = _param_name(msg.param_id)
        if name not in self.specs:
            return self._refuse_param(now, f"unknown parameter {name}")
        return [self.param_value(name)]

    def _on_param_set(self, msg: Any, now: float, src: tuple[int, int]) -> list[Any]:
        if not self._for_us(msg):
            return []
        name = _param_name(msg.param_id)
        spec = self.specs.get(name)
        if spec is None:
            return self._refuse_param(now, f"unknown parameter {name}")
        raw = float(msg.param_value)
        if spec.is_int and self.personality == "px4" and msg.param_type in (
                mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32,
                mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT8,
                mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_UINT16):
            value = float(struct.unpack("<i", struct.pack("<f", raw))[0])
        else:
            value = raw
        if spec.read_only:
            return [*self._refuse_param(now, f"{name} is read-only"), self.param_value(name)]
        if not math.isfinite(value) or not spec.lo <= value <= spec.hi:
            why = f"{name}: {value} outside [{spec.lo:g}, {spec.hi:g}]"
            return [*self._refuse_param(now, why), self.param_value(name)]
        self.params[name] = float(round(value)) if spec.is_int else value
        log.info("t=%.2f param %s = %g", now, name, self.params[name])
        return [self.param_value(name)]

    # -- message builders ---------------------------------------------------------------

    def custom_mode(self) -> int:
        return modes.encode_custom_mode(self.personality, self.modes.mode)

    def heartbeat(self) -> Any:
        fm = self.modes
        custom = self.custom_mode()
        base = modes.heartbeat_base_mode(self.personality, custom, armed=fm.armed)
        if fm.failsafe and fm.armed:
            status = mavlink.MAV_STATE_CRITICAL
        elif self.personality == "px4":
            status = mavlink.MAV_STATE_ACTIVE if fm.armed else mavlink.MAV_STATE_STANDBY
        else:
            status = (mavlink.MAV_STATE_ACTIVE if fm.in_air and fm.armed
                      else mavlink.MAV_STATE_STANDBY)
        autopilot = (modes.MAV_AUTOPILOT_PX4 if self.personality == "px4"
                     else modes.MAV_AUTOPILOT_ARDUPILOTMEGA)
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, autopilot, base, custom,
                                          status, 3)

    def statustext(self, severity: int, text: str) -> Any:
        return self._mav.statustext_encode(severity, text[:50].encode())

    def autopilot_version(self) -> Any:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        if self.personality == "px4":
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            version = PX4_VERSION
        else:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            version = ARDUPILOT_VERSION
        z8 = [0] * 8
        return self._mav.autopilot_version_encode(caps, version, 0, 0, 0, z8, z8, z8, 0, 0,
                                                  0x5349544C + self.sysid)

    def home_position(self) -> Any:
        h = self.home
        return self._mav.home_position_encode(
            round(h.lat_deg * 1e7), round(h.lon_deg * 1e7),
            round(h.alt_amsl_m * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(self._t_us()))

    def _t_us(self) -> int:
        return round((self._snap.t_s if self._snap else 0.0) * 1e6)

    def _latlon(self, s: Snapshot) -> tuple[int, int, int]:
        h = self.home
        lat = h.lat_deg + math.degrees(s.pos_ned_m[0] / EARTH_RADIUS_M)
        lon = h.lon_deg + math.degrees(s.pos_ned_m[1] / (EARTH_RADIUS_M
                                                          * math.cos(math.radians(h.lat_deg))))
        alt_mm = round((h.alt_amsl_m - s.pos_ned_m[2]) * 1000)
        return round(lat * 1e7), round(lon * 1e7), alt_mm

    def _attitude(self, s: Snapshot) -> list[Any]:
        r, p, y = s.rpy_ned_rad
        w = s.rates_frd_rad_s
        return [self._mav.attitude_encode(self.time_boot_ms, r, p, y, w[0], w[1], w[2])]

    def _attitude_quaternion(self, s: Snapshot) -> list[Any]:
        q, w = s.q_ned_frd, s.rates_frd_rad_s
        return [self._mav.attitude_quaternion_encode(self.time_boot_ms, q[0], q[1], q[2], q[3],
                                                     w[0], w[1], w[2])]

    def _local_position(self, s: Snapshot) -> list[Any]:
        p, v = s.pos_ned_m, s.vel_ned_m_s
        return [self._mav.local_position_ned_encode(self.time_boot_ms, p[0], p[1], p[2],
                                                    v[0], v[1], v[2])]

    def _odometry(self, s: Snapshot) -> list[Any]:
        p, q, w = s.pos_ned_m, s.q_ned_frd, s.rates_frd_rad_s
        v_body = s.r_ned_frd.T @ s.vel_ned_m_s
        nan21 = [math.nan] + [0.0] * 20
        return [self._mav.odometry_encode(
            self._t_us(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
            p[0], p[1], p[2], list(q), v_body[0], v_body[1], v_body[2], w[0], w[1], w[2],
            nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100)]

    def _highres_imu(self, s: Snapshot) -> list[Any]:
        a, w = s.accel_frd_m_s2, s.rates_frd_rad_s
        mag = s.r_ned_frd.T @ np.array([0.21, 0.0, 0.43])   # ~Zurich field [gauss]
        alt = self.home.alt_amsl_m - s.pos_ned_m[2]
        press = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
        return [self._mav.highres_imu_encode(self._t_us(), a[0], a[1], a[2], w[0], w[1], w[2],
                                             mag[0], mag[1], mag[2], press, 0.0, alt, 25.0,
                                             0x1FFF)]

    def _attitude_target(self, s: Snapshot) -> list[Any]:
        # The world's LQR commands torques directly; the attitude it is flying is reported
        # as the target, the commanded collective thrust as thrust (what the companion uses).
        return [self._mav.attitude_target_encode(self.time_boot_ms, 7, list(s.q_ned_frd),
                                                 0.0, 0.0, 0.0, s.thrust_norm)]

    def _global_position(self, s: Snapshot) -> list[Any]:
        lat, lon, alt = self._latlon(s)
        v = s.vel_ned_m_s
        hdg = round(math.degrees(s.rpy_ned_rad[2]) * 100) % 36000
        return [self._mav.global_position_int_encode(
            self.time_boot_ms, lat, lon, alt, round(-s.pos_ned_m[2] * 1000),
            round(v[0] * 100), round(v[1] * 100), round(v[2] * 100), hdg)]

    def _sys_status(self, s: Snapshot) -> list[Any]:
        health = SENSORS | (PREARM_CHECK if self.modes.armable(s.t_s) else 0)
        present = SENSORS | PREARM_CHECK
        return [self._mav.sys_status_encode(present, present, health, 250, 16200, 500, 95, 0,
                                            0, 0, 0, 0, 0)]

    def _extended_sys_state(self, s: Snapshot) -> list[Any]:
        ph = self.modes.phase
        landed = 2 if ph is Phase.FALLING else int(ph)
        return [self._mav.extended_sys_state_encode(0, landed)]

    def _system_time(self, s: Snapshot) -> list[Any]:
        return [self._mav.system_time_encode(int((self.unix_epoch_s + s.t_s) * 1e6),
                                             self.time_boot_ms)]

    def _pos_target(self, s: Snapshot) -> list[Any]:
        sp = self.modes.setpoint
        p = frames.enu_to_ned(sp[0:3] - self.home_enu_m)
        v = frames.enu_to_ned(sp[3:6])
        yaw = float(frames.yaw_enu_to_ned(float(sp[6])))
        return [self._mav.position_target_local_ned_encode(
            self.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, 0x0DC0 & ~0x400, p[0], p[1], p[2],
            v[0], v[1], v[2], 0.0, 0.0, 0.0, yaw, 0.0)]

    def _gps_raw(self, s: Snapshot) -> list[Any]:
        lat, lon, alt = self._latlon(s)
        v = s.vel_ned_m_s
        cog = round(math.degrees(math.atan2(v[1], v[0])) * 100) % 36000
        return [self._mav.gps_raw_int_encode(self._t_us(), 3, lat, lon, alt, 70, 100,
                                             round(math.hypot(v[0], v[1]) * 100), cog,
                                             14)]

    def _vfr_hud(self, s: Snapshot) -> list[Any]:
        v = s.vel_ned_m_s
        gs = float(math.hypot(v[0], v[1]))
        hdg = round(math.degrees(s.rpy_ned_rad[2])) % 360
        return [self._mav.vfr_hud_encode(gs, gs, hdg, round(100 * s.thrust_norm),
                                         self.home.alt_amsl_m - s.pos_ned_m[2], -v[2])]

    def _battery(self, s: Snapshot) -> list[Any]:
        cells = [4050] * 4 + [65535] * 6
        return [self._mav.battery_status_encode(0, 1, 1, 2500, cells, 500, -1, -1, 95)]

    def _truth_values(self) -> tuple[int, int, tuple[float, float, float],
                                     tuple[float, float, float], float, float] | None:
        """The ground truth's fields, NED: (time_usec, time_boot_ms, tether force on the quad
        [N], rover (north, east [m] from home, heading [rad]), tether length [m], tension
        [N]); None before the first sample. One source for :meth:`_truth_msgs` (the wire)
        and :meth:`_truth_payloads` (the recording alone)."""
        t = self._truth
        if t is None:
            return None
        fe = t.tether_force_on_quad_n
        f = frames.enu_to_ned_xyz((float(fe[0]), float(fe[1]), float(fe[2])))
        home = self.home_enu_m
        rx, ry, ryaw = (float(v) for v in t.rover_pose[:3])
        rn = frames.enu_to_ned_xyz((rx - float(home[0]), ry - float(home[1]),
                                    0.0 - float(home[2])))
        return (self._t_us(), self.time_boot_ms, f,
                (rn[0], rn[1], frames.yaw_enu_to_ned(ryaw)), float(t.tether_length_m),
                float(np.linalg.norm(np.array(f))))

    def _truth_msgs(self, s: Snapshot) -> list[Any]:
        v = self._truth_values()
        if v is None:
            return []
        tus, tms, f, r, length, tension = v
        return [self._mav.debug_vect_encode(b"TETHER_F", tus, *f),
                self._mav.debug_vect_encode(b"ROVER", tus, *r),
                self._mav.named_value_float_encode(tms, b"TETHER_L", length),
                self._mav.named_value_float_encode(tms, b"TETHER_T", tension)]

    def _truth_payloads(self) -> list[tuple[Any, bytes]]:
        """:meth:`_truth_msgs` as (class, packed payload): the same struct, the same
        arguments in the same order as the classes' own ``pack``, so the same bytes
        (tests/test_sitl_mavlink_autopilot.py)."""
        v = self._truth_values()
        if v is None:
            return []
        tus, tms, f, r, length, tension = v
        dv, nv = mavlink.MAVLink_debug_vect_message, mavlink.MAVLink_named_value_float_message
        return [(dv, dv.unpacker.pack(tus, *f, b"TETHER_F")),
                (dv, dv.unpacker.pack(tus, *r, b"ROVER")),
                (nv, nv.unpacker.pack(tms, length, b"TETHER_L")),
                (nv, nv.unpacker.pack(tms, tension, b"TETHER_T"))]


def _param_name(param_id: Any) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).rstrip("\x00")


__all__ = ["ARDUPILOT_DEFAULT_STREAMS_HZ", "DATA_STREAM_GROUPS", "PARAMS",
           "PX4_DEFAULT_STREAMS_HZ", "Home", "MavlinkAutopilot", "ParamSpec", "Snapshot",
           "TruthSample", "sim_param_values"]
