"""One way to build a Zenoh session configuration from command-line flags.

Shared by every skyleash process that opens a Zenoh session (the SITL rover node now, the
companion later), so that the flags, defaults and safety overrides cannot drift apart.

Zenoh 1.x's built-in defaults are unsafe for us (``../shared/reference/tether-ros-zenoh.md``
§4, ``reliability.md`` §5): a peer listens on ``tcp/[::]:0`` (every interface), multicast
scouting is on, and the link lease is 10 s, so a silent peer is noticed only after ~10 s.
Without a configuration file we therefore set, explicitly:

- ``mode`` = ``peer`` (an embedded peer: no router needed on one machine);
- ``listen/endpoints`` = the caller's loopback default (peer and router modes only; a client
  never listens);
- ``scouting/multicast/enabled`` = false;
- ``transport/link/tx/lease`` = 800 ms (keep-alive every lease/4 = 200 ms), so a frozen or
  unplugged peer is dropped, and its liveliness tokens deleted, in about one second;
- ``transport/unicast/lowlatency`` and ``transport/unicast/qos/enabled`` as
  :data:`DEFAULT_LOW_LATENCY` says (off: Zenoh's own; ``--zenoh-low-latency on|off``).

With ``--zenoh-config FILE.json5`` the file is the base and *none* of those defaults is
applied: a deployment file says what it means (for example a TLS router address and an ACL).
Flags given explicitly (``--zenoh-mode``, ``--zenoh-listen``, ``--zenoh-connect``,
``--zenoh-lease-ms``, ``--zenoh-multicast-scouting``) override the file in both cases, as in
zenoh-python's ``examples/common/common.py``.

:func:`config_entries` is pure (flags → ``(key, JSON5 value)`` pairs) and is what the tests
check; :func:`build_config` turns them into a :class:`zenoh.Config` without opening anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

MODES = ("peer", "client", "router")
DEFAULT_LEASE_MS = 800
"""Link lease [ms]: a silent peer is declared gone after about this long. 800 so that a frozen
peer is noticed within the 1.1 s the reliability goal asks, with room for a loaded machine:
with 1000 it took 943–1005 ms, once 1 199 ms under load; with 800, 700–761 ms
(docs/reliability.md §4; ../shared/reference/reliability.md §5.5: 992 ms with 1000, 9 991 ms
with Zenoh's default 10 000). The keep-alives (lease/4 = 200 ms) come from Zenoh's own threads,
so a busy Python process does not starve them."""


DEFAULT_LOW_LATENCY = False
"""Zenoh's LowLatency unicast transport without a configuration file: off, as Zenoh ships it;
``skyleash-sitl run`` turns it on for its two processes (``--zenoh-low-latency on``).

With it a put is written to the link's socket in the caller's thread instead of being queued
for Zenoh's TX thread and batched. The cost of that hand-over (waking the TX thread: an eventfd
write, ~25 of the ~40 py-spy samples of a put in the SITL loop) goes, and delivery is sooner
(ping-pong of a 700-byte sample between two processes: 223-259 µs against 256-328 µs round
trip). The main loop over sockets ran faster in 7 of 8 interleaved pairs (paired ratio median
1.044); with the two processes pinned to their CPUs (``sitl.run.PIN_CPUS``), turning it off
made the loop slower in 8 of 8 pairs (paired ratio median 0.901).

Why not on by default: a peer left as Zenoh ships it, on a session with a LowLatency peer,
lost the rover's odometry partway through a run once the machine was loaded
(tests/test_arbiter_link_e2e.py's plain-Zenoh tap beside a busy loop: 6 failures in 6; 4
passes in 4 with it off, and with the code before it). So it is for links whose both ends are
ours. It also gives up (zenoh's DEFAULT_CONFIG.json5) priorities -- Zenoh requires QoS off
with it -- and fragmentation, so a message must fit one batch (64 KiB; skyleash's are under
1 KiB)."""


class ZenohConfigError(ValueError):
    """Flags or a configuration file that cannot make a session (our configuration's fault)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ZenohOptions:
    """What the ``--zenoh-*`` flags say; ``None`` means "not given"."""

    mode: str | None = None
    """``peer``, ``client`` or ``router``; without a file, ``None`` means ``peer``."""
    listen: tuple[str, ...] | None = None
    """Endpoints to listen on (``tcp/127.0.0.1:7448``); ``None`` = the caller's default."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (a router, or another peer)."""
    config_file: str | None = None
    """A Zenoh JSON5 configuration file used as the base."""
    lease_ms: int | None = None
    """``transport/link/tx/lease`` [ms]; ``None`` = :data:`DEFAULT_LEASE_MS` without a file,
    the file's value with one."""
    multicast_scouting: bool | None = None
    """``scouting/multicast/enabled``; ``None`` = off without a file, the file's with one."""
    low_latency: bool | None = None
    """``transport/unicast/lowlatency`` (and ``qos/enabled`` its opposite, as Zenoh requires);
    ``None`` = :data:`DEFAULT_LOW_LATENCY` without a file, the file's with one."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ZenohConfigError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        if self.lease_ms is not None and not (
            isinstance(self.lease_ms, int) and self.lease_ms > 0
        ):
            raise ZenohConfigError(f"lease_ms must be a positive int, got {self.lease_ms!r}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if value is None:
                continue
            value = tuple(value)
            object.__setattr__(self, name, value)
            for ep in value:
                if not isinstance(ep, str) or "/" not in ep:
                    raise ZenohConfigError(
                        f"zenoh {name} endpoint must look like tcp/HOST:PORT, got {ep!r}")


def config_entries(opts: ZenohOptions, default_listen: Sequence[str]) -> list[tuple[str, str]]:
    """The ``(config path, JSON5 value)`` pairs to insert over the base configuration.

    Pure.  ``default_listen`` is used in peer/router mode when no file and no ``--zenoh-listen``
    is given.  Raises :class:`ZenohConfigError` for a client with nothing to connect to (and
    no file that could name one) or a client asked to listen.
    """
    has_file = opts.config_file is not None
    out: list[tuple[str, str]] = []
    mode = opts.mode if opts.mode is not None else (None if has_file else "peer")
    if mode is not None:
        out.append(("mode", json.dumps(mode)))
    if mode == "client":
        if opts.listen:
            raise ZenohConfigError("a zenoh client does not listen; drop --zenoh-listen or "
                                   "use --zenoh-mode peer")
        if not opts.connect and not has_file:
            raise ZenohConfigError("--zenoh-mode client needs --zenoh-connect ENDPOINT (the "
                                   "router), since multicast scouting is off")
    elif opts.listen is not None:
        out.append(("listen/endpoints", json.dumps(list(opts.listen))))
    elif not has_file:
        out.append(("listen/endpoints", json.dumps(list(default_listen))))
    if opts.connect:
        out.append(("connect/endpoints", json.dumps(list(opts.connect))))
    if opts.multicast_scouting is not None:
        out.append(("scouting/multicast/enabled", json.dumps(opts.multicast_scouting)))
    elif not has_file:
        out.append(("scouting/multicast/enabled", "false"))
    if opts.lease_ms is not None:
        out.append(("transport/link/tx/lease", str(opts.lease_ms)))
    elif not has_file:
        out.append(("transport/link/tx/lease", str(DEFAULT_LEASE_MS)))
    low = opts.low_latency if opts.low_latency is not None else (
        None if has_file else DEFAULT_LOW_LATENCY)
    if low is not None:
        out.append(("transport/unicast/lowlatency", json.dumps(low)))
        out.append(("transport/unicast/qos/enabled", json.dumps(not low)))
    return out


def build_config(opts: ZenohOptions, default_listen: Sequence[str]) -> zenoh.Config:
    """A :class:`zenoh.Config` from the options (module docstring); opens nothing.

    Raises :class:`ZenohConfigError` for bad options or an unreadable/invalid file.
    """
    entries = config_entries(opts, default_listen)
    if opts.config_file is not None:
        path = Path(opts.config_file)
        if not path.is_file():
            raise ZenohConfigError(f"zenoh config file {path} does not exist")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises its own ZError for parse errors
            raise ZenohConfigError(f"zenoh config file {path}: {e}") from e
    else:
        cfg = zenoh.Config()
    for key, value in entries:
        try:
            cfg.insert_json5(key, value)
        except Exception as e:
            raise ZenohConfigError(f"zenoh config {key}={value}: {e}") from e
    return cfg


# --- command-line flags ----------------------------------------------------------------------


def add_zenoh_arguments(parser: Any, *, default_listen: str, thread_cpus: bool = False) -> None:
    """Register the ``--zenoh-*`` flags on an argparse parser (or argument group).

    ``default_listen`` is shown in the help; it applies when neither ``--zenoh-listen`` nor
    ``--zenoh-config`` is given (peer and router modes). ``thread_cpus``: also
    ``--zenoh-cpus`` and ``--zenoh-thread-policy``, for a process whose loop applies them (the
    companion's, ``serve``'s).
    """
    parser.add_argument("--zenoh-mode", choices=MODES, default=None,
                        help="Zenoh session mode; None: peer, or the config file's")
    parser.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", default=None,
                        help=f"endpoint to listen on, repeatable; None: {default_listen}, "
                        "or the config file's")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", default=None,
                        help="endpoint to connect to (router or peer), repeatable")
    parser.add_argument("--zenoh-config", metavar="FILE.json5", default=None,
                        help="Zenoh configuration file used as the base (then no skyleash "
                        "defaults are applied; the other --zenoh-* flags still override it)")
    parser.add_argument("--zenoh-lease-ms", type=int, default=None, metavar="MS",
                        help=f"link lease: a silent peer is dropped after about this long; "
                        f"None: {DEFAULT_LEASE_MS}, or the config file's")
    parser.add_argument("--zenoh-multicast-scouting", action="store_true", default=None,
                        help="enable UDP multicast scouting; None: off, or the config file's")
    parser.add_argument("--zenoh-low-latency", choices=("on", "off"), default=None,
                        help="Zenoh's LowLatency unicast transport (QoS off); it applies on a "
                        "link whose other end asks for it too; None: "
                        f"{'on' if DEFAULT_LOW_LATENCY else 'off'}, or the config file's")
    if not thread_cpus:
        return
    parser.add_argument("--zenoh-cpus", type=_cpus_arg, default=None, metavar="CPU[,CPU...]",
                        help="run the process's Zenoh threads (all but the main thread) on "
                        "these CPUs, from the loop's start "
                        "(companion.lockstep.pin_other_threads); None: where they started")
    from companion.lockstep import THREAD_POLICIES
    parser.add_argument("--zenoh-thread-policy", choices=THREAD_POLICIES, default=None,
                        help="Linux scheduling policy of those threads from the loop's start "
                        "(batch: their wake-ups do not preempt the main thread; idle: they run "
                        "only when nothing else wants the CPU); None: as they started")


def _cpus_arg(text: str) -> frozenset[int]:
    from companion.lockstep import parse_cpus
    try:
        return parse_cpus(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def options_from_args(args: Any) -> ZenohOptions:
    """The :class:`ZenohOptions` of parsed ``--zenoh-*`` flags."""
    return ZenohOptions(
        mode=args.zenoh_mode,
        listen=tuple(args.zenoh_listen) if args.zenoh_listen else None,
        connect=tuple(args.zenoh_connect or ()),
        config_file=args.zenoh_config,
        lease_ms=args.zenoh_lease_ms,
        multicast_scouting=args.zenoh_multicast_scouting,
        low_latency=None if args.zenoh_low_latency is None else args.zenoh_low_latency == "on",
    )


__all__ = ["DEFAULT_LEASE_MS", "DEFAULT_LOW_LATENCY", "MODES", "ZenohConfigError", "ZenohOptions",
           "add_zenoh_arguments", "build_config", "config_entries", "options_from_args"]
