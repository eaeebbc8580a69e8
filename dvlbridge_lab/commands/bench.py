"""``dvlbridge bench``: latency, throughput and memory of the bridge on this machine.

The measuring code is :mod:`dvlbridge_lab.bench`; this prints its result as JSON
(``--json``) or as a summary with each target met or missed.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from dvlbridge import logs
from dvlbridge.repair.registry import DEFAULT_ORDER, order_problems


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the full result as JSON")
    parser.add_argument(
        "--quick", action="store_true", help="fewer iterations (a smoke run, not a measurement)"
    )
    parser.add_argument(
        "--models", type=Path, default=None, help="models folder (default: the shipped models)"
    )
    parser.add_argument(
        "--budget-ms",
        type=float,
        default=None,
        help="the in-process chain's per-ensemble repair budget (default: the configured "
        "default, [repair] budget_ms)",
    )
    parser.add_argument(
        "--order",
        type=stage_order,
        default=DEFAULT_ORDER,
        help="the repair order of the in-process chain and of the daemon, comma-separated "
        f"(default: {','.join(DEFAULT_ORDER)})",
    )


def stage_order(text: str) -> tuple[str, ...]:
    """``--order``'s value: stage names, comma-separated, as ``[repair] order`` takes them."""
    order = tuple(name.strip() for name in text.split(",") if name.strip())
    if problems := order_problems(order):
        raise argparse.ArgumentTypeError("; ".join(problems))
    return order


def exit_on_sigterm() -> None:
    """Make SIGTERM end the benchmark as an exception does, so that the daemon, the simulator
    and the load processes it started are stopped on the way out (exit code 143)."""

    def stop(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


def run(args: argparse.Namespace) -> int:
    from dvlbridge_lab.bench import BenchError, run_bench, targets_table  # noqa: PLC0415

    exit_on_sigterm()
    logs.configure("auto", "warning")  # stderr: stdout carries the result
    try:
        result = run_bench(
            quick=args.quick,
            models=args.models,
            budget_ms=args.budget_ms,
            order=args.order,
            progress=lambda step: print(f"bench: {step}", file=sys.stderr, flush=True),
        )
    except BenchError as err:
        print(f"dvlbridge bench: {err}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    chain = result["chain_latency_us"]
    print(f"chain latency (us): p50 {chain['p50']}  p99 {chain['p99']}  max {chain['max']}")
    for name, stage in result["stage_latency_us"].items():
        print(f"stage {name:15s} (us): p50 {stage['p50']}  p99 {stage['p99']}")
    for name, stage in (result["torch_eager_us"] or {}).items():
        print(f"torch {name:15s} (us): p50 {stage['p50']}  p99 {stage['p99']}")
    if result["torch_eager_us"] is None:
        print("torch eager: not measured (" + result["details"]["stages"]["torch"] + ")")
    for name, rate in result["decode_ensembles_per_s"].items():
        print(f"decoder {name}: {rate} ensembles/s")
    print(f"end to end: {result['e2e_ensembles_per_s']:g} ensembles/s, lost {result['e2e_lost']}")
    print(f"daemon peak RSS: {result['rss_mb']} MB; first message {result['first_message_s']} s")
    for line in targets_table(result):
        print(line)
    return 0
