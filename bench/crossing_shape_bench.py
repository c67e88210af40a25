"""The shape of the inserted crossings an `exelmap update` accepts, against their truth: which part is off.

Each accepted inserted crossing is matched to its ground-truth event as strategy (j) matches it
(`exelmap.eval.events.match_events`). A crossing's length is the mean length of its two edges (across the road,
the walking direction) and its width the distance between the edges' middles (along the road). Prints, over the
matched crossings, the correlation of the fused length and width with the true ones, their median absolute errors,
and the median shift of the centre along and across the road.

    python bench/crossing_shape_bench.py PAIRS UPDATE_DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from numpy.typing import NDArray

from exelmap.data.change import Change
from exelmap.eval.evaluate import read_update
from exelmap.eval.events import match_events, truth_events


def shape(edge1: NDArray[np.float64], edge2: NDArray[np.float64]) -> tuple[float, float, NDArray[np.float64]]:
    """Length, width and centre of a crossing from its two edges `(K, 2)` each (city frame)."""
    length = (np.linalg.norm(edge1[-1] - edge1[0]) + np.linalg.norm(edge2[-1] - edge2[0])) / 2
    width = np.linalg.norm(edge1.mean(axis=0) - edge2.mean(axis=0))
    return float(length), float(width), (edge1.mean(axis=0) + edge2.mean(axis=0)) / 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pairs", type=Path)
    parser.add_argument("update", type=Path)
    args = parser.parse_args()
    rows = pq.read_table(args.pairs / "changes.parquet").to_pylist()
    events = truth_events(rows)  # index k of an event is row k
    accepted = [c for c in read_update(args.update, args.pairs) if c.accepted and c.change == Change.INSERTED]
    matched, _ = match_events(accepted, events)
    true, fused, shift = [], [], []
    for change, k, _ in matched:
        if k is None:
            continue
        corners = np.asarray(rows[k]["polygon"], dtype=np.float64).reshape(-1, 3)[:4, :2]  # edge 1, edge 2 reversed
        length, width, centre = shape(corners[[0, 1]], corners[[3, 2]])
        true.append((length, width))
        f_length, f_width, f_centre = shape(change.points[1, :, :2], change.points[2, :, :2])
        fused.append((f_length, f_width))
        along_edges = (corners[1] - corners[0]) / length
        offset = f_centre - centre
        shift.append((abs(offset @ np.array([-along_edges[1], along_edges[0]])), abs(offset @ along_edges)))
    if len(true) < 2:
        raise SystemExit(f"{args.update}: {len(true)} matched inserted crossings, too few to compare")
    t, f, s = np.array(true), np.array(fused), np.array(shift)
    inserted = sum(e[1] == Change.INSERTED for e in events)
    print(f"{len(t)} matched inserted crossings of {len(accepted)} accepted ({inserted} true)")
    for i, name in enumerate(("length (across the road)", "width (along the road)")):
        # undefined where every true value is the same
        r = np.corrcoef(t[:, i], f[:, i])[0, 1] if np.ptp(t[:, i]) > 0 and np.ptp(f[:, i]) > 0 else float("nan")
        error = np.median(abs(f[:, i] - t[:, i]))
        print(
            f"{name}: true {t[:, i].min():.1f}–{t[:, i].max():.1f} m, fused {f[:, i].min():.1f}–{f[:, i].max():.1f} m,"
            f" correlation {'–' if np.isnan(r) else f'{r:.2f}'}, median |error| {error:.2f} m"
        )
    print(f"centre shift, median: {np.median(s[:, 0]):.2f} m along the road, {np.median(s[:, 1]):.2f} m across it")


if __name__ == "__main__":
    main()
