"""``dvlbridge decode FILE``: one JSON object per ensemble on stdout, a summary on stderr."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, BinaryIO

from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import Pd0Decoder

CHUNK = 65_536


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="PD0 file to decode, or - for standard input")


def _nullable(values: Any) -> list[float | None]:
    return [None if math.isnan(v) else round(float(v), 6) for v in values]


def ensemble_json(e: Ensemble) -> dict[str, Any]:
    """The JSON form of one ensemble.

    ``bt_velocity`` is what the instrument recorded (beams, or X, Y, Z and error
    velocity outside beam coordinates), null only for the -32768 sentinel;
    ``bt_valid`` is the bridge's own judgement of each value; ``bt_range`` is
    null where the beam detected no bottom (range 0).
    """
    bt = e.bottom_track
    return {
        "ensemble": e.variable.ensemble_number,
        "time": e.variable.time.isoformat(),
        "bt_velocity": [None] * 4 if bt is None else _nullable(bt.recorded_m_s()),
        "bt_valid": list(e.bt_valid),
        "bt_range": [None] * 4 if bt is None else _nullable(bt.range_m()),
        "bt_correlation": None if bt is None else list(bt.correlation),
        "bt_percent_good": None if bt is None else list(bt.percent_good),
        "heading": e.variable.heading_deg,
        "pitch": e.variable.pitch_deg,
        "roll": e.variable.roll_deg,
        "beam_angle": e.fixed.beam_angle_deg,
        "coord": e.fixed.coordinates.name.lower(),
    }


def _decode_stream(stream: BinaryIO) -> Pd0Decoder:
    decoder = Pd0Decoder()
    out = sys.stdout
    while chunk := stream.read(CHUNK):
        decoder.feed(chunk)
        for event in decoder.events():
            if isinstance(event, Ensemble):
                out.write(json.dumps(ensemble_json(event)) + "\n")
    decoder.close()
    return decoder


def run(args: argparse.Namespace) -> int:
    try:
        if args.file == "-":
            decoder = _decode_stream(sys.stdin.buffer)
        else:
            with open(args.file, "rb") as f:
                decoder = _decode_stream(f)
    except OSError as err:
        print(f"dvlbridge decode: {err}", file=sys.stderr)
        return 1
    s = decoder.stats
    print(
        f"ensembles={s.ensembles} checksum_errors={s.checksum_errors} "
        f"bytes_skipped={s.bytes_skipped} header_errors={s.header_errors} "
        f"malformed={s.malformed} truncated={s.truncated} short_blocks={s.short_blocks}",
        file=sys.stderr,
    )
    return 0
