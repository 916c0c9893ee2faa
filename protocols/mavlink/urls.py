"""MAVLink endpoint URLs, as MAVProxy and MAVSDK spell them: ``KIND:HOST:PORT`` (``KIND://``
also accepted). Each side allows its own kinds: the companion ``udpin``/``udpout``/``tcp``, the
SITL ``udpin``/``udpout``/``tcpin``. Pure; ValueError says what is wrong."""

from __future__ import annotations

import dataclasses
from collections.abc import Collection


@dataclasses.dataclass(frozen=True)
class MavlinkUrl:
    """A parsed endpoint; an empty host in the URL means 127.0.0.1."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(url: str, kinds: Collection[str]) -> MavlinkUrl:
    """``KIND:HOST:PORT`` with KIND one of ``kinds``."""
    s = url.replace("://", ":", 1)
    parts = s.rsplit(":", 2)
    if len(parts) != 3 or parts[0] not in kinds:
        forms = ", ".join(f"{k}:HOST:PORT" for k in kinds)
        raise ValueError(f"bad MAVLink endpoint {url!r}: expected {forms}")
    kind, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"bad port in MAVLink endpoint {url!r}") from None
    if not 0 < port < 65536:
        raise ValueError(f"port out of range in MAVLink endpoint {url!r}")
    return MavlinkUrl(kind, host or "127.0.0.1", port)
