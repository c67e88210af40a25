"""The real, human-labelled TbV map changes (`tbv_val_split_annotations.json`) as element-level labels.

The file is a list of `{log_id, events: [...]}`. Crosswalk events carry a 4-corner city-frame `polygon`:

- `insert_crosswalk`: new paint in the world that the stale (TbV log) map lacks → the polygon becomes a crossing of
  the current map, labelled inserted;
- `delete_crosswalk`: a mapped crossing the world no longer has → the stale crossing best matching the polygon
  (largest polygon IoU, at least `MIN_MATCH_IOU`) is labelled deleted and is absent from the current map.

`lane_geometry_change` events are listed in the report but not labelled yet: they have no polygon, only start and
end points of a changed stretch, and turning them into element labels needs a lane-geometry change model. Logs whose
events are all lane-geometry changes are therefore left out of the evaluation set (as unchanged logs they would be
wrong negatives).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from exelmap.data.checks import positions, read_json
from exelmap.data.elements import PED_CROSSING, MapElements
from exelmap.data.outputs import check_log_id
from exelmap.errors import DataError
from exelmap.synth.changes import LogChanges, new_element_ids, polygon_crossing, polygon_iou

INSERT_CROSSWALK = "insert_crosswalk"
DELETE_CROSSWALK = "delete_crosswalk"
LANE_GEOMETRY_CHANGE = "lane_geometry_change"
CROSSWALK_EVENTS = (INSERT_CROSSWALK, DELETE_CROSSWALK)
MIN_MATCH_IOU = 0.1


@dataclass(frozen=True)
class TbvEvent:
    """One labelled TbV event.

    Args:
        log_id: the TbV log.
        index: `entries[i].events[j]` position in the file, for messages.
        change_type: `insert_crosswalk`, `delete_crosswalk` or `lane_geometry_change`.
        polygon: `(4, 2)` city-frame corners for crosswalk events, else None.
    """

    log_id: str
    index: str
    change_type: str
    polygon: NDArray[np.float64] | None


def read_tbv_annotations(path: Path) -> list[TbvEvent]:
    """Parse the whole annotation file; every event must be well formed.

    Raises:
        DataError: naming the file and the entry / event index.
    """
    entries = read_json(path, "TbV annotations")
    if not isinstance(entries, list):
        raise DataError("expected a list of {log_id, events}", path=path)
    events = []
    for i, entry in enumerate(entries):
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("log_id"), str)
            or not isinstance(entry.get("events"), list)
        ):
            raise DataError("needs a string log_id and a list of events", path=path, field=f"[{i}]")
        check_log_id(entry["log_id"], f"{path}: [{i}]")
        for j, event in enumerate(entry["events"]):
            where = f"[{i}].events[{j}]"
            change = event.get("change_type") if isinstance(event, dict) else None
            if change not in (*CROSSWALK_EVENTS, LANE_GEOMETRY_CHANGE):
                raise DataError(f"unknown change_type {change!r}", path=path, field=where)
            polygon = None
            if change in CROSSWALK_EVENTS:
                polygon = positions(event.get("polygon"), (2,), path, f"{where}.polygon")
                if polygon.shape != (4, 2):
                    raise DataError(
                        f"polygon of {len(polygon)} corners, expected 4",
                        path=path,
                        field=f"{where}.polygon",
                    )
            events.append(TbvEvent(entry["log_id"], where, change, polygon))
    return events


def tbv_log_ids(path: Path) -> list[str]:
    """Every log id of a TbV annotation file, in file order, with or without events (checked by
    `read_tbv_annotations`, which should be called first)."""
    return [entry["log_id"] for entry in read_json(path, "TbV annotations")]


def tbv_log_changes(
    events: list[TbvEvent], elements: MapElements, heights: Any
) -> tuple[LogChanges, list[dict[str, Any]]]:
    """Changes of one TbV log from its events, and one report row per event.

    Args:
        events: the log's events.
        elements: the log's prepared (stale) map.
        heights: callable `(N, 2) city xy → (N,)` ground heights, for inserted polygons.
    """
    changes = LogChanges()
    report = []
    crossings = elements.take(np.nonzero(elements.kind == PED_CROSSING)[0])
    crossing_polygons = crossings.polygons()
    inserts = [e for e in events if e.change_type == INSERT_CROSSWALK]
    new_ids = iter(new_element_ids(elements.element_id, len(inserts)))
    for event in events:
        row: dict[str, Any] = {"log_id": event.log_id, "event": event.index, "change_type": event.change_type}
        if event.change_type == LANE_GEOMETRY_CHANGE:
            row["status"] = "not labelled (lane geometry changes are not modelled yet)"
        elif event.change_type == INSERT_CROSSWALK:
            element_id = next(new_ids)
            corners = np.concatenate([event.polygon, heights(event.polygon)[:, None]], axis=1)
            changes.add_to_current.append(polygon_crossing(corners, element_id))
            changes.source[element_id] = "tbv"
            row |= {"status": "labelled", "element_id": element_id}
        else:
            polygon = shapely.Polygon(event.polygon)
            ious = [polygon_iou(polygon, p) for p in crossing_polygons]
            best = int(np.argmax(ious)) if ious else -1
            if best < 0 or ious[best] < MIN_MATCH_IOU:
                row |= {
                    "status": f"unmatched: no stale crossing with IoU >= {MIN_MATCH_IOU}",
                    "best_iou": round(max(ious, default=0.0), 3),
                }
            else:
                element_id = int(crossings.element_id[best])
                if element_id in changes.remove_from_current:
                    row |= {"status": "unmatched: its best crossing is already matched", "element_id": element_id}
                else:
                    changes.remove_from_current.append(element_id)
                    changes.source[element_id] = "tbv"
                    row |= {"status": "labelled", "element_id": element_id, "iou": round(ious[best], 3)}
        report.append(row)
    return changes, report
