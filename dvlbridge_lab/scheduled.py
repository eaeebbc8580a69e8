"""``python -m dvlbridge_lab.scheduled -- COMMAND...``: run COMMAND with the unit's scheduling.

Applies the unit's ``Nice=``, ``CPUSchedulingPolicy=``/``CPUSchedulingPriority=``
and ``IOSchedulingClass=``/``IOSchedulingPriority=`` to itself, then execs
COMMAND, as systemd does before it starts a service: every thread the
command starts inherits them. Raising priority needs root (or CAP_SYS_NICE).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from dvlbridge_lab.unitfile import UNIT_PATH, ServiceUnit


def command(unit: Path = UNIT_PATH) -> list[str]:
    """The launcher, to put before a command line."""
    return [sys.executable, "-m", "dvlbridge_lab.scheduled", "--unit", str(unit), "--"]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dvlbridge_lab.scheduled")
    parser.add_argument("--unit", type=Path, default=UNIT_PATH)
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    rest = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not rest:
        parser.error("no command given")
    ServiceUnit.read(args.unit).scheduling.apply()
    os.execvp(rest[0], rest)


if __name__ == "__main__":
    sys.exit(main())
