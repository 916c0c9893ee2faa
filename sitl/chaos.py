"""A seeded UDP chaos proxy: loss, burst loss, duplication, reordering, delay with jitter,
corruption, truncation and blackout windows, each direction with its own configuration and
its own random stream (reliability note §7.1; ``tc netem`` is not available here).

Two layers, as STYLE rule 1 asks:

- :class:`ChaosChannel` is the decision logic of one direction, pure: ``arrive(data, now)``
  returns which datagrams go out when and how they were changed; the random draws come from a
  ``numpy.random.Generator`` seeded once, a fixed number per datagram (so the same seed and
  the same arrivals give the same output, whatever the wall clock did, and turning one fault
  on does not reshuffle the draws of another).
- :class:`ChaosProxy` is the socket runner: one thread and a ``selectors`` loop that reads both
  sockets without blocking, hands every datagram to its direction's channel and sends what is
  due from a heap. ``python -m sitl chaos --listen … --forward …`` runs it as a process
  (stopped by SIGTERM/SIGINT, the summary printed and written with ``--summary``).

Topology. The proxy listens on ``listen`` and forwards to ``forward``: a datagram arriving on
the listen socket goes through the ``fwd`` channel and out of the forward socket to
``forward``; one arriving on the forward socket (the answer of the ``forward`` peer) goes
through the ``back`` channel and out of the listen socket to whoever spoke to ``listen``
last. Between ``skyleash-sitl serve --mavlink udpout:127.0.0.1:P`` and
``skyleash-companion --mavlink udpin:127.0.0.1:Q``: ``--listen 127.0.0.1:P --forward
127.0.0.1:Q``; ``fwd`` is then the telemetry (SITL → companion), ``back`` the setpoints.

Clock. ``now`` is seconds on any monotonic clock; the runner uses ``time.monotonic()`` minus
its start, so blackout windows count from the proxy's start.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import itertools
import json
import logging
import math
import selectors
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

log = logging.getLogger("sitl.chaos")

MAX_FLIPS = 8
"""The most bits :class:`ChaosChannel` flips in one corrupted datagram."""
N_DRAWS = 11 + MAX_FLIPS
"""Uniform draws per datagram (module docstring: a fixed number)."""
ACTIONS = ("received", "forwarded", "blackout", "burst_loss", "loss", "corrupted", "truncated",
           "delayed", "reordered", "duplicated")
"""The counters of :attr:`ChaosChannel.counts`, in the summary's order."""


class ChaosConfigError(ValueError):
    """An impossible chaos configuration (our caller's mistake)."""


@dataclasses.dataclass(frozen=True)
class ChaosConfig:
    """The faults of one direction. Probabilities are per datagram, in [0, 1]."""

    loss: float = 0.0
    """Independent loss probability."""
    burst_enter: float = 0.0
    """Gilbert–Elliott burst loss: P(good → bad) per datagram (0: no burst model)."""
    burst_exit: float = 0.5
    """P(bad → good) per datagram; the mean burst is 1/burst_exit datagrams."""
    burst_loss: float = 1.0
    """Loss probability in the bad state (the good state loses none beyond ``loss``)."""
    duplicate: float = 0.0
    """Probability of sending a second copy (its own delay draw: it may overtake)."""
    reorder: float = 0.0
    """Probability of holding a datagram back an extra ``reorder_delay_s``."""
    reorder_delay_s: float = 0.05
    delay_s: float = 0.0
    """Fixed delay [s]."""
    jitter_s: float = 0.0
    """Extra delay uniform in [0, jitter_s] [s]; with ``delay_s`` = 0.001 and ``jitter_s`` =
    0.199 the delay is uniform in 1–200 ms (datagrams overtake each other: reordering)."""
    corrupt: float = 0.0
    """Probability of flipping 1..``corrupt_bits`` random bits."""
    corrupt_bits: int = 1
    truncate: float = 0.0
    """Probability of cutting the datagram to a uniform length in [0, len − 1]."""
    blackouts: tuple[tuple[float, float], ...] = ()
    """Windows [start, end) [s] on the channel's clock in which every datagram is dropped."""

    def __post_init__(self) -> None:
        for f in ("loss", "burst_enter", "burst_exit", "burst_loss", "duplicate", "reorder",
                  "corrupt", "truncate"):
            v = getattr(self, f)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ChaosConfigError(f"{f} must be a probability in [0, 1], got {v}")
        for f in ("reorder_delay_s", "delay_s", "jitter_s"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0.0):
                raise ChaosConfigError(f"{f} must be finite and >= 0, got {v}")
        if not 1 <= self.corrupt_bits <= MAX_FLIPS:
            raise ChaosConfigError(f"corrupt_bits must be in 1..{MAX_FLIPS}")
        if self.burst_enter > 0 and self.burst_exit <= 0:
            raise ChaosConfigError("burst_exit must be > 0 when burst_enter > 0 (bursts end)")
        for w in self.blackouts:
            if len(w) != 2 or not (math.isfinite(w[0]) and math.isfinite(w[1]) and w[0] < w[1]):
                raise ChaosConfigError(f"a blackout is (start, end) with start < end, got {w}")

    @property
    def quiet(self) -> bool:
        """No fault configured: every datagram goes out at once, unchanged."""
        return self == ChaosConfig()


@dataclasses.dataclass(frozen=True)
class Emission:
    """One datagram to send: at ``at_s`` [s], ``data``, and what was done to it."""

    at_s: float
    data: bytes
    seq: int
    """The arrival index of the datagram it came from (a duplicate shares it)."""
    actions: tuple[str, ...] = ()


class ChaosChannel:
    """One direction's decisions (module docstring). ``counts`` holds :data:`ACTIONS`."""

    def __init__(self, config: ChaosConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self.bad = False
        """The Gilbert–Elliott state."""
        self.counts: Counter[str] = Counter({a: 0 for a in ACTIONS})
        self._seq = 0

    def arrive(self, data: bytes, now: float) -> list[Emission]:
        """A datagram arrived at ``now`` [s]: the emissions it causes (0, 1 or 2)."""
        c = self.config
        u = self._rng.random(N_DRAWS)
        seq = self._seq
        self._seq += 1
        self.counts["received"] += 1
        if c.burst_enter > 0:    # the chain moves per datagram, before the loss draw
            self.bad = (u[0] >= c.burst_exit) if self.bad else (u[0] < c.burst_enter)
        if any(a <= now < b for a, b in c.blackouts):
            self.counts["blackout"] += 1
            return []
        if self.bad and u[1] < c.burst_loss:
            self.counts["burst_loss"] += 1
            return []
        if u[2] < c.loss:
            self.counts["loss"] += 1
            return []
        actions: list[str] = []
        out = data
        if u[3] < c.corrupt and out:
            buf = bytearray(out)
            n_flips = 1 + min(int(u[4] * c.corrupt_bits), c.corrupt_bits - 1)
            for k in range(n_flips):
                bit = min(int(u[11 + k] * 8 * len(buf)), 8 * len(buf) - 1)
                buf[bit // 8] ^= 1 << (bit % 8)
            out = bytes(buf)
            actions.append("corrupted")
        if u[5] < c.truncate and out:
            out = out[:min(int(u[6] * len(out)), len(out) - 1)]
            actions.append("truncated")
        delay = c.delay_s + c.jitter_s * u[7]
        if u[8] < c.reorder:
            delay += c.reorder_delay_s
            actions.append("reordered")
        if delay > 0:
            actions.append("delayed")
        for a in actions:
            self.counts[a] += 1
        emissions = [Emission(now + delay, out, seq, tuple(actions))]
        if u[9] < c.duplicate:
            self.counts["duplicated"] += 1
            emissions.append(Emission(now + c.delay_s + c.jitter_s * u[10], out, seq,
                                      (*actions, "duplicated")))
        self.counts["forwarded"] += len(emissions)
        return emissions


def channel_rng(seed: int, direction: int) -> np.random.Generator:
    """The random stream of direction 0 (fwd) or 1 (back) of a proxy seeded with ``seed``:
    independent streams, so a change of one direction's traffic leaves the other's draws."""
    return np.random.default_rng([seed, direction])


def simulate(config: ChaosConfig, seed: int, arrivals: Sequence[tuple[float, bytes]],
             direction: int = 0) -> tuple[list[Emission], Counter[str]]:
    """The pure model of one direction: every emission of ``arrivals`` [(now, data)], in the
    order they go out (by time, then arrival), and the counts."""
    ch = ChaosChannel(config, channel_rng(seed, direction))
    out: list[Emission] = []
    for now, data in arrivals:
        out += ch.arrive(data, now)
    out.sort(key=lambda e: (e.at_s, e.seq))
    return out, ch.counts


# -- the socket runner -------------------------------------------------------------------------


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


class ChaosProxy:
    """The runner (module docstring): ``start()`` a thread, ``stop()`` joins it and closes
    the sockets; or ``run()`` in the calling thread until ``stop()``."""

    def __init__(self, listen: tuple[str, int], forward: tuple[str, int], *,
                 fwd: ChaosConfig, back: ChaosConfig, seed: int) -> None:
        self.listen, self.forward, self.seed = listen, forward, seed
        self.channels = {"fwd": ChaosChannel(fwd, channel_rng(seed, 0)),
                         "back": ChaosChannel(back, channel_rng(seed, 1))}
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._fsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        """Whoever last sent to the listen socket (where ``back`` goes)."""
        self._heap: list[tuple[float, int, str, bytes]] = []
        self._order = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self.send_errors = 0
        self.no_peer = 0
        """``back`` datagrams due before anyone had spoken to the listen socket (dropped)."""

    def open(self) -> ChaosProxy:
        self._lsock.bind(self.listen)
        self._fsock.bind(("127.0.0.1" if self.forward[0].startswith("127.") else "0.0.0.0", 0))
        for s in (self._lsock, self._fsock):
            s.setblocking(False)
        self.listen = self._lsock.getsockname()
        self._t0 = time.monotonic()
        return self

    def start(self) -> ChaosProxy:
        self.open()
        self._thread = threading.Thread(target=self._loop, name="chaos-proxy", daemon=True)
        self._thread.start()
        return self

    def run(self) -> None:
        self.open()
        self._loop()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def now(self) -> float:
        return time.monotonic() - self._t0

    def _loop(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._lsock, selectors.EVENT_READ, "fwd")
        sel.register(self._fsock, selectors.EVENT_READ, "back")
        try:
            while not self._stop.is_set():
                wait = 0.05 if not self._heap else min(0.05, self._heap[0][0] - self.now())
                for key, _ in sel.select(max(0.0, wait)):
                    self._read(key.fileobj, key.data)  # type: ignore[arg-type]
                self._flush()
        finally:
            sel.close()
            self._lsock.close()
            self._fsock.close()

    def _read(self, sock: socket.socket, direction: str) -> None:
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:   # ICMP port unreachable from a peer that is gone
                return
            if direction == "fwd":
                self._peer = addr
            for e in self.channels[direction].arrive(data, self.now()):
                heapq.heappush(self._heap, (e.at_s, next(self._order), direction, e.data))

    def _flush(self) -> None:
        now = self.now()
        while self._heap and self._heap[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._heap)
            if direction == "fwd":
                dest: tuple[str, int] | None = self.forward
                sock = self._fsock
            else:
                dest, sock = self._peer, self._lsock
            if dest is None:
                self.no_peer += 1
                continue
            try:
                sock.sendto(data, dest)
            except OSError:
                self.send_errors += 1

    def summary(self) -> dict[str, Any]:
        """Counts per action and direction (JSON-ready)."""
        return {"seed": self.seed, "listen": list(self.listen), "forward": list(self.forward),
                **{d: {a: int(ch.counts[a]) for a in ACTIONS} for d, ch in self.channels.items()},
                "send_errors": self.send_errors, "no_peer": self.no_peer,
                "pending": len(self._heap)}


# -- the subcommand ----------------------------------------------------------------------------

_FIELDS = [f for f in dataclasses.fields(ChaosConfig) if f.name != "blackouts"]


def _blackouts(text: str) -> tuple[tuple[float, float], ...]:
    """``START+DURATION[,START+DURATION…]`` [s]."""
    out = []
    for part in filter(None, text.split(",")):
        a, sep, d = part.partition("+")
        if not sep:
            raise argparse.ArgumentTypeError(f"blackout is START+DURATION, got {part!r}")
        out.append((float(a), float(a) + float(d)))
    return tuple(out)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("chaos", help="a seeded UDP chaos proxy (loss, bursts, duplication, "
                       "reordering, delay, corruption, truncation, blackouts)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--listen", required=True, type=_addr, metavar="HOST:PORT",
                   help="bind here (where the first peer sends)")
    p.add_argument("--forward", required=True, type=_addr, metavar="HOST:PORT",
                   help="send what arrives on --listen here")
    p.add_argument("--seed", type=int, default=0, help="seed of both directions' draws")
    p.add_argument("--summary", default=None, metavar="FILE.json",
                   help="write the counts per action here at exit")
    p.add_argument("--log-level", default="INFO")
    for prefix, what in (("", "both directions"), ("fwd-", "listen → forward only"),
                         ("back-", "forward → listen only")):
        g = p.add_argument_group(f"faults, {what}")
        for f in _FIELDS:
            g.add_argument(f"--{prefix}{f.name.replace('_', '-')}", dest=f"{prefix}{f.name}",
                           type=int if f.type in (int, "int") else float, default=None,
                           help=None if prefix else f"ChaosConfig.{f.name} (default {f.default})")
        g.add_argument(f"--{prefix}blackout", dest=f"{prefix}blackouts", type=_blackouts,
                       default=None, metavar="START+DUR[,…]",
                       help="drop everything in these windows [s from the proxy's start]"
                       if not prefix else None)
    p.set_defaults(func=main)


def configs_from_args(args: argparse.Namespace) -> tuple[ChaosConfig, ChaosConfig]:
    names = [f.name for f in _FIELDS] + ["blackouts"]
    out = []
    for prefix in ("fwd-", "back-"):
        kw = {}
        for n in names:
            v = getattr(args, f"{prefix}{n}", None)
            if v is None:
                v = getattr(args, n, None)
            if v is not None:
                kw[n] = v
        out.append(ChaosConfig(**kw))
    return out[0], out[1]


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        fwd, back = configs_from_args(args)
    except ChaosConfigError as e:
        print(f"skyleash-sitl chaos: {e}", file=sys.stderr)
        return 2
    proxy = ChaosProxy(args.listen, args.forward, fwd=fwd, back=back, seed=args.seed)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: proxy.stop())
    try:
        proxy.open()
    except OSError as e:
        print(f"skyleash-sitl chaos: cannot bind {args.listen}: {e}", file=sys.stderr)
        return 1
    log.info("chaos proxy %s:%d -> %s:%d seed %d; fwd %s; back %s", *proxy.listen,
             *proxy.forward, args.seed, fwd, back)
    proxy._loop()
    doc = proxy.summary()
    log.info("chaos summary %s", json.dumps(doc))
    if args.summary:
        with open(args.summary, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
    return 0


__all__ = ["ACTIONS", "ChaosChannel", "ChaosConfig", "ChaosConfigError", "ChaosProxy",
           "Emission", "channel_rng", "simulate"]
