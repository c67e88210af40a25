"""The change vocabulary: one label per element of a change map, defined here once for every package.

`Change` values are what `PAIRS/frames` store in `target.change` (int8) and `changes.parquet` names in `type` (the
change to detect, as the reports name it). A prediction flags a change with the probability column of its kind
(`prob_field`). Every label but UNCHANGED is a detected change (`DETECTED`), with one probability column each, so
a label added here gets its report rows, its predictions column and its model head without another edit.

To add a change type: a member here with its noun and probability column; what makes it (`exelmap.synth`); and
the predictions schema follows (`exelmap.data.schema`). See docs/developing.md.
"""

from __future__ import annotations

from enum import IntEnum


class Change(IntEnum):
    """Element-level change label.

    UNCHANGED: in the stale and the current map. INSERTED: the world has it and the stale map lacks it.
    DELETED: the stale map has it and the world no longer does.
    MARKING: in both maps, with another boundary type (solid / dashed / none) on its left or right side; the
        pairs' `target.changed_sides` says which (`LEFT_SIDE`, `RIGHT_SIDE` bits).
    """

    UNCHANGED = 0
    INSERTED = 1
    DELETED = 2
    MARKING = 3

    @property
    def noun(self) -> str:
        """The change as reports and `changes.parquet` name it: "insertion", "deletion", "marking"
        ("unchanged")."""
        return _NOUNS[self]

    @property
    def prob_field(self) -> str:
        """The predictions column of this change's probability (`p_insert`, `p_delete`, `p_marking`)."""
        return _PROB_FIELDS[self]

    @property
    def column(self) -> int:
        """This detected change's column in `FrameElements.p_change` (its place in `DETECTED`)."""
        return DETECTED.index(self)

    @classmethod
    def from_noun(cls, noun: str) -> Change:
        """The change named `noun` (see `noun`); `ValueError` for another name."""
        for change, name in _NOUNS.items():
            if name == noun:
                return change
        raise ValueError(f"unknown change {noun!r} (known: {', '.join(_NOUNS.values())})")


_NOUNS = {
    Change.UNCHANGED: "unchanged",
    Change.INSERTED: "insertion",
    Change.DELETED: "deletion",
    Change.MARKING: "marking",
}
_PROB_FIELDS = {Change.INSERTED: "p_insert", Change.DELETED: "p_delete", Change.MARKING: "p_marking"}

DETECTED: tuple[Change, ...] = tuple(c for c in Change if c != Change.UNCHANGED)  # the changes a detector looks for
PROB_FIELDS: tuple[str, ...] = tuple(c.prob_field for c in DETECTED)  # the predictions' probability columns
LEFT_SIDE, RIGHT_SIDE = 1, 2  # bits of `changed_sides`: which boundaries of an element a MARKING change concerns
SIDES: tuple[str, str] = ("left", "right")  # an element's boundaries, as edits and reports name them
SIDE_BITS: tuple[int, int] = (LEFT_SIDE, RIGHT_SIDE)  # by side index (0 left, 1 right)
CHANGE_VALUES: tuple[int, ...] = tuple(int(c) for c in Change)  # every valid stored label, for range checks
ALL = "all"  # the type-agnostic row of the reports: any detected change
CHANGE_TYPES: tuple[str, ...] = (ALL, *(c.noun for c in DETECTED))  # the report rows' `change`, in order
