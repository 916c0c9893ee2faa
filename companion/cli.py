"""``skyleash-companion``: the companion process (docs/companion.md).

``main(argv) -> int``: 0 after a clean stop (SIGINT/SIGTERM, ``--duration``, the mission's
end), 2 for bad flags or inputs (argparse's convention), 1 when an endpoint cannot be opened.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

DEFAULT_MAVLINK = "udpin:127.0.0.1:14540"
DEFAULT_ZENOH = "tcp/127.0.0.1:7448"
"""The SITL rover's default listen endpoint (``skyleash-sitl rover``)."""
DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:0"
"""The companion's own peer listens on loopback, on a free port."""
CMD_VEL_TYPES = {"twist": "geometry_msgs/msg/Twist",
                 "twist_stamped": "geometry_msgs/msg/TwistStamped"}


def non_negative_number(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def positive_number(text: str) -> float:
    """argparse type: a finite number > 0 (shared by the companion's subcommands)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return v


def _xyz(text: str) -> tuple[float, float, float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y[,Z] numbers, got {text!r}") from None
    if len(vals) == 2:
        vals.append(0.0)
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y[,Z], got {text!r}")
    return (vals[0], vals[1], vals[2])


def build_parser() -> argparse.ArgumentParser:
    from companion import zenoh_config

    p = argparse.ArgumentParser(
        prog="skyleash-companion", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="The companion computer of the tethered quad-rover pair: MAVLink to the "
        "autopilot, Zenoh to the rover, the control core in between.",
        epilog="The operator's role command to a running companion: skyleash-companion role "
        "{quad,rover,hold,clear} --zenoh ENDPOINT [--timeout S] (see its --help).")
    p.add_argument("--mavlink", default=os.environ.get("SKYLEASH_MAVLINK_URL", DEFAULT_MAVLINK),
                   metavar="URL", help="autopilot endpoint udpin:HOST:PORT | udpout:HOST:PORT | "
                   "tcp:HOST:PORT (default from SKYLEASH_MAVLINK_URL)")
    p.add_argument("--autopilot", choices=("auto", "px4", "ardupilot"), default="auto",
                   help="autopilot flavour; auto: from HEARTBEAT.autopilot")
    p.add_argument("--target-system", type=int, default=1, help="the autopilot's sysid")
    p.add_argument("--sysid", type=int, default=1,
                   help="our MAVLink sysid (same system as the autopilot, as a companion is)")
    p.add_argument("--hold-mode", default=None,
                   help="hold mode name (default: AUTO.LOITER for PX4, LOITER for ArduPilot; "
                   "BRAKE also works on ArduPilot)")
    p.add_argument("--zenoh", default=DEFAULT_ZENOH, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (the rover, a router or a bridge); '' "
                   "for none (then give --zenoh-connect or --zenoh-config)")
    zenoh_config.add_zenoh_arguments(p, default_listen=DEFAULT_ZENOH_LISTEN, thread_cpus=True)
    p.add_argument("--namespace", default="", help="the rover's ROS namespace")
    p.add_argument("--key-style", choices=("bridge", "rmw_zenoh"), default="bridge",
                   help="zenoh-bridge-ros2dds keys, or rmw_zenoh keys + attachment")
    p.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (rmw_zenoh keys)")
    p.add_argument("--cmd-vel-topic", default="cmd_vel", help="the rover's velocity topic")
    p.add_argument("--odom-topic", default="odom", help="the rover's odometry topic")
    p.add_argument("--cmd-vel-type", choices=sorted(CMD_VEL_TYPES), default="twist",
                   help="geometry_msgs Twist or TwistStamped (Jazzy diff_drive_controller)")
    p.add_argument("--scenario", default="circle", metavar="FILE.toml|NAME",
                   help="mission: the quad's path and altitude, the role triggers, parameters")
    p.add_argument("--params", default=None, metavar="FILE.toml",
                   help="core parameter overrides (dotted keys, as --param of skyleash-sitl)"
                   "; a [gate] table sets the semantic gate's envelope (protocols/gate.py)")
    p.add_argument("--roles", choices=("arbiter", "scenario"), default="arbiter",
                   help="who leads: the role arbiter (hosted here as a Zenoh queryable on "
                   "<namespace>/arbiter; the rover runs the other participant), or the "
                   "scenario's trigger alone (for a rover without an arbiter participant)")
    p.add_argument("--takeoff", type=positive_number, default=None, metavar="ALT",
                   help="arm and take off to ALT m above home when landed; without it the "
                   "companion only joins a quad that is already flying")
    p.add_argument("--takeoff-not-before", type=non_negative_number, default=None,
                   metavar="S", help="with --takeoff: not before S s of the autopilot's clock "
                   "(skyleash-sitl run: 2, so that its first command goes out in lockstep); "
                   "None: as soon as the position is valid and the rover alive")
    p.add_argument("--land", action="store_true",
                   help="at the mission's end land (NAV_LAND; the autopilot disarms on "
                   "touchdown) and exit on the ground, instead of leaving the quad in its hold "
                   "mode")
    p.add_argument("--origin", type=_xyz, default=(0.0, 0.0, 0.0), metavar="X,Y[,Z]",
                   help="the autopilot's local origin (home) in the scenario's / rover's ENU "
                   "frame [m]")
    p.add_argument("--rate", type=positive_number, default=50.0, metavar="HZ",
                   help="control rate (also the core's control period)")
    p.add_argument("--keep-unused-streams", action="store_true",
                   help="leave PX4's default streams the companion does not read running "
                   "(ATTITUDE_QUATERNION, ODOMETRY, VFR_HUD, POSITION_TARGET_LOCAL_NED; by "
                   "default they are asked off: SET_MESSAGE_INTERVAL -1), for a link another "
                   "reader shares")
    p.add_argument("--lockstep", action="store_true",
                   help="answer every telemetry tick as soon as it arrives (SITL lockstep) "
                   "instead of ticking on the wall clock")
    p.add_argument("--lockstep-spin", type=non_negative_number, default=3.0, metavar="MS",
                   help="with --lockstep: poll for the next tick's telemetry this long [ms] "
                   "before sleeping (0: sleep at once; default 3)")
    p.add_argument("--vehicle-clock", choices=("newest", "projected"), default=None,
                   help="the autopilot's clock as the companion reads it: the newest "
                   "ATTITUDE stamp, or that clock carried on by the wall clock from the "
                   "fastest recent sample (default: newest with --lockstep, else projected; "
                   "docs/companion.md)")
    p.add_argument("--mission-start", type=float, default=None, metavar="S",
                   help="the autopilot's clock at which mission time 0 is [s] (agree it with "
                   "the SITL's --mission-start); default: the mission starts when the "
                   "companion takes control")
    p.add_argument("--duration", type=positive_number, default=None, metavar="S",
                   help="stop after S s of the autopilot's clock (default: the mission's end "
                   "or a signal)")
    p.add_argument("--record", default=None, metavar="FILE.tlog",
                   help="record the MAVLink traffic in and out as a .tlog")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing with the 32-byte key in FILE (32 raw bytes or 64 hex "
                   "characters, mode 600); timestamps persisted in FILE.timestamp. Off by "
                   "default: unsigned frames (but RADIO_STATUS) and MAVLink 1 are then refused")
    p.add_argument("--signing-link-id", type=int, default=0, metavar="N",
                   help="the link id of our signed frames (0..255)")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["role"]:   # the operator's role command (companion/operator_cli.py)
        from companion import operator_cli
        return operator_cli.main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)   # bad flags: argparse prints the reason and exits 2
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args, parser)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from companion import mission as mi
    from companion import zenoh_config
    from companion.core import core as cc
    from companion.core.params import ParameterError
    from companion.mavlink_link import MavlinkLink, parse_url
    from companion.rover_link import RoverLink
    from companion.runtime import Runtime, RuntimeConfig
    from companion.supervisor import Supervisor, SupervisorConfig
    from protocols.errors import LocalProtocolError
    from protocols.gate import Envelope
    from protocols.zenoh_keys import RoverTopics, operator_key, rover_keys

    try:
        url = parse_url(args.mavlink)
        m = mi.load(args.scenario)
        # the steady ticks on the compiled kernel (companion.core.fastcore; CoreParams.kernel
        # has the measurement); ``core.kernel = "numpy"`` in --params turns it back
        cp = cc.CoreParams(control_dt_s=1.0 / args.rate, kernel="numba")
        cp = mi.apply_core_overrides(cp, m.params)
        envelope = mi.envelope_overrides(Envelope(), m.params)
        if args.params:
            extra = mi.load_params_file(args.params)
            cp = mi.apply_core_overrides(cp, extra)
            envelope = mi.envelope_overrides(envelope, extra)
        topics = RoverTopics(namespace=args.namespace, cmd_vel=args.cmd_vel_topic,
                             cmd_vel_type=CMD_VEL_TYPES[args.cmd_vel_type], odom=args.odom_topic)
        keys = rover_keys(args.key_style, topics, domain_id=args.domain_id)
        zopts = zenoh_config.options_from_args(args)
        if args.zenoh:
            zopts = dataclasses.replace(zopts, connect=(*zopts.connect, args.zenoh))
        zconf = zenoh_config.build_config(zopts, [DEFAULT_ZENOH_LISTEN])
        core = cc.CompanionCore(cp)
        if core.design.fast is not None:   # load (or compile) it now, not on the first tick
            from companion.core import fastcore
            t0 = time.perf_counter()
            fastcore.compile_now()
            logging.getLogger("skyleash.companion").info(
                "event=core_kernel kernel=numba load_s=%.2f", time.perf_counter() - t0)
        signing = None
        if args.signing_key is not None:
            from companion.mavlink_signing import LinkSigning
            signing = LinkSigning.from_key_file(args.signing_key, link_id=args.signing_link_id,
                                                name=f"MAVLink {url}")
    except (ValueError, ParameterError, LocalProtocolError) as e:
        parser.exit(2, f"skyleash-companion: error: {e}\n")
    ap = args.autopilot
    sup_cfg = SupervisorConfig(takeoff_alt_m=args.takeoff, land_at_end=args.land,
                               takeoff_not_before_s=args.takeoff_not_before)
    record = open(args.record, "wb") if args.record else None
    mav = MavlinkLink(url, autopilot=ap, sysid=args.sysid, target_system=args.target_system,
                      rate_hz=args.rate, hold_mode=args.hold_mode, record=record,
                      signing=signing, quiet_unused_streams=not args.keep_unused_streams)
    log = logging.getLogger("skyleash.companion")
    try:
        try:
            mav.open()
        except OSError as e:
            print(f"skyleash-companion: cannot open MAVLink {url}: {e}", file=sys.stderr)
            return 1
        try:
            rover = RoverLink(zconf, keys, cmd_vel_type=CMD_VEL_TYPES[args.cmd_vel_type]).open()
        except Exception as e:   # zenoh raises its own ZError
            print(f"skyleash-companion: cannot open Zenoh session: {e}", file=sys.stderr)
            mav.close()
            return 1
        arbiter_link = None
        role_source: Any = mi.ScenarioRoles(m)
        runtime: list[Runtime] = []   # the arbiter reads the runtime's vehicle clock
        if args.roles == "arbiter":
            from companion.arbiter_link import ArbiterHost, ArbiterLink, ArbiterRoles

            host = ArbiterHost(m)
            try:
                assert rover.session is not None
                arbiter_link = ArbiterLink(host, keys.arbiter,
                                           operator_key=operator_key(args.namespace),
                                           ).open(rover.session)
            except Exception as e:   # zenoh raises its own ZError
                print(f"skyleash-companion: cannot declare the arbiter: {e}", file=sys.stderr)
                rover.close()
                mav.close()
                return 1

            def autopilot_clock() -> float | None:
                # the runtime's reading of it (--vehicle-clock), once the runtime exists
                att = mav.cache.attitude
                if att is None:
                    return None
                if runtime:
                    return runtime[0].vehicle_time(runtime[0].clock())
                return att.time_boot_ms / 1000.0

            role_source = ArbiterRoles(host, arbiter_link, autopilot_clock)
        sup = Supervisor(sup_cfg, now=0.0)
        rt = Runtime(mav, rover, core, m, role_source, sup,
                     RuntimeConfig(rate_hz=args.rate, lockstep=args.lockstep,
                                   lockstep_spin_s=args.lockstep_spin / 1000.0,
                                   zenoh_cpus=args.zenoh_cpus,
                                   zenoh_thread_policy=args.zenoh_thread_policy,
                                   duration_s=args.duration, takeoff_alt_m=args.takeoff,
                                   origin_enu_m=args.origin,
                                   mission_start_s=args.mission_start,
                                   vehicle_clock=args.vehicle_clock,
                                   envelope=envelope))
        runtime.append(rt)

        def on_signal(signum: int, frame: Any) -> None:
            rt.stop_requested, rt.stop_reason = True, signal.Signals(signum).name

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        log.info("event=start mavlink=%s autopilot=%s zenoh=%s keys=cmd_vel:%s,odom:%s,alive:%s "
                 "scenario=%s rate_hz=%g lockstep=%s takeoff=%s roles=%s", url, ap, args.zenoh,
                 keys.cmd_vel, keys.odom, keys.alive, m.name, args.rate, args.lockstep,
                 args.takeoff, args.roles)
        try:
            return rt.run()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            if arbiter_link is not None:
                arbiter_link.close()
            rover.close()
            mav.close()
    finally:
        if signing is not None:
            signing.close()
            log.info("event=signing %s", signing.summary())
        if record is not None:
            record.close()


if __name__ == "__main__":
    sys.exit(main())
