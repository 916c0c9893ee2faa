"""Zenoh link faults (issue 9, "Links" figures, the Zenoh side), on 127.0.0.1.

Three measurements, each over several trials, every process started here stopped by its PID:

1. **A frozen rover is noticed within 1.1 s.**  ``skyleash-sitl rover`` in a child process is
   frozen with SIGSTOP; the companion's :class:`companion.rover_link.RoverLink` (in this
   process, polled every 5 ms) must see ``alive`` go false.  Zenoh closes a link whose read
   has waited one lease without a batch, so detection ≈ lease after the last sample + the
   scheduling of three processes.  With the shipped files (both clients of a router, lease
   800 ms) the bound is the requirement, 1.1 s: 300 ms for the scheduling of a loaded 2-core
   machine and the 5 ms poll.  With the project's default flags (rover a listening peer,
   companion connecting) the bound is the same 1.1 s: their lease is 800 ms too since, at
   1000 ms, detection took 943–1 005 ms and once 1 199 ms under load.
2. **After a router restart, data flows again within 2 s, with no stale samples.**  Router
   (child process) SIGKILLed and started again on the same port; rover (RoverNode) and
   companion (RoverLink) are its clients in this process, ticked in real time.  Recovery is
   measured from the new router's *spawn* (its interpreter start included) to the first
   fresh sample in both directions; stale = a sample published before the restart and
   delivered after it (odom: its stamp is the rover's simulated time, which this loop maps to
   the wall clock; cmd_vel: its forward speed encodes the publication counter).
3. **The rover's cmd_vel deadline zeroes the wheels within 0.5 s of the last fresh command**,
   100/100 trials across four faults of the publisher's path: SIGKILL of the publisher
   process, SIGSTOP of it, 100 % loss (the publisher keeps putting, but its link through a
   TCP forwarder is held: nothing arrives, as TCP under total loss), and a partition (the
   router killed; the restart trials of 2).  The rover node runs on its simulated clock: the
   kill/freeze/loss trials are lockstep (20 ms simulated per tick, 4 ms of wall time between
   ticks so samples cross the sockets), the partition trials real time.  The figure is
   simulated time from the tick that took in the last command to the first zero wheel
   command; the requirement is ≤ 0.5 s, and the gate's design gives exactly 0.5 s.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion import zenoh_config
from companion.core.params import WorldParams
from companion.rover_link import RoverLink
from protocols import ros2
from protocols.zenoh_keys import rover_keys
from sitl.host import WorldHost
from sitl.rover_node import RoverNode
from tests.zenoh_helpers import CONFIGS, ROOT, Router, config, deploy, free_port, wait_listening

pytestmark = pytest.mark.e2e

DT_S = 0.02
"""The rover node's control tick (simulated) [s]."""
DEADLINE_S = 0.5
"""RoverNodeParams.cmd_vel_timeout_s, the requirement."""
FROZEN_NOTICED_S = 1.1
RECOVERY_S = 2.0


def _users(tmp_path: Path) -> None:
    (tmp_path / "users.txt").write_text((CONFIGS / "users.example.txt").read_text())


def _host() -> WorldHost:
    return WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))


# --- 1. a frozen rover ---------------------------------------------------------------------


class RoverProcess:
    """``python -m sitl rover`` with the given flags; stopped by its PID."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.log = tmp_path / f"rover-{time.monotonic_ns()}.log"
        with open(self.log, "wb") as f:
            self.proc = subprocess.Popen([sys.executable, "-m", "sitl", "rover", *args],
                                         cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)


def _wait_alive(link: RoverLink, want: bool, timeout: float) -> float:
    """Poll every 5 ms until ``link.alive == want``; the monotonic time it changed."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.poll(time.monotonic())
        if link.alive == want:
            assert link.alive_changed_s is not None
            return link.alive_changed_s
        time.sleep(0.005)
    raise AssertionError(f"RoverLink.alive did not become {want} within {timeout} s")


def _freeze_trials(rover: RoverProcess, link: RoverLink, n: int) -> list[float]:
    _wait_alive(link, True, 30.0)
    out = []
    for _ in range(n):
        time.sleep(0.3)
        t_stop = time.monotonic()
        rover.signal(signal.SIGSTOP)
        try:
            t_gone = _wait_alive(link, False, 5.0)
        finally:
            rover.signal(signal.SIGCONT)
        out.append(t_gone - t_stop)
        _wait_alive(link, True, 10.0)   # it reconnects and declares its token again
    return out


DEFAULTS = "peer, default flags (lease 800 ms)"
SHIPPED = "clients of a router, shipped usrpwd files (lease 800 ms)"


@pytest.mark.timeout(120)
def test_a_frozen_rover_is_noticed_within_1_1_s(tmp_path: Path) -> None:
    keys = rover_keys("bridge")
    results: dict[str, list[float]] = {}
    # (a) the project's defaults: the rover a listening peer, the companion connects to it
    port = free_port()
    rover = RoverProcess(tmp_path, "--zenoh-listen", f"tcp/127.0.0.1:{port}")
    try:
        wait_listening(port, 30.0)
        conf = zenoh_config.build_config(zenoh_config.ZenohOptions(
            listen=(), connect=(f"tcp/127.0.0.1:{port}",)), [])
        with RoverLink(conf, keys) as link:
            results[DEFAULTS] = _freeze_trials(rover, link, 3)
    finally:
        rover.stop()
    # (b) the shipped usrpwd files: both clients of a router
    _users(tmp_path)
    rport = free_port()
    with Router(deploy("router_usrpwd.json5", tmp_path, rport), rport, tmp_path):
        rover = RoverProcess(tmp_path, "--zenoh-config",
                             str(deploy("rover_usrpwd.json5", tmp_path, rport)))
        try:
            with RoverLink(config(deploy("companion_usrpwd.json5", tmp_path, rport)),
                           keys) as link:
                results[SHIPPED] = _freeze_trials(rover, link, 3)
        finally:
            rover.stop()
    for name, ds in results.items():
        print(f"\n[frozen rover, {name}] SIGSTOP -> RoverLink.alive false: "
              + ", ".join(f"{1e3 * d:.0f}" for d in ds) + " ms")
    assert all(0.0 < d < FROZEN_NOTICED_S for d in results[SHIPPED]), results
    assert all(0.0 < d < 1.1 for d in results[DEFAULTS]), results   # the goal itself


# --- shared: a lockstep or real-time rig ------------------------------------------------------


class Rig:
    """A RoverNode (the SITL rover) on its simulated clock; ``tick()`` advances it one tick
    and records when cmd_vel was taken in (``accepted`` grew) and what the wheels got."""

    def __init__(self, node: RoverNode, host: WorldHost) -> None:
        self.node, self.host = node, host
        self.k = 0
        self.accepted_at: list[float] = []
        """Simulated times of the ticks that took in at least one command."""
        self.zero_at: list[float] = []
        """Simulated times of the ticks where the wheel command went from moving to zero."""

    @property
    def now(self) -> float:
        return self.k * DT_S

    def tick(self) -> float:
        before = self.node.accepted
        now = self.now
        moving = self.wheels != 0.0
        self.node.tick(now)
        if self.node.accepted > before:
            self.accepted_at.append(now)
        if moving and self.wheels == 0.0:
            self.zero_at.append(now)
        self.host.advance(DT_S)
        self.k += 1
        return now

    @property
    def wheels(self) -> float:
        return float(self.host.rover_cmd[0])


def _lockstep_until(rig: Rig, pred, max_ticks: int, what: str,
                    wall_s: float = 0.004) -> float:
    for _ in range(max_ticks):
        time.sleep(wall_s)
        t = rig.tick()
        if pred():
            return t
    raise AssertionError(f"{what}: not within {max_ticks} ticks (accepted {rig.node.accepted}, "
                         f"rejected {rig.node.rejected}, wheels {rig.wheels})")


def _deadline_trial(rig: Rig, fault, heal, name: str) -> tuple[float, float]:
    """Drive until a fresh command is applied, ``fault()``, tick until the wheels are zero.
    Returns (zero − last take-in [s sim], last take-in − fault [s sim])."""
    n0 = len(rig.accepted_at)
    _lockstep_until(rig, lambda: len(rig.accepted_at) > n0 + 1 and rig.wheels > 0.0, 500,
                    f"{name} trial: commands flowing")
    t_fault = rig.now
    fault()
    t_zero = _lockstep_until(rig, lambda: rig.wheels == 0.0, 100, f"{name} trial: wheels zero")
    heal()
    last = rig.accepted_at[-1]
    return t_zero - last, last - t_fault


PUBLISHER = r"""
import os, select, sys, zenoh
conf = zenoh.Config.from_file(sys.argv[1])
conf.insert_json5("connect/endpoints", '["%s"]' % sys.argv[2])
payload = bytes.fromhex(sys.argv[3])
s = zenoh.open(conf)
pub = s.declare_publisher("cmd_vel", express=True,
                          congestion_control=zenoh.CongestionControl.DROP)
print("ready", flush=True)
going = False
fd = sys.stdin.fileno()
while True:
    r, _, _ = select.select([fd], [], [], 0.02)
    if r:
        words = os.read(fd, 4096).split()   # unbuffered: "pause\ngo\n" may come at once
        if not words:
            break
        going = words[-1] == b"go"
    if going:
        pub.put(payload)
"""


class Publisher:
    """A companion-credentials cmd_vel publisher process, gated by "go"/"pause" on stdin
    (~50 Hz while going)."""

    def __init__(self, conf_path: Path, endpoint: str, payload: bytes) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, str(conf_path), endpoint, payload.hex()],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, cwd=ROOT)

    def ready(self, timeout: float = 30.0) -> None:
        assert self.proc.stdout is not None
        r, _, _ = select.select([self.proc.stdout], [], [], timeout)
        assert r and self.proc.stdout.readline().strip() == b"ready", "publisher did not start"

    def say(self, word: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(word.encode() + b"\n")
        self.proc.stdin.flush()

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)


class HoldProxy:
    """TCP forwarder 127.0.0.1:``port`` → 127.0.0.1:``target``.  While ``held`` is set, the
    client → server direction is not read: the publisher keeps writing, nothing arrives (the
    bytes wait in socket buffers, as TCP's do under 100 % loss)."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.held = threading.Event()
        self._stop = threading.Event()
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._lsock.bind(("127.0.0.1", 0))
        self._lsock.listen(4)
        self._lsock.settimeout(0.05)
        self.port = int(self._lsock.getsockname()[1])
        self._socks: list[socket.socket] = []
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                c, _ = self._lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            u = socket.create_connection(("127.0.0.1", self.target))
            self._socks += [c, u]
            for src, dst, holdable in ((c, u, True), (u, c, False)):
                t = threading.Thread(target=self._pump, args=(src, dst, holdable), daemon=True)
                t.start()
                self._threads.append(t)

    def _pump(self, src: socket.socket, dst: socket.socket, holdable: bool) -> None:
        try:
            while not self._stop.is_set():
                if holdable and self.held.is_set():
                    time.sleep(0.001)
                    continue
                r, _, _ = select.select([src], [], [], 0.002)
                if not r or (holdable and self.held.is_set()):
                    continue   # held while waiting: leave the bytes where they are
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        for s in [self._lsock, *self._socks]:
            s.close()
        for t in self._threads:
            t.join(timeout=2)


N_KILL, N_FREEZE, N_LOSS, N_PARTITION = 30, 30, 35, 5
assert N_KILL + N_FREEZE + N_LOSS + N_PARTITION == 100


@pytest.mark.timeout(120)
def test_cmd_vel_deadline_under_kill_freeze_and_loss(tmp_path: Path) -> None:
    """Lockstep trials 1–95 of 100 (the partition trials are in the router-restart test)."""
    _users(tmp_path)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    comp_conf = deploy("companion_usrpwd.json5", tmp_path, port)
    payload = ros2.encode_twist(ros2.TwistCmd.planar(0.5, 0.0))
    results: dict[str, list[tuple[float, float]]] = {"kill": [], "freeze": [], "loss": []}
    with Router(deploy("router_usrpwd.json5", tmp_path, port), port, tmp_path):
        host = _host()
        node = RoverNode(host, config(deploy("rover_usrpwd.json5", tmp_path, port))).open()
        proxy = HoldProxy(port)
        pubs = [Publisher(comp_conf, endpoint, payload) for _ in range(N_KILL)]
        steady = Publisher(comp_conf, endpoint, payload)
        lossy = Publisher(comp_conf, f"tcp/127.0.0.1:{proxy.port}", payload)
        try:
            for p in [*pubs, steady, lossy]:
                p.ready()
            rig = Rig(node, host)
            for p in pubs:   # SIGKILL: the OS closes its socket
                p.say("go")
                results["kill"].append(_deadline_trial(rig, p.kill, lambda: None,
                                                       f"kill #{len(results['kill'])}"))
            for _ in range(N_FREEZE):   # SIGSTOP: socket open, silent
                steady.say("go")

                def resume() -> None:
                    steady.say("pause")   # read as soon as it runs again
                    os.kill(steady.proc.pid, signal.SIGCONT)

                results["freeze"].append(_deadline_trial(
                    rig, lambda: os.kill(steady.proc.pid, signal.SIGSTOP), resume,
                    f"freeze #{len(results['freeze'])}"))
            steady.say("pause")
            lossy.say("go")   # keeps putting throughout
            for _ in range(N_LOSS):
                results["loss"].append(_deadline_trial(rig, proxy.held.set, proxy.held.clear,
                                                       f"loss #{len(results['loss'])}"))
            assert lossy.proc.poll() is None, "the lossy publisher must have kept running"
        finally:
            for p in [*pubs, steady, lossy]:
                p.kill()
            node.close()
            proxy.close()
    total = 0
    for name, rs in results.items():
        stops = np.array([r[0] for r in rs])
        lag = np.array([r[1] for r in rs])
        total += len(rs)
        print(f"\n[deadline, {name}] {len(rs)} trials: zero {stops.min():.3f}–{stops.max():.3f} s "
              f"(sim) after the last command taken in; last take-in ≤ {lag.max() * 1e3:.0f} ms "
              f"(sim) after the fault")
        # ≤ 0.5 s is the requirement; the gate holds a command for exactly 0.5 s (≥ checks it
        # did not stop early because samples went missing before the fault)
        assert np.all(np.abs(stops - DEADLINE_S) < 1e-9), (name, stops)
        # in-flight samples at the fault may still be taken in a tick or two later, no more
        assert np.all(lag <= 3 * DT_S + 1e-9), (name, lag)
    assert total == N_KILL + N_FREEZE + N_LOSS


@pytest.mark.timeout(90)
def test_router_restart_recovers_within_2_s_without_stale_samples(tmp_path: Path) -> None:
    """Router restarts (partition trials 96–100): both vehicles clients of the usrpwd router,
    ticked in real time (20 ms); the companion puts cmd_vel every tick with the publication
    counter as forward speed (counter × 1 mm/s)."""
    _users(tmp_path)
    port = free_port()
    router = Router(deploy("router_usrpwd.json5", tmp_path, port), port, tmp_path)
    router.start()
    host = _host()
    node = RoverNode(host, config(deploy("rover_usrpwd.json5", tmp_path, port))).open()
    link = RoverLink(config(deploy("companion_usrpwd.json5", tmp_path, port)),
                     rover_keys("bridge")).open()
    assert link.session is not None
    odom_rx: list[tuple[float, int]] = []   # (arrival monotonic, stamp ns = simulated time)
    lock = threading.Lock()

    def on_odom(sample: zenoh.Sample) -> None:
        stamp = ros2.decode_odometry(sample.payload.to_bytes(), "odom").stamp_ns
        with lock:
            odom_rx.append((time.monotonic(), stamp))

    obs = link.session.declare_subscriber("odom", on_odom)
    host.advance(DT_S)   # the world's compiled kernel is built on its first step: not in a trial
    rig = Rig(node, host)
    tick_wall: list[float] = []   # monotonic time of tick k (its odom is stamped k·DT_S)
    published: list[float] = []   # monotonic publication time of counter value i+1
    took: list[tuple[float, int]] = []   # (monotonic, counter) of every command taken in
    t0 = time.monotonic()

    def run(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            link.poll(time.monotonic())
            published.append(time.monotonic())
            link.publish(1e-3 * len(published), 0.0)
            n = len(rig.accepted_at)
            tick_wall.append(time.monotonic())
            rig.tick()
            if len(rig.accepted_at) > n:
                took.append((time.monotonic(), round(rig.wheels * 1e3)))
            wait = t0 + rig.k * DT_S - time.monotonic()
            if wait > 0:
                time.sleep(wait)

    def wall_of(stamp_ns: int) -> float:
        return tick_wall[round(stamp_ns * 1e-9 / DT_S)]   # when the rover published it

    trials = []
    try:
        run(1.0)
        assert took and odom_rx, "no data before the first restart"
        for _ in range(N_PARTITION):
            run(0.5)
            t_kill = time.monotonic()
            router.kill()
            k_kill = rig.now
            run(DEADLINE_S + 0.3)   # partition: the deadline must stop the wheels
            t_zero_ok = rig.wheels == 0.0
            last_take = rig.accepted_at[-1]
            stop = rig.zero_at[-1] - last_take if rig.zero_at else None
            lag = last_take - k_kill
            t_spawn = router.start(wait=False)
            n_odom, n_cmd = len(odom_rx), len(took)
            recovered = None
            t_end = t_spawn + 5.0
            while time.monotonic() < t_end:
                run(0.02)
                with lock:
                    new_odom = odom_rx[n_odom:]
                fresh_odom = [a for a, st in new_odom if wall_of(st) > t_spawn]
                fresh_cmd = [a for a, c in took[n_cmd:] if published[c - 1] > t_spawn]
                if fresh_odom and fresh_cmd:
                    recovered = max(fresh_odom[0], fresh_cmd[0]) - t_spawn
                    break
            run(0.3)
            with lock:
                after = odom_rx[n_odom:]
            stale_odom = sum(1 for a, st in after if wall_of(st) < t_kill)
            stale_cmd = sum(1 for a, c in took[n_cmd:] if published[c - 1] < t_kill)
            trials.append((recovered, stale_odom, stale_cmd, t_zero_ok, stop, lag))
    finally:
        obs.undeclare()
        link.close()
        node.close()
        router.kill(signal.SIGTERM)
    print("\n[router restart] spawn -> data flowing both ways: "
          + ", ".join("-" if r[0] is None else f"{1e3 * r[0]:.0f}" for r in trials) + " ms; "
          f"stale odom {sum(r[1] for r in trials)}, stale cmd_vel {sum(r[2] for r in trials)}; "
          f"wheels zero during the partition {sum(r[3] for r in trials)}/{len(trials)}, "
          f"zero after the last command taken in: "
          + ", ".join("-" if r[4] is None else f"{r[4]:.3f}" for r in trials) + " s (sim); "
          f"last take-in ≤ {max(r[5] for r in trials) * 1e3:.0f} ms after the kill")
    assert all(r[0] is not None and r[0] < RECOVERY_S for r in trials), trials
    assert all(r[1] == 0 and r[2] == 0 for r in trials), trials
    assert all(r[3] for r in trials), trials
    assert all(r[4] is not None and abs(r[4] - DEADLINE_S) < 1e-9 for r in trials), trials
    assert all(r[5] <= 3 * DT_S + 1e-9 for r in trials), trials
