"""Parser resilience (issue 9 item 3): a damaged datagram does not cost the next intact one,
random input never raises, stream buffers are bounded.

- Datagram links (UDP, whole frames per datagram): the codec is reset at each datagram
  boundary, in the pure codec and in both adapters' real receive paths (the companion's
  :class:`~companion.mavlink_link.MavlinkLink` ``udpin`` and the SITL's ``_UdpLink``, each
  on a loopback socket). Each intact datagram follows a damaged one: truncated, 1–3 bit
  flips, or 1–64 bytes of random garbage. pymavlink's parser as ``mavutil udpin`` uses it
  (one byte stream across datagrams) is measured beside it.
- ≥ 10⁶ random chunks (numpy bytes, valid signed and unsigned frames spliced in so that the
  CRC-checked paths are reached) through the codec and the signing check: 0 exceptions.
- A stream (TCP) peer that sends garbage without end: the codec holds at most
  ``MAX_FRAME_LEN + MAX_BAD_RUN`` bytes between calls.

Every randomized test prints its seed; ``SKYLEASH_RANDOM_SEED=1`` draws a fresh one.
"""

from __future__ import annotations

import os
import random
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from sitl_mavlink_helpers import free_port

from protocols.mavlink import signing as sg
from protocols.mavlink.codec import MAX_BAD_RUN, MAX_FRAME_LEN, Codec, Frame

DAMAGE = ("truncated", "bitflip", "garbage")


def _seed(default: int) -> int:
    if os.environ.get("SKYLEASH_RANDOM_SEED"):
        return int.from_bytes(os.urandom(4), "little")
    return default


def attitude(codec: Codec, i: int) -> bytes:
    return codec.encode(codec.mav.attitude_encode(i, 0.01 * i, -0.02, 0.5, 0.0, 0.0, 0.0))


def damage(raw: bytes, kind: str, rng: random.Random) -> bytes:
    if kind == "truncated":
        return raw[:rng.randint(1, len(raw) - 1)]
    if kind == "bitflip":
        b = bytearray(raw)
        for bit in rng.sample(range(8 * len(b)), rng.randint(1, 3)):
            b[bit // 8] ^= 1 << (bit % 8)
        return bytes(b)
    return rng.randbytes(rng.randint(1, 64))


def datagram_pairs(seed: int, n: int, kind: str) -> tuple[list[bytes], set[int]]:
    """2n datagrams: damaged(frame 2k), intact(frame 2k+1); returns them and the intact ids
    (ATTITUDE.time_boot_ms)."""
    rng = random.Random(f"{seed}/{kind}")
    c = Codec(1, 1)
    out: list[bytes] = []
    for k in range(n):
        out.append(damage(attitude(c, 2 * k), kind, rng))
        out.append(attitude(c, 2 * k + 1))
    return out, {2 * k + 1 for k in range(n)}


def _report(capsys, title: str, rows: dict[str, tuple[int, int]]) -> None:
    with capsys.disabled():
        print(f"\n{title}")
        for k, (ok, n) in rows.items():
            print(f"  {k:38s} {ok}/{n} = {100 * ok / n:.2f} %")


# -- datagram boundaries -------------------------------------------------------------------

@pytest.mark.timeout(120)
def test_reset_per_datagram_recovers_the_intact_datagram_after_each_damaged_one(capsys):
    seed, n = _seed(9001), 5000
    rows: dict[str, tuple[int, int]] = {}
    extra: dict[str, int] = {}
    for kind in DAMAGE:
        dgrams, intact = datagram_pairs(seed, n, kind)
        for mode in ("reset", "no reset", "pymavlink stream"):
            got: list[int] = []
            if mode == "pymavlink stream":
                p = mav.MAVLink(None, 255, 0)
                p.robust_parsing = True
                for d in dgrams:
                    got += [m.time_boot_ms for m in p.parse_buffer(d) or []
                            if m.get_type() == "ATTITUDE"]
            else:
                c = Codec()
                for d in dgrams:
                    evs = c.receive_frames(d) + (c.reset() if mode == "reset" else [])
                    got += [e.msg.time_boot_ms for e in evs if isinstance(e, Frame)]
            ok = sum(1 for t in got if t in intact)
            # with the reset nothing but the intact frames comes out; without it a frame cut
            # one byte short can be completed by the next datagram's 0xFD (1 in 256 when its
            # CRC's high byte is 0xFD) -- and then that datagram's own frame is lost
            assert len(got) == ok or mode != "reset", f"{kind}: a damaged frame was decoded"
            rows[f"{kind:9s} {mode}"] = (ok, n)
            extra[f"{kind:9s} {mode}"] = len(got) - ok
        assert rows[f"{kind:9s} reset"][0] >= 0.999 * n
    _report(capsys, f"intact datagrams parsed after a damaged one, seed {seed}:", rows)
    with capsys.disabled():
        print(f"  frames decoded from damaged datagrams: {extra}")
    # the comparison the reset exists for: one stream across datagrams loses frames
    assert rows["truncated pymavlink stream"][0] < 0.5 * n


def _send_all(tx: socket.socket, dst: tuple[str, int], dgrams: list[bytes],
              drain) -> None:
    for i in range(0, len(dgrams), 64):   # bursts the socket buffer holds, then read
        for d in dgrams[i:i + 64]:
            tx.sendto(d, dst)
        drain()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and drain():
        pass


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", DAMAGE)
def test_companion_udp_link_resets_at_each_datagram(kind, capsys):
    from companion.mavlink_link import MavlinkLink, parse_url

    seed, n = _seed(9002), 2000
    dgrams, intact = datagram_pairs(seed, n, kind)
    port = free_port()
    link = MavlinkLink(parse_url(f"udpin:127.0.0.1:{port}")).open()
    got: list[int] = []
    real = link._on_frame

    def on_frame(fr, now):
        if fr.msg.get_type() == "ATTITUDE":
            got.append(fr.msg.time_boot_ms)
        real(fr, now)
    link._on_frame = on_frame   # type: ignore[method-assign]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        _send_all(tx, ("127.0.0.1", port), dgrams, lambda: link.poll(time.monotonic()))
    finally:
        tx.close()
        link.close()
    ok = sum(1 for t in got if t in intact)
    assert len(got) == ok, "a damaged frame was decoded"
    _report(capsys, f"companion udpin, {kind}, seed {seed}:", {"intact parsed": (ok, n)})
    assert ok >= 0.999 * n


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", DAMAGE)
def test_sitl_udp_link_resets_at_each_datagram(kind, capsys):
    from sitl.mavlink_serve import open_link, parse_endpoint

    seed, n = _seed(9003), 2000
    dgrams, intact = datagram_pairs(seed, n, kind)
    port = free_port()
    link = open_link(parse_endpoint(f"udpin:127.0.0.1:{port}"))
    got: list[int] = []

    def drain() -> int:
        frames = link.readable(link.sockets()[0])
        got.extend(f.msg.time_boot_ms for f in frames if f.msg.get_type() == "ATTITUDE")
        return len(frames)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        _send_all(tx, ("127.0.0.1", port), dgrams, drain)
    finally:
        tx.close()
        link.close()
    ok = sum(1 for t in got if t in intact)
    assert len(got) == ok, "a damaged frame was decoded"
    _report(capsys, f"SITL udpin, {kind}, seed {seed}:", {"intact parsed": (ok, n)})
    assert ok >= 0.999 * n


# -- random chunks ---------------------------------------------------------------------------

@pytest.mark.timeout(180)
def test_a_million_random_chunks_raise_nothing(capsys):
    """Random bytes in random chunks (1–64 B); one chunk in 20 gets a valid frame spliced in
    (a third of them signed, some with the key, some not); a reset every 16 chunks (the
    datagram path) and long stretches without (the stream path). Every decoded frame also
    goes through the signing check."""
    seed = _seed(9004)
    n_chunks = 1_000_000
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 65, size=n_chunks)
    data = rng.integers(0, 256, size=int(sizes.sum()), dtype=np.uint8).tobytes()
    splice = rng.random(n_chunks) < 0.05
    resets = rng.random(n_chunks) < 1 / 16
    key = bytes(range(32))
    tx = Codec(1, 1)
    signer = sg.SigningState(sg.SigningParams(key), timestamp=10**12)
    other = sg.SigningState(sg.SigningParams(bytes(32)), timestamp=10**12)
    pool = []
    for i in range(64):
        raw = attitude(tx, i)
        pool += [raw, signer.sign(raw, 0), other.sign(raw, 0)]
    rx = Codec()
    check = sg.SigningState(sg.SigningParams(key), timestamp=10**12)
    errors: list[str] = []
    frames = verdicts = 0
    pos = 0
    t0 = time.perf_counter()
    for i in range(n_chunks):
        end = pos + int(sizes[i])
        chunk = data[pos:end]
        pos = end
        if splice[i]:
            f = pool[i % len(pool)]
            cut = i % (len(chunk) + 1)
            chunk = chunk[:cut] + f + chunk[cut:]
        try:
            evs = rx.receive_frames(chunk)
            if resets[i]:
                evs += rx.reset()
            for e in evs:
                if isinstance(e, Frame):
                    frames += 1
                    check.check(e, 10**12)
                    verdicts += 1
        except Exception as exc:   # the figure: must stay 0
            errors.append(f"chunk {i}: {type(exc).__name__}: {exc}")
    dt = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n{n_chunks} random chunks ({len(data) / 1e6:.1f} MB + spliced frames), seed "
              f"{seed}: {len(errors)} exceptions, {frames} frames decoded, signing verdicts "
              f"{ {v.value: c for v, c in check.stats.items()} }, codec bad regions "
              f"{sum(rx.stats.bad.values())}, unknown ids {rx.stats.unknown_frames}; {dt:.1f} s")
    assert not errors, errors[:5]
    assert frames >= splice.sum() * 0.5     # the spliced frames did reach the decoder
    assert check.stats[sg.Verdict.ACCEPTED] > 0 and check.stats[sg.Verdict.BAD_SIGNATURE] > 0


# -- bounded stream buffers -----------------------------------------------------------------

BOUND = MAX_FRAME_LEN + MAX_BAD_RUN


def _adversarial_streams(rng: np.random.Generator) -> dict[str, bytes]:
    """Garbage designed to be held: random bytes; headers announcing the longest frame and
    never finishing it; an unknown-id frame waiting for its confirmation marker, repeated;
    no start marker at all."""
    max_hdr = bytes([0xFD, 255, 1, 0, 0, 1, 1]) + (8_000_000).to_bytes(3, "little")
    v1 = bytes([0xFE, 255, 0, 1, 1, 0])
    return {
        "random": rng.integers(0, 256, size=4_000_000, dtype=np.uint8).tobytes(),
        "long v2 headers": (max_hdr + bytes(200)) * 20_000,
        "v1 headers": (v1 + bytes(250)) * 16_000,
        "no marker": bytes(rng.integers(0, 0xFD, size=4_000_000, dtype=np.uint8)),
    }


@pytest.mark.timeout(120)
def test_stream_codec_buffer_is_bounded_whatever_the_peer_sends(capsys):
    seed = _seed(9005)
    rng = np.random.default_rng(seed)
    peaks = {}
    for name, stream in _adversarial_streams(rng).items():
        c = Codec()
        peak = 0
        sizes = rng.integers(1, 4096, size=len(stream) // 512 + 1)
        pos = 0
        for s in sizes:
            if pos >= len(stream):
                break
            c.receive_frames(stream[pos:pos + int(s)])
            pos += int(s)
            peak = max(peak, c.buffered_bytes)
        peaks[name] = (peak, len(stream))
        assert peak <= BOUND, f"{name}: {peak} bytes held"
    with capsys.disabled():
        print(f"\nstream codec, bytes held between calls (bound {BOUND}), seed {seed}:")
        for k, (peak, total) in peaks.items():
            print(f"  {k:16s} peak {peak} B after {total / 1e6:.1f} MB")


@pytest.mark.timeout(60)
def test_companion_tcp_link_holds_a_bounded_buffer_against_endless_garbage():
    """A real TCP peer (the test) streams 8 MB of garbage at the companion's ``tcp:`` link;
    the link keeps polling, holds ≤ BOUND bytes, and still decodes the frame sent after."""
    from companion.mavlink_link import MavlinkLink, parse_url

    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    link = MavlinkLink(parse_url(f"tcp:127.0.0.1:{port}")).open()
    conn, _ = srv.accept()
    conn.setblocking(False)
    rng = np.random.default_rng(_seed(9006))
    garbage = rng.integers(0, 256, size=8_000_000, dtype=np.uint8).tobytes()
    got: list[str] = []
    real = link._on_frame

    def on_frame(fr, now):
        got.append(fr.msg.get_type())
        real(fr, now)
    link._on_frame = on_frame   # type: ignore[method-assign]
    peak = 0
    try:
        view = memoryview(garbage)
        while view:
            try:
                view = view[conn.send(view[:65536]):]
            except BlockingIOError:
                pass
            link.poll(time.monotonic())
            peak = max(peak, link.codec.buffered_bytes)
        c = Codec(1, 1)
        conn.setblocking(True)
        conn.sendall(bytes(300) + attitude(c, 42) * 2)   # zeros end any pending frame
        deadline = time.monotonic() + 5
        while "ATTITUDE" not in got and time.monotonic() < deadline:
            link.poll(time.monotonic())
            peak = max(peak, link.codec.buffered_bytes)
            time.sleep(0.01)
    finally:
        link.close()
        conn.close()
        srv.close()
    assert peak <= BOUND
    assert "ATTITUDE" in got


def test_receive_datagram_is_receive_frames_then_reset():
    """The datagram shortcut (one whole good frame, nothing buffered) gives the events and
    counts of the full path, whatever came before: intact, damaged, truncated, two frames in
    one datagram, unknown ids, junk (seeded; ``SKYLEASH_SEED`` replays others)."""
    seed = _seed(11)
    print(f"seed {seed}")
    rng = random.Random(seed)
    enc = Codec(1, 1)
    kinds = ("intact", "bitflip", "truncated", "junk", "pair", "unknown")
    pairs = [(Codec(), Codec()),   # and one decoding only HEARTBEAT: ATTITUDE is NOT_DECODED
             (Codec(decode_only=frozenset({0})), Codec(decode_only=frozenset({0})))]
    for i in range(4000):
        raw = attitude(enc, i)
        kind = rng.choice(kinds)
        if kind == "pair":
            raw += attitude(enc, i)
        elif kind == "unknown":
            raw = bytes([0xFD, 4, 0, 0, 1, 1, 1, 0xFF, 0xFF, 0x00]) + bytes(6)
        elif kind != "intact":
            raw = damage(raw, kind, rng)
        for fast, full in pairs:
            a = fast.receive_datagram(raw)
            b = full.receive_frames(raw) + full.reset()
            assert [(type(e).__name__, e.raw, getattr(e, "reason", None)) for e in a] == \
                   [(type(e).__name__, e.raw, getattr(e, "reason", None)) for e in b], (i, kind)
    for fast, full in pairs:
        assert fast.stats == full.stats
    assert pairs[0][0].stats.messages > 1000 and pairs[1][0].stats.not_decoded > 1000
