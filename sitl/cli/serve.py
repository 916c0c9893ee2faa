"""``skyleash-sitl serve``: the simulated world behind its endpoints: the quad on MAVLink
(docs/sitl-mavlink.md) and the rover as a ROS 2 robot on Zenoh (docs/rover-zenoh.md), one
world, one clock."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import time
from typing import Any

from companion.cli import non_negative_number

DEFAULT_ENDPOINTS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")


def _xy(text: str, n: int) -> list[float]:
    vals = [float(v) for v in text.split(",")]
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return vals


def add_parser(sub: Any) -> None:
    p = sub.add_parser("serve", help="run the world behind MAVLink endpoints (PX4 or "
                       "ArduPilot personality)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--mavlink", action="append", default=None, metavar="URL",
                   help="endpoint udpout:HOST:PORT | udpin:HOST:PORT | tcpin:HOST:PORT "
                   f"(repeatable; default {' and '.join(DEFAULT_ENDPOINTS)})")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="which autopilot to behave like")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                       help="advance a tick when the client has answered it (default)")
    clock.add_argument("--realtime", dest="lockstep", action="store_false",
                       help="wall clock (MAVSDK, MAVProxy, QGroundControl)")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="real-time speed-up factor (also the freewheeling pace in lockstep)")
    p.add_argument("--lockstep-timeout", type=float, default=1.0, metavar="S",
                   help="wall seconds to wait for a lockstep answer before carrying on")
    p.add_argument("--lockstep-spin", type=non_negative_number, default=3.0, metavar="MS",
                   help="lockstep: poll for the answer this long [ms] before sleeping "
                   "(0: sleep at once; default 3, sitl/mavlink_serve.py LOCKSTEP_SPIN_S)")
    p.add_argument("--tick", type=float, default=0.02, metavar="S",
                   help="control tick [s] (a multiple of the 4 ms physics step)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this much simulated time (default: run until killed)")
    p.add_argument("--record", default=None, metavar="FILE.tlog",
                   help="record every frame in and out as a .tlog")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="world parameter (e.g. tether.rest_length_m=8, wind.steady_x_m_s=2, "
                   "quad.aero_drag_n_s2_m2=0.05, noise.position_m=0.02) or autopilot "
                   "parameter (e.g. COM_OF_LOSS_T=0.5); repeatable")
    p.add_argument("--seed", type=int, default=0, help="seed of sensor noise and gusts")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault (sitl/faults.py; docs/sitl-mavlink.md): "
                   "sensor@T+D:ch=attitude|position|velocity|thrust,mode=off|stuck|nan|bias|"
                   "delay[,bias=X/Y/Z][,delay=S], gust@T+D:speed=V,dir=DEG, "
                   "gusts@T+D:n=N[,speed=3-8,dur=1-3], slack@T+D[:dl=M], snag@T+D[:dl=M,k=F]; "
                   "T on the simulated clock [s]; repeatable")
    p.add_argument("--fault-seed", type=int, default=None, metavar="N",
                   help="seed of random fault schedules (gusts@…); default --seed")
    p.add_argument("--truth-rate", type=float, default=10.0, metavar="HZ",
                   help="SITL-only ground truth (DEBUG_VECT / NAMED_VALUE_FLOAT); 0 = off")
    p.add_argument("--truth-to", choices=("wire", "record"), default="wire",
                   help="where the ground truth goes: with the streams (wire), or only into "
                   "--record's tlog (record: the main job's metrics read it there, the "
                   "companion never does)")
    p.add_argument("--quad-start", type=lambda s: _xy(s, 2), default=[0.0, 0.0],
                   metavar="X,Y", help="quad's start on the ground, ENU [m] (home)")
    p.add_argument("--rover-start", type=lambda s: _xy(s, 3), default=[-1.0, 0.0, 0.0],
                   metavar="X,Y,YAW", help="rover's start pose, ENU [m, m, rad]")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing on every endpoint with the 32-byte key in FILE (32 "
                   "raw bytes or 64 hex characters, mode 600); timestamps persisted in "
                   "FILE.timestamp. Off by default (MAVSDK cannot sign): unsigned frames (but "
                   "RADIO_STATUS) and MAVLink 1 are then refused")
    p.add_argument("--signing-link-id", type=int, default=0, metavar="N",
                   help="the link id of our signed frames (0..255)")
    rv = p.add_argument_group("rover on Zenoh")
    rv.add_argument("--no-rover", dest="rover", action="store_false", default=True,
                    help="do not put the rover on Zenoh (MAVLink side only)")
    rv.add_argument("--scenario", default=None,
                    help="scenario (built-in or TOML) for the rover's leader path, obstacles "
                    "and role trigger; None: the rover only follows cmd_vel")
    rv.add_argument("--rover-role", choices=("arbiter", "follower", "leader", "scenario"),
                    default=None, help="the role arbiter decides (the companion hosts it; "
                    "default with --scenario), follow cmd_vel (default without), drive the "
                    "scenario path, or switch as the scenario's role trigger says")
    rv.add_argument("--key-style", choices=("bridge", "rmw_zenoh"), default="bridge",
                    help="zenoh-bridge-ros2dds keys or rmw_zenoh keys + attachment")
    rv.add_argument("--namespace", default="", help="ROS namespace of the rover's topics")
    rv.add_argument("--mission-start", type=float, default=0.0, metavar="S",
                    help="simulated time at which the scenario's clock (role schedule, rover "
                    "leader path) starts; give the companion the same")
    rv.add_argument("--rover-clock", choices=("auto", "sim", "wall"), default="auto",
                    help="the rover's ROS stamps: simulated seconds, or the wall clock's "
                    "epoch plus them; auto: sim in lockstep, wall in real time")
    rv.add_argument("--rover-record", metavar="DIR", default=None,
                    help="write the rover's topics as a rosbag2 (MCAP) into DIR")
    rv.add_argument("--cmd-vel-out", choices=("wire", "record"), default="wire",
                    help="where the rover's applied command (<cmd_vel>_out) goes: published "
                    "on Zenoh (wire), or only into --rover-record's bag (record: the main "
                    "job's figures read it there, the companion never does)")
    from companion import zenoh_config
    from sitl.cli.rover import DEFAULT_LISTEN
    zenoh_config.add_zenoh_arguments(rv, default_listen=DEFAULT_LISTEN, thread_cpus=True)
    p.add_argument("--log-level", default="INFO", help="logging level")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from companion import scenario
    from companion.core import core as cc
    from companion.core.params import ParameterError, WorldParams
    from sitl.host import WorldHost
    from sitl.loop import apply_overrides
    from sitl.mavlink_autopilot import PARAMS, MavlinkAutopilot, sim_param_values
    from sitl.mavlink_serve import parse_endpoint

    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        endpoints = [parse_endpoint(u) for u in (args.mavlink or DEFAULT_ENDPOINTS)]
        overrides = scenario.parse_overrides(args.param)
        ap_over = {k: float(v) for k, v in overrides.items() if k in PARAMS[args.autopilot]}
        world_over = {k: v for k, v in overrides.items() if k not in ap_over}
        from protocols import gate
        args.envelope = gate.envelope_from_overrides(overrides.items())   # gate.FIELD=VALUE
        for name, sim in (("geofence_radius_m", "SIM_ENV_R_M"), ("max_alt_m", "SIM_ENV_ALT_M"),
                          ("max_horizontal_speed_m_s", "SIM_ENV_VEL"),
                          ("max_accel_m_s2", "SIM_ENV_ACC")):
            if f"gate.{name}" in overrides:   # the autopilot's PARAM_SET-able face of it
                ap_over[sim] = float(getattr(args.envelope, name))
        if args.truth_to == "record" and not args.record:
            raise ValueError("--truth-to record needs --record FILE.tlog (the ground truth "
                             "would go nowhere)")
        if args.cmd_vel_out == "record" and not (args.rover and args.rover_record):
            raise ValueError("--cmd-vel-out record needs the rover and --rover-record DIR "
                             "(the applied command would go nowhere)")
        wp, _ = apply_overrides(WorldParams(), cc.CoreParams(), world_over)
        n = round(args.tick / wp.physics_dt_s)
        if n < 1 or abs(n * wp.physics_dt_s - args.tick) > 1e-9:
            raise ValueError(f"--tick {args.tick} is not a multiple of the physics step "
                             f"{wp.physics_dt_s} s")
        if args.speedup <= 0:
            raise ValueError("--speedup must be > 0")
        from sitl import faults
        plan = faults.plan_from_specs(args.fault, args.seed if args.fault_seed is None
                                      else args.fault_seed)
        signing = None
        if args.signing_key is not None:
            from companion.mavlink_signing import LinkSigning
            signing = LinkSigning.from_key_file(args.signing_key, link_id=args.signing_link_id,
                                                name="SITL")
        args.signing = signing
    except (ValueError, ParameterError, scenario.ScenarioError) as e:
        print(f"skyleash-sitl serve: {e}", file=sys.stderr)
        return 2
    host = WorldHost(wp, np.array([*args.quad_start, 0.0]), np.array(args.rover_start),
                     seed=args.seed)
    host.ground_contact = True
    host.set_motors(False)
    if plan.gusts or plan.tether:
        try:
            host.faults = faults.WorldFaults(plan, host.model)
        except faults.FaultError as e:
            print(f"skyleash-sitl serve: {e}", file=sys.stderr)
            return 2
    for line in plan.describe():
        logging.getLogger("sitl.faults").info("fault: %s", line)
    ap = MavlinkAutopilot(args.autopilot, sysid=args.sysid, param_overrides=ap_over,
                          sim_values=sim_param_values(wp), unix_epoch_s=time.time(),
                          truth_rate_hz=args.truth_rate, tick_dt_s=args.tick,
                          gravity_m_s2=float(np.asarray(wp.quad.gravity_m_s2).reshape(-1)[0]),
                          home_enu_m=(args.quad_start[0], args.quad_start[1], 0.0),
                          envelope=args.envelope)
    if plan.sensors:
        ap.telemetry_faults = faults.TelemetryFaults(plan.sensors)
    ap.truth_on_wire = args.truth_to == "wire"
    record = open(args.record, "wb") if args.record else None
    try:
        with contextlib.ExitStack() as stack:
            tickers, late, awaiting, answered_first, prepare = [], [], [], [], []
            if args.rover:
                try:
                    node = _rover_node(args, host, wp)
                    role = args.rover_role or ("arbiter" if args.scenario else "follower")
                    if role == "arbiter":
                        node.use_arbiter()
                    else:
                        node.set_leader({"follower": False, "leader": True,
                                         "scenario": None}[role])
                    stack.enter_context(node)
                except (ValueError, scenario.ScenarioError) as e:
                    print(f"skyleash-sitl serve: {e}", file=sys.stderr)
                    return 2
                node.defer_extras = True
                node.early_odometry = node.arbiter_ahead = node.drive_after_burst = \
                    bool(args.lockstep)
                if node.drive_after_burst:   # the samples before the burst, the rest after it
                    tickers.append(node.take_inputs)
                    late.append(node.tick)
                else:
                    tickers.append(node.tick)
                late.append(node.flush)
                answered_first.append(node.awaiting_replies)
                awaiting.append(node.awaiting_cmd_vel)
                prepare.append(node.prepare)
            rc = _serve(args, host, ap, endpoints, record, tickers, late, awaiting,
                        answered_first, prepare)
            if args.rover:
                logging.getLogger("sitl.rover").info(
                    "rover: cmd_vel accepted %d, rejected %s", node.accepted,
                    node.rejected or "none")
            return rc
    finally:
        if record is not None:
            record.close()


def _rover_node(args: argparse.Namespace, host: Any, wp: Any) -> Any:
    """The Zenoh rover node on the shared world (sitl/rover_node.py's integration contract)."""
    import numpy as np

    from companion import scenario, zenoh_config
    from protocols.zenoh_keys import KeyStyle, RoverTopics
    from sitl.cli.rover import DEFAULT_LISTEN
    from sitl.rover_node import RoverNode, RoverNodeParams

    sc = scenario.load(args.scenario) if args.scenario else None
    params = RoverNodeParams(
        style=KeyStyle(args.key_style), topics=RoverTopics(namespace=args.namespace),
        clock_origin_ns=0 if (args.lockstep if args.rover_clock == "auto"
                              else args.rover_clock == "sim") else time.time_ns(),
        position_sigma_m=float(np.max(wp.noise.rover_position_m)),
        heading_sigma_rad=float(np.max(wp.noise.rover_heading_rad)),
        mission_start_s=args.mission_start, envelope=args.envelope,
        **({"range_max_m": sc.roles.detection_range_m} if sc else {}))
    conf = zenoh_config.build_config(zenoh_config.options_from_args(args), [DEFAULT_LISTEN])
    return RoverNode(host, conf, params, rover_params=wp.rover, scenario=sc,
                     record_dir=args.rover_record,
                     cmd_vel_out_on_wire=args.cmd_vel_out == "wire")


def _serve(args: argparse.Namespace, host: Any, ap: Any, endpoints: Any, record: Any,
           tickers: list[Any], late_tickers: list[Any], awaiting: list[Any],
           answered_first: list[Any],
           preparers: list[Any]) -> int:
    from sitl import fastworld
    from sitl.mavlink_serve import Server

    # the world's kernel loaded (or compiled) now: on the first tick's integration, after the
    # t = 0 burst has gone out, it stalled the clock 0.3-0.5 s (seconds on a cold numba
    # cache) -- long enough for a client that came up meanwhile to declare the telemetry lost
    load_s = fastworld.compile_now()
    logging.getLogger("sitl.mavlink").info("event=world_kernel load_s=%.2f", load_s)
    server = Server(host, ap, endpoints, tick_dt_s=args.tick, lockstep=args.lockstep,
                    speedup=args.speedup, lockstep_timeout_s=args.lockstep_timeout,
                    lockstep_spin_s=args.lockstep_spin / 1000.0,
                    record=record, tickers=tickers, late_tickers=late_tickers, awaiting=awaiting,
                    answered_first=answered_first,
                    preparers=preparers, signing=args.signing,
                    zenoh_cpus=args.zenoh_cpus,
                    zenoh_thread_policy=args.zenoh_thread_policy)
    try:
        server.open()
    except OSError as e:
        print(f"skyleash-sitl serve: cannot open endpoint: {e}", file=sys.stderr)
        return 2
    logging.getLogger("sitl.mavlink").info(
        "serving %s personality, %s clock%s", args.autopilot,
        "lockstep" if args.lockstep else "real-time",
        f" x{args.speedup:g}" if args.speedup != 1 else "")
    try:
        status = server.run(args.duration)
    finally:
        server.close()
        if args.signing is not None:
            args.signing.close()
    logging.getLogger("sitl.mavlink").info("%s: %s", status.value, server.summary())
    return 0
