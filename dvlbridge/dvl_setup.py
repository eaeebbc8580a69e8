"""Configuring a TRDI DVL over its command interface (sans-IO: bytes in, bytes out, no clock).

:class:`DvlSetup` is given the command list, the vehicle clock's UTC time and
the monotonic time ``now`` at which it starts; the caller then sends what
:meth:`DvlSetup.outgoing` returns, feeds every byte the DVL sends to
:meth:`DvlSetup.receive` and calls :meth:`DvlSetup.poll` now and then for the
timeouts. Each command gives one :class:`CommandResult`:

* the soft break ``===`` (preceded by a hard break where the port can send
  one, see :attr:`Send.hard_break`) is answered when the ``>`` prompt ends
  what the DVL said and it has been quiet for :data:`BREAK_SETTLE_S` (a hard
  and a soft break each wake it with a banner, and ensembles may still be in
  flight);
* an ordinary command when the prompt arrives, failed when an ``ERR`` line does;
* the start command ``CS`` (the DVL answers with its echo and starts pinging,
  no prompt) when its echo or the first PD0 ensemble arrives;
* any of them failed when nothing decisive came within ``timeout_s``.

On the first failure the remaining commands are skipped, except a final
start command, which is still sent so that a DVL left in command mode pings
again: the bridge then runs on whatever the DVL sends.

``{clock}`` in a command is replaced, when it is sent, by the vehicle clock
in TRDI's ``TS`` form ``yy/mm/dd,hh:mm:ss`` (UTC).
"""

from __future__ import annotations

import enum
import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

from dvlbridge.pd0 import SYNC

SOFT_BREAK = "==="
START_COMMAND = "CS"
CLOCK_FIELD = "{clock}"
#: The default set: wake the DVL, beam coordinates (no tilts, no 3-beam solutions,
#: no bin mapping), one bottom-track ping per ensemble, one ensemble a second with no
#: wait between pings, the real-time clock from the vehicle's, then start pinging.
DEFAULT_COMMANDS: tuple[str, ...] = (
    SOFT_BREAK,
    "EX00000",
    "BP001",
    "TE00:00:01.00",
    "TP00:00.00",
    f"TS{CLOCK_FIELD}",
    START_COMMAND,
)
DEFAULT_TIMEOUT_S = 3.0
#: Quiet time after the break's prompt before the first command is sent.
BREAK_SETTLE_S = 0.3
#: What ends a command line.
LINE_END = b"\r"
#: Response text kept per result.
MAX_RESPONSE_CHARS = 200

#: The prompt ends what the DVL says (a ``>`` inside binary data still in flight does not).
_PROMPT = re.compile(rb"(?:^|[\r\n])>[ \t\r\n]*\Z")
_ERR = re.compile(rb"(?:^|[\r\n])[ \t]*(ERR[^\r\n]*)[\r\n]")


class Outcome(enum.Enum):
    OK = "ok"
    ERROR = "error"  # the DVL answered with an ERR line
    TIMEOUT = "timeout"  # no prompt, echo or ERR line in time


@dataclass(frozen=True)
class CommandResult:
    command: str  # as sent ({clock} filled in)
    outcome: Outcome
    response: str  # what the DVL answered (printable ASCII, shortened)
    elapsed_s: float

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.OK


@dataclass(frozen=True)
class Send:
    """Bytes for the DVL; with ``hard_break``, send a line break first where the port can."""

    data: bytes
    hard_break: bool = False


def trdi_clock(t: datetime) -> str:
    """A time as TRDI's ``TS`` argument: ``yy/mm/dd,hh:mm:ss``."""
    return t.strftime("%y/%m/%d,%H:%M:%S")


def check_commands(commands: Sequence[str]) -> str | None:
    """Why a command list cannot be sent, or None."""
    if not commands:
        return "must name at least one command"
    for command in commands:
        if not command or not command.isascii() or not command.isprintable():
            return f"command {command!r} must be non-empty printable ASCII"
    return None


def _printable(data: bytes) -> str:
    text = data.decode("ascii", errors="replace")
    kept = "".join(c if c.isprintable() else " " for c in text)
    return " ".join(kept.split())[:MAX_RESPONSE_CHARS]


class DvlSetup:
    """One configuration run: the commands, one at a time, each acknowledged or failed."""

    def __init__(
        self,
        commands: Sequence[str],
        vehicle_time: datetime,
        now: float,
        timeout_s: float = DEFAULT_TIMEOUT_S,
    ) -> None:
        problem = check_commands(commands)
        if problem:
            raise ValueError(problem)
        self.timeout_s = timeout_s
        self.results: list[CommandResult] = []
        self._todo = list(commands)
        self._t0 = now
        self._vehicle_t0 = vehicle_time
        self._outgoing: list[Send] = []
        self._buffer = bytearray()
        self._current: str | None = None
        self._sent_at = now
        self._heard_at = now
        self._next(now)

    @property
    def done(self) -> bool:
        return self._current is None

    @property
    def failed(self) -> CommandResult | None:
        """The first command that failed, if any."""
        return next((r for r in self.results if not r.ok), None)

    def outgoing(self) -> list[Send]:
        """What to send now (taken once)."""
        out, self._outgoing = self._outgoing, []
        return out

    def receive(self, data: bytes, now: float) -> list[CommandResult]:
        """Bytes from the DVL; the results they complete."""
        if self._current is None:
            return []
        if data:
            self._buffer += data
            self._heard_at = now
        outcome = self._judge(self._current, now)
        return [] if outcome is None else self._finish(outcome, now)

    def poll(self, now: float) -> list[CommandResult]:
        """Time passing: a settled break, or a command that timed out."""
        if self._current is None:
            return []
        outcome = self._judge(self._current, now)
        if outcome is None and now - self._sent_at >= self.timeout_s:
            outcome = Outcome.TIMEOUT
        return [] if outcome is None else self._finish(outcome, now)

    def _judge(self, command: str, now: float) -> Outcome | None:
        if command == SOFT_BREAK:
            settled = now - self._heard_at >= BREAK_SETTLE_S
            return Outcome.OK if settled and _PROMPT.search(self._buffer) else None
        if _ERR.search(self._buffer):
            return Outcome.ERROR
        if command == START_COMMAND:
            echo = rb"(?:^|[\r\n])" + re.escape(command.encode()) + rb"[\r\n]"
            return Outcome.OK if re.search(echo, self._buffer) or SYNC in self._buffer else None
        return Outcome.OK if _PROMPT.search(self._buffer) else None

    def _finish(self, outcome: Outcome, now: float) -> list[CommandResult]:
        assert self._current is not None
        result = CommandResult(
            self._current, outcome, _printable(bytes(self._buffer)), now - self._sent_at
        )
        self.results.append(result)
        if not result.ok:  # skip the rest, but leave the DVL pinging
            self._todo = [c for c in self._todo[-1:] if c == START_COMMAND]
        self._next(now)
        return [result]

    def _next(self, now: float) -> None:
        self._buffer.clear()
        if not self._todo:
            self._current = None
            return
        command = self._todo.pop(0)
        if CLOCK_FIELD in command:
            clock = self._vehicle_t0 + timedelta(seconds=now - self._t0)
            command = command.replace(CLOCK_FIELD, trdi_clock(clock))
        self._current = command
        self._sent_at = now
        if command == SOFT_BREAK:
            self._outgoing.append(Send(command.encode(), hard_break=True))
        else:
            self._outgoing.append(Send(command.encode() + LINE_END))


def failure_text(results: Sequence[CommandResult]) -> str | None:
    """The STATUSTEXT for a configuration run that failed (None when every command passed)."""
    failed = next((r for r in results if not r.ok), None)
    if failed is None:
        return None
    return f"DVL: setup failed at {failed.command} ({failed.outcome.value})"
