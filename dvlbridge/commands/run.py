"""``dvlbridge [options]``: run the bridge (PD0 on a serial port in, MAVLink out)."""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
from pathlib import Path
from typing import Any

from dvlbridge import config as config_module
from dvlbridge import logs
from dvlbridge.config import Config
from dvlbridge.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="DVL serial device or pyserial URL (socket://HOST:PORT)")
    parser.add_argument("--baud", type=int, help="DVL baud rate (default 115200)")
    parser.add_argument(
        "--mavlink",
        help="MAVLink connection: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or "
        "/dev/ttyX[,BAUD] (default udpout:127.0.0.1:14550)",
    )
    parser.add_argument("--config", type=Path, help="TOML configuration file")
    parser.add_argument(
        "--record", metavar="DIR", help="record the DVL's raw bytes as PD0 files in DIR"
    )
    parser.add_argument("--budget-ms", type=float, help="repair budget per ensemble (default 10)")
    parser.add_argument(
        "--attitude",
        choices=("autopilot", "dvl"),
        help="attitude source for body->NED (default autopilot)",
    )
    parser.add_argument(
        "--log-format",
        choices=("auto", "json", "console"),
        help="log format (default: console on a terminal, JSON otherwise)",
    )
    parser.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        help="log level (default info)",
    )


def cli_values(args: argparse.Namespace) -> dict[str, Any]:
    return {dest: getattr(args, dest, None) for dest in config_module.CLI_KEYS}


def run(args: argparse.Namespace) -> int:
    values = cli_values(args)

    def load() -> Config:
        return config_module.load(values, os.environ, args.config)

    try:
        config = load()
        logs.configure(config.log.format, config.log.level)
        from dvlbridge.runtime.bridge import Bridge  # noqa: PLC0415  (keeps --help light)

        bridge = Bridge(config, reload=load)
    except ConfigError as err:
        print(f"dvlbridge: {err}", file=sys.stderr)
        return 2
    asyncio.run(bridge.run())
    return 0
