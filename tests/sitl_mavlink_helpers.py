"""Helpers of the MAVLink SITL e2e tests: free ports, the serve process, a pymavlink-codec
client (sans mavutil: our Codec over a plain UDP or TCP socket, polled with a deadline)."""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from protocols.mavlink.codec import Codec

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def serve(args: Sequence[str], log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m sitl serve ARGS`` with its log in ``log_path``; stopped by PID."""
    args = list(args)
    if "--no-rover" not in args and "--zenoh-listen" not in args:
        # the rover's Zenoh endpoint on a port free now, not serve's fixed default
        args += ["--zenoh-listen", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"]
    log = open(log_path, "wb")
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "serve", *args], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        stop(proc)
        log.close()


def stop(proc: subprocess.Popen[Any], timeout: float = 5.0) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout)


class Client:
    """A GCS-like MAVLink peer (sysid 255, compid 190) on UDP (listening, as MAVSDK's
    ``udpin``) or TCP (connecting to a ``tcpin`` endpoint)."""

    def __init__(self, *, udp_port: int | None = None, tcp_port: int | None = None,
                 sysid: int = 255, compid: int = 190) -> None:
        self.codec = Codec(sysid, compid)
        self.mav = self.codec.mav
        self.peer: tuple[str, int] | None = None
        if udp_port is not None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", udp_port))
            self.tcp = False
        else:
            assert tcp_port is not None
            deadline = time.monotonic() + 10
            while True:
                try:
                    self.sock = socket.create_connection(("127.0.0.1", tcp_port), timeout=1)
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
            self.tcp = True
        self.sock.settimeout(0.05)
        self.latest: dict[str, Any] = {}
        self.log: list[tuple[float, Any]] = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Any) -> None:
        raw = self.codec.encode(msg)
        if self.tcp:
            self.sock.sendall(raw)
        elif self.peer is not None:
            self.sock.sendto(raw, self.peer)

    def poll(self, duration: float = 0.0) -> list[Any]:
        end = time.monotonic() + duration
        out: list[Any] = []
        while True:
            try:
                if self.tcp:
                    data = self.sock.recv(65536)
                else:
                    data, self.peer = self.sock.recvfrom(65536)
            except TimeoutError:
                data = b""
            for m in self.codec.receive_bytes(data):
                self.latest[m.get_type()] = m
                self.log.append((time.monotonic(), m))
                out.append(m)
            if not self.tcp:
                self.codec.reset()
            if time.monotonic() >= end:
                return out

    def wait_for(self, pred: Any, timeout: float, what: str = "") -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.poll(0.05):
                if pred(m):
                    return m
        raise AssertionError(f"timed out waiting for {what}")

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, 0))

    def command(self, cmd: int, *params: float, timeout: float = 2.0) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd,
                             timeout, f"ACK of {cmd}")


def dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))


@contextlib.contextmanager
def process(args: Sequence[str], log_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """``python ARGS`` (e.g. ``-m companion …``) from the repository root, its output in
    ``log_path``; stopped by PID."""
    log = open(log_path, "wb")
    proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        stop(proc)
        log.close()


def wait_log(path: Path, pattern: str, timeout: float,
             proc: subprocess.Popen[bytes] | None = None) -> re.Match[str]:
    """The first match of ``pattern`` in the log at ``path`` within ``timeout`` [s] (also after
    ``proc`` has exited); AssertionError with the log's tail otherwise."""
    end = time.monotonic() + timeout
    rx = re.compile(pattern)
    while time.monotonic() < end:
        m = rx.search(path.read_text(errors="replace"))
        if m:
            return m
        if proc is not None and proc.poll() is not None:
            m = rx.search(path.read_text(errors="replace"))
            if m:
                return m
            break
        time.sleep(0.05)
    raise AssertionError(f"{pattern!r} not in {path.name}:\n{path.read_text()[-3000:]}")


def lead_intervals(changes: list[tuple[str, float]], end: float) -> list[tuple[float, float]]:
    """[(start, end)] of the LEAD spells in a list of (role, time) changes (``end`` closes an
    open one): the intervals the two-leaders checks compare."""
    out, start = [], None
    for role, t in changes:
        if role == "lead" and start is None:
            start = t
        elif role != "lead" and start is not None:
            out.append((start, t))
            start = None
    if start is not None:
        out.append((start, end))
    return out


def circle_scenario(name: str, duration_s: float, switch_times_s: tuple[float, ...] = ()) -> str:
    """The e2e tests' scenario TOML: a 1 m circle about (0, 1) in 20 s for both vehicles, the
    quad at 6.2 m, leading first; ``switch_times_s`` hand the lead over on that schedule."""
    switches = (f"switch_times_s = [{', '.join(repr(t) for t in switch_times_s)}]\n"
                if switch_times_s else "")
    path = ('kind = "circle"\ncenter_m = [0.0, 1.0]\nradius_m = 1.0\nperiod_s = 20.0\n'
            'phase_rad = -1.5707963267948966\n')
    return (f'\nname = "{name}"\nduration_s = {duration_s!r}\nquad_altitude_m = 6.2\n'
            f'[quad_path]\n{path}[rover_path]\n{path}'
            f'[roles]\ntrigger = "schedule"\ninitial = "quad"\n{switches}')
