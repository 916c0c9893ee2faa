"""Recorded traces: golden-trace replays (exact bytes, exact times), mutations that must be
caught with a diff naming message and field, the merged tlog + rosbag2 view, the real logs
through the companion's telemetry decoder, and the SITL's ArduPilot personality against the
real ArduCopter log (docs/traces.md).

Oracles: the golden traces in tests/traces (recorded by tools/make_golden_traces.py, seed in
each .meta.json) — same code, same seed ⇒ identical frames; the real log's ACK results and
HEARTBEAT transitions (shared/traces/real/SOURCES.md).
"""

from __future__ import annotations

import inspect
import shutil
import struct
from collections import Counter
from pathlib import Path

import pytest

from companion.mavlink_state import TelemetryCache
from protocols import traces as pt
from protocols.mavlink import modes, setpoints
from protocols.mavlink.codec import Codec, Frame
from protocols.mavlink.tlog import TlogReader
from sitl import traces as st
from sitl.__main__ import main as sitl_main

GOLDEN_DIR = Path(__file__).resolve().parent / "traces"
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "traces" / "real"
MAVLINK_GOLDEN = ["px4_takeoff_offboard_land", "ardupilot_guided_takeoff_land"]


def _golden(name: str) -> Path:
    p = GOLDEN_DIR / (f"{name}.tlog" if name in MAVLINK_GOLDEN else name)
    assert p.exists(), f"{p} missing: run python tools/make_golden_traces.py"
    return p


# --- golden traces -----------------------------------------------------------------------

@pytest.mark.parametrize("name,against", [
    ("px4_takeoff_offboard_land", "sitl"), ("px4_takeoff_offboard_land", "companion"),
    ("ardupilot_guided_takeoff_land", "sitl"), ("ardupilot_guided_takeoff_land", "companion"),
    ("rover_cmd_vel_odom", "sitl")])
def test_golden_trace_replays_identically(name, against, capsys):
    """The CLI's verdict (exit 0) and the diff's: every recorded outbound message produced
    again, same bytes (seq numbers included), same time, same order."""
    assert sitl_main(["replay", str(_golden(name)), "--against", against]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].startswith("IDENTICAL"), out
    res = st.replay(st.load_trace(_golden(name)), against)
    assert res.diff.identical and res.diff.n_diffs == 0
    n = sum(c.expected for c in res.diff.counts.values())
    assert n == len(res.produced) > 100
    if against == "companion":
        # the companion's MavlinkLink produces every frame of the companion: the golden
        # script's commands, the link's own HEARTBEAT and stream requests, the setpoints
        assert not res.skipped
        assert {"HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"} <= set(
            res.diff.counts)


def test_golden_traces_content_is_what_the_readme_says():
    """PX4: takeoff → OFFBOARD → setpoints → LAND → disarmed; ArduPilot the same in GUIDED."""
    want = {"px4_takeoff_offboard_land": ("px4", ["AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LOITER",
                                                   "OFFBOARD", "AUTO.LAND"]),
            "ardupilot_guided_takeoff_land": ("ardupilot", ["STABILIZE", "GUIDED", "LAND"])}
    for name, (ap, mode_seq) in want.items():
        tr = st.load_trace(_golden(name))
        hb = [r.item.msg for r in tr.records if r.kind == "HEARTBEAT" and r.source == (1, 1)]
        seen = st._transitions([modes.decode_custom_mode(ap, m.custom_mode) for m in hb])
        armed = st._transitions([modes.is_armed(m.base_mode) for m in hb])
        assert seen == mode_seq and armed == [False, True, False], (name, seen, armed)
        sp = [r for r in tr.records if r.kind == "SET_POSITION_TARGET_LOCAL_NED"]
        assert len(sp) == 150   # 3 s of core setpoints at 50 Hz
        assert tr.tlog_stats is not None and tr.tlog_stats.bad_frames == 0
    total = sum(f.stat().st_size for f in GOLDEN_DIR.rglob("*") if f.is_file())
    assert total < 500_000   # seven traces of seconds each (≈ 430 KB)


@pytest.mark.parametrize("name", MAVLINK_GOLDEN)
def test_same_seed_records_the_same_bytes(name):
    _, data = st.record_golden(name)
    assert data == _golden(name).read_bytes()


def test_rover_golden_records_the_same_samples():
    _, samples = st.record_golden("rover_cmd_vel_odom")
    recs = st.read_bag(_golden("rover_cmd_vel_odom"))
    assert sorted((o.stamp_ns, o.ros_name, o.payload) for o in samples) == \
        sorted((r.t_ns, r.channel, r.payload) for r in recs)
    kinds = Counter(r.channel for r in recs)
    assert kinds == {"/cmd_vel": 14, "/odom": 51, "/obstacle_range": 13, "/cmd_vel_out": 126}


# --- mutations must be caught ---------------------------------------------------------------

def _mutated_encoder():
    """A copy of the setpoint encoder with one line changed: z scaled by 1.001."""
    src = inspect.getsource(setpoints.position_target_local_ned)
    line = "    x, y, z = pos or zero\n"
    assert src.count(line) == 1
    src = src.replace(line, "    x, y, z = (pos or zero)[0], (pos or zero)[1], (pos or zero)[2] "
                      "* 1.001\n")
    ns = dict(vars(setpoints))
    exec(compile(src, "<mutated position_target_local_ned>", "exec"), ns)
    return ns["position_target_local_ned"]


def test_mutated_setpoint_encoder_fails_the_companion_replay(monkeypatch, capsys):
    monkeypatch.setattr(setpoints, "position_target_local_ned", _mutated_encoder())
    path = _golden("px4_takeoff_offboard_land")
    assert sitl_main(["replay", str(path), "--against", "companion"]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out
    assert "first divergence: SET_POSITION_TARGET_LOCAL_NED[0] at t=1767225603.000000 s: z:" in out
    res = st.replay(st.load_trace(path), "companion")
    by = res.diff.fields_by_kind()
    assert set(by) == {"SET_POSITION_TARGET_LOCAL_NED"} and set(by[next(iter(by))]) == {"z"}
    d = res.diff.first
    assert d is not None and d.produced == pytest.approx(d.expected * 1.001, rel=1e-6)
    # The tolerance is an absolute float bound: 1e-2 m covers the 0.1 % scale, 1e-5 does not.
    assert st.replay(st.load_trace(path), "companion", float_tol=1e-2).diff.ok
    assert not st.replay(st.load_trace(path), "companion", float_tol=1e-5).diff.ok


def test_companion_replay_drives_the_companion_process_link(monkeypatch):
    """The replica's setpoints are MavlinkLink.send_setpoint's (the process's adapter, on the
    in-memory transport), one call per recorded setpoint; no second encoder."""
    from companion.mavlink_link import MavlinkLink
    calls = []
    real = MavlinkLink.send_setpoint

    def counting(self, *a, **k):
        calls.append(a[1])
        return real(self, *a, **k)
    monkeypatch.setattr(MavlinkLink, "send_setpoint", counting)
    res = st.replay(st.load_trace(_golden("ardupilot_guided_takeoff_land")), "companion")
    assert res.diff.identical
    assert len(calls) == res.diff.counts["SET_POSITION_TARGET_LOCAL_NED"].expected == 150
    assert not hasattr(st, "encode_setpoint")


def test_mutated_stream_request_fails_the_companion_replay(monkeypatch):
    """A copy of the link's stream_requests with one line changed (EXTENDED_SYS_STATE at
    10 Hz instead of 5 Hz): what the process puts on the wire changed, the replay says
    which COMMAND_LONG and which param."""
    from companion import mavlink_link
    src = inspect.getsource(mavlink_link.stream_requests)
    old = "(MSG_ATTITUDE_TARGET, us), (MSG_EXTENDED_SYS_STATE, 2e5))]"
    assert src.count(old) == 1
    ns = dict(vars(mavlink_link))
    exec(compile(src.replace(old, old.replace("2e5", "1e5")), "<mutated stream_requests>",
                 "exec"), ns)
    monkeypatch.setattr(mavlink_link, "stream_requests", ns["stream_requests"])
    # ArduPilot streams nothing until asked, so the link's request is always in its trace
    res = st.replay(st.load_trace(_golden("ardupilot_guided_takeoff_land")), "companion")
    assert not res.diff.ok
    assert res.diff.fields_by_kind() == {"COMMAND_LONG": {"param2": 1}}
    d = res.diff.first
    assert d is not None and (d.kind, d.field, d.expected, d.produced) == \
        ("COMMAND_LONG", "param2", 200000.0, 100000.0)
    assert "first divergence: COMMAND_LONG[" in res.report() and ": param2: recorded " \
        "200000.0, produced 100000.0" in res.report()


def test_mutated_trace_fails_the_sitl_replay(tmp_path):
    """A copy of the ArduPilot trace with one setpoint's z changed by 0.5 m (re-encoded, CRC
    valid): the SITL flies it, so its answers differ; the report names message and field."""
    src = _golden("ardupilot_guided_takeoff_land")
    dst = tmp_path / src.name
    shutil.copy(st.meta_path(src), tmp_path / st.meta_path(src).name)
    data = bytearray(src.read_bytes())
    entries = TlogReader().read_all(bytes(data))
    off = 0
    done = False
    for e in entries:
        n = 8 + len(e.item.raw)
        if not done and isinstance(e.item, Frame) and e.item.msg.get_type() == \
                "SET_POSITION_TARGET_LOCAL_NED":
            msg = e.item.msg
            msg.z -= 0.5
            codec = Codec(e.item.header.sysid, e.item.header.compid)
            codec.mav.seq = e.item.header.seq
            raw = codec.encode(msg)
            assert len(raw) == len(e.item.raw)
            data[off + 8:off + n] = raw
            done = True
        off += n
    dst.write_bytes(bytes(data))
    res = st.replay(st.load_trace(dst), "sitl")
    assert not res.diff.ok
    first = res.diff.first
    assert first is not None
    assert first.kind in {"LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_TARGET",
                          "POSITION_TARGET_LOCAL_NED"}
    assert first.field not in ("<missing>", "<extra>", "time")
    assert abs(first.t_ns / 1e9 - (st.GOLDEN_EPOCH_US / 1e6 + 3.0)) <= 0.1
    assert str(first).startswith(f"{first.kind}[")
    assert "DIFFERENT" in res.report()


def test_compare_pairs_per_type_and_reports_missing_extra_and_order():
    mav = Codec(1, 1).mav
    codec = Codec(1, 1)

    def obs(msg, t):
        fr = codec.decode_frame(codec.encode(msg))
        return pt.observe_frame(t, fr)
    hb = mav.heartbeat_encode(2, 3, 81, 0, 3)
    e = [obs(hb, 0), obs(mav.command_ack_encode(400, 0, 0, 0, 255, 190), 1)]
    codec = Codec(1, 1)
    p = [obs(hb, 0), obs(mav.command_ack_encode(400, 4, 0, 0, 255, 190), 1)]
    d = pt.compare(e, p)
    assert not d.ok and [(x.kind, x.field, x.expected, x.produced) for x in d.diffs] == \
        [("COMMAND_ACK", "result", 0, 4)]
    d = pt.compare(e, p[:1])
    assert d.diffs[0].field == "<missing>" and d.order_divergence == 1
    assert pt.compare(e, e).identical


# --- merged view ---------------------------------------------------------------------------

def test_tlog_and_rosbag_merge_in_time():
    tl = st.load_trace(_golden("px4_takeoff_offboard_land")).records
    bag = st.read_bag(_golden("rover_cmd_vel_odom"))
    merged = pt.merge(tl, bag)
    assert len(merged) == len(tl) + len(bag)
    assert [r.t_ns for r in merged] == sorted(r.t_ns for r in merged)
    # each stream keeps its own order; ties go to the first stream
    assert [r for r in merged if r.channel == pt.MAVLINK] == tl
    assert [r for r in merged if r.channel != pt.MAVLINK] == bag
    t = st.GOLDEN_EPOCH_US * 1000
    at_t0 = [r.channel for r in merged if r.t_ns == t]
    assert at_t0[0] == pt.MAVLINK and at_t0[-1] != pt.MAVLINK


# --- the real logs -------------------------------------------------------------------------

REAL_LOGS = {"ardupilot_copter_sitl_guided_arm.tlog": ("ardupilot", 0),
             "ardupilot_copter_flight_auto_mission.tlog": ("ardupilot", 1),
             "px4_2014_mavproxy_manual.tlog": ("px4", 0)}


def _real(name: str) -> Path:
    p = REAL / name
    if not p.is_file():
        pytest.skip(f"{p} not present (shared/traces/real is outside the repo)")
    return p


@pytest.mark.parametrize("name", sorted(REAL_LOGS))
def test_companion_decoder_reads_every_frame_of_the_real_logs(name):
    """Every record through the codec and the companion's TelemetryCache, none raising; bad
    regions counted (one in the flight log, per SOURCES.md); the cache ends with the
    vehicle's heartbeat naming the right autopilot, and attitude / position when streamed."""
    autopilot, n_bad = REAL_LOGS[name]
    recs, stats = st.read_tlog(_real(name))
    frames = [r for r in recs if r.is_frame]
    vehicle = {r.source for r in frames if r.kind == "HEARTBEAT"
               and modes.detect_autopilot(r.item.msg)}
    assert len(vehicle) == 1
    sysid, _ = next(iter(vehicle))
    cache = TelemetryCache(target_system=sysid)
    for r in frames:
        cache.receive(r.item.msg, r.source[0], r.source[1], r.t_s)
    assert stats.bad_frames == n_bad
    assert stats.messages + stats.unknown_frames + stats.bad_frames == len(recs)
    assert {modes.detect_autopilot(r.item.msg) for r in frames if r.kind == "HEARTBEAT"
            and r.source in vehicle} == {autopilot}
    assert cache.rejected == {}
    if autopilot == "ardupilot":
        assert cache.heartbeat is not None and cache.autopilot == autopilot
        assert cache.attitude is not None and cache.local_position is not None
    else:
        # PX4 of 2014 sent its HEARTBEAT from comp 241; the companion (like MAVSDK 4) only
        # takes an autopilot on comp 1, so it does not lock on (SOURCES.md).
        assert next(iter(vehicle))[1] == 241 and cache.heartbeat is None


@pytest.mark.timeout(60)
def test_sitl_ardupilot_personality_conforms_to_the_real_arducopter_log():
    """GCS side (sysid 255) of the real ArduCopter SITL log into the SITL's ArduPilot
    personality: same ACK results, same HEARTBEAT base/custom-mode transitions, auto-disarm
    after 10 s; every other difference is one listed (and justified) in KNOWN_DIFFERENCES,
    and docs/traces.md carries the table."""
    rows = {r.aspect: r for r in st.conformance(st.load_trace(
        _real("ardupilot_copter_sitl_guided_arm.tlog")))}
    must = ["COMMAND_ACK (command, result) in order", "COMMAND_ACK addressed to the sender",
            "HEARTBEAT (base_mode, custom_mode) changes", "HEARTBEAT type, autopilot, "
            "mavlink_version", "HEARTBEAT with the new mode after the SET_MODE ACK",
            "AUTO-disarm delay after arming [s]", "STATUSTEXT on arm / auto-disarm",
            "AUTOPILOT_VERSION on REQUEST_MESSAGE(148)"]
    for aspect in must:
        assert rows[aspect].same, rows[aspect]
    assert rows["COMMAND_ACK (command, result) in order"].real == \
        "[(512, 0), (511, 0), (512, 0), (512, 4), (11, 0), (511, 0), (400, 0)]"
    assert rows["HEARTBEAT (base_mode, custom_mode) changes"].real == \
        "[(81, 0), (89, 4), (217, 4), (89, 4)]"
    differing = {a for a, r in rows.items() if not r.same}
    assert differing <= set(st.KNOWN_DIFFERENCES), differing - set(st.KNOWN_DIFFERENCES)
    doc = (Path(__file__).resolve().parents[1] / "docs" / "traces.md").read_text()
    for a in rows:
        assert f"| {a} |" in doc, f"docs/traces.md lacks the row {a!r}"


def test_replay_of_a_real_log_reports_differences_not_a_crash(tmp_path, capsys):
    """The first 3 s of the PX4 2014 log against today's PX4 personality: a diff report
    (PX4 then sent MAVLink 1 from comp 241 and streamed almost nothing), exit 1."""
    entries = TlogReader().read_all(_real("px4_2014_mavproxy_manual.tlog").read_bytes())
    t0 = entries[0].timestamp_us
    cut = tmp_path / "px4_2014_first_3s.tlog"
    cut.write_bytes(b"".join(struct.pack(">Q", e.timestamp_us) + e.item.raw for e in entries
                             if e.timestamp_us is not None and e.timestamp_us - t0 < 3_000_000))
    assert sitl_main(["replay", str(cut)]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out and "first divergence: " in out
    assert "HEARTBEAT " in out   # the per-type table names the heartbeats that differ


def test_replay_cli_refuses_what_it_cannot_read(tmp_path, capsys):
    assert sitl_main(["replay", str(tmp_path / "nope.tlog")]) == 2
    bad = tmp_path / "junk.tlog"
    bad.write_bytes(struct.pack(">Q", 1) + b"\x00" * 40)
    assert sitl_main(["replay", str(bad)]) == 2
    assert "no autopilot HEARTBEAT" in capsys.readouterr().err
