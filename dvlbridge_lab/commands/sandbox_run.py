"""``dvlbridge sandbox-run -- ARGS``: the bridge under the systemd unit's sandbox, without systemd.

Run as root: it sets up what ``systemd/dvlbridge.service`` asks for (see
:mod:`dvlbridge_lab.sandbox`), then execs ``dvlbridge`` with the unit's
ExecStart= arguments followed by ARGS. ``--probe`` execs
:mod:`dvlbridge_lab.sandbox_probe` instead, which reports what the process
can and cannot do, as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from dvlbridge_lab.unitfile import UNIT_PATH, ServiceUnit

#: Variables handed to the daemon from the caller's environment (systemd passes the last two).
PASSED_PREFIXES = ("DVLBRIDGE_", "NOTIFY_SOCKET", "WATCHDOG_")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--unit", type=Path, default=UNIT_PATH, help="the unit file (default: %(default)s)"
    )
    parser.add_argument(
        "--sysusers",
        type=Path,
        default=None,
        help="sysusers.d file creating the unit's user if it is missing "
        "(default: dvlbridge.sysusers beside the unit)",
    )
    parser.add_argument(
        "--config-dir",
        type=Path,
        default=None,
        help="a directory shown to the daemon as /etc/NAME (its ConfigurationDirectory=)",
    )
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        help="a directory shown to the daemon as /var/lib/NAME (its StateDirectory=; "
        "default: /var/lib/NAME itself, as systemd does)",
    )
    parser.add_argument(
        "--probe", action="store_true", help="run the sandbox probe instead of the bridge"
    )
    parser.add_argument("args", nargs=argparse.REMAINDER, help="-- then the bridge's arguments")


def _keep_visible() -> tuple[str, ...]:
    """This environment's interpreter, venv and code, which ProtectHome= or PrivateTmp= would
    otherwise hide (the service's own venv is under /opt)."""
    roots = {os.path.realpath(p) for p in (sys.base_prefix, sys.prefix)}
    roots.add(str(Path(__file__).resolve().parents[2]))
    return tuple(sorted(roots))


def run(args: argparse.Namespace) -> int:
    from dvlbridge_lab import sandbox  # noqa: PLC0415

    unit = ServiceUnit.read(args.unit)
    extra = args.args[1:] if args.args[:1] == ["--"] else args.args
    try:
        sandbox.ensure_user(unit, args.sysusers or args.unit.with_name("dvlbridge.sysusers"))
        ids = sandbox.Identity.of(unit)
        paths = sandbox.Paths(
            configuration={n: args.config_dir for n in unit.configuration_directories[:1]}
            if args.config_dir
            else {},
            state={n: args.state_dir for n in unit.state_directories[:1]} if args.state_dir else {},
            keep_visible=_keep_visible(),
        )
        passed = {k: v for k, v in os.environ.items() if k.startswith(PASSED_PREFIXES)}
        env = sandbox.environment(unit, ids, passed)
        entered = sandbox.enter(unit, paths)
    except (sandbox.SandboxError, OSError) as err:
        print(f"dvlbridge sandbox-run: {err}", file=sys.stderr)
        return 3
    record = {"event": "sandbox.entered", "level": "info", **dataclasses.asdict(entered)}
    print(json.dumps(record), file=sys.stderr, flush=True)
    if args.probe:
        command = [sys.executable, "-m", "dvlbridge_lab.sandbox_probe", *extra]
    else:
        command = [sys.executable, "-m", "dvlbridge.cli", *unit.exec_start[1:], *extra]
    os.execve(sys.executable, command, env)
