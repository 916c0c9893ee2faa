"""Golden role-swap traces (issue 8): the role arbiter's exchange (the companion's ArbiterHost
with the quad's Participant in-process, the rover's Participant over a one-tick channel, bytes
both ways) and the MAVLink setpoints around a scheduled handover quad leads -> rover leads at
4.5 s, without and with 20 % seeded loss between the rover and the arbiter.

Oracles: the recorded files in tests/traces (tools/make_golden_traces.py; seeds in each
.meta.json) — same code, same seeds ⇒ same bytes, and a replay gives identical messages; the
protocol's rules (docs/arbiter.md): epoch + 1 at each grant, never two leaders, the holder
releases on revoke.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import shutil
from pathlib import Path

import pytest

from companion.core import roles
from protocols import arbiter as arb
from protocols.mavlink import modes, setpoints
from sitl import traces as st
from sitl.__main__ import main as sitl_main

GOLDEN_DIR = Path(__file__).resolve().parent / "traces"
SWAP = ["px4_role_swap", "px4_handover_packet_loss", "ardupilot_role_swap"]


def _golden(name: str) -> Path:
    p = GOLDEN_DIR / f"{name}.tlog"
    assert p.exists(), f"{p} missing: run python tools/make_golden_traces.py"
    return p


def _msgs(tr: st.Trace, stream: int) -> list[tuple[float, st.ArbiterRecord, arb.Message]]:
    assert tr.arbiter is not None
    t0 = st.GOLDEN_EPOCH_US
    out = []
    for r in tr.arbiter:
        if r.stream == stream:
            m = arb.decode(r.payload)
            assert not isinstance(m, arb.EpochTag)
            out.append(((r.t_us - t0) / 1e6, r, m))
    return out


@pytest.mark.parametrize("against", ["sitl", "companion"])
@pytest.mark.parametrize("name", SWAP)
def test_role_swap_trace_replays_identically(name, against, capsys):
    """CLI exit 0 and IDENTICAL; the arbiter messages are among the compared ones (to the
    rover and the quad's in-process exchange against the companion; the rover's requests
    against its Participant)."""
    assert sitl_main(["replay", str(_golden(name)), "--against", against]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].startswith("IDENTICAL"), out
    res = st.replay(st.load_trace(_golden(name)), against)
    assert res.diff.identical
    kinds = set(res.diff.counts)
    if against == "companion":
        assert {"SET_POSITION_TARGET_LOCAL_NED", "arbiter->rover Reply", "quad->arbiter Request",
                "arbiter->quad Reply", "quad->arbiter Release"} <= kinds
    else:
        assert {"rover->arbiter Request", "HEARTBEAT"} <= kinds
    assert all(c.identical == c.expected > 0 for c in res.diff.counts.values())


@pytest.mark.parametrize("name", SWAP)
def test_same_seed_records_the_same_bytes(name):
    meta, data = st.record_golden(name)
    assert isinstance(data, tuple)
    assert data[0] == _golden(name).read_bytes()
    assert data[1] == (GOLDEN_DIR / meta.arbiter_file).read_bytes()


@pytest.mark.parametrize("name", SWAP)
def test_role_swap_content_is_what_the_readme_says(name):
    """Epoch 1 to the quad after the quiet period, the revoke after 4.5 s, the quad's
    Release(1), epoch 2 to the rover; never two leaders; setpoints stop while the quad
    holds; the lossy trace drops messages both ways and hands over later."""
    tr = st.load_trace(_golden(name))
    assert tr.meta is not None and tr.tlog_stats is not None and tr.tlog_stats.bad_frames == 0
    ap = tr.meta.personality
    hb = [r.item.msg for r in tr.records if r.kind == "HEARTBEAT" and r.source == (1, 1)]
    seen = st._transitions([modes.decode_custom_mode(ap, m.custom_mode) for m in hb])
    assert seen == {"px4": ["AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD"],
                    "ardupilot": ["STABILIZE", "GUIDED", "LAND"]}[ap], seen
    # the landing command at 6.0 s is accepted (PX4's next 1 Hz HEARTBEAT is after the end;
    # ArduPilot sends one at the mode change)
    acks = [(round(r.t_s - st.GOLDEN_EPOCH_US / 1e6, 2), r.item.msg.command, r.item.msg.result)
            for r in tr.records if r.kind == "COMMAND_ACK"]
    assert acks[-1] == (6.0, {"px4": 21, "ardupilot": 176}[ap], 0), acks[-3:]
    assert all(res == 0 for _, _, res in acks), acks
    to_rover = _msgs(tr, st.ARB_TO_ROVER)
    grants = st._transitions([(m.epoch, m.leader) for _, _, m in to_rover
                              if isinstance(m, arb.Reply) and m.leader is not arb.Leader.NOBODY])
    assert grants == [(1, arb.Leader.QUAD), (2, arb.Leader.ROVER)]
    releases = [(t, m) for t, _, m in _msgs(tr, st.ARB_FROM_QUAD) if isinstance(m, arb.Release)]
    assert len(releases) == 1 and releases[0][1].epoch == 1 and 4.5 < releases[0][0] < 4.7
    # role log of the recorder: one leader at most at every tick
    meta, script = st.GOLDEN[name]
    rig = st.ArbiterRig(meta)
    st._record_mavlink(meta, script, rig)
    assert not any(q == roles.QUAD_LEADS and r is arb.Role.LEAD for _, q, r in rig.role_log)
    changes = st._transitions([(q, r.name) for _, q, r in rig.role_log])
    t_hold = min(t for t, q, _ in rig.role_log if t > 4.5 and q is None)
    t_rover = min(t for t, _, r in rig.role_log if t > 4.5 and r is arb.Role.LEAD)
    t_follow = min(t for t, q, _ in rig.role_log if t > 4.5 and q == roles.ROVER_LEADS)
    sp = [r.t_s - st.GOLDEN_EPOCH_US / 1e6 for r in tr.records
          if r.kind == "SET_POSITION_TARGET_LOCAL_NED"]
    gaps = [(round(a, 2), round(b, 2)) for a, b in itertools.pairwise(sp) if b - a > 0.03]
    assert gaps == [(round(t_hold - 0.02, 2), round(t_follow, 2))]
    dropped = [r for r in tr.arbiter or [] if not r.delivered]
    if meta.loss == 0:
        assert not dropped
        assert changes == [(None, "HOLD"), (0, "HOLD"), (0, "FOLLOW"), (None, "FOLLOW"),
                           (None, "LEAD"), (1, "LEAD")]
        assert (t_hold, t_rover, t_follow) == pytest.approx((4.58, 4.70, 4.78))
    else:
        streams = {r.stream for r in dropped}
        assert streams == {st.ARB_FROM_ROVER, st.ARB_TO_ROVER} and len(dropped) > 20
        # the rover's polls at 4.68 and 4.78 s are lost: its follow lease runs out (HOLD,
        # 4.86 s), the grant waits for its next poll that gets through
        assert changes == [(None, "HOLD"), (0, "HOLD"), (0, "FOLLOW"), (None, "FOLLOW"),
                           (None, "HOLD"), (None, "LEAD"), (1, "LEAD")]
        assert (t_hold, t_rover, t_follow) == pytest.approx((4.58, 4.90, 4.98))
    size = sum((GOLDEN_DIR / f).stat().st_size for f in (f"{name}.tlog", meta.arbiter_file))
    assert size < 80_000


def test_flipped_epoch_in_a_recorded_reply_fails_the_replay(tmp_path, capsys):
    """A copy of the lossy trace with the epoch of one recorded arbiter->rover Reply (the
    grant to the rover) raised by one: the companion replay reports that message and field."""
    src = _golden("px4_handover_packet_loss")
    meta = st.load_trace(src).meta
    assert meta is not None
    for f in (src, st.meta_path(src)):
        shutil.copy(f, tmp_path / f.name)
    recs = st.decode_arbiter_records((GOLDEN_DIR / meta.arbiter_file).read_bytes())
    replies = [i for i, r in enumerate(recs) if r.stream == st.ARB_TO_ROVER]
    idx = next(n for n, i in enumerate(replies)
               if getattr(arb.decode(recs[i].payload), "epoch", None) == 2)
    i = replies[idx]
    msg = arb.decode(recs[i].payload)
    assert isinstance(msg, arb.Reply)
    recs[i] = dataclasses.replace(recs[i], payload=arb.encode(
        dataclasses.replace(msg, epoch=msg.epoch + 1)))
    (tmp_path / meta.arbiter_file).write_bytes(st.encode_arbiter_records(recs))
    dst = tmp_path / src.name
    assert sitl_main(["replay", str(dst), "--against", "companion"]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out
    assert f"first divergence: arbiter->rover Reply[{idx}] at t=" in out
    assert ": epoch: recorded 3, produced 2" in out
    res = st.replay(st.load_trace(dst), "companion")
    assert res.diff.fields_by_kind() == {"arbiter->rover Reply": {"epoch": 1}}
    # fed to the rover instead, the wrong epoch changes what the rover says next
    res = st.replay(st.load_trace(dst), "sitl")
    assert not res.diff.ok and res.diff.first is not None
    assert res.diff.first.kind == "rover->arbiter Request"
    assert res.diff.first.field == "epoch_seen"


def test_mutated_setpoint_encoder_fails_the_ardupilot_role_swap_replay(capsys, monkeypatch):
    """A copy of the setpoint encoder with one line changed (yaw + 1 mrad): the ArduPilot
    role-swap replay against the companion names SET_POSITION_TARGET_LOCAL_NED and yaw; the
    arbiter messages stay identical."""
    src = inspect.getsource(setpoints.position_target_local_ned)
    line = "        yaw or 0.0,\n"
    assert src.count(line) == 1
    ns = dict(vars(setpoints))
    exec(compile(src.replace(line, "        (yaw or 0.0) + 0.001,\n"),
                 "<mutated position_target_local_ned>", "exec"), ns)
    monkeypatch.setattr(setpoints, "position_target_local_ned", ns["position_target_local_ned"])
    path = _golden("ardupilot_role_swap")
    assert sitl_main(["replay", str(path), "--against", "companion"]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out
    assert ("first divergence: SET_POSITION_TARGET_LOCAL_NED[0] at t=1767225603.000000 s: "
            "yaw: recorded 1.5707963705062866, produced 1.5717962980270386") in out
    res = st.replay(st.load_trace(path), "companion")
    assert res.diff.fields_by_kind() == {"SET_POSITION_TARGET_LOCAL_NED": {"yaw": 140}}
    assert all(c.identical == c.expected > 0 for k, c in res.diff.counts.items()
               if k.startswith(("arbiter->", "quad->")))


def test_arbiter_record_file_round_trip_and_refusals():
    data = (GOLDEN_DIR / "px4_role_swap.arb").read_bytes()
    recs = st.decode_arbiter_records(data)
    assert st.encode_arbiter_records(recs) == data and data.startswith(st.ARB_MAGIC)
    assert {r.stream for r in recs} == set(st.ARB_STREAMS)
    with pytest.raises(ValueError, match="magic"):
        st.decode_arbiter_records(b"junk" + data)
    with pytest.raises(ValueError, match=r"truncated|bad"):
        st.decode_arbiter_records(data[:-3])
