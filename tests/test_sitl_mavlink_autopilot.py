"""The emulated autopilot's MAVLink face and flight-mode table on a manual clock (no sockets).

Oracles: the ACK codes and mode numbers of mavlink-facts.md (§2.4-2.5 PX4, §3.3-3.4 ArduPilot),
PX4's offboard-loss rule ``now >= last + COM_OF_LOSS_T`` checked each tick, and the physics of
the world for takeoff/land (climb to the commanded altitude, disarm on touchdown).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.core.params import WorldParams
from companion.core.telemetry import QuadTelemetry
from protocols.mavlink import modes
from protocols.mavlink.codec import Codec
from sitl.flight_modes import TRANSITIONS, Phase
from sitl.host import WorldHost
from sitl.mavlink_autopilot import MavlinkAutopilot, TruthSample

DT = 0.02
GCS = (255, 190)
NAN = math.nan
_MAV = mavlink.MAVLink(None, 255, 190)


def tel(pos_enu=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0) -> QuadTelemetry:
    return QuadTelemetry(att_rad=np.array([[0.0, 0.0, yaw]]), rates_rad_s=np.zeros((1, 3)),
                         pos_m=np.array([pos_enu], float), vel_m_s=np.array([vel], float),
                         thrust_norm=np.array([0.38]))


class Bench:
    """An autopilot on a manual clock with a fixed or scripted vehicle state."""

    def __init__(self, personality: str, **kw) -> None:
        self.ap = MavlinkAutopilot(personality, tick_dt_s=DT, **kw)
        self.t = 0.0
        self.pos = (0.0, 0.0, 0.0)
        self.ap.observe(self.t, tel(self.pos))

    def send(self, msg) -> list:
        return self.ap.receive(msg, self.t, GCS)

    def cmd(self, command: int, *p: float, pad: float | None = None) -> tuple[int, list]:
        pad = (NAN if self.ap.personality == "px4" else 0.0) if pad is None else pad
        params = list(p) + [pad] * (7 - len(p))
        out = self.send(_MAV.command_long_encode(1, 1, command, 0, *params))
        acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        assert (acks[0].target_system, acks[0].target_component) == GCS
        return acks[0].result, out

    def tick(self, n: int = 1, pos=None) -> list:
        out = []
        for _ in range(n):
            self.t = round(self.t + DT, 9)
            if pos is not None:
                self.pos = pos
            self.ap.observe(self.t, tel(self.pos))
            _, msgs = self.ap.tick(self.t)
            out += msgs
        return out

    def setpoint(self, mask: int = 2552, frame: int = 1, xyz=(0.0, 0.0, -3.0), vel=(0, 0, 0),
                 acc=(0, 0, 0), yaw=0.0, yaw_rate=0.0, time_boot_ms: int = 0) -> list:
        return self.send(_MAV.set_position_target_local_ned_encode(
            time_boot_ms, 1, 1, frame, mask, *xyz, *vel, *acc, yaw, yaw_rate))

    @property
    def fm(self):
        return self.ap.modes


def texts(msgs) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def airborne_offboard(b: Bench, alt: float = 3.0) -> None:
    """PX4: stream, arm, OFFBOARD; the setpoint above ground takes off (vehicle at alt)."""
    b.setpoint(xyz=(0.0, 0.0, -alt))
    assert b.cmd(400, 1)[0] == 0
    assert b.cmd(176, 1, 6, 0)[0] == 0
    b.tick(1, pos=(0.0, 0.0, alt))
    assert b.fm.mode == "OFFBOARD" and b.fm.phase is Phase.AIRBORNE


# --- the table itself --------------------------------------------------------------------

def test_table_is_the_authority():
    """A (mode, event) pair not in TRANSITIONS is refused; every entry leads to a mode the
    personality flies."""
    from sitl.flight_modes import MODE_BEHAVIOUR
    for (pers, mode, _ev), nxt in TRANSITIONS.items():
        assert mode in MODE_BEHAVIOUR[pers] and nxt in MODE_BEHAVIOUR[pers]
    assert ("px4", "AUTO.LOITER", ("takeoff_done",)) not in TRANSITIONS
    assert TRANSITIONS[("px4", "OFFBOARD", ("offboard_loss", "AUTO.RTL"))] == "AUTO.RTL"


# --- offboard gate and loss ---------------------------------------------------------------

def test_px4_offboard_refused_without_stream_then_accepted():
    b = Bench("px4")
    res, out = b.cmd(176, 129, 6, 0)   # MAVSDK's param1 with the armed bit
    assert res == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Offboard" in t for t in texts(out))
    assert b.fm.mode == "AUTO.LOITER"
    b.setpoint()
    res, out = b.cmd(176, 129, 6, 0)
    assert res == mavlink.MAV_RESULT_ACCEPTED
    hb = [m for m in out if m.get_type() == "HEARTBEAT"]
    assert hb and hb[0].custom_mode == 393216          # the new mode at once
    assert hb[0].base_mode & modes.BaseMode.CUSTOM_MODE_ENABLED


def test_px4_offboard_stream_older_than_loss_timeout_is_no_stream():
    b = Bench("px4")
    b.setpoint()
    b.tick(round(1.0 / DT))                         # COM_OF_LOSS_T = 1.0 s later
    assert b.cmd(176, 1, 6, 0)[0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.parametrize("seed", range(4))
def test_px4_offboard_left_within_loss_timeout_plus_one_tick(seed):
    """100 randomized outages (25 per seed): stream at a random rate for a random time, stop;
    OFFBOARD is left no earlier than COM_OF_LOSS_T after the last setpoint and no later than
    one tick after that, into the mode COM_OBL_RC_ACT (through NAV_RCL_ACT) selects."""
    rng = np.random.default_rng(seed)
    expect = {0: "AUTO.RTL", 3: "AUTO.RTL", 4: "AUTO.LAND", 5: "AUTO.LOITER"}
    for _ in range(25):
        loss_t = float(rng.uniform(0.2, 3.0))
        act = int(rng.choice([0, 3, 4, 5]))
        b = Bench("px4", param_overrides={"COM_OF_LOSS_T": loss_t, "COM_OBL_RC_ACT": act})
        airborne_offboard(b)
        rate_hz = float(rng.uniform(1.0 / loss_t * 1.2, 50.0))
        stream_s = float(rng.uniform(0.5, 5.0))
        t_end = b.t + stream_s
        next_sp = b.t
        last_sp = b.t
        while b.t < t_end:
            b.tick()
            while next_sp <= b.t:
                b.setpoint()
                last_sp = b.t
                next_sp += 1.0 / rate_hz
            assert b.fm.mode == "OFFBOARD"
        left = None
        for _ in range(int((loss_t + 1.0) / DT)):
            b.tick()
            if b.fm.mode != "OFFBOARD":
                left = b.t
                break
        assert left is not None, "never left OFFBOARD"
        assert loss_t - 1e-9 <= left - last_sp <= loss_t + DT + 1e-9
        assert b.fm.mode == expect[act]
        assert b.fm.failsafe


def test_px4_offboard_loss_terminate_and_disarm_stop_the_rotors():
    for act in (6, 7):
        b = Bench("px4", param_overrides={"COM_OBL_RC_ACT": act})
        airborne_offboard(b)
        b.tick(int(1.2 / DT))
        assert not b.fm.armed and b.fm.phase is Phase.FALLING


# --- every command's ACK code per personality ------------------------------------------

TR, DEN, UNS, FAIL, OK = (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED,
                          mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED,
                          mavlink.MAV_RESULT_ACCEPTED)


def test_px4_ack_codes():
    b = Bench("px4")
    assert b.cmd(22)[0] == TR                        # takeoff while disarmed
    assert b.cmd(400, 2)[0] == DEN                   # param1 not 0/1
    assert b.cmd(400, NAN)[0] == DEN
    assert b.cmd(176, 1, 3, 0)[0] == TR              # POSCTL needs RC
    assert b.cmd(176, 1, 4, 7)[0] == DEN             # reserved AUTO sub-mode
    assert b.cmd(176, 0, 6, 0)[0] == DEN             # no CUSTOM_MODE_ENABLED
    assert b.cmd(176, NAN, NAN, NAN)[0] == DEN
    assert b.cmd(176, 129, 4, 3)[0] == OK            # armed bit ignored
    assert b.cmd(511, 245, 1e6)[0] == OK
    assert b.cmd(511, 9999, 1e6)[0] == FAIL
    res, out = b.cmd(512, 148)
    assert res == OK and any(m.get_type() == "AUTOPILOT_VERSION" for m in out)
    av = next(m for m in out if m.get_type() == "AUTOPILOT_VERSION")
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    res, out = b.cmd(512, 242)
    assert res == OK and any(m.get_type() == "HOME_POSITION" for m in out)
    assert b.cmd(512, 9999)[0] == FAIL
    res, out = b.cmd(520, 1)
    assert res == OK and any(m.get_type() == "AUTOPILOT_VERSION" for m in out)
    assert b.cmd(31000)[0] == UNS                    # unknown: never silence
    assert b.cmd(400, 1)[0] == OK
    assert b.cmd(400, 1)[0] == OK                    # already armed
    res, _ = b.cmd(22)                               # all NaN: MIS_TAKEOFF_ALT
    assert res == OK and b.fm.mode == "AUTO.TAKEOFF"
    assert b.cmd(22)[0] == TR                        # already flying
    assert b.cmd(400, 0)[0] == TR                    # disarm in the air
    assert b.cmd(21)[0] == OK and b.fm.mode == "AUTO.LAND"
    assert b.cmd(400, 1)[0] == OK                    # already armed: idempotent
    assert b.cmd(20)[0] == OK and b.fm.mode == "AUTO.RTL"
    assert b.cmd(400, 0, 21196)[0] == OK and not b.fm.armed   # force disarm (kill)
    assert b.ap.stats[f"ack:400:{TR}"] == 1 and b.ap.stats[f"ack:400:{DEN}"] == 2


def test_px4_every_refusal_has_a_statustext():
    b = Bench("px4")
    for cmd, p in ((22, ()), (176, (1, 3, 0)), (31000, ()), (512, (9999,))):
        res, out = b.cmd(cmd, *p)
        assert res != OK and texts(out), (cmd, res)


def test_ardupilot_ack_codes():
    b = Bench("ardupilot")
    assert b.fm.mode == "STABILIZE"
    assert b.cmd(176, 1, 9)[0] == OK                 # LAND (on the ground)
    res, out = b.cmd(400, 1)
    assert res == FAIL and any("armable" in t for t in texts(out))
    assert b.cmd(400, 1, 2989)[0] == OK              # ArduPilot's force-arm magic
    assert b.cmd(400, 0)[0] == OK
    assert b.cmd(176, 1, 0)[0] == OK                 # STABILIZE
    assert b.cmd(400, 1)[0] == OK
    assert b.cmd(22, 0, 0, 0, 0, 0, 0, 5)[0] == FAIL  # STABILIZE has no user takeoff
    assert b.cmd(176, 1, 3)[0] == FAIL               # AUTO without a mission
    assert b.cmd(176, 1, 99)[0] == FAIL              # no such mode number
    assert b.cmd(176, 1, 4)[0] == OK and b.fm.mode == "GUIDED"
    assert b.cmd(22, 0, 0, 0, 0, 0, 0, 0)[0] == FAIL  # not above the vehicle
    assert b.cmd(22, 0, 0, 0, 0, 0, 0, NAN)[0] == FAIL
    assert b.cmd(22, 0, 0, 0, 0, 0, 0, 5)[0] == OK and b.fm.phase is Phase.TAKEOFF
    assert b.cmd(400, 0)[0] == FAIL                  # flying
    assert b.cmd(511, 33, 1e5)[0] == OK
    assert b.cmd(31000)[0] == UNS
    assert b.cmd(17)[0] == OK and b.fm.mode == "LOITER"
    assert b.cmd(21)[0] == OK and b.fm.mode == "LAND"
    out = b.send(_MAV.set_mode_encode(1, 1, 4))      # SET_MODE message: ACK command 11
    ack = next(m for m in out if m.get_type() == "COMMAND_ACK")
    assert ack.command == 11 and ack.result == OK and b.fm.mode == "GUIDED"
    assert b.cmd(400, 0, 21196)[0] == OK and not b.fm.armed


def test_commands_for_other_systems_are_not_answered():
    b = Bench("px4")
    assert b.send(_MAV.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    assert b.ap.stats["not_for_us"] == 1


def test_heartbeat_per_personality():
    px4, apm = Bench("px4"), Bench("ardupilot")
    h = px4.ap.heartbeat()
    assert (h.type, h.autopilot, h.custom_mode) == (2, 12, 50593792)
    assert h.base_mode & 1 and not h.base_mode & 128 and h.system_status == 3
    px4.cmd(400, 1)
    h = px4.ap.heartbeat()
    assert h.base_mode & 128 and h.system_status == 4
    h = apm.ap.heartbeat()
    assert (h.autopilot, h.custom_mode, h.base_mode) == (3, 0, 81)
    apm.cmd(176, 1, 4)
    assert apm.ap.heartbeat().custom_mode == 4


# --- setpoints: masks, frames, refusals ---------------------------------------------------

def test_px4_type_mask_per_axis_and_frames():
    b = Bench("px4")
    airborne_offboard(b)
    b.setpoint(mask=2552 | 1, xyz=(5.0, 1.0, -3.0))      # x ignored, y/z used
    t = b.fm.target
    # NED (x=north ignored, y=east=1, z=-3) -> ENU (x=east=1, y=north=None, z=3)
    assert t.pos_m == (1.0, None, 3.0)
    b.setpoint(mask=setpoints_mask(velocity=True), frame=8, xyz=(9.0, 9.0, 9.0), vel=(1.0, 0, 0))
    t = b.fm.target
    assert t.pos_m == (None, None, None)                  # BODY_NED: position forced off
    # forward in FRD at ENU yaw 0 (facing east, NED yaw +90°) is east
    assert t.vel_m_s[0] == pytest.approx(1.0) and abs(t.vel_m_s[1]) < 1e-12
    out = b.setpoint(frame=7)                             # LOCAL_OFFSET_NED: not PX4
    assert b.ap.stats["refused:setpoint"] == 1 and texts(out)


def setpoints_mask(**kw) -> int:
    from protocols.mavlink.setpoints import type_mask
    return type_mask(**kw)


def test_ardupilot_type_mask_per_group_and_offset_frame():
    b = Bench("ardupilot")
    b.cmd(176, 1, 4)
    b.cmd(400, 1)
    b.cmd(22, 0, 0, 0, 0, 0, 0, 3)
    b.tick(1, pos=(0.0, 0.0, 3.0))
    b.setpoint(mask=3576 | 0, xyz=(1.0, 2.0, -4.0))
    assert b.fm.target.pos_m == (2.0, 1.0, 4.0)
    b.setpoint(mask=3576 | 1, xyz=(1.0, 2.0, -4.0))       # one pos bit: whole group off
    assert b.ap.stats["refused:setpoint"] == 1            # nothing left: ArduCopter stops
    assert b.fm.target is None
    b.tick(1, pos=(10.0, 20.0, 3.0))
    b.setpoint(mask=3576, frame=7, xyz=(1.0, 0.0, 0.0))    # 1 m north of where it is
    assert b.fm.target.pos_m == pytest.approx((10.0, 21.0, 3.0))


def test_ardupilot_drops_setpoints_outside_guided():
    b = Bench("ardupilot")
    b.setpoint()
    assert b.ap.stats["setpoint:ignored"] == 1 and b.fm.target is None


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
@pytest.mark.parametrize("field,value", [
    ("x", NAN), ("x", math.inf), ("z", -math.inf), ("vx", NAN),
    ("x", 500.0), ("z", -80.0), ("z", 5.0), ("vx", 40.0), ("afz", 1e4)])
def test_non_finite_and_out_of_envelope_refused(personality, field, value):
    b = Bench(personality)
    if personality == "px4":
        airborne_offboard(b)
    else:
        b.cmd(176, 1, 4)
        b.cmd(400, 1)
        b.cmd(22, 0, 0, 0, 0, 0, 0, 3)
        b.tick(1, pos=(0.0, 0.0, 3.0))
        b.setpoint(mask=3576)
    before = b.fm.setpoint.copy()
    xyz, vel, acc = [0.0, 0.0, -3.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    mask = 3072 if field.startswith("a") else 3520            # use the group we poison
    target = {"x": (xyz, 0), "z": (xyz, 2), "vx": (vel, 0), "afz": (acc, 2)}[field]
    target[0][target[1]] = value
    out = b.setpoint(mask=mask, xyz=tuple(xyz), vel=tuple(vel), acc=tuple(acc))
    assert b.ap.stats["refused:setpoint"] == 1
    assert texts(out) and "refused" in texts(out)[0]
    b.tick(5)
    sp = b.fm.setpoint
    assert np.all(np.isfinite(sp))
    assert np.allclose(sp[:3], before[:3], atol=1e-9)         # never flown


def test_a_masked_nan_is_not_a_refusal():
    b = Bench("px4")
    airborne_offboard(b)
    b.setpoint(mask=2552, vel=(NAN, NAN, NAN))                # velocity ignored
    assert b.ap.stats["refused:setpoint"] == 0


def test_ardupilot_guided_velocity_times_out_position_does_not():
    b = Bench("ardupilot")
    b.cmd(176, 1, 4)
    b.cmd(400, 1)
    b.cmd(22, 0, 0, 0, 0, 0, 0, 3)
    b.tick(1, pos=(0.0, 0.0, 3.0))
    b.setpoint(mask=3527, vel=(1.0, 0.0, 0.0))               # velocity north
    b.tick(int(2.9 / DT))
    assert b.fm.target is not None and b.fm.setpoint[4] == pytest.approx(1.0)
    b.tick(int(0.2 / DT))
    assert b.fm.target is None and np.all(b.fm.setpoint[3:6] == 0)
    b.setpoint(mask=3576, xyz=(4.0, 0.0, -3.0))
    b.tick(int(30 / DT))
    assert b.fm.target is not None and b.fm.setpoint[1] == pytest.approx(4.0)


# --- streams, params, ping ----------------------------------------------------------------

def _count(msgs, name):
    return sum(m.get_type() == name for m in msgs)


def test_px4_streams_by_default_ardupilot_on_request():
    px4 = Bench("px4")
    out = px4.tick(50)                                        # 1 s
    assert _count(out, "LOCAL_POSITION_NED") >= 30
    assert _count(out, "ATTITUDE") >= 30 and _count(out, "SYS_STATUS") == 5
    assert _count(out, "EXTENDED_SYS_STATE") == 5 and _count(out, "HEARTBEAT") == 1
    st = next(m for m in out if m.get_type() == "SYS_STATUS")
    assert st.onboard_control_sensors_health & 0x10000000      # armable
    assert st.onboard_control_sensors_health & 32               # GPS
    apm = Bench("ardupilot", truth_rate_hz=0)
    out = apm.tick(50)
    assert {m.get_type() for m in out} == {"HEARTBEAT"}
    apm.send(_MAV.request_data_stream_encode(1, 1, 6, 10, 1))
    out = apm.tick(50)
    # due at once, then every 0.1 s: 10 or 11 in the next second of ticks
    assert 10 <= _count(out, "LOCAL_POSITION_NED") <= 11
    assert 10 <= _count(out, "GLOBAL_POSITION_INT") <= 11
    assert apm.cmd(511, 30, 50_000)[0] == OK                  # ATTITUDE at 20 Hz
    out = apm.tick(50)
    assert 20 <= _count(out, "ATTITUDE") <= 21
    apm.cmd(511, 30, -1)
    assert _count(apm.tick(50), "ATTITUDE") == 0


def test_truth_messages():
    b = Bench("px4")
    b.ap.observe(b.t, tel(), TruthSample(np.array([1.0, 2.0, -3.0]), 6.5,
                                          np.array([4.0, 5.0, 0.0])))
    _, out = b.ap.tick(b.t)
    f = next(m for m in out if m.get_type() == "DEBUG_VECT" and m.name == "TETHER_F")
    assert (f.x, f.y, f.z) == (2.0, 1.0, 3.0)                 # ENU (1, 2, -3) in NED
    r = next(m for m in out if m.get_type() == "DEBUG_VECT" and m.name == "ROVER")
    assert (r.x, r.y) == (5.0, 4.0) and r.z == pytest.approx(math.pi / 2)
    nv = {m.name: m.value for m in out if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert nv["TETHER_L"] == pytest.approx(6.5)
    assert nv["TETHER_T"] == pytest.approx(math.sqrt(14))
    assert b.ap.take_truth_off_wire() == []


def test_truth_off_the_wire_is_built_for_the_recording():
    """``truth_on_wire = False`` (serve ``--truth-to record``): the tick's streams carry no
    ground truth; the same four messages, at the same rate, wait in take_truth_off_wire as
    (class, payload), which ``Codec.encode_payload`` frames byte for byte as the messages the
    wire would have carried."""
    truth = TruthSample(np.array([1.0, 2.0, -3.0]), 6.5, np.array([4.0, 5.0, 0.7]))
    on, off_b = Bench("px4", truth_rate_hz=50.0), Bench("px4", truth_rate_hz=50.0)
    off_b.ap.truth_on_wire = False
    wire: list[Any] = []
    for _ in range(3):
        for b in (on, off_b):
            b.ap.observe(b.t, tel(), truth)
        wire += [m for m in on.ap.tick(on.t)[1]
                 if m.get_type() in ("DEBUG_VECT", "NAMED_VALUE_FLOAT")]
        _, out = off_b.ap.tick(off_b.t)
        assert not {m.get_type() for m in out} & {"DEBUG_VECT", "NAMED_VALUE_FLOAT"}
        on.t += 0.02
        off_b.t += 0.02
    off = off_b.ap.take_truth_off_wire()
    assert len(off) == len(wire) == 12   # TRUTH at 50 Hz: four messages a tick
    a, c = Codec(1, 1), Codec(1, 1)
    assert [c.encode_payload(cls, payload) for cls, payload in off] == \
        [a.encode(m) for m in wire]
    msg = a.decode_frame(c.encode_payload(*off[1])).msg
    assert msg.name == "ROVER" and (msg.x, msg.y) == (5.0, 4.0)
    assert off_b.ap.take_truth_off_wire() == []


def test_param_protocol_px4_bytewise_and_refusals():
    b = Bench("px4")
    out = b.send(_MAV.param_request_list_encode(1, 1))
    names = [m.param_id for m in out]
    assert "COM_OF_LOSS_T" in names and "SIM_TETHER_K" in names and len(set(names)) == len(out)
    assert all(m.param_count == len(out) for m in out)
    as_float = struct.unpack("<f", struct.pack("<i", 4))[0]
    out = b.send(_MAV.param_set_encode(1, 1, b"COM_OBL_RC_ACT", as_float,
                                       mavlink.MAV_PARAM_TYPE_INT32))
    assert b.ap.params["COM_OBL_RC_ACT"] == 4 and out[0].param_value == as_float
    out = b.send(_MAV.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0,
                                       mavlink.MAV_PARAM_TYPE_REAL32))
    assert b.ap.params["MIS_TAKEOFF_ALT"] == 4.0
    out = b.send(_MAV.param_set_encode(1, 1, b"COM_OF_LOSS_T", NAN,
                                       mavlink.MAV_PARAM_TYPE_REAL32))
    assert b.ap.params["COM_OF_LOSS_T"] == 1.0 and texts(out)
    out = b.send(_MAV.param_set_encode(1, 1, b"SIM_TETHER_K", 1.0,
                                       mavlink.MAV_PARAM_TYPE_REAL32))
    assert "read-only" in texts(out)[0]
    out = b.send(_MAV.param_request_read_encode(1, 1, b"NO_SUCH", -1))
    assert texts(out) and b.ap.stats["refused:param"] == 3
    out = b.send(_MAV.param_request_read_encode(1, 1, b"", 0))
    assert out[0].get_type() == "PARAM_VALUE" and out[0].param_index == 0


def test_ardupilot_params_c_cast():
    b = Bench("ardupilot")
    b.send(_MAV.param_set_encode(1, 1, b"GUID_TIMEOUT", 1.5, mavlink.MAV_PARAM_TYPE_REAL32))
    out = b.send(_MAV.param_set_encode(1, 1, b"DISARM_DELAY", 5.0,
                                       mavlink.MAV_PARAM_TYPE_INT8))
    assert b.ap.params["DISARM_DELAY"] == 5 and out[0].param_value == 5.0
    assert b.ap.params["GUID_TIMEOUT"] == 1.5


def test_ping_and_timesync_replies():
    b = Bench("px4")
    out = b.send(_MAV.ping_encode(123456, 7, 0, 0))
    assert (out[0].time_usec, out[0].seq, out[0].target_system) == (123456, 7, 255)
    b.tick(10)
    out = b.send(_MAV.timesync_encode(0, 42))
    assert out[0].ts1 == 42 and out[0].tc1 == int(b.t * 1e9)
    assert b.send(_MAV.timesync_encode(5, 42)) == []          # a response: not answered


def test_bad_message_contents_are_counted_not_raised():
    b = Bench("px4")
    out = b.send(_MAV.command_long_encode(1, 1, 176, 0, 1, 1e12, 0, 0, 0, 0, 0))
    assert out[0].result == DEN
    b.send(_MAV.set_mode_encode(1, 0, 0))
    assert b.ap.stats["ack:176:2"] == 2


# --- with the world: takeoff climbs, land disarms on touchdown --------------------------

@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_takeoff_and_land_in_the_world(personality):
    host = WorldHost(WorldParams(), np.zeros(3), np.array([-1.0, 0.0, 0.0]))
    host.ground_contact = True
    host.set_motors(False)
    ap = MavlinkAutopilot(personality, tick_dt_s=DT, truth_rate_hz=0)
    t = 0.0
    pad = NAN if personality == "px4" else 0.0

    def step(n):
        nonlocal t
        for _ in range(n):
            q, _ = host.telemetry()
            ap.observe(t, q)
            res, _ = ap.tick(t)
            host.setpoint = res.setpoint
            host.set_motors(res.motors_on)
            host.advance(DT)
            t = host.t_s

    def cmd(c, *p):
        params = list(p) + [pad] * (7 - len(p))
        out = ap.receive(_MAV.command_long_encode(1, 1, c, 0, *params), t, GCS)
        return next(m for m in out if m.get_type() == "COMMAND_ACK").result

    step(10)
    assert host.x[0, 10] == 0.0 and not host.motors_on
    if personality == "ardupilot":
        assert cmd(176, 1, 4) == OK
    assert cmd(400, 1) == OK
    assert cmd(22, *([pad] * 6), pad if personality == "px4" else 2.5) == OK
    step(int(6 / DT))
    z = host.x[0, 10]
    assert z == pytest.approx(2.5, abs=0.1)
    assert ap.modes.mode == ("AUTO.LOITER" if personality == "px4" else "GUIDED")
    assert cmd(21) == OK
    step(int(8 / DT))
    assert host.x[0, 10] == 0.0 and not host.motors_on and ap.modes.phase is Phase.ON_GROUND
    assert not ap.modes.armed                                  # disarmed on touchdown


def _twins(n_ticks: int, between=None, prepare: bool = True) -> tuple[list, list]:
    """Two PX4 autopilots flown alike, the second with prepare_control before each tick
    (``between(ap, t)`` runs after it); their bursts, packed by one codec each."""
    out = []
    for ahead in (False, prepare):
        ap = MavlinkAutopilot("px4", tick_dt_s=DT)
        codec = mavlink.MAVLink(None, 1, 1)
        bursts = []
        for k in range(n_ticks):
            t = round(k * DT, 9)
            ap.observe(t, tel((0.1 * k, 0.0, 1.0), vel=(0.5, 0.0, 0.0), yaw=0.01 * k))
            if ahead:
                ap.prepare_control(t)
            if between is not None:
                between(ap, t, k)
            _, control = ap.tick_control(t)
            bursts.append([m.pack(codec) for m in control + ap.tick_rest(t)])
        out.append(bursts)
    return out[0], out[1]


def test_prepared_control_burst_is_the_burst_built_at_the_tick():
    """prepare_control ahead of every tick: the same frames, in the same order, as building
    each tick's burst at the tick -- over 120 ticks of every stream's rate."""
    plain, ahead = _twins(120)
    assert plain == ahead
    assert sum(len(b) for b in plain) > 120 * 5


def test_a_command_between_prepare_and_tick_rebuilds_the_burst():
    """A SET_MESSAGE_INTERVAL received after prepare_control (ATTITUDE at 10 Hz from tick
    40): the tick's burst follows the new rate, as it does without preparing; a position
    target or a HEARTBEAT in between keeps the prepared messages."""
    def between(ap, t, k):
        if k == 40:
            ap.receive(_MAV.command_long_encode(1, 1, 511, 0, 30, 100_000, 0, 0, 0, 0, 0), t,
                       GCS)
        ap.receive(_MAV.heartbeat_encode(6, 8, 0, 0, 0), t, GCS)
    plain, ahead = _twins(80, between)
    assert plain == ahead
    n_att = [sum(1 for raw in b if raw[7] == 30) for b in plain[41:]]
    assert sum(n_att) == 7            # 10 Hz from tick 40: ticks 45, 50, ..., 75
    ap = MavlinkAutopilot("px4", tick_dt_s=DT)
    ap.observe(0.0, tel())
    kept = ap.prepare_control(0.0)
    ap.receive(_MAV.heartbeat_encode(6, 8, 0, 0, 0), 0.0, GCS)
    _, control = ap.tick_control(0.0)
    assert all(any(m is k for m in control) for k in kept)


def test_a_prepared_burst_for_another_time_is_not_sent():
    """prepare_control for t, then a new observation and the tick at t + dt: built afresh,
    for t + dt, and each stream due only once."""
    ap = MavlinkAutopilot("px4", tick_dt_s=DT)
    ap.observe(0.0, tel())
    stale = ap.prepare_control(0.0)
    ap.observe(DT, tel((1.0, 0.0, 0.0)))
    _, control = ap.tick_control(DT)
    assert not any(m is s for m in control for s in stale)
    atts = [m for m in control if m.get_type() == "ATTITUDE"]
    assert len(atts) == 1 and atts[0].time_boot_ms == 20
    lpn = [m for m in control if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(lpn) == 1 and lpn[0].y == pytest.approx(1.0)   # ENU x -> NED y
