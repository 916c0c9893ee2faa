"""The semantic gate (protocols/gate.py) and where it is wired in (issue 9 item 2).

Oracles: an independent re-statement of the envelope (``_oracle_*``: numpy, written from the
field list, not from the gate's code); the wire (real MAVLink frames through
:class:`protocols.mavlink.codec.Codec`, real CDR through :mod:`protocols.ros2`); the SITL's
flight modes (what reaches ``external_setpoint`` is what the autopilot acts on) and the rover's
wheels (what ``ingest_cmd_vel`` takes).
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import os
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from protocols import gate, ros2
from protocols.gate import Envelope, GateCounters, Kind
from protocols.mavlink.codec import BadFrame, BadReason, Codec, Frame, FrameClassifier, FrameScanner

ENV = Envelope()
NAN, INF = math.nan, math.inf
_MAV = mavlink.MAVLink(None, 1, 191)
POS_VEL_YAW = 2496     # what the companion sends
FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")


def sp_msg(mask=POS_VEL_YAW, frame=1, pos=(1.0, 2.0, -6.0), vel=(0.0, 0.0, 0.0),
           acc=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    return _MAV.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *pos, *vel, *acc,
                                                     yaw, yaw_rate)


def kind(r: gate.Refusal | None) -> str | None:
    return None if r is None else r.kind.value


# --- one unit test per refusal kind ------------------------------------------------------

@pytest.mark.timeout(10)
@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("bad", [NAN, INF, -INF])
def test_non_finite_in_any_used_field(field, bad):
    kw = dict(pos=[1.0, 2.0, -6.0], vel=[0.0] * 3, acc=[0.0] * 3, yaw=0.0, yaw_rate=0.0)
    i = FIELDS.index(field)
    if i < 3:
        kw["pos"][i] = bad
    elif i < 6:
        kw["vel"][i - 3] = bad
    elif i < 9:
        kw["acc"][i - 6] = bad
    else:
        kw[field] = bad
    used_all = 0                                             # every field used
    assert kind(gate.check_setpoint_msg(ENV, sp_msg(mask=used_all, **kw))) == "non_finite"
    ignore_bit = (1 << i) if i < 9 else (1024 if field == "yaw" else 2048)
    # the same value in an ignored field is not looked at
    assert gate.check_setpoint_msg(ENV, sp_msg(mask=ignore_bit, **kw)) is None


@pytest.mark.timeout(10)
@pytest.mark.parametrize("kw,want", [
    (dict(pos=(100.5, 0.0, -6.0)), "geofence"),              # radius 100 m
    (dict(pos=(70.8, 70.8, -6.0)), "geofence"),
    (dict(pos=(99.0, 0.0, -6.0)), None),
    (dict(pos=(0.0, 0.0, -50.5)), "geofence"),               # ceiling 50 m
    (dict(pos=(0.0, 0.0, 0.6)), "geofence"),                 # floor -0.5 m
    (dict(pos=(0.0, 0.0, 0.4)), None),
    (dict(vel=(9.0, 8.1, 0.0)), "speed"),                     # |v_h| 12.1 > 12 m/s
    (dict(vel=(0.0, 0.0, -3.1)), "speed"),                    # climb 3.1 > 3 m/s
    (dict(vel=(0.0, 0.0, 1.6)), "speed"),                     # descent 1.6 > 1.5 m/s
    (dict(vel=(0.0, 0.0, 1.4)), None),
    (dict(mask=3135, acc=(3.0, 3.0, 3.0)), "accel"),          # |a| 5.2 > 5 m/s²
    (dict(mask=3135, acc=(2.0, 2.0, 2.0)), None),
    (dict(mask=0, yaw_rate=3.6), "yaw_rate"),                 # > 200 °/s
    (dict(mask=0, yaw_rate=-3.4), None),
    (dict(mask=4095), "bad_mask"),                            # nothing to fly
    (dict(mask=POS_VEL_YAW | 512), "bad_mask"),               # FORCE_SET
    (dict(mask=POS_VEL_YAW | 4096), "bad_mask"),              # fixed-wing bits
    (dict(frame=8), "bad_mask"),                              # BODY_NED: receiver resolves
])
def test_setpoint_kinds(kw, want):
    assert kind(gate.check_setpoint_msg(ENV, sp_msg(**kw))) == want


@pytest.mark.timeout(10)
def test_tether_bound_and_box():
    sp = sp_msg(pos=(3.0, 4.0, -6.2))
    assert gate.check_setpoint_msg(ENV, sp, rover_ned_m=(0.0, 0.0)) is None     # 8.3 m
    assert kind(gate.check_setpoint_msg(ENV, sp, rover_ned_m=(-3.0, 0.0))) == "tether"
    assert gate.check_setpoint_msg(ENV, sp, rover_ned_m=(NAN, 0.0)) is None     # unknown
    box = Envelope(geofence_box_ned_m=(-1.0, 80.0, -5.0, 5.0))
    assert gate.check_setpoint_msg(box, sp) is None
    assert kind(gate.check_setpoint_msg(box, sp_msg(pos=(3.0, 6.0, -6.0)))) == "geofence"
    assert kind(gate.check_setpoint_msg(box, sp_msg(pos=(-2.0, 0.0, -6.0)))) == "geofence"


@pytest.mark.timeout(10)
@pytest.mark.parametrize("lin,ang,want", [
    ((0.5, 0.0, 0.0), (0.0, 0.0, 0.3), None),
    ((NAN, 0.0, 0.0), (0.0, 0.0, 0.0), "non_finite"),
    ((0.0, 0.0, 0.0), (0.0, INF, 0.0), "non_finite"),
    ((2.1, 0.0, 0.0), (0.0, 0.0, 0.0), "speed"),
    ((-2.1, 0.0, 0.0), (0.0, 0.0, 0.0), "speed"),
    ((0.0, 0.0, 0.0), (0.0, 0.0, -10.5), "yaw_rate"),
    ((0.0, 0.1, 0.0), (0.0, 0.0, 0.0), "bad_mask"),
    ((0.0, 0.0, 0.0), (0.2, 0.0, 0.0), "bad_mask"),
])
def test_twist_kinds(lin, ang, want):
    assert kind(gate.check_twist(ENV, lin, ang)) == want
    if want == "bad_mask":                                    # the SITL rover ignores those
        assert gate.check_twist(ENV, lin, ang, planar=False) is None


@pytest.mark.timeout(10)
def test_whitelists():
    assert gate.check_outgoing(sp_msg()) is None
    assert gate.check_outgoing(_MAV.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)) \
        is None
    reboot = _MAV.command_long_encode(1, 1, 246, 0, 1, 0, 0, 0, 0, 0, 0)
    assert kind(gate.check_outgoing(reboot)) == "not_whitelisted"
    mission = _MAV.mission_count_encode(1, 1, 3, 0)
    assert kind(gate.check_outgoing(mission)) == "not_whitelisted"
    assert kind(gate.check_message_type("UNKNOWN_77777", gate.SITL_RX)) == "unknown_id"
    assert kind(gate.check_message_type("MISSION_COUNT", gate.SITL_RX)) == "not_whitelisted"


@pytest.mark.timeout(10)
def test_sitl_whitelist_is_exactly_its_handlers():
    from sitl.mavlink_autopilot import MavlinkAutopilot
    handlers = {n[len("_on_"):].upper() for n in dir(MavlinkAutopilot) if n.startswith("_on_")}
    assert handlers == gate.SITL_RX


@pytest.mark.timeout(10)
def test_envelope_validation_and_overrides(tmp_path):
    from companion import mission as mi
    from companion.core import core as cc
    with pytest.raises(ValueError):
        Envelope(max_tether_m=0.0)
    with pytest.raises(ValueError):
        Envelope(geofence_radius_m=NAN)
    with pytest.raises(ValueError):
        Envelope(min_alt_m=60.0)
    with pytest.raises(ValueError):
        Envelope(geofence_box_ned_m=(1.0, 0.0, -1.0, 1.0))
    env = gate.envelope_from_overrides({"gate.max_tether_m": 12, "admittance.mass_kg": 5.0,
                                        "gate.geofence_box_ned_m": [0, 80, -5, 5]}.items())
    assert env.max_tether_m == 12.0 and env.geofence_box_ned_m == (0.0, 80.0, -5.0, 5.0)
    with pytest.raises(ValueError, match="unknown gate parameter"):
        gate.envelope_from_overrides([("gate.nope", 1.0)])
    # the companion's --params FILE.toml with a [gate] table
    f = tmp_path / "p.toml"
    f.write_text("[gate]\nmax_tether_m = 7.5\ngeofence_radius_m = 30\n"
                 "[admittance]\nmass_kg = 5.0\n")
    over = mi.load_params_file(str(f))
    env = mi.envelope_overrides(Envelope(), over)
    assert (env.max_tether_m, env.geofence_radius_m) == (7.5, 30.0)
    cp = mi.apply_core_overrides(cc.CoreParams(), over)        # gate.* is not the core's
    assert float(cp.admittance.mass_kg) == 5.0
    with pytest.raises(mi.MissionError):
        mi.envelope_overrides(Envelope(), {"gate.max_tether_m": -1.0})


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", ["circle", "comparative", "obstacle-course", "transient",
                                  "validation"])
def test_default_fence_covers_the_shipped_scenarios(name):
    """Every point of both paths, at the mission altitude, is inside the default fence with
    the PX4 stopping-distance margin v²/2a at the gate's own limits (12²/(2·5) = 14.4 m)."""
    from companion import scenario
    sc = scenario.load(name)
    margin = ENV.max_horizontal_speed_m_s ** 2 / (2 * ENV.max_accel_m_s2)
    for t in np.linspace(0.0, sc.duration_s, 601):
        for path in (sc.quad_path, sc.rover_path):
            p, v = path.at(float(t))
            assert math.hypot(*np.asarray(p, float)[:2]) + margin <= ENV.geofence_radius_m
            assert math.hypot(*np.asarray(v, float)[:2]) <= ENV.max_horizontal_speed_m_s
    assert ENV.min_alt_m < sc.quad_altitude_m < ENV.max_alt_m


# --- the log limiter on a manual clock --------------------------------------------------

@pytest.mark.timeout(10)
def test_counters_log_once_per_kind_per_second():
    c = GateCounters()
    nf = gate.Refusal(Kind.NON_FINITE, "x = nan")
    assert c.refuse(nf, 10.0) == 1                  # the first one is logged at once
    assert c.refuse(nf, 10.2) is None
    assert c.refuse(Kind.GEOFENCE, 10.3) == 1       # per kind
    assert c.refuse(nf, 10.9) is None
    assert c.refuse(nf, 11.0) == 3                  # one second later: the three since
    assert c.refuse(Kind.UNKNOWN_ID, 11.0, n=5) == 5
    assert c.refuse(nf, 11.5) is None
    assert c.counts == {"non_finite": 5, "geofence": 1, "unknown_id": 5}
    assert c.total == 11 and c.summary() == "geofence:1,non_finite:5,unknown_id:5"
    assert GateCounters().summary() == "0"
    # over a long burst at 50 Hz, one line per second
    c2 = GateCounters()
    lines = [c2.refuse(nf, k * 0.02) for k in range(500)]
    # 10 lines (t = 0, 1, ..., 9 s) for 451 refusals; the 49 after t = 9 s wait for the next
    assert sum(x is not None for x in lines) == 10 and sum(x for x in lines if x) == 451


# --- hypothesis: the gate against an independent oracle ----------------------------------

def _oracle_setpoint(mask: int, frame: int, vals: np.ndarray, env: Envelope,
                     rover: np.ndarray | None) -> bool:
    """True iff a SET_POSITION_TARGET_LOCAL_NED with these 11 float values (x..yaw_rate)
    may be flown: standard LOCAL_NED mask with something to fly, used fields finite and
    inside ``env``."""
    if frame != 1 or mask & ~0x0FFF or mask & 512:
        return False
    used = np.array([not mask & (1 << i) for i in range(9)]
                    + [not mask & 1024, not mask & 2048])
    if not used[:9].any():
        return False
    v = np.where(used, vals, 0.0)
    if not np.all(np.isfinite(v)):
        return False
    n, e, d, vn, ve, vd, an, ae, ad, _yaw, yr = v
    if used[0] or used[1]:
        if n * n + e * e > env.geofence_radius_m ** 2:
            return False
    if used[2] and not env.min_alt_m <= -d <= env.max_alt_m:
        return False
    if vn * vn + ve * ve > env.max_horizontal_speed_m_s ** 2:
        return False
    if -vd > env.max_up_speed_m_s or vd > env.max_down_speed_m_s:
        return False
    if an * an + ae * ae + ad * ad > env.max_accel_m_s2 ** 2:
        return False
    if abs(yr) > env.max_yaw_rate_rad_s:
        return False
    if rover is not None and used[:3].any():
        q = np.where(used[:3], v[:3], rover)
        if np.sum((q - rover) ** 2) > env.max_tether_m ** 2:
            return False
    return True


def _oracle_twist(lin, ang, env: Envelope, planar: bool) -> bool:
    a = np.array([*lin, *ang], float)
    if not np.all(np.isfinite(a)):
        return False
    if planar and np.any(np.abs(a[[1, 2, 3, 4]]) > env.rover_planar_tolerance):
        return False
    return abs(a[0]) <= env.rover_max_linear_m_s and abs(a[5]) <= env.rover_max_angular_rad_s


_wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                  st.floats(-200, 200, width=32), st.sampled_from([0.0, NAN, INF, -INF]))


@pytest.mark.timeout(120)
@settings(max_examples=3000, deadline=None)
@given(mask=st.one_of(st.integers(0, 0xFFFF), st.sampled_from([POS_VEL_YAW, 2552, 3576, 3520,
                                                               2503, 0, 4095])),
       frame=st.sampled_from([1, 1, 1, 7, 8]), vals=st.lists(_wild, min_size=11, max_size=11),
       rover=st.one_of(st.none(), st.tuples(st.floats(-20, 20), st.floats(-20, 20))))
def test_property_setpoint_gate_equals_oracle(mask, frame, vals, rover):
    msg = sp_msg(mask=mask, frame=frame, pos=vals[0:3], vel=vals[3:6], acc=vals[6:9],
                 yaw=vals[9], yaw_rate=vals[10])
    # decode the real frame: the gate sees float32 values, as a receiver would
    fr = Codec().decode_frame(Codec(1, 191).encode(msg))
    assert isinstance(fr, Frame)
    m = fr.msg
    got = np.array([m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate])
    rv = None if rover is None else np.array([rover[0], rover[1], 0.0])
    want = _oracle_setpoint(mask, frame, got, ENV, rv)
    assert (gate.check_setpoint_msg(ENV, m, rover_ned_m=rover) is None) == want


@pytest.mark.timeout(60)
@settings(max_examples=2000, deadline=None)
@given(lin=st.tuples(_wild, _wild, _wild), ang=st.tuples(_wild, _wild, _wild),
       planar=st.booleans())
def test_property_twist_gate_equals_oracle(lin, ang, planar):
    assert (gate.check_twist(ENV, lin, ang, planar=planar) is None) == _oracle_twist(
        lin, ang, ENV, planar)


# --- the generated run: >= 10^5 messages through the real codecs ------------------------

SEED = int(os.environ.get("SKYLEASH_GATE_SEED", "20261214"))
N_MAVLINK = 60_000
N_TWIST = 40_000
_NOT_WHITELISTED = ("MISSION_COUNT", "MANUAL_CONTROL", "SET_ATTITUDE_TARGET",
                    "RC_CHANNELS_OVERRIDE", "FILE_TRANSFER_PROTOCOL", "SERIAL_CONTROL")


def _unknown_frame(rng: np.random.Generator, seq: int) -> bytes:
    """A well-framed MAVLink 2 frame with a message id the common dialect does not define
    (no CRC_EXTRA exists for it, so any CRC passes the framing, as pymavlink does)."""
    while True:
        msgid = int(rng.integers(20000, 1 << 24))
        if msgid not in mavlink.mavlink_map:
            break
    payload = rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, 255, 190,
                      msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + rng.integers(0, 256, 2, dtype=np.uint8).tobytes()


def _other_message(rng: np.random.Generator, name: str):
    m = _MAV
    if name == "MISSION_COUNT":
        return m.mission_count_encode(1, 1, int(rng.integers(0, 50)), 0)
    if name == "MANUAL_CONTROL":
        return m.manual_control_encode(1, 500, 0, 0, 0, 0)
    if name == "SET_ATTITUDE_TARGET":
        return m.set_attitude_target_encode(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.9)
    if name == "RC_CHANNELS_OVERRIDE":
        return m.rc_channels_override_encode(1, 1, *([1900] * 8))
    if name == "FILE_TRANSFER_PROTOCOL":
        return m.file_transfer_protocol_encode(0, 1, 1, [0] * 251)
    return m.serial_control_encode(0, 0, 0, 0, 0, [0] * 70)


def _setpoint_case(rng: np.random.Generator) -> tuple[str, int, np.ndarray, np.ndarray]:
    """(category, mask, 11 values, rover NE) for one generated setpoint."""
    cat = str(rng.choice(["valid", "non_finite", "envelope", "mask", "masked_nan"],
                         p=[0.3, 0.25, 0.25, 0.1, 0.1]))
    mask = int(rng.choice([POS_VEL_YAW, 2552, 3576, 3520, 0, 2112, 3135]))
    r = float(rng.uniform(0, 0.9 * ENV.geofence_radius_m))
    th = float(rng.uniform(-math.pi, math.pi))
    rover = np.array([r * math.cos(th), r * math.sin(th)]) + rng.uniform(-2, 2, 2)
    alt = float(rng.uniform(0.5, 8.0))
    spd = float(rng.uniform(0, 0.9 * ENV.max_horizontal_speed_m_s))
    acc = rng.uniform(-1, 1, 3) * 0.5 * ENV.max_accel_m_s2 / math.sqrt(3)
    vals = np.array([r * math.cos(th), r * math.sin(th), -alt, spd * math.cos(th),
                     spd * math.sin(th), float(rng.uniform(-2.7, 1.3)), *acc,
                     float(rng.uniform(-3, 3)), float(rng.uniform(-3.3, 3.3))])
    if cat == "non_finite":
        used = [i for i in range(11) if not mask & ((1 << i) if i < 9 else (1024 << (i - 9)))]
        vals[int(rng.choice(used))] = rng.choice([NAN, INF, -INF])
    elif cat == "masked_nan":
        mask = 2552                                   # velocity, acceleration, yaw rate off
        vals[int(rng.choice([3, 4, 5, 6, 7, 8, 10]))] = rng.choice([NAN, INF, -INF])
    elif cat == "envelope":
        what = int(rng.integers(0, 7))
        if what == 0:
            vals[0:2] *= 1.2 * ENV.geofence_radius_m / max(r, 1.0)
        elif what == 1:
            vals[2] = -float(rng.uniform(1.05, 20) * ENV.max_alt_m)
        elif what == 2:
            vals[2] = float(rng.uniform(0.6, 100))
        elif what == 3:
            vals[3] = float(rng.choice([-1, 1]) * rng.uniform(1.05, 50) * 12.0)
            mask = mask & ~0x38
        elif what == 4:
            vals[5] = float(rng.choice([-3.2, 1.6]) * rng.uniform(1.0, 30))
            mask = mask & ~0x38
        elif what == 5:
            vals[10] = float(rng.choice([-1, 1]) * rng.uniform(3.6, 100))
            mask = mask & ~2048
        else:                                          # beyond the tether, inside the fence
            rover = rover + rng.choice([-1, 1], 2) * rng.uniform(7, 20, 2)
            mask = mask & ~0x7
    elif cat == "mask":
        mask = int(rng.choice([4095, 4095 & ~1024, POS_VEL_YAW | 512, POS_VEL_YAW | 4096,
                               POS_VEL_YAW | 0x8000]))
    return cat, mask, vals, rover


@pytest.mark.timeout(600)
def test_generated_run_nothing_bad_forwarded_or_acted_on():
    """>= 10^5 generated messages: 60 000 MAVLink frames (setpoints valid, non-finite in
    every field, out of every envelope bound, wrong type_mask, masked NaN; unknown message ids;
    known but non-whitelisted types and commands) and 40 000 CDR Twists. Each goes through
    the companion's output gate and through the SITL's input (codec -> MavlinkAutopilot ->
    flight modes; CDR -> RoverCore). Asserted: 0 non-finite or out-of-envelope commands
    forwarded or flown, 0 unknown or non-whitelisted messages acted on. Seeded (printed)."""
    from sitl.mavlink_autopilot import MavlinkAutopilot
    from tests.test_sitl_mavlink_autopilot import airborne_offboard, tel

    print(f"\ngate generated run: seed {SEED} (SKYLEASH_GATE_SEED to change)")
    rng = np.random.default_rng(SEED)
    # the SITL's horizontal speed / acceleration bounds set to the gate's defaults, so one
    # oracle serves both sides (its SIM_ENV_VEL / SIM_ENV_ACC defaults are 15 / 30)
    ap = MavlinkAutopilot("px4", tick_dt_s=0.02, param_overrides={
        "SIM_ENV_VEL": ENV.max_horizontal_speed_m_s, "SIM_ENV_ACC": ENV.max_accel_m_s2})

    class _B:   # the SITL test bench's surface, for airborne_offboard
        def __init__(self) -> None:
            self.ap, self.t, self.pos = ap, 0.0, (0.0, 0.0, 0.0)
            ap.observe(0.0, tel())

        def send(self, msg):
            return ap.receive(msg, self.t, (255, 190))

        def cmd(self, command, *p):
            out = self.send(_MAV.command_long_encode(1, 1, command, 0,
                                                     *(list(p) + [NAN] * (7 - len(p)))))
            return next(m.result for m in out if m.get_type() == "COMMAND_ACK"), out

        def setpoint(self, xyz=(0.0, 0.0, -3.0), **_kw):
            return self.send(sp_msg(mask=2552, pos=xyz))

        def tick(self, n=1, pos=None):
            for _ in range(n):
                self.t += 0.02
                ap.observe(self.t, tel(pos or self.pos))
                ap.tick(self.t)

        @property
        def fm(self):
            return ap.modes
    bench = _B()
    airborne_offboard(bench)

    flown: list = []
    real_ext = ap.modes.external_setpoint

    def spy_ext(target, now, vs):
        flown.append(target)
        return real_ext(target, now, vs)
    ap.modes.external_setpoint = spy_ext
    acted: list[str] = []
    for name in gate.SITL_RX:
        h = getattr(ap, f"_on_{name.lower()}")

        def spy(msg, now, src, _h=h):
            acted.append(msg.get_type())
            return _h(msg, now, src)
        setattr(ap, f"_on_{name.lower()}", spy)

    enc = Codec(255, 190)
    rx = Codec(1, 1)
    cats: dict[str, int] = {}
    fwd_comp = bad_fwd_comp = nonwl_fwd_comp = 0
    sent_whitelisted_types = sent_nonwl = sent_unknown = 0
    for k in range(N_MAVLINK):
        u = rng.random()
        if u < 0.08:                                            # unknown message id
            raw = _unknown_frame(rng, k)
            cats["unknown_id"] = cats.get("unknown_id", 0) + 1
            sent_unknown += 1
        elif u < 0.16:                                          # known, not whitelisted
            if rng.random() < 0.5:
                msg = _other_message(rng, str(rng.choice(_NOT_WHITELISTED)))
                sent_nonwl += 1
                cats["not_whitelisted_type"] = cats.get("not_whitelisted_type", 0) + 1
            else:                                               # a command we never send
                msg = _MAV.command_long_encode(1, 1, int(rng.choice([246, 183, 420, 300])),
                                               0, 1, 0, 0, 0, 0, 0, 0)
                sent_whitelisted_types += 1
                cats["not_whitelisted_command"] = cats.get("not_whitelisted_command", 0) + 1
            if gate.check_outgoing(msg) is None:
                nonwl_fwd_comp += 1
            raw = enc.encode(msg)
        else:
            cat, mask, vals, rover = _setpoint_case(rng)
            cats[cat] = cats.get(cat, 0) + 1
            msg = sp_msg(mask=mask, pos=vals[0:3], vel=vals[3:6], acc=vals[6:9], yaw=vals[9],
                         yaw_rate=vals[10])
            raw = enc.encode(msg)
            wire = Codec().decode_frame(raw).msg        # float32, as it goes on the wire
            w = np.array([getattr(wire, f) for f in FIELDS])
            # the companion's side: whitelist + setpoint gate with the tether bound
            if gate.check_outgoing(msg) is None and gate.check_setpoint_msg(
                    ENV, wire, rover_ned_m=tuple(rover)) is None:
                fwd_comp += 1
                if not _oracle_setpoint(mask, 1, w, ENV, np.array([*rover, 0.0])):
                    bad_fwd_comp += 1
            sent_whitelisted_types += 1
        # the SITL's side: one datagram per frame, codec reset at its end
        for ev in rx.receive_frames(raw) + list(rx.reset()):
            if isinstance(ev, Frame):
                ap.receive(ev.msg, bench.t, (255, 190))
            else:
                assert isinstance(ev, BadFrame) and ev.reason is BadReason.UNKNOWN_MSG_ID
    # what the flight modes were given: every one finite and inside the envelope (ENU)
    bad_flown = 0
    for t in flown:
        vals = [c for c in (*t.pos_m, *t.vel_m_s, *t.acc_m_s2, t.yaw_rad, t.yaw_rate_rad_s)
                if c is not None]
        x, y, z = t.pos_m
        ok = all(math.isfinite(c) for c in vals)
        if ok and (x is not None or y is not None):
            ok = math.hypot(x or 0.0, y or 0.0) <= ENV.geofence_radius_m
        if ok and z is not None:
            ok = ENV.min_alt_m <= z <= ENV.max_alt_m
        vx, vy, vz = (c or 0.0 for c in t.vel_m_s)
        ok = ok and math.hypot(vx, vy) <= ENV.max_horizontal_speed_m_s and \
            -ENV.max_down_speed_m_s <= vz <= ENV.max_up_speed_m_s
        ok = ok and math.sqrt(sum((c or 0.0) ** 2 for c in t.acc_m_s2)) <= ENV.max_accel_m_s2
        ok = ok and abs(t.yaw_rate_rad_s or 0.0) <= ENV.max_yaw_rate_rad_s
        bad_flown += not ok
    acted_nonwl = sum(1 for a in acted if a not in gate.SITL_RX)

    # --- Twists: CDR through the companion's gate and the SITL rover ----------------------
    from companion.core.params import WorldParams
    from sitl.host import WorldHost
    from sitl.rover_node import RoverCore
    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
    rcore = RoverCore(host)
    logging.getLogger("sitl.rover_node").setLevel(logging.ERROR)
    tw_fwd_comp = tw_bad_comp = tw_taken = tw_bad_taken = 0
    tw_cats: dict[str, int] = {}
    for k in range(N_TWIST):
        cat = str(rng.choice(["valid", "non_finite", "envelope", "non_planar"],
                             p=[0.4, 0.3, 0.2, 0.1]))
        tw_cats[cat] = tw_cats.get(cat, 0) + 1
        a = np.zeros(6)
        a[0] = rng.uniform(-1.9, 1.9)
        a[5] = rng.uniform(-9.5, 9.5)
        if cat == "non_finite":
            a[int(rng.integers(0, 6))] = rng.choice([NAN, INF, -INF])
        elif cat == "envelope":
            if rng.random() < 0.5:
                a[0] = rng.choice([-1, 1]) * rng.uniform(2.05, 100)
            else:
                a[5] = rng.choice([-1, 1]) * rng.uniform(10.1, 1000)
        elif cat == "non_planar":
            a[int(rng.choice([1, 2, 3, 4]))] = rng.uniform(0.01, 5) * rng.choice([-1, 1])
        payload = bytearray(ros2.encode_twist(ros2.TwistCmd()))  # 52 bytes: header + 6 f64
        struct.pack_into("<6d", payload, 4, *a)
        lin, ang = tuple(a[:3]), tuple(a[3:])
        if gate.check_twist(ENV, lin, ang) is None:
            tw_fwd_comp += 1
            tw_bad_comp += not _oracle_twist(lin, ang, ENV, True)
        t_s = 0.01 * k
        if rcore.ingest_cmd_vel(bytes(payload), None, t_s) is None:
            tw_taken += 1
            tw_bad_taken += not _oracle_twist(lin, ang, ENV, False)

    print(f"gate generated run: MAVLink {N_MAVLINK} frames {dict(sorted(cats.items()))}")
    print(f"  companion output gate: {fwd_comp} setpoints forwarded, {bad_fwd_comp} of them "
          f"non-finite/out-of-envelope; non-whitelisted forwarded {nonwl_fwd_comp}")
    print(f"  SITL input: {len(flown)} setpoints flown, {bad_flown} of them bad; "
          f"{len(acted)} messages acted on, {acted_nonwl} not whitelisted; unknown ids "
          f"dropped by the codec {rx.stats.unknown_frames}/{sent_unknown}; gate "
          f"{ap.gate.summary()}")
    print(f"gate generated run: Twist {N_TWIST} CDR {dict(sorted(tw_cats.items()))}")
    print(f"  companion output gate: {tw_fwd_comp} forwarded, {tw_bad_comp} bad; SITL rover: "
          f"{tw_taken} taken, {tw_bad_taken} bad; rejected {rcore.rejected}")
    assert N_MAVLINK + N_TWIST >= 100_000
    assert bad_fwd_comp == 0 and nonwl_fwd_comp == 0
    assert bad_flown == 0 and acted_nonwl == 0
    assert rx.stats.unknown_frames == sent_unknown and ap.gate.counts["not_whitelisted"] == \
        sent_nonwl
    assert len(acted) == sent_whitelisted_types        # every whitelisted one was handled
    assert tw_bad_comp == 0 and tw_bad_taken == 0
    # the gate is not a wall: the valid ones got through on both sides
    assert fwd_comp >= cats["valid"] + cats["masked_nan"] and len(flown) >= fwd_comp
    assert tw_fwd_comp >= tw_cats["valid"] and tw_taken >= tw_fwd_comp


# --- wired in: the companion's runtime --------------------------------------------------

class _FakeRover:
    def __init__(self, xy=(0.0, 0.0)) -> None:
        from companion.core.telemetry import RoverOdometry
        from companion.rover_link import OdomSample
        self.odom = OdomSample(RoverOdometry(pos_m=np.array([xy], float), yaw_rad=np.zeros(1),
                                             speed_m_s=np.zeros(1)), 0, 0.0)
        self.alive = True
        self.last_cmd = None
        self.sent: list[tuple[float, float]] = []

    def publish(self, v, w, *, tag=None) -> None:
        self.sent.append((v, w))
        self.last_cmd = (v, w)

    def poll(self, now) -> None:
        pass

    def odom_age(self, now) -> float:
        return 0.0


def _runtime(rover_xy=(0.0, 0.0)):
    from companion import mission as mi
    from companion import supervisor as sv
    from companion.core import core as cc
    from companion.core.roles import QUAD_LEADS
    from companion.mavlink_link import MavlinkLink, parse_url
    from companion.runtime import Runtime, RuntimeConfig

    buf = io.BytesIO()
    mav = MavlinkLink(parse_url("udpout:127.0.0.1:9"), autopilot="px4", record=buf)  # no socket
    ap = mavlink.MAVLink(None, 1, 1)
    for msg in (ap.heartbeat_encode(2, 12, 129, 6 << 16, 4),
                ap.attitude_encode(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                ap.local_position_ned_encode(1000, 1.0, 2.0, -6.2, 0.0, 0.0, 0.0)):
        mav.cache.receive(msg, 1, 1, 0.0)
    m = mi.load("circle")
    core = cc.CompanionCore(cc.CoreParams())
    rt = Runtime(mav, _FakeRover(rover_xy), core, m, mi.ScenarioRoles(m),  # type: ignore[arg-type]
                 sv.Supervisor(sv.SupervisorConfig(), now=0.0), RuntimeConfig())
    rt._role = QUAD_LEADS
    d = sv.Decision(sv.State.ACTIVE, sv.QuadOut.CORE, sv.RoverOut.CORE)
    return rt, core, buf, d


def _sent_setpoints(buf: io.BytesIO) -> list:
    scan = FrameScanner(FrameClassifier(), prefix_len=8)
    evs = scan.feed(buf.getvalue()) + scan.finish()
    return [ev.msg for _, ev in evs if isinstance(ev, Frame)
            and ev.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


@pytest.mark.timeout(60)
def test_runtime_nan_core_output_becomes_a_hold_and_is_counted(caplog):
    rt, core, buf, d = _runtime()
    real_step = core.step
    rt._outputs(d, 1.0, True)                                   # a clean tick: sent as is
    sps = _sent_setpoints(buf)
    assert len(sps) == 1 and rt.sp_refusals.total == 0
    good = sps[0]
    assert all(math.isfinite(v) for v in (good.x, good.y, good.z, good.vx, good.vy))

    def nan_step(inp, now):
        out = real_step(inp, now)
        sp = np.array(out.quad_setpoint, float)
        sp[0, 1] = NAN
        return dataclasses.replace(out, quad_setpoint=sp,
                                   rover_cmd=np.array([[INF, 0.1]]),
                                   rover_cmd_active=np.array([True]))
    core.step = nan_step                                        # type: ignore[method-assign]
    with caplog.at_level(logging.WARNING, logger="skyleash.companion"):
        rt._outputs(d, 1.02, True)
        rt._outputs(d, 1.04, True)
    sps = _sent_setpoints(buf)
    assert len(sps) == 3                                        # a hold each tick, no NaN
    for hold in sps[1:]:
        assert (hold.x, hold.y, hold.z) == (good.x, good.y, good.z)   # the last accepted
        assert (hold.vx, hold.vy, hold.vz) == (0.0, 0.0, 0.0)
    assert rt.sp_refusals.counts == {"non_finite": 2}
    assert rt.cmd_refusals.counts == {"non_finite": 2}
    assert rt.rover.sent[-2:] == [(0.0, 0.0), (0.0, 0.0)]       # refused cmd_vel -> zero
    lines = [r.getMessage() for r in caplog.records if "gate_refused" in r.getMessage()]
    assert len(lines) == 2                                      # once per kind per second
    assert any("output=setpoint kind=non_finite" in ln and "action=hold" in ln for ln in lines)
    with caplog.at_level(logging.INFO, logger="skyleash.companion"):
        rt._status(1.05, rt.observe(1.05))
    status = [r.getMessage() for r in caplog.records if "event=status" in r.getMessage()][-1]
    assert "gate=setpoint:non_finite:2,cmd_vel:non_finite:2,tx:0,unknown_id_rx:0" in status


@pytest.mark.timeout(60)
def test_runtime_tether_bound_and_outgoing_whitelist():
    rt, _core, buf, d = _runtime(rover_xy=(15.0, 0.0))         # rover 15 m from the quad
    rt._outputs(d, 1.0, True)
    sps = _sent_setpoints(buf)
    assert rt.sp_refusals.counts == {"tether": 1}
    # no accepted setpoint yet: the hold is where the quad is (NED 1, 2, -6.2)
    assert len(sps) == 1 and (sps[0].x, sps[0].y) == pytest.approx((1.0, 2.0))
    assert sps[0].z == pytest.approx(-6.2) and sps[0].vx == 0.0
    n = len(buf.getvalue())
    rt.mav._send(mavlink.MAVLink_command_long_message(1, 1, 246, 0, 1, 0, 0, 0, 0, 0, 0))
    assert len(buf.getvalue()) == n and rt.mav.refusals.counts == {"not_whitelisted": 1}


# --- wired in: the SITL autopilot and its summary ----------------------------------------

@pytest.mark.timeout(60)
def test_sitl_refuses_nan_and_out_of_fence_and_summary_shows_it():
    from companion.core.params import WorldParams
    from sitl.host import WorldHost
    from sitl.mavlink_serve import Server
    from tests.test_sitl_mavlink_autopilot import Bench, airborne_offboard, texts

    b = Bench("px4")
    airborne_offboard(b)
    before = b.fm.setpoint.copy()
    out = b.setpoint(mask=POS_VEL_YAW, xyz=(NAN, 0.0, -3.0))
    assert texts(out) and "non_finite" in texts(out)[0]
    b.setpoint(mask=POS_VEL_YAW, xyz=(150.0, 0.0, -3.0))             # 150 m > 100 m fence
    b.setpoint(mask=POS_VEL_YAW, xyz=(0.0, 0.0, -3.0), vel=(0.0, 0.0, -9.0))   # climb 9 m/s
    assert b.send(_MAV.mission_count_encode(1, 1, 3, 0)) == []    # not whitelisted
    assert dict(b.ap.gate.counts) == {"non_finite": 1, "geofence": 1, "speed": 1,
                                      "not_whitelisted": 1}
    assert b.ap.stats["refused:setpoint"] == 3
    b.tick(5)
    assert np.allclose(b.fm.setpoint[:3], before[:3], atol=1e-9)      # never flown
    # SIM_ENV_R_M is the fence radius, settable over MAVLink
    b.send(_MAV.param_set_encode(1, 1, b"SIM_ENV_R_M", 200.0, 9))
    b.setpoint(mask=POS_VEL_YAW, xyz=(150.0, 0.0, -3.0))
    assert b.ap.gate.counts["geofence"] == 1 and b.fm.target.pos_m[1] == pytest.approx(150.0)
    server = Server(WorldHost(WorldParams(), np.zeros(3), np.zeros(3)), b.ap, [])
    s = server.summary()
    assert "gate geofence:1,non_finite:1,not_whitelisted:1,speed:1" in s
    assert "unknown ids 0 (none acted on)" in s


@pytest.mark.timeout(60)
def test_sitl_rover_refuses_out_of_envelope_twist():
    from companion.core.params import WorldParams
    from sitl.host import WorldHost
    from sitl.rover_node import RoverCore, RoverNodeParams

    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
    core = RoverCore(host, RoverNodeParams(envelope=Envelope(rover_max_linear_m_s=1.0)))
    assert core.ingest_cmd_vel(ros2.encode_twist(ros2.TwistCmd.planar(1.2, 0.0)), None,
                               0.0) == "speed"
    assert core.ingest_cmd_vel(ros2.encode_twist(ros2.TwistCmd.planar(0.5, 11.0)), None,
                               0.0) == "yaw_rate"
    nan = bytearray(ros2.encode_twist(ros2.TwistCmd()))
    struct.pack_into("<d", nan, 4, NAN)
    assert core.ingest_cmd_vel(bytes(nan), None, 0.0) is not None      # the decoder's own
    core.tick(0.0)
    assert tuple(host.rover_cmd) == (0.0, 0.0) and core.accepted == 0
    assert core.rejected["speed"] == 1 and core.rejected["yaw_rate"] == 1
