"""The simulated DVL's command interface (sans-IO: bytes in, bytes out, an injected clock).

It follows the shape of the TRDI interface: a soft break ``===`` (anywhere in
the input, also while pinging) stops pinging and answers with a banner and
the ``>`` prompt; each command line (ended by CR or LF) is echoed and
answered, by the prompt when it was taken or by an ``ERR`` line and the
prompt when not; ``CS`` starts pinging again (echo, no prompt).

Commands understood (case-insensitive):

* ``CR0`` / ``CR1``: back to the parameters the simulator was started with;
* ``EXxxptb``: coordinate transform, five binary digits (``xx`` 00 beam,
  01 instrument, 10 ship, 11 earth; ``p`` tilts, ``t`` 3-beam solutions,
  ``b`` bin mapping), the bits written to fixed-leader byte 25;
* ``BPn``: bottom-track pings per ensemble (0-999);
* ``TEhh:mm:ss.ff`` / ``TPmm:ss.ff``: time per ensemble and between pings
  (stored and reported; the stream keeps the trajectory's timing);
* ``TSyy/mm/dd,hh:mm:ss``: set the real-time clock written in each ensemble;
* ``CS``: start pinging.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from dvlbridge.frames import CoordinateSystem

BREAK = b"==="
PROMPT = b">"
NEWLINE = b"\r\n"
BANNER = b"firmware-sim DVL, command mode\r\n"
#: Longest command line kept; a longer one is answered with an ERR line.
MAX_LINE = 128

#: The transform bits (fixed-leader byte 25) each coordinate system is started with:
#: beam without tilts or 3-beam solutions; the others with 3-beam solutions, ship and
#: earth with tilts.
COORDINATE_BITS = {
    CoordinateSystem.BEAM: 0b00000,
    CoordinateSystem.INSTRUMENT: 0b01010,
    CoordinateSystem.SHIP: 0b10110,
    CoordinateSystem.EARTH: 0b11110,
}

_EX = re.compile(r"[01]{5}")
_TE = re.compile(r"(\d{2}):(\d{2}):(\d{2})[.:](\d{2})")
_TP = re.compile(r"(\d{2}):(\d{2})[.:](\d{2})")
_TS = re.compile(r"(\d{2})/(\d{2})/(\d{2}),\s*(\d{2}):(\d{2}):(\d{2})")


@dataclass(frozen=True)
class Settings:
    """What the commands set."""

    coord_transform: int = COORDINATE_BITS[CoordinateSystem.BEAM]
    bottom_pings: int = 1
    time_per_ensemble_s: float = 1.0
    time_between_pings_s: float = 0.0

    @property
    def coordinates(self) -> CoordinateSystem:
        return CoordinateSystem((self.coord_transform >> 3) & 0x03)


class CommandError(ValueError):
    """A command the instrument refuses: its ERR code and text."""

    def __init__(self, code: int, text: str) -> None:
        super().__init__(f"ERR {code:03d}: {text}")
        self.code = code


class CommandInterpreter:
    """Feed it what the host sends; it returns what the instrument answers.

    ``clock`` gives seconds (monotonic) and ``start_rtc`` the real-time clock
    at ``clock()``'s first reading; ``transformed_ok`` says whether the head can
    produce transformed coordinates (an ``EX`` asking for them is refused if not).
    """

    def __init__(
        self,
        defaults: Settings,
        clock: Callable[[], float],
        start_rtc: datetime,
        *,
        transformed_ok: bool = True,
    ) -> None:
        self.defaults = defaults
        self.settings = defaults
        self.pinging = True
        self.breaks = 0
        self.commands = 0
        self.errors = 0
        self._clock = clock
        self._transformed_ok = transformed_ok
        self._rtc_base = start_rtc
        self._rtc_at = clock()
        self._line = bytearray()
        self._equals = 0

    def rtc(self) -> datetime:
        """The real-time clock now, rounded to PD0's 1/100 s."""
        hundredths = round((self._clock() - self._rtc_at) * 100.0)
        return self._rtc_base + timedelta(microseconds=hundredths * 10_000)

    def feed(self, data: bytes) -> bytes:
        """Consume host bytes; return the instrument's answer (possibly empty)."""
        out = bytearray()
        for byte in data:
            self._equals = self._equals + 1 if byte == BREAK[0] else 0
            if self._equals == len(BREAK):
                out += self._break()
            elif not self.pinging:
                out += self._take(byte)
        return bytes(out)

    def _break(self) -> bytes:
        self._equals = 0
        self._line.clear()
        self.pinging = False
        self.breaks += 1
        return NEWLINE + BANNER + PROMPT

    def _take(self, byte: int) -> bytes:
        if byte not in b"\r\n":
            if byte != BREAK[0]:
                self._line.append(byte)
            return b""
        line = self._line.decode("ascii", errors="replace").strip()
        self._line.clear()
        if not line:
            return b"" if byte == ord("\n") else NEWLINE + PROMPT
        return self._answer(line)

    def _answer(self, line: str) -> bytes:
        echo = line.encode("ascii", errors="replace") + NEWLINE
        self.commands += 1
        try:
            if len(line) > MAX_LINE:
                raise CommandError(1, "line too long")
            self._execute(line.upper())
        except CommandError as err:
            self.errors += 1
            return echo + str(err).encode() + NEWLINE + PROMPT
        return echo if self.pinging else echo + PROMPT

    def _execute(self, line: str) -> None:
        name, arg = line[:2], line[2:].strip()
        handler = self._handlers().get(name)
        if handler is None:
            raise CommandError(10, f"unknown command {line[:8]!r}")
        handler(arg)

    def _handlers(self) -> dict[str, Callable[[str], None]]:
        return {
            "CR": self._restore,
            "EX": self._transform,
            "BP": self._bottom_pings,
            "TE": self._time_per_ensemble,
            "TP": self._time_between_pings,
            "TS": self._set_clock,
            "CS": self._start,
        }

    def _restore(self, arg: str) -> None:
        if arg not in ("0", "1"):
            raise CommandError(2, "CR takes 0 (user) or 1 (factory)")
        self.settings = self.defaults

    def _transform(self, arg: str) -> None:
        if not _EX.fullmatch(arg):
            raise CommandError(2, "EX takes five binary digits")
        bits = int(arg, 2)
        if bits >> 3 and not self._transformed_ok:
            raise CommandError(3, "this head gives beam coordinates only")
        self.settings = dataclasses.replace(self.settings, coord_transform=bits)

    def _bottom_pings(self, arg: str) -> None:
        if not arg.isdigit() or int(arg) > 999:
            raise CommandError(2, "BP takes 0-999")
        self.settings = dataclasses.replace(self.settings, bottom_pings=int(arg))

    def _time_per_ensemble(self, arg: str) -> None:
        m = _TE.fullmatch(arg)
        if m is None:
            raise CommandError(2, "TE takes hh:mm:ss.ff")
        h, mi, s, f = (int(g) for g in m.groups())
        seconds = h * 3600 + mi * 60 + s + f / 100
        self.settings = dataclasses.replace(self.settings, time_per_ensemble_s=seconds)

    def _time_between_pings(self, arg: str) -> None:
        m = _TP.fullmatch(arg)
        if m is None:
            raise CommandError(2, "TP takes mm:ss.ff")
        mi, s, f = (int(g) for g in m.groups())
        self.settings = dataclasses.replace(
            self.settings, time_between_pings_s=mi * 60 + s + f / 100
        )

    def _set_clock(self, arg: str) -> None:
        m = _TS.fullmatch(arg)
        if m is None:
            raise CommandError(2, "TS takes yy/mm/dd,hh:mm:ss")
        yy, mo, dd, hh, mi, ss = (int(g) for g in m.groups())
        try:
            self._rtc_base = datetime(2000 + yy, mo, dd, hh, mi, ss, tzinfo=UTC)
        except ValueError as err:
            raise CommandError(2, f"TS: {err}") from None
        self._rtc_at = self._clock()

    def _start(self, arg: str) -> None:
        if arg:
            raise CommandError(2, "CS takes no argument")
        self.pinging = True
