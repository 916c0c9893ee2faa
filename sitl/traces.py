"""Trace files, the lockstep harnesses that record and replay them, and the golden scripts.

The pure half (record types, merging, the field-by-field comparison) is
:mod:`protocols.traces`; this module reads files (``.tlog`` with
:class:`protocols.mavlink.tlog.TlogReader`, rosbag2 MCAP with rosbags' ``Reader``) and drives
the SITL's sans-I/O pieces on a **manual clock**:

- :class:`SitlHarness`: the world (:class:`sitl.host.WorldHost`) and the autopilot emulation
  (:class:`sitl.mavlink_autopilot.MavlinkAutopilot`) in exactly the order of
  :class:`sitl.mavlink_serve.Server` (observe, autopilot tick and streams, then every frame
  received during the tick with ``now`` = the tick's time, then the physics advance), with
  frames stamped by simulated time (``epoch + t``) instead of the wall clock;
- :class:`RoverHarness`: the same world and :class:`sitl.rover_node.RoverCore`;
- :class:`CompanionReplica`: the companion side: the pure control core
  (:class:`companion.core.core.CompanionCore`) and the companion process's own MAVLink
  adapter (:class:`companion.mavlink_link.MavlinkLink` on its in-memory transport: its codec,
  telemetry cache, CommandSender, heartbeat, stream requests and ``send_setpoint``), so what
  the process puts on the wire is what the golden traces pin.

A trace is a ``.tlog`` file or a rosbag2 directory, with an optional sidecar
``<name>.meta.json`` (:class:`TraceMeta`: personality, seed, tick, epoch, sources, who
recorded it and how). Replays (:func:`replay`) feed the recorded inbound side of the party
under test and compare what it produces with the recorded outbound side
(:func:`protocols.traces.compare`).

Golden traces (``tests/traces/``) are written by :func:`record_golden` from the scripts in
:data:`GOLDEN`; ``tools/make_golden_traces.py`` is the one command that regenerates them.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import struct
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.core import core as cc
from companion.core import roles
from companion.core.params import WorldParams
from companion.core.telemetry import RoverOdometry
from companion.mavlink_state import quad_telemetry
from companion.supervisor import Intent
from protocols import arbiter as arb
from protocols import ros2
from protocols import traces as pt
from protocols.mavlink import modes
from protocols.mavlink.codec import CodecStats, Frame, FrameClassifier
from protocols.mavlink.tlog import TlogReader, TlogWriter
from sitl.host import WorldHost
from sitl.mavlink_autopilot import MavlinkAutopilot, TruthSample, sim_param_values
from sitl.rover_node import BagRecorder, Outgoing, RoverCore, RoverNodeParams

GOLDEN_EPOCH_US = 1_767_225_600_000_000
"""2026-01-01T00:00:00Z: the Unix time at simulated t = 0 of every golden trace (fixed, so
their stamps and SYSTEM_TIME are reproducible)."""

Against = Literal["sitl", "companion"]


# --- metadata ------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TraceMeta:
    """How a trace was recorded: enough to rebuild the recorder's world for a replay."""

    kind: Literal["mavlink", "rover"] = "mavlink"
    personality: Literal["px4", "ardupilot"] = "px4"
    seed: int = 0
    tick_s: float = 0.02
    epoch_us: int = GOLDEN_EPOCH_US
    """Unix time [µs] at simulated t = 0."""
    quad_start: tuple[float, float] = (0.0, 0.0)
    rover_start: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    truth_rate_hz: float = 0.0
    autopilot_source: tuple[int, int] = (1, 1)
    companion_source: tuple[int, int] = (1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    setpoint_window_s: tuple[float, float] = (0.0, 0.0)
    """[start, end) of simulated time in which the companion sends setpoints."""
    mission_alt_m: float = 3.0
    """The quad's altitude reference above home during the setpoint window [m]."""
    odom_rate_hz: float = 50.0
    range_rate_hz: float = 10.0
    duration_s: float = 0.0
    recorded_by: str = ""
    """The command that wrote the trace."""
    notes: str = ""
    arbiter_file: str = ""
    """Role-swap traces: the arbiter byte-record file beside the tlog (:class:`ArbiterRecord`);
    empty for the others."""
    role_switch_s: float = 0.0
    """Role-swap traces: the scheduled handover (quad leads -> rover leads) [s]."""
    loss: float = 0.0
    """Role-swap traces: drop probability of each message between the rover's Participant
    and the Arbiter, each way."""
    loss_seed: int = 0
    """Seed of the loss draws (``numpy.random.default_rng``)."""
    script: str = ""
    """The :data:`GOLDEN` script the companion side ran (its supervisor's decisions): a
    replay against the companion runs it again and compares every frame of the companion;
    empty (not a golden trace): only the setpoints are compared."""

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        if not self.arbiter_file:   # the role-swap keys only where they mean something
            for k in ("arbiter_file", "role_switch_s", "loss", "loss_seed"):
                del d[k]
        if not self.script:
            del d["script"]
        return json.dumps(d, indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str) -> TraceMeta:
        raw: dict[str, Any] = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(raw) - names
        if unknown:
            raise ValueError(f"unknown trace metadata keys {sorted(unknown)}")
        vals: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                for k, v in raw.items()}
        return cls(**vals)

    @property
    def epoch_ns(self) -> int:
        return self.epoch_us * 1000


def meta_path(trace: Path) -> Path:
    """The sidecar of ``x.tlog`` or of the bag directory ``x/``: ``x.meta.json``."""
    return trace.parent / f"{trace.stem if trace.is_file() else trace.name}.meta.json"


# --- reading -------------------------------------------------------------------------------

@dataclasses.dataclass
class Trace:
    path: Path
    records: list[pt.TraceRecord]
    """All recordings merged in time (:func:`protocols.traces.merge`)."""
    meta: TraceMeta | None
    tlog_stats: CodecStats | None = None
    arbiter: list[ArbiterRecord] | None = None
    """Role-swap traces: the arbiter exchange (``meta.arbiter_file`` beside the tlog)."""


def read_tlog(path: Path, dialect: Any = None) -> tuple[list[pt.TraceRecord], CodecStats]:
    reader = TlogReader(dialect=dialect)
    entries = reader.read_all(Path(path).read_bytes())
    return pt.mavlink_records(entries), reader.stats


def read_bag(path: Path) -> list[pt.TraceRecord]:
    """A rosbag2 directory (MCAP or sqlite3) with rosbags' Reader, in the reader's order."""
    from rosbags.rosbag2 import Reader

    with Reader(Path(path)) as reader:
        return pt.ros_records((c.topic, c.msgtype, t, raw) for c, t, raw in reader.messages())


def load_trace(path: str | Path) -> Trace:
    """A ``.tlog``, a rosbag2 directory, or a directory of several (merged in time)."""
    p = Path(path)
    mp = meta_path(p)
    meta = TraceMeta.from_json(mp.read_text()) if mp.is_file() else None
    if p.is_file():
        recs, stats = read_tlog(p)
        arbiter = None
        if meta is not None and meta.arbiter_file:
            arbiter = decode_arbiter_records((p.parent / meta.arbiter_file).read_bytes())
        return Trace(p, recs, meta, stats, arbiter)
    if (p / "metadata.yaml").is_file():
        return Trace(p, read_bag(p), meta)
    if p.is_dir():
        streams: list[list[pt.TraceRecord]] = []
        dir_stats: CodecStats | None = None
        for sub in sorted(p.iterdir()):
            if sub.suffix == ".tlog":
                sub_recs, dir_stats = read_tlog(sub)
                streams.append(sub_recs)
            elif (sub / "metadata.yaml").is_file():
                streams.append(read_bag(sub))
        if streams:
            return Trace(p, pt.merge(*streams), meta, dir_stats)
    raise FileNotFoundError(f"{p}: not a .tlog, a rosbag2 directory or a directory of them")


def guess_meta(records: Sequence[pt.TraceRecord]) -> TraceMeta:
    """Metadata for a trace without a sidecar (e.g. a real autopilot's log): the autopilot is
    the source of the first HEARTBEAT that names one; time 0 is the first record."""
    for r in records:
        if isinstance(r.item, Frame) and r.kind == "HEARTBEAT" and r.source is not None:
            ap = modes.detect_autopilot(r.item.msg)
            if ap is not None:
                t0 = next(x.t_ns for x in records if x.t_ns >= 0)
                return TraceMeta(personality=ap, autopilot_source=r.source,
                                 epoch_us=t0 // 1000, notes="guessed from the records")
    if records and all(r.channel != pt.MAVLINK for r in records):
        t0 = records[0].t_ns
        return TraceMeta(kind="rover", epoch_us=t0 // 1000, notes="guessed")
    raise ValueError("no autopilot HEARTBEAT in the trace and no .meta.json beside it")


# --- the harnesses -------------------------------------------------------------------------

def _world(meta: TraceMeta) -> tuple[WorldParams, WorldHost]:
    """The world as ``skyleash-sitl serve`` builds it (default parameters)."""
    wp = WorldParams()
    host = WorldHost(wp, np.array([*meta.quad_start, 0.0]), np.array(meta.rover_start),
                     seed=meta.seed)
    host.ground_contact = True
    host.set_motors(False)
    return wp, host


class SitlHarness:
    """World + emulated autopilot on a manual clock, in :class:`sitl.mavlink_serve.Server`'s
    order (module docstring). Frames are encoded by one codec from the autopilot's ids."""

    def __init__(self, meta: TraceMeta) -> None:
        self.meta = meta
        wp, self.host = _world(meta)
        g = float(np.asarray(wp.quad.gravity_m_s2).reshape(-1)[0])
        sysid, compid = meta.autopilot_source
        self.ap = MavlinkAutopilot(meta.personality, sysid=sysid, compid=compid,
                                   sim_values=sim_param_values(wp),
                                   unix_epoch_s=meta.epoch_us / 1e6,
                                   truth_rate_hz=meta.truth_rate_hz, tick_dt_s=meta.tick_s,
                                   gravity_m_s2=g)
        from protocols.mavlink.codec import Codec
        self.codec = Codec(sysid, compid)
        self.t_s = 0.0
        self._observe()   # Server.run observes once before its first tick

    @property
    def t_ns(self) -> int:
        """Unix time of the current tick [ns], at the tlog's µs resolution."""
        return (self.meta.epoch_us + round(self.t_s * 1e6)) * 1000

    def _observe(self) -> None:
        tel, _ = self.host.telemetry()
        tr = self.host.truth()
        self.ap.observe(self.t_s, tel, TruthSample(tr.tether_force_on_quad_n,
                                                   tr.tether_length_m, tr.rover_pose))

    def _encode(self, msgs: Sequence[Any]) -> list[bytes]:
        return [self.codec.encode(m) for m in msgs]

    def tick_out(self) -> list[bytes]:
        """Observe, run the autopilot's tick, return the stream frames (Server._tick_out)."""
        self._observe()
        res, msgs = self.ap.tick(self.t_s)
        self.host.setpoint = res.setpoint
        self.host.set_motors(res.motors_on)
        return self._encode(msgs)

    def receive(self, frame: Frame) -> list[bytes]:
        """One frame received during the current tick; the replies."""
        return self._encode(self.ap.receive(frame.msg, self.t_s,
                                            (frame.header.sysid, frame.header.compid)))

    def advance(self) -> None:
        self.host.advance(self.meta.tick_s)
        self.t_s = self.host.t_s


class RoverHarness:
    """World + :class:`RoverCore` on a manual clock (the rover node's tick, minus Zenoh)."""

    def __init__(self, meta: TraceMeta) -> None:
        self.meta = meta
        wp, self.host = _world(meta)
        self.params = RoverNodeParams(clock_origin_ns=meta.epoch_ns,
                                      odom_rate_hz=meta.odom_rate_hz,
                                      range_rate_hz=meta.range_rate_hz)
        self.core = RoverCore(self.host, self.params, rover_params=wp.rover)
        self.t_s = 0.0

    @property
    def t_ns(self) -> int:
        return self.core.stamp_ns(self.t_s)

    @property
    def cmd_vel_topic(self) -> str:
        return self.params.ros_topic(self.params.topics.cmd_vel)

    def tick(self, cmd_vel_payloads: Sequence[bytes]) -> list[Outgoing]:
        for p in cmd_vel_payloads:
            self.core.ingest_cmd_vel(p, None, self.t_s)
        return self.core.tick(self.t_s)

    def advance(self) -> None:
        self.host.advance(self.meta.tick_s)
        self.t_s = self.host.t_s


class CompanionReplica:
    """The companion process's MAVLink side for the quad, on a manual clock: its own adapter
    (:class:`companion.mavlink_link.MavlinkLink` on the in-memory transport,
    :meth:`~companion.mavlink_link.MavlinkLink.open_memory`) — telemetry in through the
    link's codec and :class:`~companion.mavlink_state.TelemetryCache`, one core step per tick,
    the setpoint out by :meth:`~companion.mavlink_link.MavlinkLink.send_setpoint`, and, with a
    ``script`` (the supervisor's decisions of a golden trace), its HEARTBEAT and stream
    requests (:meth:`~companion.mavlink_link.MavlinkLink.service`), intents
    (:meth:`~companion.mavlink_link.MavlinkLink.request`) and commands through its
    :class:`~protocols.mavlink.commands.CommandSender`. So the golden traces pin the bytes
    this process puts on the wire, one encoder, no stand-in.

    The rover is parked at ``meta.rover_start`` (the quad-only traces carry no rover
    odometry); the rover leads, so the quad follows through the ESO and admittance.
    """

    SETPOINTS = frozenset({"SET_POSITION_TARGET_LOCAL_NED"})
    """What it produces without a script (the rest of a recording is re-sent, not compared)."""

    def __init__(self, meta: TraceMeta,
                 script: Sequence[tuple[float, Any]] | None = None) -> None:
        from companion.mavlink_link import MavlinkLink, parse_url
        self.meta = meta
        sysid, compid = meta.companion_source
        # the endpoint is never opened: open_memory() is the transport
        self.link = MavlinkLink(parse_url("udpout:127.0.0.1:14540"), sysid=sysid,
                                compid=compid, target_system=meta.autopilot_source[0],
                                rate_hz=1.0 / meta.tick_s)
        self._sent = self.link.open_memory()
        self.cache = self.link.cache
        self.core = cc.CompanionCore(cc.CoreParams(control_dt_s=meta.tick_s))
        self.scripted = script is not None
        self._pending = sorted(script or (), key=lambda a: a[0])
        x, y, yaw = meta.rover_start
        self._rover = RoverOdometry(pos_m=np.array([[x, y]]), yaw_rad=np.array([yaw]),
                                    speed_m_s=np.zeros(1))
        self.steps = 0

    def receive(self, frame: Frame, now_s: float) -> None:
        self.link.receive_bytes(frame.raw, now_s)

    def resend(self, frame: Frame) -> None:
        """Without a script: a recorded frame of ours that we do not produce, encoded (not
        sent) so that the link's sequence numbers stay in step with the recording."""
        self.link.codec.encode(frame.msg)

    def _act(self, action: Any, now_s: float) -> None:
        what = action[0]
        link = self.link
        if what == "intent":
            link.request(action[1], now_s, takeoff_alt_m=action[2])
        elif what == "command":   # sent by the service() that follows
            link.commands.submit(action[1], action[2], now_s)
        elif what == "param":
            _, name, value, ptype = action
            t = self.meta.autopilot_source
            link.send_message(link.codec.mav.param_set_encode(t[0], t[1], name, value, ptype))
        elif what == "set_mode":
            link.send_message(link.codec.mav.set_mode_encode(
                self.meta.autopilot_source[0], modes.BaseMode.CUSTOM_MODE_ENABLED, action[1]))
        else:
            raise ValueError(f"unknown script action {action!r}")

    def tick(self, now_s: float, role: int | None = roles.ROVER_LEADS) -> list[bytes]:
        """One tick of the companion's MAVLink side; the frames it sent, in order. With a
        script: the actions due, then the link's service (heartbeat, stream requests,
        commands). Then one core step and its setpoint while the window is open; ``role``: who
        leads (the arbiter's verdict for the quad in the role-swap traces), None: not
        granted, no setpoint (the runtime's gap)."""
        if self.scripted:
            while self._pending and self._pending[0][0] <= now_s + 1e-9:
                self._act(self._pending.pop(0)[1], now_s)
            self.link.service(now_s)
        t0, t1 = self.meta.setpoint_window_s
        c = self.cache
        if role is not None and t0 - 1e-9 <= now_s < t1 - 1e-9 and c.attitude is not None \
                and c.local_position is not None and c.thrust is not None:
            qx, qy = self.meta.quad_start
            tel = quad_telemetry(c.attitude, c.local_position, c.thrust.value, (qx, qy, 0.0))
            mission = np.array([[qx, qy, self.meta.mission_alt_m, 0.0, 0.0, 0.0, 0.0]])
            inp = cc.CoreInputs(quad=tel, rover=self._rover,
                                role=np.array([role]), quad_mission=mission)
            out = self.core.step(inp, now_s)
            self.steps += 1
            self.link.send_setpoint(out.quad_setpoint[0], now_s, (qx, qy, 0.0))
        sent = list(self._sent)
        self._sent.clear()
        return sent


# --- golden scripts ------------------------------------------------------------------------

NAN = math.nan
_REAL32, _INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32


def _cmd(command: int, *p: float, pad: float = 0.0) -> tuple[str, int, tuple[float, ...]]:
    return ("command", command, tuple(p) + (pad,) * (7 - len(p)))


def _interval(msg_id: int, interval_us: float) -> tuple[str, int, tuple[float, ...]]:
    return _cmd(511, float(msg_id), interval_us)


_PX4_STREAMS = [  # (msg id, interval µs; -1 = off): keep the per-tick ones, thin the rest
    (31, -1), (331, -1), (105, -1), (74, -1), (24, -1), (32, 20000), (30, 20000),
    (83, 100000), (33, 1e6), (1, 1e6), (85, 500000), (245, 500000),
]
_AP_STREAMS = [(30, 20000), (32, 20000), (83, 100000), (1, 1e6), (33, 1e6), (85, 500000),
               (105, -1), (24, -1), (147, -1)]   # the link's RAW_SENSORS / EXTENDED_STATUS extras

def _intent(intent: Intent, takeoff_alt_m: float | None = None) -> tuple[str, Intent,
                                                                       float | None]:
    return ("intent", intent, takeoff_alt_m)


# The supervisor's decisions, executed through the companion's MavlinkLink (CompanionReplica):
# "intent" -> MavlinkLink.request (its per-autopilot commands), "command" -> its
# CommandSender (one id at a time, each waits for its ACK), "param"/"set_mode" -> sent as is.
# The stream requests and the 1 Hz HEARTBEAT are the link's own (MavlinkLink.service); the
# extra SET_MESSAGE_INTERVALs thin the default streams so that the files stay small.
_PX4_SCRIPT: list[tuple[float, Any]] = [
    *[(0.02 * (i + 1), _interval(m, us)) for i, (m, us) in enumerate(_PX4_STREAMS)],
    (0.30, ("param", b"COM_DISARM_LAND", 0.5, _REAL32)),
    (0.32, ("param", b"MPC_LAND_SPEED", 1.5, _REAL32)),
    (0.40, _intent(Intent.ARM)),
    (0.60, _intent(Intent.TAKEOFF, 2.5)),
    (3.20, _intent(Intent.CONTROL_MODE)),
    (6.00, _cmd(21, pad=NAN))]

_AP_SCRIPT: list[tuple[float, Any]] = [
    *[(0.02 * (i + 1), _interval(m, us)) for i, (m, us) in enumerate(_AP_STREAMS)],
    (0.30, ("param", b"LAND_SPEED", 150.0, _INT32)),
    (0.34, _intent(Intent.CONTROL_MODE)),   # ArduCopter takes off only from GUIDED
    (0.50, _intent(Intent.ARM)),
    (0.70, _intent(Intent.TAKEOFF, 2.5)),
    (6.00, _cmd(176, 1.0, 9.0))]            # DO_SET_MODE LAND

GOLDEN: Mapping[str, tuple[TraceMeta, list[tuple[float, Any]]]] = {
    "px4_takeoff_offboard_land": (
        TraceMeta(personality="px4", seed=0, setpoint_window_s=(3.0, 6.0), mission_alt_m=3.0,
                  duration_s=9.5,
                  notes="PX4 personality: stream rates, PARAM_SET, arm, NAV_TAKEOFF "
                        "(MIS_TAKEOFF_ALT), setpoints from the companion core, OFFBOARD, "
                        "NAV_LAND, auto-disarm on the ground"),
        _PX4_SCRIPT),
    "px4_role_swap": (
        TraceMeta(personality="px4", seed=0, setpoint_window_s=(3.0, 6.0), mission_alt_m=3.0,
                  duration_s=6.5, arbiter_file="px4_role_swap.arb", role_switch_s=4.5,
                  notes="PX4 personality, the px4_takeoff_offboard_land script to 6.5 s, with "
                        "the role arbiter: Arbiter + quad Participant in the companion "
                        "(ArbiterHost), the rover's Participant over a one-tick channel; "
                        "scheduled handover quad leads -> rover leads at 4.5 s; setpoints "
                        "follow the quad participant's role (none while it holds)"),
        _PX4_SCRIPT),
    "px4_handover_packet_loss": (
        TraceMeta(personality="px4", seed=0, setpoint_window_s=(3.0, 6.0), mission_alt_m=3.0,
                  duration_s=6.5, arbiter_file="px4_handover_packet_loss.arb",
                  role_switch_s=4.5, loss=0.2, loss_seed=11,
                  notes="as px4_role_swap, with 20 % loss each way between the rover's "
                        "Participant and the Arbiter (numpy default_rng(loss_seed)); dropped "
                        "messages are recorded with delivered=0"),
        _PX4_SCRIPT),
    "ardupilot_role_swap": (
        TraceMeta(personality="ardupilot", seed=0, setpoint_window_s=(3.0, 6.0),
                  mission_alt_m=3.0, duration_s=6.5, arbiter_file="ardupilot_role_swap.arb",
                  role_switch_s=4.5,
                  notes="ArduCopter personality, the ardupilot_guided_takeoff_land script to "
                        "6.5 s (GUIDED, arm, NAV_TAKEOFF 2.5 m, setpoints 3.0-6.0 s, "
                        "DO_SET_MODE LAND at 6.0 s), with the role arbiter as in "
                        "px4_role_swap: scheduled handover quad leads -> rover leads at 4.5 s; "
                        "setpoints follow the quad participant's role (none while it holds)"),
        _AP_SCRIPT),
    "ardupilot_guided_takeoff_land": (
        TraceMeta(personality="ardupilot", seed=0, setpoint_window_s=(3.0, 6.0),
                  mission_alt_m=3.0, duration_s=9.0,
                  notes="ArduCopter personality: REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL, "
                        "PARAM_SET, DO_SET_MODE GUIDED, arm, NAV_TAKEOFF 2.5 m, setpoints from the "
                        "companion core in GUIDED, DO_SET_MODE LAND, disarm on touchdown"),
        _AP_SCRIPT),
    "rover_cmd_vel_odom": (
        TraceMeta(kind="rover", seed=0, odom_rate_hz=20.0, range_rate_hz=5.0, duration_s=2.5,
                  notes="rover: geometry_msgs/Twist cmd_vel at 10 Hz for 1.4 s (0.5 m/s, "
                        "0.3 rad/s), then silence: odom at 20 Hz, obstacle_range at 5 Hz, "
                        "cmd_vel_out every tick; the wheels stop 0.5 s after the last command"),
        [(round(0.1 * k, 9), ("cmd_vel", 0.5, 0.3)) for k in range(1, 15)]),
}
"""name -> (metadata, script): the scripted peer of each golden trace; script items are
``(t_s, action)``, executed at the first tick at or after ``t_s``."""


def record_golden(name: str
                  ) -> tuple[TraceMeta, bytes | tuple[bytes, bytes] | list[Outgoing]]:
    """Run golden script ``name``: tlog bytes for the MAVLink traces, (tlog bytes, arbiter
    record bytes) for the role-swap traces, the rover's samples for the rover trace. Same
    code, same seed ⇒ same bytes."""
    meta, script = GOLDEN[name]
    meta = dataclasses.replace(meta, recorded_by=f"python tools/make_golden_traces.py {name}",
                               script=name if meta.kind == "mavlink" else "")
    if meta.kind == "rover":
        return meta, _record_rover(meta, script)
    if meta.arbiter_file:
        rig = ArbiterRig(meta)
        tlog = _record_mavlink(meta, script, rig)
        return meta, (tlog, encode_arbiter_records(rig.records))
    return meta, _record_mavlink(meta, script)


def _record_mavlink(meta: TraceMeta, script: list[tuple[float, Any]],
                    rig: ArbiterRig | None = None) -> bytes:
    import io

    sink = io.BytesIO()
    tlog = TlogWriter(sink)
    h = SitlHarness(meta)
    comp = CompanionReplica(meta, script)
    rng = np.random.default_rng(meta.loss_seed)
    to_arbiter: list[bytes] = []   # the rover's messages delivered, taken in at the next tick

    def lost() -> bool:
        return meta.loss > 0.0 and bool(rng.random() < meta.loss)
    cls = FrameClassifier()
    n_ticks = round(meta.duration_s / meta.tick_s)
    for k in range(n_ticks + 1):
        # the companion's (and the arbiter's) clock is k·tick (the replay's clock), not the
        # host's accumulated sum, so the replay reproduces its decisions bit for bit
        t = k * meta.tick_s
        t_us = h.t_ns // 1000

        def out(raws: list[bytes], t_us: int = t_us, t: float = t) -> None:
            for raw in raws:
                tlog.write(t_us, raw)
                fr = cls.decode_frame(raw)
                assert isinstance(fr, Frame)
                comp.receive(fr, t)

        out(h.tick_out())
        role: int | None = roles.ROVER_LEADS
        to_rover: list[bytes] = []
        if rig is not None:   # the companion answers, services its arbiter, then the rover
            role, replies = rig.companion_tick(t, t_us, to_arbiter)
            to_arbiter = []
            for b in replies:
                ok = not lost()
                rig.records.append(ArbiterRecord(t_us, ARB_TO_ROVER, ok, b))
                if ok:
                    to_rover.append(b)
        # the companion's whole tick, then each frame to the SITL and its replies back (in
        # the tlog after that frame: the replay feeds them after the companion's tick)
        for raw in comp.tick(t, role):
            tlog.write(t_us, raw)
            fr = cls.decode_frame(raw)
            assert isinstance(fr, Frame)
            out(h.receive(fr))
        if rig is not None:
            for b in rig.rover_tick(t, to_rover):
                ok = not lost()
                rig.records.append(ArbiterRecord(t_us, ARB_FROM_ROVER, ok, b))
                if ok:
                    to_arbiter.append(b)
        if k < n_ticks:
            h.advance()
    return sink.getvalue()


# --- the arbiter exchange of the role-swap traces ---------------------------------------------

ARB_MAGIC = b"SKYARB1\n"
"""First 8 bytes of an arbiter byte-record file (``.arb``)."""
_ARB_REC = struct.Struct(">QBBH")
ARB_FROM_ROVER, ARB_TO_ROVER, ARB_FROM_QUAD, ARB_TO_QUAD = 0, 1, 2, 3
ARB_STREAMS: Mapping[int, str] = {ARB_FROM_ROVER: "rover->arbiter",
                                  ARB_TO_ROVER: "arbiter->rover",
                                  ARB_FROM_QUAD: "quad->arbiter", ARB_TO_QUAD: "arbiter->quad"}


@dataclasses.dataclass(frozen=True)
class ArbiterRecord:
    """One arbiter message as it left its sender: ``.arb`` file = :data:`ARB_MAGIC`, then per
    record ``>QBBH`` (Unix time [µs], stream, delivered 0/1, length) and the frame
    (:func:`protocols.arbiter.encode`). Streams: :data:`ARB_STREAMS`; ``delivered`` is 0 when
    the lossy channel dropped it (rover streams only; the quad's are in-process)."""

    t_us: int
    stream: int
    delivered: bool
    payload: bytes


def encode_arbiter_records(records: Sequence[ArbiterRecord]) -> bytes:
    out = bytearray(ARB_MAGIC)
    for r in records:
        out += _ARB_REC.pack(r.t_us, r.stream, int(r.delivered), len(r.payload)) + r.payload
    return bytes(out)


def decode_arbiter_records(data: bytes) -> list[ArbiterRecord]:
    if not data.startswith(ARB_MAGIC):
        raise ValueError("not an arbiter record file (magic)")
    out, off = [], len(ARB_MAGIC)
    while off < len(data):
        if off + _ARB_REC.size > len(data):
            raise ValueError(f"truncated arbiter record at byte {off}")
        t_us, stream, ok, n = _ARB_REC.unpack_from(data, off)
        off += _ARB_REC.size
        if stream not in ARB_STREAMS or ok > 1 or off + n > len(data):
            raise ValueError(f"bad arbiter record at byte {off - _ARB_REC.size}")
        out.append(ArbiterRecord(t_us, stream, bool(ok), bytes(data[off:off + n])))
        off += n
    return out


def observe_arbiter(r: ArbiterRecord) -> pt.Observed:
    """An arbiter record for :func:`protocols.traces.compare`: kind ``"<stream> <Message>"``,
    every field of the decoded message (enums by name)."""
    msg = arb.decode(r.payload)
    fields = []
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        fields.append((f.name, v.name if isinstance(v, enum.Enum) else v))
    return pt.Observed(r.t_us * 1000, f"{ARB_STREAMS[r.stream]} {type(msg).__name__}",
                       r.payload, tuple(fields))


class _TappedParticipant(arb.Participant):
    """The quad's participant, recording what it exchanges with the in-process arbiter."""

    def __init__(self, rig: ArbiterRig, params: arb.ArbiterParams) -> None:
        super().__init__(arb.Side.QUAD, params)
        self._rig = rig

    def next_messages(self, now: float) -> list[arb.Message]:
        msgs = super().next_messages(now)
        for m in msgs:
            self._rig.records.append(ArbiterRecord(self._rig.t_us, ARB_FROM_QUAD, True,
                                                   arb.encode(m)))
        return msgs

    def receive(self, msg: arb.Message | arb.EpochTag, now: float) -> None:
        self._rig.records.append(ArbiterRecord(self._rig.t_us, ARB_TO_QUAD, True,
                                               arb.encode(msg)))
        super().receive(msg, now)


def role_swap_scenario(meta: TraceMeta) -> Any:
    """The scenario the companion's :class:`~companion.arbiter_link.ArbiterHost` runs: quad
    first, one scheduled switch at ``meta.role_switch_s`` (only its roles matter here)."""
    from companion import scenario as scn

    circle = {"kind": "circle", "center_m": [0.0, 0.0], "radius_m": 1.0, "period_s": 20.0,
              "phase_rad": 0.0}
    return scn.from_mapping({
        "name": "golden-role-swap", "duration_s": meta.duration_s,
        "quad_altitude_m": meta.mission_alt_m, "quad_path": circle, "rover_path": circle,
        "roles": {"trigger": "schedule", "initial": "quad",
                  "switch_times_s": [meta.role_switch_s]}})


class ArbiterRig:
    """The arbiter exchange on the manual clock: the companion's
    :class:`~companion.arbiter_link.ArbiterHost` (Arbiter + the quad's Participant, its
    messages tapped) and :class:`~companion.arbiter_link.ArbiterRoles`, and the rover's
    :class:`~protocols.arbiter.Participant`, exchanging bytes. Both run on the simulated
    clock (the companion's ArbiterHost runs on the autopilot's clock, which is the simulated
    clock in lockstep). Mission time = simulated time. The rover side is the bare
    Participant (the rover stays parked: the quad-side traces carry no rover odometry)."""

    def __init__(self, meta: TraceMeta) -> None:
        from companion.arbiter_link import ArbiterHost, ArbiterRoles
        from companion.mission import Mission

        self.records: list[ArbiterRecord] = []
        self.t_us = 0
        self._now = 0.0
        self.host = ArbiterHost(Mission(role_swap_scenario(meta)))
        self.host.quad = _TappedParticipant(self, self.host.params)
        self.roles = ArbiterRoles(self.host, None, lambda: self._now)
        self.rover = arb.Participant(arb.Side.ROVER, self.host.params)
        self.role_log: list[tuple[float, int | None, arb.Role]] = []
        """(t, quad's role code, rover's role) per tick."""

    def companion_tick(self, t: float, t_us: int, requests: Sequence[bytes]
                       ) -> tuple[int | None, list[bytes]]:
        """The rover's messages received since the last tick, answered; then the
        companion's tick (schedule, deadlines, the quad's poll). Returns (the quad's role
        code, the replies to the rover)."""
        self._now, self.t_us = t, t_us
        replies: list[bytes] = []
        for q in requests:
            replies += self.host.answer(q, t)
        return self.roles.role(t, None), replies

    def rover_tick(self, t: float, replies: Sequence[bytes]) -> list[bytes]:
        """The rover's tick: replies received, deadlines, what it sends (before sending)."""
        for b in replies:
            self.rover.receive_bytes(b, t)
        self.rover.handle_deadline(t)
        out = self.rover.bytes_to_send(t)
        self.role_log.append((t, arbiter_role_code(self.host.role(t)), self.rover.role(t)))
        return out


def arbiter_role_code(role: arb.Role) -> int | None:
    from companion.arbiter_link import ROLE_OF
    return ROLE_OF[role]


def _record_rover(meta: TraceMeta, script: list[tuple[float, Any]]) -> list[Outgoing]:
    h = RoverHarness(meta)
    pending = sorted(script, key=lambda a: a[0])
    samples: list[Outgoing] = []
    for k in range(round(meta.duration_s / meta.tick_s) + 1):
        cmds = []
        while pending and pending[0][0] <= h.t_s + 1e-9:
            _, (_, v, w) = pending.pop(0)
            cmds.append(ros2.encode_twist(ros2.TwistCmd.planar(v, w)))
        samples += h.tick(cmds)
        if k < round(meta.duration_s / meta.tick_s):
            h.advance()
    return samples


def write_golden(name: str, directory: Path) -> Path:
    """Record golden trace ``name`` into ``directory`` (replacing it); returns its path."""
    import shutil

    meta, data = record_golden(name)
    directory.mkdir(parents=True, exist_ok=True)
    if isinstance(data, tuple):
        path = directory / f"{name}.tlog"
        path.write_bytes(data[0])
        (directory / meta.arbiter_file).write_bytes(data[1])
    elif isinstance(data, bytes):
        path = directory / f"{name}.tlog"
        path.write_bytes(data)
    else:
        path = directory / name
        if path.exists():
            shutil.rmtree(path)
        rec = BagRecorder(path)
        rec.open()
        try:
            for o in data:
                rec.write(o)
        finally:
            rec.close()
    (directory / f"{name}.meta.json").write_text(meta.to_json())
    return path


# --- replay --------------------------------------------------------------------------------

@dataclasses.dataclass
class ReplayResult:
    diff: pt.TraceDiff
    against: Against
    produced: list[pt.Observed]
    expected: list[pt.Observed]
    skipped: Counter[str]
    """Recorded outbound messages the replayed side does not produce (not compared)."""
    inbound: int
    """Inbound messages fed."""

    def report(self, max_lines: int = 20) -> str:
        head = f"replay against {self.against}: fed {self.inbound} inbound message(s)"
        if self.skipped:
            head += ("; not compared (not produced by the replayed side): "
                     + ", ".join(f"{k}×{n}" for k, n in sorted(self.skipped.items())))
        return head + "\n" + self.diff.report(max_lines)


def _decode_ros(typename: str, cdr: bytes) -> dict[str, Any]:
    dec: Mapping[str, Callable[[bytes], Any]] = {
        ros2.ODOMETRY: ros2.decode_odometry, ros2.RANGE: ros2.decode_range,
        ros2.TWIST: ros2.decode_twist, ros2.TWIST_STAMPED: ros2.decode_twist_stamped}
    fn = dec.get(typename)
    if fn is None:
        return {}
    out: dict[str, Any] = {}

    def flat(prefix: str, v: Any) -> None:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            for f in dataclasses.fields(v):
                flat(f"{prefix}{f.name}.", getattr(v, f.name))
        else:
            out[prefix[:-1]] = v
    flat("", fn(cdr))
    return out


def _frames_of(raws: Sequence[bytes], t_ns: int, cls: FrameClassifier) -> list[pt.Observed]:
    out = []
    for raw in raws:
        fr = cls.decode_frame(raw)
        assert isinstance(fr, Frame), "the SITL encoded an undecodable frame"
        out.append(pt.observe_frame(t_ns, fr))
    return out


def replay_sitl(records: Sequence[pt.TraceRecord], meta: TraceMeta
                ) -> tuple[list[pt.Observed], list[pt.Observed], int, SitlHarness]:
    """Feed every frame not from the autopilot into a fresh SITL (frames stamped before the
    next tick are received during the current one, as the serve loop does); return
    (recorded autopilot frames, produced frames, inbound count, the harness)."""
    h = SitlHarness(meta)
    cls = FrameClassifier()
    src = meta.autopilot_source
    frames = [r for r in records if r.is_frame]
    inbound = [r for r in frames if r.source != src]
    expected = [pt.observe_record(r) for r in frames if r.source == src]
    end_ns = max((r.t_ns for r in frames), default=meta.epoch_ns)
    tick_ns = round(meta.tick_s * 1e9)
    produced: list[pt.Observed] = []
    i = 0
    while True:
        t_ns = h.t_ns
        produced += _frames_of(h.tick_out(), t_ns, cls)
        while i < len(inbound) and inbound[i].t_ns < t_ns + tick_ns:
            item = inbound[i].item
            assert isinstance(item, Frame)
            produced += _frames_of(h.receive(item), t_ns, cls)
            i += 1
        if t_ns >= end_ns and i >= len(inbound):
            break
        h.advance()
    return expected, produced, len(inbound), h


def replay(trace: Trace, against: Against = "sitl", *, float_tol: float = 0.0,
           meta: TraceMeta | None = None) -> ReplayResult:
    """Replay ``trace`` against the SITL or the companion and compare (module docstring)."""
    meta = meta or trace.meta or guess_meta(trace.records)
    skipped: Counter[str] = Counter()
    if meta.kind == "rover":
        if against != "sitl":
            raise ValueError("a rover trace replays against the SITL rover only (the "
                             "companion's rover side is in companion/rover_link.py, not "
                             "replayable yet)")
        expected, produced, n_in = _replay_rover(trace.records, meta)
        diff = pt.compare(expected, produced, float_tol=float_tol)
        return ReplayResult(diff, against, produced, expected, skipped, n_in)
    if meta.arbiter_file:
        if trace.arbiter is None:
            raise ValueError(f"{trace.path}: role-swap trace without its {meta.arbiter_file}")
        expected, produced, n_in, skipped = _replay_role_swap(trace, meta, against)
    elif against == "sitl":
        expected, produced, n_in, _ = replay_sitl(trace.records, meta)
    else:
        expected, produced, n_in, skipped = _replay_companion(trace, meta)
    diff = pt.compare(expected, produced, float_tol=float_tol)
    return ReplayResult(diff, against, produced, expected, skipped, n_in)


def _by_time(obs: Sequence[pt.Observed]) -> list[pt.Observed]:
    # within one tick the MAVLink and arbiter sides interleave differently in the recorder
    # and the replay: compare in (time, kind) order (stable, so each kind keeps its order)
    return sorted(obs, key=lambda o: (o.t_ns, o.kind))


def _replay_role_swap(trace: Trace, meta: TraceMeta, against: Against
                      ) -> tuple[list[pt.Observed], list[pt.Observed], int, Counter[str]]:
    """A role-swap trace. ``sitl``: the MAVLink side against the SITL, plus the rover's
    Participant fed the replies that got through (at their tick) against its recorded
    messages. ``companion``: the companion replica with the ArbiterHost, fed the autopilot's
    frames and the rover's messages that got through (at the tick after they were sent),
    against its recorded setpoints and every arbiter message of the companion process (to
    the rover, and the in-process quad exchange)."""
    assert trace.arbiter is not None
    recs = trace.arbiter
    skipped: Counter[str] = Counter()
    if against == "sitl":
        expected, produced, n_in, _ = replay_sitl(trace.records, meta)
        rig = ArbiterRig(meta)
        delivered = [r for r in recs if r.stream == ARB_TO_ROVER and r.delivered]
        end_us = max((r.t_us for r in recs), default=meta.epoch_us)
        tick_us = round(meta.tick_s * 1e6)
        i, k = 0, 0
        while True:
            t_us = meta.epoch_us + k * tick_us
            got = []
            while i < len(delivered) and delivered[i].t_us <= t_us:
                got.append(delivered[i].payload)
                i += 1
            n_in += len(got)
            produced += [observe_arbiter(ArbiterRecord(t_us, ARB_FROM_ROVER, True, b))
                         for b in rig.rover_tick(k * meta.tick_s, got)]
            if t_us >= end_us:
                break
            k += 1
        expected += [observe_arbiter(r) for r in recs if r.stream == ARB_FROM_ROVER]
        skipped.update(observe_arbiter(r).kind for r in recs if r.stream != ARB_FROM_ROVER)
        return _by_time(expected), _by_time(produced), n_in, skipped
    return _replay_companion(trace, meta, ArbiterRig(meta))


def _replay_companion(trace: Trace, meta: TraceMeta, rig: ArbiterRig | None = None
                      ) -> tuple[list[pt.Observed], list[pt.Observed], int, Counter[str]]:
    """The companion replica (with the trace's golden script: every frame of the companion
    compared; without: its setpoints, the rest re-sent as recorded so that the sequence
    numbers stay in step), fed the autopilot's frames on the manual clock. Within a tick the
    autopilot's frames recorded before the companion's first are its streams (fed before
    the companion's tick), those after are its replies (fed after), as in the recorder.
    With ``rig`` (role-swap traces): the ArbiterHost too, fed the rover's messages that got
    through at the tick after they were sent, its messages compared as well."""
    script = GOLDEN[meta.script][1] if meta.script else None
    rep = CompanionReplica(meta, script)
    cls = FrameClassifier()
    frames = [r for r in trace.records if r.is_frame]
    ap_src, our_src = meta.autopilot_source, meta.companion_source
    ours = [r for r in frames if r.source == our_src]
    produces = {r.kind for r in ours} if rep.scripted else rep.SETPOINTS
    expected = [pt.observe_record(r) for r in ours if r.kind in produces]
    skipped = Counter(r.kind for r in ours if r.kind not in produces)
    recs = trace.arbiter or []
    if rig is not None:
        expected += [observe_arbiter(r) for r in recs if r.stream != ARB_FROM_ROVER]
    requests = [r for r in recs if r.stream == ARB_FROM_ROVER and r.delivered]
    end_ns = max([r.t_ns for r in frames] + [r.t_us * 1000 for r in recs],
                 default=meta.epoch_ns)
    tick_ns = round(meta.tick_s * 1e9)
    produced: list[pt.Observed] = []
    i, q, k, n_in = 0, 0, 0, 0
    while True:
        t_ns = meta.epoch_ns + k * tick_ns
        t_s = k * meta.tick_s
        j = i
        while j < len(frames) and frames[j].t_ns < t_ns + tick_ns:
            j += 1
        now = frames[i:j]
        i = j
        split = next((n for n, r in enumerate(now) if r.source == our_src), len(now))
        for r in now[:split]:
            if r.source == ap_src:
                assert isinstance(r.item, Frame)
                rep.receive(r.item, t_s)
                n_in += 1
        role: int | None = roles.ROVER_LEADS
        if rig is not None:
            got = []
            while q < len(requests) and requests[q].t_us * 1000 < t_ns:
                got.append(requests[q].payload)
                q += 1
            n_in += len(got)
            mark = len(rig.records)
            role, replies = rig.companion_tick(t_s, t_ns // 1000, got)
            produced += [observe_arbiter(r) for r in rig.records[mark:]]
            produced += [observe_arbiter(ArbiterRecord(t_ns // 1000, ARB_TO_ROVER, True, b))
                         for b in replies]
        if not rep.scripted:
            for r in now:
                if r.source == our_src and r.kind not in produces:
                    assert isinstance(r.item, Frame)
                    rep.resend(r.item)
        produced += _frames_of(rep.tick(t_s, role), t_ns, cls)
        for r in now[split:]:
            if r.source == ap_src:
                assert isinstance(r.item, Frame)
                rep.receive(r.item, t_s)
                n_in += 1
        if t_ns >= end_ns:
            break
        k += 1
    if rig is not None:
        return _by_time(expected), _by_time(produced), n_in, skipped
    return expected, produced, n_in, skipped


def _replay_rover(records: Sequence[pt.TraceRecord], meta: TraceMeta
                  ) -> tuple[list[pt.Observed], list[pt.Observed], int]:
    h = RoverHarness(meta)
    topic = h.cmd_vel_topic
    inbound = [r for r in records if r.channel == topic]
    end_ns = max((r.t_ns for r in records), default=meta.epoch_ns)
    tick_ns = round(meta.tick_s * 1e9)
    produced: list[pt.Observed] = []
    i = 0
    while True:
        t_ns = h.t_ns
        cmds = []
        while i < len(inbound) and inbound[i].t_ns < t_ns + tick_ns:
            cmds.append(inbound[i].payload)
            i += 1
        for o in h.tick(cmds):
            produced.append(pt.observe_record(
                pt.TraceRecord(o.stamp_ns, o.ros_name, o.typename, o.payload), _decode_ros))
        if t_ns >= end_ns and i >= len(inbound):
            break
        h.advance()
    # Accepted cmd_vel samples are part of the recorded bag too (BagRecorder), so the whole
    # bag is the expected side; within one stamp the reader's topic order is not the
    # writer's, so both sides are put in (stamp, topic) order.
    expected = [pt.observe_record(r, _decode_ros) for r in records]
    def key(o: pt.Observed) -> tuple[int, str]:
        return (o.t_ns, o.kind)
    return sorted(expected, key=key), sorted(produced, key=key), len(inbound)


# --- conformance against a real ArduCopter log -----------------------------------------------

REAL_GCS_SYSID = 255
"""The ground side of ``ardupilot_copter_sitl_guided_arm.tlog`` (SOURCES.md): MAVProxy and a
pymavlink script, sysid 255 (compids 0, 190, 230)."""

KNOWN_DIFFERENCES: Mapping[str, str] = {
    "vehicle message types": "The SITL sends the common-dialect messages a companion uses "
    "(§2.6/§3.5 subset); ArduPilot's own (AHRS*, SIMSTATE, HWSTATUS, MEMINFO, EKF_STATUS_REPORT, "
    "…) and sensor detail (RAW_IMU, SCALED_*, RC_CHANNELS, SERVO_OUTPUT_RAW, …) are not "
    "emulated. No client we test needs them.",
    "HEARTBEAT system_status changes": "The real vehicle reports ACTIVE(4) for ~2 s while it "
    "boots, then STANDBY(3); the SITL is ready at t = 0 and starts in STANDBY.",
    "MISSION_REQUEST_LIST → MISSION_COUNT": "No mission protocol in the SITL (silently "
    "ignored); MAVProxy retries and carries on. Bigger than a one-line fix: listed in "
    "docs/traces.md as left to do.",
    "FILE_TRANSFER_PROTOCOL replies": "No MAVLink FTP in the SITL; MAVProxy falls back to "
    "PARAM_REQUEST_LIST, which the SITL answers. Not a one-line fix: listed.",
    "PARAM_REQUEST_LIST → PARAM_VALUE count": "The SITL has its ~20 parameters, ArduPilot ~1300.",
    "TIMESYNC sent by the vehicle": "ArduPilot initiates TIMESYNC; the SITL only answers one.",
    "SYS_STATUS PREARM_CHECK (present, healthy) changes": "Real: healthy in STABILIZE at "
    "6.4 s, unhealthy again after the switch to GUIDED (7.4 s: 'PreArm: GPS: waiting for "
    "home'), healthy once the EKF uses GPS (42.4 s). The SITL's position estimate exists "
    "from t = 0, so it is armable in GUIDED at once.",
}
"""Aspects where the SITL is known to differ from the real log, with the reason. A difference
not listed here fails ``tests/test_traces.py``."""


@dataclasses.dataclass(frozen=True)
class ConformanceRow:
    aspect: str
    real: str
    sitl: str

    @property
    def same(self) -> bool:
        return self.real == self.sitl


def conformance(trace: Trace, *, until_s: float = 70.0, tick_s: float = 0.02
                ) -> list[ConformanceRow]:
    """Drive the SITL's ArduPilot personality with the GCS side (sysid 255) of a real
    ArduCopter log for its first ``until_s`` seconds and compare what the vehicle (1:1)
    answered with what the SITL answers."""
    meta = dataclasses.replace(guess_meta(trace.records), personality="ardupilot",
                               tick_s=tick_s, truth_rate_hz=0.0)
    ap = meta.autopilot_source
    t0 = meta.epoch_ns
    recs = [r for r in trace.records if r.is_frame and r.source is not None
            and 0 <= r.t_ns - t0 <= until_s * 1e9
            and (r.source == ap or r.source[0] == REAL_GCS_SYSID)]
    real, sitl, _, _ = replay_sitl(recs, meta)
    return _conformance_rows(real, sitl, t0)


def _msgs(obs: Sequence[pt.Observed], kind: str) -> list[tuple[float, dict[str, Any]]]:
    return [(o.t_ns, dict(o.fields)) for o in obs if o.kind == kind]


def _transitions(values: Sequence[Any]) -> list[Any]:
    out: list[Any] = []
    for v in values:
        if not out or out[-1] != v:
            out.append(v)
    return out


def _side_summary(obs: Sequence[pt.Observed], t0: int) -> dict[str, str]:
    hb = _msgs(obs, "HEARTBEAT")
    acks = _msgs(obs, "COMMAND_ACK")
    texts = [(t, f["text"]) for t, f in _msgs(obs, "STATUSTEXT")]
    s: dict[str, str] = {}
    kinds = sorted({o.kind for o in obs})
    s["vehicle message types"] = ", ".join(kinds)
    s["COMMAND_ACK (command, result) in order"] = str(
        [(f["command"], f["result"]) for _, f in acks])
    s["COMMAND_ACK addressed to the sender"] = str(sorted(
        {(f["target_system"], f["target_component"]) for _, f in acks}))
    s["HEARTBEAT (base_mode, custom_mode) changes"] = str(
        _transitions([(f["base_mode"], f["custom_mode"]) for _, f in hb]))
    s["HEARTBEAT system_status changes"] = str(_transitions([f["system_status"] for _, f in hb]))
    s["HEARTBEAT type, autopilot, mavlink_version"] = str(sorted(
        {(f["type"], f["autopilot"], f["mavlink_version"]) for _, f in hb}))
    # Latency of the first HEARTBEAT showing GUIDED after the SET_MODE ACK (command 11).
    set_mode_ack = [t for t, f in acks if f["command"] == 11 and f["result"] == 0]
    if set_mode_ack:
        t_hb = [t for t, f in hb if f["custom_mode"] == 4 and t >= set_mode_ack[0]]
        dt_ms = (t_hb[0] - set_mode_ack[0]) / 1e6 if t_hb else math.inf
        s["HEARTBEAT with the new mode after the SET_MODE ACK"] = (
            "within 20 ms" if dt_ms <= 20 else f"{dt_ms:.0f} ms")
    arm_ack = [t for t, f in acks if f["command"] == 400 and f["result"] == 0]
    if arm_ack:
        armed = [t for t, f in hb if t >= arm_ack[0] and f["base_mode"] & 128]
        disarmed = [t for t, f in hb if armed and t > armed[0] and not f["base_mode"] & 128]
        s["AUTO-disarm delay after arming [s]"] = (
            f"{round((disarmed[0] - arm_ack[0]) / 1e9)}" if disarmed else "none")
        window = [x for t, x in texts if arm_ack[0] <= t]
        s["STATUSTEXT on arm / auto-disarm"] = str(window[:3])
    s["MISSION_REQUEST_LIST → MISSION_COUNT"] = str(len(_msgs(obs, "MISSION_COUNT")))
    s["FILE_TRANSFER_PROTOCOL replies"] = str(len(_msgs(obs, "FILE_TRANSFER_PROTOCOL")))
    pv = _msgs(obs, "PARAM_VALUE")
    s["PARAM_REQUEST_LIST → PARAM_VALUE count"] = str(pv[0][1]["param_count"] if pv else 0)
    s["AUTOPILOT_VERSION on REQUEST_MESSAGE(148)"] = str(len(_msgs(obs, "AUTOPILOT_VERSION")))
    s["TIMESYNC sent by the vehicle"] = str(len(_msgs(obs, "TIMESYNC")))
    prearm = 0x10000000
    s["SYS_STATUS PREARM_CHECK (present, healthy) changes"] = str(_transitions(
        [(bool(f["onboard_control_sensors_present"] & prearm),
          bool(f["onboard_control_sensors_health"] & prearm))
         for _, f in _msgs(obs, "SYS_STATUS")]))
    return s


def _conformance_rows(real: Sequence[pt.Observed], sitl: Sequence[pt.Observed], t0: int
                      ) -> list[ConformanceRow]:
    r, s = _side_summary(real, t0), _side_summary(sitl, t0)
    rows = []
    for aspect in r:
        rv, sv = r[aspect], s.get(aspect, "—")
        if aspect == "vehicle message types":
            rk, sk = set(rv.split(", ")), set(sv.split(", "))
            rv = f"{len(rk)} types; not in SITL: {', '.join(sorted(rk - sk))}"
            sv = f"{len(sk)} types; not in real: {', '.join(sorted(sk - rk)) or '—'}"
        rows.append(ConformanceRow(aspect, rv, sv))
    return rows


def conformance_markdown(rows: Sequence[ConformanceRow]) -> str:
    lines = ["| aspect | real ArduCopter 4.3.0-dev SITL | skyleash SITL (ardupilot) | verdict |",
             "| --- | --- | --- | --- |"]
    for row in rows:
        why = KNOWN_DIFFERENCES.get(row.aspect, "")
        verdict = "same" if row.same else (f"differs: {why}" if why else "DIFFERS (unexplained)")
        lines.append(f"| {row.aspect} | {row.real} | {row.sitl} | {verdict} |")
    return "\n".join(lines)


__all__ = [
    "ARB_MAGIC",
    "ARB_STREAMS",
    "GOLDEN",
    "GOLDEN_EPOCH_US",
    "KNOWN_DIFFERENCES",
    "ArbiterRecord",
    "ArbiterRig",
    "CompanionReplica",
    "ConformanceRow",
    "ReplayResult",
    "RoverHarness",
    "SitlHarness",
    "Trace",
    "TraceMeta",
    "conformance",
    "conformance_markdown",
    "decode_arbiter_records",
    "encode_arbiter_records",
    "guess_meta",
    "load_trace",
    "meta_path",
    "observe_arbiter",
    "read_bag",
    "read_tlog",
    "record_golden",
    "replay",
    "replay_sitl",
    "write_golden",
]
