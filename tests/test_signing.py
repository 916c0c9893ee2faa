"""MAVLink 2 signing (issue 9 item 1): the attack classes, bit-flip recovery, key files, the
persisted timestamps, and pymavlink's own check as the mutation the tests must catch.

Every attack class is measured as *setpoints accepted* by a receiver (our Codec + the
verify-first :class:`protocols.mavlink.signing.SigningState`) and must be 0, each beside a
positive control (the genuine frame is accepted) so the test can fail. The forged future
timestamp is also run against pymavlink 2.4.50's ``check_signature``, which stores the
timestamp before it checks the hash: there the genuine stream is locked out, here not.
"""

from __future__ import annotations

import logging
import os
import random
import stat
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from companion.mavlink_signing import (
    LinkSigning,
    SigningSetupError,
    TimestampStore,
    load_key,
    timestamp_path,
)
from protocols.errors import LocalProtocolError
from protocols.mavlink import signing as sg
from protocols.mavlink.codec import Codec, Frame

KEY = bytes(range(1, 33))
WRONG_KEY = bytes(range(101, 133))
T0 = sg.timestamp_from_unix(1.7e9)   # a fixed "now" (2023-11) in signing units
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


def setpoint(codec: Codec, i: int = 0):
    return codec.mav.set_position_target_local_ned_encode(
        i, 1, 1, mav.MAV_FRAME_LOCAL_NED, 2552, float(i), 0.0, -6.0, 0, 0, 0, 0, 0, 0, 0.0, 0)


class Sender:
    """The companion's side: a codec plus a signing state (its own clock)."""

    def __init__(self, key: bytes = KEY, *, sysid: int = 1, compid: int = 191, link_id: int = 0,
                 now_ts: int = T0) -> None:
        self.codec = Codec(sysid, compid)
        self.state = sg.SigningState(sg.SigningParams(key, link_id=link_id), timestamp=now_ts)
        self.now_ts = now_ts
        self.i = 0

    def unsigned(self) -> bytes:
        self.i += 1
        return self.codec.encode(setpoint(self.codec, self.i))

    def signed(self) -> bytes:
        return self.state.sign(self.unsigned(), self.now_ts)


class Receiver:
    """The autopilot's side: our codec, then the verify-first check; counts setpoints acted
    on. ``datagram``: reset the parser at each feed (UDP), else one stream."""

    def __init__(self, key: bytes = KEY, *, now_ts: int = T0, datagram: bool = True) -> None:
        self.codec = Codec()
        self.state = sg.SigningState(sg.SigningParams(key), timestamp=now_ts)
        self.now_ts = now_ts
        self.datagram = datagram
        self.accepted: list = []

    def feed(self, data: bytes) -> int:
        events = self.codec.receive_frames(data)
        if self.datagram:
            events += self.codec.reset()
        n = 0
        for ev in events:
            if isinstance(ev, Frame) and self.state.check(ev, self.now_ts).ok:
                if ev.msg.get_type() == SETPOINT:
                    self.accepted.append(ev.msg)
                    n += 1
        return n


class PymavlinkReceiver:
    """pymavlink 2.4.50's own signing check (``MAVLink.parse_buffer`` with a key), robust
    parsing as mavutil uses it: the oracle of the lock-out bug."""

    def __init__(self, key: bytes = KEY, *, now_ts: int = T0) -> None:
        self.mav = mav.MAVLink(None, 1, 1)
        self.mav.robust_parsing = True
        self.mav.signing.secret_key = key
        self.mav.signing.timestamp = now_ts
        self.accepted: list = []

    def feed(self, data: bytes) -> int:
        n = 0
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == SETPOINT:
                self.accepted.append(m)
                n += 1
        return n


def frame_of(raw: bytes) -> Frame:
    fr = Codec().decode_frame(raw)
    assert isinstance(fr, Frame), fr
    return fr


# -- the signing primitives --------------------------------------------------------------------

def test_our_signature_is_bit_identical_to_pymavlinks_and_verifies_there():
    c = Codec(1, 191)
    raw = c.encode(c.mav.heartbeat_encode(18, 8, 0, 0, 4))
    ours = sg.SigningState(sg.SigningParams(KEY, link_id=3), timestamp=T0).sign(raw, 0)
    m = mav.MAVLink(None, 1, 191)
    m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = KEY, True, 3
    m.signing.timestamp = T0 + 1
    assert bytes(m.heartbeat_encode(18, 8, 0, 0, 4).pack(m)) == ours
    rx = PymavlinkReceiver()
    assert [x.get_type() for x in rx.mav.parse_buffer(ours)] == ["HEARTBEAT"]
    assert rx.mav.signing.goodsig_count == 1
    assert sg.trailer(ours)[:2] == (3, T0 + 1)


def test_outgoing_timestamps_strictly_increase_and_follow_the_clock():
    s = Sender()
    ts = [sg.trailer(s.signed())[1] for _ in range(5)]
    assert ts == [T0 + 1 + k for k in range(5)]
    s.now_ts = T0 + 10**6                                  # the clock moved on 10 s
    assert sg.trailer(s.signed())[1] == T0 + 10**6
    s.now_ts = T0                                          # ... and back: never backwards
    assert sg.trailer(s.signed())[1] == T0 + 10**6 + 1


def test_the_key_stays_out_of_repr_and_bad_params_are_refused():
    p = sg.SigningParams(KEY)
    assert KEY.hex() not in repr(p) and repr(KEY) not in repr(p)
    for bad in ({"key": b"short"}, {"key": KEY, "link_id": 256}):
        with pytest.raises(LocalProtocolError):
            sg.SigningParams(**bad)


# -- the attack classes: 0 setpoints accepted --------------------------------------------------

def test_unsigned_setpoints_are_refused_but_whitelisted_radio_status_passes():
    s, r = Sender(), Receiver()
    assert r.feed(s.signed()) == 1                         # control
    assert sum(r.feed(s.unsigned()) for _ in range(100)) == 0
    assert r.state.stats[sg.Verdict.UNSIGNED] == 100
    radio = s.codec.encode(s.codec.mav.radio_status_encode(200, 180, 255, 10, 5, 0, 0))
    assert r.state.check(frame_of(radio), T0) is sg.Verdict.UNSIGNED_ALLOWED
    hb = s.codec.encode(s.codec.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert r.state.check(frame_of(hb), T0) is sg.Verdict.UNSIGNED      # not whitelisted


def test_wrong_key_is_refused():
    good, bad, r = Sender(), Sender(WRONG_KEY), Receiver()
    assert r.feed(good.signed()) == 1
    assert sum(r.feed(bad.signed()) for _ in range(100)) == 0
    assert r.state.stats[sg.Verdict.BAD_SIGNATURE] == 100


def test_byte_exact_replay_is_refused():
    s, r = Sender(), Receiver()
    captured = [s.signed() for _ in range(20)]
    assert sum(r.feed(f) for f in captured) == 20
    assert sum(r.feed(f) for f in captured for _ in range(5)) == 0
    assert r.state.stats[sg.Verdict.REPLAY] == 100


def test_reordered_older_frames_are_refused():
    s, r = Sender(), Receiver()
    frames = [s.signed() for _ in range(50)]
    assert r.feed(frames[-1]) == 1                         # the newest arrives first
    assert sum(r.feed(f) for f in frames[:-1]) == 0        # every older one is stale
    assert r.feed(s.signed()) == 1                         # the stream goes on


def test_mavlink1_downgrade_is_refused():
    s, r = Sender(), Receiver()
    v1 = [bytes(setpoint(s.codec, i).pack(s.codec.mav, force_mavlink1=True)) for i in range(50)]
    assert all(raw[0] == 0xFE for raw in v1)
    assert sum(r.feed(raw) for raw in v1) == 0
    assert r.state.stats[sg.Verdict.MAVLINK1] == 50
    assert r.feed(s.signed()) == 1


def test_stale_new_stream_is_refused_61_s_behind_accepted_59_s():
    r = Receiver(now_ts=T0)
    stale = Sender(sysid=1, compid=191, link_id=7, now_ts=T0 - 61 * sg.UNITS_PER_S)
    assert sum(r.feed(stale.signed()) for _ in range(20)) == 0
    assert r.state.stats[sg.Verdict.STALE_STREAM] == 20
    recent = Sender(sysid=1, compid=191, link_id=8, now_ts=T0 - 59 * sg.UNITS_PER_S)
    assert r.feed(recent.signed()) == 1                    # control: inside the minute


def _forged_future(genuine: Sender, hours: float = 1.0) -> bytes:
    """No key: a copy of the genuine stream's next frame with the timestamp moved ahead and
    the signature field garbage (the CRC does not cover the trailer)."""
    raw = bytearray(genuine.signed())
    ts = sg.trailer(bytes(raw))[1] + int(hours * 3600 * sg.UNITS_PER_S)
    raw[-12:-6] = ts.to_bytes(6, "little")
    raw[-6:] = os.urandom(6)
    return bytes(raw)


@pytest.mark.parametrize("receiver", ["ours", "pymavlink-2.4.50"])
def test_forged_future_timestamp_does_not_lock_the_genuine_stream_out(receiver):
    s = Sender()
    r: Receiver | PymavlinkReceiver = Receiver() if receiver == "ours" else PymavlinkReceiver()
    assert r.feed(s.signed()) == 1
    assert r.feed(_forged_future(s)) == 0                  # the forgery itself: refused
    after = sum(r.feed(s.signed()) for _ in range(100))
    if receiver == "ours":
        assert after == 100
    else:
        # the bug this layer exists for: pymavlink stored the forged timestamp before it
        # compared the hash, so every genuine frame for the next hour is "old"
        assert after == 0, "pymavlink no longer locks out; update reliability.md §1"


def test_signed_frame_damaged_in_its_trailer_does_not_lock_out():
    """A natural bit flip in the timestamp field (the CRC does not cover it)."""
    s, r = Sender(), Receiver()
    raw = bytearray(s.signed())
    raw[-8] ^= 0x40                                        # timestamp byte 4: ≈ 1.5 h ahead
    assert r.feed(bytes(raw)) == 0
    assert r.state.stats[sg.Verdict.BAD_SIGNATURE] == 1
    assert sum(r.feed(s.signed()) for _ in range(10)) == 10


# -- bit flips: ≥ 98 % of the intact frames recovered ------------------------------------------

def _flip(raw: bytes, rng: random.Random) -> bytes:
    b = bytearray(raw)
    for bit in rng.sample(range(8 * len(b)), rng.randint(1, 3)):
        b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


def bit_flip_run(make: Callable[[], Receiver | PymavlinkReceiver], seed: int, n: int,
                 *, datagram: bool) -> tuple[int, int]:
    """(intact frames accepted, damaged frames accepted) for ``n`` pairs: a signed setpoint
    hit by 1–3 random bit flips, then an intact one; each setpoint's x is its index. Stream
    mode: all bytes one stream (a frame may then come out one feed later)."""
    rng = random.Random(seed)
    s, r = Sender(), make()
    intact: set[float] = set()
    for _ in range(n):
        damaged = _flip(s.signed(), rng)
        good = s.signed()
        intact.add(float(s.i))
        if datagram:
            r.feed(damaged)
            r.feed(good)
        else:
            r.feed(damaged + good)
    xs = [m.x for m in r.accepted]
    ok = sum(1 for x in xs if x in intact)
    return ok, len(xs) - ok


@pytest.mark.timeout(120)
def test_bit_flips_before_each_frame_cost_at_most_2_percent(capsys):
    seed = int.from_bytes(os.urandom(4), "little") if os.environ.get("SKYLEASH_RANDOM_SEED") \
        else 20261214
    n = 5000
    rows = {}
    for name, datagram in (("datagram", True), ("stream", False)):
        ok, bad = bit_flip_run(lambda d=datagram: Receiver(datagram=d), seed, n,
                               datagram=datagram)
        rows[f"ours/{name}"] = (ok, bad)
        assert bad == 0, f"a damaged frame was accepted as a setpoint ({name})"
        assert ok >= 0.98 * n, f"{name}: {ok}/{n} intact frames accepted"
    ok, bad = bit_flip_run(PymavlinkReceiver, seed, n, datagram=False)
    rows["pymavlink-2.4.50/stream"] = (ok, bad)
    # the same harness catches the stock check's lock-out
    assert ok < 0.5 * n, f"pymavlink recovered {ok}/{n}: the harness no longer shows lock-out"
    with capsys.disabled():
        print(f"\nbit flips (1-3 per damaged frame), seed {seed}, {n} pairs:")
        for k, (ok, bad) in rows.items():
            print(f"  {k:26s} intact accepted {ok}/{n} = {100 * ok / n:.2f} %, damaged "
                  f"accepted {bad}")


# -- key files ---------------------------------------------------------------------------------

def _keyfile(tmp_path: Path, data: bytes, mode: int = 0o600, name: str = "k") -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    p.chmod(mode)
    return p


def test_key_file_raw_and_hex_accepted(tmp_path):
    assert load_key(_keyfile(tmp_path, KEY, name="raw")) == KEY
    assert load_key(_keyfile(tmp_path, KEY.hex().encode() + b"\n", name="hex")) == KEY


@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
@pytest.mark.parametrize(("data", "mode", "why"), [
    (KEY, 0o644, "accessible by group or others"),
    (KEY, 0o640, "accessible by group or others"),
    (KEY, 0o602, "accessible by group or others"),
    (KEY[:31], 0o600, "has 31 bytes"),
    (KEY + b"x", 0o600, "has 33 bytes"),
    (b"z" * 64, 0o600, "not hexadecimal"),
    (b"", 0o600, "has 0 bytes"),
])
def test_key_file_refused_with_a_clear_reason(tmp_path, data, mode, why):
    with pytest.raises(SigningSetupError, match=why):
        load_key(_keyfile(tmp_path, data, mode))


def test_missing_key_file_and_directory_refused(tmp_path):
    with pytest.raises(SigningSetupError, match="does not exist"):
        load_key(tmp_path / "nope")
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SigningSetupError, match="not a regular file"):
        load_key(d)


def test_companion_cli_refuses_a_readable_key_and_never_prints_it(tmp_path, capsys):
    from companion import cli
    p = _keyfile(tmp_path, KEY.hex().encode(), 0o644)
    with pytest.raises(SystemExit) as e:
        cli.main(["--signing-key", str(p), "--zenoh", ""])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "accessible by group or others" in err and "chmod 600" in err
    assert KEY.hex() not in err


def test_serve_cli_refuses_a_short_key(tmp_path, capsys):
    from sitl.__main__ import main
    p = _keyfile(tmp_path, KEY[:16], 0o600)
    assert main(["serve", "--no-rover", "--signing-key", str(p)]) == 2
    assert "has 16 bytes" in capsys.readouterr().err


# -- timestamps persisted across restarts ------------------------------------------------------

class FakeClocks:
    def __init__(self, unix_s: float) -> None:
        self.unix_s, self.mono_s = unix_s, 0.0

    def wall(self) -> float:
        return self.unix_s

    def mono(self) -> float:
        return self.mono_s


def _link(tmp_path: Path, clocks: FakeClocks) -> LinkSigning:
    return LinkSigning(sg.SigningParams(KEY), TimestampStore(tmp_path / "key.timestamp"),
                       clock=clocks.wall, monotonic=clocks.mono)


def test_timestamps_survive_a_clean_restart_with_the_clock_set_back(tmp_path):
    clocks = FakeClocks(1.7e9)
    a = _link(tmp_path, clocks)
    c = Codec(1, 191)
    last = max(sg.trailer(a.sign(c.encode(setpoint(c, i))))[1] for i in range(100))
    # a peer's frame accepted just before the restart (its stream is persisted too)
    peer = Sender(now_ts=sg.timestamp_from_unix(clocks.unix_s))
    captured = peer.signed()
    assert a.accept(frame_of(captured))
    a.close()
    clocks.unix_s -= 3600.0                                # the clock went back an hour
    b = _link(tmp_path, clocks)
    assert sg.trailer(b.sign(c.encode(setpoint(c, 0))))[1] == last + 1
    assert not b.accept(frame_of(captured))                # still a replay after the restart
    assert b.state.stats[sg.Verdict.REPLAY] == 1
    assert b.accept(frame_of(peer.signed()))


def test_timestamps_survive_a_crash_between_saves(tmp_path):
    clocks = FakeClocks(1.7e9)
    a = _link(tmp_path, clocks)
    c = Codec(1, 191)
    a.sign(c.encode(setpoint(c)))
    clocks.mono_s += 11.0                                  # one periodic save is due
    a.sign(c.encode(setpoint(c)))
    assert timestamp_path(tmp_path / "key").exists()
    # 9.9 s more of frames, at 1 kHz, with no save, then a crash (no close)
    last = 0
    for _ in range(9900):
        clocks.unix_s += 0.001
        clocks.mono_s += 0.001
        last = sg.trailer(a.sign(c.encode(setpoint(c))))[1]
    clocks.unix_s -= 100.0                                 # and the clock is wrong at boot
    b = _link(tmp_path, clocks)
    assert sg.trailer(b.sign(c.encode(setpoint(c))))[1] > last


def test_the_saved_file_never_winds_back_and_is_not_world_readable(tmp_path):
    store = TimestampStore(tmp_path / "k.timestamp")
    store.save(1000, {(1, 191, 0): 900})
    store.save(10, {(1, 191, 0): 5, (1, 1, 0): 7})
    assert store.load() == (1000, {(1, 191, 0): 900, (1, 1, 0): 7})
    assert stat.S_IMODE(store.path.stat().st_mode) & 0o077 == 0


def test_a_corrupt_timestamp_file_falls_back_to_the_clock(tmp_path, caplog):
    p = tmp_path / "key.timestamp"
    p.write_text("{not json")
    clocks = FakeClocks(1.7e9)
    with caplog.at_level(logging.WARNING, "skyleash.signing"):
        link = _link(tmp_path, clocks)
    assert "unusable" in caplog.text
    assert link.state.timestamp == sg.timestamp_from_unix(1.7e9)


def test_refusals_are_logged_once_a_second_per_kind_without_the_key(tmp_path, caplog):
    clocks = FakeClocks(1.7e9)
    link = _link(tmp_path, clocks)
    s = Sender(WRONG_KEY, now_ts=sg.timestamp_from_unix(clocks.unix_s))
    with caplog.at_level(logging.WARNING, "skyleash.signing"):
        for _ in range(50):
            assert not link.accept(frame_of(s.signed()))
        clocks.mono_s += 1.5
        assert not link.accept(frame_of(s.signed()))
    lines = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(lines) == 2 and "+49 more" in lines[1]
    assert all(KEY.hex() not in ln and WRONG_KEY.hex() not in ln for ln in lines)
    assert link.state.refused() == {"bad_signature": 51}
