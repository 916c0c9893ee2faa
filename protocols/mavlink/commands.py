"""MAVLink command sender: COMMAND_LONG out, COMMAND_ACK matched, timeouts and retries (sans-I/O).

The command protocol (mavlink-devguide ``services/command.md``; reference mavlink-facts §1.2,
§4.4): the sender resends a COMMAND_LONG it has no ACK for, with ``confirmation`` incremented on
each resend (MAVSDK does not increment it; the spec says to); an ACK matches by ``command`` id
(and, in MAVLink 2, by ``target_system``/``target_component`` naming us, when those extension
fields are set); ``IN_PROGRESS`` (5) means "still working", so the sender waits longer and does
not resend; any other result is final. ``ACCEPTED`` means "valid and will be attempted", not
"done" (a mode change is confirmed by the next HEARTBEAT, which is the caller's business).

Because an ACK names only the command id, two outstanding commands with the same id cannot be
told apart: a second :meth:`CommandSender.submit` of an id already in flight waits in a FIFO
behind the first. Different ids run concurrently.

Defaults are MAVSDK's (0.5 s per attempt, 4 attempts in total). Time is an argument
everywhere; nothing here reads a clock or touches a socket (STYLE rule 1): call
:meth:`~CommandSender.messages_to_send` / :meth:`~CommandSender.handle_deadline` at or after
:meth:`~CommandSender.deadline`, feed every received message to :meth:`~CommandSender.receive`,
and take results from :meth:`~CommandSender.next_outcome`.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav

from protocols.errors import LocalProtocolError


class CommandResult(enum.Enum):
    """Final outcome of one command."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    CANCELLED = 6
    TIMEOUT = -1
    """No ACK after every attempt (or IN_PROGRESS that never finished)."""
    UNKNOWN = -2
    """An ACK with a result code this module does not know."""

    @property
    def ok(self) -> bool:
        return self is CommandResult.ACCEPTED


MAV_RESULT_IN_PROGRESS = 5
_FINAL = {r.value: r for r in CommandResult if r.value >= 0}


@dataclass(frozen=True)
class CommandTiming:
    """Timeouts and retries of the sender."""

    timeout_s: float = 0.5
    """Wait for an ACK before resending [s] (MAVSDK: 0.5 s)."""
    attempts: int = 4
    """Sends in total, first one included (MAVSDK: 1 + 3 retries)."""
    in_progress_timeout_s: float = 3.0
    """After an IN_PROGRESS ACK, wait this long for the final one [s] (no resend meanwhile)."""

    def __post_init__(self) -> None:
        for name in ("timeout_s", "in_progress_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise LocalProtocolError(f"CommandTiming.{name} must be finite and > 0, got {v}")
        if self.attempts < 1:
            raise LocalProtocolError("CommandTiming.attempts must be >= 1")


@dataclass(frozen=True)
class CommandOutcome:
    """What became of a submitted command."""

    handle: int
    command: int
    result: CommandResult
    attempts: int
    """How many times it was sent."""
    submitted_s: float
    finished_s: float
    mav_result: int | None = None
    """The raw ACK result (None on timeout)."""
    result_param2: int = 0
    """ACK ``result_param2`` (ArduPilot puts a reason code there), 0 if absent."""


@dataclass
class _Pending:
    handle: int
    command: int
    params: tuple[float, float, float, float, float, float, float]
    submitted_s: float
    sent: int = 0
    deadline_s: float = -math.inf
    """When to (re)send or give up; -inf: not sent yet."""
    in_progress: bool = False


@dataclass
class CommandStats:
    submitted: int = 0
    sent: int = 0
    retries: int = 0
    timeouts: int = 0
    unmatched_acks: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)


class CommandSender:
    """Sends COMMAND_LONGs to one target and matches their COMMAND_ACKs (module docstring)."""

    def __init__(self, *, own_system: int, own_component: int, target_system: int = 1,
                 target_component: int = 1, timing: CommandTiming | None = None) -> None:
        for name, v in (("own_system", own_system), ("own_component", own_component),
                        ("target_system", target_system),
                        ("target_component", target_component)):
            if not 0 <= v <= 255:
                raise LocalProtocolError(f"{name} must be 0..255, got {v}")
        self.own_system, self.own_component = own_system, own_component
        self.target_system, self.target_component = target_system, target_component
        self.timing = timing or CommandTiming()
        self._queues: dict[int, deque[_Pending]] = {}
        self._outcomes: deque[CommandOutcome] = deque()
        self._next_handle = 1
        self.stats = CommandStats()

    # -- input ---------------------------------------------------------------------------

    def submit(self, command: int, params: Sequence[float], now: float) -> int:
        """Queue ``command`` with up to 7 params (missing ones 0.0); returns its handle.

        Sent by the next :meth:`messages_to_send` (at once if no command of the same id is
        in flight). NaN params are allowed (PX4's "unset").
        """
        if not 0 <= command <= 0xFFFF:
            raise LocalProtocolError(f"command id must be uint16, got {command}")
        if len(params) > 7:
            raise LocalProtocolError(f"a COMMAND_LONG has 7 params, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        h = self._next_handle
        self._next_handle += 1
        self._queues.setdefault(command, deque()).append(
            _Pending(h, command, (p[0], p[1], p[2], p[3], p[4], p[5], p[6]), now))
        self.stats.submitted += 1
        return h

    def pending(self, command: int | None = None) -> int:
        """Commands not finished yet (of one id, or all)."""
        if command is not None:
            return len(self._queues.get(command, ()))
        return sum(len(q) for q in self._queues.values())

    def receive(self, msg: Any, now: float) -> bool:
        """Offer any received message; returns True if it was an ACK of ours."""
        if msg.get_type() != "COMMAND_ACK":
            return False
        # MAVLink 2 extension fields: 0 when the autopilot left them out
        ts = int(getattr(msg, "target_system", 0) or 0)
        tc = int(getattr(msg, "target_component", 0) or 0)
        if (ts and ts != self.own_system) or (tc and tc != self.own_component):
            return False
        q = self._queues.get(int(msg.command))
        if not q or q[0].sent == 0:
            self.stats.unmatched_acks += 1
            return False
        head = q[0]
        result = int(msg.result)
        if result == MAV_RESULT_IN_PROGRESS:
            head.in_progress = True
            head.deadline_s = now + self.timing.in_progress_timeout_s
            return True
        self._finish(q, _FINAL.get(result, CommandResult.UNKNOWN), now, result,
                     int(getattr(msg, "result_param2", 0) or 0))
        return True

    # -- output --------------------------------------------------------------------------

    def deadline(self) -> float | None:
        """The earliest time something is due (a first send is due at once: -inf)."""
        due = [q[0].deadline_s for q in self._queues.values() if q]
        return min(due) if due else None

    def handle_deadline(self, now: float) -> None:
        """Give up on commands whose last attempt has timed out (sends happen in
        :meth:`messages_to_send`, which calls this first)."""
        for q in list(self._queues.values()):
            while q and q[0].sent > 0 and now >= q[0].deadline_s and (
                    q[0].in_progress or q[0].sent >= self.timing.attempts):
                self.stats.timeouts += 1
                self._finish(q, CommandResult.TIMEOUT, now, None, 0)

    def messages_to_send(self, now: float) -> list[Any]:
        """COMMAND_LONG messages due at ``now`` (first sends and retries)."""
        self.handle_deadline(now)
        out: list[Any] = []
        for q in self._queues.values():
            if not q:
                continue
            head = q[0]
            if now < head.deadline_s:
                continue
            if head.sent:
                self.stats.retries += 1
            out.append(mav.MAVLink_command_long_message(
                self.target_system, self.target_component, head.command,
                min(head.sent, 255), *head.params))
            head.sent += 1
            head.deadline_s = now + self.timing.timeout_s
            self.stats.sent += 1
        return out

    def next_outcome(self) -> CommandOutcome | None:
        """The oldest finished command not yet taken, or None."""
        return self._outcomes.popleft() if self._outcomes else None

    # -- internals -----------------------------------------------------------------------

    def _finish(self, q: deque[_Pending], result: CommandResult, now: float,
                mav_result: int | None, param2: int) -> None:
        head = q.popleft()
        self._outcomes.append(CommandOutcome(head.handle, head.command, result, head.sent,
                                             head.submitted_s, now, mav_result, param2))
        self.stats.outcomes[result.name] = self.stats.outcomes.get(result.name, 0) + 1
        if q:
            q[0].deadline_s = -math.inf   # the next one of this id goes out now


__all__ = ["MAV_RESULT_IN_PROGRESS", "CommandOutcome", "CommandResult", "CommandSender",
           "CommandStats", "CommandTiming"]
