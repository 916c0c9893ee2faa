"""``skyleash-sitl run SCENARIO``: the main job end to end over real protocols.

Starts the simulated world (``skyleash-sitl serve``, lockstep) and the companion process
(``skyleash-companion``) as separate processes on 127.0.0.1 with ports chosen free at run time,
lets the companion arm, take off and fly the scenario to its end, stops both by PID, and
writes into ``--out``:

- ``metrics.json`` in the schema of the in-process experiments (``transport: "sockets"``),
  the figures and ``report.md``;
- ``quad.tlog`` — every MAVLink frame in and out of the SITL (mavlogdump.py, MAVProxy and
  QGroundControl read it) and ``companion.tlog``, the companion's side;
- ``rover.mcap/`` — the rover's topics as a rosbag2 (MCAP), readable with ``ros2 bag`` and
  rosbags.

Mission time. Both processes agree that mission time 0 is ``--mission-start`` seconds on the
simulated clock (the autopilot's ``time_boot``): before it the companion takes off and holds
the quad over the path's start, the rover waits; from it the quad's path, the role schedule and
the rover's own leader path all run on the same clock. The metrics are taken on mission time
[0, duration] from the recordings: the quad's LOCAL_POSITION_NED (→ ENU at its home), the
rover's odometry, the companion's setpoints, the SITL-only true tether force (DEBUG_VECT
``TETHER_F``). The companion's force estimate never goes on the wire, so
``force_estimate_rms_error_n`` is null here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from companion import mission as mi
from companion import scenario
from companion.core import roles
from companion.core.model import F64
from protocols import frames
from protocols.mavlink.tlog import TlogReader
from sitl import experiments, loop

DEFAULT_MISSION_START_S = 25.0
"""Simulated seconds for connecting, arming, taking off to the scenario altitude and entering
OFFBOARD/GUIDED before mission time 0 (lockstep takeoff to 6.2 m takes ≈ 12 s)."""
SAMPLE_DT_S = 0.02
"""The metrics' time grid [s]: the in-process loop's control period."""


class RunError(RuntimeError):
    """The end-to-end run could not complete (a process failed or timed out)."""


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


TAKEOFF_NOT_BEFORE_S = 2.0
"""The companion's takeoff not before this time of the autopilot's clock [s] (its
``--takeoff-not-before``). Until the first answered tick the SITL runs in real time, and a
command sent then is taken in at the tick it was sent for or the next, by a race: the
companion, which came up at ~1 s and armed at once, took off a tick late in 4 runs of 30
(RMS 0.12594792 instead of 0.12594449 m). In lockstep it answers every tick from its first
position on, so by 2 s lockstep is engaged and the takeoff starts at the same tick in every
run (a companion up later than that takes off at once, as before)."""

LOW_LATENCY = ("--zenoh-low-latency", "on")
"""Both processes of the main job on Zenoh's LowLatency transport: the only Zenoh peers of the
run are these two (``companion.zenoh_config.DEFAULT_LOW_LATENCY`` says what it gains, and why
it is not every session's default)."""

PIN_CPUS = True
"""``run_end_to_end``'s default: the SITL's process on one CPU and the companion's on another
(:func:`pin_plan`), each with all its threads (Zenoh's are created later and inherit it).
Unpinned, a Zenoh put's socket write woke the peer's receive thread onto the writer's own CPU,
where it ran before the put returned (py-spy: a put was 29 % of the serve loop's busy samples,
34 % of the companion's); pinned, the woken thread runs beside its own process's main thread,
which is only polling for that very message. The circle over sockets, 20 interleaved pairs
in three series (the worktree pinned with ``taskset``, then this code): paired ratio median
1.020, mean 1.038, 14 of 20 faster (series medians 1.046, 0.999, 1.034) -- a small gain
against this machine's noise, kept because it never costs the loop's own work anything.
Since then the Zenoh threads run at ``batch`` policy from the loop's start
(:data:`ZENOH_THREADS`: 1.099 more). ``--no-pin-cpus`` leaves the scheduler free (a machine
with other work on those CPUs), and then leaves the Zenoh threads alone too."""


ZENOH_THREADS = "batch"
"""With :data:`PIN_CPUS`: from its loop's start, each process's Zenoh threads -- on its own CPU,
beside its main thread -- run at this Linux scheduling policy (``--zenoh-thread-policy``,
:func:`companion.lockstep.pin_other_threads`; None: left as they started). At ``batch`` a
message's wake-up does not preempt the main thread, which mostly computes then and needs the
message only when it next waits (a lockstep loop waits for its peer every tick), and the
threads keep a fair share of the CPU. What each placement gave, the circle over sockets in
interleaved series against the commit before (session 10, 2026-12-15):

- own CPU, ``batch`` (this): paired ratio median 1.099, 6 of 10 faster, against the threads on
  the other process's CPU at normal policy (below);
- own CPU, ``idle``: 1.143, 8 of 10 (29 of 41 over four series), and 1.072 against ``batch``
  (7 of 10) -- but the threads then run only when nothing else wants the CPU, and with one
  more process beside the loop (``tools/bench/stall_watch.py``'s canary) 4 ticks of 20.5-23.3
  ms in 20 runs came from the loop itself (the canary ran throughout three of them, and for
  11.8 of the fourth's 20.8 ms); ``batch``: none in 10 such runs (session 9's placement:
  none in 68);
- the other process's CPU, at normal policy (``--zenoh-cpus``, session 9 to here: 1.050
  against the threads left beside their main thread at normal policy, 8 of 8);
- the other process's CPU, ``idle``: 0.887, 1 of 5 faster.

Each placement ran the circle to the same RMS to the last bit."""


def pin_plan(enabled: bool = PIN_CPUS) -> tuple[int, int] | None:
    """(SITL's CPU, companion's CPU): the first two this process may run on, or None when
    pinning is off or there are fewer than two."""
    if not enabled or not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[0], cpus[1]) if len(cpus) >= 2 else None


@contextlib.contextmanager
def _process(args: Sequence[str], log_path: Path,
             cpu: int | None = None) -> Iterator[subprocess.Popen[bytes]]:
    log = open(log_path, "wb")   # closed in finally
    proc = subprocess.Popen([sys.executable, *args], stdout=log, stderr=subprocess.STDOUT)
    if cpu is not None:
        # at once, while the child's interpreter starts: it has no thread yet, and every
        # thread it starts (numba's, Zenoh's) inherits its main thread's affinity
        try:
            os.sched_setaffinity(proc.pid, {cpu})
        except OSError as e:   # it exited already, or the CPU went away: run unpinned
            print(f"skyleash-sitl run: could not pin pid {proc.pid} to CPU {cpu}: {e}",
                  file=sys.stderr)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        log.close()


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """Everything needed to start both processes."""

    scenario_path: str
    autopilot: str
    seed: int
    variant: str
    mission_start_s: float
    out: Path
    world_overrides: Mapping[str, Any]
    core_overrides: Mapping[str, Any]
    realtime: bool = False
    """serve ``--realtime`` and the companion at its fixed rate (no lockstep): wall-clock
    delay and loss on the links then act as on a vehicle."""
    serve_extra: tuple[str, ...] = ()
    """More serve flags (e.g. ``--fault …``)."""
    companion_extra: tuple[str, ...] = ()
    """More companion flags (e.g. ``--vehicle-clock newest``)."""
    companion_lockstep: bool | None = None
    """The companion's ``--lockstep`` pacing (a core step per new ATTITUDE); None: as the
    SITL's clock (on in lockstep, off in real time)."""


def _write_params(path: Path, overrides: Mapping[str, Any]) -> None:
    lines = []
    for k, v in overrides.items():
        val = ("true" if v else "false") if isinstance(v, bool) else (
            json.dumps(v) if isinstance(v, str) else repr(float(v)))
        lines.append(f'"{k}" = {val}')
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _commands(plan: RunPlan, sc: scenario.Scenario,
              proxy_port: int | None = None) -> tuple[list[str], list[str], int]:
    """serve's and the companion's command lines and the companion's MAVLink UDP port (PX4;
    0 for TCP). With ``proxy_port`` serve sends there instead (a chaos proxy forwards)."""
    zport = _free_port(socket.SOCK_STREAM)   # the companion listens on an ephemeral port
    if plan.autopilot == "px4":
        mport = _free_port(socket.SOCK_DGRAM)
        serve_ep = f"udpout:127.0.0.1:{mport if proxy_port is None else proxy_port}"
        comp_ep = f"udpin:127.0.0.1:{mport}"
    else:
        if proxy_port is not None:
            raise ValueError("the chaos proxy is UDP: use the px4 personality")
        mport = _free_port(socket.SOCK_STREAM)
        serve_ep, comp_ep = f"tcpin:127.0.0.1:{mport}", f"tcp:127.0.0.1:{mport}"
    r0, rv0 = (tuple(float(v) for v in a) for a in sc.rover_path.at(0.0))
    heading = float(np.arctan2(rv0[1], rv0[0])) if np.hypot(*rv0) > 0 else 0.0
    q0 = tuple(float(v) for v in sc.quad_path.at(0.0)[0])
    end_s = plan.mission_start_s + sc.duration_s + 5.0
    serve = ["-m", "sitl", "serve", "--realtime" if plan.realtime else "--lockstep",
             "--rover-clock", "sim", "--autopilot", plan.autopilot,
             "--mavlink", serve_ep, "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
             "--scenario", plan.scenario_path, "--rover-role", "arbiter",
             "--mission-start", repr(plan.mission_start_s),
             "--quad-start", f"{q0[0]!r},{q0[1]!r}",
             "--rover-start", f"{r0[0]!r},{r0[1]!r},{heading!r}",
             "--record", str(plan.out / "quad.tlog"),
             "--rover-record", str(plan.out / "rover.mcap"),
             "--seed", str(plan.seed), "--duration", repr(end_s),
             # the metrics' true tether force, every tick, into quad.tlog only: the
             # companion never reads it, so it stays off the wire (4 frames a tick)
             "--truth-rate", "50", "--truth-to", "record", "--cmd-vel-out", "record",
             *LOW_LATENCY]
    for k, v in plan.world_overrides.items():
        serve += ["--param", f"{k}={v}"]
    serve += list(plan.serve_extra)
    params = plan.out / "core_params.toml"
    _write_params(params, {**plan.core_overrides, "variant": plan.variant})
    companion = ["-m", "companion", "--mavlink", comp_ep, "--zenoh", f"tcp/127.0.0.1:{zport}",
                 "--zenoh-listen", "tcp/127.0.0.1:0", "--scenario", plan.scenario_path,
                 "--params", str(params), "--takeoff", repr(sc.quad_altitude_m),
                 "--takeoff-not-before", repr(TAKEOFF_NOT_BEFORE_S),
                 "--origin", f"{q0[0]!r},{q0[1]!r}",
                 *(("--lockstep",) if (not plan.realtime if plan.companion_lockstep is None
                                       else plan.companion_lockstep) else ()),
                 "--mission-start", repr(plan.mission_start_s),
                 "--record", str(plan.out / "companion.tlog"), *LOW_LATENCY,
                 *plan.companion_extra]
    return serve, companion, mport if plan.autopilot == "px4" else 0


_STATUS = re.compile(r"event=status state=(\w+) .*?leader=(\w+) mission_t=([\d.]+)")


def _progress(log: Path, wall0: float, mission_start_s: float, stream: TextIO) -> None:
    text = log.read_text(errors="replace")
    found = _STATUS.findall(text[-4000:])
    if not found:
        return
    state, leader, mt = found[-1]
    t_sim = mission_start_s + float(mt)
    wall = time.monotonic() - wall0
    line = (f"run: mission {float(mt):6.1f} s  sim {t_sim:6.1f} s  "
            f"x{t_sim / max(wall, 1e-9):4.1f} real time  state {state:7s} leader {leader:6s}")
    if stream.isatty():
        print("\r" + line, end="", file=stream, flush=True)
    else:   # a log file: a line every few seconds, not a carriage-return stream
        print(line, file=stream, flush=True)


def _split_overrides(overrides: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    shared = set(loop.SHARED_SECTIONS)
    w, c = {}, {}
    for k, v in overrides.items():
        head = k.split(".", 1)[0]
        if head in mi.WORLD_ONLY:
            w[k] = v
        elif head in shared:
            w[k], c[k] = v, v
        else:
            c[k] = v
    return w, c


_QUAD_ROLE = re.compile(r"event=role side=quad role=(lead|follow|hold) epoch=\d+ "
                        r"t_vehicle=([\d.]+)")


def _logged_roles(log_path: Path, ts: F64) -> np.ndarray | None:
    """Who led at each time ``ts`` [s, vehicle clock], from the companion's own role lines
    (the arbiter's grants as the quad side applied them; a hold keeps the previous leader),
    or None if the log has none. Rebuilding the switches from the scenario's trigger on the
    recorded odometry put them 0.04–0.16 s early and made them flicker at an obstacle's
    range edge (10–14 "switches" for 4 on the obstacle course)."""
    if not log_path.exists():
        return None
    ev = [(float(m.group(2)), roles.QUAD_LEADS if m.group(1) == "lead" else roles.ROVER_LEADS)
          for m in _QUAD_ROLE.finditer(log_path.read_text(errors="replace"))
          if m.group(1) != "hold"]
    if not ev:
        return None
    times = np.array([e[0] for e in ev])
    vals = np.array([e[1] for e in ev], dtype=np.int64)
    idx = np.searchsorted(times, ts, side="right") - 1
    return np.where(idx >= 0, vals[np.clip(idx, 0, None)], roles.QUAD_LEADS).astype(np.int64)


def read_run(out: Path, sc: scenario.Scenario, mission_start_s: float, variant: str,
             origin_m: F64) -> loop.LoopResult:
    """The recordings of a run on the mission-time grid, as a :class:`loop.LoopResult`."""
    from rosbags.highlevel import AnyReader

    quad_t, quad_p, quad_v, truth_t, truth_f = [], [], [], [], []
    boot_s = None   # the SITL's clock, from the newest message that carries time_boot_ms
    for e in TlogReader().read_all((out / "quad.tlog").read_bytes()):
        msg = getattr(e.item, "msg", None)
        if msg is None or e.item.header.sysid != 1 or e.item.header.compid != 1:
            continue
        k = msg.get_type()
        if hasattr(msg, "time_boot_ms"):
            boot_s = msg.time_boot_ms / 1000.0
        if k == "LOCAL_POSITION_NED":
            quad_t.append(msg.time_boot_ms / 1000.0)
            quad_p.append(frames.ned_to_enu(np.array([msg.x, msg.y, msg.z])))
            quad_v.append(frames.ned_to_enu(np.array([msg.vx, msg.vy, msg.vz])))
        elif k == "DEBUG_VECT" and msg.name.rstrip("\x00") == "TETHER_F" and boot_s is not None:
            truth_t.append(boot_s)   # sent in the same tick as that tick's telemetry
            truth_f.append(frames.ned_to_enu(np.array([msg.x, msg.y, msg.z])))
    sp_t, sp = [], []
    for e in TlogReader().read_all((out / "companion.tlog").read_bytes()):
        msg = getattr(e.item, "msg", None)
        if msg is not None and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            sp_t.append(msg.time_boot_ms / 1000.0)
            sp.append(np.concatenate([frames.ned_to_enu(np.array([msg.x, msg.y, msg.z])),
                                      frames.ned_to_enu(np.array([msg.vx, msg.vy, msg.vz]))]))
    rov_t, rov_p, rov_yaw = [], [], []
    with AnyReader([out / "rover.mcap"]) as reader:
        conns = [c for c in reader.connections if c.msgtype == "nav_msgs/msg/Odometry"]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            rov_t.append(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)
            rov_p.append([m.pose.pose.position.x, m.pose.pose.position.y])
            q = m.pose.pose.orientation
            rov_yaw.append(frames.quat_enu_flu_to_yaw_enu(np.array([q.w, q.x, q.y, q.z])))
    if len(quad_t) < 10 or len(rov_t) < 10 or len(sp_t) < 10:
        raise RunError(f"too little recorded: {len(quad_t)} quad positions, {len(rov_t)} rover "
                       f"odometry samples, {len(sp_t)} setpoints")
    t = np.arange(0.0, sc.duration_s + 1e-9, SAMPLE_DT_S)
    ts = t + mission_start_s

    def on_grid(tt: list[float], vv: list[Any]) -> F64:
        tt_a, vv_a = np.asarray(tt), np.asarray(vv, dtype=float)
        order = np.argsort(tt_a, kind="stable")
        tt_a, vv_a = tt_a[order], vv_a[order]
        if ts[-1] > tt_a[-1] + 0.1 or ts[0] < tt_a[0] - 0.1:
            raise RunError(f"the recording covers {tt_a[0]:.2f}–{tt_a[-1]:.2f} s, the mission "
                           f"{ts[0]:.2f}–{ts[-1]:.2f} s")
        return np.stack([np.interp(ts, tt_a, vv_a[:, j]) for j in range(vv_a.shape[1])], axis=1)

    quad_pos = on_grid(quad_t, quad_p) + origin_m
    quad_vel = on_grid(quad_t, quad_v)
    rover_pos = on_grid(rov_t, rov_p)
    setpoint = on_grid(sp_t, sp)
    setpoint[:, :3] += origin_m
    force_true = on_grid(truth_t, truth_f) if len(truth_t) > 1 else np.full((len(t), 3), np.nan)
    role = _logged_roles(out / "companion.log", ts)
    if role is None:   # no arbiter (--roles scenario): the trigger on the recorded path
        role_src = mi.ScenarioRoles(mi.Mission(sc))
        from companion.core.telemetry import RoverOdometry
        role = np.array([role_src.role(tk, RoverOdometry(
            pos_m=rover_pos[i:i + 1], yaw_rad=np.zeros(1), speed_m_s=np.zeros(1)))
            for i, tk in enumerate(t)], dtype=np.int64)
        role = np.where(role < 0, roles.QUAD_LEADS, role)
    n = len(t)
    sp7 = np.zeros((n, 7))
    sp7[:, :6] = setpoint
    return loop.LoopResult(
        t_s=t, quad_pos_m=quad_pos[:, None], quad_vel_m_s=quad_vel[:, None],
        rover_pos_m=rover_pos[:, None], rover_yaw_rad=on_grid(rov_t, np.asarray(rov_yaw)[:, None]),
        quad_setpoint=sp7[:, None], rover_cmd=np.full((n, 1, 2), np.nan),
        follower_ref_m=np.full((n, 1, 2), np.nan), force_est_n=np.full((n, 1, 3), np.nan),
        force_true_n=force_true[:, None], leader_pos_est_m=np.full((n, 1, 2), np.nan),
        leader_vel_est_m_s=np.full((n, 1, 2), np.nan), role=role[:, None],
        quad_path_m=np.stack([sc.quad_path.at(tk)[0] for tk in t]),
        rover_path_m=np.stack([sc.rover_path.at(tk)[0] for tk in t]), variant=variant)


def run_end_to_end(name_or_path: str, out: Path, *, autopilot: str = "px4",
                   seed: int | None = None, overrides: Mapping[str, Any] | None = None,
                   variant: str | None = None, mission_start_s: float = DEFAULT_MISSION_START_S,
                   timeout_s: float = 900.0, figures: bool = True,
                   progress: TextIO | None = sys.stderr, realtime: bool = False,
                   chaos: tuple[Any, Any, int] | None = None,
                   serve_extra: Sequence[str] = (),
                   companion_extra: Sequence[str] = (),
                   companion_lockstep: bool | None = None,
                   pin_cpus: bool = PIN_CPUS) -> dict[str, Any]:
    """Run the scenario over sockets; write the outputs (module docstring); return the
    metrics document.

    ``pin_cpus``: the two processes on two CPUs of their own (:data:`PIN_CPUS`).
    ``realtime``: serve ``--realtime``, the companion at its fixed rate (see :class:`RunPlan`).
    ``chaos`` = (fwd, back, seed): a :class:`sitl.chaos.ChaosProxy` in this process between
    serve's MAVLink and the companion's (PX4 only), ``fwd`` the telemetry direction, ``back``
    the companion's; its counts go into the document as ``chaos``. ``serve_extra``,
    ``companion_extra``: more serve flags (``--fault …``), companion flags
    (``--vehicle-clock …``); ``companion_lockstep``: see :class:`RunPlan`."""
    if autopilot not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot must be px4 or ardupilot, got {autopilot!r}")
    sc = scenario.load(name_or_path)
    if seed is not None:
        sc = dataclasses.replace(sc, seed=seed)
    variant = variant or sc.variants[0]
    out.mkdir(parents=True, exist_ok=True)
    _clear_recordings(out)
    scen_path = name_or_path if name_or_path in scenario.BUILTINS else str(
        Path(name_or_path).resolve())
    overrides = {**sc.params, **dict(overrides or {})}
    w_over, c_over = _split_overrides(overrides)
    plan = RunPlan(scenario_path=scen_path, autopilot=autopilot, seed=sc.seed, variant=variant,
                   mission_start_s=mission_start_s, out=out, world_overrides=w_over,
                   core_overrides={k: v for k, v in c_over.items() if k not in sc.params},
                   realtime=realtime, serve_extra=tuple(serve_extra),
                   companion_extra=tuple(companion_extra),
                   companion_lockstep=companion_lockstep)
    # in real time the SITL's clock runs from its start: give it its first ticks (the world
    # kernel's first call loads its compiled code, ≈ 1 s) before the companion connects, or
    # that gap is a telemetry loss (a hold) in the middle of the takeoff. Lockstep keeps 0.5 s:
    # the SITL freewheels until the first answer, and the companion, up by ≈ 1 s of simulated
    # time, answers from then on and takes off at TAKEOFF_NOT_BEFORE_S
    settle_s = 2.5 if realtime else 0.5
    proxy = None
    cpus = pin_plan(pin_cpus)
    with contextlib.ExitStack() as stack:
        if chaos is not None:
            from sitl.chaos import ChaosProxy
            proxy_port = _free_port(socket.SOCK_DGRAM)
            serve_cmd, comp_cmd, comp_port = _commands(plan, sc, proxy_port)
            proxy = ChaosProxy(("127.0.0.1", proxy_port), ("127.0.0.1", comp_port),
                               fwd=chaos[0], back=chaos[1], seed=chaos[2]).start()
            stack.callback(proxy.stop)
            wall0 = _run_processes(serve_cmd, comp_cmd, out, timeout_s, mission_start_s,
                                   progress, settle_s=settle_s, cpus=cpus)
        else:
            for attempt in range(PORT_ATTEMPTS):
                serve_cmd, comp_cmd, _ = _commands(plan, sc)
                try:
                    wall0 = _run_processes(serve_cmd, comp_cmd, out, timeout_s,
                                           mission_start_s, progress, settle_s=settle_s,
                                           cpus=cpus)
                    break
                except RunError:
                    # a port chosen free was taken before the process bound it (another job
                    # on the machine): fresh ports, fresh recordings
                    if attempt + 1 == PORT_ATTEMPTS or not _port_taken(out):
                        raise
                    _clear_recordings(out)
    return _finish(out, sc, overrides, variant, autopilot, mission_start_s, wall0, figures,
                   None if proxy is None else proxy.summary())


def _clear_recordings(out: Path) -> None:
    for stale in ("quad.tlog", "companion.tlog"):
        (out / stale).unlink(missing_ok=True)
    bag = out / "rover.mcap"
    if bag.exists():
        import shutil
        shutil.rmtree(bag)


def _port_taken(out: Path) -> bool:
    return any("Address already in use" in (out / f).read_text(errors="replace")
               for f in ("serve.log", "companion.log") if (out / f).exists())


PORT_ATTEMPTS = 3
"""``run_end_to_end`` tries again with fresh ports when one it chose was taken meanwhile."""


def _run_processes(serve_cmd: list[str], comp_cmd: list[str], out: Path, timeout_s: float,
                   mission_start_s: float, progress: TextIO | None,
                   settle_s: float = 0.5, cpus: tuple[int, int] | None = None) -> float:
    wall0 = last_line = time.monotonic()
    clog, slog = out / "companion.log", out / "serve.log"
    if cpus is not None and ZENOH_THREADS is not None:   # beside the main thread, at a policy
        serve_cmd = [*serve_cmd, "--zenoh-thread-policy", ZENOH_THREADS]
        comp_cmd = [*comp_cmd, "--zenoh-thread-policy", ZENOH_THREADS]
    with _process(serve_cmd, slog, None if cpus is None else cpus[0]) as sp:
        time.sleep(settle_s)
        with _process(comp_cmd, clog, None if cpus is None else cpus[1]) as cp:
            while cp.poll() is None:
                if sp.poll() is not None:
                    raise RunError(f"the SITL exited early ({sp.returncode}); see {slog}")
                if time.monotonic() - wall0 > timeout_s:
                    raise RunError(f"timed out after {timeout_s:.0f} s; see {clog}")
                if progress is not None and (progress.isatty()
                                             or time.monotonic() - last_line >= 5.0):
                    _progress(clog, wall0, mission_start_s, progress)
                    last_line = time.monotonic()
                time.sleep(0.25)
            if progress is not None and progress.isatty():
                print(file=progress)
            if cp.returncode != 0:
                raise RunError(f"the companion exited with {cp.returncode}; see {clog}")
    return wall0


def _finish(out: Path, sc: scenario.Scenario, overrides: Mapping[str, Any], variant: str,
            autopilot: str, mission_start_s: float, wall0: float, figures: bool,
            chaos_summary: dict[str, Any] | None) -> dict[str, Any]:
    clog = out / "companion.log"
    log = clog.read_text(errors="replace")
    if "mission complete" not in log:
        raise RunError(f"the companion stopped before the mission's end; see {clog}")
    active = re.search(r"to=ACTIVE .*?mission_t=([\d.]+)", log)
    if active and float(active.group(1)) > 0.0:
        raise RunError(f"the companion took control only at mission time "
                       f"{float(active.group(1)):.2f} s: raise --mission-start")
    q0, _ = sc.quad_path.at(0.0)
    result = read_run(out, sc, mission_start_s, variant, np.array([q0[0], q0[1], 0.0]))
    doc = experiments.metrics_document(sc, overrides, {variant: result}, transport="sockets")
    doc["autopilot"] = autopilot
    doc["mission_start_s"] = mission_start_s
    doc["wall_time_s"] = time.monotonic() - wall0
    if chaos_summary is not None:
        doc["chaos"] = chaos_summary
    compute = re.search(r"compute median (\d+) us, p99 (\d+) us", log)
    if compute:
        doc["companion_compute_us"] = {"median": int(compute.group(1)),
                                       "p99": int(compute.group(2))}
    (out / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    written: list[Path] = []
    if figures:
        from sitl import figures as fig
        written = fig.experiment_figures(sc, {variant: result}, out)
    from sitl import report
    (out / "report.md").write_text(report.experiment_report(doc, written), encoding="utf-8")
    return doc
