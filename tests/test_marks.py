"""The documented LaneMarkType → OpenLane-V2 boundary type mapping covers all 15 av2 values."""

from __future__ import annotations

import pytest
from av2.map.lane_segment import LaneMarkType

from exelmap.data.marks import DASHED, NONE, SOLID, boundary_type


def test_every_mark_type_is_mapped_to_a_valid_type() -> None:
    assert len(LaneMarkType) == 15
    for mark in LaneMarkType:
        for side in ("left", "right"):
            assert boundary_type(mark, side) in (NONE, SOLID, DASHED)


@pytest.mark.parametrize(
    ("mark", "left", "right"),
    [
        (LaneMarkType.NONE, NONE, NONE),
        (LaneMarkType.UNKNOWN, NONE, NONE),
        (LaneMarkType.SOLID_WHITE, SOLID, SOLID),
        (LaneMarkType.SOLID_BLUE, SOLID, SOLID),
        (LaneMarkType.DOUBLE_SOLID_YELLOW, SOLID, SOLID),
        (LaneMarkType.DASHED_YELLOW, DASHED, DASHED),
        (LaneMarkType.DOUBLE_DASH_WHITE, DASHED, DASHED),
        # Mixed marks: the line nearest the lane decides.
        (LaneMarkType.DASH_SOLID_WHITE, SOLID, DASHED),
        (LaneMarkType.DASH_SOLID_YELLOW, SOLID, DASHED),
        (LaneMarkType.SOLID_DASH_WHITE, DASHED, SOLID),
        (LaneMarkType.SOLID_DASH_YELLOW, DASHED, SOLID),
    ],
)
def test_mapping(mark: LaneMarkType, left: int, right: int) -> None:
    assert boundary_type(mark, "left") == left
    assert boundary_type(mark, "right") == right
