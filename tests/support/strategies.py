"""Hypothesis strategies of valid PD0 frames, for the tests and ``dvlbridge fuzz``.

Needs hypothesis (the ``test`` extra): only the tests and the fuzz command import it.
"""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
from hypothesis import strategies as st

from dvlbridge.frames import (
    BottomTrack,
    Ensemble,
    FixedLeader,
    RawBlock,
    VariableLeader,
    VelocityProfile,
)
from dvlbridge.pd0 import ID_BOTTOM_TRACK, ID_FIXED_LEADER, ID_VARIABLE_LEADER, ID_VELOCITY

KNOWN_IDS = (ID_FIXED_LEADER, ID_VARIABLE_LEADER, ID_VELOCITY, ID_BOTTOM_TRACK)

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-32768, 32767)


def beams(values: st.SearchStrategy[int]) -> st.SearchStrategy[tuple[int, ...]]:
    return st.tuples(values, values, values, values)


fixed_leaders = st.builds(
    FixedLeader,
    firmware_version=u8,
    firmware_revision=u8,
    system_config=u16,
    n_beams=st.integers(1, 8),
    n_cells=st.integers(0, 6),
    pings_per_ensemble=u16,
    cell_length_cm=u16,
    coord_transform=u8,
    heading_alignment_cdeg=i16,
    heading_bias_cdeg=i16,
    serial_number=st.integers(0, 0xFFFFFFFF),
    beam_angle_byte=u8,
)

# PD0 clocks count hundredths of a second, in UTC.
pd0_times = st.datetimes(min_value=datetime(1, 1, 1), max_value=datetime(9999, 12, 31)).map(
    lambda t: t.replace(microsecond=t.microsecond // 10_000 * 10_000, tzinfo=UTC)
)

variable_leaders = st.builds(
    VariableLeader,
    ensemble_number=st.integers(0, 0xFFFFFF),
    time=pd0_times,
    speed_of_sound_m_s=u16,
    depth_dm=u16,
    heading_cdeg=u16,
    pitch_cdeg=i16,
    roll_cdeg=i16,
    salinity_ppt=u16,
    temperature_cdeg_c=i16,
)

bottom_tracks = st.builds(
    BottomTrack,
    velocity_mm_s=beams(i16),
    range_cm=beams(st.integers(0, 0xFFFFFF)),
    correlation=beams(u8),
    eval_amplitude=beams(u8),
    percent_good=beams(u8),
    pings_per_ensemble=u16,
    correlation_min=u8,
)

raw_blocks = st.builds(
    RawBlock,
    block_id=u16.filter(lambda i: i not in KNOWN_IDS),
    payload=st.binary(max_size=40),
)


@st.composite
def ensembles(draw: st.DrawFn) -> Ensemble:
    fixed = draw(fixed_leaders)
    n = fixed.n_cells * fixed.n_beams
    profile = st.lists(i16, min_size=n, max_size=n).map(
        lambda v: VelocityProfile.from_mm_s(np.array(v).reshape(fixed.n_cells, fixed.n_beams))
    )
    return Ensemble(
        fixed=fixed,
        variable=draw(variable_leaders),
        bottom_track=draw(st.none() | bottom_tracks),
        velocity=draw(st.none() | profile),
        other_blocks=tuple(draw(st.lists(raw_blocks, max_size=3))),
    )
