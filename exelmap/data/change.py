"""The change vocabulary: one label per element of a change map, defined here once for every package.

`Change` values are what `PAIRS/frames` store in `target.change` (int8) and `changes.parquet` names in `type` (the
change to detect, as the reports name it). A prediction flags a change with the probability column of its kind
(`prob_field`).
"""

from __future__ import annotations

from enum import IntEnum


class Change(IntEnum):
    """Element-level change label.

    UNCHANGED: in the stale and the current map. INSERTED: the world has it and the stale map lacks it.
    DELETED: the stale map has it and the world no longer does.
    """

    UNCHANGED = 0
    INSERTED = 1
    DELETED = 2

    @property
    def noun(self) -> str:
        """The change as reports and `changes.parquet` name it: "insertion", "deletion" ("unchanged")."""
        return _NOUNS[self]

    @property
    def prob_field(self) -> str:
        """The predictions column of this change's probability (`p_insert`, `p_delete`)."""
        return _PROB_FIELDS[self]

    @classmethod
    def from_noun(cls, noun: str) -> Change:
        """The change named `noun` (see `noun`); `ValueError` for another name."""
        for change, name in _NOUNS.items():
            if name == noun:
                return change
        raise ValueError(f"unknown change {noun!r} (known: {', '.join(_NOUNS.values())})")


_NOUNS = {Change.UNCHANGED: "unchanged", Change.INSERTED: "insertion", Change.DELETED: "deletion"}
_PROB_FIELDS = {Change.INSERTED: "p_insert", Change.DELETED: "p_delete"}

DETECTED: tuple[Change, ...] = (Change.INSERTED, Change.DELETED)  # the changes a detector looks for
CHANGE_VALUES: tuple[int, ...] = tuple(int(c) for c in Change)  # every valid stored label, for range checks
ALL = "all"  # the type-agnostic row of the reports: any detected change
CHANGE_TYPES: tuple[str, ...] = (ALL, *(c.noun for c in DETECTED))  # the report rows' `change`, in order
