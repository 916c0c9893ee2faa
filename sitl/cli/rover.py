"""``skyleash-sitl rover``: the simulated rover alone behind its Zenoh endpoint, in real time.

The world (quad holding position, tether, rover) runs in a :class:`sitl.host.WorldHost` paced by
the wall clock (``--speedup`` times faster), and a :class:`sitl.rover_node.RoverNode` puts the
rover on Zenoh exactly as ``skyleash-sitl serve`` will.  This is the way to talk to the SITL
rover with ROS 2 tools, a plain Zenoh script or the companion without the MAVLink side.

Stops after ``--duration`` simulated seconds, or on SIGINT/SIGTERM, closing the session (the
liveliness token disappears) and the bag cleanly; exit status 0.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import time
from typing import Any

import numpy as np

from companion import scenario, zenoh_config
from companion.core import core as cc
from companion.core.params import WorldParams
from protocols import ros2
from protocols.zenoh_keys import KeyStyle, RoverTopics
from sitl import loop
from sitl.host import WorldHost
from sitl.rover_node import RoverNode, RoverNodeParams

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
"""Loopback only; 7448 and not Zenoh's 7447 so a zenohd, rmw_zenohd or zenoh-bridge-ros2dds
on the same machine keeps its usual port."""
MAX_LAG_S = 0.1
"""Behind the wall clock by more than this [s], the runner re-anchors instead of catching up."""
CMD_VEL_TYPES = {"twist": ros2.TWIST, "twist_stamped": ros2.TWIST_STAMPED}
log = logging.getLogger("skyleash.sitl.rover")


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "rover", help="the simulated rover alone on Zenoh (ROS 2 cmd_vel/odom), real time",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="circle",
                   help="built-in scenario name or TOML path: start pose, leader path, "
                   "obstacles, role schedule")
    p.add_argument("--duration", type=float, default=math.inf,
                   help="stop after this much simulated time [s]; inf: until interrupted")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="simulated seconds per wall-clock second")
    p.add_argument("--tick-hz", type=float, default=50.0, help="control tick rate [Hz]")
    p.add_argument("--key-style", choices=[s.value for s in KeyStyle], default="bridge",
                   help="zenoh-bridge-ros2dds keys or rmw_zenoh keys + attachment")
    p.add_argument("--namespace", default="", help="ROS namespace of the rover's topics")
    p.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (rmw_zenoh keys)")
    p.add_argument("--cmd-vel-topic", default="cmd_vel", help="velocity command topic")
    p.add_argument("--odom-topic", default="odom",
                   help="odometry topic (diff_drive_controller/odom on a bare ros2_control rover)")
    p.add_argument("--cmd-vel-type", choices=sorted(CMD_VEL_TYPES), default="twist",
                   help="geometry_msgs Twist or TwistStamped (Jazzy diff_drive_controller)")
    p.add_argument("--cmd-vel-timeout", type=float, default=0.5,
                   help="zero the wheels when the newest command is this old [s]")
    p.add_argument("--role", choices=("follower", "leader", "scenario"), default="follower",
                   help="follow cmd_vel, drive the scenario path, or switch as the scenario's "
                   "role trigger says")
    p.add_argument("--start-pose", type=float, nargs=3, metavar=("X_M", "Y_M", "YAW_RAD"),
                   default=None, help="rover start pose, ENU; None: the scenario path's "
                   "start, heading along it")
    p.add_argument("--clock", choices=("wall", "sim"), default="wall",
                   help="ROS stamps: wall-clock epoch at start + simulated time, or simulated "
                   "time from 0 (Gazebo's use_sim_time)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="write the rover's topics as a rosbag2 (MCAP) into DIR (must not exist)")
    p.add_argument("--seed", type=int, default=None, help="noise seed; None: the scenario's")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    zenoh_config.add_zenoh_arguments(p, default_listen=DEFAULT_LISTEN)
    p.set_defaults(func=run)


class _Stop:
    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, frame: Any) -> None:
        self.requested = True


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        raise SystemExit("--speedup must be a positive number")
    sc = scenario.load(args.scenario)
    wp, _cp = loop.apply_overrides(WorldParams(), cc.CoreParams(), sc.params)
    dt = 1.0 / args.tick_hz
    n_sub = round(dt / wp.physics_dt_s)
    if n_sub < 1 or abs(n_sub * wp.physics_dt_s - dt) > 1e-9:
        raise SystemExit(f"--tick-hz {args.tick_hz}: the tick must be a whole number of "
                         f"{wp.physics_dt_s} s physics steps")
    if args.start_pose is not None:
        pose = np.asarray(args.start_pose, float)
    else:
        r0, rv0 = sc.rover_path.at(0.0)
        heading = float(np.arctan2(rv0[1], rv0[0])) if np.hypot(*rv0) > 0 else 0.0
        pose = np.array([r0[0], r0[1], heading])
    host = WorldHost(wp, np.array([pose[0], pose[1], sc.quad_altitude_m]), pose,
                     seed=sc.seed if args.seed is None else args.seed)
    params = RoverNodeParams(
        style=KeyStyle(args.key_style),
        topics=RoverTopics(namespace=args.namespace, cmd_vel=args.cmd_vel_topic,
                           cmd_vel_type=CMD_VEL_TYPES[args.cmd_vel_type],
                           odom=args.odom_topic),
        domain_id=args.domain_id, cmd_vel_timeout_s=args.cmd_vel_timeout,
        clock_origin_ns=time.time_ns() if args.clock == "wall" else 0,
        position_sigma_m=float(np.max(wp.noise.rover_position_m)),
        heading_sigma_rad=float(np.max(wp.noise.rover_heading_rad)),
        range_max_m=sc.roles.detection_range_m)
    conf = zenoh_config.build_config(zenoh_config.options_from_args(args), [DEFAULT_LISTEN])
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    late_ticks = 0
    k = 0
    try:
        with RoverNode(host, conf, params, rover_params=wp.rover, scenario=sc,
                       record_dir=args.record) as node:
            node.set_leader({"follower": False, "leader": True, "scenario": None}[args.role])
            print(f"rover: keys cmd_vel={node.core.keys.cmd_vel} odom={node.core.keys.odom} "
                  f"alive={node.core.keys.alive}", flush=True)
            wall0 = time.monotonic()
            while not stop.requested:
                now_s = k * dt
                if now_s > args.duration + 1e-9:
                    break
                node.tick(now_s)
                host.advance(dt)
                k += 1
                wait = wall0 + k * dt / args.speedup - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                elif wait < -dt / args.speedup:
                    late_ticks += 1
                    if wait < -MAX_LAG_S:
                        # A long stall: let simulated time slip instead of bursting ticks
                        # (and odom) to catch up.
                        wall0 -= wait
            log.warning("rover: stopped after %.2f simulated s, %d ticks (%d late); cmd_vel "
                        "accepted %d, rejected %s", k * dt, k, late_ticks, node.accepted,
                        node.rejected or "none")
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0
