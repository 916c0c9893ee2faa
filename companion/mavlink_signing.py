"""MAVLink 2 signing for the link adapters: the key file, the persisted timestamps, the clock.

The pure rules are :mod:`protocols.mavlink.signing`; this module is the I/O around them, used
by the companion (``skyleash-companion --signing-key FILE``) and the SITL
(``skyleash-sitl serve --signing-key FILE``):

- **Key file**: exactly 32 raw bytes, or 64 hexadecimal characters (optionally followed by a
  newline; ``openssl rand -hex 32 > key``). Refused, with a :class:`SigningSetupError` saying
  why, when it is missing, not a regular file, the wrong size, or readable/writable by group
  or others (as ssh refuses a private key; ``chmod 600 FILE``). The key is never logged: only
  the file's path is.
- **Timestamp file** ``FILE.timestamp`` beside the key: JSON ``{"timestamp": N, "streams":
  [[sysid, compid, link_id, N], ...]}``. Written atomically (temporary file + rename) every
  ``save_period_s`` (10 s; the spec asks for at least once a minute) and at :meth:`close`.
  The periodic save records our timestamp plus a reserve of two save periods, so that after
  a crash (no final save) we still start above every timestamp we could have sent; the save
  never lowers what the file holds (two processes sharing a key file cannot wind it back).
  On start the local timestamp is max(persisted, now since 2015-01-01 in 10 µs units); the
  stream table is restored too, so a replay of a frame accepted before the restart is still
  a replay. One key file per process is the intended use (a vehicle and its companion are
  different machines); an unreadable or corrupt timestamp file is reported and replaced
  (the clock rule still holds).
- **Refusals** are counted per verdict and logged at most once per second per kind, with
  the message type and the source.
"""

from __future__ import annotations

import json
import logging
import os
import stat
import time
from collections.abc import Callable
from pathlib import Path

from protocols.errors import ProtocolError
from protocols.mavlink import signing as sg
from protocols.mavlink.codec import Frame

log = logging.getLogger("skyleash.signing")

SAVE_PERIOD_S = 10.0
LOG_PERIOD_S = 1.0


class SigningSetupError(ValueError):
    """The key or its timestamp file cannot be used (the message says why)."""


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path`` (module docstring for the accepted formats and checks)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise SigningSetupError(f"signing key file {p} does not exist") from None
    except OSError as e:
        raise SigningSetupError(f"signing key file {p}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningSetupError(f"signing key file {p} is not a regular file")
    if os.name == "posix" and st.st_mode & 0o077:
        raise SigningSetupError(
            f"signing key file {p} is accessible by group or others (mode "
            f"{stat.S_IMODE(st.st_mode):04o}); run: chmod 600 {p}")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SigningSetupError(f"signing key file {p}: {e.strerror}") from None
    if len(data) == sg.KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * sg.KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
        raise SigningSetupError(f"signing key file {p}: 64 characters but not hexadecimal")
    raise SigningSetupError(
        f"signing key file {p} has {len(data)} bytes; expected {sg.KEY_LEN} raw bytes or "
        f"{2 * sg.KEY_LEN} hex characters")


def timestamp_path(key_path: str | os.PathLike[str]) -> Path:
    return Path(f"{os.fspath(key_path)}.timestamp")


class TimestampStore:
    """The ``FILE.timestamp`` state file (module docstring)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def load(self) -> tuple[int, dict[sg.StreamKey, int]]:
        """(timestamp, streams); (0, {}) when the file does not exist or is unusable (then
        logged)."""
        try:
            doc = json.loads(self.path.read_text(encoding="utf-8"))
            ts = int(doc["timestamp"])
            streams = {(int(a), int(b), int(c)): int(t) for a, b, c, t in doc.get("streams", [])}
            if ts < 0 or any(t < 0 for t in streams.values()):
                raise ValueError("negative timestamp")
            return ts, streams
        except FileNotFoundError:
            return 0, {}
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("signing timestamp file %s unusable (%s); starting from the clock",
                        self.path, e)
            return 0, {}

    def save(self, timestamp: int, streams: dict[sg.StreamKey, int]) -> None:
        """Write max(file, given) per value, atomically. OSError propagates."""
        old_ts, old_streams = self.load() if self.path.exists() else (0, {})
        merged = dict(old_streams)
        for k, t in streams.items():
            merged[k] = max(t, merged.get(k, 0))
        doc = {"timestamp": max(old_ts, timestamp),
               "streams": [[*k, t] for k, t in sorted(merged.items())]}
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)


class LinkSigning:
    """What a link adapter calls: :meth:`sign` on every outgoing frame, :meth:`accept` on
    every decoded incoming frame, :meth:`close` at exit."""

    def __init__(self, params: sg.SigningParams, store: TimestampStore | None = None, *,
                 clock: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic,
                 save_period_s: float = SAVE_PERIOD_S, name: str = "MAVLink") -> None:
        self.store = store
        self.clock, self.monotonic = clock, monotonic
        self.save_period_s = save_period_s
        self.name = name
        ts, streams = store.load() if store is not None else (0, {})
        self.state = sg.restore(params, ts, self._now_ts(), streams.items())
        self._next_save = monotonic() + save_period_s
        self._last_log: dict[sg.Verdict, float] = {}
        self._unlogged: dict[sg.Verdict, int] = {}
        self.save_errors = 0

    @classmethod
    def from_key_file(cls, path: str | os.PathLike[str], *, link_id: int = 0,
                      name: str = "MAVLink") -> LinkSigning:
        """Load and check the key, restore the timestamps; :class:`SigningSetupError`."""
        try:
            params = sg.SigningParams(load_key(path), link_id=link_id)
        except ProtocolError as e:   # link_id out of range
            raise SigningSetupError(str(e)) from None
        self = cls(params, TimestampStore(timestamp_path(path)), name=name)
        log.info("%s: MAVLink 2 signing on (key file %s, link_id %d, unsigned allowed: %s); "
                 "timestamps in %s", name, os.fspath(path), link_id,
                 sorted(params.allow_unsigned), timestamp_path(path))
        return self

    def _now_ts(self) -> int:
        return sg.timestamp_from_unix(self.clock())

    def sign(self, raw: bytes) -> bytes:
        out = self.state.sign(raw, self._now_ts())
        if self.store is not None and self.monotonic() >= self._next_save:
            reserve = int(2 * self.save_period_s * sg.UNITS_PER_S)
            self._save(self.state.timestamp + reserve)
        return out

    def accept(self, fr: Frame) -> bool:
        """True if ``fr`` may be acted on; a refusal is counted and logged (rate-limited)."""
        v = self.state.check(fr, self._now_ts())
        if v.ok:
            return True
        now = self.monotonic()
        if now - self._last_log.get(v, -1e18) >= LOG_PERIOD_S:
            extra = self._unlogged.pop(v, 0)
            self._last_log[v] = now
            log.warning("%s: signing refused %s %s from %d/%d%s (%d refused so far)",
                        self.name, v.value, fr.msg.get_type(), fr.header.sysid,
                        fr.header.compid, f" (+{extra} more since the last report)" if extra
                        else "", self.state.stats[v])
        else:
            self._unlogged[v] = self._unlogged.get(v, 0) + 1
        return False

    def _save(self, timestamp: int) -> None:
        self._next_save = self.monotonic() + self.save_period_s
        assert self.store is not None
        try:
            self.store.save(timestamp, self.state.streams)
        except OSError as e:
            self.save_errors += 1
            log.error("%s: cannot write signing timestamps to %s: %s", self.name,
                      self.store.path, e)

    def close(self) -> None:
        """Persist the timestamps (exact: nothing more will be sent)."""
        if self.store is not None:
            self._save(self.state.timestamp)

    def summary(self) -> str:
        return self.state.summary()


__all__ = ["LinkSigning", "SigningSetupError", "TimestampStore", "load_key", "timestamp_path"]
