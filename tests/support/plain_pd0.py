"""A plain PD0 reader written from the TRDI format description, for checking the decoder.

It shares no code with :mod:`dvlbridge.pd0`: it walks a whole file with ``struct``,
accepts an ensemble only where its declared length and checksum hold, and returns
each block's fields as plain dictionaries of what the bytes say.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

SENTINEL = -32768


@dataclass
class PlainEnsemble:
    offset: int  # in the file
    blocks: list[tuple[int, bytes]]  # (id, bytes from the id to the next block), table order
    fixed: dict[str, Any] = field(default_factory=dict)
    variable: dict[str, Any] = field(default_factory=dict)
    bottom: dict[str, Any] | None = None
    velocity: bytes | None = None


def read(data: bytes) -> list[PlainEnsemble]:
    """Every ensemble of ``data`` whose declared length fits and whose checksum holds."""
    out: list[PlainEnsemble] = []
    pos = 0
    while (start := data.find(b"\x7f\x7f", pos)) >= 0 and start + 4 <= len(data):
        (n,) = struct.unpack("<H", data[start + 2 : start + 4])
        fits = n >= 8 and start + n + 2 <= len(data)
        if (
            fits
            and sum(data[start : start + n]) % 65536
            == struct.unpack("<H", data[start + n : start + n + 2])[0]
        ):
            out.append(_ensemble(start, data[start : start + n]))
            pos = start + n + 2
        else:
            pos = start + 1
    return out


def _ensemble(offset: int, raw: bytes) -> PlainEnsemble:
    count = raw[5]
    table = [struct.unpack("<H", raw[6 + 2 * i : 8 + 2 * i])[0] for i in range(count)]
    ends = {o: min([p for p in table if p > o], default=len(raw) - 2) for o in table}
    e = PlainEnsemble(offset, [])
    for o in table:
        block = raw[o : ends[o]]
        (block_id,) = struct.unpack("<H", block[:2])
        e.blocks.append((block_id, block))
    for block_id, block in e.blocks:
        if block_id == 0x0000:
            e.fixed = _fixed(block)
    for block_id, block in e.blocks:
        if block_id == 0x0080:
            e.variable = _variable(block)
        elif block_id == 0x0600 and len(block) >= 44:
            e.bottom = _bottom(block)
        elif block_id == 0x0100:
            size = 2 * e.fixed["cells"] * e.fixed["beams"]
            if len(block) >= 2 + size:
                e.velocity = block[2 : 2 + size]
    return e


def _fixed(b: bytes) -> dict[str, Any]:
    return {
        "version": b[2],
        "revision": b[3],
        "config": struct.unpack("<H", b[4:6])[0],
        "beams": b[8],
        "cells": b[9],
        "pings": struct.unpack("<H", b[10:12])[0],
        "cell_cm": struct.unpack("<H", b[12:14])[0],
        "ex": b[25],
        "alignment": struct.unpack("<h", b[26:28])[0],
        "bias": struct.unpack("<h", b[28:30])[0],
        "serial": struct.unpack("<I", b[54:58])[0] if len(b) >= 58 else 0,
        "angle": b[58] if len(b) >= 59 else 0,
    }


def _variable(b: bytes) -> dict[str, Any]:
    out: dict[str, Any] = {
        "number": struct.unpack("<H", b[2:4])[0] + 65536 * b[11],
        "rtc": tuple(b[4:11]),
        "sound": struct.unpack("<H", b[14:16])[0],
        "depth": struct.unpack("<H", b[16:18])[0],
        "heading": struct.unpack("<H", b[18:20])[0],
        "pitch": struct.unpack("<h", b[20:22])[0],
        "roll": struct.unpack("<h", b[22:24])[0],
        "salinity": struct.unpack("<H", b[24:26])[0],
        "temperature": struct.unpack("<h", b[26:28])[0],
    }
    if len(b) >= 65:
        out["y2k"] = tuple(b[57:65])
    return out


def _bottom(b: bytes) -> dict[str, Any]:
    low = struct.unpack("<4H", b[16:24])
    high = tuple(b[77:81]) if len(b) >= 81 else (0, 0, 0, 0)
    return {
        "pings": struct.unpack("<H", b[2:4])[0],
        "bc": b[6],
        "range": tuple(lo + 65536 * hi for lo, hi in zip(low, high, strict=True)),
        "velocity": struct.unpack("<4h", b[24:32]),
        "correlation": tuple(b[32:36]),
        "amplitude": tuple(b[36:40]),
        "percent_good": tuple(b[40:44]),
    }
