"""The structure-aware fuzz harness (tools/fuzz/fuzz_protocols.py, targets in
tools/fuzz/protocol_targets.py): its seeds and every finding so far run clean, it detects the
bugs it found when they are put back, hypothesis drives it with random programs (the same
splicing, no libFuzzer needed), and a bounded atheris run (``slow``) finds nothing.

``python -m pytest -q -m slow tests/test_fuzz_harness.py`` runs the slow ones.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols.mavlink import codec
from protocols.mavlink.codec import BadFrame

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tools.fuzz import fuzz_protocols, protocol_targets  # noqa: E402

SLOW_ONLY = pytest.mark.skipif("'slow' not in (config.getoption('markexpr') or '')",
                               reason="slow: run with -m slow")

# Every finding, as the input that showed it (replayable: `fuzz_protocols.py --replay FILE`).
# 1. A damaged MAVLink header whose length ran past the datagram held back the intact frame
#    behind it; Codec.reset() counted that frame and dropped it (protocols/mavlink/codec.py).
CUT_HEADER_THEN_FRAME = bytes([0, 10, 0xFD, 200, 0, 0, 0, 1, 1, 0, 0, 0, 0x41])
# 2. rmw_zenoh_key with an unknown type name raised rosbags' KeyError, not LocalProtocolError
#    (protocols/ros2.py type_hash_rihs01).
UNKNOWN_ROS_TYPE = b"\x04\x00/rover/\x00cmd_vel\x00geometro_msgs/msg/Twist"
FINDINGS = [CUT_HEADER_THEN_FRAME, UNKNOWN_ROS_TYPE]


def test_seeds_and_every_finding_run_clean() -> None:
    for data in protocol_targets.seed_inputs() + FINDINGS:
        protocol_targets.one_input(data)


def test_the_harness_catches_the_reset_bug_when_it_is_put_back(monkeypatch) -> None:
    fixed = codec.Codec.reset
    monkeypatch.setattr(codec.Codec, "reset",
                        lambda self: [e for e in fixed(self) if isinstance(e, BadFrame)])
    with pytest.raises(protocol_targets.Finding, match="every byte"):
        protocol_targets.one_input(CUT_HEADER_THEN_FRAME)


def test_the_harness_catches_a_stray_exception_type(monkeypatch) -> None:
    from protocols import ros2

    def hash_like_before(typename: str) -> str:
        return ros2.typestore().hash_rihs01(typename)

    monkeypatch.setattr("protocols.zenoh_keys.type_hash_rihs01", hash_like_before)
    with pytest.raises(KeyError):
        protocol_targets.one_input(UNKNOWN_ROS_TYPE)


def test_templates_are_crc_correct_frames_of_the_handled_messages() -> None:
    c = codec.Codec()
    frames = [e for t in protocol_targets.templates() for e in c.receive_frames(t) + c.reset()]
    assert all(isinstance(f, codec.Frame) for f in frames)
    kinds = {f.msg.get_type() for f in frames}
    assert {"SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "HEARTBEAT", "ATTITUDE",
            "LOCAL_POSITION_NED", "ATTITUDE_TARGET", "COMMAND_ACK"} <= kinds
    crafted, _ = protocol_targets.build_stream(
        protocol_targets._Reader(bytes([0x80 | 3, 0x02, 5, 1, 2, 3, 4, 5, 9])), tlog=False)
    (ev,) = c.receive_frames(crafted) + c.reset()
    assert isinstance(ev, codec.Frame) and ev.header.signed  # fuzzed payload, correct CRC


def test_replay_reports_a_finding_with_exit_status_1(tmp_path, monkeypatch, capsys) -> None:
    ok, bad = tmp_path / "ok", tmp_path / "crash-x"
    ok.write_bytes(UNKNOWN_ROS_TYPE)
    bad.write_bytes(b"\x03\x01SA")
    assert fuzz_protocols.replay([ok]) == 0

    def boom(r: protocol_targets._Reader) -> None:
        raise protocol_targets.Finding("planted")

    monkeypatch.setattr(protocol_targets, "_FUZZERS", (boom,) * 5)
    assert fuzz_protocols.replay([ok, bad]) == 1
    assert "FINDING" in capsys.readouterr().out


_programs = st.binary(max_size=400)
_FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_SLOW = settings(max_examples=20_000, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow])


def _run_program(program: bytes) -> None:
    protocol_targets.one_input(program)


test_random_programs_run_clean = _FAST(given(_programs)(_run_program))
test_random_programs_run_clean_slow = pytest.mark.slow(SLOW_ONLY(
    _SLOW(given(_programs)(_run_program))))


@pytest.mark.slow
@SLOW_ONLY
@pytest.mark.skipif(importlib.util.find_spec("atheris") is None, reason="atheris not installed")
def test_bounded_atheris_run_finds_nothing(tmp_path) -> None:
    """30 s of libFuzzer with a fixed seed (replayable); prints runs and exec/s."""
    rc, stats, out = fuzz_protocols.run(30, 20261214, tmp_path)
    print(f"\natheris 30 s, seed 20261214: {stats}")
    assert rc == 0 and stats["crashes"] == 0, out[-4000:]
    assert stats["runs"] > 1000
