"""Mapping of the 15 av2 `LaneMarkType` values to OpenLane-V2's 3-way boundary type.

OpenLane-V2 boundary types: 0 none (a virtual boundary, no paint), 1 solid, 2 dashed.

| av2 `LaneMarkType`                            | left boundary | right boundary |
|-----------------------------------------------|---------------|----------------|
| NONE, UNKNOWN                                 | 0             | 0              |
| SOLID_WHITE/YELLOW/BLUE, DOUBLE_SOLID_*       | 1             | 1              |
| DASHED_WHITE/YELLOW, DOUBLE_DASH_*            | 2             | 2              |
| DASH_SOLID_* (dashed left line, solid right)  | 1             | 2              |
| SOLID_DASH_* (solid left line, dashed right)  | 2             | 1              |

Mixed marks are two parallel lines named from left to right in the lane's direction of travel. What a lane
"sees" of a boundary is the line nearest to it: the right line of its left boundary and the left line of its
right boundary. So a DASH_SOLID left boundary is solid for this lane (it may not cross it) while a DASH_SOLID
right boundary is dashed (it may). UNKNOWN carries no usable type and is mapped to 0 like NONE.
"""

from __future__ import annotations

from typing import Final, Literal

from av2.map.lane_segment import LaneMarkType

NONE: Final = 0
SOLID: Final = 1
DASHED: Final = 2
BOUNDARY_TYPES: Final[tuple[int, ...]] = (NONE, SOLID, DASHED)  # every valid boundary type, for range checks
BOUNDARY_TYPE_NAMES: Final[tuple[str, ...]] = ("none", "solid", "dashed")  # by type, as edits and reports spell them
# Bump when the mapping below changes: it is part of prepare's config hash, so converted shards are redone.
MARK_MAPPING_VERSION: Final = "1"

_BOTH_SIDES: Final[dict[LaneMarkType, int]] = {
    LaneMarkType.NONE: NONE,
    LaneMarkType.UNKNOWN: NONE,
    LaneMarkType.SOLID_WHITE: SOLID,
    LaneMarkType.SOLID_YELLOW: SOLID,
    LaneMarkType.SOLID_BLUE: SOLID,
    LaneMarkType.DOUBLE_SOLID_WHITE: SOLID,
    LaneMarkType.DOUBLE_SOLID_YELLOW: SOLID,
    LaneMarkType.DASHED_WHITE: DASHED,
    LaneMarkType.DASHED_YELLOW: DASHED,
    LaneMarkType.DOUBLE_DASH_WHITE: DASHED,
    LaneMarkType.DOUBLE_DASH_YELLOW: DASHED,
}
# (line on the left, line on the right) of a mixed mark, in the direction of travel.
_MIXED: Final[dict[LaneMarkType, tuple[int, int]]] = {
    LaneMarkType.DASH_SOLID_WHITE: (DASHED, SOLID),
    LaneMarkType.DASH_SOLID_YELLOW: (DASHED, SOLID),
    LaneMarkType.SOLID_DASH_WHITE: (SOLID, DASHED),
    LaneMarkType.SOLID_DASH_YELLOW: (SOLID, DASHED),
}


def boundary_type(mark: LaneMarkType, side: Literal["left", "right"]) -> int:
    """Return the OpenLane-V2 type (0 none, 1 solid, 2 dashed) of a lane's `side` boundary marked `mark`."""
    if mark in _MIXED:
        left_line, right_line = _MIXED[mark]
        # The line nearest the lane: the right line of its left boundary, the left line of its right boundary.
        return right_line if side == "left" else left_line
    return _BOTH_SIDES[mark]


def retyped_mark(mark: LaneMarkType, side: Literal["left", "right"], new_type: int) -> LaneMarkType:
    """The av2 mark of a lane's `side` boundary repainted so that the lane sees `new_type` (`boundary_type`).

    A mark the lane already sees as `new_type` is kept. Otherwise the colour and the number of lines stay: a single
    line becomes the single line of the new type, a double or mixed mark the double line of it; `NONE` removes the
    paint. An unpainted boundary (NONE, UNKNOWN) gets a white line, and so does a blue one made dashed (av2 has no
    dashed blue mark).
    """
    if new_type not in BOUNDARY_TYPES:
        raise ValueError(f"boundary type must be one of {BOUNDARY_TYPES}, got {new_type}")
    if boundary_type(mark, side) == new_type:
        return mark
    if new_type == NONE:
        return LaneMarkType.NONE
    name = mark.value
    colour = "YELLOW" if name.endswith("YELLOW") else "WHITE"  # blue is only ever solid: a repainted one is white
    double = name.startswith(("DOUBLE_", "DASH_SOLID_", "SOLID_DASH_"))
    stem = ("DOUBLE_SOLID", "DOUBLE_DASH") if double else ("SOLID", "DASHED")
    return LaneMarkType(f"{stem[new_type - SOLID]}_{colour}")
