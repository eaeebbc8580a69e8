"""The ``dvlbridge`` command line.

``dvlbridge [options]`` runs the bridge; ``dvlbridge SUBCOMMAND ...`` runs a
tool. Subcommand modules are imported only when used, so running the bridge
never imports the training or plotting code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: name -> (module, one-line help). The module defines add_arguments() and run().
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "dvlbridge_lab.commands.demo",
        "replay Snapir data through the bridge and report",
    ),
    "decode": ("dvlbridge.commands.decode", "print the ensembles of a PD0 file as JSON lines"),
    "check-autopilot": (
        "dvlbridge.commands.check_autopilot",
        "check (and with --fix set) the autopilot's EKF parameters",
    ),
    "train": ("dvlbridge_lab.commands.train", "train MissBeamNet and LiBeamsNet, export ONNX"),
    "eval": ("dvlbridge_lab.commands.evaluate", "evaluate the estimators on held-out trajectories"),
    "bench": ("dvlbridge_lab.commands.bench", "measure latency, throughput and memory"),
    "soak": ("dvlbridge_lab.commands.soak", "replay 24 h of data through the daemon"),
    "fuzz": ("dvlbridge_lab.commands.fuzz", "fuzz the PD0 decoder"),
}
#: The module behind plain ``dvlbridge [options]``.
DEFAULT_COMMAND = ("dvlbridge.commands.run", "run the bridge")


def _epilog() -> str:
    lines = ["subcommands (dvlbridge SUBCOMMAND --help for their options):"]
    lines += [f"  {name:<10} {text}" for name, (_, text) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in SUBCOMMANDS:
        name = args.pop(0)
        module_name, text = SUBCOMMANDS[name]
        prog = f"dvlbridge {name}"
        epilog = None
    else:
        module_name, text = DEFAULT_COMMAND
        prog, epilog = "dvlbridge", _epilog()
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(
        prog=prog,
        description=text,
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    module.add_arguments(parser)
    code: int = module.run(parser.parse_args(args))
    return code


if __name__ == "__main__":
    sys.exit(main())
