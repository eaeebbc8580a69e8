"""``dvlbridge check-autopilot``: read the autopilot's EKF parameters and compare them.

Prints one line per parameter (its value, what the configuration needs, the
outcome) and exits 0 when every one is as needed, 1 on a mismatch or an
unanswered parameter, 3 when no ArduPilot or PX4 autopilot was heard, 2 on a
bad configuration. ``--fix`` sets each mismatch with PARAM_SET and reads it
back; without ``--fix`` nothing is ever set.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from dvlbridge import config as config_module
from dvlbridge.autopilot.covariance import ardupilot_velocity_error
from dvlbridge.autopilot.link import AutopilotLink
from dvlbridge.autopilot.params import (
    Autopilot,
    format_table,
    four_beam_covariance,
    four_beam_sigma,
)
from dvlbridge.config import Config
from dvlbridge.errors import ConfigError
from dvlbridge.mavlink_out import build_link
from dvlbridge.runtime.autopilot_check import drive
from dvlbridge.transport.mavlink_endpoints import open_endpoint

EXIT_MISMATCH = 1
EXIT_CONFIG = 2
EXIT_NOT_HEARD = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mavlink", required=True, help="MAVLink connection (as for the bridge)")
    parser.add_argument("--config", type=Path, help="the bridge's TOML configuration")
    parser.add_argument("--fix", action="store_true", help="set mismatches with PARAM_SET")
    parser.add_argument(
        "--timeout", type=float, default=20.0, help="seconds to wait for the whole check"
    )


def run(args: argparse.Namespace) -> int:
    try:
        config = config_module.load(
            {"mavlink": args.mavlink}, os.environ, args.config, require_port=False
        )
        encoder, parser = build_link(config.mavlink, time.time)
        endpoint = open_endpoint(config.mavlink.url)
    except ConfigError as err:
        print(f"dvlbridge check-autopilot: {err}", file=sys.stderr)
        return EXIT_CONFIG
    link = AutopilotLink(config, encoder, fix=args.fix, check_parameters=True)
    try:
        drive(link, parser, endpoint, args.timeout)
    finally:
        endpoint.close()
    check = link.params
    if link.kind is None or check is None:
        print(f"no ArduPilot or PX4 heartbeat on {endpoint.name} in {args.timeout:g} s")
        return EXIT_NOT_HEARD
    print(f"{link.kind.value} system {link.system} component {link.component}")
    print(format_table(check))
    if link.kind is Autopilot.ARDUPILOT:
        print(noise_advice(config))
    return EXIT_MISMATCH if check.mismatches else 0


def noise_advice(config: Config) -> str:
    """What VISO_VEL_M_NSE matches the bridge's sigma, for versions that ignore the covariance."""
    covariance = four_beam_covariance(config)
    master = ardupilot_velocity_error([float(c) for c in covariance.reshape(9)])
    return (
        f"VISO_VEL_M_NSE for ArduPilot up to 4.6 (covariance ignored): "
        f"{four_beam_sigma(config):.4f} m/s, a four-beam velocity's 1-sigma per axis; "
        f"master takes {master:.4f} m/s from the covariance (the root of its trace)"
    )
