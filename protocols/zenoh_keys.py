"""Zenoh key expressions for the rover's ROS 2 topics, and the rmw_zenoh attachment.

Two conventions, picked by :class:`KeyStyle`:

``bridge`` — zenoh-bridge-ros2dds (``ros2_utils.rs::ros2_name_to_key_expr``): the key is the
    ROS name without its leading ``/``, prefixed by the bridge's ``namespace``:
    ``<namespace>/cmd_vel``, or ``cmd_vel`` with no namespace.  Type and hash are not in the
    key; the payload is the CDR sample; no attachment.

``rmw_zenoh`` — ROS 2's Zenoh middleware (ros2/rmw_zenoh ``docs/design.md``): the key is
    ``<domain id>/<fully qualified name, '/' stripped at both ends>/<DDS type name>/<RIHS01
    hash>``, e.g. ``0/rover/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45…8d2a``.
    A publisher must send a 33-byte attachment with every sample (see
    :func:`encode_rmw_attachment`); an rmw_zenoh subscriber drops samples without one.
    The ROS graph's liveliness tokens (``@ros2_lv/…``), which make a publisher show up in
    ``ros2 topic list``, are not generated here.

The liveliness key ``<namespace>/alive`` (``alive`` with no namespace) is a skyleash
convention, the same in both styles: it is not a ROS entity, so neither the bridge nor
rmw_zenoh defines or maps it.  Each vehicle declares it as a Zenoh liveliness token.

The role arbiter's key ``<namespace>/arbiter`` (``arbiter`` with no namespace) is the other
skyleash convention, also the same in both styles: the companion declares a **queryable** on
it (it hosts the :class:`protocols.arbiter.Arbiter`), and the rover's participant polls it
with ``get``, the query payload an encoded ``Request``/``Release``, each reply an encoded
``Reply`` (docs/arbiter.md, "On the wire").

The operator's key ``<namespace>/operator/role`` (``operator/role`` with no namespace) is the
arbiter's other way in, also a skyleash convention, the same in both styles: the companion
declares a second **queryable** on it, and an operator's client (``skyleash-companion role``)
sends a ``get`` whose payload is an encoded :class:`protocols.operator.OperatorRequest`
(``lead quad | lead rover | hold | clear``), answered by one ``OperatorReply``
(docs/arbiter.md, "The operator command").  It is a separate key so that an ACL can let an
operator, and not the rover, reach it.

Names given here are validated as ROS 2 names (tokens of ``[A-Za-z_][A-Za-z0-9_]*`` joined by
``/``); a bad one is our configuration error, a :class:`LocalProtocolError`.
"""

from __future__ import annotations

import enum
import re
import struct
from dataclasses import dataclass

from protocols.errors import LocalProtocolError, RemoteProtocolError
from protocols.ros2 import ODOMETRY, RANGE, TWIST, TWIST_STAMPED, type_hash_rihs01


class KeyStyle(enum.StrEnum):
    """Which Zenoh mapping of ROS 2 topics the rover speaks."""

    BRIDGE = "bridge"
    """zenoh-bridge-ros2dds: ``<namespace>/<topic>``, no attachment."""
    RMW_ZENOH = "rmw_zenoh"
    """rmw_zenoh: ``<domain>/<namespace>/<topic>/<dds type>/RIHS01_<hash>`` + attachment."""


ALIVE_CHUNK = "alive"
ARBITER_CHUNK = "arbiter"
OPERATOR_CHUNK = "operator/role"

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def ros_name(name: str, what: str = "name") -> str:
    """A ROS 2 namespace or topic name with the leading/trailing ``/`` stripped.

    ``""`` and ``"/"`` give ``""`` (the root namespace).  Raises :class:`LocalProtocolError`
    for an empty token (``a//b``) or a token that is not ``[A-Za-z_][A-Za-z0-9_]*``
    (wildcards, ``~``, substitutions, spaces, a leading digit).
    """
    stripped = name.strip("/")
    if not stripped:
        return ""
    for token in stripped.split("/"):
        if not _TOKEN.fullmatch(token):
            raise LocalProtocolError(f"{what} {name!r}: bad ROS name token {token!r}")
    return stripped


def _join(*parts: str) -> str:
    return "/".join(p for p in parts if p)


def bridge_key(namespace: str, topic: str) -> str:
    """zenoh-bridge-ros2dds key of ``topic`` under the bridge ``namespace``.

    ``bridge_key("", "/cmd_vel") == "cmd_vel"``; ``bridge_key("/botX/", "odom") ==
    "botX/odom"``.
    """
    t = ros_name(topic, "topic")
    if not t:
        raise LocalProtocolError("topic must not be empty")
    return _join(ros_name(namespace, "namespace"), t)


def dds_type_name(typename: str) -> str:
    """DDS type name of a ROS 2 message type: ``pkg/msg/Name`` → ``pkg::msg::dds_::Name_``."""
    parts = typename.split("/")
    if len(parts) != 3 or not all(_TOKEN.fullmatch(p) for p in parts):
        raise LocalProtocolError(f"typename {typename!r} is not pkg/msg/Name")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def rmw_zenoh_key(domain_id: int, namespace: str, topic: str, typename: str) -> str:
    """rmw_zenoh key of ``topic`` (in ``namespace``) carrying ``typename``.

    ``<domain_id>/<namespace>/<topic>/<pkg>::msg::dds_::<Name>_/RIHS01_<64 hex>``, with the
    hash of the Jazzy definition (:func:`protocols.ros2.type_hash_rihs01`).
    """
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or domain_id < 0:
        raise LocalProtocolError(f"domain_id must be a non-negative int, got {domain_id!r}")
    return _join(
        str(domain_id),
        bridge_key(namespace, topic),
        dds_type_name(typename),
        type_hash_rihs01(typename),
    )


def alive_key(namespace: str) -> str:
    """Liveliness token key of the vehicle in ``namespace``: ``<namespace>/alive``."""
    return _join(ros_name(namespace, "namespace"), ALIVE_CHUNK)


def arbiter_key(namespace: str) -> str:
    """The role arbiter's queryable key for the pair in ``namespace``: ``<namespace>/arbiter``."""
    return _join(ros_name(namespace, "namespace"), ARBITER_CHUNK)


def operator_key(namespace: str) -> str:
    """The operator's role-command queryable for the pair in ``namespace``:
    ``<namespace>/operator/role`` (:mod:`protocols.operator`)."""
    return _join(ros_name(namespace, "namespace"), OPERATOR_CHUNK)


@dataclass(frozen=True, kw_only=True)
class RoverTopics:
    """Where the rover's topics live, independent of the key style."""

    namespace: str = ""
    """ROS namespace of the rover's topics (for the bridge: its ``namespace`` setting)."""
    cmd_vel: str = "cmd_vel"
    """Velocity command topic (e.g. ``diff_drive_controller/cmd_vel`` on a bare Jazzy
    ros2_control rover)."""
    cmd_vel_type: str = TWIST
    """``geometry_msgs/msg/Twist`` or ``geometry_msgs/msg/TwistStamped`` (Jazzy
    diff_drive_controller wants the stamped one)."""
    odom: str = "odom"
    """``nav_msgs/msg/Odometry`` topic."""
    obstacle_range: str = "obstacle_range"
    """``sensor_msgs/msg/Range`` topic of the rover's obstacle sensor."""

    def __post_init__(self) -> None:
        if self.cmd_vel_type not in (TWIST, TWIST_STAMPED):
            raise LocalProtocolError(
                f"cmd_vel_type must be Twist or TwistStamped, got {self.cmd_vel_type!r}"
            )
        for name in ("namespace", "cmd_vel", "odom", "obstacle_range"):
            object.__setattr__(self, name, ros_name(getattr(self, name), name))
        for name in ("cmd_vel", "odom", "obstacle_range"):
            if not getattr(self, name):
                raise LocalProtocolError(f"topic {name} must not be empty")


@dataclass(frozen=True, kw_only=True)
class RoverKeys:
    """The Zenoh keys of one rover in one style; build with :func:`rover_keys`."""

    style: KeyStyle
    cmd_vel: str
    odom: str
    obstacle_range: str
    alive: str
    arbiter: str
    """The role arbiter's queryable (:func:`arbiter_key`; not a ROS entity)."""

    @property
    def needs_attachment(self) -> bool:
        """Whether every put must carry the rmw_zenoh attachment."""
        return self.style is KeyStyle.RMW_ZENOH


def rover_keys(
    style: KeyStyle | str, topics: RoverTopics | None = None, *, domain_id: int = 0
) -> RoverKeys:
    """Keys for ``topics`` in ``style`` (``domain_id`` is used by rmw_zenoh only).

    With the defaults: bridge → ``cmd_vel``, ``odom``, ``obstacle_range``, ``alive``,
    ``arbiter``;
    rmw_zenoh → ``0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45…``, and so on.
    """
    try:
        style = KeyStyle(style)
    except ValueError as exc:
        raise LocalProtocolError(f"unknown key style {style!r}") from exc
    t = topics if topics is not None else RoverTopics()
    if style is KeyStyle.BRIDGE:
        return RoverKeys(
            style=style,
            cmd_vel=bridge_key(t.namespace, t.cmd_vel),
            odom=bridge_key(t.namespace, t.odom),
            obstacle_range=bridge_key(t.namespace, t.obstacle_range),
            alive=alive_key(t.namespace),
            arbiter=arbiter_key(t.namespace),
        )
    return RoverKeys(
        style=style,
        cmd_vel=rmw_zenoh_key(domain_id, t.namespace, t.cmd_vel, t.cmd_vel_type),
        odom=rmw_zenoh_key(domain_id, t.namespace, t.odom, ODOMETRY),
        obstacle_range=rmw_zenoh_key(domain_id, t.namespace, t.obstacle_range, RANGE),
        alive=alive_key(t.namespace),
        arbiter=arbiter_key(t.namespace),
    )


# --- rmw_zenoh attachment --------------------------------------------------------------------

RMW_GID_LEN = 16
RMW_ATTACHMENT_LEN = 8 + 8 + 1 + RMW_GID_LEN
REASON_ATTACHMENT = "bad rmw_zenoh attachment"

_ATTACHMENT_HEAD = struct.Struct("<qqB")
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


@dataclass(frozen=True, kw_only=True)
class RmwAttachment:
    """What rmw_zenoh attaches to every sample (``attachment_helpers.cpp``).

    On the wire (zenoh-ext serialization of ``(int64, int64, uint8[16])``): int64 LE
    ``sequence_number``, int64 LE ``source_timestamp_ns``, one length byte (16), the GID.
    """

    sequence_number: int
    """Per-publisher counter, incremented for every sample."""
    source_timestamp_ns: int
    """Publication time in ns since the UNIX epoch (the publisher's clock)."""
    gid: bytes
    """16-byte publisher GID."""


def encode_rmw_attachment(att: RmwAttachment) -> bytes:
    """The 33-byte rmw_zenoh attachment.  Raises :class:`LocalProtocolError` if a field does
    not fit (int64 range, GID of 16 bytes)."""
    for name in ("sequence_number", "source_timestamp_ns"):
        v = getattr(att, name)
        if isinstance(v, bool) or not isinstance(v, int) or not _INT64_MIN <= v <= _INT64_MAX:
            raise LocalProtocolError(f"{name} must be an int64, got {v!r}")
    gid = bytes(att.gid)
    if len(gid) != RMW_GID_LEN:
        raise LocalProtocolError(f"gid must be {RMW_GID_LEN} bytes, got {len(gid)}")
    return _ATTACHMENT_HEAD.pack(att.sequence_number, att.source_timestamp_ns, RMW_GID_LEN) + gid


def decode_rmw_attachment(
    data: bytes | bytearray | memoryview | None, key: str = ""
) -> RmwAttachment:
    """Parse an rmw_zenoh attachment; ``None`` (a sample without one) is rejected too.

    Raises :class:`RemoteProtocolError` (with ``key``) unless ``data`` is exactly 33 bytes
    whose length byte is 16.
    """
    if data is None:
        raise RemoteProtocolError(f"{REASON_ATTACHMENT}: missing", key=key)
    raw = bytes(data)
    if len(raw) != RMW_ATTACHMENT_LEN:
        raise RemoteProtocolError(
            f"{REASON_ATTACHMENT}: {len(raw)} B, want {RMW_ATTACHMENT_LEN} B", key=key
        )
    seq, stamp_ns, gid_len = _ATTACHMENT_HEAD.unpack_from(raw)
    if gid_len != RMW_GID_LEN:
        raise RemoteProtocolError(
            f"{REASON_ATTACHMENT}: GID length byte {gid_len}, want {RMW_GID_LEN}", key=key
        )
    return RmwAttachment(
        sequence_number=seq, source_timestamp_ns=stamp_ns, gid=raw[_ATTACHMENT_HEAD.size :]
    )
