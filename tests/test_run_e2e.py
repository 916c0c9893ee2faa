"""``skyleash-sitl run``: the world and the companion as separate processes over MAVLink and
Zenoh (lockstep), against the in-process loop on the same scenario and seed."""

from __future__ import annotations

import functools
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from companion import scenario
from sitl import experiments, loop
from sitl.__main__ import main
from sitl.run import DEFAULT_MISSION_START_S, TAKEOFF_NOT_BEFORE_S

pytestmark = pytest.mark.e2e
ACTIVE = re.compile(r"to=ACTIVE cause=\w+ reason='[^']*' t_wall=[\d.]+ t_vehicle=([\d.]+)")


@functools.cache
def in_process(pre_roll_s: float) -> dict:
    """The in-process twin, holding the mission start as long as the socket run did between
    taking control and mission time 0 (``pre_roll_s``: PX4 takes control ≈ 7.2 s of
    simulated time after boot, the ArduPilot personality ≈ 4.5 s, the takeoff starting at
    ``TAKEOFF_NOT_BEFORE_S``, later when the companion comes up after it). The in-process
    RMS depends on it: 0.12489 m at 18.80 s, 0.12444 m at 21.52 s."""
    sc = scenario.load("circle")
    wp, cp = experiments.configure(sc, {}, "with_velocity_estimation")
    r = loop.run(sc, wp, cp, pre_roll_s=pre_roll_s)
    return experiments.variant_metrics(r, sc)


@pytest.mark.timeout(400)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_run_circle_over_sockets_matches_in_process(tmp_path, autopilot, capsys):
    out = tmp_path / "circle"
    assert main(["run", "circle", "--out", str(out), "--autopilot", autopilot,
                 "--no-figures"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["transport"] == "sockets" and doc["autopilot"] == autopilot
    m = doc["variants"]["with_velocity_estimation"]
    active = ACTIVE.search((out / "companion.log").read_text())
    assert active, "the companion never took control"
    pre_roll = round(DEFAULT_MISSION_START_S - float(active.group(1)), 2)
    twin = in_process(pre_roll)
    rel = abs(m["rms_m"] - twin["rms_m"]) / twin["rms_m"]
    print(f"\n{autopilot}: RMS over sockets {m['rms_m']:.4f} m, in-process "
          f"{twin['rms_m']:.4f} m ({100 * rel:.1f} %; pre-roll {pre_roll} s); sync R "
          f"{m['sync_index']:.4f} vs {twin['sync_index']:.4f}; handover jump "
          f"{m['handover_jump_m']} m; wall {doc['wall_time_s']:.0f} s; companion compute "
          f"{doc.get('companion_compute_us')}")
    # measured 0.8 % (PX4), 1.6 % (ArduPilot; 1.4 % before the takeoff waited for lockstep,
    # at 1.0 s instead of 2.0 s): what is left is the arbiter's handover (the rover leads
    # 0.14 s after the scheduled switch: the revoke, the release, the rover's next poll)
    # against the in-process instant one, and the personalities' setpoint handling
    assert rel < 0.02
    assert abs(m["sync_index"] - twin["sync_index"]) < 0.01
    assert m["role_switches"] == 1 and max(m["handover_jump_m"]) < 0.05
    # the companion computed its steady ticks on the compiled core (the in-process twin on the
    # numpy reference): the RMS above agrees across the two
    companion_log = (out / "companion.log").read_text()
    assert "event=core_kernel kernel=numba" in companion_log
    # the SITL loaded its world kernel before it served (on the first tick's integration it
    # stalled the clock ~0.5 s after the t = 0 burst: a companion up by then held on
    # "quad telemetry lost" and flew another start-up), and the links never failed
    serve_log = (out / "serve.log").read_text()
    assert -1 < serve_log.find("event=world_kernel") < serve_log.find("serving ")
    assert "cause=QUAD_LINK_LOST" not in companion_log
    # lockstep engaged before the first command: the companion answered every tick from its
    # first position on, and took off at TAKEOFF_NOT_BEFORE_S of the autopilot's clock (a
    # companion up later than that -- a cold start -- takes off at once)
    engaged = re.search(r"client answered tick t=([\d.]+) s; lockstep engaged", serve_log)
    ready = re.search(r"cause=READY_ON_GROUND .*?t_vehicle=([\d.]+)", companion_log)
    assert engaged and ready, (engaged, ready)
    if float(engaged.group(1)) < TAKEOFF_NOT_BEFORE_S:
        assert abs(float(ready.group(1)) - TAKEOFF_NOT_BEFORE_S) < 1e-6
    for name in ("quad.tlog", "companion.tlog"):
        assert (out / name).stat().st_size > 100_000
    assert "sockets" in (out / "report.md").read_text()
    # the traces open with the ordinary tools: pymavlink's mavlogdump.py and rosbags
    dump = subprocess.run([str(Path(sys.executable).parent / "mavlogdump.py"), "--types",
                           "SET_POSITION_TARGET_LOCAL_NED", str(out / "quad.tlog")],
                          capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0 and dump.stdout.count("SET_POSITION_TARGET_LOCAL_NED") > 1000
    with AnyReader([out / "rover.mcap"]) as bag:
        types = {c.topic: c.msgtype for c in bag.connections}
        assert types["/odom"] == "nav_msgs/msg/Odometry"
        assert bag.message_count > 5000


@pytest.mark.timeout(400)
def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:   # gone meanwhile
            continue
        if int(text.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _pause_the_machine(out: Path, stop: threading.Event, paused: list[float]) -> None:
    """Once lockstep is engaged, now and then stop both children of this process at once
    (SIGSTOP), for 20-120 ms, then let them go on (SIGCONT) -- as this machine pauses every
    process now and then for 27-130 ms (``tools/bench/stall_watch.py``); the lengths go to
    ``paused``. At most 20 pauses."""
    rng = random.Random(7)
    log = out / "serve.log"
    while not stop.is_set() and not (log.exists() and "lockstep engaged" in log.read_text()):
        time.sleep(0.02)
    while not stop.is_set() and len(paused) < 20:
        time.sleep(rng.uniform(0.05, 0.25))
        kids = _children(os.getpid())
        if len(kids) < 2:
            continue
        pause = rng.uniform(0.02, 0.12)
        try:
            for k in kids:
                os.kill(k, signal.SIGSTOP)
            time.sleep(pause)
        finally:
            for k in kids:
                try:
                    os.kill(k, signal.SIGCONT)
                except ProcessLookupError:
                    pass
        paused.append(pause)


def test_lockstep_runs_are_the_same_to_the_last_bit(tmp_path, capsys):
    """Two circle runs over sockets in lockstep give the same metrics, bit for bit, the second
    with the whole loop paused now and then (:func:`_pause_the_machine`): nothing in
    simulated time depends on the wall clock. It took three fixes (docs/sitl-mavlink.md,
    Determinism): the arbiter exchange not moved on by the companion's wall-clock ticks
    (ArbiterHost.service), the takeoff in lockstep (TAKEOFF_NOT_BEFORE_S), and the bounded
    waits for Zenoh not counting a pause (companion.lockstep.WaitBudget). Before the first
    two, about one run in 7 differed (0.12665 m at the handover, 0.12594792 m at the
    takeoff, against 0.12594449 m); before the third, 2 of 3 runs with 12 such pauses
    (0.12612594 m and 0.12612574 m against 0.12612576 m: an odometry sample paired a tick
    late, replies not waited for), and 2 of ~160 unpaused runs on a busy machine. A companion
    up only after TAKEOFF_NOT_BEFORE_S (a cold start of the machine) takes off in the
    real-time start-up, as it must: then there is nothing to compare."""
    docs, logs = [], []
    paused: list[float] = []
    for i in range(2):
        out = tmp_path / f"run{i}"
        stop = threading.Event()
        pauser = threading.Thread(target=_pause_the_machine, args=(out, stop, paused),
                                  daemon=True)
        if i == 1:
            pauser.start()
        try:
            assert main(["run", "circle", "--out", str(out), "--no-figures"]) == 0
        finally:
            stop.set()
            if i == 1:
                pauser.join(5)
        docs.append(json.loads((out / "metrics.json").read_text()))
        logs.append((out / "serve.log").read_text())
    assert len(paused) >= 5, paused   # the loop was paused mid-run, several times
    for log in logs:
        engaged = re.search(r"client answered tick t=([\d.]+) s; lockstep engaged", log)
        assert engaged
        if float(engaged.group(1)) >= TAKEOFF_NOT_BEFORE_S:
            pytest.skip(f"a companion up at {engaged.group(1)} s took off before lockstep")
    a, b = (d["variants"]["with_velocity_estimation"] for d in docs)
    for key in ("rms_m", "sync_index", "circular_variance", "handover_jump_m"):
        if key in a:
            assert a[key] == b[key], (key, a[key], b[key])
    assert a == {k: b[k] for k in a}


def test_pin_plan_takes_the_first_two_cpus_or_none(monkeypatch):
    from sitl import run

    assert run.pin_plan(False) is None
    monkeypatch.setattr(run.os, "sched_getaffinity", lambda pid: {5, 2, 9})
    assert run.pin_plan(True) == (2, 5)
    monkeypatch.setattr(run.os, "sched_getaffinity", lambda pid: {3})
    assert run.pin_plan(True) is None   # one CPU: nothing to pin apart


@pytest.mark.timeout(60)
def test_a_pinned_child_and_the_threads_it_starts_stay_on_its_cpu(tmp_path):
    """``_process(..., cpu)``: the child's main thread is pinned at once, and a thread it
    starts afterwards (as Zenoh's are) inherits the pinning."""
    from sitl import run

    cpu = sorted(os.sched_getaffinity(0))[-1]
    code = ("import os, threading, time\n"
            "seen = []\n"
            "t = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))\n"
            "time.sleep(0.5); t.start(); t.join()\n"
            "print(sorted(os.sched_getaffinity(0)), sorted(seen[0]), flush=True)\n")
    log = tmp_path / "child.log"
    with run._process(["-c", code], log, cpu) as proc:
        assert proc.wait(timeout=30) == 0
    assert log.read_text().split("\n")[0] == f"[{cpu}] [{cpu}]"


def test_parse_cpus_takes_a_list_and_refuses_anything_else():
    from companion.lockstep import parse_cpus

    assert parse_cpus("1") == {1}
    assert parse_cpus("0,3") == {0, 3}
    for bad in ("", "a", "-1", "1,,2", "1.5"):
        with pytest.raises(ValueError, match="CPU numbers"):
            parse_cpus(bad)


def test_the_zenoh_cpus_flag_refuses_garbage_with_a_clear_error():
    import argparse

    from companion import zenoh_config

    p = argparse.ArgumentParser()
    zenoh_config.add_zenoh_arguments(p, default_listen="tcp/127.0.0.1:0", thread_cpus=True)
    assert p.parse_args(["--zenoh-cpus", "0,1"]).zenoh_cpus == {0, 1}
    assert p.parse_args([]).zenoh_cpus is None
    with pytest.raises(SystemExit):
        p.parse_args(["--zenoh-cpus", "one"])
    # a process without a loop that applies it (the operator's command, the router) has none
    q = argparse.ArgumentParser()
    zenoh_config.add_zenoh_arguments(q, default_listen="tcp/127.0.0.1:0")
    with pytest.raises(SystemExit):
        q.parse_args(["--zenoh-cpus", "1"])
    # --zenoh-thread-policy: the same processes only, one of the named policies
    assert p.parse_args(["--zenoh-thread-policy", "idle"]).zenoh_thread_policy == "idle"
    assert p.parse_args([]).zenoh_thread_policy is None
    for bad in ("fifo", "IDLE", ""):
        with pytest.raises(SystemExit):
            p.parse_args(["--zenoh-thread-policy", bad])
    with pytest.raises(SystemExit):
        q.parse_args(["--zenoh-thread-policy", "idle"])


def _in_child(code: str) -> list[str]:
    """The lines ``python -c code`` prints, run from the project's root (it must succeed)."""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30, cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stderr
    return res.stdout.splitlines()


@pytest.mark.timeout(60)
def test_pin_other_threads_moves_every_thread_but_the_callers():
    """``pin_other_threads``: the threads already running (Zenoh's, at a loop's start) go to
    the CPUs given, the calling thread keeps its own, and a thread one of the moved threads
    starts afterwards inherits theirs. In a child process: it moves every thread it finds."""
    if not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs Linux and two CPUs")
    main_cpu, other = sorted(os.sched_getaffinity(0))[:2]
    code = (
        "import os, threading, time\n"
        "from companion.lockstep import pin_other_threads\n"
        f"os.sched_setaffinity(0, {{{main_cpu}}})\n"
        "go, seen = threading.Event(), []\n"
        "def worker():\n"
        "    go.wait()\n"
        "    seen.append(sorted(os.sched_getaffinity(0)))\n"
        "    t = threading.Thread(target=lambda: seen.append(sorted(os.sched_getaffinity(0))))\n"
        "    t.start(); t.join()\n"
        "w = threading.Thread(target=worker); w.start()\n"
        f"n = pin_other_threads({{{other}}})\n"
        "go.set(); w.join()\n"
        "print(n, sorted(os.sched_getaffinity(0)), seen[0], seen[1], flush=True)\n"
        "print(pin_other_threads(None), flush=True)\n")
    first, second = _in_child(code)[:2]
    assert first == f"1 [{main_cpu}] [{other}] [{other}]"
    assert second == "0"


@pytest.mark.timeout(60)
def test_pin_other_threads_sets_the_policy_of_every_thread_but_the_callers():
    """``pin_other_threads(None, "idle")`` (``--zenoh-thread-policy idle``, the main job's):
    the threads already running get SCHED_IDLE, the calling thread keeps its policy, a thread
    one of them starts afterwards inherits it, and their CPUs stay as they were. In a child
    process; a policy that is not one of the three is refused before anything changes."""
    from companion.lockstep import pin_other_threads

    if not hasattr(os, "sched_setscheduler"):
        pytest.skip("needs Linux")
    code = (
        "import os, threading\n"
        "from companion.lockstep import pin_other_threads\n"
        "go, seen = threading.Event(), []\n"
        "def worker():\n"
        "    go.wait()\n"
        "    seen.append(os.sched_getscheduler(0))\n"
        "    t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))\n"
        "    t.start(); t.join()\n"
        "    seen.append(sorted(os.sched_getaffinity(0)))\n"
        "w = threading.Thread(target=worker); w.start()\n"
        "n = pin_other_threads(None, 'idle')\n"
        "go.set(); w.join()\n"
        "print(n, os.sched_getscheduler(0) == os.SCHED_OTHER, seen[0] == os.SCHED_IDLE,\n"
        "      seen[1] == os.SCHED_IDLE, seen[2] == sorted(os.sched_getaffinity(0)), flush=True)\n")
    assert _in_child(code)[0] == "1 True True True True"
    with pytest.raises(ValueError, match="thread policy"):
        pin_other_threads(None, "fifo")


@pytest.mark.timeout(60)
def test_pin_other_threads_to_cpus_not_ours_says_so_once_and_carries_on(caplog):
    """A CPU this process may not use (``--zenoh-cpus 4096``): one warning, nothing moved,
    no exception -- the loop runs with its threads where they were."""
    from companion.lockstep import pin_other_threads

    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs Linux")
    go = threading.Event()
    t = threading.Thread(target=go.wait)
    t.start()
    try:
        before = os.sched_getaffinity(t.native_id)
        with caplog.at_level("WARNING", logger="skyleash.lockstep"):
            assert pin_other_threads({4096}) == 0
        assert os.sched_getaffinity(t.native_id) == before
        assert sum("pin_threads_failed" in r.getMessage() for r in caplog.records) == 1
    finally:
        go.set()
        t.join()
